"""The key light (solve/light.py): found from a key's texture, and its column removes the terminator's shading."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from primitex.plates import PlateSequence
from primitex.solve.light import KeyLight, estimate_light, sphere_directions
from primitex.solve.metric import Reference, normal_monomials, orthonormal_basis, residual_sums, shading_basis
from primitex.solve.settings import SolveSettings
from primitex.solve.track import ShotTracker


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def _face_normals(n: int) -> np.ndarray:
    """Unit normals of the half of a sphere that faces +z, as a face's visible texels do (and a little beyond)."""
    m = sphere_directions(2 * n)
    return m[m[:, 2] > -0.1]


@pytest.mark.parametrize("towards, ratio", [((-0.3, 0.4, 0.8), 3.0), ((0.6, -0.2, 0.5), 8.0), ((0.0, 0.9, 0.4), 1.5)])
def test_a_key_light_is_found_from_a_lit_texture(towards, ratio):
    """A texture that is an albedo pattern times a distant light's clamped cosine plus ambient gives back the light's
    direction (within 2 degrees) and its strength over the ambient (within 15%), whatever the albedo's pattern."""
    rng = np.random.default_rng(1)
    n = _face_normals(6000)
    d = np.asarray(towards) / np.linalg.norm(towards)
    albedo = rng.normal(0.0, 0.15, (len(n), 3)) + np.array([0.1, -0.2, -0.4])
    log_rgb = albedo + np.log1p(ratio * np.maximum(n @ d, 0.0))[:, None]
    light = estimate_light(log_rgb, np.ones(len(n), bool), np.ones(len(n)), n)
    assert light is not None
    assert _angle_deg(light.direction, d) < 2.0
    assert light.ratio == pytest.approx(ratio, rel=0.15)
    assert light.r2 > 0.5
    np.testing.assert_allclose(light.column(n), np.log1p(light.ratio * np.maximum(n @ light.direction, 0.0)))


def test_no_light_is_made_up_for_an_unlit_or_tiny_texture():
    """An albedo pattern with no shading, or too few seen texels, gives no light (no basis column is added)."""
    rng = np.random.default_rng(2)
    n = _face_normals(4000)
    flat = rng.normal(0.0, 0.2, (len(n), 3))
    assert estimate_light(flat, np.ones(len(n), bool), np.ones(len(n)), n) is None
    lit = np.log1p(3.0 * np.maximum(n @ np.array([0.0, 0.0, 1.0]), 0.0))[:, None] + flat
    few = np.zeros(len(n), bool)
    few[:50] = True
    assert estimate_light(lit, few, np.ones(len(n)), n) is None
    assert estimate_light(lit, np.ones(len(n), bool), np.zeros(len(n)), n) is None  # no texel weighs anything


def test_the_light_column_removes_the_terminator_the_polynomials_leave():
    """A difference of log shading across a light's terminator (normals that an expression turns) is left by the
    degree-4 polynomials of both frames' normals at over a tenth of the rest basis's cost, and by the same basis
    with the light's column at both frames at under 1%."""
    rng = np.random.default_rng(7)
    rest = _face_normals(3000)

    def turned(amount: float) -> np.ndarray:
        bend = amount * np.sin(3 * rest[:, [0]]) * np.cross(rest, [0.0, 0.0, 1.0])
        out = rest + bend
        return out / np.linalg.norm(out, axis=1, keepdims=True)

    light = KeyLight(tuple(np.array([0.7, -0.2, 0.3]) / np.linalg.norm([0.7, -0.2, 0.3])), 4.0, 1.0)
    now, before = turned(0.1), turned(-0.06)
    k = len(rest)
    valid, w, sig = np.ones(k, bool), np.ones(k), [np.ones((2, 3))]
    albedo = rng.normal(size=(k, 3))
    ref = Reference(albedo + light.column(before)[:, None], valid)
    plate = albedo + light.column(now)[:, None]
    base = orthonormal_basis(shading_basis(rest))
    alone, _ = residual_sums([ref], plate, valid, w, sig, 1.0, 3, base)
    polys = np.hstack([base, normal_monomials(now, 4), normal_monomials(before, 4)])
    poly, _ = residual_sums([ref], plate, valid, w, sig, 1.0, 3, [orthonormal_basis(polys)])
    both = orthonormal_basis(np.hstack([polys, light.column(now)[:, None], light.column(before)[:, None]]))
    lit, _ = residual_sums([ref], plate, valid, w, sig, 1.0, 3, [both])
    assert poly.cost > 0.1 * alone.cost
    assert lit.cost < 0.01 * alone.cost


@pytest.fixture(scope="module")
def lit_shot(tmp_path_factory, gl_ctx):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("lit"), n_frames=3, resolution=(480, 270), albedo_size=512,
                     noise_sigma=0.005, lighting="world-key", light_drift=0.0, seed=2, progress=False)


def _tracker(shot, **kw) -> ShotTracker:
    s = replace(SolveSettings(levels=(128, 256), max_texels=20000, min_texel_px=0.0), **kw)
    return ShotTracker(shot.rig, shot.camera_true, PlateSequence(shot.plate_pattern, shot.frames), s)


def test_a_run_finds_the_shots_light_and_every_texture_carries_its_column(lit_shot):
    """On a shot lit by a key light fixed in the world, the tracker finds that light from the key's plate (within
    5 degrees), each reference then carries the light's shading at its own world normals, and a level's bases span
    the column at the frame's start and at the reference. With shading_light "off" there is no light and no
    column."""
    shot = lit_shot
    key, f = shot.frames[0], shot.frames[1]
    towards = -np.asarray(shot.lights[key].direction, dtype=np.float64)
    tr = _tracker(shot)
    try:
        tr._show(key, shot.truth[key])
        tr.levels = (128, 256)
        light = tr.estimate_light(shot.truth[key], 128)
        assert light is not None and tr.light is light
        assert _angle_deg(light.direction, towards) < 5.0, (light, towards)
        refs = tr.references(shot.truth[key])
        ref = refs[256]
        head, _ = shot.rig.rigid_transform(shot.truth[key])
        np.testing.assert_allclose(ref.light, light.column(ref.normals @ head.T))
        tr._show(f, shot.truth[key])
        solver = tr._level_solver(256, [ref], tr.settings, None, None)
        assert solver.light is light
        q = solver._shading_bases(shot.truth[f])[0]
        data = tr._level(256)
        head_f, _ = shot.rig.rigid_transform(shot.truth[f])
        for col in (ref.light, light.column(data.model_normals(shot.truth[f]) @ head_f.T)):
            np.testing.assert_allclose(q @ (q.T @ col), col, atol=1e-5)
    finally:
        tr.release()
    off = _tracker(shot, shading_light="off")
    try:
        off._show(key, shot.truth[key])
        assert off.estimate_light(shot.truth[key], 128) is None
        assert off.references(shot.truth[key])[256].light is None
    finally:
        off.release()


def test_shading_light_is_key_or_off():
    with pytest.raises(ValueError, match="shading_light"):
        SolveSettings(shading_light="sun")


def test_textures_that_differ_in_the_last_bits_give_the_same_light():
    """The fit converges tightly and rounds what it finds, so two solves of one shot whose key textures differ by
    rounding (another process's sums, a segment solved apart) use the same light to the last digit."""
    rng = np.random.default_rng(5)
    n = _face_normals(5000)
    d = np.array([0.2, 0.3, 0.9]) / np.linalg.norm([0.2, 0.3, 0.9])
    log_rgb = rng.normal(0.0, 0.1, (len(n), 3)) + np.log1p(2.5 * np.maximum(n @ d, 0.0))[:, None]
    nudged = log_rgb * (1.0 + rng.choice([-1.0, 1.0], log_rgb.shape) * 4e-16)
    assert np.any(nudged != log_rgb)
    seen, w = np.ones(len(n), bool), np.ones(len(n))
    assert estimate_light(log_rgb, seen, w, n) == estimate_light(nudged, seen, w, n)
