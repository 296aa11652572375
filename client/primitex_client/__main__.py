"""`python -m primitex_client` runs the farm command line."""

import sys

from .cli import main

sys.exit(main())
