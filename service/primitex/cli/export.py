"""`primitex export`: a result JSON as CSV, Maya .anim or an animated glTF copy of the rig."""

from __future__ import annotations

import argparse

from .common import check_out

HELP = "export a result JSON as CSV, Maya .anim or an animated glTF"
DESCRIPTION = ("Export a result JSON: csv (frame,<param>...), anim (Maya animImport curves) "
               "or gltf (a copy of the rig with its morph-target weights animated).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `export` command's arguments."""
    parser.add_argument("result", help="result JSON written by primitex track")
    parser.add_argument("--format", choices=("csv", "anim", "gltf"), help="output format (default: from --out's "
                    "extension)")
    parser.add_argument("--rig", help="the rig the result was solved with (needed for gltf; for anim it marks rigid "
                    "rotate/translate controls as angular/linear)")
    parser.add_argument("--fps", type=float, default=24.0, help="frames per second (default 24)")
    parser.add_argument("--node", default="primitex_rig",
                        help="Maya node the .anim curves drive (default primitex_rig)")
    parser.add_argument("--out", required=True, help="output file (.csv, .anim, .glb or .gltf)")


def run(args: argparse.Namespace) -> int:
    """`primitex export`: a result JSON as CSV, Maya .anim or an animated glTF copy of the rig."""
    from ..export import export, format_for, load_result
    from ..rig import load_rig

    check_out(args.out)
    result = load_result(args.result)
    fmt = format_for(args.out, args.format)
    rig = load_rig(args.rig) if args.rig else None
    path = export(result, fmt, args.out, rig=rig, fps=args.fps, node=args.node)
    print(f"wrote {path} ({fmt}, {len(result.frames)} frames, {len(rig.param_names if rig else result.params)} "
          "controls)")
    return 0
