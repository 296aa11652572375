"""The process's one headless OpenGL context: EGL through moderngl, GPU by index or Mesa llvmpipe."""

from __future__ import annotations

import ctypes.util
import threading

import moderngl

from ..egl_device import egl_device_index

REQUIRED_GL = 430  # SSBOs and compute shaders

_lock = threading.Lock()
_context: moderngl.Context | None = None


class GLContextError(RuntimeError):
    """No usable OpenGL: the message names the missing library or the failing device."""


def egl_device_from_env() -> int | None:
    """The EGL device index named by PRIMITEX_EGL_DEVICE, if any (GLContextError when it is no integer)."""
    try:
        return egl_device_index()
    except ValueError as exc:
        raise GLContextError(str(exc)) from None


def _create(device: int | None) -> moderngl.Context:
    kwargs: dict[str, object] = {"standalone": True, "backend": "egl", "require": REQUIRED_GL}
    if device is not None:
        kwargs["device_index"] = device
    return moderngl.create_context(**kwargs)


def get_context(device: int | None = None) -> moderngl.Context:
    """The shared context, created on first use on EGL device `device` (or PRIMITEX_EGL_DEVICE).

    When the requested device cannot give a GL 4.3 context we fall back to the default EGL device
    (Mesa llvmpipe on a machine without a GPU) and say so on stderr; with no libEGL at all the error
    names the package to install.
    """
    global _context
    with _lock:
        if _context is not None:
            return _context
        for lib, pkg in (("EGL", "libegl1 (and libegl-mesa0 for llvmpipe)"), ("GL", "libgl1")):
            if ctypes.util.find_library(lib) is None:
                raise GLContextError(
                    f"lib{lib}.so was not found: install {pkg} (Debian/Ubuntu: apt-get install "
                    "libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri) for headless OpenGL"
                )
        dev = device if device is not None else egl_device_from_env()
        try:
            _context = _create(dev)
        except Exception as first:  # noqa: BLE001 - moderngl raises plain Exception for EGL failures
            if dev is None:
                raise GLContextError(f"could not create a headless EGL OpenGL {REQUIRED_GL // 100}.3 context: "
                                     f"{first}") from None
            import sys

            print(f"primitex: EGL device {dev} failed ({first}); falling back to the default device",
                  file=sys.stderr)
            try:
                _context = _create(None)
            except Exception as second:  # noqa: BLE001
                raise GLContextError(f"no EGL device gave a GL 4.3 context ({second})") from None
        return _context


def renderer_name(ctx: moderngl.Context | None = None) -> str:
    """GL_RENDERER of the context, e.g. 'llvmpipe (LLVM 15.0.6, 256 bits)' or the GPU's name."""
    return str((ctx or get_context()).info["GL_RENDERER"])


def activate(ctx: moderngl.Context) -> moderngl.Context:
    """Make `ctx` current on this thread and leave it current.

    Another GL user in the process (pyrender renders the synthetic plates) may have made its own
    context current; every public entry of the GL code calls this first. It is not a `with` block on
    purpose: moderngl's context manager restores the previous context on exit, which breaks nesting.
    """
    ctx.__enter__()
    return ctx


def unbind_framebuffer(ctx: moderngl.Context) -> None:
    """Bind the default framebuffer before framebuffers are released: moderngl binds the framebuffer it last used
    again whenever it makes a new one, and a released one's name is a GL_INVALID_OPERATION there."""
    ctx.detect_framebuffer(0).use()


SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "lavapipe")


def software_renderer(ctx: moderngl.Context | None = None) -> bool:
    """Whether the context's renderer is one of Mesa's software rasterisers (not a hardware GPU)."""
    name = renderer_name(ctx).lower()
    return any(sw in name for sw in SOFTWARE_RENDERERS)
