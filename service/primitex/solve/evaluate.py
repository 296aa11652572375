"""Accuracy of a solve against ground truth: control RMSE and image-space vertex error (true camera, and on
the plate through the tracker's camera)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ..camera import CameraFile
from ..rig.model import Rig


def accuracy(rig: Rig, solved: Mapping[int, np.ndarray], truth: Mapping[int, np.ndarray], camera_true: CameraFile,
             skip: set[int] | None = None, camera_tracked: CameraFile | None = None) -> dict[str, Any]:
    """Control RMSE (blendshape controls, their own units) and vertex error in pixels over the frames.

    Rigid controls are reported apart (degrees, millimetres). Vertices are those inside the frame. With
    `camera_tracked` (the camera the solve was given) also the error on the plate: the solved mesh through
    that camera against the true mesh through the true one, which is what an artist sees over the plate
    (a camera that is off moves the solved head in the world, not on the plate).
    """
    frames = [f for f in sorted(solved) if f in truth and f not in (skip or set())]
    if not frames:
        raise ValueError("no solved frame has a truth to compare with")
    blend = np.flatnonzero(~rig.is_rigid())
    rigid = rig.rigid_index()
    d = np.array([solved[f] - truth[f] for f in frames])
    errs, plate_errs = [], []
    per_frame = {}
    for f in frames:
        cam = camera_true.camera(f)
        a, _ = cam.project(rig.deform(solved[f]))
        b, depth = cam.project(rig.deform(truth[f]))
        inside = (depth > 0) & (b[:, 0] >= 0) & (b[:, 0] < cam.width) & (b[:, 1] >= 0) & (b[:, 1] < cam.height)
        e = np.linalg.norm(a - b, axis=1)[inside]
        errs.append(e)
        per_frame[f] = float(e.mean())
        if camera_tracked is not None:
            c, _ = camera_tracked.camera(f).project(rig.deform(solved[f]))
            plate_errs.append(np.linalg.norm(c - b, axis=1)[inside])
    allerr = np.concatenate(errs)
    out: dict[str, Any] = {
        "frames": len(frames),
        "control_rmse": float(np.sqrt(np.mean(d[:, blend] ** 2))) if blend.size else 0.0,
        "control_max_abs": float(np.abs(d[:, blend]).max()) if blend.size else 0.0,
        "vertex_error_px_mean": float(allerr.mean()),
        "vertex_error_px_p95": float(np.percentile(allerr, 95)),
        "vertex_error_px_per_frame": per_frame,
        "per_control_rmse": {rig.param_names[j]: float(np.sqrt(np.mean(d[:, j] ** 2))) for j in blend},
    }
    if plate_errs:
        pe = np.concatenate(plate_errs)
        out["plate_error_px_mean"] = float(pe.mean())
        out["plate_error_px_p95"] = float(np.percentile(pe, 95))
    for kind, j in rigid.items():
        unit = 1000.0 if kind.startswith("translate") else 1.0
        out.setdefault("rigid_rmse", {})[kind + (" (mm)" if unit > 1 else " (deg)")] = float(
            np.sqrt(np.mean((d[:, j] * unit) ** 2)))
    return out
