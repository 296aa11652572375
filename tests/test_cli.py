"""The `primitex` command end to end: project, track (resume, interruption, warnings), bad input, demo.

Real files and real GL on llvmpipe, at small sizes (a 4-frame 320x180 synthetic shot, pyramid 64,128).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import run
from primitex.camera import CameraFile

LEVELS = "64,128"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def shot(gl_ctx, tmp_path_factory):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("cli_shot"), n_frames=4, resolution=(320, 180), albedo_size=256)



def track_argv(shot, out: Path, *extra: str, frames: str | None = None, camera: Path | None = None,
               key: str | None = "default") -> list[str]:
    argv = ["track", "--rig", shot.rig_path, "--camera", camera or shot.camera_path, "--plates", shot.plate_pattern,
            "--frames", frames or shot.frame_range, "--levels", LEVELS, "--out", out]
    if key == "default":
        argv += ["--key", f"{shot.first_frame}={shot.key_path}"]
    elif key is not None:
        argv += ["--key", key]
    return [str(a) for a in (*argv, *extra)]


@pytest.fixture(scope="module")
def tracked(shot, tmp_path_factory):
    """One real `primitex track` run of the whole shot: (result path, rc, stdout, stderr)."""
    out = tmp_path_factory.mktemp("cli_track") / "result.json"
    rc, so, se = run(track_argv(shot, out))
    return out, rc, so, se


def one_line_error(err: str) -> str:
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got: {err!r}"
    return lines[0]


# ---- entry points -------------------------------------------------------------------------------------------
def test_python_m_primitex_help_in_a_subprocess() -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "service"), env.get("PYTHONPATH", "")])
    r = subprocess.run([sys.executable, "-m", "primitex", "--help"], capture_output=True, text=True, env=env,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    for cmd in ("project", "track", "export", "demo"):
        assert cmd in r.stdout


def test_main_help_and_no_command() -> None:
    rc, so, _ = run(["track", "--help"])
    assert rc == 0 and "--key" in so and "--plates" in so
    rc, _, se = run([])
    assert rc == 2 and "COMMAND" in se


# ---- project ------------------------------------------------------------------------------------------------
def test_project_writes_float_rgba_exr_and_pink_preview(shot, tmp_path) -> None:
    import OpenImageIO as oiio

    from primitex.plates import read_image

    tex, prev = tmp_path / "tex.exr", tmp_path / "tex.png"
    rc, so, se = run(["project", "--rig", shot.rig_path, "--camera", shot.camera_path, "--plate",
                      shot.plates[shot.first_frame], "--params", shot.key_path, "--size", 128, "--out", tex,
                      "--preview", prev])
    assert rc == 0, se
    assert "tex.exr" in so
    inp = oiio.ImageInput.open(str(tex))
    spec = inp.spec()
    inp.close()
    assert (spec.width, spec.height, spec.nchannels) == (128, 128, 4)
    assert spec.format == oiio.FLOAT and spec.alpha_channel == 3
    img = read_image(tex)
    alpha = img[:, :, 3]
    assert set(np.unique(alpha)) <= {0.0, 1.0}
    valid = alpha == 1.0
    assert 0.2 < valid.mean() < 0.95  # the face is seen, the back of the head and the uncovered UV space are not
    assert np.all(np.isfinite(img[valid, :3])) and img[valid, :3].max() > 0.01
    p = read_image(prev)
    assert p.shape == (128, 128, 3)
    assert np.allclose(p[~valid], (1.0, 0.0, 1.0))  # invalid texels pink
    pink = np.all(np.isclose(p[valid], (1.0, 0.0, 1.0), atol=0.02), axis=1)
    assert pink.mean() < 0.01


def _layered_copy(shot, folder: Path) -> str:
    """The shot's plates as multi-layer EXRs written by OpenImageIO (diffuse.* = the plate, albedo.* = 1 - it)."""
    import OpenImageIO as oiio

    from primitex.plates import PlateSequence

    plain = PlateSequence(shot.plate_pattern, shot.frames)
    folder.mkdir(parents=True, exist_ok=True)
    for f in shot.frames:
        rgb = plain.read_rgb(f)
        spec = oiio.ImageSpec(rgb.shape[1], rgb.shape[0], 6, "float")
        spec.channelnames = ("albedo.R", "albedo.G", "albedo.B", "diffuse.R", "diffuse.G", "diffuse.B")
        path = str(folder / f"plate.{f:04d}.exr")
        out = oiio.ImageOutput.create(path)
        assert out.open(path, spec)
        assert out.write_image(np.ascontiguousarray(np.concatenate([1 - rgb, rgb], axis=-1))) and out.close()
    return str(folder / "plate.####.exr")


def test_project_and_track_read_the_plate_layer_named(shot, tmp_path) -> None:
    from primitex.plates import read_image

    pattern = _layered_copy(shot, tmp_path / "layered")
    layered = Path(pattern.replace("####", f"{shot.first_frame:04d}"))
    common = ["--rig", shot.rig_path, "--camera", shot.camera_path, "--params", shot.key_path, "--size", 64]
    rc, _, se = run(["project", *common, "--plate", shot.plates[shot.first_frame], "--out", tmp_path / "plain.exr"])
    assert rc == 0, se
    rc, _, se = run(["project", *common, "--plate", layered, "--plate-layer", "diffuse", "--out", tmp_path / "l.exr"])
    assert rc == 0, se
    assert np.array_equal(read_image(tmp_path / "l.exr"), read_image(tmp_path / "plain.exr"))  # the same plate
    rc, _, se = run(["project", *common, "--plate", layered, "--out", tmp_path / "none.exr"])
    line = one_line_error(se)
    assert rc == 2 and "no plain R, G, B" in line and "'albedo', 'diffuse'" in line and "--plate-layer" in line
    rc, _, se = run(track_argv(shot, tmp_path / "r.json")[:5] + ["--plates", pattern]
                    + track_argv(shot, tmp_path / "r.json")[7:] + ["--plate-layer", "specular"])
    line = one_line_error(se)
    assert rc == 2 and "no layer 'specular'" in line and "'albedo', 'diffuse'" in line
    assert not (tmp_path / "r.json").exists()


def test_project_tracks_the_rig_primitives_named(shot, tmp_path) -> None:
    """A rig with an extra primitive (a card between the camera and the face) whose UVs lie over the face's is
    refused; tracking only the skin (--rig-primitives or the rig JSON's 'track') with the card left out projects
    exactly as the rig without it, and with the card drawn for visibility only hides the texels a ray cast says
    it hides."""
    from primitex.plates import read_image
    from primitex.rig import load_rig, rig_json_dict, save_gltf
    from primitex.rig.model import Rig
    from raycast import occluded, texel_surface_points

    head = load_rig(shot.rig_path)
    cam = CameraFile.load(shot.camera_path).camera(shot.first_frame)
    centre = head.vertices.mean(axis=0)
    ahead = centre + 0.3 * (cam.position - centre)  # a card part way to the camera, facing it
    r = cam.world_from_camera[:3, :3]
    n = 5
    s = np.linspace(-1.0, 1.0, n)
    uu, vv = (a.ravel() for a in np.meshgrid(s, s))
    card_v = ahead + 0.02 * (uu[:, None] * r[:, 0] + vv[:, None] * r[:, 1])
    card_uv = np.c_[0.45 + 0.05 * uu, 0.45 + 0.05 * vv]
    a = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    card_f = np.r_[np.c_[a, a + 1, a + n + 1], np.c_[a, a + n + 1, a + n]] + len(head.vertices)
    k = len(head.target_names)
    both = Rig(np.r_[head.vertices, card_v], np.r_[head.uvs, card_uv], np.r_[head.faces, card_f],
               head.target_names, np.concatenate([head.deltas, np.zeros((k, n * n, 3), np.float32)], axis=1),
               head.params, head.pivot, {"skin": np.arange(len(head.faces)),
                                         "card": np.arange(len(card_f)) + len(head.faces)}, head.name)
    save_gltf(both, tmp_path / "both.glb")
    doc = rig_json_dict(head, "both.glb")
    (tmp_path / "both.json").write_text(json.dumps(doc))
    size = 128
    common = ["--camera", shot.camera_path, "--plate", shot.plates[shot.first_frame], "--params", shot.key_path,
              "--size", size]
    rc, _, se = run(["project", "--rig", shot.rig_path, *common, "--out", tmp_path / "plain.exr"])
    assert rc == 0, se
    rc, _, se = run(["project", "--rig", tmp_path / "both.json", *common, "--out", tmp_path / "x.exr"])
    assert rc == 2 and "not one-to-one" in one_line_error(se) and "card" in se
    rc, _, se = run(["project", "--rig", tmp_path / "both.json", "--rig-primitives", "skin", "--rig-untracked", "omit",
                     *common, "--out", tmp_path / "cli.exr"])
    assert rc == 0, se
    (tmp_path / "both.json").write_text(json.dumps({**doc, "track": ["skin"], "untracked": "omit"}))
    rc, _, se = run(["project", "--rig", tmp_path / "both.json", *common, "--out", tmp_path / "json.exr"])
    assert rc == 0, se
    plain = read_image(tmp_path / "plain.exr")
    for name in ("cli.exr", "json.exr"):
        np.testing.assert_allclose(read_image(tmp_path / name), plain, atol=1e-6)

    # the card drawn for visibility only (the default): it hides what a ray cast from the camera says it hides
    rc, _, se = run(["project", "--rig", tmp_path / "both.json", "--rig-untracked", "occlude", *common,
                     "--out", tmp_path / "occ.exr"])
    assert rc == 0, se
    occ = read_image(tmp_path / "occ.exr")
    theta = head.params_from_dict(json.loads(Path(shot.key_path).read_text()))
    moved = both.deform(theta)
    tri, pts, _ = texel_surface_points(head.uvs, head.faces, moved[:len(head.vertices)], size)
    was = plain[:, :, 3] == 1.0
    hidden = np.zeros_like(was)
    hidden[was] = occluded(pts[was], moved, card_f, cam.position)
    now = occ[:, :, 3] == 1.0
    assert hidden.sum() > 50  # the card is in front of a good part of the face
    assert not (now & ~was).any()  # it only ever hides
    # away from the card's outline on the plate (where the projector's edge guard drops texels near a depth
    # step, 1.5 px) the projector and the ray cast agree texel for texel
    corners, _ = cam.project(moved[len(head.vertices) + np.array([0, n - 1, n * n - 1, n * (n - 1)])])
    px, _ = cam.project(pts.reshape(-1, 3))
    dist = np.full(len(px), np.inf)
    for c0, c1 in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        t = np.clip(((px - c0) @ (c1 - c0)) / ((c1 - c0) @ (c1 - c0)), 0.0, 1.0)
        dist = np.minimum(dist, np.linalg.norm(px - (c0 + t[:, None] * (c1 - c0)), axis=1))
    far = was & (dist.reshape(was.shape) > 3.0)
    assert (now[far] == ~hidden[far]).all(), int((now[far] != ~hidden[far]).sum())
    assert (far & hidden).sum() > 0.5 * hidden.sum()
    np.testing.assert_allclose(occ[now], plain[now], atol=1e-6)  # what is still seen is as before


def test_project_frame_picks_the_camera_override(shot, tmp_path) -> None:
    doc = json.loads(Path(shot.camera_path).read_text())
    away = np.array(doc["world_from_camera"])
    away[:3, :3] = away[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # turned round: sees nothing of the head
    doc["frames"] = {"1002": {"world_from_camera": away.tolist()}}
    cam = tmp_path / "camera_moving.json"
    cam.write_text(json.dumps(doc))
    base = ["project", "--rig", shot.rig_path, "--camera", cam, "--plate", shot.plates[1002], "--size", 64,
            "--out", tmp_path / "t.exr"]
    rc, _, se = run(base)  # plate.1002 -> the frame-1002 override
    assert rc == 2
    line = one_line_error(se)
    assert "frame 1002" in line and "sees none" in line
    rc, so, se = run([*base, "--frame", 1001])  # an explicit frame without an override: the base camera
    assert rc == 0, se
    assert "camera frame 1001" in so


# ---- track --------------------------------------------------------------------------------------------------
def test_track_end_to_end_writes_every_frame_with_stats(shot, tracked) -> None:
    out, rc, so, se = tracked
    assert rc == 0, se
    doc = json.loads(out.read_text())
    assert doc["params"] == shot.rig.param_names
    assert sorted(map(int, doc["frames"])) == shot.frames
    assert doc["stats"][str(shot.first_frame)].get("key") is True
    rig = shot.rig
    for f in shot.frames[1:]:
        st = doc["stats"][str(f)]
        assert set(st["cost"]) == {"64", "128"} and set(st["valid_fraction"]) == {"64", "128"}
        assert st["valid_fraction"]["128"] > 0.5
        theta = rig.params_from_dict(doc["frames"][str(f)])
        assert np.all(np.isfinite(theta))
        assert np.all(theta >= rig.lower - 1e-9) and np.all(theta <= rig.upper + 1e-9)
    # the key frame is the key as given
    key = rig.params_from_dict(json.loads(Path(shot.key_path).read_text()))
    assert np.allclose(rig.params_from_dict(doc["frames"][str(shot.first_frame)]), key)
    assert "solved 3 frame(s)" in so
    assert "track" in se and "cost=" in se and "valid=" in se  # the progress bar, on stderr


def test_track_solves_the_levels_named_even_those_the_level_rule_leaves_out(shot, tmp_path) -> None:
    """--levels names the levels to solve, all of them: the level rule (min_texel_px) only prunes the defaults.
    At 320x180, 512² texels span under half a plate pixel, so the rule alone would leave 512 out."""
    from primitex.camera import CameraFile
    from primitex.plates import PlateSequence
    from primitex.solve.settings import SolveSettings
    from primitex.solve.track import ShotTracker

    levels = (64, 128, 512)
    tr = ShotTracker(shot.rig, CameraFile.load(shot.camera_path), PlateSequence(shot.plate_pattern, shot.frames),
                     SolveSettings(levels=levels))
    key = shot.truth[shot.first_frame]
    tr._show(shot.first_frame, key)
    assert tr.levels_for(shot.first_frame, key) == (64, 128)  # what the rule alone keeps
    tr.release()
    out = tmp_path / "result.json"
    argv = track_argv(shot, out, frames=f"{shot.first_frame}-{shot.first_frame + 1}")
    argv[argv.index("--levels") + 1] = ",".join(map(str, levels))
    rc, _, se = run(argv)
    assert rc == 0, se
    stats = json.loads(out.read_text())["stats"][str(shot.first_frame + 1)]
    assert set(stats["cost"]) == {"64", "128", "512"}


def test_track_rerun_keeps_every_frame(shot, tracked, tmp_path) -> None:
    src = tracked[0]
    out = tmp_path / "result.json"
    shutil.copy(src, out)
    rc, so, se = run(track_argv(shot, out, "--no-progress"))
    assert rc == 0, se
    assert "kept 3 frame(s)" in so and "solved 0 frame(s)" in so
    assert json.loads(out.read_text())["frames"] == json.loads(src.read_text())["frames"]


def test_track_resumes_after_the_last_solved_frame(shot, tracked, tmp_path) -> None:
    doc = json.loads(tracked[0].read_text())
    last = str(shot.last_frame)
    del doc["frames"][last], doc["stats"][last]
    out = tmp_path / "result.json"
    out.write_text(json.dumps(doc))
    rc, so, se = run(track_argv(shot, out, "--no-progress"))
    assert rc == 0, se
    assert "kept 2 frame(s)" in so and "solved 1 frame(s)" in so
    new = json.loads(out.read_text())
    for f in map(str, shot.frames[:-1]):
        assert new["frames"][f] == doc["frames"][f]
    assert last in new["frames"] and "cost" in new["stats"][last]


def test_track_replaces_a_result_from_other_keys(shot, tracked, tmp_path) -> None:
    doc = json.loads(tracked[0].read_text())
    doc["frames"][str(shot.first_frame)]["jawOpen"] += 0.1  # as if solved from another key
    out = tmp_path / "result.json"
    out.write_text(json.dumps(doc))
    frames = f"{shot.first_frame}-{shot.first_frame + 1}"
    rc, so, se = run(track_argv(shot, out, "--no-progress", frames=frames))
    assert rc == 0, se
    assert "other keys" in se and "kept 0," in so and "resuming" not in so
    assert sorted(json.loads(out.read_text())["frames"]) == [str(shot.first_frame), str(shot.first_frame + 1)]


@pytest.mark.parametrize(("exc", "status"), [(RuntimeError("boom"), 1), (KeyboardInterrupt(), 130)])
def test_a_failing_frame_keeps_the_frames_already_solved(shot, tmp_path, monkeypatch, exc, status) -> None:
    from primitex.solve.track import ShotTracker

    original = ShotTracker.solve_frame
    fail_at = shot.last_frame

    def solve_frame(self, frame, *args, **kwargs):
        if frame == fail_at:
            raise exc
        return original(self, frame, *args, **kwargs)

    monkeypatch.setattr(ShotTracker, "solve_frame", solve_frame)
    out = tmp_path / "result.json"
    rc, _, se = run(track_argv(shot, out, "--no-progress"))
    assert rc == status
    assert "Traceback" not in se
    if status == 1:
        assert "unexpected error: RuntimeError: boom" in se
    assert "run the same command again to resume" in se
    doc = json.loads(out.read_text())
    assert sorted(map(int, doc["frames"])) == shot.frames[:-1]
    assert all("cost" in doc["stats"][str(f)] for f in shot.frames[1:-1])


def test_a_frame_with_almost_nothing_valid_is_a_warning_not_a_crash(shot, tmp_path) -> None:
    rig = shot.rig
    key = rig.params_from_dict(json.loads(Path(shot.key_path).read_text()))
    doc = json.loads(Path(shot.camera_path).read_text())
    base = CameraFile.from_dict(doc).camera()
    pts = rig.deform(key)
    m0 = np.array(doc["world_from_camera"])
    chosen = None
    for dx in np.linspace(0.05, 1.0, 96):  # slide the camera sideways until the head (almost) leaves the frame
        m = m0.copy()
        m[:3, 3] += m[:3, 0] * dx
        px, d = type(base)(base.width, base.height, base.fx, base.fy, base.cx, base.cy, m).project(pts)
        inside = ((d > 0) & (px[:, 0] > 2) & (px[:, 0] < base.width - 2) & (px[:, 1] > 0) &
                  (px[:, 1] < base.height)).mean()
        if 0 < inside < 0.01:
            chosen = m
            break
    assert chosen is not None
    doc["frames"] = {str(shot.last_frame): {"world_from_camera": chosen.tolist()}}
    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps(doc))
    out = tmp_path / "result.json"
    rc, so, se = run(track_argv(shot, out, "--no-progress", camera=cam))
    assert rc == 0, se
    assert f"warning: frame {shot.last_frame}:" in se
    res = json.loads(out.read_text())
    assert sorted(map(int, res["frames"])) == shot.frames
    assert res["stats"][str(shot.last_frame)]["warnings"]


def test_track_with_a_texture_mask(shot, tmp_path) -> None:
    mask = _write(tmp_path / "mask.json", json.dumps({"default": 1.0, "regions": [
        {"rect": [0.0, 0.0, 1.0, 0.3], "weight": 0.0}, {"group": "skin", "weight": 0.5}]}))
    frames = f"{shot.first_frame}-{shot.first_frame + 1}"
    rc, so, se = run(track_argv(shot, tmp_path / "r.json", "--no-progress", "--mask", mask, frames=frames))
    assert rc == 0, se
    assert len(json.loads((tmp_path / "r.json").read_text())["frames"]) == 2
    nothing = _write(tmp_path / "zero.json", json.dumps({"default": 0.0}))
    rc, _, se = run(track_argv(shot, tmp_path / "z.json", "--no-progress", "--mask", nothing, frames=frames))
    assert rc == 2
    assert "zero.json" in one_line_error(se) and "zero weight" in se


# ---- bad input: one line naming the problem, exit 2, before any solve ----------------------------------------
def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


BAD_TRACK = {
    "unknown control in key": (lambda s, d: {"key": f"1001={_write(d / 'k.json', json.dumps({'notAControl': 0.5}))}"},
                               ["notAControl", "k.json"]),
    "key outside the frame range": (lambda s, d: {"key": f"999={s.key_path}"}, ["999", "outside the frame range"]),
    "no key": (lambda s, d: {"key": None}, ["no key"]),
    "missing plate frames": (lambda s, d: {"frames": "1001-1006"}, ["plate.1005.exr", "plate.1006.exr", "missing"]),
    "--key without =": (lambda s, d: {"key": "1001"}, ["--key", "FRAME=KEY.json"]),
    "--key frame not a number": (lambda s, d: {"key": f"first={s.key_path}"}, ["--key", "'first'"]),
    "key file missing": (lambda s, d: {"key": f"1001={d / 'nope.json'}"}, ["nope.json", "not found"]),
    "key not JSON": (lambda s, d: {"key": f"1001={_write(d / 'bad.json', '{jawOpen: 1')}"}, ["bad.json", "JSON"]),
    "camera not JSON": (lambda s, d: {"camera": _write(d / 'cam.json', '{"resolution": [320, 180')},
                        ["cam.json", "not valid JSON"]),
    "camera missing a field": (lambda s, d: {"camera": _write(d / 'cam.json', json.dumps({"resolution": [320, 180]}))},
                               ["cam.json", "focal_length_mm"]),
    "unknown --lock name": (lambda s, d: {"extra": ["--lock", "jawOpen,noSuchControl"]}, ["--lock", "noSuchControl"]),
    "bad --levels": (lambda s, d: {"extra": ["--levels", "64,100"]}, ["--levels", "power of two"]),
    "empty --levels": (lambda s, d: {"extra": ["--levels", ""]}, ["--levels", "empty"]),
    "key outside a control's range": (
        lambda s, d: {"key": f"1001={_write(d / 'k.json', json.dumps({'jawOpen': 7}))}"},
        ["k.json", "'jawOpen'", "outside its range"]),
    "bad --frames": (lambda s, d: {"frames": "1004-1001"}, ["--frames", "reversed"]),
    "missing rig": (lambda s, d: {"rig": d / "missing.glb"}, ["missing.glb", "does not exist"]),
    "unknown option": (lambda s, d: {"extra": ["--bogus"]}, ["--bogus"]),
    "mask file missing": (lambda s, d: {"extra": ["--mask", d / "nomask.png"]}, ["nomask.png", "not found"]),
    "mask names an unknown group": (
        lambda s, d: {"extra": ["--mask", _write(d / "m.json", json.dumps({"regions": [{"group": "M_Nope"}]}))]},
        ["m.json", "M_Nope"]),
    "bad --jacobian": (lambda s, d: {"extra": ["--jacobian", "magic"]}, ["--jacobian", "magic"]),
    "negative --robust": (lambda s, d: {"extra": ["--robust", "-1"]}, ["--robust", "-1"]),
    "negative --robust-from": (lambda s, d: {"extra": ["--robust-from", "-1"]}, ["--robust-from", "-1"]),
    "bad --shading-light": (lambda s, d: {"extra": ["--shading-light", "sun"]}, ["--shading-light", "sun"]),
}


@pytest.mark.parametrize("case", list(BAD_TRACK))
def test_bad_track_input_is_one_clear_line_and_exit_2(shot, tmp_path, case) -> None:
    make, expected = BAD_TRACK[case]
    opts = make(shot, tmp_path)
    argv = track_argv(shot, tmp_path / "result.json", *opts.get("extra", []), frames=opts.get("frames"),
                      camera=opts.get("camera"), key=opts.get("key", "default"))
    if "rig" in opts:
        argv[argv.index("--rig") + 1] = str(opts["rig"])
    rc, _, se = run(argv)
    assert rc == 2, se
    line = one_line_error(se)
    for text in expected:
        assert text in line, (case, line)
    assert not (tmp_path / "result.json").exists()


def test_missing_required_option_is_an_argparse_error(shot, tmp_path) -> None:
    argv = track_argv(shot, tmp_path / "r.json")
    i = argv.index("--out")
    del argv[i:i + 2]
    rc, _, se = run(argv)
    assert rc == 2 and "--out" in one_line_error(se)


def test_out_holding_something_else_is_refused(shot, tmp_path) -> None:
    out = _write(tmp_path / "notes.json", "my notes")
    rc, _, se = run(track_argv(shot, out))
    assert rc == 2 and "notes.json" in one_line_error(se)
    assert out.read_text() == "my notes"


def test_out_naming_a_folder_is_refused_by_its_name(shot, tmp_path) -> None:
    folder = tmp_path / "results"
    folder.mkdir()
    rc, _, se = run(track_argv(shot, folder))
    line = one_line_error(se)
    assert rc == 2 and f"{folder} is a folder" in line and ".tmp" not in line
    assert list(folder.iterdir()) == []


def test_bad_project_input(shot, tmp_path) -> None:
    base = ["project", "--rig", shot.rig_path, "--camera", shot.camera_path, "--out", tmp_path / "t.exr"]
    rc, _, se = run([*base, "--plate", tmp_path / "plate.1001.exr", "--size", 64])
    assert rc == 2 and "plate.1001.exr" in one_line_error(se)
    rc, _, se = run([*base, "--plate", shot.plates[1001], "--size", 100])
    assert rc == 2 and "--size" in one_line_error(se)
    bad = _write(tmp_path / "p.json", json.dumps({"jawOpen": 0.2, "smileX": 1}))
    rc, _, se = run([*base, "--plate", shot.plates[1001], "--params", bad])
    assert rc == 2 and "smileX" in one_line_error(se)
    bad = _write(tmp_path / "p.json", json.dumps({"jawOpen": 7.0}))
    rc, _, se = run([*base, "--plate", shot.plates[1001], "--size", 64, "--params", bad])
    line = one_line_error(se)
    assert rc == 2 and "'jawOpen'" in line and "outside its range" in line
    assert not (tmp_path / "t.exr").exists()


# ---- demo ---------------------------------------------------------------------------------------------------
def test_demo_quick_prints_the_table_and_writes_its_folder(gl_ctx, tmp_path) -> None:
    out = tmp_path / "demo"
    rc, so, se = run(["demo", "--quick", "--out", out, "--frames", 3, "--size", "320x180", "--levels", LEVELS])
    assert rc == 0, se
    for text in ("control RMSE", "vertex error mean (px", "vertex error p95 (px", "seconds per frame", str(out)):
        assert text in so
    for name in ("result.json", "result.csv", "result.anim", "result.glb", "previews/pyramid_64.png",
                 "previews/pyramid_128.png", "shot/shot.json"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "result.json").read_text())
    assert sorted(map(int, doc["frames"])) == [1001, 1002, 1003]


def test_demo_without_levels_solves_the_levels_its_plate_resolves(gl_ctx, tmp_path) -> None:
    """Without --levels (and --quick) the demo tracks as `primitex track` does by default: the pyramid less the
    levels whose texels span under a plate pixel (at 320x180 the finer ones), and accuracy.json names them."""
    out = tmp_path / "demo"
    rc, so, se = run(["demo", "--out", out, "--frames", 2, "--size", "320x180"])
    assert rc == 0, se
    assert "(the levels the plate resolves)" in so
    doc = json.loads((out / "result.json").read_text())
    solved = sorted({int(size) for st in doc["stats"].values() for size in st.get("cost", {})})
    pyramid = [256, 512, 1024, 2048]
    assert 1 <= len(solved) < len(pyramid) and solved == pyramid[:len(solved)], solved
    assert json.loads((out / "accuracy.json").read_text())["levels"] == solved
    assert (out / "previews" / "pyramid_2048.png").is_file()  # the previews still show the whole pyramid


def test_track_robust_weights(shot, tracked, tmp_path) -> None:
    """--robust C --robust-from 0 solves with robust texel weights at every level: different from the default
    (whose weights start at 512², above this shot's levels), near it on a clean shot, and as accurate."""
    base, rc0, _, _ = tracked
    assert rc0 == 0
    out = tmp_path / "robust.json"
    frames = f"{shot.frames[0]}-{shot.frames[2]}"
    rc, _, se = run(track_argv(shot, out, "--robust", "0.5", "--robust-from", "0", "--no-progress", frames=frames))
    assert rc == 0, se
    rig = shot.rig
    doc, plain = json.loads(out.read_text()), json.loads(base.read_text())
    for f in shot.frames[1:3]:
        a, b = rig.params_from_dict(doc["frames"][str(f)]), rig.params_from_dict(plain["frames"][str(f)])
        assert 0 < np.abs(a - b)[~rig.is_rigid()].max() < 0.15
        assert np.sqrt(np.mean((a - shot.truth[f])[~rig.is_rigid()] ** 2)) < 0.1


def test_track_solver_paths_agree(shot, tracked, tmp_path) -> None:
    """--solver gpu (compute-shader sums) and --solver scipy (MINPACK) solve the same shot alike."""
    base, rc0, _, _ = tracked
    assert rc0 == 0
    results = {}
    for solver in ("gpu", "scipy"):
        out = tmp_path / f"{solver}.json"
        rc, _, se = run(track_argv(shot, out, "--solver", solver, "--no-progress", frames=f"{shot.frames[0]}-"
                                   f"{shot.frames[2]}"))
        assert rc == 0, se
        results[solver] = json.loads(out.read_text())
    rig = shot.rig
    for f in shot.frames[1:3]:
        a = rig.params_from_dict(results["gpu"]["frames"][str(f)])
        b = rig.params_from_dict(results["scipy"]["frames"][str(f)])
        truth = shot.truth[f]
        # both near the truth (a 60-pixel-high face, camera off), and near each other (MINPACK and our LM take
        # different steps)
        assert np.abs(a - b)[~rig.is_rigid()].max() < 0.1
        assert np.sqrt(np.mean((a - truth)[~rig.is_rigid()] ** 2)) < 0.1


def test_track_names_a_plate_with_nan_pixels(shot, tmp_path) -> None:
    """A plate that holds NaN pixels (a broken render) stops the track with one line naming its file."""
    import shutil

    import OpenImageIO as oiio

    plates = tmp_path / "plates"
    shutil.copytree(Path(shot.plate_pattern).parent, plates)
    bad = plates / Path(shot.plate_pattern).name.replace("####", str(shot.frames[2]))
    inp = oiio.ImageInput.open(str(bad))
    pixels = inp.read_image(format="float")
    spec = inp.spec()
    inp.close()
    pixels[10:12, 20, 0] = np.nan
    out = oiio.ImageOutput.create(str(bad))
    out.open(str(bad), spec)
    out.write_image(pixels)
    out.close()
    argv = track_argv(shot, tmp_path / "result.json", "--no-progress")
    argv[argv.index("--plates") + 1] = str(plates / Path(shot.plate_pattern).name)
    rc, _, se = run(argv)
    assert rc == 2
    assert bad.name in se and "2 pixel(s) hold NaN" in se and "Traceback" not in se, se


def test_readme_lists_every_serve_option_and_gitignore_has_the_data_dir() -> None:
    """README's `primitex serve` synopsis names every option the command takes; the default data dir is ignored."""
    from primitex.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")  # noqa: SLF001
    serve = sub.choices["serve"]
    options = {o for a in serve._actions for o in a.option_strings if o.startswith("--") and o != "--help"}  # noqa: SLF001
    readme = (REPO / "README.md").read_text()
    synopsis = readme[readme.index("primitex serve [--host"):]
    synopsis = synopsis[:synopsis.index("```")]
    assert not sorted(o for o in options if o not in synopsis), synopsis
    assert "/primitex-data/" in (REPO / ".gitignore").read_text().splitlines()


def test_track_shading_light_off_solves_without_the_keys_light(shot, tracked, tmp_path) -> None:
    """By default the run's first frame reports the light it fitted to the key (`key_light`); --shading-light off
    fits none, reports none and solves with the normals' polynomials alone: other answers, as accurate."""
    base, rc0, _, _ = tracked
    assert rc0 == 0
    out = tmp_path / "nolight.json"
    frames = f"{shot.frames[0]}-{shot.frames[2]}"
    rc, _, se = run(track_argv(shot, out, "--shading-light", "off", "--no-progress", frames=frames))
    assert rc == 0, se
    rig = shot.rig
    doc, plain = json.loads(out.read_text()), json.loads(base.read_text())
    first = str(shot.frames[1])
    light = plain["stats"][first]["key_light"]
    assert len(light["direction"]) == 3 and light["ratio"] > 0 and 0.2 <= light["r2"] <= 1
    assert "key_light" not in doc["stats"][first]
    for f in shot.frames[1:3]:
        a, b = rig.params_from_dict(doc["frames"][str(f)]), rig.params_from_dict(plain["frames"][str(f)])
        assert np.abs(a - b)[~rig.is_rigid()].max() > 0
        assert np.sqrt(np.mean((a - shot.truth[f])[~rig.is_rigid()] ** 2)) < 0.1
