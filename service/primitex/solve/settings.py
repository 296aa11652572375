"""The per-frame solve's settings (`SolveSettings`): its knobs and defaults, checked on construction.

The defaults are the benchmarks' best (docs/accuracy.md, docs/performance.md); solve/level.py solves with
them and the CLI, the service and the benchmarks make them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

BOUNDS = ("projected", "active-set", "clamp", "trf", "none")
SOLVERS = ("auto", "gpu", "cpu", "scipy")
PLATE_FILTERS = ("log-shading", "log-highpass", "none")
BETWEEN_KEYS = ("blend", "nearest")
BLEND_BY = ("place", "cost")
ANCHOR_KEYS = ("near", "both")
WEAK_TARGETS = ("key", "previous")
SMOOTH_TARGETS = ("previous", "predicted")
SMOOTH_SCALES = ("median", "own", "directions")
ROBUST_AT = ("both", "prediction", "start")
SHADING_LIGHTS = ("key", "off")
REFINE_VIEWS_AS = ("rig", "each")
MAX_SHADING_DEGREE = 4  # shading_normals: the highest degree of the normals' polynomials
MAX_REFINE_FRAMES = 50  # refine_frames: at most this many frames next to each key


@dataclass(frozen=True)
class SolveSettings:
    """Knobs of the per-frame solve. The defaults are the benchmarks' best: what each one bought, measured, is in
    docs/accuracy.md and docs/design-notes.md (the comments here say what a setting does, not its figures)."""

    levels: tuple[int, ...] = (256, 512, 1024, 2048)
    # levels finer than the plate resolves are left out: a run solves the `levels` whose texels span at least this
    # many plate pixels at its key (median over the visible texels; the coarsest is always solved;
    # solve/footprint.py): 1.0 since 2026-12-24 (was 0.5), a texel per pixel at most. 0 = every level.
    min_texel_px: float = 1.0
    # texels per level used by the solve (a fixed random subset above this); one number for every level or
    # one per level, coarse to fine
    max_texels: int | tuple[int, ...] = 24576
    # with one max_texels: the levels of this size and finer (and the finest of `levels`, if it is coarser) use
    # max_texels, a coarser level of size T uses max_texels x sqrt(T / that size) (its texels are larger and its
    # plate smoother: with the default levels 256² gets half). 0 = every level max_texels
    full_texels_from: int = 1024
    max_nfev: int = 6  # LM evaluations per level (later active-set rounds get half)
    # a run's first frame (no motion to predict from: it starts at the key) gets this many times max_nfev
    first_frame_nfev: int = 2
    hidden_cost: float = 1.0  # valid-set shrinkage penalty (normalised units); 0 = the paper's metric
    temporal_weight: float = 0.01  # pull towards the previous frame's controls
    default_weight: float = 0.0  # pull towards the rig defaults
    # weak directions (solve/level.py, hold_weak_directions): the expression directions whose information from
    # the plate at a level is below weak_ratio x the median control's are pulled to the key with weak_weight x
    # that median (controls the plate cannot see, and opposing pairs' sums). 0 = off (the default since
    # 2026-12-24: it froze the eyes' controls, which hold 0.1-0.3% of the median's information on the ICT face,
    # where they animate; docs/accuracy.md). The numpy paths only (the gpu path falls back to cpu).
    weak_weight: float = 0.0
    # where the weak directions are held: at the frame before's controls ("previous": a weak control that
    # animates is not pulled back to the key's value), or at the run's key ("key", the earlier behaviour)
    weak_target: str = "previous"
    # frames between two keys: "blend" solves each from both keys (forward and backward) and blends the two by
    # the frame's place between them; "nearest" solves each once, from the nearer key (half the solves)
    between_keys: str = "blend"
    # how "blend" mixes the two: by the frame's place between the keys ("place"), or, where the two differ, by
    # whichever mix of them (the place, 0, 1/2, 1) matches both keys' textures best at the finest level up to
    # 512² ("cost": where one run went astray the other is taken; solve/track.py blend_by_cost; opt-in: it
    # cured one long shot and harmed another, docs/design-notes.md)
    blend_by: str = "place"
    # the expression controls both keys of a segment leave at their lower bound (at rest), between them: the share
    # of the mix kept above the lower of the two runs' values (1: mixed like every other control; 0: the lower
    # run's value). Such a control's error is one-sided at its bound, where the lower run is the better guess, and
    # two-sided once it moves (a blink each run follows late), where the mix is: 0.5 gives the two even odds
    rest_mix: float = 0.5
    # solve the head's rigid controls alone at the coarsest level before every level solves all controls: at
    # every frame (True), or only at a run's first frame, which has no motion to predict from ("first")
    pose_first: bool | str = "first"
    weak_ratio: float = 0.01
    # a pull of the expression controls towards the previous frame's, smooth_weight x the level's median
    # information (the same median as the weak directions'): the directions the plate sees well move as it
    # says, those it sees weakly move slowly instead of jumping between the trades the rig allows. 0 = off.
    smooth_weight: float = 0.15
    # of each opposing pair (jawLeft/jawRight, mouthLeft/mouthRight, eyeLookIn/Out, eyeLookUp/Down; solve/level.py
    # OPPOSING_PAIRS) the control nearer its lower bound is pulled to it with pair_weight x the level's median
    # information: a face does not drive both, and their sum is what the plate sees least. 0 = off.
    pair_weight: float = 0.3
    # the expression controls that the segment's keys leave at their lower bound and that start a level within
    # rest_band x their range of it are pulled to it with rest_weight x their own information (at most the level's
    # median): a control keyed at rest does not drift up, one that rises (a blink) still does. 0 = off.
    rest_weight: float = 0.3
    rest_band: float = 0.1
    # what the smooth pull (and the temporal one) pull towards: the frame before's controls ("previous"), or
    # where the frame's start predicts them ("predicted": constant velocity, `predict`), so that steady motion
    # does not lag
    smooth_target: str = "previous"
    # the smooth pull on each expression control: smooth_weight x the level's median information ("median"), or
    # x the smaller of that and the control's own ("own": a control the plate sees weakly is pulled as little,
    # relative to what the plate says of it, as one it sees well), or along each eigen-direction of the level's
    # information by smooth_weight x the smaller of the median and that direction's own ("directions": two
    # controls that move the mesh alike, such as eyeLookUp and eyeWide, keep the split the plate shows)
    smooth_scale: str = "directions"
    # start each frame at prev + predict * (prev - the one before): constant velocity
    predict: float = 1.0
    # weight of the key frame's texture as a second reference, against the frame before's at 1 (against drift:
    # an error in the frame before's controls misplaces its texture, which the next frame then follows)
    anchor_weight: float = 3.0
    # between two keys, "both": each frame is compared with both keys' textures (each at anchor_weight) as well as
    # the frame before; "near": with the key its run starts from only (the earlier behaviour)
    anchor_keys: str = "near"
    # "projected" (our LM keeps controls in range at every step: those at a bound that the gradient pushes out
    # are held there, the others stepped and the step clipped to the box; the scipy solver does "active-set"
    # instead), "active-set" (lm, then controls past their range fixed at it and the rest solved again),
    # "clamp" (lm, then clamped), "trf" (scipy trf with bounds), "none"
    bounds: str = "projected"
    jacobian: str = "analytic"  # or "fd": finite differences, one GPU pass per control (reference)
    fd_step: float = 1e-3  # finite-difference step as a fraction of each control's range
    # per-control relevance regions (the paper's future work 1): a control's Jacobian is kept only on the
    # texels it moves by more than relevance_min_m over its range, and texels no free control moves
    # are left out of the solve (they carry only noise)
    relevance: bool = False
    relevance_min_m: float = 1e-4
    # "log-shading": plates in log, and each texture difference has its projection onto a shading basis
    # (spherical harmonics of the rest pose's normals, per level) removed: no part depends on the pose, so the
    # metric's minimum stays at the truth as the head turns under a light fixed in the world.
    # "log-highpass": the plate's log minus its local mean over the face, masked by the mesh at the frame's
    # starting pose (the mask follows the pose estimate: wrong as soon as the head moves); numpy and GPU paths.
    # "none": the paper, plates as they are.
    plate_filter: str = "log-shading"
    # with "log-shading": the basis also holds the monomials up to this degree (1-4) of the texels' normals (rest
    # frame) at the level's start and at each reference's controls, so the shading an expression changes (a lip
    # that rolls turns its normals to the light; the higher degrees follow an attached shadow's edge) is not read
    # as motion. 0 = off. The numpy paths only.
    shading_normals: int = 4
    # with shading_normals: "key", each run estimates a light fixed in the world from its key's texture (a direction
    # and the direct light's strength over the ambient's; solve/light.py) and every texture's shading under it is one
    # more basis column, so the shading change a lip makes across the light's terminator is not read as motion;
    # "off": none
    shading_light: str = "key"
    # robust weights: each level's texels weighted by 1/sqrt(1 + r^2/c^2), r their residual (normalised units)
    # at robust_at, fixed for the level's solve, so texels no motion explains (shading that changes on a moving
    # lip, occluders) pull less; from robust_from up. 0 = off (1.0 the default since 2026-12-24, docs/accuracy.md).
    # The numpy paths only (the gpu path falls back to cpu).
    robust_c: float = 1.0
    # robust weights apply from this texture size up (0: every level). The coarsest level is where a moved head's
    # pose is found, and there its large starting residuals are motion, not shading: weighting them down loses
    # the head (docs/accuracy.md, "Seeds the work never looked at")
    robust_from: int = 512
    # where the robust weights' residual is taken: "prediction", at the level's starting head pose with the
    # frame's predicted expressions (the coarser levels' expression changes not yet in it, so a bias they took
    # from the lips' shading is still seen as one); "start", at the level's starting controls; "both": a texel
    # weighs the less of the two, so it counts fully only where both explain it
    robust_at: str = "both"
    # texels seen at a grazing angle weigh less: where the cosine between a texel's normal and its ray to the
    # camera is below grazing_cos, its weight falls linearly to 0 at 90 deg (each view's own, set at a level's first
    # evaluation from its starting pose). Such a texel samples the plate over a long smear that changes fast as
    # the head turns, and it is about to leave the valid set. 0 = off (0.3, 72.5 deg, the default since
    # 2026-12-24). The numpy paths only
    grazing_cos: float = 0.3
    filter_sigma_px: float = 8.0
    # LM stops when a step's actual and predicted reductions are both below ftol x the cost (MINPACK's test, on
    # accepted and rejected steps)
    ftol: float = 1e-2
    xtol: float = 1e-3
    seed: int = 0
    # "gpu": J^T J, J^T r, cost reduced on the GPU + our LM on the normal equations; "cpu": numpy reductions +
    # our LM; "scipy": numpy reductions + scipy's MINPACK LM (the reference); "auto": gpu on a hardware GPU,
    # cpu on llvmpipe. fd Jacobians and relevance regions reduce with numpy; trf bounds use scipy.
    solver: str = "auto"
    # gpu path: LM's steps solved on the GPU too (gl/lm.py: the level's loop queued at once, one read-back per
    # level); False: our LM on the host, one read-back per step
    gpu_lm: bool = True
    # line the keys up with their plates before tracking: refine the camera (extrinsics, focal length) from the
    # keys' contours against the plates' edges and solve every frame through it (solve/keys.py; --refine-keys)
    refine_keys: bool = False
    # with refine_keys: after refining from the keys, track this many frames next to each key through the refined
    # camera and refit the camera to the keys and those frames together (their solved controls and plates); 0: the
    # keys alone (solve/track.py; --refine-frames)
    refine_frames: int = 0
    # with several views and refine_keys off: refine every view's camera from its own plates at the keys, as
    # refine_keys does, so that the views agree where the head is (camera files off together move it apart in
    # each view); a view whose refinement fails keeps its camera file, with a key warning (solve/track.py;
    # --no-refine-views). One view is left as its camera file says.
    refine_views: bool = True
    # how several views' cameras are refined (refine_views, refine_keys): "each", every view on its own (witness
    # cameras calibrated apart; the default: as good as "rig" on rig-calibrated files and half the key checks'
    # time, docs/accuracy.md "The cameras refined as one rig"); "rig", all at once as one rig, their places
    # relative to the main camera as the files say (a stereo head-mounted rig, or cameras calibrated together),
    # one move of the whole rig and one focal scale fitted to every view's plates, kept unless refining each
    # view on its own lines the keys up over RIG_AGREE_PX better in some view, and refined view by view where
    # it fails, with a key warning (solve/track.py; --refine-views-as)
    refine_views_as: str = "each"

    def __post_init__(self) -> None:
        for name, allowed in (("bounds", BOUNDS), ("jacobian", ("analytic", "fd")), ("solver", SOLVERS),
                              ("plate_filter", PLATE_FILTERS),
                              ("between_keys", BETWEEN_KEYS), ("blend_by", BLEND_BY), ("anchor_keys", ANCHOR_KEYS),
                              ("weak_target", WEAK_TARGETS), ("smooth_target", SMOOTH_TARGETS),
                              ("smooth_scale", SMOOTH_SCALES), ("robust_at", ROBUST_AT),
                              ("shading_light", SHADING_LIGHTS), ("refine_views_as", REFINE_VIEWS_AS)):
            value = getattr(self, name)
            if value not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")
        if self.pose_first not in (True, False, "first"):
            raise ValueError(f"pose_first must be true, false or 'first', got {self.pose_first!r}")
        for name in ("pair_weight", "rest_weight", "rest_band", "smooth_weight", "weak_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be 0 (off) or positive, got {getattr(self, name)!r}")
        if not 0 <= self.rest_mix <= 1:
            raise ValueError(f"rest_mix must be a number from 0 to 1, got {self.rest_mix!r}")
        if not 0 <= self.grazing_cos < 1:
            raise ValueError(f"grazing_cos must be a cosine from 0 (off) to below 1, got {self.grazing_cos!r}")
        if not self.robust_c >= 0:
            raise ValueError(f"robust_c must be 0 (off) or positive, got {self.robust_c!r}")
        if isinstance(self.shading_normals, bool) or self.shading_normals not in range(MAX_SHADING_DEGREE + 1):
            raise ValueError(f"shading_normals must be 0 (off) or a degree from 1 to {MAX_SHADING_DEGREE}, got "
                             f"{self.shading_normals!r}")
        if isinstance(self.robust_from, bool) or not isinstance(self.robust_from, int) or self.robust_from < 0:
            raise ValueError(f"robust_from must be 0 (every level) or a texture size, got {self.robust_from!r}")
        if isinstance(self.full_texels_from, bool) or not isinstance(self.full_texels_from, int) \
                or self.full_texels_from < 0:
            raise ValueError(f"full_texels_from must be 0 (off) or a texture size, got {self.full_texels_from!r}")
        n = self.refine_frames
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_REFINE_FRAMES:
            raise ValueError(f"refine_frames must be an integer from 0 to {MAX_REFINE_FRAMES}, got {n!r}")
        if n > 0 and not self.refine_keys:
            raise ValueError(f"refine_frames {n} refines the camera further from frames next to the keys: it needs "
                             "refine_keys true")

    def texel_budget(self, size: int) -> int:
        """The texels the level of texture size `size` solves with (max_texels, full_texels_from)."""
        if isinstance(self.max_texels, int):
            full = min(self.full_texels_from, max(self.levels))
            if self.full_texels_from <= 0 or size >= full:
                return self.max_texels
            return max(1, round(self.max_texels * math.sqrt(size / full)))
        budgets = tuple(int(b) for b in self.max_texels)
        if len(budgets) != len(self.levels):
            raise ValueError(f"max_texels has {len(budgets)} values for {len(self.levels)} levels")
        return budgets[self.levels.index(size)]
