"""JSON helpers shared by the engine, the CLI and the service: numpy values and sets as plain JSON."""

from __future__ import annotations

from typing import Any


def json_default(o: Any) -> Any:
    """`json.dumps(..., default=json_default)`: numpy scalars and arrays, sets and tuples as plain JSON values."""
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, set | tuple):
        return list(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")
