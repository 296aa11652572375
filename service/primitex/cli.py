"""The `primitex` command: project, track, export and demo.

Every bad input is one line on stderr naming the file, frame or control at fault and exit status 2;
an unexpected failure prints a one-line hint (PRIMITEX_DEBUG=1 shows the traceback) and exits with 1.
Heavy modules (GL, OpenImageIO, scipy) load only when a command needs them, so `--help` is quick.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from .jsonutil import json_default

if TYPE_CHECKING:
    from .camera import CameraFile
    from .plates import PlateSequence
    from .rig.model import Rig
    from .solve.settings import SolveSettings
    from .solve.track import TrackResult

DEFAULT_DEMO_DIR = "primitex-demo"
WRITE_EVERY_S = 2.0  # the result JSON is rewritten at most this often while a shot is solved (and at the end)


class CLIError(ValueError):
    """A bad command line or input file: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with its errors raised as one-line CLIErrors instead of usage + exit."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise CLIError(f"{self.prog}: error: {message} (see {self.prog} --help)")


def _user_errors() -> tuple[type[BaseException], ...]:
    """Exception types that mean bad input (exit 2)."""
    from .camera import CameraError
    from .export import ExportError
    from .gl.projector import ProjectorError
    from .masks import MaskError
    from .plates import PlateError
    from .rig.model import RigError
    from .solve.track import TrackError

    return (CLIError, RigError, CameraError, PlateError, MaskError, TrackError, ProjectorError, ExportError,
            json.JSONDecodeError)


def _one_line(msg: object) -> str:
    return " ".join(str(msg).split())


def _err(msg: str, stream: TextIO | None = None) -> None:
    print(_one_line(msg), file=stream or sys.stderr)


# =================================================================================================
# small parsers
# =================================================================================================
def read_json(path: str | os.PathLike, what: str) -> Any:
    """Parse a JSON file; CLIError naming `what` and the file when it is missing or malformed."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise CLIError(f"{what} file not found: {p}") from None
    except IsADirectoryError:
        raise CLIError(f"{what} {p} is a folder, not a file") from None
    except OSError as exc:
        raise CLIError(f"cannot read {what} {p}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise CLIError(f"{what} {p} is not a text (JSON) file") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise CLIError(f"{what} {p}: not valid JSON ({exc})") from None


def read_params(path: str | os.PathLike, rig: Rig, what: str = "params") -> np.ndarray:
    """A params JSON (DESIGN.md) -> control vector of `rig`; unnamed controls keep their defaults."""
    from .rig.model import RigError

    doc = read_json(path, what)
    if not isinstance(doc, dict):
        raise CLIError(f"{what} {path}: a params JSON is an object of control values, e.g. {{\"jawOpen\": 0.25}}")
    for k, v in doc.items():
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise CLIError(f"{what} {path}: control {k!r} must be a number, got {v!r}")
    try:
        theta = rig.params_from_dict(doc)
    except RigError as exc:
        raise CLIError(f"{what} {path}: {exc}") from None
    by_name = {p.name: p for p in rig.params}
    for k, v in doc.items():  # the service's rule for keys: a value outside the control's range is refused
        p = by_name[k]
        if not p.min <= float(v) <= p.max:
            raise CLIError(f"{what} {path}: control {k!r} = {v} is outside its range [{p.min:g}, {p.max:g}]")
    return theta


def parse_key(spec: str) -> tuple[int, Path]:
    """'1001=KEY.json' -> (1001, Path('KEY.json'))."""
    frame, sep, file = spec.partition("=")
    if not sep or not frame.strip() or not file.strip():
        raise CLIError(f"--key {spec!r}: expected FRAME=KEY.json, e.g. --key 1001=key.json")
    try:
        f = int(frame.strip())
    except ValueError:
        raise CLIError(f"--key {spec!r}: {frame.strip()!r} is not a frame number (expected FRAME=KEY.json)") from None
    return f, Path(file.strip())


def parse_levels(spec: str | Sequence[int]) -> tuple[int, ...]:
    """'256,512,1024' -> (256, 512, 1024): powers of two 64..4096, increasing (coarse to fine)."""
    from .gl.projector import ProjectorError, check_size

    if isinstance(spec, str) and not spec.strip():
        raise CLIError("--levels is empty (expected e.g. 256,512,1024,2048)")
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out = []
    for item in items:
        try:
            out.append(check_size(int(str(item).strip())))
        except (ValueError, ProjectorError) as exc:
            why = exc if isinstance(exc, ProjectorError) else f"{str(item).strip()!r} is not a number"
            raise CLIError(f"--levels {spec if isinstance(spec, str) else ','.join(map(str, spec))}: {why}") from None
    if not out:
        raise CLIError("--levels is empty (expected e.g. 256,512,1024,2048)")
    if any(b <= a for a, b in zip(out, out[1:], strict=False)):
        raise CLIError(f"--levels {','.join(map(str, out))}: sizes must increase (coarse to fine)")
    return tuple(out)


def parse_size(spec: str) -> tuple[int, int]:
    """'1280x720' -> (1280, 720)."""
    w, sep, h = spec.lower().partition("x")
    try:
        size = (int(w), int(h))
    except ValueError:
        raise CLIError(f"--size {spec!r}: expected WIDTHxHEIGHT, e.g. 1280x720") from None
    if not sep or min(size) < 16 or max(size) > 8192:
        raise CLIError(f"--size {spec!r}: expected WIDTHxHEIGHT between 16 and 8192, e.g. 1280x720")
    return size


def _frames(spec: str) -> list[int]:
    from .plates import PlateError, parse_frames

    try:
        return parse_frames(spec)
    except PlateError as exc:
        raise CLIError(f"--frames: {exc}") from None


def check_out(path: str | os.PathLike | None, what: str = "--out") -> None:
    """CLIError when an output file names a folder (the write would fail naming its temporary file instead)."""
    if path is not None and Path(path).is_dir():
        raise CLIError(f"{what} {path} is a folder: give a file name inside it")


def write_json_atomic(path: str | os.PathLike, doc: Any) -> Path:
    """Write JSON to a temporary file beside `path`, then rename it over `path`."""
    from .export import write_text_atomic

    return write_text_atomic(Path(path), json.dumps(doc, indent=1, default=json_default) + "\n")


# =================================================================================================
# project
# =================================================================================================
def _camera_frame(cameras: CameraFile, plate: Path, frame: int | None) -> int | None:
    """The camera override to use: --frame, else the plate's trailing frame number when overridden."""
    if frame is not None:
        return frame
    import re

    m = re.search(r"(\d+)$", plate.stem)
    if m and int(m.group(1)) in cameras.frames:
        return int(m.group(1))
    return None


def cmd_project(args: argparse.Namespace) -> int:
    """`primitex project`: one plate into the rig's texture space, as a float RGBA EXR (+ preview)."""
    check_out(args.out)
    check_out(args.preview, "--preview")
    from .camera import CameraError, CameraFile
    from .gl.projector import Projector, ProjectorError, check_size
    from .plates import PlateSequence, write_image, write_preview
    from .rig import load_rig

    try:
        size = check_size(args.size)
    except ProjectorError as exc:
        raise CLIError(f"--size: {exc}") from None
    rig = load_rig(args.rig)
    cameras = CameraFile.load(args.camera)
    theta = read_params(args.params, rig, "--params") if args.params else rig.defaults()

    plate_arg = Path(args.plate)
    seq = PlateSequence(plate_arg, colorspace=args.plate_colorspace,
                        frames=None if args.frame is None else [args.frame])
    if seq.literal:
        plate_frame = seq.frames[0]
        cam_frame = _camera_frame(cameras, plate_arg, args.frame)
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
        where = f"{args.camera}" + (f" (frame {cam_frame})" if cam_frame is not None else "")
        raise CLIError(f"{plate_path} is {w}x{h} but {where} says {cam.width}x{cam.height}")
    try:
        cam.check_sees(rig.deform(theta), f"the rig {args.rig}")
    except CameraError as exc:
        where = f"{args.camera}" + (f" (frame {cam_frame})" if cam_frame is not None else "")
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
    print(msg + f"; plate {plate_path.name}, {cam_desc})")
    return 0


# =================================================================================================
# track
# =================================================================================================
@dataclass
class TrackRequest:
    """Everything `primitex track` needs (what its command line names)."""

    rig: Path
    camera: Path
    plates: str
    frames: list[int]
    keys: dict[int, Path]
    out: Path
    levels: tuple[int, ...] | None = None
    mask: Path | None = None
    lock: tuple[str, ...] = ()
    jacobian: str | None = None
    solver: str | None = None
    robust: float | None = None
    colorspace: str | None = None
    settings: SolveSettings | None = None
    progress: bool = True
    refine_keys: bool = False


@dataclass
class TrackSummary:
    """What a track run did: the result, what was kept and solved, warnings, timing."""

    result: TrackResult
    rig: Rig
    cameras: Any  # the camera file, or the tracker's refined cameras (same .camera(frame) interface)
    plates: PlateSequence
    settings: SolveSettings
    out: Path
    kept: list[int] = field(default_factory=list)
    solved: list[int] = field(default_factory=list)
    seconds: float = 0.0
    warnings: dict[int, list[str]] = field(default_factory=dict)
    key_warnings: list[str] = field(default_factory=list)
    refined: str = ""  # what --refine-keys changed in the camera, when it ran

    @property
    def seconds_per_frame(self) -> float:
        """Wall-clock solve time per frame solved in this run."""
        return self.seconds / max(len(self.solved), 1)


def _frame_warnings(stats: dict[str, Any]) -> list[str]:
    out = list(stats.get("warnings", []) or [])
    back = stats.get("backward")
    if isinstance(back, dict):
        out += [f"(backward) {w}" for w in back.get("warnings", []) or []]
    return out


def _resumable(out: Path, rig: Rig, keys: dict[int, np.ndarray], frames: list[int]
               ) -> tuple[dict[int, np.ndarray], dict[int, Any], str]:
    """Frames of an earlier result at `out` that this run can keep, their stats, and a note for the user.

    Kept only when the result is for the same controls and the same keys (frames and values).
    """
    from .export import ExportError, load_result

    if not out.exists():
        return {}, {}, ""
    try:
        old = load_result(out)
    except ExportError as exc:
        raise CLIError(f"--out {out} exists but is not a primitex result ({exc}); remove it or pick another --out"
                       ) from None
    if old.params != rig.param_names:
        return {}, {}, f"{out} holds a result for other controls: solving from scratch and replacing it"
    old_keys = {f for f, s in old.stats.items() if isinstance(s, dict) and s.get("key")}
    same = old_keys == set(keys) and all(
        f in old.frames and np.allclose(rig.params_from_dict(old.frames[f]), th, rtol=0, atol=1e-9)
        for f, th in keys.items())
    if not same:
        return {}, {}, f"{out} holds a result from other keys: solving from scratch and replacing it"
    wanted = set(frames) - set(keys)
    already = {f: rig.params_from_dict(v) for f, v in old.frames.items() if f in wanted}
    return already, {f: old.stats.get(f, {}) for f in already}, ""


def _watched_cameras(cameras: CameraFile) -> Any:
    """`cameras` as a CameraFile whose .last_frame is the last frame .camera() was asked for.

    That names the frame a failure in the middle of a solve happened at.
    """
    from .camera import CameraFile

    class WatchedCameras(CameraFile):
        last_frame: int | None = None

        def camera(self, frame: int | None = None) -> Any:
            self.last_frame = frame
            return super().camera(frame)

    return WatchedCameras(cameras.base, cameras.frames, cameras.source)


def _make_tracker(rig: Rig, cameras: CameraFile, plates: PlateSequence, settings: SolveSettings,
                  mask: Any, locked: tuple[str, ...], progress: Callable[[int, dict[str, Any]], None]) -> Any:
    """A ShotTracker that also remembers the controls of every frame it solves (for incremental writes)."""
    from .solve.track import ShotTracker

    class RecordingTracker(ShotTracker):
        last: dict[int, np.ndarray]

        def solve_frame(self, frame: int, *args: Any, **kwargs: Any) -> Any:
            outcome = super().solve_frame(frame, *args, **kwargs)
            self.last[frame] = np.array(outcome.theta, dtype=np.float64)
            return outcome

    tracker = RecordingTracker(rig, cameras, plates, settings, mask=mask, locked=locked, progress=progress)
    tracker.last = {}
    return tracker


def run_track(req: TrackRequest, stdout: TextIO | None = None, stderr: TextIO | None = None) -> TrackSummary:
    """`primitex track`'s work: validate everything, check the plates, solve the shot, write the result JSON.

    The result is rewritten atomically while frames are solved (and whatever is solved is written when a
    later frame fails or the run is interrupted); an earlier result at `req.out` for the same controls and
    keys is resumed from.
    """
    from .camera import CameraError, CameraFile
    from .plates import PlateSequence, format_frames
    from .rig import load_rig
    from .solve.jobs import mask_function
    from .solve.settings import SolveSettings
    from .solve.track import TrackError, TrackResult

    out_s = stdout or sys.stdout
    err_s = stderr or sys.stderr
    frames = sorted(set(req.frames))
    if not frames:
        raise CLIError("--frames is empty")
    rig = load_rig(req.rig)

    # ---- keys, locks ------------------------------------------------------------------------------
    if not req.keys:
        raise TrackError("no key: give at least one keyed frame (--key FRAME=KEY.json)")
    keys = {f: read_params(p, rig, f"key {f}") for f, p in sorted(req.keys.items())}
    outside = [f for f in keys if f not in frames]
    if outside:
        raise TrackError(f"key frame {', '.join(map(str, outside))} ({req.keys[outside[0]]}) is outside the frame "
                         f"range {format_frames(frames)}")
    unknown = [n for n in req.lock if n not in rig.param_names]
    if unknown:
        raise TrackError(f"--lock names unknown control(s) {', '.join(map(repr, unknown))}; the rig's controls are "
                         f"{', '.join(rig.param_names)}")
    if req.lock and set(req.lock) >= set(rig.param_names):
        raise TrackError("--lock locks every control: nothing is left to solve")

    # ---- camera, plates (all checked before any solve) -----------------------------------------------
    cameras = _watched_cameras(CameraFile.load(req.camera))
    plates = PlateSequence(req.plates, frames, req.colorspace)
    plates.check()
    w, h = plates.resolution
    for f in frames:
        cam = cameras.camera(f)
        if cam.resolution != (w, h):
            raise CLIError(f"camera {req.camera} (frame {f}) is {cam.width}x{cam.height} but the plates "
                           f"{plates.pattern.name} are {w}x{h}")
    for f, th in keys.items():
        try:
            cameras.camera(f).check_sees(rig.deform(th), f"the rig at key frame {f}")
        except CameraError as exc:
            raise CameraError(f"camera {req.camera} (frame {f}): {exc}") from None
    # a frame whose camera sees nothing of the rig (posed as its nearest key) cannot be solved: say so now
    blind = []
    posed = {k: rig.deform(th) for k, th in keys.items()}
    for f in frames:
        nearest = min(keys, key=lambda k: (abs(k - f), k))
        try:
            cameras.camera(f).check_sees(posed[nearest])
        except CameraError:
            blind.append(f)
    if blind:
        raise CameraError(f"camera {req.camera} sees none of the rig at frame(s) {format_frames(blind)} (posed as "
                          "the nearest key): check the per-frame world_from_camera overrides")

    # ---- settings ----------------------------------------------------------------------------------
    from dataclasses import replace

    settings = req.settings or SolveSettings()
    if req.levels is not None:
        settings = replace(settings, levels=parse_levels(req.levels))
    if req.jacobian is not None:
        if req.jacobian not in ("analytic", "fd"):
            raise CLIError(f"--jacobian {req.jacobian!r}: use analytic or fd")
        settings = replace(settings, jacobian=req.jacobian)
    if req.solver is not None:
        from .solve.settings import SOLVERS

        if req.solver not in SOLVERS:
            raise CLIError(f"--solver {req.solver!r}: use {', '.join(SOLVERS)}")
        settings = replace(settings, solver=req.solver)
    if req.robust is not None:
        if not req.robust >= 0:
            raise CLIError(f"--robust {req.robust!r}: use 0 (off) or a positive scale, e.g. 0.5")
        settings = replace(settings, robust_c=float(req.robust))
    if req.refine_keys:
        settings = replace(settings, refine_keys=True)

    holder: dict[str, Any] = {}
    mask = mask_function(req.mask, rig, lambda: holder["tracker"]) if req.mask is not None else None

    # ---- an earlier result at --out ---------------------------------------------------------------------
    out = Path(req.out)
    already, old_stats, note = _resumable(out, rig, keys, frames)
    if note:
        print(note, file=err_s)

    # ---- resume ---------------------------------------------------------------------------------------
    # Frames before the first key and after the last are each solved from one key, so a frame there is final
    # as soon as it is solved: of those, the already-solved run that joins the key is kept, and the tracker
    # goes on from its last frame (still anchored to the key). A segment between two keys is kept only when
    # complete, since it is blended from both ends.
    kf = sorted(keys)
    before = [f for f in frames if f < kf[0]][::-1]
    after = [f for f in frames if f > kf[-1]]
    kept: list[int] = []
    for order in (before, after):
        n = 0
        while n < len(order) and order[n] in already:
            n += 1
        kept += order[:n]
    n_segment = 0
    for a, b in zip(kf[:-1], kf[1:], strict=False):
        seg = [f for f in frames if a < f < b]
        if seg and all(f in already for f in seg):
            kept += seg
        else:
            n_segment += len(seg)
    kept.sort()
    track_keys = dict(keys)
    keep = {f: already[f] for f in kept}
    final: dict[int, np.ndarray] = dict(keys)
    stats: dict[int, dict[str, Any]] = {f: {"key": True} for f in keys}
    for f in kept:
        final[f] = already[f]
        stats[f] = {**(old_stats.get(f) or {}), "kept": True}
    if kept:
        print(f"resuming {out}: kept {len(kept)} frame(s) already solved ({format_frames(kept)}); "
              "delete it to solve them again", file=out_s)
    todo = [f for f in frames if f not in final]
    lo, hi = min(track_keys), max(track_keys)
    n_solves = len([f for f in todo if f < lo or f > hi]) + 2 * n_segment

    # ---- solve, writing the result as it grows ---------------------------------------------------------
    last_write = [time.monotonic()]
    dirty = [False]

    def write(result: TrackResult | None = None, force: bool = False) -> None:
        if not (force or (dirty[0] and time.monotonic() - last_write[0] >= WRITE_EVERY_S)):
            return
        res = result or TrackResult(rig.param_names, dict(final), dict(stats), dict(tracker.key_checks),
                                    tracker.refined_camera)
        write_json_atomic(out, res.to_json())
        last_write[0] = time.monotonic()
        dirty[0] = False

    from tqdm import tqdm

    bar = tqdm(total=n_solves, desc="track", unit="frame", file=err_s, disable=not req.progress or n_solves == 0,
               dynamic_ncols=True)

    def on_progress(frame: int, st: dict[str, Any]) -> None:
        cost = st.get("cost") or {}
        valid = st.get("valid_fraction") or {}
        post: dict[str, Any] = {"frame": frame}
        if cost:
            post["cost"] = f"{list(cost.values())[-1]:.3g}"
        if valid:
            post["valid"] = f"{list(valid.values())[-1]:.0%}"
        bar.set_postfix(post, refresh=False)
        bar.update(1)
        tracker = holder["tracker"]
        if (frame < lo or frame > hi) and frame in tracker.last:  # solved from one key: final now
            final[frame] = tracker.last[frame]
            stats[frame] = st
            dirty[0] = True
            write()

    tracker = _make_tracker(rig, cameras, plates, settings, mask, tuple(req.lock), on_progress)
    holder["tracker"] = tracker
    t0 = time.perf_counter()
    cameras.last_frame = None
    try:
        # the key check (and --refine-keys) first, so that its warnings come before the frames
        tracker.prepare_keys(track_keys)
        if settings.refine_keys:
            print(f"refined the camera from the keys ({_refined_text(cameras, tracker.cameras)}); solving through it "
                  f"(written into {out} as 'camera')", file=out_s)
        for w in tracker.key_warnings:
            _err(f"warning: {w}", err_s)
        result = tracker.track(frames, track_keys, already=keep) if todo else None
    except BaseException as exc:
        bar.close()
        n_done = len([f for f in todo if f in final])
        if n_done:
            write(force=True)
            print(f"{out}: kept the {len(final)} frame(s) solved so far ({n_done} in this run); "
                  "run the same command again to resume", file=err_s)
        where = cameras.last_frame
        if isinstance(exc, _user_errors()) and where is not None and f"frame {where}" not in str(exc):
            raise CLIError(f"frame {where}: {exc}") from exc  # name the frame the failure happened at
        raise
    finally:
        bar.close()
        seconds = time.perf_counter() - t0
        try:
            tracker.projector.release()
        except Exception:  # noqa: BLE001 - releasing GL objects must not mask the real error
            pass
    if result is None:
        # nothing left to solve: the keys were still checked (and the camera refined) for the result JSON
        result = TrackResult(rig.param_names, dict(final), dict(stats), dict(tracker.key_checks),
                             tracker.refined_camera)
    for f in kept:  # the tracker marks kept frames its own way ({"kept": True}): keep their earlier stats
        result.frames[f] = final[f]
        result.stats[f] = stats[f]
    result.frames = dict(sorted(result.frames.items()))
    result.stats = dict(sorted(result.stats.items()))
    write(result, force=True)
    solved = [f for f in todo if f in result.frames]
    warnings = {f: ws for f in solved if (ws := _frame_warnings(result.stats.get(f) or {}))}
    return TrackSummary(result, rig, getattr(tracker, "cameras", cameras), plates, settings, out, kept, solved,
                        seconds, warnings, list(tracker.key_warnings),
                        _refined_text(cameras, tracker.cameras) if settings.refine_keys else "")


def _refined_text(given: Any, refined: Any) -> str:
    """What --refine-keys changed in the camera (base camera): focal length, position, rotation."""
    a, b = given.camera(), refined.camera()
    turn = np.degrees(np.arccos(np.clip((np.trace(a.world_from_camera[:3, :3].T @ b.world_from_camera[:3, :3]) - 1) / 2,
                                        -1.0, 1.0)))
    return (f"focal length {100 * (b.fx / a.fx - 1):+.2f}%, moved {1000 * np.linalg.norm(b.position - a.position):.1f} "
            f"mm, turned {turn:.2f} deg")

def _report_track(summary: TrackSummary, out_s: TextIO, err_s: TextIO) -> None:
    if summary.key_warnings:
        _err(f"warning: {len(summary.key_warnings)} key(s) do not line up with their plates or could not be "
             f"checked (see 'keys' in {summary.out})", err_s)
    for f, ws in sorted(summary.warnings.items()):
        for w in ws:
            _err(f"warning: frame {f}: {w}", err_s)
    if summary.warnings:
        _err(f"warning: {len(summary.warnings)} frame(s) solved with warnings (see 'warnings' in the stats of "
             f"{summary.out})", err_s)
    n = len(summary.solved)
    rate = f" in {summary.seconds:.1f} s ({summary.seconds_per_frame:.2f} s/frame)" if n else ""
    print(f"solved {n} frame(s){rate}, kept {len(summary.kept)}, {len(summary.result.frames)} in all; "
          f"wrote {summary.out}", file=out_s)


def cmd_track(args: argparse.Namespace) -> int:
    """`primitex track`: solve a shot from its keys; write the result JSON."""
    check_out(args.out)
    keys: dict[int, Path] = {}
    for spec in args.key or []:
        f, p = parse_key(spec)
        if f in keys:
            raise CLIError(f"--key: frame {f} is keyed twice ({keys[f]} and {p})")
        keys[f] = p
    req = TrackRequest(
        rig=Path(args.rig), camera=Path(args.camera), plates=args.plates, frames=_frames(args.frames), keys=keys,
        out=Path(args.out), levels=parse_levels(args.levels) if args.levels is not None else None,
        mask=Path(args.mask) if args.mask else None,
        lock=tuple(n.strip() for n in (args.lock or "").split(",") if n.strip()),
        jacobian=args.jacobian, solver=args.solver, robust=args.robust, colorspace=args.plate_colorspace,
        progress=not args.no_progress, refine_keys=args.refine_keys,
    )
    summary = run_track(req)
    _report_track(summary, sys.stdout, sys.stderr)
    return 0


# =================================================================================================
# export
# =================================================================================================
def cmd_export(args: argparse.Namespace) -> int:
    """`primitex export`: a result JSON as CSV, Maya .anim or an animated glTF copy of the rig."""
    from .export import export, format_for, load_result
    from .rig import load_rig

    check_out(args.out)
    result = load_result(args.result)
    fmt = format_for(args.out, args.format)
    rig = load_rig(args.rig) if args.rig else None
    path = export(result, fmt, args.out, rig=rig, fps=args.fps, node=args.node)
    print(f"wrote {path} ({fmt}, {len(result.frames)} frames, {len(rig.param_names if rig else result.params)} "
          "controls)")
    return 0


# =================================================================================================
# demo
# =================================================================================================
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


def cmd_demo(args: argparse.Namespace) -> int:
    """`primitex demo`: make a synthetic shot, track it, print its accuracy, write result, exports, previews."""
    out = Path(args.out or DEFAULT_DEMO_DIR)
    n_frames = args.frames if args.frames is not None else (6 if args.quick else 24)
    size = parse_size(args.size) if args.size else ((640, 360) if args.quick else (1280, 720))
    levels = parse_levels(args.levels) if args.levels is not None else ((256, 512) if args.quick else None)
    if n_frames < 2:
        raise CLIError(f"--frames {n_frames}: the demo needs at least 2 frames (a key and one to solve)")
    from .solve.settings import SolveSettings

    levels = levels or SolveSettings().levels
    albedo = 512 if args.quick else 2048
    t_all = time.perf_counter()
    print(f"primitex demo: a synthetic shot of {n_frames} frames at {size[0]}x{size[1]}, pyramid "
          f"{','.join(map(str, levels))}, into {out}", flush=True)
    from .synth.shot import FPS, make_shot

    t0 = time.perf_counter()
    shot = make_shot(out / "shot", n_frames=n_frames, resolution=size, albedo_size=albedo, progress=True)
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
                       keys={shot.first_frame: key_path}, out=result_path, levels=levels)
    summary = run_track(req)
    _report_track(summary, sys.stdout, sys.stderr)

    from .solve.evaluate import accuracy

    rig = summary.rig
    acc = accuracy(rig, summary.result.frames, shot.truth, shot.camera_true, skip={shot.first_frame},
                   camera_tracked=shot.camera)
    print(_demo_table(summary, acc, len(shot.moving)))

    from .export import export, load_result

    res = load_result(result_path)
    written = [result_path]
    for fmt, name in (("csv", "result.csv"), ("anim", "result.anim"), ("gltf", "result.glb")):
        written.append(export(res, fmt, out / name, rig=rig, fps=FPS))
    written += _demo_previews(summary, shot.last_frame, levels, out / "previews")
    (out / "accuracy.json").write_text(json.dumps({**acc, "seconds_per_frame": summary.seconds_per_frame,
                                                   "levels": list(levels), "frames": n_frames,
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


def _demo_previews(summary: TrackSummary, frame: int, levels: Sequence[int], folder: Path) -> list[Path]:
    """Texture previews of `frame` (raw plate, solved controls, tracker's camera) at every level, pink invalid."""
    from .gl.projector import Projector
    from .plates import write_preview

    proj = Projector(summary.rig)
    try:
        proj.set_plate(summary.plates.read_rgb(frame), summary.cameras.camera(frame))
        pyr = proj.pyramid(summary.result.frames[frame], tuple(levels))
    finally:
        proj.release()
    return [write_preview(folder / f"pyramid_{s}.png", tex, srgb=True) for s, tex in pyr.items()]


# =================================================================================================
# parser and entry point
# =================================================================================================
def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the `primitex` command."""
    from . import __version__

    p = _Parser(prog="primitex", description="Markerless facial motion capture: project plates into a rig's "
                "texture space and solve its controls.")
    p.add_argument("--version", action="version", version=f"primitex {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    pr = sub.add_parser("project", help="project one plate into the rig's texture space (float RGBA EXR)",
                        description="Project one plate into the rig's UV space: a float RGBA EXR with alpha = "
                        "validity (and an 8-bit preview with invalid texels pink).")
    pr.add_argument("--rig", required=True, help="rig file: .glb/.gltf, rig JSON or .obj")
    pr.add_argument("--camera", required=True, help="camera JSON")
    pr.add_argument("--plate", required=True, help="plate image (or a pattern like plate.####.exr with --frame)")
    pr.add_argument("--params", help="params JSON of the rig controls (default: the rig's defaults)")
    pr.add_argument("--frame", type=int, help="frame of the camera file's per-frame overrides (default: the plate "
                    "name's trailing frame number when the camera overrides it, else the base camera)")
    pr.add_argument("--plate-colorspace", help="convert the plate from this colourspace to linear (OCIO name)")
    pr.add_argument("--size", type=int, default=1024, help="texture size, a power of two 64..4096 (default 1024)")
    pr.add_argument("--out", required=True, help="output texture, float RGBA .exr")
    pr.add_argument("--preview", help="8-bit preview (.png) with invalid texels pink")
    pr.set_defaults(func=cmd_project)

    tr = sub.add_parser("track", help="solve the rig controls of a plate sequence from keyed frames",
                        description="Solve every frame's rig controls from one or more keyed frames; writes the "
                        "result JSON (rewritten as frames are solved; a rerun resumes).")
    tr.add_argument("--rig", required=True, help="rig file: .glb/.gltf, rig JSON or .obj")
    tr.add_argument("--camera", required=True, help="camera JSON (per-frame overrides for moving cameras)")
    tr.add_argument("--plates", required=True, help="plate pattern, e.g. 'DIR/plate.####.exr'")
    tr.add_argument("--frames", required=True, help="frame range, e.g. 1001-1100, 1001-1100x2, 1001,1005,1010-1020")
    tr.add_argument("--key", action="append", metavar="FRAME=KEY.json",
                    help="a keyed frame and its params JSON (repeat for several keys)")
    tr.add_argument("--levels", help="pyramid texture sizes, coarse to fine (default 256,512,1024,2048)")
    tr.add_argument("--mask", help="texture-space mask: an image or a mask JSON")
    tr.add_argument("--lock", help="comma-separated controls to keep at their key values")
    tr.add_argument("--jacobian", choices=("analytic", "fd"), help="Jacobian: analytic (default) or fd")
    tr.add_argument("--solver", choices=("auto", "gpu", "cpu", "scipy"),
                    help="where the normal equations are summed and LM runs: gpu (compute shader), cpu (numpy), "
                    "scipy (numpy + scipy's MINPACK, the reference); auto (default): gpu on a hardware GPU, cpu on "
                    "llvmpipe")
    tr.add_argument("--robust", type=float, metavar="C",
                    help="robust texel weights 1/sqrt(1 + r^2/C^2) (off by default; 0.5 for lit rigs whose shading "
                    "changes on moving lips: docs/accuracy.md)")
    tr.add_argument("--plate-colorspace", help="convert plates from this colourspace to linear (OCIO name)")
    tr.add_argument("--refine-keys", action="store_true",
                    help="line the keys up with their plates first: refine the camera (position, rotation, focal "
                         "length) from the keys' outlines and eye and mouth openings against the plates' edges, "
                         "solve through it and write it into the result ('camera')")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.add_argument("--out", required=True, help="result JSON")
    tr.set_defaults(func=cmd_track)

    ex = sub.add_parser("export", help="export a result JSON as CSV, Maya .anim or an animated glTF",
                        description="Export a result JSON: csv (frame,<param>...), anim (Maya animImport curves) "
                        "or gltf (a copy of the rig with its morph-target weights animated).")
    ex.add_argument("result", help="result JSON written by primitex track")
    ex.add_argument("--format", choices=("csv", "anim", "gltf"), help="output format (default: from --out's "
                    "extension)")
    ex.add_argument("--rig", help="the rig the result was solved with (needed for gltf; for anim it marks rigid "
                    "rotate/translate controls as angular/linear)")
    ex.add_argument("--fps", type=float, default=24.0, help="frames per second (default 24)")
    ex.add_argument("--node", default="primitex_rig", help="Maya node the .anim curves drive (default primitex_rig)")
    ex.add_argument("--out", required=True, help="output file (.csv, .anim, .glb or .gltf)")
    ex.set_defaults(func=cmd_export)

    de = sub.add_parser("demo", help="make a synthetic shot, track it and report its accuracy",
                        description="The main job on built-in data: a synthetic shot, tracked from its first "
                        "frame's key with a deliberately wrong camera; prints the accuracy against the truth and "
                        "writes the result, exports and texture previews.")
    de.add_argument("--out", help=f"output folder (default ./{DEFAULT_DEMO_DIR})")
    de.add_argument("--frames", type=int, help="frames in the shot (default 24; --quick 6)")
    de.add_argument("--size", help="plate size WxH (default 1280x720; --quick 640x360)")
    de.add_argument("--levels", help="pyramid sizes (default 256,512,1024,2048; --quick 256,512)")
    de.add_argument("--quick", action="store_true", help="a small, fast run (smoke test)")
    de.set_defaults(func=cmd_demo)

    se = sub.add_parser("serve", help="run the service: REST API, event stream and status page",
                        description="Run the Primitex service (docs/api.md) under uvicorn: sessions, plates, keys, "
                        "solves on a pool of worker processes, events as SSE, results. GET /health answers when ready; "
                        "API docs at /docs.")
    se.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    se.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    se.add_argument("--data-dir", default="primitex-data", help="where sessions, results and the event log are kept "
                    "(default ./primitex-data)")
    se.add_argument("--workers", type=int, help="solve workers (default: one per GPU, on llvmpipe cores // 2)")
    se.add_argument("--backend", choices=("local", "ray"), default="local", help="where segments solve: local "
                    "process pool (default) or a Ray cluster")
    se.add_argument("--ray-address", help="Ray cluster address for --backend ray (default: start or find one)")
    se.add_argument("--token", help="require 'Authorization: Bearer TOKEN' on every route but /health "
                    "(default: $PRIMITEX_TOKEN, else none)")
    se.add_argument("--allow-root", action="append", default=[], metavar="DIR",
                    help="a folder referenced rigs, cameras and plates may come from (repeat for several)")
    se.add_argument("--max-upload-mb", type=int, default=2048, help="largest uploaded file in MiB (default 2048)")
    se.add_argument("--no-resume", action="store_true", help="leave interrupted solves interrupted at startup "
                    "(the next solve call resumes them)")
    se.add_argument("--demo", action="store_true", help="create a synthetic demo session and start solving it")
    se.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    se.set_defaults(func=cmd_serve)
    return p


def cmd_serve(args: argparse.Namespace) -> int:
    """`primitex serve`: run the service until interrupted."""
    from .api.config import ServiceConfig
    from .api.server import serve

    if not 0 < args.port < 65536:
        raise CLIError(f"--port {args.port}: expected 1..65535")
    if args.workers is not None and args.workers < 1:
        raise CLIError(f"--workers {args.workers}: at least 1")
    if args.max_upload_mb < 1:
        raise CLIError(f"--max-upload-mb {args.max_upload_mb}: at least 1")
    for root in args.allow_root:
        if not Path(root).is_dir():
            raise CLIError(f"--allow-root {root}: not a folder")
    if args.backend == "ray":
        try:
            from .api.backends import ray as _ray  # noqa: F401
        except ImportError as exc:
            raise CLIError(f"--backend ray is not available ({exc}); use --backend local") from None
    from .api import lock

    data_dir = Path(args.data_dir).expanduser()
    if data_dir.exists() and not data_dir.is_dir():
        raise CLIError(f"--data-dir {args.data_dir}: not a folder")
    try:
        lock.acquire(data_dir)  # one server per data dir: a second one exits here, touching nothing
    except lock.DataDirLocked as exc:
        raise CLIError(str(exc)) from None
    except OSError as exc:
        raise CLIError(f"--data-dir {args.data_dir}: cannot use it ({exc.strerror or exc})") from None
    opts = {"address": args.ray_address} if args.backend == "ray" and args.ray_address else {}
    config = ServiceConfig.from_env(data_dir=Path(args.data_dir), workers=args.workers, backend=args.backend,
                                    backend_opts=opts, token=args.token, allow_roots=list(args.allow_root),
                                    max_upload_mb=args.max_upload_mb, demo=args.demo, resume=not args.no_resume)
    serve(config, host=args.host, port=args.port, log_level=args.log_level)
    return 0


def _unexpected(exc: BaseException) -> None:
    tb = traceback.extract_tb(exc.__traceback__)
    where = ""
    if tb:
        last = tb[-1]
        try:
            fname = str(Path(last.filename).relative_to(Path(__file__).resolve().parents[1]))
        except ValueError:
            fname = last.filename
        where = f" at {fname}:{last.lineno} in {last.name}"
    _err(f"primitex: unexpected error: {type(exc).__name__}: {exc}")
    _err(f"  ({where.strip() or 'no location'}; set PRIMITEX_DEBUG=1 for the full traceback)")
    if os.environ.get("PRIMITEX_DEBUG"):
        traceback.print_exception(exc)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `primitex` command; returns the exit status (0 ok, 2 bad input, 1 unexpected failure)."""
    parser = build_parser()
    try:
        args = parser.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0) if isinstance(exc.code, int | None) else 2
    except CLIError as exc:
        _err(str(exc))
        return 2
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return 2
    name = f"primitex {args.command}"
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        _err(f"{name}: interrupted")
        return 130
    except Exception as exc:  # noqa: BLE001 - the one place every failure becomes a message and a status
        if isinstance(exc, _user_errors()):
            _err(f"{name}: error: {exc}")
            return 2
        if isinstance(exc, OSError) and exc.errno in (errno.ENOENT, errno.EACCES, errno.EISDIR, errno.ENOTDIR,
                                                       errno.ENOSPC, errno.EROFS):
            what = f"{exc.filename}: " if exc.filename else ""
            _err(f"{name}: error: {what}{exc.strerror or exc}")
            return 2
        from .gl.context import GLContextError

        if isinstance(exc, GLContextError):
            _err(f"{name}: error: no usable OpenGL: {exc}")
            return 1
        _unexpected(exc)
        return 1


__all__ = ["CLIError", "TrackRequest", "TrackSummary", "build_parser", "main", "parse_key", "parse_levels",
           "read_params", "run_track", "write_json_atomic"]
