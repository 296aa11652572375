"""`primitex export --format usd`: a UsdSkel character read back and evaluated by usd-core itself."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import run
from primitex.camera import CameraFile, look_at
from primitex.rig import load_rig, save_gltf, save_rig_json
from primitex.rig.model import Param, Rig
from primitex.synth import make_head

pxr = pytest.importorskip("pxr")
from pxr import Gf, Usd, UsdGeom, UsdSkel  # noqa: E402

FRAMES = [1001, 1002, 1003, 1005, 1008]  # with holes: samples at the frame numbers



@pytest.fixture(scope="module")
def rigs(tmp_path_factory) -> dict:
    """A glTF rig (blendshapes only) and a rig JSON with a mixing control and rigid head controls, off-origin pivot."""
    d = tmp_path_factory.mktemp("usd_rig")
    head = make_head()
    glb = save_gltf(head.with_params([p for p in head.params if p.rigid is None]), d / "head.glb")
    params = [
        Param("jawOpen", 0.0, 1.0, 0.0, {"jawOpen": 1.0}),
        Param("smile", 0.0, 1.0, 0.0, {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0}),
        Param("sneer", -0.5, 1.0, 0.1, {"noseSneer_L": 0.5, "noseSneer_R": -0.25}),
        Param("head_rx", -20.0, 20.0, 0.0, rigid="rotate_x"),
        Param("head_ry", -30.0, 30.0, 0.0, rigid="rotate_y"),
        Param("head_rz", -15.0, 15.0, 0.0, rigid="rotate_z"),
        Param("head_tx", -0.05, 0.05, 0.0, rigid="translate_x"),
        Param("head_ty", -0.05, 0.05, 0.0, rigid="translate_y"),
        Param("head_tz", -0.05, 0.05, 0.0, rigid="translate_z"),
    ]
    mixed = Rig(head.vertices, head.uvs, head.faces, list(head.target_names), head.deltas, params,
                np.array([0.01, -0.09, -0.02]), dict(head.face_groups), "head")
    rig_json = save_rig_json(mixed, d / "rig.json", "head.glb")
    return {"glb": glb, "json": rig_json, "glb_rig": load_rig(glb), "json_rig": load_rig(rig_json)}


def _result(rig: Rig, path: Path, seed: int = 0) -> tuple[Path, dict[int, np.ndarray]]:
    rng = np.random.default_rng(seed)
    thetas = {f: rng.uniform(rig.lower, rig.upper) for f in FRAMES}
    doc = {"params": rig.param_names, "frames": {str(f): rig.params_to_dict(thetas[f]) for f in FRAMES[::-1]},
           "stats": {}}
    path.write_text(json.dumps(doc))
    return path, thetas


def _baked_world_points(stage: Usd.Stage) -> dict[int, np.ndarray]:
    """usd-core's own skinning: UsdSkel.BakeSkinning, then each frame's points through the mesh's world transform."""
    root = UsdSkel.Root(stage.GetDefaultPrim())
    assert root, "the default prim is not a SkelRoot"
    assert UsdSkel.BakeSkinning(root, Gf.Interval(FRAMES[0], FRAMES[-1]))
    meshes = [UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert len(meshes) == 1
    out = {}
    for f in FRAMES:
        p = np.array(meshes[0].GetPointsAttr().Get(f), dtype=np.float64)
        m = np.array(meshes[0].ComputeLocalToWorldTransform(f))  # row vectors: p' = p M
        out[f] = p @ m[:3, :3] + m[3, :3]
    return out


def validation_errors(stage: Usd.Stage) -> list[str]:
    """Every error usd-core's validators (and the ComplianceChecker, on the versions that have it) report."""
    out = []
    try:
        from pxr import UsdValidation
    except ImportError:
        UsdValidation = None  # noqa: N806
    from pxr import Tf, UsdUtils

    checked = hasattr(UsdUtils, "ComplianceChecker")
    if UsdValidation is not None:
        registry, validators = UsdValidation.ValidationRegistry(), []
        for meta in registry.GetAllValidatorMetadata():
            try:  # some usd-core wheels (25.5) list validator plugins they do not ship
                validators.append(registry.GetOrLoadValidatorByName(meta.name))
            except Tf.ErrorException:
                continue
        validators = [v for v in validators if v]
        checked = checked or bool(validators)
        for e in UsdValidation.ValidationContext(validators).Validate(stage):
            if e.GetType() == UsdValidation.ValidationErrorType.Error:
                out.append(f"{e.GetName()}: {e.GetMessage()}")
    assert checked, "this usd-core has neither validators nor the ComplianceChecker"
    if hasattr(UsdUtils, "ComplianceChecker"):
        checker = UsdUtils.ComplianceChecker()
        checker.CheckCompliance(stage.GetRootLayer().realPath)
        out += checker.GetErrors() + checker.GetFailedChecks()
    return out


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_usd_skinning_gives_the_rigs_deformation_on_every_frame(rigs, tmp_path, suffix) -> None:
    rig = rigs["json_rig"]
    res, thetas = _result(rig, tmp_path / "result.json", seed=1)
    out = tmp_path / f"anim{suffix}"
    rc, so, se = run(["export", res, "--rig", rigs["json"], "--fps", 25, "--out", out])  # format from the suffix
    assert rc == 0, se
    assert out.read_bytes()[:8] == (b"#usda 1." if suffix == ".usda" else b"PXR-USDC")
    stage = Usd.Stage.Open(str(out))
    assert validation_errors(stage) == []
    baked = _baked_world_points(stage)
    for f in FRAMES:
        err = np.abs(baked[f] - rig.deform(thetas[f])).max()
        assert err < 1e-6, (f, err)


def test_usd_stage_layout_metadata_and_samples(rigs, tmp_path) -> None:
    rig = rigs["json_rig"]
    res, thetas = _result(rig, tmp_path / "result.json", seed=2)
    out = tmp_path / "anim.usda"
    assert run(["export", res, "--format", "usd", "--rig", rigs["json"], "--fps", 30, "--out", out])[0] == 0
    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0 and UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (FRAMES[0], FRAMES[-1])
    assert stage.GetTimeCodesPerSecond() == stage.GetFramesPerSecond() == 30

    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetDefaultPrim())
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    skel_query = cache.GetSkelQuery(binding.GetSkeleton())
    anim = UsdSkel.Animation(skel_query.GetAnimQuery().GetPrim())
    assert anim.GetBlendShapeWeightsAttr().GetTimeSamples() == FRAMES
    assert anim.GetTranslationsAttr().GetTimeSamples() == FRAMES
    (target,) = binding.GetSkinningTargets()
    mesh_prim = target.GetPrim()

    # one BlendShape per target, its offsets the target's deltas
    api = UsdSkel.BindingAPI(mesh_prim)
    names = list(api.GetBlendShapesAttr().Get())
    shapes = [UsdSkel.BlendShape(stage.GetPrimAtPath(p)) for p in api.GetBlendShapeTargetsRel().GetTargets()]
    assert names == list(rig.target_names) and len(shapes) == len(rig.target_names)
    for k, shape in enumerate(shapes):
        full = np.zeros((len(rig.vertices), 3))
        idx = np.array(shape.GetPointIndicesAttr().Get(), dtype=int)
        full[idx] = np.array(shape.GetOffsetsAttr().Get())
        assert np.array_equal(full, rig.deltas[k].astype(np.float64))
    # the weights at each frame's time code: the rig's target weights (the mixing control drives two)
    mapper = target.GetBlendShapeMapper()
    for f in FRAMES:
        w = np.array(mapper.Remap(skel_query.GetAnimQuery().ComputeBlendShapeWeights(f)))
        assert np.allclose(w, rig.target_weights(thetas[f]), atol=1e-7)
        assert not np.allclose(w, rig.target_weights(thetas[FRAMES[0]]), atol=1e-3) or f == FRAMES[0]

    # st: USD's convention (t up) from glTF's v down
    st = UsdGeom.PrimvarsAPI(mesh_prim).GetPrimvar("st")
    assert st.GetTypeName() == "texCoord2f[]" and st.GetInterpolation() == UsdGeom.Tokens.vertex
    uv = np.array(st.Get())
    assert np.allclose(uv[:, 0], rig.uvs[:, 0], atol=1e-7) and np.allclose(uv[:, 1], 1.0 - rig.uvs[:, 1], atol=1e-7)
    mesh = UsdGeom.Mesh(mesh_prim)
    assert np.array_equal(np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), rig.faces)
    assert set(mesh.GetFaceVertexCountsAttr().Get()) == {3}


def test_usd_export_of_a_gltf_rig_without_head_controls(rigs, tmp_path) -> None:
    rig = rigs["glb_rig"]
    res, thetas = _result(rig, tmp_path / "result.json", seed=3)
    out = tmp_path / "anim.usdc"
    assert run(["export", res, "--format", "usd", "--rig", rigs["glb"], "--out", out])[0] == 0
    stage = Usd.Stage.Open(str(out))
    assert validation_errors(stage) == []
    baked = _baked_world_points(stage)
    for f in FRAMES:
        assert np.abs(baked[f] - rig.deform(thetas[f])).max() < 1e-6


def _moving_camera(path: Path) -> Path:
    cam = {"resolution": [640, 360], "focal_length_mm": 42.0, "filmback_mm": [36.0, 20.0],
           "world_from_camera": look_at([0.05, 0.02, 0.55], [0.0, 0.0, 0.0]).tolist(),
           "principal_point_offset_px": [12.5, -7.25],
           "frames": {str(f): {"world_from_camera": look_at([0.05 + 0.01 * i, 0.02, 0.55 - 0.005 * i],
                                                              [0.0, 0.01 * i, 0.0]).tolist()}
                      for i, f in enumerate(FRAMES[1:], 1)}}
    cam["frames"][str(FRAMES[-1])]["focal_length_mm"] = 50.0  # a zoom on the last frame
    path.write_text(json.dumps(cam))
    return path


def _gf_pixels(gf_camera: Gf.Camera, points: np.ndarray, w: int, h: int) -> np.ndarray:
    """Pixels of world points through Gf's own frustum: view and projection matrices to NDC, then the image."""
    frustum = gf_camera.frustum
    m = np.array(frustum.ComputeViewMatrix()) @ np.array(frustum.ComputeProjectionMatrix())
    clip = np.c_[points, np.ones(len(points))] @ m
    ndc = clip[:, :3] / clip[:, 3:]
    return np.stack([(ndc[:, 0] + 1) / 2 * w, (1 - ndc[:, 1]) / 2 * h], axis=1)


def test_usd_export_carries_the_camera_and_import_gives_it_back(rigs, tmp_path) -> None:
    rig = rigs["json_rig"]
    res, thetas = _result(rig, tmp_path / "result.json", seed=4)
    cam_path = _moving_camera(tmp_path / "camera.json")
    cams = CameraFile.load(cam_path)
    out = tmp_path / "shot.usda"
    rc, _, se = run(["export", res, "--rig", rigs["json"], "--camera", cam_path, "--out", out])
    assert rc == 0, se
    stage = Usd.Stage.Open(str(out))
    assert validation_errors(stage) == []
    (prim,) = [p for p in stage.Traverse() if p.IsA(UsdGeom.Camera)]
    usd_cam = UsdGeom.Camera(prim)
    for f in FRAMES:  # Gf's projection of the rig's mesh at each frame lands where ours does
        pts = rig.deform(thetas[f])
        ours, _ = cams.camera(f).project(pts)
        theirs = _gf_pixels(usd_cam.GetCamera(f), pts, 640, 360)
        assert np.abs(ours - theirs).max() < 1e-3, f
    assert usd_cam.GetFocalLengthAttr().Get(FRAMES[-1]) == pytest.approx(0.5)  # tenths of a metre: 50 mm

    back = tmp_path / "back.json"
    rc, so, se = run(["camera", "import", out, "--out", back])
    assert rc == 0, se
    got = CameraFile.load(back)
    assert sorted(got.frames) == FRAMES
    pts = rig.vertices
    for f in FRAMES:
        a, b = cams.camera(f), got.camera(f)
        assert (a.width, a.height) == (b.width, b.height)
        assert np.allclose([a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy], rtol=1e-6, atol=1e-4)
        assert np.allclose(a.world_from_camera, b.world_from_camera, atol=1e-9)
        assert np.abs(a.project(pts)[0] - b.project(pts)[0]).max() < 1e-3
    doc = json.loads(back.read_text())
    assert doc["focal_length_mm"] == pytest.approx(42.0, rel=1e-6)
    assert doc["frames"][str(FRAMES[-1])]["focal_length_mm"] == pytest.approx(50.0, rel=1e-6)


def test_usd_export_carries_the_results_refined_camera(rigs, tmp_path) -> None:
    rig = rigs["json_rig"]
    res, _ = _result(rig, tmp_path / "result.json", seed=5)
    doc = json.loads(res.read_text())
    doc["camera"] = json.loads(_moving_camera(tmp_path / "camera.json").read_text())
    doc["camera"].pop("frames")
    res.write_text(json.dumps(doc))
    out = tmp_path / "shot.usdc"
    assert run(["export", res, "--rig", rigs["json"], "--out", out])[0] == 0
    back = tmp_path / "back.json"
    assert run(["camera", "import", out, "--out", back])[0] == 0
    got = json.loads(back.read_text())
    assert "frames" not in got  # a still camera stays one camera
    assert np.allclose(got["world_from_camera"], doc["camera"]["world_from_camera"], atol=1e-9)
    assert np.allclose(got["principal_point_offset_px"], [12.5, -7.25], atol=1e-4)


def test_bad_usd_export_input_is_one_clear_line(rigs, tmp_path, monkeypatch) -> None:
    rig = rigs["json_rig"]
    res, _ = _result(rig, tmp_path / "result.json")

    def err(argv: list) -> str:
        rc, _, se = run(argv)
        assert rc == 2, se
        lines = se.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in se, se
        return lines[0]

    assert "--rig" in err(["export", res, "--format", "usd", "--out", tmp_path / "a.usda"])
    assert ".usda" in err(["export", res, "--format", "usd", "--rig", rigs["json"], "--out", tmp_path / "a.abc"])
    cam = _moving_camera(tmp_path / "camera.json")
    assert "camera" in err(["export", res, "--format", "csv", "--camera", cam, "--out", tmp_path / "a.csv"])
    assert "missing.json" in err(["export", res, "--format", "usd", "--rig", rigs["json"], "--camera",
                                  tmp_path / "missing.json", "--out", tmp_path / "a.usda"])
    monkeypatch.setitem(sys.modules, "pxr", None)  # as without usd-core: the message says how to install it
    line = err(["export", res, "--format", "usd", "--rig", rigs["json"], "--out", tmp_path / "a.usda"])
    assert "usd-core" in line and "primitex[usd]" in line
    assert not list(tmp_path.glob("*.usd*")) and not list(tmp_path.glob(".*tmp*"))


def test_usd_export_keeps_the_cameras_distortion(rigs, tmp_path) -> None:
    """USD has no lens-distortion schema: the coefficients travel as custom attributes and come back on import."""
    rig = rigs["glb_rig"]
    res, _ = _result(rig, tmp_path / "result.json", seed=6)
    cam = json.loads(_moving_camera(tmp_path / "camera.json").read_text())
    cam.pop("frames")
    cam["distortion"] = {"model": "opencv", "k1": -0.1, "k2": 0.02, "p1": 0.001, "p2": -0.0005, "k3": 0.0}
    (tmp_path / "camera.json").write_text(json.dumps(cam))
    out = tmp_path / "shot.usda"
    assert run(["export", res, "--rig", rigs["glb"], "--camera", tmp_path / "camera.json", "--out", out])[0] == 0
    stage = Usd.Stage.Open(str(out))
    assert validation_errors(stage) == []
    assert stage.GetPrimAtPath("/Camera").GetAttribute("primitex:distortion:k1").Get() == pytest.approx(-0.1)
    back = tmp_path / "back.json"
    assert run(["camera", "import", out, "--out", back])[0] == 0
    assert json.loads(back.read_text())["distortion"] == cam["distortion"]


def test_usd_export_of_the_ict_face(ict_path, tmp_path) -> None:
    """The ICT rig (53 targets, sparse ones among them): usd-core's skinning gives its deformation on every frame."""
    rig = load_rig(ict_path)
    res, thetas = _result(rig, tmp_path / "result.json", seed=7)
    out = tmp_path / "ict.usdc"
    assert run(["export", res, "--rig", ict_path, "--out", out])[0] == 0
    stage = Usd.Stage.Open(str(out))
    assert validation_errors(stage) == []
    baked = _baked_world_points(stage)
    for f in FRAMES:
        assert np.abs(baked[f] - rig.deform(thetas[f])).max() < 1e-6
