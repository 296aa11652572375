"""The plate high-pass on the GPU: solve/prefilter.py's log_highpass as three compute passes.

On the gpu solver path the plate's filtering is the one per-frame job left on the host (about 30 ms at
1280x720 in numpy, more than a whole frame's budget at 30 frames/s), and it needs the face mask, which is
the shadow map already on the GPU. Here the raw plate goes up once; highpass_down.comp box-averages log(I)
times the mask on the coarse grid, highpass_blur.comp blurs it along x and then y, and highpass_up.comp
subtracts the interpolated local mean at full resolution into the texture the solve samples. The result
is the numpy filter's (same grid, kernel and border rule), which tests/test_highpass.py checks.
"""

from __future__ import annotations

from functools import lru_cache

import moderngl
import numpy as np

from ..plates import all_finite
from .context import activate
from .programs import ShaderError, compute
from .projector import Projector, ProjectorError

MAX_RADIUS = 32  # as compiled into highpass_blur.comp (weights[65])
GROUP = 8


@lru_cache(maxsize=8)
def gaussian_weights(sigma: float, truncate: float = 3.0) -> np.ndarray:
    """scipy.ndimage.gaussian_filter's 1-D kernel for `sigma` (radius int(truncate sigma + 0.5)); read-only,
    kept per sigma (every frame asks for the same one)."""
    radius = int(truncate * float(sigma) + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / float(sigma)) ** 2)
    w /= w.sum()
    w.setflags(write=False)
    return w


class GpuHighpass:
    """Filters plates for one projector on the GPU and hands the result to it as its plate."""

    def __init__(self, projector: Projector):
        self.projector = projector
        self.ctx: moderngl.Context = projector.ctx
        activate(self.ctx)
        self._down = compute(self.ctx, "highpass_down.comp")
        self._blur = compute(self.ctx, "highpass_blur.comp")
        self._up = compute(self.ctx, "highpass_up.comp")
        self._raw: moderngl.Texture | None = None
        self._out: moderngl.Texture | None = None
        self._coarse: tuple[moderngl.Texture, moderngl.Texture] | None = None
        self._step = 0

    def set_plate(self, image: np.ndarray, sigma_px: float, eps: float, checked: bool = False) -> None:
        """Upload the raw plate (H, W, 3) and make the projector sample its log high-pass over the face mask
        (the shadow map of the current mesh and camera: set them first); `eps` floors the plate before the log
        (solve.prefilter.EPS). `checked`: the caller has made sure the plate is finite (PlateSequence.read_rgb
        does). A driver that cannot run the passes raises ShaderError."""
        img = np.asarray(image, dtype=np.float32)
        cam = self.projector.camera
        if cam is None:
            raise ProjectorError("set the camera (and the mesh) before filtering a plate on the GPU")
        if img.ndim != 3 or img.shape[2] < 3 or (img.shape[1], img.shape[0]) != cam.resolution:
            raise ProjectorError(f"plate must be {cam.height}x{cam.width}x3, got shape {img.shape}")
        if not checked and not all_finite(img[:, :, :3]):
            raise ProjectorError("the plate holds NaN or infinite values")
        step = max(1, min(4, int(sigma_px // 2)))
        weights = gaussian_weights(sigma_px / step)
        radius = len(weights) // 2
        if radius > MAX_RADIUS:
            raise ProjectorError(f"filter sigma {sigma_px} px is too wide for the GPU high-pass (radius {radius})")
        try:
            self._run(img, step, weights, eps)
        except moderngl.Error as exc:
            raise ShaderError(f"the GPU plate high-pass failed: {exc}") from None
        assert self._out is not None
        self.projector.use_plate_texture(self._out)

    def _run(self, img: np.ndarray, step: int, weights: np.ndarray, eps: float) -> None:
        """The three passes into self._out (see the module docstring)."""
        cam = self.projector.camera
        assert cam is not None
        radius = len(weights) // 2
        shadow = self.projector.shadow_texture()
        activate(self.ctx)
        self._textures(cam.resolution, step)
        assert self._raw is not None and self._out is not None and self._coarse is not None
        self._raw.write(np.ascontiguousarray(img[:, :, :3]))  # no copy when the plate is RGB float32 already
        w, h = cam.resolution
        cw, ch = self._coarse[0].size
        self._raw.use(0)
        shadow.use(1)
        for prog in (self._down, self._up):
            prog["plate"].value = 0
            prog["shadow_map"].value = 1
            prog["step"].value = step
            prog["eps"].value = float(eps)
        self._coarse[0].bind_to_image(0, read=False, write=True)
        self._down.run(-(-cw // GROUP), -(-ch // GROUP))
        self.ctx.memory_barrier()
        self._blur["radius"].value = radius
        self._blur["weights"].write(np.pad(weights, (0, 2 * MAX_RADIUS + 1 - len(weights))).astype("f4").tobytes())
        for axis, (src, dst) in enumerate(((0, 1), (1, 0))):
            self._blur["axis"].value = axis
            self._coarse[src].bind_to_image(0, read=True, write=False)
            self._coarse[dst].bind_to_image(1, read=False, write=True)
            self._blur.run(-(-cw // GROUP), -(-ch // GROUP))
            self.ctx.memory_barrier()
        self._coarse[0].bind_to_image(0, read=True, write=False)
        self._out.bind_to_image(1, read=False, write=True)
        self._up.run(-(-w // GROUP), -(-h // GROUP))
        self.ctx.memory_barrier()
        self._out.build_mipmaps()
        self._out.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)

    def read(self) -> np.ndarray:
        """The filtered plate (H, W, 3) float32, row 0 = top (for tests and previews)."""
        if self._out is None:
            raise ProjectorError("no plate filtered yet")
        w, h = self._out.size
        out = np.frombuffer(self._out.read(), dtype=np.float32).reshape(h, w, 4)
        return out[:, :, :3].copy()

    def _textures(self, resolution: tuple[int, int], step: int) -> None:
        w, h = resolution
        if self._raw is None or self._raw.size != (w, h):
            for t in (self._raw, self._out):
                if t is not None:
                    t.release()
            self._raw = self.ctx.texture((w, h), 3, dtype="f4")
            self._raw.filter = (moderngl.NEAREST, moderngl.NEAREST)
            self._out = self.ctx.texture((w, h), 4, dtype="f4")
            self._out.repeat_x = self._out.repeat_y = False
            self._coarse = None
        coarse = (-(-w // step), -(-h // step))
        if self._coarse is None or self._step != step or self._coarse[0].size != coarse:
            for t in self._coarse or ():
                t.release()
            self._coarse = (self.ctx.texture(coarse, 4, dtype="f4"), self.ctx.texture(coarse, 4, dtype="f4"))
            self._step = step

    def release(self) -> None:
        activate(self.ctx)
        for t in (self._raw, self._out, *(self._coarse or ())):
            if t is not None:
                t.release()
        self._raw = self._out = self._coarse = None
