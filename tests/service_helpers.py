"""Helpers for the service tests: a real `primitex serve` on a loopback port, always killed afterwards."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """`python -m primitex serve` as a subprocess in its own process group."""

    def __init__(self, data_dir: Path, *args: str, token: str | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.args = list(args)
        self.token = token
        self.port = free_port()
        self.proc: subprocess.Popen | None = None
        self.log = self.data_dir.parent / f"{self.data_dir.name}-server.log"

    @property
    def url(self) -> str:
        """Base URL."""
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 60.0) -> Server:
        """Start and wait for /health."""
        cmd = [sys.executable, "-m", "primitex", "serve", "--host", "127.0.0.1", "--port", str(self.port),
               "--data-dir", str(self.data_dir), "--log-level", "warning", *self.args]
        if self.token:
            cmd += ["--token", self.token]
        env = {**os.environ, "PYOPENGL_PLATFORM": "egl"}
        env.pop("PRIMITEX_TOKEN", None)
        fh = open(self.log, "ab")  # noqa: SIM115 - kept open for the child's lifetime
        self.proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {self.log.read_text()[-2000:]}")
            try:
                if httpx.get(self.url + "/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"server did not become healthy in {timeout} s: {self.log.read_text()[-2000:]}")

    def client(self, **kw: Any) -> httpx.Client:
        """An httpx client for the server (with the token when it has one)."""
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=kw.pop("timeout", 30.0), **kw)

    def kill9(self, group: bool = False) -> None:
        """SIGKILL the server process only (its workers die with it), or with `group` its whole process group."""
        assert self.proc is not None
        if group:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        else:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        """Terminate the server and anything left in its process group."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            pass


def wait_idle(client: httpx.Client, sid: str, timeout: float = 120.0) -> list[dict[str, Any]]:
    """Every event of a session once no solve is queued or running (JSON lines, until=idle)."""
    with client.stream("GET", f"/v1/sessions/{sid}/events.jsonl", params={"until": "idle"}, timeout=timeout) as r:
        assert r.status_code == 200, r.read()
        return [json.loads(line) for line in r.iter_lines() if line.strip()]


def read_sse(client: httpx.Client, sid: str, headers: dict[str, str] | None = None, params: dict | None = None,
             timeout: float = 120.0) -> list[dict[str, Any]]:
    """Parse an SSE stream into [{'id', 'event', 'data'}] until it ends."""
    out: list[dict[str, Any]] = []
    cur: dict[str, Any] = {}
    with client.stream("GET", f"/v1/sessions/{sid}/events", headers=headers or {}, params=params or {},
                       timeout=timeout) as r:
        assert r.status_code == 200, r.read()
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if not line:
                if "data" in cur:
                    out.append(cur)
                cur = {}
            elif line.startswith(":"):
                continue
            else:
                k, _, v = line.partition(":")
                v = v[1:] if v.startswith(" ") else v
                cur[k] = json.loads(v) if k == "data" else v
    return out


def make_session(client: httpx.Client, shot: Any, name: str, frames: str | None = None) -> str:
    """A referenced session for a synthetic shot with its plates and first-frame key; returns its id."""
    r = client.post("/v1/sessions", json={"name": name, "rig_path": str(shot.rig_path),
                                          "camera_path": str(shot.camera_path)})
    assert r.status_code in (200, 201), r.text
    sid = r.json()["id"]
    r = client.post(f"/v1/sessions/{sid}/plates", json={"pattern": shot.plate_pattern,
                                                        "frames": frames or shot.frame_range})
    assert r.status_code == 200, r.text
    r = client.put(f"/v1/sessions/{sid}/keys/{shot.first_frame}", json=shot.truth_dict(shot.first_frame))
    assert r.status_code == 200, r.text
    return sid


class HoldBackend:
    """A backend that runs nothing by itself: tests see the submitted tasks and finish them by hand."""

    name = "hold"
    capacity = 1

    def __init__(self) -> None:
        self.tasks: list[Any] = []  # (task, on_frame, on_done), in submit order
        self.cancelled: list[str] = []

    def submit(self, task: Any, on_frame: Any, on_done: Any) -> None:
        self.tasks.append((task, on_frame, on_done))

    def cancel(self, task_id: str) -> None:
        self.cancelled.append(task_id)
        for task, _, on_done in self.tasks:
            if task.id == task_id:
                on_done(task_id, "cancelled")

    def finish(self, index: int = -1, params: dict[str, float] | None = None) -> None:
        """Solve every frame of a submitted task (with `params`, default the first key's) and report it done."""
        task, on_frame, on_done = self.tasks[index]
        values = params if params is not None else next(iter(task.keys.values()))
        for f in task.segment["frames"]:
            on_frame(task.id, int(f), dict(values), {"cost": {"64": 0.1}, "valid_fraction": {"64": 0.9},
                                                     "time_s": 0.01})
        on_done(task.id, None)

    def close(self) -> None:
        pass


def inprocess_client(monkeypatch: Any, data_dir: Path, backend: Any | None = None, **config: Any) -> Any:
    """A Starlette TestClient of `create_app` whose service uses `backend` (a HoldBackend by default).

    Use as a context manager (the app's lifespan runs inside it); `client.app.state.service` is the Service.
    """
    import warnings

    with warnings.catch_warnings():  # starlette's note that its TestClient will move off httpx
        warnings.filterwarnings("ignore", message=".*starlette.testclient.*")
        from fastapi.testclient import TestClient

    from primitex.api import app as app_mod
    from primitex.api.config import ServiceConfig

    backend = backend or HoldBackend()
    real = app_mod.build_service
    monkeypatch.setattr(app_mod, "build_service", lambda cfg: real(cfg, backend=backend))
    monkeypatch.delenv("PRIMITEX_TOKEN", raising=False)
    cfg = ServiceConfig.from_env(data_dir=data_dir, **config)
    return TestClient(app_mod.create_app(cfg))


def follow_sse(url: str, sid: str, give_up_s: float = 90.0, token: str | None = None) -> list[dict[str, Any]]:
    """Every SSE event of a session until it is idle, across server restarts: a broken or refused connection is
    retried (with `Last-Event-ID` of the last event read) until one has failed for `give_up_s` seconds."""
    got: list[dict[str, Any]] = []
    failing_since: float | None = None
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    with httpx.Client(base_url=url, headers=headers, timeout=30.0) as client:
        while True:
            cur: dict[str, Any] = {}
            last = {"Last-Event-ID": got[-1]["id"]} if got else {}
            try:
                with client.stream("GET", f"/v1/sessions/{sid}/events", params={"until": "idle"}, headers=last,
                                   timeout=120.0) as r:
                    r.raise_for_status()
                    for line in r.iter_lines():
                        if not line:
                            if "data" in cur:
                                got.append(cur)
                                failing_since = None
                            cur = {}
                        elif not line.startswith(":"):
                            k, _, v = line.partition(":")
                            v = v[1:] if v.startswith(" ") else v
                            cur[k] = json.loads(v) if k == "data" else v
                return got
            except httpx.HTTPError:
                failing_since = failing_since or time.monotonic()
                if time.monotonic() - failing_since > give_up_s:
                    raise
                time.sleep(0.2)


def group_alive(pgid: int, wait_s: float = 5.0) -> list[int]:
    """The live (not zombie) processes of process group `pgid`, after waiting up to `wait_s` for them to go."""
    deadline = time.monotonic() + wait_s
    while True:
        alive = []
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    with open(f"/proc/{entry}/stat") as fh:
                        fields = fh.read().rsplit(")", 1)[1].split()
                    if int(fields[2]) == pgid and fields[0] != "Z":
                        alive.append(int(entry))
                except (OSError, ValueError, IndexError):
                    pass
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.1)


def solve_result(client: httpx.Client, sid: str, body: dict[str, Any]) -> dict[str, Any]:
    """Start a solve of the session with `body`, wait until it is done (asserting it finished so) and return the
    session's result JSON."""
    r = client.post(f"/v1/sessions/{sid}/solves", json=body)
    assert r.status_code == 202, r.text
    events = wait_idle(client, sid)
    finished = [e for e in events if e["type"] == "solve.finished"]
    assert finished and finished[-1]["data"]["state"] == "done", finished
    return client.get(f"/v1/sessions/{sid}/result").json()
