"""The 100 Hz loop: the work of one tick, and the loop's timing when the real daemon flies.

* ``tick_*``: EKF (predict, plus an attitude update every other tick and a late camera fix at 20 Hz), the
  full-order law and the MAVLink pack of SET_ATTITUDE_TARGET — the per-tick work of the daemon, medians
  (DESIGN.md section 5 target <= 0.2 ms here).
* ``stall_*``: a thread spinning on time.monotonic() for 5 s counts how much time the host takes away (the
  VMs here stall for up to ~0.1 s): the yardstick for the loop figures below.
* ``flight_*``: ``companion sim`` flies the short-hop mission (vehicle-sim subprocess, real UDP, real
  detector); the loop's period jitter and lateness p50/p90/p99 and its late ticks, and the latency from
  frame capture to the setpoint that used it, all read from the flight log.
"""

from __future__ import annotations

import math
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from companion.config import (
    attitude_measurement_covariance,
    control_law,
    ekf_initial_covariance,
    ekf_settings,
    load_config,
)
from companion.estimation import ExtendedKalmanFilter
from companion.link import px4
from companion.link.codec import MavlinkCodec
from companion.planning.reference import Phase, stationary_sample

ROOT = Path(__file__).resolve().parents[1]


def tick_cost_us() -> dict[str, float]:
    """Return the median and p90 cost of one tick's EKF + control + pack, us."""
    config = load_config()
    ekf_cfg = ekf_settings(config)
    P0 = ekf_initial_covariance(config)
    x0 = np.zeros(P0.shape[0])
    x0[2] = 1.0
    m, g = config.vehicle.mass_kg, config.vehicle.gravity_m_s2
    ekf = ExtendedKalmanFilter(ekf_cfg, 0.0, x0, P0, np.array([m * g, 0.0, 0.0, 0.0]))
    R_att = attitude_measurement_covariance(config)
    R_fix = np.eye(3) * 1e-4
    law = control_law(config)
    codec = MavlinkCodec(1, 191)
    ref = stationary_sample(0.0, (0.0, 0.0, 1.0), 0.0, Phase.ROUTE)
    rng = np.random.default_rng(0)
    samples = []
    dt = 0.01
    for k in range(1, 3001):
        t = k * dt
        t0 = time.perf_counter_ns()
        if k % 2 == 0:
            ekf.update_attitude(t - 0.005, rng.normal(0, 0.005, 3), rng.normal(0, 0.01, 3), R_att)
        if k % 5 == 0:
            ekf.update_position(t - 0.05, np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.005, 3), R_fix)
        ekf.predict(t)
        state = ekf.state()
        cmd = law.command(state, ref)
        u = cmd.input_vector()
        ekf.set_input(t, u)
        codec.pack(px4.set_attitude_target(cmd, 0.5, 0, 1, 1))
        samples.append((time.perf_counter_ns() - t0) / 1000.0)
    samples = samples[200:]
    samples.sort()
    return {
        "tick_ekf_control_pack_median_us": statistics.median(samples),
        "tick_ekf_control_pack_p90_us": samples[int(0.9 * len(samples))],
    }


def stall_meter(duration_s: float = 5.0) -> dict[str, float]:
    """Return how much time a spinning thread lost to the host in gaps > 1 ms (ms per 10 s, max gap ms)."""
    gaps: list[float] = []

    def spin() -> None:
        end = time.monotonic() + duration_s
        last = time.monotonic()
        while (now := time.monotonic()) < end:
            if now - last > 0.001:
                gaps.append(now - last)
            last = now

    thread = threading.Thread(target=spin)
    thread.start()
    thread.join()
    return {
        "stall_lost_ms_per_10s": sum(gaps) * 1000.0 * 10.0 / duration_s,
        "stall_max_gap_ms": max(gaps, default=0.0) * 1000.0,
        "stall_gaps_over_1ms": float(len(gaps)),
    }


def flight_figures() -> dict[str, float]:
    """Return the loop and latency figures of a real-time simulated flight of the short-hop mission."""
    from companion.sim.realtime import run_realtime_sim

    with tempfile.TemporaryDirectory() as tmp:
        result = run_realtime_sim(
            "paper-fig4", mission=ROOT / "configs" / "missions" / "short-hop.yaml", log_dir=Path(tmp)
        )
    m = result.metrics
    keys = (
        "loop_jitter_p50_ms", "loop_jitter_p90_ms", "loop_jitter_p99_ms", "loop_lateness_p50_ms",
        "loop_lateness_p99_ms", "late_ticks_over_2ms", "work_p50_ms", "latency_ms_median", "latency_ms_p90",
        "added_latency_ms_median", "added_latency_ms_p90", "track_rms_m", "track_max_m",
    )  # fmt: skip
    out = {f"flight_{k}": float(m[k]) if m.get(k) is not None else math.nan for k in keys}
    out["flight_rows"] = float(m.get("rows", 0))
    out["flight_completed"] = 1.0 if result.completed else 0.0
    return out


def run() -> dict[str, float]:
    """Return the tick cost, the host's stalls and the loop figures of a simulated flight."""
    return {**tick_cost_us(), **stall_meter(), **flight_figures()}
