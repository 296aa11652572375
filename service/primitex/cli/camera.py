"""`primitex camera import`: a USD camera or an OpenCV calibration file as our camera JSON."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import CLIError, check_out, parse_frames, parse_size, write_json_atomic

HELP = "camera tools: import a USD camera or an OpenCV calibration as a camera JSON"
DESCRIPTION = "Camera tools. `primitex camera import SOURCE --out CAM.json` converts a camera to our camera JSON."
IMPORT_DESCRIPTION = (
    "Convert a camera to the camera JSON of DESIGN.md. "
    "USD (.usd/.usda/.usdc/.usdz, needs usd-core: pip install 'primitex[usd]'): a UsdGeomCamera's focal length, "
    "apertures and offsets, and its world transform; an animated camera gives one 'frames' override per authored "
    "time code (time code = frame number). The resolution comes from a render-settings prim pointing at the camera, "
    "or --resolution. "
    "OpenCV (cv2.FileStorage .yml/.yaml/.json from calibrateCamera): camera_matrix, distortion_coefficients and "
    "image_width/image_height; the calibration holds no placement, so give the extrinsic separately: "
    "--rvec/--tvec or --extrinsic FILE, OpenCV's world -> camera transform (X_cam = R(rvec) X_world + tvec, the "
    "camera looking down +Z with y down, as cv2.solvePnP returns it), in the world the rig lives in; tvec in "
    "--extrinsic-unit. Without one the camera JSON's world_from_camera is the identity (the camera at the "
    "origin looking down -Z, y up).")


def _vector(spec: str, what: str) -> list[float]:
    try:
        v = [float(x) for x in spec.replace(" ", ",").split(",") if x]
    except ValueError:
        raise CLIError(f"{what} {spec!r}: expected three numbers, e.g. {what} 0.1,-0.2,0.05") from None
    if len(v) != 3:
        raise CLIError(f"{what} {spec!r}: expected three numbers, got {len(v)}")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `camera` command's actions and their arguments."""
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    p = sub.add_parser("import", help="a USD camera or an OpenCV calibration file -> camera JSON",
                       description=IMPORT_DESCRIPTION)
    p.add_argument("source", help="USD file (.usd, .usda, .usdc, .usdz) or OpenCV FileStorage (.yml, .yaml, .json)")
    p.add_argument("--out", required=True, help="camera JSON to write")
    p.add_argument("--resolution", help="image size WIDTHxHEIGHT (USD: when no render settings give it; OpenCV: "
                   "the plates' size when it is not the calibration's image_width/image_height, which scales the "
                   "camera matrix to it, or when the file has none)")
    usd = p.add_argument_group("USD")
    usd.add_argument("--camera-path", help="prim path of the camera (default: the stage's only camera)")
    usd.add_argument("--frames", help="sample the camera at these frames (e.g. 1001-1100) instead of at its "
                     "authored time codes")
    cv = p.add_argument_group("OpenCV")
    cv.add_argument("--rvec", help="OpenCV rotation vector RX,RY,RZ (radians; world -> camera)")
    cv.add_argument("--tvec", help="OpenCV translation TX,TY,TZ (world -> camera, in --extrinsic-unit)")
    cv.add_argument("--extrinsic", help="FileStorage YAML/JSON holding rvec (or a 3x3 R) and tvec (or T), as "
                    "--rvec/--tvec")
    cv.add_argument("--extrinsic-unit", choices=("m", "cm", "mm"), default="m",
                    help="the unit of tvec (default m; the camera JSON is in metres)")
    cv.add_argument("--sensor-width-mm", type=float, default=36.0,
                    help="filmback width for the camera JSON (default 36; the focal length in mm follows from fx)")
    p.set_defaults(camera_run=_run_import)


def run(args: argparse.Namespace) -> int:
    """`primitex camera ACTION`."""
    return int(args.camera_run(args))


def _run_import(args: argparse.Namespace) -> int:
    """`primitex camera import`: convert, check that our loader takes it, write."""
    import numpy as np

    from ..camera import CameraFile
    from ..camera_import import (
        OPENCV_SUFFIXES,
        UNITS,
        USD_SUFFIXES,
        camera_from_opencv,
        camera_from_usd,
        read_extrinsic,
        world_from_opencv,
    )

    check_out(args.out)
    source = Path(args.source)
    suffix = source.suffix.lower()
    resolution = parse_size(args.resolution) if args.resolution else None
    opencv_only = [f"--{n.replace('_', '-')}" for n in ("rvec", "tvec", "extrinsic") if getattr(args, n)]
    if suffix in USD_SUFFIXES:
        if opencv_only:
            raise CLIError(f"{', '.join(opencv_only)} place an OpenCV calibration; a USD camera has its own transform")
        frames = parse_frames(args.frames) if args.frames else None
        doc = camera_from_usd(source, args.camera_path, resolution, frames)
        what = f"USD camera, {len(doc.get('frames', {}))} frame override(s)"
    elif suffix in OPENCV_SUFFIXES:
        if args.camera_path or args.frames:
            raise CLIError("--camera-path and --frames are for a USD camera, not an OpenCV calibration")
        if args.extrinsic and (args.rvec or args.tvec):
            raise CLIError("give the extrinsic either with --extrinsic FILE or with --rvec/--tvec, not both")
        if bool(args.rvec) != bool(args.tvec):
            raise CLIError("--rvec and --tvec go together (OpenCV's world -> camera rotation and translation)")
        if args.extrinsic:
            rvec, tvec = read_extrinsic(args.extrinsic)
        if args.rvec:
            rvec, tvec = np.array(_vector(args.rvec, "--rvec")), np.array(_vector(args.tvec, "--tvec"))
        world = world_from_opencv(rvec, tvec, UNITS[args.extrinsic_unit]) if args.extrinsic or args.rvec else np.eye(4)
        doc = camera_from_opencv(source, world, args.sensor_width_mm, resolution)
        what = "OpenCV calibration" + (", distortion" if "distortion" in doc else "")
    else:
        raise CLIError(f"cannot tell what camera {source.name!r} is: USD ({', '.join(USD_SUFFIXES)}) or an OpenCV "
                       f"FileStorage calibration ({', '.join(OPENCV_SUFFIXES)})")
    CameraFile.from_dict(doc, str(args.out))  # what is written loads
    path = write_json_atomic(args.out, doc)
    w, h = doc["resolution"]
    print(f"wrote {path} ({what}; {w}x{h}, focal {doc['focal_length_mm']:.4g} mm)")
    return 0
