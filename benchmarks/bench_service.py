"""Service benchmark: N sessions solving at once on a real `primitex serve`; errors, memory, event latency.

Starts the server on a loopback port with a fresh data folder, makes one small synthetic shot, creates N
referenced sessions of it, starts all N solves at once and follows every session's SSE stream. Latency is
the time from a frame's solve in the worker (the event's `time`) to its arrival at the client. Memory is
the resident set of the server and its worker processes, sampled every 0.2 s.

Beside them, `--readers` more SSE readers (spread over the sessions) drop their connection after a random
number of events and reconnect with `Last-Event-ID`, at most `--reconnects` times each (seeded): each must end
with exactly its session's events, none missing or twice. A poller times `GET /v1/sessions/{sid}` while the
solves run (p50/p99; the target is p99 under 200 ms).

    .venv/bin/python benchmarks/bench_service.py [--sessions 8] [--frames 8] [--readers 20] [--reconnects 5]
        [--workers N] [--seed 0] [--json FILE]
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
from service_helpers import Server, make_session, read_sse  # noqa: E402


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
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    from primitex.synth.shot import make_shot

    w, h = (int(x) for x in args.resolution.split("x"))
    levels = [int(x) for x in args.levels.split(",")]
    with tempfile.TemporaryDirectory(prefix="bench_service_") as tmp:
        root = Path(tmp)
        shot = make_shot(root / "shot", n_frames=args.frames, resolution=(w, h), albedo_size=512, progress=False)
        extra = ["--allow-root", str(root / "shot")] + (["--workers", str(args.workers)] if args.workers else [])
        srv = Server(root / "data", *extra).start()
        try:
            peak = [0]
            stop = threading.Event()

            def sample() -> None:
                while not stop.is_set():
                    peak[0] = max(peak[0], rss_tree(srv.proc.pid))
                    time.sleep(0.2)

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            with srv.client() as c:
                workers = c.get("/health").json()["workers"]
                sids = [make_session(c, shot, f"bench{i}") for i in range(args.sessions)]
                idle_rss = rss_tree(srv.proc.pid)
                results: dict[str, list] = {}
                errors: list[str] = []

                def watch(sid: str) -> None:
                    with srv.client() as wc:
                        got = []
                        try:
                            for ev in _sse_timed(wc, sid):
                                got.append(ev)
                        except Exception as exc:  # noqa: BLE001
                            errors.append(f"{sid}: {exc}")
                        results[sid] = got

                rng = np.random.default_rng(args.seed)
                plans = [(sids[i % len(sids)], [int(x) for x in rng.integers(1, 12, size=args.reconnects)])
                         for i in range(args.readers)]
                readers: list[dict] = [{} for _ in plans]
                get_ms: list[float] = []
                solving = threading.Event()

                def reconnecting(i: int, sid: str, drops: list[int]) -> None:
                    ids: list[int] = []
                    connects = 0
                    with srv.client() as rc:
                        while True:
                            connects += 1
                            limit = drops.pop(0) if drops else None
                            headers = {"Last-Event-ID": str(ids[-1])} if ids else {}
                            try:
                                n, ended = 0, True
                                for _, ev in _sse_timed(rc, sid, headers):
                                    ids.append(int(ev["id"]))
                                    n += 1
                                    if limit is not None and n >= limit:
                                        ended = False
                                        break
                            except Exception as exc:  # noqa: BLE001
                                errors.append(f"reader {i} ({sid}): {exc}")
                                break
                            if ended:
                                break
                    readers[i] = {"sid": sid, "ids": ids, "connects": connects}

                def poll() -> None:
                    with srv.client() as pc_:
                        k = 0
                        while solving.is_set():
                            sid = sids[k % len(sids)]
                            k += 1
                            t = time.perf_counter()
                            r = pc_.get(f"/v1/sessions/{sid}")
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
                states = [c.get(f"/v1/sessions/{sid}").json()["state"] for sid in sids]
                final = {sid: [int(json.loads(x)["id"])
                               for x in c.get(f"/v1/sessions/{sid}/events.jsonl").text.splitlines()] for sid in sids}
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
            srv.stop()
    lat, n_frames, dup = [], 0, 0
    for sid, evs in results.items():
        seen = set()
        for recv, ev in evs:
            if ev["type"] == "frame":
                n_frames += 1
                dup += ev["data"]["frame"] in seen
                seen.add(ev["data"]["frame"])
                sent = datetime.fromisoformat(ev["time"].replace("Z", "+00:00")).timestamp()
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
    for k, v in out.items():
        print(f"{k:20s} {v}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    p99_ok = not get_ms or float(np.percentile(get_ms, 99)) < 200
    ok = not errors and n_frames == args.sessions * (args.frames - 1) and not dup and not reader_dup
    return 0 if ok and not reader_missing and p99_ok else 1


def _sse_timed(client: httpx.Client, sid: str, headers: dict[str, str] | None = None):
    """(receive time, event) for each SSE event until the session is idle."""
    cur: dict = {}
    with client.stream("GET", f"/v1/sessions/{sid}/events", params={"until": "idle"}, headers=headers or {},
                       timeout=1800) as r:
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
