"""Timing helpers shared by the benchmark groups: medians over repeats, on a noisy 2-core machine."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def median_seconds(function: Callable[[], object], repeats: int = 7, inner: int = 1) -> float:
    """Median wall time of `inner` calls of `function`, over `repeats` runs, per call, in seconds."""
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(inner):
            function()
        samples.append((time.perf_counter() - start) / inner)
    return statistics.median(samples)
