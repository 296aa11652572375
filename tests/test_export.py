"""`primitex export`: CSV, Maya .anim and animated glTF from a result JSON (no GL needed)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import run
from primitex.rig import load_gltf_animation, load_rig, save_gltf, save_rig_json
from primitex.rig.model import Param, Rig
from primitex.synth import make_head

FRAMES = [1001, 1002, 1003, 1005, 1008]  # with holes: keys at the frame numbers, not at row indices



@pytest.fixture(scope="module")
def rigs(tmp_path_factory) -> dict:
    """A glTF rig (one control per target) and a rig JSON on the same mesh with a mixing control and rigid ones."""
    d = tmp_path_factory.mktemp("export_rig")
    head = make_head()
    blend_only = head.with_params([p for p in head.params if p.rigid is None])
    glb = save_gltf(blend_only, d / "head.glb")
    params = [
        Param("jawOpen", 0.0, 1.0, 0.0, {"jawOpen": 1.0}),
        Param("smile", 0.0, 1.0, 0.0, {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0}),
        Param("sneer", 0.0, 1.0, 0.1, {"noseSneer_L": 0.5, "noseSneer_R": 0.25}),
        Param("head_ry", -30.0, 30.0, 0.0, rigid="rotate_y"),
        Param("head_rx", -20.0, 20.0, 0.0, rigid="rotate_x"),
        Param("head_tx", -0.05, 0.05, 0.0, rigid="translate_x"),
        Param("head_tz", -0.05, 0.05, 0.0, rigid="translate_z"),
    ]
    mixed = Rig(head.vertices, head.uvs, head.faces, list(head.target_names), head.deltas, params,
                np.array([0.0, -0.09, -0.02]), dict(head.face_groups), "head")
    rig_json = save_rig_json(mixed, d / "rig.json", "head.glb")
    return {"glb": glb, "json": rig_json, "glb_rig": load_rig(glb), "json_rig": load_rig(rig_json), "dir": d}


def _result(rig: Rig, path: Path, seed: int = 0) -> tuple[Path, dict[int, np.ndarray]]:
    rng = np.random.default_rng(seed)
    thetas = {f: rng.uniform(rig.lower, rig.upper) for f in FRAMES}
    order = FRAMES[::-1]  # written out of order: exports sort by frame
    doc = {"params": rig.param_names,
           "frames": {str(f): rig.params_to_dict(thetas[f]) for f in order},
           "stats": {str(f): {"key": True} if f == FRAMES[0] else {"cost": {"64": 0.1}} for f in order}}
    path.write_text(json.dumps(doc))
    return path, thetas


def test_csv_has_a_header_and_one_sorted_row_per_frame(rigs, tmp_path) -> None:
    rig = rigs["json_rig"]
    res, thetas = _result(rig, tmp_path / "result.json")
    out = tmp_path / "result.csv"
    rc, so, se = run(["export", res, "--format", "csv", "--out", out])
    assert rc == 0, se
    rows = list(csv.reader(out.read_text().splitlines()))
    assert rows[0] == ["frame", *rig.param_names]
    assert [int(r[0]) for r in rows[1:]] == FRAMES
    for r in rows[1:]:
        assert np.array_equal(np.array([float(x) for x in r[1:]]), thetas[int(r[0])])  # exact round trip


def _parse_anim(text: str) -> tuple[list[str], list[dict]]:
    """A strict little reader of the animImport format: header lines, then curves."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    header = lines[:7]
    curves = []
    i = 7
    while i < len(lines):
        head = lines[i].rstrip(";").split()
        assert head[0] == "anim" and len(head) == 7, lines[i]
        assert lines[i + 1] == "animData {"
        curve = {"attr": head[1], "leaf": head[2], "node": head[3], "index": int(head[6]), "keys": []}
        i += 2
        while lines[i] != "keys {":
            k, v = lines[i].rstrip(";").split()
            curve[k] = v
            i += 1
        i += 1
        while lines[i] != "}":
            parts = lines[i].rstrip(";").split()
            assert lines[i].endswith(";") and parts[2:] == ["linear", "linear", "1", "1", "0"], lines[i]
            curve["keys"].append((float(parts[0]), float(parts[1])))
            i += 1
        assert lines[i + 1] == "}"
        i += 2
        curves.append(curve)
    return header, curves


# Maya's transform channels, as animExport writes them (full name, leaf name)
MAYA_CHANNELS = {"rotate_x": ("rotate.rotateX", "rotateX"), "rotate_y": ("rotate.rotateY", "rotateY"),
                 "translate_x": ("translate.translateX", "translateX"),
                 "translate_z": ("translate.translateZ", "translateZ")}


def test_anim_has_a_curve_per_control_with_a_key_per_frame(rigs, tmp_path) -> None:
    rig = rigs["json_rig"]
    res, thetas = _result(rig, tmp_path / "result.json", seed=1)
    out = tmp_path / "result.anim"
    rc, _, se = run(["export", res, "--format", "anim", "--rig", rigs["json"], "--out", out])
    assert rc == 0, se
    header, curves = _parse_anim(out.read_text())
    assert header == ["animVersion 1.1;", "mayaVersion 2024;", "timeUnit film;", "linearUnit cm;",
                      "angularUnit deg;", f"startTime {FRAMES[0]};", f"endTime {FRAMES[-1]};"]
    assert [c["index"] for c in curves] == list(range(rig.n_params))
    for j, c in enumerate(curves):
        p = rig.params[j]
        # head controls drive the node's own rotate/translate channels, in degrees and centimetres
        attr, leaf = MAYA_CHANNELS.get(p.rigid, (p.name, p.name))
        assert (c["attr"], c["leaf"], c["node"]) == (attr, leaf, "primitex_rig"), p.name
        assert c["input"] == "time" and c["weighted"] == "0"
        assert c["preInfinity"] == c["postInfinity"] == "constant"
        expected_output, scale = {"rotate": ("angular", 1.0), "translate": ("linear", 100.0)}.get(
            (p.rigid or "").split("_")[0], ("unitless", 1.0))
        assert c["output"] == expected_output, p.name
        assert [t for t, _ in c["keys"]] == FRAMES
        values = np.array([v for _, v in c["keys"]])
        assert np.allclose(values, [thetas[f][j] * scale for f in FRAMES], rtol=1e-8, atol=1e-9)


def test_anim_head_on_its_own_node_in_another_linear_unit(rigs, tmp_path) -> None:
    rig = rigs["json_rig"]
    res, thetas = _result(rig, tmp_path / "result.json", seed=5)
    out = tmp_path / "result.anim"
    rc, _, se = run(["export", res, "--rig", rigs["json"], "--out", out, "--node", "rig|ns:face_blendShape",
                     "--head-node", "ns:head_ctrl", "--linear-unit", "mm"])
    assert rc == 0, se
    header, curves = _parse_anim(out.read_text())
    assert header[3] == "linearUnit mm;"
    tx = rig.param_names.index("head_tx")
    for j, c in enumerate(curves):
        assert c["node"] == ("ns:head_ctrl" if rig.params[j].rigid else "rig|ns:face_blendShape")
    c = next(c for c in curves if c["attr"] == "translate.translateX")
    assert np.allclose([v for _, v in c["keys"]], [thetas[f][tx] * 1000.0 for f in FRAMES], rtol=1e-8)


# Maya's time units for frame rates: the animImport format's names (Maya help, "ANIM file format") and
# OpenMaya.MTime's "<rate>fps" units (the NTSC ones from Maya 2017)
MAYA_UNITS = {15: "game", 24: "film", 25: "pal", 30: "ntsc", 48: "show", 50: "palf", 60: "ntscf",
              23.976: "23.976fps", 24000 / 1001: "23.976fps", 23.98: "23.976fps", 29.97: "29.97fps", 59.94: "59.94fps",
              47.952: "47.952fps", 12: "12fps", 120: "120fps", 100: "100fps", 2: "2fps"}


@pytest.mark.parametrize("fps", list(MAYA_UNITS))
def test_anim_time_unit_is_the_maya_name(rigs, tmp_path, fps) -> None:
    res, _ = _result(rigs["glb_rig"], tmp_path / "result.json")
    out = tmp_path / "result.anim"
    rc, _, se = run(["export", res, "--out", out, "--fps", fps])
    assert rc == 0, se
    assert _parse_anim(out.read_text())[0][2] == f"timeUnit {MAYA_UNITS[fps]};"


@pytest.mark.parametrize("fps", [23.5, 23.99, 7, 14.985, 1000])
def test_anim_frame_rate_without_a_maya_unit_is_an_error(rigs, tmp_path, fps) -> None:
    res, _ = _result(rigs["glb_rig"], tmp_path / "result.json")
    rc, _, se = run(["export", res, "--out", tmp_path / "result.anim", "--fps", fps])
    assert rc == 2 and len(se.strip().splitlines()) == 1, se
    assert "no Maya time unit" in se and "24 (film)" in se and "23.976" in se
    assert not (tmp_path / "result.anim").exists()


def _rig_named(names: list[str]) -> Rig:
    head = make_head()
    params = [Param(n, 0.0, 1.0, 0.0, {t: 1.0}) for n, t in zip(names, head.target_names, strict=False)]
    return head.with_params(params)


def test_anim_controls_whose_maya_names_collide_are_an_error(tmp_path) -> None:
    rig = _rig_named(["Key 1", "Key_1"])
    res, _ = _result(rig, tmp_path / "result.json")
    rig_path = save_rig_json(rig, tmp_path / "rig.json", save_gltf(rig.with_params([]), tmp_path / "m.glb").name)
    rc, _, se = run(["export", res, "--out", tmp_path / "a.anim"])
    assert rc == 2 and "'Key 1'" in se and "'Key_1'" in se and "Key_1" in se, se
    rc, _, se = run(["export", res, "--rig", rig_path, "--out", tmp_path / "a.anim"])
    assert rc == 2 and "'Key 1'" in se and "'Key_1'" in se, se
    assert not (tmp_path / "a.anim").exists()


@pytest.mark.parametrize(("node", "written"), [("ns:face", "ns:face"), ("rig|ns:face", "rig|ns:face"),
                                               ("|rig|ns:sub:face", "|rig|ns:sub:face"), (":face", ":face"),
                                               ("face ctrl", "face_ctrl"), ("rig|face 2", "rig|face_2")])
def test_anim_keeps_namespaces_and_dag_paths(rigs, tmp_path, node, written) -> None:
    res, _ = _result(rigs["glb_rig"], tmp_path / "result.json")
    out = tmp_path / "result.anim"
    rc, _, se = run(["export", res, "--out", out, "--node", node])
    assert rc == 0, se
    assert {c["node"] for c in _parse_anim(out.read_text())[1]} == {written}


@pytest.mark.parametrize("node", ["", "rig||face", "face:", "ns::face"])
def test_anim_empty_node_names_are_an_error(rigs, tmp_path, node) -> None:
    res, _ = _result(rigs["glb_rig"], tmp_path / "result.json")
    rc, _, se = run(["export", res, "--out", tmp_path / "a.anim", "--node", node])
    assert rc == 2 and "--node" in se, se


@pytest.mark.parametrize("which", ["json", "glb"])
def test_gltf_animates_the_target_weights_of_every_frame(rigs, tmp_path, which) -> None:
    rig = rigs[f"{which}_rig"]
    res, thetas = _result(rig, tmp_path / "result.json", seed=2)
    out = tmp_path / "anim.glb"
    rc, _, se = run(["export", res, "--format", "gltf", "--rig", rigs[which], "--fps", 30, "--out", out])
    assert rc == 0, se
    times, weights = load_gltf_animation(out)
    assert np.allclose(times, (np.array(FRAMES) - FRAMES[0]) / 30.0)
    want = np.array([rig.target_weights(thetas[f]) for f in FRAMES])
    assert weights.shape == want.shape
    assert np.allclose(weights, want, atol=1e-6)
    if which == "json":  # the mixing control drives both smile targets
        j = rig.target_names.index("mouthSmile_L"), rig.target_names.index("mouthSmile_R")
        smile = [thetas[f][rig.param_names.index("smile")] for f in FRAMES]
        assert np.allclose(weights[:, j[0]], smile, atol=1e-6) and np.allclose(weights[:, j[1]], smile, atol=1e-6)
    copy = load_rig(out)  # a valid rig again: the same mesh and targets
    assert copy.target_names == rig.target_names
    assert np.allclose(copy.vertices, rig.vertices, atol=1e-6)


def test_gltf_node_animation_reproduces_the_rigid_head_motion(rigs, tmp_path) -> None:
    from scipy.spatial.transform import Rotation

    from primitex.export import _read_gltf_doc

    rig = rigs["json_rig"]
    res, thetas = _result(rig, tmp_path / "result.json", seed=3)
    out = tmp_path / "anim.glb"
    assert run(["export", res, "--format", "gltf", "--rig", rigs["json"], "--out", out])[0] == 0
    doc, blob, _ = _read_gltf_doc(out)

    def accessor(i: int) -> np.ndarray:
        a = doc["accessors"][i]
        v = doc["bufferViews"][a["bufferView"]]
        n = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[a["type"]]
        start = v.get("byteOffset", 0) + a.get("byteOffset", 0)
        return np.frombuffer(bytes(blob[start:start + 4 * n * a["count"]]), "<f4").reshape(a["count"], n)

    anim = doc["animations"][0]
    by_path = {ch["target"]["path"]: anim["samplers"][ch["sampler"]] for ch in anim["channels"]}
    assert set(by_path) == {"weights", "translation", "rotation"}
    trans, rot = accessor(by_path["translation"]["output"]), accessor(by_path["rotation"]["output"])
    for i, f in enumerate(FRAMES):
        blended = rig.blend(thetas[f])
        moved = blended @ Rotation.from_quat(rot[i]).as_matrix().T + trans[i]
        assert np.allclose(moved, rig.deform(thetas[f]), atol=1e-5)


def test_gltf_text_with_external_buffer(rigs, tmp_path) -> None:
    rig = rigs["json_rig"]
    res, thetas = _result(rig, tmp_path / "result.json", seed=4)
    out = tmp_path / "anim.gltf"
    rc, _, se = run(["export", res, "--rig", rigs["json"], "--out", out])
    assert rc == 0, se
    assert (tmp_path / "anim.bin").is_file()
    _, weights = load_gltf_animation(out)
    assert np.allclose(weights[-1], rig.target_weights(thetas[FRAMES[-1]]), atol=1e-6)


def test_bad_export_input_is_one_clear_line_and_exit_2(rigs, tmp_path) -> None:
    rig = rigs["json_rig"]
    res, _ = _result(rig, tmp_path / "result.json")

    def err(argv: list) -> str:
        rc, _, se = run(argv)
        assert rc == 2, se
        assert "Traceback" not in se
        lines = se.strip().splitlines()
        assert len(lines) == 1, se
        return lines[0]

    assert "--rig" in err(["export", res, "--format", "gltf", "--out", tmp_path / "a.glb"])
    assert "missing.json" in err(["export", tmp_path / "missing.json", "--format", "csv", "--out", tmp_path / "a.csv"])
    bad = tmp_path / "bad.json"
    bad.write_text('{"params": ["jawOpen"], "frames": {')
    assert "bad.json" in err(["export", bad, "--format", "csv", "--out", tmp_path / "a.csv"])
    bad.write_text(json.dumps({"params": ["jawOpen"], "frames": {"1001": {"jawOpen": "high"}}}))
    line = err(["export", bad, "--format", "csv", "--out", tmp_path / "a.csv"])
    assert "1001" in line and "jawOpen" in line
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"params": ["jawOpen", "tongueOut"],
                                 "frames": {"1001": {"jawOpen": 0.1, "tongueOut": 0.2}}}))
    assert "tongueOut" in err(["export", other, "--format", "gltf", "--rig", rigs["json"], "--out", tmp_path / "a.glb"])
    assert "--fps" in err(["export", res, "--format", "csv", "--fps", 0, "--out", tmp_path / "a.csv"])
    assert "--format" in err(["export", res, "--out", tmp_path / "a.txt"])
    assert "--format" in err(["export", res, "--format", "fbx", "--out", tmp_path / "a.fbx"])
    corrupt = tmp_path / "corrupt.glb"
    corrupt.write_bytes(b"glTF\x02\x00\x00\x00\xff\xfe\x80" * 8)
    line = err(["export", corrupt, "--format", "csv", "--out", tmp_path / "a.csv"])
    assert "corrupt.glb" in line and "not a result JSON" in line
    (tmp_path / "a.csv").mkdir()
    line = err(["export", res, "--format", "csv", "--out", tmp_path / "a.csv"])
    assert "a.csv is a folder" in line and ".tmp" not in line and ".part" not in line
    (tmp_path / "a.csv").rmdir()
    assert not list(tmp_path.glob("a.*"))
    bom = tmp_path / "bom.json"
    bom.write_bytes(b"\xef\xbb\xbf" + res.read_bytes())  # a byte-order mark, as some Windows editors write
    rc, _, se = run(["export", bom, "--format", "csv", "--out", tmp_path / "bom.csv"])
    assert rc == 0 and (tmp_path / "bom.csv").read_text() == _csv_of(res, tmp_path), se


def _csv_of(result, tmp_path) -> str:
    out = tmp_path / "plain.csv"
    rc, _, se = run(["export", result, "--format", "csv", "--out", out])
    assert rc == 0, se
    return out.read_text()
