"""Rig validation: every loader calls `validate_rig`, which raises `RigError` naming what is wrong.

Checks: array shapes, faces indexing out of range, NaNs/infs (positions, UVs, deltas, pivot), UVs
outside [0, 1], degenerate (zero UV area) triangles beyond a small fraction, UV overlap (the UV
layout must be one-to-one; mirrored islands are fine as long as they do not overlap), target counts
and names, duplicate / ill-formed controls.

The overlap test rasterises every UV triangle into an N x N grid of texel centres (N = 1024 by
default) with an exact, consistent fill rule: an edge shared by two triangles gives each sample on it
to exactly one of them, so a texel counted twice is a real overlap. Rows are filled as spans (a
difference array and a cumulative sum), so the cost is O(triangle rows + N^2), not O(triangle area).
Triangles much smaller than a texel can be missed; the resolution matches the textures Primitex builds.
"""

from __future__ import annotations

import numpy as np

from .model import RIGID_KINDS, Rig, RigError

#: Triangles with |UV area| at or below this (in UV units^2) count as degenerate.
DEGENERATE_UV_AREA = 1e-12
#: Fraction of degenerate UV triangles tolerated before validation fails.
MAX_DEGENERATE_FRACTION = 0.01
#: UV coordinates may exceed [0, 1] by this much (float noise) before it is an error.
UV_TOLERANCE = 1e-6
#: Upper bound on (triangle, row) spans the overlap raster builds at once (about 100 bytes each).
MAX_SPANS = 8_000_000


def _ids(idx: np.ndarray, n: int = 8) -> str:
    """A short list of ids for a message: '3, 17, 21 ... (+12 more)'."""
    idx = np.asarray(idx).ravel()
    head = ", ".join(str(int(i)) for i in idx[:n])
    return head + (f" ... (+{idx.size - n} more)" if idx.size > n else "")


def check_target_count(target: str, n_target: int, n_expected: int, source: str) -> None:
    """Raise RigError when a morph target's vertex count differs from the neutral mesh's."""
    if n_target != n_expected:
        raise RigError(
            f"{source}: target {target!r} has {n_target} vertices but the neutral mesh has {n_expected}"
        )


def validate_rig(
    rig: Rig,
    source: str,
    *,
    uv_grid: int = 1024,
    check_overlap: bool = True,
    max_degenerate_fraction: float = MAX_DEGENERATE_FRACTION,
) -> None:
    """Raise RigError (message prefixed by `source`) when the rig cannot be used; return None if it can."""
    v, uv, f = rig.vertices, rig.uvs, rig.faces
    nv = len(v)
    if v.ndim != 2 or v.shape[1] != 3:
        raise RigError(f"{source}: vertex positions must be (V, 3), got {v.shape}")
    if nv == 0:
        raise RigError(f"{source}: the mesh has no vertices")
    if uv.shape != (nv, 2):
        raise RigError(f"{source}: missing or mismatched UVs: expected ({nv}, 2) TEXCOORD_0, got {uv.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise RigError(f"{source}: the mesh has no triangles (faces {f.shape})")

    # ---- non-finite values ----
    for what, arr in (("vertex positions", v), ("UVs", uv)):
        bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
        if bad.size:
            raise RigError(f"{source}: {what} contain NaN/inf at {bad.size} vertices ({_ids(bad)})")
    if not np.isfinite(rig.pivot).all():
        raise RigError(f"{source}: the pivot {rig.pivot.tolist()} is not finite")

    # ---- faces ----
    occ = rig.occluders
    if len(occ) and ((occ < 0) | (occ >= nv)).any():
        raise RigError(f"{source}: occluding triangles index vertices out of range [0, {nv})")
    out = np.flatnonzero(((f < 0) | (f >= nv)).any(axis=1))
    if out.size:
        raise RigError(
            f"{source}: {out.size} faces index vertices out of range [0, {nv}) "
            f"(faces {_ids(out)}; indices from {int(f.min())} to {int(f.max())})"
        )

    # ---- targets ----
    k = len(rig.target_names)
    if rig.deltas.shape != (k, nv, 3):
        raise RigError(f"{source}: deltas must be ({k}, {nv}, 3) for {k} targets, got {rig.deltas.shape}")
    seen: set[str] = set()
    dup_t = sorted({t for t in rig.target_names if t in seen or seen.add(t)})
    if dup_t:
        raise RigError(f"{source}: duplicate morph target names: {', '.join(map(repr, dup_t))}")
    if k:
        finite = np.isfinite(rig.deltas).reshape(k, -1).all(axis=1)
        if not finite.all():
            names = [rig.target_names[i] for i in np.flatnonzero(~finite)]
            counts = [int((~np.isfinite(rig.deltas[i])).any(axis=1).sum()) for i in np.flatnonzero(~finite)]
            detail = ", ".join(f"{n!r} ({c} vertices)" for n, c in zip(names, counts, strict=True))
            raise RigError(f"{source}: morph target deltas contain NaN/inf: {detail}")

    # ---- controls ----
    names = [p.name for p in rig.params]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise RigError(f"{source}: duplicate control names: {', '.join(map(repr, dup))}")
    tset = set(rig.target_names)
    for p in rig.params:
        if not all(np.isfinite([p.min, p.max, p.default])):
            raise RigError(f"{source}: control {p.name!r} has a non-finite min/max/default")
        if not p.min < p.max:
            raise RigError(f"{source}: control {p.name!r}: min {p.min} must be below max {p.max}")
        if not p.min <= p.default <= p.max:
            raise RigError(f"{source}: control {p.name!r}: default {p.default} is outside [{p.min}, {p.max}]")
        if p.rigid is not None:
            if p.rigid not in RIGID_KINDS:
                raise RigError(f"{source}: control {p.name!r}: unknown rigid kind {p.rigid!r} (use {RIGID_KINDS})")
            continue
        unknown = [t for t in p.targets if t not in tset]
        if unknown:
            raise RigError(
                f"{source}: control {p.name!r} names unknown target(s) {', '.join(map(repr, unknown))}"
            )

    # ---- UV range (of the vertices the tracked triangles use) ----
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    excess = np.maximum(-uv, uv - 1.0).max(axis=1)
    if len(occ):  # vertices only occluders use have no texels: their UVs mean nothing
        tracked = np.zeros(nv, dtype=bool)
        tracked[f.ravel()] = True
        excess = np.where(tracked, excess, 0.0)
    outside = np.flatnonzero(excess > UV_TOLERANCE)
    if outside.size:
        raise RigError(
            f"{source}: {outside.size} vertices have UVs outside [0, 1] by up to {excess.max():.4g} "
            f"(UV bounding box u [{lo[0]:.4g}, {hi[0]:.4g}], v [{lo[1]:.4g}, {hi[1]:.4g}]; vertices {_ids(outside)})"
        )

    # ---- degenerate UV triangles ----
    a2 = uv_signed_area2(uv, f)
    degenerate = np.abs(a2) <= 2 * DEGENERATE_UV_AREA
    nd = int(degenerate.sum())
    if nd > max_degenerate_fraction * len(f):
        raise RigError(
            f"{source}: {nd} of {len(f)} triangles ({100 * nd / len(f):.2f}%) have zero UV area "
            f"(degenerate UVs; at most {100 * max_degenerate_fraction:g}% allowed): "
            f"triangles {_ids(np.flatnonzero(degenerate))}"
        )

    if check_overlap:
        report = uv_overlap(uv, f, grid=uv_grid, skip=degenerate)
        if report is not None:
            raise RigError(f"{source}: UVs are not one-to-one: {report.describe(rig.face_groups)}")


def uv_signed_area2(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Twice the signed UV area of every triangle (positive and negative = the two orientations)."""
    a, b, c = uv[faces[:, 0]], uv[faces[:, 1]], uv[faces[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


class OverlapReport:
    """Where a UV layout overlaps itself: texel mask, regions (bounding boxes) and triangles involved."""

    def __init__(self, grid: int, overlap: np.ndarray, triangles: np.ndarray, regions: list[tuple]) -> None:
        self.grid = grid
        self.overlap = overlap  # (N, N) bool, row j = v in [j/N, (j+1)/N)
        self.triangles = triangles  # sorted triangle ids whose footprint covers an overlapping texel
        self.regions = regions  # [(texels, (u0, v0, u1, v1)), ...] largest first

    @property
    def texels(self) -> int:
        return int(self.overlap.sum())

    def groups(self, face_groups: dict[str, np.ndarray]) -> list[str]:
        """Names of the face groups (materials / primitives) that hold an overlapping triangle."""
        return [g for g, ids in face_groups.items() if np.isin(self.triangles, ids).any()]

    def describe(self, face_groups: dict[str, np.ndarray] | None = None) -> str:
        """One human-readable sentence: regions as UV bounding boxes, triangle ids, groups."""
        regs = "; ".join(
            f"u [{u0:.4f}, {u1:.4f}] x v [{v0:.4f}, {v1:.4f}] ({n} texels)" for n, (u0, v0, u1, v1) in self.regions[:4]
        )
        more = f" and {len(self.regions) - 4} more regions" if len(self.regions) > 4 else ""
        msg = (
            f"{self.texels} texels of a {self.grid}x{self.grid} UV grid are covered by more than one triangle, "
            f"in {len(self.regions)} region(s): {regs}{more}; {self.triangles.size} triangles involved: "
            f"{_ids(self.triangles, 12)}"
        )
        groups = self.groups(face_groups or {})
        if groups:
            msg += f"; face groups: {', '.join(groups)}"
        return msg


def uv_coverage(
    uv: np.ndarray, faces: np.ndarray, grid: int = 1024, skip: np.ndarray | None = None
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Count, per texel centre of a grid x grid UV raster, how many triangles cover it.

    Returns (coverage (N, N) int32, spans (tri, row, first, last)). Texel (j, i) has its centre at
    u = (i + 0.5) / N, v = (j + 0.5) / N. The fill rule is exact for shared edges (see module doc).
    N is halved while the triangles would span more than `MAX_SPANS` rows (memory bound); the
    coverage's shape tells the N used.
    """
    n = int(grid)
    tri = np.arange(len(faces))
    if skip is not None:
        tri = tri[~skip]
    uvt = uv[faces[tri]]
    height = np.ptp(uvt[..., 1], axis=1).sum()
    while n > 64 and height * n + len(tri) > MAX_SPANS:
        n //= 2
    p = uvt * n  # (T, 3, 2) pixel coords
    x, y = p[..., 0], p[..., 1]
    a2 = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (y[:, 1] - y[:, 0]) * (x[:, 2] - x[:, 0])
    keep = a2 != 0
    tri, x, y, a2 = tri[keep], x[keep], y[keep], a2[keep]
    orient = np.sign(a2)

    # rows whose centre Y = j + 0.5 may lie inside: ceil(ymin - 0.5) .. floor(ymax - 0.5)
    r0 = np.clip(np.ceil(y.min(axis=1) - 0.5), 0, n - 1).astype(np.int64)
    r1 = np.clip(np.floor(y.max(axis=1) - 0.5), -1, n - 1).astype(np.int64)
    nrows = np.maximum(r1 - r0 + 1, 0)
    rep = np.repeat(np.arange(len(tri)), nrows)
    offs = np.arange(rep.size) - np.repeat(np.cumsum(nrows) - nrows, nrows)
    row = r0[rep] + offs
    yc = row + 0.5

    first = np.zeros(rep.size, dtype=np.int64)
    last = np.full(rep.size, n - 1, dtype=np.int64)
    alive = np.ones(rep.size, dtype=bool)
    for e in range(3):
        ax, ay, bx, by = x[:, e], y[:, e], x[:, (e + 1) % 3], y[:, (e + 1) % 3]
        a_lo = (ax < bx) | ((ax == bx) & (ay < by))  # canonical order: lexicographic (x, y)
        lox, loy = np.where(a_lo, ax, bx), np.where(a_lo, ay, by)
        dx, dy = np.where(a_lo, bx - ax, ax - bx), np.where(a_lo, by - ay, ay - by)
        s = orient * np.where(a_lo, 1.0, -1.0)  # interior side of the canonical edge function
        # per row: E(X) = dx (Y - loy) - dy (X - lox); inside iff s E > 0, or E == 0 and s > 0
        s_r, dx_r, dy_r, lox_r, loy_r = s[rep], dx[rep], dy[rep], lox[rep], loy[rep]
        horiz = dy_r == 0
        e_h = dx_r * (yc - loy_r)
        alive &= ~horiz | (s_r * e_h > 0) | ((e_h == 0) & (s_r > 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            xs = lox_r + dx_r * (yc - loy_r) / dy_r  # E(xs) = 0
        xs = np.where(horiz, 0.0, xs) - 0.5  # compare sample index i against X* - 0.5 (exact)
        tie = s_r > 0
        lower = (s_r * dy_r < 0) & ~horiz  # inside: X > X* (or >= on a tie)
        upper = (s_r * dy_r > 0) & ~horiz  # inside: X < X* (or <= on a tie)
        lb = np.where(tie, np.ceil(xs), np.floor(xs) + 1)
        ub = np.where(tie, np.floor(xs), np.ceil(xs) - 1)
        lb = np.clip(lb, -1, n + 1).astype(np.int64)
        ub = np.clip(ub, -2, n).astype(np.int64)
        first = np.where(lower, np.maximum(first, lb), first)
        last = np.where(upper, np.minimum(last, ub), last)
    alive &= first <= last
    tri_s, row_s, first_s, last_s = tri[rep[alive]], row[alive], first[alive], last[alive]

    w = n + 1
    diff = np.bincount(row_s * w + first_s, minlength=n * w) - np.bincount(row_s * w + last_s + 1, minlength=n * w)
    cov = np.cumsum(diff.reshape(n, w), axis=1)[:, :n].astype(np.int32)
    return cov, (tri_s, row_s, first_s, last_s)


def uv_overlap(
    uv: np.ndarray, faces: np.ndarray, grid: int = 1024, skip: np.ndarray | None = None
) -> OverlapReport | None:
    """Find texels covered by more than one UV triangle; None when the layout is one-to-one."""
    cov, (tri, row, first, last) = uv_coverage(uv, faces, grid, skip)
    over = cov > 1
    if not over.any():
        return None
    n = cov.shape[0]
    pre = np.zeros((n, n + 1), dtype=np.int64)
    np.cumsum(over, axis=1, out=pre[:, 1:])
    hit = pre[row, last + 1] - pre[row, first] > 0
    triangles = np.unique(tri[hit])
    from scipy import ndimage  # local: validation of a clean rig never needs it

    labels, count = ndimage.label(over, structure=np.ones((3, 3)))
    regions = []
    for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
        texels = int((labels[sl] == lab).sum())
        rows, cols = sl
        regions.append((texels, (cols.start / n, rows.start / n, cols.stop / n, rows.stop / n)))
    regions.sort(key=lambda r: -r[0])
    return OverlapReport(n, over, triangles, regions)


def uv_islands(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Island label per face (faces connected through shared vertices, i.e. UV charts); labels 0..n-1."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, dtype=np.int64)
    a = np.concatenate([f[:, 0], f[:, 1]])
    b = np.concatenate([f[:, 1], f[:, 2]])
    graph = coo_matrix((np.ones(a.size), (a, b)), shape=(n_vertices, n_vertices))
    _, labels = connected_components(graph, directed=False)
    _, face_labels = np.unique(labels[f[:, 0]], return_inverse=True)
    return face_labels
