"""The USD export of a result (`.usda` text or `.usdc` binary): the rig as a UsdSkel character, animated.

Layout: /Rig is a SkelRoot (the default prim) holding the mesh (`st` in USD's convention, t = 1 - v), one
BlendShape per morph target under the mesh (sparse: the points a target moves), the Skeleton /Rig/Skel with one
joint, `head`, bound at the rig's pivot, and its SkelAnimation /Rig/Skel/Anim. The animation samples, at time
codes equal to the frame numbers, the target weights ``rig.target_weights(theta)`` and the head joint's rigid
motion, so UsdSkel's skinning gives R (B - pivot) + pivot + t, the rig's own deformation. A camera, when given,
is /Camera (usd.add_camera). Stage: metersPerUnit 1, upAxis Y, start/end time codes the first/last frame,
timeCodesPerSecond = framesPerSecond = fps.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from . import usd
from .export import ExportError, Result, gltf_animation
from .rig.model import Rig

USD_EXTENSIONS = (".usda", ".usdc", ".usd")
ROOT, SKEL, ANIM, JOINT = "/Rig", "/Rig/Skel", "/Rig/Skel/Anim", "head"


def _identifiers(names: list[str]) -> list[str]:
    """Valid, distinct USD identifiers for target names (prim names and blend-shape tokens)."""
    from pxr import Tf

    out: list[str] = []
    for n in names:
        base = Tf.MakeValidIdentifier(n)
        ident, i = base, 1
        while ident in out:
            ident, i = f"{base}_{i}", i + 1
        out.append(ident)
    return out


def _joint_tracks(rig: Rig, thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The head joint's translations (T, 3) and rotation quaternions (T, 4, w x y z) in skeleton space.

    The joint is bound at the pivot, so skinning maps a point B to M_joint (B - pivot): a joint at pivot + t
    rotated by R gives the rig's X = R (B - pivot) + pivot + t.
    """
    from scipy.spatial.transform import Rotation

    trans = np.zeros((len(thetas), 3))
    quats = np.zeros((len(thetas), 4))
    for i, th in enumerate(thetas):
        r, t = rig.rigid_transform(th)
        trans[i] = rig.pivot + t
        x, y, z, w = Rotation.from_matrix(r).as_quat()
        q = np.array([w, x, y, z])
        if i and np.dot(q, quats[i - 1]) < 0:  # one sign along the track: interpolation takes the short way
            q = -q
        quats[i] = q
    return trans, quats


def _define_mesh(stage: Any, path: str, rig: Rig, shape_names: list[str]) -> Any:
    """The rig's neutral mesh with `st`, bound to the skeleton, and one sparse BlendShape per target."""
    from pxr import Gf, Sdf, UsdGeom, UsdSkel, Vt

    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    points = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(rig.vertices, dtype=np.float32))
    mesh.CreatePointsAttr(points)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(rig.faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(rig.faces.reshape(-1).astype(np.int32)))
    mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(points))
    st = np.stack([rig.uvs[:, 0], 1.0 - rig.uvs[:, 1]], axis=1).astype(np.float32)  # glTF v down -> USD t up
    primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                      UsdGeom.Tokens.vertex)
    primvar.Set(Vt.Vec2fArray.FromNumpy(st))

    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([Sdf.Path(SKEL)])
    binding.CreateJointIndicesPrimvar(True, 1).Set(Vt.IntArray([0]))  # every point follows the head joint
    binding.CreateJointWeightsPrimvar(True, 1).Set(Vt.FloatArray([1.0]))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    binding.CreateBlendShapesAttr(shape_names)
    targets = []
    for k, name in enumerate(shape_names):
        shape = UsdSkel.BlendShape.Define(stage, f"{path}/{name}")
        delta = rig.deltas[k]
        moved = np.flatnonzero(np.any(delta != 0, axis=1)).astype(np.int32)
        shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(delta[moved], dtype=np.float32)))
        shape.CreatePointIndicesAttr(Vt.IntArray.FromNumpy(moved))
        targets.append(shape.GetPath())
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)
    return mesh


def build_stage(stage: Any, result: Result, rig: Rig, fps: float, camera: Any | None = None) -> None:
    """Author the export into an empty stage (see the module docstring)."""
    from pxr import Gf, Kind, Sdf, Usd, UsdSkel, Vt

    _, weights, thetas = gltf_animation(result, rig, fps)
    frames = result.frame_numbers
    usd.set_stage_metadata(stage, frames[0], frames[-1], fps)
    root = UsdSkel.Root.Define(stage, ROOT)
    stage.SetDefaultPrim(root.GetPrim())
    Usd.ModelAPI(root).SetKind(Kind.Tokens.component)

    pivot = Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(*map(float, rig.pivot)))
    skel = UsdSkel.Skeleton.Define(stage, SKEL)
    skel.CreateJointsAttr([JOINT])
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([pivot]))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([pivot]))
    shape_names = _identifiers(list(rig.target_names))
    mesh_name = _identifiers([rig.name or "Face"])[0]
    if f"{ROOT}/{mesh_name}" == SKEL:
        mesh_name = f"{mesh_name}_mesh"
    _define_mesh(stage, f"{ROOT}/{mesh_name}", rig, shape_names)

    anim = UsdSkel.Animation.Define(stage, ANIM)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([Sdf.Path(ANIM)])
    anim.CreateJointsAttr([JOINT])
    anim.CreateBlendShapesAttr(shape_names)
    anim.CreateScalesAttr().Set(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)]))
    trans, quats = _joint_tracks(rig, thetas)
    t_attr, r_attr = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr()
    w_attr = anim.CreateBlendShapeWeightsAttr()
    for i, f in enumerate(frames):
        time = float(f)
        t_attr.Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, trans[i]))]), time)
        r_attr.Set(Vt.QuatfArray([Gf.Quatf(float(quats[i, 0]), Gf.Vec3f(*map(float, quats[i, 1:])))]), time)
        w_attr.Set(Vt.FloatArray.FromNumpy(np.ascontiguousarray(weights[i], dtype=np.float32)), time)
    if camera is not None:
        usd.add_camera(stage, "/Camera", camera, frames)


def write_usd(result: Result, rig: Rig, path: str | os.PathLike, fps: float = 24.0, camera: Any | None = None) -> Path:
    """Write the USD export (.usda text; .usdc or .usd binary), through a temporary file renamed over `path`."""
    path = Path(path)
    if path.suffix.lower() not in USD_EXTENSIONS:
        raise ExportError(f"a USD export is a .usda, .usdc or .usd file, not {path.name!r}")
    try:
        usd.pxr()
    except usd.UsdError as exc:
        raise ExportError(str(exc)) from None
    from pxr import Sdf, Usd

    if not len(result.frames):
        raise ExportError(f"{result.source}: the result holds no frames")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        # .usda is text, .usdc binary (crate); a plain .usd is written binary, named so in the layer's arguments
        args = {"format": "usdc"} if path.suffix.lower() == ".usd" else {}
        layer = Sdf.Layer.CreateNew(str(tmp), args=args)
        if layer is None:
            raise ExportError(f"cannot create {path}")
        stage = Usd.Stage.Open(layer)
        build_stage(stage, result, rig, fps, camera)
        layer.Save()
        del stage, layer
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
