"""Frame ranges and plate patterns with the server's syntax, without importing the engine."""

from __future__ import annotations

import operator
import re
from collections.abc import Iterable
from pathlib import Path

from ._errors import InputError

MAX_FRAMES = 1_000_000
_FRAME_TOKEN = re.compile(r"^(-?\d+)(?:-(-?\d+)(?:x(-?\d+))?)?$")
_PATTERN_TOKEN = re.compile(r"#+|@+|%\d*d")


def parse_frames(spec: str) -> list[int]:
    """Parse ``1001-1100``, ``1001-1100x2`` or ``1001,1005,1010-1020`` into sorted unique ints (server syntax)."""
    if not isinstance(spec, str):
        raise InputError(f"frame range must be a string, got {type(spec).__name__}")
    if not spec.strip():
        raise InputError("empty frame range (expected e.g. 1001-1100, 1001-1100x2 or 1001,1005,1010-1020)")
    frames: set[int] = set()
    for raw in spec.split(","):
        token = raw.strip()
        if not token:
            raise InputError(f"empty item in frame range {spec!r} (stray comma?)")
        m = _FRAME_TOKEN.match(token)
        if m is None:
            raise InputError(
                f"bad frame range item {token!r} in {spec!r} (expected N, A-B or A-BxSTEP, e.g. 1001-1100x2)")
        start = int(m.group(1))
        end = int(m.group(2)) if m.group(2) is not None else start
        step = int(m.group(3)) if m.group(3) is not None else 1
        if end < start:
            raise InputError(f"reversed frame range {token!r} in {spec!r}: {end} comes before {start}")
        if step <= 0:
            raise InputError(f"frame step must be a positive integer, got {step} in {token!r}")
        if len(frames) + (end - start) // step + 1 > MAX_FRAMES:
            raise InputError(f"frame range {token!r} is too long (more than {MAX_FRAMES} frames)")
        frames.update(range(start, end + 1, step))
    return sorted(frames)


def format_frames(frames: Iterable[int]) -> str:
    """Write frames as the shortest range string ``parse_frames`` reads back (e.g. [1, 2, 3, 5] -> ``1-3,5``)."""
    values = sorted({operator.index(f) for f in frames})
    parts: list[str] = []
    i = 0
    while i < len(values):
        j = i
        if i + 1 < len(values):
            step = values[i + 1] - values[i]
            while j + 1 < len(values) and values[j + 1] - values[j] == step:
                j += 1
            run = j - i + 1
            if step == 1 and run >= 2:
                parts.append(f"{values[i]}-{values[j]}")
                i = j + 1
                continue
            if run >= 3:
                parts.append(f"{values[i]}-{values[j]}x{step}")
                i = j + 1
                continue
        parts.append(str(values[i]))
        i += 1
    return ",".join(parts)


def frame_list(frames: Iterable[int] | str | int) -> list[int]:
    """Normalise a range string, a single frame or an iterable of frames to sorted unique ints."""
    if isinstance(frames, str):
        return parse_frames(frames)
    if isinstance(frames, int):
        return [frames]
    try:
        values = sorted({operator.index(f) for f in frames})
    except TypeError as exc:
        raise InputError(f"frames must be integers or a range string like 1001-1100: {exc}") from None
    if not values:
        raise InputError("empty frame list")
    return values


def frames_str(frames: Iterable[int] | str | int) -> str:
    """A frame range string for the API from any frames argument (checked locally first)."""
    return format_frames(frame_list(frames))


def plate_path(pattern: str | Path, frame: int) -> Path:
    """The file of `frame` in a ``plate.####.exr`` / ``plate.%04d.exr`` / ``plate.@.exr`` pattern."""
    path = Path(pattern).expanduser()
    tokens = _PATTERN_TOKEN.findall(path.name)
    if len(tokens) > 1:
        raise InputError(f"plate pattern {str(pattern)!r} has more than one frame token ({', '.join(tokens)})")
    if not tokens:
        return path
    token = tokens[0]
    if token.startswith("%"):
        digits = token[1:-1]
        if digits and not digits.startswith("0"):
            raise InputError(f"plate pattern {str(pattern)!r}: use %0{digits}d for zero padding, not {token}")
        padding = int(digits) if digits else 0
    else:
        padding = len(token)
    start = path.name.index(token)
    name = f"{path.name[:start]}{frame:0{padding}d}{path.name[start + len(token):]}"
    return path.with_name(name)


def has_frame_token(pattern: str | Path) -> bool:
    """Whether a plate pattern names frames (####, %04d, @) rather than one literal file."""
    return bool(_PATTERN_TOKEN.search(Path(pattern).name))
