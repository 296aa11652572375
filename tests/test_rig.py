"""Rig loaders (glTF, OBJ set, rig JSON), writers, and validation."""

from __future__ import annotations

import base64
import json
import math
import re
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from primitex.rig import (
    Param,
    Rig,
    RigError,
    load_gltf,
    load_gltf_animation,
    load_obj_set,
    load_rig,
    load_rig_json,
    save_gltf,
    save_obj,
    save_obj_set,
    save_rig_json,
    uv_coverage,
    uv_islands,
    uv_overlap,
    validate_rig,
)


# ================================================================================================
# test meshes
# ================================================================================================
def grid_rig(n: int = 6, uv_box: tuple[float, float, float, float] = (0.05, 0.05, 0.95, 0.95),
             name: str = "grid") -> Rig:
    """An n x n quad grid (2 n^2 triangles) in the x-y plane with a bump, UVs in uv_box, two targets."""
    s = np.linspace(-0.05, 0.05, n + 1, dtype=np.float32)
    x, y = np.meshgrid(s, s)
    z = (0.02 * np.exp(-(x**2 + y**2) / 0.001)).astype(np.float32)
    v = np.column_stack([x.ravel(), y.ravel(), z.ravel()]).astype(np.float32)
    u0, v0, u1, v1 = uv_box
    t = np.linspace(0, 1, n + 1, dtype=np.float32)
    tu, tv = np.meshgrid(u0 + (u1 - u0) * t, v1 - (v1 - v0) * t)  # image v grows down while y grows up
    uv = np.column_stack([tu.ravel(), tv.ravel()]).astype(np.float32)
    f = []
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i
            b, c, d = a + 1, a + n + 1, a + n + 2
            f += [[a, b, d], [a, d, c]]
    deltas = np.zeros((2, len(v), 3), np.float32)
    deltas[0, :, 2] = 0.5 * v[:, 2]
    deltas[1, v[:, 0] > 0, 0] = 0.005
    names = ["bump", "shift_x"]
    params = [Param(t_, 0.0, 1.0, 0.0, {t_: 1.0}) for t_ in names]
    return Rig(v, uv, np.array(f), names, deltas, params, name=name,
               face_groups={"skin": np.arange(len(f))})


def assert_same_mesh(a: Rig, b: Rig) -> None:
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.uvs, b.uvs)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.deltas, b.deltas)
    assert a.target_names == b.target_names


class GltfBuilder:
    """Hand-rolled glTF documents for loader tests (interleaving, sparse, u8 indices, ...)."""

    def __init__(self) -> None:
        self.bin = bytearray()
        self.doc: dict = {"asset": {"version": "2.0"}, "bufferViews": [], "accessors": [], "meshes": [],
                          "nodes": [], "scenes": [{"nodes": []}], "scene": 0}

    def view(self, data: bytes, stride: int | None = None) -> int:
        self.bin.extend(b"\0" * (-len(self.bin) % 4))
        v = {"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(data)}
        if stride:
            v["byteStride"] = stride
        self.bin.extend(data)
        self.doc["bufferViews"].append(v)
        return len(self.doc["bufferViews"]) - 1

    def accessor(self, view: int | None, ctype: int, count: int, kind: str, offset: int = 0, **extra) -> int:
        a = {"componentType": ctype, "count": count, "type": kind, **extra}
        if view is not None:
            a["bufferView"] = view
            a["byteOffset"] = offset
        self.doc["accessors"].append(a)
        return len(self.doc["accessors"]) - 1

    def array(self, arr: np.ndarray, kind: str, **extra) -> int:
        arr = np.ascontiguousarray(arr)
        ctype = {"float32": 5126, "uint8": 5121, "uint16": 5123, "uint32": 5125, "int16": 5122}[arr.dtype.name]
        return self.accessor(self.view(arr.tobytes()), ctype, len(arr), kind, **extra)

    def mesh(self, primitives: list[dict], node: dict | None = None, **extra) -> None:
        self.doc["meshes"].append({"primitives": primitives, **extra})
        self.doc["nodes"].append({"mesh": len(self.doc["meshes"]) - 1, **(node or {})})
        self.doc["scenes"][0]["nodes"].append(len(self.doc["nodes"]) - 1)

    def glb(self, path: Path) -> Path:
        doc = dict(self.doc, buffers=[{"byteLength": len(self.bin)}])
        js = json.dumps(doc).encode()
        js += b" " * (-len(js) % 4)
        body = bytes(self.bin) + b"\0" * (-len(self.bin) % 4)
        path.write_bytes(struct.pack("<4sII", b"glTF", 2, 28 + len(js) + len(body))
                         + struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(body), 0x004E4942)
                         + body)
        return path

    def gltf(self, path: Path, data_uri: bool = False) -> Path:
        if data_uri:
            uri = "data:application/octet-stream;base64," + base64.b64encode(bytes(self.bin)).decode()
        else:
            uri = path.stem + " data.bin"  # a space: the uri is percent-encoded
            (path.parent / uri).write_bytes(bytes(self.bin))
            uri = uri.replace(" ", "%20")
        path.write_text(json.dumps(dict(self.doc, buffers=[{"byteLength": len(self.bin), "uri": uri}])))
        return path


def quad_prims(b: GltfBuilder) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two unit-ish quads as positions (8,3), uvs (8,2), faces (4,3)."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32) * 0.1
    pos = np.concatenate([pos, pos + np.float32([0.2, 0, 0])])
    uv = np.array([[0.1, 0.9], [0.4, 0.9], [0.4, 0.6], [0.1, 0.6]], np.float32)
    uv = np.concatenate([uv, uv + np.float32([0.5, 0])])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    return pos, uv, faces


# ================================================================================================
# glTF
# ================================================================================================
def test_glb_round_trip_exact(tmp_path: Path) -> None:
    rig = grid_rig()
    out = save_gltf(rig, tmp_path / "grid.glb")
    assert out.read_bytes()[:4] == b"glTF"
    back = load_gltf(out)
    assert_same_mesh(rig, back)
    assert [p.name for p in back.params] == ["bump", "shift_x"]
    assert all(p.min == 0 and p.max == 1 and p.default == 0 and p.targets == {p.name: 1.0} for p in back.params)
    assert set(back.face_groups) == {"skin", "primitive:grid/0"}
    np.testing.assert_array_equal(back.face_groups["skin"], np.arange(len(rig.faces)))
    theta = np.array([0.3, 1.0])
    np.testing.assert_array_equal(back.deform(theta), rig.deform(theta))


def test_glb_opens_in_trimesh(tmp_path: Path) -> None:
    trimesh = pytest.importorskip("trimesh")
    rig = grid_rig()
    save_gltf(rig, tmp_path / "grid.glb")
    scene = trimesh.load(tmp_path / "grid.glb", process=False)
    (geom,) = scene.geometry.values()
    np.testing.assert_allclose(geom.vertices, rig.vertices, atol=0)
    np.testing.assert_array_equal(geom.faces, rig.faces)
    # trimesh flips glTF's v-down to its own v-up convention
    np.testing.assert_allclose(geom.visual.uv[:, 1], 1 - rig.uvs[:, 1], atol=1e-7)


def test_gltf_external_bin_and_data_uri(tmp_path: Path) -> None:
    rig = grid_rig()
    path = save_gltf(rig, tmp_path / "grid.gltf")
    doc = json.loads(path.read_text())
    assert doc["buffers"][0]["uri"] == "grid.bin" and (tmp_path / "grid.bin").is_file()
    assert_same_mesh(rig, load_gltf(path))
    # the same document with the buffer inlined as a data URI
    data = (tmp_path / "grid.bin").read_bytes()
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(data).decode()
    inline = tmp_path / "inline.gltf"
    inline.write_text(json.dumps(doc))
    (tmp_path / "grid.bin").unlink()
    assert_same_mesh(rig, load_gltf(inline))
    with pytest.raises(RigError, match="cannot read external file"):
        load_gltf(path)


def test_texture_and_animation(tmp_path: Path) -> None:
    rig = grid_rig()
    rng = np.random.default_rng(1)
    tex = rng.random((16, 24, 3)).astype(np.float32)
    times = np.array([0.0, 1 / 24, 2 / 24, 3 / 24], np.float32)
    weights = rng.random((4, 2)).astype(np.float32)
    path = save_gltf(rig, tmp_path / "tex.glb", texture=tex, animation=(times, weights))
    t, w = load_gltf_animation(path)
    np.testing.assert_array_equal(t, times)
    np.testing.assert_array_equal(w, weights)
    back = load_gltf(path)
    assert_same_mesh(rig, back)
    trimesh = pytest.importorskip("trimesh")
    (geom,) = trimesh.load(path, process=False).geometry.values()
    img = np.asarray(geom.visual.material.baseColorTexture.convert("RGB"), dtype=np.float64) / 255
    assert img.shape == (16, 24, 3)  # row 0 of the array is row 0 of the image (v = 0)
    np.testing.assert_allclose(img, tex, atol=0.5 / 255 + 1e-6)
    doc = json.loads(path.read_bytes()[20:20 + struct.unpack_from("<I", path.read_bytes(), 12)[0]])
    ch = doc["animations"][0]
    assert ch["channels"][0]["target"]["path"] == "weights"
    assert ch["samplers"][0]["interpolation"] == "LINEAR"
    with pytest.raises(RigError, match=r"animation weights must be \(T, K\)"):
        save_gltf(rig, tmp_path / "bad.glb", animation=(times, weights[:, :1]))


def test_gltf_features_stride_u8_sparse_nonindexed_materials(tmp_path: Path) -> None:
    b = GltfBuilder()
    pos, uv, faces = quad_prims(b)
    # primitive 0: interleaved POSITION + normalized-u16 UV in one strided view, u8 indices, sparse target
    uv16 = np.round(uv[:4] * 65535).astype(np.uint16)
    inter = b"".join(pos[i].tobytes() + uv16[i].tobytes() for i in range(4))
    view = b.view(inter, stride=16)
    p_acc = b.accessor(view, 5126, 4, "VEC3", 0, min=pos[:4].min(0).tolist(), max=pos[:4].max(0).tolist())
    uv_acc = b.accessor(view, 5123, 4, "VEC2", 12, normalized=True)
    idx8 = b.array(faces[:2].astype(np.uint8).ravel(), "SCALAR")
    sp_idx = b.view(np.array([2], np.uint16).tobytes())
    sp_val = b.view(np.array([[0, 0, 0.01]], np.float32).tobytes())
    sparse_target = b.accessor(None, 5126, 4, "VEC3", sparse={
        "count": 1, "indices": {"bufferView": sp_idx, "componentType": 5123}, "values": {"bufferView": sp_val}})
    zero_target = b.array(np.zeros((4, 3), np.float32), "VEC3")
    # primitive 1: non-indexed triangle soup with its own vertices
    soup = pos[4:][faces[2:] - 4].reshape(-1, 3)
    soup_uv = uv[4:][faces[2:] - 4].reshape(-1, 2)
    t1 = np.zeros_like(soup)
    t1[:, 1] = 0.02
    prims = [
        {"attributes": {"POSITION": p_acc, "TEXCOORD_0": uv_acc}, "indices": idx8, "material": 0,
         "targets": [{"POSITION": sparse_target}, {"POSITION": zero_target}]},
        {"attributes": {"POSITION": b.array(soup, "VEC3"), "TEXCOORD_0": b.array(soup_uv, "VEC2")}, "mode": 4,
         "material": 1, "targets": [{"POSITION": b.array(np.zeros_like(soup), "VEC3")},
                                    {"POSITION": b.array(t1, "VEC3")}]},
    ]
    b.doc["materials"] = [{"name": "M_Left"}, {"name": "M_Right"}]
    b.mesh(prims, name="quads", weights=[0.25, 0.0], extras={"targetNames": ["poke", "lift"]})
    rig = load_gltf(b.glb(tmp_path / "feat.glb"))
    assert len(rig.vertices) == 4 + 6 and len(rig.faces) == 4
    np.testing.assert_array_equal(rig.vertices[:4], pos[:4])
    np.testing.assert_allclose(rig.uvs[:4], uv16 / 65535.0)
    np.testing.assert_array_equal(rig.faces[:2], faces[:2])
    np.testing.assert_array_equal(rig.faces[2:], np.arange(4, 10).reshape(2, 3))
    np.testing.assert_array_equal(rig.deltas[0, 2], np.float32([0, 0, 0.01]))
    assert np.count_nonzero(rig.deltas[0]) == 1
    np.testing.assert_array_equal(rig.deltas[1, 4:, 1], np.full(6, np.float32(0.02)))
    assert rig.target_names == ["poke", "lift"]
    assert [p.default for p in rig.params] == [0.25, 0.0]
    assert {k: v.tolist() for k, v in rig.face_groups.items()} == {
        "primitive:quads/0": [0, 1], "M_Left": [0, 1], "primitive:quads/1": [2, 3], "M_Right": [2, 3]}
    # the same document as .gltf with an external (percent-encoded) .bin, and with a data URI
    for data_uri in (False, True):
        again = load_gltf(b.gltf(tmp_path / f"feat_{data_uri}.gltf", data_uri=data_uri))
        assert_same_mesh(rig, again)


def test_gltf_u16_u32_indices_and_shared_vertices(tmp_path: Path) -> None:
    b = GltfBuilder()
    pos, uv, faces = quad_prims(b)
    pa, ua = b.array(pos, "VEC3", min=pos.min(0).tolist(), max=pos.max(0).tolist()), b.array(uv, "VEC2")
    prims = [
        {"attributes": {"POSITION": pa, "TEXCOORD_0": ua}, "indices": b.array(faces[:2].astype(np.uint16).ravel(),
                                                                                "SCALAR")},
        {"attributes": {"POSITION": pa, "TEXCOORD_0": ua}, "indices": b.array(faces[2:].astype(np.uint32).ravel(),
                                                                                "SCALAR")},
    ]
    b.mesh(prims)
    rig = load_gltf(b.glb(tmp_path / "shared.glb"))
    assert len(rig.vertices) == 8  # both primitives use the same accessors: vertices are not duplicated
    np.testing.assert_array_equal(rig.faces, faces)
    assert rig.target_names == [] and rig.params == []


def test_gltf_several_meshes_need_a_choice(tmp_path: Path) -> None:
    b = GltfBuilder()
    pos, uv, faces = quad_prims(b)
    for name, sl in (("left", slice(0, 4)), ("right", slice(4, 8))):
        attrs = {"POSITION": b.array(pos[sl], "VEC3"), "TEXCOORD_0": b.array(uv[sl], "VEC2")}
        b.mesh([{"attributes": attrs, "indices": b.array(faces[:2].astype(np.uint16).ravel(), "SCALAR")}], name=name)
    path = b.glb(tmp_path / "two.glb")
    with pytest.raises(RigError, match=r"2 meshes \(left, right\); say which one"):
        load_gltf(path)
    right = load_gltf(path, mesh="right")
    np.testing.assert_array_equal(right.vertices, pos[4:])
    assert right.name == "right" and list(right.face_groups) == ["primitive:right/0"]
    np.testing.assert_array_equal(load_gltf(path, mesh=0).vertices, pos[:4])


def test_gltf_single_node_transform_applied(tmp_path: Path) -> None:
    rig = grid_rig()
    path = save_gltf(rig, tmp_path / "grid.glb")
    raw = path.read_bytes()
    n = struct.unpack_from("<I", raw, 12)[0]
    doc = json.loads(raw[20:20 + n])
    doc["nodes"][0]["translation"] = [0.0, 0.5, 0.0]
    doc["nodes"][0]["scale"] = [2.0, 2.0, 2.0]
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = raw[20 + n:]
    moved = tmp_path / "moved.glb"
    moved.write_bytes(struct.pack("<4sII", b"glTF", 2, 20 + len(js) + len(body)) + struct.pack("<II", len(js),
                      0x4E4F534A) + js + body)
    back = load_gltf(moved)
    np.testing.assert_allclose(back.vertices, rig.vertices * 2 + [0, 0.5, 0], atol=1e-12)
    np.testing.assert_allclose(back.deltas, rig.deltas * 2, atol=1e-9)
    # a mirroring transform keeps the triangles facing outwards
    doc["nodes"][0]["scale"] = [-1.0, 1.0, 1.0]
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    moved.write_bytes(struct.pack("<4sII", b"glTF", 2, 20 + len(js) + len(body)) + struct.pack("<II", len(js),
                      0x4E4F534A) + js + body)
    back = load_gltf(moved)
    n0 = rig.vertex_normals()
    n1 = back.vertex_normals()
    np.testing.assert_allclose(n1, n0 * [-1, 1, 1], atol=1e-9)


def test_gltf_missing_target_names_warns(tmp_path: Path) -> None:
    rig = grid_rig()
    path = save_gltf(rig, tmp_path / "grid.gltf")
    doc = json.loads(path.read_text())
    del doc["meshes"][0]["extras"]
    path.write_text(json.dumps(doc))
    with pytest.warns(UserWarning, match="naming them target_0..target_1"):
        back = load_gltf(path)
    assert back.target_names == ["target_0", "target_1"]
    np.testing.assert_array_equal(back.deltas, rig.deltas)


def _edit_gltf(tmp_path: Path, edit) -> Path:
    path = save_gltf(grid_rig(), tmp_path / "grid.gltf")
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    return path


def test_gltf_bad_mode(tmp_path: Path) -> None:
    path = _edit_gltf(tmp_path, lambda d: d["meshes"][0]["primitives"][0].update(mode=5))
    with pytest.raises(RigError, match=r"mode 5 \(TRIANGLE_STRIP\); only TRIANGLES \(4\)"):
        load_gltf(path)


def test_gltf_missing_uvs(tmp_path: Path) -> None:
    path = _edit_gltf(tmp_path, lambda d: d["meshes"][0]["primitives"][0]["attributes"].pop("TEXCOORD_0"))
    with pytest.raises(RigError, match="missing UVs.*no TEXCOORD_0"):
        load_gltf(path)


def test_gltf_target_count_differs(tmp_path: Path) -> None:
    def edit(d: dict) -> None:
        acc = d["accessors"][d["meshes"][0]["primitives"][0]["targets"][1]["POSITION"]]
        acc["count"] -= 3
    path = _edit_gltf(tmp_path, edit)
    with pytest.raises(RigError, match=r"target 'shift_x' has 46 vertices but the neutral mesh has 49"):
        load_gltf(path)


def test_gltf_other_errors(tmp_path: Path) -> None:
    path = _edit_gltf(tmp_path, lambda d: d.update(extensionsRequired=["KHR_draco_mesh_compression"]))
    with pytest.raises(RigError, match="KHR_draco_mesh_compression"):
        load_gltf(path)
    bad = tmp_path / "junk.glb"
    bad.write_bytes(b"not a gltf at all")
    with pytest.raises(RigError, match="not a glTF file"):
        load_gltf(bad)
    path = _edit_gltf(tmp_path, lambda d: d["bufferViews"][0].update(byteLength=8))
    with pytest.raises(RigError, match="reads past the end of bufferView 0"):
        load_gltf(path)


# ================================================================================================
# OBJ
# ================================================================================================
def write_cylinder_obj(folder: Path, n: int = 8, rows: int = 4) -> tuple[Path, Path, dict]:
    """A cylinder side of quads (UV seam at u = 0/1) plus an n-gon cap with its own UV disc; 2 targets."""
    ang = 2 * np.pi * np.arange(n) / n
    hs = np.linspace(0.0, 0.1, rows)
    ring = np.stack([np.cos(ang), np.sin(ang)], 1) * 0.05
    pos = np.array([[x, h, z] for h in hs for x, z in ring])
    lines = ["# cylinder", "mtllib none.mtl"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in pos.tolist()]
    # side UVs: (n + 1) columns per row, in the lower half of UV space (OBJ v up)
    side_vt = [(i / n * 0.9 + 0.05, 0.05 + 0.4 * r / (rows - 1)) for r in range(rows) for i in range(n + 1)]
    cap_vt = [(0.5 + 0.2 * math.cos(a), 0.75 + 0.2 * math.sin(a)) for a in ang.tolist()]
    lines += [f"vt {u!r} {w!r}" for u, w in side_vt + cap_vt]
    lines.append("usemtl side")
    for r in range(rows - 1):
        for i in range(n):
            v = [r * n + i, r * n + (i + 1) % n, (r + 1) * n + (i + 1) % n, (r + 1) * n + i]
            t = [r * (n + 1) + i, r * (n + 1) + i + 1, (r + 1) * (n + 1) + i + 1, (r + 1) * (n + 1) + i]
            # quads wound so that normals point outwards: (i, i+1) goes around, rows go up
            corners = [(v[k] + 1, t[k] + 1) for k in (0, 3, 2, 1)]
            lines.append("f " + " ".join(f"{a}/{b}" for a, b in corners))
    lines.append("usemtl cap")
    nv, nt = len(pos), len(side_vt) + len(cap_vt)
    top = [(rows - 1) * n + i for i in range(n)]
    cap_t = [len(side_vt) + i for i in range(n)]
    # the cap as one n-gon with negative (relative) indices and a normal index slot
    lines.append("f " + " ".join(f"{v - nv}/{t - nt}/1" for v, t in zip(top, cap_t, strict=True)))
    neutral = folder / "cyl.obj"
    neutral.write_text("\n".join(lines) + "\n")
    tdir = folder / "cyl_targets"
    tdir.mkdir()
    bulge = pos.copy()
    bulge[:, [0, 2]] *= 1.2
    lift = pos.copy()
    lift[pos[:, 1] > 0.09, 1] += 0.01
    for name, p in (("bulge", bulge), ("lift", lift)):
        (tdir / f"{name}.obj").write_text("\n".join(f"v {x!r} {y!r} {z!r}" for x, y, z in p.tolist()) + "\n")
    return neutral, tdir, {"pos": pos, "side_vt": side_vt, "cap_vt": cap_vt, "n": n, "rows": rows,
                           "bulge": bulge, "lift": lift}


def test_obj_set_seams_quads_ngons(tmp_path: Path) -> None:
    neutral, tdir, info = write_cylinder_obj(tmp_path)
    n, rows = info["n"], info["rows"]
    rig = load_obj_set(neutral, tdir)
    # side: rows x (n + 1) vertices (the seam column is split), cap: n more (split from the top ring)
    assert len(rig.vertices) == rows * (n + 1) + n
    assert len(rig.faces) == 2 * n * (rows - 1) + (n - 2)
    assert rig.target_names == ["bulge", "lift"]
    assert set(rig.face_groups) == {"side", "cap"}
    assert len(rig.face_groups["cap"]) == n - 2
    np.testing.assert_array_equal(rig.face_groups["side"], np.arange(2 * n * (rows - 1)))
    # every rig vertex: position, glTF UV (v' = 1 - v) and delta consistent with its OBJ source
    pos, all_vt = info["pos"], np.array(info["side_vt"] + info["cap_vt"])
    for vi in range(len(rig.vertices)):
        src = np.flatnonzero(np.abs(pos - rig.vertices[vi]).max(1) == 0)
        assert src.size == 1
        assert np.any(np.all(np.isclose(all_vt, [rig.uvs[vi, 0], 1 - rig.uvs[vi, 1]], atol=1e-12), axis=1))
        np.testing.assert_allclose(rig.deltas[0, vi], info["bulge"][src[0]] - pos[src[0]], atol=1e-7)
        np.testing.assert_allclose(rig.deltas[1, vi], info["lift"][src[0]] - pos[src[0]], atol=1e-7)
    # the seam: the same position appears with u = 0.05 and u = 0.95, both moved the same by "bulge"
    seam = np.flatnonzero(np.abs(rig.vertices - pos[0]).max(1) == 0)
    assert len(seam) == 2
    assert sorted(np.round(rig.uvs[seam, 0], 6)) == [0.05, 0.95]
    np.testing.assert_array_equal(rig.deltas[0, seam[0]], rig.deltas[0, seam[1]])
    # normals of the side point outwards (consistent winding after triangulation)
    nrm = rig.vertex_normals()
    side_v = np.unique(rig.faces[rig.face_groups["side"]])
    radial = rig.vertices[side_v][:, [0, 2]]
    assert (np.sum(nrm[side_v][:, [0, 2]] * radial, 1) > 0).all()
    # load_rig finds <stem>_targets/ by itself
    assert_same_mesh(rig, load_rig(neutral))


def test_obj_save_round_trip(tmp_path: Path) -> None:
    rig = grid_rig()
    save_obj_set(rig, tmp_path / "g.obj", tmp_path / "targets")
    back = load_rig(tmp_path / "g.obj")  # finds targets/
    np.testing.assert_array_equal(back.vertices, rig.vertices)
    np.testing.assert_allclose(back.uvs, rig.uvs, atol=1e-15)
    np.testing.assert_array_equal(back.faces, rig.faces)
    np.testing.assert_allclose(back.deltas, rig.deltas, atol=1e-9)
    assert back.target_names == sorted(rig.target_names)
    assert set(back.face_groups) == {"skin"}
    text = (tmp_path / "g.obj").read_text()
    assert "usemtl skin" in text and f"vt {0.05!r}" in text


def test_obj_errors(tmp_path: Path) -> None:
    neutral, tdir, info = write_cylinder_obj(tmp_path)
    (tdir / "short.obj").write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(RigError, match=r"target 'short' has 2 vertices but the neutral mesh has 32"):
        load_obj_set(neutral, tdir)
    (tdir / "short.obj").unlink()
    text = "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in info["pos"].tolist())
    (tdir / "broken.obj").write_text(text.replace("v 0.05", "v nan", 1))
    with pytest.raises(RigError, match=r"deltas contain NaN/inf: 'broken' \(2 vertices\)"):
        load_obj_set(neutral, tdir)
    no_uv = tmp_path / "nouv.obj"
    no_uv.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(RigError, match="missing UVs: 1 faces have no 'vt' index"):
        load_obj_set(no_uv, None)
    with pytest.raises(RigError, match=r"no targets folder .*nouv_targets.* and .*targets"):
        load_rig(no_uv)
    with pytest.raises(RigError, match="faces reference a vertex index out of range"):
        bad = tmp_path / "bad.obj"
        bad.write_text("v 0 0 0\nv 1 0 0\nvt 0 0\nf 1/1 2/1 7/1\n")
        load_obj_set(bad)


def test_save_obj_writes_vertices(tmp_path: Path) -> None:
    rig = grid_rig()
    moved = rig.deform(np.array([1.0, 1.0]))
    save_obj(rig, tmp_path / "m.obj", moved)
    back = load_obj_set(tmp_path / "m.obj")
    np.testing.assert_array_equal(back.vertices, moved)


# ================================================================================================
# rig JSON
# ================================================================================================
def test_rig_json_glb_with_mixes_and_rigid(tmp_path: Path) -> None:
    rig = grid_rig()
    (tmp_path / "mesh").mkdir()
    save_gltf(rig, tmp_path / "mesh" / "face.glb")
    doc = {
        "mesh": "mesh/face.glb",
        "params": [
            {"name": "both", "min": 0, "max": 1, "targets": {"bump": 1.0, "shift_x": 0.5}},
            {"name": "bump_only", "min": 0.2, "max": 1, "targets": {"bump": 1.0}},
            {"name": "head_ry", "min": -30, "max": 30, "rigid": "rotate_y"},
            {"name": "head_tx", "min": -0.05, "max": 0.05, "default": 0.01, "rigid": "translate_x"},
        ],
        "pivot": [0.0, 0.0, -0.1],
    }
    (tmp_path / "rig.json").write_text(json.dumps(doc))
    r = load_rig(tmp_path / "rig.json")
    assert r.param_names == ["both", "bump_only", "head_ry", "head_tx"]
    np.testing.assert_array_equal(r.defaults(), [0.0, 0.2, 0.0, 0.01])  # default: 0 clipped into the range
    np.testing.assert_array_equal(r.pivot, [0, 0, -0.1])
    theta = np.array([1.0, 0.2, 90.0, 0.0])
    expect = rig.vertices + 1.2 * rig.deltas[0].astype(np.float64) + 0.5 * rig.deltas[1].astype(np.float64)
    local = expect - r.pivot
    rot = np.column_stack([local[:, 2], local[:, 1], -local[:, 0]])  # +90 degrees about y: x -> -z, z -> x
    np.testing.assert_allclose(r.deform(theta), rot + r.pivot, atol=1e-9)
    theta = np.array([0.0, 0.2, 0.0, 0.03])
    np.testing.assert_allclose(r.deform(theta), rig.vertices + 0.2 * rig.deltas[0] + [0.03, 0, 0], atol=1e-9)


def test_rig_json_obj_mesh(tmp_path: Path) -> None:
    neutral, tdir, _ = write_cylinder_obj(tmp_path)
    tdir.rename(tmp_path / "shapes")
    (tmp_path / "rig.json").write_text(json.dumps({
        "mesh": "cyl.obj", "targets_dir": "shapes",
        "params": [{"name": "grow", "targets": {"bulge": 1.0, "lift": -1.0}}]}))
    r = load_rig_json(tmp_path / "rig.json")
    base = load_obj_set(neutral, tmp_path / "shapes")
    assert r.param_names == ["grow"]
    np.testing.assert_allclose(r.deform(np.array([1.0])), base.vertices + base.deltas[0] - base.deltas[1], atol=1e-12)
    # without params: one control per target
    (tmp_path / "plain.json").write_text(json.dumps({"mesh": "cyl.obj", "targets_dir": "shapes"}))
    assert load_rig_json(tmp_path / "plain.json").param_names == ["bulge", "lift"]


def test_save_rig_json_round_trip(tmp_path: Path) -> None:
    rig = grid_rig().with_params([
        Param("mix", 0, 1, 0.1, {"bump": 0.7, "shift_x": 0.3}),
        Param("ry", -20, 20, 0, rigid="rotate_y"),
    ])
    rig.pivot = np.array([0.0, 0.01, -0.05])
    for mesh in ("assets/face.glb", "assets/face.obj"):
        out = save_rig_json(rig, tmp_path / "shot" / "rig.json", f"../{mesh}", write_mesh=True)
        doc = json.loads(out.read_text())
        assert doc["mesh"] == f"../{mesh}"
        assert doc["params"][1] == {"name": "ry", "min": -20.0, "max": 20.0, "default": 0.0, "rigid": "rotate_y"}
        back = load_rig(out)
        assert [(p.name, p.min, p.max, p.default, dict(p.targets), p.rigid) for p in back.params] == [
            (p.name, p.min, p.max, p.default, dict(p.targets), p.rigid) for p in rig.params]
        np.testing.assert_array_equal(back.pivot, rig.pivot)
        theta = np.array([0.8, 12.0])
        np.testing.assert_allclose(back.deform(theta), rig.deform(theta), atol=1e-9)
    assert doc["targets_dir"] == "../assets/face_targets"


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ([{"name": "a", "targets": {"nope": 1}}], r"control 'a' names unknown target\(s\) 'nope'"),
        ([{"name": "a", "targets": {"bump": 1}}, {"name": "a", "targets": {"shift_x": 1}}],
         "duplicate control names: 'a'"),
        ([{"name": "r", "max": 10, "rigid": "rotate_y"}], "a rigid control needs 'min'"),
        ([{"name": "r", "min": -1, "max": 1, "rigid": "spin"}], "unknown rigid kind 'spin'"),
        ([{"name": "a", "target": {"bump": 1}}], "unknown key\\(s\\) 'target'"),
        ([{"name": "a", "targets": {"bump": 1}, "rigid": "rotate_x"}], "both 'targets' and 'rigid'"),
        ([{"name": "a"}], "drives nothing"),
        ([{"name": "a", "min": 0, "max": 1, "default": 2, "targets": {"bump": 1}}],
         r"default 2.0 is outside \[0.0, 1.0\]"),
        ([{"name": "a", "min": 1, "max": 0, "targets": {"bump": 1}}], "min 1.0 must be below max 0.0"),
        ([{"name": "a", "min": "x", "targets": {"bump": 1}}], "'min' must be a finite number"),
        ([{"name": "r1", "min": -1, "max": 1, "rigid": "rotate_x"}, {"name": "r2", "min": -1, "max": 1,
                                                                      "rigid": "rotate_x"}],
         "a second control drives rotate_x"),
    ],
)
def test_rig_json_bad_params(tmp_path: Path, params: list, message: str) -> None:
    save_gltf(grid_rig(), tmp_path / "face.glb")
    (tmp_path / "rig.json").write_text(json.dumps({"mesh": "face.glb", "params": params}))
    with pytest.raises(RigError, match=message) as info:
        load_rig(tmp_path / "rig.json")
    assert "rig.json" in str(info.value)


def test_rig_json_bad_files(tmp_path: Path) -> None:
    (tmp_path / "a.json").write_text('{"mesh": "face.glb", ')
    with pytest.raises(RigError, match="not valid JSON.*line 1"):
        load_rig(tmp_path / "a.json")
    (tmp_path / "b.json").write_text(json.dumps({"mesh": "missing.glb"}))
    with pytest.raises(RigError, match="mesh file .*missing.glb does not exist"):
        load_rig(tmp_path / "b.json")
    save_gltf(grid_rig(), tmp_path / "face.glb")
    (tmp_path / "c.json").write_text(json.dumps({"mesh": "face.glb", "pivot": [0, 0]}))
    with pytest.raises(RigError, match=r"'pivot' must be \[x, y, z\]"):
        load_rig(tmp_path / "c.json")
    (tmp_path / "d.txt").write_text("x")
    with pytest.raises(RigError, match="unknown rig file type '.txt'"):
        load_rig(tmp_path / "d.txt")
    with pytest.raises(RigError, match="does not exist"):
        load_rig(tmp_path / "nothing.glb")


# ================================================================================================
# validation
# ================================================================================================
def test_validate_accepts_grid() -> None:
    validate_rig(grid_rig(), "grid")


def test_uvs_outside_unit_square() -> None:
    rig = grid_rig()
    rig.uvs[[0, 5, 9], 0] = [-0.2, 1.1, 1.05]
    with pytest.raises(RigError, match=r"grid: 3 vertices have UVs outside \[0, 1\] by up to 0.2"):
        validate_rig(rig, "grid")


def test_uv_overlap_reports_region_and_groups() -> None:
    a = grid_rig(6, (0.05, 0.05, 0.45, 0.45))
    b = grid_rig(6, (0.30, 0.30, 0.70, 0.70))
    n = len(a.vertices)
    rig = Rig(np.r_[a.vertices, b.vertices + [0.2, 0, 0]], np.r_[a.uvs, b.uvs], np.r_[a.faces, b.faces + n],
              a.target_names, np.concatenate([a.deltas, b.deltas], 1), a.params,
              face_groups={"M_A": np.arange(len(a.faces)), "M_B": np.arange(len(b.faces)) + len(a.faces)})
    with pytest.raises(RigError, match="UVs are not one-to-one") as info:
        validate_rig(rig, "two.glb")
    msg = str(info.value)
    assert "face groups: M_A, M_B" in msg and "1 region(s)" in msg
    assert re.search(r"u \[0\.(2998|3000), 0\.(4502|4500)\] x v \[0\.(2998|3000), 0\.(4502|4500)\]", msg), msg
    rep = uv_overlap(rig.uvs, rig.faces, 1024)
    (texels, (u0, v0, u1, v1)), = rep.regions
    np.testing.assert_allclose([u0, v0, u1, v1], [0.30, 0.30, 0.45, 0.45], atol=2 / 1024)
    assert abs(texels - (0.15 * 1024) ** 2) < 2 * 0.15 * 1024 * 2
    # the triangles involved: those of A whose UVs reach past 0.3 and those of B below 0.45
    fa = rep.triangles[rep.triangles < len(a.faces)]
    fb = rep.triangles[rep.triangles >= len(a.faces)]
    assert rig.uvs[rig.faces[fa]].max(axis=(1, 2)).min() > 0.3
    assert rig.uvs[rig.faces[fb]].min(axis=(1, 2)).max() < 0.45
    assert len(fa) > 0 and len(fb) > 0


def test_mirrored_islands_ok_unless_overlapping() -> None:
    left = grid_rig(5, (0.05, 0.1, 0.45, 0.9))
    right = grid_rig(5, (0.05, 0.1, 0.45, 0.9))
    mirrored_uv = right.uvs.copy()
    mirrored_uv[:, 0] = 1.0 - mirrored_uv[:, 0]  # mirror into the right half: negative UV area
    n = len(left.vertices)

    def pair(uv2: np.ndarray) -> Rig:
        return Rig(np.r_[left.vertices, right.vertices * [-1, 1, 1]], np.r_[left.uvs, uv2],
                   np.r_[left.faces, right.faces + n], [], np.zeros((0, 2 * n, 3)), [])

    validate_rig(pair(mirrored_uv), "mirrored")
    # symmetric UVs shared by both halves (the classic mirrored face): not one-to-one
    with pytest.raises(RigError, match="not one-to-one"):
        validate_rig(pair(right.uvs), "shared")


def test_raster_fill_rule_is_exact() -> None:
    """A triangulation of the unit square covers every texel exactly once, shared edges and ties included."""
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(3)
    for trial in range(5):
        pts = np.r_[rng.random((200, 2)), [[0, 0], [1, 0], [0, 1], [1, 1]], rng.integers(0, 33, (60, 2)) / 32]
        pts = np.unique(pts, axis=0)
        tri = Delaunay(pts).simplices
        flip = rng.random(len(tri)) < 0.5
        tri[flip] = tri[flip][:, [0, 2, 1]]
        for grid in (64, 1024):
            cov, _ = uv_coverage(pts, tri, grid)
            assert cov.min() == 1 and cov.max() == 1, (trial, grid)


def test_degenerate_uv_triangles() -> None:
    rig = grid_rig(10)
    flat = rig.uvs.copy()
    flat[:, 1] = 0.5  # every triangle has zero UV area
    bad = Rig(rig.vertices, flat, rig.faces, rig.target_names, rig.deltas, rig.params)
    with pytest.raises(RigError, match=r"200 of 200 triangles \(100.00%\) have zero UV area"):
        validate_rig(bad, "flat")


def test_few_degenerate_triangles_tolerated() -> None:
    rig = grid_rig(10)
    # an extra sliver triangle with zero UV area on the border does not fail validation
    faces = np.r_[rig.faces, [[0, 1, 2]]]
    uv = rig.uvs
    e1, e2 = uv[1] - uv[0], uv[2] - uv[0]
    assert abs(e1[0] * e2[1] - e1[1] * e2[0]) < 1e-12  # three points of the first row: collinear
    validate_rig(Rig(rig.vertices, uv, faces, rig.target_names, rig.deltas, rig.params), "sliver")


def test_nans_named() -> None:
    rig = grid_rig()
    for attr, what in (("vertices", "vertex positions"), ("uvs", "UVs")):
        r = grid_rig()
        getattr(r, attr)[[3, 7], 0] = np.nan
        with pytest.raises(RigError, match=f"{what} contain NaN/inf at 2 vertices \\(3, 7\\)"):
            validate_rig(r, "x")
    rig.deltas[1, 4, 2] = np.inf
    with pytest.raises(RigError, match=r"deltas contain NaN/inf: 'shift_x' \(1 vertices\)"):
        validate_rig(rig, "x")


def test_faces_out_of_range_and_shapes() -> None:
    rig = grid_rig()
    rig.faces[[2, 4], 1] = len(rig.vertices) + 5
    with pytest.raises(RigError, match=r"2 faces index vertices out of range \[0, 49\) \(faces 2, 4"):
        validate_rig(rig, "x")
    rig = grid_rig()
    rig.uvs = rig.uvs[:10]
    with pytest.raises(RigError, match=r"missing or mismatched UVs: expected \(49, 2\)"):
        validate_rig(rig, "x")


def test_validate_params_and_targets() -> None:
    rig = grid_rig()
    rig.params.append(Param("bump", 0, 1, 0, {"bump": 1.0}))
    with pytest.raises(RigError, match="duplicate control names: 'bump'"):
        validate_rig(rig, "x")
    rig = grid_rig()
    rig.params[0] = Param("bump", 0, 1, 0, {"bumpy": 1.0})
    with pytest.raises(RigError, match=r"control 'bump' names unknown target\(s\) 'bumpy'"):
        validate_rig(rig, "x")
    rig = grid_rig()
    rig.target_names[1] = "bump"
    with pytest.raises(RigError, match="duplicate morph target names: 'bump'"):
        validate_rig(rig, "x")
    rig = grid_rig()
    rig.deltas = rig.deltas[:, :40]
    with pytest.raises(RigError, match=r"deltas must be \(2, 49, 3\)"):
        validate_rig(rig, "x")


def test_uv_islands() -> None:
    a = grid_rig(3, (0.0, 0.0, 0.4, 0.4))
    n = len(a.vertices)
    faces = np.r_[a.faces, a.faces + n]
    labels = uv_islands(faces, 2 * n)
    assert labels.max() == 1
    assert (labels[: len(a.faces)] == 0).all() and (labels[len(a.faces):] == 1).all()


# ================================================================================================
# the ICT face (skipped when ../shared is absent)
# ================================================================================================
@pytest.fixture(scope="module")
def ict(ict_path: Path) -> Rig:
    return load_rig(ict_path)


@pytest.mark.ict
def test_ict_loads_and_validates(ict: Rig) -> None:
    assert ict.vertices.shape == (9547, 3) and ict.faces.shape == (18460, 3)
    assert len(ict.target_names) == 53 and len(ict.params) == 53
    assert {"jawOpen", "mouthSmile_L", "eyeBlink_R"} <= set(ict.target_names)
    assert all(p.min == 0 and p.max == 1 and p.default == 0 for p in ict.params)
    assert 0 <= ict.uvs.min() and ict.uvs.max() <= 1
    assert uv_overlap(ict.uvs, ict.faces) is None
    t0 = time.perf_counter()
    for _ in range(3):
        validate_rig(ict, "ict")
    assert (time.perf_counter() - t0) / 3 < 1.0  # ~0.07 s on the 2-core dev machine; lenient for slow CI


@pytest.mark.ict
def test_ict_jaw_open_deforms(ict: Rig) -> None:
    k = ict.target_names.index("jawOpen")
    theta = np.zeros(ict.n_params)
    theta[ict.param_names.index("jawOpen")] = 1.0
    moved = ict.deform(theta)
    np.testing.assert_array_equal(moved, ict.vertices + ict.deltas[k].astype(np.float64))
    theta[ict.param_names.index("jawOpen")] = 0.5
    np.testing.assert_array_equal(ict.deform(theta), ict.vertices + 0.5 * ict.deltas[k].astype(np.float64))
    v, d = ict.vertices, moved - ict.vertices
    chin = (np.abs(v[:, 0]) < 0.01) & (v[:, 1] > -0.10) & (v[:, 1] < -0.06) & (v[:, 2] > 0.07)
    forehead = (v[:, 1] > 0.06) & (np.abs(v[:, 0]) < 0.05)  # (the temples, |x| ~ 0.07, move ~1 mm)
    assert chin.sum() > 20 and forehead.sum() > 100
    assert d[chin, 1].mean() < -0.02  # the chin drops by centimetres
    assert np.abs(d[forehead]).max() < 1e-4  # the forehead stays


@pytest.mark.ict
def test_ict_matches_trimesh(ict: Rig, ict_path: Path) -> None:
    trimesh = pytest.importorskip("trimesh")
    (geom,) = trimesh.load(ict_path, process=False).geometry.values()
    np.testing.assert_array_equal(np.asarray(geom.vertices, dtype=np.float64), ict.vertices)
    np.testing.assert_array_equal(geom.faces, ict.faces)


@pytest.mark.ict
def test_ict_glb_round_trip(ict: Rig, tmp_path: Path) -> None:
    back = load_gltf(save_gltf(ict, tmp_path / "ict.glb"))
    assert_same_mesh(ict, back)
