"""The backend interface a solve scheduler uses to run segment tasks, and the task body every backend shares.

A backend carries `SegmentTask`s (plain JSON-able data) to workers that each own a `SegmentWorker` (its own
GL context, warm between segments of one shot) and calls back once per solved frame and once at the end.
The local process pool (`local.py`) and the Ray actors (`ray.py`) implement it.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

from ...solve.jobs import SegmentWorker

log = logging.getLogger("primitex.api.backends")

OnFrame = Callable[[str, int, dict, dict], None]  # (task_id, frame, params, stats)
OnDone = Callable[[str, "str | None"], None]  # (task_id, error or None; "cancelled" after cancel)
CANCELLED = "cancelled"
WORKER_DIED = "the worker process died"  # how an on_done error starts when the task's worker was killed or crashed
PREVIEW_EVERY_S = 3.0  # previews are written after a solved frame at most this often (per worker)


@dataclass
class SegmentTask:
    """One segment of one solve, as plain data: what a worker needs to solve it."""

    id: str  # unique task id, f"{session_id}:{solve_id}:{segment.index}"
    spec: dict  # ShotSpec.to_dict()
    segment: dict  # Segment.to_dict()
    keys: dict[str, dict[str, float]]
    known: dict[str, dict[str, float]]  # frames already solved (resume)
    preview_dir: str | None = None  # where the worker writes preview PNGs

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data (for a queue or a remote call)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SegmentTask:
        """Inverse of `to_dict`."""
        return cls(str(d["id"]), dict(d["spec"]), dict(d["segment"]), dict(d["keys"]), dict(d["known"]),
                   d.get("preview_dir"))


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


def _preview_every_s() -> float:
    """Seconds between a worker's previews: $PRIMITEX_PREVIEW_EVERY_S (0: after every frame), else PREVIEW_EVERY_S."""
    try:
        return max(0.0, float(os.environ.get("PRIMITEX_PREVIEW_EVERY_S", PREVIEW_EVERY_S)))
    except ValueError:
        return PREVIEW_EVERY_S


def _preview_writer() -> Callable[..., Any] | None:
    """`primitex.solve.previews.write_previews` when that module exists (it is optional)."""
    try:
        from ...solve import previews  # type: ignore[attr-defined]
    except ImportError:
        return None
    return getattr(previews, "write_previews", None)


def run_segment_task(worker: SegmentWorker, task: SegmentTask, on_frame: Callable[[int, dict, dict], None],
                     should_stop: Callable[[], bool] | None = None) -> None:
    """Solve `task` with `worker`, calling `on_frame(frame, params, stats)` per frame and writing previews.

    Shared by every backend. Raises SegmentCancelled when `should_stop()` turns true between frames; a
    preview failure is logged and never fails the solve.
    """
    import numpy as np

    from ...solve.jobs import KEY_REPORT, ShotSpec

    spec = ShotSpec.from_dict(task.spec)
    writer = _preview_writer() if task.preview_dir else None
    last_preview = [0.0]

    every = _preview_every_s()

    def frame_cb(frame: int, params: dict, stats: dict) -> None:
        on_frame(frame, params, stats)
        if writer is None or time.monotonic() - last_preview[0] < every:
            return
        if should_stop is not None and should_stop():  # cancelled, or its session deleted: write nothing more
            return
        last_preview[0] = time.monotonic()
        try:
            tracker = worker.tracker(spec)
            theta = np.asarray(tracker.rig.params_from_dict(params), dtype=np.float64)
            out_dir = Path(task.preview_dir or ".")
            out_dir.mkdir(exist_ok=True)  # never re-creates a deleted session's folder (its parent)
            writer(tracker, int(frame), theta, out_dir)
            from ...export import write_text_atomic

            write_text_atomic(out_dir / "preview.json", json.dumps({"frame": int(frame)}) + "\n")
        except Exception as exc:  # noqa: BLE001 - previews are a convenience, never a reason to fail
            log.warning("preview of frame %s (task %s) failed: %s", frame, task.id, exc)

    def keys_cb(report: dict) -> None:  # through the backend's frame channel, marked (the scheduler keeps it apart)
        on_frame(min(int(k) for k in task.keys), {}, {KEY_REPORT: report})

    worker.solve(spec, task.segment, task.keys, task.known, frame_cb, should_stop, keys_cb)


def make_backend(name: str, workers: int | None, **opts: Any) -> Backend:
    """The backend called `name` ("local" or "ray") with `workers` workers (None: its default); ValueError for
    an unknown name."""
    if name == "local":
        from .local import LocalBackend

        return LocalBackend(workers, **opts)
    if name == "ray":
        try:
            from . import ray as ray_backend  # type: ignore[attr-defined]
        except ImportError as exc:
            raise ValueError(f"the ray backend is not available ({exc}); use --backend local") from None
        return ray_backend.RayBackend(workers, **opts)
    raise ValueError(f"unknown backend {name!r} (use local or ray)")
