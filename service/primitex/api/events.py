"""The event stream: wake-ups from committed appends to waiting readers, and the SSE / JSON-lines generators.

Events are read from SQLite (what is streamed has been committed); the hub only says "look again". A reader
registers before it reads, so an append between its read and its wait still wakes it.
"""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import AsyncIterator, Callable

from fastapi.sse import ServerSentEvent

from .store import Event, Store

KEEPALIVE_S = 15.0


class Hub:
    """Per-session wake-ups for stream readers in the event loop; `publish` may be called from any thread."""

    def __init__(self) -> None:
        self.loop: asyncio.AbstractEventLoop | None = None
        self._waiters: dict[str, set[asyncio.Event]] = {}
        self._lock = threading.Lock()
        self.closing = False

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        """Bind to the server's event loop (at startup)."""
        self.loop = loop

    def publish(self, sid: str, _event: Event | None = None) -> None:
        """Wake the readers of `sid` (thread-safe)."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._wake, sid)
        except RuntimeError:
            pass

    def wake_all(self) -> None:
        """Wake every reader (shutdown)."""
        self.closing = True
        loop = self.loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(self._wake_all)
            except RuntimeError:
                pass

    def _wake(self, sid: str) -> None:
        with self._lock:
            waiters = list(self._waiters.get(sid, ()))
        for w in waiters:
            w.set()

    def _wake_all(self) -> None:
        with self._lock:
            waiters = [w for ws in self._waiters.values() for w in ws]
        for w in waiters:
            w.set()

    def subscribe(self, sid: str) -> asyncio.Event:
        """A wake-up flag for `sid` (call from the event loop; `unsubscribe` when done)."""
        ev = asyncio.Event()
        with self._lock:
            self._waiters.setdefault(sid, set()).add(ev)
        return ev

    def unsubscribe(self, sid: str, ev: asyncio.Event) -> None:
        """Stop waking `ev`."""
        with self._lock:
            ws = self._waiters.get(sid)
            if ws is not None:
                ws.discard(ev)
                if not ws:
                    self._waiters.pop(sid, None)


async def follow(store: Store, hub: Hub, sid: str, after: int, follow: bool, until_idle: bool,
                 active: Callable[[str], bool], exists: Callable[[str], bool]) -> AsyncIterator[Event | None]:
    """Events after `after`; with `follow`, waits for more (None = keep-alive tick) until idle/left/deleted."""
    last = after
    wake = hub.subscribe(sid)
    try:
        while True:
            wake.clear()
            batch = store.events_after(sid, last)
            for ev in batch:
                last = ev.id
                yield ev
            if batch:
                continue
            if not follow or hub.closing:
                return
            if until_idle and not active(sid):
                if not store.events_after(sid, last, limit=1):
                    return
                continue
            try:
                await asyncio.wait_for(wake.wait(), timeout=KEEPALIVE_S - 1.0)
            except TimeoutError:
                if not exists(sid):
                    return
                yield None
    finally:
        hub.unsubscribe(sid, wake)


def sse_item(ev: Event | None) -> ServerSentEvent:
    """An event as an SSE message (id, event type, the whole event as JSON data), or a keep-alive comment."""
    if ev is None:
        return ServerSentEvent(comment="keep-alive")
    return ServerSentEvent(raw_data=json.dumps(ev.to_dict(), separators=(",", ":")), event=ev.type, id=str(ev.id))


def jsonl_line(ev: Event) -> bytes:
    """An event as one JSON line."""
    return (json.dumps(ev.to_dict(), separators=(",", ":")) + "\n").encode("utf-8")


MAX_EVENT_ID = (1 << 63) - 1  # SQLite's largest integer: no event id is ever beyond it


def parse_last_event_id(header: str | None, after: int | None) -> int:
    """Where a stream starts: the Last-Event-ID header, else ?after, else 0 (ValueError when malformed, negative
    or past SQLite's integer range)."""
    if header is not None and header.strip():
        text = header.strip()
        if len(text) > 20:
            raise ValueError("too long")
        n = int(text)
    else:
        n = int(after or 0)
    if not 0 <= n <= MAX_EVENT_ID:
        raise ValueError("out of range")
    return n
