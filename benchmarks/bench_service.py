"""Service benchmark: N sessions solving at once on a real `primitex serve`; errors, memory, event latency.

Starts the server on a loopback port with a fresh data folder, makes one small synthetic shot, creates N
referenced sessions of it, starts all N solves at once and follows every session's SSE stream. Latency is
the time from a frame's solve in the worker (the event's `time`) to its arrival at the client. Memory is
the resident set of the server and its worker processes, sampled every 0.2 s.

    .venv/bin/python benchmarks/bench_service.py [--sessions 8] [--frames 8] [--workers N] [--json FILE]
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

                threads = [threading.Thread(target=watch, args=(sid,)) for sid in sids]
                t0 = time.perf_counter()
                for sid in sids:
                    r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": levels})
                    if r.status_code != 202:
                        errors.append(f"{sid}: solve {r.status_code} {r.text}")
                for t in threads:
                    t.start()
                for t in threads:
                    t.join(1800)
                wall = time.perf_counter() - t0
                states = [c.get(f"/v1/sessions/{sid}").json()["state"] for sid in sids]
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
           "rss_idle_mb": round(idle_rss / 2**20), "rss_peak_mb": round(peak[0] / 2**20),
           "load_avg": os.getloadavg()[0]}
    for k, v in out.items():
        print(f"{k:20s} {v}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0 if not errors and n_frames == args.sessions * (args.frames - 1) and not dup else 1


def _sse_timed(client: httpx.Client, sid: str):
    """(receive time, event) for each SSE event until the session is idle."""
    cur: dict = {}
    with client.stream("GET", f"/v1/sessions/{sid}/events", params={"until": "idle"}, timeout=1800) as r:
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
