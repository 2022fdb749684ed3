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
from dataclasses import dataclass
from typing import Protocol

import numpy as np


class Clock(Protocol):
    """A source of time in seconds and a way to wait for a moment on it."""

    def now(self) -> float:
        """Return the current time, s."""
        ...

    async def sleep_until(self, t_s: float) -> None:
        """Return at (or just after) time ``t_s``."""
        ...


class MonotonicClock:
    """Wall-clock monotonic time with a precise ``sleep_until`` that does not burn the CPU.

    asyncio's sleeps wake ~1 ms late (epoll's millisecond timeout, rounded up). Rather than sleep short and
    spin out the last 1.5 ms (15 % of a core at 100 Hz, a lot on a Pi), the clock learns how late its
    sleeps wake (an average of the overshoot, at most ``spin_window_s``), asks to wake that much early, and
    yields in a short loop only for what is left (~0.1-0.3 ms).
    """

    def __init__(self, spin_window_s: float = 0.0015) -> None:
        self.spin_window_s = spin_window_s
        #: How late a coarse sleep wakes, learnt, s.
        self.wake_bias_s = min(0.001, spin_window_s)

    def now(self) -> float:
        """Return time.monotonic(), s."""
        return time.monotonic()

    async def sleep_until(self, t_s: float) -> None:
        """Return within a fraction of a millisecond after ``t_s`` (host stalls aside)."""
        target = t_s - self.wake_bias_s
        coarse = target - time.monotonic()
        if coarse > 0.0:
            await asyncio.sleep(coarse)
            late = time.monotonic() - target
            if late < 0.01:  # a host stall says nothing about the timer: leave the estimate alone
                # Aim to wake 0.1 ms early: the overshoot itself does not depend on how early we aim.
                bias = 0.9 * self.wake_bias_s + 0.1 * (late + 0.0001)
                self.wake_bias_s = min(max(bias, 0.0), self.spin_window_s)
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
    """One tick of the loop: its index on the grid, when it was due and how late it ran.

    An ``extra`` tick is one a :class:`Wakeup` called for between two grid points (a camera fix arrived:
    use it now rather than up to a period later); it is due when it runs and does not move the grid.
    """

    index: int
    due_s: float
    now_s: float
    lateness_s: float
    skipped: int
    extra: bool = False


class Wakeup:
    """Lets another task cut the ticker's wait short, once per :meth:`set` (from the event loop's thread)."""

    def __init__(self) -> None:
        self._pending = False
        self._fut: asyncio.Future[None] | None = None
        self.count = 0

    def set(self) -> None:
        """Ask for an extra tick now."""
        self._pending = True
        self.count += 1
        if self._fut is not None and not self._fut.done():
            self._fut.set_result(None)

    def take(self) -> bool:
        """Return whether an extra tick was asked for since the last take (and clear it)."""
        pending, self._pending = self._pending, False
        return pending

    async def wait(self, timeout_s: float) -> None:
        """Return after ``timeout_s``, or as soon as :meth:`set` is called."""
        if self._pending or timeout_s <= 0.0:
            return
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = loop.create_future()
        self._fut = fut
        handle = loop.call_later(timeout_s, lambda: None if fut.done() else fut.set_result(None))
        try:
            await fut
        finally:
            handle.cancel()
            self._fut = None


#: The starvation and shortage verdicts judge this many of the most recent ticks due (~2 s at 100 Hz).
WINDOW_DUE_TICKS = 200


class LoopStats:
    """Rolling statistics of a periodic loop: lateness percentiles, late and skipped ticks."""

    def __init__(self, window: int = 6000, late_threshold_s: float = 0.002) -> None:
        self._lateness: deque[float] = deque(maxlen=window)
        self._work: deque[float] = deque(maxlen=window)
        #: (ticks run, ticks skipped) of the most recent ticks, for the starvation verdict.
        self._recent: deque[int] = deque(maxlen=WINDOW_DUE_TICKS)
        self.late_threshold_s = late_threshold_s
        self.ticks = 0
        self.late = 0
        self.skipped = 0
        self.extra = 0

    def record(self, tick: Tick) -> None:
        """Count one tick (extra ticks are counted apart: they are due when they run)."""
        if tick.extra:
            self.extra += 1
            return
        self.ticks += 1
        self.skipped += tick.skipped
        self._recent.append(tick.skipped)
        self._lateness.append(tick.lateness_s)
        if tick.lateness_s > self.late_threshold_s:
            self.late += 1

    def _recent_window(self, values: deque[float]) -> tuple[int, int, float] | None:
        """Return (ticks skipped, ticks due, p90 of ``values`` over the ticks run) of the most recent ~2 s
        (200 ticks due), or None before that much has run.

        The window counts ticks *due*, not ticks run: a loop running one tick in five judged over its last
        200 ticks run looked 10 s back, into the calmer ground phase, and a daemon at 0.12 of a core on real
        PX4 landed on "no camera fix" with neither starvation nor shortage named.
        """
        recent = self._recent
        if sum(recent) + len(recent) < WINDOW_DUE_TICKS:
            return None
        run = skipped = 0
        for s in reversed(recent):
            run += 1
            skipped += s
            if run + skipped >= WINDOW_DUE_TICKS:
                break
        window = sorted(list(values)[-run:])
        p90 = window[int(0.9 * (len(window) - 1))] if window else 0.0
        return skipped, skipped + run, p90

    def _over(
        self, values: deque[float], skipped_fraction: float, p90_s: float
    ) -> tuple[int, int, float] | None:
        """Return the recent window (skipped, due, p90 of ``values``) when more than ``skipped_fraction`` of
        its ticks were skipped or the p90 exceeds ``p90_s``; None when neither (or not yet judged)."""
        window = self._recent_window(values)
        if window is None:
            return None
        skipped, due, p90 = window
        return window if skipped / due > skipped_fraction or p90 > p90_s else None

    def starvation(self, max_skipped_fraction: float = 0.75, max_late_p90_s: float = 0.03) -> str:
        """Return why the loop is starved of CPU over its most recent ~2 s ("" when it is not): too many
        ticks skipped, or most ticks running late. A host stall of 0.1 s alone does neither, nor does a busy
        machine where the law still runs at 80 Hz with ticks 8 ms late (flown fine; CI saw it and landed
        when the bounds were 25 % and 8 ms)."""
        over = self._over(self._lateness, max_skipped_fraction, max_late_p90_s)
        if over is None:
            return ""
        skipped, due, p90 = over
        return f"CPU starvation: {skipped} of {due} ticks skipped, lateness p90 {p90 * 1000:.1f} ms"

    def shortage(self, skipped_fraction: float = 0.1, work_p90_s: float = 0.01) -> str:
        """Return how the loop is short of CPU over its most recent ~2 s, short of starvation ("" when it
        is not): more than ``skipped_fraction`` of the ticks skipped, or the tick's own work (wall time: it
        waits for the GIL behind the vision thread and the receive path) over ``work_p90_s`` (the 10 ms
        period) at p90. Flown on, but a failsafe that follows says so: on real PX4 a daemon with tick work
        p90 23 ms landed on "autopilot attitude stale", which its own backlog had made (flights that
        completed the day before: p90 7 ms over the flight, 9-12 ms in their worst 2 s)."""
        over = self._over(self._work, skipped_fraction, work_p90_s)
        if over is None:
            return ""
        skipped, due, p90 = over
        return f"daemon short of CPU: {skipped} of {due} ticks skipped, tick work p90 {p90 * 1000:.1f} ms"

    def record_work(self, seconds: float) -> None:
        """Count the time one tick's work took."""
        self._work.append(seconds)

    @staticmethod
    def _pcts(values: deque[float], qs: tuple[float, ...]) -> list[float]:
        """Return the nearest-rank percentiles ``qs`` of the values (NaN each when there are none)."""
        if not values:
            return [math.nan] * len(qs)
        # One partition for all of them: a status poll sorted 6000 floats five times (~5 % of the CPU).
        a = np.fromiter(values, dtype=np.float64, count=len(values))
        ranks = [min(len(a) - 1, round(q / 100.0 * (len(a) - 1))) for q in qs]
        a.partition(ranks)
        return [float(a[r]) for r in ranks]

    def summary(self) -> dict[str, float]:
        """Return lateness p50/p90/p99 and work p50/p99 in ms, and the tick counters."""
        ms = 1000.0
        late50, late90, late99 = self._pcts(self._lateness, (50, 90, 99))
        work50, work99 = self._pcts(self._work, (50, 99))
        return {
            "ticks": float(self.ticks),
            "late_ticks": float(self.late),
            "skipped_ticks": float(self.skipped),
            "extra_ticks": float(self.extra),
            "lateness_p50_ms": late50 * ms,
            "lateness_p90_ms": late90 * ms,
            "lateness_p99_ms": late99 * ms,
            "work_p50_ms": work50 * ms,
            "work_p99_ms": work99 * ms,
        }


class Ticker:
    """Ticks on the grid ``t0 + k * period`` (async iteration); a missed tick is skipped, not queued.

    With a ``wakeup``, a :meth:`Wakeup.set` during the wait yields an extra tick at once (``extra=True``)
    and the grid goes on where it was.
    """

    def __init__(
        self,
        clock: Clock,
        period_s: float,
        start_s: float | None = None,
        wakeup: Wakeup | None = None,
        spin_window_s: float = 0.0015,
    ) -> None:
        self.clock = clock
        self.period_s = period_s
        self._t0 = start_s
        self._k = 0
        self.wakeup = wakeup
        self._spin_window_s = spin_window_s

    def __aiter__(self) -> Ticker:
        return self

    async def __anext__(self) -> Tick:
        if self._t0 is None:
            self._t0 = self.clock.now()
        p = self.period_s
        if self.clock.now() >= self._t0 + self._k * p:
            # Already due (the last tick overran the period, the CPU is scarce): let the event loop run once
            # all the same. Returning at once starved every other task - the MAVLink receive path above all -
            # for as long as the ticks overran: on a starved host the telemetry went 0.4 s unread in the
            # socket while ticks ran, and the flight ended on "link lost".
            await asyncio.sleep(0)
        wake = self.wakeup
        if wake is not None:
            await wake.wait(self._t0 + self._k * p - self.clock.now() - self._spin_window_s)
            if wake.take():
                now = self.clock.now()
                return Tick(index=self._k, due_s=now, now_s=now, lateness_s=0.0, skipped=0, extra=True)
        await self.clock.sleep_until(self._t0 + self._k * p)
        now = self.clock.now()
        # After a stall, run once for the latest grid point that is due; the ones before it are skipped.
        skipped = max(0, int((now - (self._t0 + self._k * p)) // p))
        self._k += skipped
        due = self._t0 + self._k * p
        self._k += 1
        return Tick(index=self._k - 1, due_s=due, now_s=now, lateness_s=now - due, skipped=skipped)


def ticker(clock: Clock, period_s: float, start_s: float | None = None) -> Ticker:
    """Return a :class:`Ticker` on ``clock`` (kept for callers that iterate a plain ticker)."""
    return Ticker(clock, period_s, start_s)


class VehicleTimeModel:
    """Maps the vehicle's clock (e.g. ATTITUDE.time_boot_ms) to the local monotonic clock and back.

    ``vehicle = offset + rate * local``. PX4 SITL's SIH runs on its own lockstep clock that drifts from wall
    time (sim/wall seen from 0.86 to 1.05), so the rate is fitted (least squares over ``window_s``). The
    offset comes from the *least delayed* recent sample: a message is always received after it was stamped,
    so ``vehicle_i - rate * local_i`` is at most the true offset and its maximum is the estimate. That
    maximum is taken over the last ``offset_window_s`` only: a vehicle clock that paused or slowed (a stalled
    simulator that did not catch up) puts its earlier samples above the line for as long as they are kept,
    and a 20 s maximum stepped the mapping back by the whole pause when they left, 20 s later.

    A step of the vehicle's clock (the mapping at the newest sample moves by more than ``step_s``: a pause,
    or a jump ahead to catch up) starts the window afresh, keeping the rate, so that the least-squares rate
    is never fitted across a step (a 3 s jump in a 20 s window reads as a rate 15 % fast); the rate is
    refitted once the window spans ``min_span_s`` again. A vehicle reboot (its clock jumping back by more
    than a second) restarts the fit.
    """

    def __init__(
        self,
        window_s: float = 20.0,
        min_samples: int = 20,
        refit_s: float = 1.0,
        offset_window_s: float = 1.0,
        step_s: float = 0.05,
        min_span_s: float = 5.0,
    ) -> None:
        self.window_s = window_s
        self.min_samples = min_samples
        self.step_s = step_s
        #: The rate is fitted only over at least this much time (10 ms of jitter over 0.3 s is 3 %), s.
        self.min_span_s = min_span_s
        #: The rate is refitted over the window at most this often, s (the offset follows every sample).
        self.refit_s = refit_s
        self.offset_window_s = offset_window_s
        self._samples: deque[tuple[float, float]] = deque()
        #: (local s, vehicle - rate * local) of the samples in the offset window, values decreasing: the
        #: front is the window's maximum (a sliding-window maximum, O(1) per sample).
        self._offsets: deque[tuple[float, float]] = deque()
        self.rate = 1.0
        self.offset_s: float | None = None
        self.resets = 0
        #: How often the vehicle's clock stepped (paused or jumped) and the window started afresh.
        self.steps = 0
        self._fitted_at_s = -math.inf

    def add(self, vehicle_s: float, local_s: float) -> None:
        """Record that a message stamped ``vehicle_s`` arrived at local time ``local_s``.

        O(1) per sample between refits: a refit (least squares over the window) costs O(window) and runs
        once per ``refit_s``. At 100 Hz over a 20 s window, refitting at every sample cost ~3 % of the
        daemon's CPU.
        """
        if self._samples and vehicle_s < self._samples[-1][0] - 1.0:
            self._samples.clear()  # the vehicle rebooted: its clock restarted
            self._offsets.clear()
            self.resets += 1
            self._fitted_at_s = -math.inf
            self.rate = 1.0
        before = None if self.offset_s is None or not self._samples else self.to_vehicle(local_s)
        self._samples.append((vehicle_s, local_s))
        while self._samples and local_s - self._samples[0][1] > self.window_s:
            self._samples.popleft()
        if local_s - self._fitted_at_s >= self.refit_s or self.offset_s is None:
            self._fit(local_s)
            self._fitted_at_s = local_s
        else:
            self._push_offset(local_s, vehicle_s - self.rate * local_s)
        self._trim_offsets(local_s)
        if before is not None and abs(self.to_vehicle(local_s) - before) > self.step_s:
            # The vehicle's clock stepped: what came before it says nothing of its rate any more.
            self.steps += 1
            self._samples = deque([(vehicle_s, local_s)])
            self._offsets.clear()
            self._push_offset(local_s, vehicle_s - self.rate * local_s)
            self.offset_s = self._offsets[0][1]

    def _trim_offsets(self, local_s: float) -> None:
        offsets = self._offsets
        while len(offsets) > 1 and local_s - offsets[0][0] > self.offset_window_s:
            offsets.popleft()
        self.offset_s = offsets[0][1]

    def _push_offset(self, local_s: float, value: float) -> None:
        offsets = self._offsets
        while offsets and offsets[-1][1] <= value:
            offsets.pop()
        offsets.append((local_s, value))

    def _fit(self, now_s: float) -> None:
        n = len(self._samples)
        if n >= self.min_samples and self._samples[-1][1] - self._samples[0][1] >= self.min_span_s:
            mv = sum(v for v, _ in self._samples) / n
            ml = sum(lo for _, lo in self._samples) / n
            sll = sum((lo - ml) ** 2 for _, lo in self._samples)
            if sll > 1e-6:
                slv = sum((lo - ml) * (v - mv) for v, lo in self._samples)
                self.rate = min(max(slv / sll, 0.5), 2.0)
        rate = self.rate
        self._offsets.clear()
        for v, lo in self._samples:
            if now_s - lo <= self.offset_window_s:
                self._push_offset(lo, v - rate * lo)

    @property
    def ready(self) -> bool:
        """Return whether enough samples arrived for a fitted rate."""
        return len(self._samples) >= self.min_samples

    def to_vehicle(self, local_s: float) -> float:
        """Return the vehicle time at local time ``local_s``."""
        if self.offset_s is None:
            return local_s
        return self.offset_s + self.rate * local_s

    def to_local(self, vehicle_s: float) -> float:
        """Return the local time at vehicle time ``vehicle_s``."""
        if self.offset_s is None:
            return vehicle_s
        return (vehicle_s - self.offset_s) / self.rate


#: A step of the vehicle-time mapping (against the daemon clock run on at the vehicle's rate since it was
#: last read) larger than this is not followed: the clock is re-anchored where it stands. A pause of the
#: vehicle's clock (a stalled simulator that did not catch up) or a catch-up jump of it are steps of the
#: vehicle's own time, not of ours: following a 3 s jump ended a flight on "link lost", holding still
#: through a 1.5 s step back sent no setpoints for as long. Smaller steps (the fit settling) are followed, s.
REANCHOR_STEP_S = 0.05


class VehicleClock:
    """A clock that runs at the vehicle's rate (PX4 SITL's lockstep time), never backwards, never still.

    Daemon time starts as local monotonic time; once the vehicle-time fit is ready it is anchored there and
    advances as the vehicle's clock does: ``t = anchor + (vehicle(local) - vehicle(anchor))``. So the
    reference, the filters and the 100 Hz loop keep the vehicle's pace even when SITL runs at 0.86-1.05x
    wall time. Feed it with :meth:`observe` for every message stamped with the vehicle's time.

    It follows the vehicle's pace, never its jumps: when the mapping steps by more than REANCHOR_STEP_S
    from where this clock would be at the vehicle's rate (the vehicle's clock paused, or jumped to catch
    up), the clock is re-anchored there. The 100 Hz loop ticks on this clock and every age is judged on it:
    standing still for a 1.5-2.4 s step back sent no setpoints for as long (PX4 left OFFBOARD), following a
    3 s jump aged every heartbeat by 3 s ("link lost").
    """

    def __init__(self, model: VehicleTimeModel | None = None, local: MonotonicClock | None = None) -> None:
        self.model = model or VehicleTimeModel()
        self.local = local or MonotonicClock()
        t0 = self.local.now()
        #: daemon time = anchor_daemon + (reference(local) - anchor_reference), the reference being the
        #: vehicle's fitted clock when ``_on_vehicle``, else local time (before the fit, after a reboot).
        self._anchor_daemon = t0
        self._anchor_reference = t0
        self._on_vehicle = False
        self._last = -math.inf
        self._last_local = t0
        #: How often the mapping stepped by more than REANCHOR_STEP_S and the clock was re-anchored.
        self.reanchors = 0

    def _reference(self, local_s: float) -> float:
        return self.model.to_vehicle(local_s) if self._on_vehicle else local_s

    def _anchor(self, daemon_s: float, local_s: float, on_vehicle: bool) -> None:
        self._on_vehicle = on_vehicle
        self._anchor_daemon = daemon_s
        self._anchor_reference = self._reference(local_s)

    def observe(self, vehicle_s: float) -> None:
        """Record a message stamped ``vehicle_s`` (vehicle clock) arriving now."""
        local = self.local.now()
        before = self.now()
        resets = self.model.resets
        self.model.add(vehicle_s, local)
        if self.model.resets != resets:
            # The vehicle rebooted: go on from here on local time until the fit is ready again.
            self._anchor(before, local, on_vehicle=False)
        elif not self._on_vehicle and self.model.ready:
            self._anchor(before, local, on_vehicle=True)

    def now(self) -> float:
        """Return the daemon's time, s: local before the fit is ready, the vehicle's pace after."""
        local = self.local.now()
        t = self._anchor_daemon + (self._reference(local) - self._anchor_reference)
        if self._last > -math.inf:
            rate = self.model.rate if self._on_vehicle else 1.0
            expected = self._last + rate * (local - self._last_local)
            if abs(t - expected) > REANCHOR_STEP_S:
                self.reanchors += 1
                self._anchor(expected, local, self._on_vehicle)
                t = expected
        t = max(t, self._last)
        self._last, self._last_local = t, local
        return t

    def to_local(self, t_s: float) -> float:
        """Return the local monotonic time at which the daemon clock reads ``t_s``."""
        reference = self._anchor_reference + (t_s - self._anchor_daemon)
        return self.model.to_local(reference) if self._on_vehicle else reference

    async def sleep_until(self, t_s: float) -> None:
        """Return when the daemon clock reads ``t_s``."""
        while self.now() < t_s:
            await self.local.sleep_until(self.to_local(t_s))
