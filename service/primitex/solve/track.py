"""Shot tracking: frame after frame from keys, coarse to fine, with segments between keys blended.

Each frame is solved against the previous frame's texture (the paper) and, to stop drift over long
shots, against the key frame's texture too (the anchor). A segment between two keys is solved forward
from the left key and backward from the right one and the two are blended linearly, so neither end's
drift reaches the other.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from functools import cache
from typing import Any

import numpy as np

from ..camera import CameraFile
from ..gl.highpass import GpuHighpass
from ..gl.programs import ShaderError
from ..gl.projector import Projector, ProjectorSettings
from ..plates import PlateSequence
from ..rig.model import Rig
from .backward_process import MIN_FRAMES as BACKWARD_MIN_FRAMES
from .backward_process import BackwardProcess, LevelMasks, TrackerRecipe, ViewRecipe
from .backward_process import wanted as backward_wanted
from .errors import TrackError
from .footprint import resolvable_levels, texel_footprint_px
from .keys import REFERENCE_WIDTH, RIG_AGREE_PX
from .level import MIN_SPAN, LevelResult, LevelSolver, keyed_at_rest, resolve_solver, solve_levels_on_gpu, uses_gpu
from .level_data import LevelData, rest_frame_vertex_normals
from .light import KeyLight, estimate_light
from .metric import Reference
from .prefilter import EPS as PLATE_EPS
from .prefilter import log_highpass
from .segments import check_keys, solve_segment, split_shot
from .settings import SolveSettings
from .threads import single_blas_thread
from .views import MAIN, View, ViewsLevelSolver, ViewsReference, check_views

log = logging.getLogger("primitex.solve")

MIN_VALID_FRACTION = 0.05  # of the texels the reference sees
MIN_VALID_TEXELS = 64  # below this a level carries no usable signal
# blend_by "cost": the mixes of a between-keys frame's forward (0) and backward (1) answers compared, with the
# frame's place between the keys; only where the two differ by more than BLEND_GATE of some expression
# control's range (elsewhere the place is kept: no evaluation); at the finest level up to BLEND_LEVEL
BLEND_MIXES = (0.0, 0.5, 1.0)
BLEND_GATE = 0.05
BLEND_LEVEL = 512


@cache
def _reader() -> ThreadPoolExecutor:
    """One background thread for plate reads (OpenImageIO decodes without holding the GIL)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="primitex-plates")


@dataclass
class FrameOutcome:
    theta: np.ndarray
    stats: dict[str, Any]


@dataclass
class TrackResult:
    """Solved controls per frame with per-frame stats; `to_json` gives DESIGN.md's result JSON."""

    param_names: list[str]
    frames: dict[int, np.ndarray] = field(default_factory=dict)
    stats: dict[int, dict[str, Any]] = field(default_factory=dict)
    keys: dict[int, dict[str, Any]] = field(default_factory=dict)  # key check per key (solve/keys.py)
    camera: dict[str, Any] | None = None  # the refined camera JSON (--refine-keys), else None
    view_cameras: dict[str, dict[str, Any]] = field(default_factory=dict)  # the other views' refined cameras

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "params": list(self.param_names),
            "frames": {str(f): {n: float(v) for n, v in zip(self.param_names, th, strict=True)}
                       for f, th in sorted(self.frames.items())},
            "stats": {str(f): s for f, s in sorted(self.stats.items())},
        }
        if self.keys:
            out["keys"] = {str(f): dict(k) for f, k in sorted(self.keys.items())}
        if self.camera is not None:
            out["camera"] = self.camera
        if self.view_cameras:
            out["view_cameras"] = {n: c for n, c in sorted(self.view_cameras.items())}
        return out


def _rig_worse(rig: Mapping[tuple[str, int], float], each: Mapping[tuple[str, int], float]) -> str | None:
    """Where the key checks through the cameras refined as one rig leave a key's mesh more than RIG_AGREE_PX
    further off its plate than through every view refined on its own (the worst, in words); None where the rig
    does as well. Both sets of checks leave the keys' own errors; a view whose file sits elsewhere on the rig
    adds its own."""
    worst = max(((rig[k] - each[k], k) for k in rig.keys() & each.keys()), default=None)
    if worst is None or worst[0] <= RIG_AGREE_PX:
        return None
    (name, f) = worst[1]
    return (f"view {name!r} at key {f}: {rig[worst[1]]:.2f} px off through the rig, {each[worst[1]]:.2f} px on its "
            "own")


def _camera_json(cameras: CameraFile) -> dict[str, Any]:
    """A camera file as plain JSON data (DESIGN.md's camera JSON)."""
    from ..camera import _jsonable

    return _jsonable(cameras.to_dict())


ProgressFn = Callable[[int, dict[str, Any]], None]


class ShotTracker:
    """Tracks a plate sequence with one rig, one camera file and one GL projector; with `extra_views`, more
    cameras' plates of the same frames are solved with it (solve/views.py), each with its own projector.

    The main view (`cameras`, `plates`, `mask`) is the view "main" of weight `weight`; a view of weight 0
    takes no part in the solve (its plates' frames are still checked). With one view of weight 1 the solve
    is the single-view one exactly."""

    def __init__(self, rig: Rig, cameras: CameraFile, plates: PlateSequence, settings: SolveSettings | None = None,
                 mask: np.ndarray | Callable[[int], np.ndarray] | None = None, locked: tuple[str, ...] = (),
                 projector_settings: ProjectorSettings | None = None, progress: ProgressFn | None = None,
                 extra_views: Sequence[View] = (), weight: float = 1.0):
        self.rig, self.plates = rig, plates
        self.cameras = cameras
        self.base_cameras = cameras  # the camera file as given (self.cameras may become the refined one)
        settings = settings or SolveSettings()
        self.views = [View(MAIN, cameras, plates, weight, mask), *extra_views]
        check_views(self.views)
        solved = [v for v in extra_views if v.weight > 0]
        # several views sum their numpy sums (solve/views.py): the GPU reduction holds one view's references
        self.several_views = bool(solved) or weight != 1.0
        if self.several_views and resolve_solver(settings) == "gpu":
            if settings.solver == "gpu":
                log.warning("several views are solved with numpy's sums: --solver gpu holds one view; using cpu")
            settings = replace(settings, solver="cpu")
        self.settings = settings
        self.mask = mask
        unknown = [n for n in locked if n not in rig.param_names]
        if unknown:
            raise TrackError(f"--lock names unknown control(s): {', '.join(unknown)}")
        self.locked = {rig.param_names.index(n) for n in locked}
        self.free = np.array([i for i in range(rig.n_params) if i not in self.locked], dtype=np.int64)
        self.projector = Projector(rig, settings=projector_settings)
        self.progress = progress
        self._levels: dict[int, LevelData] = {}
        self._plate_cache: dict[int, np.ndarray] = {}
        self._prefetched: dict[int, Future[np.ndarray]] = {}
        self._highpass: GpuHighpass | None = None  # made on the gpu path's first plate
        self._highpass_failed = False
        self.key_warnings: list[str] = []
        self.key_checks: dict[int, dict[str, Any]] = {}  # set by prepare_keys (the result JSON's `keys`)
        self.refined_camera: dict[str, Any] | None = None  # set by prepare_keys with refine_keys
        self.view_cameras: dict[str, dict[str, Any]] = {}  # the other views' refined cameras (refine_keys)
        self._correction: Any = None  # the refined camera's CameraCorrection of the camera file as given
        self._as_rig = False  # several views: the keys refined the cameras as one rig (refine_views_as "rig")
        self._checked: list[Any] = []  # the last two key checks: ((cameras, keys), checks, warnings)
        self._prepared: tuple[Any, ...] | None = None
        # the levels the current run solves: settings.levels up to what the plate resolves (levels_for)
        self.levels: tuple[int, ...] = tuple(settings.levels)
        # the current run's key light (estimate_light; settings.shading_light): a basis column of every texture
        self.light: KeyLight | None = None
        # the other solved views: a tracker each (its projector, plates, texel sets), driven by this one
        self._others = [ShotTracker(rig, v.cameras, v.plates, settings, v.mask, locked, projector_settings)
                        for v in solved]
        self._weights = [weight] + [v.weight for v in solved]
        self._other_names = [v.name for v in solved]
        # what a second process needs to build this tracker again (recipe), and that process once started
        self._inputs = (tuple(locked), projector_settings, tuple(extra_views), weight)
        # solve between-keys segments' backward runs in a second process (solve/backward_process.py): None = as
        # PRIMITEX_BACKWARD_PROCESS or the cores say; False after the process failed once
        self.use_backward_process: bool | None = None
        self._backward: BackwardProcess | None = None
        self._backward_cpu_s = 0.0  # the CPU time of the backward processes stopped so far

    @property
    def other_views(self) -> list[ShotTracker]:
        """The trackers of the other solved views (none for a single view)."""
        return list(self._others)

    @property
    def views_refined_as_rig(self) -> bool:
        """Whether the keys refined several views' cameras as one rig (refine_views_as "rig", kept)."""
        return self._as_rig

    @property
    def named_views(self) -> list[tuple[str, ShotTracker]]:
        """Every solved view's name and tracker, the main view (this tracker) first (for previews per view)."""
        return [(MAIN, self), *zip(self._other_names, self._others, strict=True)]

    @classmethod
    def from_views(cls, rig: Rig, views: Sequence[View], settings: SolveSettings | None = None,
                   locked: tuple[str, ...] = (), projector_settings: ProjectorSettings | None = None,
                   progress: ProgressFn | None = None) -> ShotTracker:
        """A tracker of several views (the first is the main one: its keys, levels and previews)."""
        check_views(views)
        first, rest = views[0], list(views[1:])
        return cls(rig, first.cameras, first.plates, settings, first.mask, locked, projector_settings, progress,
                   extra_views=rest, weight=first.weight)

    def release(self) -> None:
        """Free the GPU objects (levels, projector) now, and stop the backward runs' process: moderngl frees
        nothing at garbage collection."""
        self.stop_backward_process()
        for data in self._levels.values():
            data.release()
        self._levels.clear()
        if self._highpass is not None:
            self._highpass.release()
            self._highpass = None
        self.projector.release()
        for other in self._others:
            other.release()

    # ---- a second process for backward runs ---------------------------------------------------------
    def recipe(self) -> TrackerRecipe:
        """This tracker's inputs as a fresh process needs them (masks resolved to their per-level weights)."""
        locked, projector_settings, extra_views, weight = self._inputs
        views = tuple(ViewRecipe(v.name, v.cameras, v.plates, v.weight, self._resolved_mask(v.mask))
                      for v in extra_views)
        return TrackerRecipe(self.rig, self.base_cameras, self.plates, self.settings, self._resolved_mask(self.mask),
                             locked, projector_settings, views, weight)

    def _resolved_mask(self, mask: Any) -> Any:
        if not callable(mask) or isinstance(mask, LevelMasks):
            return mask
        return LevelMasks({size: mask(size) for size in self.settings.levels})

    def run_cameras(self) -> list[CameraFile]:
        """Every solved view's cameras as the runs use them (the keys may have refined them), the main one first."""
        return [t.cameras for _, t in self.named_views]

    def backward_process(self, n_frames: int) -> BackwardProcess | None:
        """The process that solves a between-keys segment of `n_frames` frames backward while this one solves it
        forward; None where this process solves both (one core, PRIMITEX_BACKWARD_PROCESS=0, a short segment,
        or the process failed once)."""
        if self.use_backward_process is None:
            self.use_backward_process = backward_wanted()
        if not self.use_backward_process or n_frames < BACKWARD_MIN_FRAMES:
            return None
        if self._backward is not None and self._backward.alive:
            return self._backward
        if self._backward is not None:
            self.backward_failed(self._backward.failure or "it ended")
            return None
        try:
            self._backward = BackwardProcess(self.recipe())
        except Exception as exc:  # noqa: BLE001 - e.g. an input that does not pickle: this process solves both
            self.backward_failed(f"{type(exc).__name__}: {exc}")
            return None
        return self._backward

    def stop_backward_process(self) -> None:
        """Stop the backward runs' process (a run cut short); a later segment starts another."""
        if self._backward is not None:
            self._backward.close()
            self._backward_cpu_s += self._backward.cpu_s
            self._backward = None

    def backward_cpu_s(self) -> float:
        """The CPU time the backward runs' processes have spent (benchmarks: a frame's CPU cost, both runs)."""
        return self._backward_cpu_s + (self._backward.cpu_s if self._backward is not None else 0.0)

    def backward_failed(self, why: str) -> None:
        """The backward runs' process failed: say so once, and solve both runs here from now on."""
        log.warning("the backward runs' second process failed (%s); solving them in this process", why)
        self.use_backward_process = False
        self.stop_backward_process()

    def warm(self, key_frame: int, key_theta: np.ndarray) -> None:
        """Make the texel sets of the levels a run from this key solves (what a run does first; a head start)."""
        self._show(key_frame, np.asarray(key_theta, dtype=np.float64))
        for size in self.levels_for(key_frame, np.asarray(key_theta, dtype=np.float64)):
            self._level(size)

    # ---- plumbing -----------------------------------------------------------------------------------
    def _plate(self, frame: int) -> np.ndarray:
        if frame not in self._plate_cache:
            if len(self._plate_cache) > 3:
                self._plate_cache.pop(next(iter(self._plate_cache)))
            pending = self._prefetched.pop(frame, None)
            self._plate_cache[frame] = pending.result() if pending is not None else self.plates.read_rgb(frame)
        return self._plate_cache[frame]

    def prefetch(self, frame: int) -> None:
        """Start reading `frame`'s plate in the background (decoding overlaps the current frame's solve)."""
        if frame in self._plate_cache or frame in self._prefetched:
            return
        if len(self._prefetched) > 2:
            self._prefetched.pop(next(iter(self._prefetched))).cancel()
        self._prefetched[frame] = _reader().submit(self.plates.read_rgb, frame)
        for other in self._others:
            other.prefetch(frame)

    def filtered_plate(self, frame: int, theta: np.ndarray) -> np.ndarray:
        """`frame`'s plate as the solve sees it (pre-filtered as the settings say; the face region for the
        filter comes from the shadow map of the mesh at `theta`)."""
        cam = self.cameras.camera(frame)
        plate = self._plate(frame)
        s = self.settings
        if s.plate_filter == "log-highpass":
            self.projector.set_camera(cam)  # the shadow map needs the camera, not the plate
            self.projector.update(theta)
            face = self.projector.shadow_depth() < 1e29
            return log_highpass(plate, s.filter_sigma_px, face)
        if s.plate_filter == "log-shading":  # the pose plays no part: shading is removed in texture space
            return np.log(np.maximum(plate, PLATE_EPS))
        if s.plate_filter != "none":
            raise TrackError(f"unknown plate filter {s.plate_filter!r} (use 'log-shading', 'log-highpass' or 'none')")
        return plate

    def _show(self, frame: int, theta: np.ndarray) -> None:
        """Upload `frame`'s plate (pre-filtered) with its camera.

        On the gpu solver path the high-pass runs on the GPU (gl/highpass.py: the same filter, and the face
        mask is the shadow map already there), so no plate-sized image goes through numpy each frame.
        The other views' plates are shown in their own projectors.
        """
        for other in self._others:
            other._show(frame, theta)
        cam = self.cameras.camera(frame)
        if self._filter_on_gpu():
            try:
                self.projector.set_camera(cam)
                self.projector.update_on_gpu(theta)
                if self._highpass is None:
                    self._highpass = GpuHighpass(self.projector)
                # plates come from PlateSequence.read_rgb, which checked them finite on the reading thread
                self._highpass.set_plate(self._plate(frame), self.settings.filter_sigma_px, PLATE_EPS, checked=True)
                return
            except ShaderError as exc:  # a driver that cannot run it: numpy's filter
                log.warning("the GPU plate filter is unusable on this machine (%s); filtering with numpy", exc)
                self._highpass_failed = True
        self.projector.set_plate(self.filtered_plate(frame, theta), cam)

    def _filter_on_gpu(self) -> bool:
        s = self.settings
        return (s.plate_filter == "log-highpass" and not self._highpass_failed and uses_gpu(s, len(self.free)))

    def _level(self, size: int) -> LevelData:
        if size not in self._levels:
            weights = None
            if self.mask is not None:
                weights = self.mask(size) if callable(self.mask) else self.mask
            s = self.settings
            self._levels[size] = LevelData(self.rig, self.projector, size, s.texel_budget(size), weights, s.seed,
                                           self.free if s.relevance else None, s.relevance_min_m)
        return self._levels[size]

    def references(self, theta: np.ndarray) -> dict[int, Reference] | dict[int, ViewsReference]:
        """The current plate's texture at every level for controls theta (after _show); with several views,
        every solved view's texture (ViewsReference, the main view's first)."""
        if self.several_views:
            own = self._references(theta)
            others = []
            for other in self._others:
                other.levels, other.light = self.levels, self.light
                others.append(other._references(theta))
            return {size: ViewsReference((own[size], *(o[size] for o in others))) for size in self.levels}
        return self._references(theta)

    def _references(self, theta: np.ndarray) -> dict[int, Reference]:
        """This tracker's own view's texture at every level for controls theta."""
        if uses_gpu(self.settings, len(self.free)):
            self.projector.update_on_gpu(theta)  # the solve deforms there too: no CPU deformation per frame
        else:
            self.projector.update(theta)
        out = {}
        vertex_normals = None  # the shading basis's normal columns (shading_normals): made once for every level
        if self.settings.shading_normals and self.settings.plate_filter == "log-shading":
            vertex_normals = rest_frame_vertex_normals(self.rig, theta)
        head, _ = self.rig.rigid_transform(theta)
        for size in self.levels:
            data = self._level(size)
            s = self.projector.sample(data.texels, gradient=False)
            normals = None if vertex_normals is None else data.texel_normals(vertex_normals)
            light = None if self.light is None or normals is None else self.light.column(normals @ head.T)
            out[size] = Reference(s[:, :3].astype(np.float64), s[:, 3] > 0.5, normals=normals, light=light)
        return out

    def estimate_light(self, theta: np.ndarray, size: int) -> KeyLight | None:
        """The light fixed in the world that best explains the shown key's texture at level `size` (controls
        theta; settings.shading_light "key"), made the tracker's light for the references that follow; None (and
        no light) when the settings use none or no light explains the key (solve/light.py)."""
        self.light = None
        s = self.settings
        if (s.shading_light != "key" or not s.shading_normals or s.plate_filter != "log-shading"
                or uses_gpu(s, len(self.free))):  # the GPU's sums hold no shading basis
            return None
        saved, self.levels = self.levels, (size,)
        try:
            ref = self._references(theta)[size]
        finally:
            self.levels = saved
        assert ref.normals is not None
        head, _ = self.rig.rigid_transform(theta)
        self.light = estimate_light(ref.rgb, ref.valid, self._level(size).weights, ref.normals @ head.T)
        return self.light

    def levels_for(self, frame: int, theta: np.ndarray) -> tuple[int, ...]:
        """The levels a run from the key (`frame`, `theta`) solves: settings.levels less those whose texels span
        fewer than min_texel_px pixels of that key's plate (solve/footprint.py). The key's plate must be shown;
        the same key always gives the same levels, whichever worker solves the run."""
        s = self.settings
        if s.min_texel_px <= 0 or len(s.levels) < 2:
            return tuple(s.levels)
        size = s.levels[0]
        data = self._level(size)
        self.projector.update(theta)
        samples = self.projector.sample(data.texels, gradient=False)
        px = texel_footprint_px(self.rig, self.projector.vertices, data.tri, samples[:, 15], samples[:, 3] > 0.5,
                                data.weights, self.cameras.camera(frame).fx, size)
        return resolvable_levels(s.levels, px, s.min_texel_px)

    # ---- keys -----------------------------------------------------------------------------------------
    def prepare_keys(self, keys: Mapping[int, np.ndarray], frames: Sequence[int] | None = None
                     ) -> dict[int, dict[str, Any]]:
        """Check every key against its plate (solve/keys.py) and, with `refine_keys`, first refine the camera
        from all of them (with `refine_frames` N, then again from the keys and the N frames tracked next to each);
        the frames are then solved through the refined camera. Done once per set of keys, from the inputs alone
        (a resumed solve and every worker come to the same camera). With several views every solved view's camera
        is refined from its own plates (`view_cameras`) and its plates are checked: the result's `keys` are the
        main view's, the other views' warnings name their view. With several views and `refine_views` (the
        default), every view's camera is refined from the keys as with refine_keys, and a view whose
        refinement fails keeps its camera file with a warning.

        `frames`: the shot's frames, where refine_frames picks the frames next to each key (default: the plate
        sequence's).

        Returns the result JSON's `keys` entries; the warnings are in `key_warnings` (and the log, at info).
        """
        shot = tuple(sorted(int(f) for f in (self.plates.frames if frames is None else frames)))
        if self.use_backward_process is not False and set(keys) <= set(shot):
            # started now where a segment will use it, and warmed at the longest segment's far key (its first
            # backward run): the process's start and its levels' texel sets overlap the key check
            between = [seg for seg in split_shot(shot, list(keys)) if seg.kind == "between"]
            longest = max(between, key=lambda seg: len(seg.frames), default=None)
            side = None if longest is None else self.backward_process(len(longest.frames))
            if side is not None and longest is not None and longest.right is not None:
                side.warm(longest.right, keys[longest.right])
        token = (tuple((int(f), np.asarray(th, dtype=np.float64).tobytes()) for f, th in sorted(keys.items())),
                 shot if self.settings.refine_frames > 0 else ())
        if self._prepared == token:
            return self.key_checks
        with single_blas_thread():
            return self._prepare_keys(keys, token, shot)

    def _prepare_keys(self, keys: Mapping[int, np.ndarray], token: tuple[Any, ...], shot: tuple[int, ...]
                      ) -> dict[int, dict[str, Any]]:
        thetas = {int(f): np.asarray(th, dtype=np.float64) for f, th in keys.items()}
        self.key_warnings = []
        s = self.settings
        refine_warnings: list[str] = []
        if s.refine_keys or (s.refine_views and self._others):
            # every solved view's camera from its own plates at the keys: --refine-keys fails on a view it cannot
            # refine, refine_views (several views) solves that view through its camera file, with a warning
            refine_warnings = self._refine_views(thetas, {}, strict=s.refine_keys)
            if s.refine_keys and s.refine_frames > 0:
                # then from the keys and the frames next to them, tracked through the refined cameras
                solved = self._first_frames(thetas, s.refine_frames, shot)
                if solved:  # a shot of its keys alone has no frame to add
                    self._refine_views(thetas, solved, strict=True, first=False)
            self.view_cameras = {name: t.refined_camera for name, t in self.named_views[1:]
                                 if t.refined_camera is not None}
        checks = self._check_keys(thetas)
        self.key_warnings = refine_warnings + self.key_warnings
        for name, other in zip(self._other_names, self._others, strict=True):  # every view's key check too
            other._check_keys(thetas)
            self.key_warnings += [f"view {name!r}: {w}" for w in other.key_warnings]
        for w in self.key_warnings:  # at info: the CLI prints them, the service streams them as events
            log.info("%s", w)
        self._prepared = token
        return checks

    def _refine_views(self, keys: Mapping[int, np.ndarray], frames: Mapping[int, np.ndarray], strict: bool,
                      first: bool = True) -> list[str]:
        """Every solved view's camera refined from its plates at the keys and `frames`: each on its own
        (`_refine_camera`), or with several views and `refine_views_as` "rig" all at once as one rig
        (`_refine_rig`), kept unless refining each view on its own lines the keys up clearly better in some view
        (the files do not hold as a rig). `strict` (refine_keys): a view that cannot be refined fails the solve;
        else (refine_views) it keeps its camera file, and the returned warnings name it. `first`: the first
        refinement (from the camera files)."""
        if not (self._others and self.settings.refine_views_as == "rig" and (first or self._as_rig)):
            return self._refine_each(keys, frames, strict)
        self._as_rig = False
        try:
            self._refine_rig(keys, frames)
        except TrackError as exc:
            if strict:
                raise
            if not first:  # the frames' pass of a rig that the keys refined: keep the keys' cameras
                self._as_rig = True
                return [f"{exc}; keeping the cameras refined from the keys"]
            return [f"{exc}; refining each view's camera on its own", *self._refine_each(keys, frames, strict)]
        self._as_rig = True
        if not first:
            return []
        # the rig against every view on its own: the key checks' residual moves through both
        as_rig = [(t.cameras, t.refined_camera, t._correction) for _, t in self.named_views]
        rig_px = self._key_residuals(keys)
        for _, t in self.named_views:
            t.cameras, t.refined_camera, t._correction = t.base_cameras, None, None
        each_warnings = self._refine_each(keys, frames, strict=False)
        worse = None if each_warnings else _rig_worse(rig_px, self._key_residuals(keys))
        if worse is None:
            for (_, t), state in zip(self.named_views, as_rig, strict=True):
                t.cameras, t.refined_camera, t._correction = state
            return []
        self._as_rig = False
        return [f"refine_views_as rig: the views' camera files do not hold as one rig ({worse}, more than "
                f"{RIG_AGREE_PX:g} px at {REFERENCE_WIDTH:g} px wide); each view's camera is refined on its own "
                "(--refine-views-as each does so from the start)"]

    def _refine_each(self, keys: Mapping[int, np.ndarray], frames: Mapping[int, np.ndarray], strict: bool
                     ) -> list[str]:
        """Every solved view's camera refined on its own (`_refine_camera`); `strict` as `_refine_views`."""
        warnings = []
        for name, t in self.named_views:
            if strict:
                t._refine_camera(keys, frames, name)
                continue
            try:
                t._refine_camera(keys, frames, name, flag="refine_views")
            except TrackError as exc:
                t.cameras, t.refined_camera, t._correction = t.base_cameras, None, None
                warnings.append(f"{exc}; solving through its camera file as given")
        return warnings

    def _key_residuals(self, keys: Mapping[int, np.ndarray]) -> dict[tuple[str, int], float]:
        """Every view's key checks through its current camera: how far each key's mesh would still move on its
        plate (px at REFERENCE_WIDTH), by (view, frame); keys that cannot be checked are left out. The checks
        are kept for `_check_keys`."""
        out = {}
        for name, t in self.named_views:
            for f, check in t._check_keys(keys).items():
                if check["misalignment_px"] is not None:
                    out[(name, f)] = float(check["misalignment_px"]) * REFERENCE_WIDTH / t.cameras.camera(f).width
        return out

    def _refine_rig(self, keys: Mapping[int, np.ndarray], frames: Mapping[int, np.ndarray]) -> None:
        """Every solved view's camera refined at once, as one rig (solve/keys.py `refine_rig`): the views' places
        relative to the main camera as their files say, one move of the whole rig and one focal scale fitted to
        every view's plates at the keys and, with `frames` (solved controls), at those frames too (on top of the
        keys' refinement)."""
        from .keys import KeyAligner, KeyCheckError, mount_of

        obs = {**{int(f): th for f, th in frames.items()}, **keys}
        views = [(t.cameras if frames else t.base_cameras, {f: t._plate(f) for f in sorted(obs)}, t.projector)
                 for _, t in self.named_views]
        what = None if not frames else "keys and frames " + ", ".join(map(str, sorted(obs)))
        try:
            corr = KeyAligner(self.rig, self.projector).refine_rig(obs, views, what)
        except KeyCheckError as exc:
            flag = "--refine-frames" if frames else ("--refine-keys" if self.settings.refine_keys else "refine_views")
            raise TrackError(f"{flag}: the views as one rig: {exc}") from None
        at = min(obs)
        reference = views[0][0].camera(at)
        for (name, t), (cameras, _, _) in zip(self.named_views, views, strict=True):
            own = corr.seen_from(None if t is self else mount_of(reference, cameras.camera(at)))
            total = t._correction.then(own) if frames and t._correction is not None else own
            t._correction = total
            t.cameras = total.apply_file(t.base_cameras)
            t.refined_camera = _camera_json(t.cameras)
            log.info("%srefined the camera as one rig with the other views from %s %s: %s",
                     "" if name == MAIN else f"view {name!r}: ", "keys and frames" if frames else "key(s)",
                     ", ".join(map(str, sorted(obs))), total.describe())

    def _refine_camera(self, keys: Mapping[int, np.ndarray], frames: Mapping[int, np.ndarray], view: str,
                       flag: str | None = None) -> None:
        """This view's camera refined (solve/keys.py) from its plates at the keys and, with `frames` (solved
        controls), at those frames too: from the camera file as given, or (with frames) on top of the keys'."""
        from .keys import KeyAligner, KeyCheckError

        obs = {**{int(f): th for f, th in frames.items()}, **keys}
        plates = {f: self._plate(f) for f in sorted(obs)}
        where = "" if view == MAIN else f"view {view!r}: "
        what = None if not frames else "keys and frames " + ", ".join(map(str, sorted(obs)))
        base = self.cameras if frames else self.base_cameras
        try:
            _, corr = KeyAligner(self.rig, self.projector).refine(obs, base, plates, what)
        except KeyCheckError as exc:
            flag = flag or ("--refine-frames" if frames else "--refine-keys")
            raise TrackError(f"{flag}: {where}{exc}") from None
        total = self._correction.then(corr) if frames and self._correction is not None else corr
        self._correction = total  # the one correction of the camera file as given
        self.cameras = total.apply_file(self.base_cameras)
        self.refined_camera = _camera_json(self.cameras)
        log.info("%srefined the camera from %s %s: %s", where, "keys and frames" if frames else "key(s)",
                 ", ".join(map(str, sorted(obs))), total.describe())

    def refine_frames_of(self, keys: Sequence[int], n: int, frames: Sequence[int] | None = None
                         ) -> dict[int, list[int]]:
        """The frames `refine_frames` tracks from each key: the first `n` of the shot's `frames` (default: the plate
        sequence's) after it, before the next key; for a key with none after it, the `n` before it (after the key
        before), nearest first."""
        shot = sorted(int(f) for f in (self.plates.frames if frames is None else frames))
        kf = sorted(int(k) for k in keys)
        out: dict[int, list[int]] = {}
        for i, k in enumerate(kf):
            nxt = kf[i + 1] if i + 1 < len(kf) else None
            run = [f for f in shot if f > k and (nxt is None or f < nxt)][:n]
            if not run:
                prev = kf[i - 1] if i > 0 else None
                run = [f for f in reversed(shot) if f < k and (prev is None or f > prev)][:n]
            out[k] = run
        return out

    def _first_frames(self, keys: Mapping[int, np.ndarray], n: int, frames: Sequence[int]) -> dict[int, np.ndarray]:
        """The frames next to each key (refine_frames_of) tracked from it through the current cameras: their
        solved controls (a frame two keys reach keeps the first key's). Progress is not reported: these frames
        are solved again through the refined camera."""
        solved: dict[int, np.ndarray] = {}
        progress, self.progress = self.progress, None
        try:
            for k, run in self.refine_frames_of(list(keys), n, frames).items():
                run = [f for f in run if f not in solved]
                for f, o in self._run(k, keys[k], run, None, None, None):
                    solved[f] = np.asarray(o.theta, dtype=np.float64)
        finally:
            self.progress = progress
        return solved

    def _check_keys(self, thetas: Mapping[int, np.ndarray]) -> dict[int, dict[str, Any]]:
        """This view's key check through its (refined) camera: the result JSON's `keys` entries; warnings in
        `key_warnings`."""
        from .keys import KeyAligner, KeyCheckError

        memo = (self.cameras, tuple((int(f), np.asarray(th, dtype=np.float64).tobytes())
                                    for f, th in sorted(thetas.items())))
        for (cams, frames), checks, warnings in self._checked:
            if cams is memo[0] and frames == memo[1]:  # checked already through these cameras (refine_views_as)
                self.key_checks, self.key_warnings = dict(checks), list(warnings)
                return self.key_checks
        aligner = KeyAligner(self.rig, self.projector)
        self.key_warnings = []
        checks: dict[int, dict[str, Any]] = {}
        for f, th in sorted(thetas.items()):
            try:
                kc = aligner.check(f, th, self.cameras.camera(f), self._plate(f))
            except KeyCheckError as exc:
                checks[f] = {"misalignment_px": None, "ok": False}
                reason = str(exc).removeprefix(f"key {f}: ")
                self.key_warnings.append(f"key {f}: not checked: {reason}")
                continue
            checks[f] = kc.to_json()
            if not kc.ok:
                self.key_warnings.append(kc.warning(aligner.threshold_px))
        self.key_checks = checks
        self._checked = [*self._checked[-1:], (memo, dict(checks), list(self.key_warnings))]
        return checks

    # ---- one frame ------------------------------------------------------------------------------------
    def solve_frame(self, frame: int, init: np.ndarray, previous: dict[int, Reference],
                    anchor: dict[int, Reference] | None, prior: np.ndarray | None,
                    hold: np.ndarray | None = None, far_anchors: list[dict[int, Reference]] | None = None,
                    first_of_run: bool = False, keys: np.ndarray | None = None) -> FrameOutcome:
        """Solve `frame` (its plate must be shown) from `init`, coarse to fine; `hold`: where the directions
        the plate hardly constrains are kept (the key's controls); `far_anchors`: more key textures to match
        (a between-keys segment's far key); `first_of_run`: the first frame solved from a key, which has no motion
        to predict from (with pose_first "first" its pose is solved alone first; first_frame_nfev); `keys` (K, P):
        the controls of the segment's keys (which controls the performance leaves at rest, and which opposing
        pairs it drives together)."""
        t0 = time.perf_counter()
        s = self.settings
        if first_of_run and s.first_frame_nfev > 1:
            # a run's first frame starts at the key, as far from its pose as the head moves in a frame: more
            # evaluations (the frames after it start from the prediction)
            s = replace(s, max_nfev=s.first_frame_nfev * s.max_nfev)
        theta = init.copy()
        stats: dict[str, Any] = {"cost": {}, "initial_cost": {}, "iterations": {}, "valid_fraction": {},
                                 "warnings": []}
        solvers = []
        # the key textures matched besides the frame before: the run's key (unless it is the frame before) and
        # a between-keys segment's far key
        keyed = ([anchor] if anchor is not None and anchor is not previous else []) + list(far_anchors or [])
        for size in self.levels:
            refs = [previous[size]]
            if s.anchor_weight > 0:
                refs += [replace(k[size], weight=s.anchor_weight) for k in keyed]
            solvers.append(self._level_solver(size, refs, s, prior, hold, keys))
        rigid_free = np.array([i for i in self.free if self.rig.params[i].rigid is not None], dtype=np.int64)
        pose_first = s.pose_first is True or (s.pose_first == "first" and first_of_run)
        if pose_first and rigid_free.size and len(rigid_free) < len(self.free):
            # the head's pose alone at the coarsest level first: six controls the whole face sees
            size = self.levels[0]
            refs = [previous[size]]
            pose = self._level_solver(size, refs, s, prior, hold, keys)
            res = pose.solve(theta, rigid_free, min_valid=MIN_VALID_FRACTION, min_texels=MIN_VALID_TEXELS)
            if not res.skipped:
                theta = res.theta
                stats["pose_first"] = {"cost": res.cost, "initial_cost": res.initial_cost, "iterations": res.nfev}
        queued: list[LevelResult] | None = None
        if all(solver.level_queueable(self.free) for solver in solvers):
            # the whole frame on the GPU: one wait for it instead of one a level
            queued = solve_levels_on_gpu(solvers, theta, self.free, MIN_VALID_FRACTION, MIN_VALID_TEXELS)
        for level_index, (size, solver) in enumerate(zip(self.levels, solvers, strict=True)):
            if queued is not None:
                res = queued[level_index]
            else:
                if s.robust_c > 0 and s.robust_at in ("prediction", "both"):
                    # the robust weights' residual: this level's head pose, the frame's predicted expressions
                    solver.set_robust_at(np.where(self.rig.is_rigid(), theta, init))
                res = solver.solve(theta, self.free, min_valid=MIN_VALID_FRACTION, min_texels=MIN_VALID_TEXELS)
            if res.skipped:
                stats["warnings"].append(
                    f"level {size}: too few texels valid in both frames ({res.valid_fraction:.1%} of those the "
                    f"reference sees, at least {MIN_VALID_TEXELS} needed); kept the previous controls")
                stats["valid_fraction"][str(size)] = res.valid_fraction
                continue
            theta = res.theta
            key = str(size)
            stats["cost"][key] = res.cost
            stats["initial_cost"][key] = res.initial_cost
            stats["iterations"][key] = res.nfev
            stats["valid_fraction"][key] = res.valid_fraction
            if res.active:
                stats.setdefault("at_bounds", {})[key] = [self.rig.param_names[i] for i in res.active]
            if solver.weak_directions:
                stats.setdefault("weak_directions", {})[key] = solver.weak_directions
        stats["time_s"] = time.perf_counter() - t0
        return FrameOutcome(theta, stats)

    def _level_solver(self, size: int, refs: list[Any], settings: SolveSettings, prior: np.ndarray | None,
                      hold: np.ndarray | None, keys: np.ndarray | None = None) -> LevelSolver:
        """The level's solver with `settings` (the frame's: a run's first frame has a larger budget): against the
        main view alone, or (several views) against every solved view."""
        solver: LevelSolver
        if not self.several_views:
            solver = LevelSolver(self.rig, self.projector, self._level(size), refs, settings, prior, hold, keys)
        else:
            parts = [(self.projector, self._level(size), self._weights[0])]
            parts += [(o.projector, o._level(size), w) for o, w in zip(self._others, self._weights[1:], strict=True)]
            solver = ViewsLevelSolver(self.rig, parts, refs, settings, prior, hold, keys)
        solver.set_light(self.light)
        return solver

    def run(self, key_frame: int, key_theta: np.ndarray, frames: list[int],
            known: Mapping[int, np.ndarray] | None = None, sequence: list[int] | None = None
            ) -> dict[int, FrameOutcome]:
        """Track `frames` in the given order starting from a key (forward or backward); see `iter_run`."""
        return dict(self.iter_run(key_frame, key_theta, frames, known, sequence))

    def iter_run(self, key_frame: int, key_theta: np.ndarray, frames: list[int],
                 known: Mapping[int, np.ndarray] | None = None, sequence: list[int] | None = None,
                 before_frame: Callable[[], None] | None = None,
                 other_key: tuple[int, np.ndarray] | None = None) -> Iterator[tuple[int, FrameOutcome]]:
        """Track `frames` in the given order from a key, yielding (frame, outcome) as each is solved.

        `other_key` (frame, controls): the far key of a between-keys segment; with anchor_keys "both" its
        texture is a reference of every frame too, so the run knows where it has to arrive.

        With `known` (frames already solved) and `sequence` (all frames in travel order), each frame is
        solved against the frame just before it in `sequence` when that one is known, not against the last
        frame this run solved: a resumed run picks up where the earlier one stopped. `before_frame()` is
        called before each frame's solve (it may raise to stop the run).
        """
        with single_blas_thread():
            yield from self._run(key_frame, key_theta, frames, known, sequence, before_frame, other_key)

    def _run(self, key_frame: int, key_theta: np.ndarray, frames: list[int], known: Mapping[int, np.ndarray] | None,
             sequence: list[int] | None, before_frame: Callable[[], None] | None,
             other_key: tuple[int, np.ndarray] | None = None) -> Iterator[tuple[int, FrameOutcome]]:
        self._show(key_frame, key_theta)
        self.levels = self.levels_for(key_frame, key_theta)
        # the key's light, from the main view at the coarsest level (a function of the key alone: a resumed run and
        # the second process's backward run find the same)
        self.estimate_light(key_theta, self.levels[0])
        far: list[dict[int, Reference]] = []  # the far key's textures (anchor_keys "both")
        if other_key is not None and self.settings.anchor_keys == "both":
            far_frame, far_theta = other_key
            self._show(far_frame, far_theta)
            far.append(self.references(np.asarray(far_theta, dtype=np.float64)))
            self._show(key_frame, key_theta)
        anchor = self.references(key_theta)
        previous, prev_theta, prev_frame = anchor, key_theta, key_frame
        # the segment's keys: where the performance rests and which opposing pairs it drives (the level's pulls)
        keys = np.stack([np.asarray(key_theta, dtype=np.float64)]
                        + ([np.asarray(other_key[1], dtype=np.float64)] if other_key is not None else []))
        older: np.ndarray | None = None  # the frame before prev, for the motion prediction
        before = {} if sequence is None else {b: a for a, b in zip(sequence[:-1], sequence[1:], strict=False)}
        for n, f in enumerate(frames):
            if before_frame is not None:
                before_frame()
            if n + 1 < len(frames):
                self.prefetch(frames[n + 1])
            p = before.get(f)
            if known is not None and p is not None and p != prev_frame and p in known:
                # resume after a known frame: as if this run had solved it (the motion prediction included)
                pp = before.get(p)
                older = np.asarray(known[pp], dtype=np.float64) if pp is not None and pp in known else None
                prev_theta, prev_frame = np.asarray(known[p], dtype=np.float64), p
                # p's plate filtered as the run that solved it filtered it: with the face where the frame
                # before it was (its start), so the reference is the one an uninterrupted run would have
                self._show(p, older if older is not None else prev_theta)
                previous = self.references(prev_theta)
            self._show(f, prev_theta)
            init = prev_theta
            if older is not None and self.settings.predict > 0:
                # start where the controls would be at constant velocity (damped), inside their ranges
                guess = prev_theta + self.settings.predict * (prev_theta - older)
                init = np.clip(guess, self.rig.lower, self.rig.upper)
                init[list(self.locked)] = prev_theta[list(self.locked)]
            hold = key_theta if self.settings.weak_target == "key" else prev_theta
            prior = init if self.settings.smooth_target == "predicted" else prev_theta
            o = self.solve_frame(f, init, previous, anchor, prior, hold, far_anchors=far,
                                 first_of_run=older is None, keys=keys)
            o.stats["from_key"] = key_frame
            if n == 0 and self.light is not None:  # the light the run's shading bases use (solve/light.py)
                o.stats["key_light"] = self.light.to_dict()
            previous = self.references(o.theta)
            older, prev_theta, prev_frame = prev_theta, o.theta, f
            if self.progress:
                self.progress(f, o.stats)
            yield f, o

    def rested_by(self, *keys: np.ndarray) -> np.ndarray:
        """The expression controls (a boolean mask over the rig's) that every one of `keys` leaves at its lower bound:
        those a performance keyed at rest (settings.rest_mix)."""
        return keyed_at_rest(np.stack(keys), self.rig.lower) & ~self.rig.is_rigid()

    def blend_by_cost(self, frames: Sequence[int], left: tuple[int, np.ndarray], right: tuple[int, np.ndarray],
                      forward: Mapping[int, np.ndarray], backward: Mapping[int, np.ndarray],
                      size: int | None = None) -> dict[int, tuple[float, dict[str, float]]]:
        """Between two keys (settings.between_keys "blend", blend_by "cost"): for each frame the mix t of the
        forward run's controls (0) and the backward run's (1) whose texture matches both keys' textures best at
        the finest level up to BLEND_LEVEL (or `size`), among the frame's place between the keys and BLEND_MIXES.
        A run that went astray (a control the other run, from the far key, does not raise) matches the keys
        worse than the other. Frames whose two answers agree within BLEND_GATE keep their place (no costs).
        Returns {frame: (t, {candidate: cost})}; the data's cost alone, no pulls."""
        (a, ka), (b, kb) = left, right
        ka, kb = np.asarray(ka, dtype=np.float64), np.asarray(kb, dtype=np.float64)
        self._show(a, ka)
        levels = self.levels_for(a, ka)
        self.estimate_light(ka, levels[0])  # the left key's light, as its forward run had it
        if size is None:
            size = max([lv for lv in levels if lv <= BLEND_LEVEL] or levels[:1])
        span = np.maximum(self.rig.upper - self.rig.lower, MIN_SPAN)
        expression = ~self.rig.is_rigid()
        saved, self.levels = self.levels, (size,)
        plain = replace(self.settings, temporal_weight=0.0, default_weight=0.0, weak_weight=0.0, smooth_weight=0.0,
                        pair_weight=0.0, rest_weight=0.0, robust_c=0.0)
        try:
            refs = []
            for frame, theta in ((a, ka), (b, kb)):
                self._show(frame, theta)
                refs.append(self.references(theta)[size])
            out: dict[int, tuple[float, dict[str, float]]] = {}
            for f in frames:
                place = (f - a) / (b - a)
                fw, bw = np.asarray(forward[f], dtype=np.float64), np.asarray(backward[f], dtype=np.float64)
                if not np.any(np.abs(fw - bw)[expression] > BLEND_GATE * span[expression]):
                    out[f] = (place, {})
                    continue
                mixes = sorted({round(place, 6), *BLEND_MIXES})
                self._show(f, (1 - place) * fw + place * bw)
                solver = self._level_solver(size, refs, plain, None, None, None)
                costs = {t: solver.evaluate((1 - t) * fw + t * bw, self.free, jacobian=False).cost for t in mixes}
                best = min(mixes, key=lambda t: (costs[t], abs(t - place)))
                out[f] = (best, {f"{t:g}": c for t, c in costs.items()})
            return out
        finally:
            self.levels = saved

    def track(self, frames: list[int], keys: Mapping[int, np.ndarray], already: Mapping[int, np.ndarray] | None = None
              ) -> TrackResult:
        """Solve every frame in `frames` from the keys; segments between keys are solved both ways and blended."""
        frames = sorted(set(frames))
        check_keys(frames, keys)
        kf = sorted(keys)
        self.prepare_keys(keys, frames)
        result = TrackResult(self.rig.param_names, keys=dict(self.key_checks), camera=self.refined_camera,
                             view_cameras=dict(self.view_cameras))
        for k in kf:
            result.frames[k] = np.asarray(keys[k], dtype=np.float64)
            result.stats[k] = {"key": True}
        for f, th in (already or {}).items():
            if f in frames and f not in keys:
                result.frames[f] = np.asarray(th, dtype=np.float64)
                result.stats[f] = {"kept": True}
        for seg in split_shot(frames, kf):
            for f, (theta, st) in solve_segment(self, seg, result.frames, known=result.frames).items():
                result.frames[f], result.stats[f] = theta, st
        return result
