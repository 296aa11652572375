"""Shared fixtures: one GL context for the session (as moderngl's own tests do) and scene builders."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

ICT_GLB = Path(__file__).resolve().parents[1].parent / "shared" / "assets" / "ict-face" / "ict_face.glb"


@pytest.fixture(scope="session")
def gl_ctx():
    """The process's headless context (llvmpipe here, a GPU where PRIMITEX_EGL_DEVICE names one)."""
    from primitex.gl.context import get_context

    return get_context()


@pytest.fixture(scope="session")
def ict_path() -> Path:
    if not ICT_GLB.exists():
        pytest.skip(f"ICT face rig not present at {ICT_GLB}")
    return ICT_GLB


def smooth_plate(w: int, h: int) -> np.ndarray:
    """A plate of low-frequency ramps: box-filtered mipmaps leave it (nearly) unchanged."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    r = xx / w
    g = yy / h
    b = 0.5 + 0.2 * np.sin(xx / w * 2 * np.pi) * np.cos(yy / h * np.pi)
    return np.stack([r, g, b], -1).astype(np.float32)
