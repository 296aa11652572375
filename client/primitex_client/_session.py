"""A session handle (one shot on the server) and the solve iterator that follows its event stream."""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

from ._errors import APIError, ConflictError, InputError, NotFoundError, ProtocolError, SolveCancelled, SolveFailed
from ._frames import frame_list, frames_str, has_frame_token, parse_frames, plate_path
from ._models import Event, FrameResult, SessionInfo, SolveInfo, ViewInfo
from ._stream import EventStream

if TYPE_CHECKING:
    from ._client import Client

RESULT_FORMATS = ("json", "csv", "anim", "gltf", "usd")
UploadCallback = Callable[[int, Path, str], None]


def session_path(sid: str, *parts: object) -> str:
    """The URL path of a session (by id or name) or of something under it."""
    if not sid:
        raise InputError("empty session name or id")
    tail = "".join(f"/{quote(str(p), safe='')}" for p in parts)
    return f"/v1/sessions/{quote(str(sid), safe='')}{tail}"


def _check_params(params: Mapping[str, Any], what: str) -> dict[str, float]:
    """A params dict of finite numbers by control name, or InputError saying which entry is wrong."""
    if not isinstance(params, Mapping):
        raise InputError(f"{what}: params must be a JSON object of control: value, got {type(params).__name__}")
    out: dict[str, float] = {}
    for k, v in params.items():
        if not isinstance(k, str) or not k:
            raise InputError(f"{what}: control names must be non-empty strings, got {k!r}")
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise InputError(f"{what}: control {k!r} must be a finite number, got {v!r}")
        out[k] = float(v)
    return out


def _sha256(path: Path) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _umask() -> int:
    """The process's umask (read from /proc where it can be, so nothing changes it even for a moment)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write a file through a temporary file in the same folder and a rename (no half-written results)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; a result is an ordinary file (as `open` makes it)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return out


class Session:
    """One shot on the server; made by `Client.create_session` or `Client.session(name_or_id)`."""

    def __init__(self, client: Client, info: SessionInfo, created: bool = False) -> None:
        """Wrap a Session object; `created` is True when the create call made it (201) rather than found it."""
        self.client = client
        self.info = info
        self.created = created

    @property
    def id(self) -> str:
        """The server's session id (s_...)."""
        return self.info.id

    @property
    def name(self) -> str:
        """The session's unique name."""
        return self.info.name

    @property
    def state(self) -> str:
        """The state as last fetched (see `refresh`)."""
        return self.info.state

    def __repr__(self) -> str:
        """Name, id and last known state."""
        return f"Session({self.name!r}, id={self.id!r}, state={self.state!r})"

    def _path(self, *parts: object) -> str:
        return session_path(self.id, *parts)

    def refresh(self) -> SessionInfo:
        """Fetch the session again and return it."""
        self.info = self.client.session_info(self.id)
        return self.info

    def delete(self) -> None:
        """Delete the session on the server (cancels its solve)."""
        self.client.delete_session(self.id)

    # ---- plates ------------------------------------------------------------------------------------------------
    def plates(self) -> dict[str, Any]:
        """GET the session's plates: source, pattern, frames (a list) and resolution."""
        return self.client.json("GET", self._path("plates"))

    def add_plates(self, pattern: str | os.PathLike[str], frames: str | Sequence[int] | int | None = None, *,
                   reference: bool = False, colorspace: str | None = None, layer: str | None = None,
                   on_upload: UploadCallback | None = None, wait_if_busy: bool = True) -> SessionInfo:
        """Upload a plate sequence frame by frame, or with `reference=True` point the server at it.

        `pattern` takes ``####``, ``%04d`` or ``@`` frame tokens. Uploads go one PUT per frame; a frame the
        server already holds with the same SHA-256 (GET .../plates lists them as `sha256`) is skipped, also
        while a solve runs. `on_upload(frame, path, "uploaded"|"skipped")` reports each frame. Other plates
        cannot change while a solve runs (409): with `wait_if_busy` the upload waits for it to end. Returns
        the session as it is afterwards. `layer` names the layer of multi-layer EXRs to read (``diffuse`` for
        ``diffuse.R``...), for uploaded and referenced plates alike.
        """
        if reference:
            pat = str(pattern)
            body: dict[str, Any] = {"pattern": pat if pat.startswith("/") else os.path.abspath(pat),
                                    "frames": None if frames is None else frames_str(frames),
                                    "colorspace": colorspace}
            if layer is not None:  # sent only when named: a server without layers takes the body as before
                body["layer"] = layer
            doc = self._when_idle(wait_if_busy, lambda: self.client.json(
                "POST", self._path("plates"), json=body, context=f"reference plates {pat}"))
            self.info = SessionInfo.from_dict(doc)
            return self.info
        if colorspace is not None:
            raise InputError("colorspace applies to referenced plates only (reference=True)")
        if frames is None:
            raise InputError("add_plates needs frames= to upload (e.g. '1001-1100')")
        self._upload_plates(pattern, frames, layer, on_upload, wait_if_busy)
        return self.refresh()

    def _upload_plates(self, pattern: str | os.PathLike[str], frames: str | Sequence[int] | int, layer: str | None,
                       on_upload: UploadCallback | None, wait_if_busy: bool, view: str | None = None) -> None:
        """Upload the frames' plates the server does not hold with the same SHA-256 (of the view `view`; None:
        the session's own)."""
        wanted = frame_list(frames)
        if not has_frame_token(pattern) and len(wanted) != 1:
            raise InputError(f"plate {pattern} has no frame token (####, %04d, @) but {len(wanted)} frames were given")
        paths = {f: plate_path(pattern, f) for f in wanted}
        missing = [str(p) for p in paths.values() if not p.is_file()]
        if missing:
            more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
            raise InputError(f"{len(missing)} plate file(s) missing: {', '.join(missing[:5])}{more}")
        digests = self._plate_digests(layer, view)
        for f, p in paths.items():
            if f in digests and digests[f] == _sha256(p):
                if on_upload:
                    on_upload(f, p, "skipped")
                continue
            self._when_idle(wait_if_busy, lambda f=f, p=p: self.upload_plate(f, p, layer, view))
            if on_upload:
                on_upload(f, p, "uploaded")

    def _when_idle(self, wait: bool, call: Callable[[], Any]) -> Any:
        """Run `call`; on 409 while a solve runs (and `wait`), wait for the session to go idle and run it again."""
        while True:
            try:
                return call()
            except ConflictError:
                if not wait or not self.refresh().active:
                    raise
                self.wait_idle()

    def wait_idle(self) -> SessionInfo:
        """Block until no solve of this session is queued or running (following its events); return the session."""
        while True:
            info = self.refresh()
            if not info.active:
                return info
            for _ in self.events(after=info.last_event_id, until="idle"):
                pass

    def upload_plate(self, frame: int, path: str | os.PathLike[str], layer: str | None = None,
                     view: str | None = None) -> Any:
        """PUT one plate file (streamed from disk, retried from the start on connection errors); of the view
        `view` when given (None: the session's own plates, the view main's)."""
        p = Path(path)
        ext = p.suffix.lstrip(".").lower()
        if not ext:
            raise InputError(f"plate {p} has no file extension (the server needs one, e.g. .exr)")
        size = p.stat().st_size

        def body(stack: Any) -> dict[str, Any]:
            return {"content": stack.enter_context(p.open("rb")),
                    "headers": {"Content-Type": "application/octet-stream", "Content-Length": str(size)}}

        params = {"ext": ext} if layer is None else {"ext": ext, "layer": layer}
        where = ("plates",) if view is None else ("views", view, "plates")
        return self.client.json("PUT", self._path(*where, int(frame)), params=params, body=body,
                                timeout=self.client._upload_timeout, context=f"upload plate {p.name}")

    def _plate_digests(self, layer: str | None = None, view: str | None = None) -> dict[int, str]:
        """{frame: sha256} of the uploaded plates the server holds (GET .../plates `sha256`; {}: upload everything,
        also when they were uploaded to be read with another layer)."""
        try:
            body = self.plates() if view is None else self.client.json("GET", self._path("views", view, "plates"))
        except NotFoundError:
            return {}
        if not isinstance(body, dict) or body.get("layer") != layer:
            return {}
        raw = body.get("sha256") or {}  # docs/api.md: {"1001": "<hex>", ...} for uploaded plates
        if not isinstance(raw, dict):
            return {}
        out: dict[int, str] = {}
        for k, v in raw.items():
            try:
                out[int(k)] = str(v).lower()
            except (TypeError, ValueError):
                continue
        return out

    # ---- keys and mask ---------------------------------------------------------------------------------------
    def set_key(self, frame: int, params: Mapping[str, float]) -> dict[str, float]:
        """Key `frame` with a params dict ({"jawOpen": 0.2}); the server checks names and ranges (400)."""
        values = _check_params(params, f"key {frame}")
        body = self.client.json("PUT", self._path("keys", int(frame)), json=values, context=f"key {frame}")
        return dict(body.get("params", values)) if isinstance(body, dict) else values

    def keys(self) -> dict[int, dict[str, float]]:
        """Every key of the session, {frame: params}."""
        body = self.client.json("GET", self._path("keys")) or {}
        return {int(k): dict(v) for k, v in body.items()}

    def delete_key(self, frame: int) -> None:
        """Remove the key at `frame`."""
        self.client.request("DELETE", self._path("keys", int(frame)), context=f"delete key {frame}")

    def set_mask(self, mask: str | os.PathLike[str] | Mapping[str, Any]) -> None:
        """Upload a texture-space mask: an image file (.png/.exr) or mask JSON (a path or a dict)."""
        data, ext = mask_bytes(mask)
        self.client.request("PUT", self._path("mask"), params={"ext": ext}, content=data,
                            headers={"Content-Type": "application/octet-stream"}, context="mask")

    def delete_mask(self) -> None:
        """Remove the mask."""
        self.client.request("DELETE", self._path("mask"), context="delete mask")

    # ---- views (several cameras) ---------------------------------------------------------------------------------
    def views(self) -> list[ViewInfo]:
        """Every view of the session: main (its own camera and plates) first, then the others as they were added."""
        body = self.client.json("GET", self._path("views")) or {}
        return [ViewInfo.from_dict(d) for d in body.get("views", [])]

    def add_view(self, name: str, camera: str | os.PathLike[str] | None = None,
                 plates: str | os.PathLike[str] | None = None, frames: str | Sequence[int] | int | None = None, *,
                 weight: float | None = None, mask: str | os.PathLike[str] | Mapping[str, Any] | None = None,
                 reference: bool = False, colorspace: str | None = None, layer: str | None = None,
                 on_upload: UploadCallback | None = None, wait_if_busy: bool = True) -> ViewInfo:
        """Add (or update) the view `name`: another camera of the same performance, solved with the session's.

        `camera` is its camera JSON, `plates` its plate pattern for `frames` (every frame of the session's
        plates is needed at solve time), uploaded (unchanged files are skipped) or with `reference=True` sent
        as paths under the server's allowed roots. `weight` (default 1) weighs its cost; `mask` is its own
        texture-space mask (without one it uses the session's). For "main" only `weight` can be given. Other
        inputs cannot change while a solve runs (409): with `wait_if_busy` it waits for the solve to end.
        """
        from ._views import add_view

        return add_view(self, name, camera, plates, frames, weight, mask, reference, colorspace, layer, on_upload,
                        wait_if_busy)

    def delete_view(self, name: str) -> None:
        """Remove the view `name` (its uploaded files go; referenced files stay)."""
        self.client.request("DELETE", self._path("views", name), context=f"delete view {name}")

    # ---- solves ------------------------------------------------------------------------------------------------
    def start_solve(self, frames: str | Sequence[int] | None = None, levels: Sequence[int] | None = None, *,
                    resolve: bool = False, lock: Sequence[str] = (),
                    settings: Mapping[str, Any] | None = None) -> SolveInfo:
        """POST a solve and return it queued (no waiting); see `solve` for the iterator that follows it."""
        return SolveInfo.from_dict(self.client.json("POST", self._path("solves"),
                                                    json=_solve_body(frames, levels, resolve, lock, settings),
                                                    context="solve"))

    def solve(self, frames: str | Sequence[int] | None = None, levels: Sequence[int] | None = None, *,
              resolve: bool = False, lock: Sequence[str] = (), settings: Mapping[str, Any] | None = None,
              wait_if_busy: bool = True, refine_keys: bool = False) -> SolveRun:
        """Start a solve and iterate its frames as they finish (FrameResult: frame, params, stats).

        Frames already solved with the same keys are kept, not solved again (unless `resolve`). When another
        solve of this session is running (`wait_if_busy`), its frames that are among `frames` are yielded as
        they finish and this solve is sent once it ends. The stream survives dropped connections and server
        restarts (an interrupted solve is resumed), and yields every frame once. Raises SolveFailed or
        SolveCancelled when the solve ends that way. `refine_keys`: line the keys up with their plates first (the
        server refines the camera from them; the result's `camera` holds it), the setting `refine_keys`.
        """
        if refine_keys:
            settings = {**dict(settings or {}), "refine_keys": True}
        return SolveRun(self, _solve_body(frames, levels, resolve, lock, settings), wait_if_busy)

    def solves(self) -> list[SolveInfo]:
        """Every solve of the session."""
        body = self.client.json("GET", self._path("solves")) or {}
        return [SolveInfo.from_dict(d) for d in body.get("solves", [])]

    def get_solve(self, solve_id: int) -> SolveInfo:
        """One solve by id."""
        return SolveInfo.from_dict(self.client.json("GET", self._path("solves", int(solve_id))))

    def active_solve(self) -> SolveInfo | None:
        """The queued or running solve, if any."""
        active = [s for s in self.solves() if s.active]
        return max(active, key=lambda s: s.id) if active else None

    def cancel(self, solve_id: int | None = None) -> SolveInfo | None:
        """Cancel a solve (default: the active one; None when nothing runs). Solved frames stay."""
        if solve_id is None:
            active = self.active_solve()
            if active is None:
                return None
            solve_id = active.id
        return SolveInfo.from_dict(self.client.json("POST", self._path("solves", int(solve_id), "cancel"),
                                                    context=f"cancel solve {solve_id}"))

    def events(self, after: int = 0, until: str | None = None) -> EventStream:
        """The session's events after id `after`, resuming by itself; `until="idle"` ends when nothing runs."""
        return EventStream(self.client, self.id, after=after, until=until)

    # ---- results -----------------------------------------------------------------------------------------------
    def result(self, format: str = "json") -> Any:
        """The result: DESIGN.md's result JSON as a dict, or the csv/anim/gltf/usd export as bytes (404 if none)."""
        if format not in RESULT_FORMATS:
            raise InputError(f"result format must be one of {', '.join(RESULT_FORMATS)}, got {format!r}")
        resp = self.client.request("GET", self._path("result"), params={"format": format},
                                   timeout=self.client._upload_timeout, context="result")
        if format != "json":
            return resp.content
        try:
            body = resp.json()
        except ValueError as exc:
            raise ProtocolError(f"result of {self.name} is not JSON", status=resp.status_code) from exc
        if not isinstance(body, dict) or "frames" not in body:
            raise ProtocolError(f"result of {self.name} is not a result JSON: {str(body)[:200]}")
        return body

    def save_result(self, path: str | os.PathLike[str], format: str = "json",
                    frames: str | Sequence[int] | None = None) -> Path:
        """Write the result (or an export) to `path` atomically; `frames` keeps only those (json only)."""
        if format == "json":
            result = self.result("json")
            if frames is not None:
                result = subset_result(result, frame_list(frames))
            data = (json.dumps(result, indent=1) + "\n").encode()
        else:
            if frames is not None:
                raise InputError("frames= applies to the json format only")
            data = self.result(format)
        return write_bytes_atomic(path, data)

    def frame(self, frame: int) -> FrameResult:
        """One solved frame: params and stats."""
        return FrameResult.from_dict(self.client.json("GET", self._path("frames", int(frame))))


def subset_result(result: Mapping[str, Any], frames: Sequence[int]) -> dict[str, Any]:
    """A result JSON restricted to `frames` (its params list and other fields unchanged)."""
    want = {str(f) for f in frames}
    out = dict(result)
    out["frames"] = {k: v for k, v in (result.get("frames") or {}).items() if k in want}
    if isinstance(result.get("stats"), dict):
        out["stats"] = {k: v for k, v in result["stats"].items() if k in want}
    return out


def _solve_body(frames: str | Sequence[int] | None, levels: Sequence[int] | None, resolve: bool,
                lock: Sequence[str], settings: Mapping[str, Any] | None) -> dict[str, Any]:
    """The POST /solves body, checked locally (frame range syntax, positive integer levels)."""
    body: dict[str, Any] = {}
    if frames is not None:
        body["frames"] = frames_str(frames)
    if levels is not None:
        lv = list(levels)
        if not lv or any(isinstance(x, bool) or not isinstance(x, int) or x <= 0 for x in lv):
            raise InputError(f"levels must be positive integers (texture sizes, e.g. 256, 512), got {lv!r}")
        body["levels"] = lv
    if resolve:
        body["resolve"] = True
    if lock:
        body["lock"] = [str(x) for x in lock]
    if settings:
        body["settings"] = dict(settings)
    return body


class SolveRun(Iterator[FrameResult]):
    """The frames of one solve request as they finish; made by `Session.solve` (the POST is sent at once).

    `solve` is the server's Solve (refreshed at the end), `results` the frames yielded, `kept` the frames
    the server kept from earlier solves, `total` the frames this request covers (keys aside) and `done`
    those finished so far (kept or yielded). `waited_on` lists other solves waited for first.
    """

    def __init__(self, session: Session, body: dict[str, Any], wait_if_busy: bool = True) -> None:
        """Send the solve (or, when one is running and `wait_if_busy`, attach to that one first)."""
        self.session = session
        self._body = body
        self._wait_if_busy = wait_if_busy
        self._want: set[int] | None = set(parse_frames(body["frames"])) if "frames" in body else None
        info = session.refresh()
        self._after = info.last_event_id
        self._keys = set(info.keys)
        self.solve: SolveInfo | None = None
        self.results: list[FrameResult] = []
        self.seen: set[int] = set()
        self.kept = 0
        self.total = len(self._want - self._keys) if self._want is not None else 0
        self.waited_on: list[int] = []
        self._watch: int | None = None
        self._own = False
        self._interrupted = False
        self._kept_known = False
        self._post()
        self._gen = self._run()

    def __iter__(self) -> SolveRun:
        """The run is its own iterator."""
        return self

    def __next__(self) -> FrameResult:
        """The next finished frame."""
        return next(self._gen)

    def close(self) -> None:
        """Stop following the stream (the solve goes on on the server)."""
        self._gen.close()

    def wait(self) -> list[FrameResult]:
        """Consume the run; return every frame it yielded."""
        for _ in self:
            pass
        return list(self.results)

    @property
    def done(self) -> int:
        """Frames of this request finished so far: kept from earlier solves plus those yielded."""
        return min(self.total, self.kept + len(self.seen)) if self.total else len(self.seen)

    def _post(self) -> None:
        """POST the solve; on 409 (one running) attach to the running solve when allowed."""
        for _ in range(5):
            try:
                solve = self.session.start_solve(**_body_kwargs(self._body))
            except ConflictError:
                if not self._wait_if_busy:
                    raise
                other = self.session.active_solve()
                if other is None:
                    continue  # it ended between the POST and the look-up: ask again
                self._watch, self._own, self._interrupted = other.id, False, False
                if other.id not in self.waited_on:
                    self.waited_on.append(other.id)
                    # read its frames from the start of the log (those solved before we came count too, e.g. a
                    # retry after a client was killed): `seen` keeps each frame once
                    self._after = 0
                return
            self.solve = solve
            self._watch, self._own, self._interrupted = solve.id, True, False
            if not self._kept_known:
                # frames yielded while waiting on another solve are counted by the server as kept now
                self.kept = max(0, solve.kept - len(self.seen))
                self._kept_known = True
                if self._want is None:
                    self.total = solve.total
            return
        raise ConflictError("a solve kept being reported as running but none could be found", status=409)

    def _same_request(self, data: Mapping[str, Any]) -> bool:
        """Whether a solve.queued event's frames match this request (a server-side resume of it)."""
        if self._want is None or not data.get("frames"):
            return True
        try:
            return set(parse_frames(str(data["frames"]))) == self._want
        except InputError:
            return False

    def _handle(self, ev: Event) -> FrameResult | tuple[str, str | None] | None:
        """Apply one event: a FrameResult to yield, a (state, error) when the watched solve finished, or None."""
        d = ev.data
        sid = d.get("solve")
        if ev.type == "frame" and sid == self._watch:
            r = FrameResult.from_event(ev)
            if r.frame in self.seen or (self._want is not None and r.frame not in self._want):
                return None
            self.seen.add(r.frame)
            self.results.append(r)
            return r
        if ev.type == "solve.interrupted" and sid == self._watch:
            self._interrupted = True
        elif ev.type == "solve.queued" and self._interrupted and sid != self._watch and self._same_request(d):
            self._watch, self._interrupted = sid, False  # the server resumed our solve as a new one
        elif ev.type == "solve.started" and sid == self._watch:
            self._interrupted = False
        elif ev.type == "solve.finished" and sid == self._watch:
            return (str(d.get("state") or "done"), d.get("error"))
        return None

    def _run(self) -> Iterator[FrameResult]:
        """Follow the event stream until the requested solve finishes, re-sending it after an interruption."""
        while True:
            finished: tuple[str, str | None] | None = None
            events = iter(self.session.events(after=self._after, until="idle"))
            try:
                for ev in events:
                    self._after = ev.id
                    out = self._handle(ev)
                    if isinstance(out, FrameResult):
                        yield out
                    elif out is not None:
                        finished = out
                        break
            finally:
                events.close()  # type: ignore[attr-defined]
            assert self._watch is not None
            if finished is None:  # the stream ended with nothing running (or the server went away cleanly)
                info = self.session.get_solve(self._watch)
                if info.active:
                    time.sleep(0.2)  # the server ended the stream early (shutting down?): look again shortly
                    continue
                if info.state == "interrupted":
                    self._post()  # "the next solve call resumes it"
                    continue
                finished = (info.state, info.error)
            if not self._own:
                self._post()  # the solve we waited for is over: now ours
                continue
            state, error = finished
            try:
                self.solve = self.session.get_solve(self._watch)
            except APIError:
                pass
            if state == "failed":
                raise SolveFailed(f"solve {self._watch} of {self.session.name} failed: {error or 'no reason given'}",
                                  solve=self.solve)
            if state == "cancelled":
                raise SolveCancelled(f"solve {self._watch} of {self.session.name} was cancelled", solve=self.solve)
            if state == "interrupted":
                self._post()
                continue
            return


def _body_kwargs(body: Mapping[str, Any]) -> dict[str, Any]:
    """Session.start_solve keyword arguments from a solve body."""
    return {"frames": body.get("frames"), "levels": body.get("levels"), "resolve": bool(body.get("resolve")),
            "lock": body.get("lock") or (), "settings": body.get("settings")}


def mask_bytes(mask: str | os.PathLike[str] | Mapping[str, Any]) -> tuple[bytes, str]:
    """A mask's bytes and extension for upload: a mask JSON dict, or an image or mask JSON file."""
    if isinstance(mask, Mapping):
        return json.dumps(dict(mask)).encode(), "json"
    p = Path(mask)
    if not p.is_file():
        raise InputError(f"mask file not found: {p}")
    return p.read_bytes(), p.suffix.lstrip(".").lower()
