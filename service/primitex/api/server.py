"""Run the service under uvicorn (what `primitex serve` does)."""

from __future__ import annotations

import logging

from .config import ServiceConfig


def serve(config: ServiceConfig, host: str = "127.0.0.1", port: int = 8000, log_level: str = "info") -> None:
    """Start uvicorn with the app on host:port until interrupted."""
    import uvicorn

    from .app import create_app

    logging.basicConfig(level=getattr(logging, log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    app = create_app(config)
    uvicorn.run(app, host=host, port=port, log_level=log_level, timeout_graceful_shutdown=3,
                access_log=log_level == "debug")
