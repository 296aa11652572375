"""Texture sizes: the rules a level's size and a pyramid follow, for the projector, the command line and the service.

Nothing here needs GL, so the service checks a request's levels without loading moderngl.
"""

from __future__ import annotations

from collections.abc import Sequence

from .errors import PrimitexError

MIN_SIZE, MAX_SIZE = 64, 4096


class SizeError(PrimitexError, ValueError):
    """A texture size or pyramid that breaks the rules; the message says which rule."""


def check_size(size: int) -> int:
    """Validate a texture size: a power of two in 64..4096."""
    s = int(size)
    if s != size or s < MIN_SIZE or s > MAX_SIZE or s & (s - 1):
        raise SizeError(f"texture size must be a power of two from {MIN_SIZE} to {MAX_SIZE}, got {size}")
    return s


def check_increasing(sizes: Sequence[int]) -> None:
    """A pyramid's sizes go from coarse to fine: SizeError unless each is larger than the one before."""
    if any(b <= a for a, b in zip(sizes, sizes[1:], strict=False)):
        raise SizeError("sizes must increase (coarse to fine)")
