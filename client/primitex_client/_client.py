"""The HTTP client: auth, timeouts, retries with backoff, and the session-level calls of docs/api.md."""

from __future__ import annotations

import contextlib
import json
import os
import re
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from email.utils import parsedate_to_datetime
from pathlib import Path
from typing import Any

import httpx

from ._errors import APIError, ConnectionFailed, InputError, NameTakenError, NotFoundError, error_from_response
from ._models import Health, SessionInfo
from ._retry import RETRY_STATUSES, Retry
from ._session import Session, session_path

DEFAULT_URL = "http://127.0.0.1:8000"
NAME_RE = re.compile(r"[A-Za-z0-9._-]{1,100}")
BodyFactory = Callable[[contextlib.ExitStack], dict[str, Any]]

__version__ = "0.1.0"


class Client:
    """A connection to one Primitex service: `Client("http://host:8000", token=None)`.

    The token comes from `token` or else PRIMITEX_TOKEN, the URL from `base_url` or else PRIMITEX_SERVER.
    Requests that fail to connect, time out, or get 429/502/503/504 are retried with exponential backoff
    for up to `retry.total_s` seconds; other 4xx/5xx answers raise a `PrimitexError` at once.
    """

    def __init__(self, base_url: str | None = None, token: str | None = None, *, timeout: float = 30.0,
                 connect_timeout: float = 10.0, upload_timeout: float = 600.0, stream_timeout: float = 60.0,
                 retry: Retry | None = None, transport: httpx.BaseTransport | None = None,
                 headers: Mapping[str, str] | None = None) -> None:
        """Open an httpx client; `stream_timeout` is the longest silence tolerated on an event stream."""
        url = (base_url or os.environ.get("PRIMITEX_SERVER") or DEFAULT_URL).strip().rstrip("/")
        if "://" not in url:
            url = f"http://{url}"
        if not url.startswith(("http://", "https://")):
            raise InputError(f"server URL must start with http:// or https://, got {url!r}")
        self.base_url = url
        self.token = token if token is not None else (os.environ.get("PRIMITEX_TOKEN") or None)
        self.retry = retry if retry is not None else Retry()
        self._timeout = httpx.Timeout(timeout, connect=connect_timeout)
        self._upload_timeout = httpx.Timeout(upload_timeout, connect=connect_timeout)
        self._stream_timeout = httpx.Timeout(connect_timeout, read=stream_timeout)
        hdrs = {"User-Agent": f"primitex-client/{__version__}", **(headers or {})}
        if self.token:
            hdrs["Authorization"] = f"Bearer {self.token}"
        self._http = httpx.Client(base_url=url, timeout=self._timeout, transport=transport, headers=hdrs)

    # ---- plumbing ----------------------------------------------------------------------------------------------
    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def __enter__(self) -> Client:
        """Use as a context manager that closes the pool."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the pool."""
        self.close()

    def __repr__(self) -> str:
        """Show the server."""
        return f"Client({self.base_url!r})"

    def request(self, method: str, path: str, *, context: str = "", body: BodyFactory | None = None,
                retry: Retry | None = None, **kwargs: Any) -> httpx.Response:
        """Send one API request with retries; `body(stack)` rebuilds upload kwargs for every attempt."""
        policy = retry or self.retry
        start = time.monotonic()
        attempt = 0
        while True:
            with contextlib.ExitStack() as stack:
                kw = dict(kwargs)
                if body is not None:
                    kw.update(body(stack))
                try:
                    resp = self._http.request(method, path, **kw)
                except httpx.TransportError as exc:
                    wait = self._next_wait(policy, attempt, start, None)
                    if wait is None:
                        raise ConnectionFailed(self._unreachable(exc, start), detail=str(exc)) from exc
                    attempt += 1
                    time.sleep(wait)
                    continue
            if resp.status_code in RETRY_STATUSES:
                wait = self._next_wait(policy, attempt, start, resp)
                if wait is not None:
                    attempt += 1
                    time.sleep(wait)
                    continue
            if resp.is_error:
                raise error_from_response(resp, context)
            return resp

    def _next_wait(self, policy: Retry, attempt: int, start: float, resp: httpx.Response | None) -> float | None:
        """Seconds to wait before the next attempt, or None when the retry budget is spent."""
        wait = policy.delay(attempt)
        if resp is not None and (after := _retry_after(resp)) is not None:
            wait = after
        if time.monotonic() - start + wait > policy.total_s:
            return None
        return wait

    def _unreachable(self, exc: BaseException, start: float) -> str:
        """A one-line 'server unreachable' message."""
        what = type(exc).__name__
        detail = str(exc) or what
        spent = time.monotonic() - start
        tried = f" (retried for {spent:.0f}s)" if spent >= 1 else ""
        return f"cannot reach the Primitex server at {self.base_url}: {detail}{tried}"

    @contextlib.contextmanager
    def _stream(self, method: str, path: str, **kwargs: Any) -> Iterator[httpx.Response]:
        """Open a streaming response (no retries: the event stream reconnects by itself); raise on error status."""
        req = self._http.build_request(method, path, timeout=self._stream_timeout, **kwargs)
        resp = self._http.send(req, stream=True)
        try:
            if resp.is_error:
                resp.read()
                raise error_from_response(resp)
            yield resp
        finally:
            resp.close()

    def json(self, method: str, path: str, **kwargs: Any) -> Any:
        """A request whose answer is JSON (204 gives None)."""
        resp = self.request(method, path, **kwargs)
        if resp.status_code == 204 or not resp.content:
            return None
        try:
            return resp.json()
        except ValueError:
            from ._errors import ProtocolError

            raise ProtocolError(f"{method} {path}: the server's answer is not JSON: {resp.text[:200]!r}",
                                status=resp.status_code, response=resp) from None

    # ---- service --------------------------------------------------------------------------------------------
    def health(self) -> Health:
        """GET /health (no token needed): whether the server is up, its version and workers."""
        return Health.from_dict(self.json("GET", "/health"))

    def wait_ready(self, timeout_s: float = 60.0, interval_s: float = 0.5) -> Health:
        """Poll /health until the server answers 200 (or raise ConnectionFailed after `timeout_s`)."""
        deadline = time.monotonic() + timeout_s
        last: BaseException | None = None
        while True:
            try:
                return Health.from_dict(self.json("GET", "/health", retry=Retry(total_s=0)))
            except (ConnectionFailed, APIError) as exc:
                last = exc
            if time.monotonic() >= deadline:
                raise ConnectionFailed(f"the Primitex server at {self.base_url} was not ready within "
                                       f"{timeout_s:.0f}s: {last}")
            time.sleep(interval_s)

    def sessions(self) -> list[Session]:
        """Every session on the server, newest first."""
        body = self.json("GET", "/v1/sessions")
        items = body.get("sessions", []) if isinstance(body, dict) else []
        return [Session(self, SessionInfo.from_dict(d)) for d in items]

    def session(self, sid: str) -> Session:
        """Reattach to a session by name or id (NotFoundError when there is none)."""
        return Session(self, self.session_info(sid))

    def session_info(self, sid: str) -> SessionInfo:
        """GET one Session object."""
        try:
            return SessionInfo.from_dict(self.json("GET", session_path(sid)))
        except NotFoundError as exc:
            exc.message = f"no session named {sid!r} on {self.base_url} ({exc.message})"
            raise

    def delete_session(self, sid: str) -> None:
        """Delete a session (cancels its solve; referenced files are never touched)."""
        self.request("DELETE", session_path(sid), context=f"delete session {sid}")

    def create_session(self, name: str, rig: str | os.PathLike[str], camera: str | os.PathLike[str], *,
                       reference: bool = False, rig_files: Sequence[str | os.PathLike[str]] | None = None,
                       settings: Mapping[str, Any] | None = None) -> Session:
        """Create (or, with identical inputs, get back) the session `name`: upload or reference rig and camera.

        With `reference=True` the paths are sent, not the files: they must be on storage the server sees,
        under one of its allowed roots. Uploading sends the files a rig refers to as well (a rig JSON's mesh,
        an OBJ's targets, a .gltf's buffers and images), each under its path relative to the rig's folder, plus
        any `rig_files` (under that relative path when inside the rig's folder, else under their base name, so
        the server keeps them beside the rig). Raises NameTakenError (409) when `name` exists with other
        inputs. `Session.created` says whether it is new.
        """
        if not isinstance(name, str) or not NAME_RE.fullmatch(name):
            raise InputError(f"session name must be 1-100 of A-Z a-z 0-9 . _ -, got {name!r}")
        rig_p, cam_p = Path(rig).expanduser(), Path(camera).expanduser()
        for what, p in (("rig", rig_p), ("camera", cam_p)):
            if not p.is_file():
                raise InputError(f"{what} file not found: {p}")
        if reference:
            payload: dict[str, Any] = {"name": name, "rig_path": os.path.abspath(rig_p),
                                       "camera_path": os.path.abspath(cam_p)}
            if settings is not None:
                payload["settings"] = dict(settings)
            kwargs: dict[str, Any] = {"json": payload}
            body = None
        else:
            extra = upload_rig_files(rig_p, rig_files or ())

            def body(stack: contextlib.ExitStack) -> dict[str, Any]:
                files = [("rig", (rig_p.name, stack.enter_context(rig_p.open("rb")), "application/octet-stream")),
                         ("camera", (cam_p.name, stack.enter_context(cam_p.open("rb")), "application/json"))]
                files += [("rig_files", (n, stack.enter_context(p.open("rb")), "application/octet-stream"))
                          for n, p in extra]
                return {"files": files}

            data = {"name": name}
            if settings is not None:
                data["settings"] = json.dumps(dict(settings))
            kwargs = {"data": data, "timeout": self._upload_timeout}
        try:
            resp = self.request("POST", "/v1/sessions", body=body, context=f"create session {name}", **kwargs)
        except APIError as exc:
            if exc.status == 409:
                raise NameTakenError(
                    f"session name {name!r} is taken by a session with other inputs (rig, camera or settings): "
                    f"use another --name, or delete it first ({exc.message})",
                    status=409, detail=exc.detail, response=exc.response) from None
            raise
        try:
            info = SessionInfo.from_dict(resp.json())
        except ValueError as exc:
            from ._errors import ProtocolError

            raise ProtocolError(f"create session {name}: answer is not JSON", status=resp.status_code) from exc
        return Session(self, info, created=resp.status_code == 201)


def _retry_after(resp: httpx.Response) -> float | None:
    """Seconds from a Retry-After header (delta-seconds or an HTTP date), capped at 30."""
    value = resp.headers.get("Retry-After")
    if not value:
        return None
    try:
        return min(30.0, max(0.0, float(value)))
    except ValueError:
        pass
    try:
        return min(30.0, max(0.0, parsedate_to_datetime(value).timestamp() - time.time()))
    except (TypeError, ValueError):
        return None


def upload_rig_files(rig: Path, rig_files: Sequence[str | os.PathLike[str]] = ()) -> list[tuple[str, Path]]:
    """Every file to send beside `rig` as (upload name, local path): its dependencies, then the extra `rig_files`.

    An extra file inside the rig's folder goes under its relative path, one outside under its base name (the
    server keeps it beside the rig). InputError when a file is missing or two different files would get the
    same upload name; the same file named twice is sent once.
    """
    out = rig_dependencies(rig)
    for p in map(Path, rig_files):
        out.append((relative_to_rig(rig, p) or p.name, p))
    seen: dict[str, Path] = {}
    unique: list[tuple[str, Path]] = []
    for name, p in out:
        if not p.is_file():
            raise InputError(f"rig file not found: {p}")
        if name in seen:
            if os.path.samefile(seen[name], p):
                continue
            raise InputError(f"rig files {seen[name]} and {p} would both be uploaded as {name!r}")
        seen[name] = p
        unique.append((name, p))
    return unique


def rig_dependencies(rig: Path) -> list[tuple[str, Path]]:
    """Files a rig refers to, as (upload name, local path): a rig JSON's mesh and targets, glTF buffers/images.

    The upload name is the file's path relative to the rig file's folder (`meshes/face.obj`,
    `blendshapes/smile.obj`), which is where the server stores it (docs/api.md). A file outside the rig's
    folder (an absolute path or `..`) cannot be stored there: InputError naming it.
    """
    suffix = rig.suffix.lower()
    deps: list[Path] = []
    if suffix == ".json":
        try:
            doc = json.loads(rig.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"rig JSON {rig} is not readable JSON: {exc}") from None
        if not isinstance(doc, dict):
            raise InputError(f"rig JSON {rig} is not a JSON object")
        mesh = doc.get("mesh")
        if isinstance(mesh, str):
            mesh_p = rig.parent / mesh
            deps.append(mesh_p)
            if mesh_p.suffix.lower() == ".gltf":
                deps += _gltf_dependencies(mesh_p)
            elif mesh_p.suffix.lower() == ".obj":
                tdir = doc.get("targets_dir")
                deps += _obj_targets(mesh_p, rig.parent / tdir if isinstance(tdir, str) else None)
    elif suffix == ".gltf":
        deps += _gltf_dependencies(rig)
    elif suffix == ".obj":
        deps += _obj_targets(rig, None)
    out: list[tuple[str, Path]] = []
    for p in deps:
        rel = relative_to_rig(rig, p)
        if rel is None:
            raise InputError(f"rig {rig} refers to {p}, which is outside the rig's folder {rig.parent}: the server "
                             "stores a rig's files beside it, so move the file into that folder (or use "
                             "--reference)")
        out.append((rel, p))
    return out


def relative_to_rig(rig: Path, path: Path) -> str | None:
    """`path` relative to the rig file's folder with '/' separators, or None when it lies outside that folder."""
    base = os.path.normpath(os.path.abspath(rig.parent))
    full = os.path.normpath(os.path.abspath(path))
    try:
        rel = os.path.relpath(full, base)
    except ValueError:  # another drive (Windows)
        return None
    if os.path.isabs(rel) or rel == os.curdir or rel == os.pardir or rel.startswith(os.pardir + os.sep):
        return None
    return Path(rel).as_posix()


def _gltf_dependencies(gltf: Path) -> list[Path]:
    """External buffers and images of a .gltf (data: URIs need nothing)."""
    try:
        doc = json.loads(gltf.read_text())
    except (OSError, ValueError):
        return []  # missing or broken: the server's check names the problem
    uris = [b.get("uri") for key in ("buffers", "images") for b in doc.get(key) or [] if isinstance(b, dict)]
    return [gltf.parent / u for u in uris if isinstance(u, str) and not u.startswith("data:")]


def _obj_targets(obj: Path, targets_dir: Path | None) -> list[Path]:
    """An OBJ rig's target OBJs: those in its targets_dir, or else in <stem>_targets/ or targets/ beside it."""
    cands = [targets_dir] if targets_dir is not None else [obj.with_name(f"{obj.stem}_targets"),
                                                           obj.with_name("targets")]
    for d in cands:
        if d is not None and d.is_dir():
            return [p for p in sorted(d.iterdir()) if p.suffix.lower() == ".obj" and p.is_file()]
    return []
