"""Retry policy: exponential backoff with jitter for connection errors and 502/503/504, within a time budget."""

from __future__ import annotations

import random
from dataclasses import dataclass

RETRY_STATUSES = frozenset({429, 502, 503, 504})


@dataclass(frozen=True)
class Retry:
    """How long and how often to retry; `total_s=0` turns retries off.

    `total_s` bounds the time spent retrying one request; `stream_total_s` bounds how long an event stream
    keeps reconnecting (long enough for a server restart). Delays grow from `initial_s` by `factor` up to
    `max_s`, each with +-`jitter` of itself so that a farm's clients do not retry in lockstep.
    """

    total_s: float = 60.0
    initial_s: float = 0.25
    factor: float = 2.0
    max_s: float = 10.0
    jitter: float = 0.2
    stream_total_s: float = 300.0

    def delay(self, attempt: int) -> float:
        """Seconds to wait before retry number `attempt` (0-based)."""
        base = min(self.max_s, self.initial_s * self.factor ** min(attempt, 60))
        return max(0.0, base * (1.0 + random.uniform(-self.jitter, self.jitter)))


NO_RETRY = Retry(total_s=0.0, stream_total_s=0.0)
