"""Timing helpers: medians of repeated calls, robust to this shared machine's stalls."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def median_call_us(fn: Callable[[], object], *, repeats: int = 2000, warmup: int = 200) -> float:
    """Return the median wall time of one call of ``fn`` in microseconds."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        samples.append(time.perf_counter_ns() - t0)
    return statistics.median(samples) / 1000.0


def percentile(values: list[float], q: float) -> float:
    """Return the q-th percentile (0-100) of values by linear interpolation."""
    s = sorted(values)
    if not s:
        return float("nan")
    k = (len(s) - 1) * q / 100.0
    lo = int(k)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)
