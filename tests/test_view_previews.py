"""Several views' previews and textures: `primitex track --preview-dir` writes every view's previews (the
overlay of each drawn through its own camera), the API serves them with ?view=, and `primitex project --view`
writes one view's texture."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from cli_helpers import run
from primitex.plates import PlateSequence
from primitex.solve.previews import write_previews
from primitex.solve.settings import SolveSettings
from primitex.solve.track import ShotTracker
from service_helpers import inprocess_client, make_session

LEVELS = (64, 128)


@pytest.fixture(scope="module")
def shot(gl_ctx, tmp_path_factory):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("two_views"), n_frames=3, resolution=(320, 180), albedo_size=256,
                     views=[("main", 0.0), ("view2", 35.0)])


@pytest.fixture(scope="module")
def tracked(shot, tmp_path_factory):
    """The shot tracked through both views with --preview-dir: (previews folder, last frame, its controls)."""
    out = tmp_path_factory.mktemp("tracked")
    v2 = shot.views["view2"]
    rc, _, se = run(["track", "--rig", shot.rig_path, "--camera", shot.camera_path, "--plates", shot.plate_pattern,
                     "--camera", v2.camera_path, "--plates", v2.plate_pattern, "--frames", shot.frame_range,
                     "--key", f"{shot.first_frame}={shot.key_path}", "--levels", ",".join(map(str, LEVELS)),
                     "--preview-dir", out / "previews", "--out", out / "result.json", "--no-progress",
                     "--no-refine-views"])  # the previews through the camera files the checks below draw with
    assert rc == 0, se
    result = json.loads((out / "result.json").read_text())
    last = max(shot.frames)
    theta = np.asarray(shot.rig.params_from_dict(result["frames"][str(last)]), dtype=np.float64)
    return out / "previews", last, theta


def read_png(path: Path) -> np.ndarray:
    """An 8-bit PNG as float 0..1 (H, W, 3)."""
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    try:
        assert inp.format_name() == "png" and inp.spec().format == oiio.UINT8
        return inp.read_image(oiio.UINT8)[:, :, :3].astype(np.float64) / 255
    finally:
        inp.close()


def drawn(overlay: np.ndarray, plate: np.ndarray) -> np.ndarray:
    """The overlay's pixels that differ from the (sRGB-encoded) plate: where the mesh is drawn."""
    srgb = np.where(plate <= 0.0031308, 12.92 * plate, 1.055 * np.clip(plate, 0, 1) ** (1 / 2.4) - 0.055)
    return np.abs(overlay - np.clip(srgb, 0, 1)).max(axis=2) > 0.08


def mesh_box(camera, vertices: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The bounding box (2 px margin) of the mesh projected through `camera`, as a mask of the plate's size."""
    px, _ = camera.project(vertices)
    x0, y0 = np.floor(px.min(0)).astype(int) - 2
    x1, y1 = np.ceil(px.max(0)).astype(int) + 2
    box = np.zeros(shape, bool)
    box[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = True
    return box


def test_track_writes_every_views_previews(tracked):
    folder, last, _ = tracked
    assert sorted(p.name for p in folder.iterdir()) == ["overlay.png", "preview.json", "pyramid.png", "views"]
    assert sorted(p.name for p in (folder / "views").iterdir()) == ["view2"]
    assert sorted(p.name for p in (folder / "views" / "view2").iterdir()) == ["overlay.png", "pyramid.png"]
    assert json.loads((folder / "preview.json").read_text()) == {"frame": last}  # the shot's last frame


def test_each_overlay_draws_the_mesh_where_its_camera_sees_it(tracked, shot):
    folder, last, theta = tracked
    vertices = shot.rig.deform(theta)
    main_img = read_png(folder / "overlay.png")
    view_img = read_png(folder / "views" / "view2" / "overlay.png")
    assert main_img.shape == view_img.shape == (180, 320, 3)
    assert np.abs(main_img - view_img).mean() > 0.02  # another camera's picture, not the main one again
    boxes = {}
    for name, img, pattern, cameras in (
            ("main", main_img, shot.plate_pattern, shot.camera),
            ("view2", view_img, shot.views["view2"].plate_pattern, shot.views["view2"].camera)):
        changed = drawn(img, PlateSequence(pattern).read_rgb(last))
        box = boxes[name] = mesh_box(cameras.camera(last), vertices, changed.shape)
        assert changed[box].mean() > 0.15, f"{name}: the mesh lines are missing"
        assert not changed[~box].any(), f"{name}: lines drawn outside the mesh as its camera sees it"
    # the two cameras see the face in different places: the check above tells the views apart
    assert (boxes["main"] != boxes["view2"]).mean() > 0.05


def test_a_views_previews_are_those_of_its_camera_and_plates_alone(tracked, shot, tmp_path):
    folder, last, theta = tracked
    v2 = shot.views["view2"]
    alone = ShotTracker(shot.rig, v2.camera, PlateSequence(v2.plate_pattern, shot.frames), SolveSettings(levels=LEVELS))
    try:
        paths = write_previews(alone, last, theta, tmp_path)
    finally:
        alone.release()
    assert set(paths) == {"pyramid", "overlay"}
    for kind in ("pyramid", "overlay"):
        a, b = read_png(folder / "views" / "view2" / f"{kind}.png"), read_png(paths[kind])
        assert a.shape == b.shape
        # the same picture: at most a rare 8-bit step where a texel's float value sits on a rounding edge
        assert np.abs(a - b).max() <= 1.5 / 255 and (a != b).mean() < 1e-3, kind


def test_previews_of_views_no_longer_solved_are_removed(tracked, shot, tmp_path):
    folder, last, theta = tracked
    copy = tmp_path / "previews"
    shutil.copytree(folder, copy)
    one = ShotTracker(shot.rig, shot.camera, PlateSequence(shot.plate_pattern, shot.frames),
                      SolveSettings(levels=LEVELS))
    try:
        write_previews(one, last, theta, copy)  # a single-view solve now: view2's previews are stale
    finally:
        one.release()
    assert not (copy / "views" / "view2").exists()
    assert (copy / "overlay.png").is_file() and (copy / "pyramid.png").is_file()


def test_route_serves_a_views_preview_and_404s_an_unknown_view(tracked, shot, tmp_path, monkeypatch):
    folder, last, _ = tracked
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[shot.root]) as c:
        sid = make_session(c, shot, "views")
        url = f"/v1/sessions/{sid}/preview/overlay.png"
        r = c.get(url, params={"view": "view2"})
        assert r.status_code == 404 and "view2" in r.json()["detail"] and "none yet" in r.json()["detail"]
        shutil.copytree(folder, c.app.state.service.store.session_dir(sid) / "previews")
        for kind in ("overlay", "pyramid"):
            r = c.get(f"/v1/sessions/{sid}/preview/{kind}.png", params={"view": "view2"})
            assert r.status_code == 200 and r.headers["content-type"] == "image/png"
            assert r.content == (folder / "views" / "view2" / f"{kind}.png").read_bytes()
            assert r.headers["x-primitex-frame"] == str(last) and r.headers["x-primitex-views"] == "main,view2"
        r = c.get(url)  # no view: the main one, as before
        assert r.status_code == 200 and r.content == (folder / "overlay.png").read_bytes()
        assert r.headers["x-primitex-views"] == "main,view2"
        assert c.get(url, params={"view": "main"}).content == r.content
        assert c.get(url, params={"view": "view2", "frame": last}).status_code == 200
        r = c.get(url, params={"view": "view2", "frame": last - 1})
        assert r.status_code == 404 and "view2" in r.json()["detail"] and str(last - 1) in r.json()["detail"]
        for bad in ("view3", "../views", "views/view2"):
            r = c.get(url, params={"view": bad})
            assert r.status_code == 404, bad
            assert repr(bad) in r.json()["detail"] and "main, view2" in r.json()["detail"], r.text


def read_exr(path: Path) -> np.ndarray:
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    try:
        return inp.read_image(oiio.FLOAT)
    finally:
        inp.close()


def test_project_view_writes_that_views_texture(shot, tmp_path):
    v2 = shot.views["view2"]
    f = shot.first_frame
    both = ["project", "--rig", shot.rig_path, "--params", shot.key_path, "--size", 128,
            "--camera", shot.camera_path, "--plate", shot.plates[f],
            "--camera", v2.camera_path, "--plate", v2.plates[f]]
    rc, so, se = run([*both, "--view", "view2", "--out", tmp_path / "view2.exr"])
    assert rc == 0, se
    assert "view view2" in so
    rc, _, se = run(["project", "--rig", shot.rig_path, "--params", shot.key_path, "--size", 128,
                     "--camera", v2.camera_path, "--plate", v2.plates[f], "--out", tmp_path / "alone.exr"])
    assert rc == 0, se
    rc, _, se = run([*both, "--out", tmp_path / "main.exr"])  # no --view: the main view
    assert rc == 0, se
    view2, alone, main = (read_exr(tmp_path / f"{n}.exr") for n in ("view2", "alone", "main"))
    assert view2.shape == (128, 128, 4)
    np.testing.assert_array_equal(view2, alone)
    assert (view2[:, :, 3] != main[:, :, 3]).mean() > 0.02  # the other camera sees other texels


def test_project_view_errors_name_the_views_there_are(shot, tmp_path):
    v2 = shot.views["view2"]
    f = shot.first_frame
    both = ["project", "--rig", shot.rig_path, "--size", 64, "--out", tmp_path / "t.exr",
            "--camera", shot.camera_path, "--plate", shot.plates[f], "--camera", v2.camera_path]
    rc, _, se = run([*both, "--plate", v2.plates[f], "--view", "left"])
    assert rc == 2 and "--view 'left'" in se and "main, view2" in se
    rc, _, se = run([*both, "--view", "view2"])
    assert rc == 2 and "--camera is given 2 time(s) but --plate 1" in se
    rc, _, se = run(["project", "--rig", shot.rig_path, "--size", 64, "--out", tmp_path / "t.exr",
                     "--camera", shot.camera_path, "--plate", shot.plates[f], "--view", "view2"])
    assert rc == 2 and "--view 'view2'" in se and ": main (" in se
    assert not (tmp_path / "t.exr").exists()


def test_track_preview_dir_must_be_a_folder(shot, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc, _, se = run(["track", "--rig", shot.rig_path, "--camera", shot.camera_path, "--plates", shot.plate_pattern,
                     "--frames", shot.frame_range, "--key", f"{shot.first_frame}={shot.key_path}", "--levels", "64",
                     "--preview-dir", blocker, "--out", tmp_path / "r.json", "--no-progress"])
    assert rc == 2 and "--preview-dir" in se and "is a file" in se
    assert not (tmp_path / "r.json").exists()


def test_the_layout_names_the_main_view_as_the_solver_does():
    from primitex.solve import preview_layout, views

    assert preview_layout.MAIN == views.MAIN


def test_previews_between_frames_leave_a_two_view_solve_unchanged(shot, tmp_path):
    from primitex.solve.views import View

    def two_views() -> ShotTracker:
        v2 = shot.views["view2"]
        return ShotTracker(shot.rig, shot.camera, PlateSequence(shot.plate_pattern, shot.frames),
                           SolveSettings(levels=LEVELS, max_nfev=3, solver="cpu"),
                           extra_views=[View("view2", v2.camera, PlateSequence(v2.plate_pattern, shot.frames))])

    key, frames = shot.frames[0], shot.frames[1:]
    tr = two_views()
    try:
        plain = {f: o.theta for f, o in tr.iter_run(key, shot.truth[key], frames)}
    finally:
        tr.release()
    tr = two_views()
    try:
        with_previews = {}
        for f, o in tr.iter_run(key, shot.truth[key], frames):
            paths = write_previews(tr, f, o.theta, tmp_path)
            assert set(paths) == {"pyramid", "overlay", "view2/pyramid", "view2/overlay"}
            with_previews[f] = o.theta
    finally:
        tr.release()
    for f in frames:
        np.testing.assert_allclose(with_previews[f], plain[f], rtol=0, atol=1e-9)


def test_the_layout_lists_views_with_previews_and_refuses_names_that_are_not_folders(tmp_path):
    from primitex.solve.errors import TrackError
    from primitex.solve.preview_layout import preview_views, view_folder

    assert preview_views(tmp_path / "none") == []
    assert view_folder(tmp_path, "main") == tmp_path
    for name in ("b", "a.1"):
        view_folder(tmp_path, name).mkdir(parents=True)
        (view_folder(tmp_path, name) / "pyramid.png").write_bytes(b"png")
    (tmp_path / "views" / "empty").mkdir()  # a folder without a preview is no view with previews
    assert preview_views(tmp_path) == ["a.1", "b"]  # no main preview yet
    (tmp_path / "overlay.png").write_bytes(b"png")
    assert preview_views(tmp_path) == ["main", "a.1", "b"]
    for bad in ("..", "../x", "a/b", ".hidden", "", "x" * 65):
        with pytest.raises(TrackError, match="cannot name a preview folder"):
            view_folder(tmp_path, bad)


def test_a_failed_preview_is_a_warning_and_the_solve_is_kept(shot, tmp_path):
    v2 = shot.views["view2"]
    previews = tmp_path / "previews"
    previews.mkdir()
    (previews / "views").write_text("a file where view2's folder should go")
    rc, so, se = run(["track", "--rig", shot.rig_path, "--camera", shot.camera_path, "--plates", shot.plate_pattern,
                      "--camera", v2.camera_path, "--plates", v2.plate_pattern, "--frames", shot.frame_range,
                      "--key", f"{shot.first_frame}={shot.key_path}", "--levels", "64",
                      "--preview-dir", previews, "--out", tmp_path / "result.json", "--no-progress"])
    assert rc == 0, se
    assert "warning: --preview-dir: the preview of frame" in se and "solving goes on" in se
    result = json.loads((tmp_path / "result.json").read_text())
    assert sorted(map(int, result["frames"])) == shot.frames
    assert not (previews / "preview.json").exists()  # no frame vouched for: the previews are incomplete
