"""An independent CPU reference for the projector: UV lookup and ray casting in numpy (no GL)."""

from __future__ import annotations

import numpy as np

from primitex.camera import Camera


def texel_surface_points(uvs: np.ndarray, faces: np.ndarray, verts: np.ndarray, size: int
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every texel centre of a size x size texture: covering triangle (-1 if none) and surface point.

    Texel (row j, column i) has UV ((i + 0.5) / size, (j + 0.5) / size) (glTF layout).
    Returns tri (T, T) int, points (T, T, 3), barycentrics (T, T, 3).
    """
    t = size
    tri_of = np.full((t, t), -1, dtype=np.int64)
    bary = np.zeros((t, t, 3))
    a, b, c = uvs[faces[:, 0]] * t, uvs[faces[:, 1]] * t, uvs[faces[:, 2]] * t
    lo = np.floor(np.minimum(np.minimum(a, b), c) - 0.5).astype(int)
    hi = np.ceil(np.maximum(np.maximum(a, b), c) - 0.5).astype(int)
    for f in range(len(faces)):
        i0, j0 = np.clip(lo[f], 0, t - 1)
        i1, j1 = np.clip(hi[f], 0, t - 1)
        ii, jj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1))
        p = np.stack([ii + 0.5, jj + 0.5], -1).reshape(-1, 2)
        v0, v1 = b[f] - a[f], c[f] - a[f]
        det = v0[0] * v1[1] - v0[1] * v1[0]
        if abs(det) < 1e-14:
            continue
        q = p - a[f]
        l1 = (q[:, 0] * v1[1] - q[:, 1] * v1[0]) / det
        l2 = (v0[0] * q[:, 1] - v0[1] * q[:, 0]) / det
        inside = (l1 >= -1e-9) & (l2 >= -1e-9) & (l1 + l2 <= 1 + 1e-9)
        jj_in, ii_in = jj.reshape(-1)[inside], ii.reshape(-1)[inside]
        tri_of[jj_in, ii_in] = f
        bary[jj_in, ii_in] = np.stack([1 - l1[inside] - l2[inside], l1[inside], l2[inside]], -1)
    pts = np.einsum("tsk,tskd->tsd", bary, verts[faces[np.maximum(tri_of, 0)]])
    return tri_of, pts, bary


def occluded(points: np.ndarray, verts: np.ndarray, faces: np.ndarray, origin: np.ndarray,
             tolerance: float = 1e-6) -> np.ndarray:
    """True where the segment origin -> point hits a triangle before reaching the point (Moller-Trumbore).

    Hits within `tolerance` (relative distance) of the point itself are the point's own surface.
    """
    d = points - origin
    dist = np.linalg.norm(d, axis=1)
    d = d / dist[:, None]
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    e1, e2 = v1 - v0, v2 - v0
    out = np.zeros(len(points), dtype=bool)
    chunk = max(1, 2_000_000 // max(len(faces), 1))
    for s in range(0, len(points), chunk):
        dd = d[s:s + chunk, None, :]
        p = np.cross(dd, e2[None])
        det = np.einsum("rfk,fk->rf", p, e1)
        ok = np.abs(det) > 1e-15
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = origin - v0
        u = np.einsum("rfk,fk->rf", p, tvec) * inv
        q = np.cross(tvec, e1)
        v = np.einsum("rk,fk->rf", d[s:s + chunk], q) * inv
        tt = np.einsum("fk,fk->f", e2, q)[None] * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (tt > 0) & (tt < dist[s:s + chunk, None] * (1 - tolerance))
        out[s:s + chunk] = hit.any(axis=1)
    return out


def bilinear(image: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bilinear sample of an (H, W, C) image at pixel coordinates (N, 2) (pixel centres at +0.5)."""
    h, w = image.shape[:2]
    x = np.clip(px[:, 0] - 0.5, 0, w - 1)
    y = np.clip(px[:, 1] - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((image[y0, x0] * (1 - fx) + image[y0, x1] * fx) * (1 - fy)
            + (image[y1, x0] * (1 - fx) + image[y1, x1] * fx) * fy)


def occluded_culled(points: np.ndarray, verts: np.ndarray, faces: np.ndarray, cam: Camera, tile: int = 16
                    ) -> np.ndarray:
    """raycast.occluded(points, verts, faces, camera centre), per image tile, against the triangles whose
    projected bounding box (padded by a pixel) touches the tile. Triangles not wholly in front of the camera
    are tested everywhere."""
    points = np.asarray(points, dtype=np.float64)
    out = np.zeros(len(points), dtype=bool)
    if not len(points):
        return out
    px, _ = cam.project(points)
    vpx, vd = cam.project(verts)
    tri_px = vpx[faces]
    front = (vd[faces] > 0).all(axis=1)
    lo = np.floor((np.nan_to_num(tri_px.min(axis=1)) - 1.0) / tile).astype(np.int64)
    hi = np.floor((np.nan_to_num(tri_px.max(axis=1)) + 1.0) / tile).astype(np.int64)
    key = np.floor(px / tile).astype(np.int64)
    order = np.lexsort((key[:, 1], key[:, 0]))
    ks = key[order]
    starts = np.flatnonzero(np.r_[True, (ks[1:] != ks[:-1]).any(axis=1)])
    ends = np.r_[starts[1:], len(order)]
    origin = cam.position
    for s, e in zip(starts, ends, strict=True):
        tx, ty = ks[s]
        sel = ~front | ((lo[:, 0] <= tx) & (tx <= hi[:, 0]) & (lo[:, 1] <= ty) & (ty <= hi[:, 1]))
        idx = order[s:e]
        if sel.any():
            out[idx] = occluded(points[idx], verts, faces[sel], origin)
    return out


def reference_validity(cam: Camera, verts: np.ndarray, faces: np.ndarray, tri: np.ndarray, pts: np.ndarray,
                       margin: float = 1.0, min_cos: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast validity of texel surface points (any shape ... x 3) as the projector defines it:
    covered, inside the frame, facing the camera (face normal, cosine > min_cos) and not occluded.

    Returns validity, pixel coordinates and the cosine between face normal and view direction.
    """
    shape = tri.shape
    flat_tri = tri.reshape(-1)
    flat_pts = pts.reshape(-1, 3)
    px, depth = cam.project(flat_pts)
    fv = verts[faces]
    fn = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
    to_cam = cam.position - flat_pts
    cosv = np.einsum("nk,nk->n", fn[np.maximum(flat_tri, 0)], to_cam) / np.maximum(np.linalg.norm(to_cam, axis=1),
                                                                                   1e-30)
    inside = (depth > 0) & (px[:, 0] >= margin) & (px[:, 0] <= cam.width - margin) \
        & (px[:, 1] >= margin) & (px[:, 1] <= cam.height - margin)
    valid = (flat_tri >= 0) & inside & (cosv > min_cos)
    idx = np.flatnonzero(valid)
    valid[idx] = ~occluded_culled(flat_pts[idx], verts, faces, cam)
    return valid.reshape(shape), px.reshape(shape + (2,)), cosv.reshape(shape)


def expected_validity(cam: Camera, verts: np.ndarray, faces: np.ndarray, tri: np.ndarray, pts: np.ndarray,
                      margin: float = 1.0, min_cos: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Reference validity (T, T) of texel points and their pixel coordinates (T, T, 2)."""
    valid, px, _ = reference_validity(cam, verts, faces, tri, pts, margin, min_cos)
    return valid, px
