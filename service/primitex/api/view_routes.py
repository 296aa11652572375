"""The /v1 routes of a session's named views (docs/api.md "Views"): thin handlers over api/views.py.

Like the session's plate and mask routes, anything that changes a view while a solve of the session is
queued or running is a 409 (only the same bytes again are accepted).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Query, Request, Response
from fastapi import Path as PathParam
from starlette.concurrency import run_in_threadpool

from . import models as m
from . import views as v
from .routes import ERRORS, Frame, Row, _receive_upload, svc
from .security import ApiError
from .sessions import MASK_EXTS, PLATE_EXT
from .view_inputs import MAIN, check_view_name, need_inputs

router = APIRouter(prefix="/v1")
ViewName = Annotated[str, PathParam(max_length=200, description="view name, [A-Za-z0-9_-]{1,64} (main: the "
                                                                "session's own camera and plates)")]
OCTET = {"requestBody": {"required": True, "content": {
    "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}}


def _out(request: Request, sid: str, view: str) -> dict[str, Any]:
    return v.view_out(svc(request).sessions.get_row(sid), view)


def _existing(row: dict[str, Any], view: str) -> str:
    """The view's name checked, 404 when the session has no such view."""
    check_view_name(view)
    need_inputs(row["doc"], view)
    return view


def _idle(s: Any, sid: str, what: str) -> None:
    if s.scheduler.active(sid):
        raise ApiError(409, f"{what}: a solve of this session is queued or running, so its views cannot change until "
                       "it ends")


@router.get("/sessions/{sid}/views", response_model=m.ViewList, responses=ERRORS)
def list_views(row: Row) -> Any:
    """Every view: main (the session's camera and plates) first, then the others in the order they were added."""
    return {"views": v.list_views(row)}


@router.get("/sessions/{sid}/views/{view}", response_model=m.ViewOut, responses=ERRORS)
def get_view(row: Row, view: ViewName) -> Any:
    """One view."""
    return v.view_out(row, _existing(row, view))


@router.put("/sessions/{sid}/views/{view}", response_model=m.ViewOut, responses=ERRORS)
def put_view(row: Row, view: ViewName, request: Request, body: Annotated[m.ViewPut, Body()]) -> Any:
    """Add or change a view: its camera (camera_path) and plates (pattern + frames) by reference, its weight.

    Only fields given change; a new view needs a camera (here or uploaded to .../camera). For main only
    the weight can be set (its camera and plates are the session's own)."""
    s = svc(request)
    sid = row["id"]
    check_view_name(view)
    with s.sessions.locked(sid):
        _idle(s, sid, f"view {view!r}")
        plates = body.plates.model_dump() if body.plates is not None else None
        v.put_view(s.sessions, s.sessions.get_row(sid), view, body.camera_path, plates, body.weight)
    return _out(request, sid, view)


@router.delete("/sessions/{sid}/views/{view}", status_code=204, responses=ERRORS)
def delete_view(row: Row, view: ViewName, request: Request) -> Response:
    """Remove a view with its uploaded files (referenced files stay); main cannot be removed."""
    s = svc(request)
    sid = row["id"]
    check_view_name(view)
    with s.sessions.locked(sid):
        _idle(s, sid, f"view {view!r}")
        v.delete_view(s.sessions, s.sessions.get_row(sid), view)
    return Response(status_code=204)


@router.put("/sessions/{sid}/views/{view}/camera", response_model=m.ViewOut, responses=ERRORS, openapi_extra=OCTET)
async def put_view_camera(row: Row, view: ViewName, request: Request) -> Any:
    """Upload the view's camera JSON (adds the view, weight 1, when it is new); the same bytes again are a no-op."""
    s = svc(request)
    sid = row["id"]
    check_view_name(view)
    if view == MAIN:
        raise ApiError(400, "view 'main''s camera is the session's own camera (given when the session was created); "
                       "it cannot be replaced here")
    await _receive_upload(request, sid, s.sessions.view_dir(sid, view) / "camera", "camera.json",
                          f"view {view!r}: camera", "its camera",
                          lambda cur, sha: v.camera_unchanged(s.sessions, cur, view, sha),
                          lambda cur, tmp, sha: v.put_view_camera(s.sessions, cur, view, tmp))
    return await run_in_threadpool(_out, request, sid, view)


@router.put("/sessions/{sid}/views/{view}/plates/{frame}", response_model=m.ViewOut, responses=ERRORS,
            openapi_extra=OCTET)
async def put_view_plate(row: Row, view: ViewName, frame: Frame, request: Request,
                         ext: Annotated[str, Query(pattern=PLATE_EXT.pattern, description="file extension")] = "exr",
                         layer: Annotated[str | None, Query(min_length=1, max_length=200, pattern=m.LAYER_PATTERN,
                                                            description=m.LAYER_HELP)] = None) -> Any:
    """Upload one frame's plate of the view (as PUT .../plates/{frame} does for main); answers the View."""
    s = svc(request)
    sid = row["id"]
    view = _existing(row, view)
    await _receive_upload(
        request, sid, s.sessions.view_dir(sid, view) / "plates", f"plate.{frame}.{ext}",
        f"view {view!r}: plate {frame}", "its plates",
        lambda cur, sha: s.sessions.plate_unchanged(cur, frame, ext, sha, layer, view),
        lambda cur, tmp, sha: s.sessions.put_plate(cur, frame, ext, tmp, sha, layer, view))
    return await run_in_threadpool(_out, request, sid, view)


@router.get("/sessions/{sid}/views/{view}/plates", response_model=m.PlatesOut, responses=ERRORS)
def get_view_plates(row: Row, view: ViewName) -> Any:
    """The view's plates as GET .../plates shows main's (with the SHA-256 of each uploaded frame)."""
    return v.plates_out(row, _existing(row, view))


@router.post("/sessions/{sid}/views/{view}/plates", response_model=m.ViewOut, responses=ERRORS)
def reference_view_plates(row: Row, view: ViewName, body: m.PlatesReference, request: Request) -> Any:
    """Point the view at a plate pattern + frame range under an allowed root (as POST .../plates for main)."""
    s = svc(request)
    sid = row["id"]
    view = _existing(row, view)
    with s.sessions.locked(sid):
        _idle(s, sid, f"view {view!r}: plates")
        s.sessions.reference_plates(s.sessions.get_row(sid), body.pattern, body.frames, body.colorspace, body.layer,
                                    view)
    return _out(request, sid, view)


@router.put("/sessions/{sid}/views/{view}/mask", response_model=m.ViewOut, responses=ERRORS, openapi_extra=OCTET)
async def put_view_mask(row: Row, view: ViewName, request: Request,
                        ext: Annotated[Literal[MASK_EXTS], Query(description="png, exr, json, ...")] = "png"  # type: ignore[valid-type]
                        ) -> Any:
    """Upload the view's own texture-space mask (a view without one uses the session's mask)."""
    s = svc(request)
    sid = row["id"]
    view = _existing(row, view)
    await _receive_upload(request, sid, s.sessions.view_dir(sid, view), "mask", f"view {view!r}: mask", "its mask",
                          lambda cur, sha: s.sessions.mask_unchanged(cur, ext, sha, view),
                          lambda cur, tmp, sha: s.sessions.put_mask(cur, ext, tmp, view))
    return await run_in_threadpool(_out, request, sid, view)


@router.delete("/sessions/{sid}/views/{view}/mask", status_code=204, responses=ERRORS)
def delete_view_mask(row: Row, view: ViewName, request: Request) -> Response:
    """Remove the view's own mask (it then uses the session's)."""
    s = svc(request)
    sid = row["id"]
    view = _existing(row, view)
    with s.sessions.locked(sid):
        current = s.sessions.get_row(sid)
        if need_inputs(current["doc"], view).get("mask"):
            _idle(s, sid, f"view {view!r}: mask")
        s.sessions.delete_mask(current, view)
    return Response(status_code=204)
