"""Server-Sent Events: a parser, and a session event stream that reconnects and resumes from Last-Event-ID."""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import httpx

from ._errors import APIError, ConnectionFailed, ProtocolError
from ._models import Event
from ._retry import RETRY_STATUSES

if TYPE_CHECKING:
    from ._client import Client


@dataclass(frozen=True)
class SSEMessage:
    """One dispatched SSE message (the fields of the spec's event-stream format)."""

    data: str
    event: str = "message"
    id: str | None = None
    retry_ms: int | None = None


def parse_sse(lines: Iterable[str]) -> Iterator[SSEMessage]:
    """Parse event-stream lines (line endings stripped) into messages, per the WHATWG SSE rules."""
    data: list[str] = []
    event = ""
    last_id: str | None = None
    retry: int | None = None
    for raw in lines:
        line = raw.rstrip("\r\n")
        if not line:
            if data:
                yield SSEMessage("\n".join(data), event or "message", last_id, retry)
            data, event, retry = [], "", None
            continue
        if line.startswith(":"):
            continue  # comment (keep-alive)
        name, sep, value = line.partition(":")
        if sep and value.startswith(" "):
            value = value[1:]
        if name == "data":
            data.append(value)
        elif name == "event":
            event = value
        elif name == "id":
            if "\0" not in value:
                last_id = value
        elif name == "retry":
            if value.isdigit():
                retry = int(value)
    # an unterminated last message is dropped, as the spec says (it may be cut off mid-way)


def event_from_sse(msg: SSEMessage) -> Event:
    """The Event a message carries (its data is the whole event's JSON; the SSE id/event fill gaps)."""
    try:
        body: Any = json.loads(msg.data)
    except ValueError as exc:
        raise ProtocolError(f"event stream data is not JSON: {msg.data[:200]!r}") from exc
    if not isinstance(body, dict):
        raise ProtocolError(f"event stream data is not a JSON object: {msg.data[:200]!r}")
    if "id" not in body and msg.id is not None and msg.id.strip().lstrip("-").isdigit():
        body["id"] = int(msg.id)
    if "type" not in body and msg.event != "message":
        body["type"] = msg.event
    return Event.from_dict(body)


class EventStream:
    """Iterate a session's events from after `after`, reconnecting with backoff and resuming where it left off.

    `until="idle"` ends the stream once the server says nothing is queued or running; without it the stream
    follows new events forever (until the caller stops iterating). Events at or below the last id seen are
    dropped, so none is ever repeated, and since each reconnect resumes from that id, none is missed.
    """

    def __init__(self, client: Client, sid: str, after: int = 0, until: str | None = None,
                 reconnect_s: float | None = None) -> None:
        """Bind to session `sid`; `reconnect_s` bounds how long it keeps trying to reconnect (client default)."""
        self._client = client
        self._sid = sid
        self.last_id = int(after)
        self.until = until
        self.reconnect_s = client.retry.stream_total_s if reconnect_s is None else reconnect_s
        self.reconnects = 0

    def __iter__(self) -> Iterator[Event]:
        """Yield events in id order; raises ConnectionFailed when the server stays away past `reconnect_s`."""
        path = f"/v1/sessions/{self._sid}/events"
        failing_since: float | None = None
        attempt = 0
        retry_hint: float | None = None
        while True:
            params: dict[str, Any] = {"after": self.last_id}
            if self.until:
                params["until"] = self.until
            headers = {"Accept": "text/event-stream", "Last-Event-ID": str(self.last_id)}
            try:
                with self._client._stream("GET", path, params=params, headers=headers) as resp:
                    failing_since, attempt = None, 0
                    for msg in parse_sse(resp.iter_lines()):
                        if msg.retry_ms is not None:
                            retry_hint = msg.retry_ms / 1000.0
                        ev = event_from_sse(msg)
                        if ev.id <= self.last_id:
                            continue
                        self.last_id = ev.id
                        yield ev
                if self.until:
                    return  # the server ended the stream: idle reached (callers check the solve state)
                cause: BaseException | None = None
            except httpx.TransportError as exc:
                cause = exc
            except APIError as exc:
                if exc.status not in RETRY_STATUSES:
                    raise
                cause = exc
            now = time.monotonic()
            if failing_since is None:
                failing_since = now
            elapsed = now - failing_since
            if elapsed > self.reconnect_s:
                raise ConnectionFailed(
                    f"lost the event stream of {self._sid} and could not reconnect for {elapsed:.0f}s "
                    f"({self._client.base_url}): {cause or 'stream ended'}") from cause
            delay = self._client.retry.delay(attempt)
            if retry_hint is not None:  # the server's `retry:` hint, within our own bounds
                delay = min(max(retry_hint, 0.05), self._client.retry.max_s)
            attempt += 1
            self.reconnects += 1
            time.sleep(min(delay, max(0.0, self.reconnect_s - elapsed) + 0.05))

