"""Camera JSON <-> pinhole model, GL matrices and validation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from primitex.camera import CameraError, CameraFile, camera_from_dict, camera_to_dict, look_at
from scenes import assert_projection_jacobian_matches_differences

BASE = {"resolution": [1920, 1080], "focal_length_mm": 35.0, "filmback_mm": [36.0, 20.25],
        "world_from_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.6], [0, 0, 0, 1]],
        "principal_point_offset_px": [4, -2]}


def test_intrinsics_follow_design_formulas():
    cam = camera_from_dict(BASE)
    assert cam.fx == pytest.approx(35 / 36 * 1920) and cam.fy == pytest.approx(35 / 20.25 * 1080)
    assert (cam.cx, cam.cy) == (964.0, 538.0)
    # a point straight ahead lands on the principal point; +x right, +y up -> smaller row
    px, d = cam.project(np.array([[0.0, 0.0, 0.0], [0.01, 0.02, 0.0]]))
    assert d[0] == pytest.approx(0.6)
    np.testing.assert_allclose(px[0], [964, 538])
    assert px[1, 0] > 964 and px[1, 1] < 538


def test_gl_projection_matches_pinhole_and_jacobian_matches_differences():
    cam = camera_from_dict({**BASE, "world_from_camera": look_at([0.1, 0.05, 0.5], [0, 0, 0]).tolist()})
    pts = np.random.default_rng(0).normal(scale=0.05, size=(20, 3))
    px, _ = cam.project(pts)
    clip = np.c_[cam.to_camera(pts), np.ones(20)] @ cam.gl_projection(0.05, 5.0).T
    ndc = clip[:, :2] / clip[:, 3:]
    np.testing.assert_allclose((ndc + 1) / 2 * [cam.width, cam.height], px, atol=1e-6)
    assert_projection_jacobian_matches_differences(cam, pts, rtol=1e-4)


def test_per_frame_overrides_and_round_trip(tmp_path):
    moved = look_at([0.0, 0.0, 0.7], [0, 0, 0]).tolist()
    path = tmp_path / "cam.json"
    path.write_text(json.dumps({**BASE, "frames": {"1005": {"world_from_camera": moved, "focal_length_mm": 50}}}))
    cf = CameraFile.load(path)
    assert cf.camera(1001).fx == pytest.approx(35 / 36 * 1920)
    assert cf.camera(1005).fx == pytest.approx(50 / 36 * 1920)
    np.testing.assert_allclose(cf.camera(1005).position, [0, 0, 0.7])
    cf.save(tmp_path / "again.json")
    again = CameraFile.load(tmp_path / "again.json")
    np.testing.assert_allclose(again.camera(1005).world_from_camera, cf.camera(1005).world_from_camera)
    d = camera_to_dict(cf.camera(), (36.0, 20.25))
    assert camera_from_dict(d).fx == pytest.approx(cf.camera().fx)


@pytest.mark.parametrize(("change", "message"), [
    ({"resolution": [0, 10]}, "resolution"),
    ({"focal_length_mm": -1}, "focal_length_mm"),
    ({"filmback_mm": [36]}, "filmback_mm"),
    ({"world_from_camera": [[1, 0, 0], [0, 1, 0]]}, "4x4"),
    ({"world_from_camera": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "not a rotation"),
    ({"world_from_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]}, "last row"),
    ({"principal_point_offset_px": "x"}, "principal_point_offset_px"),
])
def test_bad_fields_are_named(change, message):
    with pytest.raises(CameraError, match=message):
        CameraFile.from_dict({**BASE, **change})


def test_missing_field_file_and_json_errors(tmp_path):
    with pytest.raises(CameraError, match="missing field 'filmback_mm'"):
        CameraFile.from_dict({k: v for k, v in BASE.items() if k != "filmback_mm"})
    with pytest.raises(CameraError, match="not found"):
        CameraFile.load(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(CameraError, match="not valid JSON"):
        CameraFile.load(bad)
    with pytest.raises(CameraError, match="frames key 'x'"):
        CameraFile.from_dict({**BASE, "frames": {"x": {}}})


def test_a_camera_that_sees_none_of_the_mesh_is_an_error():
    cam = camera_from_dict(BASE)  # at z = 0.6 looking down -z
    behind = np.array([[0.0, 0.0, 1.0], [0.01, 0.0, 1.2]])
    with pytest.raises(CameraError, match="sees none of the mesh"):
        cam.check_sees(behind)
    assert cam.check_sees(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])) == 0.5
