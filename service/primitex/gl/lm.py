"""A level's Levenberg-Marquardt solve on the GPU (lm.comp): the host queues the whole level, reads back once.

Each step is deform.comp -> shadow pass -> texels.comp -> gram.comp -> gram_sum.comp -> lm.comp, and lm.comp
writes the next step's pose and the passes' indirect workgroup counts (zero once LM has stopped). The
level's first evaluation is either the host's (its equations come in the LevelProblem: the checked first
level of a process) or queued too (sigmas.comp, then lm.comp's start makes the equations and the skip test).
So a level costs the host a few dozen GL calls and one read-back instead of a read-back, Python LM
bookkeeping and uniform writes per step. The algorithm is solve/level.py's `_lm_normal`, in double precision.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import moderngl
import numpy as np

from ..rig.model import RIGID_KINDS
from .context import activate
from .gram import MAX_PARAMS, GramReducer
from .programs import ShaderError, compute, mark_uniforms, uniforms_hold
from .projector import Projector, ProjectorError

MAX_THETA = 256  # all the rig's controls
INITIAL_DAMPING = 1e-3  # LM's first mu, relative to the scaled diagonal (solve/lm.py starts the same)
_owners = itertools.count(1)
# lm.comp's state buffer, in doubles (LM_DEFINES writes this layout into the shader). S_NFEV: trial evaluations
# so far; S_REF_W, S_N_SEEN: 2 each, each reference's weight and the texels it sees; S_LAST_VALID, S_LAST_SEEN:
# the counts of the last evaluation; S_WHY: why LM stopped (WHY's codes); S_MIN_VALID, S_MIN_TEXELS: mode 2
# skips the level below this fraction of valid texels or this many; S_START_VALID, S_START_SEEN: the counts of
# the start's evaluation.
S_COST, S_MU, S_NU, S_NFEV, S_DONE, S_FTOL, S_XTOL, S_W_PRIOR, S_W_DEFAULT = range(9)
S_REF_W, S_N_SEEN, S_LAST_VALID, S_LAST_SEEN, S_WHY, S_TRIAL_COST = 9, 11, 13, 14, 15, 16
S_MIN_VALID, S_MIN_TEXELS, S_INITIAL_COST, S_START_VALID, S_START_SEEN, S_SKIPPED = 17, 18, 19, 20, 21, 22
# then MAX_PARAMS doubles per vector (lower, upper: the free controls' ranges in theta units, for mode 3), the
# MAX_THETA base controls and three MAX_PARAMS^2 matrices
S_X = 32
_VECTORS = ("x", "h", "lo", "hi", "scale", "d2", "jtr", "held", "prior", "default", "tjtr", "lower", "upper")
_AT = {name: S_X + i * MAX_PARAMS for i, name in enumerate(_VECTORS)}
S_BASE = S_X + len(_VECTORS) * MAX_PARAMS
S_JTJ = S_BASE + MAX_THETA
S_TJTJ = S_JTJ + MAX_PARAMS * MAX_PARAMS
S_A = S_TJTJ + MAX_PARAMS * MAX_PARAMS
N_STATE = S_A + MAX_PARAMS * MAX_PARAMS
# indirect arguments: the draw command (5 uints), then deform, texels, gram, gram_sum, shadow raster, shadow
# resolve workgroups (3 each); lm.comp zeroes them once LM has stopped
N_ARGS = 23
ARG_DRAW, ARG_DEFORM, ARG_TEXELS, ARG_GRAM, ARG_SUM, ARG_RASTER, ARG_RESOLVE = 0, 5, 8, 11, 14, 17, 20


def _defines() -> dict[str, int]:
    """lm.comp's compile-time constants: the limits, then the state layout (every S_* above, a base per vector)."""
    scalars = {name: value for name, value in globals().items() if name.startswith("S_")}
    vectors = {f"S_{name.upper()}": at for name, at in _AT.items()}
    return {"MAX_P": MAX_PARAMS, "MAX_THETA": MAX_THETA, "N_ARGS": N_ARGS, **scalars, **vectors}


LM_DEFINES = _defines()  # programs.compute writes them into lm.comp, which does not declare them itself
WHY = {0: "running", 1: "evaluation budget", 2: "xtol", 3: "ftol", 4: "every control held at a bound",
       5: "no damping makes the system solvable", 6: "too few valid texels at the start"}


@dataclass
class LevelProblem:
    """What lm.comp needs besides the reducer's uniforms: the LM start (x units) and the constants."""

    base: np.ndarray  # all controls at the level's start
    cols: np.ndarray  # the free controls
    scale: np.ndarray  # per free control: theta = base + x * scale
    lo: np.ndarray | None  # bounds in x units (None: a chained level makes them on the GPU)
    hi: np.ndarray | None
    # the start's normal equations in x units and Marquardt's diagonal; None: lm.comp makes them from the
    # level's first evaluation (start_on_gpu)
    jtj: np.ndarray | None
    jtr: np.ndarray | None
    cost: float
    d2: np.ndarray | None
    prior: np.ndarray | None  # per free control, theta units
    defaults: np.ndarray
    prior_weight: float
    default_weight: float
    ref_weights: list[float]
    n_seen: list[int]
    rigid_entries: list[str]  # the gram layout's rigid columns, in order (rotate_x, translate_y, ...)
    max_nfev: int
    ftol: float
    xtol: float
    project: bool
    min_valid: float = 0.0  # start_on_gpu: skip the level below this fraction of valid texels or this many
    min_texels: int = 0
    lower: np.ndarray | None = None  # the free controls' ranges (theta units): a chained level's bounds
    upper: np.ndarray | None = None

    @property
    def start_on_gpu(self) -> bool:
        return self.jtj is None


@dataclass
class LevelOutcome:
    x: np.ndarray
    cost: float
    held: np.ndarray  # bool per free control: held at a bound by the last step
    trials: int  # evaluations after the start
    last_counts: tuple[int, int]  # valid / seen texels of the last evaluation (when trials > 0)
    why: str
    initial_cost: float = 0.0  # start_on_gpu: the start's cost and counts, and whether the level was skipped
    start_counts: tuple[int, int] = (0, 0)
    skipped: bool = False
    base: np.ndarray | None = None  # all controls at the level's start (made on the GPU when chained)
    lo: np.ndarray | None = None  # the bounds in x units that LM kept
    hi: np.ndarray | None = None

    def theta(self, cols: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """The controls where the level ended."""
        assert self.base is not None
        out = self.base.copy()
        out[cols] = self.base[cols] + self.x * scale
        return out


class GpuLevelLM:
    """The GPU's LM loop over one projector, one level's texel set and its reducer."""

    def __init__(self, projector: Projector):
        rig = projector.rig
        if rig.n_params > MAX_THETA:
            raise ProjectorError(f"the GPU's LM takes rigs of up to {MAX_THETA} controls, this one has {rig.n_params}")
        self.projector, self.ctx = projector, projector.ctx
        activate(self.ctx)
        self._prog = compute(self.ctx, "lm.comp", LM_DEFINES)  # ShaderError where the driver cannot build it
        self._state = self.ctx.buffer(reserve=8 * N_STATE)
        mix = np.ascontiguousarray(rig.target_mix, dtype=np.float32)
        self._mix = self.ctx.buffer(mix.tobytes() if mix.size else b"\0" * 16)
        self._args = self.ctx.buffer(reserve=4 * 2 * N_ARGS)
        self._rigid_theta = [rig.rigid_index().get(k, -1) for k in RIGID_KINDS]
        self._token = next(_owners)  # names this loop's uniforms in the shared lm.comp (never reused)

    def solve(self, problem: LevelProblem, reducer: GramReducer, gradient_step: bool = True,
              timings: dict[str, float] | None = None) -> LevelOutcome:
        """Run LM from the problem's start; the reducer must hold this solve's references and constants and
        have reduced the start's evaluation (read back for the problem's equations, or left on the GPU when
        they are None), and the projector this frame's plate and view. A driver failure raises
        ShaderError. With `timings` (benchmarks), every pass is waited for and its seconds added there under
        its name: the loop then runs unpipelined, so its total is an upper bound of the queued loop's."""
        try:
            self._queue(problem, reducer, gradient_step, timings, None)
            return self.read(problem)
        except moderngl.Error as exc:
            raise ShaderError(f"the GPU's LM loop failed: {exc}") from None

    def queue(self, problem: LevelProblem, reducer: GramReducer, chain_from: GpuLevelLM | None = None,
              timings: dict[str, float] | None = None) -> None:
        """Queue the level without waiting for it (read() gets the outcome). With `chain_from`, the level
        queued before it on the same projector: this one starts where that one ends, its first evaluation
        made here (problem.base, lo and hi are then made on the GPU). Without, as solve(); `timings` as
        there."""
        try:
            self._queue(problem, reducer, True, timings, chain_from)
        except moderngl.Error as exc:
            raise ShaderError(f"the GPU's LM loop failed: {exc}") from None

    def _queue(self, problem: LevelProblem, reducer: GramReducer, gradient_step: bool,
               timings: dict[str, float] | None, chain_from: GpuLevelLM | None) -> None:
        pr, p = self.projector, len(problem.cols)
        if not 1 <= p <= MAX_PARAMS:
            raise ProjectorError(f"the GPU's LM takes 1 to {MAX_PARAMS} free controls, got {p}")
        activate(self.ctx)
        self._state.write(self._pack(problem).tobytes())
        texels = reducer.texels
        on = np.zeros(N_ARGS, np.uint32)
        on[ARG_DRAW: ARG_DRAW + 2] = (pr.n_draw_vertices, 1)
        for at, groups in ((ARG_DEFORM, pr.deform_groups), (ARG_TEXELS, -(-texels.n // 64)),
                           (ARG_GRAM, reducer.groups), (ARG_SUM, reducer.sum_groups), (ARG_RASTER, pr.raster_groups)):
            on[at: at + 3] = (groups, 1, 1)
        on[ARG_RESOLVE: ARG_RESOLVE + 3] = (*pr.resolve_groups, 1)
        shadow_on_compute = pr.shadow_on_compute
        self._args.write(np.concatenate([np.zeros(N_ARGS, np.uint32), on]).tobytes())
        self._uniforms(problem, reducer.n_refs)
        pr._bind_mesh()  # positions, UVs, indices and the pose, for every pass of the loop
        self._bind()
        timed = _Timer(self.ctx, timings)
        calls: list[Callable[[], None]] = []
        if chain_from is not None:  # the start's pose where the level before ends, then its evaluation
            if not problem.start_on_gpu or problem.lower is None or problem.upper is None:
                raise ProjectorError("a chained level makes its start on the GPU: no equations, but the ranges")
            chain_from._state.bind_to_storage_buffer(17)
            self._step(3)
            pr.deform_pass()
            if shadow_on_compute:
                pr.compute_shadow_pass()
            else:
                pr.raster_shadow_pass()  # with the depth range of the frame's first level
            pr.texel_pass(texels, gradient_step)
            reducer.sigmas_on_gpu()
            reducer.run()
            self._bind()
        with timed("lm"):
            self._step(2 if problem.start_on_gpu else 0)
        for step in range(problem.max_nfev):
            if step and timings is None:  # after one full step every binding and uniform stands: bare calls
                for call in calls:
                    call()
                continue
            with timed("deform"):
                pr.deform_pass(self._args, 4 * ARG_DEFORM)
            with timed("shadow"):
                if shadow_on_compute:
                    pr.compute_shadow_pass(self._args, 4 * ARG_RASTER, 4 * ARG_RESOLVE)
                else:
                    pr.raster_shadow_pass(self._args)
            with timed("texels"):
                pr.texel_pass(texels, gradient_step, self._args, 4 * ARG_TEXELS)
            with timed("gram"):
                reducer.run(self._args, 4 * ARG_GRAM, 4 * ARG_SUM)
            with timed("lm"):
                self._bind()
                self._step(1)
            if step == 0:
                calls = (pr.loop_calls(self._args, 4 * ARG_DEFORM, 4 * ARG_DRAW, 4 * ARG_RASTER, 4 * ARG_RESOLVE,
                                       texels, 4 * ARG_TEXELS)
                         + reducer.loop_calls(self._args, 4 * ARG_GRAM, 4 * ARG_SUM)
                         + [partial(self._prog.run, 1), self.ctx.memory_barrier])

    def read(self, problem: LevelProblem) -> LevelOutcome:
        """The outcome of the level queued last on this loop (waits for the GPU)."""
        p = len(problem.cols)
        try:
            st = np.frombuffer(self._state.read(size=8 * S_JTJ), dtype=np.float64)
        except moderngl.Error as exc:
            raise ShaderError(f"the GPU's LM loop failed: {exc}") from None
        vec = {name: st[at: at + p].copy() for name, at in _AT.items()}
        trials = int(round(st[S_NFEV]))

        def counts(at: int) -> tuple[int, int]:
            return int(round(st[at])), int(round(st[at + 1]))

        return LevelOutcome(vec["x"], float(st[S_COST]), vec["held"] > 0.5, trials, counts(S_LAST_VALID),
                            WHY.get(int(round(st[S_WHY])), "unknown"), float(st[S_INITIAL_COST]),
                            counts(S_START_VALID), bool(st[S_SKIPPED] > 0.5),
                            st[S_BASE: S_BASE + self.projector.rig.n_params].copy(), vec["lo"], vec["hi"])

    def _pack(self, pb: LevelProblem) -> np.ndarray:
        p = len(pb.cols)
        st = np.zeros(N_STATE)
        st[S_COST], st[S_MU], st[S_NU] = pb.cost, INITIAL_DAMPING, 2.0
        st[S_FTOL], st[S_XTOL] = pb.ftol, pb.xtol
        st[S_W_PRIOR] = pb.prior_weight if pb.prior is not None else 0.0
        st[S_W_DEFAULT] = pb.default_weight
        for q, (w, n) in enumerate(zip(pb.ref_weights, pb.n_seen, strict=True)):
            st[S_REF_W + q], st[S_N_SEEN + q] = w, n
        st[S_MIN_VALID], st[S_MIN_TEXELS] = pb.min_valid, pb.min_texels
        values = {"lo": pb.lo, "hi": pb.hi, "scale": pb.scale, "d2": pb.d2, "jtr": pb.jtr,
                  "prior": pb.prior if pb.prior is not None else np.zeros(p), "default": pb.defaults,
                  "lower": pb.lower, "upper": pb.upper}
        for name, v in values.items():
            if v is not None:
                st[_AT[name]: _AT[name] + p] = v
        st[S_BASE: S_BASE + len(pb.base)] = pb.base
        if pb.jtj is not None:
            st[S_JTJ: S_JTJ + p * p] = np.asarray(pb.jtj, dtype=np.float64).ravel()
        return st

    def _uniforms(self, pb: LevelProblem, n_refs: int) -> None:
        prog, rig = self._prog, self.projector.rig
        kinds = [RIGID_KINDS.index(k) for k in pb.rigid_entries]
        key = (self._token, pb.cols.tobytes(), tuple(kinds), n_refs, pb.max_nfev, pb.project)
        if uniforms_hold(prog, "solve", key):
            return
        prog["n_params"].value = len(pb.cols)
        prog["n_theta"].value = rig.n_params
        prog["n_targets"].value = len(rig.target_names)
        prog["n_refs"].value = n_refs
        prog["max_nfev"].value = pb.max_nfev
        prog["project"].value = int(pb.project)
        _write_ints(prog, "cols", np.pad(pb.cols, (0, MAX_PARAMS - len(pb.cols))))
        _write_ints(prog, "rigid_theta", np.array(self._rigid_theta))
        _write_ints(prog, "rigid_kind", np.pad(np.array(kinds, dtype=np.int64), (0, 8 - len(kinds))))
        prog["n_rigid"].value = len(kinds)
        prog["pivot"].value = tuple(float(v) for v in rig.pivot)
        mark_uniforms(prog, "solve", key)

    def _bind(self) -> None:
        self.projector.pose.bind_to_storage_buffer(12)
        self._state.bind_to_storage_buffer(13)
        self._mix.bind_to_storage_buffer(14)
        self._args.bind_to_storage_buffer(15)

    def _step(self, mode: int) -> None:
        self.ctx.memory_barrier()
        self._prog["mode"].value = mode
        self._prog.run(group_x=1)
        self.ctx.memory_barrier()

    def release(self) -> None:
        """Free the GPU buffers."""
        activate(self.ctx)
        for b in (self._state, self._mix, self._args):
            b.release()


class _Timer:
    """`with timer(name):` adds the seconds of a pass, waited for, to timings[name] (no-op without timings)."""

    def __init__(self, ctx: moderngl.Context, timings: dict[str, float] | None):
        self.ctx, self.timings = ctx, timings
        self._name, self._t0 = "", 0.0

    def __call__(self, name: str) -> _Timer:
        self._name = name
        return self

    def __enter__(self) -> None:
        if self.timings is not None:
            self._t0 = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        if self.timings is not None:
            self.ctx.finish()
            self.timings[self._name] = self.timings.get(self._name, 0.0) + time.perf_counter() - self._t0


def _write_ints(prog: moderngl.ComputeShader, name: str, values: np.ndarray) -> None:
    """A whole int uniform array (compilers may keep fewer elements than declared: write those)."""
    if name not in prog:
        return
    u = prog[name]
    flat = np.ascontiguousarray(values, dtype=np.int32).reshape(-1)
    u.write(flat[: max(u.array_length, 1)].tobytes())
