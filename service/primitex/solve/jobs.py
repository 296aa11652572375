"""Segment jobs in plain data, and a worker that keeps its rig, GL projector and levels warm between them.

This is what a solve worker runs, whatever carries the job to it (the service's local process pool, a Ray
actor): a `ShotSpec` (paths and settings, JSON-able) and a `Segment`, with keys and already-solved frames
as {control: value} dicts. Results come back the same way, one frame at a time.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from .segments import Segment, solve_segment
from .settings import SolveSettings
from .track import ShotTracker, TrackError

ParamsDict = dict[str, float]
OnFrame = Callable[[int, ParamsDict, dict[str, Any]], None]
# the stats key of the report a worker sends through on_frame before its frames: the key checks (and the refined
# camera) of every key of the solve, not a frame (the service keeps it with the solve)
KEY_REPORT = "_key_report"

_SETTING_NAMES = {f.name for f in fields(SolveSettings)}


def settings_from_dict(d: Mapping[str, Any] | None) -> SolveSettings:
    """SolveSettings with the named fields replaced; unknown names raise TrackError naming them."""
    d = dict(d or {})
    unknown = sorted(set(d) - _SETTING_NAMES)
    if unknown:
        raise TrackError(f"unknown solve setting(s) {', '.join(unknown)}; known: {', '.join(sorted(_SETTING_NAMES))}")
    for name in ("levels", "max_texels"):
        if isinstance(d.get(name), list | tuple):
            d[name] = tuple(int(x) for x in d[name])
    return replace(SolveSettings(), **d)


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

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data."""
        d = asdict(self)
        d["frames"] = list(self.frames)
        d["lock"] = list(self.lock)
        d["settings"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.settings}
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ShotSpec:
        """Inverse of `to_dict`; settings are checked here."""
        settings = dict(d.get("settings") or {})
        settings_from_dict(settings)
        return cls(str(d["rig"]), str(d["camera"]), str(d["plates"]), tuple(int(f) for f in d["frames"]),
                   d.get("colorspace"), d.get("mask"), tuple(d.get("lock") or ()),
                   tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in settings.items())))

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
              on_keys: Callable[[dict[str, Any]], None] | None = None
              ) -> dict[int, tuple[ParamsDict, dict[str, Any]]]:
        """Solve one segment; `on_frame(frame, params, stats)` as each frame is final. Returns all of them.

        `on_keys(report)` gets the key check of every key given (and the refined camera) before any frame."""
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
        checks = tracker.prepare_keys(key_theta)
        if on_keys is not None:
            on_keys({"keys": {str(f): c for f, c in checks.items()}, "camera": tracker.refined_camera,
                     "warnings": list(tracker.key_warnings)})
        done = solve_segment(tracker, segment, key_theta, known_theta, emit, should_stop)
        return {f: (to_dict(th), st) for f, (th, st) in done.items()}

    def close(self) -> None:
        """Release the GL objects of the warm tracker."""
        if self._tracker is not None:
            try:
                self._tracker.projector.release()
            finally:
                self._tracker, self._spec = None, None


def _make_tracker(spec: ShotSpec) -> ShotTracker:
    from ..camera import CameraFile
    from ..plates import PlateSequence
    from ..rig import load_rig

    rig = load_rig(spec.rig)
    cameras = CameraFile.load(spec.camera)
    plates = PlateSequence(spec.plates, list(spec.frames), spec.colorspace)
    holder: dict[str, ShotTracker] = {}
    mask = mask_function(Path(spec.mask), rig, lambda: holder["t"]) if spec.mask else None
    tracker = ShotTracker(rig, cameras, plates, spec.solve_settings(), mask=mask, locked=tuple(spec.lock))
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

