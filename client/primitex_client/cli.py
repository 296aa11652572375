"""`primitex-client`: farm tasks against a Primitex service (solve, status, result).

Exit status: 0 ok, 1 unexpected error, 2 bad input (arguments, files, or a request the server rejected),
3 server unreachable (after retries), 4 solve failed or cancelled, 5 not authorised (token), 130 interrupted
(Ctrl-C), 143 terminated (SIGTERM). Every failure prints one line on stderr starting ``primitex-client: error:``.
Progress goes to stdout, one flushed line per event, every line starting ``primitex: ``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from ._client import DEFAULT_URL, Client, __version__
from ._errors import (
    APIError,
    AuthenticationError,
    ConnectionFailed,
    InputError,
    NotFoundError,
    PrimitexError,
    ServiceUnavailableError,
    SolveFailed,
)
from ._frames import format_frames, parse_frames, plate_path
from ._models import FrameResult
from ._retry import Retry
from ._session import RESULT_FORMATS, Session, SolveRun

EXIT_OK = 0
EXIT_UNEXPECTED = 1
EXIT_BAD_INPUT = 2
EXIT_UNREACHABLE = 3
EXIT_SOLVE_FAILED = 4
EXIT_AUTH = 5
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

EXIT_CODES_HELP = """exit status:
  0    success
  1    unexpected error (a bug, or a server error 500)
  2    bad input: arguments, missing or unreadable files, or a request the server rejected (400/403/404/409/413/422)
  3    server unreachable: no connection, timeouts or 502/503/504 for longer than --retry-time
  4    the solve failed or was cancelled, or frames were left unsolved
  5    not authorised: the server wants a token (--token or PRIMITEX_TOKEN) or rejected it (401)
  130  interrupted (Ctrl-C); 143 terminated (SIGTERM); the server's solve goes on, a re-run reattaches

environment: PRIMITEX_SERVER (default --server), PRIMITEX_TOKEN (default --token)"""

PROGRESS_HELP = """progress lines on stdout (one per solved frame, flushed; the format is stable):
  primitex: frame 1042 solved (41/100, 41%) cost=0.0123 valid=0.93 t=1.21s"""


class UsageError(InputError):
    """A bad command line (exit 2)."""


class _Terminated(BaseException):
    """SIGTERM arrived (exit 143)."""


class _Parser(argparse.ArgumentParser):
    """argparse whose errors become one-line UsageErrors instead of usage text and exit 2."""

    def error(self, message: str) -> NoReturn:  # type: ignore[override]
        """Raise instead of exiting."""
        raise UsageError(f"{message} (see {self.prog} --help)")


def say(line: str) -> None:
    """One progress line on stdout, flushed at once so that farm log viewers see it live."""
    print(f"primitex: {line}", flush=True)


def err(line: str) -> None:
    """One error line on stderr."""
    print(f"primitex-client: error: {line}", file=sys.stderr, flush=True)


# ---- parsing ---------------------------------------------------------------------------------------------------
MIN_LEVEL, MAX_LEVEL = 64, 4096  # the service's texture sizes (docs/api.md: levels)


def parse_levels(values: Sequence[str] | None) -> list[int] | None:
    """`--levels 256,512` or `--levels 256 512` as a list of ints."""
    if not values:
        return None
    out: list[int] = []
    for v in values:
        for part in str(v).replace(",", " ").split():
            try:
                n = int(part)
            except ValueError:
                raise UsageError(f"--levels: {part!r} is not an integer (e.g. --levels 256,512,1024)") from None
            if not MIN_LEVEL <= n <= MAX_LEVEL or n & (n - 1):
                raise UsageError(f"--levels: {n} is not a texture size (a power of two from {MIN_LEVEL} to "
                                 f"{MAX_LEVEL})")
            out.append(n)
    if not out:
        raise UsageError("--levels: no level given")
    if any(b <= a for a, b in zip(out, out[1:], strict=False)):
        raise UsageError(f"--levels {','.join(map(str, out))}: sizes must increase (coarse to fine)")
    return out


def read_key(spec: str) -> tuple[int, dict[str, float]]:
    """`--key 1001=KEY.json`: the frame and the params JSON (a result JSON works too: its frame is used)."""
    frame_s, sep, path_s = spec.partition("=")
    if not sep or not path_s:
        raise UsageError(f"--key {spec!r}: expected FRAME=KEY.json, e.g. --key 1001=key.json")
    try:
        frame = int(frame_s)
    except ValueError:
        raise UsageError(f"--key {spec!r}: frame {frame_s!r} is not an integer") from None
    path = Path(path_s).expanduser()
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"--key {frame}: key file not found: {path}") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"--key {frame}: {path} is not readable JSON: {exc}") from None
    if isinstance(doc, dict) and isinstance(doc.get("frames"), dict) and isinstance(doc.get("params"), list):
        if str(frame) not in doc["frames"]:
            raise InputError(f"--key {frame}: {path} is a result JSON without frame {frame}")
        doc = doc["frames"][str(frame)]
    if not isinstance(doc, dict):
        raise InputError(f"--key {frame}: {path} is not a params JSON object ({{\"control\": value}})")
    params: dict[str, float] = {}
    for k, v in doc.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise InputError(f"--key {frame}: {path}: control {k!r} is not a finite number ({v!r})")
        params[str(k)] = float(v)
    return frame, params


def solve_span(chunk: Sequence[int], keys: Sequence[int], shot: Sequence[int] | None = None) -> list[int]:
    """The frames to solve so that every frame of `chunk` gets solved: the chunk widened to its bounding keys.

    Tracking runs from keys, so a chunk needs the frames between it and the key before it (or the key after
    it, before the first key; both keys around it when it lies between two). Frames come from `shot` when
    given (e.g. a stepped 1001-1100x2), else every frame in the widened range. Keys are included.
    """
    c = sorted(set(chunk))
    k = sorted(set(keys))
    if not k:
        return c
    lo = max((x for x in k if x <= c[0]), default=c[0])
    hi = min((x for x in k if x >= c[-1]), default=c[-1])
    if shot is not None:
        fill = {f for f in shot if lo <= f <= hi}
    else:
        fill = set(range(lo, c[0])) | set(range(c[-1] + 1, hi + 1))
    return sorted(fill | set(c) | {x for x in k if lo <= x <= hi})


# ---- commands --------------------------------------------------------------------------------------------------
def _client(args: argparse.Namespace) -> Client:
    """A Client from the common options."""
    if args.retry_time < 0 or args.timeout <= 0:
        raise UsageError("--timeout must be positive and --retry-time non-negative")
    retry = Retry(total_s=args.retry_time, stream_total_s=max(args.retry_time, args.reconnect_time))
    return Client(args.server, token=args.token, timeout=args.timeout, retry=retry)


def _progress_line(run: SolveRun, r: FrameResult, chunk: set[int] | None) -> str:
    """`frame 1042 solved (41/100, 41%) cost=0.0123 valid=0.93 t=1.21s`."""
    total = max(run.total, run.done)
    pct = int(100 * run.done / total) if total else 100
    parts = [f"frame {r.frame} solved ({run.done}/{total}, {pct}%)"]
    if r.cost is not None:
        parts.append(f"cost={r.cost:.4g}")
    if r.valid_fraction is not None:
        parts.append(f"valid={r.valid_fraction:.2f}")
    if r.time_s is not None:
        parts.append(f"t={r.time_s:.2f}s")
    if chunk is not None and r.frame not in chunk:
        parts.append("(outside this chunk: needed to reach it from its key)")
    warnings = r.stats.get("warnings") if isinstance(r.stats, dict) else None
    if warnings:
        parts.append(f"warnings={len(warnings)}")
    return " ".join(parts)


def _ensure_plates(s: Session, args: argparse.Namespace, frames: list[int]) -> None:
    """Upload (or reference) the plates of `frames`, skipping what the server already has."""
    info = s.info
    have = set(parse_frames(info.plates["frames"])) if info.plates and info.plates.get("frames") else set()
    main_plates = args.plates[0]
    if args.reference:
        pattern = os.path.abspath(os.path.expanduser(main_plates))
        real = os.path.join(os.path.realpath(os.path.dirname(pattern)), os.path.basename(pattern))
        same = (info.plates is not None and info.plates.get("pattern") in (pattern, real)
                and info.plates.get("layer") == args.plate_layer)
        if same and set(frames) <= have:
            say(f"plates: {len(frames)} referenced already ({main_plates})")
            return
        want = sorted(set(frames) | (have if same else set()))
        s.add_plates(pattern, frames=want, reference=True, colorspace=args.colorspace, layer=args.plate_layer)
        say(f"plates: referenced {len(want)} frame(s) {format_frames(want)} at {pattern}")
        return
    counts = {"uploaded": 0, "skipped": 0}

    def on_upload(frame: int, path: Path, what: str) -> None:
        counts[what] += 1
        if what == "uploaded" and not args.quiet:
            say(f"plate {frame} uploaded ({path.name})")

    s.add_plates(main_plates, frames=frames, on_upload=on_upload, layer=args.plate_layer)
    say(f"plates: {counts['uploaded']} uploaded, {counts['skipped']} unchanged")


def view_names(n: int) -> list[str]:
    """The names of the views after the first --camera/--plates pair: view2, view3, ... (as `primitex track`)."""
    return [f"view{i}" for i in range(2, n + 1)]


def _ensure_views(s: Session, args: argparse.Namespace, frames: list[int]) -> None:
    """Make the session's views those of the command line: the second --camera/--plates pair is view2, the third
    view3...; --view-weight gives each its weight (main's first). A view the command does not name is an error
    (it would be solved too), not removed."""
    cameras, patterns = list(args.camera), list(args.plates)
    weights = list(args.view_weight) if args.view_weight else [1.0] * len(cameras)
    names = view_names(len(cameras))
    try:
        views = {v.name: v for v in s.views()}
    except NotFoundError:
        if len(cameras) == 1 and not args.view_weight:
            return  # a server without views: a single camera needs none
        raise
    extra = sorted(set(views) - {"main", *names})
    if extra:
        raise InputError(f"session {s.name} has view(s) {', '.join(extra)} that this command does not name (they "
                         f"would be solved too): give {len(views)} --camera/--plates pairs, remove them, or use "
                         "another --name")
    if views.get("main") is not None and views["main"].weight != weights[0]:
        s.add_view("main", weight=weights[0])
        say(f"view main: weight {weights[0]:g}")
    for name, cam, pattern, w in zip(names, cameras[1:], patterns[1:], weights[1:], strict=True):
        counts = {"uploaded": 0, "skipped": 0}

        def on_upload(frame: int, path: Path, what: str, name: str = name, counts: dict[str, int] = counts) -> None:
            counts[what] += 1
            if what == "uploaded" and not args.quiet:
                say(f"view {name}: plate {frame} uploaded ({path.name})")

        s.add_view(name, camera=cam, plates=pattern, frames=frames, weight=w, reference=args.reference,
                   colorspace=args.colorspace if args.reference else None, layer=args.plate_layer,
                   on_upload=on_upload)
        how = ("referenced" if args.reference else
               f"plates {counts['uploaded']} uploaded, {counts['skipped']} unchanged")
        say(f"view {name}: {cam} with {pattern} ({how}), weight {w:g}")


def _ensure_keys(s: Session, keys: dict[int, dict[str, float]]) -> None:
    """Set the keys that differ from the server's (an unchanged key is not sent again)."""
    current = s.keys() if keys else {}
    for frame, params in sorted(keys.items()):
        old = current.get(frame)
        if old is not None and set(old) == set(params) and all(abs(old[k] - v) <= 1e-9 for k, v in params.items()):
            continue
        s.set_key(frame, params)
        say(f"key {frame} set ({len(params)} control(s))")


def _check_view_args(args: argparse.Namespace) -> None:
    """One --plates per --camera, and --view-weight once per view (or not at all), each a number >= 0."""
    if len(args.camera) != len(args.plates):
        raise UsageError(f"--camera is given {len(args.camera)} time(s) but --plates {len(args.plates)}: give one "
                         "--plates per --camera, in the same order (one pair per view)")
    if args.view_weight is not None:
        if len(args.view_weight) != len(args.camera):
            raise UsageError(f"--view-weight is given {len(args.view_weight)} time(s) for {len(args.camera)} "
                             "view(s): give one per --camera, in the same order, or none")
        for i, w in enumerate(args.view_weight):
            if not math.isfinite(w) or w < 0 or (i == 0 and w == 0):
                raise UsageError(f"--view-weight {w!r} (view {i + 1}): use a weight >= 0 (above 0 for the first "
                                 "view)")


def cmd_solve(args: argparse.Namespace) -> int:
    """Create or reuse the session, send plates and keys, solve the frames, write the result."""
    chunk = parse_frames(args.frames)
    shot = parse_frames(args.shot_frames) if args.shot_frames else None
    levels = parse_levels(args.levels)
    keys = dict(read_key(k) for k in args.key or [])
    settings = None
    if args.settings:
        try:
            settings = json.loads(args.settings)
        except ValueError as exc:
            raise UsageError(f"--settings is not JSON: {exc}") from None
        if not isinstance(settings, dict):
            raise UsageError("--settings must be a JSON object, e.g. '{\"max_nfev\": 6}'")
    if args.refine_keys:
        settings = {**(settings or {}), "refine_keys": True}
    if args.no_refine_views:
        settings = {**(settings or {}), "refine_views": False}
    if args.refine_views_as is not None:
        settings = {**(settings or {}), "refine_views_as": args.refine_views_as}
    if args.refine_frames is not None:  # implies --refine-keys; the server checks the range (0 to 50)
        settings = {**(settings or {}), "refine_keys": True, "refine_frames": args.refine_frames}
    lock = [x for item in args.lock or [] for x in item.split(",") if x]
    _check_view_args(args)
    if not args.reference:
        missing = [str(p) for pattern in args.plates for f in sorted(set(chunk) | set(keys))
                   if not (p := plate_path(pattern, f)).is_file()]
        if missing:
            more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
            raise InputError(f"{len(missing)} plate file(s) missing: {', '.join(missing[:3])}{more}")
    with _client(args) as c:
        s = c.create_session(args.name, args.rig, args.camera[0], reference=args.reference, rig_files=args.rig_file)
        say(f"session {s.name} ({s.id}) {'created' if s.created else 'reused'} on {c.base_url}")
        all_keys = sorted(set(keys) | set(s.info.keys))
        span = solve_span(chunk, all_keys, shot)
        if not args.reference:
            for pattern in args.plates:
                missing = [f for f in span if not plate_path(pattern, f).is_file()]
                if missing:
                    raise InputError(f"frames {format_frames(chunk)} are solved from key(s) "
                                     f"{format_frames(all_keys)}, which needs plates {format_frames(missing)}: "
                                     f"missing {plate_path(pattern, missing[0])}")
        plates_frames = sorted(set(span) | set(shot or ()) if args.reference else span)
        _ensure_keys(s, keys)  # keys first: a bad one (unknown control, out of range) fails before any upload
        _ensure_plates(s, args, plates_frames)
        # every view needs a plate for each of main's frames (those of earlier runs too)
        main_frames = (s.refresh().plates or {}).get("frames")
        _ensure_views(s, args, sorted(parse_frames(main_frames)) if main_frames else plates_frames)
        if not all_keys:
            raise InputError(f"session {s.name} has no key: give one with --key FRAME=KEY.json")
        run = s.solve(frames=span, levels=levels, resolve=args.resolve, lock=lock, settings=settings)
        for other in run.waited_on:
            say(f"waiting for solve {other} of {s.name} (another task's) to finish first")
        mine = run.solve
        if mine is not None:
            say(f"solve {mine.id}: frames {format_frames(span)}: {run.total - run.kept} to solve, {run.kept} kept")
        chunk_set = set(chunk) if set(span) != set(chunk) else None
        for r in run:
            say(_progress_line(run, r, chunk_set))
        result = s.result("json")
        solved = set(result.get("frames", {})) | {str(k) for k in all_keys}
        unsolved = [f for f in chunk if str(f) not in solved]
        if unsolved:
            raise SolveFailed(f"solve of {s.name} ended but frames {format_frames(unsolved)} have no result")
        final = run.solve
        if args.out:
            from ._session import subset_result, write_bytes_atomic

            sub = subset_result(result, chunk)
            write_bytes_atomic(args.out, (json.dumps(sub, indent=1) + "\n").encode())
        where = f" -> {args.out}" if args.out else ""
        sid = f"solve {final.id} " if final is not None else ""
        say(f"done {s.name} {sid}frames {format_frames(chunk)}: {len(run.results)} solved while this ran, "
            f"{run.kept} kept from before{where}")
    return EXIT_OK


def cmd_status(args: argparse.Namespace) -> int:
    """Print a session's state in one line (or its JSON)."""
    with _client(args) as c:
        info = c.session_info(args.name)
        if args.json:
            print(json.dumps(info.raw, indent=1), flush=True)
            return EXIT_OK
        plates = info.plates or {}
        p = info.progress
        line = (f"{info.name} id={info.id} state={info.state} solved={p.solved}/{p.total} "
                f"solve={p.solve_id if p.solve_id is not None else '-'} "
                f"keys={format_frames(info.keys) if info.keys else '-'} "
                f"plates={plates.get('frames') or '-'} last_event={info.last_event_id}")
        if info.error:
            line += f" error={json.dumps(info.error)}"
        say(line)
    return EXIT_OK


def cmd_result(args: argparse.Namespace) -> int:
    """Download the result JSON or an export (csv, anim, gltf, usd) to a file or stdout."""
    frames = parse_frames(args.frames) if args.frames else None
    if frames is not None and args.format != "json":
        raise UsageError("--frames applies to --format json only")
    with _client(args) as c:
        s = c.session(args.name)
        if args.out == "-":
            if args.format == "json":
                from ._session import subset_result

                res = s.result("json")
                sys.stdout.write(json.dumps(subset_result(res, frames) if frames else res, indent=1) + "\n")
            else:
                sys.stdout.buffer.write(s.result(args.format))
            sys.stdout.flush()
            return EXIT_OK
        out = s.save_result(args.out, args.format, frames=frames)
        print(f"primitex: result of {s.name} ({args.format}) -> {out}", file=sys.stderr, flush=True)
    return EXIT_OK


# ---- parser and main -------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """The argument parser (common connection options on every command)."""
    common = argparse.ArgumentParser(add_help=False)
    g = common.add_argument_group("connection")
    g.add_argument("--server", default=os.environ.get("PRIMITEX_SERVER") or DEFAULT_URL,
                   help="service URL (default: PRIMITEX_SERVER or %(default)s)")
    g.add_argument("--token", default=None, help="bearer token (default: PRIMITEX_TOKEN)")
    g.add_argument("--timeout", type=float, default=30.0, help="seconds per request (default %(default)s)")
    g.add_argument("--retry-time", type=float, default=60.0,
                   help="seconds to keep retrying a request on connection errors/502/503/504 (default %(default)s)")
    g.add_argument("--reconnect-time", type=float, default=300.0,
                   help="seconds the event stream keeps reconnecting, e.g. across a server restart "
                        "(default %(default)s)")
    fmt = argparse.RawDescriptionHelpFormatter
    parser = _Parser(prog="primitex-client", description="Farm tasks against a Primitex service.",
                     epilog=f"{EXIT_CODES_HELP}\n\n{PROGRESS_HELP}", formatter_class=fmt)
    parser.add_argument("--version", action="version", version=f"primitex-client {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("solve", parents=[common], formatter_class=fmt,
                       help="solve frames of a shot (idempotent: a re-run reuses the session and kept frames)",
                       description="Create or reuse the session NAME, send its plates and keys, solve --frames and "
                                   "write their result. Running the same command again re-solves nothing already "
                                   "solved. A chunk (e.g. 1041-1050 of a shot keyed at 1001) also solves the frames "
                                   "between it and its key.",
                       epilog=f"{EXIT_CODES_HELP}\n\n{PROGRESS_HELP}")
    p.add_argument("--name", required=True, help="session name ([A-Za-z0-9._-], unique on the server)")
    p.add_argument("--rig", required=True, help="rig file (.glb/.gltf, rig .json or .obj)")
    p.add_argument("--camera", required=True, action="append",
                   help="camera JSON; repeat it with --plates for several views (stereo or witness cameras), in the "
                        "same order as primitex track (the second pair is the session's view 'view2', ...)")
    p.add_argument("--plates", required=True, action="append",
                   help="plate pattern, e.g. 'plates/plate.####.exr' (or %%04d, @); one per --camera, in order")
    p.add_argument("--view-weight", type=float, action="append", metavar="W",
                   help="each view's weight in the cost, once per --camera in the same order (default 1 each; 0 "
                        "leaves a view out of the solve)")
    p.add_argument("--frames", required=True, help="frames this task must solve: 1001-1100, 1001-1100x2, 1001,1005")
    p.add_argument("--shot-frames", default=None,
                   help="the shot's whole frame range (stepped shots, and the plates to reference in chunked jobs)")
    p.add_argument("--key", action="append", metavar="FRAME=KEY.json", help="a key (params JSON); repeatable")
    p.add_argument("--levels", nargs="+", metavar="N", help="pyramid sizes, e.g. 256,512,1024,2048")
    p.add_argument("--reference", action="store_true",
                   help="send paths on shared storage (under the server's --allow-root) instead of uploading")
    p.add_argument("--colorspace", default=None, help="plate colourspace (with --reference)")
    p.add_argument("--plate-layer", default=None, metavar="NAME",
                   help="the plates' layer in multi-layer EXRs (diffuse for diffuse.R, diffuse.G, diffuse.B)")
    p.add_argument("--rig-file", action="append", default=[], metavar="FILE",
                   help="an extra file the rig refers to (found automatically for rig JSON, OBJ targets, .gltf)")
    p.add_argument("--lock", action="append", metavar="NAMES", help="controls to keep fixed, comma-separated")
    p.add_argument("--settings", default=None, help="solve settings as JSON, e.g. '{\"max_nfev\": 6}'")
    p.add_argument("--refine-keys", action="store_true",
                   help="line the keys up with their plates first: the server refines the camera from them and "
                        "solves through it (the result's 'camera'), as primitex track --refine-keys")
    p.add_argument("--no-refine-views", action="store_true",
                   help="with several views: solve through the camera files as given, as primitex track "
                        "--no-refine-views (by default the server refines every view's camera from the keys)")
    p.add_argument("--refine-views-as", choices=("rig", "each"), default=None,
                   help="with several views: refine their cameras each on its own (the server's default) or as "
                        "one rig, as primitex track --refine-views-as")
    p.add_argument("--refine-frames", type=int, metavar="N", default=None,
                   help="with --refine-keys (implied): the server then tracks N frames next to each key and refines "
                        "the camera again from the keys and those frames, as primitex track --refine-frames N")
    p.add_argument("--resolve", action="store_true", help="solve again frames that are already solved")
    p.add_argument("--out", default=None, help="write the result JSON of --frames here (atomically)")
    p.add_argument("--quiet", action="store_true", help="no line per uploaded plate")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("status", parents=[common], help="one line: a session's state and progress",
                       epilog=EXIT_CODES_HELP, formatter_class=fmt)
    p.add_argument("name", metavar="NAME", help="session name or id")
    p.add_argument("--json", action="store_true", help="print the Session object as JSON")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("result", parents=[common], help="download the result JSON or an export",
                       epilog=EXIT_CODES_HELP, formatter_class=fmt)
    p.add_argument("name", metavar="NAME", help="session name or id")
    p.add_argument("--format", choices=RESULT_FORMATS, default="json",
                   help="json (default), csv, anim, gltf or usd (.usdc)")
    p.add_argument("--out", required=True, help="output file ('-' for stdout)")
    p.add_argument("--frames", default=None, help="only these frames (json)")
    p.set_defaults(func=cmd_result)
    return parser


def exit_code(exc: BaseException) -> int:
    """The exit status for an error (see the module docstring)."""
    if isinstance(exc, AuthenticationError):
        return EXIT_AUTH
    if isinstance(exc, ConnectionFailed | ServiceUnavailableError):
        return EXIT_UNREACHABLE
    if isinstance(exc, SolveFailed):
        return EXIT_SOLVE_FAILED
    if isinstance(exc, InputError):
        return EXIT_BAD_INPUT
    if isinstance(exc, APIError) and exc.status is not None and 400 <= exc.status < 500:
        return EXIT_BAD_INPUT
    if isinstance(exc, APIError) and exc.status in (502, 504):
        return EXIT_UNREACHABLE
    return EXIT_UNEXPECTED


def _one_line(text: object) -> str:
    """Collapse a message to one line."""
    return " ".join(str(text).split())


def main(argv: Sequence[str] | None = None) -> int:
    """Run `primitex-client`; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:  # --help, --version
        return int(exc.code) if isinstance(exc.code, int) else EXIT_OK
    except UsageError as exc:
        err(_one_line(exc.message))
        return EXIT_BAD_INPUT
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return EXIT_BAD_INPUT

    def on_term(signum: int, frame: object) -> None:
        raise _Terminated()

    old = None
    try:
        old = signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread
        pass
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        err("interrupted (the server's solve goes on; run the command again to reattach)")
        return EXIT_INTERRUPTED
    except _Terminated:
        err("terminated (the server's solve goes on; run the command again to reattach)")
        return EXIT_TERMINATED
    except PrimitexError as exc:
        code = exit_code(exc)
        kind = {EXIT_BAD_INPUT: "bad input", EXIT_UNREACHABLE: "server unreachable", EXIT_SOLVE_FAILED: "solve failed",
                EXIT_AUTH: "not authorised", EXIT_UNEXPECTED: "server error"}[code]
        err(f"{kind}: {_one_line(exc)}")
        return code
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        err(f"bad input: {where}{exc.strerror or exc}")
        return EXIT_BAD_INPUT
    except Exception as exc:  # noqa: BLE001 - the one place any failure becomes a line and a status
        err(f"unexpected: {type(exc).__name__}: {_one_line(exc)} (a bug in primitex-client?)")
        if os.environ.get("PRIMITEX_DEBUG"):
            import traceback

            traceback.print_exception(exc)
        return EXIT_UNEXPECTED
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


if __name__ == "__main__":
    sys.exit(main())
