"""Status-page previews: the Primitex pyramid (invalid texels pink) and the plate with the solved mesh over it."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from primitex.plates import PlateSequence
from primitex.solve.previews import GAP, write_previews
from primitex.solve.settings import SolveSettings
from primitex.solve.track import ShotTracker

LEVELS = (64, 128)


@pytest.fixture(scope="module")
def shot(gl_ctx, tmp_path_factory):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("preview_shot"), n_frames=3, resolution=(320, 180), albedo_size=256)


def tracker(shot) -> ShotTracker:
    return ShotTracker(shot.rig, shot.camera, PlateSequence(shot.plate_pattern, shot.frames),
                       SolveSettings(levels=LEVELS, max_nfev=3))


def read_png(path: Path) -> np.ndarray:
    """An 8-bit PNG as uint8 (H, W, C), checking that it is one."""
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    try:
        spec = inp.spec()
        assert inp.format_name() == "png"
        assert spec.format == oiio.UINT8
        return inp.read_image(oiio.UINT8)
    finally:
        inp.close()


@pytest.fixture(scope="module")
def written(shot, tmp_path_factory):
    tr = tracker(shot)
    frame = shot.frames[1]
    theta = shot.truth[frame]
    out = tmp_path_factory.mktemp("previews")
    paths = write_previews(tr, frame, theta, out)
    # the textures the pyramid should show: the raw plate at the solved controls, straight from the projector
    tr.projector.set_plate(PlateSequence(shot.plate_pattern).read_rgb(frame), shot.camera.camera(frame))
    textures = tr.projector.pyramid(theta, LEVELS)
    t0 = time.perf_counter()
    write_previews(tr, frame, theta, out)
    seconds = time.perf_counter() - t0
    return tr, frame, paths, textures, seconds


def test_files_are_pngs_written_atomically(written):
    tr, _, paths, _, seconds = written
    assert set(paths) == {"pyramid", "overlay"}
    assert paths["pyramid"].name == "pyramid.png" and paths["overlay"].name == "overlay.png"
    for p in paths.values():
        img = read_png(p)
        assert img.shape[2] == 3
    assert sorted(x.name for x in paths["pyramid"].parent.iterdir()) == ["overlay.png", "pyramid.png"]  # no temp left
    assert seconds < 1.0  # ~0.05 s on llvmpipe at this size


def test_pyramid_is_pink_exactly_where_texels_are_invalid(written):
    _, _, paths, textures, _ = written
    img = read_png(paths["pyramid"]).astype(np.int64)
    tile = max(LEVELS)
    assert img.shape[:2] == (tile + 2 * GAP, len(LEVELS) * tile + (len(LEVELS) + 1) * GAP)
    pink = (img[:, :, 0] == 255) & (img[:, :, 1] == 0) & (img[:, :, 2] == 255)
    for i, size in enumerate(LEVELS):
        x0 = GAP + i * (tile + GAP)
        shown = pink[GAP:GAP + tile, x0:x0 + tile]
        k = tile // size
        invalid = np.repeat(np.repeat(textures[size][:, :, 3] <= 0.5, k, 0), k, 1)
        assert 0.2 < invalid.mean() < 0.95  # the face covers part of the UV square
        assert np.array_equal(shown, invalid), f"level {size}: pink differs from the invalid texels"
        # valid texels show the plate: skin, not black
        assert img[GAP:GAP + tile, x0:x0 + tile][~invalid].mean() > 40


def test_overlay_draws_the_mesh_over_the_face_only(written, shot):
    tr, frame, paths, _, _ = written
    img = read_png(paths["overlay"]).astype(np.float64) / 255
    assert img.shape[:2] == (180, 320)  # not wider than 960: kept at plate size
    plate = PlateSequence(shot.plate_pattern).read_rgb(frame)
    srgb = np.where(plate <= 0.0031308, 12.92 * plate, 1.055 * np.clip(plate, 0, 1) ** (1 / 2.4) - 0.055)
    changed = np.abs(img - np.clip(srgb, 0, 1)).max(axis=2) > 0.08
    px, depth = shot.camera.camera(frame).project(shot.rig.deform(shot.truth[frame]))
    x0, y0 = np.floor(px.min(0)).astype(int) - 2
    x1, y1 = np.ceil(px.max(0)).astype(int) + 2
    inside = np.zeros_like(changed)
    inside[max(y0, 0):y1, max(x0, 0):x1] = True
    assert changed[inside].mean() > 0.15, "the mesh lines are missing"
    assert not changed[~inside].any(), "lines drawn outside the mesh"
    # lines are the wire colour (green-cyan): green above red where they are strong
    strong = changed & (img[:, :, 1] - img[:, :, 0] > 0.3)
    assert strong.sum() > 200


def test_overlay_downscales_wide_plates(tmp_path):
    from primitex.camera import Camera, look_at
    from primitex.solve.previews import overlay_image

    plate = np.full((1080, 1920, 3), 0.18, np.float32)
    cam = Camera(1920, 1080, 1500.0, 1500.0, 960.0, 540.0, look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3)))
    tri = np.array([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.0, 0.1, 0.0]])
    img = overlay_image(plate, cam, tri, np.array([[0, 1, 2]]), np.array([[0, 0], [1, 0], [0.5, 1]]),
                        np.full((1080, 1920), 1.0, np.float32), linear=True)
    assert img.shape == (540, 960, 3)
    assert (np.abs(img - img[0, 0]).max(axis=2) > 0.1).sum() > 300  # the triangle's outline


def test_previews_between_frames_leave_the_solve_unchanged(shot, tmp_path):
    key, frames = shot.frames[0], shot.frames[1:]
    key_theta = shot.truth[key]
    plain = {f: o.theta for f, o in tracker(shot).iter_run(key, key_theta, frames)}
    tr = tracker(shot)
    with_previews = {}
    for f, o in tr.iter_run(key, key_theta, frames):
        write_previews(tr, f, o.theta, tmp_path)
        with_previews[f] = o.theta
    for f in frames:
        np.testing.assert_allclose(with_previews[f], plain[f], rtol=0, atol=1e-9)


def test_pyramid_tiles_fine_levels_by_valid_average():
    from primitex.solve.previews import pyramid_image

    coarse = np.ones((64, 64, 4), np.float32)
    fine = np.ones((512, 512, 4), np.float32)
    fine[:, :256, 3] = 0.0  # left half hidden
    fine[:, :256, :3] = 7.0  # whatever invalid texels hold must not leak into the average
    img = pyramid_image([coarse, fine], linear=True, tile=256)
    assert img.shape == (256 + 2 * GAP, 2 * 256 + 3 * GAP, 3)
    second = img[GAP:GAP + 256, 2 * GAP + 256:2 * GAP + 512]
    np.testing.assert_array_equal(second[:, :128], np.broadcast_to(np.float32([1, 0, 1]), (256, 128, 3)))
    np.testing.assert_allclose(second[:, 128:], 1.0)  # white, encoded: still 1
    np.testing.assert_allclose(img[GAP:GAP + 256, GAP:GAP + 256], 1.0, rtol=1e-6)
