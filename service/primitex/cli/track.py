"""`primitex track`: solve a shot from its keys and write the result JSON.

`run_track` is three steps: `validate` loads and checks every input before any solve, `plan` decides what an
earlier result at --out lets this run keep, and `solve_and_write` tracks the rest, rewriting the result as it
grows.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from ..camera import CameraFile
from .common import (
    CLIError,
    add_rig_and_camera,
    check_out,
    err,
    parse_frames,
    parse_key,
    parse_levels,
    read_params,
    user_errors,
    view_names,
    write_json_atomic,
)

if TYPE_CHECKING:
    from ..camera import Camera
    from ..plates import PlateSequence
    from ..rig.model import Rig
    from ..solve.settings import SolveSettings
    from ..solve.track import TrackResult
    from ._tracker import RecordingTracker

WRITE_EVERY_S = 2.0  # the result JSON is rewritten at most this often while a shot is solved (and at the end)


HELP = "solve the rig controls of a plate sequence from keyed frames"
DESCRIPTION = ("Solve every frame's rig controls from one or more keyed frames; writes the "
               "result JSON (rewritten as frames are solved; a rerun resumes).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `track` command's arguments."""
    from ..solve.settings import MAX_REFINE_FRAMES
    add_rig_and_camera(parser, "camera JSON (per-frame overrides for moving cameras); repeat it with --plates for "
                       "several views (stereo head-mounted or witness cameras), in the same order", repeat=True)
    parser.add_argument("--plates", required=True, action="append",
                        help="plate pattern, e.g. 'DIR/plate.####.exr' (one per --camera, in the same order)")
    parser.add_argument("--view-weight", type=float, action="append", metavar="W",
                        help="each view's weight in the cost, once per --camera in the same order (default 1 each; "
                        "0 leaves a view out of the solve)")
    parser.add_argument("--frames", required=True, help="frame range, e.g. 1001-1100, 1001-1100x2, 1001,1005,1010-1020")
    parser.add_argument("--key", action="append", metavar="FRAME=KEY.json",
                    help="a keyed frame and its params JSON (repeat for several keys)")
    parser.add_argument("--levels", help="pyramid texture sizes, coarse to fine (default 256,512,1024,2048)")
    parser.add_argument("--mask", help="texture-space mask: an image or a mask JSON (every view's)")
    parser.add_argument("--view-mask", action="append", metavar="PATH",
                        help="a texture-space mask per view instead of --mask: once per --camera, in the same order")
    parser.add_argument("--lock", help="comma-separated controls to keep at their key values")
    parser.add_argument("--jacobian", choices=("analytic", "fd"), help="Jacobian: analytic (default) or fd")
    parser.add_argument("--solver", choices=("auto", "gpu", "cpu", "scipy"),
                    help="where the normal equations are summed and LM runs: gpu (compute shader), cpu (numpy), "
                    "scipy (numpy + scipy's MINPACK, the reference); auto (default): gpu on a hardware GPU, cpu on "
                    "llvmpipe")
    parser.add_argument("--robust", type=float, metavar="C",
                    help="robust texel weights 1/sqrt(1 + r^2/C^2), r a texel's residual at a level's start or at the "
                    "frame's predicted expressions, the larger (default 1; 0: off): shading that changes on moving "
                    "lips pulls less (docs/accuracy.md)")
    parser.add_argument("--robust-from", type=int, metavar="SIZE",
                    help="apply --robust from this texture size up (default 512: the coarsest level, where a moved "
                    "head's pose is found, solves unweighted); 0: every level")
    parser.add_argument("--shading-light", choices=("key", "off"),
                        help="key (default): each run fits a light fixed in the world to its key's plate and its "
                        "shading is taken out with the rest (a lip moving across the light's terminator is not read "
                        "as motion); off: the normals' polynomials alone, e.g. for a light that moves with the face")
    parser.add_argument("--plate-colorspace", help="convert plates from this colourspace to linear (OCIO name)")
    parser.add_argument("--plate-layer", metavar="NAME", help="read the plates' layer NAME of multi-layer EXRs "
                    "(diffuse for diffuse.R, diffuse.G, diffuse.B); needed when a plate has no plain R, G, B")
    parser.add_argument("--refine-keys", action="store_true",
                    help="line the keys up with their plates first: refine the camera (position, rotation, focal "
                         "length) from the keys' outlines and eye and mouth openings against the plates' edges, "
                         "solve through it and write it into the result ('camera'; the other views' in "
                         "'view_cameras')")
    parser.add_argument("--no-refine-views", action="store_true",
                    help="with several views: solve through the camera files as given (by default every view's "
                         "camera is refined from its plates at the keys, as --refine-keys does, so the views "
                         "agree where the head is)")
    parser.add_argument("--refine-views-as", choices=("rig", "each"),
                    help="how several views' cameras are refined: each (default), every view on its own (witness "
                         "cameras calibrated apart); rig, all at once as one rig, their places relative to the "
                         "first camera as the files say (a stereo head-mounted rig, or cameras calibrated "
                         "together), each view on its own instead where that lines the keys up over 1 px better")
    parser.add_argument("--refine-frames", type=int, metavar="N", default=0,
                    help="with --refine-keys (implied): then track N frames next to each key through the refined "
                         "camera and refine it again from the keys and those frames together (0 to "
                         f"{MAX_REFINE_FRAMES}; default 0, the keys alone)")
    parser.add_argument("--preview-dir", metavar="DIR",
                        help="write the status page's previews into DIR as frames are solved and of the last frame at "
                        "the end: pyramid.png and overlay.png (the plate with the solved mesh), the other views' in "
                        "DIR/views/NAME/, preview.json naming the frame")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--out", required=True, help="result JSON")


def run(args: argparse.Namespace) -> int:
    """`primitex track`: solve a shot from its keys; write the result JSON."""
    check_out(args.out)
    keys: dict[int, Path] = {}
    for spec in args.key or []:
        f, p = parse_key(spec)
        if f in keys:
            raise CLIError(f"--key: frame {f} is keyed twice ({keys[f]} and {p})")
        keys[f] = p
    cameras, plates = list(args.camera), list(args.plates)
    if len(cameras) != len(plates):
        raise CLIError(f"--camera is given {len(cameras)} time(s) but --plates {len(plates)}: give one --plates per "
                       "--camera, in the same order (one pair per view)")
    weights = list(args.view_weight) if args.view_weight else None  # their count is checked with the views
    view_masks = [Path(m) for m in args.view_mask] if args.view_mask else None
    req = TrackRequest(
        rig=Path(args.rig), camera=Path(cameras[0]), plates=plates[0], frames=parse_frames(args.frames), keys=keys,
        out=Path(args.out), levels=parse_levels(args.levels) if args.levels is not None else None,
        mask=Path(args.mask) if args.mask else None,
        lock=tuple(n.strip() for n in (args.lock or "").split(",") if n.strip()),
        jacobian=args.jacobian, solver=args.solver, robust=args.robust, robust_from=args.robust_from,
        shading_light=args.shading_light,
        colorspace=args.plate_colorspace,
        layer=args.plate_layer, rig_primitives=args.rig_primitives, rig_untracked=args.rig_untracked,
        progress=not args.no_progress, refine_keys=args.refine_keys, refine_frames=args.refine_frames,
        refine_views=not args.no_refine_views, refine_views_as=args.refine_views_as,
        views=[(Path(c), pl) for c, pl in zip(cameras[1:], plates[1:], strict=True)], view_weights=weights,
        view_masks=view_masks,
        preview_dir=Path(args.preview_dir) if args.preview_dir else None,
    )
    summary = run_track(req)
    report(summary, sys.stdout, sys.stderr)
    return 0


@dataclass
class TrackRequest:
    """Everything `primitex track` needs (what its command line names)."""

    rig: Path
    camera: Path
    plates: str
    frames: list[int]
    keys: dict[int, Path]
    out: Path
    levels: tuple[int, ...] | None = None
    mask: Path | None = None
    lock: tuple[str, ...] = ()
    jacobian: str | None = None
    solver: str | None = None
    robust: float | None = None
    robust_from: int | None = None
    shading_light: str | None = None
    colorspace: str | None = None
    layer: str | None = None
    rig_primitives: list[str] | None = None
    rig_untracked: str | None = None
    settings: SolveSettings | None = None
    progress: bool = True
    refine_keys: bool = False
    refine_frames: int = 0  # --refine-frames (implies refine_keys)
    refine_views: bool = True  # several views: refine every view's camera from the keys (--no-refine-views)
    refine_views_as: str | None = None  # --refine-views-as: "rig" or "each" (None: the settings' default, each)
    views: list[tuple[Path, str]] = field(default_factory=list)  # more views: (camera JSON, plate pattern) each
    view_weights: list[float] | None = None  # every view's weight, the first's first (None: 1 each)
    view_masks: list[Path] | None = None  # every view's texture-space mask, the first's first (None: `mask` for all)
    preview_dir: Path | None = None  # --preview-dir: the previews of every solved view (track_previews.py)


@dataclass
class TrackSummary:
    """What a track run did: the result, what was kept and solved, warnings, timing."""

    result: TrackResult
    rig: Rig
    cameras: Any  # the camera file, or the tracker's refined cameras (same .camera(frame) interface)
    plates: PlateSequence
    settings: SolveSettings
    out: Path
    kept: list[int] = field(default_factory=list)
    solved: list[int] = field(default_factory=list)
    seconds: float = 0.0
    warnings: dict[int, list[str]] = field(default_factory=dict)
    key_warnings: list[str] = field(default_factory=list)
    refined: str = ""  # what --refine-keys changed in the camera, when it ran

    @property
    def seconds_per_frame(self) -> float:
        """Wall-clock solve time per frame solved in this run."""
        return self.seconds / max(len(self.solved), 1)


def run_track(req: TrackRequest, stdout: TextIO | None = None, stderr: TextIO | None = None) -> TrackSummary:
    """`primitex track`'s work: validate everything, check the plates, solve the shot, write the result JSON.

    The result is rewritten atomically while frames are solved (and whatever is solved is written when a
    later frame fails or the run is interrupted); an earlier result at `req.out` for the same controls and
    keys is resumed from.
    """
    out_s = stdout or sys.stdout
    err_s = stderr or sys.stderr
    inputs = validate(req)
    return solve_and_write(inputs, plan(inputs, out_s, err_s), out_s, err_s)


# ---- validate ---------------------------------------------------------------------------------------------
class WatchedCameras(CameraFile):
    """A camera file whose .last_frame is the last frame .camera() was asked for: it names the frame a failure
    in the middle of a solve happened at."""

    last_frame: int | None = None

    @classmethod
    def watch(cls, cameras: CameraFile) -> WatchedCameras:
        """`cameras` watched."""
        return cls(cameras.base, cameras.frames, cameras.source)

    def camera(self, frame: int | None = None) -> Camera:
        """The camera of `frame` (the base camera for None), remembered as the last asked for."""
        self.last_frame = frame
        return super().camera(frame)


class TrackerSlot:
    """The tracker of a run, made after the inputs that ask for it (the mask's per-level weights)."""

    def __init__(self) -> None:
        self.tracker: RecordingTracker | None = None

    def get(self) -> RecordingTracker:
        """The run's tracker (once solve_and_write has made it)."""
        assert self.tracker is not None, "the tracker is made before any level is solved"
        return self.tracker


@dataclass
class TrackInputs:
    """A request's inputs, loaded and checked: nothing here is solved yet."""

    req: TrackRequest
    frames: list[int]
    rig: Rig
    keys: dict[int, np.ndarray]
    cameras: WatchedCameras
    plates: PlateSequence
    settings: SolveSettings
    mask: Callable[[int], np.ndarray] | None
    slot: TrackerSlot
    views: list[Any] = field(default_factory=list)  # the other views (solve.views.View), checked
    weight: float = 1.0  # the first view's weight


def validate(req: TrackRequest) -> TrackInputs:
    """Load and check the rig, keys, locks, cameras, plates (every view's) and settings of a request, before
    any solve."""
    from ..rig import load_rig
    from ..solve.errors import TrackError
    from ..solve.jobs import mask_function
    from ..solve.segments import check_keys
    from ..solve.views import View

    frames = sorted(set(req.frames))
    if not frames:
        raise CLIError("--frames is empty")
    rig = load_rig(req.rig, track=req.rig_primitives, untracked=req.rig_untracked)

    # keys, locks
    check_keys(frames, req.keys, {f: str(p) for f, p in req.keys.items()})
    keys = {f: read_params(p, rig, f"key {f}") for f, p in sorted(req.keys.items())}
    unknown = [n for n in req.lock if n not in rig.param_names]
    if unknown:
        raise TrackError(f"--lock names unknown control(s) {', '.join(map(repr, unknown))}; the rig's controls are "
                         f"{', '.join(rig.param_names)}")
    if req.lock and set(req.lock) >= set(rig.param_names):
        raise TrackError("--lock locks every control: nothing is left to solve")

    # camera, plates (all checked before any solve), the first view's and then the others'
    cameras, plates = _view_inputs(req, req.camera, req.plates, frames, rig, keys)
    weights = list(req.view_weights) if req.view_weights is not None else [1.0] * (1 + len(req.views))
    if len(weights) != 1 + len(req.views):
        raise CLIError(f"--view-weight is given {len(weights)} time(s) for {1 + len(req.views)} view(s): give one "
                       "per --camera, in the same order, or none")
    for i, wt in enumerate(weights):
        if not np.isfinite(wt) or wt < 0 or (i == 0 and wt == 0):
            raise CLIError(f"--view-weight {wt!r} (view {i + 1}): use a weight >= 0 (above 0 for the first view)")
    views = []
    for name, (cam_path, pattern), wt in zip(view_names(1 + len(req.views))[1:], req.views, weights[1:], strict=True):
        vcam, vplates = _view_inputs(req, cam_path, pattern, frames, rig, keys)
        views.append(View(name, vcam, vplates, wt))

    settings = _settings(req)
    if req.preview_dir is not None:
        from .track_previews import check_preview_dir

        check_preview_dir(req.preview_dir)
    slot = TrackerSlot()
    if req.view_masks is not None:
        if req.mask is not None:
            raise CLIError("--mask and --view-mask: give one mask for every view (--mask) or one per view "
                           "(--view-mask), not both")
        if len(req.view_masks) != 1 + len(views):
            raise CLIError(f"--view-mask is given {len(req.view_masks)} time(s) for {1 + len(views)} view(s): give "
                           "one per --camera, in the same order")
        masks = [mask_function(m, rig, slot.get) for m in req.view_masks]  # each checked against the rig now
        mask = masks[0]
        for v, m in zip(views, masks[1:], strict=True):
            v.mask = m
    else:
        mask = mask_function(req.mask, rig, slot.get) if req.mask is not None else None
        for v in views:
            v.mask = mask  # the texture-space mask is the rig's: the same for every view
    return TrackInputs(req, frames, rig, keys, cameras, plates, settings, mask, slot, views, weights[0])


def _view_inputs(req: TrackRequest, camera: Path, pattern: str, frames: list[int], rig: Rig,
                 keys: dict[int, np.ndarray]) -> tuple[WatchedCameras, PlateSequence]:
    """One view's camera file and plates, checked: every frame's plate there, the camera's size the plates',
    and the rig (posed as the keys) in its view at the keys and at every frame."""
    from ..camera import CameraError
    from ..plates import PlateSequence, format_frames

    cameras = WatchedCameras.watch(CameraFile.load(camera))
    plates = PlateSequence(pattern, frames, req.colorspace, layer=req.layer)
    plates.check()
    w, h = plates.resolution
    for f in frames:
        cam = cameras.camera(f)
        if cam.resolution != (w, h):
            raise CLIError(f"camera {camera} (frame {f}) is {cam.width}x{cam.height} but the plates "
                           f"{plates.pattern.name} are {w}x{h}")
    for f, th in keys.items():
        try:
            cameras.camera(f).check_sees(rig.deform(th), f"the rig at key frame {f}")
        except CameraError as exc:
            raise CameraError(f"camera {camera} (frame {f}): {exc}") from None
    # a frame whose camera sees nothing of the rig (posed as its nearest key) cannot be solved: say so now
    blind = []
    posed = {k: rig.deform(th) for k, th in keys.items()}
    for f in frames:
        nearest = min(keys, key=lambda k: (abs(k - f), k))
        try:
            cameras.camera(f).check_sees(posed[nearest])
        except CameraError:
            blind.append(f)
    if blind:
        raise CameraError(f"camera {camera} sees none of the rig at frame(s) {format_frames(blind)} (posed as "
                          "the nearest key): check the per-frame world_from_camera overrides")
    return cameras, plates


def _settings(req: TrackRequest) -> SolveSettings:
    """The request's solve settings: its SolveSettings (or the defaults) with the command line's overrides."""
    from ..solve.settings import MAX_REFINE_FRAMES, REFINE_VIEWS_AS, SHADING_LIGHTS, SOLVERS, SolveSettings

    settings = req.settings or SolveSettings()
    if req.levels is not None:
        # levels asked for by name are solved as given: the level rule (min_texel_px) leaves out only defaults
        settings = replace(settings, levels=parse_levels(req.levels), min_texel_px=0.0)
    if req.jacobian is not None:
        if req.jacobian not in ("analytic", "fd"):
            raise CLIError(f"--jacobian {req.jacobian!r}: use analytic or fd")
        settings = replace(settings, jacobian=req.jacobian)
    if req.solver is not None:
        if req.solver not in SOLVERS:
            raise CLIError(f"--solver {req.solver!r}: use {', '.join(SOLVERS)}")
        settings = replace(settings, solver=req.solver)
    if req.robust is not None:
        if not req.robust >= 0:
            raise CLIError(f"--robust {req.robust!r}: use 0 (off) or a positive scale, e.g. 0.5")
        settings = replace(settings, robust_c=float(req.robust))
    if req.robust_from is not None:
        if req.robust_from < 0:
            raise CLIError(f"--robust-from {req.robust_from!r}: use 0 (every level) or a texture size, e.g. 512")
        settings = replace(settings, robust_from=int(req.robust_from))
    if req.shading_light is not None:
        if req.shading_light not in SHADING_LIGHTS:
            raise CLIError(f"--shading-light {req.shading_light!r}: use {' or '.join(SHADING_LIGHTS)}")
        settings = replace(settings, shading_light=req.shading_light)
    if req.refine_keys:
        settings = replace(settings, refine_keys=True)
    if not req.refine_views:
        settings = replace(settings, refine_views=False)
    if req.refine_views_as is not None:
        if req.refine_views_as not in REFINE_VIEWS_AS:
            raise CLIError(f"--refine-views-as {req.refine_views_as!r}: use {' or '.join(REFINE_VIEWS_AS)}")
        settings = replace(settings, refine_views_as=req.refine_views_as)
    n = req.refine_frames
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_REFINE_FRAMES:
        raise CLIError(f"--refine-frames {n!r}: use a number of frames from 0 to {MAX_REFINE_FRAMES} (0: refine "
                       "from the keys alone)")
    if n > 0:
        settings = replace(settings, refine_keys=True, refine_frames=n)
    return settings


# ---- plan -------------------------------------------------------------------------------------------------
@dataclass
class TrackPlan:
    """What this run keeps from an earlier result at --out, and what is left to solve."""

    out: Path
    kept: list[int]  # frames kept from the earlier result
    final: dict[int, np.ndarray]  # the keys and the kept frames (solved frames join as they become final)
    stats: dict[int, dict[str, Any]]
    todo: list[int]  # the frames to solve
    n_solves: int  # frame solves that makes (a frame between two keys is solved from both)

    def keep(self) -> dict[int, np.ndarray]:
        """The kept frames' controls, for the tracker."""
        return {f: self.final[f] for f in self.kept}


def _resumable(out: Path, rig: Rig, keys: dict[int, np.ndarray], frames: list[int]
               ) -> tuple[dict[int, np.ndarray], dict[int, Any], str]:
    """Frames of an earlier result at `out` that this run can keep, their stats, and a note for the user.

    Kept only when the result is for the same controls and the same keys (frames and values).
    """
    from ..export import ExportError, load_result

    if not out.exists():
        return {}, {}, ""
    try:
        old = load_result(out)
    except ExportError as exc:
        raise CLIError(f"--out {out} exists but is not a primitex result ({exc}); remove it or pick another --out"
                       ) from None
    if old.params != rig.param_names:
        return {}, {}, f"{out} holds a result for other controls: solving from scratch and replacing it"
    old_keys = {f for f, s in old.stats.items() if isinstance(s, dict) and s.get("key")}
    same = old_keys == set(keys) and all(
        f in old.frames and np.allclose(rig.params_from_dict(old.frames[f]), th, rtol=0, atol=1e-9)
        for f, th in keys.items())
    if not same:
        return {}, {}, f"{out} holds a result from other keys: solving from scratch and replacing it"
    wanted = set(frames) - set(keys)
    already = {f: rig.params_from_dict(v) for f, v in old.frames.items() if f in wanted}
    return already, {f: old.stats.get(f, {}) for f in already}, ""


def plan(inputs: TrackInputs, out_s: TextIO, err_s: TextIO) -> TrackPlan:
    """The frames an earlier result at --out lets this run keep, and those left to solve (said on the streams).

    Frames before the first key and after the last are each solved from one key, so a frame there is final as
    soon as it is solved: of those, the already-solved run that joins the key is kept, and the tracker goes on
    from its last frame (still anchored to the key). A segment between two keys is kept only when complete,
    since it is blended from both ends.
    """
    from ..plates import format_frames

    frames, keys = inputs.frames, inputs.keys
    out = Path(inputs.req.out)
    already, old_stats, note = _resumable(out, inputs.rig, keys, frames)
    if note:
        print(note, file=err_s)
    from ..solve.segments import split_shot

    kept: list[int] = []
    n_solves = 0  # frame solves left: a frame between two keys is solved from both (blend) or the nearer one
    twice = inputs.settings.between_keys == "blend"
    for seg in split_shot(frames, list(keys)):
        held = seg.kept(already)
        kept += held
        n_solves += (len(seg.frames) - len(held)) * (2 if seg.kind == "between" and twice else 1)
    kept.sort()
    final: dict[int, np.ndarray] = dict(keys)
    stats: dict[int, dict[str, Any]] = {f: {"key": True} for f in keys}
    for f in kept:
        final[f] = already[f]
        stats[f] = {**(old_stats.get(f) or {}), "kept": True}
    if kept:
        print(f"resuming {out}: kept {len(kept)} frame(s) already solved ({format_frames(kept)}); "
              "delete it to solve them again", file=out_s)
    todo = [f for f in frames if f not in final]
    return TrackPlan(out, kept, final, stats, todo, n_solves)


# ---- solve and write --------------------------------------------------------------------------------------
class ResultWriter:
    """The result JSON at `out`, rewritten atomically at most every WRITE_EVERY_S while frames are solved."""

    def __init__(self, out: Path, current: Callable[[], TrackResult]):
        self.out, self._current = out, current
        self._last = time.monotonic()
        self.dirty = False  # frames became final since the last write

    def write(self, result: TrackResult | None = None, force: bool = False) -> None:
        """Write `result` (default: the current one) when forced, or when it changed and the interval is over."""
        if not (force or (self.dirty and time.monotonic() - self._last >= WRITE_EVERY_S)):
            return
        write_json_atomic(self.out, (result or self._current()).to_json())
        self._last = time.monotonic()
        self.dirty = False


class ShotRun:
    """The solve-and-write step of one track: its tracker, progress bar and the result as it grows."""

    def __init__(self, inputs: TrackInputs, plan: TrackPlan, err_s: TextIO):
        from tqdm import tqdm

        from ._tracker import RecordingTracker

        self.inputs, self.plan = inputs, plan
        self.lo, self.hi = min(inputs.keys), max(inputs.keys)
        self.writer = ResultWriter(plan.out, self.current)
        self.bar = tqdm(total=plan.n_solves, desc="track", unit="frame", file=err_s,
                        disable=not inputs.req.progress or plan.n_solves == 0, dynamic_ncols=True)
        self.tracker = RecordingTracker(inputs.rig, inputs.cameras, inputs.plates, inputs.settings, mask=inputs.mask,
                                        locked=tuple(inputs.req.lock), progress=self.on_progress,
                                        extra_views=inputs.views, weight=inputs.weight)
        inputs.slot.tracker = self.tracker
        self.previews = None
        if inputs.req.preview_dir is not None:
            from .track_previews import TrackPreviews

            self.previews = TrackPreviews(Path(inputs.req.preview_dir), self.tracker, err_s)

    def current(self) -> TrackResult:
        """The result so far: the keys, the kept frames and the frames already final."""
        from ..solve.track import TrackResult

        p, t = self.plan, self.tracker
        return TrackResult(self.inputs.rig.param_names, dict(p.final), dict(p.stats), dict(t.key_checks),
                           t.refined_camera, dict(t.view_cameras))

    def on_progress(self, frame: int, st: dict[str, Any]) -> None:
        """The tracker solved `frame`: advance the bar; a frame solved from one key is final, so write it."""
        cost = st.get("cost") or {}
        valid = st.get("valid_fraction") or {}
        post: dict[str, Any] = {"frame": frame}
        if cost:
            post["cost"] = f"{list(cost.values())[-1]:.3g}"
        if valid:
            post["valid"] = f"{list(valid.values())[-1]:.0%}"
        self.bar.set_postfix(post, refresh=False)
        self.bar.update(1)
        if self.previews is not None:  # the tracker is between frames here: previews leave the solve alone
            self.previews.frame_solved(frame, self.tracker.last.get(frame))
        if (frame < self.lo or frame > self.hi) and frame in self.tracker.last:  # solved from one key: final now
            self.plan.final[frame] = self.tracker.last[frame]
            self.plan.stats[frame] = st
            self.writer.dirty = True
            self.writer.write()


def solve_and_write(inputs: TrackInputs, plan: TrackPlan, out_s: TextIO, err_s: TextIO) -> TrackSummary:
    """Check the keys (and refine the camera), solve the frames left to solve and write the result JSON."""
    cameras, settings, out, final, stats = inputs.cameras, inputs.settings, plan.out, plan.final, plan.stats
    shot = ShotRun(inputs, plan, err_s)
    tracker = shot.tracker
    t0 = time.perf_counter()
    cameras.last_frame = None
    try:
        # the key check (and --refine-keys) first, so that its warnings come before the frames
        tracker.prepare_keys(inputs.keys, inputs.frames)
        # with --refine-keys, or (several views) refine_views: each camera the keys refined
        source = "the keys" + (f" and {settings.refine_frames} frame(s) next to each" if settings.refine_frames
                                else "")
        if tracker.refined_camera is not None:
            print(f"refined the camera from {source} ({refined_text(cameras, tracker.cameras)}); solving through it "
                  f"(written into {out} as 'camera')", file=out_s)
        for name, other in zip([v.name for v in inputs.views if v.weight > 0], tracker.other_views, strict=True):
            if other.refined_camera is not None:
                rig = "; as one rig with the first view" if tracker.views_refined_as_rig else ""
                print(f"refined the camera of view {name!r} ({refined_text(other.base_cameras, other.cameras)}{rig}; "
                      f"written into {out} as 'view_cameras')", file=out_s)
        for w in tracker.key_warnings:
            err(f"warning: {w}", err_s)
        result = tracker.track(inputs.frames, inputs.keys, already=plan.keep()) if plan.todo else None
        if result is not None and shot.previews is not None and result.frames:
            last = max(result.frames)  # the shot's last frame, as solved (blended between keys)
            shot.previews.write(last, result.frames[last])
    except BaseException as exc:
        shot.bar.close()
        n_done = len([f for f in plan.todo if f in final])
        if n_done:
            shot.writer.write(force=True)
            print(f"{out}: kept the {len(final)} frame(s) solved so far ({n_done} in this run); "
                  "run the same command again to resume", file=err_s)
        where = cameras.last_frame
        if isinstance(exc, user_errors()) and where is not None and f"frame {where}" not in str(exc):
            raise CLIError(f"frame {where}: {exc}") from exc  # name the frame the failure happened at
        raise
    finally:
        shot.bar.close()
        seconds = time.perf_counter() - t0
        try:
            tracker.projector.release()
            for other in tracker.other_views:
                other.projector.release()
        except Exception:  # noqa: BLE001 - releasing GL objects must not mask the real error
            pass
    if result is None:
        # nothing left to solve: the keys were still checked (and the camera refined) for the result JSON
        result = shot.current()
    for f in plan.kept:  # the tracker marks kept frames its own way ({"kept": True}): keep their earlier stats
        result.frames[f] = final[f]
        result.stats[f] = stats[f]
    result.frames = dict(sorted(result.frames.items()))
    result.stats = dict(sorted(result.stats.items()))
    shot.writer.write(result, force=True)
    solved = [f for f in plan.todo if f in result.frames]
    warnings = {f: ws for f in solved if (ws := _frame_warnings(result.stats.get(f) or {}))}
    return TrackSummary(result, inputs.rig, getattr(tracker, "cameras", cameras), inputs.plates, settings, out,
                        plan.kept, solved, seconds, warnings, list(tracker.key_warnings),
                        refined_text(cameras, tracker.cameras) if settings.refine_keys else "")


def _frame_warnings(stats: dict[str, Any]) -> list[str]:
    out = list(stats.get("warnings", []) or [])
    back = stats.get("backward")
    if isinstance(back, dict):
        out += [f"(backward) {w}" for w in back.get("warnings", []) or []]
    return out


def refined_text(given: Any, refined: Any) -> str:
    """What --refine-keys changed in the camera (base camera): focal length, position, rotation."""
    a, b = given.camera(), refined.camera()
    turn = np.degrees(np.arccos(np.clip((np.trace(a.world_from_camera[:3, :3].T @ b.world_from_camera[:3, :3]) - 1) / 2,
                                        -1.0, 1.0)))
    return (f"focal length {100 * (b.fx / a.fx - 1):+.2f}%, moved {1000 * np.linalg.norm(b.position - a.position):.1f} "
            f"mm, turned {turn:.2f} deg")


def report(summary: TrackSummary, out_s: TextIO, err_s: TextIO) -> None:
    """The end of a track run on the streams: the warnings, then what was solved, kept and written."""
    if summary.key_warnings:
        err(f"warning: {len(summary.key_warnings)} key(s) do not line up with their plates or could not be "
            f"checked (see 'keys' in {summary.out})", err_s)
    for f, ws in sorted(summary.warnings.items()):
        for w in ws:
            err(f"warning: frame {f}: {w}", err_s)
    if summary.warnings:
        err(f"warning: {len(summary.warnings)} frame(s) solved with warnings (see 'warnings' in the stats of "
            f"{summary.out})", err_s)
    n = len(summary.solved)
    rate = f" in {summary.seconds:.1f} s ({summary.seconds_per_frame:.2f} s/frame)" if n else ""
    print(f"solved {n} frame(s){rate}, kept {len(summary.kept)}, {len(summary.result.frames)} in all; "
          f"wrote {summary.out}", file=out_s)
