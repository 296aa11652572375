"""Tracking benchmark: accuracy and speed of `primitex track`'s engine on synthetic shots with ground truth.

Shots (issue 3): 24 frames at 1280x720, 12 controls moving, the camera file off by 3% in focal length,
5 mm and 0.5 degrees, lighting drifting by 20%, sensor noise; the procedural head, and the ICT face when
../shared is present. Every variant runs on the same shot in one process, side by side:

    python benchmarks/bench_track.py [--frames 24] [--fd-frames 4] [--rig head|ict|both] [--json out.json]

Seconds per frame leave out the one-off set-up of each level (texel sets, rig columns), made before the clock
starts. Reports control RMSE (blendshape controls), vertex error in pixels through the TRUE camera (mean, p95), the
error on the plate (the solved mesh through the tracker's camera against the truth), seconds per frame; and
the analytic vs finite-difference Jacobian on the first `--fd-frames` frames. "key set through the camera"
tracks from the key an artist would set through the tracker's camera (`key_camera.json`: the head lined up
with the plate), instead of the true pose, which no camera-consistent key gives when the camera is off.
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

from primitex.plates import PlateSequence
from primitex.solve.evaluate import accuracy
from primitex.solve.settings import SolveSettings
from primitex.solve.track import ShotTracker
from primitex.synth.shot import Shot, make_shot

ICT = Path(__file__).resolve().parents[1].parent / "shared" / "assets" / "ict-face" / "ict_face.glb"


def run_variant(shot: Shot, settings: SolveSettings, frames: list[int], true_camera: bool = False,
                camera_key: bool = False) -> dict[str, Any]:
    """Track `frames` of the shot from its first frame's key; accuracy against the truth and timing.

    `camera_key`: the key an artist sets through the tracker's camera (`key_camera.json`) instead of the
    true pose; the plate error is then the measure (the solved head sits elsewhere in the world).
    """
    cams = shot.camera_true if true_camera else shot.camera
    tracker = ShotTracker(shot.rig, cams, PlateSequence(shot.plate_pattern, frames), settings)
    key = shot.key_camera if camera_key and shot.key_camera is not None else shot.truth[frames[0]]
    tracker._show(frames[0], key)
    for size in settings.levels:  # each level's texel set and rig columns, made once per shot: not per frame
        tracker._level(size)
    t0 = time.perf_counter()
    result = tracker.track(frames, {frames[0]: key})
    elapsed = time.perf_counter() - t0
    acc = accuracy(shot.rig, result.frames, shot.truth, shot.camera_true, skip={frames[0]}, camera_tracked=cams)
    evals = [sum(s.get("iterations", {}).values()) for f, s in result.stats.items() if f != frames[0]]
    return {"s_per_frame": elapsed / (len(frames) - 1), "control_rmse": acc["control_rmse"],
            "vertex_px_mean": acc["vertex_error_px_mean"], "vertex_px_p95": acc["vertex_error_px_p95"],
            "plate_px_mean": acc["plate_error_px_mean"], "plate_px_p95": acc["plate_error_px_p95"],
            "evaluations_per_frame": sum(evals) / max(len(evals), 1), "rigid_rmse": acc.get("rigid_rmse", {}),
            "worst_controls": sorted(acc["per_control_rmse"].items(), key=lambda kv: -kv[1])[:3]}


def bench_rig(name: str, rig_arg: Any, args: argparse.Namespace, root: Path) -> dict[str, Any]:
    t0 = time.perf_counter()
    shot = make_shot(root / name, rig=rig_arg, n_frames=args.frames, resolution=(1280, 720), n_moving=12,
                     focal_error=0.03, position_error_m=0.005, rotation_error_deg=0.5, light_drift=0.2,
                     noise_sigma=0.01, seed=args.seed)
    print(f"[{name}] shot of {len(shot.frames)} frames made in {time.perf_counter() - t0:.1f} s; "
          f"{shot.rig.n_params} controls, moving: {', '.join(shot.moving)}", flush=True)
    base = SolveSettings()
    frames = shot.frames
    fd_frames = frames[: args.fd_frames + 1]
    variants: list[tuple[str, SolveSettings, list[int], bool, bool]] = [
        ("default", base, frames, False, False),
        ("default, key set through the camera", base, frames, False, True),
        ("default, true camera", base, frames, True, False),
        ("robust weights off, key set through the camera", replace(base, robust_c=0.0), frames, False, True),
        ("paper metric (no filter, no anchor, no shrinkage)",
         replace(base, plate_filter="none", anchor_weight=0.0, hidden_cost=0.0), frames, False, False),
        (f"analytic J, first {args.fd_frames} frames", base, fd_frames, False, False),
        (f"finite-difference J, first {args.fd_frames} frames", replace(base, jacobian="fd"), fd_frames, False,
         False),
    ]
    if args.only:
        variants = [v for v in variants if any(o in v[0] for o in args.only)]
    out = {}
    for label, settings, fr, truecam, camkey in variants:
        r = run_variant(shot, settings, fr, truecam, camkey)
        out[label] = r
        print(f"[{name}] {label:55s} rmse {r['control_rmse']:.4f}  vertex mean {r['vertex_px_mean']:.3f} px  "
              f"p95 {r['vertex_px_p95']:.3f} px  on the plate {r['plate_px_mean']:.3f} px  "
              f"{r['s_per_frame']:.2f} s/frame  "
              f"({r['evaluations_per_frame']:.0f} evaluations/frame)", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--fd-frames", type=int, default=4)
    ap.add_argument("--rig", choices=["head", "ict", "both"], default="both")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", help="run only variants whose label contains one of these words")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--keep", type=Path, help="write the shots here instead of a temporary folder")
    args = ap.parse_args(argv)
    from primitex.gl.context import renderer_name

    print(f"GL renderer: {renderer_name()}", flush=True)
    results: dict[str, Any] = {"renderer": renderer_name(), "frames": args.frames}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        if args.rig in ("head", "both"):
            results["procedural head"] = bench_rig("head", None, args, root)
        if args.rig in ("ict", "both"):
            if ICT.exists():
                results["ICT face"] = bench_rig("ict", ICT, args, root)
            else:
                print(f"ICT face not found at {ICT}: skipped", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
