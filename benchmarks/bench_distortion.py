"""Lens distortion benchmark: the same shot through a pinhole lens and through a barrel lens (k1 = -0.2).

For every seed two shots of the procedural head are made that differ only in the lens (make_shot's random
draws do not depend on it): plates rendered through OpenCV's Brown-Conrady model with k1 = 0 and with
k1 = -0.2 (synth/lens.py: a pinhole render twice as fine, warped with scipy's map_coordinates; k1 = 0 takes
the same path with an identity lens, so both plates are filtered alike). Both camera files carry the shot's
lens, so the tracker sees the distortion as a studio's calibrated camera gives it; the tracker's camera is
off as in bench_track.py (3% focal length, 5 mm, 0.5 degrees). Each shot is tracked twice with the default
settings: through the true camera from the true key (the lens handling alone, no calibration error on top),
and through the tracker's camera from the key set through it (key_camera.json, what a studio gets; the
plate error is its measure). Accuracy is measured through the true (distorted) camera: control RMSE, vertex
error and the error on the plate, per seed and on average. The target (issue 16): the distorted shot's
accuracy within 10% of the undistorted one's.

    python benchmarks/bench_distortion.py [--seeds 0 1 2] [--frames 8] [--resolution 1280 720] [--k1 -0.2]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_track import run_variant

from primitex.solve.settings import SolveSettings
from primitex.synth.shot import make_shot

FIGURES = ("control_rmse", "plate_px_mean", "plate_px_p95", "vertex_px_mean")
# (label, track through the true camera, key set through the tracker's camera)
VARIANTS = (("true camera", True, False), ("key set through the camera", False, True))


def bench_seed(seed: int, args: argparse.Namespace, root: Path) -> dict[str, dict[str, Any]]:
    """Both lenses' shots of one seed, tracked; the figures of each."""
    out = {}
    # the same shot (seed) through either lens; k1 = 0 is rendered as the distorted one is (supersampled, warped
    # through an identity lens), so the plates differ in the lens alone
    for label, lens in (("k1 = 0", {"model": "opencv", "k1": 0.0}),
                        (f"k1 = {args.k1:g}", {"model": "opencv", "k1": args.k1})):
        t0 = time.perf_counter()
        shot = make_shot(root / f"seed{seed}-k1={lens['k1']:g}", n_frames=args.frames,
                         resolution=tuple(args.resolution), n_moving=12, focal_error=0.03, position_error_m=0.005,
                         rotation_error_deg=0.5, light_drift=0.2, noise_sigma=0.01, seed=seed, distortion=lens)
        made = time.perf_counter() - t0
        for variant, true_camera, camera_key in VARIANTS:
            r = run_variant(shot, SolveSettings(), shot.frames, true_camera=true_camera, camera_key=camera_key)
            r["shot_s"] = made
            out[f"{label}, {variant}"] = r
            print(f"seed {seed}  {label:10s} {variant:28s} rmse {r['control_rmse']:.4f}  on the plate "
                  f"{r['plate_px_mean']:.3f} px (p95 {r['plate_px_p95']:.3f})  vertex {r['vertex_px_mean']:.3f} px  "
                  f"{r['s_per_frame']:.2f} s/frame  (shot made in {made:.0f} s)", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--resolution", type=int, nargs=2, default=[1280, 720], metavar=("W", "H"))
    ap.add_argument("--k1", type=float, default=-0.2)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--keep", type=Path, help="write the shots here instead of a temporary folder")
    args = ap.parse_args(argv)
    from primitex.gl.context import renderer_name

    print(f"GL renderer: {renderer_name()}", flush=True)
    results: dict[str, Any] = {"renderer": renderer_name(), "frames": args.frames, "resolution": args.resolution,
                               "k1": args.k1, "seeds": {}}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        for seed in args.seeds:
            results["seeds"][seed] = bench_seed(seed, args, root)
    labels = list(next(iter(results["seeds"].values())))
    mean = {lab: {k: float(np.mean([s[lab][k] for s in results["seeds"].values()])) for k in FIGURES}
            for lab in labels}
    results["mean"] = mean
    print("mean over seeds (ratio: distorted / undistorted):")
    for variant, _, _ in VARIANTS:
        base, lens = (lab for lab in labels if lab.endswith(variant))
        for k in FIGURES:
            print(f"  {variant:28s} {k:15s} k1 = 0 {mean[base][k]:.4f}   k1 = {args.k1:g} {mean[lens][k]:.4f}   "
                  f"ratio {mean[lens][k] / mean[base][k]:.3f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
