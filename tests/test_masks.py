"""Texture-space masks: UV rectangles, material groups, images, and their errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from primitex.masks import MaskError, TextureMask
from primitex.plates import write_image
from scenes import nosed_cylinder


def test_rect_group_and_image_layers(tmp_path, gl_ctx):
    rig = nosed_cylinder()
    nose = np.arange(len(rig.faces) - 4, len(rig.faces))
    rig.face_groups["nose"] = nose
    img = np.zeros((16, 16, 3), np.float32)
    img[:, :8] = 0.5
    img[:, 8:] = 1.0
    write_image(tmp_path / "w.exr", img)
    spec = {"default": 1.0, "regions": [{"rect": [0.0, 0.0, 0.3, 1.0], "weight": 0.0},
                                        {"group": "nose", "weight": 2.0},
                                        {"image": "w.exr"}]}
    (tmp_path / "m.json").write_text(json.dumps(spec))
    mask = TextureMask.load(tmp_path / "m.json", rig)
    from primitex.gl.projector import Projector

    proj = Projector(rig, gl_ctx)
    index, tri, _ = proj.raster(64)
    grid = np.full(64 * 64, -1)
    grid[index] = tri
    w = mask.weights(64, rig, grid.reshape(64, 64))
    assert w.shape == (64, 64)
    assert np.all(w[:, :19] == 0.0)  # u < 0.3, left half of the image: 0 * 0.5
    assert np.allclose(w[:, 20:32], 0.5)  # default 1 times the image's 0.5
    on_nose = np.isin(grid.reshape(64, 64), nose)
    assert on_nose.any() and np.allclose(w[on_nose], 2.0)  # nose cells lie at u > 0.5: 2 * 1.0


def test_an_image_alone_is_a_mask(tmp_path):
    rig = nosed_cylinder()
    write_image(tmp_path / "w.png", np.full((8, 8, 3), 0.25, np.float32))
    w = TextureMask.load(tmp_path / "w.png", rig).weights(64, rig)
    assert np.allclose(w, 0.25, atol=1 / 255)


@pytest.mark.parametrize(("spec", "message"), [
    ({"regions": [{"rect": [0.5, 0, 0.1, 1]}]}, "u0 < u1"),
    ({"regions": [{"group": "eyes"}]}, "no material or primitive 'eyes'"),
    ({"regions": [{"image": "missing.exr"}]}, "not found"),
    ({"regions": [{"rect": [0, 0, 1, 1], "group": "x"}]}, "exactly one"),
    ({"regions": [{"rect": [0, 0, 1, 1], "weight": -1}]}, "weight must be"),
    ({"default": 1, "extra": 2}, "unknown key"),
])
def test_bad_masks_are_named(tmp_path, spec, message):
    (tmp_path / "m.json").write_text(json.dumps(spec))
    with pytest.raises(MaskError, match=message):
        TextureMask.load(tmp_path / "m.json", nosed_cylinder())
