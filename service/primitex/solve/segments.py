"""A shot split at its keys into segments that solve independently (one worker, process or Ray actor each).

A segment is the run of unkeyed frames before the first key (solved backward from it), between two
neighbouring keys (solved forward from the left key and backward from the right one, then blended), or
after the last key (solved forward). Segments share nothing but their end keys, so a shot spreads over
as many workers as it has segments and the result is the same as solving it in one piece.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import TrackError

if TYPE_CHECKING:  # the tracker imports this module, not the other way round
    from .track import ShotTracker

FrameFn = Callable[[int, np.ndarray, dict[str, Any]], None]


class SegmentCancelled(Exception):
    """Raised inside a segment solve when its `should_stop` callback says so (between frames)."""


@dataclass(frozen=True)
class Segment:
    """Frames (ascending, keys excluded) solved from the key `left` (forward), `right` (backward) or both."""

    index: int
    frames: tuple[int, ...]
    left: int | None = None
    right: int | None = None

    @property
    def kind(self) -> str:
        """'before' (first key only, backward), 'after' (last key, forward) or 'between' (both, blended)."""
        if self.left is None:
            return "before"
        if self.right is None:
            return "after"
        return "between"

    @property
    def keys(self) -> tuple[int, ...]:
        """The key frames this segment needs."""
        return tuple(k for k in (self.left, self.right) if k is not None)

    def kept(self, known: Mapping[int, Any]) -> list[int]:
        """The frames of this segment a resumed solve keeps from `known` (frames solved earlier), in travel order:
        the one rule `solve_segment`, the CLI's resume and the service's scheduler all follow.

        A one-key segment keeps the unbroken run of known frames next to its key (each was final once solved);
        a between-keys segment is kept whole when every frame is known, else solved again (it is blended from
        both ends)."""
        if self.kind == "between":
            return list(self.frames) if all(f in known for f in self.frames) else []
        order = self.frames[::-1] if self.kind == "before" else self.frames
        n = 0
        while n < len(order) and order[n] in known:
            n += 1
        return list(order[:n])

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data (for a queue, a Ray task or the session's log)."""
        d = asdict(self)
        d["frames"] = list(self.frames)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Segment:
        """Inverse of `to_dict`."""
        return cls(int(d["index"]), tuple(int(f) for f in d["frames"]),
                   None if d.get("left") is None else int(d["left"]),
                   None if d.get("right") is None else int(d["right"]))


def check_keys(frames: Sequence[int], key_frames: Iterable[int], sources: Mapping[int, str] | None = None) -> None:
    """The one check of a solve's keys against its frames (`primitex track`, ShotTracker.track, the segments):
    TrackError when there is none, or when one is outside the frames (named with its file from `sources`)."""
    kf = sorted(set(int(k) for k in key_frames))
    if not kf:
        raise TrackError("no key: give at least one keyed frame (--key FRAME=KEY.json)")
    fs = sorted(set(int(f) for f in frames))
    have = set(fs)
    outside = [k for k in kf if k not in have]
    if outside:
        from ..plates import format_frames

        source = f" ({sources[outside[0]]})" if sources and outside[0] in sources else ""
        span = format_frames(fs) if fs else "(none)"
        raise TrackError(f"key frame(s) {', '.join(map(str, outside))}{source} outside the frame range {span}")


def split_shot(frames: Sequence[int], key_frames: Sequence[int]) -> list[Segment]:
    """The segments of a shot: `frames` (any order; keys among them) split at `key_frames`.

    Raises TrackError when there is no key or a key is outside the frames.
    """
    fs = sorted(set(int(f) for f in frames))
    kf = sorted(set(int(k) for k in key_frames))
    check_keys(fs, kf)
    keyset = set(kf)
    out: list[Segment] = []
    before = tuple(f for f in fs if f < kf[0])
    if before:
        out.append(Segment(len(out), before, None, kf[0]))
    for a, b in zip(kf[:-1], kf[1:], strict=False):
        seg = tuple(f for f in fs if a < f < b and f not in keyset)
        if seg:
            out.append(Segment(len(out), seg, a, b))
    after = tuple(f for f in fs if f > kf[-1])
    if after:
        out.append(Segment(len(out), after, kf[-1], None))
    return out


def solve_segment(tracker: ShotTracker, segment: Segment, keys: Mapping[int, np.ndarray],
                  known: Mapping[int, np.ndarray] | None = None, on_frame: FrameFn | None = None,
                  should_stop: Callable[[], bool] | None = None) -> dict[int, tuple[np.ndarray, dict[str, Any]]]:
    """Solve one segment with `tracker`; returns {frame: (theta, stats)} of the frames solved now.

    `known` holds frames solved earlier (a resumed solve): a one-key segment goes on after the unbroken run
    of known frames next to its key; a between-keys segment is kept whole when every frame is known and
    solved again otherwise (it is blended from both ends). `on_frame(frame, theta, stats)` is called as each
    frame becomes final: at once for one-key segments, after both passes for a between-keys one.
    `should_stop()` is polled before every frame solve; when true, SegmentCancelled is raised (frames
    already passed to `on_frame` stay final).
    """
    known = dict(known or {})
    missing = [k for k in segment.keys if k not in keys]
    if missing:
        raise TrackError(f"segment {segment.index} needs key frame(s) {', '.join(map(str, missing))}")

    def check() -> None:
        if should_stop is not None and should_stop():
            raise SegmentCancelled(f"segment {segment.index} cancelled")

    def emit(frame: int, theta: np.ndarray, stats: dict[str, Any]) -> None:
        if on_frame is not None:
            on_frame(frame, theta, stats)

    done: dict[int, tuple[np.ndarray, dict[str, Any]]] = {}
    if segment.kind in ("before", "after"):
        key = segment.right if segment.kind == "before" else segment.left
        assert key is not None
        order = list(segment.frames[::-1] if segment.kind == "before" else segment.frames)
        todo = order[len(segment.kept(known)):]
        if not todo:
            return done
        key_theta = np.asarray(keys[key], dtype=np.float64)
        for f, o in tracker.iter_run(key, key_theta, todo, known={**known, key: key_theta}, sequence=[key, *order],
                                     before_frame=check):
            done[f] = (o.theta, o.stats)
            emit(f, o.theta, o.stats)
        return done

    a, b = segment.left, segment.right
    assert a is not None and b is not None
    if segment.kept(known):
        return done
    seg = list(segment.frames)
    ka, kb = np.asarray(keys[a], dtype=np.float64), np.asarray(keys[b], dtype=np.float64)
    if tracker.settings.between_keys == "nearest":
        # each frame once, from the nearer key (ties: the left one): half the solves of a blend
        near_a = [f for f in seg if f - a <= b - f]
        near_b = [f for f in seg if f - a > b - f]
        halves = ((a, ka, near_a, (b, kb)), (b, kb, near_b[::-1], (a, ka)))
        for key, theta, order, other in halves:
            for f, o in tracker.iter_run(key, theta, order, before_frame=check, other_key=other):
                done[f] = (o.theta, o.stats)
        for f in seg:
            emit(f, *done[f])
        return done
    fwd, bwd = _both_ways(tracker, seg, (a, ka), (b, kb), check)
    chosen = None
    if tracker.settings.blend_by == "cost":
        chosen = tracker.blend_by_cost(seg, (a, ka), (b, kb), {f: fwd[f].theta for f in seg},
                                       {f: bwd[f].theta for f in seg})
    rest_mix = tracker.settings.rest_mix
    rest = tracker.rested_by(ka, kb) if rest_mix < 1 else None
    for f in seg:
        alpha = (f - a) / (b - a) if chosen is None else chosen[f][0]
        theta = (1 - alpha) * fwd[f].theta + alpha * bwd[f].theta
        if rest is not None:  # the controls both keys rest: part way from the lower run's value to the mix
            lower = np.minimum(fwd[f].theta[rest], bwd[f].theta[rest])
            theta[rest] = lower + rest_mix * (theta[rest] - lower)
        stats = dict(fwd[f].stats)
        stats["backward"] = bwd[f].stats
        stats["blend"] = alpha
        if chosen is not None and chosen[f][1]:
            stats["blend_costs"] = chosen[f][1]  # the mixes compared (where the two runs disagree)
        stats["time_s"] = fwd[f].stats["time_s"] + bwd[f].stats["time_s"]
        done[f] = (theta, stats)
        emit(f, theta, stats)
    return done


def _both_ways(tracker: ShotTracker, seg: list[int], left: tuple[int, np.ndarray], right: tuple[int, np.ndarray],
               check: Callable[[], None]) -> tuple[dict[int, Any], dict[int, Any]]:
    """The forward run from `left` and the backward run from `right` over `seg`: the backward one in the tracker's
    second process while this one solves forward where it has one (solve/backward_process.py), else one after
    the other here. Either way the outcomes are the same."""
    side = tracker.backward_process(len(seg))
    if side is None:
        fwd = dict(tracker.iter_run(*left, seg, before_frame=check, other_key=right))
        return fwd, dict(tracker.iter_run(*right, seg[::-1], before_frame=check, other_key=left))
    progress = tracker.progress
    side.start(tracker.run_cameras(), *right, seg[::-1], left)

    def between_frames() -> None:
        check()
        side.report(progress)

    try:
        fwd = dict(tracker.iter_run(*left, seg, before_frame=between_frames, other_key=right))
        bwd = side.wait(check, progress)
    except BaseException:
        tracker.stop_backward_process()  # a run cut short: a later segment starts a fresh process
        raise
    if bwd is None:
        tracker.backward_failed(side.failure or "no answer")
        bwd = dict(tracker.iter_run(*right, seg[::-1], before_frame=check, other_key=left))
    return fwd, bwd
