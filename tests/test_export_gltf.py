"""glTF export onto the studio's own rig: the source file's nodes, materials, textures and images kept, the
animation added, the first frame and fps recorded. Read back with trimesh and with a reader written here."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cli_helpers import run
from primitex.rig import load_rig, save_gltf
from primitex.rig.model import Param
from primitex.synth import make_head

FRAMES = [1001, 1002, 1004, 1007]
FPS = 25.0



def read_gltf_file(path: Path) -> tuple[dict, bytes]:
    """(JSON, buffer 0) of a .glb or a .gltf with an external .bin."""
    data = path.read_bytes()
    if data[:4] == b"glTF":
        n = struct.unpack_from("<I", data, 12)[0]
        doc = json.loads(data[20:20 + n])
        return doc, data[20 + n + 8:]
    doc = json.loads(data)
    return doc, (path.parent / doc["buffers"][0]["uri"]).read_bytes()


def accessor(doc: dict, blob: bytes, i: int) -> np.ndarray:
    a = doc["accessors"][i]
    assert a["componentType"] == 5126
    n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[a["type"]]
    v = doc["bufferViews"][a["bufferView"]]
    start = v.get("byteOffset", 0) + a.get("byteOffset", 0)
    stride = v.get("byteStride") or 4 * n
    rows = [np.frombuffer(blob, "<f4", n, start + r * stride) for r in range(a["count"])]
    return np.array(rows, dtype=np.float64).reshape(a["count"], n)


def trs_matrix(node: dict) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(node.get("rotation", [0, 0, 0, 1])).as_matrix() * np.array(node.get("scale",
                                                                                                   [1, 1, 1]))
    m[:3, 3] = node.get("translation", [0, 0, 0])
    return m


@pytest.fixture(scope="module")
def studio(tmp_path_factory) -> dict:
    """A studio's glTF: a parent node (moved, turned, scaled) over the face's node, a locator child, a material
    with a base-colour texture whose image is a separate PNG file; and a rig JSON on it with head controls."""
    d = tmp_path_factory.mktemp("studio")
    head = make_head()
    blend = head.with_params([p for p in head.params if p.rigid is None])
    rng = np.random.default_rng(0)
    tex = rng.uniform(0, 1, (16, 16, 3)).astype(np.float32)
    save_gltf(blend, d / "made.gltf", texture=tex)
    doc = json.loads((d / "made.gltf").read_text())
    blob = bytearray((d / "made.bin").read_bytes())
    img_view = doc["bufferViews"][doc["images"][0]["bufferView"]]
    png = bytes(blob[img_view["byteOffset"]:img_view["byteOffset"] + img_view["byteLength"]])
    (d / "face_albedo.png").write_bytes(png)
    doc["images"] = [{"uri": "face_albedo.png", "name": "albedo"}]
    doc["materials"][0]["name"] = "face_skin_MAT"
    doc["nodes"] = [{"name": "rig_root", "translation": [0.3, 1.2, -0.5],
                     "rotation": Rotation.from_euler("y", 25, degrees=True).as_quat().tolist(),
                     "scale": [1.5, 1.5, 1.5], "children": [1, 2]},
                    {"name": "face_geo", "mesh": 0, "translation": [0.0, 0.02, 0.01]},
                    {"name": "jaw_locator", "translation": [0.0, -0.05, 0.04]}]
    doc["scenes"] = [{"name": "studio", "nodes": [0]}]
    doc["buffers"][0]["uri"] = "face.bin"
    (d / "face.gltf").write_text(json.dumps(doc))
    (d / "face.bin").write_bytes(bytes(blob))
    (d / "made.gltf").unlink()
    (d / "made.bin").unlink()
    rig0 = load_rig(d / "face.gltf")
    params = [Param(t, 0.0, 1.0, 0.0, {t: 1.0}) for t in rig0.target_names]
    params += [Param("head_ry", -20, 20, 0, rigid="rotate_y"), Param("head_rx", -10, 10, 0, rigid="rotate_x"),
               Param("head_tx", -0.02, 0.02, 0, rigid="translate_x")]
    pivot = rig0.vertices.mean(axis=0)
    rig_doc = {"mesh": "face.gltf", "pivot": pivot.tolist(),
               "params": [{"name": p.name, "min": p.min, "max": p.max,
                           **({"rigid": p.rigid} if p.rigid else {"targets": dict(p.targets)})} for p in params]}
    (d / "rig.json").write_text(json.dumps(rig_doc))
    rig = load_rig(d / "rig.json")
    thetas = {f: rng.uniform(rig.lower, rig.upper) for f in FRAMES}
    (d / "result.json").write_text(json.dumps({"params": rig.param_names,
                                               "frames": {str(f): rig.params_to_dict(thetas[f]) for f in FRAMES}}))
    return {"dir": d, "rig": rig, "thetas": thetas, "png": png, "tex": tex}


@pytest.mark.parametrize("name", ["anim.glb", "anim.gltf"])
def test_export_keeps_the_studio_file_and_animates_it(studio, tmp_path, name) -> None:
    d, rig, thetas = studio["dir"], studio["rig"], studio["thetas"]
    out = tmp_path / name
    rc, _, se = run(["export", d / "result.json", "--rig", d / "rig.json", "--fps", FPS, "--out", out])
    assert rc == 0, se
    doc, blob = read_gltf_file(out)
    src = json.loads((d / "face.gltf").read_text())
    # the hierarchy, names, material and the image's bytes, all kept
    assert [n.get("name") for n in doc["nodes"]] == ["rig_root", "face_geo", "jaw_locator"]
    assert doc["nodes"][0]["children"] == [1, 2] and doc["scenes"] == src["scenes"]
    assert doc["materials"] == src["materials"] and doc["textures"] == src["textures"]
    view = doc["bufferViews"][doc["images"][0]["bufferView"]]
    assert blob[view["byteOffset"]:view["byteOffset"] + view["byteLength"]] == studio["png"]
    assert doc["images"][0]["mimeType"] == "image/png" and doc["images"][0]["name"] == "albedo"
    # glTF time starts at 0: the first frame and the rate are recorded
    anim = doc["animations"][0]
    assert anim["extras"]["primitex"]["first_frame"] == FRAMES[0] and anim["extras"]["primitex"]["fps"] == FPS
    paths = {ch["target"]["path"]: anim["samplers"][ch["sampler"]] for ch in anim["channels"]}
    assert {ch["target"]["node"] for ch in anim["channels"]} == {1}
    times = accessor(doc, blob, paths["weights"]["input"])[:, 0]
    np.testing.assert_allclose(times, (np.array(FRAMES) - FRAMES[0]) / FPS, atol=1e-6)
    # glTF's own semantics reproduce the rig: world = parent @ animated local @ (mesh + weights . deltas)
    prim = doc["meshes"][0]["primitives"][0]
    pos = accessor(doc, blob, prim["attributes"]["POSITION"])
    deltas = np.array([accessor(doc, blob, t["POSITION"]) for t in prim["targets"]])
    weights = accessor(doc, blob, paths["weights"]["output"]).reshape(len(FRAMES), -1)
    trans = accessor(doc, blob, paths["translation"]["output"])
    rot = accessor(doc, blob, paths["rotation"]["output"])
    parent = trs_matrix(doc["nodes"][0])
    for i, f in enumerate(FRAMES):
        local = trs_matrix({**doc["nodes"][1], "translation": trans[i], "rotation": rot[i]})
        world = parent @ local
        v = pos + np.tensordot(weights[i], deltas, axes=1)
        got = v @ world[:3, :3].T + world[:3, 3]
        np.testing.assert_allclose(got, rig.deform(thetas[f]), atol=2e-5)


def test_trimesh_reads_the_export_with_its_hierarchy_and_texture(studio, tmp_path) -> None:
    trimesh = pytest.importorskip("trimesh")
    d = studio["dir"]
    out = tmp_path / "anim.glb"
    assert run(["export", d / "result.json", "--rig", d / "rig.json", "--out", out])[0] == 0
    scene = trimesh.load(out, force="scene")
    assert {"rig_root", "face_geo", "jaw_locator"} <= set(scene.graph.nodes)
    assert scene.graph.transforms.parents["face_geo"] == "rig_root"
    (geom,) = scene.geometry.values()
    image = geom.visual.material.baseColorTexture
    assert image is not None and image.size == (16, 16)
    got = np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0
    np.testing.assert_allclose(got, studio["tex"], atol=1 / 255 + 1e-6)


def test_bare_export_and_a_source_of_another_rig(studio, tmp_path) -> None:
    d = studio["dir"]
    out = tmp_path / "bare.glb"
    rc, _, se = run(["export", d / "result.json", "--rig", d / "rig.json", "--bare", "--out", out])
    assert rc == 0, se
    doc, _ = read_gltf_file(out)
    assert len(doc["nodes"]) == 1 and "images" not in doc  # the bare mesh, as before
    assert doc["animations"][0]["extras"]["primitex"]["first_frame"] == FRAMES[0]


def test_the_service_exports_onto_the_sessions_own_rig(studio, tmp_path, monkeypatch) -> None:
    from primitex.camera import Camera, camera_to_dict, look_at
    from primitex.plates import write_image
    from service_helpers import inprocess_client

    d, rig = studio["dir"], studio["rig"]
    cam = Camera(320, 180, 300.0, 300.0, 160.0, 90.0, look_at(rig.vertices.mean(0) + [0, 0, 1.0], rig.vertices.mean(0)))
    (d / "camera.json").write_text(json.dumps(camera_to_dict(cam)))
    with inprocess_client(monkeypatch, tmp_path / "data", allow_roots=[d]) as c:
        r = c.post("/v1/sessions", json={"name": "studio", "rig_path": str(d / "rig.json"),
                                         "camera_path": str(d / "camera.json")})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        for f in FRAMES:  # plates to solve against (the hold backend solves nothing: it reports the key's values)
            write_image(d / "plates" / f"plate.{f:04d}.exr", np.full((180, 320, 3), 0.5, np.float32))
        r = c.post(f"/v1/sessions/{sid}/plates", json={"pattern": str(d / "plates" / "plate.####.exr"),
                                                       "frames": ",".join(map(str, FRAMES))})
        assert r.status_code == 200, r.text
        key = rig.params_to_dict(studio["thetas"][FRAMES[0]])
        assert c.put(f"/v1/sessions/{sid}/keys/{FRAMES[0]}", json=key).status_code == 200
        assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]}).status_code == 202
        c.app.state.service.backend.finish(0)
        r = c.get(f"/v1/sessions/{sid}/result", params={"format": "gltf"})
        assert r.status_code == 200, r.text
    (tmp_path / "s.glb").write_bytes(r.content)
    doc, _ = read_gltf_file(tmp_path / "s.glb")
    assert [n.get("name") for n in doc["nodes"]] == ["rig_root", "face_geo", "jaw_locator"]
    assert doc["materials"][0]["name"] == "face_skin_MAT" and len(doc["images"]) == 1
    assert doc["animations"][0]["extras"]["primitex"]["first_frame"] == FRAMES[0]


def test_a_mesh_node_with_a_matrix_is_animated_as_trs(studio, tmp_path) -> None:
    """glTF forbids `matrix` on an animated node: the copy gives the node the same transform as TRS."""
    import shutil

    d, rig, thetas = studio["dir"], studio["rig"], studio["thetas"]
    src = tmp_path / "src"
    shutil.copytree(d, src)
    doc = json.loads((src / "face.gltf").read_text())
    node = doc["nodes"][1]
    m = trs_matrix({"translation": node["translation"],
                    "rotation": Rotation.from_euler("x", 10, degrees=True).as_quat().tolist()})
    doc["nodes"][1] = {"name": "face_geo", "mesh": 0, "matrix": m.T.ravel().tolist()}  # column-major
    (src / "face.gltf").write_text(json.dumps(doc))
    rig = load_rig(src / "rig.json")  # the same rig with the face turned 10 degrees under its parent
    out = tmp_path / "anim.glb"
    rc, _, se = run(["export", src / "result.json", "--rig", src / "rig.json", "--out", out])
    assert rc == 0, se
    got, blob = read_gltf_file(out)
    face = got["nodes"][1]
    assert "matrix" not in face and np.allclose(trs_matrix(face), m, atol=1e-9)
    anim = got["animations"][0]
    paths = {ch["target"]["path"]: anim["samplers"][ch["sampler"]] for ch in anim["channels"]}
    trans = accessor(got, blob, paths["translation"]["output"])
    rot = accessor(got, blob, paths["rotation"]["output"])
    prim = got["meshes"][0]["primitives"][0]
    pos = accessor(got, blob, prim["attributes"]["POSITION"])
    deltas = np.array([accessor(got, blob, t["POSITION"]) for t in prim["targets"]])
    weights = accessor(got, blob, paths["weights"]["output"]).reshape(len(FRAMES), -1)
    for i, f in enumerate(FRAMES):
        world = trs_matrix(got["nodes"][0]) @ trs_matrix({**face, "translation": trans[i], "rotation": rot[i]})
        v = pos + np.tensordot(weights[i], deltas, axes=1)
        np.testing.assert_allclose(v @ world[:3, :3].T + world[:3, 3], rig.deform(thetas[f]), atol=2e-5)
