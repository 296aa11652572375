"""Segment jobs in plain data, and a worker that keeps its rig, GL projector and levels warm between them.

This is what a solve worker runs, whatever carries the job to it (the service's local process pool, a Ray
actor): a `ShotSpec` (paths and settings, JSON-able) and a `Segment`, with keys and already-solved frames
as {control: value} dicts. Results come back the same way, one frame at a time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import TrackError
from .segments import Segment, solve_segment
from .settings import MAX_REFINE_FRAMES, SolveSettings

if TYPE_CHECKING:  # the tracker (and its GL) is imported only by a worker that solves
    from .track import ShotTracker

ParamsDict = dict[str, float]
OnFrame = Callable[[int, ParamsDict, dict[str, Any]], None]
# the stats key of the report a worker sends through on_frame before its frames: the key checks (and the refined
# camera) of every key of the solve, not a frame (the service keeps it with the solve)
KEY_REPORT = "_key_report"

_SETTING_NAMES = {f.name for f in fields(SolveSettings)}


_INT_MAX = (1 << 63) - 1
_LEVEL_MIN, _LEVEL_MAX = 64, 4096  # gl.projector's texture sizes (not imported here: no GL in a settings check)
# name -> (kind, low, high, what): the range every setting that comes as JSON (service, ShotSpec) must be in
_RANGES: dict[str, tuple[str, float, float, str]] = {
    "max_nfev": ("int", 1, 1000, "an integer from 1 to 1000"),
    "first_frame_nfev": ("int", 1, 100, "an integer from 1 to 100"),
    "shading_normals": ("int", 0, 4, "0 (off) or a degree from 1 to 4"),
    "refine_frames": ("int", 0, MAX_REFINE_FRAMES, f"an integer from 0 to {MAX_REFINE_FRAMES} (with refine_keys true)"),
    "seed": ("int", 0, _INT_MAX, "a non-negative integer"),
    "full_texels_from": ("int", 0, _LEVEL_MAX, f"0 (off) or a texture size up to {_LEVEL_MAX}"),
    "robust_from": ("int", 0, _LEVEL_MAX, f"0 (every level) or a texture size up to {_LEVEL_MAX}"),
    "hidden_cost": ("float", 0, math.inf, "a number >= 0"),
    "temporal_weight": ("float", 0, math.inf, "a number >= 0"),
    "default_weight": ("float", 0, math.inf, "a number >= 0"),
    "anchor_weight": ("float", 0, math.inf, "a number >= 0"),
    "relevance_min_m": ("float", 0, math.inf, "a number >= 0"),
    "robust_c": ("float", 0, math.inf, "a number >= 0 (0 = off)"),
    "weak_weight": ("float", 0, math.inf, "a number >= 0 (0 = off)"),
    "weak_ratio": ("float", 0, 1, "a number from 0 to 1"),
    "smooth_weight": ("float", 0, math.inf, "a number >= 0 (0 = off)"),
    "pair_weight": ("float", 0, math.inf, "a number >= 0 (0 = off)"),
    "rest_weight": ("float", 0, math.inf, "a number >= 0 (0 = off)"),
    "rest_band": ("float", 0, 1, "a number from 0 to 1"),
    "rest_mix": ("float", 0, 1, "a number from 0 to 1"),
    "grazing_cos": ("float", 0, 0.999, "a cosine from 0 (off) up to 0.999"),
    "predict": ("float", 0, 10, "a number from 0 to 10"),
    "min_texel_px": ("float", 0, 100, "a number from 0 (every level) to 100 (plate pixels)"),
    "fd_step": ("float", 1e-9, 1, "a number above 0, at most 1"),
    "filter_sigma_px": ("float", 1e-6, 1e4, "a number above 0 (pixels)"),
    "ftol": ("float", 1e-12, 1, "a number above 0, at most 1"),
    "xtol": ("float", 1e-12, 1, "a number above 0, at most 1"),
}


def _show(v: Any) -> str:
    """A value for an error message, cut short (never echo a large input)."""
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_int(v: Any) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)


def _is_number(v: Any) -> bool:
    if _is_int(v):
        return abs(int(v)) <= 1 << 1000  # still a float
    return isinstance(v, float | np.floating) and math.isfinite(float(v))


def _int_list(name: str, v: Any, low: int, high: int, what: str) -> tuple[int, ...]:
    items = list(v) if isinstance(v, list | tuple) else None
    if not items or len(items) > 8 or not all(_is_int(x) and low <= int(x) <= high for x in items):
        raise TrackError(f"{name}: expected a list of 1 to 8 {what}, got {_show(v)}")
    return tuple(int(x) for x in items)


def check_setting(name: str, v: Any) -> Any:
    """One setting's value checked for type and range (TrackError naming the setting), normalised."""
    if name in _RANGES:
        kind, low, high, what = _RANGES[name]
        ok = _is_int(v) if kind == "int" else _is_number(v)
        if not ok or not low <= v <= high:
            raise TrackError(f"{name}: expected {what}, got {_show(v)}")
        return int(v) if kind == "int" else float(v)
    if name == "levels":
        lv = _int_list(name, v, _LEVEL_MIN, _LEVEL_MAX, f"powers of two from {_LEVEL_MIN} to {_LEVEL_MAX}")
        if any(x & (x - 1) for x in lv):
            raise TrackError(f"levels: sizes must be powers of two from {_LEVEL_MIN} to {_LEVEL_MAX}, "
                             f"got {_show(v)}")
        if any(b <= a for a, b in zip(lv, lv[1:], strict=False)):
            raise TrackError(f"levels: sizes must increase (coarse to fine), got {_show(v)}")
        return lv
    if name == "max_texels":
        if _is_int(v):
            if not 1 <= v <= _INT_MAX:
                raise TrackError(f"max_texels: expected a positive integer, got {_show(v)}")
            return int(v)
        return _int_list(name, v, 1, _INT_MAX, "positive integers (one per level)")
    if name == "pose_first":
        if not (isinstance(v, bool) or v == "first"):
            raise TrackError(f"pose_first: expected true, false or \"first\", got {_show(v)}")
        return v
    if name in ("relevance", "gpu_lm", "refine_keys", "refine_views"):
        if not isinstance(v, bool):
            raise TrackError(f"{name}: expected true or false, got {_show(v)}")
        return v
    if not isinstance(v, str):  # bounds, jacobian, solver, plate_filter: SolveSettings checks the choices
        raise TrackError(f"{name}: expected a string, got {_show(v)}")
    return v


def settings_from_dict(d: Mapping[str, Any] | None) -> SolveSettings:
    """SolveSettings with the named fields replaced; unknown names, and values of the wrong type or out of
    range, raise TrackError naming the setting."""
    d = dict(d or {})
    unknown = sorted(set(d) - _SETTING_NAMES)
    if unknown:
        raise TrackError(f"unknown solve setting(s) {', '.join(unknown)}; known: {', '.join(sorted(_SETTING_NAMES))}")
    d = {k: check_setting(k, v) for k, v in d.items()}
    try:
        out = replace(SolveSettings(), **d)
    except ValueError as exc:
        raise TrackError(str(exc)) from None
    if isinstance(out.max_texels, tuple) and len(out.max_texels) != len(out.levels):
        raise TrackError(f"max_texels: {len(out.max_texels)} values for {len(out.levels)} levels "
                         f"({list(out.levels)}): give one number, or one per level")
    return out


@dataclass(frozen=True)
class ViewSpec:
    """One more camera's view of a shot (solve.views.View) as paths: its camera file, plate pattern (the shot's
    frames), weight and texture-space mask."""

    name: str
    camera: str
    plates: str
    colorspace: str | None = None
    layer: str | None = None
    weight: float = 1.0
    mask: str | None = None

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ViewSpec:
        """A view from plain data (`asdict`'s)."""
        return cls(str(d["name"]), str(d["camera"]), str(d["plates"]), d.get("colorspace"), d.get("layer"),
                   float(d.get("weight", 1.0)), d.get("mask"))


@dataclass(frozen=True)
class ShotSpec:
    """Everything a worker needs to solve segments of one shot, as paths and plain values."""

    rig: str
    camera: str
    plates: str  # frame pattern, e.g. /data/plates/plate.####.exr
    frames: tuple[int, ...]  # the shot's frames (keys included): plate checks and camera lookups
    colorspace: str | None = None
    mask: str | None = None
    lock: tuple[str, ...] = ()
    settings: tuple[tuple[str, Any], ...] = field(default_factory=tuple)  # SolveSettings overrides
    roots: tuple[str, ...] = ()  # every file is opened confined under these (primitex.confine); () = unconfined
    layer: str | None = None  # the plates' layer (multi-layer EXRs: "diffuse" for diffuse.R...), None = plain RGB
    weight: float = 1.0  # the main view's weight in the cost (the camera and plates above are view "main")
    views: tuple[ViewSpec, ...] = ()  # the other cameras' views, in the order their costs are summed

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data."""
        d = asdict(self)
        d["frames"] = list(self.frames)
        d["lock"] = list(self.lock)
        d["roots"] = list(self.roots)
        d["settings"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.settings}
        d["views"] = [asdict(v) for v in self.views]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ShotSpec:
        """Inverse of `to_dict`; settings are checked here."""
        settings = dict(d.get("settings") or {})
        settings_from_dict(settings)
        return cls(str(d["rig"]), str(d["camera"]), str(d["plates"]), tuple(int(f) for f in d["frames"]),
                   d.get("colorspace"), d.get("mask"), tuple(d.get("lock") or ()),
                   tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in settings.items())),
                   tuple(str(r) for r in d.get("roots") or ()), d.get("layer"), float(d.get("weight", 1.0)),
                   tuple(ViewSpec.from_dict(v) for v in d.get("views") or ()))

    def solve_settings(self) -> SolveSettings:
        """The SolveSettings this spec names."""
        return settings_from_dict(dict(self.settings))


class SegmentWorker:
    """Solves segments; the tracker of the last shot spec is kept (GL context, rig, levels stay warm)."""

    def __init__(self) -> None:
        self._spec: ShotSpec | None = None
        self._tracker: ShotTracker | None = None

    def tracker(self, spec: ShotSpec) -> ShotTracker:
        """The warm tracker for `spec` (a new one when the spec changed)."""
        if self._tracker is not None and self._spec == spec:
            return self._tracker
        self.close()
        self._tracker = _make_tracker(spec)
        self._spec = spec
        return self._tracker

    def solve(self, spec: ShotSpec | Mapping[str, Any], segment: Segment | Mapping[str, Any],
              keys: Mapping[int | str, ParamsDict], known: Mapping[int | str, ParamsDict] | None = None,
              on_frame: OnFrame | None = None, should_stop: Callable[[], bool] | None = None,
              on_keys: Callable[[dict[str, Any]], None] | None = None, frames: list[int] | None = None
              ) -> dict[int, tuple[ParamsDict, dict[str, Any]]]:
        """Solve one segment; `on_frame(frame, params, stats)` as each frame is final. Returns all of them.

        `on_keys(report)` gets the key check of every key given (and the refined camera) before any frame.
        `frames`: the whole solve's frames, where refine_frames picks the frames next to each key (default: the
        spec's plate frames)."""
        spec = spec if isinstance(spec, ShotSpec) else ShotSpec.from_dict(spec)
        segment = segment if isinstance(segment, Segment) else Segment.from_dict(segment)
        tracker = self.tracker(spec)
        rig = tracker.rig
        key_theta = {int(f): rig.params_from_dict(p) for f, p in keys.items()}
        known_theta = {int(f): rig.params_from_dict(p) for f, p in (known or {}).items()}
        names = rig.param_names

        def to_dict(theta: np.ndarray) -> ParamsDict:
            return {n: float(v) for n, v in zip(names, theta, strict=True)}

        def emit(frame: int, theta: np.ndarray, stats: dict[str, Any]) -> None:
            if on_frame is not None:
                on_frame(frame, to_dict(theta), stats)

        # every key of the solve is checked (and with refine_keys the camera refined from all of them) before the
        # segment: each worker comes to the same camera, so segments solved apart agree with `primitex track`
        checks = tracker.prepare_keys(key_theta, frames)
        if on_keys is not None:
            on_keys({"keys": {str(f): c for f, c in checks.items()}, "camera": tracker.refined_camera,
                     "view_cameras": dict(tracker.view_cameras),
                     "warnings": list(tracker.key_warnings)})
        done = solve_segment(tracker, segment, key_theta, known_theta, emit, should_stop)
        return {f: (to_dict(th), st) for f, (th, st) in done.items()}

    def close(self) -> None:
        """Release the GL objects of the warm tracker (its levels' texel sets and reducers, its projector)."""
        if self._tracker is not None:
            try:
                self._tracker.release()
            finally:
                self._tracker, self._spec = None, None


def _make_tracker(spec: ShotSpec) -> ShotTracker:
    """The tracker of a spec; with `spec.roots`, the rig (and its meshes and targets), camera, mask and every
    plate are opened confined under them, here and on every later read."""
    from .. import confine
    from ..camera import CameraFile
    from ..plates import PlateSequence
    from ..rig import load_rig
    from .track import ShotTracker
    from .views import View

    holder: dict[str, ShotTracker] = {}
    with confine.confined(spec.roots or None):
        rig = load_rig(spec.rig)
        cameras = CameraFile.load(spec.camera)
        plates = PlateSequence(spec.plates, list(spec.frames), spec.colorspace, layer=spec.layer)
        mask = mask_function(Path(spec.mask), rig, lambda: holder["t"]) if spec.mask else None
        # a view's mask is over the rig's UV raster, the same for every view's projector: the main tracker's serves
        views = [View(v.name, CameraFile.load(v.camera), PlateSequence(v.plates, list(spec.frames), v.colorspace,
                                                                        layer=v.layer), v.weight,
                      (mask_function(Path(v.mask), rig, lambda: holder["t"]) if v.mask else None))
                 for v in spec.views]
    tracker = ShotTracker(rig, cameras, plates, spec.solve_settings(), mask=mask, locked=tuple(spec.lock),
                          extra_views=views, weight=spec.weight)
    holder["t"] = tracker
    return tracker


def mask_function(path: Path, rig: Any, get_tracker: Callable[[], ShotTracker]) -> Callable[[int], np.ndarray]:
    """Per-level texel weights of a mask file (image or mask JSON) over the tracker's UV raster."""
    from ..masks import MaskError, TextureMask

    tmask = TextureMask.load(path, rig)

    def weights(size: int) -> np.ndarray:
        index, tri, _ = get_tracker().projector.raster(size)
        grid = np.full(size * size, -1, dtype=np.int64)
        grid[index] = tri
        w = tmask.weights(size, rig, grid.reshape(size, size))
        covered = np.zeros(size * size, dtype=bool)
        covered[index] = True
        if not np.any(w.reshape(-1)[covered] > 0):
            raise MaskError(f"mask {path}: zero weight on every texel of the rig at level {size}")
        return w

    return weights

