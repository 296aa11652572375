"""The /v1 routes of docs/api.md: thin handlers over Sessions, Scheduler, the store and the event stream.

Blocking work (file checks, rig loading, SQLite writes) runs in the thread pool, never in the event loop.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Depends, Header, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, StreamingResponse
from fastapi.sse import EventSourceResponse
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from . import models as m
from .events import MAX_EVENT_ID, follow, jsonl_line, parse_last_event_id, sse_item
from .files import UploadTooLarge, receive_to_temp
from .results import MEDIA, SUFFIX, export_bytes, result_doc
from .scheduler import public_solve
from .security import ApiError
from .sessions import MASK_EXTS, MAX_FRAME, PLATE_EXT

router = APIRouter(prefix="/v1")
Frame = Annotated[int, PathParam(ge=0, le=MAX_FRAME, description="frame number")]
ERRORS: dict[int | str, dict[str, Any]] = {s: {"model": m.ErrorOut} for s in (400, 401, 403, 404, 409, 413)}
# a route whose answer is not JSON (the SSE stream) still answers its errors in JSON: say so in the schema
JSON_ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"description": "error", "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorOut"}}}}
    for s in (400, 401, 403, 404, 409, 413)}
VALIDATION_ERROR: dict[int | str, dict[str, Any]] = {422: {"description": "Validation Error", "content": {
    "application/json": {"schema": {"$ref": "#/components/schemas/HTTPValidationError"}}}}}


def svc(request: Request) -> Any:
    """The app's Service (store, sessions, scheduler, hub, config)."""
    return request.app.state.service


def session_row(sid: Annotated[str, PathParam(max_length=200)], request: Request) -> dict[str, Any]:
    """Dependency: the session named by {sid} (id or name), else 404."""
    return svc(request).sessions.get_row(sid)


Row = Annotated[dict[str, Any], Depends(session_row)]


def _view(request: Request, sid: str) -> dict[str, Any]:
    s = svc(request)
    return s.sessions.view(s.sessions.get_row(sid))


# ---- sessions -------------------------------------------------------------------------------------------
_CREATE_BODY = {
    "requestBody": {"required": True, "content": {
        "application/json": {"schema": m.SessionReference.model_json_schema()},
        "multipart/form-data": {"schema": {
            "type": "object", "required": ["name", "rig", "camera"],
            "properties": {"name": {"type": "string", "pattern": m.NAME_PATTERN},
                           "rig": {"type": "string", "format": "binary"},
                           "rig_files": {"type": "array", "items": {"type": "string", "format": "binary"}},
                           "camera": {"type": "string", "format": "binary"},
                           "settings": {"type": "string", "description": "JSON object of solve settings"}}}}}}}


@router.post("/sessions", response_model=m.Session, status_code=201, openapi_extra=_CREATE_BODY,
             responses={200: {"model": m.Session, "description": "the existing session (same name and inputs)"},
                        **ERRORS, **VALIDATION_ERROR})
async def create_session(request: Request) -> Any:
    """Create a session from uploaded files (multipart) or referenced paths (JSON); idempotent by name."""
    s = svc(request)
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    length = request.headers.get("content-length")
    if length and length.isdigit() and int(length) > 4 * s.config.max_upload_bytes:
        raise ApiError(413, f"request body of {int(length)} bytes is over the upload limit")
    if ctype == "application/json":
        try:
            raw = await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ApiError(400, f"request body is not valid JSON ({exc})") from None
        try:
            req = m.SessionReference.model_validate(raw)
        except ValidationError as exc:
            raise RequestValidationError(exc.errors(include_url=False)) from None
        row, created = await run_in_threadpool(s.sessions.create_reference, req.name, req.rig_path, req.camera_path,
                                               req.settings)
    elif ctype == "multipart/form-data":
        form = await request.form(max_files=1000, max_fields=50, max_part_size=1 << 20)
        try:
            row, created = await run_in_threadpool(_create_from_form, s, form)
        finally:
            await form.close()
    else:
        raise ApiError(400, f"content type {ctype or 'none'!r}: send multipart/form-data (uploads) or "
                       "application/json (referenced paths)")
    return JSONResponse(s.sessions.view(row), status_code=201 if created else 200)


def _create_from_form(s: Any, form: Any) -> tuple[dict[str, Any], bool]:
    import re

    unknown = sorted(set(form.keys()) - {"name", "rig", "rig_files", "camera", "settings"})
    if unknown:
        raise ApiError(400, f"unknown form field(s) {', '.join(unknown)}; expected name, rig, rig_files, camera, "
                       "settings")
    name = form.get("name")
    if not isinstance(name, str) or not re.fullmatch(m.NAME_PATTERN, name):
        raise ApiError(400, f"name {name if isinstance(name, str) else None!r}: required, 1-100 of A-Z a-z 0-9 . _ -")

    def one_file(field: str) -> Any:
        items = form.getlist(field)
        if len(items) != 1 or isinstance(items[0], str):
            raise ApiError(400, f"{field}: exactly one uploaded file is required")
        return items[0]

    rig, cam = one_file("rig"), one_file("camera")
    extra = form.getlist("rig_files")
    if any(isinstance(f, str) for f in extra):
        raise ApiError(400, "rig_files: every item must be an uploaded file")
    settings = form.get("settings")
    if settings is not None and not isinstance(settings, str):
        raise ApiError(400, "settings must be a JSON string, not a file")
    for f in [rig, cam, *extra]:
        if f.size is not None and f.size > s.config.max_upload_bytes:
            raise ApiError(413, f"{f.filename} is larger than the upload limit of {s.config.max_upload_mb} MiB")
    return s.sessions.create_upload(name, (rig.filename, rig.file), [(f.filename, f.file) for f in extra],
                                    (cam.filename, cam.file), settings)


@router.get("/sessions", response_model=m.SessionList, responses=ERRORS)
def list_sessions(request: Request) -> Any:
    """Every session, newest first."""
    s = svc(request)
    out = []
    for sid in s.store.session_ids():
        row = s.store.session_row(sid)
        if row is not None:
            out.append(s.sessions.view(row))
    return {"sessions": out}


@router.get("/sessions/{sid}", response_model=m.Session, responses=ERRORS)
def get_session(row: Row, request: Request) -> Any:
    """One session."""
    return svc(request).sessions.view(row)


@router.delete("/sessions/{sid}", status_code=204, responses=ERRORS)
def delete_session(row: Row, request: Request) -> Response:
    """Cancel the session's solve and remove it with its own files (referenced files stay)."""
    s = svc(request)
    sid = row["id"]
    with s.sessions.locked(sid):
        s.scheduler.forget_session(sid)
        with s.store.transaction() as tx:
            tx.delete_session(sid)
        s.sessions.delete_files(sid)
    s.hub.publish(sid)
    return Response(status_code=204)


# ---- plates ---------------------------------------------------------------------------------------------
@router.put("/sessions/{sid}/plates/{frame}", response_model=m.Session, responses=ERRORS,
            openapi_extra={"requestBody": {"required": True, "content": {
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}})
async def put_plate(row: Row, frame: Frame, request: Request,
                    ext: Annotated[str, Query(pattern=PLATE_EXT.pattern, description="file extension")] = "exr",
                    layer: Annotated[str | None, Query(min_length=1, max_length=200, pattern=m.LAYER_PATTERN,
                                                       description=m.LAYER_HELP)] = None
                    ) -> Any:
    """Upload one frame's plate (streamed to disk, checked, renamed into place); answers the Session.

    The same bytes again are a no-op (200, even while a solve runs); other bytes while a solve is queued or
    running are a 409.
    """
    s = svc(request)
    sid = row["id"]
    return await _receive_upload(
        request, sid, s.store.session_dir(sid) / "plates", f"plate.{frame}.{ext}", f"plate {frame}", "plates",
        lambda cur, sha: s.sessions.plate_unchanged(cur, frame, ext, sha, layer),
        lambda cur, tmp, sha: s.sessions.put_plate(cur, frame, ext, tmp, sha, layer))


async def _receive_upload(request: Request, sid: str, folder: Path, name: str, what: str, things: str,
                          unchanged: Callable[[dict[str, Any], str], bool],
                          put: Callable[[dict[str, Any], Path, str], object]) -> Any:
    """Stream a body into a temporary file in `folder`, then, under the session's lock: nothing when
    `unchanged(row, sha)` (the same bytes again), 409 while a solve is queued or running (a worker may be reading
    the file), else `put(row, tmp, sha)`. Answers the Session."""
    s = svc(request)
    try:
        tmp, sha = await receive_to_temp(request.stream(), folder, name, s.config.max_upload_bytes)
    except UploadTooLarge as exc:
        raise ApiError(413, str(exc)) from None

    def commit() -> None:
        try:
            with s.sessions.locked(sid):
                current = s.sessions.get_row(sid)
                if unchanged(current, sha):
                    return
                if s.scheduler.active(sid):
                    raise ApiError(409, f"{what}: a solve of this session is queued or running, so {things} cannot "
                                   "change until it ends (only the same bytes again are accepted)")
                put(current, tmp, sha)
        finally:
            tmp.unlink(missing_ok=True)

    await run_in_threadpool(commit)
    return await run_in_threadpool(_view, request, sid)


@router.post("/sessions/{sid}/plates", response_model=m.Session, responses=ERRORS)
def reference_plates(row: Row, body: m.PlatesReference, request: Request) -> Any:
    """Point the session at a plate pattern + frame range under an allowed root."""
    s = svc(request)
    sid = row["id"]
    with s.sessions.locked(sid):
        if s.scheduler.active(sid):
            raise ApiError(409, "a solve of this session is queued or running: plates cannot change until it ends")
        s.sessions.reference_plates(s.sessions.get_row(sid), body.pattern, body.frames, body.colorspace,
                                    body.layer)
    return _view(request, sid)


@router.get("/sessions/{sid}/plates", response_model=m.PlatesOut, responses=ERRORS)
def get_plates(row: Row) -> Any:
    """The session's plates: source, pattern, frames, resolution and the SHA-256 of each uploaded frame."""
    p = row["doc"].get("plates") or {}
    sha = (p.get("sha") or {}) if p.get("source") == "upload" else {}
    return {"source": p.get("source"), "pattern": p.get("pattern"), "layer": p.get("layer"),
            "frames": p.get("frames") or [],
            "resolution": p.get("resolution"), "sha256": {str(k): sha[k] for k in sorted(sha, key=int)}}


# ---- keys and mask --------------------------------------------------------------------------------------
@router.put("/sessions/{sid}/keys/{frame}", response_model=m.KeyOut, responses=ERRORS)
def put_key(row: Row, frame: Frame, params: Annotated[m.Params, Body(max_length=10000)], request: Request) -> Any:
    """Set a key: a params dict of the rig's controls."""
    return {"frame": frame, "params": svc(request).sessions.put_key(row, frame, params)}


@router.get("/sessions/{sid}/keys", response_model=dict[str, dict[str, float]], responses=ERRORS)
def get_keys(row: Row, request: Request) -> Any:
    """Every key, {"frame": params}."""
    return {str(f): p for f, p in svc(request).store.keys(row["id"]).items()}


@router.delete("/sessions/{sid}/keys/{frame}", status_code=204, responses=ERRORS)
def delete_key(row: Row, frame: Frame, request: Request) -> Response:
    """Remove a key."""
    svc(request).sessions.delete_key(row, frame)
    return Response(status_code=204)


@router.put("/sessions/{sid}/mask", response_model=m.Session, responses=ERRORS,
            openapi_extra={"requestBody": {"required": True, "content": {
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}})
async def put_mask(row: Row, request: Request,
                   ext: Annotated[Literal[MASK_EXTS], Query(description="png, exr, json, ...")] = "png"  # type: ignore[valid-type]
                   ) -> Any:
    """Upload a texture-space mask (an image or a mask JSON); answers the Session.

    The same bytes again are a no-op (200, even while a solve runs); other bytes while a solve is queued or
    running are a 409 (a worker may be reading the mask).
    """
    s = svc(request)
    sid = row["id"]
    return await _receive_upload(request, sid, s.store.session_dir(sid), "mask", "mask", "the mask",
                                 lambda cur, sha: s.sessions.mask_unchanged(cur, ext, sha),
                                 lambda cur, tmp, sha: s.sessions.put_mask(cur, ext, tmp))


@router.delete("/sessions/{sid}/mask", status_code=204, responses=ERRORS)
def delete_mask(row: Row, request: Request) -> Response:
    """Remove the mask (409 while a solve is queued or running: a worker may be reading it)."""
    s = svc(request)
    sid = row["id"]
    with s.sessions.locked(sid):
        current = s.sessions.get_row(sid)
        if current["doc"].get("mask") and s.scheduler.active(sid):
            raise ApiError(409, "mask: a solve of this session is queued or running, so the mask cannot be removed "
                           "until it ends")
        s.sessions.delete_mask(current)
    return Response(status_code=204)


# ---- solves ---------------------------------------------------------------------------------------------
@router.post("/sessions/{sid}/solves", response_model=m.Solve, status_code=202, responses=ERRORS)
def start_solve(row: Row, request: Request, body: Annotated[m.SolveRequest | None, Body()] = None) -> Any:
    """Queue a solve of a frame range (frames already solved from the same keys are kept unless resolve)."""
    body = body or m.SolveRequest()
    return svc(request).scheduler.start(row, body.frames, body.levels, body.resolve, body.lock, body.settings)


@router.get("/sessions/{sid}/solves", response_model=m.SolveList, responses=ERRORS)
def list_solves(row: Row, request: Request) -> Any:
    """The session's solves, newest first."""
    return {"solves": [public_solve(d) for d in svc(request).store.solves(row["id"])]}


@router.get("/sessions/{sid}/solves/{solve_id}", response_model=m.Solve, responses=ERRORS)
def get_solve(row: Row, solve_id: Annotated[int, PathParam(ge=1, le=1 << 31)], request: Request) -> Any:
    """One solve."""
    doc = svc(request).store.solve(row["id"], solve_id)
    if doc is None:
        raise ApiError(404, f"no solve {solve_id} in this session")
    return public_solve(doc)


@router.post("/sessions/{sid}/solves/{solve_id}/cancel", response_model=m.Solve, responses=ERRORS)
def cancel_solve(row: Row, solve_id: Annotated[int, PathParam(ge=1, le=1 << 31)], request: Request) -> Any:
    """Cancel a solve between frames (solved frames stay)."""
    return svc(request).scheduler.cancel(row["id"], solve_id)


# ---- events ---------------------------------------------------------------------------------------------
def stream_start(last_event_id: Annotated[str | None, Header(alias="Last-Event-ID")] = None,
                 after: Annotated[int | None, Query(ge=0)] = None) -> int:
    """Dependency: the id a stream starts after (Last-Event-ID header, else ?after)."""
    try:
        return parse_last_event_id(last_event_id, after)
    except ValueError:
        if last_event_id is not None and last_event_id.strip():
            shown = last_event_id if len(last_event_id) <= 40 else last_event_id[:37] + "..."
            raise ApiError(400, f"Last-Event-ID {shown!r} is not an event id (an integer from 0 to "
                           f"{MAX_EVENT_ID})") from None
        raise ApiError(400, f"after={after} is not an event id (an integer from 0 to {MAX_EVENT_ID})") from None


@router.get("/sessions/{sid}/events", response_class=EventSourceResponse, responses=JSON_ERRORS)
async def events_sse(row: Row, request: Request, start: Annotated[int, Depends(stream_start)],
                     until: Annotated[Literal["idle"] | None, Query()] = None) -> Any:
    """The session's events as Server-Sent Events, from after Last-Event-ID; keeps streaming new ones."""
    s = svc(request)
    async for ev in follow(s.store, s.hub, row["id"], start, True, until == "idle", s.scheduler.active,
                           s.exists):
        yield sse_item(ev)


@router.get("/sessions/{sid}/events.jsonl", responses={200: {"content": {"application/x-ndjson": {}}}, **ERRORS})
async def events_jsonl(row: Row, request: Request, start: Annotated[int, Depends(stream_start)],
                       follow_: Annotated[bool, Query(alias="follow")] = False,
                       until: Annotated[Literal["idle"] | None, Query()] = None) -> StreamingResponse:
    """The session's events as JSON lines; without follow it ends after the last event so far."""
    s = svc(request)

    async def gen() -> Any:
        async for ev in follow(s.store, s.hub, row["id"], start, follow_ or until == "idle", until == "idle",
                               s.scheduler.active, s.exists):
            if ev is not None:
                yield jsonl_line(ev)

    return StreamingResponse(gen(), media_type="application/x-ndjson", headers={"Cache-Control": "no-cache"})


# ---- results and previews -------------------------------------------------------------------------------
@router.get("/sessions/{sid}/result", responses={200: {"content": {v: {} for v in MEDIA.values()}}, **ERRORS})
def get_result(row: Row, request: Request,
               format: Annotated[Literal["json", "csv", "anim", "gltf", "usd"], Query()] = "json") -> Response:  # noqa: A002
    """The result JSON (keys and every solved frame) or its CSV / Maya .anim / glTF / USD (.usdc) export."""
    s = svc(request)
    rig = s.sessions.rig(row["id"], row["doc"])
    doc = result_doc(s.store, row["id"], rig)
    if format == "json":
        return JSONResponse(doc)
    from .. import confine
    from ..export_gltf import gltf_source

    camera = s.sessions.camera(row["id"], row["doc"]) if format == "usd" else None
    with confine.confined(s.sessions.read_roots(row["id"])):  # the rig's own file, read as the rig was
        source = gltf_source(row["doc"]["rig"]["path"]) if format == "gltf" else None
        data = export_bytes(doc, format, rig, s.store.session_dir(row["id"]) / "exports", camera, source)
    name = f"{row['name']}.{SUFFIX[format]}"
    return Response(data, media_type=MEDIA[format], headers={"Content-Disposition": f'attachment; filename="{name}"'})


@router.get("/sessions/{sid}/frames/{frame}", response_model=m.FrameOut, responses=ERRORS)
def get_frame(row: Row, frame: Frame, request: Request) -> Any:
    """One solved frame's params and stats."""
    got = svc(request).store.frame(row["id"], frame)
    if got is None:
        raise ApiError(404, f"frame {frame} is not solved")
    return {"frame": frame, "params": got[0], "stats": got[1]}


PREVIEW_HEADERS = {"X-Primitex-Frame": {"description": "the frame the preview shows (when known)",
                                          "schema": {"type": "integer"}},
                   "X-Primitex-Views": {"description": "the views that have previews, comma-separated, main first",
                                        "schema": {"type": "string"}}}


@router.get("/sessions/{sid}/preview/{kind}.png", response_class=Response,
            responses={200: {"content": {"image/png": {}}, "headers": PREVIEW_HEADERS}, **ERRORS})
def get_preview(row: Row, kind: Literal["pyramid", "overlay"], request: Request,
                frame: Annotated[int | None, Query(ge=0, le=MAX_FRAME)] = None,
                view: Annotated[str, Query(min_length=1, max_length=64)] = "main") -> Response:
    """The latest preview PNG of a view (default main) written by the worker (or the one of ?frame=N when it was
    kept); 404 until then, and for a view with no previews.

    `X-Primitex-Frame: N` says which frame it shows (from the worker's preview.json, or the kept folder's name);
    `X-Primitex-Views` lists the views that have previews (main first), so a page can ask for each.
    """
    from ..solve.preview_layout import MAIN, preview_views, view_folder  # the previews folder's layout

    root = svc(request).store.session_dir(row["id"]) / "previews"
    views = preview_views(root)
    if view != MAIN and view not in views:
        there = ", ".join(views) if views else "none yet"
        raise ApiError(404, f"no previews of view {view!r} (views with previews: {there})")
    folder = view_folder(root, view)
    listed = ",".join(views)
    if frame is not None:
        kept = view_folder(root / str(frame), view) / f"{kind}.png"
        data = _read(kept)
        if data is not None:
            return _png(data, frame, listed)
    data, shown = _latest_preview(root / "preview.json", folder, kind)
    what = kind if view == MAIN else f"{kind} (view {view!r})"
    if data is None:
        raise ApiError(404, f"no {what} preview yet")
    if frame is not None and shown != frame:
        raise ApiError(404, f"no {what} preview of frame {frame}")
    return _png(data, shown, listed)


def _png(data: bytes, frame: int | None, views: str = "") -> Response:
    headers = {"Cache-Control": "no-cache"}
    if frame is not None:
        headers["X-Primitex-Frame"] = str(frame)
    if views:
        headers["X-Primitex-Views"] = views
    return Response(data, media_type="image/png", headers=headers)


def _read(path: Path) -> bytes | None:
    try:
        return path.read_bytes()
    except OSError:
        return None


def _latest_preview(meta: Path, folder: Path, kind: str) -> tuple[bytes | None, int | None]:
    """The latest `kind` PNG in `folder` and the frame it shows (None when `meta`, preview.json, does not vouch for it).

    The worker renames every view's PNGs into place first and preview.json last, so preview.json (read first)
    names the PNG's frame when the PNG is not newer than it; a newer PNG belongs to a preview still being written.
    """
    try:
        meta_mtime = meta.stat().st_mtime_ns
        shown: int | None = int(json.loads(meta.read_text())["frame"])
    except (OSError, ValueError, KeyError, TypeError):
        meta_mtime, shown = -1, None
    try:
        with open(folder / f"{kind}.png", "rb") as fh:
            png_mtime = os.fstat(fh.fileno()).st_mtime_ns
            data = fh.read()
    except OSError:
        return None, None
    return data, shown if png_mtime <= meta_mtime else None
