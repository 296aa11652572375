"""Several views benchmark (issue 17): one natural shot seen by two cameras 40 degrees apart against one camera.

Every seed is a natural shot made with `primitex.synth` (as bench_natural.py makes them: the head turning,
a key light fixed in the world, 12 animated expression controls and the jaw opening to 0.8, the depth-weak
controls below animated too, 8-bit sRGB plates with noise 0.005, the camera files off by 3% in focal
length, 5 mm and 0.5 degrees), rendered from the main camera and from a second one turned 40 degrees about
the head. The camera files are off together, as a calibrated rig's are (--view-calibration independent:
each on its own). The keys (first and last frame) are posed through the main camera (with two views:
lined up best through both). Each seed is tracked from the main view alone and from both views, and scored
against the truth:

- RMSE of the controls one view sees weakly in depth (jawForward, mouthPucker, mouthFunnel, cheekPuff_L/R,
  or those of them the rig has);
- head_tz: RMSE of the head's depth translation (mm);
- RMSE of the other expression controls;
- seconds a frame (the shot's set-up and the key checks excluded; the key checks' seconds apart);
- on each case's line, every depth-weak control's RMSE and the pucker/funnel split's: the RMSE of
  (mouthPucker error - mouthFunnel error) / sqrt(2), the direction in which the two trade off.

`--side-alone` tracks the second view alone too (through its own camera file, keys posed through it), and
`--flat` renders the plates unlit (no shading to model): together they tell what each view sees of a control
from what its shading costs it.

    python benchmarks/bench_views.py [--seeds 0 1] [--frames 8] [--yaw 40] [--rig auto|head|ict]
        [--speed 1.5] [--resolution 1280x720] [--true-camera] [--view-calibration rig|independent]
        [--focal-error 0.03] [--position-error-mm 5] [--rotation-error-deg 0.5] [--side-alone] [--flat]
        [--variant name=setting:value,...] [--variant-both name=setting:value,...] [--json out.json]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from bench_natural import parse_variant
from report import print_table, write_rows
from rigs import pick_rig

from primitex.gl.context import renderer_name
from primitex.plates import PlateSequence
from primitex.solve.evaluate import accuracy
from primitex.solve.settings import SolveSettings
from primitex.solve.track import ShotTracker
from primitex.solve.views import View
from primitex.synth.shot import Shot, key_through_camera, key_through_cameras, make_shot

DEPTH_WEAK = ("jawForward", "mouthPucker", "mouthFunnel", "cheekPuff_L", "cheekPuff_R", "cheekPuff")
DEPTH = "translate_z (mm)"


def weak_of(rig: Any) -> list[str]:
    """The depth-weak controls the rig (a path, or None for the procedural head) has: the shots animate them."""
    from primitex.rig import load_rig
    from primitex.synth.head import make_head

    names = load_rig(rig).param_names if rig is not None else make_head().param_names
    return [n for n in DEPTH_WEAK if n in names]


def views_of(shot: Shot, which: Sequence[int], true_camera: bool) -> list[View]:
    """The shot's views by index (0 the main one, 1 the second...), through the tracker's cameras or the true ones."""
    every = [("main", shot.camera, shot.camera_true, shot.plate_pattern)] + [
        (v.name, v.camera, v.camera_true, v.plate_pattern) for v in shot.views.values()]
    return [View(name, true if true_camera else cam, PlateSequence(pattern, shot.frames))
            for name, cam, true, pattern in (every[i] for i in which)]


def track_case(shot: Shot, views: list[View], keys: dict[int, np.ndarray], settings: SolveSettings
               ) -> dict[str, Any]:
    """Track the shot from its keys through `views`; the scores against the truth."""
    tracker = ShotTracker.from_views(shot.rig, views, settings)
    try:
        t_keys = time.perf_counter()
        tracker.prepare_keys(keys)  # every view's key check, once per shot: timed apart from the frames
        t0 = time.perf_counter()
        result = tracker.track(shot.frames, keys)
        key_px = [max((c["misalignment_px"] or 0.0) for c in t.key_checks.values())
                  for t in [tracker, *tracker.other_views]]
        warnings = list(tracker.key_warnings)
    finally:
        tracker.release()
    elapsed = time.perf_counter() - t0
    key_check_s = t0 - t_keys
    solved = [f for f in shot.frames if f not in keys]
    acc = accuracy(shot.rig, result.frames, shot.truth, shot.camera_true, skip=set(keys))
    names = shot.rig.param_names
    blend = [names[j] for j in np.flatnonzero(~shot.rig.is_rigid())]
    weak = [n for n in DEPTH_WEAK if n in names]
    other = [n for n in blend if n not in weak]

    def rmse(ctrls: list[str]) -> float:
        idx = [names.index(n) for n in ctrls]
        err = np.array([result.frames[f][idx] - shot.truth[f][idx] for f in solved])
        return float(np.sqrt(np.mean(err**2))) if err.size else float("nan")

    split = float("nan")
    if "mouthPucker" in names and "mouthFunnel" in names and solved:
        ip, jf = names.index("mouthPucker"), names.index("mouthFunnel")
        d = np.array([(result.frames[f][ip] - shot.truth[f][ip]) - (result.frames[f][jf] - shot.truth[f][jf])
                      for f in solved]) / np.sqrt(2.0)
        split = float(np.sqrt(np.mean(d**2)))

    return {"weak_rmse": rmse(weak), "head_tz_mm": float(acc["rigid_rmse"].get(DEPTH, float("nan"))),
            "other_rmse": rmse(other), "control_rmse": float(acc["control_rmse"]),
            "s_per_frame": elapsed / max(len(solved), 1), "key_check_s": key_check_s, "key_px": key_px,
            "key_warnings": warnings, "weak_controls": weak,
            "weak_moving": [n for n in weak if n in shot.moving], "weak_each": {n: rmse([n]) for n in weak},
            "pucker_funnel_split_rmse": split}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--yaw", type=float, default=40.0, help="the second camera's turn about the head (degrees)")
    ap.add_argument("--speed", type=float, default=1.5, help="the head's turn, degrees a frame")
    ap.add_argument("--resolution", default="1280x720")
    ap.add_argument("--rig", choices=("auto", "head", "ict"), default="auto")
    ap.add_argument("--true-camera", action="store_true", help="track through the true cameras and keys")
    ap.add_argument("--view-calibration", choices=("rig", "independent"), default="rig",
                    help="the camera files off together as a calibrated rig's (default) or each on its own")
    ap.add_argument("--focal-error", type=float, default=0.03, help="the camera files' focal error (0.03: 3%%)")
    ap.add_argument("--position-error-mm", type=float, default=5.0)
    ap.add_argument("--rotation-error-deg", type=float, default=0.5)
    ap.add_argument("--side-alone", action="store_true", help="track the second view alone too")
    ap.add_argument("--flat", action="store_true", help="unlit plates: no shading to model")
    ap.add_argument("--variant", action="append", default=[],
                    help="name=setting:value,... : the two-view case again with these settings (repeatable)")
    ap.add_argument("--variant-both", action="append", default=[],
                    help="name=setting:value,... : the one-view and two-view cases again with these settings (a "
                         "change that is not about views, measured in both; repeatable)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    picked = pick_rig(args.rig)
    if picked is None:
        return 2
    rig_arg, rig_name = picked
    w, h = (int(v) for v in args.resolution.split("x"))
    cal = "TRUE cameras and keys" if args.true_camera else (
        f"camera files off ({args.view_calibration}: {100 * args.focal_error:g}%, {args.position_error_mm:g} mm, "
        f"{args.rotation_error_deg:g} deg)")
    print(f"renderer: {renderer_name()}; rig: {rig_name}; {args.frames} frames at {w}x{h}; second view at "
          f"{args.yaw:g} deg; {cal}", flush=True)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            shot = make_shot(Path(tmp) / f"seed{seed}", rig=rig_arg, n_frames=args.frames, resolution=(w, h),
                             n_moving=12, head_speed_deg=args.speed, lighting="world-key", light_drift=0.0,
                             noise_sigma=0.005, plate_bits=8, jaw_open=0.8, focal_error=args.focal_error,
                             position_error_m=args.position_error_mm / 1000.0,
                             rotation_error_deg=args.rotation_error_deg, seed=seed,
                             views=[("main", 0.0), ("side", args.yaw)], animate=weak_of(rig_arg),
                             view_calibration=args.view_calibration, flat=args.flat)
            ends = [shot.frames[0], shot.frames[-1]]
            side = shot.views["side"]
            pairs = [(shot.camera, shot.camera_true), (side.camera, side.camera_true)]
            # (the views tracked, by index: 0 main, 1 the second; the variant's name; its settings)
            main, both = (0,), (0, 1)
            variants = [(main, "default", {}), (both, "default", {})] + [
                (both, *parse_variant(v)) for v in args.variant]
            if args.side_alone:
                variants.insert(1, ((1,), "side alone", {}))
            for text in args.variant_both:
                variants += [(main, *parse_variant(text)), (both, *parse_variant(text))]
            for which, vname, over in variants:
                if args.true_camera:
                    keys = {f: shot.truth[f] for f in ends}
                elif len(which) == 1:  # posed through the one view's camera file
                    cam, true = pairs[which[0]]
                    keys = {f: key_through_camera(shot.rig, shot.truth[f], cam, true, f) for f in ends}
                else:  # keyed with both views in sight: the head lined up best in both
                    keys = {f: key_through_cameras(shot.rig, shot.truth[f], pairs, f) for f in ends}
                r = track_case(shot, views_of(shot, which, args.true_camera), keys, SolveSettings(**over))
                r.update(seed=seed, views=len(which), rig=rig_name, variant=vname)
                rows.append(r)
                print(f"seed {seed} views {r['views']} {vname}: depth-weak RMSE {r['weak_rmse']:.4f} "
                      f"head_tz {r['head_tz_mm']:.3f} mm "
                      f"other RMSE {r['other_rmse']:.4f} {r['s_per_frame']:.2f} s/f, "
                      f"key checks {r['key_check_s']:.1f} s, "
                      f"{' / '.join(f'{px:.2f}' for px in r['key_px'])} px; "
                      + " ".join(f"{n} {v:.4f}" for n, v in r["weak_each"].items()) + " "
                      f"pucker/funnel split {r['pucker_funnel_split_rmse']:.4f} "
                      f"(depth-weak moving: "
                      f"{', '.join(r['weak_moving']) or 'none'})", flush=True)
                for warning in r["key_warnings"]:
                    print(f"  key warning: {warning}", flush=True)
    print_table([("seed", lambda r: str(r["seed"])), ("views", lambda r: str(r["views"])),
                 ("variant", lambda r: r["variant"]), ("depth-weak RMSE", lambda r: f"{r['weak_rmse']:.4f}"),
                 ("head_tz (mm)", lambda r: f"{r['head_tz_mm']:.3f}"),
                 ("other controls' RMSE", lambda r: f"{r['other_rmse']:.4f}"),
                 ("pucker/funnel split", lambda r: f"{r['pucker_funnel_split_rmse']:.4f}"),
                 ("s/frame", lambda r: f"{r['s_per_frame']:.2f}")], rows)
    write_rows(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
