"""primitex.synth: synthetic shots with ground truth (procedural head, skin albedo, pyrender plates).

`make_head`, `skin_albedo` import nothing heavy; `PlateRenderer`, `Light`, `make_shot`, `load_shot` and
`Shot` are loaded on first use (they import pyrender, which sets up PyOpenGL for EGL).
"""

from __future__ import annotations

from typing import Any

from .albedo import skin_albedo
from .head import EXPRESSIONS, RIGID_CONTROLS, make_head

_LAZY = {"PlateRenderer": "render", "Light": "render", "BACKGROUND": "render",
         "make_shot": "shot", "load_shot": "shot", "load_albedo": "shot", "Shot": "shot"}

__all__ = ["EXPRESSIONS", "RIGID_CONTROLS", "make_head", "skin_albedo", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
