"""primitex_client against an in-memory fake of docs/api.md on httpx.MockTransport: corner cases and the CLI."""

from __future__ import annotations

import hashlib
import json
import re
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import primitex_client as pc
import pytest
from primitex_client import cli
from primitex_client._frames import frame_list, has_frame_token

FAST = pc.Retry(total_s=2.0, initial_s=0.001, max_s=0.01, stream_total_s=2.0)


# ---- a fake server -------------------------------------------------------------------------------------------
class Fake:
    """A small in-memory implementation of the API contract; its 'worker' advances while a stream is open."""

    SOLVE_TO_SESSION = {"queued": "queued", "running": "solving", "done": "done", "failed": "failed",
                        "cancelled": "cancelled", "interrupted": "interrupted"}

    def __init__(self, token: str | None = None) -> None:
        self.token = token
        self.sessions: dict[str, dict[str, Any]] = {}
        self.log: list[tuple[str, str, dict[str, str]]] = []  # method, path, selected headers
        self.bodies: list[bytes] = []
        self.connect_failures = 0  # the next N requests fail to connect
        self.statuses: list[int] = []  # the next requests answer these statuses (then normally)
        self.drop_after: list[int] = []  # per stream connection: drop after this many events (then normal)
        self.tick_hook: Callable[[dict[str, Any]], bool] | None = None  # replaces the default worker step
        self.fail_solve = False
        self.expose_sha = True
        self.stream_connections: list[dict[str, str]] = []
        self.with_views = True  # False: a server from before views (GET .../views is a 404)

    # -- state helpers --
    def session(self, ref: str) -> dict[str, Any]:
        for s in self.sessions.values():
            if ref in (s["id"], s["name"]):
                return s
        raise KeyError(ref)

    def event(self, s: dict[str, Any], type_: str, data: dict[str, Any]) -> None:
        s["events"].append({"id": len(s["events"]) + 1, "type": type_, "time": "2025-01-01T00:00:00Z", "data": data})

    def active(self, s: dict[str, Any]) -> dict[str, Any] | None:
        return next((v for v in s["solves"] if v["state"] in ("queued", "running")), None)

    def view(self, s: dict[str, Any]) -> dict[str, Any]:
        latest = s["solves"][-1] if s["solves"] else None
        frames = sorted(s["plates"])
        return {"id": s["id"], "name": s["name"], "created": "2025-01-01T00:00:00Z",
                "state": self.SOLVE_TO_SESSION[latest["state"]] if latest else "idle",
                "rig": {"source": "upload", "path": "/x/rig.glb", "params": ["jawOpen", "smile"]},
                "camera": {"source": "upload", "path": "/x/camera.json", "resolution": [320, 180]},
                "plates": {"source": "upload" if frames else None, "pattern": "/x/plate.####.exr",
                           "frames": pc.format_frames(frames) if frames else None, "count": len(frames)},
                "keys": sorted(s["keys"]), "mask": False, "views": ["main", *s.get("views", {})], "settings": {},
                "progress": {"solved": latest["solved"] if latest else 0, "total": latest["total"] if latest else 0,
                             "solve_id": latest["id"] if latest else None},
                "last_event_id": len(s["events"]), "error": latest["error"] if latest else None}

    def start_solve(self, s: dict[str, Any], frames: list[int], resolve: bool = False) -> dict[str, Any]:
        todo = [f for f in frames if f not in s["keys"]]
        kept = [] if resolve else [f for f in todo if f in s["solved"]]
        solve = {"id": len(s["solves"]) + 1, "session": s["id"], "state": "queued",
                 "frames": pc.format_frames(frames), "total": len(todo), "solved": len(kept), "kept": len(kept),
                 "segments": 1, "created": "t", "started": None, "finished": None, "error": None,
                 "todo": [f for f in todo if f not in kept]}
        s["solves"].append(solve)
        self.event(s, "solve.queued", {"solve": solve["id"], "frames": solve["frames"], "total": solve["total"],
                                       "kept": solve["kept"]})
        return solve

    def step(self, s: dict[str, Any]) -> bool:
        """One worker step of the active solve; False when there is nothing to do."""
        if self.tick_hook is not None:
            return self.tick_hook(s)
        return self.default_step(s)

    def default_step(self, s: dict[str, Any]) -> bool:
        solve = self.active(s)
        if solve is None:
            return False
        if solve["state"] == "queued":
            solve["state"] = "running"
            self.event(s, "solve.started", {"solve": solve["id"]})
            return True
        if solve["todo"] and self.fail_solve:
            self.finish(s, solve, "failed", "plate 1003: too dark")
            return True
        if solve["todo"]:
            f = solve["todo"].pop(0)
            params = {"jawOpen": (f % 100) / 100, "smile": 0.0}
            s["solved"][f] = params
            solve["solved"] += 1
            self.event(s, "frame", {"solve": solve["id"], "frame": f, "params": params,
                                    "stats": {"cost": {"64": 0.5, "128": 0.0123}, "valid_fraction": {"64": 0.9,
                                              "128": 0.93}, "time_s": 1.21}, "solved": solve["solved"],
                                    "total": solve["total"]})
            return True
        self.finish(s, solve, "done", None)
        return True

    def finish(self, s: dict[str, Any], solve: dict[str, Any], state: str, error: str | None) -> None:
        solve.update(state=state, error=error, finished="t")
        self.event(s, "solve.finished", {"solve": solve["id"], "state": state, "error": error,
                                         "solved": solve["solved"]})

    def interrupt(self, s: dict[str, Any]) -> None:
        solve = self.active(s)
        assert solve is not None
        solve["state"] = "interrupted"
        self.event(s, "solve.interrupted", {"solve": solve["id"]})

    # -- transport --
    def __call__(self, request: httpx.Request) -> httpx.Response:
        hdrs = {k: request.headers[k] for k in ("authorization", "last-event-id", "content-type", "content-length")
                if k in request.headers}
        self.log.append((request.method, request.url.path, hdrs))
        if self.connect_failures:
            self.connect_failures -= 1
            raise httpx.ConnectError("Connection refused", request=request)
        if self.statuses:
            status = self.statuses.pop(0)
            return httpx.Response(status, json={"detail": f"fake status {status}"},
                                  headers={"Retry-After": "0"} if status in (429, 503) else {})
        path = request.url.path
        if path == "/health":
            return httpx.Response(200, json={"status": "ok", "version": "0.1.0", "workers": 1, "backend": "local"})
        if self.token and request.headers.get("authorization") != f"Bearer {self.token}":
            return httpx.Response(401, json={"detail": "missing or wrong token"},
                                  headers={"WWW-Authenticate": "Bearer"})
        try:
            return self.route(request, path)
        except KeyError as exc:
            return httpx.Response(404, json={"detail": f"no session {exc.args[0]!r}"})

    def route(self, request: httpx.Request, path: str) -> httpx.Response:
        m = request.method
        if path == "/v1/sessions" and m == "POST":
            return self.create(request)
        if path == "/v1/sessions" and m == "GET":
            return httpx.Response(200, json={"sessions": [self.view(s) for s in self.sessions.values()][::-1]})
        parts = path.split("/")[3:]  # after /v1/sessions
        s = self.session(parts[0])
        rest = parts[1:]
        if not rest:
            if m == "DELETE":
                del self.sessions[s["id"]]
                return httpx.Response(204)
            return httpx.Response(200, json=self.view(s))
        what = rest[0]
        if what == "views" and self.with_views:
            return self.views_route(request, s, rest[1:])
        if what == "plates" and m == "PUT":
            body = request.read()
            digest = hashlib.sha256(body).hexdigest()
            frame = int(rest[1])
            if s["plates"].get(frame) == digest:  # as the real server: the same bytes are a no-op, even busy
                return httpx.Response(200, json=self.view(s))
            if self.active(s):  # other bytes cannot change plates while a solve runs
                return httpx.Response(409, json={"detail": "a solve of this session is queued or running"})
            self.bodies.append(body)
            s["plates"][frame] = digest
            s["ext"] = request.url.params["ext"]
            return httpx.Response(200, json=self.view(s))  # docs/api.md: the PUT answers the Session
        if what == "plates" and m == "GET":
            out: dict[str, Any] = {"source": "upload", "pattern": "/x/plate.####.exr", "frames": sorted(s["plates"]),
                                   "resolution": [320, 180]}
            if self.expose_sha:
                out["sha256"] = {str(k): v for k, v in s["plates"].items()}
            return httpx.Response(200, json=out)
        if what == "plates" and m == "POST":
            body = json.loads(request.read())
            s["plates"] = {f: "ref" for f in frame_list(body["frames"])}
            s["reference_body"] = body
            return httpx.Response(200, json=self.view(s))
        if what == "keys" and m == "PUT":
            params = json.loads(request.read())
            bad = [k for k in params if k not in ("jawOpen", "smile")]
            if bad:
                return httpx.Response(400, json={"detail": f"unknown control {bad[0]!r}"})
            s["keys"][int(rest[1])] = params
            self.event(s, "session.updated", {"what": "key"})
            return httpx.Response(200, json={"frame": int(rest[1]), "params": params})
        if what == "keys" and m == "GET":
            return httpx.Response(200, json={str(k): v for k, v in s["keys"].items()})
        if what == "solves" and m == "POST" and len(rest) == 1:
            body = json.loads(request.read())
            if self.active(s):
                a = self.active(s)
                return httpx.Response(409, json={"detail": f"solve {a['id']} of this session is {a['state']}"})
            if not s["keys"]:
                return httpx.Response(400, json={"detail": "no key: give at least one keyed frame"})
            frames = frame_list(body.get("frames") or pc.format_frames(sorted(s["plates"])))
            s["last_solve_body"] = body
            solve = self.start_solve(s, frames, bool(body.get("resolve")))
            return httpx.Response(202, json=_public(solve))
        if what == "solves" and m == "GET" and len(rest) == 1:
            return httpx.Response(200, json={"solves": [_public(v) for v in s["solves"][::-1]]})
        if what == "solves" and len(rest) == 2:
            solve = next((v for v in s["solves"] if v["id"] == int(rest[1])), None)
            if solve is None:
                return httpx.Response(404, json={"detail": "no such solve"})
            return httpx.Response(200, json=_public(solve))
        if what == "events":
            return self.stream(request, s)
        if what == "result":
            if not s["solved"]:
                return httpx.Response(404, json={"detail": "nothing solved yet"})
            fmt = request.url.params.get("format", "json")
            frames = {**{f: p for f, p in s["keys"].items()}, **s["solved"]}
            if fmt == "csv":
                return httpx.Response(200, content=b"frame,jawOpen\n" + b"".join(
                    f"{f},{p['jawOpen']}\n".encode() for f, p in sorted(frames.items())))
            return httpx.Response(200, json={"params": ["jawOpen", "smile"],
                                             "frames": {str(f): p for f, p in sorted(frames.items())},
                                             "stats": {str(f): ({"key": True} if f in s["keys"] else {"cost": {}})
                                                       for f in sorted(frames)}})
        return httpx.Response(404, json={"detail": f"no route {m} {path}"})

    def view_doc(self, s: dict[str, Any], name: str) -> dict[str, Any]:
        if name == "main":
            frames = sorted(s["plates"])
            return {"name": "main", "weight": s.get("weight", 1.0),
                    "camera": {"source": "upload", "path": "/x/camera.json", "resolution": [320, 180]},
                    "plates": {"source": "upload", "pattern": "/x/plate.####.exr", "layer": None, "colorspace": None,
                               "frames": pc.format_frames(frames) if frames else None, "count": len(frames)},
                    "mask": False}
        v = s["views"][name]
        frames = sorted(v["plates"])
        ref = v.get("ref") or {}
        return {"name": name, "weight": v["weight"],
                "camera": {"source": "reference" if ref else "upload", "path": ref.get("camera", f"/x/{name}.json"),
                           "resolution": [320, 180]},
                "plates": {"source": ("reference" if ref else "upload") if frames else None,
                           "pattern": ref.get("pattern"), "layer": None, "colorspace": ref.get("colorspace"),
                           "frames": pc.format_frames(frames) if frames else None, "count": len(frames)},
                "mask": v["mask"]}

    def views_route(self, request: httpx.Request, s: dict[str, Any], rest: list[str]) -> httpx.Response:
        """docs/api.md "Views", as far as the client uses it."""
        m = request.method
        views = s.setdefault("views", {})
        if not rest:
            return httpx.Response(200, json={"views": [self.view_doc(s, n) for n in ["main", *views]]})
        name, sub = rest[0], rest[1:]
        known = name == "main" or name in views
        if m == "GET" and not sub:
            if not known:
                return httpx.Response(404, json={"detail": f"no view {name!r}"})
            return httpx.Response(200, json=self.view_doc(s, name))
        if m == "GET" and sub == ["plates"]:
            return httpx.Response(200, json={"source": "upload", "frames": sorted(views[name]["plates"]),
                                             "sha256": {str(k): v for k, v in views[name]["plates"].items()}})
        body = request.read()
        if self.active(s) and not (sub and sub[0] == "plates" and views[name]["plates"].get(int(sub[1])) ==
                                   hashlib.sha256(body).hexdigest()):
            return httpx.Response(409, json={"detail": f"view {name!r}: a solve of this session is queued or running"})
        self.bodies.append(body)
        if m == "PUT" and not sub:
            doc = json.loads(body)
            if name == "main":
                s["weight"] = doc["weight"]
                return httpx.Response(200, json=self.view_doc(s, name))
            if not known and "camera_path" not in doc:
                return httpx.Response(400, json={"detail": f"view {name!r} has no camera"})
            v = views.setdefault(name, {"weight": 1.0, "plates": {}, "mask": False})
            if "camera_path" in doc:
                v["ref"] = {**v.get("ref", {}), "camera": doc["camera_path"]}
            if "plates" in doc:
                v["ref"] = {**v.get("ref", {}), "pattern": doc["plates"]["pattern"],
                            "colorspace": doc["plates"].get("colorspace")}
                v["plates"] = {f: "ref" for f in frame_list(doc["plates"]["frames"])}
            if "weight" in doc:
                v["weight"] = doc["weight"]
            return httpx.Response(200, json=self.view_doc(s, name))
        if m == "PUT" and sub == ["camera"]:
            views.setdefault(name, {"weight": 1.0, "plates": {}, "mask": False})["camera"] = body
            return httpx.Response(200, json=self.view_doc(s, name))
        if m == "PUT" and sub[0] == "plates":
            views[name]["plates"][int(sub[1])] = hashlib.sha256(body).hexdigest()
            return httpx.Response(200, json=self.view_doc(s, name))
        if m == "PUT" and sub == ["mask"]:
            views[name]["mask"] = True
            return httpx.Response(200, json=self.view_doc(s, name))
        if m == "DELETE" and not sub:
            views.pop(name)
            return httpx.Response(204)
        return httpx.Response(404, json={"detail": f"no route {m} {request.url.path}"})

    def create(self, request: httpx.Request) -> httpx.Response:
        ctype = request.headers.get("content-type", "")
        body = request.read()
        if ctype.startswith("application/json"):
            doc = json.loads(body)
            name, fp = doc["name"], json.dumps(doc, sort_keys=True)
        else:
            name = re.search(rb'name="name"\r\n\r\n([^\r]*)', body).group(1).decode()
            # the fingerprint: the multipart body without its boundary
            boundary = ctype.split("boundary=")[1].encode()
            fp = hashlib.sha256(body.replace(boundary, b"")).hexdigest()
            self.bodies.append(body)
        for s in self.sessions.values():
            if s["name"] == name:
                if s["fp"] != fp:
                    return httpx.Response(409, json={"detail": f"session {name!r} exists with other inputs"})
                return httpx.Response(200, json=self.view(s))
        sid = f"s_{len(self.sessions) + 1:08x}"
        self.sessions[sid] = {"id": sid, "name": name, "fp": fp, "keys": {}, "plates": {}, "events": [],
                              "solves": [], "solved": {}}
        self.event(self.sessions[sid], "session.created", {"name": name})
        return httpx.Response(201, json=self.view(self.sessions[sid]))

    def stream(self, request: httpx.Request, s: dict[str, Any]) -> httpx.Response:
        after = int(request.headers.get("last-event-id") or request.url.params.get("after", 0))
        until = request.url.params.get("until")
        self.stream_connections.append({"after": str(after), "until": str(until)})
        drop = self.drop_after.pop(0) if self.drop_after else None

        def gen() -> Iterator[bytes]:
            pos, sent = after, 0
            yield b": keep-alive\n\n"
            while True:
                while pos < len(s["events"]):
                    ev = s["events"][pos]
                    pos += 1
                    if drop is not None and sent >= drop:
                        raise httpx.ReadError("connection dropped")
                    yield f"id: {ev['id']}\r\nevent: {ev['type']}\r\ndata: {json.dumps(ev)}\r\n\r\n".encode()
                    sent += 1
                if until == "idle" and self.active(s) is None:
                    return
                if not self.step(s):
                    return

        return httpx.Response(200, headers={"content-type": "text/event-stream"}, content=gen())


def _public(solve: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in solve.items() if k != "todo"}


@pytest.fixture()
def fake() -> Fake:
    return Fake()


@pytest.fixture()
def client(fake: Fake) -> Iterator[pc.Client]:
    with pc.Client("http://fake:8000", transport=httpx.MockTransport(fake), retry=FAST) as c:
        yield c


def _shot(tmp: Path, frames: range = range(1001, 1006)) -> dict[str, Path]:
    """Files a shot needs on disk (contents are fake; the fake server does not read them)."""
    (tmp / "plates").mkdir(exist_ok=True)
    for f in frames:
        (tmp / "plates" / f"plate.{f:04d}.exr").write_bytes(f"plate {f}".encode() * 10)
    (tmp / "head.glb").write_bytes(b"glTF-binary")
    (tmp / "rig.json").write_text(json.dumps({"mesh": "head.glb", "params": []}))
    (tmp / "camera.json").write_text(json.dumps({"resolution": [320, 180]}))
    (tmp / "key.json").write_text(json.dumps({"jawOpen": 0.2}))
    return {"rig": tmp / "rig.json", "camera": tmp / "camera.json", "key": tmp / "key.json",
            "plates": tmp / "plates" / "plate.####.exr"}


def _ready(client: pc.Client, tmp: Path, name: str = "shot010") -> pc.Session:
    files = _shot(tmp)
    s = client.create_session(name=name, rig=files["rig"], camera=files["camera"])
    s.add_plates(files["plates"], frames="1001-1005")
    s.set_key(1001, {"jawOpen": 0.2})
    return s


# ---- frames, patterns, SSE -----------------------------------------------------------------------------------
@pytest.mark.parametrize("spec", ["1001", "1001-1100", "1001-1100x2", "1001,1005,1010-1020", " 7 , 3-5 ", "-5--1",
                                  "1-10x3,2", "1001-1001"])
def test_frames_match_server_syntax(spec: str) -> None:
    from primitex.plates import format_frames, parse_frames

    assert pc.parse_frames(spec) == parse_frames(spec)
    assert pc.format_frames(pc.parse_frames(spec)) == format_frames(parse_frames(spec))
    assert pc.parse_frames(pc.format_frames(pc.parse_frames(spec))) == pc.parse_frames(spec)


@pytest.mark.parametrize("spec", ["", "1001-", "a-b", "1100-1001", "1-10x0", "1,,2", "1-10x-2"])
def test_bad_frames(spec: str) -> None:
    from primitex.plates import PlateError, parse_frames

    with pytest.raises(pc.InputError):
        pc.parse_frames(spec)
    with pytest.raises(PlateError):
        parse_frames(spec)


def test_plate_patterns() -> None:
    assert pc.plate_path("/p/plate.####.exr", 1001) == Path("/p/plate.1001.exr")
    assert pc.plate_path("/p/plate.######.exr", 1001) == Path("/p/plate.001001.exr")
    assert pc.plate_path("/p/plate.%04d.exr", 7) == Path("/p/plate.0007.exr")
    assert pc.plate_path("/p/plate.%d.exr", 7) == Path("/p/plate.7.exr")
    assert pc.plate_path("/p/plate.@.exr", 1001) == Path("/p/plate.1001.exr")
    assert pc.plate_path("/p/single.exr", 5) == Path("/p/single.exr")
    assert not has_frame_token("/p/single.1001.exr")
    with pytest.raises(pc.InputError):
        pc.plate_path("/p/a.##.b.##.exr", 1)
    with pytest.raises(pc.InputError):
        pc.plate_path("/p/a.%4d.exr", 1)


def test_sse_parser() -> None:
    lines = [": keep-alive", "", "id: 3", "event: frame", "data: {\"a\":", "data: 1}", "", "retry: 250", "data: x",
             "", "id: 4", "", "data:no-space", "", "data: cut off"]
    msgs = list(pc.parse_sse(lines))
    assert [m.data for m in msgs] == ['{"a":\n1}', "x", "no-space"]
    assert msgs[0].event == "frame" and msgs[0].id == "3"
    assert msgs[1].retry_ms == 250 and msgs[1].id == "3"  # the last event id carries over
    assert msgs[2].id == "4"


def test_solve_span() -> None:
    assert cli.solve_span(range(1041, 1051), [1001]) == list(range(1001, 1051))
    assert cli.solve_span([1041, 1050], [1001]) == [*range(1001, 1042), 1050]
    assert cli.solve_span(range(1001, 1011), [1050]) == list(range(1001, 1051))
    assert cli.solve_span(range(1041, 1051), [1001, 1100]) == list(range(1001, 1101))
    assert cli.solve_span(range(1001, 1011), [1001]) == list(range(1001, 1011))
    assert cli.solve_span(range(1011, 1021), [1001, 1015]) == list(range(1001, 1021))
    assert cli.solve_span([1005, 1007], [1001], shot=range(1001, 1010, 2)) == [1001, 1003, 1005, 1007]


# ---- sessions, auth, errors, retries -------------------------------------------------------------------------
def test_create_upload_idempotent_and_name_taken(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    files = _shot(tmp_path)
    s = client.create_session(name="shot010", rig=files["rig"], camera=files["camera"])
    assert s.created and s.name == "shot010" and s.id.startswith("s_") and s.state == "idle"
    body = fake.bodies[-1]
    assert b'name="rig"; filename="rig.json"' in body and b'name="camera"; filename="camera.json"' in body
    assert b'name="rig_files"; filename="head.glb"' in body and b"glTF-binary" in body  # the rig JSON's mesh
    again = client.create_session(name="shot010", rig=files["rig"], camera=files["camera"])
    assert not again.created and again.id == s.id
    (tmp_path / "camera.json").write_text(json.dumps({"resolution": [640, 360]}))
    with pytest.raises(pc.NameTakenError) as ei:
        client.create_session(name="shot010", rig=files["rig"], camera=files["camera"])
    assert ei.value.status == 409 and "taken" in ei.value.message and "exists with other inputs" in ei.value.message
    with pytest.raises(pc.InputError):
        client.create_session(name="bad name!", rig=files["rig"], camera=files["camera"])
    with pytest.raises(pc.InputError, match="not found"):
        client.create_session(name="x", rig=tmp_path / "nope.glb", camera=files["camera"])
    assert client.session("shot010").id == s.id and client.session(s.id).name == "shot010"
    assert [x.name for x in client.sessions()] == ["shot010"]
    with pytest.raises(pc.NotFoundError) as ei2:
        client.session("nope")
    assert ei2.value.status == 404 and "nope" in str(ei2.value)


def test_create_reference_sends_absolute_paths(client: pc.Client, fake: Fake, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    _shot(tmp_path)
    monkeypatch.chdir(tmp_path)
    s = client.create_session(name="ref", rig="rig.json", camera="camera.json", reference=True,
                              settings={"max_nfev": 4})
    assert s.created
    doc = json.loads(fake.sessions[s.id]["fp"])
    assert doc == {"name": "ref", "rig_path": str(tmp_path / "rig.json"), "camera_path": str(tmp_path / "camera.json"),
                   "settings": {"max_nfev": 4}}
    s.add_plates("plates/plate.####.exr", frames="1001-1005", reference=True)
    assert fake.sessions[s.id]["reference_body"] == {"pattern": str(tmp_path / "plates" / "plate.####.exr"),
                                                     "frames": "1001-1005", "colorspace": None}


def test_create_upload_sends_rig_files_under_their_relative_paths(client: pc.Client, fake: Fake,
                                                                  tmp_path: Path) -> None:
    """A rig JSON's mesh, its targets_dir OBJs and extra rig_files go under their paths relative to the rig."""
    outside = tmp_path
    folder = tmp_path / "shot"  # the rig's folder
    folder.mkdir()
    files = _shot(folder)
    (folder / "meshes").mkdir()
    (folder / "meshes" / "face.obj").write_text("v 0 0 0\n")
    (folder / "shapes" / "mouth").mkdir(parents=True)
    for n in ("smile", "jawOpen"):
        (folder / "shapes" / "mouth" / f"{n}.obj").write_text(f"# {n}\n")
    (folder / "shapes" / "mouth" / "notes.txt").write_text("not a target")
    rig = folder / "rig_obj.json"
    rig.write_text(json.dumps({"mesh": "meshes/face.obj", "targets_dir": "shapes/mouth", "params": []}))
    extra_in, extra_out = folder / "meshes" / "albedo.png", outside / "lut.png"
    extra_in.write_bytes(b"png")
    extra_out.write_bytes(b"lut")
    s = client.create_session(name="subdirs", rig=rig, camera=files["camera"],
                              rig_files=[extra_in, extra_out, folder / "meshes" / "face.obj"])
    assert s.created
    names = re.findall(rb'name="rig_files"; filename="([^"]*)"', fake.bodies[-1])
    assert names == [b"meshes/face.obj", b"shapes/mouth/jawOpen.obj", b"shapes/mouth/smile.obj",
                     b"meshes/albedo.png", extra_out.name.encode()]  # face.obj named twice: sent once
    # an OBJ rig in a subfolder finds <stem>_targets/ beside its mesh
    (folder / "meshes" / "face_targets").mkdir()
    (folder / "meshes" / "face_targets" / "blink.obj").write_text("# blink\n")
    rig.write_text(json.dumps({"mesh": "meshes/face.obj", "params": []}))
    client.create_session(name="stem-targets", rig=rig, camera=files["camera"])
    names = re.findall(rb'name="rig_files"; filename="([^"]*)"', fake.bodies[-1])
    assert names == [b"meshes/face.obj", b"meshes/face_targets/blink.obj"]

    n_bodies = len(fake.bodies)
    (outside / "outside.glb").write_bytes(b"glb")
    (outside / "abs.glb").write_bytes(b"glb")
    (outside / "elsewhere").mkdir()
    (outside / "elsewhere" / "x.obj").write_text("# x\n")
    for doc, bad in (({"mesh": "../outside.glb"}, "outside.glb"),
                     ({"mesh": str(outside / "abs.glb")}, "abs.glb"),
                     ({"mesh": "meshes/face.obj", "targets_dir": "../elsewhere"}, "x.obj")):
        rig.write_text(json.dumps({**doc, "params": []}))
        with pytest.raises(pc.InputError, match="outside the rig's folder") as ei:
            client.create_session(name="outside", rig=rig, camera=files["camera"])
        assert bad in str(ei.value)
    assert len(fake.bodies) == n_bodies  # refused before anything was sent
    (outside / "elsewhere" / "head.glb").write_bytes(b"another glb")  # sent as its base name: a clash
    with pytest.raises(pc.InputError, match="both be uploaded as 'head.glb'"):
        client.create_session(name="clash", rig=files["rig"], camera=files["camera"],
                              rig_files=[outside / "elsewhere" / "head.glb"])


def test_token_from_env_and_401(fake: Fake, monkeypatch: pytest.MonkeyPatch) -> None:
    fake.token = "sekrit"
    monkeypatch.setenv("PRIMITEX_TOKEN", "sekrit")
    with pc.Client("http://fake:8000", transport=httpx.MockTransport(fake), retry=FAST) as c:
        assert c.sessions() == []
        assert fake.log[-1][2]["authorization"] == "Bearer sekrit"
    monkeypatch.delenv("PRIMITEX_TOKEN")
    with pc.Client("fake:8000", transport=httpx.MockTransport(fake), retry=FAST) as c:
        assert c.base_url == "http://fake:8000"
        assert c.health().status == "ok"  # /health needs no token
        with pytest.raises(pc.AuthenticationError) as ei:
            c.sessions()
        assert ei.value.status == 401 and "token" in ei.value.message


def test_error_statuses_and_messages(client: pc.Client, fake: Fake) -> None:
    fake.statuses = [400]
    with pytest.raises(pc.BadRequestError) as e400:
        client.sessions()
    assert e400.value.status == 400 and e400.value.message == "fake status 400" and str(e400.value).startswith("400")

    def h(request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/a"):
            return httpx.Response(422, json={"detail": [{"loc": ["body", "frames"], "msg": "str type expected"}]})
        if request.url.path.endswith("/b"):
            return httpx.Response(500, text="Internal Server Error\ntraceback...")
        return httpx.Response(403, json={"detail": "path outside the allowed roots"})

    with pc.Client("http://x", transport=httpx.MockTransport(h), retry=FAST) as c:
        with pytest.raises(pc.ValidationError, match="frames: str type expected") as e422:
            c.request("GET", "/a")
        assert e422.value.status == 422 and isinstance(e422.value.detail, list)
        with pytest.raises(pc.ServerError, match="Internal Server Error") as e500:
            c.request("GET", "/b")
        assert e500.value.status == 500
        with pytest.raises(pc.PermissionDeniedError) as e403:
            c.request("GET", "/c")
        assert e403.value.status == 403 and isinstance(e403.value, pc.PrimitexError)


def test_retries_connection_errors_and_503_but_not_4xx(client: pc.Client, fake: Fake) -> None:
    fake.connect_failures = 3
    assert client.sessions() == []
    assert len(fake.log) == 4
    fake.log.clear()
    fake.statuses = [503, 502, 504, 429]
    assert client.sessions() == []
    assert len(fake.log) == 5
    fake.log.clear()
    fake.statuses = [409]
    with pytest.raises(pc.ConflictError):
        client.sessions()
    assert len(fake.log) == 1  # 4xx: never retried


def test_retry_budget_is_bounded(fake: Fake) -> None:
    fake.connect_failures = 10**6
    retry = pc.Retry(total_s=0.3, initial_s=0.01, max_s=0.05)
    with pc.Client("http://fake:8000", transport=httpx.MockTransport(fake), retry=retry) as c:
        with pytest.raises(pc.ConnectionFailed, match="cannot reach") as ei:
            c.sessions()
    assert ei.value.status is None
    assert 3 < len(fake.log) < 100
    fake.connect_failures, fake.statuses = 0, [503] * 1000
    with pc.Client("http://fake:8000", transport=httpx.MockTransport(fake), retry=pc.NO_RETRY) as c:
        with pytest.raises(pc.ServiceUnavailableError) as e503:
            c.sessions()
    assert e503.value.status == 503


def test_plate_upload_per_frame_and_skip_unchanged(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    files = _shot(tmp_path)
    s = client.create_session(name="shot010", rig=files["rig"], camera=files["camera"])
    seen: list[tuple[int, str]] = []
    info = s.add_plates(files["plates"], frames="1001-1003", on_upload=lambda f, p, what: seen.append((f, what)))
    puts = [(m, p, h) for m, p, h in fake.log if m == "PUT"]
    assert [p for _, p, _ in puts] == [f"/v1/sessions/{s.id}/plates/{f}" for f in (1001, 1002, 1003)]
    assert all(h["content-type"] == "application/octet-stream" for *_, h in puts)
    assert puts[0][2]["content-length"] == str(len(b"plate 1001" * 10))
    assert fake.sessions[s.id]["ext"] == "exr" and info.plates["count"] == 3
    assert seen == [(1001, "uploaded"), (1002, "uploaded"), (1003, "uploaded")]
    (tmp_path / "plates" / "plate.1002.exr").write_bytes(b"re-rendered")
    seen.clear()
    s.add_plates(files["plates"], frames="1001-1004", on_upload=lambda f, p, what: seen.append((f, what)))
    assert seen == [(1001, "skipped"), (1002, "uploaded"), (1003, "skipped"), (1004, "uploaded")]
    fake.expose_sha = False  # a server that lists no digests: everything is sent (it is a no-op there)
    seen.clear()
    s.add_plates(files["plates"], frames="1001-1002", on_upload=lambda f, p, what: seen.append((f, what)))
    assert seen == [(1001, "uploaded"), (1002, "uploaded")]
    n = len(fake.log)
    with pytest.raises(pc.InputError, match="missing"):
        s.add_plates(files["plates"], frames="1001-1010")
    assert len(fake.log) == n  # checked before anything is sent


def test_plate_upload_waits_for_a_running_solve(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    fake.start_solve(fake.session(s.id), [1001, 1002, 1003])  # another task's solve
    (tmp_path / "plates" / "plate.1004.exr").write_bytes(b"new")
    s.add_plates(tmp_path / "plates" / "plate.####.exr", frames="1004")
    assert fake.session(s.id)["solves"][0]["state"] == "done"
    fake.start_solve(fake.session(s.id), [1001, 1002])
    (tmp_path / "plates" / "plate.1004.exr").write_bytes(b"newer")
    with pytest.raises(pc.ConflictError):
        s.add_plates(tmp_path / "plates" / "plate.####.exr", frames="1004", wait_if_busy=False)


def test_plate_upload_skips_unchanged_frames_while_a_solve_runs(client: pc.Client, fake: Fake,
                                                                tmp_path: Path) -> None:
    """Frames whose `sha256` (GET .../plates) matches are not sent, so re-running add_plates mid-solve is fine."""
    s = _ready(client, tmp_path)
    fake.start_solve(fake.session(s.id), [1001, 1002, 1003])  # another task's solve keeps running
    fake.tick_hook = lambda _s: False  # ... and never finishes
    n = len(fake.log)
    seen: list[tuple[int, str]] = []
    s.add_plates(tmp_path / "plates" / "plate.####.exr", frames="1001-1005", wait_if_busy=False,
                 on_upload=lambda f, p, what: seen.append((f, what)))
    assert seen == [(f, "skipped") for f in range(1001, 1006)]
    assert not [m for m, *_ in fake.log[n:] if m == "PUT"]
    assert [p for m, p, _ in fake.log[n:] if m == "GET"][0] == f"/v1/sessions/{s.id}/plates"
    (tmp_path / "plates" / "plate.1003.exr").write_bytes(b"changed")
    with pytest.raises(pc.ConflictError):  # other bytes: 409 while the solve runs
        s.add_plates(tmp_path / "plates" / "plate.####.exr", frames="1003", wait_if_busy=False)


def test_plate_upload_retries_resend_the_whole_file(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    files = _shot(tmp_path)
    s = client.create_session(name="shot010", rig=files["rig"], camera=files["camera"])
    fake.expose_sha = False
    fake.bodies.clear()
    fake.statuses = [503]
    s.upload_plate(1001, tmp_path / "plates" / "plate.1001.exr")
    assert fake.bodies == [b"plate 1001" * 10]


def test_keys(client: pc.Client, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    assert s.keys() == {1001: {"jawOpen": 0.2}}
    with pytest.raises(pc.BadRequestError, match="unknown control 'nope'") as ei:
        s.set_key(1002, {"nope": 1.0})
    assert ei.value.status == 400
    with pytest.raises(pc.InputError):
        s.set_key(1002, {"jawOpen": float("nan")})
    with pytest.raises(pc.InputError):
        s.set_key(1002, {"jawOpen": "0.3"})  # type: ignore[dict-item]


# ---- solves and the stream -----------------------------------------------------------------------------------
def test_solve_yields_frames_and_result(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    run = s.solve(frames="1001-1005", levels=[64, 128])
    assert fake.sessions[s.id]["last_solve_body"] == {"frames": "1001-1005", "levels": [64, 128]}
    got = list(run)
    assert [r.frame for r in got] == [1002, 1003, 1004, 1005]
    r = got[0]
    assert r.params == {"jawOpen": 0.02, "smile": 0.0} and r.cost == 0.0123 and r.valid_fraction == 0.93
    assert r.time_s == 1.21 and r.solve == 1 and r.event_id is not None
    assert run.solve is not None and run.solve.state == "done" and run.total == 4 and run.done == 4
    res = s.result()
    assert res["params"] == ["jawOpen", "smile"] and set(res["frames"]) == {"1001", "1002", "1003", "1004", "1005"}
    assert s.result("csv").startswith(b"frame,jawOpen")
    out = s.save_result(tmp_path / "out" / "r.json", frames="1002-1003")
    assert set(json.loads(out.read_text())["frames"]) == {"1002", "1003"}
    assert s.frame  # the API is there
    # again: everything kept, nothing yielded
    again = s.solve(frames="1001-1005")
    assert list(again) == [] and again.kept == 4 and again.done == 4
    with pytest.raises(pc.InputError):
        s.result("exr")
    with pytest.raises(pc.InputError):
        s.solve(frames="1001-1005", levels=[0])


def test_stream_resumes_after_dropped_connections(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    fake.drop_after = [2, 1, 0, 1]
    got = [r.frame for r in s.solve(frames="1001-1005")]
    assert got == [1002, 1003, 1004, 1005]
    conns = fake.stream_connections
    assert len(conns) >= 5
    # every reconnect resumed from the last event seen, never from the start
    afters = [int(c["after"]) for c in conns]
    assert afters == sorted(afters) and afters[0] > 0 and all(c["until"] == "idle" for c in conns)
    sent = [h.get("last-event-id") for m, p, h in fake.log if p.endswith("/events")]
    assert sent == [c["after"] for c in conns]


def test_event_stream_drops_replayed_events(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    list(s.solve(frames="1001-1003"))

    def replay(request: httpx.Request) -> httpx.Response:  # a server that ignores Last-Event-ID
        if request.url.path.endswith("/events"):
            events = fake.session(s.id)["events"]
            body = "".join(f"id: {e['id']}\ndata: {json.dumps(e)}\n\n" for e in events)
            return httpx.Response(200, text=body, headers={"content-type": "text/event-stream"})
        return fake(request)

    with pc.Client("http://fake", transport=httpx.MockTransport(replay), retry=FAST) as c:
        evs = list(c.session(s.id).events(after=5, until="idle"))
    assert [e.id for e in evs] == list(range(6, len(fake.session(s.id)["events"]) + 1))
    assert all(isinstance(e, pc.Event) and e.type for e in evs)


def test_stream_gives_up_after_reconnect_budget(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)

    def hook(sess: dict[str, Any]) -> bool:
        if sess["solved"]:  # after the first frame the server goes away for good
            fake.connect_failures = 10**6
            raise httpx.ReadError("connection reset")
        return fake.default_step(sess)

    fake.tick_hook = hook
    client.retry = pc.Retry(total_s=0.2, initial_s=0.001, max_s=0.01, stream_total_s=0.3)
    run = s.solve(frames="1001-1005")
    assert next(run).frame == 1002
    with pytest.raises(pc.ConnectionFailed, match="event stream") as ei:
        list(run)
    assert ei.value.status is None


def test_interrupted_solve_is_sent_again_and_yields_each_frame_once(client: pc.Client, fake: Fake,
                                                                    tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    state = {"n": 0}

    def hook(sess: dict[str, Any]) -> bool:
        state["n"] += 1
        if state["n"] == 4:  # started, 1002, 1003, then the server stops
            fake.interrupt(sess)
            return True
        return fake.default_step(sess)

    fake.tick_hook = hook
    got = [r.frame for r in s.solve(frames="1001-1005")]
    assert got == [1002, 1003, 1004, 1005]
    solves = fake.session(s.id)["solves"]
    assert [v["state"] for v in solves] == ["interrupted", "done"] and solves[1]["kept"] == 2


def test_restart_resuming_the_same_solve(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    state = {"n": 0}

    def hook(sess: dict[str, Any]) -> bool:
        state["n"] += 1
        if state["n"] == 3:  # the server restarts: interrupted, then queued again under the same id,
            fake.interrupt(sess)  # and one frame solved twice (a segment solved again)
            solve = sess["solves"][-1]
            solve["state"] = "queued"
            solve["todo"].insert(0, 1002)
            fake.event(sess, "solve.queued", {"solve": solve["id"], "frames": solve["frames"], "total": 4, "kept": 1})
            return True
        return fake.default_step(sess)

    fake.tick_hook = hook
    fake.drop_after = [3]
    got = [r.frame for r in s.solve(frames="1001-1005")]
    assert got == [1002, 1003, 1004, 1005]
    assert len(fake.session(s.id)["solves"]) == 1


def test_busy_session_waits_for_the_running_solve(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    fake.start_solve(fake.session(s.id), [1001, 1002, 1003])  # another task's solve
    run = s.solve(frames="1001-1005")
    assert run.waited_on == [1] and run.solve is None
    got = [r.frame for r in run]
    assert got == [1002, 1003, 1004, 1005]
    assert run.solve is not None and run.solve.id == 2 and run.solve.kept == 2 and run.done == 4
    fake.start_solve(fake.session(s.id), [1001, 1002])
    with pytest.raises(pc.ConflictError) as ei:
        s.solve(frames="1001-1005", wait_if_busy=False)
    assert ei.value.status == 409


def test_reattach_counts_the_frames_solved_before_it(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    """A retry after a client was killed attaches to the solve that client started: its progress counts the
    frames solved before it came (1/4 .. 4/4), not from 1 again, ending short."""
    s = _ready(client, tmp_path)
    sess = fake.session(s.id)
    fake.start_solve(sess, [1001, 1002, 1003, 1004, 1005])  # the killed client's solve
    for _ in range(3):  # started, then 1002 and 1003 solved
        fake.step(sess)
    run = s.solve(frames="1001-1005")
    assert run.waited_on == [1]
    progress = [(r.frame, run.done) for r in run]
    assert progress == [(1002, 1), (1003, 2), (1004, 3), (1005, 4)] and run.total == 4 and run.done == 4


def test_failed_and_cancelled_solves_raise(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    fake.fail_solve = True
    with pytest.raises(pc.SolveFailed, match="too dark") as ei:
        list(s.solve(frames="1001-1005"))
    assert ei.value.solve is not None and ei.value.solve.state == "failed"
    fake.fail_solve = False

    def cancel_hook(sess: dict[str, Any]) -> bool:
        solve = fake.active(sess)
        if solve is not None and solve["state"] == "running":
            fake.finish(sess, solve, "cancelled", None)
            return True
        return fake.default_step(sess)

    fake.tick_hook = cancel_hook
    with pytest.raises(pc.SolveCancelled):
        list(s.solve(frames="1001-1005"))
    fake.tick_hook = None
    with pytest.raises(pc.BadRequestError):
        client.create_session(name="nokeys", rig=tmp_path / "rig.json", camera=tmp_path / "camera.json").solve()


def test_client_imports_nothing_heavy() -> None:
    import subprocess

    code = ("import sys, primitex_client, primitex_client.cli; "
            "bad = [m for m in ('numpy', 'scipy', 'moderngl', 'primitex') if m in sys.modules]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# ---- the command line ----------------------------------------------------------------------------------------
PROGRESS = re.compile(r"^primitex: frame (\d+) solved \((\d+)/(\d+), (\d+)%\) cost=\S+ valid=[\d.]+ t=[\d.]+s")


@pytest.fixture()
def run_cli(fake: Fake, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]):
    """Run the CLI against the fake; returns (exit code, stdout lines, stderr)."""
    real = cli._client

    def fake_client(args: Any) -> pc.Client:
        c = real(args)
        c.close()
        retry = pc.Retry(total_s=min(args.retry_time, 2.0), initial_s=0.001, max_s=0.01, stream_total_s=2.0)
        return pc.Client(args.server, token=args.token, transport=httpx.MockTransport(fake), retry=retry)

    monkeypatch.setattr(cli, "_client", fake_client)

    def run(*argv: str) -> tuple[int, list[str], str]:
        code = cli.main(list(argv))
        out, err = capsys.readouterr()
        return code, out.splitlines(), err

    return run


def _solve_args(tmp: Path, *extra: str, frames: str = "1001-1005") -> list[str]:
    f = _shot(tmp)
    return ["solve", "--server", "http://fake:8000", "--name", "shot010", "--rig", str(f["rig"]), "--camera",
            str(f["camera"]), "--plates", str(f["plates"]), "--frames", frames, "--key", f"1001={f['key']}",
            "--levels", "64,128", "--out", str(tmp / "result.json"), *extra]


def test_cli_solve_then_idempotent_rerun(run_cli, fake: Fake, tmp_path: Path) -> None:
    code, out, err = run_cli(*_solve_args(tmp_path))
    assert code == 0, err
    progress = [m for line in out if (m := PROGRESS.match(line))]
    assert [int(m.group(1)) for m in progress] == [1002, 1003, 1004, 1005]
    assert [(m.group(2), m.group(3), m.group(4)) for m in progress][-1] == ("4", "4", "100")
    assert out[0].startswith("primitex: session shot010 (s_") and "created" in out[0]
    assert out[-1].startswith("primitex: done shot010") and str(tmp_path / "result.json") in out[-1]
    result = json.loads((tmp_path / "result.json").read_text())
    assert set(result["frames"]) == {str(f) for f in range(1001, 1006)}
    n_puts = sum(1 for m, p, _ in fake.log if m == "PUT")
    fake.log.clear()
    code, out, err = run_cli(*_solve_args(tmp_path))
    assert code == 0, err
    assert not [line for line in out if PROGRESS.match(line)]  # nothing solved again
    assert "reused" in out[0] and any("0 uploaded, 5 unchanged" in line for line in out)
    assert not [p for m, p, _ in fake.log if m == "PUT"] and n_puts == 6  # 5 plates + 1 key; none again
    assert "0 solved while this ran, 4 kept from before" in out[-1]


def test_cli_chunk_solves_from_its_key_and_writes_its_frames(run_cli, fake: Fake, tmp_path: Path) -> None:
    code, out, err = run_cli(*_solve_args(tmp_path, frames="1004-1005"))
    assert code == 0, err
    lines = [line for line in out if PROGRESS.match(line)]
    assert [int(PROGRESS.match(x).group(1)) for x in lines] == [1002, 1003, 1004, 1005]
    assert "outside this chunk" in lines[0] and "outside" not in lines[-1]
    assert set(json.loads((tmp_path / "result.json").read_text())["frames"]) == {"1004", "1005"}


def test_cli_exit_codes(run_cli, fake: Fake, tmp_path: Path) -> None:
    code, _, err = run_cli(*_solve_args(tmp_path, frames="1005-1001"))
    assert code == cli.EXIT_BAD_INPUT and err.count("\n") == 1 and "reversed frame range" in err
    code, _, err = run_cli("solve", "--name", "x")
    assert code == 2 and "required" in err and err.count("\n") == 1
    args = _solve_args(tmp_path)
    args[args.index("--key") + 1] = f"1001={tmp_path / 'missing.json'}"
    code, _, err = run_cli(*args)
    assert code == 2 and "key file not found" in err
    code, _, err = run_cli(*_solve_args(tmp_path, frames="1001-1010"))
    assert code == 2 and "plate file(s) missing" in err
    code, _, err = run_cli(*_solve_args(tmp_path, "--levels", "abc"))
    assert code == 2 and "--levels" in err
    fake.fail_solve = True
    code, _, err = run_cli(*_solve_args(tmp_path))
    assert code == cli.EXIT_SOLVE_FAILED and "solve failed" in err and "too dark" in err and err.count("\n") == 1
    fake.fail_solve = False
    fake.token = "t"
    code, _, err = run_cli("status", "shot010", "--server", "http://fake:8000")
    assert code == cli.EXIT_AUTH and "401" in err
    code, _, err = run_cli("status", "shot010", "--server", "http://fake:8000", "--token", "t")
    assert code == 0
    code, _, err = run_cli("status", "nope", "--server", "http://fake:8000", "--token", "t")
    assert code == 2 and "no session named 'nope'" in err
    fake.connect_failures = 10**6
    code, _, err = run_cli("status", "shot010", "--token", "t", "--retry-time", "0.2")
    assert code == cli.EXIT_UNREACHABLE and "cannot reach" in err
    fake.connect_failures = 0
    fake.statuses = [500]
    code, _, err = run_cli("status", "shot010", "--token", "t")
    assert code == cli.EXIT_UNEXPECTED and "500" in err


def test_cli_name_taken_is_bad_input(run_cli, tmp_path: Path) -> None:
    assert run_cli(*_solve_args(tmp_path))[0] == 0
    args = _solve_args(tmp_path)
    (tmp_path / "camera.json").write_text(json.dumps({"resolution": [2, 2]}))
    code, _, err = run_cli(*args)
    assert code == 2 and "taken" in err


def test_cli_status_and_result(run_cli, tmp_path: Path) -> None:
    assert run_cli(*_solve_args(tmp_path))[0] == 0
    code, out, _ = run_cli("status", "shot010", "--server", "http://fake:8000")
    assert code == 0 and len(out) == 1
    assert re.match(r"^primitex: shot010 id=s_\w+ state=done solved=4/4 solve=1 keys=1001 plates=1001-1005", out[0])
    code, out, _ = run_cli("status", "shot010", "--json")
    assert code == 0 and json.loads("\n".join(out))["name"] == "shot010"
    code, _, err = run_cli("result", "shot010", "--format", "csv", "--out", str(tmp_path / "r.csv"))
    assert code == 0 and (tmp_path / "r.csv").read_bytes().startswith(b"frame,jawOpen")
    code, _, _ = run_cli("result", "shot010", "--out", str(tmp_path / "r.json"), "--frames", "1002")
    assert code == 0 and set(json.loads((tmp_path / "r.json").read_text())["frames"]) == {"1002"}
    code, _, err = run_cli("result", "shot010", "--format", "exr", "--out", "x")
    assert code == 2


def test_cli_interrupt_exit_code(run_cli, fake: Fake, tmp_path: Path) -> None:
    def hook(sess: dict[str, Any]) -> bool:
        raise KeyboardInterrupt

    fake.tick_hook = hook
    code, _, err = run_cli(*_solve_args(tmp_path))
    assert code == cli.EXIT_INTERRUPTED and "interrupted" in err


# ---- views (several cameras) ---------------------------------------------------------------------------------
def _witness(tmp: Path, frames: range = range(1001, 1006)) -> dict[str, Path]:
    """A second camera's files (contents fake)."""
    (tmp / "witness").mkdir(exist_ok=True)
    for f in frames:
        (tmp / "witness" / f"plate.{f:04d}.exr").write_bytes(f"witness {f}".encode() * 10)
    (tmp / "witness.json").write_text(json.dumps({"resolution": [320, 180]}))
    return {"camera": tmp / "witness.json", "plates": tmp / "witness" / "plate.####.exr"}


def _view_requests(fake: Fake) -> list[tuple[str, str]]:
    return [(m, p.split("/views/", 1)[1]) for m, p, _ in fake.log if "/views/" in p and m != "GET"]


def test_add_view_uploads_once_and_views_lists_it(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    w = _witness(tmp_path)
    info = s.add_view("left", camera=w["camera"], plates=w["plates"], frames="1001-1005", weight=0.5)
    assert isinstance(info, pc.ViewInfo) and info.name == "left" and info.weight == 0.5
    assert info.plates["count"] == 5
    sent = _view_requests(fake)
    assert sent == [("PUT", "left/camera"), *(("PUT", f"left/plates/{f}") for f in range(1001, 1006)),
                    ("PUT", "left")]
    assert fake.bodies[-7] == w["camera"].read_bytes()
    assert json.loads(fake.bodies[-1]) == {"weight": 0.5}
    assert [(v.name, v.weight) for v in s.views()] == [("main", 1.0), ("left", 0.5)]
    assert s.refresh().views == ["main", "left"]  # the Session object names its views too

    fake.log.clear()
    s.add_view("left", camera=w["camera"], plates=w["plates"], frames="1001-1005", weight=0.5)
    assert _view_requests(fake) == [("PUT", "left/camera")]  # unchanged plates and weight are not sent again
    s.add_view("main", weight=2)
    assert s.views()[0].weight == 2.0
    s.delete_view("left")
    assert [v.name for v in s.views()] == ["main"]


def test_add_view_by_reference_sends_one_body(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    w = _witness(tmp_path)
    s.add_view("left", camera=w["camera"], plates=w["plates"], frames=range(1001, 1006), reference=True,
               colorspace="ACEScg")
    assert _view_requests(fake) == [("PUT", "left")]
    body = json.loads(fake.bodies[-1])
    assert body == {"camera_path": str(w["camera"].resolve()),
                    "plates": {"pattern": str(w["plates"].resolve()), "frames": "1001-1005",
                               "colorspace": "ACEScg", "layer": None}}
    fake.log.clear()
    s.add_view("left", camera=w["camera"], plates=w["plates"], frames=range(1001, 1006), reference=True,
               colorspace="ACEScg")
    assert _view_requests(fake) == []  # the server references exactly these already


def test_add_view_checks_before_sending(client: pc.Client, fake: Fake, tmp_path: Path) -> None:
    s = _ready(client, tmp_path)
    w = _witness(tmp_path)
    fake.log.clear()
    for kwargs, text in (({"name": "a.b"}, "view name"), ({"name": "left", "weight": -1.0}, "weight"),
                         ({"name": "left", "weight": float("nan")}, "weight"), ({"name": "new"}, "camera="),
                         ({"name": "main", "camera": w["camera"]}, "main"),
                         ({"name": "left", "camera": tmp_path / "nope.json"}, "not found"),
                         ({"name": "left", "camera": w["camera"], "plates": w["plates"]}, "frames=")):
        with pytest.raises(pc.InputError, match=text):
            s.add_view(**kwargs)
    assert _view_requests(fake) == []


def test_cli_solve_with_two_cameras(run_cli, fake: Fake, tmp_path: Path) -> None:
    """`--camera A --plates A --camera B --plates B --view-weight 1 --view-weight 0.3`: the second pair becomes
    view2 (as in primitex track) with its plates and weight; a re-run sends nothing again."""
    w = _witness(tmp_path)
    args = [*_solve_args(tmp_path), "--camera", str(w["camera"]), "--plates", str(w["plates"]),
            "--view-weight", "1", "--view-weight", "0.3"]
    code, out, err = run_cli(*args)
    assert code == 0, err
    s = fake.session("shot010")
    assert list(s["views"]) == ["view2"] and s["views"]["view2"]["weight"] == 0.3
    assert sorted(s["views"]["view2"]["plates"]) == list(range(1001, 1006))
    assert s["views"]["view2"]["camera"] == w["camera"].read_bytes()
    assert any(line.startswith("primitex: view view2:") and "weight 0.3" in line for line in out), out
    posted = [i for i, (m, p, _) in enumerate(fake.log) if m == "POST" and p.endswith("/solves")]
    last_view = max(i for i, (m, p, _) in enumerate(fake.log) if "/views/" in p and m == "PUT")
    assert posted and last_view < posted[0]  # the views are in place before the solve is sent

    fake.log.clear()
    code, out, err = run_cli(*args)
    assert code == 0, err
    assert _view_requests(fake) == [("PUT", "view2/camera")]  # the same bytes: the server keeps them as they are


def test_cli_no_refine_views_sends_the_setting(run_cli, fake: Fake, tmp_path: Path) -> None:
    """`--no-refine-views` (as primitex track's) sends refine_views false in the solve's settings, kept beside
    --settings; without it the solve leaves the server's default (every view refined from the keys)."""
    w = _witness(tmp_path)
    views = ["--camera", str(w["camera"]), "--plates", str(w["plates"])]
    code, _, err = run_cli(*_solve_args(tmp_path), *views, "--settings", '{"max_nfev": 4}', "--no-refine-views")
    assert code == 0, err
    assert fake.session("shot010")["last_solve_body"]["settings"] == {"max_nfev": 4, "refine_views": False}
    code, _, err = run_cli(*_solve_args(tmp_path), *views, "--resolve")
    assert code == 0, err
    assert "refine_views" not in (fake.session("shot010")["last_solve_body"].get("settings") or {})


def test_cli_refine_views_as_sends_the_setting(run_cli, fake: Fake, tmp_path: Path) -> None:
    """`--refine-views-as each` (as primitex track's) sends refine_views_as in the solve's settings; a choice the
    server does not know is refused before anything is sent."""
    w = _witness(tmp_path)
    views = ["--camera", str(w["camera"]), "--plates", str(w["plates"])]
    code, _, err = run_cli(*_solve_args(tmp_path), *views, "--refine-views-as", "each")
    assert code == 0, err
    assert fake.session("shot010")["last_solve_body"]["settings"] == {"refine_views_as": "each"}
    fake.log.clear()
    code, _, err = run_cli(*_solve_args(tmp_path), *views, "--refine-views-as", "both")
    assert code == 2 and "invalid choice: 'both'" in err and not fake.log, err


def test_cli_views_bad_arguments_send_nothing(run_cli, fake: Fake, tmp_path: Path) -> None:
    w = _witness(tmp_path)
    base = _solve_args(tmp_path)
    for extra, text in ((["--camera", str(w["camera"])], "--plates"),
                        (["--camera", str(w["camera"]), "--plates", str(w["plates"]), "--view-weight", "1"],
                         "--view-weight"),
                        (["--camera", str(w["camera"]), "--plates", str(w["plates"]), "--view-weight", "1",
                          "--view-weight", "-1"], ">= 0")):
        code, _, err = run_cli(*base, *extra)
        assert code == cli.EXIT_BAD_INPUT and text in err, err
    assert fake.log == []


def test_cli_refuses_a_view_it_does_not_name(run_cli, fake: Fake, tmp_path: Path) -> None:
    """A session holding a view the command line does not name would solve it too: exit 2, nothing solved."""
    w = _witness(tmp_path)
    assert run_cli(*_solve_args(tmp_path), "--camera", str(w["camera"]), "--plates", str(w["plates"]))[0] == 0
    solves = len(fake.session("shot010")["solves"])
    code, _, err = run_cli(*_solve_args(tmp_path))
    assert code == cli.EXIT_BAD_INPUT and "view2" in err, err
    assert len(fake.session("shot010")["solves"]) == solves


def test_cli_one_camera_against_a_server_without_views(run_cli, fake: Fake, tmp_path: Path) -> None:
    fake.with_views = False
    code, _, err = run_cli(*_solve_args(tmp_path))
    assert code == 0, err
