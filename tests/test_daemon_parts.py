"""Daemon building blocks: sd_notify, mailboxes and queues, the deadline ticker, the GC pause meter."""

from __future__ import annotations

import asyncio
import gc
import itertools
import socket
import statistics
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.channels import DropOldestQueue, LatestMailbox
from companion.daemon.clock import LoopStats, ManualClock, MonotonicClock, ticker
from companion.daemon.cpu import CpuMeter, GcPauses
from companion.daemon.notify import Notifier


def test_that_sd_notify_sends_the_systemd_datagrams(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(path))
    server.settimeout(2.0)
    n = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "4000000"})
    assert n.enabled and n.watchdog_interval_s == 2.0
    assert n.ready("flying nothing yet")
    assert n.watchdog() and n.status("ok") and n.stopping()
    got = [server.recv(4096).decode() for _ in range(4)]
    assert got == ["READY=1\nSTATUS=flying nothing yet", "WATCHDOG=1", "STATUS=ok", "STOPPING=1"]
    server.close()


def test_that_a_notify_socket_nobody_reads_never_blocks(tmp_path: Path) -> None:
    path = tmp_path / "full.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(path))
    n = Notifier({"NOTIFY_SOCKET": str(path)})
    for _ in range(5000):  # far more than a datagram queue holds
        n.watchdog()
    assert n.errors > 0 and n.sent + n.errors == 5000
    server.close()


def test_that_sd_notify_is_silent_outside_systemd() -> None:
    n = Notifier({})
    assert not n.enabled and not n.ready() and n.watchdog_interval_s is None


def test_that_a_notify_socket_that_vanished_is_counted_not_raised(tmp_path: Path) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert not n.watchdog() and n.errors == 1


def test_that_a_mailbox_take_returns_only_unread_values_without_waiting() -> None:
    box: LatestMailbox[int] = LatestMailbox("m")
    assert box.take() is None
    box.put(1)
    box.put(2)
    assert box.take() == 2 and box.take() is None and box.peek() == 2
    assert (box.puts, box.drops) == (2, 1)


def test_that_a_drop_oldest_queue_bounds_its_depth_and_counts_drops() -> None:
    q: DropOldestQueue[int] = DropOldestQueue("q", 3)
    for i in range(10):
        q.put(i)
    assert q.drain() == [7, 8, 9]
    assert q.stats()["drops"] == 7 and q.stats()["max_depth"] == 3


def test_that_the_ticker_skips_missed_ticks_instead_of_bursting() -> None:
    async def run() -> list[int]:
        clock = ManualClock(0.0)
        seen = []
        async for tick in ticker(clock, 0.01, start_s=0.0):
            seen.append(tick.index)
            if tick.index == 2:
                clock.t_s = 0.0555  # a stall of 35 ms
            if len(seen) == 5:
                break
        return seen

    assert asyncio.run(run()) == [0, 1, 2, 5, 6]


def test_that_ticks_that_overrun_their_period_still_let_the_receive_path_read() -> None:
    # A starved host: every tick's work takes longer than the 10 ms period, so every next tick is already
    # due. The ticker must still hand the event loop over between ticks, or datagrams wait unread in the
    # socket while ticks run (0.4 s of unread telemetry ended a sih-quad flight on "link lost").
    async def run() -> tuple[int, int]:
        loop = asyncio.get_running_loop()
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        read = 0

        def on_readable() -> None:
            nonlocal read
            while True:
                try:
                    rx.recv(64)
                except BlockingIOError:
                    return
                read += 1

        loop.add_reader(rx.fileno(), on_readable)
        ticks = 0
        try:
            async for _tick in ticker(MonotonicClock(), 0.01):
                tx.sendto(b"attitude", rx.getsockname())
                end = time.perf_counter() + 0.015  # 15 ms of work in a 10 ms period
                while time.perf_counter() < end:
                    pass
                ticks += 1
                if ticks == 30:
                    break
        finally:
            loop.remove_reader(rx.fileno())
            rx.close()
            tx.close()
        return ticks, read

    ticks, read = asyncio.run(run())
    assert read >= ticks - 2, f"{read} datagrams read in {ticks} overrunning ticks"


def test_that_the_real_ticker_wakes_on_a_10ms_grid_without_drift() -> None:
    period_s = 0.01

    async def run() -> tuple[float, list[float], LoopStats]:
        clock = MonotonicClock()
        stats = LoopStats()
        wakes: list[float] = []
        start = time.monotonic()
        async for tick in ticker(clock, period_s):
            wakes.append(time.monotonic())  # when the tick reached us: read here, not taken from the tick
            stats.record(tick)
            if wakes[-1] - start >= 3.0:
                break
        return start, wakes, stats

    start, wakes, stats = asyncio.run(run())
    # The grid starts when the ticker is first awaited, microseconds after ``start``, and a tick is never
    # delivered early, nor a period late (a later one is skipped then): so each wake lies in the slot of the
    # grid point it was due at, and its phase in the slot is its lateness.
    w = np.asarray(wakes) - start
    slot = np.floor(w / period_s)
    phase_ms = (w - slot * period_s) * 1000.0
    delivered, skipped = len(w), int(slot[-1] - slot[0] + 1) - len(w)
    # Half-second windows: the earliest wakes of each (their 10th percentile) show where the grid is. A loaded
    # host makes wakes late, never early, so a drifting grid (a slow clock, a relative sleep) moves this lower
    # edge while scheduling delays do not.
    windows = [phase_ms[(w >= t) & (w < t + 0.5)] for t in np.arange(0.0, 3.0, 0.5)]
    edge_ms = [float(np.percentile(x, 10)) for x in windows if len(x) >= 10]
    print(
        f"ticker: {delivered} ticks, {skipped} skipped (ticker counted {stats.skipped}); "
        f"lateness p10/p50/p90 {np.percentile(phase_ms, 10):.2f} / {np.percentile(phase_ms, 50):.2f} / "
        f"{np.percentile(phase_ms, 90):.2f} ms; window p10 {', '.join(f'{e:.2f}' for e in edge_ms)} ms"
    )
    assert len(edge_ms) >= 5 and max(edge_ms) < 0.5, edge_ms
    # The typical wake is on time too (host stalls of ~0.1 s only make single wakes late).
    assert np.percentile(phase_ms, 50) < 3.0
    # A missed tick is skipped, not bunched: at most one tick per slot (a wake right at a slot's end can be
    # read in the next one), and the ticker's own counts and lateness agree with what was measured.
    assert np.count_nonzero(np.diff(slot) == 0) <= 2 and delivered >= 150
    assert abs(stats.skipped - skipped) <= 2, (stats.skipped, skipped)
    assert abs(stats.summary()["lateness_p50_ms"] - np.percentile(phase_ms, 50)) < 0.3


def test_that_the_vehicle_time_model_fits_a_drifting_clock_from_delayed_messages() -> None:
    import numpy as np

    from companion.daemon.clock import VehicleTimeModel

    rng = np.random.default_rng(4)
    model = VehicleTimeModel(window_s=20.0)
    rate, offset = 0.93, 12.5  # SITL running slower than wall time
    for k in range(2000):
        local = 100.0 + k * 0.01
        vehicle = offset + rate * local
        delay = 0.001 + rng.exponential(0.004)  # transport delay, always positive
        model.add(vehicle, local + delay)
    assert model.ready
    assert abs(model.rate - rate) < 0.002
    t = 118.0
    assert abs(model.to_vehicle(t) - (offset + rate * t)) < 0.003
    assert abs(model.to_local(model.to_vehicle(t)) - t) < 1e-9


def test_that_a_vehicle_reboot_restarts_the_time_fit() -> None:
    from companion.daemon.clock import VehicleTimeModel

    model = VehicleTimeModel(min_samples=5)
    for k in range(50):
        model.add(500.0 + k * 0.01, 10.0 + k * 0.01)
    model.add(0.5, 10.6)
    assert model.resets == 1 and abs(model.to_vehicle(10.6) - 0.5) < 1e-9


class _FakeLocal(MonotonicClock):
    """A local monotonic clock that reads ``t``, moved by the test."""

    def __init__(self, t_s: float) -> None:
        super().__init__()
        self.t = t_s

    def now(self) -> float:
        return self.t


def test_that_the_vehicle_clock_runs_at_the_vehicles_pace_without_jumping() -> None:
    from companion.daemon.clock import VehicleClock

    local = _FakeLocal(1000.0)
    clock = VehicleClock(local=local)
    t_before = clock.now()
    assert t_before == 1000.0  # no vehicle time yet: local time
    readings = []
    for _ in range(3000):  # 30 s of 100 Hz messages from a vehicle running at 0.9x wall time
        local.t += 0.01
        clock.observe(50.0 + 0.9 * (local.t - 1000.0))
        readings.append(clock.now())
    steps = [b - a for a, b in itertools.pairwise(readings)]
    assert min(steps) >= 0.0 and max(steps) < 0.0125, "continuous, never backwards"
    assert statistics.median(steps[-1000:]) == pytest.approx(0.009, rel=1e-3)
    assert clock.to_local(clock.now()) == pytest.approx(local.t, abs=1e-6)


def _hold_and_step_s(
    clock: Any, local: _FakeLocal, vehicle_times: Any, dt_s: float = 0.01
) -> tuple[float, float]:
    """Fly ``clock`` through ``vehicle_times`` (one per 10 ms of local time, None: no message); return the
    longest stretch of local time over which the clock did not advance, and its largest step, s."""
    longest = held = step = 0.0
    last = clock.now()
    for v in vehicle_times:
        local.t += dt_s
        if v is not None:
            clock.observe(v)
        now = clock.now()
        held = held + dt_s if now <= last else 0.0
        longest, step = max(longest, held), max(step, now - last)
        last = now
    return longest, step


def test_that_the_vehicle_clock_follows_the_vehicles_pace_but_never_its_pauses_or_jumps() -> None:
    # sih-quad flights lost OFFBOARD to 1.5-2.4 s with no tick while the loop was alive: vehicle-sim's clock
    # had paused ~20 s before (a stall it did not catch up), the fit's offset was the 20 s window's maximum,
    # the pre-pause sample, and when it left the window the mapping stepped back by the pause; "never
    # backwards" then stood the daemon clock - and the 100 Hz loop on it - still for as long. A vehicle
    # clock that jumps ahead (a catch-up under 50 % steal) aged every heartbeat by 3 s at once: link lost.
    from companion.daemon.clock import VehicleClock

    rng = np.random.default_rng(3)
    cases = {
        "a 1.5 s pause": ([(20.0, 1.5)], []),
        "3 x 0.3 s pauses": ([(20.0, 0.3), (20.4, 0.3), (20.8, 0.3)], []),
        "a 3 s jump ahead": ([], [(30.0, 3.0)]),
    }
    for name, (pauses, jumps) in cases.items():
        local = _FakeLocal(47000.0)
        clock = VehicleClock(local=local)
        times: list[float | None] = []
        v = 5.0
        for k in range(6000):  # 60 s at 100 Hz, 0.93x wall time (SIH), messages 0-10 ms late
            el = k * 0.01
            if any(a <= el < a + d for a, d in pauses):
                times.append(None)  # the vehicle's clock stands still: nothing is sent
                continue
            v += 0.0093 + sum(j for a, j in jumps if abs(el - a) < 0.005)
            times.append(v - float(rng.uniform(0.0, 0.01)))
        held, step = _hold_and_step_s(clock, local, times)
        assert held <= 0.03 and step <= 0.06, (name, held, step)
        assert clock.reanchors >= 1, name
        # Between the steps it keeps the vehicle's pace.
        t0, l0 = clock.now(), local.t
        _hold_and_step_s(clock, local, [v + 0.0093 * (i + 1) for i in range(500)])
        assert (clock.now() - t0) / (local.t - l0) == pytest.approx(0.93, abs=0.01), name


def test_that_a_position_sigma_blip_is_forgiven_but_a_lasting_one_or_a_long_gap_is_not() -> None:
    from dataclasses import replace

    import numpy as np

    from companion.config import control_law, ekf_initial_covariance, ekf_settings, flight_params, load_config
    from companion.estimation import ExtendedKalmanFilter
    from companion.flight import FlightCore

    config = load_config()
    core = FlightCore(flight_params(config), control_law(config))
    n = 15
    base = ExtendedKalmanFilter(
        ekf_settings(config), 0.0, np.zeros(n), ekf_initial_covariance(config), [4.0, 0.0, 0.0, 0.0]
    ).health()
    fit = replace(base, position_sigma_m=0.05, last_fix_age_s=0.05, last_attitude_age_s=0.02)
    loose = replace(fit, position_sigma_m=0.2)
    problem = core._estimator_problem
    assert problem(replace(fit, t_s=1.0)) == ""
    # Above max_position_sigma_m (0.15) for less than sigma_grace_s (0.3 s): still fit to fly on.
    assert [problem(replace(loose, t_s=t)) for t in (1.0, 1.1, 1.2)] == ["", "", ""]
    assert problem(replace(fit, t_s=1.25)) == ""  # back down: the grace starts again
    problems = [problem(replace(loose, t_s=t)) for t in (1.3, 1.5, 1.6)]
    assert problems[:2] == ["", ""] and problems[2] == "position sigma 0.200 m > 0.15"
    assert problem(replace(fit, t_s=2.0, last_fix_age_s=3.0)) == "no fix for 3.0 s"
    assert problem(replace(fit, t_s=2.0, finite=False)) == "not finite"
    assert problem(None) == "no estimate yet"
    # A stale input is named as one, not as a filter that failed.
    assert problem(replace(fit, t_s=2.0, last_attitude_age_s=0.8)) == "autopilot attitude stale (0.80 s old)"
    # After the loop itself stalled (a host freeze of 1.6 s, seen once in 30 flights) the telemetry gets
    # max_attitude_age_s to arrive before it counts as stale.
    core._telemetry_grace_until_s = 3.5
    assert problem(replace(fit, t_s=3.0, last_attitude_age_s=1.58)) == ""
    assert problem(replace(fit, t_s=3.5, last_attitude_age_s=2.08)) == "autopilot attitude stale (2.08 s old)"
    # The camera's age too: a freeze of 3.6 s found the last fix 3.6 s old (over max_fix_age_s, 2.5 s) with
    # the frames of the freeze still unread; during the grace the stall is not counted, after it it is.
    core._telemetry_grace_until_s, core._stall_s = 10.5, 3.55
    assert problem(replace(fit, t_s=10.0, last_fix_age_s=3.6)) == ""
    assert core._fix_age(10.0, replace(fit, t_s=10.0, last_fix_age_s=3.6)) == pytest.approx(0.05)
    assert problem(replace(fit, t_s=10.5, last_fix_age_s=4.1)) == "no fix for 4.1 s"
    assert problem(replace(fit, t_s=10.2, last_fix_age_s=6.25)) == "no fix for 2.7 s"  # a gap before it too


def test_that_a_starved_loop_is_named_as_such_but_one_host_stall_is_not() -> None:
    from companion.daemon.clock import Tick

    def run(ticks: list[tuple[float, int]]) -> str:
        stats = LoopStats()
        for k, (late_s, skipped) in enumerate(ticks):
            stats.record(Tick(k, k * 0.01, k * 0.01 + late_s, late_s, skipped))
        return stats.starvation()

    assert run([(0.0005, 0)] * 200) == ""
    assert run([(0.0005, 0)] * 150 + [(0.1, 10)] + [(0.0005, 0)] * 49) == ""  # one 0.1 s host stall
    # A busy machine where the law still runs at ~80 Hz, ticks 8 ms late (CI landed on it once): flown.
    assert run([(0.008, 0)] * 156 + [(0.008, 1)] * 44) == ""
    assert run([(0.035, 0)] * 200).startswith("CPU starvation: 0 of 200 ticks skipped, lateness p90 35.0 ms")
    assert run([(0.001, 1)] * 200) == ""  # the law at 50 Hz: flown (two flights had landed on it)
    assert run([(0.001, 4)] * 200).startswith("CPU starvation: 160 of 200 ticks skipped")
    # Judged over the last ~2 s of ticks due, not of ticks run: a calm ground phase 5-10 s back, then a
    # loop running one tick in five (a daemon at 0.12 of a core on real PX4) is starved now.
    assert run([(0.001, 0)] * 150 + [(0.001, 4)] * 50).startswith("CPU starvation: 160 of 200 ticks skipped")
    assert run([(0.035, 0)] * 100) == ""  # not judged before ~2 s of ticks


def test_that_a_loop_short_of_cpu_is_noted_but_a_busy_one_is_not() -> None:
    from companion.daemon.clock import Tick

    def run(ticks: list[tuple[int, float]]) -> str:
        stats = LoopStats()
        for k, (skipped, work_s) in enumerate(ticks):
            stats.record(Tick(k, k * 0.01, k * 0.01 + 0.001, 0.001, skipped))
            stats.record_work(work_s)
        return stats.shortage()

    assert run([(0, 0.004)] * 180 + [(0, 0.009)] * 20) == ""  # a completed PX4 flight's worst 2 s
    assert run([(0, 0.006)] * 160 + [(0, 0.023)] * 40) == (
        "daemon short of CPU: 0 of 200 ticks skipped, tick work p90 23.0 ms"
    )
    assert run([(0, 0.002)] * 170 + [(1, 0.002)] * 30).startswith("daemon short of CPU: 30 of 200 ticks")
    assert run([(0, 0.023)] * 100) == ""  # not judged before ~2 s of ticks


def _step_on_route(**observed: Any) -> tuple[Any, Any]:
    """Return (state, decision) of one executive step on a hover route in OFFBOARD, a fresh fix and a fit
    estimate unless ``observed`` (Observation fields) says otherwise."""
    from companion.executive import ENGAGED, ExecutiveState, FlightState, Observation, Plan, step
    from companion.planning.reference import HoverReference

    plan = Plan("p", HoverReference((0.0, 0.0, 1.0), 10.0))
    state = ExecutiveState(flight=FlightState.ROUTE, plan=plan, flying=plan)
    assert state.flight in ENGAGED
    fields: dict[str, Any] = {
        "t_s": 1.0,
        "link_ok": True,
        "vehicle_mode": "OFFBOARD",
        "armed": True,
        "landed": False,
        "estimator_ok": True,
        "fix_age_s": 0.05,
        "position_m": np.array([0.0, 0.0, 1.0]),
    }
    return step(state, Observation(**(fields | observed)))


def test_that_a_failsafe_names_a_loop_short_of_cpu_beside_its_own_reason() -> None:
    from companion.executive import FlightState

    stale = {"estimator_ok": False, "estimator_problem": "autopilot attitude stale (0.51 s old)"}
    note = "daemon short of CPU: 0 of 200 ticks skipped, tick work p90 23.0 ms"
    state, decision = _step_on_route(**stale, cpu_note=note)
    assert state.flight is FlightState.LANDING
    assert decision.events[-1].endswith(
        "failsafe (estimator unhealthy (autopilot attitude stale (0.51 s old)); "
        "daemon short of CPU: 0 of 200 ticks skipped, tick work p90 23.0 ms): land"
    )
    # Without the note the reason is the estimator's alone.
    _, decision = _step_on_route(**stale)
    assert decision.events[-1].endswith("(autopilot attitude stale (0.51 s old))): land")


def test_that_the_executive_lands_on_purpose_when_the_cpu_is_starved() -> None:
    from companion.executive import FlightState

    state, decision = _step_on_route(
        cpu_problem="CPU starvation: 150 of 350 ticks skipped, lateness p90 3.0 ms"
    )
    assert state.flight is FlightState.LANDING
    assert decision.events[-1].endswith(
        "failsafe (CPU starvation: 150 of 350 ticks skipped, lateness p90 3.0 ms): land"
    )


def test_that_a_wakeup_runs_an_extra_tick_at_once_and_leaves_the_grid_where_it_was() -> None:
    import time

    from companion.daemon.clock import Wakeup

    async def run() -> list[tuple[bool, float, float]]:
        clock = MonotonicClock()
        wake = Wakeup()
        out: list[tuple[bool, float, float]] = []
        loop = asyncio.get_running_loop()
        t0 = clock.now()
        # A fix arrives 23 ms after the start: between the grid points at 20 and 30 ms.
        loop.call_at(loop.time() + 0.023, wake.set)
        async for tick in ticker_with(clock, 0.01, wake):
            out.append((tick.extra, tick.now_s - t0, tick.due_s - t0))
            if len(out) >= 6:
                break
        return out

    def ticker_with(clock: MonotonicClock, period: float, wake: Wakeup):  # type: ignore[no-untyped-def]
        from companion.daemon.clock import Ticker

        return Ticker(clock, period, wakeup=wake)

    t_start = time.monotonic()
    ticks = asyncio.run(run())
    assert time.monotonic() - t_start < 5.0
    extras = [t for t in ticks if t[0]]
    assert len(extras) == 1
    _, ran_s, due_s = extras[0]
    assert 0.023 <= ran_s < 0.023 + 0.05 and due_s == ran_s  # at once (host stalls aside), due when it ran
    grid = [due - ticks[0][2] for extra, _, due in ticks if not extra]
    # The grid is untouched: 0, 10, 20, 30, 40 ms from its start.
    assert all(abs(d - round(d / 0.01) * 0.01) < 1e-9 for d in grid)
    assert [round(d / 0.01) for d in grid] == [0, 1, 2, 3, 4]


def test_that_gc_pauses_are_counted_per_generation_while_the_hook_is_installed() -> None:
    pauses = GcPauses()
    gc.collect()
    assert pauses.summary()["collections"] == [0, 0, 0], "no hook before start()"
    pauses.start()
    try:
        garbage = []
        for _ in range(200):  # reference cycles: only the collector frees them
            a: list[object] = []
            a.append(a)
            garbage.append(a)
        del garbage, a
        gc.collect()
        gc.collect(0)
        s = pauses.summary()
        assert s["collections"][2] >= 1 and s["collections"][0] >= 1, s
        assert 0.0 < s["max_ms"][2] <= s["total_ms"][2], s
    finally:
        pauses.close()
    gc.collect()
    assert pauses.summary()["collections"][2] == s["collections"][2], "no counting after close()"


def test_that_a_flights_cpu_is_split_by_thread_and_loop_section_from_a_snapshot() -> None:
    meter = CpuMeter()
    meter.add("tick", 1.0)  # before the snapshot: not this span's
    before = meter.snapshot({"mavlink_receive": 2.0})

    def spin() -> None:
        t_end = time.thread_time() + 0.3
        while time.thread_time() < t_end:
            pass

    worker = threading.Thread(target=spin, name="spinner")
    worker.start()
    time.sleep(0.05)  # the spinner alive when the span ends, and running beside an idle main thread
    meter.add("tick", 0.01)
    span = meter.since(before, {"mavlink_receive": 2.02})
    worker.join()
    assert span["span_s"] > 0.0 and span["cpu_s"] >= 0.0
    sections = span["sections_percent_of_core"]
    assert sections["tick"] == pytest.approx(100.0 * 0.01 / span["span_s"], rel=0.03)
    assert sections["mavlink_receive"] == pytest.approx(100.0 * 0.02 / span["span_s"], rel=0.03)
    threads = span["threads_percent_of_core"]
    assert "spinner" in threads and "MainThread" in threads
