"""Results assembled from the stored frames: DESIGN.md's result JSON and its CSV, Maya .anim, glTF and USD exports."""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Any

from ..rig.model import Rig
from .security import ApiError
from .store import Store

MEDIA = {"json": "application/json", "csv": "text/csv", "anim": "text/plain", "gltf": "model/gltf-binary",
         "usd": "application/octet-stream"}  # usd: binary crate (.usdc), which has no registered media type
SUFFIX = {"json": "json", "csv": "csv", "anim": "anim", "gltf": "glb", "usd": "usdc"}


def result_doc(store: Store, sid: str, rig: Rig) -> dict[str, Any]:
    """The result JSON: every key (stats {"key": true}) and every solved frame with its stats; 404 when none."""
    frames = store.frames(sid)
    if not frames:
        raise ApiError(404, "nothing is solved yet in this session")
    keys = store.keys(sid)
    out_frames: dict[str, dict[str, float]] = {}
    stats: dict[str, Any] = {}
    for f in sorted(set(frames) | set(keys)):
        if f in keys:
            out_frames[str(f)] = rig.params_to_dict(rig.params_from_dict(keys[f]))
            stats[str(f)] = {"key": True}
        else:
            out_frames[str(f)] = frames[f][0]
            stats[str(f)] = frames[f][1]
    out: dict[str, Any] = {"params": list(rig.param_names), "frames": out_frames, "stats": stats}
    # the key check of the latest solve that made one (and its refined camera, with refine_keys)
    checked = [s for s in store.solves(sid) if isinstance(s.get("key_check"), dict)]
    if checked:
        kc = max(checked, key=lambda s: int(s.get("id", 0)))["key_check"]
        if kc.get("keys"):
            out["keys"] = kc["keys"]
        if kc.get("camera") is not None:
            out["camera"] = kc["camera"]
        if kc.get("view_cameras"):  # the other views' refined cameras (refine_keys with several views)
            out["view_cameras"] = {n: c for n, c in sorted(kc["view_cameras"].items())}
    return out


def export_bytes(doc: dict[str, Any], fmt: str, rig: Rig, scratch: Path, camera: Any | None = None,
                 source: Path | None = None) -> bytes:
    """The CSV, .anim, glTF (.glb) or USD (.usdc) export of a result doc.

    The USD export carries the camera: the result's refined one when it has one, else `camera` (a CameraFile).
    The glTF export is made onto `source`, the rig's own glTF file, when given.
    """
    from ..camera import CameraError, CameraFile
    from ..export import ExportError, anim_text, csv_text, result_from_dict, write_gltf
    from ..export_usd import write_usd
    from ..rig.model import RigError

    res = result_from_dict(doc, "result")
    try:
        if fmt == "csv":
            return csv_text(res, rig).encode("utf-8")
        if fmt == "anim":
            return anim_text(res, rig).encode("utf-8")
        scratch.mkdir(parents=True, exist_ok=True)
        path = scratch / f"result-{os.getpid()}-{secrets.token_hex(4)}.{SUFFIX[fmt]}"
        try:
            if fmt == "usd":
                if res.camera is not None:
                    camera = CameraFile.from_dict(res.camera, "the result's camera")
                write_usd(res, rig, path, camera=camera)
            else:
                write_gltf(res, rig, path, source=source)
            return path.read_bytes()
        finally:
            path.unlink(missing_ok=True)
    except (ExportError, CameraError, RigError) as exc:  # RigError: the rig's own glTF file could not be read again
        raise ApiError(400, f"export {fmt}: {exc}") from None
