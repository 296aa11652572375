"""The service against a real uvicorn server on a loopback port: life cycle, streams, restarts, concurrency."""

from __future__ import annotations

import collections
import hashlib
import json
import os
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from service_helpers import Server, inprocess_client, make_session, read_sse, wait_idle

LEVELS = [64, 128]


def _has_previews() -> bool:
    import importlib.util

    return importlib.util.find_spec("primitex.solve.previews") is not None


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    """Small synthetic shots under one allowed root."""
    from primitex.synth.shot import make_shot

    root = tmp_path_factory.mktemp("shots")
    a = make_shot(root / "a", n_frames=5, resolution=(320, 180), albedo_size=256, progress=False)
    b = make_shot(root / "b", n_frames=12, resolution=(320, 180), albedo_size=256, progress=False, seed=1)
    return root, a, b


@pytest.fixture(scope="module")
def server(tmp_path_factory, shots):
    """One server (2 workers) shared by the tests of this module."""
    root = shots[0]
    srv = Server(tmp_path_factory.mktemp("svc") / "data", "--workers", "2", "--allow-root", str(root))
    srv.start()
    yield srv
    srv.stop()


def test_health_and_docs(server):
    with server.client() as c:
        h = c.get("/health").json()
        assert h["status"] == "ok" and h["backend"] == "local" and h["workers"] == 2
        assert c.get("/docs").status_code == 200
        paths = c.get("/openapi.json").json()["paths"]
        assert "/v1/sessions/{sid}/events" in paths and "/v1/sessions/{sid}/solves" in paths


def _check_usd_export(resp: httpx.Response, tmp_path: Path, frames: list[int], camera_path: Path) -> None:
    """?format=usd: a binary USD whose animation is sampled at the solved frames and which carries the camera."""
    try:
        import pxr  # noqa: F401
    except ImportError:  # a server without usd-core says how to get it
        assert resp.status_code == 400 and "usd-core" in resp.json()["detail"]
        return
    from pxr import Usd, UsdSkel

    from primitex.camera import CameraFile
    from primitex.camera_import import camera_from_usd

    assert resp.status_code == 200 and resp.content[:8] == b"PXR-USDC"
    assert resp.headers["content-disposition"].endswith('.usdc"')
    path = tmp_path / "result.usdc"
    path.write_bytes(resp.content)
    stage = Usd.Stage.Open(str(path))
    anims = [UsdSkel.Animation(p) for p in stage.Traverse() if p.IsA(UsdSkel.Animation)]
    assert len(anims) == 1 and anims[0].GetBlendShapeWeightsAttr().GetTimeSamples() == frames
    got = CameraFile.from_dict(camera_from_usd(path)).camera()
    want = CameraFile.load(camera_path).camera()
    assert (got.width, got.height) == (want.width, want.height)
    assert np.allclose(got.world_from_camera, want.world_from_camera, atol=1e-9)
    assert np.allclose([got.fx, got.fy, got.cx, got.cy], [want.fx, want.fy, want.cx, want.cy], rtol=1e-6)


def test_upload_life_cycle(server, shots, tmp_path):
    """Create by upload (idempotent, 409 on other inputs), plates, key, solve, events, results, re-solve, delete."""
    _, shot, _ = shots
    rig_dir = shot.rig_path.parent
    files = [("rig", ("rig.json", shot.rig_path.read_bytes())),
             ("rig_files", ("head.glb", (rig_dir / "head.glb").read_bytes())),
             ("camera", ("camera.json", shot.camera_path.read_bytes()))]
    with server.client() as c:
        r = c.post("/v1/sessions", data={"name": "up1", "settings": json.dumps({"max_nfev": 4})}, files=files)
        assert r.status_code == 201, r.text
        s = r.json()
        sid = s["id"]
        assert s["state"] == "idle" and s["rig"]["source"] == "upload" and "jawOpen" in s["rig"]["params"]
        assert s["camera"]["resolution"] == [320, 180]
        again = c.post("/v1/sessions", data={"name": "up1", "settings": json.dumps({"max_nfev": 4})}, files=files)
        assert again.status_code == 200 and again.json()["id"] == sid
        other = [files[0], files[1], ("camera", ("camera.json", shot.camera_true_path.read_bytes()))]
        r = c.post("/v1/sessions", data={"name": "up1", "settings": json.dumps({"max_nfev": 4})}, files=other)
        assert r.status_code == 409 and "up1" in r.json()["detail"]
        assert any(x["id"] == sid for x in c.get("/v1/sessions").json()["sessions"])
        assert c.get("/v1/sessions/up1").json()["id"] == sid

        for f in shot.frames:
            r = c.put(f"/v1/sessions/{sid}/plates/{f}", params={"ext": "exr"}, content=shot.plates[f].read_bytes())
            assert r.status_code == 200, r.text
        r = c.put(f"/v1/sessions/{sid}/plates/{shot.frames[0]}", content=shot.plates[shot.frames[0]].read_bytes())
        assert r.status_code == 200  # same bytes again: a no-op
        plates = c.get(f"/v1/sessions/{sid}/plates").json()
        assert plates["frames"] == shot.frames and plates["resolution"] == [320, 180]
        key = shot.truth_dict(shot.first_frame)
        assert c.put(f"/v1/sessions/{sid}/keys/{shot.first_frame}", json=key).status_code == 200
        assert c.get(f"/v1/sessions/{sid}/keys").json()[str(shot.first_frame)]["jawOpen"] == pytest.approx(
            key["jawOpen"])

        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS})
        assert r.status_code == 202, r.text
        solve = r.json()
        assert solve["total"] == len(shot.frames) - 1 and solve["kept"] == 0
        events = wait_idle(c, sid)
        ids = [e["id"] for e in events]
        assert ids == list(range(1, len(ids) + 1))
        frames = [e["data"]["frame"] for e in events if e["type"] == "frame"]
        assert sorted(frames) == shot.frames[1:]
        fin = [e for e in events if e["type"] == "solve.finished"]
        assert fin[-1]["data"]["state"] == "done" and fin[-1]["data"]["solved"] == len(shot.frames) - 1
        ev = next(e for e in events if e["type"] == "frame")
        assert {"cost", "valid_fraction", "time_s"} <= set(ev["data"]["stats"])
        assert c.get(f"/v1/sessions/{sid}").json()["state"] == "done"

        res = c.get(f"/v1/sessions/{sid}/result").json()
        assert sorted(map(int, res["frames"])) == shot.frames and res["stats"][str(shot.first_frame)] == {"key": True}
        csv = c.get(f"/v1/sessions/{sid}/result", params={"format": "csv"}).text
        assert csv.startswith("frame,jawOpen") and len(csv.strip().splitlines()) == len(shot.frames) + 1
        assert "animVersion" in c.get(f"/v1/sessions/{sid}/result", params={"format": "anim"}).text
        assert c.get(f"/v1/sessions/{sid}/result", params={"format": "gltf"}).content[:4] == b"glTF"
        _check_usd_export(c.get(f"/v1/sessions/{sid}/result", params={"format": "usd"}), tmp_path, shot.frames,
                          shot.camera_path)
        if _has_previews():
            png = c.get(f"/v1/sessions/{sid}/preview/pyramid.png")
            assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
        fr = c.get(f"/v1/sessions/{sid}/frames/{shot.frames[2]}").json()
        assert fr["params"] == res["frames"][str(shot.frames[2])]

        # solved frames are kept: a second solve solves nothing
        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS})
        assert r.status_code == 202 and r.json()["kept"] == len(shot.frames) - 1
        last = events[-1]["id"]
        more = wait_idle(c, sid)
        assert not [e for e in more if e["type"] == "frame" and e["id"] > last]
        # a changed key: its frames are solved again
        key2 = {**key, "jawOpen": min(1.0, key["jawOpen"] + 0.05)}
        assert c.put(f"/v1/sessions/{sid}/keys/{shot.first_frame}", json=key2).status_code == 200
        span = f"{shot.frames[0]}-{shot.frames[2]}"
        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS, "frames": span})
        assert r.status_code == 202 and r.json()["kept"] == 0 and r.json()["total"] == 2
        last = more[-1]["id"]
        third = [e for e in wait_idle(c, sid) if e["id"] > last and e["type"] == "frame"]
        assert sorted(e["data"]["frame"] for e in third) == shot.frames[1:3]

        assert c.delete(f"/v1/sessions/{sid}").status_code == 204
        assert c.get(f"/v1/sessions/{sid}").status_code == 404
        assert not (server.data_dir / "sessions" / sid).exists()


def test_stream_resume_last_event_id(server, shots):
    _, shot, _ = shots
    with server.client() as c:
        sid = make_session(c, shot, "resume1")
        assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS}).status_code == 202
        everything = read_sse(c, sid, params={"until": "idle"})
        ids = [int(e["id"]) for e in everything]
        assert ids == list(range(1, len(ids) + 1)) and len(ids) >= 6
        assert all(e["event"] == e["data"]["type"] for e in everything)
        cut = ids[len(ids) // 2]
        rest = read_sse(c, sid, headers={"Last-Event-ID": str(cut)}, params={"until": "idle"})
        assert [int(e["id"]) for e in rest] == ids[ids.index(cut) + 1:]
        assert [e["data"] for e in rest] == [e["data"] for e in everything[ids.index(cut) + 1:]]
        tail = c.get(f"/v1/sessions/{sid}/events.jsonl", params={"after": cut}).text.strip().splitlines()
        assert [json.loads(x)["id"] for x in tail] == ids[ids.index(cut) + 1:]
        r = c.get(f"/v1/sessions/{sid}/events", headers={"Last-Event-ID": "abc"})
        assert r.status_code == 400 and "Last-Event-ID" in r.json()["detail"]


def test_cancel_and_second_solve_conflict(server, shots):
    _, _, shot = shots
    with server.client() as c:
        sid = make_session(c, shot, "cancel1")
        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS})
        assert r.status_code == 202
        solve_id = r.json()["id"]
        r2 = c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS})
        assert r2.status_code == 409 and "cancel" in r2.json()["detail"]
        r3 = c.put(f"/v1/sessions/{sid}/plates/{shot.frames[0]}", content=b"x")
        assert r3.status_code == 409
        c.post(f"/v1/sessions/{sid}/solves/{solve_id}/cancel")
        events = wait_idle(c, sid)
        fin = [e for e in events if e["type"] == "solve.finished"][-1]["data"]
        assert fin["state"] == "cancelled" and fin["solved"] < shot.frames[-1] - shot.frames[0]
        assert c.get(f"/v1/sessions/{sid}/solves/{solve_id}").json()["state"] == "cancelled"


def test_concurrent_sessions(server, shots):
    _, shot, _ = shots
    with server.client() as c:
        sids = [make_session(c, shot, f"conc{i}") for i in range(3)]
        for sid in sids:
            assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS}).status_code == 202
        for sid in sids:
            events = wait_idle(c, sid)
            frames = collections.Counter(e["data"]["frame"] for e in events if e["type"] == "frame")
            assert sorted(frames) == shot.frames[1:] and set(frames.values()) == {1}
            assert c.get(f"/v1/sessions/{sid}").json()["state"] == "done"


def test_kill9_during_solve_then_restart(tmp_path, shots):
    """kill -9 in the middle of a solve; the restarted server resumes it; every frame has exactly one event."""
    root, _, shot = shots
    data = tmp_path / "data"
    srv = Server(data, "--workers", "1", "--allow-root", str(root))
    try:
        srv.start()
        with srv.client() as c:
            sid = make_session(c, shot, "crash1")
            assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS}).status_code == 202
            seen: list[dict] = []
            with c.stream("GET", f"/v1/sessions/{sid}/events.jsonl", params={"follow": "true"}, timeout=60) as r:
                for line in r.iter_lines():
                    if line.strip():
                        seen.append(json.loads(line))
                        if sum(e["type"] == "frame" for e in seen) >= 3:
                            break
        srv.kill9()
        acknowledged = {e["id"]: e for e in seen}
        srv2 = Server(data, "--workers", "1", "--allow-root", str(root))
        srv2.port = srv.port
        srv = srv2
        srv.start()
        with srv.client() as c:
            events = wait_idle(c, sid)
            by_id = {e["id"]: e for e in events}
            assert all(by_id[i] == e for i, e in acknowledged.items())  # nothing streamed was lost
            assert [e["id"] for e in events] == list(range(1, len(events) + 1))
            types = [e["type"] for e in events]
            assert "solve.interrupted" in types
            frames = collections.Counter(e["data"]["frame"] for e in events if e["type"] == "frame")
            assert sorted(frames) == shot.frames[1:] and set(frames.values()) == {1}
            solve = c.get(f"/v1/sessions/{sid}/solves").json()["solves"][0]
            assert solve["state"] == "done" and solve["solved"] == len(shot.frames) - 1
            res = c.get(f"/v1/sessions/{sid}/result").json()
            assert sorted(map(int, res["frames"])) == shot.frames
    finally:
        srv.stop()


def test_second_server_on_the_same_data_dir_exits_naming_the_holder(tmp_path, shots):
    """A second `primitex serve` on a data dir in use exits non-zero with one line naming the first one's pid, and
    leaves the first server's solve alone (no solve.interrupted, one solve.finished, one event per frame)."""
    import subprocess
    import sys

    from service_helpers import free_port

    root, shot, _ = shots
    data = tmp_path / "data"
    srv = Server(data, "--workers", "1", "--allow-root", str(root))
    try:
        srv.start()
        with srv.client() as c:
            sid = make_session(c, shot, "locked")
            assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS}).status_code == 202
            with c.stream("GET", f"/v1/sessions/{sid}/events.jsonl", params={"follow": "true"}, timeout=60) as r:
                for line in r.iter_lines():  # the solve is under way (its first frame is in)
                    if line.strip() and json.loads(line)["type"] == "frame":
                        break
            second = subprocess.run([sys.executable, "-m", "primitex", "serve", "--port", str(free_port()),
                                     "--data-dir", str(data), "--workers", "1", "--log-level", "warning"],
                                    capture_output=True, text=True, timeout=120)
            assert second.returncode != 0
            lines = second.stderr.strip().splitlines()
            assert len(lines) == 1 and f"pid {srv.proc.pid}" in lines[0] and str(data) in lines[0], second.stderr
            events = wait_idle(c, sid)
            types = [e["type"] for e in events]
            assert "solve.interrupted" not in types and types.count("solve.finished") == 1, types
            frames = collections.Counter(e["data"]["frame"] for e in events if e["type"] == "frame")
            assert sorted(frames) == shot.frames[1:] and set(frames.values()) == {1}
            assert c.get(f"/v1/sessions/{sid}/solves").json()["solves"][0]["state"] == "done"
        assert (data / "primitex.lock").read_text().strip() == str(srv.proc.pid)
        not_a_dir = tmp_path / "file"
        not_a_dir.write_text("x")
        bad = subprocess.run([sys.executable, "-m", "primitex", "serve", "--data-dir", str(not_a_dir)],
                             capture_output=True, text=True, timeout=120)
        assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "not a folder" in bad.stderr, bad.stderr
    finally:
        srv.stop()


def test_delete_during_a_solve_leaves_nothing_behind(tmp_path, shots, monkeypatch):
    """DELETE while a worker solves: 204, the worker stops, and nothing of the session is written afterwards (a
    preview after every frame here, so the frame in flight at the DELETE would write one)."""
    root, a, b = shots
    monkeypatch.setenv("PRIMITEX_PREVIEW_EVERY_S", "0")
    data = tmp_path / "data"
    srv = Server(data, "--workers", "1", "--allow-root", str(root))
    try:
        srv.start()
        with srv.client() as c:
            sid = make_session(c, b, "doomed")
            assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS}).status_code == 202
            with c.stream("GET", f"/v1/sessions/{sid}/events.jsonl", params={"follow": "true"}, timeout=60) as r:
                for line in r.iter_lines():  # a frame is solved: the worker is on the next one
                    if line.strip() and json.loads(line)["type"] == "frame":
                        break
            assert c.delete(f"/v1/sessions/{sid}").status_code == 204
            assert c.get(f"/v1/sessions/{sid}").status_code == 404
            # one worker: a solve of another session starts only once the deleted one's task has ended
            other = make_session(c, a, "after")
            assert c.post(f"/v1/sessions/{other}/solves", json={"levels": LEVELS}).status_code == 202
            wait_idle(c, other)
            assert c.get(f"/v1/sessions/{other}").json()["state"] == "done"
        assert not (data / "sessions" / sid).exists(), sorted(p.name for p in (data / "sessions" / sid).rglob("*"))
    finally:
        srv.stop()


def test_server_stop_leaks_no_semaphores(tmp_path):
    """SIGTERM stops the server cleanly: its workers' queues are released, so multiprocessing's resource tracker
    (which outlives the server by a moment) has no "leaked semaphore objects" to warn about."""
    import signal

    srv = Server(tmp_path / "data", "--workers", "1")
    try:
        srv.start()
        srv.proc.send_signal(signal.SIGTERM)
        assert srv.proc.wait(60) == 128 + signal.SIGTERM
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # the tracker and any worker gone: the log is complete
            try:
                os.killpg(srv.proc.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.2)
        log = srv.log.read_text()
        assert "leaked semaphore" not in log and "Traceback" not in log, log
    finally:
        srv.stop()


def _worker_pids(server_pid: int) -> list[int]:
    """The server's solve workers (spawned children running multiprocessing's spawn_main, not its tracker)."""
    out = []
    for task in Path(f"/proc/{server_pid}/task").iterdir():  # children of any of its threads
        for pid in (task / "children").read_text().split():
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if "spawn_main" in cmd and "resource_tracker" not in cmd:
                out.append(int(pid))
    return out


def test_worker_killed_mid_frame_is_retried(tmp_path, shots):
    """kill -9 of a solve worker (not the server) while it solves: its segment is sent again from the frames it
    had committed, the solve finishes done, and every frame is streamed exactly once, ids contiguous."""
    import signal

    root, _, shot = shots
    srv = Server(tmp_path / "data", "--workers", "1", "--allow-root", str(root))
    try:
        srv.start()
        with srv.client() as c:
            sid = make_session(c, shot, "workerkill")
            assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS}).status_code == 202
            frames_seen = 0
            with c.stream("GET", f"/v1/sessions/{sid}/events.jsonl", params={"follow": "true"}, timeout=60) as r:
                for line in r.iter_lines():  # two frames in: the worker is on the third
                    if line.strip() and json.loads(line)["type"] == "frame":
                        frames_seen += 1
                        if frames_seen == 2:
                            break
            (victim,) = _worker_pids(srv.proc.pid)
            os.kill(victim, signal.SIGKILL)
            events = wait_idle(c, sid, timeout=300)
            assert [e["id"] for e in events] == list(range(1, len(events) + 1))
            frames = collections.Counter(e["data"]["frame"] for e in events if e["type"] == "frame")
            assert sorted(frames) == shot.frames[1:] and set(frames.values()) == {1}, frames
            finished = [e for e in events if e["type"] == "solve.finished"]
            assert len(finished) == 1 and finished[0]["data"]["state"] == "done", finished
            assert finished[0]["data"]["solved"] == len(shot.frames) - 1
            solved = [e["data"]["solved"] for e in events if e["type"] == "frame"]
            assert solved == list(range(1, len(shot.frames)))
            res = c.get(f"/v1/sessions/{sid}/result").json()
            assert sorted(map(int, res["frames"])) == shot.frames
        assert victim not in _worker_pids(srv.proc.pid)  # a new worker took its place
        assert "sent again (1 of" in srv.log.read_text()
    finally:
        srv.stop()


def test_token(tmp_path):
    srv = Server(tmp_path / "data", "--workers", "1", token="s3cret")
    try:
        srv.start()
        assert httpx.get(srv.url + "/health").status_code == 200
        for headers in ({}, {"Authorization": "Bearer nope"}, {"Authorization": "Basic s3cret"}):
            r = httpx.get(srv.url + "/v1/sessions", headers=headers)
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer" and r.json()["detail"]
        for path in ("/docs", "/openapi.json", "/v1/sessions/x", "/v1/sessions/x/preview/pyramid.png",
                     "/v1/sessions/x/events", "/v1/sessions/x/plates"):
            assert httpx.get(srv.url + path).status_code == 401, path
        assert httpx.post(srv.url + "/v1/sessions", json={}).status_code == 401
        # the status page and its files hold no data: open without the token (the page asks for it on a 401)
        for path, params in (("/", {}), ("/", {"token": "wrong"}), ("/static/app.js", {}), ("/static/style.css", {}),
                             ("/static/favicon.svg", {})):
            r = httpx.get(srv.url + path, params=params)
            assert r.status_code == 200, (path, r.status_code)
        assert httpx.get(srv.url + "/static/nope.js").status_code == 404
        assert "X-Primitex-Frame" in httpx.get(srv.url + "/static/app.js").text  # the page captions previews
        with srv.client() as c:
            assert c.get("/v1/sessions").status_code == 200
        assert httpx.get(srv.url + "/v1/sessions", params={"token": "s3cret"}).status_code == 200
    finally:
        srv.stop()


def test_docs_page_passes_its_token_query_to_the_schema(tmp_path, monkeypatch):
    """/docs?token=T makes Swagger UI fetch /openapi.json?token=T (the status page links there); the token is
    percent-encoded, never written raw into the page's script."""
    c = inprocess_client(monkeypatch, tmp_path / "d")  # no lifespan needed: /docs reads no service state
    assert "url: '/openapi.json'" in c.get("/docs").text
    odd = "a'b\"<c> d&e/"
    r = c.get("/docs", params={"token": odd})
    assert r.status_code == 200 and "url: '/openapi.json?token=a%27b%22%3Cc%3E+d%26e%2F'" in r.text
    assert odd not in r.text


def test_upload_rig_with_files_in_subfolders(server, shots, tmp_path):
    """rig_files keep their relative paths: a rig JSON whose OBJ mesh and targets_dir are in subfolders loads."""
    from primitex.rig import load_rig, rig_json_dict, save_obj_set

    _, shot, _ = shots
    rig = load_rig(shot.rig_path)
    src = tmp_path / "rig"
    save_obj_set(rig, src / "meshes" / "face.obj", src / "blendshapes")
    (src / "rig.json").write_text(json.dumps(rig_json_dict(rig, "meshes/face.obj", "blendshapes")))
    targets = sorted((src / "blendshapes").glob("*.obj"))
    assert targets
    files = [("rig", ("rig.json", (src / "rig.json").read_bytes())),
             ("rig_files", ("meshes/face.obj", (src / "meshes" / "face.obj").read_bytes())),
             *[("rig_files", (f"blendshapes/{t.name}", t.read_bytes())) for t in targets],
             ("camera", ("camera.json", shot.camera_path.read_bytes()))]
    with server.client() as c:
        r = c.post("/v1/sessions", data={"name": "subdirs"}, files=files)
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        assert r.json()["rig"]["params"] == list(rig.param_names)
        kept = server.data_dir / "sessions" / sid / "rig"
        assert (kept / "meshes" / "face.obj").is_file() and (kept / "blendshapes" / targets[0].name).is_file()
        again = c.post("/v1/sessions", data={"name": "subdirs"}, files=files)
        assert again.status_code == 200 and again.json()["id"] == sid

        # a rig JSON whose glTF mesh is sub/head.glb (sent with Windows separators: the same path)
        doc = json.loads(shot.rig_path.read_text())
        glb = (shot.rig_path.parent / doc["mesh"]).read_bytes()
        doc["mesh"] = "sub/head.glb"
        rig_json = ("rig.json", json.dumps(doc).encode())
        cam = ("camera", ("camera.json", shot.camera_path.read_bytes()))
        r = c.post("/v1/sessions", data={"name": "subglb"},
                   files=[("rig", rig_json), ("rig_files", ("sub\\head.glb", glb)), cam])
        assert r.status_code == 201, r.text
        assert (server.data_dir / "sessions" / r.json()["id"] / "rig" / "sub" / "head.glb").is_file()
        # sent under its base name it is not where the rig JSON looks: 400 naming the mesh
        r = c.post("/v1/sessions", data={"name": "subglb2"}, files=[("rig", rig_json), ("rig_files", ("head.glb", glb)),
                                                                   cam])
        assert r.status_code == 400 and "head.glb" in r.json()["detail"], r.text
        for name in ("subdirs", "subglb"):
            assert c.delete(f"/v1/sessions/{name}").status_code == 204


def _upload_session(c, shot, name="contract"):
    files = [("rig", ("rig.json", shot.rig_path.read_bytes())),
             ("rig_files", ("head.glb", (shot.rig_path.parent / "head.glb").read_bytes())),
             ("camera", ("camera.json", shot.camera_path.read_bytes()))]
    r = c.post("/v1/sessions", data={"name": name}, files=files)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    for f in shot.frames:
        r = c.put(f"/v1/sessions/{sid}/plates/{f}", params={"ext": "exr"}, content=shot.plates[f].read_bytes())
        assert r.status_code == 200, r.text
    return sid


def test_plate_digests_busy_uploads_and_keys_during_a_solve(tmp_path, shots, monkeypatch):
    """GET plates lists sha256; while a solve runs the same bytes are a no-op 200, other bytes 409; a key PUT
    during the solve applies to the next solve (the running one keeps its keys)."""
    root, shot, _ = shots
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[root]) as c:
        service = c.app.state.service
        backend = service.backend
        sid = _upload_session(c, shot)
        plates = c.get(f"/v1/sessions/{sid}/plates").json()
        assert plates["sha256"] == {str(f): hashlib.sha256(shot.plates[f].read_bytes()).hexdigest()
                                    for f in shot.frames}
        r = c.put(f"/v1/sessions/{sid}/plates/{shot.frames[0]}", content=shot.plates[shot.frames[0]].read_bytes())
        assert r.status_code == 200 and r.json()["id"] == sid and r.json()["plates"]["count"] == len(shot.frames)

        first = shot.first_frame
        key = shot.truth_dict(first)
        assert c.put(f"/v1/sessions/{sid}/keys/{first}", json=key).status_code == 200
        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]})
        assert r.status_code == 202, r.text
        assert len(backend.tasks) == 1 and c.get(f"/v1/sessions/{sid}").json()["state"] == "solving"

        last = c.get(f"/v1/sessions/{sid}").json()["last_event_id"]
        f1 = shot.frames[1]
        r = c.put(f"/v1/sessions/{sid}/plates/{f1}", content=shot.plates[f1].read_bytes())
        assert r.status_code == 200, r.text
        assert r.json()["last_event_id"] == last  # a no-op: no event
        r = c.put(f"/v1/sessions/{sid}/plates/{f1}", content=shot.plates[shot.frames[2]].read_bytes())
        assert r.status_code == 409 and "solve" in r.json()["detail"] and str(f1) in r.json()["detail"]
        assert c.get(f"/v1/sessions/{sid}/plates").json()["sha256"] == plates["sha256"]
        assert not list((service.store.session_dir(sid) / "plates").glob(".*"))  # no temp file left

        key2 = {**key, "jawOpen": min(1.0, key["jawOpen"] + 0.1)}
        assert c.put(f"/v1/sessions/{sid}/keys/{first}", json=key2).status_code == 200
        task = backend.tasks[0][0]
        assert task.keys[str(first)]["jawOpen"] == pytest.approx(key["jawOpen"])  # the running one keeps its keys
        assert service.store.solve(sid, 1)["plan"][0]["keys"][str(first)]["jawOpen"] == pytest.approx(key["jawOpen"])
        backend.finish(0)
        done = c.get(f"/v1/sessions/{sid}/solves/1").json()
        assert done["state"] == "done" and done["solved"] == done["total"] == len(shot.frames) - 1

        # the next solve uses the new key: the frames solved from the old one are solved again
        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]})
        assert r.status_code == 202 and r.json()["kept"] == 0, r.text
        assert backend.tasks[1][0].keys[str(first)]["jawOpen"] == pytest.approx(key2["jawOpen"])
        backend.finish(1)
        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]})
        assert r.status_code == 202 and r.json()["kept"] == r.json()["total"] == len(shot.frames) - 1
        assert len(backend.tasks) == 2


def test_mask_cannot_change_during_a_solve(tmp_path, shots, monkeypatch):
    """While a solve is queued or running the same mask bytes are a no-op 200, other bytes or a DELETE a 409
    (the worker may be reading the file); once it ends the mask can change again."""
    root, shot, _ = shots
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[root]) as c:
        backend = c.app.state.service.backend
        sid = make_session(c, shot, "masked")
        mask = json.dumps({"default": 1.0, "regions": [{"rect": [0.0, 0.0, 0.3, 1.0], "weight": 0.0}]}).encode()
        other = json.dumps({"default": 1.0, "regions": [{"rect": [0.5, 0.0, 1.0, 1.0], "weight": 0.0}]}).encode()
        url = f"/v1/sessions/{sid}/mask"
        r = c.put(url, params={"ext": "json"}, content=mask)
        assert r.status_code == 200 and r.json()["mask"] is True, r.text
        last = r.json()["last_event_id"]
        r = c.put(url, params={"ext": "json"}, content=mask)  # the same bytes: nothing rewritten, no event
        assert r.status_code == 200 and r.json()["last_event_id"] == last
        path = Path(c.app.state.service.store.session_row(sid)["doc"]["mask"])
        stat = path.stat()

        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]})
        assert r.status_code == 202, r.text
        assert len(backend.tasks) == 1
        last = c.get(f"/v1/sessions/{sid}").json()["last_event_id"]
        r = c.put(url, params={"ext": "json"}, content=mask)
        assert r.status_code == 200 and r.json()["last_event_id"] == last and r.json()["state"] == "solving"
        for ext, body in (("json", other), ("png", mask)):
            r = c.put(url, params={"ext": ext}, content=body)
            assert r.status_code == 409 and "mask" in r.json()["detail"] and "solve" in r.json()["detail"], r.text
        r = c.delete(url)
        assert r.status_code == 409 and "mask" in r.json()["detail"] and "solve" in r.json()["detail"], r.text
        assert path.read_bytes() == mask and path.stat().st_mtime_ns == stat.st_mtime_ns
        assert [p.name for p in path.parent.iterdir() if p.name.startswith((".", "mask"))] == [path.name]
        assert c.get(f"/v1/sessions/{sid}").json()["last_event_id"] == last

        backend.finish(0)
        assert c.get(f"/v1/sessions/{sid}").json()["state"] == "done"
        r = c.put(url, params={"ext": "json"}, content=other)
        assert r.status_code == 200 and r.json()["last_event_id"] > last and path.read_bytes() == other
        assert c.delete(url).status_code == 204
        assert c.get(f"/v1/sessions/{sid}").json()["mask"] is False and not path.exists()
        assert c.delete(url).status_code == 404


def test_preview_frame_header(tmp_path, shots, monkeypatch):
    """Previews carry X-Primitex-Frame from the worker's preview.json (or the kept folder's frame)."""
    root, shot, _ = shots
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[root]) as c:
        sid = _upload_session(c, shot, "previews")
        url = f"/v1/sessions/{sid}/preview/pyramid.png"
        assert c.get(url).status_code == 404
        folder = c.app.state.service.store.session_dir(sid) / "previews"
        folder.mkdir(parents=True, exist_ok=True)
        png, meta = folder / "pyramid.png", folder / "preview.json"
        png.write_bytes(b"\x89PNG latest")
        meta.write_text(json.dumps({"frame": 1003}))
        t = time.time_ns()
        os.utime(png, ns=(t - 10**9, t - 10**9))
        os.utime(meta, ns=(t, t))
        r = c.get(url)
        assert r.status_code == 200 and r.content == b"\x89PNG latest" and r.headers["x-primitex-frame"] == "1003"
        assert r.headers["content-type"] == "image/png"
        assert c.get(url, params={"frame": 1003}).headers["x-primitex-frame"] == "1003"
        assert c.get(url, params={"frame": 1002}).status_code == 404
        (folder / "1002").mkdir()
        (folder / "1002" / "pyramid.png").write_bytes(b"\x89PNG kept")
        r = c.get(url, params={"frame": 1002})
        assert r.status_code == 200 and r.content == b"\x89PNG kept" and r.headers["x-primitex-frame"] == "1002"
        # a PNG newer than preview.json is being written with another frame: no header, no ?frame match
        os.utime(png, ns=(t + 10**9, t + 10**9))
        r = c.get(url)
        assert r.status_code == 200 and "x-primitex-frame" not in r.headers
        assert c.get(url, params={"frame": 1003}).status_code == 404
        assert c.get(f"/v1/sessions/{sid}/preview/overlay.png").status_code == 404


def test_demo_session_is_created(tmp_path):
    """`primitex serve --demo` makes a synthetic session and starts solving it."""
    from primitex.api.app import build_service
    from primitex.api.config import ServiceConfig
    from primitex.api.demo import setup_demo

    class NoBackend:
        name = "none"
        capacity = 1

        def submit(self, task, on_frame, on_done):
            self.task = task

        def cancel(self, task_id):
            pass

        def close(self):
            pass

    service = build_service(ServiceConfig.from_env(data_dir=tmp_path / "d"), backend=NoBackend())
    try:
        sid = setup_demo(service, n_frames=3, resolution=(160, 90), levels=[64], albedo_size=128)
        view = service.sessions.view(service.sessions.get_row("demo"))
        assert view["id"] == sid and view["plates"]["count"] == 3 and view["keys"] == [1001]
        assert view["state"] == "solving" and service.backend.task.segment["frames"] == [1002, 1003]
        assert setup_demo(service, n_frames=3, resolution=(160, 90), levels=[64], albedo_size=128) == sid
    finally:
        service.store.close()
    time.sleep(0)
    assert Path(tmp_path / "d" / "demo-shot" / "shot.json").exists()


def test_a_dead_workers_segment_goes_on_from_its_committed_frames(tmp_path, shots, monkeypatch):
    """The scheduler's side of a killed worker: the segment is sent again with the frames it committed as known;
    a frame the new worker sends again is not streamed twice; after MAX_RETRIES deaths the solve fails."""
    from primitex.api.backends.base import WORKER_DIED
    from primitex.api.scheduler import MAX_RETRIES

    root, shot, _ = shots
    stats = {"cost": {"64": 0.1}, "valid_fraction": {"64": 0.9}, "time_s": 0.01}
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[root]) as c:
        backend = c.app.state.service.backend
        sid = make_session(c, shot, "retry")
        assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]}).status_code == 202
        task, on_frame, on_done = backend.tasks[-1]
        key = next(iter(task.keys.values()))
        todo = [int(f) for f in task.segment["frames"]]
        for f in todo[:2]:
            on_frame(task.id, f, dict(key), stats)
        on_done(task.id, f"{WORKER_DIED} (exit code -9)")
        assert len(backend.tasks) == 2
        again = backend.tasks[-1][0]
        assert again.id == task.id and {int(f) for f in again.known} >= set(todo[:2])
        backend.finish(-1)  # sends every frame, the two committed ones included
        events = c.get(f"/v1/sessions/{sid}/events.jsonl").text.splitlines()
        events = [json.loads(x) for x in events]
        frames = collections.Counter(e["data"]["frame"] for e in events if e["type"] == "frame")
        assert sorted(frames) == todo and set(frames.values()) == {1}
        assert events[-1]["type"] == "solve.finished" and events[-1]["data"]["state"] == "done"

        assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64], "resolve": True}).status_code == 202
        for _ in range(MAX_RETRIES + 1):
            task, _, on_done = backend.tasks[-1]
            on_done(task.id, f"{WORKER_DIED} (exit code -9)")
        solve = c.get(f"/v1/sessions/{sid}/solves").json()["solves"][0]
        assert solve["state"] == "failed" and WORKER_DIED in solve["error"]


def _tmpfs(path: Path, size: str) -> bool:
    """Mount a small tmpfs at `path` (root only); False when this machine does not allow it."""
    import shutil
    import subprocess

    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


def test_disk_full_uploads_are_507_and_nothing_is_lost(tmp_path, shots):
    """The data dir on a small tmpfs, filled up: uploads (plates, a new session) are a 507 naming the problem,
    no partial file is left, and once space returns the committed frames and the database are intact."""
    import sqlite3
    import subprocess

    root, shot, _ = shots
    mnt = tmp_path / "small"
    if not _tmpfs(mnt, "24m"):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    srv = Server(mnt / "data", "--workers", "1", "--allow-root", str(root))
    srv.log = tmp_path / "server.log"
    filler = mnt / "filler"
    try:
        srv.start()
        with srv.client() as c:
            sid = make_session(c, shot, "full")
            assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]}).status_code == 202
            wait_idle(c, sid)
            before = c.get(f"/v1/sessions/{sid}/result").json()
            up = _upload_session(c, shot, name="upfull")
            plate = shot.plates[shot.frames[0]].read_bytes()
            with open(filler, "wb") as fh:  # fill the file system to the last block
                try:
                    while True:
                        fh.write(b"\0" * (1 << 16))
                        fh.flush()
                except OSError:
                    pass
            other = shot.plates[shot.frames[1]].read_bytes()  # other bytes than the stored plate: to be written
            r = c.put(f"/v1/sessions/{up}/plates/{shot.frames[0]}", content=other)
            assert r.status_code == 507 and "full" in r.json()["detail"], r.text
            files = [("rig", ("rig.json", shot.rig_path.read_bytes())),
                     ("rig_files", ("head.glb", (shot.rig_path.parent / "head.glb").read_bytes())),
                     ("camera", ("camera.json", shot.camera_path.read_bytes()))]
            r = c.post("/v1/sessions", data={"name": "nospace"}, files=files)
            assert r.status_code == 507 and "full" in r.json()["detail"], r.text
            leftovers = [p for p in (mnt / "data").rglob("*") if ".part" in p.name or ".staging" in p.name
                         or ".old" in p.name]
            assert not leftovers, leftovers
            assert c.get(f"/v1/sessions/{sid}/result").json() == before  # reads still work
            filler.unlink()  # space returns
            assert c.get(f"/v1/sessions/{sid}/result").json() == before
            plates = c.get(f"/v1/sessions/{up}/plates").json()
            assert plates["sha256"][str(shot.frames[0])] == hashlib.sha256(plate).hexdigest()
            assert (mnt / "data" / "sessions" / up / "plates" / f"plate.{shot.frames[0]}.exr").read_bytes() == plate
            r = c.put(f"/v1/sessions/{up}/plates/{shot.frames[0]}", content=other)
            assert r.status_code == 200, r.text
            assert c.post("/v1/sessions", data={"name": "nospace"}, files=files).status_code == 201
        with sqlite3.connect(mnt / "data" / "primitex.sqlite3") as db:
            assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        srv.stop()
        if subprocess.run(["umount", str(mnt)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)  # busy: detach it lazily
