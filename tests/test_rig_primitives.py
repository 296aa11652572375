"""Rigs with extra primitives: pick the primitives or materials to track (rig JSON `track`, --rig-primitives),
UV layouts tiled outside [0, 1] mapped into it, and warnings as one plain line."""

from __future__ import annotations

import contextlib
import io
import json
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from primitex.cli import main
from primitex.rig import RigError, load_rig, save_gltf
from primitex.rig.model import Param, Rig


def grid(n: int, uv_box: tuple[float, float, float, float], z: float = 0.0) -> tuple[np.ndarray, ...]:
    """An n x n vertex grid in the plane z, its UVs filling uv_box, its triangles."""
    u0, v0, u1, v1 = uv_box
    s = np.linspace(0.0, 1.0, n)
    uu, vv = np.meshgrid(s, s)
    verts = np.c_[uu.ravel() * 0.1, vv.ravel() * 0.1, np.full(n * n, z)]
    uvs = np.c_[u0 + uu.ravel() * (u1 - u0), v0 + vv.ravel() * (v1 - v0)]
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    faces = np.r_[np.c_[a, a + 1, a + n + 1], np.c_[a, a + n + 1, a + n]]
    return verts, uvs, faces


def two_part_rig(box_a, box_b, names=("skin", "eyes")) -> Rig:
    """Two grids as two materials, one morph target moving both."""
    va, ua, fa = grid(6, box_a)
    vb, ub, fb = grid(4, box_b, z=0.02)
    verts, uvs = np.r_[va, vb], np.r_[ua, ub]
    faces = np.r_[fa, fb + len(va)]
    deltas = np.zeros((1, len(verts), 3), np.float32)
    deltas[0, :, 2] = np.linspace(0, 0.01, len(verts))
    groups = {names[0]: np.arange(len(fa)), names[1]: np.arange(len(fb)) + len(fa)}
    return Rig(verts, uvs, faces, ["blink"], deltas, [Param("blink", 0, 1, 0, {"blink": 1.0})], face_groups=groups,
               name="face")


def gltf_uvs(path: Path) -> list[np.ndarray]:
    """TEXCOORD_0 of each primitive of a .gltf + .bin, read straight from the JSON and the buffer."""
    doc = json.loads(path.read_text())
    blob = (path.parent / doc["buffers"][0]["uri"]).read_bytes()
    out = []
    for prim in doc["meshes"][0]["primitives"]:
        acc = doc["accessors"][prim["attributes"]["TEXCOORD_0"]]
        view = doc["bufferViews"][acc["bufferView"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        out.append(np.frombuffer(blob[start:start + 8 * acc["count"]], "<f4").reshape(-1, 2).astype(np.float64))
    return out


def test_tiled_uvs_are_mapped_into_the_unit_square(tmp_path) -> None:
    """A MorphStressTest-like layout: one primitive over two tiles (u 0..2), which would overlap if each tile were
    wrapped into [0, 1]; one uniform scale keeps it one-to-one."""
    va, ua, fa = grid(6, (0.1, 0.1, 0.9, 0.9))
    vb, ub, fb = grid(6, (1.1, 0.1, 1.9, 0.9))
    verts, uvs, faces = np.r_[va, vb + [0.2, 0, 0]], np.r_[ua, ub], np.r_[fa, fb + len(va)]
    rig = Rig(verts, uvs, faces, [], np.zeros((0, len(verts), 3)), [], name="stress")
    path = save_gltf(rig, tmp_path / "stress.gltf")
    (stored,) = gltf_uvs(path)
    assert stored.max() > 1.8  # the file holds the tiled UVs
    with pytest.warns(UserWarning, match=r"UVs span 2x1 tile\(s\) from u 0, v 0 .*mapped into \[0, 1\] at 1/2 scale"):
        loaded = load_rig(path)
    np.testing.assert_allclose(loaded.uvs, stored / 2.0, atol=1e-7)
    np.testing.assert_allclose(loaded.vertices, verts, atol=1e-7)


def test_a_layout_in_one_other_tile_is_only_shifted(tmp_path) -> None:
    va, ua, fa = grid(5, (2.1, 1.2, 2.8, 1.9))  # tile u 2, v 1 (UDIM 1013)
    path = save_gltf(Rig(va, ua, fa, [], np.zeros((0, len(va), 3)), [], name="t"), tmp_path / "t.gltf")
    (stored,) = gltf_uvs(path)
    with pytest.warns(UserWarning, match=r"1x1 tile\(s\) from u 2, v 1 .*shifted into \[0, 1\]"):
        loaded = load_rig(path)
    np.testing.assert_allclose(loaded.uvs, stored - [2.0, 1.0], atol=1e-6)


def test_uvs_far_outside_are_still_refused(tmp_path) -> None:
    va, ua, fa = grid(5, (0.0, 0.0, 30.0, 1.0))  # 30 tiles: not a layout to squeeze into one texture
    path = save_gltf(Rig(va, ua, fa, [], np.zeros((0, len(va), 3)), [], name="far"), tmp_path / "far.glb")
    with pytest.raises(RigError, match=r"UVs outside \[0, 1\]"):
        load_rig(path)


def test_track_picks_the_primitives_and_leaves_the_rest_out(tmp_path) -> None:
    rig = two_part_rig((0.05, 0.05, 0.95, 0.95), (0.4, 0.4, 0.6, 0.6))  # the eyes' UVs lie over the skin's
    glb = save_gltf(rig, tmp_path / "face.glb")
    with pytest.raises(RigError, match="not one-to-one.*eyes"):
        load_rig(glb)
    skin = rig.face_groups["skin"]
    for track in (["skin"], ["primitive:face/0"]):
        got = load_rig(glb, track=track)
        assert len(got.faces) == len(skin)
        used = np.unique(rig.faces[skin])
        np.testing.assert_allclose(got.vertices, rig.vertices[used], atol=1e-7)
        np.testing.assert_allclose(got.deltas, rig.deltas[:, used], atol=1e-7)
        np.testing.assert_array_equal(got.vertices[got.faces], rig.vertices[rig.faces[skin]].astype(np.float32))
        assert set(got.face_groups) == {"skin", "primitive:face/0"} and got.target_names == ["blink"]
    doc = {"mesh": "face.glb", "params": [{"name": "blink", "targets": {"blink": 1}}], "track": ["skin"]}
    (tmp_path / "rig.json").write_text(json.dumps(doc))
    assert len(load_rig(tmp_path / "rig.json").faces) == len(skin)
    assert len(load_rig(tmp_path / "rig.json", track=["eyes"]).faces) == len(rig.face_groups["eyes"])  # overrides
    with pytest.raises(RigError, match=r"no primitive or material 'teeth'.*'primitive:face/0', 'skin'"):
        load_rig(glb, track=["teeth"])
    doc["track"] = "skin"
    (tmp_path / "rig.json").write_text(json.dumps(doc))
    with pytest.raises(RigError, match="'track' must be a list"):
        load_rig(tmp_path / "rig.json")


def run(argv: list) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def _strip_target_names(path: Path) -> None:
    """Remove mesh.extras.targetNames from a .glb (the JSON chunk rewritten, the binary chunk kept)."""
    data = path.read_bytes()
    n_json = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + n_json])
    del doc["meshes"][0]["extras"]
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    rest = data[20 + n_json:]
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 20 + len(js) + len(rest)) + struct.pack("<II", len(js),
                     0x4E4F534A) + js + rest)


def test_warnings_print_as_one_plain_line(tmp_path) -> None:
    rig = two_part_rig((0.05, 0.05, 0.45, 0.95), (0.55, 0.05, 0.95, 0.95))
    glb = save_gltf(rig, tmp_path / "face.glb")
    _strip_target_names(glb)
    result = tmp_path / "result.json"
    result.write_text(json.dumps({"params": ["target_0"], "frames": {"1001": {"target_0": 0.5}}}))
    rc, _, se = run(["export", result, "--format", "csv", "--rig", glb, "--out", tmp_path / "r.csv"])
    assert rc == 0, se
    assert se.splitlines() == [f"primitex export: warning: {glb}: mesh 'face' has 1 morph target but no usable "
                               "mesh.extras.targetNames (missing); naming it target_0"]
    with warnings.catch_warnings(record=True):  # the same again: still printed (each run says it once)
        rc, _, se2 = run(["export", result, "--format", "csv", "--rig", glb, "--out", tmp_path / "r.csv"])
    assert se2 == se


def test_rig_primitives_on_the_command_line(tmp_path) -> None:
    rig = two_part_rig((0.05, 0.05, 0.95, 0.95), (0.4, 0.4, 0.6, 0.6))
    glb = save_gltf(rig, tmp_path / "face.glb")
    result = tmp_path / "result.json"
    result.write_text(json.dumps({"params": ["blink"], "frames": {"1001": {"blink": 0.5}}}))
    out = tmp_path / "r.glb"
    rc, _, se = run(["export", result, "--rig", glb, "--out", out])
    assert rc == 2 and "not one-to-one" in se and len(se.strip().splitlines()) == 1, se
    rc, _, se = run(["export", result, "--rig", glb, "--rig-primitives", "skin", "--out", out])
    assert rc == 0, se
    assert len(load_rig(out).faces) == len(rig.face_groups["skin"])
