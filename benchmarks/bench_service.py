"""Service benchmark: N sessions solving at once on a real `primitex serve`; errors, memory, event latency.

Starts the server on a loopback port with a fresh data folder, makes one small synthetic shot, creates N
referenced sessions of it, starts all N solves at once and follows every session's SSE stream. Latency is
the time from a frame's solve in the worker (the event's `time`) to its arrival at the client. Memory is
the resident set of the server and its worker processes, sampled every 0.2 s.

Beside them, `--readers` more SSE readers (spread over the sessions) drop their connection after a random
number of events and reconnect with `Last-Event-ID`, at most `--reconnects` times each (seeded): each must end
with exactly its session's events, none missing or twice. A poller times `GET /v1/sessions/{sid}` while the
solves run (p50/p99; the target is p99 under 200 ms).

With `--restart-after K` (the issue-14 restart check), one more session of the shot is solved first, alone and
uninterrupted, as the reference. Then, once the sessions' streams have carried K frame events in all, the
server's whole process group (server and solve workers, as when the machine dies) gets SIGKILL, and the server
is started again on the same data folder and port. Every stream reconnects with `Last-Event-ID` (connection
errors are retried for up to 120 s). At the end each session's result JSON and each stream's frame events are
compared with the reference: every frame once, none missing, params equal (max abs difference reported),
and the frames solved after the restart counted (the resume really ran).

    .venv/bin/python benchmarks/bench_service.py [--sessions 8] [--frames 8] [--readers 20] [--reconnects 5]
        [--workers N] [--seed 0] [--restart-after K] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from datetime import datetime
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from service_helpers import Server, group_alive, make_session, read_sse  # noqa: E402


def rss_tree(pid: int) -> int:
    """Resident bytes of a process and its descendants (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
                children.setdefault(ppid, []).append(int(entry))
            except (OSError, ValueError, IndexError):
                pass
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        todo += children.get(p, [])
        try:
            with open(f"/proc/{p}/status") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) * 1024
        except OSError:
            pass
    return total


def main() -> int:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--frames", type=int, default=8, help="frames per shot (the first is the key)")
    ap.add_argument("--workers", type=int, help="solve workers (default: the server's default)")
    ap.add_argument("--levels", default="64,128")
    ap.add_argument("--resolution", default="320x180")
    ap.add_argument("--readers", type=int, default=20, help="extra SSE readers that reconnect at random")
    ap.add_argument("--reconnects", type=int, default=5, help="at most this many reconnects per reader")
    ap.add_argument("--restart-after", type=int, default=0, metavar="K",
                    help="kill -9 the server (its process group) after K streamed frame events, then restart it")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    from primitex.synth.shot import make_shot

    w, h = (int(x) for x in args.resolution.split("x"))
    levels = [int(x) for x in args.levels.split(",")]
    restart = RestartPlan(args.restart_after)
    with tempfile.TemporaryDirectory(prefix="bench_service_") as tmp:
        root = Path(tmp)
        shot = make_shot(root / "shot", n_frames=args.frames, resolution=(w, h), albedo_size=512, progress=False)
        extra = ["--allow-root", str(root / "shot")] + (["--workers", str(args.workers)] if args.workers else [])
        box = [Server(root / "data", *extra).start()]  # box[0]: the server now running (another one after a restart)
        try:
            peak = [0]
            stop = threading.Event()

            def sample() -> None:
                while not stop.is_set():
                    peak[0] = max(peak[0], rss_tree(box[0].proc.pid))
                    time.sleep(0.2)

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            with box[0].client() as c:
                workers = c.get("/health").json()["workers"]
                reference = None
                if restart.after:  # the uninterrupted run: one session alone, before the load
                    ref = make_session(c, shot, "reference")
                    c.post(f"/v1/sessions/{ref}/solves", json={"levels": levels}).raise_for_status()
                    ref_events = [ev for _, ev in _sse_timed(c, ref)]
                    reference = {"result": c.get(f"/v1/sessions/{ref}/result").json()["frames"],
                                 "frames": {int(e["data"]["frame"]): e["data"]["params"]
                                            for e in ref_events if e["type"] == "frame"}}
                sids = [make_session(c, shot, f"bench{i}") for i in range(args.sessions)]
                idle_rss = rss_tree(box[0].proc.pid)
                results: dict[str, list] = {}
                errors: list[str] = []

                def restart_server() -> None:
                    """SIGKILL the server's process group, check nothing of it is left, start it again."""
                    old = box[0]
                    restart.t_kill = time.time()
                    old.kill9(group=True)
                    restart.leftovers = len(group_alive(old.proc.pid))
                    new = Server(old.data_dir, *old.args)
                    new.port = old.port
                    new.start(timeout=120)
                    box[0] = new
                    restart.downtime_s = time.time() - restart.t_kill
                    restart.done.set()

                def counted(ev: dict) -> None:
                    """Count a streamed frame event; the K-th one sets off the restart (in its own thread)."""
                    if restart.after and ev["type"] == "frame" and restart.count():
                        threading.Thread(target=restart_server, daemon=True).start()

                def watch(sid: str) -> None:
                    got, _, errs = _follow(box[0].url, sid, [], counted, bool(restart.after))
                    errors.extend(f"{sid}: {e}" for e in errs)
                    results[sid] = got

                rng = np.random.default_rng(args.seed)
                plans = [(sids[i % len(sids)], [int(x) for x in rng.integers(1, 12, size=args.reconnects)])
                         for i in range(args.readers)]
                readers: list[dict] = [{} for _ in plans]
                get_ms: list[float] = []
                get_failed = [0]
                solving = threading.Event()

                def reconnecting(i: int, sid: str, drops: list[int]) -> None:
                    got, connects, errs = _follow(box[0].url, sid, drops, lambda ev: None, bool(restart.after))
                    errors.extend(f"reader {i} ({sid}): {e}" for e in errs)
                    readers[i] = {"sid": sid, "ids": [int(ev["id"]) for _, ev in got], "connects": connects,
                                  "frames": [(int(ev["data"]["frame"]), ev["data"]["params"])
                                             for _, ev in got if ev["type"] == "frame"]}

                def poll() -> None:
                    with httpx.Client(base_url=box[0].url, timeout=30) as pc_:
                        k = 0
                        while solving.is_set():
                            sid = sids[k % len(sids)]
                            k += 1
                            t = time.perf_counter()
                            try:
                                r = pc_.get(f"/v1/sessions/{sid}")
                            except httpx.HTTPError:
                                if not restart.after:
                                    raise
                                get_failed[0] += 1  # the server is down (restart): not timed
                                time.sleep(0.2)
                                continue
                            get_ms.append((time.perf_counter() - t) * 1000)
                            if r.status_code != 200:
                                errors.append(f"GET {sid}: {r.status_code}")
                            time.sleep(0.02)

                threads = [threading.Thread(target=watch, args=(sid,)) for sid in sids]
                threads += [threading.Thread(target=reconnecting, args=(i, sid, list(d)))
                            for i, (sid, d) in enumerate(plans)]
                poller = threading.Thread(target=poll, daemon=True)
                t0 = time.perf_counter()
                solving.set()
                poller.start()
                for sid in sids:
                    r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": levels})
                    if r.status_code != 202:
                        errors.append(f"{sid}: solve {r.status_code} {r.text}")
                for t in threads:
                    t.start()
                for t in threads:
                    t.join(1800)
                wall = time.perf_counter() - t0
                solving.clear()
                poller.join(30)
                if restart.after and restart.frames < restart.after:
                    errors.append(f"no restart: {restart.frames} frame events streamed, fewer than {restart.after}")
                elif restart.after and not restart.done.wait(150):
                    errors.append("the restarted server did not come up")
            with box[0].client() as c:  # a fresh client: the old one's connections died with the old server
                states = [c.get(f"/v1/sessions/{sid}").json()["state"] for sid in sids]
                logs = {sid: [json.loads(x) for x in c.get(f"/v1/sessions/{sid}/events.jsonl").text.splitlines()]
                        for sid in sids}
                final = {sid: [int(e["id"]) for e in evs] for sid, evs in logs.items()}
                finals = {sid: c.get(f"/v1/sessions/{sid}/result").json()["frames"] for sid in sids}
                reader_dup = reader_missing = 0
                for i, rd in enumerate(readers):
                    got, want = rd.get("ids", []), final[rd.get("sid", sids[0])]
                    reader_dup += len(got) - len(set(got))
                    reader_missing += len(set(want) - set(got))
                    if got != want:
                        errors.append(f"reader {i}: {len(got)} events, {len(want)} in the log")
            stop.set()
            sampler.join()
        finally:
            box[0].stop()
    lat, n_frames, dup = [], 0, 0
    for sid, evs in results.items():
        seen = set()
        for recv, ev in evs:
            if ev["type"] == "frame":
                n_frames += 1
                dup += ev["data"]["frame"] in seen
                seen.add(ev["data"]["frame"])
                sent = datetime.fromisoformat(ev["time"].replace("Z", "+00:00")).timestamp()
                if not (restart.t_kill and sent < restart.t_kill < recv):  # not one held up by the downtime
                    lat.append(recv - sent)
            elif ev["type"] == "solve.finished" and ev["data"]["state"] != "done":
                errors.append(f"{sid}: {ev['data']}")
    errors += [f"state {s}" for s in states if s != "done"]
    lat_ms = np.array(lat) * 1000
    out = {"sessions": args.sessions, "frames_per_session": args.frames - 1, "workers": workers,
           "levels": levels, "resolution": [w, h], "frames": n_frames, "duplicates": dup, "errors": errors,
           "wall_s": round(wall, 2), "frames_per_s": round(n_frames / wall, 2),
           "latency_ms_p50": round(float(np.percentile(lat_ms, 50)), 1) if lat else None,
           "latency_ms_p95": round(float(np.percentile(lat_ms, 95)), 1) if lat else None,
           "latency_ms_max": round(float(lat_ms.max()), 1) if lat else None,
           "readers": args.readers, "reader_connects": sum(r.get("connects", 0) for r in readers),
           "reader_duplicates": reader_dup, "reader_missing": reader_missing,
           "get_session_n": len(get_ms),
           "get_session_ms_p50": round(float(np.percentile(get_ms, 50)), 1) if get_ms else None,
           "get_session_ms_p99": round(float(np.percentile(get_ms, 99)), 1) if get_ms else None,
           "rss_idle_mb": round(idle_rss / 2**20), "rss_peak_mb": round(peak[0] / 2**20),
           "load_avg": os.getloadavg()[0]}
    ok_restart = True
    if restart.after:
        rep = restart_report(restart, reference, logs, finals, readers, results, get_failed[0])
        errors += rep.pop("restart_errors")
        out.update(rep)
        ok_restart = rep["frames_after_restart"] > 0 and rep["params_max_abs_diff"] == 0.0
    for k, v in out.items():
        print(f"{k:24s} {v}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    p99_ok = not get_ms or float(np.percentile(get_ms, 99)) < 200
    ok = not errors and n_frames == args.sessions * (args.frames - 1) and not dup and not reader_dup
    return 0 if ok and not reader_missing and p99_ok and ok_restart else 1


class RestartPlan:
    """When to kill the server (after `after` streamed frame events) and what the restart took."""

    def __init__(self, after: int) -> None:
        self.after = after
        self.frames = 0
        self.lock = threading.Lock()
        self.t_kill = 0.0  # epoch seconds of the SIGKILL (0: none)
        self.downtime_s = 0.0  # from the SIGKILL to the new server's /health 200
        self.leftovers = 0  # processes of the killed group still alive after the kill (should be 0)
        self.done = threading.Event()

    def count(self) -> bool:
        """Count one streamed frame event; True exactly once, at the `after`-th."""
        with self.lock:
            self.frames += 1
            return self.frames == self.after


def _follow(url: str, sid: str, drops: list[int], on_event, retry: bool) -> tuple[list, int, list[str]]:
    """Follow a session's SSE stream to its end: (events with their receive times, connects, errors).

    The connection is dropped on purpose after `drops[0]`, `drops[1]`, ... events, and again whenever it
    breaks (the server was killed), with `retry`; each time it reconnects with `Last-Event-ID` of the last event
    it got. Connection errors are retried for up to 120 s from the first failure of a run of them; without
    `retry` the first one ends the reader as an error.
    """
    got: list = []
    connects, failing_since = 0, None
    drops = list(drops)
    with httpx.Client(base_url=url, timeout=30) as client:
        while True:
            connects += 1
            limit = drops.pop(0) if drops else None
            headers = {"Last-Event-ID": str(got[-1][1]["id"])} if got else {}
            try:
                n, ended = 0, True
                for recv, ev in _sse_timed(client, sid, headers):
                    failing_since = None
                    got.append((recv, ev))
                    on_event(ev)
                    n += 1
                    if limit is not None and n >= limit:
                        ended = False
                        break
            except httpx.HTTPError as exc:
                if not retry:
                    return got, connects, [repr(exc)]
                failing_since = failing_since or time.monotonic()
                if time.monotonic() - failing_since > 120:
                    return got, connects, [f"gave up after 120 s: {exc!r}"]
                time.sleep(0.2)
                continue
            if ended:
                return got, connects, []


def restart_report(restart: RestartPlan, reference: dict, logs: dict[str, list[dict]], finals: dict[str, dict],
                   readers: list[dict], streams: dict[str, list], get_failed: int) -> dict:
    """The restart figures: what resumed, and every result and stream against the uninterrupted reference."""
    errs: list[str] = []
    want = reference["frames"]
    diff = 0.0

    def compare(a: dict[str, float], b: dict[str, float]) -> float:
        if set(a) != set(b):
            errs.append(f"param names differ: {sorted(set(a) ^ set(b))}")
            return float("inf")
        return max((abs(float(a[k]) - float(b[k])) for k in a), default=0.0)

    interrupted = resumed = after = 0
    for sid, evs in logs.items():
        interrupted += any(e["type"] == "solve.interrupted" for e in evs)
        fin = [e for e in evs if e["type"] == "solve.finished"]
        resumed += bool(fin) and datetime.fromisoformat(fin[-1]["time"].replace("Z", "+00:00")).timestamp() > \
            restart.t_kill
        after += sum(e["type"] == "frame" and datetime.fromisoformat(e["time"].replace("Z", "+00:00")).timestamp()
                     > restart.t_kill for e in evs)
        res = finals[sid]
        if set(res) != set(reference["result"]):
            errs.append(f"{sid}: result frames {sorted(res)} != reference {sorted(reference['result'])}")
        for f, p in res.items():
            if f in reference["result"]:
                diff = max(diff, compare(p, reference["result"][f]))
    event_missing = event_twice = 0
    for who, frames in [(sid, [(int(ev["data"]["frame"]), ev["data"]["params"]) for _, ev in evs
                               if ev["type"] == "frame"]) for sid, evs in streams.items()] + \
            [(f"reader {i}", rd.get("frames", [])) for i, rd in enumerate(readers)]:
        nums = [f for f, _ in frames]
        event_twice += len(nums) - len(set(nums))
        event_missing += len(set(want) - set(nums))
        if sorted(nums) != sorted(want):
            errs.append(f"{who}: frames {sorted(nums)} != reference {sorted(want)}")
        for f, p in frames:
            if f in want:
                diff = max(diff, compare(p, want[f]))
    return {"restart_after_frames": restart.after, "downtime_s": round(restart.downtime_s, 2),
            "killed_group_leftovers": restart.leftovers, "solves_interrupted": interrupted,
            "solves_finished_after_restart": resumed, "frames_after_restart": after,
            "streams_checked": len(streams) + len(readers), "frame_events_missing": event_missing,
            "frame_events_twice": event_twice, "params_max_abs_diff": diff, "gets_failed_while_down": get_failed,
            "restart_errors": errs + ([f"{restart.leftovers} process(es) of the killed group alive"]
                                      if restart.leftovers else [])}


def _sse_timed(client: httpx.Client, sid: str, headers: dict[str, str] | None = None):
    """(receive time, event) for each SSE event until the session is idle."""
    cur: dict = {}
    with client.stream("GET", f"/v1/sessions/{sid}/events", params={"until": "idle"}, headers=headers or {},
                       timeout=1800) as r:
        r.raise_for_status()  # e.g. a 503 from a server still starting: the caller retries
        for line in r.iter_lines():
            if not line:
                if "data" in cur:
                    yield time.time(), cur["data"]
                cur = {}
            elif not line.startswith(":"):
                k, _, v = line.partition(":")
                cur[k] = json.loads(v.strip()) if k == "data" else v.strip()


_ = read_sse  # the tests' parser is the reference for _sse_timed

if __name__ == "__main__":
    sys.exit(main())
