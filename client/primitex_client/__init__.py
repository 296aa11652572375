"""Client library for the Primitex service (httpx only): sessions, uploads, solves streamed as they finish.

    import primitex_client as pc
    c = pc.Client("http://host:8000")                       # token= or PRIMITEX_TOKEN
    s = c.create_session(name="shot010", rig="rig.glb", camera="camera.json")
    s.add_plates("plates/plate.####.exr", frames="1001-1100")
    s.set_key(1001, {"jawOpen": 0.2})
    for r in s.solve(frames="1001-1100", levels=[256, 512]):
        print(r.frame, r.params, r.stats)
    s.result()                                              # DESIGN.md's result JSON as a dict
"""

from ._client import DEFAULT_URL, Client, __version__
from ._errors import (
    APIError,
    AuthenticationError,
    BadRequestError,
    ConflictError,
    ConnectionFailed,
    InputError,
    NameTakenError,
    NotFoundError,
    PayloadTooLargeError,
    PermissionDeniedError,
    PrimitexError,
    ProtocolError,
    ServerError,
    ServiceUnavailableError,
    SolveCancelled,
    SolveFailed,
    ValidationError,
)
from ._frames import format_frames, parse_frames, plate_path
from ._models import Event, FrameResult, Health, Progress, SessionInfo, SolveInfo, ViewInfo
from ._retry import NO_RETRY, Retry
from ._session import RESULT_FORMATS, Session, SolveRun, subset_result
from ._stream import EventStream, SSEMessage, parse_sse

__all__ = [
    "DEFAULT_URL", "NO_RETRY", "RESULT_FORMATS", "APIError", "AuthenticationError", "BadRequestError", "Client",
    "ConflictError", "ConnectionFailed", "Event", "EventStream", "FrameResult", "Health", "InputError",
    "NameTakenError", "NotFoundError", "PayloadTooLargeError", "PermissionDeniedError", "PrimitexError", "Progress",
    "ProtocolError", "Retry", "SSEMessage", "ServerError", "ServiceUnavailableError", "Session", "SessionInfo",
    "SolveCancelled", "SolveFailed", "SolveInfo", "SolveRun", "ValidationError", "ViewInfo", "__version__",
    "format_frames", "parse_frames", "parse_sse", "plate_path", "subset_result",
]
