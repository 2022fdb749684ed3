"""Per-call cost of the EKF of eq. 10 (15 states with disturbance, numpy), and the same steps in FilterPy.

The data is a recorded open-loop flight (companion.sim.recorded): camera fixes at 20 Hz arriving 50 ms late,
attitude + body rates at 50 Hz, inputs at 100 Hz. Each figure is the median over repeated calls.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from bench.timing import median_call_us
from companion.config import Config, attitude_measurement_covariance, ekf_initial_covariance, ekf_settings
from companion.estimation import (
    ExtendedKalmanFilter,
    attitude_innovation,
    attitude_jacobian,
    attitude_measurement,
    attitude_residual,
    gain_and_nis,
    gain_and_nis_direct,
    joseph_update,
    position_jacobian,
    predict_covariance,
    process_noise_covariance,
    step_coefficients,
    transition,
)
from companion.messages import AttitudeSample
from companion.sim.recorded import record_sequence
from companion.sim.scenarios import CameraSensorSpec


def _fly(latency_s: float) -> tuple[ExtendedKalmanFilter, dict[str, list[int]]]:
    """Fly the filter through a 30 s recorded sequence; return it and the ns of each kind of call."""
    config = Config()
    R = attitude_measurement_covariance(config)
    ticks = record_sequence(30.0, seed=0, camera=CameraSensorSpec(latency_s=latency_s))
    x0 = np.zeros(15)
    x0[:12] = ticks[0].x_true
    f = ExtendedKalmanFilter(ekf_settings(config), 0.0, x0, ekf_initial_covariance(config), ticks[0].u)
    calls: dict[str, list[int]] = {"predict": [], "attitude": [], "position": [], "tick": []}
    clock = time.perf_counter_ns
    for tick in ticks:
        t_tick = clock()
        for m in sorted(tick.arrived, key=lambda m: m.t_s):
            if m.t_s > f.t_s + 1e-9:  # time the predict to the measurement apart from the update
                t0 = clock()
                f.predict(m.t_s)
                calls["predict"].append(clock() - t0)
            t0 = clock()
            if isinstance(m, AttitudeSample):
                f.update_attitude(m.t_s, m.euler_rad, m.body_rates_rad_s, R)
                calls["attitude"].append(clock() - t0)
            else:
                f.update_position(m.t_s, m.position_m, m.covariance_m2)
                calls["position"].append(clock() - t0)
        if tick.t_s > f.t_s + 1e-9:
            t0 = clock()
            f.predict(tick.t_s)
            calls["predict"].append(clock() - t0)
        f.set_input(tick.t_s, tick.u)
        calls["tick"].append(clock() - t_tick)
    return f, calls


def _median_us(samples: list[int]) -> float:
    return statistics.median(samples[len(samples) // 10 :]) / 1000.0  # skip the first 10 %: warm-up


def run() -> dict[str, float]:
    """Return median microseconds of predict, updates, a tick, a 50 ms-late replay, and FilterPy's steps."""
    out: dict[str, float] = {}
    _, on_time = _fly(0.0)
    base, late = _fly(0.05)
    out["predict_10ms_us"] = _median_us(on_time["predict"])
    out["attitude_update_us"] = _median_us(on_time["attitude"])
    out["position_update_us"] = _median_us(on_time["position"])
    out["predict_plus_attitude_update_us"] = out["predict_10ms_us"] + out["attitude_update_us"]
    out["predict_plus_position_update_us"] = out["predict_10ms_us"] + out["position_update_us"]
    out["late_fix_50ms_replay_us"] = _median_us(late["position"])
    # The mean carries the replays (one tick in five); the median is a tick without one.
    ticks = late["tick"][len(late["tick"]) // 10 :]
    out["tick_with_50ms_late_fixes_mean_us"] = statistics.fmean(ticks) / 1000.0
    out["tick_with_50ms_late_fixes_median_us"] = statistics.median(ticks) / 1000.0
    ticks = record_sequence(0.1, seed=0)
    u = ticks[-1].u
    R = attitude_measurement_covariance(Config())
    z_att = attitude_measurement(base.x) + 0.001
    p_fix = base.x[:3] + 0.005
    R_pos = np.eye(3) * 1e-4

    # What dominates: the kernels the filter runs, alone.
    model, noise = base.settings.model, base.settings.noise
    x, P = base.x, base.P
    c = step_coefficients(model, 0.01, 15)
    Q = process_noise_covariance(noise, 0.01, 15, model)
    _, F = transition(x, u, model, c)
    y, H = attitude_innovation(z_att, x)
    K, _ = gain_and_nis(P, H, R, y)
    out["kernel_transition_x_and_F_us"] = median_call_us(lambda: transition(x, u, model, c, wrap_yaw=True))
    out["kernel_predict_covariance_us"] = median_call_us(lambda: predict_covariance(P, F, Q))
    out["kernel_attitude_innovation_and_H_us"] = median_call_us(lambda: attitude_innovation(z_att, x))
    out["kernel_gain_and_nis_6_us"] = median_call_us(lambda: gain_and_nis(P, H, R, y))
    out["kernel_joseph_update_6_us"] = median_call_us(lambda: joseph_update(x, P, y, K, H, R))
    y_pos = p_fix - x[:3]
    out["kernel_gain_and_nis_direct_3_us"] = median_call_us(
        lambda: gain_and_nis_direct(P, slice(0, 3), R_pos, y_pos)
    )

    # FilterPy on the same model: predict (our x and F handed in) and the attitude update.
    from filterpy.kalman import ExtendedKalmanFilter as FilterPyEKF

    class Model(FilterPyEKF):  # type: ignore[misc]
        def predict_x(self, u: object = 0) -> None:
            self.x = self.x_next

    fp = Model(dim_x=15, dim_z=6)
    fp.x, fp.P, fp.Q = x.copy(), P.copy(), Q

    def fp_predict() -> None:
        fp.x_next, fp.F = transition(fp.x, u, model, c)
        fp.predict()
        fp.P = P.copy()  # keep the covariance from growing over the repeats

    def fp_update() -> None:
        fp.x = x.copy()
        fp.P = P.copy()
        fp.update(z_att, attitude_jacobian, attitude_measurement, R=R, residual=attitude_residual)

    out["filterpy_predict_us"] = median_call_us(fp_predict)
    out["filterpy_attitude_update_us"] = median_call_us(fp_update)
    H_pos = position_jacobian(15)

    def fp_pos() -> None:
        fp.x = x.copy()
        fp.P = P.copy()
        fp.update(p_fix, lambda _x: H_pos, lambda xx: xx[:3], R=R_pos)

    out["filterpy_position_update_us"] = median_call_us(fp_pos)
    kernels = out["kernel_transition_x_and_F_us"] + out["kernel_predict_covariance_us"]
    kernels += out["kernel_attitude_innovation_and_H_us"] + out["kernel_gain_and_nis_6_us"]
    kernels += out["kernel_joseph_update_6_us"]
    theirs = out["filterpy_predict_us"] + out["filterpy_attitude_update_us"]
    # One step = predict + 6-D attitude update; the filter object includes its history bookkeeping.
    out["filterpy_over_filter_per_step_x"] = theirs / out["predict_plus_attitude_update_us"]
    out["filterpy_over_kernels_per_step_x"] = theirs / kernels
    return out
