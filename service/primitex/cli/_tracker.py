"""The tracker `primitex track` solves through; imported only when a track runs, since it loads the GL solver."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..solve.track import FrameOutcome, ShotTracker


class RecordingTracker(ShotTracker):
    """A ShotTracker that also remembers the controls of every frame it solves (for incremental writes)."""

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.last: dict[int, np.ndarray] = {}

    def solve_frame(self, frame: int, *args: Any, **kwargs: Any) -> FrameOutcome:
        """ShotTracker.solve_frame, its controls kept in `last[frame]`."""
        outcome = super().solve_frame(frame, *args, **kwargs)
        self.last[frame] = np.array(outcome.theta, dtype=np.float64)
        return outcome
