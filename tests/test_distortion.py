"""Lens distortion (DESIGN.md "Camera lens distortion"): the camera JSON contract, the model against the
design's formulas written out here, the projector through a distorted camera against plates warped by a
separate code path (synth/lens.py: the model inverted on the CPU, scipy's map_coordinates), the analytic
Jacobians against finite differences, and distorted synthetic plates against the UVs they show."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

from primitex.camera import Camera, CameraError, CameraFile, Distortion, camera_from_dict, camera_to_dict, look_at
from primitex.gl.projector import Projector, ProjectorSettings
from primitex.synth import lens as lens_warp
from raycast import bilinear, reference_validity, texel_surface_points
from scenes import assert_projection_jacobian_matches_differences, nosed_cylinder

LENS = {"model": "opencv", "k1": -0.2, "k2": 0.05, "p1": 0.001, "p2": -0.0015, "k3": 0.0}
BASE = {"resolution": [640, 480], "focal_length_mm": 35.0, "filmback_mm": [36.0, 27.0],
        "world_from_camera": look_at(np.array([0.1, 0.02, 0.3]), np.zeros(3)).tolist(),
        "principal_point_offset_px": [3.0, -2.0]}


def design_projection(cam_dict: dict, points: np.ndarray) -> np.ndarray:
    """DESIGN.md's formulas, written out independently of camera.py: pixels of world points."""
    w, h = cam_dict["resolution"]
    f, (fbw, fbh) = cam_dict["focal_length_mm"], cam_dict["filmback_mm"]
    fx, fy = f / fbw * w, f / fbh * h
    cx, cy = w / 2 + cam_dict["principal_point_offset_px"][0], h / 2 + cam_dict["principal_point_offset_px"][1]
    m = np.linalg.inv(np.array(cam_dict["world_from_camera"]))
    pc = points @ m[:3, :3].T + m[:3, 3]
    x, y = pc[:, 0] / -pc[:, 2], -pc[:, 1] / -pc[:, 2]
    d = cam_dict.get("distortion", {})
    k1, k2, k3, p1, p2 = (d.get(k, 0.0) for k in ("k1", "k2", "k3", "p1", "p2"))
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([fx * xd + cx, fy * yd + cy], axis=1)


# ---- the camera JSON --------------------------------------------------------------------------------------
@pytest.mark.parametrize(("doc", "key"), [
    ({**BASE, "pixel_aspect": 2.0}, "pixel_aspect"),
    ({**BASE, "distortion": {**LENS, "k4": 0.01}}, "k4"),
    ({**BASE, "frames": {"1001": {"focal_lenght_mm": 50.0}}}, "focal_lenght_mm"),
    ({**BASE, "frames": {"1001": {"distortion": {"model": "opencv", "s1": 0.1}}}}, "s1"),
])
def test_unknown_keys_are_errors_naming_the_key(doc, key):
    with pytest.raises(CameraError, match=f"unknown key '{key}'"):
        CameraFile.from_dict(doc)


@pytest.mark.parametrize(("lens", "message"), [
    ({"model": "fisheye", "k1": 0.1}, "distortion model 'fisheye' is not supported"),
    ({"model": "opencv", "k1": "0.1"}, "distortion 'k1' must be a finite number"),
    ({"model": "opencv", "k2": True}, "distortion 'k2' must be a finite number"),
    ([0.1, 0, 0, 0, 0], "'distortion' must be an object"),
    ({"model": "opencv", "k1": -0.6}, "turns back inside the frame"),
])
def test_bad_distortions_are_named(lens, message):
    with pytest.raises(CameraError, match=message):
        camera_from_dict({**BASE, "distortion": lens})


def test_distortion_round_trips_and_per_frame_overrides_keep_it(tmp_path):
    moved = look_at(np.array([0.0, 0.0, 0.35]), np.zeros(3)).tolist()
    other = {"model": "opencv", "k1": -0.1}
    doc = {**BASE, "distortion": LENS, "frames": {"1002": {"world_from_camera": moved}, "1003": {"distortion": other}}}
    path = tmp_path / "cam.json"
    path.write_text(json.dumps(doc))
    cf = CameraFile.load(path)
    want = Distortion(-0.2, 0.05, 0.001, -0.0015, 0.0)
    assert cf.camera().distortion == want
    assert cf.camera(1002).distortion == want  # overriding the pose keeps the base's lens
    np.testing.assert_allclose(cf.camera(1002).position, [0, 0, 0.35])
    assert cf.camera(1003).distortion == Distortion(k1=-0.1)
    cf.save(tmp_path / "again.json")
    again = CameraFile.load(tmp_path / "again.json")
    assert again.to_dict() == json.loads((tmp_path / "again.json").read_text())
    assert again.camera(1002).distortion == want and again.camera(1003).distortion == Distortion(k1=-0.1)
    d = camera_to_dict(cf.camera(), (36.0, 27.0))
    assert d["distortion"] == {"model": "opencv", "k1": -0.2, "k2": 0.05, "p1": 0.001, "p2": -0.0015, "k3": 0.0}
    back = camera_from_dict(d)
    pts = np.random.default_rng(1).normal(scale=0.04, size=(50, 3))
    np.testing.assert_allclose(back.project(pts)[0], cf.camera().project(pts)[0], atol=1e-9)
    # a camera without the key has none, and says so in its JSON
    assert camera_from_dict(BASE).distortion is None and "distortion" not in camera_to_dict(camera_from_dict(BASE))


def test_camera_corrections_keep_the_lens():
    """The key refinement's corrected cameras (solve/keys.py) and a scaled camera keep the distortion."""
    from primitex.solve.keys import CameraCorrection

    cf = CameraFile.from_dict({**BASE, "distortion": LENS})
    fix = CameraCorrection(np.array([0.01, -0.02, 0.005, 0.003, 0.0, -0.002, 0.02]))
    assert fix.apply(cf.camera()).distortion == cf.camera().distortion
    assert fix.apply_file(cf).camera().distortion == cf.camera().distortion
    assert cf.camera().scaled(1.1).distortion == cf.camera().distortion


def test_projection_is_the_design_formula():
    pts = np.random.default_rng(2).normal(scale=0.05, size=(200, 3))
    doc = {**BASE, "distortion": LENS}
    cam = camera_from_dict(doc)
    np.testing.assert_allclose(cam.project(pts)[0], design_projection(doc, pts), atol=1e-9)
    # all-zero coefficients are the pinhole camera
    zero = camera_from_dict({**BASE, "distortion": {"model": "opencv"}})
    np.testing.assert_allclose(zero.project(pts)[0], camera_from_dict(BASE).project(pts)[0], atol=1e-12)
    # barrel: off-centre points come closer to the principal point
    barrel = camera_from_dict({**BASE, "distortion": {"k1": -0.2}})
    a, b = barrel.project(pts)[0], camera_from_dict(BASE).project(pts)[0]
    c = np.array([barrel.cx, barrel.cy])
    assert np.all(np.linalg.norm(a - c, axis=1) <= np.linalg.norm(b - c, axis=1) + 1e-9)


def test_undistort_inverts_the_model_and_the_jacobian_is_the_derivative():
    cam = camera_from_dict({**BASE, "distortion": LENS})
    rng = np.random.default_rng(3)
    px = rng.uniform([0, 0], [cam.width, cam.height], size=(500, 2))
    und = cam.undistort_pixels(px)
    x, y = (und[:, 0] - cam.cx) / cam.fx, (und[:, 1] - cam.cy) / cam.fy
    xd, yd = cam.distortion.apply(x, y)
    np.testing.assert_allclose(np.stack([cam.cx + cam.fx * xd, cam.cy + cam.fy * yd], 1), px, atol=1e-7)
    pts = rng.normal(scale=0.05, size=(40, 3))
    assert_projection_jacobian_matches_differences(cam, pts, rtol=1e-5)


def test_points_beyond_the_fold_land_outside_the_frame():
    cam = camera_from_dict({**BASE, "distortion": {"k1": -0.2}})
    assert cam.distortion.fold_r2 == pytest.approx(1 / 0.6)
    r = np.linspace(0.0, 4.0, 400)  # normalised radius, well beyond the fold at 1.29
    xd, _ = cam.distortion.apply(r, np.zeros_like(r))
    assert np.all(np.diff(xd) > 0)
    assert cam.cx + cam.fx * xd[-1] > cam.width


# ---- the projector ------------------------------------------------------------------------------------------
def ray_pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A plate as a function of the ray (pinhole normalised coordinates): detail of about 25 pixels here."""
    return np.stack([0.5 + 0.3 * np.sin(40 * x) * np.cos(31 * y), 0.5 + 0.3 * np.cos(27 * x + 35 * y),
                     0.4 + 0.2 * np.sin(23 * x - 29 * y)], -1).astype(np.float32)


def pinhole_image(cam: Camera) -> np.ndarray:
    """ray_pattern seen through the pinhole camera `cam`, sampled at its pixel centres."""
    xx, yy = np.meshgrid((np.arange(cam.width) + 0.5 - cam.cx) / cam.fx,
                         (np.arange(cam.height) + 0.5 - cam.cy) / cam.fy)
    return ray_pattern(xx, yy)


@pytest.fixture(scope="module")
def lens_scene(gl_ctx):
    rig = nosed_cylinder()
    distorted = camera_from_dict({**BASE, "distortion": LENS})
    pinhole = camera_from_dict(BASE)
    source = lens_warp.source_camera(distorted, 3)
    plate = lens_warp.warp_to_distorted(pinhole_image(source), distorted, source, 3)
    proj = Projector(rig, gl_ctx, ProjectorSettings(plate_format="f32", edge_guard=0.0, shadow_pass="raster"))
    yield rig, distorted, pinhole, plate, proj
    proj.release()


def test_a_distorted_plate_through_the_distorted_camera_gives_the_undistorted_texture(lens_scene):
    rig, distorted, pinhole, plate, proj = lens_scene
    size = 256
    proj.set_plate(plate, distorted)
    got = proj.texture(rig.defaults(), size).copy()
    proj.set_plate(pinhole_image(pinhole), pinhole)
    want = proj.texture(rig.defaults(), size).copy()
    proj.set_plate(plate, pinhole)  # the distorted plate read as if it were not
    ignored = proj.texture(rig.defaults(), size).copy()
    both = (got[:, :, 3] > 0.5) & (want[:, :, 3] > 0.5) & (ignored[:, :, 3] > 0.5)
    assert both.sum() > 20000
    err = np.abs(got[both][:, :3] - want[both][:, :3])
    wrong = np.abs(ignored[both][:, :3] - want[both][:, :3])
    assert err.mean() < 0.01 and np.percentile(err, 99) < 0.05, (err.mean(), np.percentile(err, 99))
    assert wrong.mean() > 5 * err.mean()  # the lens matters here: ignoring it is far off


@pytest.mark.parametrize("shadow_pass", ["raster", "compute"])
def test_validity_through_a_distorted_camera_is_ray_casting(lens_scene, gl_ctx, shadow_pass):
    rig, distorted, _, plate, _ = lens_scene
    size = 256  # texels finer than the plate's pixels: the texels' mip footprint barely filters the plate
    proj = Projector(rig, gl_ctx, ProjectorSettings(plate_format="f32", edge_guard=0.0, shadow_pass=shadow_pass))
    try:
        proj.set_plate(plate, distorted)
        tex = proj.texture(rig.defaults(), size)
        tri, pts, _ = texel_surface_points(rig.uvs, rig.faces, rig.vertices, size)
        want, px, _ = reference_validity(distorted, rig.vertices, rig.faces, tri, pts)
        got = tex[:, :, 3] > 0.5
        covered = tri >= 0
        assert want.sum() > 8000 and (covered & ~want).sum() > 4000
        mismatch = (got != want) & covered
        assert mismatch.sum() <= 0.01 * covered.sum()
        w = want.astype(np.uint8)
        # disagreements only within four texels (two at 128^2, as test_projector) of a class change
        edge = ndimage.maximum_filter(w, size=9) != ndimage.minimum_filter(w, size=9)
        assert not (mismatch & ~edge).any()
        # and each valid texel holds the plate at its distorted pixel
        both = want & got
        err = np.abs(tex[both][:, :3] - bilinear(plate.astype(np.float64), px[both]))
        assert np.percentile(err, 99) < 0.01 and err.mean() < 2e-3, (err.mean(), np.percentile(err, 99))
    finally:
        proj.release()


def test_plate_gradients_through_the_lens_are_the_plate_s_derivative(lens_scene):
    """Both analytic Jacobians (the UV pass's and the texel list's) against finite differences of the plate
    sampled at the distorted projection of a moved point."""
    rig, distorted, _, plate, proj = lens_scene
    proj.set_plate(plate, distorted)
    proj.update(rig.defaults())
    size = 128
    step = np.array([1e-4, -5e-5, 2e-5])
    ref = plate.astype(np.float64)
    jt = proj.render(size, jacobian=True)
    _, pts, _ = texel_surface_points(rig.uvs, rig.faces, rig.vertices, size)
    valid = jt.rgba[:, :, 3] > 0.5
    p = pts[valid]
    d_plate = bilinear(ref, distorted.project(p + step)[0]) - bilinear(ref, distorted.project(p)[0])
    pred = jt.grad[valid] @ step
    assert np.abs(pred - d_plate).mean() < 0.1 * np.abs(d_plate).mean()
    texels = proj.texel_set(size)
    try:
        s = proj.sample(texels, gradient=True).copy()
        ok = s[:, 3] > 0.5
        q = np.einsum("nc,ncd->nd", texels.bary.astype(np.float64), rig.vertices[rig.faces[texels.tri]])[ok]
        px, depth = distorted.project(q)
        np.testing.assert_allclose(s[ok, 13:15], px, atol=0.02)
        np.testing.assert_allclose(s[ok, 15], depth, rtol=1e-5)
        d_plate = bilinear(ref, distorted.project(q + step)[0]) - bilinear(ref, px)
        pred = s[ok, 4:13].reshape(-1, 3, 3) @ step
        assert np.abs(pred - d_plate).mean() < 0.1 * np.abs(d_plate).mean()
        # the pixel Jacobian inside the gradient is the lens's: without it the prediction is worse
        flat = camera_from_dict(BASE).projection_jacobian(q)
        full = distorted.projection_jacobian(q)
        assert np.abs((full - flat) @ step).max() > 0.02  # the lens changes d(pixel)/dX noticeably here
    finally:
        texels.release()


def test_the_analytic_pixel_jacobian_on_the_gpu_is_the_lens_s(lens_scene):
    """On a plate that is a linear ramp in x (red) and in y (green), dI/dX is the ramp's slope times
    d(pixel)/dX: the shaders' Jacobian through the lens must be camera.projection_jacobian's (itself checked
    against finite differences above), far closer than the pinhole Jacobian is."""
    rig, distorted, _, _, proj = lens_scene
    w, h = distorted.resolution
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    ramp = np.stack([xx / w, yy / h, np.full_like(xx, 0.5)], -1).astype(np.float32)
    proj.set_plate(ramp, distorted)
    proj.update(rig.defaults())
    size = 256
    texels = proj.texel_set(size)
    try:
        s = proj.sample(texels, gradient=True).copy()
    finally:
        texels.release()
    q = np.einsum("nc,ncd->nd", texels.bary.astype(np.float64), rig.vertices[rig.faces[texels.tri]])
    ok = (s[:, 3] > 0.5) & np.all(np.abs(s[:, 13:15] - [w / 2, h / 2]) < [w / 2 - 8, h / 2 - 8], axis=1)
    assert ok.sum() > 5000
    jac = distorted.projection_jacobian(q[ok])
    got = np.stack([s[ok, 4:7] * w, s[ok, 7:10] * h], axis=1)  # dI_r/dX * w = d(px.x)/dX, likewise y
    scale = np.abs(jac).max()
    assert np.abs(got - jac).max() < 2e-3 * scale, np.abs(got - jac).max() / scale
    pinhole = camera_from_dict(BASE).projection_jacobian(q[ok])
    assert np.abs(pinhole - jac).max() > 10 * np.abs(got - jac).max()
    # the UV pass's jacobian mode likewise
    jt = proj.render(size, jacobian=True)
    tri, pts, _ = texel_surface_points(rig.uvs, rig.faces, rig.vertices, size)
    px, _ = distorted.project(pts.reshape(-1, 3))
    inner = np.all(np.abs(px - [w / 2, h / 2]) < [w / 2 - 8, h / 2 - 8], axis=1).reshape(tri.shape)
    same = (jt.rgba[:, :, 3] > 0.5) & inner & (np.rint(jt.raster[:, :, 0]) == tri)
    jac = distorted.projection_jacobian(pts[same])
    got = np.stack([jt.grad[same][:, 0] * w, jt.grad[same][:, 1] * h], axis=1)
    assert same.sum() > 5000 and np.abs(got - jac).max() < 5e-3 * scale, np.abs(got - jac).max() / scale


# ---- distorted synthetic plates ------------------------------------------------------------------------------
def test_a_distorted_render_shows_each_texel_at_its_distorted_pixel(gl_ctx):
    """pyrender's plate through the lens (synth/lens.py), of a UV ramp, unlit: the projector through the same
    lens reads back each texel's own UV; through the pinhole camera it does not."""
    from primitex.synth import PlateRenderer, make_head

    head = make_head(n_expressions=4, resolution=64)
    w, h = 480, 360
    cam = Camera(w, h, 0.9 * w, 0.9 * w, w / 2 + 4, h / 2 - 3, look_at(np.array([0.05, 0.03, 0.32]),
                 np.array([0.0, 0.0, 0.05])), Distortion(-0.2, 0.02, 0.0008, -0.0006))
    n = 256
    ramp = np.zeros((n, n, 3), np.float32)
    ramp[..., 0] = (np.arange(n) + 0.5)[None, :] / n
    ramp[..., 1] = (np.arange(n) + 0.5)[:, None] / n
    r = PlateRenderer(head, ramp, (w, h), supersample=2)
    try:
        plate, coverage = r.render(head.defaults(), cam, flat=True, return_mask=True)
    finally:
        r.close()
    assert plate.shape == (h, w, 3) and coverage.max() == pytest.approx(1.0, abs=1e-6)
    size = 128
    proj = Projector(head, gl_ctx, ProjectorSettings(plate_format="f32"))
    try:
        proj.set_plate(plate, cam)
        got = proj.texture(head.defaults(), size).copy()
        proj.set_plate(plate, Camera(w, h, cam.fx, cam.fy, cam.cx, cam.cy, cam.world_from_camera))
        ignored = proj.texture(head.defaults(), size).copy()
    finally:
        proj.release()
    vv, uu = np.meshgrid((np.arange(size) + 0.5) / size, (np.arange(size) + 0.5) / size, indexing="ij")
    inner = ndimage.binary_erosion(got[:, :, 3] > 0.5, iterations=3) & (ignored[:, :, 3] > 0.5)
    assert inner.sum() > 2000
    err = np.hypot(got[inner][:, 0] - uu[inner], got[inner][:, 1] - vv[inner]) * n  # in ramp texels
    wrong = np.hypot(ignored[inner][:, 0] - uu[inner], ignored[inner][:, 1] - vv[inner]) * n
    assert np.median(err) < 0.6 and np.percentile(err, 90) < 1.5, (np.median(err), np.percentile(err, 90))
    assert np.median(wrong) > 3 * np.median(err)
