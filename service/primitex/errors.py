"""PrimitexError, the one base of the errors that mean bad input (a file, frame, control or setting at fault)."""

from __future__ import annotations


class PrimitexError(Exception):
    """Bad input, said in one message naming what is at fault; `primitex` prints it and exits with `exit_status`.

    Each module keeps its own subclass (RigError, CameraError, PlateError, ...), usually a ValueError too.
    """

    exit_status = 2
