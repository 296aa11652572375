"""What every `primitex` command shares: the CLIError of bad input, the parser, output helpers, the small parsers."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from ..errors import PrimitexError
from ..jsonutil import json_default
from ..sizes import SizeError, check_increasing, check_size

if TYPE_CHECKING:
    from ..rig.model import Rig


class CLIError(PrimitexError, ValueError):
    """A bad command line or input file: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """argparse with its errors raised as one-line CLIErrors instead of usage + exit."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise CLIError(f"{self.prog}: error: {message} (see {self.prog} --help)")


def view_names(n: int) -> list[str]:
    """The names of `n` views given as repeated --camera options, in their order: main, view2, view3..."""
    return ["main"] + [f"view{i + 2}" for i in range(n - 1)]


def add_rig_and_camera(parser: argparse.ArgumentParser, camera_help: str, repeat: bool = False) -> None:
    """The --rig and --camera arguments of the commands that look at a rig through a camera (`repeat`: --camera
    may be given once per view)."""
    parser.add_argument("--rig", required=True, help="rig file: .glb/.gltf, rig JSON or .obj")
    add_rig_primitives(parser)
    parser.add_argument("--camera", required=True, help=camera_help, action="append" if repeat else "store")


def add_rig_primitives(parser: argparse.ArgumentParser) -> None:
    """The --rig-primitives argument: the rig's primitives or materials to track (the rest are left out)."""
    parser.add_argument("--rig-primitives", metavar="NAMES", type=rig_primitives,
                        help="comma-separated materials or primitives (primitive:MESH/INDEX) of the rig to track "
                        "(default: the rig JSON's 'track', else all)")
    parser.add_argument("--rig-untracked", choices=("occlude", "omit"),
                        help="the primitives not tracked: drawn for visibility only, hiding the face where they are "
                        "in front of it (occlude, the default), or left out (omit)")


def rig_primitives(text: str) -> list[str]:
    """The names of a --rig-primitives list."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("name at least one material or primitive, e.g. skin or primitive:head/0")
    return names


def user_errors() -> tuple[type[BaseException], ...]:
    """Exception types that mean bad input: every PrimitexError (the tracker's TrackError among them) and
    malformed JSON."""
    return (PrimitexError, json.JSONDecodeError)


def one_line(msg: object) -> str:
    """`msg` with every run of whitespace (newlines included) made one space."""
    return " ".join(str(msg).split())


def err(msg: str, stream: TextIO | None = None) -> None:
    """Print `msg` as one line on `stream` (default stderr)."""
    print(one_line(msg), file=stream or sys.stderr)


@contextlib.contextmanager
def plain_warnings(name: str) -> Iterator[None]:
    """Within the block, every Python warning prints as one plain line, ``<name>: warning: <message>``
    (not Python's ``file:line: UserWarning:`` form); each message once."""
    seen: set[str] = set()

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: TextIO | None = None, line: str | None = None) -> None:
        text = one_line(str(message))
        if text not in seen:
            seen.add(text)
            err(f"{name}: warning: {text}", file)

    with warnings.catch_warnings():
        warnings.simplefilter("always", UserWarning)  # `seen` keeps each message once, whatever line warned it
        warnings.showwarning = show
        yield


def read_json(path: str | os.PathLike, what: str) -> Any:
    """Parse a JSON file; CLIError naming `what` and the file when it is missing or malformed."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise CLIError(f"{what} file not found: {p}") from None
    except IsADirectoryError:
        raise CLIError(f"{what} {p} is a folder, not a file") from None
    except OSError as exc:
        raise CLIError(f"cannot read {what} {p}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise CLIError(f"{what} {p} is not a text (JSON) file") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise CLIError(f"{what} {p}: not valid JSON ({exc})") from None


def read_params(path: str | os.PathLike, rig: Rig, what: str = "params") -> np.ndarray:
    """A params JSON (DESIGN.md) -> control vector of `rig`; unnamed controls keep their defaults."""
    from ..rig.model import RigError

    doc = read_json(path, what)
    if not isinstance(doc, dict):
        raise CLIError(f"{what} {path}: a params JSON is an object of control values, e.g. {{\"jawOpen\": 0.25}}")
    for k, v in doc.items():
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise CLIError(f"{what} {path}: control {k!r} must be a number, got {v!r}")
    try:
        theta = rig.params_from_dict(doc)
    except RigError as exc:
        raise CLIError(f"{what} {path}: {exc}") from None
    by_name = {p.name: p for p in rig.params}
    for k, v in doc.items():  # the service's rule for keys: a value outside the control's range is refused
        p = by_name[k]
        if not p.min <= float(v) <= p.max:
            raise CLIError(f"{what} {path}: control {k!r} = {v} is outside its range [{p.min:g}, {p.max:g}]")
    return theta


def parse_key(spec: str) -> tuple[int, Path]:
    """'1001=KEY.json' -> (1001, Path('KEY.json'))."""
    frame, sep, file = spec.partition("=")
    if not sep or not frame.strip() or not file.strip():
        raise CLIError(f"--key {spec!r}: expected FRAME=KEY.json, e.g. --key 1001=key.json")
    try:
        f = int(frame.strip())
    except ValueError:
        raise CLIError(f"--key {spec!r}: {frame.strip()!r} is not a frame number (expected FRAME=KEY.json)") from None
    return f, Path(file.strip())


def parse_levels(spec: str | Sequence[int]) -> tuple[int, ...]:
    """'256,512,1024' -> (256, 512, 1024): powers of two 64..4096, increasing (coarse to fine)."""
    if isinstance(spec, str) and not spec.strip():
        raise CLIError("--levels is empty (expected e.g. 256,512,1024,2048)")
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out = []
    for item in items:
        try:
            out.append(check_size(int(str(item).strip())))
        except ValueError as exc:  # SizeError is one too
            why = exc if isinstance(exc, SizeError) else f"{str(item).strip()!r} is not a number"
            raise CLIError(f"--levels {spec if isinstance(spec, str) else ','.join(map(str, spec))}: {why}") from None
    if not out:
        raise CLIError("--levels is empty (expected e.g. 256,512,1024,2048)")
    try:
        check_increasing(out)
    except SizeError as exc:
        raise CLIError(f"--levels {','.join(map(str, out))}: {exc}") from None
    return tuple(out)


def parse_size(spec: str) -> tuple[int, int]:
    """'1280x720' -> (1280, 720)."""
    w, sep, h = spec.lower().partition("x")
    try:
        size = (int(w), int(h))
    except ValueError:
        raise CLIError(f"--size {spec!r}: expected WIDTHxHEIGHT, e.g. 1280x720") from None
    if not sep or min(size) < 16 or max(size) > 8192:
        raise CLIError(f"--size {spec!r}: expected WIDTHxHEIGHT between 16 and 8192, e.g. 1280x720")
    return size


def parse_frames(spec: str) -> list[int]:
    """--frames' value ('1001-1100x2', '1001,1005') -> the frame numbers."""
    from ..plates import PlateError
    from ..plates import parse_frames as frames_of

    try:
        return frames_of(spec)
    except PlateError as exc:
        raise CLIError(f"--frames: {exc}") from None


def check_out(path: str | os.PathLike | None, what: str = "--out") -> None:
    """CLIError when an output file names a folder (the write would fail naming its temporary file instead)."""
    if path is not None and Path(path).is_dir():
        raise CLIError(f"{what} {path} is a folder: give a file name inside it")


def write_json_atomic(path: str | os.PathLike, doc: Any) -> Path:
    """Write JSON to a temporary file beside `path`, then rename it over `path`."""
    from ..export import write_text_atomic

    return write_text_atomic(Path(path), json.dumps(doc, indent=1, default=json_default) + "\n")
