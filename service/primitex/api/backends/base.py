"""The backend interface a solve scheduler uses to run segment tasks: the tasks, the callbacks, the protocol.

A backend carries `SegmentTask`s (plain JSON-able data) to workers that each own a `SegmentWorker` (its own
GL context, warm between segments of one shot) and calls back once per solved frame and once at the end.
The local process pool (`local.py`) and the Ray actors (`ray.py`) implement it, both running `task.py`'s
task body; `make_backend` (the package) makes one. Nothing here imports the solver.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Protocol

OnFrame = Callable[[str, int, dict, dict], None]  # (task_id, frame, params, stats)
OnDone = Callable[[str, "str | None"], None]  # (task_id, error or None; "cancelled" after cancel)
CANCELLED = "cancelled"
WORKER_DIED = "the worker process died"  # how an on_done error starts when the task's worker was killed or crashed


@dataclass
class SegmentTask:
    """One segment of one solve, as plain data: what a worker needs to solve it."""

    id: str  # unique task id, f"{session_id}:{solve_id}:{segment.index}"
    spec: dict  # ShotSpec.to_dict()
    segment: dict  # Segment.to_dict()
    keys: dict[str, dict[str, float]]
    known: dict[str, dict[str, float]]  # frames already solved (resume)
    preview_dir: str | None = None  # where the worker writes preview PNGs
    frames: list[int] | None = None  # the solve's frames (refine_frames picks the frames next to its keys there)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data (for a queue or a remote call)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SegmentTask:
        """Inverse of `to_dict`."""
        frames = d.get("frames")
        return cls(str(d["id"]), dict(d["spec"]), dict(d["segment"]), dict(d["keys"]), dict(d["known"]),
                   d.get("preview_dir"), None if frames is None else [int(f) for f in frames])


class Backend(Protocol):
    """Runs segment tasks on workers; callbacks may come from any thread."""

    name: str

    def submit(self, task: SegmentTask, on_frame: OnFrame, on_done: OnDone) -> None:
        """Queue `task`; `on_frame(task_id, frame, params, stats)` per final frame, then `on_done(task_id, err)`."""
        ...

    def cancel(self, task_id: str) -> None:
        """Stop `task_id` between frames (or drop it from the queue); its on_done gets "cancelled"."""
        ...

    def close(self) -> None:
        """Stop the workers; tasks still running are abandoned (no further callbacks are promised)."""
        ...
