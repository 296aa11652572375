"""TrackError: bad tracking input, in a module of its own so that what checks keys and frames (segments, the
service's scheduler) need not import the tracker and its GL."""

from __future__ import annotations

from ..errors import PrimitexError


class TrackError(PrimitexError, ValueError):
    """Bad tracking input (keys, frames, locks); the message names the key or control at fault."""
