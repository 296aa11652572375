"""Natural-shot benchmark: the tracker on shots that move as real ones do (tracking issue 13).

Every case is a synthetic shot made with `primitex.synth` and its truth:

- the head turning at 0, 0.5, 1.5 and 3 degrees a frame in yaw, with pitch, roll and a few mm of translation;
- two lighting set-ups: a key light fixed in the world ("world-key"), and a side light plus a light that
  travels around the face ("side-moving");
- 12 animated expression controls and the jaw opening to 0.8, on the full rig: the ICT face (53 targets
  plus 6 head controls, 59 in all) when ../shared has it, else the procedural head (20 controls);
- the camera file off by 3% in focal length, 5 mm and 0.5 degrees, keys at the first and last frame posed
  through it (true expressions, head lined up with the plate through the wrong camera), 8-bit sRGB plates
  with noise sigma 0.005; several seeds per case.

Scores, for every case and seed (none is left out):
- control RMSE over all expression controls (their own units, 0..1);
- the error on the plate (solved mesh through the tracker's camera against the true mesh through the true
  camera, mean over vertices and frames), the floor (the same for the truth re-posed through the tracker's
  camera, frame by frame: what no head pose can undo of the focal error), and the excess over it;
- the largest value a control whose truth is 0 reaches (weak controls drifting);
- seconds a frame (the shot's set-up excluded).

    python benchmarks/bench_natural.py [--speeds 0 0.5 1.5 3] [--lightings world-key side-moving]
        [--seeds 0 1 2] [--frames 24] [--rig auto|head|ict] [--animate CONTROL ...] [--bursts CONTROL ...]
        [--variant NAME=KEY:VALUE,...] [--json out.json]

`--variant` adds settings to compare side by side on the same shots, e.g. `--variant old=plate_filter:log-highpass`.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from report import print_table, write_rows
from rigs import pick_rig

from primitex.gl.context import renderer_name
from primitex.plates import PlateSequence
from primitex.solve.evaluate import accuracy
from primitex.solve.settings import SolveSettings
from primitex.solve.track import ShotTracker
from primitex.synth.shot import Shot, key_through_camera, load_shot, make_shot


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    """'name=key:value,key:value' into a name and SolveSettings overrides (values typed as the defaults); the
    key `processes` (1 or 2) is not a setting: how many processes solve a between-keys segment (both runs in one,
    or the backward run in a second; default: as the tracker decides)."""
    name, _, body = text.partition("=")
    types = {f.name: type(getattr(SolveSettings(), f.name)) for f in fields(SolveSettings)}
    out: dict[str, Any] = {}
    for item in filter(None, body.split(",")):
        key, _, value = item.partition(":")
        if key == "processes":
            if value not in ("1", "2"):
                raise SystemExit(f"--variant {text!r}: processes is 1 or 2")
            out[key] = int(value)
            continue
        if key not in types:
            raise SystemExit(f"--variant {text!r}: no setting {key!r}")
        kind = types[key]
        if key == "pose_first":  # true, false or "first"
            out[key] = {"true": True, "1": True, "false": False, "0": False}.get(value.lower(), value)
        elif kind is bool:
            out[key] = value.lower() in ("1", "true", "yes")
        elif kind is tuple or (kind is int and "/" in value):  # e.g. max_texels per level: 12288/24576/...
            out[key] = tuple(int(v) for v in value.split("/"))
        else:
            out[key] = kind(value)
    return name, out


def plate_floor(shot: Shot, frames: list[int]) -> float:
    """Mean plate error of the truth re-posed through the tracker's camera, frame by frame (the floor)."""
    posed = {f: key_through_camera(shot.rig, shot.truth[f], shot.camera, shot.camera_true, f) for f in frames}
    acc = accuracy(shot.rig, posed, shot.truth, shot.camera_true, camera_tracked=shot.camera)
    return float(acc["plate_error_px_mean"])


def track_case(shot: Shot, settings: SolveSettings, keys: dict[int, np.ndarray], true_camera: bool = False,
               processes: int | None = None) -> dict[str, Any]:
    """Track the whole shot from its keys with `settings`; scores against the truth (`true_camera`: through
    the camera the plates were rendered with, a diagnosis of the tracker without the calibration error)."""
    frames = shot.frames
    cams = shot.camera_true if true_camera else shot.camera
    tracker = ShotTracker(shot.rig, cams, PlateSequence(shot.plate_pattern, frames), settings)
    if processes is not None:
        tracker.use_backward_process = processes == 2
    first = min(keys)
    tracker._show(first, keys[first])
    for size in tracker.levels_for(first, keys[first]):  # each level's texel set, made once per shot: not timed
        tracker._level(size)
    t_keys = time.perf_counter()
    key_checks = tracker.prepare_keys(keys)  # the key check, once per shot (track() reuses it): timed apart
    t_keys = time.perf_counter() - t_keys
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        result = tracker.track(frames, keys)
        # this process's CPU time and the backward runs' second process's (solve/backward_process.py)
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0 + tracker.backward_cpu_s()
    finally:
        tracker.release()
    solved = [f for f in frames if f not in keys]
    acc = accuracy(shot.rig, result.frames, shot.truth, shot.camera_true, skip=set(keys), camera_tracked=cams)
    blend = np.flatnonzero(~shot.rig.is_rigid())
    zero = [j for j in blend if all(abs(shot.truth[f][j]) < 1e-9 for f in frames)]
    worst_zero, worst_name = 0.0, ""
    for j in zero:
        v = max(abs(result.frames[f][j]) for f in solved)
        if v > worst_zero:
            worst_zero, worst_name = float(v), shot.rig.param_names[j]
    per_frame = acc["vertex_error_px_per_frame"]
    evals = [sum(s.get("iterations", {}).values()) for f, s in result.stats.items() if f in solved]
    return {"control_rmse": acc["control_rmse"], "plate_px": acc["plate_error_px_mean"],
            "plate_p95": acc["plate_error_px_p95"], "zero_max": worst_zero, "zero_max_control": worst_name,
            "s_per_frame": elapsed / max(len(solved), 1), "evaluations_per_frame": float(np.mean(evals)),
            # the processes' CPU time a frame (all threads: BLAS, llvmpipe; the backward runs' process too): less
            # disturbed by other work than wall time on a shared machine
            "cpu_s_per_frame": cpu / max(len(solved), 1), "key_check_s": t_keys,
            "keys": {str(f): k for f, k in key_checks.items()},
            "worst_frame_true_cam_px": max(per_frame.values()),
            "worst_controls": sorted(acc["per_control_rmse"].items(), key=lambda kv: -kv[1])[:3]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--speeds", type=float, nargs="+", default=[0.0, 0.5, 1.5, 3.0])
    ap.add_argument("--lightings", nargs="+", default=["world-key", "side-moving"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--resolution", default="1280x720")
    ap.add_argument("--rig", choices=("auto", "head", "ict"), default="auto")
    ap.add_argument("--one-key", action="store_true", help="key the first frame only (default: first and last)")
    ap.add_argument("--animate", nargs="+", default=[], metavar="CONTROL",
                    help="expression controls that animate besides the 12 drawn ones, e.g. both of an opposing pair "
                         "(eyeLookIn_R eyeLookOut_R), which a performance rarely drives together")
    ap.add_argument("--bursts", nargs="+", default=[], metavar="CONTROL",
                    help="expression controls at rest at both ends of the shot (so in the keys) that rise once in "
                         "between: a blink, a passing smile")
    ap.add_argument("--true-camera", action="store_true",
                    help="diagnosis: track through the true camera from the true keys (the floor is then 0)")
    ap.add_argument("--variant", action="append", default=[], help="name=setting:value,... (repeatable)")
    ap.add_argument("--no-default", action="store_true", help="run only the --variant settings")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--keep", type=Path, help="keep the shots in this folder (default: a temporary one)")
    args = ap.parse_args()
    picked = pick_rig(args.rig)
    if picked is None:
        return 2
    rig_arg, rig_name = picked
    w, h = (int(v) for v in args.resolution.split("x"))
    variants = [] if args.no_default else [("default", {})]
    variants += [parse_variant(v) for v in args.variant]
    print(f"renderer: {renderer_name()}; rig: {rig_name}; {args.frames} frames at {w}x{h}; "
          f"keys: {'first' if args.one_key else 'first and last'}"
          f"{'; TRUE camera and keys (diagnosis)' if args.true_camera else ''}", flush=True)
    rows: list[dict[str, Any]] = []
    root_ctx = tempfile.TemporaryDirectory() if args.keep is None else None
    root = Path(root_ctx.name) if root_ctx else args.keep
    try:
        for lighting in args.lightings:
            for speed in args.speeds:
                for seed in args.seeds:
                    t0 = time.perf_counter()
                    extra = ("_" + "+".join(args.animate)) if args.animate else ""
                    extra += ("_bursts_" + "+".join(args.bursts)) if args.bursts else ""
                    folder = root / f"{rig_name}_{lighting}_{speed:g}_{seed}_{args.frames}_{w}x{h}{extra}"
                    if args.keep is not None and (folder / "shot.json").exists():
                        shot = load_shot(folder)  # kept from an earlier run with the same case
                    else:
                        shot = make_shot(folder, rig=rig_arg,
                                         n_frames=args.frames, resolution=(w, h), n_moving=12,
                                         head_speed_deg=speed, lighting=lighting, light_drift=0.0,
                                         noise_sigma=0.005, plate_bits=8, jaw_open=0.8, focal_error=0.03,
                                         position_error_m=0.005, rotation_error_deg=0.5, seed=seed,
                                         animate=args.animate, bursts=args.bursts)
                    ends = [shot.frames[0]] if args.one_key else [shot.frames[0], shot.frames[-1]]
                    if args.true_camera:
                        keys, floor = {f: shot.truth[f] for f in ends}, 0.0
                    else:
                        keys = {f: key_through_camera(shot.rig, shot.truth[f], shot.camera, shot.camera_true, f)
                                for f in ends}
                        floor = plate_floor(shot, [f for f in shot.frames if f not in keys])
                    made = time.perf_counter() - t0
                    for name, over in variants:
                        over = dict(over)
                        processes = over.pop("processes", None)
                        r = track_case(shot, replace(SolveSettings(), **over), keys, args.true_camera, processes)
                        r.update(variant=name, lighting=lighting, speed=speed, seed=seed, floor_px=floor,
                                 excess_px=r["plate_px"] - floor, n_params=shot.rig.n_params, rig=rig_name)
                        rows.append(r)
                        print(f"{lighting:11s} {speed:4.1f} deg/f seed {seed} {name:14s} RMSE {r['control_rmse']:.4f} "
                              f"plate {r['plate_px']:.3f} px (floor {floor:.3f}, excess {r['excess_px']:+.3f}) "
                              f"zero-truth max {r['zero_max']:.3f} {r['zero_max_control']:14s} "
                              f"{r['s_per_frame']:.2f} s/f, cpu {r['cpu_s_per_frame']:.2f} s/f "
                              f"(shot {made:.0f} s); worst: "
                              + ", ".join(f"{n} {v:.3f}" for n, v in r["worst_controls"]), flush=True)
    finally:
        if root_ctx:
            root_ctx.cleanup()
    print_table([("lighting", lambda r: r["lighting"]), ("deg/frame", lambda r: f"{r['speed']:g}"),
                 ("seed", lambda r: str(r["seed"])), ("variant", lambda r: r["variant"]),
                 ("control RMSE", lambda r: f"{r['control_rmse']:.4f}"), ("plate px", lambda r: f"{r['plate_px']:.3f}"),
                 ("floor", lambda r: f"{r['floor_px']:.3f}"), ("excess", lambda r: f"{r['excess_px']:+.3f}"),
                 ("zero-truth max", lambda r: f"{r['zero_max']:.3f} ({r['zero_max_control']})"),
                 ("s/frame", lambda r: f"{r['s_per_frame']:.2f}"),
                 ("cpu s/frame", lambda r: f"{r['cpu_s_per_frame']:.2f}")], rows)
    write_rows(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
