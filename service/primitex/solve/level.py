"""One pyramid level of one frame: Levenberg-Marquardt on the texture metric with the analytic Jacobian.

The texels of a level are fixed (UVs never move), so each texel's triangle and barycentrics are known
once and for all and its surface point is X(theta) = sum_i b_i V_i(theta). The Jacobian of a texel's
colour is then (DESIGN.md, "Jacobian")

    dB/dtheta_k = grad I(pi(X)) . J_pi(X) . dX/dtheta_k,

where the GPU supplies grad I . J_pi (dI/dX, per channel) and dX/dtheta_k comes from the rig: the
blendshape deltas interpolated at the texel (precomputed per level) rotated by the head rotation, or
the rigid motion's derivative. One GPU pass gives the cost and the whole Jacobian.

Solver paths (`SolveSettings.solver`): "scipy" reads the samples back, reduces them with numpy and runs
scipy's MINPACK LM on the compressed problem (the reference); "gpu" reduces J^T J, J^T r and the cost on
the GPU (gl/gram.py) and runs our own LM on the normal equations (Marquardt scaling, Nielsen's damping
update, MINPACK's stopping rules); "cpu" is our LM on numpy's sums. "auto" is gpu on a hardware GPU and
cpu on llvmpipe, where numpy's BLAS beats the software rasteriser's compute shaders
(benchmarks/bench_solver.py).

Our LM keeps the controls inside their ranges at every step ("projected" bounds) and asks an evaluation
for its Jacobian sums only when it goes on from that step (`Evaluation.complete`), so rejected and final
steps cost one texel pass and the residuals, not the Jacobian. On the gpu path the LM itself runs on the
GPU too (gl/lm.py, `SolveSettings.gpu_lm`): the host queues a whole level and reads its result once.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ..gl.context import renderer_name, software_renderer
from ..gl.gram import MAX_PARAMS, GramReducer
from ..gl.lm import MAX_THETA as GPU_LM_MAX_THETA
from ..gl.lm import GpuLevelLM, LevelProblem
from ..gl.programs import ShaderError
from ..gl.projector import Projector
from ..rig.model import Rig
from .level_data import LevelData, gram_columns, gram_layout, robust_weights, texel_dx
from .light import KeyLight
from .lm import AT_BOUND, DIAG_FLOOR, levenberg_marquardt
from .metric import (
    Basis,
    NormalEquations,
    Reference,
    accumulate_factored,
    accumulate_refs,
    basis_of,
    compress,
    factored_jacobian_sums,
    from_gram,
    normal_monomials,
    orthonormal_basis,
    reference_weights,
    residual_sums,
    sigmas_from_stats,
    texture_sigmas,
    weighted_gram,
)
from .settings import SolveSettings

log = logging.getLogger("primitex.solve")

# ARKit's opposing pairs: controls a face does not drive together (the eye looks in or out, the jaw goes left or
# right), whose sum the plate sees weakly (SolveSettings.pair_weight)
OPPOSING_PAIRS = (("jawLeft", "jawRight"), ("mouthLeft", "mouthRight"),
                  ("eyeLookIn_L", "eyeLookOut_L"), ("eyeLookIn_R", "eyeLookOut_R"),
                  ("eyeLookUp_L", "eyeLookDown_L"), ("eyeLookUp_R", "eyeLookDown_R"))

# ---- tolerances (named once) ------------------------------------------------------------------------------
GPU_AGREEMENT = 1e-3  # the GPU's sums, and its LM's answer, must match the host's to this (relative; first use)
MIN_SPAN = 1e-9  # a control's range is at least this (a fixed control still scales)
OUT_OF_RANGE = 1e-12  # past a bound by more than this, an active-set round fixes the control there
VALID = 0.5  # a sample's validity channel is 0 or 1: above this it is valid
TINY = 1e-300  # a floor for scales that may be 0
COST_FLOOR = 1e-12  # the GPU LM's cost check is relative to at least this
TRF_MARGIN = 1e-12  # scipy's trf wants lo < x0 < hi strictly: a control at its bound gets this much room


@dataclass
class LevelResult:
    theta: np.ndarray
    cost: float
    initial_cost: float
    nfev: int
    valid_fraction: float
    active: list[int] = field(default_factory=list)
    skipped: bool = False


class Evaluation:
    """One evaluation: its cost and counts at once, its J^T J and J^T r when `complete()` asks for them.

    LM needs the Jacobian only of the steps it accepts and goes on from, so a rejected or final trial never
    pays for it. The samples it finishes from are the texel set's buffer: complete before the next evaluation.
    """

    def __init__(self, ne: NormalEquations, finish: Callable[[NormalEquations], None] | None = None,
                 check: Callable[[], bool] | None = None):
        self.ne = ne
        self._finish = finish
        self._check = check

    @property
    def cost(self) -> float:
        return self.ne.cost

    def complete(self) -> NormalEquations:
        """The full normal equations (computed on the first call)."""
        if self._finish is not None:
            if self._check is not None and not self._check():
                raise RuntimeError("an evaluation was completed after a later one overwrote its samples")
            self._finish(self.ne)
            self._finish = None
        return self.ne


def _in_x_units(ne: NormalEquations, scale: np.ndarray) -> NormalEquations:
    """Normal equations in LM's scaled controls x (theta = base + x * scale): a copy, counts kept."""
    return NormalEquations(ne.jtj * np.outer(scale, scale), ne.jtr * scale, ne.cost, ne.n_valid, ne.n_seen)


def _held_at_bound(cols: np.ndarray, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, held: np.ndarray) -> list[int]:
    """The controls LM's last step held that end at a bound (x within 1e-12 of lo or hi, scaled units)."""
    at_bound = (x <= lo + AT_BOUND) | (x >= hi - AT_BOUND)
    return [int(c) for c in np.asarray(cols)[held & at_bound]]


def gpu_solver_available() -> bool:
    """True when the GL renderer is a hardware GPU (not Mesa's software rasterisers)."""
    return not software_renderer()


def resolve_solver(settings: SolveSettings) -> str:
    """The solver path "auto" stands for here: gpu on a hardware GPU, cpu on llvmpipe (bench_solver.py)."""
    if settings.solver != "auto":  # SolveSettings checked the name
        return settings.solver
    return "gpu" if gpu_solver_available() else "cpu"


class GpuSolverError(RuntimeError):
    """The GPU reduction failed or disagreed with numpy's on this machine (solver="gpu" was asked for)."""


@dataclass
class GpuHealth:
    """What this process has learnt of its GPU paths: each is checked against the host's once, on first use,
    and one that failed (the reason kept) is not used again in the process."""

    reduction_checked: bool = False  # the GPU reduction's first-use check against numpy's ran
    reduction_failed: str = ""  # why it failed: "auto" then stays on numpy
    lm_checked: bool = False  # lm.comp's first-use check against the host's LM ran
    lm_failed: str = ""  # why lm.comp failed to build, run or agree: LM steps on the host


GPU_HEALTH = GpuHealth()  # the process's (tests replace it with a fresh one)


def _disagreement(gpu: NormalEquations, ref: NormalEquations, tol: float = GPU_AGREEMENT) -> str:
    """Why the GPU's normal equations are not numpy's (relative to each one's scale), or ''."""
    if gpu.n_valid != ref.n_valid:
        return f"{gpu.n_valid} valid texels against numpy's {ref.n_valid}"
    for name, a, b in (("cost", gpu.cost, ref.cost), ("J^T r", gpu.jtr, ref.jtr), ("J^T J", gpu.jtj, ref.jtj)):
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        scale = max(float(np.max(np.abs(b))), TINY)
        if not np.all(np.isfinite(a)) or float(np.max(np.abs(a - b))) > tol * scale:
            return f"{name} differs from numpy's by {float(np.max(np.abs(a - b))) / scale:.1e} (relative)"
    return ""


def uses_gpu(settings: SolveSettings, n_cols: int) -> bool:
    """Whether a level solve with these settings and `n_cols` free controls reduces on the GPU.

    fd Jacobians and relevance regions need the per-texel Jacobian on the host, so they reduce with numpy.
    """
    if (resolve_solver(settings) != "gpu" or settings.jacobian != "analytic" or settings.relevance
            or settings.robust_c > 0 or settings.grazing_cos > 0 or settings.plate_filter == "log-shading"
            or settings.weak_weight > 0
            or settings.smooth_weight > 0 or settings.pair_weight > 0 or settings.rest_weight > 0):
        return False
    if GPU_HEALTH.reduction_failed and settings.solver == "auto":
        return False
    return n_cols <= MAX_PARAMS


def _gpu_check_failed(settings: SolveSettings, why: str) -> None:
    """The first GPU reduction of the process disagreed with numpy's (or failed): stop using it."""
    message = f"the GPU reduction of the normal equations is unusable on {renderer_name()}: {why}"
    if settings.solver == "gpu":
        raise GpuSolverError(message + " (use --solver cpu)")
    if not GPU_HEALTH.reduction_failed:
        log.warning("%s; solving with numpy's sums instead", message)
        GPU_HEALTH.reduction_failed = why or "failed"


def uses_own_lm(settings: SolveSettings) -> bool:
    """Whether LM runs on the normal equations (gpu, cpu) or through scipy's MINPACK (scipy; trf bounds)."""
    return resolve_solver(settings) in ("gpu", "cpu") and settings.bounds != "trf"


def solve_levels_on_gpu(solvers: list[LevelSolver], theta: np.ndarray, free: np.ndarray, min_valid: float = 0.0,
                        min_texels: int = 0) -> list[LevelResult]:
    """A frame's levels, coarse to fine, queued on the GPU at once: each starts where the one before ends
    (lm.comp's chain), so the host waits for the GPU once a frame instead of once a level. Every solver must
    say `level_queueable(free)`, and all share one projector."""
    theta = np.clip(np.asarray(theta, dtype=np.float64), solvers[0].rig.lower, solvers[0].rig.upper)
    free = np.asarray(free, dtype=np.int64)
    queued: list[tuple[GpuLevelLM, LevelProblem]] = []
    try:
        for i, solver in enumerate(solvers):
            chain = queued[-1][0] if queued else None
            queued.append(solver._queue_on_gpu(theta if i == 0 else None, free, min_valid, min_texels, chain))
        return [solver._finish_on_gpu(lm, problem, last=i == len(solvers) - 1)
                for i, (solver, (lm, problem)) in enumerate(zip(solvers, queued, strict=True))]
    except ShaderError as exc:  # a driver that cannot run the chained levels: level by level, as before
        log.warning("the frame queued on the GPU is unusable here (%s); solving level by level", exc)
        GPU_HEALTH.lm_failed = str(exc) or "failed"
        out = []
        for solver in solvers:
            res = solver.solve(theta, free, min_valid, min_texels)
            theta = res.theta if not res.skipped else theta
            out.append(res)
        return out


def keyed_at_rest(keys: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """Per control whether every key (rows of `keys`, K x P) leaves it at its `lower` bound: the controls a
    performance keys at rest (the rest pull, and the between-keys rest mix)."""
    return np.all(np.asarray(keys, dtype=np.float64) - lower <= 1e-6, axis=0)


def smooth_pull(h: np.ndarray, ref: float, weight: float, scale: str,
                eig: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The smooth pull's matrix (SolveSettings.smooth_scale) for the plate's information `h` over the expression
    controls, both in range-scaled units; `ref` the level's median information, `eig` h's eigh if known.

    "median": weight x ref on the diagonal; "own": weight x min(h_ii, ref) on it; "directions": weight x
    V min(L, ref) V^T, so that along every direction the plate sees less than the median its say is shrunk by
    the same 1 / (1 + weight): a split between two controls that move the mesh alike (eyeLookUp and eyeWide)
    follows the plate as their sum does, where a diagonal pull would hold it at the frame before's."""
    if scale == "directions":
        evals, evecs = eig if eig is not None else np.linalg.eigh(0.5 * (h + h.T))
        return weight * (evecs * np.clip(evals, 0.0, ref)) @ evecs.T
    own = np.minimum(np.diag(h), ref) if scale == "own" else np.full(len(h), ref)
    return np.diag(weight * own)


class LevelSolver:
    """Solves one level: minimise the metric against the references over the free controls."""

    def __init__(self, rig: Rig, projector: Projector, data: LevelData, references: list[Reference],
                 settings: SolveSettings, prior: np.ndarray | None = None, hold: np.ndarray | None = None,
                 keys: np.ndarray | None = None):
        self.rig, self.projector, self.data = rig, projector, data
        self.references = references
        self.settings = settings
        self.prior = prior
        # where the directions the plate hardly constrains are held (the segment's key); None: the prior
        self.hold = hold
        # the segment's keys' controls (K, P): a control they all leave at its lower bound is one this performance
        # rests (rest_weight), an opposing pair one of them drives both of is one it drives together and is not
        # pulled apart (pair_weight); None: no key known (both pulls apply)
        self.keys = keys
        # the quadratic pulls set at the level's first evaluation (hold_weak_directions): the smooth pull and the
        # weak-direction prior, each (cols, R in theta units, target); cost (theta - target)^T R (theta - target)
        self._pulls: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.span = np.maximum(rig.upper - rig.lower, MIN_SPAN)
        # the plate's information per unit of view weight (1 / the views' summed weights; 1 for one view): the
        # pulls are sized against one view's information, so each further view's data outweighs them more
        self.information_share = 1.0
        # where the robust weights' residual is taken (settings.robust_at; set_robust_at); None: the level's start
        self.robust_at: np.ndarray | None = None
        self.weights = data.weights  # the texel weights of the cost: the mask's, times the robust weights if on
        self.sigma: list[np.ndarray] = []
        self.nfev = 0
        self.last_counts = (0, 0)  # texels valid in both frames and seen by the references, last evaluation
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None
        # gpu path: the reducer holding this solve's references, their texel counts, the residual offsets
        self._refs_on_gpu: GramReducer | None = None
        self._n_seen: list[int] | None = None
        self._shift: list[np.ndarray] = []
        self.weak_directions = 0  # how many directions hold_weak_directions held at this level
        self._bases: list[np.ndarray] | None = None  # per reference, with shading_normals (_shading_bases)
        # the run's key light (solve/light.py): its shading at the frame's and each reference's normals is one more
        # column of each reference's shading basis; None: none
        self.light: KeyLight | None = None
        self._grams: list[tuple[np.ndarray, np.ndarray] | None] | None = None  # per reference (_known_grams)
        self.pass_timings: dict[str, float] | None = None  # set (benchmarks): seconds per pass of the GPU's LM loop

    def set_robust_at(self, theta: np.ndarray | None) -> None:
        """Take the robust weights' residual at `theta` instead of the level's start (settings.robust_at)."""
        self.robust_at = None if theta is None else np.asarray(theta, dtype=np.float64).copy()

    # ---- evaluation -------------------------------------------------------------------------------
    def sample(self, theta: np.ndarray, gradient: bool) -> np.ndarray:
        self.projector.update(theta)
        return self.projector.sample(self.data.texels, gradient=gradient)

    def normal_equations(self, theta: np.ndarray, cols: np.ndarray, jacobian: bool = True) -> NormalEquations:
        """Cost and normal equations (in theta units) of all references plus regularisation."""
        return self.evaluate(theta, cols, jacobian).complete()

    def evaluate(self, theta: np.ndarray, cols: np.ndarray, jacobian: bool = True) -> Evaluation:
        """`normal_equations` with the Jacobian sums of the numpy analytic path left until `complete()`."""
        if uses_gpu(self.settings, len(cols)):
            try:
                return Evaluation(self._gpu_normal_equations(theta, cols, jacobian))
            except GpuSolverError:
                raise
            except Exception as exc:  # noqa: BLE001 - a driver's compile or run failure: numpy takes over
                _gpu_check_failed(self.settings, f"{type(exc).__name__}: {exc}")
                self.nfev -= 1
        s = self.settings
        self.nfev += 1
        analytic = jacobian and s.jacobian == "analytic"
        samples = self.sample(theta, gradient=analytic)
        rgb = samples[:, :3].astype(np.float64)
        valid = samples[:, 3] > VALID
        basis = self._shading_bases(theta) if s.plate_filter == "log-shading" else None
        if not self.sigma:  # the sigmas and the texel weights are fixed for the level's solve
            if s.grazing_cos > 0:
                self.weights = self.data.weights * self._facing(s.grazing_cos)
            self.sigma = [texture_sigmas(ref.rgb, rgb, ref.valid & valid & (self.weights > 0), self.weights,
                                         basis_of(basis, i)) for i, ref in enumerate(self.references)]
            if s.robust_c > 0 and self.data.size >= s.robust_from:
                at_rgb, at_valid, start_too = rgb, valid, False
                if self.robust_at is not None and not np.array_equal(self.robust_at, theta):
                    start_too = s.robust_at == "both"
                    samples = samples.copy()  # the texel set's buffer, which the next sample overwrites
                    at = self.sample(self.robust_at, gradient=False)
                    at_rgb, at_valid = at[:, :3].astype(np.float64), (at[:, 3] > VALID) & valid
                    self.projector.update(theta)  # the mesh at theta again, as after any evaluation at theta
                w = robust_weights(self.references, at_rgb, at_valid, self.weights, self.sigma, s.robust_c)
                if start_too:  # and the level's start's: the less of the two
                    w = np.minimum(w, robust_weights(self.references, rgb, valid, self.weights, self.sigma,
                                                     s.robust_c))
                self.weights = self.weights * w
        reg = NormalEquations.zeros(len(cols))
        self._regularise(reg, theta, cols)
        if analytic:
            total, sums = residual_sums(self.references, rgb, valid, self.weights, self.sigma, s.hidden_cost,
                                        len(cols), basis, self._known_grams(basis))
            self.last_counts = (total.n_valid, total.n_seen)
            total.cost += reg.cost
            theta, generation = theta.copy(), self.nfev

            def finish(ne: NormalEquations) -> None:
                g_rest, dx = texel_dx(self.rig, self.data, samples, theta, cols)
                factored_jacobian_sums(ne, sums, g_rest, dx)
                ne.jtj += reg.jtj
                ne.jtr += reg.jtr

            return Evaluation(total, finish, lambda: self.nfev == generation)
        total = accumulate_refs(self.references, rgb, valid, self.weights, self.sigma, None, s.hidden_cost, basis)
        total.jtj, total.jtr = np.zeros((len(cols), len(cols))), np.zeros(len(cols))
        total.add(reg)
        self.last_counts = (total.n_valid, total.n_seen)
        if not jacobian:
            return Evaluation(total)
        theta, generation = theta.copy(), self.nfev

        def finish_fd(ne: NormalEquations) -> None:  # 2 passes per control, paid only where LM needs them
            jac = self._fd_jacobian(theta, cols)
            self.projector.update(theta)
            full = accumulate_refs(self.references, rgb, valid, self.weights, self.sigma, jac, s.hidden_cost, basis)
            ne.jtj = full.jtj + reg.jtj
            ne.jtr = full.jtr + reg.jtr

        return Evaluation(total, finish_fd, lambda: self.nfev == generation)

    def _facing(self, grazing_cos: float) -> np.ndarray:
        """Per texel 1, or less where the mesh as last sampled is seen at a grazing angle (settings.grazing_cos):
        the view cosine over grazing_cos, at most 1."""
        cos = self.data.view_cosines(self.projector.vertices, self.projector.camera.position)
        return np.minimum(cos / grazing_cos, 1.0)

    def _known_grams(self, basis: Basis) -> list[tuple[np.ndarray, np.ndarray] | None] | None:
        """Per reference its basis's Gram under its own texel weights (metric.weighted_gram), made once a level:
        the bases and the weights are fixed for the level's solve."""
        if basis is None:
            return None
        if self._grams is None:
            self._grams = []
            for i, ref in enumerate(self.references):
                b2 = reference_weights(ref, self.weights)
                own = basis_of(basis, i)
                self._grams.append(None if own is None else (weighted_gram(own, b2), b2))
        return self._grams

    def _shading_bases(self, theta: np.ndarray) -> np.ndarray | list[np.ndarray]:
        """The shading basis the metric projects out (orthonormal columns): the level's (spherical harmonics of the
        rest normals), or with `shading_normals` one per reference that adds the monomials up to that degree of
        the texels' normals at this level's start and at the reference's controls (made at the level's first
        evaluation and kept: they span the shading change an expression's normals make, which the rest basis
        misses; the higher degrees follow an attached shadow's edge, which a smooth light's band 2 cannot)."""
        base = self.data.shading_basis()
        if not self.settings.shading_normals or all(r.normals is None for r in self.references):
            return base
        if self._bases is None:
            degree = self.settings.shading_normals
            light = self.light if all(r.light is not None for r in self.references if r.normals is not None) else None
            normals = self.data.model_normals(theta)
            cols = normal_monomials(normals, degree)
            if light is not None:  # the key light's shading at the frame's normals, in the world
                head, _ = self.rig.rigid_transform(theta)
                cols = np.hstack([cols, light.column(normals @ head.T)[:, None]])
            # the frame's columns once for every reference, then each reference's own outside their span
            frame = orthonormal_basis(cols, against=base)
            out = []
            for r in self.references:
                if r.normals is None:
                    out.append(base)
                    continue
                own = r.normal_monomials(degree)
                if light is not None and r.light is not None:
                    own = np.hstack([own, r.light[:, None]])
                out.append(orthonormal_basis(own, against=frame))
            self._bases = out
        return self._bases

    def set_light(self, light: KeyLight | None) -> None:
        """Use the run's key light in the shading bases (made at the level's first evaluation)."""
        self.light = light

    def _gpu_normal_equations(self, theta: np.ndarray, cols: np.ndarray, jacobian: bool) -> NormalEquations:
        """normal_equations with the sums made on the GPU: only a few kilobytes come back."""
        s, data = self.settings, self.data
        self.nfev += 1
        first = not self.sigma
        # the once-per-process check needs the samples here
        check = first and jacobian and not GPU_HEALTH.reduction_checked
        self.projector.update_on_gpu(theta)
        samples = self.projector.sample(data.texels, gradient=jacobian, read=check)
        reducer = data.gram_reducer(self.projector)
        self._set_references(reducer)
        if first:  # the sigmas and the residual offset, from sums made on the GPU (no read-back of samples)
            stats = [sigmas_from_stats(st) for st in reducer.texture_stats()]
            self.sigma = [sig for sig, _ in stats]
            self._shift = [shift for _, shift in stats]
        gram = reducer.reduce(**gram_columns(self.rig, data, theta, cols),
                              inv_sa=np.array([1 / g[0] for g in self.sigma]),
                              inv_sb=np.array([1 / g[1] for g in self.sigma]), shift=np.array(self._shift),
                              hidden_cost=s.hidden_cost)
        total = NormalEquations.zeros(len(cols))
        assert self._n_seen is not None
        for q, ref in enumerate(self.references):
            ne = from_gram(gram[q], len(cols), ref.weight, self._n_seen[q])
            if not jacobian:
                ne.jtj, ne.jtr = np.zeros_like(total.jtj), np.zeros_like(total.jtr)
            total.add(ne)
        if check:
            # once per process: the GPU's sums must be numpy's (a driver that miscompiles gram.comp is caught)
            rgb, valid = samples[:, :3].astype(np.float64), samples[:, 3] > VALID
            g_rest, dx = texel_dx(self.rig, data, samples, theta, cols)
            ref_ne = accumulate_factored(self.references, rgb, valid, data.weights, self.sigma, g_rest, dx,
                                         s.hidden_cost)
            why = _disagreement(total, ref_ne)
            GPU_HEALTH.reduction_checked = True
            if why:
                _gpu_check_failed(s, why)
                total = ref_ne
        self._regularise(total, theta, cols)
        self.last_counts = (total.n_valid, total.n_seen)
        return total

    def _fd_jacobian(self, theta: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Central differences with absolute steps scaled to each control's range: 2 passes per control."""
        out = np.zeros((self.data.n, 3, len(cols)))
        for i, c in enumerate(cols):
            h = self.settings.fd_step * self.span[c]
            tp, tm = theta.copy(), theta.copy()
            tp[c] += h
            tm[c] -= h
            plus = self.sample(tp, gradient=False)[:, :3].astype(np.float64)
            minus = self.sample(tm, gradient=False)[:, :3].astype(np.float64)
            out[:, :, i] = (plus - minus) / (2 * h)
        if self.data.relevant is not None:
            out *= self.data.relevant[:, None, cols]
        return out

    def _regularise(self, ne: NormalEquations, theta: np.ndarray, cols: np.ndarray) -> None:
        s = self.settings
        inv2 = 1.0 / self.span[cols] ** 2
        for weight, target in ((s.temporal_weight, self.prior), (s.default_weight, self.rig.defaults())):
            if weight <= 0 or target is None:
                continue
            d = theta[cols] - target[cols]
            ne.jtj[np.diag_indices(len(cols))] += weight * inv2
            ne.jtr += weight * d * inv2
            ne.cost += float(weight * np.sum(d * d * inv2))
        for pull in self._pulls:
            if np.array_equal(pull[0], cols):
                self._add_pull(ne, theta, pull)

    @staticmethod
    def _add_pull(ne: NormalEquations, theta: np.ndarray, pull: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        """A quadratic pull's cost, J^T J and J^T r terms at theta (the pulls hold_weak_directions sets)."""
        cols, r, target = pull
        d = np.asarray(theta, dtype=np.float64)[cols] - target
        ne.jtj += r
        ne.jtr += r @ d
        ne.cost += float(d @ r @ d)

    def hold_weak_directions(self, ne: NormalEquations, theta: np.ndarray, cols: np.ndarray) -> None:
        """Find the directions of the expression controls that the plate hardly constrains at this level and
        hold them where they are expected to be (paper's future work 2; DESIGN.md, "Weak controls").

        From the first evaluation's J^T J in range-scaled units, over the free expression controls: its
        eigen-directions whose information is below `weak_ratio` times the median control's get a prior of
        `weak_weight` times that median towards `hold` (the segment's key) or else the previous frame. A
        control the data cannot see alone stays put, and so does a pair that cancels (jawLeft + jawRight
        moves nothing: that sum is a weak direction while their difference is not). `ne` (theta's own
        evaluation) gets the prior's terms too. Rigid controls are always seen, and are left out. The information
        is the plate's alone (the temporal and default pulls taken out of J^T J).

        The same median sets the smooth pull (`smooth_weight`): a diagonal prior on the expression controls
        towards the previous frame's (the prior), smooth_weight x that median in scaled units."""
        s = self.settings
        target_src = self.hold if self.hold is not None else self.prior
        self._pulls = []
        smooth = s.smooth_weight > 0 and self.prior is not None
        if ((s.weak_weight <= 0 or target_src is None) and not smooth and s.pair_weight <= 0 and s.rest_weight <= 0
                or ne.jtj.shape != (len(cols), len(cols))):
            return
        blend = np.flatnonzero(~self.rig.is_rigid()[cols])
        if blend.size == 0:
            return
        scale = self.span[cols][blend]
        h = ne.jtj[np.ix_(blend, blend)] * np.outer(scale, scale)
        # the plate's own information: the temporal and default pulls add (their weights) to the scaled diagonal
        h[np.diag_indices(len(blend))] -= (s.temporal_weight if self.prior is not None else 0.0) + s.default_weight
        h *= self.information_share  # one view's share: the pulls a second view's data outweighs twice as much
        ref = float(np.median(np.diag(h)))
        if not np.isfinite(ref) or ref <= 0:
            return
        evals, evecs = np.linalg.eigh(0.5 * (h + h.T))
        if smooth:
            assert self.prior is not None
            pull = np.zeros((len(cols), len(cols)))
            pull[np.ix_(blend, blend)] = (smooth_pull(h, ref, s.smooth_weight, s.smooth_scale, (evals, evecs))
                                          / np.outer(scale, scale))
            self._pulls.append((np.asarray(cols).copy(), pull,
                                np.asarray(self.prior, dtype=np.float64)[cols].copy()))
            self._add_pull(ne, theta, self._pulls[-1])
        if s.pair_weight > 0:
            self._hold_opposing_pairs(theta, cols, ne, ref)
        if s.rest_weight > 0:
            own = np.zeros(len(cols))
            own[blend] = np.minimum(np.diag(h), ref)
            self._hold_near_rest(theta, cols, blend, ne, own)
        if s.weak_weight <= 0 or target_src is None:
            return
        weak = evals < s.weak_ratio * ref
        if not weak.any():
            return
        v = evecs[:, weak]
        r_x = s.weak_weight * ref * (v @ v.T)  # in scaled units
        r = np.zeros((len(cols), len(cols)))
        r[np.ix_(blend, blend)] = r_x / np.outer(scale, scale)
        target = np.asarray(theta, dtype=np.float64)[cols].copy()
        target[blend] = np.asarray(target_src, dtype=np.float64)[cols][blend]
        self._pulls.append((np.asarray(cols).copy(), r, target))
        self._add_pull(ne, theta, self._pulls[-1])
        self.weak_directions = int(weak.sum())

    def _hold_opposing_pairs(self, theta: np.ndarray, cols: np.ndarray, ne: NormalEquations, ref: float) -> None:
        """Of each opposing pair (OPPOSING_PAIRS: an eye does not look in and out at once), pull the one nearer
        its lower bound (both, when both are there) towards that bound with pair_weight x the level's median
        information: their sum moves the mesh least, so the plate barely tells a turn of 0.3 from 0.6 in and
        0.3 out, and the solve trades one for the other (docs/accuracy.md, "Shading up to degree 4, opposing
        pairs and controls keyed at rest"). A pair one of the segment's keys drives both of is left alone: that
        performance (or rig) uses them together."""
        names = self.rig.param_names
        where = {int(c): i for i, c in enumerate(cols)}
        lo, span = self.rig.lower[cols], self.span[cols]
        diag = np.zeros(len(cols))
        target = np.asarray(theta, dtype=np.float64)[cols].copy()
        for a, b in OPPOSING_PAIRS:
            if a not in names or b not in names:
                continue
            ia, ib = where.get(names.index(a)), where.get(names.index(b))
            if ia is None or ib is None:
                continue
            if self.keys is not None and np.any(np.minimum(self.keys[:, cols[ia]] - lo[ia],
                                                           self.keys[:, cols[ib]] - lo[ib]) > 1e-6):
                continue  # a key drives both: this performance does, and the pull would be wrong
            up_a, up_b = target[ia] - lo[ia], target[ib] - lo[ib]
            for i in ([ia, ib] if up_a <= 0 and up_b <= 0 else [ia] if up_a <= up_b else [ib]):
                diag[i] = self.settings.pair_weight * ref / span[i] ** 2
                target[i] = lo[i]
        if diag.any():
            self._pulls.append((np.asarray(cols).copy(), np.diag(diag), target))
            self._add_pull(ne, theta, self._pulls[-1])

    def _hold_near_rest(self, theta: np.ndarray, cols: np.ndarray, blend: np.ndarray, ne: NormalEquations,
                        own: np.ndarray) -> None:
        """Pull the expression controls that the segment's keys leave at their lower bound, and that start the level
        within `rest_band` of it, towards it with rest_weight x the control's own information (at most the
        level's median; `own`, range-scaled): a control the artist keyed at rest must not walk up frame by frame
        on a small bias in the plate's evidence. Relative to what the plate says of it, so a blink the keys do
        not show still rises (to 1 / (1 + rest_weight) of the plate's value until it leaves the band), while a
        drift is pulled back to rest at every frame. Controls a key drives are left alone."""
        s = self.settings
        lo = self.rig.lower[cols]
        span = self.span[cols]
        up = np.asarray(theta, dtype=np.float64)[cols] - lo
        near = np.zeros(len(cols), bool)
        near[blend] = up[blend] < s.rest_band * span[blend]
        if self.keys is not None:
            near &= keyed_at_rest(self.keys[:, cols], lo)
        if not near.any():
            return
        diag = np.where(near, s.rest_weight * own / span**2, 0.0)
        target = np.where(near, lo, np.asarray(theta, dtype=np.float64)[cols])
        self._pulls.append((np.asarray(cols).copy(), np.diag(diag), target))
        self._add_pull(ne, theta, self._pulls[-1])

    # ---- LM ------------------------------------------------------------------------------------------
    def solve(self, theta0: np.ndarray, free: np.ndarray, min_valid: float = 0.0, min_texels: int = 0
              ) -> LevelResult:
        """LM from theta0 over the `free` control indices; bounds as the settings say.

        When fewer than `min_valid` of the texels the references see, or fewer than `min_texels` texels,
        are valid at theta0, nothing is solved and the result has `skipped` set (theta0 is returned).
        """
        s = self.settings
        lo, hi = self.rig.lower, self.rig.upper
        theta = np.clip(np.asarray(theta0, dtype=np.float64), lo, hi)
        free = np.asarray(free, dtype=np.int64)
        if self.level_queueable(free):
            try:
                return self._solve_on_gpu(theta, free, min_valid, min_texels)
            except ShaderError as exc:  # a driver that cannot run the queued level: the host's evaluations
                log.warning("the level queued on the GPU is unusable here (%s); stepping on the host", exc)
                GPU_HEALTH.lm_failed = str(exc) or "failed"
        # the first evaluation (with its Jacobian) checks the valid set and seeds LM's first step
        first = self.normal_equations(theta, free, jacobian=True)
        initial_cost = first.cost
        start_fraction = first.n_valid / max(first.n_seen, 1)
        if start_fraction < min_valid or first.n_valid < min_texels:
            return LevelResult(theta, first.cost, first.cost, self.nfev, start_fraction, skipped=True)
        self.hold_weak_directions(first, theta, free)
        if s.bounds == "projected" and uses_own_lm(s):
            if self._lm_on_gpu_usable(free):
                try:
                    theta, cost, active = self._lm_on_gpu(theta, free, s.max_nfev, first)
                    n_valid, n_seen = self.last_counts
                    return LevelResult(theta, cost, initial_cost, self.nfev, n_valid / max(n_seen, 1), active)
                except ShaderError as exc:  # a driver that cannot run lm.comp: the host's LM
                    log.warning("LM on the GPU is unusable here (%s); stepping on the host", exc)
                    GPU_HEALTH.lm_failed = str(exc) or "failed"
            theta, cost, active = self._lm_normal(theta, free, s.max_nfev, first, project=True)
            n_valid, n_seen = self.last_counts
            return LevelResult(theta, cost, initial_cost, self.nfev, n_valid / max(n_seen, 1), active)
        active = []
        cost = initial_cost
        prime: NormalEquations | None = first
        for rnd in range(3):
            cols = np.array([c for c in free if c not in active], dtype=np.int64)
            if cols.size == 0:
                break
            # later active-set rounds only polish: half the evaluations
            budget = s.max_nfev if rnd == 0 else max(2, s.max_nfev // 2)
            theta, cost = self._lm(theta, cols, bounded=s.bounds == "trf", max_nfev=budget, prime=prime)
            prime = None
            if s.bounds in ("none", "clamp"):
                theta = np.clip(theta, lo, hi) if s.bounds == "clamp" else theta
                break
            over = [int(c) for c in cols if theta[c] < lo[c] - OUT_OF_RANGE or theta[c] > hi[c] + OUT_OF_RANGE]
            theta = np.clip(theta, lo, hi)
            if not over:
                break
            active += over
        if s.bounds in ("active-set", "projected") and active:
            cost = self.normal_equations(theta, free, jacobian=False).cost
        n_valid, n_seen = self.last_counts
        return LevelResult(theta, cost, initial_cost, self.nfev, n_valid / max(n_seen, 1), active)

    def level_queueable(self, free: np.ndarray) -> bool:
        """Whether the whole level, its first evaluation included, is queued on the GPU (`_solve_on_gpu`,
        solve_levels_on_gpu): LM
        on the GPU with projected bounds, once this process's first-use checks of the reduction and of
        lm.comp have passed (the first level of a process goes the checked way)."""
        s = self.settings
        return (s.gpu_lm and s.bounds == "projected" and uses_own_lm(s) and GPU_HEALTH.reduction_checked
                and GPU_HEALTH.lm_checked and not GPU_HEALTH.lm_failed and not GPU_HEALTH.reduction_failed
                and uses_gpu(s, len(free)) and self.rig.n_params <= GPU_LM_MAX_THETA)

    def _solve_on_gpu(self, theta: np.ndarray, free: np.ndarray, min_valid: float, min_texels: int
                      ) -> LevelResult:
        """`solve` with everything on the GPU: the first evaluation's sigmas (sigmas.comp), its normal
        equations and the skip test (lm.comp's start) as well as LM's steps. The host uploads the references
        and the constants, queues the level and reads its result once."""
        lm, problem = self._queue_on_gpu(theta, free, min_valid, min_texels)
        return self._finish_on_gpu(lm, problem, last=True)

    def _queue_on_gpu(self, theta: np.ndarray | None, free: np.ndarray, min_valid: float, min_texels: int,
                      chain_from: GpuLevelLM | None = None) -> tuple[GpuLevelLM, LevelProblem]:
        """Queue this level on the GPU from theta, or (theta None) from where the level queued before it on
        the same projector ends (`chain_from`); nothing is read back."""
        s, rig, data, pr = self.settings, self.rig, self.data, self.projector
        cols = free
        reducer = data.gram_reducer(pr)
        self._set_references(reducer)
        kinds, entries = gram_layout(rig, data, cols)
        reducer.configure(kinds, len(entries), s.hidden_cost)
        if theta is not None:  # the start's pose from the host, and its evaluation (a chained level's: lm.py)
            pr.update_on_gpu(theta)
            pr.sample(data.texels, gradient=True, read=False)
            cols_kw = gram_columns(rig, data, theta, cols)
            reducer.write_pose(cols_kw["rigid_q"], cols_kw["rigid_v"], cols_kw["rot"], cols_kw["origin"])
            reducer.sigmas_on_gpu()
            reducer.run()
        problem = self._problem(rig.defaults() if theta is None else theta, cols, s.max_nfev, jtj=None, jtr=None,
                                cost=0.0, d2=None, min_valid=min_valid, min_texels=min_texels,
                                lower=rig.lower[cols], upper=rig.upper[cols])
        if theta is None:  # made on the GPU where the level before ends
            problem.lo = problem.hi = None
        lm = data.gpu_lm(pr)
        lm.queue(problem, reducer, chain_from=chain_from, timings=self.pass_timings)
        return lm, problem

    def _finish_on_gpu(self, lm: GpuLevelLM, problem: LevelProblem, last: bool) -> LevelResult:
        """The LevelResult of a level queued by `_queue_on_gpu` (waits for it). `last`: the frame's last level
        read, so the projector's mesh is put where it ended."""
        out = lm.read(problem)
        cols, scale = problem.cols, problem.scale
        self.nfev += 1
        start_valid, start_seen = out.start_counts
        assert out.base is not None and out.lo is not None and out.hi is not None
        if out.skipped:
            self.last_counts = out.start_counts
            return LevelResult(out.base, out.initial_cost, out.initial_cost, self.nfev,
                               start_valid / max(start_seen, 1), skipped=True)
        self.nfev += out.trials
        self.last_counts = out.last_counts if out.trials else out.start_counts
        result = out.theta(cols, scale)
        if last:
            self.projector.update_on_gpu(result)  # the mesh where the solve ended (the loop left its last trial)
        n_valid, n_seen = self.last_counts
        return LevelResult(result, out.cost, out.initial_cost, self.nfev, n_valid / max(n_seen, 1),
                           _held_at_bound(cols, out.x, out.lo, out.hi, out.held))

    def _set_references(self, reducer: GramReducer) -> None:
        """This solve's references in the reducer (slots whose sources did not change stay as they are) and
        the texels each one sees."""
        data = self.data
        if self._refs_on_gpu is not reducer:
            reducer.set_references([r.rgb for r in self.references],
                                   [np.where(r.valid, data.weights, 0.0) for r in self.references],
                                   sources=[(r.rgb, r.valid, data.weights) for r in self.references])
            self._refs_on_gpu = reducer
        if self._n_seen is None:  # the texels each reference sees: fixed for the level's solve
            self._n_seen = [int((r.valid & (data.weights > 0)).sum()) for r in self.references]

    def _problem(self, base: np.ndarray, cols: np.ndarray, max_nfev: int, **start: object) -> LevelProblem:
        """lm.comp's problem from `base` over `cols`: this solve's constants, and the start given in `start`
        (the host's equations, or none to make them on the GPU, with its skip test)."""
        s, rig = self.settings, self.rig
        scale = self.span[cols]
        assert self._n_seen is not None
        return LevelProblem(
            base=base, cols=cols, scale=scale, lo=(rig.lower[cols] - base[cols]) / scale,
            hi=(rig.upper[cols] - base[cols]) / scale, prior=None if self.prior is None else self.prior[cols],
            defaults=rig.defaults()[cols], prior_weight=s.temporal_weight, default_weight=s.default_weight,
            ref_weights=[r.weight for r in self.references], n_seen=list(self._n_seen),
            rigid_entries=gram_layout(rig, self.data, cols)[1], max_nfev=max_nfev, ftol=s.ftol, xtol=s.xtol,
            project=True, **start)

    def _lm_on_gpu_usable(self, free: np.ndarray) -> bool:
        """Whether this solve's LM steps run on the GPU (gl/lm.py): the gpu path with its reduction in use."""
        return (self.settings.gpu_lm and not GPU_HEALTH.lm_failed and self._refs_on_gpu is not None
                and uses_gpu(self.settings, len(free)) and self.rig.n_params <= GPU_LM_MAX_THETA)

    def _lm_on_gpu(self, theta: np.ndarray, cols: np.ndarray, max_nfev: int, prime: NormalEquations
                   ) -> tuple[np.ndarray, float, list[int]]:
        """`_lm_normal` with project=True, every step on the GPU: the host queues the level's loop and reads
        the result back once."""
        data = self.data
        base = theta.copy()
        ne = _in_x_units(prime, self.span[cols])
        diag = np.diag(ne.jtj).copy()
        d2 = np.maximum(diag, DIAG_FLOOR * max(float(diag.max(initial=0.0)), TINY))
        assert self._refs_on_gpu is not None
        problem = self._problem(base, np.asarray(cols, dtype=np.int64), max_nfev, jtj=ne.jtj, jtr=ne.jtr,
                                cost=ne.cost, d2=d2)
        out = data.gpu_lm(self.projector).solve(problem, self._refs_on_gpu, timings=self.pass_timings)
        nfev0 = self.nfev
        self.nfev += out.trials
        if out.trials:
            self.last_counts = out.last_counts
        result = out.theta(problem.cols, problem.scale)
        assert problem.lo is not None and problem.hi is not None
        active = _held_at_bound(problem.cols, out.x, problem.lo, problem.hi, out.held)
        if not GPU_HEALTH.lm_checked:
            # once per process: the host's LM from the same start must agree (a driver that miscompiles
            # lm.comp is caught, and the host's LM takes over for the rest of the process)
            GPU_HEALTH.lm_checked = True
            self.nfev = nfev0
            theta_h, cost_h, active_h = self._lm_normal(base, cols, max_nfev, prime, project=True)
            off = float(np.max(np.abs(theta_h - result) / self.span))
            if off > GPU_AGREEMENT or not abs(cost_h - out.cost) <= GPU_AGREEMENT * max(abs(cost_h), COST_FLOOR):
                log.warning("LM on the GPU disagrees with the host's on %s (controls off by %.1e of their range, "
                            "cost %.6g against %.6g); stepping on the host", renderer_name(), off, out.cost, cost_h)
                GPU_HEALTH.lm_failed = "disagreed with the host's LM"
                return theta_h, cost_h, active_h
        self.projector.update_on_gpu(result)  # the mesh where the solve ended (the loop left its last trial)
        return result, out.cost, active

    def _lm(self, theta: np.ndarray, cols: np.ndarray, bounded: bool, max_nfev: int,
            prime: NormalEquations | None = None) -> tuple[np.ndarray, float]:
        """LM over controls `cols` from theta; `prime` is theta's own evaluation, if already made."""
        s = self.settings
        if not bounded and uses_own_lm(s):
            theta, cost, _ = self._lm_normal(theta, cols, max_nfev, prime)
            return theta, cost
        scale = self.span[cols]
        base = theta.copy()
        x0 = np.zeros(len(cols))

        def theta_of(x: np.ndarray) -> np.ndarray:
            t = base.copy()
            t[cols] = base[cols] + x * scale
            return t

        def store(key: bytes, ne: NormalEquations) -> None:
            rt, jt = compress(_in_x_units(ne, scale))
            self._cache = (key, rt, jt)

        def evaluate(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            key = x.tobytes()
            if self._cache is None or self._cache[0] != key:
                store(key, self.normal_equations(theta_of(x), cols))
            assert self._cache is not None
            return self._cache[1], self._cache[2]

        self._cache = None
        if prime is not None and prime.jtj.shape == (len(cols), len(cols)):
            store(x0.tobytes(), prime)
        kwargs = dict(ftol=s.ftol, xtol=s.xtol, max_nfev=max_nfev)
        if bounded:
            lo = (self.rig.lower[cols] - base[cols]) / scale
            hi = (self.rig.upper[cols] - base[cols]) / scale
            res = least_squares(lambda x: evaluate(x)[0], x0, jac=lambda x: evaluate(x)[1], method="trf",
                                bounds=(np.minimum(lo, -TRF_MARGIN), np.maximum(hi, TRF_MARGIN)), x_scale="jac",
                                **kwargs)
        else:
            res = least_squares(lambda x: evaluate(x)[0], x0, jac=lambda x: evaluate(x)[1], method="lm",
                                x_scale="jac", **kwargs)
        return theta_of(res.x), float(2.0 * res.cost)

    def _lm_normal(self, theta: np.ndarray, cols: np.ndarray, max_nfev: int, prime: NormalEquations | None,
                   project: bool = False) -> tuple[np.ndarray, float, list[int]]:
        """Our LM (solve/lm.py) over the controls `cols` from theta, in the controls' range-scaled units; `prime`
        is theta's own evaluation, if made. With `project`, every step stays inside the controls' ranges.
        Returns theta, its cost and the controls held at a bound by the last step."""
        s = self.settings
        scale = self.span[cols]
        base = theta.copy()
        lo = (self.rig.lower[cols] - base[cols]) / scale
        hi = (self.rig.upper[cols] - base[cols]) / scale

        def theta_of(x: np.ndarray) -> np.ndarray:
            t = base.copy()
            t[cols] = base[cols] + x * scale
            return t

        def trial(x: np.ndarray) -> tuple[float, Callable[[], NormalEquations]]:
            ev = self.evaluate(theta_of(x), cols)
            return ev.cost, lambda: _in_x_units(ev.complete(), scale)

        if prime is not None and prime.jtj.shape == (len(cols), len(cols)):
            first, nfev = _in_x_units(prime, scale), 0
        else:
            first, nfev = _in_x_units(self.normal_equations(theta_of(np.zeros(len(cols))), cols), scale), 1
        out = levenberg_marquardt(first, trial, lo, hi, max_nfev, nfev, s.ftol, s.xtol, project)
        return theta_of(out.x), out.cost, _held_at_bound(cols, out.x, lo, hi, out.held)
