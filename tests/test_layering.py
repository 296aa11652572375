"""The service's layering: the API imports no GL, the backend interface imports no backend, one error base."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest


def _fresh(code: str) -> subprocess.CompletedProcess[str]:
    """Run `code` in a fresh interpreter (this one has GL loaded already)."""
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)


def test_importing_the_service_loads_no_gl() -> None:
    done = _fresh("""
        import sys
        import primitex.api
        import primitex.api.app, primitex.api.routes, primitex.api.scheduler, primitex.api.sessions
        import primitex.api.backends, primitex.api.backends.local
        import primitex.sizes, primitex.egl_device, primitex.errors
        # what the scheduler uses to check and plan a solve: settings, shot specs, segments, the resume rule
        import primitex.solve.jobs, primitex.solve.segments, primitex.solve.errors
        gl = sorted(m for m in sys.modules if m == "moderngl" or m.startswith(("moderngl.", "primitex.gl")))
        assert not gl, gl
        print("ok")
    """)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


def test_the_backend_interface_imports_no_backend_and_no_solver() -> None:
    done = _fresh("""
        import sys
        from primitex.api.backends.base import Backend, SegmentTask
        from primitex.api.backends import make_backend
        loaded = sorted(m for m in sys.modules if m.startswith(("primitex.api.backends.", "primitex.solve")))
        assert loaded == ["primitex.api.backends.base"], loaded
        print("ok")
    """)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


def test_user_errors_share_one_base_with_an_exit_status() -> None:
    from primitex.camera import CameraError
    from primitex.cli import CLIError
    from primitex.cli.common import user_errors
    from primitex.errors import PrimitexError
    from primitex.export import ExportError
    from primitex.gl.projector import ProjectorError
    from primitex.masks import MaskError
    from primitex.plates import PlateError
    from primitex.rig.model import RigError
    from primitex.sizes import SizeError

    for cls in (CLIError, RigError, CameraError, PlateError, MaskError, ProjectorError, ExportError, SizeError):
        assert issubclass(cls, PrimitexError) and issubclass(cls, ValueError), cls
        assert cls("x").exit_status == 2
        assert isinstance(cls("x"), user_errors())


def test_size_rules_live_outside_gl() -> None:
    from primitex.gl.projector import ProjectorError, check_size
    from primitex.sizes import SizeError, check_increasing
    from primitex.sizes import check_size as rule

    assert rule(256) == check_size(256) == 256
    with pytest.raises(SizeError, match="power of two from 64 to 4096, got 100"):
        rule(100)
    with pytest.raises(ProjectorError, match="power of two from 64 to 4096, got 100"):
        check_size(100)  # the projector's own error, as before
    check_increasing([64, 256, 1024])
    with pytest.raises(SizeError, match=r"^sizes must increase \(coarse to fine\)$"):
        check_increasing([256, 256])


def test_the_egl_device_variable_is_read_in_one_place(monkeypatch: pytest.MonkeyPatch) -> None:
    from pathlib import Path

    import primitex
    from primitex.egl_device import egl_device_env, egl_device_index, egl_device_setting

    root = Path(primitex.__file__).parent
    readers = sorted(str(p.relative_to(root)) for p in root.rglob("*.py") if '"PRIMITEX_EGL_DEVICE"' in p.read_text())
    assert readers == ["egl_device.py"], readers
    monkeypatch.setenv("PRIMITEX_EGL_DEVICE", " 3 ")
    assert (egl_device_setting(), egl_device_index()) == ("3", 3)
    monkeypatch.setenv("PRIMITEX_EGL_DEVICE", "gpu0")
    with pytest.raises(ValueError, match="PRIMITEX_EGL_DEVICE must be an integer device index, got 'gpu0'"):
        egl_device_index()
    monkeypatch.delenv("PRIMITEX_EGL_DEVICE")
    assert (egl_device_setting(), egl_device_index()) == ("", None)
    assert egl_device_env(1) == {"PRIMITEX_EGL_DEVICE": "1"}
