"""The Primitex projector on the ICT face rig (a production-style rig nobody here authored), against ray casting.

Skipped when ../shared/assets/ict-face/ict_face.glb is absent. The reference is raycast.py (UV lookup and
Moller-Trumbore occlusion, through test_render_roundtrip.occluded_culled), on every covered texel at 512.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from conftest import smooth_plate
from primitex.camera import Camera
from primitex.gl.projector import Projector, ProjectorSettings
from primitex.rig.model import Rig
from raycast import bilinear, reference_validity, texel_surface_points
from test_render_roundtrip import camera, class_edges

pytestmark = pytest.mark.ict

W, H = 640, 480
SIZE = 512
TARGET = np.array([0.0, -0.02, 0.05])  # the ICT face: about x +-0.09, y -0.165..0.124, looking down +Z


def orbit(yaw_deg: float, pitch_deg: float, dist: float = 0.6) -> Camera:
    """A camera `dist` from the face's centre, `yaw_deg` to its left (+x) and `pitch_deg` above."""
    a, b = np.radians(yaw_deg), np.radians(pitch_deg)
    eye = TARGET + dist * np.array([np.sin(a) * np.cos(b), np.sin(b), np.cos(a) * np.cos(b)])
    return camera(eye, target=TARGET, fx=1.4 * W)


@pytest.fixture(scope="module")
def ict(ict_path) -> Rig:
    from primitex.rig import load_rig

    return load_rig(ict_path)


@pytest.fixture(scope="module")
def raster(ict: Rig) -> tuple[np.ndarray, np.ndarray]:
    """Triangle and barycentrics of every texel centre at SIZE (UVs never move: once for all poses)."""
    tri, _, bary = texel_surface_points(ict.uvs, ict.faces, ict.vertices, SIZE)
    return tri, bary


def _theta(rig: Rig, **values: float) -> np.ndarray:
    return rig.params_from_dict(values)


def _view(rig: Rig, gl_ctx, raster: tuple[np.ndarray, np.ndarray], cam: Camera, theta: np.ndarray
          ) -> dict[str, np.ndarray]:
    """Primitex texture (no guard band) and ray-cast reference of one pose and camera."""
    plate = smooth_plate(W, H)
    proj = Projector(rig, gl_ctx, ProjectorSettings(plate_format="f32", edge_guard=0.0))
    try:
        proj.set_plate(plate, cam)
        tex = proj.texture(theta, SIZE)
        depth = proj.shadow_depth()
    finally:
        proj.release()
    tri, bary = raster
    verts = rig.deform(theta)
    pts = np.einsum("tsk,tskd->tsd", bary, verts[rig.faces[np.maximum(tri, 0)]])
    want, px, cosv = reference_validity(cam, verts, rig.faces, tri, pts)
    return {"tex": tex, "got": tex[:, :, 3] > 0.5, "want": want, "px": px, "cos": cosv, "depth": depth,
            "plate": plate, "covered": tri >= 0}


def _at_silhouette(v: dict[str, np.ndarray], which: np.ndarray) -> np.ndarray:
    """For texels `which`: projecting within 2 px of a depth discontinuity of the shadow map (5 mm), seen at a
    grazing angle (cosine < 0.15), or within 3 texels of a change of the reference class."""
    depth = np.where(v["depth"] > 1e29, 100.0, v["depth"])
    jump = (ndimage.maximum_filter(depth, size=5) - ndimage.minimum_filter(depth, size=5)) > 0.005
    ix = np.clip(v["px"][which].astype(int), 0, [W - 1, H - 1])
    return jump[ix[:, 1], ix[:, 0]] | (v["cos"][which] < 0.15) | class_edges(v["want"], v["covered"], 3)[which]


def test_ict_rig_loads_and_deforms(ict: Rig) -> None:
    assert ict.vertices.shape == (9547, 3) and ict.faces.shape == (18460, 3)
    assert len(ict.params) == 53 and "jawOpen" in ict.param_names
    rest = ict.deform(ict.defaults())
    np.testing.assert_array_equal(rest, ict.vertices)
    opened = ict.deform(_theta(ict, jawOpen=1.0))
    moved = np.linalg.norm(opened - rest, axis=1)
    most = np.argsort(moved)[-200:]
    assert moved.max() > 0.02 and (opened - rest)[most, 1].mean() < -0.015  # the jaw drops (measured 3.2 cm)
    assert rest[most, 1].mean() < -0.03  # ... below the mouth
    assert moved[rest[:, 1] > 0.08].max() < 1e-3  # the forehead stays


@pytest.fixture(scope="module")
def oblique(ict: Rig, gl_ctx, raster) -> dict[str, np.ndarray]:
    return _view(ict, gl_ctx, raster, orbit(35.0, 10.0), _theta(ict, jawOpen=0.3, mouthSmile_L=0.5))


def test_oblique_validity_matches_ray_casting(oblique) -> None:
    v = oblique
    got, want, covered = v["got"], v["want"], v["covered"]
    assert want.sum() > 0.4 * covered.sum() and (covered & ~want).sum() > 0.2 * covered.sum()
    assert not got[~covered].any()
    mismatch = (got != want) & covered
    # measured: 232 of 250,771 covered texels (0.09%)
    assert mismatch.sum() <= 0.002 * covered.sum(), f"{mismatch.sum()} of {covered.sum()} texels disagree"
    assert _at_silhouette(v, mismatch).all(), "disagreements away from silhouettes"


def test_oblique_texel_colours_are_the_plate_at_their_pixels(oblique) -> None:
    v = oblique
    both = v["want"] & v["got"]
    assert both.sum() > 100_000
    ref = bilinear(v["plate"].astype(np.float64), v["px"][both])
    err = np.abs(v["tex"][both][:, :3] - ref)
    assert np.percentile(err, 99) < 2e-3 and err.mean() < 5e-4, (err.mean(), np.percentile(err, 99))


def test_jaw_open_shows_the_inside_of_the_mouth(ict: Rig, gl_ctx, raster) -> None:
    """Seen from the front, opening the jaw uncovers texels inside the mouth (inner lips, mouth interior) and
    hides others; Primitex follows the ray caster both ways."""
    cam = orbit(0.0, 5.0)
    closed = _view(ict, gl_ctx, raster, cam, _theta(ict))
    opened = _view(ict, gl_ctx, raster, cam, _theta(ict, jawOpen=1.0))
    for v in (closed, opened):
        mismatch = (v["got"] != v["want"]) & v["covered"]
        # measured: 631 (closed) and 548 (open) of 250,771 (0.25%), mostly where the lips touch and at grazing
        assert mismatch.sum() <= 0.004 * v["covered"].sum(), mismatch.sum()
        assert _at_silhouette(v, mismatch).all(), "disagreements away from silhouettes"
    tri, bary = raster
    rest = np.einsum("tsk,tskd->tsd", bary, ict.vertices[ict.faces[np.maximum(tri, 0)]])
    mouth = closed["covered"] & (np.abs(rest[..., 0]) < 0.03) & (rest[..., 1] > -0.09) & (rest[..., 1] < -0.02)
    appear = mouth & ~closed["want"] & opened["want"]
    vanish = mouth & closed["want"] & ~opened["want"]
    # measured: 1,833 texels appear (Primitex: 6% valid closed, 98% open), 1,122 vanish (98% -> 1%)
    assert appear.sum() > 1000 and vanish.sum() > 500, (appear.sum(), vanish.sum())
    assert closed["got"][appear].mean() < 0.15 and opened["got"][appear].mean() > 0.9
    assert closed["got"][vanish].mean() > 0.9 and opened["got"][vanish].mean() < 0.1
    # two texels inside that region only the mouth corners, where the lips touch within the shadow map's bias,
    # stay valid when closed (measured: 20 of 723, all at a depth discontinuity)
    inner = ndimage.binary_erosion(appear, iterations=2)
    assert inner.sum() > 300
    assert closed["got"][inner].mean() < 0.05 and opened["got"][inner].mean() > 0.95
    assert _at_silhouette(closed, inner & closed["got"]).all()
