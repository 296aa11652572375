"""Primitex against pyrender and a numpy ray caster on the procedural head (real GL on llvmpipe).

1. Round trip: the texture of a synthetic plate, rendered again by pyrender (unlit) from the same camera,
   reproduces the plate wherever the face is seen and the texel is valid. The two resamplings (plate ->
   texel, texel -> pixel) blur by about a pixel, so the bound is on that blur, not on zero; misregistration
   is checked separately and much more tightly (a sub-pixel shift fitted to the residual).
2. Each texel's colour is the plate's bilinear value at the pixel its surface point projects to.
3. With the head turned 25 degrees, validity equals ray casting: texels behind the nose, on the far cheek and
   seen through the open mouth are invalid, the seen ones valid; disagreements only at silhouettes.

The ray-casting reference is raycast.py (UV lookup, Moller-Trumbore occlusion); `occluded_culled` only
feeds raycast.occluded the triangles whose image footprint can contain each point (exact for a pinhole
camera, since any occluder of a point lies on the point's own camera ray), so whole textures can be checked.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from conftest import smooth_plate
from primitex.camera import Camera, look_at
from primitex.gl.projector import Projector, ProjectorSettings
from primitex.rig.model import Rig
from raycast import bilinear, occluded_culled, reference_validity, texel_surface_points

W, H = 640, 480
TARGET = np.array([0.0, 0.0, 0.05])


# ---- reference helpers (also used by test_ict_projector.py) -----------------------------------------------
def class_edges(want: np.ndarray, covered: np.ndarray, radius: int = 2) -> np.ndarray:
    """Texels within `radius` texels of a change of the reference class (valid / invalid / uncovered)."""
    cls = np.where(covered, want.astype(np.int8) + 1, 0).astype(np.int8)
    size = 2 * radius + 1
    return ndimage.maximum_filter(cls, size=size) != ndimage.minimum_filter(cls, size=size)


def fill_invalid(tex: np.ndarray) -> np.ndarray:
    """RGB of a Primitex texture with every invalid texel set to its nearest valid texel's colour."""
    valid = tex[:, :, 3] > 0.5
    _, (iy, ix) = ndimage.distance_transform_edt(~valid, return_indices=True)
    return np.ascontiguousarray(tex[:, :, :3][iy, ix])


def camera(eye: np.ndarray, target: np.ndarray = TARGET, fx: float = 1.6 * W, w: int = W, h: int = H) -> Camera:
    """A centred pinhole camera at `eye` looking at `target`."""
    return Camera(w, h, fx, fx, w / 2.0, h / 2.0, look_at(np.asarray(eye, float), np.asarray(target, float)))


def turned(yaw_deg: float, dist: float = 0.6, fx: float = 1.4 * W) -> Camera:
    """The camera on a circle around the face: the head seen turned by `yaw_deg` (positive: from its left, +x)."""
    a = np.radians(yaw_deg)
    return camera(TARGET + dist * np.array([np.sin(a), 0.0, np.cos(a)]), fx=fx)


# ---- fixtures ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def head() -> Rig:
    from primitex.synth import make_head

    return make_head()


@pytest.fixture(scope="module")
def expression(head: Rig) -> np.ndarray:
    theta = head.defaults()
    theta[head.param_names.index("jawOpen")] = 0.5
    theta[head.param_names.index("mouthSmile_L")] = 0.5
    return theta


# ---- 1. round trip through pyrender -----------------------------------------------------------------------
ROUNDTRIP_SIZE = 1024
ALBEDO_SIZE = 256  # a moderate albedo: texels about as large as the plate's pixels on the face


@pytest.fixture(scope="module")
def roundtrip(gl_ctx, head: Rig, expression: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """Plates (unlit and lit), their textures rendered again unlit, the pixels that count, per lighting."""
    from primitex.synth import PlateRenderer, skin_albedo
    from primitex.synth.render import Light

    cam = camera(np.array([0.06, 0.03, 0.55]))
    albedo = skin_albedo(ALBEDO_SIZE, seed=5)
    n = ROUNDTRIP_SIZE
    # a UV ramp tells which texel each pixel sees (linear, so bilinear and mip filtering keep it exact)
    ramp = np.zeros((n, n, 3), np.float32)
    ramp[..., 0] = (np.arange(n) + 0.5)[None, :] / n
    ramp[..., 1] = (np.arange(n) + 0.5)[:, None] / n
    plates: dict[str, np.ndarray] = {}
    r = PlateRenderer(head, albedo, (W, H))
    try:
        plates["unlit"], coverage = r.render(expression, cam, flat=True, return_mask=True)
        plates["lit"] = r.render(expression, cam, light=Light())
    finally:
        r.close()
    r = PlateRenderer(head, ramp, (W, H))
    try:
        uv = r.render(expression, cam, flat=True)
    finally:
        r.close()
    col = np.clip((uv[..., 0] * n).astype(int), 0, n - 1)
    row = np.clip((uv[..., 1] * n).astype(int), 0, n - 1)
    face = ndimage.binary_erosion(coverage == 1.0, iterations=2)  # the face, its silhouette eroded by 2 px

    out: dict[str, dict[str, np.ndarray]] = {}
    proj = Projector(head, gl_ctx, ProjectorSettings(plate_format="f32"))
    try:
        for name, plate in plates.items():
            proj.set_plate(plate, cam)
            tex = proj.texture(expression, n)
            r = PlateRenderer(head, fill_invalid(tex), (W, H))
            try:
                back = r.render(expression, cam, flat=True)
            finally:
                r.close()
            # pixels whose texel and its neighbours (the footprint pyrender filters over) are valid
            valid = ndimage.binary_erosion(tex[:, :, 3] > 0.5, iterations=2)
            counted = face & valid[row, col]
            out[name] = {"plate": plate, "back": back, "counted": counted, "face": face}
    finally:
        proj.release()
    return out


# Measured on llvmpipe (Mesa 22.3, LLVM 15) with the settings above, per channel over the counted pixels:
#   unlit: mean |error| 0.0066, p99 0.035 (plate mean 0.375);  lit: mean 0.0036, p99 0.019 (plate mean 0.22).
# The error is the blur of two bilinear resamplings (it correlates with the plate's Laplacian, ~0.2 px^2);
# the bounds are ~1.5x those figures.
ROUNDTRIP_BOUNDS = {"unlit": (0.010, 0.052), "lit": (0.0055, 0.029)}


@pytest.mark.parametrize("lighting", ["unlit", "lit"])
def test_texture_rendered_again_reproduces_the_plate(roundtrip, lighting: str) -> None:
    d = roundtrip[lighting]
    counted, face = d["counted"], d["face"]
    # the guard band and grazing faces drop a few texels; almost every face pixel counts
    assert face.sum() > 80_000 and counted.sum() > 0.97 * face.sum()
    err = np.abs(d["back"] - d["plate"])[counted]
    mean_bound, p99_bound = ROUNDTRIP_BOUNDS[lighting]
    assert err.mean() < mean_bound, f"mean |error| {err.mean():.5f}"
    assert np.percentile(err, 99) < p99_bound, f"p99 |error| {np.percentile(err, 99):.5f}"


@pytest.mark.parametrize("lighting", ["unlit", "lit"])
def test_round_trip_is_unbiased_and_registered(roundtrip, lighting: str) -> None:
    """No colour bias and no sub-pixel shift: fit residual = grad(plate) . shift.

    Measured: bias 3e-5 of the plate's mean, shift below 5e-4 px; a half-texel or half-pixel convention
    error would show as a shift of 0.1-0.5 px."""
    d = roundtrip[lighting]
    counted = d["counted"]
    residual = (d["back"] - d["plate"]).mean(axis=2)
    lum = d["plate"].mean(axis=2)
    assert abs(residual[counted].mean()) < 5e-4 * float(lum[counted].mean())
    gy, gx = np.gradient(lum)
    a = np.stack([gx[counted], gy[counted]], axis=1)
    shift = np.linalg.lstsq(a, residual[counted], rcond=None)[0]
    assert np.abs(shift).max() < 0.005, f"texture and plate are misregistered by {shift} px"


# ---- 2. a texel's colour is the plate at its projected pixel ------------------------------------------------
def test_texel_colour_is_the_plate_at_its_projected_pixel(gl_ctx, head: Rig, expression: np.ndarray) -> None:
    cam = turned(15.0)
    plate = smooth_plate(W, H)  # low-frequency: mip filtering leaves it (nearly) unchanged
    size = 512
    proj = Projector(head, gl_ctx, ProjectorSettings(plate_format="f32", edge_guard=0.0))
    try:
        proj.set_plate(plate, cam)
        tex = proj.texture(expression, size)
    finally:
        proj.release()
    verts = head.deform(expression)
    tri, pts, _ = texel_surface_points(head.uvs, head.faces, verts, size)
    rng = np.random.default_rng(1)
    pick = rng.choice(np.flatnonzero(tri.reshape(-1) >= 0), 6000, replace=False)
    want, px, _ = reference_validity(cam, verts, head.faces, tri.reshape(-1)[pick], pts.reshape(-1, 3)[pick])
    got = tex.reshape(-1, 4)[pick]
    both = want & (got[:, 3] > 0.5)
    assert both.sum() > 2500
    ref = bilinear(plate.astype(np.float64), px[both])
    err = np.abs(got[both, :3] - ref)
    assert np.percentile(err, 99) < 2e-3 and err.mean() < 5e-4, (err.mean(), np.percentile(err, 99))


# ---- 3. visibility of a turned head against ray casting -----------------------------------------------------
VIS_SIZE = 512


@pytest.fixture(scope="module")
def turned_head(gl_ctx, head: Rig) -> dict[str, np.ndarray]:
    """The head with its mouth open seen turned 25 degrees: Primitex validity and the ray-cast reference."""
    theta = head.defaults()
    theta[head.param_names.index("jawOpen")] = 1.0
    cam = turned(25.0)
    proj = Projector(head, gl_ctx, ProjectorSettings(plate_format="f32", edge_guard=0.0))
    try:
        proj.set_plate(smooth_plate(W, H), cam)
        got = proj.texture(theta, VIS_SIZE)[:, :, 3] > 0.5
    finally:
        proj.release()
    verts = head.deform(theta)
    tri, pts, _ = texel_surface_points(head.uvs, head.faces, verts, VIS_SIZE)
    want, px, cosv = reference_validity(cam, verts, head.faces, tri, pts)
    return {"got": got, "want": want, "tri": tri, "pts": pts, "px": px, "cos": cosv, "verts": verts,
            "cam": cam, "theta": theta}


def test_turned_head_validity_matches_ray_casting(turned_head) -> None:
    got, want, tri = turned_head["got"], turned_head["want"], turned_head["tri"]
    covered = tri >= 0
    assert want.sum() > 0.3 * covered.sum() and (covered & ~want).sum() > 0.2 * covered.sum()
    assert not got[~covered].any(), "texels no triangle covers must be invalid"
    mismatch = (got != want) & covered
    # measured: 55 of 248,205 covered texels (0.02%), all at silhouettes
    assert mismatch.sum() <= 0.0005 * covered.sum(), f"{mismatch.sum()} of {covered.sum()} texels disagree"
    # within 3 texels (1-2 plate pixels here: the shadow map's own quantisation) of a class change
    edges = class_edges(want, covered, radius=3)
    assert not (mismatch & ~edges).any(), f"{(mismatch & ~edges).sum()} disagreements away from silhouettes"


def _interior(mask: np.ndarray, iterations: int = 2) -> np.ndarray:
    return ndimage.binary_erosion(mask, iterations=iterations)


def test_texels_behind_the_nose_are_invalid(turned_head) -> None:
    d = turned_head
    covered = d["tri"] >= 0
    pts = d["pts"]
    # facing the camera, not occluded by anything but the nose region: cheek beside the nose on the far (-x) side
    hidden_facing = covered & ~d["want"] & (d["cos"] > 0.2)
    near_nose = (pts[..., 0] < -0.005) & (pts[..., 0] > -0.045) & (pts[..., 1] > -0.04) & (pts[..., 1] < 0.02)
    behind = hidden_facing & near_nose
    assert behind.sum() > 150, behind.sum()  # measured: 300 texels, 92 of them two texels from the nose's edge
    assert not d["got"][_interior(behind)].any()
    assert d["got"][behind].mean() < 0.15
    # and the same cheek is seen from the front: its texels are valid there (the nose is what hides them)
    seen = d["want"] & near_nose & (d["cos"] > 0.2)
    assert d["got"][_interior(seen)].all()


def test_far_cheek_and_back_faces_are_invalid(turned_head) -> None:
    d = turned_head
    covered = d["tri"] >= 0
    away = covered & (d["cos"] < 0.0)
    far_cheek = away & (d["pts"][..., 0] < -0.06)
    assert far_cheek.sum() > 500
    assert not d["got"][away].any(), "a texel facing away from the camera is never valid"


def _hole_rim(faces: np.ndarray) -> np.ndarray:
    """Vertices on the mesh's open boundary (edges used by one triangle): hole rims and the outer border."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    return np.unique(uniq[count == 1])


def test_texels_seen_through_the_open_mouth_are_invalid(turned_head, head: Rig) -> None:
    """Through the open mouth the camera sees the inner side of the shell (back faces): never valid. The
    lips around the opening are seen and valid."""
    d = turned_head
    cam, verts, px, cosv = d["cam"], d["verts"], d["px"], d["cos"]
    covered = d["tri"] >= 0
    rim = verts[_hole_rim(head.faces)]
    mouth_rim = rim[(np.abs(rim[:, 0]) < 0.04) & (rim[:, 1] < -0.02) & (rim[:, 1] > -0.08) & (rim[:, 2] > 0.06)]
    assert len(mouth_rim) > 10
    rpx, _ = cam.project(mouth_rim)
    lo, hi = rpx.min(axis=0), rpx.max(axis=0)
    in_box = covered & (px[..., 0] > lo[0]) & (px[..., 0] < hi[0]) & (px[..., 1] > lo[1]) & (px[..., 1] < hi[1])
    # the reference: facing away yet not occluded = seen from behind, through the opening
    cand = np.flatnonzero((in_box & (cosv < 0.0)).reshape(-1))
    clear = ~occluded_culled(d["pts"].reshape(-1, 3)[cand], verts, head.faces, cam)
    through = np.zeros(covered.size, dtype=bool)
    through[cand[clear]] = True
    through = through.reshape(covered.shape)
    assert through.sum() > 20, "the open mouth shows the inside of the head"
    assert not d["got"][through].any()
    lips = in_box & d["want"] & (cosv > 0.3)
    assert lips.sum() > 20 and d["got"][_interior(lips, 1)].mean() > 0.95
