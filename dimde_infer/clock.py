"""Per-stage wall-clock timing of one frame (milliseconds), across the pipeline's threads, and a run's
fixed-memory latency statistics."""
from __future__ import annotations

import math
import time

import numpy as np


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


class LatencyStats:
    """Fixed-memory latency percentiles (ms): geometric histogram with 0.5 % wide bins, 1 us .. 1000 s."""

    RATIO = 1.005
    LO_MS = 1e-3

    def __init__(self) -> None:
        self.n_bins = int(math.ceil(math.log(1e9) / math.log(self.RATIO))) + 1
        self.counts: dict[str, np.ndarray] = {}
        self.sums: dict[str, float] = {}
        self.maxima: dict[str, float] = {}

    def add(self, stage: str, ms: float) -> None:
        """Record one sample of `stage` (milliseconds)."""
        if stage not in self.counts:
            self.counts[stage] = np.zeros(self.n_bins, np.int64)
            self.sums[stage], self.maxima[stage] = 0.0, 0.0
        k = int(math.log(max(ms, self.LO_MS) / self.LO_MS) / math.log(self.RATIO))
        self.counts[stage][min(max(k, 0), self.n_bins - 1)] += 1
        self.sums[stage] += ms
        self.maxima[stage] = max(self.maxima[stage], ms)

    def percentile(self, stage: str, q: float) -> float:
        """q-th percentile (0..100) of `stage` in ms (bin centre, within 0.25 %)."""
        counts = self.counts[stage]
        cum = np.cumsum(counts)
        k = int(np.searchsorted(cum, max(1, math.ceil(q / 100.0 * cum[-1]))))
        return min(self.LO_MS * self.RATIO ** (k + 0.5), self.maxima[stage])

    def summary(self) -> dict[str, dict[str, float]]:
        """{stage: {n, mean, p50, p90, p99, max}} in ms."""
        out = {}
        for stage, counts in self.counts.items():
            n = int(counts.sum())
            out[stage] = {"n": n, "mean": round(self.sums[stage] / n, 3),
                          **{f"p{q}": round(self.percentile(stage, q), 3) for q in (50, 90, 99)},
                          "max": round(self.maxima[stage], 3)}
        return out
