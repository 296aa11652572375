"""Shared fixtures: one GL context for the session (as moderngl's own tests do) and scene builders."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# trackers solve between-keys segments in one process in the tests (and in the CLI runs they start): a second
# process per tracker would add its start to hundreds of short solves; test_backward_process.py tests it
os.environ.setdefault("PRIMITEX_BACKWARD_PROCESS", "0")

# the ICT face rig, in ../shared beside the repository: the tests take it from the `ict_path` fixture (or mark
# themselves `ict`), and both skip when it is not there
ICT_GLB = Path(__file__).resolve().parents[1].parent / "shared" / "assets" / "ict-face" / "ict_face.glb"


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Tests marked `ict` are skipped without the ICT face rig."""
    if item.get_closest_marker("ict") is not None and not ICT_GLB.is_file():
        pytest.skip(f"ICT face rig not present at {ICT_GLB}")


@pytest.fixture(scope="session")
def gl_ctx():
    """The process's headless context (llvmpipe here, a GPU where PRIMITEX_EGL_DEVICE names one)."""
    from primitex.gl.context import get_context

    return get_context()


@pytest.fixture(autouse=True)
def _no_gl_error_left(request: pytest.FixtureRequest):
    """A test that uses gl_ctx (itself or through its fixtures) fails when it leaves a GL error behind, as in
    moderngl's own tests; an error pending before it (from a test that made GL calls without gl_ctx) is cleared."""
    if "gl_ctx" not in request.fixturenames:
        yield
        return
    from primitex.gl.context import activate

    ctx = request.getfixturevalue("gl_ctx")
    activate(ctx)
    ctx.error  # noqa: B018 - reading it clears it
    yield
    activate(ctx)
    assert ctx.error == "GL_NO_ERROR", "the test left a GL error"


@pytest.fixture(scope="session")
def ict_path() -> Path:
    """The ICT face rig's .glb (the test is skipped without it)."""
    if not ICT_GLB.is_file():
        pytest.skip(f"ICT face rig not present at {ICT_GLB}")
    return ICT_GLB


def smooth_plate(w: int, h: int) -> np.ndarray:
    """A plate of low-frequency ramps: box-filtered mipmaps leave it (nearly) unchanged."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    r = xx / w
    g = yy / h
    b = 0.5 + 0.2 * np.sin(xx / w * 2 * np.pi) * np.cos(yy / h * np.pi)
    return np.stack([r, g, b], -1).astype(np.float32)
