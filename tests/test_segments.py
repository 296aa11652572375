"""Segments: a shot split at its keys, each solved on its own by a SegmentWorker from plain data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from primitex.solve.jobs import SegmentWorker, ShotSpec, settings_from_dict
from primitex.solve.segments import Segment, SegmentCancelled, split_shot
from primitex.solve.track import TrackError

SETTINGS = {"levels": [128, 256], "max_texels": 20000, "max_nfev": 8}


@pytest.fixture(scope="module")
def shot(tmp_path_factory, gl_ctx):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("seg"), n_frames=7, resolution=(480, 270), albedo_size=512,
                     noise_sigma=0.005, light_drift=0.1, seed=5)


def test_split_shot_at_keys():
    segs = split_shot(range(1, 11), [3, 7])
    assert [(s.kind, s.left, s.right, s.frames) for s in segs] == [
        ("before", None, 3, (1, 2)), ("between", 3, 7, (4, 5, 6)), ("after", 7, None, (8, 9, 10))]
    assert [s.index for s in segs] == [0, 1, 2]
    assert split_shot([5, 6], [5, 6]) == []  # neighbouring keys leave nothing to solve
    assert all(Segment.from_dict(json.loads(json.dumps(s.to_dict()))) == s for s in segs)
    with pytest.raises(TrackError, match="no key"):
        split_shot([1, 2], [])
    with pytest.raises(TrackError, match="outside"):
        split_shot([1, 2], [9])


def test_bad_settings_are_named():
    with pytest.raises(TrackError, match="max_itr"):
        settings_from_dict({"max_itr": 3})
    assert settings_from_dict({"levels": [64, 128]}).levels == (64, 128)


def test_segments_solved_apart_equal_the_whole_shot(shot):
    """Each segment solved by a fresh worker from JSON data gives what ShotTracker.track gives in one piece."""
    from primitex.plates import PlateSequence
    from primitex.solve.track import ShotTracker

    frames = shot.frames
    kf = [frames[2], frames[5]]
    names = shot.rig.param_names
    keys = {k: dict(zip(names, map(float, shot.truth[k]), strict=True)) for k in kf}
    spec = ShotSpec(str(shot.rig_path), str(shot.camera_true_path), shot.plate_pattern, tuple(frames),
                    settings=tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in SETTINGS.items())))
    spec = ShotSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    whole = ShotTracker(shot.rig, shot.camera_true, PlateSequence(shot.plate_pattern, frames),
                        spec.solve_settings()).track(frames, {k: shot.truth[k] for k in kf})
    worker = SegmentWorker()
    seen: list[int] = []
    got: dict[int, dict[str, float]] = {}
    for seg in reversed(split_shot(frames, kf)):  # any order: segments are independent
        out = worker.solve(spec.to_dict(), seg.to_dict(), {str(k): v for k, v in keys.items()},
                           on_frame=lambda f, p, st: seen.append(f))
        got.update({f: p for f, (p, _) in out.items()})
    worker.close()
    assert sorted(seen) == sorted(set(frames) - set(kf)) == sorted(got)
    for f, p in got.items():
        np.testing.assert_allclose([p[n] for n in names], whole.frames[f], atol=1e-5, err_msg=f"frame {f}")


def test_a_resumed_one_key_segment_goes_on_after_the_known_frames_and_can_be_cancelled(shot):
    frames = shot.frames
    names = shot.rig.param_names
    key = {frames[0]: dict(zip(names, map(float, shot.truth[frames[0]]), strict=True))}
    spec = ShotSpec(str(shot.rig_path), str(shot.camera_true_path), shot.plate_pattern, tuple(frames),
                    settings=(("levels", (128,)),))
    (seg,) = split_shot(frames[:4], [frames[0]])
    known = {frames[1]: dict(zip(names, map(float, shot.truth[frames[1]]), strict=True))}
    worker = SegmentWorker()
    out = worker.solve(spec, seg, key, known=known)
    assert sorted(out) == frames[2:4]
    assert worker.tracker(spec) is worker.tracker(spec)  # warm between segments of one shot
    calls = []

    def stop() -> bool:
        calls.append(1)
        return len(calls) > 1

    emitted: list[int] = []
    with pytest.raises(SegmentCancelled):
        worker.solve(spec, seg, key, on_frame=lambda f, p, st: emitted.append(f), should_stop=stop)
    assert emitted == [frames[1]]
    worker.close()


def test_a_resumed_segment_ends_where_the_uninterrupted_one_does(shot):
    """Resuming after frames solved earlier gives the same controls as one uninterrupted run (a farm retry,
    a restarted worker): the reference, the anchor and the motion prediction are rebuilt from them."""
    frames = shot.frames[:5]
    names = shot.rig.param_names
    key = {frames[0]: dict(zip(names, map(float, shot.truth[frames[0]]), strict=True))}
    spec = ShotSpec(str(shot.rig_path), str(shot.camera_true_path), shot.plate_pattern, tuple(frames),
                    settings=(("levels", (128,)),))
    (seg,) = split_shot(frames, [frames[0]])
    worker = SegmentWorker()
    whole = worker.solve(spec, seg, key)
    known = {f: whole[f][0] for f in frames[1:3]}
    resumed = worker.solve(spec, seg, key, known=known)
    worker.close()
    assert sorted(resumed) == frames[3:]
    for f in frames[3:]:
        np.testing.assert_allclose([resumed[f][0][n] for n in names], [whole[f][0][n] for n in names], atol=1e-5,
                                   err_msg=f"frame {f}")


def test_what_a_resumed_segment_keeps_is_one_rule():
    """Segment.kept: a one-key segment keeps the unbroken run of solved frames next to its key; a segment between
    two keys only when every frame is solved (it is blended from both ends). The CLI and the scheduler use it."""
    from primitex.api.scheduler import kept_frames
    from primitex.solve.segments import split_shot

    before, between, after = split_shot(range(1, 11), [4, 8])
    assert (before.kind, between.kind, after.kind) == ("before", "between", "after")
    known = {3: 0, 1: 0, 5: 0, 6: 0, 7: 0, 9: 0}
    assert before.kept(known) == [3]  # 2 is missing: 1 cannot be kept (it was solved from 2)
    assert between.kept(known) == [5, 6, 7]
    assert between.kept({5: 0, 7: 0}) == []
    assert after.kept(known) == [9]
    assert after.kept({10: 0}) == []
    for seg in (before, between, after):
        assert kept_frames(seg.to_dict(), known) == seg.kept(known)
