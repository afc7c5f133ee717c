"""Wall time per named stage of a request (``timings_ms`` and the stage-latency metric)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class StageTimer:
    """Collects wall time per named stage (seconds)."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.times[stage] = self.times.get(stage, 0.0) + time.perf_counter() - t0

    def add_slowest(self, *timers: StageTimer) -> None:
        """Add the stages that ran side by side in ``timers``, each at its slowest time."""
        for stage in dict.fromkeys(k for timer in timers for k in timer.times):
            slowest = max(timer.times.get(stage, 0.0) for timer in timers)
            self.times[stage] = self.times.get(stage, 0.0) + slowest
