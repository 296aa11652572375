"""Key check and --refine-keys benchmark (issue 13, items 4 and 5) on synthetic shots with ground truth.

Key check: the true first-frame key seen through the true camera turned so that its mesh lands 0, 1, 4, 8,
20, 40 or 120 px off on the plate (a seeded direction; 120 px is no key near its plate, beyond the coarse
search), and the shot's own cases: the key posed through the camera file (`key_camera`, head controls lined
up with the plate: the artist's key) and, on a rig without head controls, the true key through the camera
file that is 3% / 5 mm / 0.5 deg off. Reports the true mean offset of the visible vertices, the estimate and
`ok` (targets: >= 8 px flagged, <= 1 px not); a key the check could not check (KeyCheckError: the result
JSON's `misalignment_px: null`) is reported with its reason.

--refine-keys: the rig without head controls, the camera 3% / 5 mm / 0.5 deg off, the true key; tracked through
the camera file and with --refine-keys (run_track, as `primitex track` runs). Reports control RMSE, the error on
the plate (the solved mesh through the camera it was solved through against the truth through the true
camera; the floor, the true key through the true camera, is 0) and the refined camera's own error at the key.
`--refine-frames 0 3` runs --refine-keys once per value side by side (N > 0: the camera refit to the keys and the
first N frames after them, tracked through the keys' camera).

    python benchmarks/bench_keys.py [--seeds 0 1] [--size 1280x720] [--frames 12] [--levels 256,512,1024,2048]
                                    [--rig head|ict|both] [--refine-frames 0 3] [--json out.json]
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
from bench_natural import parse_variant

from primitex.camera import Camera, CameraFile
from primitex.cli import TrackRequest, parse_levels, parse_size, run_track
from primitex.gl.projector import Projector
from primitex.plates import read_image
from primitex.rig import load_rig
from primitex.rig.model import Rig
from primitex.solve.evaluate import accuracy
from primitex.solve.keys import CameraCorrection, KeyAligner, KeyCheckError
from primitex.solve.settings import SolveSettings
from primitex.synth.head import make_head
from primitex.synth.shot import Shot, make_shot

ICT = Path(__file__).resolve().parents[1].parent / "shared" / "assets" / "ict-face" / "ict_face.glb"
OFFSETS = (0.0, 1.0, 4.0, 8.0, 20.0, 40.0, 120.0)


def true_offset(rig: Rig, theta: np.ndarray, cam: Camera, cam_true: Camera) -> float:
    """Mean distance (px) of the front-facing vertices through `cam` from where the true camera puts them."""
    v = rig.deform(theta)
    a, _ = cam.project(v)
    b, _ = cam_true.project(v)
    return float(np.linalg.norm(a - b, axis=1).mean())


def turned(cam: Camera, px: float, angle: float) -> Camera:
    """`cam` turned about its own x and y axes so that the image moves by about `px` pixels at `angle`."""
    p = np.zeros(7)
    a = np.arctan(px / cam.fx)
    p[0], p[1] = -a * np.sin(angle), a * np.cos(angle)
    return CameraCorrection(p).apply(cam)


def key_check_rows(shot: Shot, rig_shot_hc: Shot | None, seed: int) -> list[dict[str, Any]]:
    """The key check on every offset, and on the shot's own keys."""
    rig, f = shot.rig, shot.first_frame
    projector = Projector(rig)
    aligner = KeyAligner(rig, projector)
    plate = read_image(shot.plates[f])[..., :3]
    cam_true = shot.camera_true.camera(f)
    theta = shot.truth[f]
    rng = np.random.default_rng(seed)
    rows = []
    cases: list[tuple[str, Camera, np.ndarray, KeyAligner, np.ndarray, float]] = []
    for d in OFFSETS:
        cam = turned(cam_true, d, float(rng.uniform(0, 2 * np.pi)))
        cases.append((f"{d:g} px", cam, theta, aligner, plate, true_offset(rig, theta, cam, cam_true)))
    cam = shot.camera.camera(f)
    cases.append(("true key, camera file", cam, theta, aligner, plate, true_offset(rig, theta, cam, cam_true)))
    extra_projector = None
    if rig_shot_hc is not None and rig_shot_hc.key_camera is not None:
        hc = rig_shot_hc
        extra_projector = Projector(hc.rig)
        cam = hc.camera.camera(f)
        cases.append(("key posed through the camera file (head controls)", cam, hc.key_camera,
                      KeyAligner(hc.rig, extra_projector), read_image(hc.plates[f])[..., :3],
                      _posed_offset(hc.rig, hc.key_camera, cam, hc.camera_true.camera(f), hc)))
    for label, cam, th, al, pl, truth_px in cases:
        t0 = time.perf_counter()
        try:
            kc = al.check(f, th, cam, pl)
            est, ok, points, note = kc.misalignment_px, kc.ok, kc.edge_points, ""
        except KeyCheckError as exc:  # what the tracker reports as misalignment_px: null, ok: false
            est, ok, points, note = None, False, 0, str(exc)
        rows.append({"seed": seed, "case": label, "true_px": truth_px, "estimate_px": est, "ok": ok,
                     "edge_points": points, "not_checked": note, "seconds": time.perf_counter() - t0})
    projector.release()
    if extra_projector is not None:
        extra_projector.release()
    return rows


def _posed_offset(rig: Rig, theta: np.ndarray, cam: Camera, cam_true: Camera, shot: Shot) -> float:
    """For a key posed through the camera file: its mesh through that camera against the true pose's."""
    a, _ = cam.project(rig.deform(theta))
    b, _ = cam_true.project(rig.deform(shot.truth[shot.first_frame]))
    return float(np.linalg.norm(a - b, axis=1).mean())


def refine_rows(shot: Shot, levels: tuple[int, ...], seed: int, root: Path, refine_frames: tuple[int, ...] = (0,),
                variant: tuple[str, dict[str, Any]] = ("default", {})) -> list[dict[str, Any]]:
    """Track from the true key through the camera file, and with --refine-keys (once per --refine-frames value);
    accuracy of each."""
    rows = []
    key = root / f"key{seed}.json"
    key.write_text(json.dumps(shot.truth_dict(shot.first_frame)))
    for refine, n in [(False, 0), *((True, n) for n in refine_frames)]:
        out = root / f"result{seed}{f'r{n}' if refine else ''}.json"
        out.unlink(missing_ok=True)
        req = TrackRequest(rig=shot.rig_path, camera=shot.camera_path, plates=shot.plate_pattern, frames=shot.frames,
                           keys={shot.first_frame: key}, out=out, levels=levels, progress=False, refine_keys=refine,
                           refine_frames=n, settings=SolveSettings(**variant[1]) if variant[1] else None)
        t0 = time.perf_counter()
        summary = run_track(req, stdout=sys.stderr, stderr=sys.stderr)
        seconds = time.perf_counter() - t0
        doc = json.loads(out.read_text())
        cams = CameraFile.from_dict(doc["camera"]) if refine else shot.camera
        rig = load_rig(shot.rig_path)
        solved = {int(f): rig.params_from_dict(v) for f, v in doc["frames"].items()}
        acc = accuracy(rig, solved, shot.truth, shot.camera_true, skip={shot.first_frame}, camera_tracked=cams)
        f = shot.first_frame
        key_px = true_offset(rig, shot.truth[f], cams.camera(f), shot.camera_true.camera(f))
        rows.append({"seed": seed, "variant": variant[0], "refine_keys": refine, "refine_frames": n,
                     "control_rmse": acc["control_rmse"],
                     "plate_error_px": acc["plate_error_px_mean"], "plate_error_p95_px": acc["plate_error_px_p95"],
                     "key_on_plate_px": key_px, "key_check": doc.get("keys", {}).get(str(f)),
                     "seconds": seconds, "s_per_frame": summary.seconds_per_frame})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--levels", default="256,512,1024,2048")
    ap.add_argument("--rig", choices=["head", "ict", "both"], default="head")
    ap.add_argument("--no-refine", action="store_true", help="the key check only")
    ap.add_argument("--no-check", action="store_true", help="--refine-keys only (no key check rows)")
    ap.add_argument("--refine-frames", type=int, nargs="+", default=[0],
                    help="--refine-frames values to run --refine-keys with, side by side (default 0)")
    ap.add_argument("--variant", action="append", default=[],
                    help="name=setting:value,... : the --refine-keys rows again with these settings (repeatable)")
    ap.add_argument("--no-default", action="store_true", help="run only the --variant settings")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--keep", type=Path, help="write the shots here instead of a temporary folder")
    args = ap.parse_args()
    size, levels = parse_size(args.size), parse_levels(args.levels)
    rigs: list[tuple[str, Any]] = []
    if args.rig in ("head", "both"):
        rigs.append(("head", lambda: make_head(rigid=False)))
    if args.rig in ("ict", "both"):
        if not ICT.exists():
            print(f"no ICT face at {ICT}: skipped", file=sys.stderr)
        else:
            rigs.append(("ict", lambda: ICT))
    report: dict[str, Any] = {"size": list(size), "frames": args.frames, "levels": list(levels), "check": [],
                              "refine": []}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        for name, rig_fn in rigs:
            for seed in args.seeds:
                common = dict(resolution=size, focal_error=0.03, position_error_m=0.005, rotation_error_deg=0.5,
                              seed=seed, albedo_size=1024, noise_sigma=0.005)
                shot = make_shot(root / f"{name}{seed}", rig=rig_fn(), n_frames=args.frames, rigid_motion=False,
                                 **common)
                # the same rig with head controls (still head), for the key an artist poses through the camera
                hc_rig = None if name == "head" else rig_fn()
                shot_hc = None if args.no_check else make_shot(root / f"{name}{seed}hc", rig=hc_rig, n_frames=1,
                                                               rigid_motion=True, **common)
                for row in ([] if shot_hc is None else key_check_rows(shot, shot_hc, seed)):
                    row["rig"] = name
                    report["check"].append(row)
                    est = "  null" if row["estimate_px"] is None else f"{row['estimate_px']:6.2f}"
                    print(f"{name} seed {seed} {row['case']:<52} true {row['true_px']:6.2f} px  estimate "
                          f"{est} px  ok {row['ok']!s:<5} ({row['edge_points']} edge points, "
                          f"{row['seconds']:.1f} s) {row['not_checked']}", flush=True)
                if args.no_refine:
                    continue
                variants = [] if args.no_default else [("default", {})]
                for row in (r for v in variants + [parse_variant(t) for t in args.variant]
                            for r in refine_rows(shot, levels, seed, root, tuple(args.refine_frames), v)):
                    row["rig"] = name
                    report["refine"].append(row)
                    print(f"{name} seed {seed} {row['variant']} refine_keys={row['refine_keys']!s:<5} "
                          f"refine_frames={row['refine_frames']} RMSE {row['control_rmse']:.4f}  "
                          f"on the plate {row['plate_error_px']:.3f} px (p95 {row['plate_error_p95_px']:.3f})  key "
                          f"through its camera {row['key_on_plate_px']:.3f} px  check {row['key_check']}  "
                          f"{row['s_per_frame']:.2f} s/frame", flush=True)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
