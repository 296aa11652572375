"""A session's named views (several cameras): add, replace, list and remove them; every check names the problem.

The view `main` is the session's own camera, plates and mask (single-camera sessions are unchanged); only its
weight can be set here. Any other view has a camera (uploaded or referenced), plates (uploaded frame by frame
or referenced, as the session's), a weight (default 1) and optionally a texture-space mask. Uploaded files
live in `DATA/sessions/ID/views/NAME/`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .. import confine
from .files import commit_temp, remove_tree, sha256_file
from .security import ApiError
from .sessions import Sessions, _status_of
from .view_inputs import (
    MAIN,
    check_view_name,
    check_weight,
    inputs_of,
    need_inputs,
    views_of,
    with_inputs,
    without_view,
)

CAMERA_FILE = "camera.json"  # an uploaded view camera's name in views/NAME/camera/


def view_out(row: dict[str, Any], name: str) -> dict[str, Any]:
    """The View object of docs/api.md (404 for an unknown view)."""
    from ..plates import format_frames

    doc = row["doc"]
    inputs = need_inputs(doc, name)
    cam = inputs.get("camera")
    plates = inputs.get("plates") or {}
    frames = plates.get("frames") or []
    weight = doc.get("weight", 1.0) if name == MAIN else inputs.get("weight", 1.0)
    return {"name": name, "weight": float(weight),
            "camera": {k: cam[k] for k in ("source", "path", "resolution")} if cam else None,
            "plates": {"source": plates.get("source"), "pattern": plates.get("pattern"), "layer": plates.get("layer"),
                       "frames": format_frames(frames) if frames else None, "count": len(frames),
                       "colorspace": plates.get("colorspace")},
            "mask": bool(inputs.get("mask"))}


def plates_out(row: dict[str, Any], name: str) -> dict[str, Any]:
    """The PlatesOut object of a view's plates: source, pattern, frames, resolution, uploaded frames' SHA-256."""
    p = need_inputs(row["doc"], name).get("plates") or {}
    sha = (p.get("sha") or {}) if p.get("source") == "upload" else {}
    return {"source": p.get("source"), "pattern": p.get("pattern"), "layer": p.get("layer"),
            "frames": p.get("frames") or [], "resolution": p.get("resolution"),
            "sha256": {str(k): sha[k] for k in sorted(sha, key=int)}}


def list_views(row: dict[str, Any]) -> list[dict[str, Any]]:
    """Every view of the session, main first, the others in the order they were added."""
    return [view_out(row, MAIN), *(view_out(row, n) for n in views_of(row["doc"]))]


def _camera_resolution(sessions: Sessions, path: Path, roots: Sequence[Path], view: str, shown: str) -> list[int]:
    """A camera file's resolution, read confined under `roots` (400/403 naming the view's camera)."""
    from ..camera import CameraError, CameraFile

    try:
        with confine.confined(roots):
            cam = CameraFile.load(path).camera(None)
    except (CameraError, ValueError, OSError, KeyError) as exc:
        text = str(exc).replace(str(path), shown)
        raise ApiError(_status_of(exc), f"view {view!r}: camera {shown}: {text}") from None
    return [int(cam.width), int(cam.height)]


def _check_plates_fit(inputs: dict[str, Any], resolution: list[int], view: str) -> None:
    """400 when the view's plates are not of the camera's resolution."""
    plates = inputs.get("plates") or {}
    have = plates.get("resolution")
    if have and list(have) != list(resolution):
        raise ApiError(400, f"view {view!r}: the camera is {resolution[0]}x{resolution[1]} but the view's plates are "
                       f"{have[0]}x{have[1]}: give plates of the camera's size (or a camera of theirs)")


def put_view(sessions: Sessions, row: dict[str, Any], name: str, camera_path: str | None,
             plates: dict[str, Any] | None, weight: float | None) -> None:
    """Create or change a view from referenced files: its camera, plates (pattern + frames) and weight.

    A new view needs a camera (here, or uploaded with PUT .../views/NAME/camera). For main only the weight
    can change (its camera and plates are the session's own)."""
    check_view_name(name)
    sid, doc = row["id"], row["doc"]
    if name == MAIN:
        if camera_path is not None or plates is not None:
            raise ApiError(400, "view 'main' is the session's own camera and plates: change its plates with "
                           "/v1/sessions/{sid}/plates (its camera is the session's); PUT .../views/main takes only "
                           "a weight")
        if weight is None:
            raise ApiError(400, "view 'main': give its weight (the only thing PUT .../views/main changes)")
        new = {**doc, "weight": check_weight(weight, MAIN)}
    else:
        current = inputs_of(doc, name) or {}
        changes: dict[str, Any] = {}
        if weight is not None:
            changes["weight"] = check_weight(weight, name)
        camera = current.get("camera")
        if camera_path is not None:
            cam = sessions.roots.check(camera_path, f"view {name!r}: camera_path")
            if not cam.is_file():
                raise ApiError(400, f"view {name!r}: camera_path {str(cam)!r} is not a file")
            resolution = _camera_resolution(sessions, cam, sessions.roots.roots, name, cam.name)
            camera = {"source": "reference", "path": str(cam), "resolution": resolution}
            changes["camera"] = camera
        if camera is None:
            raise ApiError(400, f"view {name!r} has no camera: give camera_path (a camera JSON under an allowed "
                           f"root) or upload one with PUT /v1/sessions/{{sid}}/views/{name}/camera")
        if plates is not None:
            changes["plates"] = sessions.check_plate_reference(plates["pattern"], plates["frames"],
                                                               plates.get("colorspace"), plates.get("layer"),
                                                               camera["resolution"], name)
        elif "camera" in changes:
            _check_plates_fit(current, camera["resolution"], name)
        new = with_inputs(doc, name, **changes)
    with sessions.store.transaction() as tx:
        tx.update_session_doc(sid, new)
        tx.event(sid, "session.updated", {"what": "view", "view": name})


def camera_unchanged(sessions: Sessions, row: dict[str, Any], name: str, sha: str) -> bool:
    """Whether the view already holds exactly these bytes as its uploaded camera."""
    cam = (inputs_of(row["doc"], name) or {}).get("camera") if name != MAIN else None
    if not cam or cam.get("source") != "upload":
        return False
    try:
        return sha256_file(Path(cam["path"])) == sha
    except OSError:
        return False


def put_view_camera(sessions: Sessions, row: dict[str, Any], name: str, tmp: Path) -> None:
    """Keep an uploaded camera JSON as the view's camera (a new view, weight 1, when there is none)."""
    check_view_name(name)
    if name == MAIN:
        raise ApiError(400, "view 'main''s camera is the session's own camera (given when the session was created); "
                       "it cannot be replaced here")
    sid, doc = row["id"], row["doc"]
    resolution = _camera_resolution(sessions, tmp, sessions.read_roots(sid), name, "the upload")
    current = inputs_of(doc, name) or {}
    _check_plates_fit(current, resolution, name)
    path = sessions.view_dir(sid, name) / "camera" / CAMERA_FILE
    backup = path.with_name(f".{path.name}.old") if path.exists() else None
    if backup is not None:
        path.replace(backup)
    try:
        commit_temp(tmp, path)
        with sessions.store.transaction() as tx:
            tx.update_session_doc(sid, with_inputs(doc, name, camera={"source": "upload", "path": str(path),
                                                                      "resolution": resolution}))
            tx.event(sid, "session.updated", {"what": "view", "view": name})
    except BaseException:
        if backup is not None:
            backup.replace(path)
            backup = None
        raise
    finally:
        if backup is not None:
            backup.unlink(missing_ok=True)


def delete_view(sessions: Sessions, row: dict[str, Any], name: str) -> None:
    """Remove a view and its uploaded files (referenced files stay); 400 for main, 404 for an unknown view."""
    check_view_name(name)
    if name == MAIN:
        raise ApiError(400, "view 'main' is the session itself and cannot be removed (delete the session instead)")
    sid, doc = row["id"], row["doc"]
    need_inputs(doc, name)
    with sessions.store.transaction() as tx:
        tx.update_session_doc(sid, without_view(doc, name))
        tx.event(sid, "session.updated", {"what": "view", "view": name, "deleted": True})
    folder = sessions.view_dir(sid, name)
    if folder.exists():
        remove_tree(folder)


def solve_views(doc: dict[str, Any]) -> tuple[float, list[dict[str, Any]]]:
    """Main's weight and the other views as ShotSpec view entries, checked for a solve: each has a camera and
    plates with main's frame numbers (400 naming the view and the frames that differ)."""
    from ..plates import format_frames

    main_frames = list((doc.get("plates") or {}).get("frames") or [])
    out = []
    for name, v in views_of(doc).items():
        plates = v.get("plates") or {}
        if not v.get("camera"):
            raise ApiError(400, f"view {name!r} has no camera: give it one, or remove the view")
        frames = list(plates.get("frames") or [])
        if not frames:
            raise ApiError(400, f"view {name!r} has no plates: upload or reference them (every view needs a plate "
                           "for each of main's frames), or remove the view")
        if frames != main_frames:
            missing = sorted(set(main_frames) - set(frames))
            extra = sorted(set(frames) - set(main_frames))
            parts = [f"missing {format_frames(missing)}" if missing else "",
                     f"extra {format_frames(extra)}" if extra else ""]
            raise ApiError(400, f"view {name!r}: its plates' frame numbers differ from view 'main''s "
                           f"({'; '.join(p for p in parts if p)}): every view needs a plate for each of main's frames "
                           "and no others")
        out.append({"name": name, "camera": v["camera"]["path"], "plates": plates["pattern"],
                    "colorspace": plates.get("colorspace"), "layer": plates.get("layer"),
                    "weight": float(v.get("weight", 1.0)),
                    # a view without a mask of its own takes the session's (as primitex track's --mask, every view's)
                    "mask": v.get("mask") or doc.get("mask")})
    return float(doc.get("weight", 1.0)), out
