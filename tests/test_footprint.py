"""The texel footprint on the plate, and the pyramid levels a plate resolves (solve/footprint.py)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import smooth_plate
from primitex.camera import camera_from_dict
from primitex.gl.projector import Projector
from primitex.rig.model import Param, Rig
from primitex.solve.footprint import resolvable_levels, texel_footprint_px
from primitex.solve.level import LevelData
from scenes import nosed_cylinder, oblique_camera


def _quad(side: float, depth: float) -> Rig:
    h = side / 2
    v = np.array([[-h, -h, -depth], [h, -h, -depth], [h, h, -depth], [-h, h, -depth]], float)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    return Rig(v, uv, np.array([[0, 1, 2], [0, 2, 3]]), [], np.zeros((0, 4, 3)), [Param("p")])


def test_a_texel_of_a_flat_square_spans_focal_times_side_over_depth():
    rig = _quad(0.2, 2.0)
    tri = np.array([0, 1, 1, 0])
    px = texel_footprint_px(rig, rig.vertices, tri, np.full(4, 2.0), np.ones(4, bool), np.ones(4), 1000.0, 256)
    assert px == pytest.approx(1000.0 * 0.2 / 256 / 2.0, rel=1e-9)
    # nothing valid, or no weight: unknown
    assert np.isnan(texel_footprint_px(rig, rig.vertices, tri, np.full(4, 2.0), np.zeros(4, bool), np.ones(4),
                                       1000.0, 256))


def test_levels_finer_than_the_plate_resolves_are_left_out():
    levels = (256, 512, 1024, 2048)
    assert resolvable_levels(levels, 2.2, 0.5) == (256, 512, 1024)  # 2048: 0.275 px
    assert resolvable_levels(levels, 4.4, 0.5) == levels  # a plate twice as sharp keeps 2048 (0.55 px)
    assert resolvable_levels(levels, 0.1, 0.5) == (256,)  # the coarsest always stays
    assert resolvable_levels(levels, 2.2, 0.0) == levels  # 0: every level
    assert resolvable_levels(levels, float("nan"), 0.5) == levels  # unknown: every level
    assert resolvable_levels((512, 2048), 1.2, 0.5) == (512,)
    # the default rule, a texel per plate pixel at most: the ICT face at 720p (2.29 px at 256²) solves 256² and
    # 512² (1.15 px), not 1024² (0.57 px); a plate twice as sharp keeps 1024²
    from primitex.solve.settings import SolveSettings

    rule = SolveSettings().min_texel_px
    assert resolvable_levels(levels, 2.29, rule) == (256, 512)
    assert resolvable_levels(levels, 4.58, rule) == (256, 512, 1024)


def _measured(rig: Rig, cam) -> tuple[float, float, int]:
    """(footprint at 256^2, the mesh's area on the plate in pixels, visible texels) through the projector."""
    proj = Projector(rig)
    data = None
    try:
        proj.set_plate(smooth_plate(cam.width, cam.height), cam)
        data = LevelData(rig, proj, 256, 1 << 20, None)
        proj.update(rig.defaults())
        samples = proj.sample(data.texels, gradient=False)
        valid = samples[:, 3] > 0.5
        px = texel_footprint_px(rig, proj.vertices, data.tri, samples[:, 15], valid, data.weights, cam.fx, 256)
        return px, float((proj.shadow_depth() < 1e29).sum()), int(valid.sum())
    finally:
        if data is not None:
            data.release()
        proj.release()


def test_on_the_gpu_a_facing_square_is_tiled_by_its_visible_texels(gl_ctx):
    cam = camera_from_dict({"resolution": [640, 480], "focal_length_mm": 50.0, "filmback_mm": [36.0, 27.0],
                            "world_from_camera": np.eye(4).tolist()})
    px, area, n = _measured(_quad(0.2, 1.0), cam)
    assert px == pytest.approx(cam.fx * 0.2 / 256, rel=1e-4)
    assert px * px * n == pytest.approx(area, rel=0.06)  # less the texels cut by its edges


def test_the_footprint_doubles_with_the_plate_resolution(gl_ctx):
    rig = nosed_cylinder()
    found = [_measured(rig, oblique_camera(yaw_deg=0.0, size=(640 * k, 480 * k)))[0] for k in (1, 2)]
    assert found[1] / found[0] == pytest.approx(2.0, rel=0.02)
