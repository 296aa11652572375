"""Errors the client raises: one base class carrying the HTTP status and the server's message."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import httpx

    from ._models import SolveInfo


class PrimitexError(Exception):
    """Base of every client error; `.status` is the HTTP status (None when no response came)."""

    def __init__(self, message: str, *, status: int | None = None, detail: Any = None,
                 response: httpx.Response | None = None) -> None:
        """Keep the one-line message, the status and the server's raw `detail` for callers."""
        super().__init__(message)
        self.message = message
        self.status = status
        self.detail = detail if detail is not None else message
        self.response = response

    def __str__(self) -> str:
        """The message, prefixed with the status when there is one."""
        return f"{self.status}: {self.message}" if self.status is not None else self.message


class InputError(PrimitexError, ValueError):
    """A bad argument caught before anything was sent (a frame range, a missing file, a bad key)."""


class ConnectionFailed(PrimitexError):
    """The server could not be reached (or kept failing with 502/503/504) within the retry budget."""


class ProtocolError(PrimitexError):
    """The server answered with something the contract does not allow (not JSON, missing fields)."""


class APIError(PrimitexError):
    """The server answered with an error status; `.status` and `.message` (its `detail`) say why."""


class BadRequestError(APIError):
    """400: a bad value (unknown control, missing plates, unreadable file); the message names it."""


class AuthenticationError(APIError):
    """401: the server wants a token (`token=` or PRIMITEX_TOKEN) or rejected the one given."""


class PermissionDeniedError(APIError):
    """403: a referenced path lies outside the server's allowed roots."""


class NotFoundError(APIError):
    """404: no such session, solve, frame, or nothing solved yet."""


class ConflictError(APIError):
    """409: a conflict (a name taken with other inputs, a solve already running)."""


class NameTakenError(ConflictError):
    """409 on create: a session of that name exists with other inputs (pick another name or delete it)."""


class PayloadTooLargeError(APIError):
    """413: an upload exceeds the server's --max-upload-mb."""


class ValidationError(APIError):
    """422: the request did not match the API schema (a client/server version mismatch, usually)."""


class ServiceUnavailableError(APIError):
    """503: the server is not ready or shutting down (retried first; raised when retries ran out)."""


class ServerError(APIError):
    """5xx: the server failed (an internal error)."""


class SolveFailed(PrimitexError):
    """A solve finished as failed; `.solve` holds its final state and `.message` the server's error."""

    def __init__(self, message: str, *, solve: SolveInfo | None = None) -> None:
        """Keep the final solve state for callers."""
        super().__init__(message)
        self.solve = solve


class SolveCancelled(SolveFailed):
    """A solve was cancelled before it finished (the frames solved so far stay)."""


_BY_STATUS: dict[int, type[APIError]] = {
    400: BadRequestError, 401: AuthenticationError, 403: PermissionDeniedError, 404: NotFoundError,
    409: ConflictError, 413: PayloadTooLargeError, 422: ValidationError, 503: ServiceUnavailableError,
}


def _detail_message(detail: Any) -> str:
    """One line from a `detail`: the string itself, or FastAPI's validation list joined up."""
    if isinstance(detail, str):
        return detail
    if isinstance(detail, list):
        parts = []
        for item in detail:
            if isinstance(item, dict):
                loc = ".".join(str(p) for p in item.get("loc", ()) if p != "body")
                parts.append(f"{loc}: {item.get('msg', item)}" if loc else str(item.get("msg", item)))
            else:
                parts.append(str(item))
        return "; ".join(parts)
    return str(detail)


def error_from_response(response: httpx.Response, context: str = "") -> APIError:
    """The typed error for an error response, with the server's one-line `detail` as the message."""
    status = response.status_code
    detail: Any = None
    try:
        body = response.json()
        detail = body.get("detail") if isinstance(body, dict) else body
    except ValueError:
        detail = None
    if detail is None:
        text = response.text.strip().splitlines()
        detail = text[0][:300] if text else response.reason_phrase or f"HTTP {status}"
    message = _detail_message(detail)
    if context and not message.startswith(f"{context}:"):  # the server often names it already ("key 1001: ...")
        message = f"{context}: {message}"
    cls = _BY_STATUS.get(status) or (ServerError if status >= 500 else APIError)
    return cls(message, status=status, detail=detail, response=response)
