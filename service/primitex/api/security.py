"""Bearer-token check (every route but /health and the status page) and the allowed-roots rule for paths."""

from __future__ import annotations

import hmac
import json
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from starlette.types import ASGIApp, Receive, Scope, Send

OPEN_PATHS = ("/health", "/", "/favicon.svg")  # answered without the token: they hold no session data
OPEN_PREFIXES = ("/static/",)  # the status page's script, style and icon


def is_open_path(path: str) -> bool:
    """Whether a request path needs no token: /health and the status page (its HTML and static files).

    Every /v1 route (and /docs, /openapi.json) stays protected; `/static/...` is the StaticFiles mount, which
    never routes elsewhere. The page itself asks for a token when the API answers 401.
    """
    return path in OPEN_PATHS or path.startswith(OPEN_PREFIXES)


class ApiError(Exception):
    """A request the service refuses: HTTP status and a one-sentence detail."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


JSON_LIMIT = 1 << 20  # every body but the uploads' (plates, mask, multipart sessions) is small JSON
_UPLOAD_PUT = re.compile(r"^/v1/sessions/[^/]+/(plates/[^/]+|mask)$")


def _is_upload(scope: Scope) -> bool:
    method, path = scope.get("method", ""), scope.get("path", "")
    if method == "PUT" and _UPLOAD_PUT.match(path):
        return True
    if method == "POST" and path == "/v1/sessions":
        ctype = dict(scope.get("headers", [])).get(b"content-type", b"").split(b";")[0].strip().lower()
        return ctype == b"multipart/form-data"
    return False


class BodyLimitMiddleware:
    """ASGI middleware: 413 for a request body over `limit` bytes on every route but the uploads, before the app
    parses any of it (a JSON body is read here, at most limit + 1 bytes, and handed on whole)."""

    def __init__(self, app: ASGIApp, limit: int = JSON_LIMIT) -> None:
        self.app = app
        self.limit = int(limit)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") in ("GET", "HEAD", "OPTIONS", "DELETE") or _is_upload(scope):
            await self.app(scope, receive, send)
            return
        length = dict(scope.get("headers", [])).get(b"content-length")
        if length is not None and length.strip().isdigit() and int(length) > self.limit:
            await _reply(send, 413, f"request body of {int(length)} bytes is over the limit of {self.limit} bytes "
                         "for JSON requests")
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > self.limit:
                await _reply(send, 413, f"request body is over the limit of {self.limit} bytes for JSON requests")
                return
            chunks.append(chunk)
            if not msg.get("more_body", False):
                break
        body = b"".join(chunks)
        sent = False

        async def replay() -> dict[str, Any]:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


async def _reply(send: Send, status: int, detail: str, extra: list[tuple[bytes, bytes]] | None = None) -> None:
    body = json.dumps({"detail": detail}).encode("utf-8")
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            *(extra or [])]})
    await send({"type": "http.response.body", "body": body})


class TokenMiddleware:
    """ASGI middleware: 401 with WWW-Authenticate: Bearer unless the request carries the token (or is open).

    The token comes as `Authorization: Bearer TOKEN`, or as `?token=TOKEN` for browsers' EventSource, which
    cannot set headers.
    """

    def __init__(self, app: ASGIApp, token: str) -> None:
        self.app = app
        self.token = token.encode("utf-8")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or is_open_path(scope.get("path") or ""):
            await self.app(scope, receive, send)
            return
        given = _bearer(scope)
        if given is None:
            detail = "missing bearer token: send the header 'Authorization: Bearer TOKEN'"
        elif not hmac.compare_digest(given.encode("utf-8"), self.token):
            detail = "wrong bearer token"
        else:
            await self.app(scope, receive, send)
            return
        body = json.dumps({"detail": detail}).encode("utf-8")
        await send({"type": "http.response.start", "status": 401,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"www-authenticate", b"Bearer")]})
        await send({"type": "http.response.body", "body": body})


def _bearer(scope: Scope) -> str | None:
    for k, v in scope.get("headers", []):
        if k == b"authorization":
            scheme, _, cred = v.decode("latin-1").partition(" ")
            if scheme.lower() == "bearer" and cred.strip():
                return cred.strip()
            return None
    from urllib.parse import parse_qs

    q = parse_qs(scope.get("query_string", b"").decode("latin-1"))
    vals = q.get("token")
    return vals[0] if vals else None


class Roots:
    """The folders referenced files must lie in (symlinks resolved)."""

    def __init__(self, roots: Sequence[Path]) -> None:
        self.roots = [Path(r).resolve() for r in roots]

    def add(self, root: Path) -> None:
        """Allow one more folder (the demo's shot)."""
        self.roots.append(Path(root).resolve())

    def check(self, path: str | os.PathLike, what: str, must_exist: bool = True) -> Path:
        """The resolved path when it lies under an allowed root; 403 when outside, 400 when missing."""
        raw = str(path)
        if not raw or "\0" in raw:
            raise ApiError(400, f"{what}: empty or invalid path")
        p = Path(raw)
        if not p.is_absolute():
            raise ApiError(400, f"{what} {raw!r}: give an absolute path")
        if not self.roots:
            raise ApiError(403, f"{what} {raw!r}: the server allows no referenced paths (start it with --allow-root)")
        resolved = p.resolve(strict=False)
        if not any(resolved.is_relative_to(r) for r in self.roots):
            raise ApiError(403, f"{what} {raw!r} resolves to {resolved}, outside the allowed roots "
                           f"({', '.join(map(str, self.roots))})")
        if must_exist and not resolved.exists():
            raise ApiError(400, f"{what} {raw!r} does not exist")
        return resolved


def check_rig_refs(rig: Path, inside: Roots | Path, what: str = "rig") -> None:
    """The files a rig JSON or .gltf names must stay inside the allowed roots (or the session's folder)."""
    refs: list[str] = []
    suffix = rig.suffix.lower()
    try:
        if suffix == ".json":
            doc: Any = json.loads(rig.read_text())
            if isinstance(doc, dict):
                refs += [str(doc[k]) for k in ("mesh", "targets_dir") if isinstance(doc.get(k), str)]
        elif suffix == ".gltf":
            doc = json.loads(rig.read_text())
            for item in (doc.get("buffers") or []) + (doc.get("images") or []):
                uri = item.get("uri") if isinstance(item, dict) else None
                if isinstance(uri, str) and not uri.startswith("data:"):
                    refs.append(uri)
    except (OSError, ValueError, AttributeError):
        return  # load_rig reports malformed files with a better message
    for ref in refs:
        if "://" in ref:
            raise ApiError(400, f"{what} {rig.name} refers to {ref!r}: only files beside the rig are allowed")
        target = (rig.parent / ref).resolve()
        if isinstance(inside, Roots):
            ok = any(target.is_relative_to(r) for r in inside.roots)
        else:
            ok = target.is_relative_to(inside.resolve())
        if not ok:
            raise ApiError(403, f"{what} {rig.name} refers to {ref!r}, which resolves outside the allowed folders")


ECHO_LIMIT = 200  # characters of a request's input a 422 may quote back


def short_error(err: dict[str, Any]) -> dict[str, Any]:
    """One entry of a 422's list, JSON-able, its `input` (and `ctx`) cut to ECHO_LIMIT characters of JSON."""
    from fastapi.encoders import jsonable_encoder

    out = {k: v for k, v in err.items() if k != "url"}
    for key in ("input", "ctx"):
        if key not in out:
            continue
        try:
            value = jsonable_encoder(out[key])
            text = json.dumps(value)
        except (TypeError, ValueError):
            value, text = None, repr(out[key])
        if len(text) > ECHO_LIMIT:
            out[key] = f"({len(text)} characters, not echoed)"
        else:
            out[key] = value
    return out
