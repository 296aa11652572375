"""`primitex demo`: make a synthetic shot, track it from its first frame's key, report its accuracy."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..jsonutil import json_default
from .common import CLIError, parse_levels, parse_size
from .track import TrackRequest, TrackSummary, report, run_track

if TYPE_CHECKING:
    from ..plates import PlateSequence

DEFAULT_DEMO_DIR = "primitex-demo"


HELP = "make a synthetic shot, track it and report its accuracy"
DESCRIPTION = ("The main job on built-in data: a synthetic shot, tracked from its first "
               "frame's key with a deliberately wrong camera; prints the accuracy against the truth and "
               "writes the result, exports and texture previews.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `demo` command's arguments."""
    parser.add_argument("--out", help=f"output folder (default ./{DEFAULT_DEMO_DIR})")
    parser.add_argument("--frames", type=int, help="frames in the shot (default 24; --quick 6)")
    parser.add_argument("--size", help="plate size WxH (default 1280x720; --quick 640x360)")
    parser.add_argument("--levels", help="pyramid sizes (default 256,512,1024,2048; --quick 256,512)")
    parser.add_argument("--quick", action="store_true", help="a small, fast run (smoke test)")
    parser.add_argument("--views", type=int, default=1,
                        help="cameras seeing the shot, 1 to 3 (default 1; the others turned 40 degrees about the "
                        "head to the left and to the right), all tracked together")


def _demo_table(summary: TrackSummary, acc: dict[str, Any], n_moving: int) -> str:
    # The tracker's camera is off, so the solved head sits elsewhere in the world than the true one (by the
    # camera's error): what counts is the mesh on the plate, the solved mesh through the tracker's camera
    # against the true mesh through the true camera.
    rows = [
        ("control RMSE (blendshapes)", f"{acc['control_rmse']:.4f}"),
        ("control max |error|", f"{acc['control_max_abs']:.4f}"),
        ("vertex error mean (px, on the plate)", f"{acc['plate_error_px_mean']:.3f}"),
        ("vertex error p95 (px, on the plate)", f"{acc['plate_error_px_p95']:.3f}"),
        ("seconds per frame", f"{summary.seconds_per_frame:.2f}"),
    ]
    width = max(len(r[0]) for r in rows) + 2
    lines = [f"accuracy against the truth ({acc['frames']} solved frames, {n_moving} controls moving):",
             f"  {'metric'.ljust(width)}value", f"  {'-' * (width + 8)}"]
    lines += [f"  {k.ljust(width)}{v}" for k, v in rows]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """`primitex demo`: make a synthetic shot, track it, print its accuracy, write result, exports, previews."""
    out = Path(args.out or DEFAULT_DEMO_DIR)
    n_frames = args.frames if args.frames is not None else (6 if args.quick else 24)
    size = parse_size(args.size) if args.size else ((640, 360) if args.quick else (1280, 720))
    # the levels named (--levels, or --quick's); None: the main job's default, the pyramid less the levels the
    # plate does not resolve
    named_levels = parse_levels(args.levels) if args.levels is not None else ((256, 512) if args.quick else None)
    if n_frames < 2:
        raise CLIError(f"--frames {n_frames}: the demo needs at least 2 frames (a key and one to solve)")
    if not 1 <= args.views <= 3:
        raise CLIError(f"--views {args.views}: the demo makes 1 to 3 views")
    views = [("main", 0.0), ("left", 40.0), ("right", -40.0)][: args.views]
    from ..solve.settings import SolveSettings

    levels = named_levels or SolveSettings().levels  # the pyramid shown (previews)
    albedo = 512 if args.quick else 2048
    t_all = time.perf_counter()
    which = "" if named_levels else " (the levels the plate resolves)"
    print(f"primitex demo: a synthetic shot of {n_frames} frames at {size[0]}x{size[1]}, pyramid "
          f"{','.join(map(str, levels))}{which}{f', {args.views} views' if args.views > 1 else ''}, into {out}",
          flush=True)
    from ..synth.shot import FPS, make_shot

    t0 = time.perf_counter()
    shot = make_shot(out / "shot", n_frames=n_frames, resolution=size, albedo_size=albedo, progress=True,
                     views=views)
    t_shot = time.perf_counter() - t0
    err = shot.calibration_error
    print(f"made the shot in {t_shot:.1f} s ({len(shot.rig.param_names)} controls, {len(shot.moving)} moving; "
          f"the tracker's camera is off: {_calib_text(err)})", flush=True)
    result_path = out / "result.json"
    if result_path.exists():
        result_path.unlink()  # a fresh solve, never a resume of another shot
    # the key as an artist sets it: through the tracker's (wrong) camera, the head lined up with the plate
    key_path = shot.key_camera_path or shot.key_path
    print(f"key: frame {shot.first_frame} from {key_path.name} (the true expressions, the head lined up with the "
          "plate through the tracker's camera)", flush=True)
    req = TrackRequest(rig=shot.rig_path, camera=shot.camera_path, plates=shot.plate_pattern, frames=shot.frames,
                       keys={shot.first_frame: key_path}, out=result_path, levels=named_levels,
                       views=[(v.camera_path, v.plate_pattern) for v in shot.views.values()])
    summary = run_track(req)
    report(summary, sys.stdout, sys.stderr)

    from ..solve.evaluate import accuracy

    rig = summary.rig
    acc = accuracy(rig, summary.result.frames, shot.truth, shot.camera_true, skip={shot.first_frame},
                   camera_tracked=shot.camera)
    print(_demo_table(summary, acc, len(shot.moving)))

    from ..export import export, load_result

    res = load_result(result_path)
    written = [result_path]
    for fmt, name in (("csv", "result.csv"), ("anim", "result.anim"), ("gltf", "result.glb")):
        written.append(export(res, fmt, out / name, rig=rig, fps=FPS))
    written += _demo_previews(summary, shot.last_frame, levels, out / "previews")
    from ..plates import PlateSequence

    for name, v in shot.views.items():  # every other view's, through its own camera, in previews/views/NAME/
        plates = PlateSequence(v.plate_pattern, shot.frames)
        written += _demo_previews(summary, shot.last_frame, levels, out / "previews" / "views" / name,
                                  v.camera, plates)
    solved = sorted({int(size) for st in summary.result.stats.values() for size in st.get("cost", {})})
    (out / "accuracy.json").write_text(json.dumps({**acc, "seconds_per_frame": summary.seconds_per_frame,
                                                   "levels": solved, "frames": n_frames,
                                                   "resolution": list(size)}, indent=1, default=json_default) + "\n")
    written.append(out / "accuracy.json")
    print(f"wrote {out.resolve()}/ in {time.perf_counter() - t_all:.0f} s: "
          + ", ".join(str(p.relative_to(out)) for p in written) + ", shot/")
    return 0


def _calib_text(err: dict[str, Any]) -> str:
    parts = []
    for k, v in err.items():
        if isinstance(v, int | float):
            parts.append(f"{k} {v:.3g}")
    return ", ".join(parts) or "no error"


def _demo_previews(summary: TrackSummary, frame: int, levels: Sequence[int], folder: Path,
                   cameras: Any = None, plates: PlateSequence | None = None) -> list[Path]:
    """Texture previews of `frame` (raw plate, solved controls, tracker's camera) at every level, pink invalid;
    of another view with its `cameras` and `plates` (default: the main view's)."""
    from ..gl.projector import Projector
    from ..plates import write_preview

    cameras = cameras if cameras is not None else summary.cameras
    plates = plates if plates is not None else summary.plates
    proj = Projector(summary.rig)
    try:
        proj.set_plate(plates.read_rgb(frame), cameras.camera(frame))
        pyr = proj.pyramid(summary.result.frames[frame], tuple(levels))
    finally:
        proj.release()
    return [write_preview(folder / f"pyramid_{s}.png", tex, srgb=True) for s, tex in pyr.items()]
