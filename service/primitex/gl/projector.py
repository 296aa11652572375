"""The Primitex projector: project a plate into the rig's texture space on the GPU.

Two passes per texture (DESIGN.md, "Primitex"): the deformed mesh's linear camera depth at plate
resolution (the shadow map), then every triangle drawn at its UVs, each texel projecting its surface
point into the plate, sampling it through mipmaps and checking frame, facing and shadow map.
Output is float32 RGBA (alpha = validity) in the glTF UV layout: row 0 of the array is v = 0.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import moderngl
import numpy as np

from .. import sizes
from ..camera import Camera, CameraError
from ..errors import PrimitexError
from ..plates import all_finite
from ..rig.model import Rig
from . import pose
from .context import activate, get_context, software_renderer, unbind_framebuffer
from .programs import compute, mark_uniforms, program, uniforms_hold

MIN_SIZE, MAX_SIZE = sizes.MIN_SIZE, sizes.MAX_SIZE
FAR_AWAY = 1.0e30
# the shadow pass's depth range: the mesh's nearest depth x NEAR_FRACTION (at least MIN_NEAR metres) to its
# farthest x FAR_FACTOR + FAR_PAD: generous on both sides, so no texel of the mesh is ever clipped
NEAR_FRACTION, MIN_NEAR, FAR_FACTOR, FAR_PAD = 0.5, 1e-4, 2.0, 1e-3
LENS_NO_FOLD = 1.0e30  # lens_fold_r2 for a distortion that never turns back (GLSL has no inf literal)
MIN_PLATE_SCALE = 1e-6  # an all-black plate still gets a positive scale for its 8-bit encoding
_owners = itertools.count(1)  # tokens naming whose uniforms a shared program holds


GL_SRGB8_ALPHA8 = 0x8C43
# plate_format -> (components, moderngl dtype, GL internal format or None)
PLATE_FORMATS: dict[str, tuple[int, str, int | None]] = {
    "srgb8": (4, "f1", GL_SRGB8_ALPHA8), "f16": (3, "f2", None), "f32": (3, "f4", None)}


def write_lens(p: moderngl.Program | moderngl.ComputeShader, cam: Camera) -> None:
    """The lens.glsl uniforms of `p` for `cam`: its distortion, or lens_on false (the pinhole expressions)."""
    lens = cam.lens
    p["lens_on"].value = lens is not None
    coefficients = lens.coefficients if lens is not None else (0.0,) * 5
    for name, v in zip(("lens_k1", "lens_k2", "lens_p1", "lens_p2", "lens_k3"), coefficients, strict=True):
        p[name].value = float(v)
    fold = lens.fold_r2 if lens is not None else np.inf
    p["lens_fold_r2"].value = float(min(fold, LENS_NO_FOLD))


def _srgb_lut() -> np.ndarray:
    x = np.arange(65536, dtype=np.float64) / 65535.0
    enc = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(enc * 255.0).astype(np.uint8)


_SRGB_LUT = _srgb_lut()


def _encode_plate(rgb: np.ndarray, fmt: str) -> tuple[bytes, float]:
    """Plate bytes for the texture and the scale the shader multiplies samples by."""
    if fmt == "f32":
        return np.ascontiguousarray(rgb, dtype=np.float32).tobytes(), 1.0
    if fmt == "f16":
        return np.ascontiguousarray(rgb, dtype=np.float16).tobytes(), 1.0
    scale = float(max(rgb.max(), MIN_PLATE_SCALE))
    idx = np.clip(rgb * (65535.0 / scale), 0, 65535).astype(np.uint16)
    out = np.full(rgb.shape[:2] + (4,), 255, dtype=np.uint8)
    out[:, :, :3] = _SRGB_LUT[idx]
    return out.tobytes(), scale


class ProjectorError(PrimitexError, ValueError):
    """Bad input to the projector (size, plate shape, camera); the message says which."""


@dataclass(frozen=True)
class ProjectorSettings:
    """Visibility tolerances of the UV pass."""

    min_cos: float = 0.05  # texels whose face is this close to edge-on are invalid
    bias_const: float = 1.5  # shadow-map bias, in pixel widths at the texel's depth
    bias_slope: float = 1.0  # extra bias per unit tan(view angle)
    edge_margin: float = 1.0  # texels projecting within this many pixels of the frame edge are invalid
    # guard band (pixels) around silhouettes and occluder edges: texels there see mixed pixels (0 = off)
    edge_guard: float = 1.5
    # half step of the plate-gradient central differences, in texels of the sampled mip level: small
    # enough to follow the filtered plate the solver actually sees (a wide step underestimates it)
    grad_step: float = 0.15
    # How the plate is stored on the GPU: "srgb8" (8-bit sRGB-encoded, scaled to the plate's maximum and
    # decoded to linear by the sampler before filtering: llvmpipe filters 8-bit textures ~3x faster than
    # float ones), "f16" or "f32" (exact).
    plate_format: str = "f32"
    # How the shadow map is made: "raster" (the graphics pipeline: a depth-tested draw), "compute"
    # (shadow_raster.comp: a thread per triangle and an atomic minimum per pixel; datacenter GPUs run
    # little of the graphics pipeline) or "auto" (compute on a hardware GPU, raster on Mesa's software
    # rasteriser, where it is faster: docs/performance.md)
    shadow_pass: str = "auto"

    def __post_init__(self) -> None:
        if self.shadow_pass not in SHADOW_PASSES:
            raise ValueError(f"shadow_pass must be one of {', '.join(SHADOW_PASSES)}, got {self.shadow_pass!r}")


SHADOW_PASSES = ("auto", "raster", "compute")


@dataclass
class JacobianTexture:
    """What the solver needs from one UV pass: colours, validity, plate gradients, the UV raster."""

    rgba: np.ndarray  # (T, T, 4) colour + validity
    grad: np.ndarray  # (T, T, 3, 3) dI_c/dX (channel c, world axis) at each texel
    raster: np.ndarray  # (T, T, 4): triangle id, b1, b2, covered (b0 = 1 - b1 - b2)


@dataclass
class TexelSet:
    """A list of texels of one pyramid level (their fixed triangle + barycentrics), resident on the GPU.

    `index` gives each texel's flat position in the T x T texture (row-major, row 0 = v 0).
    """

    size: int
    index: np.ndarray  # (N,) int64 flat texel index
    tri: np.ndarray  # (N,) int32 triangle id
    bary: np.ndarray  # (N, 3) float32 barycentrics
    buffer: moderngl.Buffer
    out: moderngl.Buffer
    host: np.ndarray  # (N, 16) float32 readback target
    token: int = field(default_factory=lambda: next(_owners))  # names this set's uniforms in shared programs

    @property
    def n(self) -> int:
        return len(self.index)

    def release(self) -> None:
        self.buffer.release()
        self.out.release()


SAMPLE_FIELDS = 16  # per texel: rgb, valid, dI/dX for r, g, b (3 x 3), pixel x, y, depth


def check_size(size: int) -> int:
    """Validate a texture size (primitex.sizes has the rule): a power of two in 64..4096, else ProjectorError."""
    try:
        return sizes.check_size(size)
    except sizes.SizeError as exc:
        raise ProjectorError(str(exc)) from None


class _Level:
    """GPU targets and host buffers for one texture size."""

    def __init__(self, ctx: moderngl.Context, size: int):
        self.size = size
        self.textures = [ctx.texture((size, size), 4, dtype="f4") for _ in range(5)]
        for t in self.textures:
            t.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.fbo_color = ctx.framebuffer(color_attachments=[self.textures[0]])
        self.fbo_jacobian = ctx.framebuffer(color_attachments=self.textures)
        self._host: list[np.ndarray | None] = [None] * 5  # read-back buffers, allocated on first use
        self.cleared: set[bool] = set()

    def host(self, i: int) -> np.ndarray:
        buf = self._host[i]
        if buf is None:
            buf = self._host[i] = np.empty((self.size, self.size, 4), dtype=np.float32)
        return buf

    def release(self) -> None:
        for o in [self.fbo_color, self.fbo_jacobian, *self.textures]:
            o.release()


class Projector:
    """Projects plates into a rig's UV space. Holds the mesh, plate and shadow map on the GPU.

    Use: ``set_plate(image, camera)`` once per frame, ``update(theta)`` per candidate deformation,
    then ``render(size)`` for each texture size. Arrays returned by ``render`` are this projector's
    preallocated buffers, overwritten by the next render of the same size; copy to keep them.
    """

    def __init__(self, rig: Rig, ctx: moderngl.Context | None = None, settings: ProjectorSettings | None = None):
        self.rig = rig
        self.ctx = ctx or get_context()
        self._settings = settings or ProjectorSettings()
        self._camera: Camera | None = None
        # what the view uniforms (camera, plate scale, settings) were written for: programs skip rewriting them
        self._view_key = (next(_owners), 0)
        self._levels: dict[int, _Level] = {}
        self._plate: moderngl.Texture | None = None
        self._plate_fmt = ""
        self._plate_scale = 1.0
        self._shadow: tuple[moderngl.Texture, moderngl.Renderbuffer, moderngl.Framebuffer] | None = None
        self._nearest: moderngl.Texture | None = None  # the compute shadow pass's depth bits (R32UI)
        self._vertices: np.ndarray | None = rig.vertices.copy()
        self._gpu_theta: np.ndarray | None = None  # set when the mesh was last deformed on the GPU
        self._deform: tuple | None = None  # rest positions, deltas, weights buffers and deform.comp
        self._bound: tuple[np.ndarray, float, np.ndarray] = (np.zeros(3), 0.0, np.zeros(0))
        activate(self.ctx)
        self._depth_prog = program(self.ctx, "depth.vert", "depth.frag")
        self._uv_prog = program(self.ctx, "uvspace.vert", "uvspace.frag")
        self._texel_prog = compute(self.ctx, "texels.comp")
        self._pos = self.ctx.buffer(reserve=rig.vertices.size * 4, dynamic=True)
        self.pose = self.ctx.buffer(reserve=4 * pose.n_floats(len(rig.target_names)))  # pose.glsl
        self._uvs = self.ctx.buffer(rig.uvs.astype(np.float32).tobytes())
        # the tracked triangles, then those drawn for visibility only (rig.occluders): the UV pass draws the first
        # ones, the shadow pass all, so triangle ids of texels are the tracked triangles' own
        self._idx = self.ctx.buffer(np.concatenate([rig.faces, rig.occluders]).astype(np.uint32).tobytes())
        self._vao_depth = self.ctx.vertex_array(self._depth_prog, [])
        self._vao_uv = self.ctx.vertex_array(self._uv_prog, [])
        self._n_vertices = 3 * len(rig.faces)
        self._n_shadow_vertices = 3 * (len(rig.faces) + len(rig.occluders))
        self._dirty_shadow = True
        self._uploaded = False
        self._rasters: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    # ---- inputs ---------------------------------------------------------------------------------
    @property
    def settings(self) -> ProjectorSettings:
        return self._settings

    @settings.setter
    def settings(self, value: ProjectorSettings) -> None:
        self._settings = value
        self._view_changed()

    @property
    def camera(self) -> Camera | None:
        return self._camera

    @camera.setter
    def camera(self, value: Camera | None) -> None:
        self._camera = value
        self._view_changed()

    def _view_changed(self) -> None:
        self._view_key = (self._view_key[0], self._view_key[1] + 1)

    def set_camera(self, camera: Camera) -> None:
        """Use `camera` for the following renders (its resolution must match the plate's)."""
        if self._plate is not None and self._plate.size != camera.resolution:
            raise ProjectorError(f"camera resolution {camera.resolution} differs from the plate's {self._plate.size}")
        self.camera = camera
        self._dirty_shadow = True
        activate(self.ctx)
        if self._shadow is None or self._shadow[0].size != camera.resolution:
            if self._shadow is not None:
                unbind_framebuffer(self.ctx)
                for o in self._shadow[::-1]:
                    o.release()
            tex = self.ctx.texture(camera.resolution, 1, dtype="f4")
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            rb = self.ctx.depth_renderbuffer(camera.resolution)
            self._shadow = (tex, rb, self.ctx.framebuffer(color_attachments=[tex], depth_attachment=rb))
            if self._nearest is not None:
                self._nearest.release()
                self._nearest = None

    def set_plate(self, image: np.ndarray, camera: Camera | None = None) -> None:
        """Upload a plate (H, W, 3|4 float; row 0 = top) and build its mipmaps; optionally set the camera."""
        img = np.asarray(image)
        if img.ndim == 2:
            img = img[:, :, None].repeat(3, axis=2)
        if img.ndim != 3 or img.shape[2] not in (3, 4):
            raise ProjectorError(f"a plate is an (H, W, 3) image, got shape {img.shape}")
        h, w = img.shape[:2]
        cam = camera or self.camera
        if cam is not None and cam.resolution != (w, h):
            raise ProjectorError(f"plate is {w}x{h} but the camera file says {cam.width}x{cam.height}")
        fmt = self.settings.plate_format
        if fmt not in PLATE_FORMATS:
            raise ProjectorError(f"plate_format must be one of {sorted(PLATE_FORMATS)}, got {fmt!r}")
        if not all_finite(img[:, :, :3]):
            raise ProjectorError("the plate holds NaN or infinite values")
        data, self._plate_scale = _encode_plate(img[:, :, :3], fmt)
        self._view_changed()
        activate(self.ctx)
        comps, dtype, internal = PLATE_FORMATS[fmt]
        if self._plate is None or self._plate.size != (w, h) or self._plate_fmt != fmt:
            if self._plate is not None and self._plate_fmt != "external":
                self._plate.release()
            self._plate = self.ctx.texture((w, h), comps, dtype=dtype, internal_format=internal)
            self._plate.repeat_x = self._plate.repeat_y = False
            self._plate_fmt = fmt
        self._plate.write(data)
        self._plate.build_mipmaps()
        self._plate.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        if camera is not None:
            self.set_camera(camera)

    def shadow_texture(self) -> moderngl.Texture:
        """The shadow map (linear depth, FAR_AWAY where no surface) for the current mesh and camera, on the GPU."""
        self._prepare(need_plate=False)
        assert self._shadow is not None
        return self._shadow[0]

    def use_plate_texture(self, texture: moderngl.Texture) -> None:
        """Sample `texture` (float RGB(A), linear, mipmapped, the camera's resolution) as the plate from now on:
        a plate made on the GPU (gl/highpass.py). The projector does not own it."""
        if self.camera is not None and texture.size != self.camera.resolution:
            raise ProjectorError(f"plate texture is {texture.size}, the camera {self.camera.resolution}")
        if self._plate is not None and self._plate_fmt != "external":
            self._plate.release()
        self._plate, self._plate_fmt, self._plate_scale = texture, "external", 1.0
        self._view_changed()

    def update(self, theta: np.ndarray | None = None, vertices: np.ndarray | None = None) -> None:
        """Deform the mesh (rig controls or explicit vertices) and upload it."""
        if vertices is None:
            vertices = self.rig.deform(self.rig.defaults() if theta is None else np.asarray(theta))
        v = np.asarray(vertices)
        if v.shape != self.rig.vertices.shape:
            raise ProjectorError(f"vertices must be {self.rig.vertices.shape}, got {v.shape}")
        self._vertices, self._gpu_theta = v, None
        activate(self.ctx)
        self._pos.write(np.ascontiguousarray(v, dtype=np.float32).tobytes())
        self._dirty_shadow = True
        self._uploaded = True

    def update_on_gpu(self, theta: np.ndarray) -> None:
        """Deform the mesh on the GPU (deform.comp): only the target weights and the rigid motion go up.

        The solver's GPU path calls this every step. `vertices` is then computed on the CPU only if asked
        for; the shadow map's depth range comes from a bound of the mesh instead.
        """
        theta = np.asarray(theta, dtype=np.float64)
        activate(self.ctx)
        if self._deform is None:
            rig = self.rig
            deltas = np.ascontiguousarray(rig.deltas, dtype=np.float32)
            self._deform = (self.ctx.buffer(np.ascontiguousarray(rig.vertices, dtype=np.float32).tobytes()),
                            self.ctx.buffer(deltas.tobytes() if deltas.size else b"\0" * 16),
                            compute(self.ctx, "deform.comp"))
            centre = 0.5 * (rig.vertices.min(0) + rig.vertices.max(0))
            reach = np.linalg.norm(deltas, axis=2).max(axis=1) if deltas.size else np.zeros(0)
            self._bound = (centre, float(np.linalg.norm(rig.vertices - centre, axis=1).max()), reach)
        w = self.rig.target_weights(theta).astype(np.float32)
        if w.size:
            self.pose.write(w.tobytes(), offset=4 * pose.WEIGHTS)
        r, t = self.rig.rigid_transform(theta)
        self.pose.write(pose.motion(r, t, self.rig.pivot), offset=4 * pose.ROT)
        self._bind_mesh()
        self.deform_pass()
        self._vertices, self._gpu_theta = None, theta.copy()
        self._dirty_shadow = True
        self._uploaded = True

    def deform_pass(self, indirect: moderngl.Buffer | None = None, offset: int = 0) -> None:
        """deform.comp over the mesh with the pose buffer as it stands (bound by update_on_gpu; lm.comp's loop
        runs it `indirect`, with the workgroup count it writes)."""
        assert self._deform is not None
        prog = self._deform[2]
        if not uniforms_hold(prog, "rig", self._view_key[0]):
            prog["n_vertices"].value = len(self.rig.vertices)
            prog["n_targets"].value = len(self.rig.target_names)
            if "pivot" in prog:
                prog["pivot"].value = tuple(float(x) for x in self.rig.pivot)
            mark_uniforms(prog, "rig", self._view_key[0])
        rest, deltas = self._deform[:2]
        rest.bind_to_storage_buffer(9)
        deltas.bind_to_storage_buffer(10)
        if indirect is None:
            prog.run(group_x=self.deform_groups)
        else:
            prog.run_indirect(indirect, offset)
        self.ctx.memory_barrier()

    @property
    def deform_groups(self) -> int:
        """deform.comp's workgroups for this rig."""
        return -(-len(self.rig.vertices) // 64)

    @property
    def vertices(self) -> np.ndarray:
        """The current deformed vertices (V, 3) (computed on the CPU after a GPU deformation)."""
        if self._vertices is None:
            assert self._gpu_theta is not None
            self._vertices = self.rig.deform(self._gpu_theta)
        return self._vertices

    # ---- passes ---------------------------------------------------------------------------------
    def _bind_mesh(self) -> None:
        self._pos.bind_to_storage_buffer(0)
        self._uvs.bind_to_storage_buffer(1)
        self._idx.bind_to_storage_buffer(2)
        self.pose.bind_to_storage_buffer(12)

    def _depth_range(self, cam: Camera) -> tuple[float, float]:
        if self._vertices is None and self._gpu_theta is not None:
            return self._bounded_depth_range(cam, self._gpu_theta)
        _, d = cam.project(self.vertices)
        front = d[d > 0]
        if front.size == 0:
            raise CameraError("the camera sees none of the mesh: every vertex is behind the camera")
        return max(float(front.min()) * NEAR_FRACTION, MIN_NEAR), float(front.max()) * FAR_FACTOR + FAR_PAD

    def _bounded_depth_range(self, cam: Camera, theta: np.ndarray) -> tuple[float, float]:
        """Near and far planes from a sphere around the mesh (rest bound plus the largest target motions)."""
        centre, radius, reach = self._bound
        w = np.abs(self.rig.target_weights(theta))
        radius += float(w @ reach) if reach.size else 0.0
        r, t = self.rig.rigid_transform(theta)
        c = r @ (centre - self.rig.pivot) + self.rig.pivot + t
        _, d = cam.project(c[None])
        if d[0] + radius <= 0:
            raise CameraError("the camera sees none of the mesh: every vertex is behind the camera")
        return (max((float(d[0]) - radius) * NEAR_FRACTION, MIN_NEAR),
                (float(d[0]) + radius) * FAR_FACTOR + FAR_PAD)

    def _shadow_pass(self) -> None:
        cam = self.camera
        assert cam is not None and self._shadow is not None
        if self.shadow_on_compute:
            self.compute_shadow_pass()
            return
        near, far = self._depth_range(cam)
        self.pose.write(self.shadow_clip(near, far), offset=4 * pose.CLIP)
        self.raster_shadow_pass()

    def shadow_clip(self, near: float, far: float) -> bytes:
        """The shadow pass's clip_from_world (column-major float32) for the current camera and depth range."""
        cam = self.camera
        assert cam is not None
        return (cam.gl_projection(near, far) @ cam.camera_from_world).T.astype("f4").tobytes()

    def raster_shadow_pass(self, indirect: moderngl.Buffer | None = None, offset: int = 0) -> None:
        """Render the shadow map through the graphics pipeline with the pose buffer's clip matrix as it stands
        (lm.comp's loop draws it `indirect`, with the vertex count it writes)."""
        cam = self.camera
        assert cam is not None and self._shadow is not None
        p = self._depth_prog
        if not uniforms_hold(p, "view", self._view_key):
            p["camera_from_world"].write(cam.camera_from_world.T.astype("f4").tobytes())
            p["intrinsics"].value = (cam.fx, cam.fy, cam.cx, cam.cy)
            p["plate_size"].value = (float(cam.width), float(cam.height))
            write_lens(p, cam)
            mark_uniforms(p, "view", self._view_key)
        fbo = self._shadow[2]
        fbo.use()
        fbo.clear(FAR_AWAY, FAR_AWAY, FAR_AWAY, FAR_AWAY, depth=1.0)
        self.ctx.enable_only(moderngl.DEPTH_TEST)
        if indirect is None:
            self._vao_depth.render(moderngl.TRIANGLES, vertices=self._n_shadow_vertices)
        else:
            self._vao_depth.render_indirect(indirect, moderngl.TRIANGLES, count=1, first=offset // 20)
        self._dirty_shadow = False

    @property
    def shadow_on_compute(self) -> bool:
        """Whether the shadow map is rasterised by compute shaders (the settings' shadow_pass, resolved)."""
        mode = self.settings.shadow_pass
        if mode == "auto":
            return not software_renderer(self.ctx)
        return mode == "compute"

    def compute_shadow_pass(self, indirect: moderngl.Buffer | None = None, raster_offset: int = 0,
                            resolve_offset: int = 0) -> None:
        """The shadow map by shadow_raster.comp and shadow_resolve.comp from the positions as they stand (lm.comp's
        loop runs them `indirect`). It needs no depth range: depths are kept as floats."""
        cam = self.camera
        assert cam is not None and self._shadow is not None
        w, h = cam.resolution
        if self._nearest is None:
            self._nearest = self.ctx.texture((w, h), 1, dtype="u4")
            self._nearest.write(np.full((h, w), 0xFFFFFFFF, dtype=np.uint32))
        raster, resolve = compute(self.ctx, "shadow_raster.comp"), compute(self.ctx, "shadow_resolve.comp")
        if not uniforms_hold(raster, "view", self._view_key):
            raster["n_triangles"].value = len(self.rig.faces) + len(self.rig.occluders)
            raster["camera_from_world"].write(cam.camera_from_world.T.astype("f4").tobytes())
            raster["intrinsics"].value = (cam.fx, cam.fy, cam.cx, cam.cy)
            raster["plate_size"].value = (w, h)
            raster["near"].value = MIN_NEAR
            write_lens(raster, cam)
            mark_uniforms(raster, "view", self._view_key)
        if not uniforms_hold(resolve, "view", self._view_key):
            resolve["plate_size"].value = (w, h)
            resolve["far_away"].value = FAR_AWAY
            mark_uniforms(resolve, "view", self._view_key)
        self._bind_mesh()
        self._nearest.bind_to_image(0, read=True, write=True)
        self._shadow[0].bind_to_image(1, read=False, write=True)
        self.ctx.memory_barrier()
        if indirect is None:
            raster.run(group_x=self.raster_groups)
        else:
            raster.run_indirect(indirect, raster_offset)
        self.ctx.memory_barrier()
        if indirect is None:
            resolve.run(*self.resolve_groups)
        else:
            resolve.run_indirect(indirect, resolve_offset)
        self.ctx.memory_barrier()
        self._dirty_shadow = False

    def loop_calls(self, indirect: moderngl.Buffer, deform_offset: int, draw_offset: int, raster_offset: int,
                   resolve_offset: int, texels: TexelSet, texels_offset: int) -> list[Callable[[], None]]:
        """The bare dispatches of one solver step's deform, shadow and texel passes, `indirect`, for a loop
        that has just run each of them in full (deform_pass, the shadow pass, texel_pass): bindings, uniforms
        and the framebuffer are left as those made them, so a step needs only these calls."""
        barrier = self.ctx.memory_barrier
        assert self._deform is not None and self._shadow is not None
        deform = self._deform[2]
        calls: list[Callable[[], None]] = [partial(deform.run_indirect, indirect, deform_offset), barrier]
        if self.shadow_on_compute:
            raster, resolve = compute(self.ctx, "shadow_raster.comp"), compute(self.ctx, "shadow_resolve.comp")
            calls += [partial(raster.run_indirect, indirect, raster_offset), barrier,
                      partial(resolve.run_indirect, indirect, resolve_offset), barrier]
        else:
            fbo = self._shadow[2]
            calls += [partial(fbo.clear, FAR_AWAY, FAR_AWAY, FAR_AWAY, FAR_AWAY, depth=1.0),
                      partial(self._vao_depth.render_indirect, indirect, moderngl.TRIANGLES, 1, draw_offset // 20),
                      barrier]
        calls += [partial(self._texel_prog.run_indirect, indirect, texels_offset), barrier]
        return calls

    @property
    def raster_groups(self) -> int:
        """shadow_raster.comp's workgroups (a thread per triangle)."""
        return -(-(len(self.rig.faces) + len(self.rig.occluders)) // 64)

    @property
    def resolve_groups(self) -> tuple[int, int]:
        """shadow_resolve.comp's workgroups (16 x 16 pixels each)."""
        assert self.camera is not None
        w, h = self.camera.resolution
        return -(-w // 16), -(-h // 16)

    def _level(self, size: int) -> _Level:
        size = check_size(size)
        if size not in self._levels:
            activate(self.ctx)
            self._levels[size] = _Level(self.ctx, size)
        return self._levels[size]

    def _bind_view(self, p: moderngl.Program | moderngl.ComputeShader) -> None:
        """Camera, visibility tolerances, plate and shadow map: the uniforms of visibility.glsl and the plate.

        The uniforms are written only when the view changed since this projector last wrote them to `p`
        (the solver samples many times per view); the textures are bound every time."""
        cam, s = self.camera, self.settings
        assert cam is not None and self._plate is not None and self._shadow is not None
        if not uniforms_hold(p, "view", self._view_key):
            cfw = cam.camera_from_world
            p["camera_from_world"].write(cfw.T.astype("f4").tobytes())
            p["intrinsics"].value = (cam.fx, cam.fy, cam.cx, cam.cy)
            p["plate_size"].value = (float(cam.width), float(cam.height))
            p["camera_pos"].value = tuple(cam.position)
            p["min_cos"].value = s.min_cos
            p["bias_const"].value = s.bias_const
            p["bias_slope"].value = s.bias_slope
            p["edge_margin"].value = s.edge_margin
            p["edge_guard"].value = s.edge_guard
            write_lens(p, cam)
            p["plate_scale"].value = self._plate_scale
            p["plate"].value = 0
            p["shadow_map"].value = 1
            mark_uniforms(p, "view", self._view_key)
        self._plate.use(0)
        self._shadow[0].use(1)

    def _uv_pass(self, level: _Level, jacobian: bool) -> None:
        p = self._uv_prog
        self._bind_view(p)
        p["jacobian_mode"].value = jacobian
        fbo = level.fbo_jacobian if jacobian else level.fbo_color
        fbo.use()
        if jacobian not in level.cleared:
            # UVs never move, so the texels no triangle covers stay as this first clear left them and
            # every covered texel is rewritten by each pass: later passes need no clear.
            fbo.clear(0.0, 0.0, 0.0, 0.0)
            level.cleared.add(jacobian)
        self.ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE | moderngl.BLEND)
        self._vao_uv.render(moderngl.TRIANGLES, vertices=self._n_vertices)

    def _prepare(self, need_plate: bool = True) -> None:
        """Make the context current, bind the mesh, and redo the shadow map if the mesh or camera moved."""
        self._ready(need_plate)
        activate(self.ctx)
        self._bind_mesh()
        if self._dirty_shadow:
            self._shadow_pass()

    def _ready(self, need_plate: bool = True) -> None:
        if self.camera is None or (need_plate and self._plate is None):
            raise ProjectorError("set_plate(image, camera) must come before render()")
        if not self._uploaded:
            self.update()

    def render(self, size: int, jacobian: bool = False) -> np.ndarray | JacobianTexture:
        """The texture at `size` for the current plate and deformation.

        Returns the (T, T, 4) float32 RGBA buffer, or with `jacobian` a JacobianTexture that also holds
        the world-space plate gradients and the UV raster.
        """
        level = self._level(size)
        self._prepare()
        self._uv_pass(level, jacobian)
        n = 5 if jacobian else 1
        for i in range(n):
            level.fbo_jacobian.read_into(level.host(i), components=4, attachment=i, dtype="f4")
        if not jacobian:
            return level.host(0)
        grad = np.stack([level.host(i)[:, :, :3] for i in range(1, 4)], axis=2)
        return JacobianTexture(level.host(0), grad, level.host(4))

    def texture(self, theta: np.ndarray | None, size: int) -> np.ndarray:
        """A copy of the texture at `size` for controls `theta` (None keeps the current deformation)."""
        if theta is not None:
            self.update(theta)
        return np.array(self.render(size), copy=True)

    def pyramid(self, theta: np.ndarray | None = None, sizes: tuple[int, ...] = (256, 512, 1024, 2048)
                ) -> dict[int, np.ndarray]:
        """Textures at every size in one call: one deformation, one shadow pass, one UV pass per size."""
        if theta is not None:
            self.update(theta)
        return {s: np.array(self.render(s), copy=True) for s in sizes}

    # ---- texel lists (the solver's path) ------------------------------------------------------------
    def raster(self, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The fixed UV raster of a level: flat index, triangle id and barycentrics of every covered texel.

        UVs never move, so this is computed once per size (from the UV pass) and cached.
        """
        size = check_size(size)
        if size not in self._rasters:
            stand_in = self._plate is None or self.camera is None
            if stand_in:
                # the raster depends on the UVs alone: any plate and camera will do, and they go again after
                from ..camera import Camera, look_at

                lo, hi = self.rig.vertices.min(0), self.rig.vertices.max(0)
                centre, extent = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) + 1e-6
                eye = centre + np.array([0.0, 0.0, 3.0 * extent])
                self.set_plate(np.zeros((8, 8, 3), np.float32), Camera(8, 8, 8.0, 8.0, 4.0, 4.0, look_at(eye, centre)))
            level = self._level(size)
            self._prepare()
            self._uv_pass(level, True)
            level.fbo_jacobian.read_into(level.host(4), components=4, attachment=4, dtype="f4")
            if stand_in:
                assert self._plate is not None
                self._plate.release()
                self._plate, self._plate_fmt, self.camera = None, "", None
            flat = level.host(4).reshape(-1, 4)
            index = np.flatnonzero(flat[:, 3] > 0.5)
            tri = np.rint(flat[index, 0]).astype(np.int32)
            b12 = flat[index, 1:3].astype(np.float64)
            bary = np.column_stack([1.0 - b12.sum(1), b12]).astype(np.float32)
            self._rasters[size] = (index, tri, bary)
        return self._rasters[size]

    def texel_set(self, size: int, index: np.ndarray | None = None) -> TexelSet:
        """A GPU texel list for `size`: all covered texels, or those whose flat indices are given."""
        all_index, tri, bary = self.raster(size)
        if index is not None:
            pos = np.searchsorted(all_index, index)
            if np.any(pos >= len(all_index)) or np.any(all_index[np.minimum(pos, len(all_index) - 1)] != index):
                raise ProjectorError("texel_set: some requested texels are not covered by any triangle")
            all_index, tri, bary = all_index[pos], tri[pos], bary[pos]
        packed = np.zeros((len(all_index), 4), dtype=np.float32)
        packed[:, 0] = tri.view(np.float32)
        packed[:, 1:3] = bary[:, 1:3]
        activate(self.ctx)
        buf = self.ctx.buffer(packed.tobytes())
        out = self.ctx.buffer(reserve=max(len(all_index), 1) * SAMPLE_FIELDS * 4)
        host = np.empty((len(all_index), SAMPLE_FIELDS), dtype=np.float32)
        return TexelSet(size, all_index.astype(np.int64), tri, bary, buf, out, host)

    def sample(self, texels: TexelSet, gradient: bool = True, read: bool = True) -> np.ndarray:
        """Primitex on a texel list with the current plate and deformation: (N, 16) float32 (SAMPLE_FIELDS).

        The returned array is the TexelSet's own buffer, overwritten by the next sample of that set. With
        `read` False the samples stay on the GPU (in texels.out, for gram.comp) and the host copy is stale.
        """
        self._prepare()
        self.texel_pass(texels, gradient)
        if texels.n and read:
            texels.out.read_into(texels.host)
        return texels.host

    def texel_pass(self, texels: TexelSet, gradient: bool = True, indirect: moderngl.Buffer | None = None,
                   offset: int = 0) -> None:
        """texels.comp over a texel list into texels.out, with the mesh and shadow map as they stand (sample()
        brings them up to date first; lm.comp's loop runs it `indirect`)."""
        s = self.settings
        p = self._texel_prog
        self._bind_view(p)
        key = (texels.token, gradient, s.grad_step)
        if not uniforms_hold(p, "texels", key):
            p["tex_size"].value = float(texels.size)
            p["n_texels"].value = texels.n
            p["with_gradient"].value = gradient
            p["grad_step"].value = s.grad_step
            mark_uniforms(p, "texels", key)
        texels.buffer.bind_to_storage_buffer(3)
        texels.out.bind_to_storage_buffer(4)
        if indirect is not None:
            self.ctx.memory_barrier()
            p.run_indirect(indirect, offset)
        elif texels.n:
            p.run(group_x=(texels.n + 63) // 64)

    @property
    def n_draw_vertices(self) -> int:
        """Vertices of one shadow-pass draw of the mesh (3 per triangle, occluders included, pulled from the
        SSBOs)."""
        return self._n_shadow_vertices

    def shadow_depth(self) -> np.ndarray:
        """The current shadow map (H, W) of linear depths (FAR_AWAY where no surface), row 0 = top.

        It needs a camera (set_camera or set_plate) but no plate."""
        self._prepare(need_plate=False)
        assert self._shadow is not None and self.camera is not None
        out = np.empty((self.camera.height, self.camera.width), dtype=np.float32)
        self._shadow[2].read_into(out, components=1, dtype="f4")
        return out

    def release(self) -> None:
        """Free the GPU objects now rather than at garbage collection."""
        activate(self.ctx)
        unbind_framebuffer(self.ctx)  # the levels' and the shadow pass's framebuffers go
        for lv in self._levels.values():
            lv.release()
        self._levels.clear()
        own_plate = self._plate if self._plate_fmt != "external" else None
        owned = [self._pos, self.pose, self._uvs, self._idx, own_plate, self._nearest, *(self._shadow or ()),
                 *(self._deform or ())[:2]]
        for o in owned:
            if o is not None:
                o.release()
