"""Distorted synthetic plates: a pinhole render resampled through the camera's lens distortion with scipy.

pyrender draws pinhole images only. A distorted plate is made from a pinhole render of the same camera
(`source_camera`: the same centre of projection, `supersample` times the focal length in pixels, a frame wide
enough for every ray the distorted frame sees), by inverse mapping: each plate pixel's sub-pixel samples are
undistorted (camera.Distortion.undistort, Newton's method on the forward model) to the rays they see, those
rays' pixels in the pinhole render are sampled by cubic splines (scipy.ndimage.map_coordinates) and the
samples of a pixel are averaged (a box filter, as the supersampled render needs). This is a separate code path from the
projector's: the projector applies the forward model per texel on the GPU; here the model is inverted on the
CPU and the image warped.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.ndimage import map_coordinates

from primitex.camera import Camera

SOURCE_MARGIN_PX = 4  # pinhole pixels beyond the farthest ray on every side (bilinear taps stay inside)
BORDER_SAMPLES = 256  # points per side of the plate's border whose rays bound the pinhole frame
# map_coordinates' spline order: cubic. Bilinear taps between the render's pixels blur it (a tent of 1/supersample
# plate pixels on top of the box filter), unlike the identity lens's taps, which fall on pixel centres: the distorted
# plates came out softer than the undistorted ones and tracked worse (bench_distortion.py, seeds 0 and 1, plate error
# 0.172 and 0.240 px bilinear, 0.161 and 0.227 px cubic, against 0.128 and 0.206 px through the identity lens)
ORDER = 3


def source_camera(camera: Camera, supersample: int = 2) -> Camera:
    """The pinhole camera whose render covers every ray of the distorted `camera`'s frame, `supersample`
    times finer (same pose; the principal point moved so the frame holds the undistorted extent)."""
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be at least 1, got {supersample}")
    w, h = camera.width, camera.height
    t = np.linspace(0.0, 1.0, BORDER_SAMPLES)
    border = np.concatenate([np.stack([t * w, np.zeros_like(t)], 1), np.stack([t * w, np.full_like(t, h)], 1),
                             np.stack([np.zeros_like(t), t * h], 1), np.stack([np.full_like(t, w), t * h], 1)])
    und = camera.undistort_pixels(border)  # pinhole pixels of the same camera
    x = (und[:, 0] - camera.cx) / camera.fx
    y = (und[:, 1] - camera.cy) / camera.fy
    fx, fy = s * camera.fx, s * camera.fy
    cx = SOURCE_MARGIN_PX - float(x.min()) * fx
    cy = SOURCE_MARGIN_PX - float(y.min()) * fy
    width = int(np.ceil(float(x.max()) * fx + cx)) + SOURCE_MARGIN_PX
    height = int(np.ceil(float(y.max()) * fy + cy)) + SOURCE_MARGIN_PX
    return replace(camera, width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy, distortion=None,
                   world_from_camera=np.array(camera.world_from_camera))


def sample_positions(camera: Camera, source: Camera, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """Where each plate pixel's supersample x supersample samples land in the pinhole render: array (row,
    column) coordinates, each (h * s, w * s), sub-pixel sample (j, i) of pixel (r, c) at [r s + j, c s + i]."""
    s = int(supersample)
    w, h = camera.width, camera.height
    u = (np.arange(w * s) + 0.5) / s
    v = (np.arange(h * s) + 0.5) / s
    uu, vv = np.meshgrid(u, v)
    und = camera.undistort_pixels(np.stack([uu.ravel(), vv.ravel()], 1))
    x = (und[:, 0] - camera.cx) / camera.fx
    y = (und[:, 1] - camera.cy) / camera.fy
    # pinhole pixel (corner origin) -> array coordinate (pixel centres at integers)
    col = (source.cx + source.fx * x - 0.5).reshape(h * s, w * s)
    row = (source.cy + source.fy * y - 0.5).reshape(h * s, w * s)
    return row, col


def warp_to_distorted(image: np.ndarray, camera: Camera, source: Camera, supersample: int = 2,
                      positions: tuple[np.ndarray, np.ndarray] | None = None, order: int = ORDER) -> np.ndarray:
    """The plate (h, w[, C]) of the distorted `camera` from `image`, a render through `source` (source_camera).

    `positions` (sample_positions' output) may be passed to warp several images of the same cameras. `order`
    is map_coordinates' spline order (1: bilinear).
    """
    s = int(supersample)
    img = np.asarray(image, dtype=np.float32)
    if img.shape[:2] != (source.height, source.width):
        raise ValueError(f"image is {img.shape[1]}x{img.shape[0]}, the source camera {source.width}x{source.height}")
    row, col = positions if positions is not None else sample_positions(camera, source, s)
    chans = img[..., None] if img.ndim == 2 else img
    h, w = camera.height, camera.width
    out = np.empty((h, w, chans.shape[2]), np.float32)
    for c in range(chans.shape[2]):
        samples = map_coordinates(chans[..., c], [row, col], order=order, mode="nearest")
        out[..., c] = samples.reshape(h, s, w, s).mean(axis=(1, 3))
    return out[..., 0] if img.ndim == 2 else out
