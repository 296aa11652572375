"""A light fixed in the world, estimated from a key's texture: one more column of the shading basis.

The normals' polynomials (metric.normal_monomials) follow smooth shading, but a directional light's
clamped cosine has a kink at the terminator (where the lit side meets the ambient one) that no low degree
follows. On a face lit by a key light fixed in the world, a lip that puckers or turns moves its texels
across that kink, and the shading change left over reads as motion. A key's log texture is the albedo's
log plus the shading's: fitting it with log(1 + ratio max(0, n . l)) over the key's world normals finds
the light (a direction and the direct light's strength over the ambient's) that explains most of it. Each
texture of the run then gets that light's shading at its own normals as a basis column, so the shading
change the light makes, kink and all, is projected out with the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

# candidate strengths of the direct light over the ambient (a coarse grid, refined after)
RATIOS = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
N_DIRECTIONS = 300  # candidate directions, spread evenly over the sphere
MIN_R2 = 0.2  # a fit that explains less of the key's log luminance than this is no light: no column
FIT_TEXELS = 4000  # the fit uses at most this many of the seen texels, evenly strided (three numbers to find)
ROUND_DIRECTION = 4  # decimals the fitted direction's components keep (1e-4: under 0.01 deg)
ROUND_RATIO = 4  # significant digits the fitted ratio keeps


@dataclass(frozen=True)
class KeyLight:
    """A distant light and an ambient one: `direction` (3,) towards the light in world space (unit),
    `ratio` the direct light's strength over the ambient's, `r2` the share of the key's log luminance it
    explains."""

    direction: tuple[float, float, float]
    ratio: float
    r2: float

    def column(self, world_normals: np.ndarray) -> np.ndarray:
        """The log shading (N,) this light gives unit normals (N, 3) in world space, up to a constant."""
        cos = np.asarray(world_normals, dtype=np.float64) @ np.asarray(self.direction)
        return np.log1p(self.ratio * np.maximum(cos, 0.0))

    def to_dict(self) -> dict[str, object]:
        """A JSON-ready dict of the light."""
        return {"direction": [round(float(x), 6) for x in self.direction], "ratio": round(float(self.ratio), 6),
                "r2": round(float(self.r2), 6)}


def sphere_directions(n: int) -> np.ndarray:
    """n unit vectors (n, 3) spread evenly over the sphere (a Fibonacci lattice: deterministic)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def _explained(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per column of x (N, K) the share of y's weighted variance a fit y ~ a + b x with b > 0 explains (K,)."""
    wsum = w.sum()
    xm = (w @ x) / wsum
    ym = float(w @ y) / wsum
    xc = x - xm
    yc = y - ym
    sxy = (w * yc) @ xc
    sxx = w @ (xc * xc)
    syy = float(w @ (yc * yc))
    r2 = np.where((sxy > 0) & (sxx > 0), sxy * sxy / np.maximum(sxx * syy, 1e-300), 0.0)
    return r2


def estimate_light(log_rgb: np.ndarray, seen: np.ndarray, weight: np.ndarray, world_normals: np.ndarray
                   ) -> KeyLight | None:
    """The light that best explains a key's log texture (N, 3) on the texels it sees (`seen`, weighted by
    `weight`), or None when no light explains a fifth of it (a flat-lit or unlit key: no column is added).

    A grid of directions and strengths first, then least squares from the best of it; the albedo's own pattern
    is what is left unexplained (skin is near uniform at the scale of the shading)."""
    use = np.flatnonzero(seen & (weight > 0))
    if len(use) < 100:
        return None
    use = use[::-(-len(use) // FIT_TEXELS)]
    y = np.asarray(log_rgb, dtype=np.float64)[use].mean(axis=1)
    w = np.asarray(weight, dtype=np.float64)[use] ** 2
    n = np.asarray(world_normals, dtype=np.float64)[use]
    dirs = sphere_directions(N_DIRECTIONS)
    cos = np.maximum(n @ dirs.T, 0.0)  # (N, D)
    best = (-1.0, dirs[0], RATIOS[0])
    for ratio in RATIOS:
        r2 = _explained(np.log1p(ratio * cos), y, w)
        j = int(np.argmax(r2))
        if r2[j] > best[0]:
            best = (float(r2[j]), dirs[j], ratio)
    if best[0] <= 0:
        return None
    sw = np.sqrt(w)

    def residual(p: np.ndarray) -> np.ndarray:
        d = _unit(p[:3])
        x = np.log1p(np.exp(p[3]) * np.maximum(n @ d, 0.0))
        a = np.stack([np.ones_like(x), x], 1) * sw[:, None]
        coef, *_ = np.linalg.lstsq(a, y * sw, rcond=None)
        return a @ coef - y * sw

    start = np.concatenate([best[1], [np.log(best[2])]])
    # converged tightly, then rounded: two solves of one shot whose textures differ in the last bits (the whole
    # shot against its segments solved apart, another process's sums) find the same light to the last digit
    fit = least_squares(residual, start, method="lm", max_nfev=1000, ftol=1e-14, xtol=1e-14, gtol=1e-14)
    d = _unit(np.round(_unit(fit.x[:3]), ROUND_DIRECTION))
    ratio = float(np.exp(np.clip(fit.x[3], np.log(1e-3), np.log(1e3))))
    ratio = float(np.format_float_positional(ratio, precision=ROUND_RATIO, unique=False, fractional=False))
    r2 = float(_explained(np.log1p(ratio * np.maximum(n @ d, 0.0))[:, None], y, w)[0])
    if r2 < best[0]:  # the refinement cannot lose what the grid found
        d, ratio, r2 = best[1], float(best[2]), best[0]
    if r2 < MIN_R2:
        return None
    return KeyLight((float(d[0]), float(d[1]), float(d[2])), ratio, round(r2, 6))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)
