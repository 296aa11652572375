"""The task body every backend runs in its workers: one segment solved by a SegmentWorker, previews written."""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ...solve.jobs import SegmentWorker
from .base import SegmentTask

log = logging.getLogger("primitex.api.backends")

PREVIEW_EVERY_S = 3.0  # previews are written after a solved frame at most this often (per worker)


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

    worker.solve(spec, task.segment, task.keys, task.known, frame_cb, should_stop, keys_cb, frames=task.frames)
