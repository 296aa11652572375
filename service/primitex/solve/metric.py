"""The paper's texture metric, with our additions, reduced to the normal equations.

For a reference texture A and a candidate B (texel samples of one pyramid level):

* valid set V = valid(A) & valid(B) & weight > 0;
* each texture is centred by its own per-channel mean over V (weighted by the squared texel weights,
  so the offset removed is the one that fits best in the weighted sum; with 0/1 weights, the plain
  mean) and divided by its own per-channel standard deviation (true normalised cross-correlation: a
  global gain between the frames, e.g. a lighting drift, costs nothing; the paper pools one sigma
  over both frames, which does not cancel a gain). The sigmas are fixed for the level's solve, so the
  solver cannot win by changing contrast;
* residual r = w (A' - B') / sqrt(N), N = the number of texels A sees (cost is a mean square);
* valid-set shrinkage (the paper's future work 3): a texel A sees but B does not costs `hidden_cost`
  (in the same normalised units) instead of vanishing from the sum, so hiding texels is no way to
  lower the cost.

Everything is accumulated straight into J^T J, J^T r and the cost: the per-texel Jacobian never has
to be stored for more than one reference at a time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

LIVE_FRACTION = 0.9  # the Jacobian sums leave out the texels that add nothing when they are more than a tenth


@dataclass
class Reference:
    """A reference texture on a texel list: colours (N, 3), validity (N,) and its weight in the cost."""

    rgb: np.ndarray
    valid: np.ndarray
    weight: float = 1.0
    # the texels' rest-frame unit normals (N, 3) at the reference's controls, for the shading basis's normal
    # columns (SolveSettings.shading_normals); None: not made
    normals: np.ndarray | None = None
    # normal_monomials of `normals` by degree, made on first use; shared by the copies `replace` makes (a run's key
    # is matched at every frame)
    monomials: dict[int, np.ndarray] = field(default_factory=dict, repr=False, compare=False)
    # the run's key light's log shading (N,) at the reference's controls (solve/light.py), a shading basis column;
    # None: no light estimated
    light: np.ndarray | None = None

    def normal_monomials(self, degree: int) -> np.ndarray:
        """`normal_monomials` of this reference's normals (cached)."""
        if self.normals is None:
            raise ValueError("this reference was made without its normals")
        if degree not in self.monomials:
            self.monomials[degree] = normal_monomials(self.normals, degree)
        return self.monomials[degree]


# a shading basis (N, K) with orthonormal columns (`orthonormal_basis`) for every reference, or one per reference
# (with the normal columns), or None
Basis = np.ndarray | Sequence[np.ndarray] | None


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


def texture_sigmas(a: np.ndarray, b: np.ndarray, both: np.ndarray, weight: np.ndarray | None = None,
                   basis: np.ndarray | None = None) -> np.ndarray:
    """Per-channel standard deviations (2, 3) of A and of B over the common valid set (weighted by the
    squared texel weights when given, as the centring is; 0/1 weights give the plain deviations).

    With a shading `basis` (N, K; orthonormal columns) the deviations are those left once each texture's
    projection onto the basis is removed (what the metric compares)."""
    if both.sum() < 2:
        return np.ones((2, a.shape[1]))
    if basis is not None:
        w2 = np.where(both, 1.0 if weight is None else weight, 0.0) ** 2
        root = weighted_inverse_root(basis, w2)
        if root is not None:
            wsum = w2.sum()
            out = []
            for x in (a, b):
                res = x - project(basis, root, w2, x)
                out.append(np.sqrt(np.maximum((w2 @ (res * res)) / wsum, 0.0)))
            return np.maximum(np.stack(out), 1e-6)
    w2 = None if weight is None else weight[both] ** 2
    s = np.stack([_weighted_std(a[both], w2), _weighted_std(b[both], w2)])
    return np.maximum(s, 1e-6)


def basis_of(basis: Basis, i: int) -> np.ndarray | None:
    """Reference i's shading basis: `basis` itself (one for every reference), or its i-th entry (one each)."""
    if basis is None or isinstance(basis, np.ndarray):
        return basis
    return basis[i]


def orthonormal_basis(basis: np.ndarray, rtol: float = 1e-9, against: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal columns spanning `basis`'s (N, K), made once per level so that each evaluation's weighting is
    cheap (`weighted_inverse_root`). With `against` (N, J), an orthonormal basis already made, the result is
    `against` followed by the columns of `basis`'s part outside its span. Directions whose share of the largest
    column's energy is below rtol are dropped (monomials of unit normals are dependent on the sphere, and a
    reference's normals are mostly the frame's)."""
    b = np.asarray(basis, dtype=np.float64)
    scale = float(np.max(np.einsum("nk,nk->k", b, b), initial=0.0))
    if scale <= 0:
        return np.zeros((len(b), 0)) if against is None else against
    if against is not None and against.shape[1]:
        for _ in range(2):  # classical Gram-Schmidt twice: orthogonal to rounding
            b = b - against @ (against.T @ b)
    evals, evecs = np.linalg.eigh((b.T @ b) / scale)
    keep = evals > rtol
    b = b @ (evecs[:, keep] / np.sqrt(evals[keep] * scale))
    evals, evecs = np.linalg.eigh(b.T @ b)  # near I: a second pass makes Q^T Q = I to rounding
    b = b @ (evecs / np.sqrt(evals))
    return b if against is None else np.hstack([against, b])


def weighted_gram(q: np.ndarray, w2: np.ndarray, known: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Q^T diag(w2) Q for an orthonormal basis Q (N, r), from the rows whose weight differs from a known Gram's:
    `known` (G0, b2) with G0 = Q^T diag(b2) Q, or (default) I with the weights all 1. A reference's own weights
    (where it sees) are known once a level, so an evaluation pays only for the few texels the candidate hides."""
    g0, b2 = (np.eye(q.shape[1]), None) if known is None else known
    rows = np.flatnonzero(w2 != 1.0) if b2 is None else np.flatnonzero(w2 != b2)
    if rows.size == 0:
        return g0.copy()
    qd = q[rows]
    delta = w2[rows] - (1.0 if b2 is None else b2[rows])
    return g0 + qd.T @ (delta[:, None] * qd)


def weighted_inverse_root(q: np.ndarray, w2: np.ndarray, known: tuple[np.ndarray, np.ndarray] | None = None
                          ) -> np.ndarray | None:
    """M (r, r') with (Q M)^T diag(w2) (Q M) = I for an orthonormal basis Q (N, r): Q M is the basis made
    orthonormal under the weights, without forming it. Q^T diag(w2) Q is I less the texels whose weight is not 1
    (the few a reference or the candidate does not see, with 0/1 weights), so it costs those rows only, or fewer
    with a `known` Gram (weighted_gram). Directions the weighted texels cannot tell apart are dropped; None when
    none is left."""
    if q.shape[1] == 0:
        return None
    g = weighted_gram(q, w2, known)
    evals, evecs = np.linalg.eigh(0.5 * (g + g.T))
    # relative to the largest, as a Gram's rounding is; and above what I - (sum) rounds to (weights are at most 1)
    keep = evals > max(1e-9 * float(evals[-1]), 1e-12)
    if not keep.any():
        return None
    return evecs[:, keep] / np.sqrt(evals[keep])


def reference_weights(ref: Reference, weight: np.ndarray) -> np.ndarray:
    """The squared texel weights of a reference against a candidate that sees every texel (the metric's w2 where
    the reference sees): what `weighted_gram`'s known Gram is made with."""
    return np.where(ref.valid & (weight > 0), weight, 0.0) ** 2


def project(q: np.ndarray, root: np.ndarray, w2: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The weighted projection of x (N, C) onto the basis Q (orthonormal; `root` its weighted inverse root)."""
    return q @ (root @ (root.T @ (q.T @ (w2[:, None] * x))))


def shading_basis(normals: np.ndarray) -> np.ndarray:
    """Real spherical harmonics up to band 2 (9 columns, unnormalised) of unit normals (N, 3).

    Lambertian shading under any distant light is within a few percent of this span (Ramamoorthi and
    Hanrahan 2001), and the span is the same for every rotation of the normals, so a basis made from the
    rest pose holds for any head turn: projecting it out removes shading change without using the pose.
    """
    x, y, z = (normals[:, i].astype(np.float64) for i in range(3))
    return np.stack([np.ones_like(x), x, y, z, x * y, y * z, x * z, x * x - y * y, 3.0 * z * z - 1.0], 1)


def normal_monomials(normals: np.ndarray, degree: int) -> np.ndarray:
    """Every monomial x^a y^b z^c of the unit normals (N, 3) with 1 <= a + b + c <= degree (the constant left out:
    the shading basis has it). On the sphere they span the spherical harmonics up to band `degree`: shading that
    a band-2 basis misses near the terminator (an attached shadow's edge) is within band 3 or 4's reach. The
    first three columns are x, y, z."""
    n = normals.astype(np.float64)
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    made: dict[tuple[int, int, int], np.ndarray] = {(0, 0, 0): np.ones(len(n))}
    cols = []
    for total in range(1, degree + 1):
        for a in range(total, -1, -1):
            for b in range(total - a, -1, -1):
                c = total - a - b  # each monomial one product from one of the degree before
                col = made[a - 1, b, c] * x if a else made[a, b - 1, c] * y if b else made[a, b, c - 1] * z
                made[a, b, c] = col
                cols.append(col)
    return np.stack(cols, 1)


def _weighted_std(x: np.ndarray, w2: np.ndarray | None) -> np.ndarray:
    if w2 is None:
        return x.std(0)
    mean = (w2 @ x) / w2.sum()
    return np.sqrt(np.maximum((w2 @ (x - mean) ** 2) / w2.sum(), 0.0))


def sigmas_from_stats(stats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sigmas (2, 3) and the residual offset (3,) from texstats.comp's 13 sums (one reference)."""
    w = stats[0]
    if w <= 0:
        return np.ones((2, 3)), np.zeros(3)
    per = stats[1:].reshape(3, 4) / w  # rows: channels; columns: mean a, mean a^2, mean b, mean b^2
    sa = np.sqrt(np.maximum(per[:, 1] - per[:, 0] ** 2, 0.0))
    sb = np.sqrt(np.maximum(per[:, 3] - per[:, 2] ** 2, 0.0))
    sig = np.maximum(np.stack([sa, sb]), 1e-6)
    return sig, per[:, 0] / sig[0] - per[:, 2] / sig[1]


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
    wv = weight[both]
    w = wv[:, None] * scale  # (M, 1)
    w2 = (wv * wv) / np.sum(wv * wv)  # centring weights: the offset that best fits in the weighted sum
    d = ref.rgb[both] / sa - rgb[both] / sb
    r = w * (d - w2 @ d)  # (M, 3)
    wh = weight[hidden] * scale * hidden_cost
    out.cost = float(np.sum(r * r) + 3.0 * np.sum(wh * wh))
    if jac is not None:
        jb = jac[both]  # (M, 3, P) float32
        jb -= np.tensordot(w2.astype(np.float32), jb, axes=1)[None]  # the mean of B over V moves with theta too
        jb *= (w / sb[None, :])[:, :, None].astype(np.float32)
        jr = jb.reshape(-1, p)  # -dr/dtheta
        out.jtj = (jr.T @ jr).astype(np.float64)
        out.jtr = -(jr.T @ r.reshape(-1).astype(np.float32)).astype(np.float64)
    return out


@dataclass
class _RefResidual:
    """One reference's weighted residual r (N, 3) and what its Jacobian sums need (see _residual_sums)."""

    r: np.ndarray
    wv: np.ndarray  # texel weights on the common valid set, 0 elsewhere
    s2: float  # the reference's weight / (3 N_seen)
    sb: np.ndarray  # sigmas of B (3,)
    q: np.ndarray | None = None  # the shading basis (N, K, orthonormal), or None: centring alone
    root: np.ndarray | None = None  # its inverse root under this reference's weights (K, K'; weighted_inverse_root)


class ResidualSums:
    """The residuals of one evaluation against every reference; `weights()` gives the Jacobian weights."""

    def __init__(self, n: int, parts: list[_RefResidual]):
        self.n, self.parts = n, parts

    def weights(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[int, np.ndarray | None]], np.ndarray]:
        """Per texel and channel the Jacobian weights Omega and the weighted residual R (both summed over the
        references), and the projection's terms: the weights U (N, K) whose sums U^T j are removed from J^T J,
        per reference its block of U's columns (their count, and the inverse root M that turns the block's sums
        into whitened ones, or None), and per whitened sum its correction factors (3,).

        J^T J of one reference is s2 / sb^2 (j^T W2 j - (Psi^T W2 j)^T (Psi^T W2 j)) per channel, Psi = Q M: with
        the constant alone (centring) Psi = 1 / sqrt(sum w2)."""
        omega = np.zeros((self.n, 3))
        big_r = np.zeros((self.n, 3))
        blocks, corr = [], []
        widths = [1 if part.q is None or part.root is None else part.q.shape[1] for part in self.parts]
        u = np.empty((self.n, sum(widths)), np.float32)  # each block written in place (float64 products, rounded)
        at = 0
        for part, width in zip(self.parts, widths, strict=True):
            w2 = part.wv * part.wv
            inv_sb = 1.0 / part.sb
            omega += (part.s2 * w2)[:, None] * (inv_sb * inv_sb)[None, :]
            big_r += (np.sqrt(part.s2) * part.wv)[:, None] * part.r * inv_sb[None, :]
            c = part.s2 * inv_sb * inv_sb  # (3,)
            if part.q is None or part.root is None:
                u[:, at] = w2 / np.sqrt(w2.sum())
                blocks.append((1, None))
                corr.append(c[None, :])
            else:
                np.multiply(w2[:, None], part.q, out=u[:, at:at + width], casting="same_kind")
                blocks.append((width, part.root))
                corr.append(np.repeat(c[None, :], part.root.shape[1], axis=0))
            at += width
        return omega, big_r, u, blocks, np.vstack(corr) if corr else np.zeros((0, 3))


def _whitened_means(raw: np.ndarray, blocks: list[tuple[int, np.ndarray | None]]) -> np.ndarray:
    """The sums U^T j (K, 3, P) per reference block turned into whitened ones (M^T U^T j)."""
    out, at = [], 0
    for width, root in blocks:
        part = raw[at:at + width].astype(np.float64)
        at += width
        out.append(part if root is None else np.tensordot(root.T, part, axes=1))
    return np.concatenate(out) if out else raw[:0].astype(np.float64)


def _residual_sums(refs: list[Reference], rgb: np.ndarray, valid: np.ndarray, weight: np.ndarray,
                   sigmas: list[np.ndarray], hidden_cost: float, out: NormalEquations,
                   basis: Basis = None, grams: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None
                   ) -> ResidualSums:
    """Cost and counts into `out`, and each reference's residuals for the Jacobian sums.

    Each reference's difference is centred (its weighted mean removed) or, with a shading `basis` (N, K),
    has its weighted projection onto the basis removed (smooth shading change between the frames costs
    nothing). `grams`: per reference its basis's known Gram under `reference_weights` (or None), which makes
    each evaluation's whitening cheaper."""
    parts = []
    for i, (ref, sigma) in enumerate(zip(refs, sigmas, strict=True)):
        seen = ref.valid & (weight > 0)
        both = seen & valid
        n_seen, n_valid = int(np.count_nonzero(seen)), int(np.count_nonzero(both))
        out.n_seen += n_seen
        out.n_valid += n_valid
        if n_seen == 0 or n_valid == 0:
            continue
        s2 = ref.weight / (3.0 * n_seen)
        sa, sb = sigma[0], sigma[1]
        wv = np.where(both, weight, 0.0)
        w2 = wv * wv
        d = ref.rgb * (1.0 / sa) - rgb * (1.0 / sb)
        own = basis_of(basis, i)
        root = None if own is None else weighted_inverse_root(own, w2, None if grams is None else grams[i])
        if root is None:
            d -= (w2 @ d) / w2.sum()
        else:
            d -= project(own, root, w2, d)
        r = (np.sqrt(s2) * wv)[:, None] * d  # zero outside V
        hidden_w = weight[seen & ~valid]
        out.cost += float(np.dot(r.ravel(), r.ravel()) + 3.0 * s2 * hidden_cost ** 2 * np.dot(hidden_w, hidden_w))
        parts.append(_RefResidual(r, wv, s2, sb, own, root))
    return ResidualSums(len(rgb), parts)


def accumulate_refs(refs: list[Reference], rgb: np.ndarray, valid: np.ndarray, weight: np.ndarray,
                    sigmas: list[np.ndarray], jac: np.ndarray | None, hidden_cost: float,
                    basis: Basis = None) -> NormalEquations:
    """The sum of `accumulate` over several references, with one pass over the Jacobian for all of them.

    J^T J = sum_ic Omega_ic j_ic j_ic^T - sum_qc W_qc / sb_qc^2 m_qc m_qc^T with Omega_ic = sum_q s_q^2
    w_qi^2 / sb_qc^2 (one GEMM for every reference) and m_qc the weighted means of j; J^T r needs no
    centring term, since each reference's residuals have zero weighted mean per channel.
    """
    p = 0 if jac is None else jac.shape[2]
    out = NormalEquations.zeros(p)
    omega, big_r, u, blocks, corr = _residual_sums(refs, rgb, valid, weight, sigmas, hidden_cost, out, basis).weights()
    if jac is None or not blocks:
        return out
    # one GEMM gives J^T J and J^T r: [sqrt(Omega) j | R / sqrt(Omega)]^T [sqrt(Omega) j | ...]
    root = np.sqrt(omega)
    aug = np.empty((len(rgb), 3, p + 1), dtype=np.float32)
    np.multiply(jac, root.astype(np.float32)[:, :, None], out=aug[:, :, :p])
    aug[:, :, p] = np.divide(big_r, root, out=np.zeros_like(big_r), where=root > 0)
    means = (u.T @ jac.reshape(len(rgb), 3 * p)).reshape(u.shape[1], 3, p)
    return _finish(out, aug, _whitened_means(means, blocks), corr)


def accumulate_factored(refs: list[Reference], rgb: np.ndarray, valid: np.ndarray, weight: np.ndarray,
                        sigmas: list[np.ndarray], grad: np.ndarray, dx: np.ndarray, hidden_cost: float,
                        basis: Basis = None) -> NormalEquations:
    """`accumulate_refs` for a Jacobian that factors per texel as j_i = grad_i (3x3) @ dx_i (3xP).

    The weights go onto the 3x3 factor (sqrt(Omega) grad, 9 numbers a texel) before one batched product,
    and the means come from one GEMM over dx: the (N, 3, P) Jacobian is never formed unweighted.
    """
    out = NormalEquations.zeros(dx.shape[2])
    sums = _residual_sums(refs, rgb, valid, weight, sigmas, hidden_cost, out, basis)
    return factored_jacobian_sums(out, sums, grad, dx)


def residual_sums(refs: list[Reference], rgb: np.ndarray, valid: np.ndarray, weight: np.ndarray,
                  sigmas: list[np.ndarray], hidden_cost: float, n_params: int, basis: Basis = None,
                  grams: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None
                  ) -> tuple[NormalEquations, ResidualSums]:
    """The cost and counts of `accumulate_refs` alone (J^T J, J^T r zero), and what `factored_jacobian_sums`
    needs to add them later: LM's rejected and last trial steps never pay for their Jacobian."""
    out = NormalEquations.zeros(n_params)
    return out, _residual_sums(refs, rgb, valid, weight, sigmas, hidden_cost, out, basis, grams)


def factored_jacobian_sums(out: NormalEquations, sums: ResidualSums, grad: np.ndarray, dx: np.ndarray
                           ) -> NormalEquations:
    """J^T J and J^T r of `accumulate_factored` into `out` (which holds the cost from `residual_sums`)."""
    omega, big_r, u, blocks, corr = sums.weights()
    if not blocks:
        return out
    p = dx.shape[2]
    live = np.flatnonzero(omega.any(axis=1))  # texels no reference compares (hidden, or unseen) add nothing
    if len(live) < LIVE_FRACTION * len(omega):
        omega, big_r, u, grad, dx = omega[live], big_r[live], u[live], grad[live], dx[live]
    n = len(omega)
    root = np.sqrt(omega)
    jac = np.matmul(grad, dx)  # (N, 3, P): dB/dtheta per texel and channel, float32
    aug = np.empty((n, 3, p + 1), dtype=np.float32)
    np.multiply(jac, root.astype(np.float32)[:, :, None], out=aug[:, :, :p])
    aug[:, :, p] = np.divide(big_r, root, out=np.zeros_like(big_r), where=root > 0)
    # m_kc = sum_i u_ki j_ic for every projection term k: one GEMM of U (N, K) with the Jacobian as (N, 3P)
    means = (u.T @ jac.reshape(n, 3 * p)).reshape(u.shape[1], 3, p)
    return _finish(out, aug, _whitened_means(means, blocks), corr)


def _finish(out: NormalEquations, aug: np.ndarray, means: np.ndarray, corr: np.ndarray) -> NormalEquations:
    p = aug.shape[2] - 1
    flat = aug.reshape(-1, p + 1)
    gram = (flat.T @ flat).astype(np.float64)
    # the projection's terms, sum_kc corr_kc m_kc m_kc^T, as one product of the scaled means
    scaled = (means.astype(np.float64) * np.sqrt(np.asarray(corr, dtype=np.float64))[:, :, None]).reshape(-1, p)
    out.jtj = gram[:p, :p] - scaled.T @ scaled
    out.jtr = -gram[:p, p]
    return out


GRAM_EXTRA = 6  # columns of a Gram row after the P Jacobian columns: e_r, e_g, e_b, d, hidden, count


def gram_rows(ref: Reference, rgb: np.ndarray, valid: np.ndarray, weight: np.ndarray, sigma: np.ndarray,
              jac: np.ndarray, hidden_cost: float, shift: np.ndarray | None = None) -> np.ndarray:
    """The rows Z (3N, P+6) whose Gram matrix Z^T Z holds all of `accumulate`'s sums (gram.comp's rows).

    Row (texel i, channel c): [w j / sb_c | w e_c | w (a_c / sa_c - b_c / sb_c - shift_c) | w hidden_cost
    if A sees i and B does not | 1 on channel 0 of a texel in V], w the texel weight where V holds it.
    The scale 1/sqrt(3 N_seen) and the reference's weight are applied by `from_gram`.
    """
    n, _, p = jac.shape
    seen = ref.valid & (weight > 0)
    both = seen & valid
    wb = np.where(both, weight, 0.0)
    sa, sb = sigma[0], sigma[1]
    sh = np.zeros(3) if shift is None else np.asarray(shift, dtype=np.float64)
    z = np.zeros((n, 3, p + GRAM_EXTRA))
    z[:, :, :p] = jac * (wb[:, None, None] / sb[None, :, None])
    for c in range(3):
        z[:, c, p + c] = wb
    z[:, :, p + 3] = wb[:, None] * (ref.rgb / sa - rgb / sb - sh)
    z[:, :, p + 4] = np.where(seen & ~valid, weight * hidden_cost, 0.0)[:, None]
    z[:, 0, p + 5] = both
    return z.reshape(3 * n, p + GRAM_EXTRA)


def from_gram(gram: np.ndarray, n_params: int, ref_weight: float, n_seen: int) -> NormalEquations:
    """`accumulate`'s normal equations from a Gram matrix of `gram_rows` (exact: centring included).

    With A = the Jacobian columns, E_c the channel indicators and D the d column:
    J^T J = A^T A - sum_c (A^T E_c)(A^T E_c)^T / W_c, J^T r = -(A^T D - sum_c A^T E_c (E_c^T D) / W_c),
    cost = D^T D - sum_c (E_c^T D)^2 / W_c + H^T H, where W_c = E_c^T E_c (weighted centring).
    """
    p = n_params
    out = NormalEquations.zeros(p)
    out.n_seen = int(n_seen)
    out.n_valid = int(round(gram[p + 5, p + 5]))
    if n_seen == 0 or out.n_valid == 0:
        return out
    s2 = ref_weight / (3.0 * n_seen)
    w = np.diagonal(gram)[p: p + 3]
    ch = np.flatnonzero(w > 0)  # the channels with weight (all three unless no texel is in V)
    ate = gram[:p, p + ch]  # (P, C)
    etd = gram[p + ch, p + 3]  # (C,)
    ate_w = ate / w[ch]
    out.jtj = s2 * (gram[:p, :p] - ate_w @ ate.T)
    out.jtr = -s2 * (gram[:p, p + 3] - ate_w @ etd)
    dtd = gram[p + 3, p + 3] - float(etd @ (etd / w[ch]))
    out.cost = float(s2 * (max(dtd, 0.0) + gram[p + 4, p + 4]))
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
