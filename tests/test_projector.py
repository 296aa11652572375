"""The Primitex projector against an independent numpy reference (UV lookup + ray casting)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import smooth_plate
from primitex.gl.projector import Projector, ProjectorError, ProjectorSettings, check_size
from raycast import bilinear, expected_validity, texel_surface_points
from scenes import nosed_cylinder, oblique_camera


@pytest.fixture(scope="module")
def scene(gl_ctx):
    rig = nosed_cylinder()
    cam = oblique_camera(35.0)
    plate = smooth_plate(cam.width, cam.height)
    # no guard band here: the reference is plain ray casting (the guard band has its own test)
    proj = Projector(rig, gl_ctx, ProjectorSettings(plate_format="f32", edge_guard=0.0))
    proj.set_plate(plate, cam)
    return rig, cam, plate, proj


def test_validity_matches_ray_casting(scene):
    rig, cam, plate, proj = scene
    size = 128
    tex = proj.texture(rig.defaults(), size)
    tri, pts, _ = texel_surface_points(rig.uvs, rig.faces, rig.vertices, size)
    want, _ = expected_validity(cam, rig.vertices, rig.faces, tri, pts)
    got = tex[:, :, 3] > 0.5
    covered = tri >= 0
    # every class is present: seen, hidden by the nose, facing away
    assert want.sum() > 2000 and (covered & ~want).sum() > 1000
    mismatch = (got != want) & covered
    assert mismatch.sum() <= 0.01 * covered.sum(), f"{mismatch.sum()} of {covered.sum()} texels disagree"
    # disagreements only where the reference itself changes class within two texels (silhouettes)
    from scipy.ndimage import maximum_filter, minimum_filter

    w = want.astype(np.uint8)
    edge = maximum_filter(w, size=5) != minimum_filter(w, size=5)
    assert not (mismatch & ~edge).any()
    assert not got[~covered].any(), "texels no triangle covers must be invalid"


def test_nose_hides_the_cheek_and_back_faces_are_invalid(scene):
    rig, cam, plate, proj = scene
    size = 128
    tex = proj.texture(rig.defaults(), size)
    tri, pts, _ = texel_surface_points(rig.uvs, rig.faces, rig.vertices, size)
    from raycast import occluded

    flat = tri.reshape(-1)
    cyl = (flat >= 0) & (flat < len(rig.faces) - 4)
    p = pts.reshape(-1, 3)
    hidden = np.zeros(len(flat), bool)
    idx = np.flatnonzero(cyl)
    hidden[idx] = occluded(p[idx], rig.vertices, rig.faces, cam.position)
    # texels on the cylinder hidden only by the nose (they face the camera)
    to_cam = cam.position - p
    normal = p.copy()
    normal[:, 1] = 0
    norms = np.maximum(np.linalg.norm(normal, axis=1) * np.linalg.norm(to_cam, axis=1), 1e-12)
    cos_view = np.einsum("nk,nk->n", normal, to_cam) / norms
    facing = cos_view > 0.2
    behind_nose = hidden & facing & cyl
    assert behind_nose.sum() > 50
    alpha = tex[:, :, 3].reshape(-1)
    # away from the nose's silhouette (two texels) every hidden texel is invalid
    from scipy.ndimage import binary_erosion

    interior = binary_erosion(hidden.reshape(tri.shape), iterations=2).reshape(-1)
    assert (behind_nose & interior).sum() > 20
    assert alpha[behind_nose & interior].max() == 0.0
    assert alpha[behind_nose].mean() < 0.15
    away = cyl & ~facing & (np.einsum("nk,nk->n", normal, to_cam) < 0)
    assert away.sum() > 500 and alpha[away].max() == 0.0


def test_texel_colour_is_the_plate_at_its_projected_pixel(scene):
    rig, cam, plate, proj = scene
    size = 256
    tex = proj.texture(rig.defaults(), size)
    tri, pts, _ = texel_surface_points(rig.uvs, rig.faces, rig.vertices, size)
    want, px = expected_validity(cam, rig.vertices, rig.faces, tri, pts)
    both = want & (tex[:, :, 3] > 0.5)
    ref = bilinear(plate.astype(np.float64), px[both])
    err = np.abs(tex[both][:, :3] - ref)
    assert both.sum() > 10000
    assert np.percentile(err, 99) < 2e-3 and err.mean() < 5e-4


def test_deformation_moves_the_texture(scene):
    rig, cam, plate, proj = scene
    a = proj.texture(np.array([0.0]), 128)
    b = proj.texture(np.array([1.0]), 128)
    nose = slice(64, 128)
    assert not np.allclose(a[:, nose], b[:, nose])
    np.testing.assert_allclose(a[:, :64][a[:, :64, 3] > 0][:, :3].mean(0), b[:, :64][b[:, :64, 3] > 0][:, :3].mean(0),
                               atol=0.05)


def test_pyramid_levels_agree(scene):
    rig, cam, plate, proj = scene
    pyr = proj.pyramid(rig.defaults(), sizes=(64, 128, 256))
    assert sorted(pyr) == [64, 128, 256]
    # downsampling the fine level's valid colours approximates the coarse level
    fine, coarse = pyr[256], pyr[64]
    blocks = fine.reshape(64, 4, 64, 4, 4)
    full = blocks[..., 3].min(axis=(1, 3)) > 0.5
    both = full & (coarse[:, :, 3] > 0.5)
    mean = blocks[..., :3].mean(axis=(1, 3))
    assert both.sum() > 300
    assert np.abs(mean[both] - coarse[both][:, :3]).mean() < 0.01


def test_jacobian_outputs_raster_and_gradients(scene):
    rig, cam, plate, proj = scene
    size = 128
    proj.update(rig.defaults())
    jt = proj.render(size, jacobian=True)
    tri, pts, bary = texel_surface_points(rig.uvs, rig.faces, rig.vertices, size)
    covered = tri >= 0
    got_tri = np.where(jt.raster[:, :, 3] > 0, np.rint(jt.raster[:, :, 0]), -1).astype(int)
    agree = (got_tri == tri)[covered].mean()
    assert agree > 0.995
    same = covered & (got_tri == tri)
    np.testing.assert_allclose(jt.raster[same][:, 1:3], bary[same][:, 1:3], atol=2e-3)
    # gradient: dI/dX . dX equals the change of the plate sample when the point moves by dX
    valid = jt.rgba[:, :, 3] > 0.5
    p = pts[valid]
    step = np.array([1e-4, -5e-5, 2e-5])
    px0, _ = cam.project(p)
    px1, _ = cam.project(p + step)
    dI = bilinear(plate.astype(np.float64), px1) - bilinear(plate.astype(np.float64), px0)
    pred = jt.grad[valid] @ step
    assert np.abs(pred - dI).mean() < 0.1 * np.abs(dI).mean() + 1e-6


@pytest.mark.parametrize("bad", [0, 63, 100, 8192, 1.5])
def test_texture_size_must_be_a_power_of_two_in_range(bad):
    with pytest.raises(ProjectorError, match="power of two"):
        check_size(bad)


def test_plate_must_match_camera(scene, gl_ctx):
    rig, cam, plate, _ = scene
    proj = Projector(rig, gl_ctx)
    with pytest.raises(ProjectorError, match="plate is 320x240 but the camera"):
        proj.set_plate(plate[:240, :320], cam)
    with pytest.raises(ProjectorError, match="NaN"):
        bad = plate.copy()
        bad[3, 3, 0] = np.nan
        proj.set_plate(bad, cam)
    with pytest.raises(ProjectorError, match="before render"):
        Projector(rig, gl_ctx).render(64)


@pytest.mark.parametrize(("fmt", "tol"), [("f16", 2e-3), ("srgb8", 0.015)])
def test_compact_plate_formats_stay_close_to_f32(scene, gl_ctx, fmt, tol):
    rig, cam, plate, proj = scene
    ref = proj.texture(rig.defaults(), 128)
    other = Projector(rig, gl_ctx, ProjectorSettings(plate_format=fmt, edge_guard=0.0))
    other.set_plate(plate, cam)
    tex = other.texture(rig.defaults(), 128)
    np.testing.assert_array_equal(tex[:, :, 3], ref[:, :, 3])
    v = ref[:, :, 3] > 0
    assert np.abs(tex[v][:, :3] - ref[v][:, :3]).max() < tol


def test_guard_band_drops_texels_beside_silhouettes_only(scene, gl_ctx):
    rig, cam, plate, proj = scene
    size = 256
    plain = proj.texture(rig.defaults(), size)[:, :, 3] > 0.5
    guarded_proj = Projector(rig, gl_ctx, ProjectorSettings(plate_format="f32", edge_guard=2.0))
    guarded_proj.set_plate(plate, cam)
    guarded = guarded_proj.texture(rig.defaults(), size)[:, :, 3] > 0.5
    assert not (guarded & ~plain).any(), "the guard band only removes texels"
    dropped = plain & ~guarded
    assert dropped.sum() > 50
    # every dropped texel projects within a few pixels of a depth discontinuity of the shadow map
    tri, pts, _ = texel_surface_points(rig.uvs, rig.faces, rig.vertices, size)
    px, _ = cam.project(pts[dropped])
    depth = guarded_proj.shadow_depth()
    from scipy.ndimage import maximum_filter, minimum_filter

    jump = (maximum_filter(depth, size=9) - minimum_filter(depth, size=9)) > 0.01
    ix = np.clip(px.astype(int), 0, [cam.width - 1, cam.height - 1])
    assert jump[ix[:, 1], ix[:, 0]].mean() > 0.98
    # texels far from any discontinuity keep their validity
    tri_all, pts_all, _ = texel_surface_points(rig.uvs, rig.faces, rig.vertices, size)
    pxa, _ = cam.project(pts_all[plain])
    ia = np.clip(pxa.astype(int), 0, [cam.width - 1, cam.height - 1])
    calm = ~jump[ia[:, 1], ia[:, 0]]
    assert guarded[plain][calm].mean() > 0.99


def test_the_mesh_deformed_on_the_gpu_is_the_cpu_deformation(gl_ctx):
    """deform.comp (blendshapes + rigid motion on the GPU) writes the vertices Rig.deform computes, and the
    shadow map it leads to is the same."""
    from primitex.camera import Camera, look_at
    from primitex.gl.projector import Projector
    from primitex.synth.head import make_head

    rig = make_head(n_expressions=8, resolution=48)
    rng = np.random.default_rng(2)
    theta = rig.defaults() + np.where(rig.is_rigid(), 0.0, rng.uniform(0, 0.8, rig.n_params))
    for kind, j in rig.rigid_index().items():
        theta[j] = 6.0 if kind.startswith("rotate") else 0.01
    cam = Camera(320, 240, 300.0, 300.0, 160.0, 120.0, look_at(np.array([0.0, 0.02, 0.45]), np.zeros(3)))
    cpu, gpu = Projector(rig, gl_ctx), Projector(rig, gl_ctx)
    try:
        cpu.set_camera(cam)
        gpu.set_camera(cam)
        cpu.update(theta)
        gpu.update_on_gpu(theta)
        on_gpu = np.frombuffer(gpu._pos.read(), dtype=np.float32).reshape(-1, 3)
        np.testing.assert_allclose(on_gpu, rig.deform(theta), atol=2e-6)
        near, far = gpu._depth_range(cam)
        _, d = cam.project(rig.deform(theta))
        assert near < d.min() and far > d.max()  # the bound holds the mesh
        depth_gpu, depth_cpu = gpu.shadow_depth(), cpu.shadow_depth()
        face = depth_cpu < 1e29
        assert face.sum() > 1000 and np.array_equal(face, depth_gpu < 1e29)
        np.testing.assert_allclose(depth_gpu[face], depth_cpu[face], atol=1e-5)
        np.testing.assert_allclose(gpu.vertices, rig.deform(theta))  # asked for: computed on the CPU
    finally:
        cpu.release()
        gpu.release()


def test_projectors_sharing_a_context_keep_their_own_views(gl_ctx):
    """Programs are shared per context and the projector skips rewriting unchanged view uniforms: interleaved
    samples of two projectors (other cameras, plates, settings, texel sets) are each what a projector alone
    gives, and a new camera on the same projector is taken up."""
    rig = nosed_cylinder()
    cam_a, cam_b = oblique_camera(35.0), oblique_camera(-20.0, dist=0.5)
    plate_a, plate_b = smooth_plate(cam_a.width, cam_a.height), smooth_plate(cam_b.width, cam_b.height)[::-1].copy()

    def fresh(cam, plate, settings, size):
        p = Projector(rig, gl_ctx, settings)
        p.set_plate(plate, cam)
        p.update(rig.defaults())
        out = p.sample(p.texel_set(size), gradient=True).copy()
        p.release()
        return out

    set_a, set_b = ProjectorSettings(plate_format="f32"), ProjectorSettings(plate_format="f32", min_cos=0.3)
    want_a, want_b = fresh(cam_a, plate_a, set_a, 128), fresh(cam_b, plate_b, set_b, 64)
    want_a_as_b = fresh(cam_b, plate_b, set_a, 128)
    a, b = Projector(rig, gl_ctx, set_a), Projector(rig, gl_ctx, set_b)
    try:
        a.set_plate(plate_a, cam_a)
        b.set_plate(plate_b, cam_b)
        a.update(rig.defaults())
        b.update(rig.defaults())
        ta, tb = a.texel_set(128), b.texel_set(64)
        for _ in range(2):
            np.testing.assert_array_equal(a.sample(ta, gradient=True), want_a)
            np.testing.assert_array_equal(b.sample(tb, gradient=True), want_b)
        assert (want_a[:, 3] > 0.5).sum() != (want_a_as_b[:, 3] > 0.5).sum()  # the views differ
        a.set_plate(plate_b, cam_b)
        np.testing.assert_array_equal(a.sample(ta, gradient=True), want_a_as_b)
    finally:
        a.release()
        b.release()


@pytest.mark.parametrize("rig_name", ["nosed cylinder", "procedural head"])
def test_the_compute_shadow_pass_is_the_raster_one(gl_ctx, rig_name):
    """shadow_raster.comp + shadow_resolve.comp (for datacenter GPUs) give the graphics pipeline's shadow map:
    the same covered pixels but for ties on edges, the same depths to the depth buffer's precision, and so
    the same visibility of the texels."""
    from primitex.camera import Camera, look_at
    from primitex.synth.head import make_head

    if rig_name == "nosed cylinder":
        rig, cam, theta = nosed_cylinder(), oblique_camera(35.0), None
    else:
        rig = make_head(n_expressions=6, resolution=64)
        cam = Camera(640, 480, 700.0, 700.0, 320.0, 240.0, look_at(np.array([0.12, 0.03, 0.42]), np.zeros(3)))
        theta = rig.defaults() + np.where(rig.is_rigid(), 0.0, 0.3)
    plate = smooth_plate(cam.width, cam.height)
    out = {}
    for mode in ("raster", "compute"):
        p = Projector(rig, gl_ctx, ProjectorSettings(plate_format="f32", shadow_pass=mode))
        try:
            p.set_plate(plate, cam)
            p.update_on_gpu(rig.defaults() if theta is None else theta)
            assert p.shadow_on_compute == (mode == "compute")
            depth = p.shadow_depth()
            samples = p.sample(p.texel_set(128), gradient=False).copy()
            p._dirty_shadow = True  # a second pass starts from the reset bits
            again = p.shadow_depth()
            out[mode] = depth, samples, again
        finally:
            p.release()
    (d_r, s_r, _), (d_c, s_c, again) = out["raster"], out["compute"]
    face_r, face_c = d_r < 1e29, d_c < 1e29
    assert face_r.sum() > 5000
    assert (face_r != face_c).sum() <= 1e-3 * face_r.sum()
    both = face_r & face_c
    np.testing.assert_allclose(d_c[both], d_r[both], rtol=1e-4)
    np.testing.assert_array_equal(again, d_c)
    valid_r, valid_c = s_r[:, 3] > 0.5, s_c[:, 3] > 0.5
    assert valid_r.sum() > 1000 and (valid_r != valid_c).sum() <= 2e-3 * valid_r.sum()


def test_a_bad_shadow_pass_setting_is_named():
    with pytest.raises(ValueError, match="shadow_pass must be one of auto, raster, compute, got 'fragment'"):
        ProjectorSettings(shadow_pass="fragment")
