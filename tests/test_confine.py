"""primitex.confine: every open of an input is confined under the allowed roots, symlinks included."""

from __future__ import annotations

import os

import pytest

from primitex import confine


def test_confined_reads(tmp_path):
    root, outside = tmp_path / "root", tmp_path / "outside"
    (root / "sub").mkdir(parents=True)
    outside.mkdir()
    (root / "sub" / "a.txt").write_text("inside")
    (outside / "secret.txt").write_text("outside")
    os.symlink(root / "sub" / "a.txt", root / "link_in.txt")
    os.symlink(outside / "secret.txt", root / "link_out.txt")
    os.symlink(outside, root / "dir_out")
    assert confine.read_text(root / "sub" / "a.txt", [root]) == "inside"
    assert confine.read_text(root / "link_in.txt", [root]) == "inside"  # a symlink that stays inside is fine
    for bad in (root / "link_out.txt", root / "dir_out" / "secret.txt", root / ".." / "outside" / "secret.txt"):
        with pytest.raises(confine.OutsideRoots, match="outside the allowed roots"):
            confine.read_bytes(bad, [root])
    with pytest.raises(IsADirectoryError):
        confine.read_bytes(root / "sub", [root])
    with pytest.raises(FileNotFoundError):
        confine.read_bytes(root / "nope", [root])
    assert confine.read_text(outside / "secret.txt") == "outside"  # no roots: unconfined (the CLI)
    with confine.confined([root]):
        with pytest.raises(confine.OutsideRoots):
            confine.read_bytes(outside / "secret.txt")
        with confine.opened(root / "sub" / "a.txt") as name:
            assert name.startswith("/proc/self/fd/") and open(name).read() == "inside"
    assert confine.active_roots() is None


def test_plate_sequence_and_rig_loads_are_confined(tmp_path):
    import numpy as np

    from primitex.plates import PlateError, PlateSequence, write_image

    root, outside = tmp_path / "root", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    write_image(root / "p.1001.exr", np.ones((4, 6, 3), np.float32))
    write_image(outside / "x.exr", np.ones((4, 6, 3), np.float32))
    os.symlink(outside / "x.exr", root / "p.1002.exr")
    seq = PlateSequence(root / "p.####.exr", "1001-1002", roots=[root])
    assert seq.read_rgb(1001).shape == (4, 6, 3)
    with pytest.raises(PlateError, match="frame 1002.*outside the allowed roots"):
        seq.read_rgb(1002)
    with pytest.raises(PlateError, match="unreadable.*p.1002.exr"):
        seq.check()
    assert PlateSequence(root / "p.####.exr", "1001-1002").read_rgb(1002).shape == (4, 6, 3)  # unconfined


def test_rig_mesh_buffer_and_camera_loads_are_confined(tmp_path):
    import json
    import shutil

    from primitex.camera import CameraError, CameraFile
    from primitex.rig import load_rig
    from primitex.rig.gltf import save_gltf
    from primitex.rig.model import RigError
    from scenes import nosed_cylinder

    root, outside = tmp_path / "root", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    save_gltf(nosed_cylinder(), outside / "face.gltf")  # a .gltf with an external .bin buffer
    bins = [p.name for p in outside.iterdir() if p.suffix == ".bin"]
    assert bins
    shutil.copy(outside / "face.gltf", root / "face.gltf")
    os.symlink(outside / bins[0], root / bins[0])  # the buffer leads outside
    (root / "rig.json").write_text(json.dumps({"mesh": "mesh.gltf", "params": []}))
    os.symlink(outside / "face.gltf", root / "mesh.gltf")  # the rig JSON's mesh leads outside
    (outside / "cam.json").write_text(json.dumps({"resolution": [64, 48], "focal_length_mm": 35.0,
                                                  "filmback_mm": [36.0, 27.0]}))
    os.symlink(outside / "cam.json", root / "cam.json")
    assert load_rig(root / "face.gltf").param_names  # unconfined: read as before
    with confine.confined([root]):
        with pytest.raises(RigError, match="outside the allowed roots"):
            load_rig(root / "face.gltf")
        with pytest.raises(RigError, match="outside the allowed roots"):
            load_rig(root / "rig.json")
        with pytest.raises(CameraError, match="outside the allowed roots"):
            CameraFile.load(root / "cam.json")
