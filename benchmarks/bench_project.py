#!/usr/bin/env python3
"""Primitex texture build time: deform + shadow map + UV pass + readback, per texture size and plate format.

One build is ``Projector.update(theta)`` (deform the rig on the CPU, upload the vertices) followed by
``Projector.render(size)`` (shadow map at plate resolution, UV pass at size^2, readback of the float32 RGBA
texture into the projector's preallocated buffer). The solver's texel-list path, ``Projector.sample()`` on a
65,536-texel subset (with plate gradients) after the same ``update``, is timed beside it. Each figure is
the median of ``--repeats`` builds after ``--warmup`` builds, with the deformation changing every build.

The rig is the ICT face (../shared/assets/ict-face/ict_face.glb); without it the procedural head stands in,
and the output says so. The plate is a 1280x720 pyrender render of the rig with a skin albedo.

    .venv/bin/python benchmarks/bench_project.py [--json out.json] [--sizes 256,512,1024,2048]
        [--formats f32,srgb8] [--repeats 15] [--warmup 3] [--runs 1] [--rig RIG]

Set PRIMITEX_EGL_DEVICE=N to run on GPU N (see README.md).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402

from primitex.egl_device import egl_device_setting  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ICT = ROOT.parent / "shared" / "assets" / "ict-face" / "ict_face.glb"
TARGETS_MS = {2048: 80.0, 256: 8.0}  # the foundation issue's targets on the 2-core development machine
SAMPLE_TEXELS = 65536


def load_subject(rig_path: str | None) -> tuple[Any, str]:
    """The rig to benchmark and a line saying which it is."""
    from primitex.rig import load_rig

    if rig_path:
        return load_rig(rig_path), f"rig {rig_path}"
    if ICT.is_file():
        return load_rig(ICT), f"ICT face rig ({ICT.name})"
    from primitex.synth import make_head

    return make_head(), f"procedural head (FALLBACK: {ICT} is missing, so not the ICT rig the targets are for)"


def frame_camera(rig: Any, resolution: tuple[int, int], focal_mm: float = 40.0, frac: float = 0.65) -> Any:
    """A camera a little off-axis whose view of the face (front half of the mesh) is `frac` of the frame height."""
    from primitex.camera import Camera, look_at

    w, h = resolution
    v = rig.deform(rig.defaults())
    lo, hi = v.min(0), v.max(0)
    v = v[v[:, 2] >= lo[2] + 0.5 * (hi[2] - lo[2])]
    lo, hi = v.min(0), v.max(0)
    fx = focal_mm / 36.0 * w
    target = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] - 0.35 * (hi[2] - lo[2])])
    yaw, pitch = np.radians(8.0), np.radians(4.0)
    direction = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
    dist = fx * (hi[1] - lo[1]) / (frac * h)
    for _ in range(4):
        cam = Camera(w, h, fx, fx, w / 2.0, h / 2.0, look_at(target + dist * direction, target))
        px, _ = cam.project(v)
        dist *= (px[:, 1].max() - px[:, 1].min()) / (frac * h)
    return Camera(w, h, fx, fx, w / 2.0, h / 2.0, look_at(target + dist * direction, target))


def make_plate(rig: Any, cam: Any) -> np.ndarray:
    """A lit 1280x720 plate of the rig at rest, skin albedo through its UVs, light sensor noise."""
    from primitex.synth import PlateRenderer, skin_albedo

    r = PlateRenderer(rig, skin_albedo(1024, seed=7), cam.resolution)
    try:
        plate = r.render(rig.defaults(), cam, noise=0.003, rng=np.random.default_rng(0))
    finally:
        r.close()
    return np.asarray(plate, dtype=np.float32)


def poses(rig: Any, n: int, seed: int = 0) -> list[np.ndarray]:
    """`n` deformations: every expression control at a random 0-30% of its range, rigid ones at +-10%."""
    rng = np.random.default_rng(seed)
    lo, hi = rig.lower, rig.upper
    out = []
    for _ in range(n):
        theta = rig.defaults() + rng.uniform(0.0, 0.3, rig.n_params) * (hi - lo)
        rigid = rig.is_rigid()
        theta[rigid] = rig.defaults()[rigid] + rng.uniform(-0.1, 0.1, int(rigid.sum())) * (hi - lo)[rigid]
        out.append(np.clip(theta, lo, hi))
    return out


def timed(fn: Callable[[int], Any], repeats: int, warmup: int, cpu: list[float] | None = None) -> list[float]:
    """Wall-clock seconds of fn(i) for `repeats` calls after `warmup` untimed ones.

    With `cpu`, the process's CPU seconds (all threads: llvmpipe's rasteriser threads included) of each call
    are appended to it: unlike wall time, they hardly grow when other processes compete for the cores.
    """
    for i in range(warmup):
        fn(i)
    out = []
    for i in range(repeats):
        c = time.process_time()
        t = time.perf_counter()
        fn(warmup + i)
        out.append(time.perf_counter() - t)
        if cpu is not None:
            cpu.append(time.process_time() - c)
    return out


def summary(ts: list[float]) -> dict[str, float]:
    """Median, 10th and 90th percentile, in milliseconds."""
    a = np.asarray(ts) * 1e3
    return {"median_ms": float(statistics.median(a)), "p10_ms": float(np.percentile(a, 10)),
            "p90_ms": float(np.percentile(a, 90))}


def bench_size(proj: Any, size: int, thetas: list[np.ndarray], repeats: int, warmup: int) -> dict[str, Any]:
    """Timings of one texture size on a projector whose plate and camera are set."""
    rig, ctx = proj.rig, proj.ctx

    def pose(i: int) -> np.ndarray:
        return thetas[i % len(thetas)]

    def build(i: int) -> None:
        proj.update(pose(i))
        proj.render(size)

    cpu: list[float] = []
    full = timed(build, repeats, warmup, cpu)

    # the same work split into its parts, each closed by ctx.finish() (so the parts add up to about a build)
    parts: list[tuple[float, float, float]] = []

    def split(i: int) -> None:
        t0 = time.perf_counter()
        proj.update(pose(i))
        ctx.finish()
        t1 = time.perf_counter()
        proj._bind_mesh()
        proj._shadow_pass()
        ctx.finish()
        t2 = time.perf_counter()
        proj.render(size)  # the shadow map is current: UV pass + readback only
        parts.append((t1 - t0, t2 - t1, time.perf_counter() - t2))

    t_deform = timed(lambda i: rig.deform(pose(i)), repeats, 1)
    timed(split, repeats, warmup)
    t_update, t_shadow, t_uv = (list(c) for c in zip(*parts[-repeats:], strict=True))

    all_index, _, _ = proj.raster(size)
    n = min(SAMPLE_TEXELS, len(all_index))
    subset = np.sort(np.random.default_rng(size).choice(all_index, n, replace=False))
    texels = proj.texel_set(size, subset)

    def sample(i: int) -> None:
        proj.update(pose(i))
        proj.sample(texels, gradient=True)

    t_sample = timed(sample, repeats, warmup)
    texels.release()
    valid = float((proj.render(size)[:, :, 3] > 0.5).mean())
    return {"size": size, "build": summary(full), "build_cpu": summary(cpu), "deform": summary(t_deform),
            "update": summary(t_update), "shadow_pass": summary(t_shadow), "uv_pass_and_readback": summary(t_uv),
            "sample": {**summary(t_sample), "texels": n},
            "covered_texels": int(len(all_index)), "valid_fraction": valid, "target_ms": TARGETS_MS.get(size)}


def bench(rig: Any, plate: np.ndarray, cam: Any, sizes: list[int], formats: list[str], repeats: int,
          warmup: int) -> list[dict[str, Any]]:
    """All timings: one row per (plate format, texture size)."""
    from primitex.gl.context import get_context
    from primitex.gl.projector import Projector, ProjectorSettings

    ctx = get_context()
    thetas = poses(rig, 8)
    rows: list[dict[str, Any]] = []
    for fmt in formats:
        proj = Projector(rig, ctx, ProjectorSettings(plate_format=fmt))
        upload = summary(timed(lambda i, p=proj: p.set_plate(plate, cam), max(3, repeats // 3), 1))
        for size in sizes:
            row = {"plate_format": fmt, **bench_size(proj, size, thetas, repeats, warmup), "set_plate": upload}
            rows.append(row)
            print(f"  {fmt:6s} {size:5d}^2  build {row['build']['median_ms']:8.2f} ms", file=sys.stderr)
        proj.release()
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    """The results as a Markdown table (medians in ms)."""
    head = ("| plate | size | build (ms) | p10-p90 | CPU (ms) | deform | update | shadow pass | UV pass+readback | "
            f"sample {SAMPLE_TEXELS // 1024}k texels | target | met |")
    lines = [head, "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"]
    for r in rows:
        tgt = r["target_ms"]
        met = "" if tgt is None else ("yes" if r["build"]["median_ms"] <= tgt else "**no**")
        tgt_s = "" if tgt is None else f"{tgt:.0f}"
        lines.append(
            f"| {r['plate_format']} | {r['size']}² | {r['build']['median_ms']:.1f} | "
            f"{r['build']['p10_ms']:.1f}-{r['build']['p90_ms']:.1f} | {r['build_cpu']['median_ms']:.0f} | "
            f"{r['deform']['median_ms']:.2f} | "
            f"{r['update']['median_ms']:.1f} | {r['shadow_pass']['median_ms']:.1f} | "
            f"{r['uv_pass_and_readback']['median_ms']:.1f} | "
            f"{r['sample']['median_ms']:.1f} ({r['sample']['texels']}) | {tgt_s} | {met} |")
    return "\n".join(lines)


def _loadavg() -> float:
    """The 1-minute load average (NaN where the OS has none)."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="256,512,1024,2048", help="texture sizes (powers of two, 64..4096)")
    ap.add_argument("--formats", default="f32,srgb8", help="plate formats: f32, f16, srgb8")
    ap.add_argument("--repeats", type=int, default=15, help="timed builds per figure (median reported)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed builds first")
    ap.add_argument("--runs", type=int, default=1,
                    help="repeat the whole measurement; each row reports the run with the lowest median build "
                         "(on a shared machine, the run least disturbed by other processes)")
    ap.add_argument("--rig", default=None, help="a rig file instead of the ICT face")
    ap.add_argument("--resolution", default="1280x720", help="plate size WxH")
    ap.add_argument("--json", type=Path, default=None, help="write the results here as JSON")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    formats = [f for f in args.formats.split(",") if f]
    w, h = (int(v) for v in args.resolution.lower().split("x"))

    from primitex.gl.context import get_context, renderer_name

    rig, subject = load_subject(args.rig)
    cam = frame_camera(rig, (w, h))
    plate = make_plate(rig, cam)
    ctx = get_context()
    info = {
        "date": _dt.date.today().isoformat(), "renderer": renderer_name(ctx),
        "gl_version": str(ctx.info.get("GL_VERSION", "")), "cpu_count": os.cpu_count(),
        "machine": platform.machine(), "python": platform.python_version(),
        "egl_device": egl_device_setting() or "default",
        "subject": subject, "vertices": int(len(rig.vertices)), "triangles": int(len(rig.faces)),
        "controls": int(rig.n_params), "plate": [w, h], "repeats": args.repeats, "warmup": args.warmup,
        "load_average_before": _loadavg(),
    }
    print(f"GL renderer: {info['renderer']} ({info['gl_version']}), {info['cpu_count']} CPUs", file=sys.stderr)
    print(f"subject: {subject}: {info['vertices']} vertices, {info['triangles']} triangles, "
          f"{info['controls']} controls; plate {w}x{h}", file=sys.stderr)
    runs = [bench(rig, plate, cam, sizes, formats, args.repeats, args.warmup) for _ in range(max(1, args.runs))]
    rows = []
    for i in range(len(runs[0])):
        candidates = [run[i] for run in runs]
        best = dict(min(candidates, key=lambda r: r["build"]["median_ms"]))
        best["build_median_ms_per_run"] = [r["build"]["median_ms"] for r in candidates]
        rows.append(best)
    info["runs"] = len(runs)
    info["load_average_after"] = _loadavg()

    print(f"\nPrimitex texture build, {subject}, plate {w}x{h}, GL renderer: {info['renderer']}, "
          f"{info['cpu_count']} CPUs; median of {args.repeats} after {args.warmup} warm-up builds (ms)"
          + (f", best of {len(runs)} runs" if len(runs) > 1 else "") + "\n")
    print(table(rows))
    print(f"\nload average (1 min) before {info['load_average_before']:.2f}, after {info['load_average_after']:.2f} "
          f"(other processes on the machine slow llvmpipe down)")
    for size, tgt in sorted(TARGETS_MS.items()):
        for fmt in formats:
            got = [r for r in rows if r["size"] == size and r["plate_format"] == fmt]
            if got:
                ms = got[0]["build"]["median_ms"]
                print(f"target {size}^2 <= {tgt:.0f} ms ({fmt}): {ms:.1f} ms: {'met' if ms <= tgt else 'NOT met'}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"info": info, "results": rows}, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
