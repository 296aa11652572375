"""Typed views of the API's JSON (docs/api.md); each keeps the raw dict so new server fields are not lost."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ._errors import ProtocolError

SOLVE_ACTIVE = frozenset({"queued", "running"})
SESSION_ACTIVE = frozenset({"queued", "solving"})


def _need(d: Any, key: str, what: str) -> Any:
    """d[key], or a ProtocolError naming the missing field (the server broke the contract)."""
    if not isinstance(d, dict) or key not in d:
        raise ProtocolError(f"{what} from the server has no {key!r}: {str(d)[:200]}")
    return d[key]


@dataclass(frozen=True)
class Health:
    """GET /health: the server is up and ready."""

    status: str
    version: str | None = None
    workers: int | None = None
    backend: str | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Health:
        """Parse the health JSON."""
        return cls(str(_need(d, "status", "health")), d.get("version"), d.get("workers"), d.get("backend"), d)


@dataclass(frozen=True)
class Progress:
    """A session's progress: frames solved of its current/last solve."""

    solved: int = 0
    total: int = 0
    solve_id: int | None = None


@dataclass(frozen=True)
class SessionInfo:
    """A Session object: one shot's inputs, state and progress."""

    id: str
    name: str
    state: str
    created: str | None = None
    params: list[str] = field(default_factory=list)
    plates: dict[str, Any] | None = None
    keys: list[int] = field(default_factory=list)
    progress: Progress = field(default_factory=Progress)
    last_event_id: int = 0
    error: str | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    views: list[str] = field(default_factory=lambda: ["main"])  # main first (an older server: main alone)
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def active(self) -> bool:
        """Whether a solve is queued or running."""
        return self.state in SESSION_ACTIVE

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SessionInfo:
        """Parse a Session object."""
        rig = d.get("rig") or {}
        prog = d.get("progress") or {}
        plates = d.get("plates")
        return cls(
            id=str(_need(d, "id", "session")), name=str(_need(d, "name", "session")),
            state=str(d.get("state") or "idle"), created=d.get("created"),
            params=list(rig.get("params") or []) if isinstance(rig, dict) else [],
            plates=plates if isinstance(plates, dict) else None,
            keys=sorted(int(k) for k in d.get("keys") or []),
            progress=Progress(int(prog.get("solved") or 0), int(prog.get("total") or 0),
                              None if prog.get("solve_id") is None else int(prog["solve_id"])),
            last_event_id=int(d.get("last_event_id") or 0), error=d.get("error"),
            settings=dict(d.get("settings") or {}), views=[str(v) for v in d.get("views") or ["main"]], raw=d)


@dataclass(frozen=True)
class SolveInfo:
    """A Solve object: one solve request's frames and state."""

    id: int
    session: str
    state: str
    frames: str = ""
    total: int = 0
    solved: int = 0
    kept: int = 0
    segments: int = 0
    created: str | None = None
    started: str | None = None
    finished: str | None = None
    error: str | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def active(self) -> bool:
        """Whether it is queued or running."""
        return self.state in SOLVE_ACTIVE

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SolveInfo:
        """Parse a Solve object."""
        return cls(
            id=int(_need(d, "id", "solve")), session=str(d.get("session") or ""), state=str(_need(d, "state", "solve")),
            frames=str(d.get("frames") or ""), total=int(d.get("total") or 0), solved=int(d.get("solved") or 0),
            kept=int(d.get("kept") or 0), segments=int(d.get("segments") or 0), created=d.get("created"),
            started=d.get("started"), finished=d.get("finished"), error=d.get("error"), raw=d)


@dataclass(frozen=True)
class Event:
    """One entry of a session's event log (`id` increases by session, never reused)."""

    id: int
    type: str
    data: dict[str, Any] = field(default_factory=dict)
    time: str | None = None

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Event:
        """Parse an event JSON object."""
        data = d.get("data")
        return cls(int(_need(d, "id", "event")), str(_need(d, "type", "event")),
                   data if isinstance(data, dict) else {}, d.get("time"))


@dataclass(frozen=True)
class FrameResult:
    """One solved frame: its controls and the result JSON's stats for it."""

    frame: int
    params: dict[str, float]
    stats: dict[str, Any] = field(default_factory=dict)
    solve: int | None = None
    solved: int | None = None  # frames of that solve solved so far, this one included
    total: int | None = None  # frames that solve has to solve
    event_id: int | None = None

    @property
    def cost(self) -> float | None:
        """The cost at the finest level solved (None for keys and kept frames)."""
        return _finest(self.stats.get("cost"))

    @property
    def valid_fraction(self) -> float | None:
        """The valid-texel fraction at the finest level solved."""
        return _finest(self.stats.get("valid_fraction"))

    @property
    def time_s(self) -> float | None:
        """Seconds this frame took to solve."""
        t = self.stats.get("time_s")
        return float(t) if isinstance(t, int | float) else None

    @classmethod
    def from_event(cls, ev: Event) -> FrameResult:
        """The frame of a `frame` event."""
        d = ev.data
        return cls(int(_need(d, "frame", "frame event")), dict(d.get("params") or {}), dict(d.get("stats") or {}),
                   d.get("solve"), d.get("solved"), d.get("total"), ev.id)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FrameResult:
        """Parse GET /frames/{frame}."""
        return cls(int(_need(d, "frame", "frame")), dict(d.get("params") or {}), dict(d.get("stats") or {}))


def _finest(by_level: Any) -> float | None:
    """The value of the largest level in a {"256": x, "512": y} dict (a plain number passes through)."""
    if isinstance(by_level, int | float):
        return float(by_level)
    if not isinstance(by_level, dict) or not by_level:
        return None
    try:
        key = max(by_level, key=lambda k: int(k))
    except (TypeError, ValueError):
        key = list(by_level)[-1]
    v = by_level[key]
    return float(v) if isinstance(v, int | float) else None


@dataclass(frozen=True)
class ViewInfo:
    """A View object: one camera's view of a session (main: the session's own camera and plates)."""

    name: str
    weight: float = 1.0
    camera: dict[str, Any] | None = None  # source, path, resolution
    plates: dict[str, Any] = field(default_factory=dict)  # source, pattern, layer, frames (a range string), count
    mask: bool = False
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ViewInfo:
        """Parse a View object."""
        cam, plates = d.get("camera"), d.get("plates")
        return cls(str(_need(d, "name", "view")), float(d.get("weight", 1.0)), cam if isinstance(cam, dict) else None,
                   plates if isinstance(plates, dict) else {}, bool(d.get("mask")), d)
