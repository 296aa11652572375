"""`primitex export`: a result JSON as CSV, Maya .anim, or an animated glTF or USD copy of the rig."""

from __future__ import annotations

import argparse

from .common import add_rig_primitives, check_out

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
    parser.add_argument("--rig", help="the rig the result was solved with (needed for gltf and usd; for anim its "
                    "head controls drive the node's rotate/translate channels)")
    add_rig_primitives(parser)
    parser.add_argument("--bare", action="store_true", help="gltf: write a bare copy of the rig's mesh, not the "
                        "rig's own glTF file (whose nodes, materials, textures and images are kept by default)")
    parser.add_argument("--camera", help="camera JSON to carry in a usd export as /Camera (default: the result's "
                        "refined camera, when it has one)")
    parser.add_argument("--fps", type=float, default=24.0, help="frames per second (default 24); for anim one that "
                    "Maya has a time unit for (24 film, 25 pal, 30 ntsc, 23.976, 29.97, 59.94, 12, 120, ...)")
    parser.add_argument("--node", default="primitex_rig",
                        help="Maya node whose attributes the .anim blendshape curves drive, namespaces and DAG "
                        "paths kept (ns:face, rig|ns:face; default primitex_rig)")
    parser.add_argument("--head-node", help="Maya transform whose rotate/translate channels the head controls drive "
                        "(default: --node)")
    parser.add_argument("--linear-unit", default="cm", choices=("mm", "cm", "m", "km", "in", "ft", "yd", "mi"),
                        help=".anim linear unit of the head translation (the rig's metres converted; default cm, "
                        "Maya's default scene unit)")
    parser.add_argument("--out", required=True, help="output file (.csv, .anim, .glb, .gltf, .usda or .usdc)")


def run(args: argparse.Namespace) -> int:
    """`primitex export`: a result JSON as CSV, Maya .anim, or an animated glTF or USD copy of the rig."""
    from ..camera import CameraFile
    from ..export import export, format_for, load_result
    from ..rig import load_rig

    check_out(args.out)
    result = load_result(args.result)
    fmt = format_for(args.out, args.format)
    rig = load_rig(args.rig, track=args.rig_primitives, untracked=args.rig_untracked) if args.rig else None
    camera = CameraFile.load(args.camera) if args.camera else None
    from ..export_gltf import gltf_source

    source = gltf_source(args.rig) if args.rig and not args.bare else None
    path = export(result, fmt, args.out, rig=rig, fps=args.fps, node=args.node, head_node=args.head_node,
                  linear_unit=args.linear_unit, camera=camera, source=source)
    print(f"wrote {path} ({fmt}, {len(result.frames)} frames, {len(rig.param_names if rig else result.params)} "
          "controls)")
    return 0
