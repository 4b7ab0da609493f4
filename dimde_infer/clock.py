"""Per-stage wall-clock timing of one frame (milliseconds), across the pipeline's threads."""
from __future__ import annotations

import time


class StageClock:
    """Collects per-stage wall times in milliseconds (the wait before each `resume` excluded)."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self.start = self._t = time.perf_counter()
        self.idle = 0.0

    def resume(self) -> None:
        """Start timing again after a wait (e.g. in a queue between pipeline threads)."""
        now = time.perf_counter()
        self.idle += now - self._t
        self._t = now

    def busy_ms(self) -> float:
        """Milliseconds since creation, less the waits."""
        return 1e3 * (time.perf_counter() - self.start - self.idle)

    def lap(self, stage: str) -> None:
        """Add the time since the last lap to `stage`."""
        now = time.perf_counter()
        self.ms[stage] = self.ms.get(stage, 0.0) + 1e3 * (now - self._t)
        self._t = now

    def add(self, stage: str, ms: float) -> None:
        """Add `ms` to `stage` (does not move the lap mark)."""
        self.ms[stage] = self.ms.get(stage, 0.0) + ms
