"""Plates of a rig rendered by pyrender, the renderer independent of Primitex's own GL code.

pyrender is used as shipped, with three adjustments made on this module's own renderer instance so that
plates are linear float images: a float32 colour buffer (pyrender's is 8-bit), a float32 albedo
texture (pyrender quantises textures to 8 bits) and no sRGB decoding of the texture in the lit shader
(pyrender's output gamma of 1/2.2 is undone exactly on read-back). The albedo is linear; the plate is
linear; the unlit (FLAT) render reproduces the albedo.

The rig's UVs are glTF (v down, image row 0 is v = 0); pyrender samples with OpenGL texture coordinates
after flipping the image rows on upload, so it is given (u, 1 - v). pyrender's IntrinsicsCamera with
(fx, fy, cx, cy) and pose = world_from_camera puts a point at pixel (cx + fx x/d, cy - fy y/d) of the
image it returns (row 0 on top), which is `Camera.project`.

The GL context is created on the first render and kept, with the scene and the mesh buffers; each frame
uploads new positions and normals into pyrender's vertex buffer. The EGL context that was current
before a render (for instance moderngl's) is made current again after it.
"""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import sys  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

if "OpenGL.EGL" in sys.modules and "OpenGL.GL" not in sys.modules:
    raise ImportError("primitex.synth.render must be imported before OpenGL.EGL: PyOpenGL 3.1.0 (pinned by "
                      "pyrender) cannot load OpenGL.GL after OpenGL.EGL; import OpenGL.GL or this module first")
import OpenGL  # noqa: E402


def _pyopengl_on_python_312() -> None:
    """PyOpenGL 3.1.0 (pinned by pyrender) looks for ctypes' byref() type in builtins, where Python 3.12 no
    longer has it (it is _ctypes.CArgObject), so every GL call with an output argument fails ("No array-type
    handler for type _ctypes.type"; PyOpenGL fixed it in 3.1.7). Register its own handler under the name."""
    if sys.version_info < (3, 12) or not hasattr(OpenGL, "FormatHandler"):
        return
    OpenGL.FormatHandler("ctypesparameter", "OpenGL.arrays.ctypesparameters.CtypesParameterHandler",
                         ["_ctypes.CArgObject"], isOutput=True)


_pyopengl_on_python_312()
import pyrender  # noqa: E402
from OpenGL import GL  # noqa: E402
from pyrender.renderer import Renderer as _PyRenderer  # noqa: E402

from primitex.camera import Camera  # noqa: E402
from primitex.egl_device import egl_device_index  # noqa: E402
from primitex.rig.model import Rig  # noqa: E402

BACKGROUND = 0.05  # linear grey where no face is seen


@dataclass(frozen=True)
class Light:
    """Lighting of one frame: a white directional light plus ambient (pyrender units, linear)."""

    direction: tuple[float, float, float] = (-0.35, -0.45, -1.0)  # direction the light travels, world
    intensity: float = 1.8  # directional radiance; diffuse term is albedo * intensity * cos / pi
    ambient: float = 0.2  # ambient radiance: adds albedo * ambient
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    # a second white directional light (a side or moving light); intensity 0 = none
    fill_direction: tuple[float, float, float] = (1.0, 0.0, -0.3)
    fill_intensity: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of the light."""
        out = {"direction": list(map(float, self.direction)), "intensity": float(self.intensity),
               "ambient": float(self.ambient), "color": list(map(float, self.color))}
        if self.fill_intensity > 0:
            out["fill_direction"] = list(map(float, self.fill_direction))
            out["fill_intensity"] = float(self.fill_intensity)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Light:
        """The light from `to_dict`'s output."""
        return cls(tuple(d["direction"]), float(d["intensity"]), float(d["ambient"]), tuple(d.get("color", (1, 1, 1))),
                   tuple(d.get("fill_direction", (1.0, 0.0, -0.3))), float(d.get("fill_intensity", 0.0)))


class PlateRenderer:
    """Renders plates of `rig` deformed by theta, textured with `albedo` through the rig's UVs, with pyrender.

    `albedo` is (H, W, 3) linear float in the glTF UV layout; `camera_resolution` is (width, height).
    A camera with a lens distortion gets distorted plates (synth/lens.py: rendered `supersample` times finer).
    `device`: EGL device index (default PRIMITEX_EGL_DEVICE, else pyrender's EGL_DEVICE_ID / 0).
    """

    def __init__(self, rig: Rig, albedo: np.ndarray, camera_resolution: tuple[int, int],
                 background: float = BACKGROUND, msaa: bool = True, shadows: bool = False,
                 device: int | None = None, supersample: int = 2) -> None:
        albedo = np.asarray(albedo, dtype=np.float32)
        if albedo.ndim != 3 or albedo.shape[2] not in (3, 4):
            raise ValueError(f"albedo must be (H, W, 3) float, got shape {albedo.shape}")
        self.rig = rig
        self.width, self.height = (int(v) for v in camera_resolution)
        self.background = float(background)
        self.msaa = bool(msaa)
        self.shadows = bool(shadows)
        self.last_coverage: np.ndarray | None = None
        self.supersample = int(supersample)  # pinhole pixels per plate pixel (each way) of distorted plates
        self._warp: tuple | None = None  # (the distorted camera's intrinsics, lens.sample_positions for them)
        self._albedo = np.ascontiguousarray(albedo[..., :3])
        self._tex_uv = np.stack([rig.uvs[:, 0], 1.0 - rig.uvs[:, 1]], 1).astype(np.float32)
        if device is None and "EGL_DEVICE_ID" not in os.environ:
            device = egl_device_index()
        self.device = device  # EGL device index (pyrender's EGL_DEVICE_ID); None: pyrender's default
        self._renderer: pyrender.OffscreenRenderer | None = None
        self._scene: pyrender.Scene | None = None

    # ---- set-up (lazy: no GL context until the first render) ------------------------------------
    def _build(self) -> None:
        rig = self.rig
        v0 = rig.deform(rig.defaults())
        tex = _FloatTexture(self._albedo)
        mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=(1.0, 1.0, 1.0, 1.0), metallicFactor=0.0,
                                                 roughnessFactor=1.0, baseColorTexture=tex, doubleSided=False)
        self._prim = pyrender.Primitive(positions=v0.astype(np.float32),
                                        normals=rig.vertex_normals(v0).astype(np.float32),
                                        texcoord_0=self._tex_uv, indices=rig.faces, material=mat)
        self._scene = pyrender.Scene(bg_color=(0.0, 0.0, 0.0, 0.0), ambient_light=(0.0, 0.0, 0.0))
        self._scene.add(pyrender.Mesh([self._prim]))
        self._cam = pyrender.IntrinsicsCamera(1000.0, 1000.0, self.width / 2, self.height / 2, znear=0.01, zfar=100.0)
        self._cam_node = self._scene.add(self._cam, pose=np.eye(4))
        self._light = pyrender.DirectionalLight(color=np.ones(3), intensity=1.0)
        self._light_node = self._scene.add(self._light, pose=np.eye(4))
        self._fill = pyrender.DirectionalLight(color=np.ones(3), intensity=0.0)
        self._fill_node = self._scene.add(self._fill, pose=np.eye(4))
        saved = os.environ.get("EGL_DEVICE_ID")
        if self.device is not None:
            os.environ["EGL_DEVICE_ID"] = str(self.device)
        try:
            self._renderer = pyrender.OffscreenRenderer(self.width, self.height)
        except Exception as exc:
            raise RuntimeError(
                f"pyrender could not create a headless EGL context (PYOPENGL_PLATFORM="
                f"{os.environ.get('PYOPENGL_PLATFORM')}, EGL_DEVICE_ID={os.environ.get('EGL_DEVICE_ID', '0')}): "
                f"{type(exc).__name__}: {exc}. A bare Linux machine needs Mesa's EGL (libegl1, libgl1-mesa-dri)"
            ) from exc
        finally:
            if self.device is not None:
                if saved is None:
                    os.environ.pop("EGL_DEVICE_ID", None)
                else:
                    os.environ["EGL_DEVICE_ID"] = saved
        inner = self._renderer._renderer
        inner.__class__ = _FloatRenderer
        inner._msaa = self.msaa
        _no_srgb_decode(inner)
        self._vbo_data = np.empty((len(v0), 8), np.float32)  # pyrender's layout: position, normal, uv
        self._vbo_data[:, 6:] = self._tex_uv
        self._vbo_checked = False

    def close(self) -> None:
        """Release this renderer's GL objects and context; a later render builds them again.

        Unlike pyrender's OffscreenRenderer.delete this never calls eglTerminate: the EGL display of a
        device is shared by every context on it in the process (moderngl's too), and terminating it
        would destroy them all.
        """
        r, self._renderer = self._renderer, None
        if r is None:
            return
        from OpenGL import EGL

        platform, inner = r._platform, r._renderer
        # pyrender's finalizers would call eglTerminate (platform) and delete GL names in whatever context
        # is current then (renderer): disarm them first
        r._platform = r._renderer = None
        with _KeepCurrentContext():
            try:
                platform.make_current()
                inner.delete()
            finally:
                inner._deleted = True
                if platform._egl_context is not None:
                    EGL.eglMakeCurrent(platform._egl_display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE,
                                       EGL.EGL_NO_CONTEXT)
                    EGL.eglDestroyContext(platform._egl_display, platform._egl_context)
                platform._egl_context = None
                platform._egl_display = None
        self._scene = None

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:
            pass

    # ---- rendering ------------------------------------------------------------------------------
    def render(self, theta: np.ndarray, camera: Camera, light: Light | None = None, flat: bool = False,
               noise: float = 0.0, rng: np.random.Generator | None = None,
               return_mask: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """The plate (H, W, 3) float32 linear; with return_mask also the face coverage (H, W) in [0, 1].

        A camera with a lens distortion gets a distorted plate: a pinhole render `supersample` times finer
        resampled through the lens (synth/lens.py). An all-zero distortion takes the same path (the same
        supersampling and filter with an identity lens: the baseline a distorted plate compares with)."""
        if (camera.width, camera.height) != (self.width, self.height):
            raise ValueError(f"camera is {camera.width}x{camera.height}, the renderer {self.width}x{self.height}")
        light = light or Light()
        verts = self.rig.deform(np.asarray(theta, dtype=np.float64))
        normals = self.rig.vertex_normals(verts)
        if camera.distortion is None:
            img, alpha = self._render_pinhole(verts, normals, camera, light, flat)
        else:
            from primitex.synth import lens

            source = lens.source_camera(camera, self.supersample)
            key = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, camera.distortion)
            if self._warp is None or self._warp[0] != key:  # the sample positions depend on the intrinsics only
                self._warp = (key, lens.sample_positions(camera, source, self.supersample))
            img, alpha = self._render_pinhole(verts, normals, source, light, flat)
            both = lens.warp_to_distorted(np.concatenate([img, alpha[..., None]], axis=2), camera, source,
                                          self.supersample, self._warp[1])
            # the cubic warp overshoots a little at the silhouette: keep light and coverage in range
            img = np.ascontiguousarray(np.maximum(both[..., :3], 0.0))
            alpha = np.ascontiguousarray(np.clip(both[..., 3], 0.0, 1.0))
        if noise > 0:
            rng = rng if rng is not None else np.random.default_rng()
            img += rng.standard_normal(img.shape, np.float32) * np.float32(noise)
        self.last_coverage = alpha
        if return_mask:
            return img, self.last_coverage
        return img

    def _render_pinhole(self, verts: np.ndarray, normals: np.ndarray, camera: Camera, light: Light, flat: bool
                        ) -> tuple[np.ndarray, np.ndarray]:
        """pyrender's image (H, W, 3) linear with the background, and the coverage (H, W), of a pinhole camera
        of any resolution."""
        with _KeepCurrentContext():
            if self._renderer is None:
                self._build()
            assert self._renderer is not None and self._scene is not None
            self._renderer.viewport_width, self._renderer.viewport_height = camera.width, camera.height
            self._renderer._platform.make_current()  # the vertex upload below needs pyrender's context
            self._set_geometry(verts, normals)
            self._set_camera(camera, verts)
            self._set_light(light)
            flags = pyrender.RenderFlags.RGBA
            if flat:
                flags |= pyrender.RenderFlags.FLAT
            elif self.shadows:
                flags |= pyrender.RenderFlags.SHADOWS_DIRECTIONAL
            rgba, _ = self._renderer.render(self._scene, flags=flags)
        rgba = rgba[::-1]  # OpenGL rows are bottom-up; the plate's row 0 is the top
        alpha = np.clip(rgba[..., 3:4], 0.0, 1.0)
        img = np.ascontiguousarray(rgba[..., :3])
        if not flat:  # undo pyrender's output gamma (applied per sample before the MSAA resolve: un-premultiply)
            rows, cols = np.flatnonzero(alpha.any(axis=(1, 2))), np.flatnonzero(alpha.any(axis=(0, 2)))
            if rows.size:
                box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
                sub, a = img[box], alpha[box]
                sub /= np.maximum(a, 1e-12)
                np.clip(sub, 0.0, None, out=sub)
                np.power(sub, np.float32(2.2), out=sub)
                sub *= a
        img += (1.0 - alpha) * np.float32(self.background)
        return img, np.ascontiguousarray(alpha[..., 0])

    def _set_geometry(self, verts: np.ndarray, normals: np.ndarray) -> None:
        p = self._prim
        p.positions = verts.astype(np.float32)
        p.normals = normals.astype(np.float32)
        if p._vaid is not None and p._buffers:  # already in the GL context: overwrite its vertex buffer
            self._vbo_data[:, :3] = verts
            self._vbo_data[:, 3:6] = normals
            GL.glBindBuffer(GL.GL_ARRAY_BUFFER, p._buffers[0])
            if not self._vbo_checked:  # pyrender interleaves position, normal, uv in its first buffer
                size = int(GL.glGetBufferParameteriv(GL.GL_ARRAY_BUFFER, GL.GL_BUFFER_SIZE))
                if size != self._vbo_data.nbytes:
                    raise RuntimeError(f"pyrender's vertex buffer is {size} bytes, expected {self._vbo_data.nbytes}: "
                                       "this pyrender version lays out vertices differently")
                self._vbo_checked = True
            GL.glBufferSubData(GL.GL_ARRAY_BUFFER, 0, self._vbo_data.nbytes, self._vbo_data)
            GL.glBindBuffer(GL.GL_ARRAY_BUFFER, 0)

    def _set_camera(self, camera: Camera, verts: np.ndarray) -> None:
        self._cam.fx, self._cam.fy, self._cam.cx, self._cam.cy = camera.fx, camera.fy, camera.cx, camera.cy
        _, depth = camera.project(verts)
        front = depth[depth > 0]
        if front.size == 0:
            raise ValueError("the camera sees none of the mesh: every vertex is behind it")
        self._cam.znear = max(float(front.min()) * 0.5, 1e-4)
        self._cam.zfar = float(depth.max()) * 2.0 + 1.0
        self._scene.set_pose(self._cam_node, np.asarray(camera.world_from_camera, dtype=np.float64))

    def _set_light(self, light: Light) -> None:
        self._scene.set_pose(self._light_node, _light_pose(light.direction))
        self._scene.set_pose(self._fill_node, _light_pose(light.fill_direction))
        self._fill.intensity = float(max(light.fill_intensity, 0.0))
        self._light.intensity = float(light.intensity)
        self._light.color = np.asarray(light.color, dtype=np.float64)
        self._scene.ambient_light = np.full(3, float(light.ambient)) * np.asarray(light.color)


def _light_pose(direction: tuple[float, float, float]) -> np.ndarray:
    """The node pose of a directional light travelling along `direction` (pyrender shines down the node's -Z)."""
    d = np.asarray(direction, dtype=np.float64)
    z = -d / np.linalg.norm(d)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = x, np.cross(z, x), z
    return pose


# ---- pyrender adjustments ---------------------------------------------------------------------------
class _FloatTexture(pyrender.Texture):
    """A pyrender texture kept as float32 (RGB32F on the GPU) instead of pyrender's 8-bit conversion."""

    def __init__(self, data: np.ndarray) -> None:
        sampler = pyrender.Sampler(magFilter=GL.GL_LINEAR, minFilter=GL.GL_LINEAR_MIPMAP_LINEAR,
                                   wrapS=GL.GL_CLAMP_TO_EDGE, wrapT=GL.GL_CLAMP_TO_EDGE)
        super().__init__(sampler=sampler, source=None, source_channels="RGB", data_format=GL.GL_FLOAT)
        self._float_source = np.ascontiguousarray(data, dtype=np.float32)
        self.width, self.height = data.shape[1], data.shape[0]

    @property
    def source(self) -> np.ndarray | None:
        return getattr(self, "_float_source", None)

    @source.setter
    def source(self, value: np.ndarray | None) -> None:
        self._float_source = None if value is None else np.ascontiguousarray(value, dtype=np.float32)
        self._is_transparent = False

    def _add_to_context(self) -> None:
        if self._texid is not None:
            raise ValueError("Texture already loaded into OpenGL context")
        data = self._float_source
        h, w = data.shape[:2]
        self._texid = GL.glGenTextures(1)
        GL.glBindTexture(GL.GL_TEXTURE_2D, self._texid)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
        flipped = np.ascontiguousarray(data[::-1])  # OpenGL row 0 is the bottom of the image
        GL.glTexImage2D(GL.GL_TEXTURE_2D, 0, GL.GL_RGB32F, w, h, 0, GL.GL_RGB, GL.GL_FLOAT, flipped)
        GL.glGenerateMipmap(GL.GL_TEXTURE_2D)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR_MIPMAP_LINEAR)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_WRAP_S, GL.GL_CLAMP_TO_EDGE)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_WRAP_T, GL.GL_CLAMP_TO_EDGE)
        GL.glBindTexture(GL.GL_TEXTURE_2D, 0)


class _FloatRenderer(_PyRenderer):
    """pyrender's renderer with an RGBA32F main framebuffer read back as float32 (set on one instance)."""

    _msaa = True
    _deleted = False

    def delete(self) -> None:
        if not self._deleted:  # once only, from PlateRenderer.close with this renderer's context current
            self._deleted = True
            super().delete()

    def _configure_main_framebuffer(self) -> None:
        if self._main_fb is not None and (self.viewport_width, self.viewport_height) != self._main_fb_dims:
            self._delete_main_framebuffer()
        if self._main_fb is not None:
            return
        w, h = self.viewport_width, self.viewport_height
        samples = 4 if self._msaa else 0
        self._main_cb, self._main_db = GL.glGenRenderbuffers(2)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._main_cb)
        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_RGBA32F, w, h)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._main_db)
        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT24, w, h)
        self._main_fb = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb)
        GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, self._main_cb)
        GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, self._main_db)
        self._main_cb_ms, self._main_db_ms = GL.glGenRenderbuffers(2)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._main_cb_ms)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, GL.GL_RGBA32F, w, h)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._main_db_ms)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, GL.GL_DEPTH_COMPONENT24, w, h)
        self._main_fb_ms = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb_ms)
        GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER,
                                     self._main_cb_ms)
        GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER,
                                     self._main_db_ms)
        self._main_fb_dims = (w, h)

    def _read_main_framebuffer(self, scene: pyrender.Scene, flags: int) -> tuple[np.ndarray, None]:
        w, h = self._main_fb_dims
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb_ms)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self._main_fb)
        GL.glBlitFramebuffer(0, 0, w, h, 0, 0, w, h, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._main_fb)
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        color = np.empty((h, w, 4), np.float32)
        GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_FLOAT, color)
        return color, None  # rows bottom-up; depth is not read (PlateRenderer does not use it)


def _no_srgb_decode(renderer: _PyRenderer) -> None:
    """Make pyrender's lit shader take the (linear) base colour texture as it is, without sRGB decoding."""
    cache = renderer._program_cache
    original = cache.get_program

    def get_program(vertex_shader: str, fragment_shader: str, geometry_shader: str | None = None,
                    defines: dict[str, Any] | None = None) -> Any:
        if fragment_shader == "mesh.frag":
            defines = dict(defines or {}, SRGB_CORRECTED=1)
        return original(vertex_shader=vertex_shader, fragment_shader=fragment_shader,
                        geometry_shader=geometry_shader, defines=defines)

    cache.get_program = get_program


class _KeepCurrentContext:
    """Restores the EGL context (display, surfaces, context) that was current on entry."""

    def __enter__(self) -> _KeepCurrentContext:
        self._saved = None
        try:
            from OpenGL import EGL

            self._egl = EGL
            self._saved = (EGL.eglGetCurrentDisplay(), EGL.eglGetCurrentSurface(EGL.EGL_DRAW),
                           EGL.eglGetCurrentSurface(EGL.EGL_READ), EGL.eglGetCurrentContext())
        except Exception:  # no EGL (another PYOPENGL_PLATFORM): nothing to restore
            self._saved = None
        return self

    def __exit__(self, *exc: object) -> None:
        if self._saved is None:
            return
        egl = self._egl
        dpy, draw, read, ctx = self._saved
        try:
            if _address(ctx) and _address(dpy):
                egl.eglMakeCurrent(dpy, draw, read, ctx)
            else:  # nothing was current: leave nothing current
                cur = egl.eglGetCurrentDisplay()
                if _address(cur):
                    egl.eglMakeCurrent(cur, egl.EGL_NO_SURFACE, egl.EGL_NO_SURFACE, egl.EGL_NO_CONTEXT)
        except Exception:
            pass


def _address(handle: Any) -> int | None:
    """The address an EGL handle holds (None for NULL)."""
    import ctypes

    return ctypes.cast(handle, ctypes.c_void_p).value if handle is not None else None
