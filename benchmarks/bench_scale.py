"""Scale-out benchmark: one shot of 4 segments on 1 and on 2 Ray actors, and the cost of the Ray hop.

    python benchmarks/bench_scale.py [--address ADDR] [--num-cpus 2] [--json out.json]

A synthetic shot (the procedural head) keyed at three frames splits into 4 segments of equal work (before the
first key, two between keys, which are solved both ways, and after the last). It is solved

- in this process by one warm SegmentWorker, segment after segment (no backend: the reference time);
- on 1 and on 2 Ray actors (`RayBackend`), cold (the actors' first shot: rig, plates, levels; GL is up
  already) and warm (the same shot again), all four segments submitted at once: speed-up = warm time on 1 / on 2 actors;
- and the hop: a segment with nothing left to solve (every frame known), submitted 40 times to a warm actor,
  measures what Ray adds per segment (submit, dispatch, the streamed reply, on_done); the delay from a frame
  being solved in the actor to its on_frame in the driver is the per-frame streaming cost. The same for the
  local process pool, for comparison.

Without --address a local Ray instance with --num-cpus CPUs (no GPU) is started; with one, the actors go to
that cluster (GPUs there are used one per actor).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from primitex.api.backends import make_backend
from primitex.api.backends.base import SegmentTask
from primitex.solve.jobs import SegmentWorker, ShotSpec
from primitex.solve.segments import split_shot


def _loadavg() -> float:
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return float("nan")


class _Waiter:
    """Callbacks that record frames (with their arrival time) and wait for every task to end."""

    def __init__(self, ids: list[str]) -> None:
        self.ids = set(ids)
        self.done: dict[str, str | None] = {}
        self.frames: list[tuple[str, int, float, float]] = []  # task, frame, solved_at, arrived
        self.cv = threading.Condition()

    def on_frame(self, tid: str, frame: int, params: dict, stats: dict) -> None:
        now = time.time()
        with self.cv:
            self.frames.append((tid, frame, float(stats.get("_solved_at", now)), now))

    def on_done(self, tid: str, err: str | None) -> None:
        with self.cv:
            self.done[tid] = err
            self.cv.notify_all()

    def wait(self, timeout: float = 900) -> None:
        with self.cv:
            if not self.cv.wait_for(lambda: self.ids <= set(self.done), timeout=timeout):
                raise TimeoutError(f"tasks still running after {timeout} s: {sorted(self.ids - set(self.done))}")
        bad = {t: e for t, e in self.done.items() if e}
        if bad:
            raise RuntimeError(f"tasks failed: {bad}")


def run_tasks(backend: Any, tasks: list[SegmentTask]) -> tuple[float, _Waiter]:
    """Submit every task at once; wall seconds until the last one ends."""
    w = _Waiter([t.id for t in tasks])
    t0 = time.perf_counter()
    for t in tasks:
        backend.submit(t, w.on_frame, w.on_done)
    w.wait()
    return time.perf_counter() - t0, w


def make_tasks(shot: Any, spec: ShotSpec, key_frames: list[int], tag: str) -> list[SegmentTask]:
    """The shot's segment tasks, ids tagged so that runs never share one."""
    names = shot.rig.param_names
    keys = {k: dict(zip(names, map(float, shot.truth[k]), strict=True)) for k in key_frames}
    return [SegmentTask(f"{tag}:{s.index}", spec.to_dict(), s.to_dict(), {str(k): keys[k] for k in s.keys}, {})
            for s in split_shot(shot.frames, key_frames)]


def hop(backend: Any, shot: Any, spec: ShotSpec, key_frames: list[int], tag: str, n: int) -> dict[str, float]:
    """Milliseconds per empty segment (every frame known) on a warm worker, one at a time: the backend's hop."""
    (after,) = make_tasks(shot, spec, key_frames, f"{tag}-warm")[-1:]
    run_tasks(backend, [after])  # warm (spec loaded)
    names = shot.rig.param_names
    known = {str(f): dict(zip(names, map(float, shot.truth[f]), strict=True)) for f in after.segment["frames"]}
    times = []
    for i in range(n):
        t = SegmentTask(f"{tag}-hop:{i}", after.spec, after.segment, after.keys, known)
        dt, _ = run_tasks(backend, [t])
        times.append(dt * 1e3)
    times.sort()
    return {"median_ms": statistics.median(times), "p90_ms": times[int(0.9 * (len(times) - 1))],
            "min_ms": times[0]}


def frame_latency(w: _Waiter) -> dict[str, float]:
    """Milliseconds from a frame solved in the worker to its on_frame here."""
    lat = sorted((arrived - solved) * 1e3 for _, _, solved, arrived in w.frames)
    return {"median_ms": statistics.median(lat), "p90_ms": lat[int(0.9 * (len(lat) - 1))], "frames": len(lat)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--address", default=None, help="a Ray cluster to use (default: start a local one)")
    ap.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray instance (default 2)")
    ap.add_argument("--segment-frames", type=int, default=4,
                    help="frames of the first and last segment; the two between keys get half as many (each is "
                         "solved both ways): 4 segments of equal work (default 4)")
    ap.add_argument("--resolution", default="640x360")
    ap.add_argument("--levels", default="128,256")
    ap.add_argument("--repeats", type=int, default=2, help="warm runs per actor count; the fastest is kept")
    ap.add_argument("--hops", type=int, default=40, help="empty segments timed for the hop (default 40)")
    ap.add_argument("--no-local", action="store_true", help="skip the local process pool's hop")
    ap.add_argument("--lp-threads", type=int, default=None,
                    help="LP_NUM_THREADS for llvmpipe, here and in every worker (default: llvmpipe's, all cores)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.lp_threads is not None:  # before any GL context; Ray's local workers and the pool inherit it
        os.environ["LP_NUM_THREADS"] = str(args.lp_threads)

    import ray

    from primitex.gl.context import renderer_name
    from primitex.synth.shot import make_shot

    n = args.segment_frames
    half = max(1, n // 2)
    w, h = (int(x) for x in args.resolution.lower().split("x"))
    levels = tuple(int(x) for x in args.levels.split(","))
    n_frames = n + 1 + half + 1 + half + 1 + n
    first = 1001
    key_frames = [first + n, first + n + 1 + half, first + n + 2 + 2 * half]
    root = Path(tempfile.mkdtemp(prefix="bench_scale_"))
    t0 = time.perf_counter()
    shot = make_shot(root / "shot", n_frames=n_frames, resolution=(w, h), albedo_size=512, seed=2)
    spec = ShotSpec(str(shot.rig_path), str(shot.camera_path), shot.plate_pattern, tuple(shot.frames),
                    settings=(("levels", levels),))
    segs = split_shot(shot.frames, key_frames)
    assert len(segs) == 4, segs
    print(f"shot: {n_frames} frames at {w}x{h}, keys {key_frames}, segments "
          f"{[(s.kind, len(s.frames)) for s in segs]}, levels {levels} (made in {time.perf_counter() - t0:.1f} s)",
          flush=True)
    info: dict[str, Any] = {
        "date": _dt.date.today().isoformat(), "renderer": renderer_name(), "cpu_count": os.cpu_count(),
        "python": sys.version.split()[0], "ray": ray.__version__, "load_average_before": _loadavg(),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "shot": {"frames": n_frames, "resolution": [w, h], "levels": list(levels), "key_frames": key_frames,
                 "segments": [[s.kind, len(s.frames)] for s in segs]},
    }

    # in process, one warm worker, segment after segment
    worker = SegmentWorker()
    tasks = make_tasks(shot, spec, key_frames, "inproc")
    worker.solve(tasks[0].spec, tasks[0].segment, tasks[0].keys)  # warm
    t0 = time.perf_counter()
    for t in tasks:
        worker.solve(t.spec, t.segment, t.keys)
    info["in_process_s"] = time.perf_counter() - t0
    worker.close()
    print(f"in process, one warm worker: {info['in_process_s']:.2f} s", flush=True)

    if args.address is None:
        from primitex.api.backends.ray import init_local_ray

        init_local_ray(num_cpus=args.num_cpus, num_gpus=0, include_dashboard=False, log_to_driver=False,
                       configure_logging=False)
    else:
        ray.init(address=args.address, log_to_driver=False)
    runs: dict[str, Any] = {}
    try:
        for actors in (1, 2):
            backend = make_backend("ray", actors)
            try:
                actor_info = backend.info()
                cold, _ = run_tasks(backend, make_tasks(shot, spec, key_frames, f"a{actors}-cold"))
                warm = []
                for r in range(args.repeats):
                    dt, waiter = run_tasks(backend, make_tasks(shot, spec, key_frames, f"a{actors}-warm{r}"))
                    warm.append(dt)
                runs[str(actors)] = {"cold_s": cold, "warm_s": min(warm), "warm_runs_s": warm,
                                     "frame_latency": frame_latency(waiter),
                                     "renderers": sorted({i["renderer"] for i in actor_info})}
                if actors == 1:
                    runs["hop"] = hop(backend, shot, spec, key_frames, "ray", args.hops)
            finally:
                backend.close()
            print(f"{actors} Ray actor(s): cold {cold:.2f} s, warm {min(warm):.2f} s", flush=True)
    finally:
        ray.shutdown()
    info["ray"] = {"version": ray.__version__, **runs}
    info["speedup_2_over_1"] = runs["1"]["warm_s"] / runs["2"]["warm_s"]
    if not args.no_local:
        local = make_backend("local", 1)
        try:
            dt, waiter = run_tasks(local, make_tasks(shot, spec, key_frames, "local-warm"))
            dt, waiter = run_tasks(local, make_tasks(shot, spec, key_frames, "local-warm2"))
            info["local_1_worker"] = {"warm_s": dt, "frame_latency": frame_latency(waiter),
                                      "hop": hop(local, shot, spec, key_frames, "local", args.hops)}
        finally:
            local.close()
    info["load_average_after"] = _loadavg()

    r1, r2, hp = runs["1"], runs["2"], runs["hop"]
    print(f"\nScale-out, {n_frames} frames in 4 segments at {w}x{h}, levels {levels}, GL renderer {info['renderer']},"
          f" {info['cpu_count']} CPUs, Ray {ray.__version__}, LP_NUM_THREADS={info['lp_num_threads'] or 'unset'}")
    print("| run | cold (s) | warm (s) | frame latency median/p90 (ms) |")
    print("|---|---|---|---|")
    print(f"| in process, 1 SegmentWorker, segments in turn | | {info['in_process_s']:.2f} | |")
    for k, r in (("1 Ray actor", r1), ("2 Ray actors", r2)):
        lat = r["frame_latency"]
        print(f"| {k} | {r['cold_s']:.2f} | {r['warm_s']:.2f} | {lat['median_ms']:.1f} / {lat['p90_ms']:.1f} |")
    if "local_1_worker" in info:
        lo = info["local_1_worker"]
        print(f"| local pool, 1 worker | | {lo['warm_s']:.2f} | {lo['frame_latency']['median_ms']:.1f} / "
              f"{lo['frame_latency']['p90_ms']:.1f} |")
    print(f"\nspeed-up, 2 actors over 1 (warm): {info['speedup_2_over_1']:.2f}x")
    print(f"Ray hop per segment (empty segment, warm actor): median {hp['median_ms']:.1f} ms, "
          f"p90 {hp['p90_ms']:.1f} ms")
    if "local_1_worker" in info:
        lh = info["local_1_worker"]["hop"]
        print(f"local pool hop per segment: median {lh['median_ms']:.1f} ms, p90 {lh['p90_ms']:.1f} ms")
    print(f"load average {info['load_average_before']:.2f} before, {info['load_average_after']:.2f} after")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(info, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
