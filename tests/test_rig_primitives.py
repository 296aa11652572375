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


def test_track_picks_the_primitives_and_the_rest_occlude_or_are_left_out(tmp_path) -> None:
    rig = two_part_rig((0.05, 0.05, 0.95, 0.95), (0.4, 0.4, 0.6, 0.6))  # the eyes' UVs lie over the skin's
    glb = save_gltf(rig, tmp_path / "face.glb")
    with pytest.raises(RigError, match="not one-to-one.*eyes"):
        load_rig(glb)
    skin, eyes = rig.face_groups["skin"], rig.face_groups["eyes"]
    for track in (["skin"], ["primitive:face/0"]):
        # left out: only the skin's triangles and the vertices they use
        got = load_rig(glb, track=track, untracked="omit")
        assert len(got.faces) == len(skin) and len(got.occluders) == 0
        used = np.unique(rig.faces[skin])
        np.testing.assert_allclose(got.vertices, rig.vertices[used], atol=1e-7)
        np.testing.assert_allclose(got.deltas, rig.deltas[:, used], atol=1e-7)
        np.testing.assert_array_equal(got.vertices[got.faces], rig.vertices[rig.faces[skin]].astype(np.float32))
        assert set(got.face_groups) == {"skin", "primitive:face/0"} and got.target_names == ["blink"]
        # drawn for visibility only (the default): every vertex kept, the eyes' triangles occluders
        got = load_rig(glb, track=track)
        np.testing.assert_allclose(got.vertices, rig.vertices, atol=1e-7)
        np.testing.assert_array_equal(got.faces, rig.faces[skin])
        np.testing.assert_array_equal(got.occluders, rig.faces[eyes])
        np.testing.assert_allclose(got.uvs[np.unique(got.faces)], rig.uvs[np.unique(rig.faces[skin])], atol=1e-7)
        assert set(got.face_groups) == {"skin", "primitive:face/0"}
    doc = {"mesh": "face.glb", "params": [{"name": "blink", "targets": {"blink": 1}}], "track": ["skin"]}
    (tmp_path / "rig.json").write_text(json.dumps(doc))
    assert len(load_rig(tmp_path / "rig.json").faces) == len(skin)
    assert len(load_rig(tmp_path / "rig.json").occluders) == len(eyes)
    assert len(load_rig(tmp_path / "rig.json", track=["eyes"]).faces) == len(eyes)  # overrides the file's
    (tmp_path / "rig.json").write_text(json.dumps({**doc, "untracked": "omit"}))
    assert len(load_rig(tmp_path / "rig.json").occluders) == 0
    with pytest.raises(RigError, match=r"no primitive or material 'teeth'.*'primitive:face/0', 'skin'"):
        load_rig(glb, track=["teeth"])
    for bad, what in (({"track": "skin"}, "'track' must be a list"), ({"untracked": "hide"}, "'occlude' or 'omit'")):
        (tmp_path / "rig.json").write_text(json.dumps({**doc, **bad}))
        with pytest.raises(RigError, match=what):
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
    rc, _, se = run(["export", result, "--rig", glb, "--rig-primitives", "skin", "--rig-untracked", "omit",
                     "--out", out, "--bare"])
    assert rc == 0, se
    assert len(load_rig(out).faces) == len(rig.face_groups["skin"])  # the bare copy of the tracked mesh
    rc, _, se = run(["export", result, "--rig", glb, "--rig-primitives", "skin", "--out", out])
    assert rc == 0, se
    assert len(load_rig(out, track=["skin"]).occluders) == len(rig.face_groups["eyes"])  # the rig's own file


@pytest.mark.parametrize("mode", ["raster", "compute"])
def test_occluders_hide_the_face_in_either_shadow_pass(gl_ctx, mode) -> None:
    """A card drawn for visibility only hides the texels behind it in the graphics pipeline's shadow pass and in
    the compute shaders' (datacenter GPUs), alike; the texels' triangles are the tracked ones."""
    from primitex.camera import Camera, look_at
    from primitex.gl.projector import Projector, ProjectorSettings
    from primitex.synth.head import make_head
    from raycast import occluded, texel_surface_points

    head = make_head(n_expressions=4, resolution=64)
    eye = np.array([0.05, 0.02, 0.45])
    cam = Camera(320, 240, 350.0, 350.0, 160.0, 120.0, look_at(eye, np.zeros(3)))
    centre = head.vertices.mean(axis=0)
    ahead = centre + 0.4 * (eye - centre)
    r = cam.world_from_camera[:3, :3]
    card_v = ahead + 0.015 * np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]) @ r.T
    nv = len(head.vertices)
    card_f = np.array([[0, 1, 2], [0, 2, 3]]) + nv
    k = len(head.target_names)
    with_card = Rig(np.r_[head.vertices, card_v], np.r_[head.uvs, np.zeros((4, 2))], head.faces, head.target_names,
                    np.concatenate([head.deltas, np.zeros((k, 4, 3), np.float32)], axis=1), head.params, head.pivot,
                    dict(head.face_groups), head.name, occluders=card_f)
    plate = np.random.default_rng(1).uniform(0.2, 0.8, (240, 320, 3)).astype(np.float32)
    valid = {}
    for name, rig in (("plain", head), ("card", with_card)):
        p = Projector(rig, gl_ctx, ProjectorSettings(plate_format="f32", shadow_pass=mode))
        try:
            p.set_plate(plate, cam)
            p.update_on_gpu(rig.defaults())
            assert p.shadow_on_compute == (mode == "compute")
            tex = p.render(64)
            valid[name] = tex[:, :, 3] > 0.5
        finally:
            p.release()
    tri, pts, _ = texel_surface_points(head.uvs, head.faces, head.deform(head.defaults()), 64)
    hidden = np.zeros_like(valid["plain"])
    hidden[valid["plain"]] = occluded(pts[valid["plain"]], with_card.vertices, card_f, cam.position)
    assert hidden.sum() > 20
    assert not (valid["card"] & ~valid["plain"]).any() and not (valid["card"] & hidden).any()
    assert (valid["plain"] & ~valid["card"]).sum() <= 2 * hidden.sum() + 20  # the card's outline besides
