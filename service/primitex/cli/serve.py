"""`primitex serve`: the service (docs/api.md) under uvicorn until interrupted."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import CLIError

HELP = "run the service: REST API, event stream and status page"
DESCRIPTION = ("Run the Primitex service (docs/api.md) under uvicorn: sessions, plates, keys, "
               "solves on a pool of worker processes, events as SSE, results. GET /health answers when ready; "
               "API docs at /docs.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `serve` command's arguments."""
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    parser.add_argument("--data-dir", default="primitex-data",
                        help="where sessions, results and the event log are kept (default ./primitex-data)")
    parser.add_argument("--workers", type=int, help="solve workers (default: one per GPU, on llvmpipe cores // 2)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local", help="where segments solve: local "
                    "process pool (default) or a Ray cluster")
    parser.add_argument("--ray-address", help="Ray cluster address for --backend ray (default: start or find one)")
    parser.add_argument("--token", help="require 'Authorization: Bearer TOKEN' on every route but /health "
                    "(default: $PRIMITEX_TOKEN, else none)")
    parser.add_argument("--allow-root", action="append", default=[], metavar="DIR",
                    help="a folder referenced rigs, cameras and plates may come from (repeat for several)")
    parser.add_argument("--max-upload-mb", type=int, default=2048, help="largest uploaded file in MiB (default 2048)")
    parser.add_argument("--no-resume", action="store_true", help="leave interrupted solves interrupted at startup "
                    "(the next solve call resumes them)")
    parser.add_argument("--demo", action="store_true", help="create a synthetic demo session and start solving it")
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))


def run(args: argparse.Namespace) -> int:
    """`primitex serve`: run the service until interrupted."""
    from ..api.config import ServiceConfig
    from ..api.server import serve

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
            from ..api.backends import ray as _ray  # noqa: F401
        except ImportError as exc:
            raise CLIError(f"--backend ray is not available ({exc}); use --backend local") from None
    from ..api import lock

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
