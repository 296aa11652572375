"""The `primitex` command: project, track, export, camera, demo and serve, one module each.

Every bad input is one line on stderr naming the file, frame or control at fault and exit status 2;
an unexpected failure prints a one-line hint (PRIMITEX_DEBUG=1 shows the traceback) and exits with 1.
Heavy modules (GL, OpenImageIO, scipy) load only when a command needs them, so `--help` is quick.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path

from . import camera, demo, export, project, serve, track
from .common import (
    CLIError,
    Parser,
    err,
    parse_key,
    parse_levels,
    parse_size,
    plain_warnings,
    read_params,
    user_errors,
    write_json_atomic,
)
from .track import TrackRequest, TrackSummary, run_track

COMMANDS = (project, track, export, camera, demo, serve)  # in `primitex --help`'s order
_SOURCES = Path(__file__).resolve().parents[2]  # the folder holding the primitex package: tracebacks name files from it


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the `primitex` command."""
    from .. import __version__

    p = Parser(prog="primitex", description="Markerless facial motion capture: project plates into a rig's "
               "texture space and solve its controls.")
    p.add_argument("--version", action="version", version=f"primitex {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:  # each module: HELP (its line in `primitex --help`), DESCRIPTION, add_arguments, run
        name = command.__name__.rsplit(".", 1)[-1]
        parser = sub.add_parser(name, help=command.HELP, description=command.DESCRIPTION)
        command.add_arguments(parser)
        parser.set_defaults(func=command.run)
    return p


def _unexpected(exc: BaseException) -> None:
    tb = traceback.extract_tb(exc.__traceback__)
    where = ""
    if tb:
        last = tb[-1]
        try:
            fname = str(Path(last.filename).relative_to(_SOURCES))
        except ValueError:
            fname = last.filename
        where = f" at {fname}:{last.lineno} in {last.name}"
    err(f"primitex: unexpected error: {type(exc).__name__}: {exc}")
    err(f"  ({where.strip() or 'no location'}; set PRIMITEX_DEBUG=1 for the full traceback)")
    if os.environ.get("PRIMITEX_DEBUG"):
        traceback.print_exception(exc)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `primitex` command; returns the exit status (0 ok, 2 bad input, 1 unexpected failure)."""
    parser = build_parser()
    try:
        args = parser.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0) if isinstance(exc.code, int | None) else 2
    except CLIError as exc:
        err(str(exc))
        return 2
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return 2
    name = f"primitex {args.command}"
    try:
        with plain_warnings(name):
            return int(args.func(args) or 0)
    except KeyboardInterrupt:
        err(f"{name}: interrupted")
        return 130
    except Exception as exc:  # noqa: BLE001 - the one place every failure becomes a message and a status
        if isinstance(exc, user_errors()):
            err(f"{name}: error: {exc}")
            return int(getattr(exc, "exit_status", 2))  # PrimitexError's; 2 for the others that mean bad input
        if isinstance(exc, OSError) and exc.errno in (errno.ENOENT, errno.EACCES, errno.EISDIR, errno.ENOTDIR,
                                                       errno.ENOSPC, errno.EROFS):
            what = f"{exc.filename}: " if exc.filename else ""
            err(f"{name}: error: {what}{exc.strerror or exc}")
            return 2
        from ..gl.context import GLContextError

        if isinstance(exc, GLContextError):
            err(f"{name}: error: no usable OpenGL: {exc}")
            return 1
        _unexpected(exc)
        return 1


__all__ = ["CLIError", "TrackRequest", "TrackSummary", "build_parser", "main", "parse_key", "parse_levels",
           "parse_size", "read_params", "run_track", "write_json_atomic"]
