"""Run the service under uvicorn (what `primitex serve` does)."""

from __future__ import annotations

import logging
import signal
from types import FrameType

from .config import ServiceConfig


def serve(config: ServiceConfig, host: str = "127.0.0.1", port: int = 8000, log_level: str = "info") -> None:
    """Start uvicorn with the app on host:port until interrupted."""
    import uvicorn

    from .app import create_app

    logging.basicConfig(level=getattr(logging, log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    app = create_app(config)
    # uvicorn re-raises the SIGTERM it stopped on once it is done; with the default action that kills the process
    # before atexit runs, so multiprocessing never unlinks the worker queues' semaphores and its resource tracker
    # warns about "leaked semaphore objects". As an exception instead, the process exits normally (status 143).
    signal.signal(signal.SIGTERM, _exit_on_signal)
    uvicorn.run(app, host=host, port=port, log_level=log_level, timeout_graceful_shutdown=3,
                access_log=log_level == "debug")


def _exit_on_signal(signum: int, _frame: FrameType | None) -> None:
    """Turn a re-raised SIGTERM into SystemExit(128 + signum), so atexit handlers (multiprocessing's) run."""
    raise SystemExit(128 + signum)
