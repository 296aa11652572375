"""`primitex project`: one plate into the rig's texture space, as a float RGBA EXR (+ preview)."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import TYPE_CHECKING

from .common import CLIError, add_rig_and_camera, check_out, read_params, view_names

if TYPE_CHECKING:
    from ..camera import CameraFile


HELP = "project one plate into the rig's texture space (float RGBA EXR)"
DESCRIPTION = ("Project one plate into the rig's UV space: a float RGBA EXR with alpha = "
               "validity (and an 8-bit preview with invalid texels pink).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `project` command's arguments."""
    add_rig_and_camera(parser, "camera JSON; repeat it with --plate for several views (as `primitex track`), in the "
                       "same order", repeat=True)
    parser.add_argument("--plate", required=True, action="append",
                        help="plate image (or a pattern like plate.####.exr with --frame); one per --camera")
    parser.add_argument("--view", metavar="NAME", help="with several --camera/--plate views: the view whose texture is "
                        "written, named as `primitex track` names them: main (the first, the default), view2, view3...")
    parser.add_argument("--params", help="params JSON of the rig controls (default: the rig's defaults)")
    parser.add_argument("--frame", type=int, help="frame of the camera file's per-frame overrides (default: the plate "
                    "name's trailing frame number when the camera overrides it, else the base camera)")
    parser.add_argument("--plate-colorspace", help="convert the plate from this colourspace to linear (OCIO name)")
    parser.add_argument("--plate-layer", metavar="NAME", help="read layer NAME of a multi-layer EXR (diffuse for "
                    "diffuse.R, diffuse.G, diffuse.B); needed when the plate has no plain R, G, B")
    parser.add_argument("--size", type=int, default=1024, help="texture size, a power of two 64..4096 (default 1024)")
    parser.add_argument("--out", required=True, help="output texture, float RGBA .exr")
    parser.add_argument("--preview", help="8-bit preview (.png) with invalid texels pink")


def camera_frame(cameras: CameraFile, plate: Path, frame: int | None) -> int | None:
    """The camera override to use: --frame, else the plate's trailing frame number when overridden."""
    if frame is not None:
        return frame
    m = re.search(r"(\d+)$", plate.stem)
    if m and int(m.group(1)) in cameras.frames:
        return int(m.group(1))
    return None


def pick_view(cameras: list[str], plates: list[str], view: str | None) -> tuple[str, str, str]:
    """The (name, camera JSON, plate) of the view `--view` names among the --camera/--plate pairs (default main)."""
    if len(cameras) != len(plates):
        raise CLIError(f"--camera is given {len(cameras)} time(s) but --plate {len(plates)}: give one --plate per "
                       "--camera, in the same order (one pair per view)")
    names = view_names(len(cameras))
    name = "main" if view is None else view
    if name not in names:
        raise CLIError(f"--view {name!r} is not one of the views given: {', '.join(names)} (one per --camera/--plate "
                       "pair, in their order)")
    i = names.index(name)
    return name, cameras[i], plates[i]


def run(args: argparse.Namespace) -> int:
    """`primitex project`: one view's plate into the rig's texture space, as a float RGBA EXR (+ preview)."""
    check_out(args.out)
    check_out(args.preview, "--preview")
    view, camera_path, plate = pick_view(list(args.camera), list(args.plate), args.view)
    from ..camera import CameraError, CameraFile
    from ..gl.projector import Projector
    from ..plates import PlateSequence, write_image, write_preview
    from ..rig import load_rig
    from ..sizes import SizeError, check_size

    try:
        size = check_size(args.size)
    except SizeError as exc:
        raise CLIError(f"--size: {exc}") from None
    rig = load_rig(args.rig, track=args.rig_primitives, untracked=args.rig_untracked)
    cameras = CameraFile.load(camera_path)
    theta = read_params(args.params, rig, "--params") if args.params else rig.defaults()

    plate_arg = Path(plate)
    seq = PlateSequence(plate_arg, colorspace=args.plate_colorspace, layer=args.plate_layer,
                        frames=None if args.frame is None else [args.frame])
    if seq.literal:
        plate_frame = seq.frames[0]
        cam_frame = camera_frame(cameras, plate_arg, args.frame)
    else:
        if args.frame is None and len(seq.frames) != 1:
            raise CLIError(f"--plate {plate_arg} is a sequence of {len(seq.frames)} plates: pick one with --frame N")
        plate_frame = seq.frames[0]
        cam_frame = plate_frame if (args.frame is not None or plate_frame in cameras.frames) else None
    seq.check()
    plate_path = seq.path(plate_frame)
    cam = cameras.camera(cam_frame)
    img = seq.read_rgb(plate_frame)
    h, w = img.shape[:2]
    if (w, h) != cam.resolution:
        where = f"{camera_path}" + (f" (frame {cam_frame})" if cam_frame is not None else "")
        raise CLIError(f"{plate_path} is {w}x{h} but {where} says {cam.width}x{cam.height}")
    try:
        cam.check_sees(rig.deform(theta), f"the rig {args.rig}")
    except CameraError as exc:
        where = f"{camera_path}" + (f" (frame {cam_frame})" if cam_frame is not None else "")
        raise CameraError(f"{where}: {exc}") from None

    proj = Projector(rig)
    try:
        proj.set_plate(img, cam)
        tex = proj.texture(theta, size)
    finally:
        proj.release()
    out = write_image(args.out, tex, dtype="float")
    covered = tex[:, :, 3] > 0.5
    msg = f"wrote {out} ({size}x{size} float RGBA, {covered.mean():.1%} of the texels valid"
    if args.preview:
        linear = args.plate_colorspace is not None or plate_path.suffix.lower() in (".exr", ".hdr")
        write_preview(args.preview, tex, srgb=linear)
        msg += f"; preview {args.preview}"
    cam_desc = f"camera frame {cam_frame}" if cam_frame is not None else "base camera"
    view_desc = f"view {view}, " if len(args.camera) > 1 else ""
    print(msg + f"; {view_desc}plate {plate_path.name}, {cam_desc})")
    return 0
