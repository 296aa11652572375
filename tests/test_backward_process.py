"""A between-keys segment's backward run in a second process: the same answers, and no loss when it fails."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from primitex.solve.segments import SegmentCancelled, solve_segment, split_shot
from primitex.solve.settings import SolveSettings

SETTINGS = SolveSettings(levels=(128, 256), max_texels=12000, max_nfev=4)


@pytest.fixture(scope="module")
def shot(tmp_path_factory, gl_ctx):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("bwd"), n_frames=7, resolution=(480, 270), albedo_size=512,
                     noise_sigma=0.005, light_drift=0.1, seed=3)


def _tracker(shot, use: bool, **kwargs):
    from primitex.plates import PlateSequence
    from primitex.solve.track import ShotTracker

    tracker = ShotTracker(shot.rig, shot.camera, PlateSequence(shot.plate_pattern, shot.frames), SETTINGS, **kwargs)
    tracker.use_backward_process = use
    return tracker


def _keys(shot):
    return {shot.frames[0]: shot.truth[shot.frames[0]], shot.frames[-1]: shot.truth[shot.frames[-1]]}


@pytest.fixture(scope="module")
def in_one_process(shot):
    tracker = _tracker(shot, False)
    try:
        return tracker.track(shot.frames, _keys(shot))
    finally:
        tracker.release()


def test_the_second_process_gives_exactly_the_answers_of_one(shot, in_one_process):
    """Forward here and backward in the child: every frame's controls equal the one-process solve's to the bit,
    and the progress callback hears of both runs' solves (the CLI's bar counts two a frame between keys)."""
    heard: list[int] = []
    tracker = _tracker(shot, True, progress=lambda f, st: heard.append(f))
    try:
        got = tracker.track(shot.frames, _keys(shot))
        assert tracker._backward is not None and tracker._backward.alive  # the child solved it, and waits
    finally:
        tracker.release()
    inner = shot.frames[1:-1]
    assert sorted(heard) == sorted(inner * 2)
    for f in shot.frames:
        np.testing.assert_array_equal(got.frames[f], in_one_process.frames[f], err_msg=f"frame {f}")
    assert got.stats[inner[0]]["backward"]["from_key"] == shot.frames[-1]


def test_a_child_that_dies_costs_nothing_but_time(shot, in_one_process, caplog):
    """The child killed during the forward run: the tracker says so, solves the backward run itself, gives the
    same answers, and solves in one process from then on."""
    tracker = _tracker(shot, True)

    def kill_child(frame, stats):
        if tracker._backward is not None:
            tracker._backward._proc.kill()

    tracker.progress = kill_child
    try:
        with caplog.at_level(logging.WARNING, logger="primitex.solve"):
            got = tracker.track(shot.frames, _keys(shot))
    finally:
        tracker.release()
    assert "second process failed (the backward process ended" in caplog.text
    assert tracker.use_backward_process is False
    for f in shot.frames:
        np.testing.assert_array_equal(got.frames[f], in_one_process.frames[f], err_msg=f"frame {f}")


def test_a_cancelled_segment_stops_its_child(shot):
    tracker = _tracker(shot, True)
    (seg,) = split_shot(shot.frames, [shot.frames[0], shot.frames[-1]])
    calls = []

    def should_stop():
        calls.append(1)
        return len(calls) > 2

    try:
        with pytest.raises(SegmentCancelled):
            solve_segment(tracker, seg, _keys(shot), should_stop=should_stop)
        assert tracker._backward is None  # stopped, not failed: a later segment may start another
        assert tracker.use_backward_process is True
    finally:
        tracker.release()


def test_inputs_that_do_not_pickle_solve_in_one_process(shot, in_one_process, caplog):
    """A mask function is resolved to its weights per level for the child; an input that still does not pickle
    leaves the tracker solving both runs itself."""
    from primitex.solve.backward_process import LevelMasks

    tracker = _tracker(shot, True, mask=lambda size: np.ones(1))
    try:
        resolved = tracker.recipe().mask
        assert isinstance(resolved, LevelMasks) and sorted(resolved.weights) == [128, 256]
        tracker._inputs = (*tracker._inputs[:3], lambda: None)
        with caplog.at_level(logging.WARNING, logger="primitex.solve"):
            assert tracker.backward_process(5) is None
        assert "solving them in this process" in caplog.text
    finally:
        tracker.release()


def test_the_environment_decides_where_not_set(monkeypatch):
    from primitex.solve import backward_process

    monkeypatch.setenv(backward_process.ENV, "0")
    assert backward_process.wanted() is False
    monkeypatch.setenv(backward_process.ENV, "1")
    assert backward_process.wanted() is True
