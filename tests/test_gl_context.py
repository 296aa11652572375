"""The process's headless GL context: one per process, device choice by PRIMITEX_EGL_DEVICE, fallbacks, errors.

Anything that would create a second context or change the environment before the first one runs in a
subprocess, so the session's context (the `gl_ctx` fixture) is never disturbed.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest

from primitex.gl.context import REQUIRED_GL, GLContextError, activate, egl_device_from_env, get_context, renderer_name


def _run(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    """Run `code` in a fresh Python with extra environment variables; returns the finished process."""
    full = dict(os.environ)
    full.pop("PRIMITEX_EGL_DEVICE", None)
    full.update(env)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=full, capture_output=True, text=True,
                          timeout=120)


def test_one_context_per_process_reused(gl_ctx) -> None:
    assert get_context() is gl_ctx
    assert get_context(device=0) is gl_ctx, "a later request, whatever its device, gets the existing context"
    seen: list[object] = []
    t = threading.Thread(target=lambda: seen.append(get_context()))
    t.start()
    t.join()
    assert seen == [gl_ctx]


def test_context_is_gl_43_and_reports_its_renderer(gl_ctx) -> None:
    assert gl_ctx.version_code >= REQUIRED_GL
    name = renderer_name()
    assert isinstance(name, str) and name.strip()
    assert name == gl_ctx.info["GL_RENDERER"] == renderer_name(gl_ctx)


def test_device_variable_parsing(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("PRIMITEX_EGL_DEVICE", raising=False)
    assert egl_device_from_env() is None
    monkeypatch.setenv("PRIMITEX_EGL_DEVICE", "  ")
    assert egl_device_from_env() is None
    monkeypatch.setenv("PRIMITEX_EGL_DEVICE", " 2 ")
    assert egl_device_from_env() == 2
    for bad in ("gpu0", "1.5", "cuda:0"):
        monkeypatch.setenv("PRIMITEX_EGL_DEVICE", bad)
        with pytest.raises(GLContextError, match=r"PRIMITEX_EGL_DEVICE.*integer.*" + bad.replace(".", r"\.")):
            egl_device_from_env()


def test_non_integer_device_is_an_error_naming_the_variable() -> None:
    p = _run("""
        from primitex.gl.context import GLContextError, get_context
        try:
            get_context()
        except GLContextError as e:
            print("ERROR:", e)
        else:
            print("NO ERROR")
    """, PRIMITEX_EGL_DEVICE="first-gpu")
    assert p.returncode == 0, p.stderr
    assert "ERROR:" in p.stdout and "PRIMITEX_EGL_DEVICE" in p.stdout and "first-gpu" in p.stdout, p.stdout


@pytest.mark.parametrize("how", ["env", "argument"])
def test_missing_device_falls_back_to_the_default_with_a_message(how: str) -> None:
    call = "get_context()" if how == "env" else "get_context(99)"
    p = _run(f"""
        import numpy as np
        from primitex.gl.context import get_context, renderer_name
        ctx = {call}
        buf = ctx.buffer(np.arange(4, dtype="f4").tobytes())
        assert np.frombuffer(buf.read(), "f4").tolist() == [0.0, 1.0, 2.0, 3.0]
        print("RENDERER:", renderer_name())
    """, **({"PRIMITEX_EGL_DEVICE": "99"} if how == "env" else {}))
    assert p.returncode == 0, p.stderr
    assert "RENDERER:" in p.stdout
    assert "EGL device 99" in p.stderr and "falling back to the default device" in p.stderr, p.stderr


def test_explicit_default_device_works_without_a_message() -> None:
    p = _run("""
        from primitex.gl.context import get_context, renderer_name
        get_context()
        print("RENDERER:", renderer_name())
    """, PRIMITEX_EGL_DEVICE="0")
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("RENDERER:") and "falling back" not in p.stderr


def test_no_egl_library_names_the_package() -> None:
    # find_library is what get_context (and glcontext) use to find libEGL/libGL: pretend they are absent
    p = _run("""
        import ctypes.util
        real = ctypes.util.find_library
        ctypes.util.find_library = lambda name: None if name in ("EGL", "GL") else real(name)
        from primitex.gl.context import GLContextError, get_context
        try:
            get_context()
        except GLContextError as e:
            print("ERROR:", e)
    """)
    assert p.returncode == 0, p.stderr
    assert "ERROR: libEGL.so was not found" in p.stdout and "libegl1" in p.stdout, p.stdout


def test_activate_restores_the_context_after_pyrender(gl_ctx) -> None:
    """pyrender (the synthetic-plate renderer) makes its own EGL context current; activate() takes ours back."""
    from primitex.camera import Camera, look_at
    from primitex.synth import make_head, skin_albedo
    from primitex.synth.render import PlateRenderer

    rig = make_head(n_expressions=2, resolution=40)
    r = PlateRenderer(rig, skin_albedo(64, seed=1), (64, 48))
    try:
        cam = Camera(64, 48, 90.0, 90.0, 32.0, 24.0, look_at(np.array([0.0, 0.0, 0.6]), np.zeros(3)))
        img = r.render(rig.defaults(), cam, flat=True)
        assert img.shape == (48, 64, 3)
    finally:
        r.close()
    assert activate(gl_ctx) is gl_ctx
    buf = gl_ctx.buffer(np.arange(8, dtype="f4").tobytes())
    np.testing.assert_array_equal(np.frombuffer(buf.read(), "f4"), np.arange(8, dtype="f4"))
    buf.release()
