"""`primitex camera import`: OpenCV calibrations against OpenCV's documented model, USD cameras against Gf's frustum."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cli_helpers import run
from primitex.camera import CameraFile

W, H = 1280, 720
FX, FY, CX, CY = 1100.0, 1090.0, 652.3, 351.8
DIST = [-0.12, 0.031, 0.0012, -0.0021, 0.0045]  # k1 k2 p1 p2 k3, OpenCV's order
RVEC = np.array([0.1, -0.25, 0.05])
TVEC = np.array([0.02, -0.01, 0.6])  # metres: the world origin 0.6 m in front of the camera



def err_line(argv: list) -> str:
    rc, _, se = run(argv)
    assert rc == 2, se
    lines = se.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in se, se
    return lines[0]


def _yaml_matrix(name: str, m: np.ndarray) -> str:
    """An entry as cv2.FileStorage writes it in YAML (a `!!opencv-matrix` with rows, cols, dt, data)."""
    m = np.atleast_2d(m)
    data = ", ".join(f"{x:.16e}" for x in m.reshape(-1))
    return f"{name}: !!opencv-matrix\n   rows: {m.shape[0]}\n   cols: {m.shape[1]}\n   dt: d\n   data: [ {data} ]\n"


def _k() -> np.ndarray:
    return np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1.0]])


def _write_yaml(path: Path, dist: list[float] = DIST, k: np.ndarray | None = None) -> Path:
    path.write_text("%YAML:1.0\n---\ncalibration_time: \"Thu Dec 17 22:40:00 2026\"\nnframes: 12\n"
                    f"image_width: {W}\nimage_height: {H}\nboard_width: 9\nboard_height: 6\nsquare_size: 2.5e-02\n"
                    "flags: 0\n" + _yaml_matrix("camera_matrix", _k() if k is None else k)
                    + _yaml_matrix("distortion_coefficients", np.array(dist).reshape(-1, 1))
                    + "avg_reprojection_error: 2.4e-01\n")
    return path


def _opencv_pixels(points: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, dist: list[float]) -> np.ndarray:
    """cv2.projectPoints' model (OpenCV's documentation): world -> camera, normalise, distort, camera matrix."""
    r = Rotation.from_rotvec(rvec).as_matrix()
    pc = points @ r.T + tvec
    x, y = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([FX * xd + CX, FY * yd + CY], axis=1)


def _design_pixels(doc: dict, points: np.ndarray) -> np.ndarray:
    """DESIGN.md's distortion formula on our camera JSON (camera looking down -Z, pixel corners at integers)."""
    cam = CameraFile.from_dict(doc).camera()
    pc = cam.to_camera(points)
    x, y = pc[:, 0] / -pc[:, 2], -pc[:, 1] / -pc[:, 2]
    d = doc.get("distortion", {"k1": 0, "k2": 0, "p1": 0, "p2": 0, "k3": 0})
    r2 = x * x + y * y
    radial = 1 + d["k1"] * r2 + d["k2"] * r2**2 + d["k3"] * r2**3
    xd = x * radial + 2 * d["p1"] * x * y + d["p2"] * (r2 + 2 * x * x)
    yd = y * radial + d["p1"] * (r2 + 2 * y * y) + 2 * d["p2"] * x * y
    return np.stack([cam.fx * xd + cam.cx, cam.fy * yd + cam.cy], axis=1)


def _points() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.uniform([-0.12, -0.1, -0.08], [0.12, 0.1, 0.08], (200, 3))


def test_opencv_yaml_calibration_with_rvec_tvec(tmp_path) -> None:
    calib = _write_yaml(tmp_path / "calib.yml")
    out = tmp_path / "cam.json"
    rc, so, se = run(["camera", "import", calib, "--rvec", ",".join(map(str, RVEC)), "--tvec",
                      ",".join(map(str, TVEC)), "--out", out])
    assert rc == 0, se
    doc = json.loads(out.read_text())
    assert doc["resolution"] == [W, H] and doc["filmback_mm"][0] == 36.0
    assert doc["distortion"] == {"model": "opencv", **dict(zip(("k1", "k2", "p1", "p2", "k3"), DIST, strict=True))}
    pts = _points()
    # OpenCV's pixel centres are integers, ours half-integers: the same point is half a pixel further on
    assert np.abs(_design_pixels(doc, pts) - (_opencv_pixels(pts, RVEC, TVEC, DIST) + 0.5)).max() < 1e-6
    # our loader projects through the lens too (camera.py's Distortion): the same pixels as OpenCV's model
    projected, depth = CameraFile.from_dict(doc).camera().project(pts)
    assert np.all(depth > 0)
    assert np.abs(projected - (_opencv_pixels(pts, RVEC, TVEC, DIST) + 0.5)).max() < 1e-6


def test_opencv_json_calibration_and_extrinsic_file_in_mm(tmp_path) -> None:
    calib = tmp_path / "calib.json"
    calib.write_text(json.dumps({
        "image_size": [W, H],
        "cameraMatrix": {"type_id": "opencv-matrix", "rows": 3, "cols": 3, "dt": "d", "data": _k().ravel().tolist()},
        "distCoeffs": {"type_id": "opencv-matrix", "rows": 1, "cols": 8, "dt": "d",
                       "data": DIST[:4] + [0.0, 0.0, 0.0, 0.0]}}, indent=4))
    extrinsic = tmp_path / "pose.yml"
    extrinsic.write_text("%YAML:1.0\n---\n" + _yaml_matrix("R", Rotation.from_rotvec(RVEC).as_matrix())
                         + _yaml_matrix("T", (TVEC * 1000).reshape(3, 1)))
    out = tmp_path / "cam.json"
    rc, _, se = run(["camera", "import", calib, "--extrinsic", extrinsic, "--extrinsic-unit", "mm",
                     "--sensor-width-mm", 23.5, "--out", out])
    assert rc == 0, se
    doc = json.loads(out.read_text())
    assert doc["filmback_mm"][0] == 23.5 and doc["distortion"]["k3"] == 0.0
    pts = _points()
    dist4 = DIST[:4] + [0.0]
    assert np.abs(_design_pixels(doc, pts) - (_opencv_pixels(pts, RVEC, TVEC, dist4) + 0.5)).max() < 1e-6


def test_opencv_without_an_extrinsic_and_at_half_resolution(tmp_path) -> None:
    calib = _write_yaml(tmp_path / "c.yaml")
    full, half = tmp_path / "full.json", tmp_path / "half.json"
    assert run(["camera", "import", calib, "--out", full])[0] == 0
    assert run(["camera", "import", calib, "--resolution", "640x360", "--out", half])[0] == 0
    doc = json.loads(half.read_text())
    assert doc["world_from_camera"] == np.eye(4).tolist() and doc["resolution"] == [640, 360]
    pts = _points() - [0, 0, 0.6]  # in front of a camera at the origin looking down -Z
    a, _ = CameraFile.load(full).camera().project(pts)
    b, _ = CameraFile.load(half).camera().project(pts)
    assert np.abs(b - a / 2).max() < 1e-9  # the same image at half the pixels (pixel corners at integers)
    sizeless = tmp_path / "sizeless.yml"
    sizeless.write_text("%YAML:1.0\n---\n" + _yaml_matrix("K", _k()))
    assert "--resolution" in err_line(["camera", "import", sizeless, "--out", tmp_path / "s.json"])
    assert run(["camera", "import", sizeless, "--resolution", "1280x720", "--out", tmp_path / "s.json"])[0] == 0
    assert "distortion" not in json.loads((tmp_path / "s.json").read_text())


def test_bad_opencv_input_is_one_clear_line(tmp_path) -> None:
    out = tmp_path / "cam.json"
    rational = _write_yaml(tmp_path / "rational.yml", dist=DIST + [0.01, 0.0, 0.0])
    assert "k3" in err_line(["camera", "import", rational, "--out", out])
    k = _k()
    k[0, 1] = 2.0
    assert "skew" in err_line(["camera", "import", _write_yaml(tmp_path / "skew.yml", k=k), "--out", out])
    nothing = tmp_path / "nothing.yml"
    nothing.write_text("%YAML:1.0\n---\nimage_width: 10\n")
    assert "camera matrix" in err_line(["camera", "import", nothing, "--out", out])
    broken = tmp_path / "broken.yml"
    broken.write_text("%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n  rows: [3\n")
    assert "broken.yml" in err_line(["camera", "import", broken, "--out", out])
    short = tmp_path / "short.yml"
    short.write_text("%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
                     "   data: [ 1., 0., 2. ]\n")
    assert "3x3" in err_line(["camera", "import", short, "--out", out])
    calib = _write_yaml(tmp_path / "calib.yml")
    assert "--tvec" in err_line(["camera", "import", calib, "--rvec", "0,0,0", "--out", out])
    assert "three numbers" in err_line(["camera", "import", calib, "--rvec", "0,0", "--tvec", "0,0,1", "--out", out])
    xml = tmp_path / "calib.json"
    xml.write_text("<?xml version=\"1.0\"?>\n<opencv_storage>\n</opencv_storage>\n")
    assert "XML" in err_line(["camera", "import", xml, "--out", out])
    assert "cannot tell" in err_line(["camera", "import", tmp_path / "calib.txt", "--out", out])
    assert "not found" in err_line(["camera", "import", tmp_path / "gone.yml", "--out", out])
    assert not out.exists()


# ---- USD ------------------------------------------------------------------------------------------------
def _gf_pixels(gf_camera, points: np.ndarray, w: int, h: int) -> np.ndarray:
    frustum = gf_camera.frustum
    m = np.array(frustum.ComputeViewMatrix()) @ np.array(frustum.ComputeProjectionMatrix())
    clip = np.c_[points, np.ones(len(points))] @ m
    ndc = clip[:, :3] / clip[:, 3:]
    return np.stack([(ndc[:, 0] + 1) / 2 * w, (1 - ndc[:, 1]) / 2 * h], axis=1)


def _dcc_stage(path: Path, times: list[float]) -> Path:
    """A stage as a DCC might write it: centimetres, Z up, the camera under an animated rig of translate/rotate ops."""
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    stage.SetTimeCodesPerSecond(24)
    stage.SetFramesPerSecond(24)
    rig = UsdGeom.Xform.Define(stage, "/World/CamRig")
    t_op, r_op = rig.AddTranslateOp(), rig.AddRotateXYZOp()
    for i, t in enumerate(times):
        t_op.Set(Gf.Vec3d(3.0 + 2 * i, -60.0 + i, 5.0 - i), t)  # in front of the origin along -Y (Z up)
        r_op.Set(Gf.Vec3f(90.0 + 2 * i, 0.0, 5.0 * i), t)  # +90 about X: the camera's -Z looks along +Y
    cam = UsdGeom.Camera.Define(stage, "/World/CamRig/Cam")
    cam.CreateFocalLengthAttr(35.0)  # tenths of a centimetre: 35 mm
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(20.25)
    cam.CreateHorizontalApertureOffsetAttr(0.6)
    cam.CreateVerticalApertureOffsetAttr(-0.3)
    cam.AddScaleOp().Set(Gf.Vec3f(2.0, 2.0, 2.0))  # a uniform scale does not change the view
    stage.GetRootLayer().Save()
    return path


def test_usd_camera_of_another_program_projects_as_gf_does(tmp_path) -> None:
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    times = [1001.0, 1002.0, 1003.0]
    src = _dcc_stage(tmp_path / "shot.usda", times)
    out = tmp_path / "cam.json"
    rc, so, se = run(["camera", "import", src, "--resolution", "1920x1080", "--out", out])
    assert rc == 0, se
    doc = json.loads(out.read_text())
    assert doc["focal_length_mm"] == pytest.approx(35.0) and doc["filmback_mm"] == pytest.approx([36.0, 20.25])
    cams = CameraFile.load(out)
    assert sorted(cams.frames) == [1001, 1002, 1003]
    stage = Usd.Stage.Open(str(src))
    usd_cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/CamRig/Cam"))
    rng = np.random.default_rng(1)
    stage_pts = rng.uniform([-10, -10, -10], [10, 10, 10], (100, 3))  # centimetres, Z up
    world = np.stack([stage_pts[:, 0], stage_pts[:, 2], -stage_pts[:, 1]], axis=1) * 0.01  # metres, Y up
    for t in times:
        theirs = _gf_pixels(usd_cam.GetCamera(t), stage_pts, 1920, 1080)
        ours, depth = cams.camera(int(t)).project(world)
        assert np.all(depth > 0)
        assert np.abs(ours - theirs).max() < 1e-3, t
    assert not np.allclose(cams.camera(1001).world_from_camera, cams.camera(1003).world_from_camera)

    sampled = tmp_path / "sampled.json"  # --frames: any frame, interpolated by USD
    assert run(["camera", "import", src, "--resolution", "1920x1080", "--frames", "1001-1003x2",
                "--out", sampled])[0] == 0
    assert sorted(CameraFile.load(sampled).frames) == [1001, 1003]


def test_bad_usd_camera_input_is_one_clear_line(tmp_path) -> None:
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    out = tmp_path / "cam.json"
    src = _dcc_stage(tmp_path / "shot.usda", [1001.0, 1001.5])
    assert "--resolution" in err_line(["camera", "import", src, "--out", out])
    assert "--frames" in err_line(["camera", "import", src, "--resolution", "640x360", "--out", out])
    assert "OpenCV" in err_line(["camera", "import", src, "--rvec", "0,0,0", "--tvec", "0,0,0", "--out", out])
    assert "no camera at /Nope" in err_line(["camera", "import", src, "--camera-path", "/Nope", "--resolution",
                                             "640x360", "--out", out])
    stage = Usd.Stage.Open(str(src))
    UsdGeom.Camera.Define(stage, "/Other")
    stage.GetRootLayer().Save()
    assert "--camera-path" in err_line(["camera", "import", src, "--resolution", "640x360", "--out", out])
    empty = tmp_path / "empty.usda"
    empty_stage = Usd.Stage.CreateNew(str(empty))
    empty_stage.GetRootLayer().Save()
    assert "no camera" in err_line(["camera", "import", empty, "--resolution", "640x360", "--out", out])
    junk = tmp_path / "junk.usda"
    junk.write_text("#usda 1.0\ndef Camera \"C\" {\n")
    assert "junk.usda" in err_line(["camera", "import", junk, "--resolution", "640x360", "--out", out])
    assert not out.exists()
