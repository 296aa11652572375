"""`primitex export`: a result JSON as CSV, Maya .anim, or an animated glTF or USD copy of the rig."""

from __future__ import annotations

import argparse

from .common import check_out

HELP = "export a result JSON as CSV, Maya .anim, or an animated glTF or USD"
DESCRIPTION = ("Export a result JSON: csv (frame,<param>...), anim (Maya animImport curves), "
               "gltf (a copy of the rig with its morph-target weights animated) or usd (.usda/.usdc: the rig as a "
               "UsdSkel SkelRoot with blend shapes, a head joint and a SkelAnimation keyed at the frame numbers, "
               "and the camera; needs usd-core: pip install 'primitex[usd]').")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `export` command's arguments."""
    parser.add_argument("result", help="result JSON written by primitex track")
    parser.add_argument("--format", choices=("csv", "anim", "gltf", "usd"), help="output format (default: from --out's "
                    "extension)")
    parser.add_argument("--rig", help="the rig the result was solved with (needed for gltf and usd; for anim it marks "
                    "rigid rotate/translate controls as angular/linear)")
    parser.add_argument("--camera", help="camera JSON to carry in a usd export as /Camera (default: the result's "
                        "refined camera, when it has one)")
    parser.add_argument("--fps", type=float, default=24.0, help="frames per second (default 24)")
    parser.add_argument("--node", default="primitex_rig",
                        help="Maya node the .anim curves drive (default primitex_rig)")
    parser.add_argument("--out", required=True, help="output file (.csv, .anim, .glb, .gltf, .usda or .usdc)")


def run(args: argparse.Namespace) -> int:
    """`primitex export`: a result JSON as CSV, Maya .anim, or an animated glTF or USD copy of the rig."""
    from ..camera import CameraFile
    from ..export import export, format_for, load_result
    from ..rig import load_rig

    check_out(args.out)
    result = load_result(args.result)
    fmt = format_for(args.out, args.format)
    rig = load_rig(args.rig) if args.rig else None
    camera = CameraFile.load(args.camera) if args.camera else None
    path = export(result, fmt, args.out, rig=rig, fps=args.fps, node=args.node, camera=camera)
    print(f"wrote {path} ({fmt}, {len(result.frames)} frames, {len(rig.param_names if rig else result.params)} "
          "controls)")
    return 0
