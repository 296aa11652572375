"""Request and response models of the v1 API (docs/api.md); requests are strict (unknown fields are 422)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, StrictStr

NAME_PATTERN = r"^[A-Za-z0-9._-]{1,100}$"
Name = Annotated[str, Field(pattern=NAME_PATTERN, description="unique session name, [A-Za-z0-9._-]{1,100}")]
Number = StrictFloat | StrictInt
Params = dict[StrictStr, Number]
LAYER_PATTERN = r"^[^.\s](.*[^.\s])?$"
LAYER_HELP = ("the plates' layer in multi-layer EXRs (diffuse for diffuse.R, diffuse.G, diffuse.B); needed when a "
              "plate has no plain R, G, B")


class Strict(BaseModel):
    """Base of request bodies: no unknown fields."""

    model_config = ConfigDict(extra="forbid")


class SessionReference(Strict):
    """POST /v1/sessions as JSON: rig and camera referenced by path under an allowed root."""

    name: Name
    rig_path: Annotated[str, Field(min_length=1, max_length=4096, description="absolute path of the rig file, under "
                                   "an allowed root (--allow-root); a relative one is a 400")]
    camera_path: Annotated[str, Field(min_length=1, max_length=4096, description="absolute path of the camera JSON, "
                                      "under an allowed root (--allow-root); a relative one is a 400")]
    settings: dict[str, Any] | None = None


class PlatesReference(Strict):
    """POST /v1/sessions/{sid}/plates: a plate pattern on shared storage and its frames."""

    pattern: Annotated[str, Field(min_length=1, max_length=4096, description="absolute plate pattern "
                                  "(plate.####.exr) whose folder is under an allowed root")]
    frames: Annotated[str, Field(min_length=1, max_length=10000)]
    colorspace: Annotated[str, Field(min_length=1, max_length=200)] | None = None
    layer: Annotated[str, Field(min_length=1, max_length=200, pattern=LAYER_PATTERN,
                                description=LAYER_HELP)] | None = None


class SolveRequest(Strict):
    """POST /v1/sessions/{sid}/solves."""

    frames: Annotated[str, Field(min_length=1, max_length=10000)] | None = None
    levels: Annotated[list[StrictInt], Field(min_length=1, max_length=8)] | None = None
    resolve: StrictBool = False
    lock: Annotated[list[StrictStr], Field(max_length=1000)] = Field(default_factory=list)
    settings: dict[str, Any] = Field(default_factory=dict)


class Health(BaseModel):
    """GET /health."""

    status: str
    version: str
    workers: int
    backend: str


class RigInfo(BaseModel):
    source: str
    path: str
    params: list[str]


class CameraInfo(BaseModel):
    source: str
    path: str
    resolution: list[int]


class PlatesInfo(BaseModel):
    source: str | None = None
    pattern: str | None = None
    layer: str | None = None
    frames: str | None = None
    count: int = 0


class Progress(BaseModel):
    solved: int = 0
    total: int = 0
    solve_id: int | None = None


SessionState = Literal["idle", "queued", "solving", "done", "failed", "cancelled", "interrupted"]
SolveState = Literal["queued", "running", "done", "failed", "cancelled", "interrupted"]


class Session(BaseModel):
    """A session (one shot) as the API shows it."""

    id: str
    name: str
    created: str
    state: SessionState
    rig: RigInfo
    camera: CameraInfo
    plates: PlatesInfo
    keys: list[int]
    mask: bool
    views: list[str] = Field(description="the session's views: main first, then the others in the order they were "
                             "added (GET .../views/{view} for each one's camera and plates)")
    settings: dict[str, Any]
    progress: Progress
    last_event_id: int
    error: str | None = None


class SessionList(BaseModel):
    sessions: list[Session]


class PlatesOut(BaseModel):
    source: str | None = None
    pattern: str | None = None
    layer: str | None = None
    frames: list[int] = Field(default_factory=list)
    resolution: list[int] | None = None
    sha256: dict[str, str] = Field(default_factory=dict, description="uploaded plates: frame -> SHA-256 hex of its "
                                   "bytes ({} for referenced plates)")


class KeyOut(BaseModel):
    frame: int
    params: dict[str, float]


class Solve(BaseModel):
    """A solve of a frame range."""

    id: int
    session: str
    state: SolveState
    frames: str
    total: int
    solved: int
    kept: int
    segments: int
    created: str
    started: str | None = None
    finished: str | None = None
    error: str | None = None


class SolveList(BaseModel):
    solves: list[Solve]


class Event(BaseModel):
    """One entry of a session's event log."""

    id: int
    type: str
    time: str
    data: dict[str, Any]


class FrameOut(BaseModel):
    frame: int
    params: dict[str, float]
    stats: dict[str, Any]


class ErrorOut(BaseModel):
    detail: str


# ---- views (several cameras) ----------------------------------------------------------------------------
class ViewPut(Strict):
    """PUT /v1/sessions/{sid}/views/{view} as JSON: a view's camera and plates by reference, and its weight."""

    camera_path: Annotated[str, Field(min_length=1, max_length=4096, description="absolute path of the view's "
                                      "camera JSON, under an allowed root")] | None = None
    plates: PlatesReference | None = None
    weight: Number | None = Field(default=None, description="the view's weight in the cost (>= 0; default 1; "
                                  "0 leaves it out of the solve)")


class ViewPlates(PlatesInfo):
    colorspace: str | None = None


class ViewOut(BaseModel):
    """One view of a session (main is the session's own camera and plates)."""

    name: str
    weight: float
    camera: CameraInfo | None = None
    plates: ViewPlates
    mask: bool


class ViewList(BaseModel):
    views: list[ViewOut]
