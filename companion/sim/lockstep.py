"""Lockstep batch simulation: the pure core (plant, control law, thrust map) stepped on a simulated clock.

No sockets, no sleeps: runs as fast as the CPU allows. The plant is integrated with RK4 at the scenario's
physics rate; the controller runs at ``control.rate_hz`` on the state it is shown; commands reach the plant
through the attitude loop's pure delay; the vehicle's true thrust map (its own hover thrust) turns the
normalised command into newtons, so a wrong configured hover thrust shows up as it would in flight.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from companion.config import Config, command_limits, hover_thrust_estimator, load_config, thrust_map
from companion.control import ControlLaw, FullOrderLaw, PaperLaw
from companion.dynamics import CommandDelay, PlantParams, WindField, hover_state, plant_step
from companion.estimation import N_STATE_DISTURBANCE, ProcessNoise, process_noise_covariance
from companion.metrics import (
    PHASE_CODES,
    FlightMetrics,
    FlightRecord,
    compute_metrics,
    step_response_figures,
)
from companion.planning.reference import ReferenceSample
from companion.sim.estimation_loop import EstimationRecord, SimulatedEstimation
from companion.sim.scenarios import Scenario, StepSpec
from companion.state import EUL, N_STATE, POS, VEL, VehicleState

FloatArray = npt.NDArray[np.float64]

#: A run is declared diverged when the true position is this far from the reference, m.
DIVERGENCE_M = 10.0


def _with_offset(wind: WindField, offset_m_s2: FloatArray) -> WindField:
    """Return the wind plus a constant offset (the random-walk part of the truth's process noise)."""

    def shifted(t_s: float) -> FloatArray:
        out: FloatArray = wind(t_s) + offset_m_s2
        return out

    return shifted


def _covariance_factor(Q: FloatArray) -> FloatArray:
    """Return L with L L^T = Q for a symmetric positive semi-definite Q (zero rows allowed)."""
    w, V = np.linalg.eigh(Q)
    L: FloatArray = V * np.sqrt(np.clip(w, 0.0, None))
    return L


def _vertical_acceleration(
    t_s: float, x: FloatArray, u: FloatArray, plant: PlantParams, wind: WindField
) -> float:
    """Return the true vertical acceleration, m/s^2: plant_derivative(...)[5], the same expression."""
    f = float(u[0]) / plant.mass_kg
    kd = plant.drag_n_per_m_s / plant.mass_kg
    w_z = float(wind(t_s)[2])
    return math.cos(x[6]) * math.cos(x[7]) * f - plant.gravity_m_s2 - kd * float(x[5]) + w_z


def build_law(config: Config) -> ControlLaw:
    """Return the configured control law on the configured vehicle model."""
    model = config.vehicle.plant_params()
    limits = command_limits(config)
    if config.control.law == "paper":
        return PaperLaw(config.control.paper.gains(), model, limits)
    return FullOrderLaw(config.control.full_order.gains(), model, limits)


def scenario_config(scenario: Scenario, path: Path | None = None, overrides: Sequence[str] = ()) -> Config:
    """Return the config for a scenario run: the file's, with the scenario's vehicle as the model, then the
    scenario's ``set`` overrides, then the user's (which win)."""
    return load_config(path, [*scenario.set, *overrides], sections={"vehicle": scenario.vehicle})


@dataclass(frozen=True)
class LockstepResult:
    """A finished lockstep run: the record, its metrics and how fast it ran."""

    record: FlightRecord
    metrics: FlightMetrics
    wall_time_s: float
    realtime_factor: float
    diverged_at_s: float | None
    #: The estimator's record when the controller flew on the EKF (state_source: ekf).
    estimation: EstimationRecord | None = None


def run_lockstep(
    scenario: Scenario, config: Config, seed: int = 0, *, record_nees: bool = False
) -> LockstepResult:
    """Return the result of flying ``scenario`` with ``config`` (already merged with the scenario).

    ``record_nees`` also records the estimator's NEES against the truth at every tick (for consistency
    tests; costs a solve per tick).
    """
    rng = np.random.default_rng(seed)
    trajectory = scenario.trajectory()
    plant = scenario.vehicle.plant_params()  # the truth
    true_thrust = replace(
        thrust_map(config), hover_thrust=scenario.vehicle.hover_thrust, mass_kg=scenario.vehicle.mass_kg
    )
    wind = scenario.wind.field()
    law = build_law(config)
    hte = hover_thrust_estimator(config)
    hte_on = config.control.hover_thrust_estimator.enabled
    hover_est = hte.initial(config.vehicle.hover_thrust)

    dt = 1.0 / config.control.rate_hz
    substeps = max(1, round(scenario.physics_rate_hz / config.control.rate_hz))
    h = dt / substeps
    n = math.floor(trajectory.duration_s / dt + 1e-9) + 1

    start = trajectory.sample(0.0)
    x = hover_state(start.position_m, start.yaw_rad)
    delay = CommandDelay(
        plant.attitude.delay_s, [plant.mass_kg * plant.gravity_m_s2, 0.0, 0.0, start.yaw_rad]
    )
    noise = scenario.sensors.state_noise
    sig = np.concatenate(
        [
            np.full(3, noise.position_m),
            np.full(3, noise.velocity_m_s),
            np.full(3, math.radians(noise.attitude_deg)),
            np.full(3, noise.attitude_rate_rad_s),
        ]
    )
    accel_sigma = scenario.sensors.accel_sigma_m_s2
    # The estimator's randomness has its own streams, so the noisy-truth mode draws exactly as before.
    estimation: SimulatedEstimation | None = None
    if scenario.state_source == "ekf":
        model = config.vehicle.plant_params()
        u0_model = np.array([model.mass_kg * model.gravity_m_s2, 0.0, 0.0, start.yaw_rad])
        estimation = SimulatedEstimation(
            scenario, config, np.random.default_rng([seed, 1]), x, u0_model, n, record_nees
        )
    pn = scenario.process_noise
    truth_rng = np.random.default_rng([seed, 2])
    truth_psd = ProcessNoise(
        acceleration_psd=pn.acceleration_m_s2_per_rt_hz**2,
        euler_acceleration_psd=pn.euler_acceleration_rad_s2_per_rt_hz**2,
        disturbance_psd=pn.disturbance_m_s2_per_rt_s**2,
    )
    noisy_truth_dynamics = any(vars(truth_psd).values())
    if noisy_truth_dynamics:
        # Each physics step gets the exact discrete noise of the truth's linear part (the Van Loan integral
        # the filter's Q is), so white noise enters through the step, not as a kick at its end.
        truth_noise_factor = _covariance_factor(
            process_noise_covariance(truth_psd, h, N_STATE_DISTURBANCE, plant)
        )
    w_walk = np.zeros(3)  # the random-walk part of the external acceleration (process_noise)
    hte_every = max(1, round(config.control.rate_hz / scenario.sensors.attitude.rate_hz))

    # What each tick flew, by reference (appends, not array stores, in the loop); stacked into the record's
    # columns after it, inside the timed part. The states appended are never modified afterwards.
    truth_log: list[FloatArray] = []
    seen_log: list[FloatArray] = []
    ref_log: list[ReferenceSample] = []
    # (t, cmd roll, pitch, yaw, thrust N, normalised thrust, hover thrust)
    scalar_log: list[tuple[float, float, float, float, float, float, float]] = []
    diverged_at: float | None = None

    tmap = thrust_map(config, hover_est.hover_thrust)
    wall0 = time.perf_counter()
    rows = n
    for k in range(n):
        t = k * dt
        ref_now = trajectory.sample(t)
        if estimation is not None:
            estimation.sense(t, x)
            state = estimation.estimate(t, x, wind(t) + w_walk if record_nees else None)
            x_seen = estimation.last_vector
        else:
            x_seen = x + sig * rng.standard_normal(12)
            state = VehicleState.from_vector(t, x_seen)
        ref_ahead = trajectory.sample(t + law.lookahead_s) if law.lookahead_s > 0.0 else ref_now
        cmd = law.command(state, ref_ahead)
        if tmap.hover_thrust != hover_est.hover_thrust:  # rebuilt only when the estimate moved
            tmap = thrust_map(config, hover_est.hover_thrust)
        thrust_norm = tmap.normalise(cmd.thrust_n)
        u_true = np.array([true_thrust.newtons(thrust_norm), cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad])
        delay.push(t, u_true)
        if estimation is not None:
            u_model = [tmap.newtons(thrust_norm), cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad]
            estimation.command_sent(t, np.array(u_model))

        truth_log.append(x)
        seen_log.append(x_seen)
        ref_log.append(ref_now)
        scalar_log.append(
            (t, cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad, cmd.thrust_n, thrust_norm, hover_est.hover_thrust)
        )

        err = math.dist(x[:3].tolist(), ref_now.position_m.tolist())
        if not math.isfinite(err) or err > DIVERGENCE_M:
            diverged_at = t
            rows = k + 1
            break

        for i in range(substeps):
            ts = t + i * h
            if estimation is not None and i > 0:
                estimation.sense(ts, x)
            u = delay.applied(ts)

            wind_now = _with_offset(wind, w_walk) if noisy_truth_dynamics else wind

            x = plant_step(ts, x, u, h, plant, wind_now)
            if noisy_truth_dynamics:
                # White noise on the accelerations, integrated over the step: the W of eq. 10.
                kick = truth_noise_factor.dot(truth_rng.standard_normal(N_STATE_DISTURBANCE))
                x += kick[:N_STATE]
                w_walk = w_walk + kick[N_STATE:]

        if hte_on and k % hte_every == 0:
            u = delay.applied(t + dt)
            az = _vertical_acceleration(t + dt, x, u, plant, wind) + accel_sigma * rng.standard_normal()
            tilt_cos = math.cos(x_seen[EUL][0]) * math.cos(x_seen[EUL][1])
            hover_est = hte.update(hover_est, dt * hte_every, az, thrust_norm, tilt_cos)

    true_rows, est_rows = np.array(truth_log), np.array(seen_log)
    scalars = np.array(scalar_log)

    def column(rows_: FloatArray, cut: slice | int) -> FloatArray:
        return np.ascontiguousarray(rows_[:, cut])

    record = FlightRecord(
        t_s=column(scalars, 0),
        phase=np.array([PHASE_CODES[r.phase] for r in ref_log], dtype=np.int8),
        ref_position_m=np.array([r.position_m for r in ref_log], dtype=np.float64),
        ref_velocity_m_s=np.array([r.velocity_m_s for r in ref_log], dtype=np.float64),
        true_position_m=column(true_rows, POS),
        true_velocity_m_s=column(true_rows, VEL),
        true_euler_rad=column(true_rows, EUL),
        est_position_m=column(est_rows, POS),
        est_velocity_m_s=column(est_rows, VEL),
        est_euler_rad=column(est_rows, EUL),
        cmd_euler_rad=column(scalars, slice(1, 4)),
        cmd_thrust_n=column(scalars, 4),
        cmd_thrust_normalised=column(scalars, 5),
        hover_thrust=column(scalars, 6),
    )
    wall = time.perf_counter() - wall0  # the record's columns are part of the run
    metrics = compute_metrics(
        record,
        scenario=scenario.name,
        law=config.control.law,
        completed=diverged_at is None,
        settle_s=scenario.settle_s,
    )
    extra: dict[str, float] = {"realtime_factor": (rows * dt) / wall if wall > 0 else math.inf}
    if isinstance(scenario.reference, StepSpec):
        ref = scenario.reference
        for axis, name in enumerate("xyz"):
            if abs(ref.end_m[axis] - ref.start_m[axis]) > 1e-9:
                figs = step_response_figures(
                    record.t_s,
                    record.true_position_m[:, axis],
                    ref.start_m[axis],
                    ref.end_m[axis],
                    ref.step_at_s,
                )
                extra.update({f"step_{name}_{k}": v for k, v in figs.items()})
    if diverged_at is not None:
        extra["diverged_at_s"] = diverged_at
    est_record = estimation.record() if estimation is not None else None
    if est_record is not None:
        settled = est_record.t_s >= scenario.settle_s
        est_err = est_record.position_error_m[settled]
        health = est_record.health
        extra.update(
            {
                "estimate_position_rms_m": float(np.sqrt(np.mean(est_err**2))) if len(est_err) else math.nan,
                "position_nis_mean": float(np.nanmean(est_record.position_nis))
                if len(est_record.position_nis)
                else math.nan,
                "attitude_nis_mean": float(np.nanmean(est_record.attitude_nis))
                if len(est_record.attitude_nis)
                else math.nan,
                "position_fixes_accepted": float(health.position_accepted),
                "position_fixes_rejected": float(health.position_rejected),
            }
        )
    metrics = replace(metrics, extra=extra)
    return LockstepResult(
        record=record,
        metrics=metrics,
        wall_time_s=wall,
        realtime_factor=extra["realtime_factor"],
        diverged_at_s=diverged_at,
        estimation=est_record,
    )
