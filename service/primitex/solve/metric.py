"""The paper's texture metric, with our additions, reduced to the normal equations.

For a reference texture A and a candidate B (texel samples of one pyramid level):

* valid set V = valid(A) & valid(B) & weight > 0;
* each texture is centred by its own per-channel mean over V and divided by its own per-channel
  standard deviation (true normalised cross-correlation: a global gain between the frames, e.g. a
  lighting drift, costs nothing; the paper pools one sigma over both frames, which does not cancel a
  gain). The sigmas are fixed for the level's solve, so the solver cannot win by changing contrast;
* residual r = w (A' - B') / sqrt(N), N = the number of texels A sees (cost is a mean square);
* valid-set shrinkage (the paper's future work 3): a texel A sees but B does not costs `hidden_cost`
  (in the same normalised units) instead of vanishing from the sum, so hiding texels is no way to
  lower the cost.

Everything is accumulated straight into J^T J, J^T r and the cost: the per-texel Jacobian never has
to be stored for more than one reference at a time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Reference:
    """A reference texture on a texel list: colours (N, 3), validity (N,) and its weight in the cost."""

    rgb: np.ndarray
    valid: np.ndarray
    weight: float = 1.0


@dataclass
class NormalEquations:
    """J^T J, J^T r and cost (sum of squares) of a least-squares problem, plus bookkeeping."""

    jtj: np.ndarray
    jtr: np.ndarray
    cost: float
    n_valid: int = 0
    n_seen: int = 0

    @classmethod
    def zeros(cls, n: int) -> NormalEquations:
        return cls(np.zeros((n, n)), np.zeros(n), 0.0)

    def add(self, other: NormalEquations) -> None:
        if other.jtj.size:
            self.jtj += other.jtj
            self.jtr += other.jtr
        self.cost += other.cost
        self.n_valid += other.n_valid
        self.n_seen += other.n_seen


def texture_sigmas(a: np.ndarray, b: np.ndarray, both: np.ndarray) -> np.ndarray:
    """Per-channel standard deviations (2, 3) of A and of B over the common valid set."""
    if both.sum() < 2:
        return np.ones((2, a.shape[1]))
    s = np.stack([a[both].std(0), b[both].std(0)])
    return np.maximum(s, 1e-6)


def accumulate(ref: Reference, rgb: np.ndarray, valid: np.ndarray, weight: np.ndarray, sigma: np.ndarray,
               jac: np.ndarray | None, hidden_cost: float) -> NormalEquations:
    """Normal equations of one reference against candidate samples.

    rgb (N, 3), valid (N,) bool, weight (N,) mask weights, sigma (2, 3) the sigmas of A and B,
    jac (N, 3, P) = dB/dtheta (None: cost only).
    """
    seen = ref.valid & (weight > 0)
    both = seen & valid
    hidden = seen & ~valid
    n_seen = int(seen.sum())
    p = 0 if jac is None else jac.shape[2]
    out = NormalEquations.zeros(p)
    out.n_valid, out.n_seen = int(both.sum()), n_seen
    if n_seen == 0 or out.n_valid == 0:
        return out
    scale = np.sqrt(ref.weight / (3.0 * n_seen))
    sa, sb = sigma[0], sigma[1]
    w = weight[both][:, None] * scale  # (M, 1)
    a, b = ref.rgb[both], rgb[both]
    r = w * ((a - a.mean(0)) / sa - (b - b.mean(0)) / sb)  # (M, 3)
    wh = weight[hidden] * scale * hidden_cost
    out.cost = float(np.sum(r * r) + 3.0 * np.sum(wh * wh))
    if jac is not None:
        jb = jac[both]  # (M, 3, P) float32
        jb -= jb.mean(0, keepdims=True)  # the mean of B over V moves with theta too
        jb *= (w / sb[None, :])[:, :, None].astype(np.float32)
        jr = jb.reshape(-1, p)  # -dr/dtheta
        out.jtj = (jr.T @ jr).astype(np.float64)
        out.jtr = -(jr.T @ r.reshape(-1).astype(np.float32)).astype(np.float64)
    return out


def compress(ne: NormalEquations) -> tuple[np.ndarray, np.ndarray]:
    """An (n+1)-row least-squares problem (r~, J~) with the same cost, J^T J and J^T r.

    ||r~ + J~ d||^2 equals the Gauss-Newton model ||r + J d||^2 of the full problem for every step d,
    so MINPACK's Levenberg-Marquardt takes exactly the steps it would take on millions of residuals,
    while only ever seeing n+1 of them.
    """
    n = len(ne.jtr)
    s, u = np.linalg.eigh(0.5 * (ne.jtj + ne.jtj.T))
    s = np.maximum(s, 0.0)
    keep = s > 1e-12 * max(float(s.max(initial=0.0)), 1e-300)
    root = np.sqrt(s)
    jt = np.zeros((n + 1, n))
    jt[:n] = root[:, None] * u.T
    rt = np.zeros(n + 1)
    proj = u.T @ ne.jtr
    rt[:n] = np.where(keep, proj / np.where(keep, root, 1.0), 0.0)
    rt[n] = np.sqrt(max(ne.cost - float(rt[:n] @ rt[:n]), 0.0))
    return rt, jt
