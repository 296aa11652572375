"""A session's named views (several cameras): the API's checks, 409 while a solve runs, the solve's spec and its
resume, and the service's answers equal to `primitex track`'s on the same two views."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import assert_same_frames, shot_track_argv, track_result
from service_helpers import Server, inprocess_client, make_session, solve_result

LEVELS = [64, 128]


@pytest.fixture(scope="module")
def shot(tmp_path_factory, gl_ctx):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("views"), n_frames=3, resolution=(320, 180), albedo_size=256,
                     noise_sigma=0.005, light_drift=0.1, seed=3, progress=False, views=[("main", 0.0), ("left", 40.0)])


def _ref_view(c, sid: str, shot, name: str = "left", **extra) -> object:
    left = shot.views["left"]
    return c.put(f"/v1/sessions/{sid}/views/{name}", json={
        "camera_path": str(left.camera_path), "plates": {"pattern": left.plate_pattern, "frames": shot.frame_range},
        **extra})


def test_views_are_added_listed_and_checked(tmp_path, shot, monkeypatch):
    """main is listed (the session's own camera and plates); a view is added by reference or by upload; bad names,
    weights, resolutions and unknown views are 4xx naming the problem; a solve's spec holds every view."""
    left = shot.views["left"]
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[shot.root]) as c:
        service = c.app.state.service
        sid = make_session(c, shot, "two")
        views = c.get(f"/v1/sessions/{sid}/views").json()["views"]
        assert [v["name"] for v in views] == ["main"] and views[0]["weight"] == 1.0
        assert views[0]["plates"]["count"] == len(shot.frames) and views[0]["camera"]["path"] == str(shot.camera_path)

        for bad in ("a.b", "x" * 65, "sp ace"):
            r = c.put(f"/v1/sessions/{sid}/views/{bad}", json={"weight": 1})
            assert r.status_code == 400 and "view name" in r.json()["detail"], r.text
        r = c.put(f"/v1/sessions/{sid}/views/left", json={"weight": 1})
        assert r.status_code == 400 and "no camera" in r.json()["detail"], r.text
        r = _ref_view(c, sid, shot, weight=-1)
        assert r.status_code == 400 and "weight" in r.json()["detail"] and "'left'" in r.json()["detail"], r.text
        r = c.put(f"/v1/sessions/{sid}/views/main", json={"camera_path": str(left.camera_path)})
        assert r.status_code == 400 and "main" in r.json()["detail"], r.text
        r = c.put(f"/v1/sessions/{sid}/views/main", json={"weight": 0})
        assert r.status_code == 400 and "above 0" in r.json()["detail"], r.text
        assert c.get(f"/v1/sessions/{sid}/views/nope").status_code == 404
        r = c.post(f"/v1/sessions/{sid}/views/nope/plates", json={"pattern": left.plate_pattern, "frames": "1001"})
        assert r.status_code == 404 and "nope" in r.json()["detail"], r.text

        # a camera whose resolution is not the plates'
        cam = json.loads(Path(left.camera_path).read_text())
        cam["resolution"] = [160, 90]
        small = shot.root / "small_camera.json"
        small.write_text(json.dumps(cam))
        r = c.put(f"/v1/sessions/{sid}/views/left", json={
            "camera_path": str(small), "plates": {"pattern": left.plate_pattern, "frames": shot.frame_range}})
        assert r.status_code == 400 and "'left'" in r.json()["detail"] and "160x90" in r.json()["detail"], r.text
        assert [v["name"] for v in c.get(f"/v1/sessions/{sid}/views").json()["views"]] == ["main"]  # nothing kept

        assert c.get(f"/v1/sessions/{sid}").json()["views"] == ["main"]
        r = _ref_view(c, sid, shot, weight=0.5)
        assert r.status_code == 200, r.text
        assert c.get(f"/v1/sessions/{sid}").json()["views"] == ["main", "left"]  # the session lists its views
        got = r.json()
        assert got["weight"] == 0.5 and got["plates"]["count"] == len(shot.frames) and got["plates"]["source"] == \
            "reference" and got["camera"]["resolution"] == [320, 180]
        r = c.put(f"/v1/sessions/{sid}/views/left/camera", content=small.read_bytes())  # upload, wrong size
        assert r.status_code == 400 and "160x90" in r.json()["detail"] and "320x180" in r.json()["detail"], r.text
        assert c.put(f"/v1/sessions/{sid}/views/main", json={"weight": 2}).json()["weight"] == 2.0

        # an uploaded view: camera, then plates frame by frame; a frame missing is refused at solve start
        r = c.put(f"/v1/sessions/{sid}/views/up-1/camera", content=Path(left.camera_path).read_bytes())
        assert r.status_code == 200 and r.json()["camera"]["source"] == "upload", r.text
        for f in shot.frames[:-1]:
            r = c.put(f"/v1/sessions/{sid}/views/up-1/plates/{f}", content=left.plates[f].read_bytes())
            assert r.status_code == 200, r.text
        r = c.put(f"/v1/sessions/{sid}/views/up-1/plates/{shot.frames[0]}", content=shot.plates[shot.frames[0]]
                  .read_bytes()[:100])
        assert r.status_code == 400 and "'up-1'" in r.json()["detail"], r.text
        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]})
        assert r.status_code == 400 and "'up-1'" in r.json()["detail"] and f"missing {shot.frames[-1]}" in \
            r.json()["detail"], r.text
        f = shot.frames[-1]
        assert c.put(f"/v1/sessions/{sid}/views/up-1/plates/{f}", content=left.plates[f].read_bytes()).status_code \
            == 200
        assert [v["name"] for v in c.get(f"/v1/sessions/{sid}/views").json()["views"]] == ["main", "left", "up-1"]

        # the solve's spec holds every view in order; views cannot change while it is queued or running
        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]})
        assert r.status_code == 202, r.text
        task = service.backend.tasks[0][0]
        assert task.spec["weight"] == 2.0
        assert [(v["name"], v["weight"]) for v in task.spec["views"]] == [("left", 0.5), ("up-1", 1.0)]
        assert task.spec["views"][0]["camera"] == str(Path(left.camera_path).resolve())
        assert Path(task.spec["views"][1]["plates"]).parent == service.store.session_dir(sid) / "views/up-1/plates"
        for call in (lambda: _ref_view(c, sid, shot, weight=1), lambda: c.delete(f"/v1/sessions/{sid}/views/left"),
                     lambda: c.put(f"/v1/sessions/{sid}/views/up-1/plates/{f}", content=shot.plates[f].read_bytes()),
                     lambda: c.put(f"/v1/sessions/{sid}/views/up-1/mask", params={"ext": "json"},
                                   content=b'{"default": 1.0}')):
            r = call()
            assert r.status_code == 409 and "solve" in r.json()["detail"], r.text
        same = c.put(f"/v1/sessions/{sid}/views/up-1/plates/{f}", content=left.plates[f].read_bytes())
        assert same.status_code == 200, same.text  # the same bytes again: a no-op
        service.backend.finish(0)

        # removed: its uploaded files go, referenced ones stay; main cannot be removed
        assert c.delete(f"/v1/sessions/{sid}/views/up-1").status_code == 204
        assert not (service.store.session_dir(sid) / "views" / "up-1").exists()
        assert c.delete(f"/v1/sessions/{sid}/views/main").status_code == 400
        assert c.delete(f"/v1/sessions/{sid}/views/up-1").status_code == 404


def test_views_frames_must_match_mains(tmp_path, shot, monkeypatch):
    """A view whose plates have other frame numbers than main's is a 400 at solve start naming both."""
    left = shot.views["left"]
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[shot.root]) as c:
        sid = make_session(c, shot, "frames")
        r = c.put(f"/v1/sessions/{sid}/views/left", json={
            "camera_path": str(left.camera_path), "plates": {"pattern": left.plate_pattern,
                                                             "frames": f"{shot.frames[0]}-{shot.frames[1]}"}})
        assert r.status_code == 200, r.text
        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]})
        assert r.status_code == 400 and "'left'" in r.json()["detail"] and "main" in r.json()["detail"], r.text


def test_a_solve_with_views_resumes_after_a_restart(tmp_path, shot, monkeypatch):
    """Everything a solve with views needs is on disk: after a restart its tasks go out with the same views."""
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[shot.root]) as c:
        sid = make_session(c, shot, "resume")
        assert _ref_view(c, sid, shot, weight=0.5).status_code == 200
        assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]}).status_code == 202
        before = c.app.state.service.backend.tasks[0][0]
    monkeypatch.undo()  # a new service (and backend) on the same data folder
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[shot.root]) as c:
        backend = c.app.state.service.backend
        assert len(backend.tasks) == 1, "the interrupted solve is resumed at startup"
        again = backend.tasks[0][0]
        assert again.spec["views"] == before.spec["views"] and again.spec["views"][0]["weight"] == 0.5
        backend.finish(0)
        assert c.get(f"/v1/sessions/{sid}").json()["state"] == "done"


def test_the_service_solves_what_primitex_track_solves_with_two_views(shot, tmp_path: Path) -> None:
    """Two views (main + one uploaded, weighted) through the service equal `primitex track` with the same
    --camera/--plates/--view-weight, bit for bit."""
    left = shot.views["left"]
    out = tmp_path / "track.json"
    by_cli = track_result(shot_track_argv(shot, LEVELS, out, "--camera", left.camera_path, "--plates",
                                          left.plate_pattern, "--view-weight", "1", "--view-weight", "0.7"), out)
    srv = Server(tmp_path / "data", "--workers", "1", "--allow-root", str(shot.root))
    try:
        srv.start()
        with srv.client() as c:
            sid = make_session(c, shot, "two-views")
            r = c.put(f"/v1/sessions/{sid}/views/left/camera", content=Path(left.camera_path).read_bytes())
            assert r.status_code == 200, r.text
            for f in shot.frames:
                r = c.put(f"/v1/sessions/{sid}/views/left/plates/{f}", content=left.plates[f].read_bytes())
                assert r.status_code == 200, r.text
            assert c.put(f"/v1/sessions/{sid}/views/left", json={"weight": 0.7}).status_code == 200
            by_service = solve_result(c, sid, {"levels": LEVELS})
    finally:
        srv.stop()
        shutil.rmtree(tmp_path / "data", ignore_errors=True)
    assert_same_frames(by_service, by_cli)
    names = by_cli["params"]
    # and the second view counts: the one-view answer differs
    one = tmp_path / "one.json"
    solo = track_result(shot_track_argv(shot, LEVELS, one), one)["frames"]
    moved = [f for f in by_cli["frames"] if f != str(shot.first_frame)
             and not np.allclose([solo[f][n] for n in names], [by_cli["frames"][f][n] for n in names], atol=1e-6)]
    assert moved, "the second view changed no frame"


def test_a_views_own_mask_is_primitex_tracks_view_mask(shot, tmp_path: Path) -> None:
    """The session's mask and a view's own mask solve as `primitex track --view-mask A --view-mask B`."""
    left = shot.views["left"]
    masks = {}
    for name, rect in (("main", [0.0, 0.0, 0.5, 1.0]), ("left", [0.5, 0.0, 1.0, 1.0])):
        masks[name] = tmp_path / f"{name}-mask.json"
        masks[name].write_text(json.dumps({"default": 1.0, "regions": [{"rect": rect, "weight": 0.0}]}))
    out = tmp_path / "track.json"
    by_cli = track_result(shot_track_argv(shot, LEVELS, out, "--camera", left.camera_path, "--plates",
                                          left.plate_pattern, "--view-mask", masks["main"], "--view-mask",
                                          masks["left"]), out)
    srv = Server(tmp_path / "data", "--workers", "1", "--allow-root", str(shot.root))
    try:
        srv.start()
        with srv.client() as c:
            sid = make_session(c, shot, "masked-views")
            assert _ref_view(c, sid, shot).status_code == 200
            r = c.put(f"/v1/sessions/{sid}/mask", params={"ext": "json"}, content=masks["main"].read_bytes())
            assert r.status_code == 200, r.text
            r = c.put(f"/v1/sessions/{sid}/views/left/mask", params={"ext": "json"}, content=masks["left"].read_bytes())
            assert r.status_code == 200 and r.json()["mask"] is True, r.text
            by_service = solve_result(c, sid, {"levels": LEVELS})
    finally:
        srv.stop()
        shutil.rmtree(tmp_path / "data", ignore_errors=True)
    assert_same_frames(by_service, by_cli)


@pytest.mark.parametrize(("flag", "settings"), [("--refine-keys", {"refine_keys": True}),
                                               ("--no-refine-views", {"refine_views": False})])
def test_the_service_refines_every_views_camera_as_primitex_track_does(shot, tmp_path: Path, flag: str,
                                                                      settings: dict) -> None:
    """Two views, refined by refine_keys (and by default, refine_views) or not at all (refine_views false): the
    service's frames, `camera` and `view_cameras` (keyed by the session's view name, where `primitex track` names
    its views view2, view3...) equal `primitex track`'s with the same flag."""
    left = shot.views["left"]
    out = tmp_path / "track.json"
    by_cli = track_result(shot_track_argv(shot, LEVELS, out, "--camera", left.camera_path, "--plates",
                                          left.plate_pattern, flag), out)
    if flag == "--no-refine-views":
        assert "camera" not in by_cli and "view_cameras" not in by_cli
    else:
        assert set(by_cli["view_cameras"]) == {"view2"} and by_cli["camera"] != by_cli["view_cameras"]["view2"]
    srv = Server(tmp_path / "data", "--workers", "1", "--allow-root", str(shot.root))
    try:
        srv.start()
        with srv.client() as c:
            sid = make_session(c, shot, "refined-views")
            assert _ref_view(c, sid, shot).status_code == 200
            by_service = solve_result(c, sid, {"levels": LEVELS, "settings": settings})
    finally:
        srv.stop()
        shutil.rmtree(tmp_path / "data", ignore_errors=True)
    assert by_service.get("camera") == by_cli.get("camera")
    expected = {"left": by_cli["view_cameras"]["view2"]} if "view_cameras" in by_cli else None
    assert by_service.get("view_cameras") == expected
    assert_same_frames(by_service, by_cli)
