"""Several views in one solve: synthetic views of one performance, the summed metric and bad view inputs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from primitex.camera import CameraFile
from primitex.plates import PlateSequence
from primitex.solve.level import SolveSettings
from primitex.solve.track import ShotTracker, TrackError
from primitex.solve.views import View

LEVELS = (128, 256)


@pytest.fixture(scope="module")
def shot(tmp_path_factory, gl_ctx):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("views"), n_frames=4, resolution=(480, 270), albedo_size=512,
                     noise_sigma=0.005, light_drift=0.1, seed=3, views=[("main", 0.0), ("left", 40.0)])


def settings(**kw) -> SolveSettings:
    return replace(SolveSettings(levels=LEVELS, max_texels=20000, ftol=1e-4, xtol=1e-4, max_nfev=30,
                                 solver="cpu"), **kw)


def plates(pattern: str, frames: list[int]) -> PlateSequence:
    return PlateSequence(pattern, frames)


def main_tracker(shot, solve: SolveSettings | None = None, **kw) -> ShotTracker:
    return ShotTracker(shot.rig, shot.camera_true, plates(shot.plate_pattern, shot.frames), solve or settings(), **kw)


def left_view(shot, weight: float = 1.0) -> View:
    v = shot.views["left"]
    return View("left", v.camera_true, plates(v.plate_pattern, shot.frames), weight)


def track(tr: ShotTracker, shot) -> dict[int, np.ndarray]:
    try:
        return tr.track(shot.frames, {shot.frames[0]: shot.truth[shot.frames[0]]}).frames
    finally:
        tr.release()


# ---- synthetic views -----------------------------------------------------------------------------------
def test_a_view_is_the_same_performance_from_a_camera_turned_about_the_head(shot):
    from primitex.synth.shot import load_shot

    main, left = shot.camera_true.camera(), shot.views["left"].camera_true.camera()
    # the optical axes seen from above (the turn is about the vertical; the camera may look a little down)
    axis = [-np.asarray(c.world_from_camera)[[0, 2], 2] for c in (main, left)]
    angle = np.degrees(np.arctan2(axis[0][0], axis[0][1]) - np.arctan2(axis[1][0], axis[1][1]))
    assert abs(angle) == pytest.approx(40.0, abs=0.01)
    # the face's centre projects near the middle of both views' frames
    v = shot.rig.deform(shot.truth[shot.frames[0]])
    for cam in (main, left):
        px, _ = cam.project(v.mean(0, keepdims=True))
        assert abs(px[0, 0] - cam.width / 2) < 0.25 * cam.width and abs(px[0, 1] - cam.height / 2) < 0.25 * cam.height
    again = load_shot(shot.root)
    assert list(again.views) == ["left"] and again.views["left"].yaw_deg == 40.0
    assert again.views["left"].plates == shot.views["left"].plates
    a = PlateSequence(shot.plate_pattern, shot.frames).read_rgb(shot.frames[0])
    b = PlateSequence(shot.views["left"].plate_pattern, shot.frames).read_rgb(shot.frames[0])
    assert a.shape == b.shape and float(np.abs(a - b).mean()) > 0.01  # another picture of the face


def test_the_views_camera_files_are_off_together_as_a_rig(shot):
    """view_calibration "rig" (the default): the camera files are wrong, but the views' relative pose is true."""
    def pose(cf: CameraFile) -> np.ndarray:
        return np.asarray(cf.base["world_from_camera"], dtype=np.float64)

    v = shot.views["left"]
    true_rel = np.linalg.inv(pose(shot.camera_true)) @ pose(v.camera_true)
    file_rel = np.linalg.inv(pose(shot.camera)) @ pose(v.camera)
    np.testing.assert_allclose(file_rel, true_rel, atol=1e-9)
    assert np.abs(pose(v.camera) - pose(v.camera_true)).max() > 1e-3  # but the files are off
    assert v.camera.base["focal_length_mm"] == shot.camera.base["focal_length_mm"]


def test_a_key_through_several_cameras_lines_up_best_in_all_of_them(shot):
    from primitex.synth.shot import key_through_camera, key_through_cameras

    f, th = shot.frames[0], shot.truth[shot.frames[0]]
    v = shot.views["left"]
    pairs = [(shot.camera, shot.camera_true), (v.camera, v.camera_true)]

    def misfit(key: np.ndarray) -> float:  # mean pixel distance over both views
        return float(np.mean([np.linalg.norm(cam.camera(f).project(shot.rig.deform(key))[0]
                                             - true.camera(f).project(shot.rig.deform(th))[0], axis=1).mean()
                              for cam, true in pairs]))

    np.testing.assert_allclose(key_through_cameras(shot.rig, th, [(c, c) for _, c in pairs], f), th, atol=1e-6)
    both = key_through_cameras(shot.rig, th, pairs, f)
    main = key_through_camera(shot.rig, th, shot.camera, shot.camera_true, f)
    assert misfit(both) < misfit(main) and misfit(both) < misfit(th)


def test_the_main_view_does_not_depend_on_the_other_views(shot, tmp_path):
    from primitex.synth.shot import make_shot

    alone = make_shot(tmp_path / "alone", n_frames=4, resolution=(480, 270), albedo_size=512, noise_sigma=0.005,
                      light_drift=0.1, seed=3)
    assert not alone.views and not (alone.root / "views").exists()
    assert alone.camera.to_dict() == shot.camera.to_dict() and alone.camera_true.to_dict() == shot.camera_true.to_dict()
    for f in alone.frames:
        a = PlateSequence(alone.plate_pattern, alone.frames).read_rgb(f)
        b = PlateSequence(shot.plate_pattern, shot.frames).read_rgb(f)
        np.testing.assert_array_equal(a, b)


def test_animate_moves_the_controls_named_and_leaves_the_rest_of_the_shot(shot, tmp_path):
    from primitex.synth.shot import make_shot

    names = [n for n in ("mouthPucker", "cheekPuff") if n not in shot.moving]
    assert names, "the fixture's shot moves both already"
    moved = make_shot(tmp_path / "moved", n_frames=4, resolution=(160, 90), albedo_size=128, noise_sigma=0.005,
                      light_drift=0.1, seed=3, animate=names)
    idx = [shot.rig.param_names.index(n) for n in names]
    rest = [j for j in range(shot.rig.n_params) if j not in idx]
    for f in shot.frames:
        np.testing.assert_array_equal(moved.truth[f][rest], shot.truth[f][rest])
    span = np.ptp(np.array([moved.truth[f][idx] for f in shot.frames]), axis=0)
    assert np.all(span > 0.01) and set(names) <= set(moved.moving)
    with pytest.raises(ValueError, match="no control 'nope'"):
        make_shot(tmp_path / "bad", n_frames=1, resolution=(160, 90), albedo_size=128, animate=["nope"])


# ---- the summed metric -----------------------------------------------------------------------------------
def test_a_second_view_of_weight_zero_gives_the_single_view_answers(shot):
    single = track(main_tracker(shot), shot)
    both = track(main_tracker(shot, extra_views=[left_view(shot, weight=0.0)]), shot)
    for f in shot.frames:
        np.testing.assert_array_equal(both[f], single[f])


def test_two_identical_views_of_half_weight_give_the_single_view_answers(shot):
    single = track(main_tracker(shot), shot)
    same = View("copy", shot.camera_true, plates(shot.plate_pattern, shot.frames), 0.5)
    tr = main_tracker(shot, settings(refine_views=False), extra_views=[same], weight=0.5)
    assert tr.several_views
    halves = track(tr, shot)
    span = shot.rig.upper - shot.rig.lower
    for f in shot.frames:
        assert float(np.max(np.abs(halves[f] - single[f]) / span)) < 1e-5, f


def test_the_pulls_are_sized_against_one_views_information(shot):
    """Two identical views of full weight: twice one view's data, with the pulls (temporal, smooth, opposing pairs,
    rest) as one view's. The same answers as one view whose pulls all weigh half: a second view's data outweighs
    the priors twice as much, instead of scaling them up with it."""
    s = settings()
    halved = replace(s, temporal_weight=s.temporal_weight / 2, smooth_weight=s.smooth_weight / 2,
                     pair_weight=s.pair_weight / 2, rest_weight=s.rest_weight / 2)
    assert min(s.temporal_weight, s.smooth_weight, s.pair_weight, s.rest_weight) > 0
    single = track(main_tracker(shot, halved), shot)
    same = View("copy", shot.camera_true, plates(shot.plate_pattern, shot.frames), 1.0)
    both = track(main_tracker(shot, settings(refine_views=False), extra_views=[same]), shot)
    plain = track(main_tracker(shot), shot)
    span = shot.rig.upper - shot.rig.lower
    for f in shot.frames:
        assert float(np.max(np.abs(both[f] - single[f]) / span)) < 1e-5, f
    # and the pulls matter here: one view with the full pulls lands elsewhere
    assert max(float(np.max(np.abs(plain[f] - single[f]) / span)) for f in shot.frames) > 1e-4


def test_two_views_forty_degrees_apart_track_the_shot(shot):
    """Two views: as accurate as one, and the head's depth (translate_z), which one view sees weakly, better."""
    from primitex.solve.evaluate import accuracy

    both_levels = settings(min_texel_px=0.0)  # as `--levels` names them (the level rule would leave 256 out)
    tr = ShotTracker.from_views(shot.rig, [View("main", shot.camera_true, plates(shot.plate_pattern, shot.frames)),
                                           left_view(shot)], both_levels)
    res = tr.track(shot.frames, {shot.frames[0]: shot.truth[shot.frames[0]]})
    tr.release()
    acc = accuracy(shot.rig, res.frames, shot.truth, shot.camera_true, skip={shot.frames[0]})
    assert acc["control_rmse"] < 0.05 and acc["vertex_error_px_mean"] < 0.5, acc
    for f in shot.frames[1:]:
        assert set(res.stats[f]["cost"]) == {"128", "256"} and not res.stats[f]["warnings"]
    one = accuracy(shot.rig, track(main_tracker(shot, both_levels), shot), shot.truth, shot.camera_true,
                   skip={shot.frames[0]})
    depth = "translate_z (mm)"
    assert acc["rigid_rmse"][depth] < 0.5 * one["rigid_rmse"][depth], (acc["rigid_rmse"], one["rigid_rmse"])


def test_every_view_checks_the_keys_against_its_plates(shot):
    key = {shot.frames[0]: shot.truth[shot.frames[0]]}
    tr = main_tracker(shot, extra_views=[left_view(shot)])
    try:
        checks = tr.prepare_keys(key)
        assert checks[shot.frames[0]]["ok"] and not tr.key_warnings, tr.key_warnings
    finally:
        tr.release()
    # the left camera 2 cm off to its side: the key lands off the face in that view only
    v = shot.views["left"]
    moved = v.camera_true.to_dict()
    m = np.array(moved["world_from_camera"], dtype=np.float64)
    m[:3, 3] += 0.02 * m[:3, 0]
    moved["world_from_camera"] = m.tolist()
    off = View("left", CameraFile.from_dict(moved), plates(v.plate_pattern, shot.frames))
    tr = main_tracker(shot, settings(refine_views=False), extra_views=[off])
    try:
        checks = tr.prepare_keys(key)
        assert checks[shot.frames[0]]["ok"]  # the result's key check is the main view's
        assert len(tr.key_warnings) == 1 and tr.key_warnings[0].startswith(f"view 'left': key {shot.frames[0]}")
        assert not tr.view_cameras and tr.refined_camera is None
    finally:
        tr.release()
    # by default (refine_views, refine_views_as "each") every view's camera is refined from its own plates at the
    # key: the left one's lines the key up in that view again, so its check passes without a warning, and it is
    # the result's view_cameras. As one rig ("rig") the left file's place on the rig is 2 cm off, so the rig lines
    # the key up clearly worse than each view on its own, and each view's own refinement is kept, with a warning
    true = v.camera_true.camera(shot.frames[0]).position
    given = off.cameras.camera(shot.frames[0]).position
    for how in ("each", "rig"):
        tr = main_tracker(shot, settings(refine_views_as=how) if how == "rig" else None, extra_views=[off])
        try:
            checks = tr.prepare_keys(key)
            assert checks[shot.frames[0]]["ok"], tr.key_warnings
            if how == "each":
                assert not tr.key_warnings, tr.key_warnings
            else:
                assert len(tr.key_warnings) == 1, tr.key_warnings
                assert tr.key_warnings[0].startswith("refine_views_as rig: the views' camera files do not hold as "
                                                     "one rig")
                assert tr.key_warnings[0].endswith("each view's camera is refined on its own (--refine-views-as "
                                                   "each does so from the start)")
            assert not tr.views_refined_as_rig
            assert set(tr.view_cameras) == {"left"} and tr.refined_camera is not None
            left = tr.other_views[0].cameras.camera(shot.frames[0]).position
            assert np.linalg.norm(left - true) < 0.5 * np.linalg.norm(given - true), (how, left, true, given)
        finally:
            tr.release()


def test_a_rig_correction_moves_every_camera_on_the_rig_alike():
    """CameraCorrection.seen_from: a correction of the rig's reference camera, seen from a camera fixed to it,
    moves that camera so that its place relative to the reference is unchanged, and scales its focal alike."""
    from scipy.spatial.transform import Rotation

    from primitex.camera import Camera
    from primitex.solve.keys import CameraCorrection, mount_of

    def cam(rotvec, position) -> Camera:
        m = np.eye(4)
        m[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
        m[:3, 3] = position
        return Camera(width=640, height=360, fx=800.0, fy=800.0, cx=320.0, cy=180.0, world_from_camera=m)

    reference, other = cam([0.0, 0.1, 0.0], [0.0, 0.0, 0.6]), cam([0.05, -0.6, 0.02], [0.35, 0.01, 0.45])
    corr = CameraCorrection(np.array([0.01, -0.02, 0.005, 0.004, -0.003, 0.006, 0.03]))
    mount = mount_of(reference, other)
    moved_ref, moved_other = corr.apply(reference), corr.seen_from(mount).apply(other)
    np.testing.assert_allclose(mount_of(moved_ref, moved_other), mount, atol=1e-12)
    assert moved_other.fx == pytest.approx(other.fx * np.exp(0.03)) and moved_ref.fx == pytest.approx(moved_other.fx)
    assert corr.seen_from(None) is corr
    np.testing.assert_allclose(corr.seen_from(np.eye(4)).params, corr.params, atol=1e-12)
    # the same correction applied to the other camera in its own frame would move it off the rig
    assert np.abs(mount_of(moved_ref, corr.apply(other)) - mount).max() > 1e-3


def test_the_views_cameras_can_be_refined_as_one_rig(shot):
    """refine_views_as "rig": both camera files off together (3% focal, 5 mm, 0.5 deg), the key
    lined up best through both; the cameras are refined at once, so their places relative to each other stay as
    the files say and their focal lengths stay equal, and the key lands on the face in both views, closer than
    when each view is refined on its own ("each")."""
    from primitex.solve.keys import mount_of
    from primitex.synth.shot import key_through_cameras

    f, v = shot.frames[0], shot.views["left"]
    key = key_through_cameras(shot.rig, shot.truth[f], [(shot.camera, shot.camera_true), (v.camera, v.camera_true)], f)
    true_px = [c.camera(f).project(shot.rig.deform(shot.truth[f]))[0] for c in (shot.camera_true, v.camera_true)]

    def refined(how: str) -> tuple[list[float], np.ndarray, list[float]]:
        tr = ShotTracker(shot.rig, shot.camera, plates(shot.plate_pattern, shot.frames),
                         settings(refine_views_as=how),
                         extra_views=[View("left", v.camera, plates(v.plate_pattern, shot.frames))])
        try:
            tr.prepare_keys({f: key})
            assert not tr.key_warnings, tr.key_warnings
            assert tr.views_refined_as_rig == (how == "rig")
            cams = [tr.cameras.camera(f), tr.other_views[0].cameras.camera(f)]
        finally:
            tr.release()
        misfit = [float(np.linalg.norm(c.project(shot.rig.deform(key))[0] - t, axis=1).mean())
                  for c, t in zip(cams, true_px, strict=True)]
        return misfit, mount_of(*cams), [c.fx for c in cams]

    given = [float(np.linalg.norm(c.camera(f).project(shot.rig.deform(key))[0] - t, axis=1).mean())
             for c, t in zip((shot.camera, v.camera), true_px, strict=True)]
    rig, rig_mount, rig_fx = refined("rig")
    each, _, each_fx = refined("each")
    np.testing.assert_allclose(rig_mount, mount_of(shot.camera.camera(f), v.camera.camera(f)), atol=1e-9)
    assert rig_fx[0] == pytest.approx(rig_fx[1], rel=1e-12)
    assert rig_fx[0] == pytest.approx(shot.camera_true.camera(f).fx, rel=0.005)  # the 3% focal error found
    assert max(rig) < 0.25 * min(given), (rig, given)
    assert np.mean(rig) < np.mean(each), (rig, each)
    with pytest.raises(ValueError, match="refine_views_as must be one of rig, each, got 'both'"):
        settings(refine_views_as="both")


def test_a_view_whose_camera_cannot_be_refined_keeps_its_camera_file_with_a_warning(shot, tmp_path):
    """refine_views, each view on its own (the default): a view whose plates show no face (blank plates) cannot be
    refined; the solve goes on through its camera file as given, and a key warning names the view and the reason.
    As one rig the other views' plates refine the rig, and the blank view moves with it; its key check says that
    its plates show nothing to check."""
    from primitex.plates import write_image
    from primitex.solve.keys import mount_of

    v = shot.views["left"]
    for f in shot.frames:
        write_image(tmp_path / f"blank.{f:04d}.exr", np.full((270, 480, 3), 0.3, np.float32))
    blank = View("blank", v.camera_true, plates(str(tmp_path / "blank.####.exr"), shot.frames))
    tr = main_tracker(shot, settings(refine_views_as="rig"), extra_views=[blank])
    try:
        f = shot.frames[0]
        tr.prepare_keys({f: shot.truth[f]})
        assert not [w for w in tr.key_warnings if w.startswith("refine_views")], tr.key_warnings
        assert [w for w in tr.key_warnings if w.startswith(f"view 'blank': key {f}: not checked")], tr.key_warnings
        assert set(tr.view_cameras) == {"blank"} and tr.refined_camera is not None
        np.testing.assert_allclose(mount_of(tr.cameras.camera(f), tr.other_views[0].cameras.camera(f)),
                                   mount_of(shot.camera_true.camera(f), v.camera_true.camera(f)), atol=1e-9)
    finally:
        tr.release()
    tr = main_tracker(shot, extra_views=[blank])
    try:
        tr.prepare_keys({shot.frames[0]: shot.truth[shot.frames[0]]})
        refine = [w for w in tr.key_warnings if w.startswith("refine_views: view 'blank'")]
        assert len(refine) == 1 and "solving through its camera file as given" in refine[0], tr.key_warnings
        assert set(tr.view_cameras) == set() and tr.refined_camera is not None  # the main view's is refined
        assert tr.other_views[0].cameras is tr.other_views[0].base_cameras
    finally:
        tr.release()


# ---- bad input -------------------------------------------------------------------------------------------
def test_views_that_cannot_be_solved_together_are_named(shot):
    v = shot.views["left"]
    short = View("left", v.camera_true, plates(v.plate_pattern, shot.frames[:-1]))
    with pytest.raises(TrackError, match=r"view 'left'.*frame numbers differ.*missing 1004"):
        main_tracker(shot, extra_views=[short])
    with pytest.raises(TrackError, match="used more than once: main"):
        main_tracker(shot, extra_views=[replace(left_view(shot), name="main")])
    with pytest.raises(TrackError, match=r"view 'left': the weight must be a finite number >= 0"):
        main_tracker(shot, extra_views=[left_view(shot, weight=-1.0)])
    with pytest.raises(TrackError, match="first view's weight must be above 0"):
        main_tracker(shot, weight=0.0)


# ---- command line ----------------------------------------------------------------------------------------
def run_cli(argv: list) -> tuple[int, str, str]:
    """`primitex` in-process with stdout and stderr captured."""
    import contextlib
    import io

    from primitex.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def cli_argv(shot, out, *views) -> list:
    argv = ["track", "--rig", shot.rig_path, "--frames", shot.frame_range, "--levels", "128,256", "--out", out,
            "--key", f"{shot.first_frame}={shot.key_path}", "--no-progress"]
    for cam, pattern in views:
        argv += ["--camera", cam, "--plates", pattern]
    return argv


def test_track_takes_repeated_camera_and_plates_as_views(shot, tmp_path):
    import json

    from primitex.solve.evaluate import accuracy

    left = shot.views["left"]
    views = [(shot.camera_true_path, shot.plate_pattern), (left.camera_true_path, left.plate_pattern)]
    out = tmp_path / "two.json"
    rc, so, se = run_cli([*cli_argv(shot, out, *views), "--refine-views-as", "rig"])
    assert rc == 0, se
    doc = json.loads(out.read_text())
    frames = {int(f): shot.rig.params_from_dict(v) for f, v in doc["frames"].items()}
    assert sorted(frames) == shot.frames
    acc = accuracy(shot.rig, frames, shot.truth, shot.camera_true, skip={shot.frames[0]})
    assert acc["control_rmse"] < 0.05 and acc["vertex_error_px_mean"] < 0.5, acc
    # every view's camera refined from the key (refine_views), said on stdout and written into the result
    assert set(doc["view_cameras"]) == {"view2"} and "camera" in doc, sorted(doc)
    assert "refined the camera of view 'view2'" in so and "refined the camera from the keys" in so, so
    # as one rig (--refine-views-as rig): the two cameras' relative place is the files'
    from primitex.camera import CameraFile
    from primitex.solve.keys import mount_of

    f = shot.frames[0]
    got = [CameraFile.from_dict(d).camera(f) for d in (doc["camera"], doc["view_cameras"]["view2"])]
    np.testing.assert_allclose(mount_of(*got), mount_of(shot.camera_true.camera(f), left.camera_true.camera(f)),
                               atol=1e-9)
    assert "as one rig with the first view" in so
    rc, _, se = run_cli([*cli_argv(shot, tmp_path / "bad.json", *views), "--refine-views-as", "both"])
    assert rc == 2 and "--refine-views-as: invalid choice: 'both'" in se, se
    plain = tmp_path / "plain.json"
    rc, so, se = run_cli([*cli_argv(shot, plain, *views), "--no-refine-views"])
    assert rc == 0, se
    assert "view_cameras" not in (kept := json.loads(plain.read_text())) and "camera" not in kept
    assert "refined the camera" not in so
    # the second view at weight 0 is the first view alone
    one, zero = tmp_path / "one.json", tmp_path / "zero.json"
    assert run_cli(cli_argv(shot, one, views[0]))[0] == 0
    assert run_cli([*cli_argv(shot, zero, *views), "--view-weight", "1", "--view-weight", "0"])[0] == 0
    assert json.loads(one.read_text())["frames"] == json.loads(zero.read_text())["frames"]


def test_track_names_views_it_cannot_pair(shot, tmp_path):
    left = shot.views["left"]
    argv = cli_argv(shot, tmp_path / "r.json", (shot.camera_true_path, shot.plate_pattern))
    rc, _, se = run_cli([*argv, "--camera", left.camera_true_path])
    assert rc == 2 and "--camera is given 2 time(s) but --plates 1" in se, se
    two = cli_argv(shot, tmp_path / "r.json", (shot.camera_true_path, shot.plate_pattern),
                   (left.camera_true_path, left.plate_pattern))
    rc, _, se = run_cli([*two, "--view-weight", "1"])
    assert rc == 2 and "--view-weight is given 1 time(s) for 2 view(s)" in se, se
    rc, _, se = run_cli([*two, "--view-weight", "1", "--view-weight", "-1"])
    assert rc == 2 and "--view-weight -1.0 (view 2)" in se, se
    # a view whose plates miss a frame of --frames is named before any solve
    missing = cli_argv(shot, tmp_path / "r.json", (shot.camera_true_path, shot.plate_pattern),
                       (left.camera_true_path, str(tmp_path / "nothing.####.exr")))
    rc, _, se = run_cli(missing)
    assert rc == 2 and "nothing." in se, se
    assert not (tmp_path / "r.json").exists()


def test_demo_tracks_two_views(gl_ctx, tmp_path):
    import json

    out = tmp_path / "demo"
    rc, so, se = run_cli(["demo", "--quick", "--views", "2", "--out", out, "--frames", 3, "--size", "320x180",
                          "--levels", "64,128"])
    assert rc == 0, se
    assert "2 views" in so and "control RMSE" in so
    assert (out / "shot" / "views" / "left" / "camera.json").is_file()
    # texture previews per view: the other view's through its own camera (another set of texels seen)
    import OpenImageIO as oiio

    def png(path):
        buf = oiio.ImageBuf(str(path))
        assert not buf.has_error, buf.geterror()
        return buf.get_pixels(oiio.FLOAT)[:, :, :3]

    for size in (64, 128):
        main = png(out / "previews" / f"pyramid_{size}.png")
        left = png(out / "previews" / "views" / "left" / f"pyramid_{size}.png")
        assert main.shape == left.shape == (size, size, 3)
        assert np.abs(main - left).mean() > 0.02
    doc = json.loads((out / "result.json").read_text())
    assert sorted(map(int, doc["frames"])) == [1001, 1002, 1003]
    rc, _, se = run_cli(["demo", "--quick", "--views", "5", "--out", tmp_path / "no"])
    assert rc == 2 and "--views 5" in se


def test_track_takes_a_mask_per_view(shot, tmp_path):
    """--view-mask once per view: the same mask for both is --mask; another one for the second view changes the
    answer; a count that does not pair, or --mask with it, is named before any solve."""
    import json

    left = shot.views["left"]
    views = [(shot.camera_true_path, shot.plate_pattern), (left.camera_true_path, left.plate_pattern)]
    half = tmp_path / "half.json"
    half.write_text(json.dumps({"default": 1.0, "regions": [{"rect": [0.0, 0.0, 0.5, 1.0], "weight": 0.0}]}))
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"default": 1.0, "regions": [{"rect": [0.5, 0.0, 1.0, 1.0], "weight": 0.0}]}))
    both, each, mixed = tmp_path / "both.json", tmp_path / "each.json", tmp_path / "mixed.json"
    assert run_cli([*cli_argv(shot, both, *views), "--mask", half])[0] == 0
    assert run_cli([*cli_argv(shot, each, *views), "--view-mask", half, "--view-mask", half])[0] == 0
    assert json.loads(both.read_text())["frames"] == json.loads(each.read_text())["frames"]
    assert run_cli([*cli_argv(shot, mixed, *views), "--view-mask", half, "--view-mask", other])[0] == 0
    assert json.loads(mixed.read_text())["frames"] != json.loads(each.read_text())["frames"]
    rc, _, se = run_cli([*cli_argv(shot, tmp_path / "r.json", *views), "--view-mask", half])
    assert rc == 2 and "--view-mask is given 1 time(s) for 2 view(s)" in se, se
    rc, _, se = run_cli([*cli_argv(shot, tmp_path / "r.json", *views), "--mask", half, "--view-mask", half,
                         "--view-mask", half])
    assert rc == 2 and "--mask and --view-mask" in se, se
    assert not (tmp_path / "r.json").exists()


def test_the_views_sums_made_side_by_side_equal_those_made_one_after_the_other(shot, monkeypatch):
    """The views' Jacobian sums run in threads (views._complete_all); the answers are bit for bit those of the
    views' sums made one after the other."""
    from primitex.solve import views as views_module

    def solve() -> dict[int, np.ndarray]:
        return track(main_tracker(shot, extra_views=[left_view(shot)]), shot)

    side_by_side = solve()
    monkeypatch.setattr(views_module, "_complete_all", lambda evs: [ev.complete() for ev in evs])
    one_by_one = solve()
    for f in shot.frames:
        np.testing.assert_array_equal(side_by_side[f], one_by_one[f])


def test_views_with_the_main_views_texels_share_its_shading_bases(shot, monkeypatch):
    """A view whose texels are the main view's takes the main view's shading bases (made once a level); the
    answers are bit for bit those of every view making its own."""
    from primitex.solve import views as views_module

    made = []
    real = views_module.ViewsLevelSolver.__init__

    def spy(self, *args, **kwargs):
        real(self, *args, **kwargs)
        made.append(self)

    monkeypatch.setattr(views_module.ViewsLevelSolver, "__init__", spy)
    shared = track(main_tracker(shot, extra_views=[left_view(shot)]), shot)
    assert made and all(solver._same_texels == [False, True] for solver in made)
    solved = [solver for solver in made if solver.parts[0]._bases is not None]
    assert solved and all(solver.parts[1]._bases is solver.parts[0]._bases for solver in solved)
    def each_its_own(self, *args, **kwargs):
        spy(self, *args, **kwargs)
        self._same_texels = [False] * len(self.parts)

    monkeypatch.setattr(views_module.ViewsLevelSolver, "__init__", each_its_own)
    own = track(main_tracker(shot, extra_views=[left_view(shot)]), shot)
    for f in shot.frames:
        np.testing.assert_array_equal(shared[f], own[f])
