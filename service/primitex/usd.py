"""USD through usd-core (the optional `usd` extra): the pxr import, stage metadata, and cameras both ways.

UsdGeomCamera looks down -Z with +Y up, as the camera JSON does; its focal length, apertures and aperture
offsets are in tenths of a scene unit (millimetres only on a centimetre stage), so they are converted with the
stage's metersPerUnit. A principal point offset (ox, oy) in pixels is an aperture offset of
(-ox * horizontalAperture / W, oy * verticalAperture / H): the film window moves the other way from the image
centre in x, and USD's y is up where pixel rows go down.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import PrimitexError

INSTALL_HINT = "pip install 'primitex[usd]' (usd-core)"
MM_PER_M = 1000.0
# The lens fields of the camera JSON that USD holds as camera attributes (the rest: the xform, the resolution).
LENS_FIELDS = ("focal_length_mm", "filmback_mm", "principal_point_offset_px")
DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")
DISTORTION_ATTR = "primitex:distortion:"  # custom float attributes on the camera: USD has no lens-distortion schema


class UsdError(PrimitexError, ValueError):
    """A USD file that cannot be read or written as asked; the message names the file, prim or time code."""


def pxr() -> Any:
    """The pxr package, or a UsdError saying how to install usd-core."""
    try:
        import pxr as mod
        from pxr import Gf, Sdf, Usd, UsdGeom, UsdRender, UsdSkel, Vt  # noqa: F401 - loads the submodules
    except ImportError:
        raise UsdError(f"USD needs usd-core, which is not installed: {INSTALL_HINT}") from None
    return mod


def set_stage_metadata(stage: Any, first: float, last: float, fps: float) -> None:
    """metersPerUnit 1, upAxis Y, the frame range as start/end time codes, time codes per second = fps."""
    from pxr import UsdGeom

    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetStartTimeCode(float(first))
    stage.SetEndTimeCode(float(last))
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))


def _gf_matrix(m: np.ndarray) -> Any:
    """A GfMatrix4d from a column-vector 4x4 (ours): Gf stores the transpose (row vectors, translation last row)."""
    from pxr import Gf

    return Gf.Matrix4d(np.asarray(m, dtype=np.float64).T.tolist())


def lens_attributes(d: dict[str, Any], meters_per_unit: float = 1.0) -> dict[str, float]:
    """UsdGeomCamera attribute values (tenths of a scene unit) of one camera JSON dict's lens."""
    w, h = (int(x) for x in d["resolution"])
    fbw, fbh = (float(x) for x in d["filmback_mm"])
    ox, oy = (float(x) for x in (d.get("principal_point_offset_px") or [0.0, 0.0]))
    per_mm = 1.0 / (MM_PER_M * meters_per_unit) * 10.0  # tenths of a scene unit per millimetre
    return {"focalLength": float(d["focal_length_mm"]) * per_mm,
            "horizontalAperture": fbw * per_mm, "verticalAperture": fbh * per_mm,
            "horizontalApertureOffset": -ox * fbw / w * per_mm, "verticalApertureOffset": oy * fbh / h * per_mm}


def add_camera(stage: Any, path: str, cameras: Any, frames: Sequence[int]) -> Any:
    """Define a UsdGeomCamera at `path` from a CameraFile: time samples at `frames` for what its overrides change.

    The base camera is the default value; a field that any frame overrides is sampled at every frame of `frames`
    and of the overrides (so each frame gives exactly the camera file's camera there). A render-settings prim
    (/Render/PrimitexSettings) records the resolution and points at the camera.
    """
    from pxr import Gf, Sdf, UsdGeom, UsdRender

    base = cameras.to_dict()
    base.pop("frames", None)
    cam = UsdGeom.Camera.Define(stage, path)
    cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.01, 10000.0))
    overridden = {k for o in cameras.frames.values() for k in o}
    sampled = sorted(set(frames) | set(cameras.frames)) if overridden else []
    xform = cam.AddTransformOp()
    lens_attrs = {name: getattr(cam, f"Create{name[0].upper()}{name[1:]}Attr")()
                  for name in lens_attributes(base)}
    if "world_from_camera" in overridden:
        for f in sampled:
            xform.Set(_gf_matrix(_frame_dict(cameras, f)["world_from_camera"]), float(f))
    else:
        xform.Set(_gf_matrix(base["world_from_camera"]))
    if overridden & set(LENS_FIELDS):
        for f in sampled:
            for name, value in lens_attributes(_frame_dict(cameras, f)).items():
                lens_attrs[name].Set(value, float(f))
    else:
        for name, value in lens_attributes(base).items():
            lens_attrs[name].Set(value)
    dist = base.get("distortion")
    if isinstance(dist, dict) and any(float(dist.get(k, 0.0)) for k in DISTORTION_KEYS):
        for k in DISTORTION_KEYS:
            cam.GetPrim().CreateAttribute(DISTORTION_ATTR + k, Sdf.ValueTypeNames.Double, custom=True).Set(
                float(dist.get(k, 0.0)))
    UsdGeom.Scope.Define(stage, "/Render")
    settings = UsdRender.Settings.Define(stage, "/Render/PrimitexSettings")
    w, h = (int(x) for x in base["resolution"])
    settings.CreateResolutionAttr(Gf.Vec2i(w, h))
    settings.CreateCameraRel().SetTargets([cam.GetPath()])
    return cam


def _frame_dict(cameras: Any, frame: int) -> dict[str, Any]:
    d = {k: v for k, v in cameras.base.items() if k != "frames"}
    d.update(cameras.frames.get(frame, {}))
    return d


# ---- reading --------------------------------------------------------------------------------------------
def _y_up(up_axis: str) -> np.ndarray:
    """world (Y up) from stage (up_axis up): Z-up stages turn -90 degrees about X."""
    if up_axis == "Z":
        return np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
    return np.eye(4)


def _rigid(m: np.ndarray, where: str) -> np.ndarray:
    """`m` with a uniform scale taken out (it does not change a perspective view); UsdError for shear."""
    r = m[:3, :3]
    s = np.linalg.norm(r, axis=0)
    if s.min() <= 0 or not np.allclose(s, s.mean(), rtol=1e-5):
        raise UsdError(f"{where}: the camera's transform scales its axes unequally ({np.round(s, 6).tolist()}); "
                       "the camera JSON needs a rotation and a translation")
    out = m.copy()
    out[:3, :3] = r / s
    rn = out[:3, :3]
    if not np.allclose(rn.T @ rn, np.eye(3), atol=1e-5) or np.linalg.det(rn) < 0:
        raise UsdError(f"{where}: the camera's transform is sheared or mirrored, not a rotation")
    return out


def find_camera(stage: Any, path: str | None, source: str) -> Any:
    """The UsdGeomCamera at `path`, or the stage's only camera."""
    from pxr import Usd, UsdGeom

    if path:
        prim = stage.GetPrimAtPath(path)
        if not prim or not prim.IsA(UsdGeom.Camera):
            raise UsdError(f"{source}: no camera at {path}")
        return UsdGeom.Camera(prim)
    found = [p for p in stage.Traverse(Usd.TraverseInstanceProxies()) if p.IsA(UsdGeom.Camera)]
    if not found:
        raise UsdError(f"{source}: the stage has no camera (UsdGeomCamera)")
    if len(found) > 1:
        names = ", ".join(str(p.GetPath()) for p in found[:6])
        raise UsdError(f"{source}: the stage has {len(found)} cameras ({names}): pick one with --camera-path")
    return UsdGeom.Camera(found[0])


def render_resolution(stage: Any, cam: Any) -> tuple[int, int] | None:
    """The resolution of a render settings or render product prim that points at `cam`, if any."""
    from pxr import Usd, UsdRender

    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if prim.IsA(UsdRender.SettingsBase):
            base = UsdRender.SettingsBase(prim)
            if cam.GetPath() in base.GetCameraRel().GetForwardedTargets():
                res = base.GetResolutionAttr().Get()
                if res is not None:
                    return int(res[0]), int(res[1])
    return None


def camera_time_codes(cam: Any) -> list[float]:
    """The time codes at which the camera's view or lens is authored: its xform and its ancestors', its lens."""
    from pxr import UsdGeom

    times: set[float] = set()
    prim = cam.GetPrim()
    while prim and not prim.IsPseudoRoot():
        if prim.IsA(UsdGeom.Xformable):
            times.update(UsdGeom.Xformable(prim).GetTimeSamples())
        prim = prim.GetParent()
    for name in ("focalLength", "horizontalAperture", "verticalAperture", "horizontalApertureOffset",
                 "verticalApertureOffset"):
        times.update(cam.GetPrim().GetAttribute(name).GetTimeSamples())
    return sorted(times)


def camera_dict_at(stage: Any, cam: Any, time: Any, resolution: tuple[int, int], where: str) -> dict[str, Any]:
    """The camera JSON fields of `cam` at one time code (world in metres, Y up)."""
    from pxr import UsdGeom

    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    up = UsdGeom.GetStageUpAxis(stage)
    if cam.GetProjectionAttr().Get(time) != UsdGeom.Tokens.perspective:
        raise UsdError(f"{where}: the camera is not perspective (projection {cam.GetProjectionAttr().Get(time)!r})")
    mm = MM_PER_M * mpu / 10.0  # millimetres per tenth of a scene unit
    g = cam.GetCamera(time)
    focal, ha, va = g.focalLength * mm, g.horizontalAperture * mm, g.verticalAperture * mm
    if min(focal, ha, va) <= 0:
        raise UsdError(f"{where}: focal length and apertures must be positive "
                       f"(focalLength {g.focalLength}, apertures {g.horizontalAperture} x {g.verticalAperture})")
    w, h = resolution
    m = np.array(cam.ComputeLocalToWorldTransform(time), dtype=np.float64).T
    m[:3, 3] *= mpu
    m = _rigid(_y_up(up) @ m, where)
    out = {"resolution": [w, h], "focal_length_mm": focal, "filmback_mm": [ha, va],
           "world_from_camera": m.tolist(),
           "principal_point_offset_px": [-g.horizontalApertureOffset * mm / ha * w,
                                         g.verticalApertureOffset * mm / va * h]}
    dist = {k: cam.GetPrim().GetAttribute(DISTORTION_ATTR + k) for k in DISTORTION_KEYS}
    if any(a and a.HasAuthoredValue() for a in dist.values()):
        out["distortion"] = {"model": "opencv", **{k: float(a.Get()) if a else 0.0 for k, a in dist.items()}}
    return out
