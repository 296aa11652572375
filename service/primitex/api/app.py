"""create_app: the FastAPI app of `primitex serve` (docs/api.md), with its store, backend and scheduler.

Startup opens the store, removes half-created session folders, starts the backend's workers and re-queues
solves a previous run left unfinished; `/health` answers once that is done. Shutdown closes the workers.
"""

from __future__ import annotations

import asyncio
import logging
import sqlite3
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlencode

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from .. import __version__
from . import lock
from .backends import Backend, backend_for
from .config import ServiceConfig
from .events import Hub
from .files import StorageFull, storage_full
from .models import Health
from .routes import router
from .scheduler import Scheduler
from .security import ApiError, BodyLimitMiddleware, Roots, TokenMiddleware, short_error
from .sessions import Sessions
from .store import Store
from .view_routes import router as view_router

log = logging.getLogger("primitex.api")


@dataclass
class Service:
    """Everything the routes use, built at startup."""

    config: ServiceConfig
    store: Store
    roots: Roots
    sessions: Sessions
    backend: Backend
    scheduler: Scheduler
    hub: Hub
    workers: int

    def exists(self, sid: str) -> bool:
        """Whether a session is still there."""
        return self.store.session_row(sid) is not None


def build_service(config: ServiceConfig, backend: Backend | None = None) -> Service:
    """Lock the data dir, open the store and start the backend (the server process never creates a GL context)."""
    lock.acquire(config.data_dir)  # before anything reads or re-queues the solves of another server
    store = Store(config.data_dir)
    hub = Hub()
    store.on_event = hub.publish
    roots = Roots(config.allow_roots)
    sessions = Sessions(store, roots, config.max_upload_bytes)
    sessions.cleanup_orphans()
    if backend is None:
        backend = backend_for(config)
    workers = int(getattr(backend, "capacity", None) or config.workers or 1)
    scheduler = Scheduler(store, sessions, backend, workers)
    return Service(config, store, roots, sessions, backend, scheduler, hub, workers)


def create_app(config: ServiceConfig | None = None) -> FastAPI:
    """The app; its lifespan builds the Service (store, workers, recovery) and tears it down."""
    config = config or ServiceConfig.from_env()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service = await asyncio.to_thread(build_service, config)
        service.hub.attach(asyncio.get_running_loop())
        app.state.service = service
        n = await asyncio.to_thread(service.scheduler.recover, config.resume)
        if n:
            log.info("resumed %d interrupted solve(s)", n)
        if config.demo:
            from .demo import start_demo

            start_demo(service)
        app.state.ready = True
        try:
            yield
        finally:
            app.state.ready = False
            service.hub.wake_all()
            service.scheduler.close()
            await asyncio.to_thread(service.backend.close)
            service.store.close()
            lock.release(config.data_dir)

    app = FastAPI(title="Primitex", version=__version__, lifespan=lifespan, docs_url=None,
                  description="Markerless facial motion capture service: sessions, plates, keys, solves, events "
                  "and results (docs/api.md).")
    app.state.ready = False

    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        """Starlette's errors; a 405's Allow header names every method of the path (not the first route's)."""
        if exc.status_code != 405:
            return await http_exception_handler(request, exc)
        methods = {m for m in ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")
                   if any(route.matches({**request.scope, "method": m})[0] is Match.FULL
                          for route in request.app.router.routes)}
        headers = {"Allow": ", ".join(sorted(methods))} if methods else dict(exc.headers or {})
        return JSONResponse({"detail": exc.detail}, status_code=405, headers=headers)

    @app.exception_handler(StorageFull)
    async def _full(_: Request, exc: StorageFull) -> JSONResponse:
        """507 when the data folder is full: nothing half-written is kept, and the request can be sent again."""
        return JSONResponse({"detail": exc.strerror or str(exc)}, status_code=507)

    @app.exception_handler(sqlite3.OperationalError)
    async def _db(_: Request, exc: sqlite3.OperationalError) -> JSONResponse:
        """507 when SQLite cannot grow (disk full: the transaction was rolled back), else 503."""
        if storage_full(exc):
            return JSONResponse({"detail": "the server's data folder is full: nothing was changed"}, status_code=507)
        log.error("database error: %s", exc)
        return JSONResponse({"detail": f"the database is not available ({exc})"}, status_code=503)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        """FastAPI's 422 list, with large inputs left out (never echo a big body back, once or twice)."""
        return JSONResponse({"detail": [short_error(e) for e in exc.errors()]}, status_code=422)

    @app.get("/health", response_model=Health, responses={503: {"description": "not ready"}})
    async def health(request: Request) -> Any:
        """200 once the service is ready (store open, workers started, interrupted solves re-queued)."""
        if not getattr(request.app.state, "ready", False):
            return JSONResponse({"detail": "starting or shutting down"}, status_code=503)
        s: Service = request.app.state.service
        return {"status": "ok", "version": __version__, "workers": s.workers, "backend": s.backend.name}

    @app.get("/docs", include_in_schema=False)
    async def docs(request: Request) -> HTMLResponse:
        """Swagger UI. Opened as `/docs?token=TOKEN` (the status page's link), its schema request carries the
        token as well, since the page cannot send the header."""
        url = request.scope.get("root_path", "").rstrip("/") + (app.openapi_url or "/openapi.json")
        token = request.query_params.get("token")
        if token:
            url += "?" + urlencode({"token": token})  # percent-encoded: safe inside the page's script
        return get_swagger_ui_html(openapi_url=url, title=f"{app.title} - Swagger UI")

    app.include_router(router)
    app.include_router(view_router)
    from .. import web

    if hasattr(web, "install"):
        web.install(app)
    app.add_middleware(BodyLimitMiddleware)
    if config.token:  # added last, so it runs first: no body is read before the token is checked
        app.add_middleware(TokenMiddleware, token=config.token)
    return app
