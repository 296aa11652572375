"""The status page: one HTML page with its script and style, served by the service app (no outside network).

`install(app)` adds `GET /` (the page) and `/static/...` (its files). The page reads the REST API and the
event stream of docs/api.md from the same origin; with a server token it is opened as `/?token=TOKEN`.
"""

from __future__ import annotations

import html
from pathlib import Path
from urllib.parse import urlencode

from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().parent / "static"
TOKEN_PARAM = "token"  # the query parameter that carries the bearer token where a header cannot


def page_html(token: str | None = None) -> str:
    """The status page's HTML; asset URLs carry the version (cache busting) and the token when one is given.

    The link to the API docs carries the token too (`/docs?token=...`): /docs is protected like the API, and
    the docs page passes the token on to its schema request. The script updates the link when a token is
    pasted into the page.
    """
    from .. import __version__

    query = {"v": __version__}
    docs = "/docs"
    if token:
        query[TOKEN_PARAM] = token
        docs += "?" + urlencode({TOKEN_PARAM: token})
    text = (STATIC_DIR / "index.html").read_text(encoding="utf-8")
    return (text.replace("{{asset_query}}", html.escape("?" + urlencode(query), quote=True))
            .replace("{{docs_href}}", html.escape(docs, quote=True))
            .replace("{{version}}", html.escape(__version__)))


def install(app: FastAPI) -> None:
    """Add the status page (`GET /`) and its static files (`/static/...`) to `app`."""

    async def status_page(request: Request) -> HTMLResponse:
        """The status page (HTML)."""
        token = request.query_params.get(TOKEN_PARAM)
        return HTMLResponse(page_html(token), headers={"Cache-Control": "no-store"})

    app.add_api_route("/", status_page, methods=["GET"], response_class=HTMLResponse, include_in_schema=False)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
