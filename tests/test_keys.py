"""Key check (misalignment_px, ok) and --refine-keys: real GL (llvmpipe), synthetic shots with ground truth."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from primitex.camera import Camera, CameraFile
from primitex.cli import main

LEVELS = "256,512"
SIZE = (640, 360)


@pytest.fixture(scope="module")
def still_shot(gl_ctx, tmp_path_factory):
    """A rig without head controls, no head motion, the camera file 3% / 5 mm / 0.5 deg off (6 frames; the true
    key lands 7.5 px off through it)."""
    from primitex.synth.head import make_head
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("keys_still"), rig=make_head(rigid=False), n_frames=6, resolution=SIZE,
                     rigid_motion=False, focal_error=0.03, position_error_m=0.005, rotation_error_deg=0.5, seed=0,
                     albedo_size=512, noise_sigma=0.005)


@pytest.fixture(scope="module")
def posed_shot(gl_ctx, tmp_path_factory):
    """The head with its head controls, the same camera error: its key_camera is posed through the camera file."""
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("keys_posed"), n_frames=1, resolution=SIZE, rigid_motion=True,
                     focal_error=0.03, position_error_m=0.005, rotation_error_deg=0.5, seed=2, albedo_size=512,
                     noise_sigma=0.005)


def _aligner(rig):
    from primitex.gl.projector import Projector
    from primitex.solve.keys import KeyAligner

    return KeyAligner(rig, Projector(rig))


def _plate(shot, frame):
    from primitex.plates import read_image

    return read_image(shot.plates[frame])[..., :3]


def _offset(rig, theta, cam: Camera, true_cam: Camera, true_theta=None) -> float:
    a, _ = cam.project(rig.deform(theta))
    b, _ = true_cam.project(rig.deform(theta if true_theta is None else true_theta))
    return float(np.linalg.norm(a - b, axis=1).mean())


def test_a_key_posed_through_the_camera_is_ok(posed_shot):
    s, f = posed_shot, posed_shot.first_frame
    assert s.key_camera is not None
    cam = s.camera.camera(f)
    truth = _offset(s.rig, s.key_camera, cam, s.camera_true.camera(f), s.truth[f])
    assert truth <= 1.0
    kc = _aligner(s.rig).check(f, s.key_camera, cam, _plate(s, f))
    assert kc.ok and kc.misalignment_px < 1.0
    assert kc.to_json() == {"misalignment_px": round(kc.misalignment_px, 3), "ok": True}


@pytest.mark.parametrize("direction", [0.0, 2.0])
def test_a_key_about_20_px_off_is_flagged_with_its_offset(still_shot, direction):
    from primitex.solve.keys import CameraCorrection

    s, f = still_shot, still_shot.first_frame
    true_cam = s.camera_true.camera(f)
    a = np.arctan(20.0 / true_cam.fx)
    cam = CameraCorrection(np.array([-a * np.sin(direction), a * np.cos(direction), 0, 0, 0, 0, 0])).apply(true_cam)
    truth = _offset(s.rig, s.truth[f], cam, true_cam)
    assert 18.0 < truth < 22.0
    kc = _aligner(s.rig).check(f, s.truth[f], cam, _plate(s, f))
    assert not kc.ok
    assert abs(kc.misalignment_px - truth) < 2.0
    assert "px from the face" in kc.warning()


def test_a_plate_without_the_face_cannot_be_checked(still_shot):
    from primitex.solve.keys import KeyCheckError

    s, f = still_shot, still_shot.first_frame
    flat = np.full((SIZE[1], SIZE[0], 3), 0.2, dtype=np.float32)
    with pytest.raises(KeyCheckError, match="key 1001"):
        _aligner(s.rig).check(f, s.truth[f], s.camera_true.camera(f), flat)


@pytest.fixture(scope="module")
def ict_shot(gl_ctx, ict_path, tmp_path_factory):
    """The ICT face (53 targets, a face mask stitched onto a scalp) with head controls, the same camera error."""
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("keys_ict"), rig=ict_path, n_frames=1, resolution=SIZE,
                     rigid_motion=True, focal_error=0.03, position_error_m=0.005, rotation_error_deg=0.5, seed=0,
                     albedo_size=512, noise_sigma=0.005)


def test_on_the_ict_face_a_posed_key_is_ok_and_a_key_20_px_off_is_measured(ict_shot):
    """The ICT face's mask meets its scalp at a seam (a boundary of both parts, no edge on the plate): it once
    carried the fit hundreds of pixels away."""
    from primitex.solve.keys import CameraCorrection

    s, f = ict_shot, ict_shot.first_frame
    assert s.key_camera is not None
    aligner = _aligner(s.rig)
    cam, true_cam = s.camera.camera(f), s.camera_true.camera(f)
    assert _offset(s.rig, s.key_camera, cam, true_cam, s.truth[f]) <= 1.0
    posed = aligner.check(f, s.key_camera, cam, _plate(s, f))
    assert posed.ok and posed.misalignment_px < 1.0
    a = np.arctan(20.0 / true_cam.fx)
    off = CameraCorrection(np.array([0.0, a, 0, 0, 0, 0, 0])).apply(true_cam)
    truth = _offset(s.rig, s.truth[f], off, true_cam)
    kc = aligner.check(f, s.truth[f], off, _plate(s, f))
    assert not kc.ok and abs(kc.misalignment_px - truth) < 0.25 * truth


def _far_camera(shot, px: float):
    """The shot's true camera file turned so that the mesh lands about `px` off: no key near its plate."""
    from primitex.solve.keys import CameraCorrection

    a = np.arctan(px / shot.camera_true.camera(shot.first_frame).fx)
    return CameraCorrection(np.array([0.0, a, 0, 0, 0, 0, 0])).apply_file(shot.camera_true)


def test_a_key_far_off_its_plate_is_not_checked_rather_than_given_a_false_figure(still_shot, tmp_path):
    from primitex.solve.keys import KeyCheckError

    s, f = still_shot, still_shot.first_frame
    cams = _far_camera(s, 80.0)
    with pytest.raises(KeyCheckError, match="could not be checked"):
        _aligner(s.rig).check(f, s.truth[f], cams.camera(f), _plate(s, f))
    camera = tmp_path / "far_camera.json"
    camera.write_text(json.dumps(cams.to_dict(), default=lambda x: np.asarray(x).tolist()))
    out = tmp_path / "result.json"
    rc, _, err = _track(s, out, "--frames", f"{f}-{f + 1}", "--levels", "256", camera=camera)
    assert rc == 0, err
    assert json.loads(out.read_text())["keys"][str(f)] == {"misalignment_px": None, "ok": False}
    assert f"warning: key {f}: not checked" in err and "could not be checked" in err


def _track(shot, out, *extra, camera=None) -> tuple[int, str, str]:
    """`primitex track` on the shot (through `camera`, default the shot's file; a repeated --camera is a view)."""
    key = out.parent / "key.json"
    key.write_text(json.dumps(shot.truth_dict(shot.first_frame)))
    argv = ["track", "--rig", shot.rig_path, "--camera", camera or shot.camera_path, "--plates", shot.plate_pattern,
            "--frames", shot.frame_range, "--key", f"{shot.first_frame}={key}", "--levels", LEVELS, "--no-progress",
            "--out", out, *extra]
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        rc = main([str(a) for a in argv])
    return rc, so.getvalue(), se.getvalue()


def test_track_flags_a_misplaced_key_and_refine_keys_lines_it_up(still_shot, tmp_path):
    from primitex.solve.evaluate import accuracy

    s, f = still_shot, still_shot.first_frame
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    plain, refined = tmp_path / "a" / "result.json", tmp_path / "b" / "result.json"
    rc, _, err = _track(s, plain)
    assert rc == 0
    doc = json.loads(plain.read_text())
    assert "camera" not in doc
    assert doc["keys"][str(f)]["ok"] is False and doc["keys"][str(f)]["misalignment_px"] > 4.0
    assert f"warning: key {f}:" in err

    rc, out, err = _track(s, refined, "--refine-keys")
    assert rc == 0, err
    assert "refined the camera" in out and f"warning: key {f}" not in err
    doc2 = json.loads(refined.read_text())
    cams = CameraFile.from_dict(doc2["camera"])  # the camera JSON format
    assert doc2["keys"][str(f)]["ok"] is True and doc2["keys"][str(f)]["misalignment_px"] < 1.0
    assert _offset(s.rig, s.truth[f], cams.camera(f), s.camera_true.camera(f)) < 0.5

    def score(d, cameras):
        solved = {int(k): s.rig.params_from_dict(v) for k, v in d["frames"].items()}
        return accuracy(s.rig, solved, s.truth, s.camera_true, skip={f}, camera_tracked=cameras)

    before, after = score(doc, s.camera), score(doc2, cams)
    assert after["plate_error_px_mean"] < 0.5 < before["plate_error_px_mean"]
    assert after["control_rmse"] < before["control_rmse"]


def test_refine_keys_is_a_solve_setting_and_a_client_flag():
    from primitex.solve.jobs import settings_from_dict

    assert settings_from_dict({"refine_keys": True}).refine_keys is True
    from primitex_client.cli import build_parser

    args = build_parser().parse_args(["solve", "--name", "n", "--rig", "r.glb", "--camera", "c.json", "--plates",
                                      "p.####.exr", "--frames", "1-2", "--refine-keys"])
    assert args.refine_keys is True


def test_a_worker_reports_the_key_check_and_the_refined_camera_first(still_shot):
    from primitex.solve.jobs import KEY_REPORT, SegmentWorker, ShotSpec
    from primitex.solve.segments import split_shot

    s, f = still_shot, still_shot.first_frame
    spec = ShotSpec.from_dict({"rig": str(s.rig_path), "camera": str(s.camera_path), "plates": s.plate_pattern,
                               "frames": s.frames, "settings": {"levels": [256], "refine_keys": True}})
    seg = split_shot(s.frames[:3], [f])[0]
    seen: list[tuple[int, dict]] = []
    worker = SegmentWorker()
    try:
        worker.solve(spec, seg, {f: s.truth_dict(f)}, on_frame=lambda fr, p, st: seen.append((fr, st)),
                     on_keys=lambda report: seen.append((f, {KEY_REPORT: report})))
    finally:
        worker.close()
    frame, first = seen[0]
    report = first[KEY_REPORT]
    assert frame == f and report["keys"][str(f)]["ok"] is True
    CameraFile.from_dict(report["camera"])
    assert [fr for fr, _ in seen[1:]] == list(seg.frames)


def test_the_service_streams_the_key_check_and_puts_it_in_the_result(still_shot, tmp_path, monkeypatch):
    from primitex.solve.jobs import KEY_REPORT
    from service_helpers import inprocess_client, make_session

    s, f = still_shot, still_shot.first_frame
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[s.root]) as c:
        backend = c.app.state.service.backend
        sid = make_session(c, s, "keys")
        r = c.post(f"/v1/sessions/{sid}/solves", json={"settings": {"refine_keys": True}, "levels": [256]})
        assert r.status_code in (200, 201, 202), r.text
        task, on_frame, _ = backend.tasks[-1]
        assert ("refine_keys", True) in [tuple(x) for x in task.spec["settings"].items()]
        assert set(task.keys) == {str(f)} and task.frames == s.frames  # the solve's frames (refine_frames)
        check = {str(f): {"misalignment_px": 12.5, "ok": False}}
        camera = json.loads(s.camera_path.read_text())
        on_frame(task.id, f, {}, {KEY_REPORT: {"keys": check, "camera": camera, "warnings": ["key 1001: off"]}})
        backend.finish()
        events = [json.loads(x) for x in c.get(f"/v1/sessions/{sid}/events.jsonl").text.splitlines()]
        keys_events = [e for e in events if e["type"] == "keys"]
        assert len(keys_events) == 1 and keys_events[0]["data"]["warnings"] == ["key 1001: off"]
        doc = c.get(f"/v1/sessions/{sid}/result").json()
        assert doc["keys"] == check and doc["camera"] == camera
        assert not any(KEY_REPORT in (st or {}) for st in doc["stats"].values())  # the report is not a frame


def test_refine_frames_refits_the_camera_to_the_keys_and_the_frames_next_to_them(still_shot, tmp_path):
    """--refine-frames 2 on frames 1001-1004 keyed at 1004 (plates go on to 1006): the camera refined from the key,
    the two frames before it tracked through that camera, one correction fitted to the key and those frames
    together; the shot solved through it. A service worker, whose plate sequence goes on past the key, is given
    the solve's frames and comes to the same camera and the same frames."""
    from primitex.solve.evaluate import accuracy
    from primitex.solve.jobs import SegmentWorker, ShotSpec
    from primitex.solve.segments import split_shot

    s = still_shot
    frames = list(range(s.first_frame, s.first_frame + 4))
    k = frames[-1]
    assert max(s.frames) > k
    key = tmp_path / "key.json"
    key.write_text(json.dumps(s.truth_dict(k)))
    out = tmp_path / "result.json"
    argv = ["track", "--rig", s.rig_path, "--camera", s.camera_path, "--plates", s.plate_pattern, "--frames",
            f"{frames[0]}-{k}", "--key", f"{k}={key}", "--levels", "256", "--no-progress", "--refine-frames", "2",
            "--out", out]
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        rc = main([str(a) for a in argv])
    assert rc == 0, se.getvalue()
    assert "refined the camera from the keys and 2 frame(s) next to each" in so.getvalue()
    doc = json.loads(out.read_text())
    cams = CameraFile.from_dict(doc["camera"])
    assert sorted(doc["frames"]) == [str(x) for x in frames]
    assert doc["keys"][str(k)]["ok"] is True
    assert _offset(s.rig, s.truth[k], cams.camera(k), s.camera_true.camera(k)) < 0.5
    solved = {int(f): s.rig.params_from_dict(v) for f, v in doc["frames"].items()}
    acc = accuracy(s.rig, solved, s.truth, s.camera_true, skip={k}, camera_tracked=cams)
    assert acc["plate_error_px_mean"] < 0.5

    spec = ShotSpec.from_dict({"rig": str(s.rig_path), "camera": str(s.camera_path), "plates": s.plate_pattern,
                               "frames": s.frames, "settings": {"levels": [256], "refine_keys": True,
                                                                "refine_frames": 2, "min_texel_px": 0.0}})
    reports: list[dict] = []
    worker = SegmentWorker()
    try:
        done = worker.solve(spec, split_shot(frames, [k])[0], {k: s.truth_dict(k)}, on_keys=reports.append,
                            frames=frames)
    finally:
        worker.close()
    assert reports[0]["camera"] == doc["camera"]
    assert {str(f): p for f, (p, _) in done.items()} == {f: v for f, v in doc["frames"].items() if f != str(k)}


def test_refine_frames_takes_the_frames_after_each_key_or_before_the_last(still_shot):
    from primitex.gl.projector import Projector  # noqa: F401 - the tracker needs GL (gl_ctx via still_shot)
    from primitex.plates import PlateSequence
    from primitex.solve.track import ShotTracker

    s = still_shot
    t = ShotTracker(s.rig, s.camera, PlateSequence(s.plate_pattern, s.frames))
    try:
        f = s.first_frame
        assert t.refine_frames_of([f], 3) == {f: [f + 1, f + 2, f + 3]}
        assert t.refine_frames_of([f, f + 2, f + 5], 3) == {f: [f + 1], f + 2: [f + 3, f + 4], f + 5: [f + 4, f + 3]}
        # the shot's frames, not the plate sequence's: a key at the end of a shorter shot looks back
        assert t.refine_frames_of([f + 3], 2) == {f + 3: [f + 4, f + 5]}
        assert t.refine_frames_of([f + 3], 2, range(f, f + 4)) == {f + 3: [f + 2, f + 1]}
    finally:
        t.release()


@pytest.mark.parametrize("value", [-1, 51, 2.5, True])
def test_a_bad_refine_frames_is_a_clear_error(value, still_shot, tmp_path):
    from primitex.solve.errors import TrackError
    from primitex.solve.jobs import settings_from_dict
    from primitex.solve.settings import SolveSettings

    with pytest.raises(TrackError, match="refine_frames"):
        settings_from_dict({"refine_keys": True, "refine_frames": value})
    with pytest.raises(ValueError, match="refine_frames"):
        SolveSettings(refine_keys=True, refine_frames=value)
    if isinstance(value, int) and not isinstance(value, bool):
        rc, _, err = _track(still_shot, tmp_path / "r.json", "--refine-frames", str(value))
        assert rc == 2 and "--refine-frames" in err and "0 to 50" in err, err


def test_refine_frames_needs_refine_keys_in_the_settings():
    from primitex.solve.errors import TrackError
    from primitex.solve.jobs import settings_from_dict

    with pytest.raises(TrackError, match="refine_frames 2 .*needs refine_keys"):
        settings_from_dict({"refine_frames": 2})
    assert settings_from_dict({"refine_keys": True, "refine_frames": 2}).refine_frames == 2


@pytest.fixture(scope="module")
def two_view_shot(gl_ctx, tmp_path_factory):
    """Two cameras of one still performance (a rig without head controls), each camera file off on its own."""
    from primitex.synth.head import make_head
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("keys_views"), rig=make_head(rigid=False), n_frames=3, resolution=SIZE,
                     rigid_motion=False, focal_error=0.03, position_error_m=0.005, rotation_error_deg=0.5, seed=1,
                     albedo_size=512, noise_sigma=0.005, views=[("main", 0.0), ("left", 35.0)],
                     view_calibration="independent")


def test_refine_keys_refines_every_views_camera_from_its_own_plates(two_view_shot, tmp_path):
    """Two views, both camera files off: `camera` is the main view's refined camera, `view_cameras` the other's;
    each lands the key closer to its own plate than its file did (the key check's misalignment)."""
    s, f = two_view_shot, two_view_shot.first_frame
    left = s.views["left"]
    key = tmp_path / "key.json"
    key.write_text(json.dumps(s.truth_dict(f)))
    out = tmp_path / "result.json"
    argv = ["track", "--rig", s.rig_path, "--camera", s.camera_path, "--plates", s.plate_pattern, "--camera",
            left.camera_path, "--plates", left.plate_pattern, "--frames", f"{f}-{f + 1}", "--key", f"{f}={key}",
            "--levels", "256", "--no-progress", "--refine-keys", "--out", out]
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        rc = main([str(a) for a in argv])
    assert rc == 0, se.getvalue()
    assert "refined the camera of view 'view2'" in so.getvalue()
    doc = json.loads(out.read_text())
    assert set(doc["view_cameras"]) == {"view2"} and sorted(doc["frames"]) == [str(f), str(f + 1)]
    aligner = _aligner(s.rig)
    for given, true, refined_json, pattern_shot in ((s.camera, s.camera_true, doc["camera"], s),
                                                    (left.camera, left.camera_true, doc["view_cameras"]["view2"],
                                                     left)):
        refined = CameraFile.from_dict(refined_json)
        plate = _plate(pattern_shot, f)
        before = aligner.check(f, s.truth[f], given.camera(f), plate).misalignment_px
        after = aligner.check(f, s.truth[f], refined.camera(f), plate).misalignment_px
        assert after < 1.0 < before, (before, after)
        off_before = _offset(s.rig, s.truth[f], given.camera(f), true.camera(f))
        assert _offset(s.rig, s.truth[f], refined.camera(f), true.camera(f)) < min(0.5 * off_before, 1.0)
    assert doc["keys"][str(f)]["ok"] is True


def test_refine_frames_is_a_client_flag_and_the_service_names_a_bad_value(still_shot, tmp_path, monkeypatch):
    from primitex_client.cli import build_parser

    from service_helpers import inprocess_client, make_session

    args = build_parser().parse_args(["solve", "--name", "n", "--rig", "r.glb", "--camera", "c.json", "--plates",
                                      "p.####.exr", "--frames", "1-2", "--refine-frames", "3"])
    assert args.refine_frames == 3
    s = still_shot
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[s.root]) as c:
        sid = make_session(c, s, "frames")
        for bad in ({"refine_keys": True, "refine_frames": 51}, {"refine_frames": 2}):
            r = c.post(f"/v1/sessions/{sid}/solves", json={"settings": bad, "levels": [256]})
            assert r.status_code == 400 and "refine_frames" in r.json()["detail"], r.text
