"""Restart under load: kill -9 of the server's whole process group while sessions solve and readers stream,
then a restart on the same data dir and port; every solve resumes and ends as an uninterrupted one."""

from __future__ import annotations

import collections
import json
import threading
import time
from datetime import datetime

import pytest

from service_helpers import Server, follow_sse, group_alive, make_session, wait_idle

LEVELS = [64]


@pytest.fixture(scope="module")
def small_shot(tmp_path_factory):
    """A 4-frame synthetic shot at 160x90 (the first frame keyed, three to solve)."""
    from primitex.synth.shot import make_shot

    root = tmp_path_factory.mktemp("restart_shot")
    return root, make_shot(root / "s", n_frames=4, resolution=(160, 90), albedo_size=256, progress=False)


def _epoch(iso: str) -> float:
    """Seconds since the epoch of an event's ISO time."""
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def test_kill9_of_the_process_group_under_load_then_restart_matches_an_uninterrupted_run(tmp_path, small_shot):
    """3 sessions solving (1 worker, FIFO) and 2 SSE readers each; the server and its workers get SIGKILL after the
    first session's 2nd frame; after the restart every reader holds exactly its session's log (no event missing or
    twice), every frame once with the params of an uninterrupted solve, and the results equal that solve's."""
    root, shot = small_shot
    data = tmp_path / "data"
    srv = Server(data, "--workers", "1", "--allow-root", str(root))
    try:
        srv.start()
        with srv.client() as c:
            ref = make_session(c, shot, "reference")
            assert c.post(f"/v1/sessions/{ref}/solves", json={"levels": LEVELS}).status_code == 202
            ref_frames = {e["data"]["frame"]: e["data"]["params"] for e in wait_idle(c, ref) if e["type"] == "frame"}
            ref_result = c.get(f"/v1/sessions/{ref}/result").json()["frames"]
            assert sorted(ref_frames) == shot.frames[1:]

            sids = [make_session(c, shot, f"load{i}") for i in range(3)]
            for sid in sids:
                assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS}).status_code == 202
            got: dict[int, list] = {}
            plan = [sid for sid in sids for _ in range(2)]

            def read(i: int) -> None:
                got[i] = follow_sse(srv.url, plan[i])

            readers = [threading.Thread(target=read, args=(i,), daemon=True) for i in range(len(plan))]
            for t in readers:
                t.start()
            frames_seen = 0
            with c.stream("GET", f"/v1/sessions/{sids[0]}/events.jsonl", params={"follow": "true"}, timeout=60) as r:
                for line in r.iter_lines():
                    if line.strip() and json.loads(line)["type"] == "frame":
                        frames_seen += 1
                        if frames_seen == 2:
                            break
        t_kill = time.time()
        srv.kill9(group=True)
        assert group_alive(srv.proc.pid) == []  # the solve workers died with the server
        srv2 = Server(data, "--workers", "1", "--allow-root", str(root))
        srv2.port = srv.port
        srv = srv2
        srv.start()
        for t in readers:
            t.join(120)
        assert all(not t.is_alive() for t in readers)
        with srv.client() as c:
            logs = {sid: wait_idle(c, sid) for sid in sids}
            for i, sid in enumerate(plan):
                ids = [int(e["id"]) for e in got[i]]
                assert ids == [e["id"] for e in logs[sid]] == list(range(1, len(ids) + 1)), (i, sid)
                assert [e["data"] for e in got[i]] == logs[sid]
                frames = [(e["data"]["data"]["frame"], e["data"]["data"]["params"])
                          for e in got[i] if e["event"] == "frame"]
                assert collections.Counter(f for f, _ in frames) == collections.Counter(shot.frames[1:])
                assert all(p == ref_frames[f] for f, p in frames)
            assert any(e["type"] == "solve.interrupted" for e in logs[sids[0]])
            after = sum(e["type"] == "frame" and _epoch(e["time"]) > t_kill for evs in logs.values() for e in evs)
            assert after >= len(shot.frames) - 1  # the restarted server solved frames (at least one session's)
            for sid in sids:
                solve = c.get(f"/v1/sessions/{sid}/solves").json()["solves"][0]
                assert solve["state"] == "done" and solve["solved"] == len(shot.frames) - 1
                assert c.get(f"/v1/sessions/{sid}/result").json()["frames"] == ref_result
    finally:
        srv.stop()
