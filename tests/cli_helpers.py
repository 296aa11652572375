"""The `primitex` command run in-process for tests: exit status, stdout and stderr."""

from __future__ import annotations

import contextlib
import io

from primitex.cli import main


def run(argv: list) -> tuple[int, str, str]:
    """main(argv) in-process with stdout and stderr captured (arguments may be paths or numbers)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()
