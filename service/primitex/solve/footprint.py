"""How many plate pixels a texel of a pyramid level spans, and the levels a plate can resolve.

A level finer than the plate gives the solve nothing new: once a texel is smaller than a fraction of a pixel,
the level samples the plate's finest mip, as the level before it already did. `resolvable_levels` leaves out
the levels whose texels span fewer than `min_texel_px` plate pixels, so 2048^2 is solved for 4K plates of a
close face and skipped for 720p ones.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..rig.model import Rig


def texel_footprint_px(rig: Rig, vertices: np.ndarray, tri: np.ndarray, depth: np.ndarray, valid: np.ndarray,
                       weights: np.ndarray, fx: float, size: int) -> float:
    """The weighted median, over the valid texels, of the plate pixels one texel side spans (no foreshortening).

    `tri` (N,) are the texels' triangles, `depth` (N,) their camera depths, `vertices` the posed mesh and
    `fx` the focal length in pixels; a texel of a `size`^2 level covers 1/size^2 of UV space, so its side is
    sqrt(world area / UV area of its triangle) / size metres. NaN when no texel is valid.
    """
    f = rig.faces[tri]
    p0, p1, p2 = (vertices[f[:, k]] for k in range(3))
    world = 0.5 * np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1)
    q0, q1, q2 = (rig.uvs[f[:, k]] for k in range(3))
    e1, e2 = q1 - q0, q2 - q0
    uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    use = valid & (weights > 0) & (uv > 0) & (depth > 0)
    if not use.any():
        return float("nan")
    side = np.sqrt(world[use] / uv[use]) / size
    px = fx * side / depth[use]
    order = np.argsort(px)
    cum = np.cumsum(weights[use][order])
    return float(px[order][np.searchsorted(cum, 0.5 * cum[-1])])


def resolvable_levels(levels: Sequence[int], coarsest_px: float, min_texel_px: float) -> tuple[int, ...]:
    """`levels` (coarse to fine) less those whose texels span fewer than `min_texel_px` plate pixels, given
    the coarsest level's footprint `coarsest_px` (a texel's side halves as the size doubles). The coarsest is
    always kept; 0, or an unknown footprint, keeps them all."""
    levels = tuple(levels)
    if min_texel_px <= 0 or not np.isfinite(coarsest_px):
        return levels
    return levels[:1] + tuple(t for t in levels[1:] if coarsest_px * levels[0] / t >= min_texel_px)
