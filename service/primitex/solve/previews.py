"""Preview images of a solved frame for the status page: the Primitex pyramid and the plate with the mesh drawn over,
one pair per solved view (the main view's in the previews folder, the others' in views/NAME/).

`write_previews` borrows each solved view's projector: it uploads the frame's raw plate, deforms the mesh to
the solved controls and renders. That is safe between frames: `ShotTracker.iter_run` shows the next frame's
(pre-filtered) plate with `_show` before every frame it solves (every view's), and the level solver deforms
the mesh before every evaluation, so nothing a preview leaves on a projector reaches a solve.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..camera import Camera
from ..plates import PINK, write_image
from .preview_layout import KINDS, MAIN, is_folder_name, preview_views, view_folder

if TYPE_CHECKING:
    from .track import ShotTracker

log = logging.getLogger("primitex.solve.previews")

MAX_OVERLAY_WIDTH = 960  # pixels: the overlay is the plate downscaled to at most this wide
PYRAMID_TILE = 256  # pixels: every level is shown at this size (coarse levels blown up texel by texel)
# Levels finer than this are rendered at this size: a tile cannot show more, and a 2048^2 texture costs
# seconds to read back on llvmpipe (the look, box-filtered to the tile, is the same).
PYRAMID_MAX_RENDER = 2 * PYRAMID_TILE
GAP = 4  # pixels between pyramid tiles
BACKGROUND = (0.09, 0.10, 0.12)  # around and between tiles (display values)
WIRE = np.array([0.35, 1.0, 0.75], dtype=np.float32)  # mesh lines on the overlay (display values)
WIRE_STRENGTH = 0.35  # per line sample (1.5 a pixel) of the mesh's edges or UV grid
OUTLINE_STRENGTH = 1.0  # per line sample of the outline of the camera-facing surface
MIN_EDGE_PX = 6.0  # mesh edges shorter than this on screen (median) give way to a UV grid
GRID_PX = 12.0  # spacing of the UV grid on screen, roughly
DEPTH_BIAS = 0.004  # relative: a line sample within this of the shadow map's depth is visible
LINEAR_EXTS = {".exr", ".hdr", ".sxr", ".mxr"}  # float formats: values stored linear


def _srgb(x: np.ndarray) -> np.ndarray:
    """Linear 0..1 -> sRGB-encoded 0..1 (values clipped)."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def _plate_is_linear(tracker: ShotTracker, frame: int) -> bool:
    """Whether the tracker's plates come linear (float files, or converted from a named colourspace)."""
    plates = tracker.plates
    return plates.colorspace is not None or plates.path(frame).suffix.lower() in LINEAR_EXTS


def _tile(rgba: np.ndarray, tile: int) -> np.ndarray:
    """A T x T RGBA texture shown at `tile` x `tile`: texels repeated, or box-averaged over valid texels."""
    t = rgba.shape[0]
    if t == tile:
        return rgba
    if t < tile:
        k = tile // t
        return np.repeat(np.repeat(rgba, k, axis=0), k, axis=1)
    k = t // tile
    valid = (rgba[:, :, 3] > 0.5).astype(np.float32)
    blocks = (rgba[:, :, :3] * valid[:, :, None]).reshape(tile, k, tile, k, 3).sum(axis=(1, 3))
    count = valid.reshape(tile, k, tile, k).sum(axis=(1, 3))
    out = np.zeros((tile, tile, 4), np.float32)
    out[:, :, :3] = blocks / np.maximum(count, 1.0)[:, :, None]
    out[:, :, 3] = (count >= 0.5 * k * k).astype(np.float32)
    return out


def pyramid_image(textures: list[np.ndarray], linear: bool, tile: int = PYRAMID_TILE) -> np.ndarray:
    """Textures (T, T, 4; alpha = validity) side by side as one display image, coarse to fine, invalid pink."""
    n = len(textures)
    out = np.empty((tile + 2 * GAP, n * tile + (n + 1) * GAP, 3), np.float32)
    out[:] = BACKGROUND
    for i, tex in enumerate(textures):
        t = _tile(np.asarray(tex, np.float32), tile)
        rgb = np.nan_to_num(t[:, :, :3], nan=0.0, posinf=1.0, neginf=0.0)
        rgb = _srgb(rgb) if linear else np.clip(rgb, 0.0, 1.0)
        rgb[~(t[:, :, 3] > 0.5)] = PINK  # NaN alpha counts as invalid
        x0 = GAP + i * (tile + GAP)
        out[GAP:GAP + tile, x0:x0 + tile] = rgb
    return out


def _downscale(plate: np.ndarray, width: int) -> tuple[np.ndarray, int]:
    """The plate box-filtered by the smallest whole factor k that makes it at most `width` pixels wide; and k."""
    h, w = plate.shape[:2]
    k = max(1, -(-w // max(width, 1)))
    if k == 1:
        return np.ascontiguousarray(plate, np.float32), 1
    hc, wc = max(h // k, 1), max(w // k, 1)
    crop = np.asarray(plate[:hc * k, :wc * k], np.float32)
    return crop.reshape(hc, k, wc, k, -1).mean(axis=(1, 3)), k


def _edge_keys(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Every triangle's three edges as int64 keys lo * n + hi (3F,)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    e.sort(axis=1)
    return e[:, 0] * n_vertices + e[:, 1]


def _iso_segments(uv: np.ndarray, px: np.ndarray, depth: np.ndarray, faces: np.ndarray, n_lines: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Segments (pixel ends a, b and their depths) where the triangles cross the UV lines u, v = k / n_lines."""
    out_a, out_b, out_da, out_db = [], [], [], []
    for axis in (0, 1):
        c = uv[faces, axis] * n_lines  # (F, 3) in grid units
        k0, k1 = np.ceil(c.min(1)), np.floor(c.max(1))
        count = np.maximum(k1 - k0 + 1, 0).astype(np.int64)
        tri = np.repeat(np.arange(len(faces)), count)
        if tri.size == 0:
            continue
        level = k0[tri] + (np.arange(tri.size) - (np.cumsum(count) - count)[tri])
        ends_p, ends_d, n_found = np.zeros((tri.size, 2, 2)), np.zeros((tri.size, 2)), np.zeros(tri.size, np.int64)
        for i, j in ((0, 1), (1, 2), (2, 0)):
            ci, cj = c[tri, i], c[tri, j]
            hit = (np.minimum(ci, cj) <= level) & (level < np.maximum(ci, cj)) & (n_found < 2)
            t = np.where(hit, (level - ci) / np.where(cj != ci, cj - ci, 1.0), 0.0)
            vi, vj = faces[tri, i], faces[tri, j]
            slot = np.minimum(n_found, 1)
            rows = np.flatnonzero(hit)
            ends_p[rows, slot[rows]] = px[vi[rows]] + (px[vj[rows]] - px[vi[rows]]) * t[rows, None]
            ends_d[rows, slot[rows]] = depth[vi[rows]] + (depth[vj[rows]] - depth[vi[rows]]) * t[rows]
            n_found += hit
        two = n_found == 2
        out_a.append(ends_p[two, 0])
        out_b.append(ends_p[two, 1])
        out_da.append(ends_d[two, 0])
        out_db.append(ends_d[two, 1])
    if not out_a:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0)
    return np.concatenate(out_a), np.concatenate(out_b), np.concatenate(out_da), np.concatenate(out_db)


def _splat(a: np.ndarray, b: np.ndarray, da: np.ndarray, db: np.ndarray, strength: float, shadow: np.ndarray,
           scale: float, shape: tuple[int, int]) -> np.ndarray:
    """Line segments (plate pixels, depths) sampled, depth-tested against the shadow map and splatted
    (bilinear) into an image `scale` times the plate's size: summed strength per pixel (H, W)."""
    h, w = shape
    if len(a) == 0:
        return np.zeros(shape, np.float32)
    length = np.linalg.norm((b - a) * scale, axis=1)
    n = np.clip(np.ceil(length * 1.5).astype(np.int64) + 1, 2, 4096)
    which = np.repeat(np.arange(len(a)), n)
    t = (np.arange(which.size) - (np.cumsum(n) - n)[which]) / (n[which] - 1)
    p = a[which] + (b - a)[which] * t[:, None]
    d = da[which] * (1 - t) + db[which] * t
    hp, wp = shadow.shape
    xi, yi = np.floor(p[:, 0]).astype(np.int64), np.floor(p[:, 1]).astype(np.int64)
    inside = (xi >= 0) & (xi < wp) & (yi >= 0) & (yi < hp)
    p, d, xi, yi = p[inside], d[inside], xi[inside], yi[inside]
    # visible unless a surface is clearly nearer than the sample in this pixel and its right/lower neighbours
    x1, y1 = np.minimum(xi + 1, wp - 1), np.minimum(yi + 1, hp - 1)
    near = np.minimum.reduce([shadow[yi, xi], shadow[yi, x1], shadow[y1, xi], shadow[y1, x1]])
    q = p[d <= near * (1 + DEPTH_BIAS) + 1e-4] * scale - 0.5  # pixel centres at integers
    q0 = np.floor(q).astype(np.int64)
    f = q - q0
    acc = np.zeros(h * w, np.float64)
    for ox, oy, wt in ((0, 0, (1 - f[:, 0]) * (1 - f[:, 1])), (1, 0, f[:, 0] * (1 - f[:, 1])),
                       (0, 1, (1 - f[:, 0]) * f[:, 1]), (1, 1, f[:, 0] * f[:, 1])):
        x, y = q0[:, 0] + ox, q0[:, 1] + oy
        ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        acc += np.bincount(y[ok] * w + x[ok], weights=wt[ok], minlength=h * w)
    return (strength * acc).reshape(h, w).astype(np.float32)


def wire_coverage(camera: Camera, vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray, shadow: np.ndarray,
                  scale: float, shape: tuple[int, int]) -> np.ndarray:
    """Coverage (H, W) in 0..1 of the visible mesh drawn in an image `scale` times the plate's size.

    The outline of the camera-facing surface (silhouette, eyes, mouth) is drawn strong; inside it the mesh
    edges where they are long enough on screen to read, else a UV grid on the surface about every
    `GRID_PX` pixels (a dense mesh's wireframe would cover the plate).
    """
    px, depth = camera.project(vertices)
    tri_px = px[faces]
    d1, d2 = tri_px[:, 1] - tri_px[:, 0], tri_px[:, 2] - tri_px[:, 0]
    area = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]  # < 0: counter-clockwise seen from the camera (y down)
    front = (area < 0) & np.all(depth[faces] > 0, axis=1)
    if not np.any(front):
        return np.zeros(shape, np.float32)
    ff = faces[front]
    nv = len(vertices)
    keys, counts = np.unique(_edge_keys(ff, nv), return_counts=True)
    edges = np.stack([keys // nv, keys % nv], axis=1)
    outline = edges[counts == 1]
    total = _splat(px[outline[:, 0]], px[outline[:, 1]], depth[outline[:, 0]], depth[outline[:, 1]],
                   OUTLINE_STRENGTH, shadow, scale, shape)
    edge_px = np.linalg.norm(px[edges[:, 1]] - px[edges[:, 0]], axis=1) * scale
    if np.median(edge_px) >= MIN_EDGE_PX:
        inner = edges[counts > 1]
        total += _splat(px[inner[:, 0]], px[inner[:, 1]], depth[inner[:, 0]], depth[inner[:, 1]],
                        WIRE_STRENGTH, shadow, scale, shape)
    else:
        e1, e2 = uvs[ff[:, 1]] - uvs[ff[:, 0]], uvs[ff[:, 2]] - uvs[ff[:, 0]]
        uv_area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        px_per_uv = np.sqrt(np.sum(np.abs(area[front])) / max(float(np.sum(uv_area)), 1e-12)) * scale
        n_lines = int(np.clip(round(px_per_uv / GRID_PX), 4, 256))
        total += _splat(*_iso_segments(uvs, px, depth, ff, n_lines), WIRE_STRENGTH, shadow, scale, shape)
    return 1.0 - np.exp(-total)


def overlay_image(plate: np.ndarray, camera: Camera, vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray,
                  shadow: np.ndarray, linear: bool, max_width: int = MAX_OVERLAY_WIDTH) -> np.ndarray:
    """The plate (downscaled, display-encoded) with the mesh's visible edges drawn over it."""
    small, k = _downscale(plate, max_width)
    scale = 1.0 / k
    rgb = _srgb(small) if linear else np.clip(small, 0.0, 1.0)
    cover = wire_coverage(camera, vertices, faces, uvs, shadow, scale, small.shape[:2])[:, :, None]
    return rgb * (1 - cover) + WIRE * cover


def _write_view(tracker: ShotTracker, frame: int, theta: np.ndarray, out_dir: Path) -> dict[str, Path]:
    """One view's `pyramid.png` and `overlay.png` of `frame` solved to `theta`, through that view's tracker."""
    camera = tracker.cameras.camera(frame)
    cached = getattr(tracker, "_plate", None)  # the tracker's small cache of raw plates, when it has one
    plate = cached(frame) if callable(cached) else tracker.plates.read_rgb(frame)
    linear = _plate_is_linear(tracker, frame)
    proj = tracker.projector
    proj.set_plate(plate, camera)
    proj.update(theta)
    levels = list(tracker.settings.levels)
    sizes = [min(size, PYRAMID_MAX_RENDER) for size in levels]
    rendered = {n: np.array(proj.render(n), copy=True) for n in sorted(set(sizes))}
    textures = [rendered[n] for n in sizes]
    shadow = proj.shadow_depth()
    pyramid = pyramid_image(textures, linear, tile=min(PYRAMID_TILE, max(levels)))
    overlay = overlay_image(plate, camera, proj.vertices, tracker.rig.faces, tracker.rig.uvs, shadow, linear)
    return {
        "pyramid": write_image(out_dir / "pyramid.png", pyramid, dtype="uint8"),
        "overlay": write_image(out_dir / "overlay.png", overlay, dtype="uint8"),
    }


def _view_dir(out_dir: Path, view: str) -> Path:
    """`view`'s folder under `out_dir`, made when missing (never its parent: a deleted session stays deleted)."""
    folder = view_folder(out_dir, view)
    if folder != out_dir:
        folder.parent.mkdir(exist_ok=True)
        folder.mkdir(exist_ok=True)
    return folder


def _drop_other_views(out_dir: Path, views: list[str]) -> None:
    """Remove the preview folders of views this solve does not have (left from a solve with other views)."""
    for name in preview_views(out_dir):
        if name not in views and name != MAIN:
            folder = view_folder(out_dir, name)
            for kind in KINDS:
                (folder / f"{kind}.png").unlink(missing_ok=True)
            try:
                folder.rmdir()
            except OSError:
                pass  # something else is in there: leave it


def write_previews(tracker: ShotTracker, frame: int, theta: np.ndarray, out_dir: Path) -> dict[str, Path]:
    """Write every solved view's `pyramid.png` and `overlay.png` of `frame` solved to `theta` (atomically); their paths.

    The main view's go into `out_dir` (keys "pyramid", "overlay"), every other solved view's into
    `out_dir/views/NAME/` (keys "NAME/pyramid", "NAME/overlay"; preview_layout.py). The pyramid shows the
    raw plate's texture at each of the tracker's levels, side by side, coarse to fine (levels above
    PYRAMID_MAX_RENDER rendered at that size); the overlay, the plate with the mesh drawn over. Views of
    weight 0 take no part in the solve and get none.
    """
    out_dir = Path(out_dir)
    theta = np.asarray(theta, dtype=np.float64)
    named = getattr(tracker, "named_views", None) or [(MAIN, tracker)]
    paths: dict[str, Path] = {}
    for name, view in named:
        if name != MAIN and not is_folder_name(name):
            log.warning("no previews of view %r: the name cannot name a folder (letters, digits, '_', '.', '-')", name)
            continue
        written = _write_view(view, frame, theta, _view_dir(out_dir, name))
        paths.update({(kind if name == MAIN else f"{name}/{kind}"): p for kind, p in written.items()})
    _drop_other_views(out_dir, [name for name, _ in named])
    return paths
