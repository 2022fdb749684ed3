"""The injected clock and the absolute-deadline ticker of the 100 Hz loop.

asyncio's default loop wakes ~1 ms late (epoll takes a millisecond timeout, rounded up), so
:class:`MonotonicClock` sleeps until shortly before a deadline and then yields in a tight loop until it;
:class:`Ticker` schedules on an absolute grid (no ``sleep(0.01)`` drift) and counts late and skipped ticks.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Protocol


class Clock(Protocol):
    """A source of time in seconds and a way to wait for a moment on it."""

    def now(self) -> float:
        """Return the current time, s."""
        ...

    async def sleep_until(self, t_s: float) -> None:
        """Return at (or just after) time ``t_s``."""
        ...


class MonotonicClock:
    """Wall-clock monotonic time with a precise ``sleep_until`` (coarse sleep, then a short yielding spin)."""

    def __init__(self, spin_window_s: float = 0.0015) -> None:
        self.spin_window_s = spin_window_s

    def now(self) -> float:
        """Return time.monotonic(), s."""
        return time.monotonic()

    async def sleep_until(self, t_s: float) -> None:
        """Return within a fraction of a millisecond after ``t_s`` (host stalls aside)."""
        coarse = t_s - time.monotonic() - self.spin_window_s
        if coarse > 0.0:
            await asyncio.sleep(coarse)
        while time.monotonic() < t_s:
            await asyncio.sleep(0)  # yield: other tasks run while we wait out the last part


class ManualClock:
    """A clock that only moves when told to (tests, lockstep): ``sleep_until`` advances it."""

    def __init__(self, t0_s: float = 0.0) -> None:
        self.t_s = t0_s

    def now(self) -> float:
        """Return the current simulated time, s."""
        return self.t_s

    async def sleep_until(self, t_s: float) -> None:
        """Advance to ``t_s`` (if in the future) and yield once."""
        self.t_s = max(self.t_s, t_s)
        await asyncio.sleep(0)


@dataclass(frozen=True)
class Tick:
    """One tick of the loop: its index on the grid, when it was due and how late it ran."""

    index: int
    due_s: float
    now_s: float
    lateness_s: float
    skipped: int


class LoopStats:
    """Rolling statistics of a periodic loop: lateness percentiles, late and skipped ticks."""

    def __init__(self, window: int = 6000, late_threshold_s: float = 0.002) -> None:
        self._lateness: deque[float] = deque(maxlen=window)
        self._work: deque[float] = deque(maxlen=window)
        self.late_threshold_s = late_threshold_s
        self.ticks = 0
        self.late = 0
        self.skipped = 0

    def record(self, tick: Tick) -> None:
        """Count one tick."""
        self.ticks += 1
        self.skipped += tick.skipped
        self._lateness.append(tick.lateness_s)
        if tick.lateness_s > self.late_threshold_s:
            self.late += 1

    def record_work(self, seconds: float) -> None:
        """Count the time one tick's work took."""
        self._work.append(seconds)

    @staticmethod
    def _pct(values: deque[float], q: float) -> float:
        if not values:
            return math.nan
        s = sorted(values)
        return s[min(len(s) - 1, round(q / 100.0 * (len(s) - 1)))]

    def summary(self) -> dict[str, float]:
        """Return lateness p50/p90/p99 and work p50/p99 in ms, and the tick counters."""
        ms = 1000.0
        return {
            "ticks": float(self.ticks),
            "late_ticks": float(self.late),
            "skipped_ticks": float(self.skipped),
            "lateness_p50_ms": self._pct(self._lateness, 50) * ms,
            "lateness_p90_ms": self._pct(self._lateness, 90) * ms,
            "lateness_p99_ms": self._pct(self._lateness, 99) * ms,
            "work_p50_ms": self._pct(self._work, 50) * ms,
            "work_p99_ms": self._pct(self._work, 99) * ms,
        }


async def ticker(clock: Clock, period_s: float, start_s: float | None = None) -> AsyncIterator[Tick]:
    """Yield ticks on the grid ``start + k * period``; a tick missed entirely is skipped, not queued."""
    t0 = clock.now() if start_s is None else start_s
    k = 0
    while True:
        await clock.sleep_until(t0 + k * period_s)
        now = clock.now()
        # After a stall, run once for the latest grid point that is due; the ones before it are skipped.
        skipped = max(0, int((now - (t0 + k * period_s)) // period_s))
        k += skipped
        due = t0 + k * period_s
        yield Tick(index=k, due_s=due, now_s=now, lateness_s=now - due, skipped=skipped)
        k += 1
