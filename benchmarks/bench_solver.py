"""Solver benchmark (issue 4): the gpu, cpu and scipy solver paths side by side in one process.

For rigs of 12, 25 and 50 controls (the procedural head: 6 rigid controls plus 6, 19 or 44 targets) on a
synthetic 1280x720 shot with a camera 3% off, it measures

* seconds per LM step (one evaluation of cost + normal equations) at each level 256..2048, split into
  the texel pass (texels.comp) and the reduction (GPU Gram pass, or readback + numpy);
* for the gpu path, seconds per step of the LM loop queued on the GPU (gl/lm.py: deform, shadow pass,
  texels, gram, gram_sum, lm.comp, no read-back), and each of those passes waited for on its own;
* seconds per frame and accuracy (control RMSE, mean error on the plate in pixels: the solved mesh through
  the tracker's camera against the truth) of tracking the shot with default settings from the key an artist
  sets through that camera (`key_camera.json`). The once-per-shot set-up of the levels is timed apart.
  With --host-split, a second run of each path wraps every moderngl call with a timer: what is left of the
  wall time is the host's own work (Python, numpy) per frame, which no GPU speeds up.

Paths: scipy, cpu, gpu (LM's steps on the GPU), gpu-host (the gpu path's sums with LM's steps on the host).

    python benchmarks/bench_solver.py [--controls 12 25 50] [--paths scipy cpu gpu] [--frames 6]
                                      [--track-paths ...] [--steps 5] [--repeats 1] [--host-split]
                                      [--json out.json]

Every path runs on the same shot in the same process; the first variant of a run pays the warm-up, so a
throwaway warm-up solve comes first.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from primitex.gl.context import renderer_name
from primitex.plates import PlateSequence
from primitex.solve.evaluate import accuracy
from primitex.solve.level import LevelSolver, SolveSettings
from primitex.solve.track import ShotTracker
from primitex.synth.head import make_head
from primitex.synth.shot import Shot, make_shot

LEVELS = (256, 512, 1024, 2048)
PATHS = ("scipy", "cpu", "gpu", "gpu-host")


MAX_TEXELS: list[int] = []  # --max-texels: a smaller texel budget (to isolate the host side)


def settings_for(path: str, **kw: Any) -> SolveSettings:
    """Default settings on one of PATHS (with --max-texels' budget, if given)."""
    if MAX_TEXELS:
        kw.setdefault("max_texels", MAX_TEXELS[0])
    if path not in PATHS:
        raise SystemExit(f"unknown path {path!r} (use {', '.join(PATHS)})")
    if path == "gpu-host":
        return SolveSettings(solver="gpu", gpu_lm=False, **kw)
    return SolveSettings(solver=path, **kw)


def step_times(shot: Shot, path: str, steps: int) -> dict[str, dict[str, float]]:
    """Mean seconds per LM step at each level, and the share of the texel pass, for one solver path; for the
    gpu path also the step of the LM loop queued on the GPU and its passes' times."""
    settings = settings_for(path)
    tracker = ShotTracker(shot.rig, shot.camera, PlateSequence(shot.plate_pattern, shot.frames), settings)
    f0, f1 = shot.frames[:2]
    tracker._show(f0, shot.truth[f0])
    refs = tracker.references(shot.truth[f0])
    tracker._show(f1, shot.truth[f0])
    cols = np.arange(shot.rig.n_params)
    rng = np.random.default_rng(0)
    out: dict[str, dict[str, float]] = {}
    for size in LEVELS:
        data = tracker._level(size)
        solver = LevelSolver(shot.rig, tracker.projector, data, [refs[size], replace(refs[size], weight=0.5)],
                             settings, shot.truth[f0])
        thetas = [shot.truth[f0] + 0.01 * rng.normal(size=shot.rig.n_params) for _ in range(steps + 1)]
        solver.normal_equations(thetas[0], cols)  # sigmas, uploads, caches
        t0 = time.perf_counter()
        for th in thetas[1:]:
            solver.normal_equations(th, cols)
        per_step = (time.perf_counter() - t0) / steps
        # the texel pass alone (same work the step includes), with the samples left on the GPU
        tracker.projector.ctx.finish()
        t0 = time.perf_counter()
        for th in thetas[1:]:
            tracker.projector.update(th)
            tracker.projector.sample(data.texels, gradient=True, read=False)
        tracker.projector.ctx.finish()
        texel_pass = (time.perf_counter() - t0) / steps
        out[str(size)] = {"step_s": per_step, "texel_pass_s": texel_pass, "reduce_s": max(per_step - texel_pass, 0),
                          "texels": data.n}
        if path == "gpu":
            out[str(size)].update(gpu_loop_times(shot, tracker, data, refs[size], thetas[0], steps))
    tracker.projector.release()
    return out


def gpu_loop_times(shot: Shot, tracker: ShotTracker, data: Any, ref: Any, theta: np.ndarray, steps: int
                   ) -> dict[str, Any]:
    """One level solve with exactly `steps` LM steps on the GPU (ftol = xtol = 0), queued as in tracking, less
    its first (host) evaluation; then again with every pass waited for, per pass."""
    refs = [ref, replace(ref, weight=0.5)]
    settings = settings_for("gpu", max_nfev=steps, ftol=0.0, xtol=0.0)
    cols = np.arange(shot.rig.n_params)
    ctx = tracker.projector.ctx

    def timed(fn: Any) -> float:
        ctx.finish()
        t0 = time.perf_counter()
        fn()
        ctx.finish()
        return time.perf_counter() - t0

    # untimed: the process's first-use checks of the reduction and of lm.comp (one host solve besides)
    LevelSolver(shot.rig, tracker.projector, data, refs, settings, theta).solve(theta, cols)
    first = LevelSolver(shot.rig, tracker.projector, data, refs, settings, theta)
    first_s = timed(lambda: first.normal_equations(theta, cols))
    solver = LevelSolver(shot.rig, tracker.projector, data, refs, settings, theta)
    solve_s = timed(lambda: solver.solve(theta, cols))
    passes: dict[str, float] = {}
    solver = LevelSolver(shot.rig, tracker.projector, data, refs, settings, theta)
    solver.pass_timings = passes
    solver.solve(theta, cols)
    return {"loop_step_s": max(solve_s - first_s, 0.0) / steps,
            "loop_pass_s": {k: v / steps for k, v in passes.items()}}


def shadow_pass_times(shot: Shot, repeats: int = 20) -> dict[str, float]:
    """Seconds per shadow pass of the shot's mesh at plate resolution, through the graphics pipeline and by
    compute shaders (ProjectorSettings.shadow_pass), each waited for."""
    from primitex.gl.projector import Projector, ProjectorSettings

    out = {}
    cam = shot.camera.camera(shot.frames[0])
    for mode in ("raster", "compute"):
        pr = Projector(shot.rig, settings=ProjectorSettings(shadow_pass=mode))
        pr.set_camera(cam)
        pr.update_on_gpu(shot.truth[shot.frames[0]])
        pr.shadow_texture()  # programs built, buffers made
        pr.ctx.finish()
        t0 = time.perf_counter()
        for _ in range(repeats):
            pr._dirty_shadow = True
            pr.shadow_texture()
        pr.ctx.finish()
        out[mode] = (time.perf_counter() - t0) / repeats
        pr.release()
    return out


class GlCallTimer:
    """Adds up the seconds spent inside moderngl's object methods (every public one wrapped while active)."""

    CLASSES = ("Buffer", "ComputeShader", "VertexArray", "Framebuffer", "Texture", "Context", "Renderbuffer")

    def __init__(self) -> None:
        self.seconds = 0.0
        self._saved: list[tuple[type, str, Any]] = []

    def __enter__(self) -> GlCallTimer:
        import moderngl

        for cname in self.CLASSES:
            cls = getattr(moderngl, cname)
            for name, attr in list(vars(cls).items()):
                if name.startswith("_") or not callable(attr) or isinstance(attr, (type, property)):
                    continue
                self._saved.append((cls, name, attr))
                setattr(cls, name, self._wrap(attr))
        return self

    def _wrap(self, fn: Any) -> Any:
        def timed(*a: Any, **k: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.seconds += time.perf_counter() - t0

        return timed

    def __exit__(self, *exc: object) -> None:
        for cls, name, attr in self._saved:
            setattr(cls, name, attr)
        self._saved.clear()


def track(shot: Shot, path: str, frames: list[int], host_split: bool = False) -> dict[str, Any]:
    """Track `frames` with default settings on one solver path, from the key set through the tracker's camera.

    Each level's texel set and rig columns are made once per shot, before the clock starts (timed apart as
    `setup_s`): per frame is what a shot of any length costs per frame.
    """
    settings = settings_for(path)
    tracker = ShotTracker(shot.rig, shot.camera, PlateSequence(shot.plate_pattern, frames), settings)
    key = shot.key_camera if shot.key_camera is not None else shot.truth[frames[0]]
    t0 = time.perf_counter()
    tracker._show(frames[0], key)
    for size in settings.levels:
        tracker._level(size)
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = tracker.track(frames, {frames[0]: key})
    elapsed = time.perf_counter() - t0
    host: dict[str, float] = {}
    if host_split:  # again, every GL call timed: the rest is the host's own work
        for f in frames:
            tracker._plate(f)  # decoded already: the split is of the solve, not of reading plates
        with GlCallTimer() as gl:
            t0 = time.perf_counter()
            tracker.track(frames, {frames[0]: key})
            wall = time.perf_counter() - t0
        n = len(frames) - 1
        host = {"host_s_per_frame": (wall - gl.seconds) / n, "in_gl_calls_s_per_frame": gl.seconds / n}
    tracker.projector.release()
    acc = accuracy(shot.rig, res.frames, shot.truth, shot.camera_true, skip={frames[0]}, camera_tracked=shot.camera)
    evals = [sum(s.get("iterations", {}).values()) for f, s in res.stats.items() if f != frames[0]]
    return {"s_per_frame": elapsed / (len(frames) - 1), "setup_s": setup, "control_rmse": acc["control_rmse"],
            "plate_px_mean": acc["plate_error_px_mean"], "evaluations_per_frame": float(np.mean(evals)), **host}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controls", type=int, nargs="+", default=[12, 25, 50])
    ap.add_argument("--paths", nargs="*", default=["scipy", "cpu", "gpu"],
                    help="paths timed per LM step (none: tracking only)")
    ap.add_argument("--track-paths", nargs="*", help="paths that track the shot (default: --paths; none: no tracking)")
    ap.add_argument("--frames", type=int, default=6, help="frames tracked per path (the first is the key)")
    ap.add_argument("--steps", type=int, default=5, help="LM steps timed per level")
    ap.add_argument("--repeats", type=int, default=1, help="tracking runs per path (the median is reported)")
    ap.add_argument("--host-split", action="store_true",
                    help="also split each tracking run's time into the host's own work and time inside GL calls")
    ap.add_argument("--max-texels", type=int, help="texels per level instead of the default (e.g. 512: the GL work "
                    "shrinks, so --host-split shows the host side with less noise)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.max_texels:
        MAX_TEXELS[:] = [args.max_texels]
    results: dict[str, Any] = {"renderer": renderer_name(), "levels": list(LEVELS)}
    print(f"GL renderer: {results['renderer']}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.controls:
            if n < 7:
                raise SystemExit("--controls: at least 7 (6 rigid controls and a target)")
            t0 = time.perf_counter()
            shot = make_shot(Path(tmp) / f"c{n}", rig=make_head(n - 6), n_frames=max(args.frames, 2),
                             resolution=(1280, 720), n_moving=12, seed=args.seed)
            print(f"[{n} controls] shot made in {time.perf_counter() - t0:.1f} s", flush=True)
            track(shot, "cpu", shot.frames[:2])  # warm-up: GL programs, caches
            row: dict[str, Any] = {"step": {}, "track": {}}
            for path in args.paths:
                settings_for(path)  # names the path
                st = step_times(shot, path, args.steps)
                row["step"][path] = st
                cells = "  ".join(f"{s}: {v['step_s'] * 1e3:7.1f} ms ({v['texel_pass_s'] * 1e3:5.1f} texels)"
                                  for s, v in st.items())
                print(f"[{n} controls] {path:5s} per LM step  {cells}", flush=True)
                if path == "gpu":
                    row["shadow_pass_s"] = sh = shadow_pass_times(shot)
                    print(f"[{n} controls] shadow pass at {shot.camera.camera(shot.frames[0]).resolution}: raster "
                          f"{sh['raster'] * 1e3:.2f} ms, compute {sh['compute'] * 1e3:.2f} ms", flush=True)
                    cells = "  ".join(f"{s}: {v['loop_step_s'] * 1e3:7.2f} ms (" + " ".join(
                        f"{k} {t * 1e3:.2f}" for k, t in v["loop_pass_s"].items()) + ")" for s, v in st.items())
                    print(f"[{n} controls] gpu   per step of the loop on the GPU  {cells}", flush=True)
            for path in args.paths if args.track_paths is None else args.track_paths:
                runs = [track(shot, path, shot.frames[: args.frames], args.host_split and r == 0)
                        for r in range(args.repeats)]
                times = sorted(r["s_per_frame"] for r in runs)
                tr = dict(runs[0], s_per_frame=float(np.median(times)), s_per_frame_runs=times)
                row["track"][path] = tr
                if args.repeats > 1:
                    print(f"[{n} controls] {path:5s} track runs: " + ", ".join(f"{t:.3f}" for t in times)
                          + " s/frame (median below)", flush=True)
                print(f"[{n} controls] {path:5s} track {tr['s_per_frame']:.3f} s/frame  "
                      f"rmse {tr['control_rmse']:.4f}  on the plate {tr['plate_px_mean']:.3f} px  "
                      f"{tr['evaluations_per_frame']:.1f} evaluations/frame  (set-up once per shot "
                      f"{tr['setup_s']:.2f} s)", flush=True)
                if "host_s_per_frame" in tr:
                    print(f"[{n} controls] {path:5s} host's own work {tr['host_s_per_frame'] * 1e3:.1f} ms/frame, "
                          f"inside GL calls {tr['in_gl_calls_s_per_frame'] * 1e3:.1f} ms/frame", flush=True)
            results[str(n)] = row
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
