"""Lockstep batch simulation: the pure core (plant, control law, thrust map) stepped on a simulated clock.

No sockets, no sleeps: runs as fast as the CPU allows. The plant is integrated with RK4 at the scenario's
physics rate; the controller runs at ``control.rate_hz`` on the state it is shown; commands reach the plant
through the attitude loop's pure delay; the vehicle's true thrust map (its own hover thrust) turns the
normalised command into newtons, so a wrong configured hover thrust shows up as it would in flight.

Uplink fades (:class:`UplinkFade`, a MAVLink loss burst towards the autopilot) keep the plant on the last
command it got while the law and the estimator carry on; :func:`search_fades` forks one nominal run at
each searched start time to find the moment where a fade does the most harm.
"""

from __future__ import annotations

import copy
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
from companion.planning.reference import Phase, ReferenceSample
from companion.sim.estimation_loop import EstimationRecord, SimulatedEstimation
from companion.sim.scenarios import Scenario, StepSpec
from companion.state import EUL, N_STATE, POS, VEL, VehicleState

FloatArray = npt.NDArray[np.float64]

#: A run is declared diverged when the true position is this far from the reference, m.
DIVERGENCE_M = 10.0
#: A commanded tilt this close to the limit counts as riding it, rad (the limit is met by bisection).
TILT_LIMIT_TOLERANCE_RAD = 1e-6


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


@dataclass(frozen=True)
class UplinkFade:
    """A fade of the uplink (a MAVLink loss burst): no command reaches the vehicle from ``start_s`` for
    ``duration_s``.

    The vehicle keeps flying the last command it got, as PX4 does with its last offboard setpoint until
    COM_OF_LOSS_T; the estimator and the control law go on as if every command had arrived, because nothing
    tells the companion that they did not.
    """

    start_s: float
    duration_s: float = 0.2

    def covers(self, t_s: float) -> bool:
        """Return whether a command sent at ``t_s`` is lost."""
        return self.start_s <= t_s < self.start_s + self.duration_s


def command_tilt_rad(cmd_euler_rad: FloatArray) -> FloatArray:
    """Return the commanded tilt per (roll, pitch, yaw) row: the body z axis' angle from the vertical, rad."""
    c = np.cos(cmd_euler_rad[:, 0]) * np.cos(cmd_euler_rad[:, 1])
    return np.asarray(np.arccos(np.clip(c, -1.0, 1.0)))


class LockstepSim:
    """One lockstep run, stepped one control tick at a time; :meth:`fork` copies it mid-run.

    The run is deterministic for a seed, and a fork carries on exactly as the original would (same random
    streams): a fork with an extra fade differs from the original only by what the fade does.
    """

    def __init__(
        self,
        scenario: Scenario,
        config: Config,
        seed: int = 0,
        *,
        record_nees: bool = False,
        fades: Sequence[UplinkFade] = (),
    ) -> None:
        self.scenario = scenario
        self.config = config
        self.fades = tuple(fades)
        self.record_nees = record_nees
        self.rng = np.random.default_rng(seed)
        self.trajectory = scenario.trajectory()
        self.plant = scenario.vehicle.plant_params()  # the truth
        self.true_thrust = replace(
            thrust_map(config), hover_thrust=scenario.vehicle.hover_thrust, mass_kg=scenario.vehicle.mass_kg
        )
        self.wind = scenario.wind.field()
        self.law = build_law(config)
        self.hte = hover_thrust_estimator(config)
        self.hte_on = config.control.hover_thrust_estimator.enabled
        self.hover_est = self.hte.initial(config.vehicle.hover_thrust)

        self.dt = 1.0 / config.control.rate_hz
        self.substeps = max(1, round(scenario.physics_rate_hz / config.control.rate_hz))
        self.h = self.dt / self.substeps
        self.n = math.floor(self.trajectory.duration_s / self.dt + 1e-9) + 1

        start = self.trajectory.sample(0.0)
        self.x = hover_state(start.position_m, start.yaw_rad)
        plant = self.plant
        self.delay = CommandDelay(
            plant.attitude.delay_s, [plant.mass_kg * plant.gravity_m_s2, 0.0, 0.0, start.yaw_rad]
        )
        noise = scenario.sensors.state_noise
        self.sig = np.concatenate(
            [
                np.full(3, noise.position_m),
                np.full(3, noise.velocity_m_s),
                np.full(3, math.radians(noise.attitude_deg)),
                np.full(3, noise.attitude_rate_rad_s),
            ]
        )
        self.accel_sigma = scenario.sensors.accel_sigma_m_s2
        # The estimator's randomness has its own streams, so the noisy-truth mode draws exactly as before.
        self.estimation: SimulatedEstimation | None = None
        if scenario.state_source == "ekf":
            model = config.vehicle.plant_params()
            u0_model = np.array([model.mass_kg * model.gravity_m_s2, 0.0, 0.0, start.yaw_rad])
            self.estimation = SimulatedEstimation(
                scenario, config, np.random.default_rng([seed, 1]), self.x, u0_model, self.n, record_nees
            )
        pn = scenario.process_noise
        self.truth_rng = np.random.default_rng([seed, 2])
        truth_psd = ProcessNoise(
            acceleration_psd=pn.acceleration_m_s2_per_rt_hz**2,
            euler_acceleration_psd=pn.euler_acceleration_rad_s2_per_rt_hz**2,
            disturbance_psd=pn.disturbance_m_s2_per_rt_s**2,
        )
        self.noisy_truth_dynamics = any(vars(truth_psd).values())
        self.truth_noise_factor = np.zeros((0, 0))
        if self.noisy_truth_dynamics:
            # Each physics step gets the exact discrete noise of the truth's linear part (the Van Loan
            # integral the filter's Q is), so white noise enters through the step, not as a kick at its end.
            self.truth_noise_factor = _covariance_factor(
                process_noise_covariance(truth_psd, self.h, N_STATE_DISTURBANCE, plant)
            )
        self.w_walk = np.zeros(3)  # the random-walk part of the external acceleration (process_noise)
        self.hte_every = max(1, round(config.control.rate_hz / scenario.sensors.attitude.rate_hz))
        self.tmap = thrust_map(config, self.hover_est.hover_thrust)

        # What each tick flew, by reference (appends, not array stores, in the loop); stacked into the
        # record's columns by :meth:`result`. The states appended are never modified afterwards.
        self.truth_log: list[FloatArray] = []
        self.seen_log: list[FloatArray] = []
        self.ref_log: list[ReferenceSample] = []
        # (t, cmd roll, pitch, yaw, thrust N, normalised thrust, hover thrust, delivered)
        self.scalar_log: list[tuple[float, float, float, float, float, float, float, float]] = []
        self.k = 0
        self.diverged_at_s: float | None = None
        #: |p_true - p_ref| at the last tick, m.
        self.error_m = 0.0

    @property
    def done(self) -> bool:
        """Return whether the run has flown its last tick (or diverged)."""
        return self.k >= self.n or self.diverged_at_s is not None

    @property
    def t_s(self) -> float:
        """Return the time of the next control tick, s."""
        return self.k * self.dt

    def fork(self, fades: Sequence[UplinkFade] = ()) -> LockstepSim:
        """Return a copy that carries on from here, with ``fades`` added; its logs start empty."""
        logs = self.truth_log, self.seen_log, self.ref_log, self.scalar_log
        shared = (self.scenario, self.config, self.trajectory, self.plant, self.wind, self.truth_noise_factor)
        memo: dict[int, object] = {id(obj): obj for obj in shared}
        self.truth_log, self.seen_log, self.ref_log, self.scalar_log = [], [], [], []
        try:
            twin = copy.deepcopy(self, memo)
        finally:
            self.truth_log, self.seen_log, self.ref_log, self.scalar_log = logs
        twin.fades = (*self.fades, *fades)
        return twin

    def step(self) -> None:
        """Fly one control tick: sense, estimate, command, integrate the plant to the next tick."""
        k, dt = self.k, self.dt
        t = k * dt
        x = self.x
        trajectory, law, estimation = self.trajectory, self.law, self.estimation
        ref_now = trajectory.sample(t)
        if estimation is not None:
            estimation.sense(t, x)
            state = estimation.estimate(t, x, self.wind(t) + self.w_walk if self.record_nees else None)
            x_seen = estimation.last_vector
        else:
            x_seen = x + self.sig * self.rng.standard_normal(12)
            state = VehicleState.from_vector(t, x_seen)
        ref_ahead = trajectory.sample(t + law.lookahead_s) if law.lookahead_s > 0.0 else ref_now
        cmd = law.command(state, ref_ahead)
        hover_est = self.hover_est
        if self.tmap.hover_thrust != hover_est.hover_thrust:  # rebuilt only when the estimate moved
            self.tmap = thrust_map(self.config, hover_est.hover_thrust)
        thrust_norm = self.tmap.normalise(cmd.thrust_n)
        delivered = not any(f.covers(t) for f in self.fades)
        if delivered:  # a lost command never reaches the plant: it keeps the last one (the delay's)
            u_true = [self.true_thrust.newtons(thrust_norm), cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad]
            self.delay.push(t, u_true)
        if estimation is not None:
            u_model = [self.tmap.newtons(thrust_norm), cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad]
            estimation.command_sent(t, np.array(u_model))

        self.truth_log.append(x)
        self.seen_log.append(x_seen)
        self.ref_log.append(ref_now)
        self.scalar_log.append(
            (
                t,
                cmd.roll_rad,
                cmd.pitch_rad,
                cmd.yaw_rad,
                cmd.thrust_n,
                thrust_norm,
                hover_est.hover_thrust,
                1.0 if delivered else 0.0,
            )
        )
        self.k = k + 1

        err = math.dist(x[:3].tolist(), ref_now.position_m.tolist())
        self.error_m = err
        if not math.isfinite(err) or err > DIVERGENCE_M:
            self.diverged_at_s = t
            return

        plant, wind, h = self.plant, self.wind, self.h
        for i in range(self.substeps):
            ts = t + i * h
            if estimation is not None and i > 0:
                estimation.sense(ts, x)
            u = self.delay.applied(ts)

            wind_now = _with_offset(wind, self.w_walk) if self.noisy_truth_dynamics else wind

            x = plant_step(ts, x, u, h, plant, wind_now)
            if self.noisy_truth_dynamics:
                # White noise on the accelerations, integrated over the step: the W of eq. 10.
                kick = self.truth_noise_factor.dot(self.truth_rng.standard_normal(N_STATE_DISTURBANCE))
                x += kick[:N_STATE]
                self.w_walk = self.w_walk + kick[N_STATE:]
        self.x = x

        if self.hte_on and k % self.hte_every == 0:
            u = self.delay.applied(t + dt)
            az = (
                _vertical_acceleration(t + dt, x, u, plant, wind)
                + self.accel_sigma * self.rng.standard_normal()
            )
            tilt_cos = math.cos(x_seen[EUL][0]) * math.cos(x_seen[EUL][1])
            self.hover_est = self.hte.update(hover_est, dt * self.hte_every, az, thrust_norm, tilt_cos)

    def result(self, started_s: float) -> LockstepResult:
        """Return the record and metrics of the ticks flown; ``started_s``: ``time.perf_counter()`` when the
        run began (the real-time factor counts the stacking of the record's columns as part of the run)."""
        scenario, config = self.scenario, self.config
        true_rows, est_rows = np.array(self.truth_log), np.array(self.seen_log)
        scalars = np.array(self.scalar_log)
        ref_log = self.ref_log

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
        delivered = column(scalars, 7) > 0.5
        wall = time.perf_counter() - started_s
        diverged_at = self.diverged_at_s
        rows = len(record.t_s)
        metrics = compute_metrics(
            record,
            scenario=scenario.name,
            law=config.control.law,
            completed=diverged_at is None,
            settle_s=scenario.settle_s,
        )
        extra: dict[str, float] = {"realtime_factor": (rows * self.dt) / wall if wall > 0 else math.inf}
        tilt = command_tilt_rad(record.cmd_euler_rad)
        extra["cmd_tilt_max_rad"] = float(np.max(tilt)) if rows else math.nan
        limit = command_limits(config).max_tilt_rad - TILT_LIMIT_TOLERANCE_RAD
        extra["cmd_tilt_at_limit_fraction"] = float(np.mean(tilt >= limit)) if rows else math.nan
        extra["commands_lost"] = float(np.count_nonzero(~delivered))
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
        est_record = self.estimation.record() if self.estimation is not None else None
        if est_record is not None:
            settled = est_record.t_s >= scenario.settle_s
            est_err = est_record.position_error_m[settled]
            health = est_record.health
            extra.update(
                {
                    "estimate_position_rms_m": float(np.sqrt(np.mean(est_err**2)))
                    if len(est_err)
                    else math.nan,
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


def run_lockstep(
    scenario: Scenario,
    config: Config,
    seed: int = 0,
    *,
    record_nees: bool = False,
    fades: Sequence[UplinkFade] = (),
) -> LockstepResult:
    """Return the result of flying ``scenario`` with ``config`` (already merged with the scenario).

    ``record_nees`` also records the estimator's NEES against the truth at every tick (for consistency
    tests; costs a solve per tick). ``fades`` are uplink fades to inject (see :class:`UplinkFade`).
    """
    started = time.perf_counter()
    sim = LockstepSim(scenario, config, seed, record_nees=record_nees, fades=fades)
    while not sim.done:
        sim.step()
    return sim.result(started)


@dataclass(frozen=True)
class FadeOutcome:
    """What one uplink fade did, over the window from its start to ``recovery_s`` after its end."""

    start_s: float
    #: The largest tracking error |p_true - p_ref| in the window, m (what the geofence margin must hold).
    deviation_m: float
    #: The largest distance from where the same flight without the fade was, m (what the fade did).
    displacement_m: float
    #: The largest tracking error in the same window without the fade, m.
    nominal_m: float
    #: When the displacement was largest, s.
    peak_at_s: float


@dataclass(frozen=True)
class FadeSearch:
    """Uplink fades of one length started at each searched time of a flight, and the flight without them."""

    duration_s: float
    recovery_s: float
    #: The flight without a fade.
    nominal: LockstepResult
    #: One per searched start time, in time order.
    outcomes: tuple[FadeOutcome, ...]

    @property
    def worst(self) -> FadeOutcome:
        """Return the outcome with the largest deviation from the reference."""
        return max(self.outcomes, key=lambda o: o.deviation_m)


#: A faded run that has come back this close to the nominal one (m) is not followed further.
_REJOINED_M = 1e-3
#: ... for this long (s), and not before this long after the fade's end.
_REJOINED_FOR_S = 0.2
_REJOIN_AFTER_S = 0.5


def _fade_pass(
    scenario: Scenario,
    config: Config,
    seed: int,
    starts: Sequence[int],
    nominal: FlightRecord,
    fade_ticks: int,
    recovery_ticks: int,
) -> list[FadeOutcome]:
    """Return the outcome of a fade of ``fade_ticks`` control ticks started at each tick index of ``starts``.

    A fresh run (identical to ``nominal``: same seed) is stepped to each start and forked there with the fade,
    so every fade meets exactly the state, noise and estimate the nominal flight had at that moment. A fork is
    followed to the window's end, or until it has rejoined the nominal flight (then the rest of the window's
    tracking error is the nominal one, to within ``_REJOINED_M``).
    """
    base = LockstepSim(scenario, config, seed)
    dt = base.dt
    nominal_err = np.linalg.norm(nominal.true_position_m - nominal.ref_position_m, axis=1)
    n = len(nominal_err)
    out: list[FadeOutcome] = []
    for k0 in sorted(starts):
        while base.k < k0 and not base.done:
            base.step()
        if base.done:
            break
        end = min(k0 + fade_ticks + recovery_ticks, n)
        twin = base.fork([UplinkFade(k0 * dt - 0.5 * dt, fade_ticks * dt)])
        deviation, displacement, peak_k, rejoined_ticks = 0.0, 0.0, k0, 0
        k = k0
        while k < end and not twin.done:
            twin.step()  # flies tick k; twin.x is the state at tick k + 1
            k += 1
            if twin.diverged_at_s is not None:
                deviation = displacement = math.inf
                break
            if k >= n:
                break
            off = math.dist(twin.x[:3].tolist(), nominal.true_position_m[k].tolist())
            deviation = max(deviation, math.dist(twin.x[:3].tolist(), nominal.ref_position_m[k].tolist()))
            if off > displacement:
                displacement, peak_k = off, k
            rejoined_ticks = rejoined_ticks + 1 if off < _REJOINED_M else 0
            if k >= k0 + fade_ticks + _REJOIN_AFTER_S / dt and rejoined_ticks * dt >= _REJOINED_FOR_S:
                if k + 1 < end:
                    deviation = max(deviation, float(np.max(nominal_err[k + 1 : end])) + _REJOINED_M)
                break
        out.append(
            FadeOutcome(
                start_s=k0 * dt,
                deviation_m=deviation,
                displacement_m=displacement,
                nominal_m=float(np.max(nominal_err[k0:end])) if end > k0 else math.nan,
                peak_at_s=peak_k * dt,
            )
        )
    return out


def search_fades(
    scenario: Scenario,
    config: Config,
    *,
    seed: int = 0,
    duration_s: float = 0.2,
    recovery_s: float = 1.5,
    stride_s: float = 0.05,
    refine: int = 5,
    between_s: tuple[float, float] | None = None,
) -> FadeSearch:
    """Return the outcomes of an uplink fade of ``duration_s`` started all along the flight.

    Searched: the route (a scenario without one: its hold after ``settle_s``; or the starts ``between_s``),
    as far as a fade and its recovery fit before the flight ends: a start every ``stride_s``, then every
    control tick within ``stride_s`` of the ``refine`` highest local maxima of those — so the worst moment is
    found by search, not by the luck of one fade's timing (``stride_s`` = one tick searches every start).
    Each fade is judged over its ``duration_s`` and the ``recovery_s`` after it (the displacement it causes
    peaks 0.5-0.8 s after its start).
    """
    if duration_s <= 0.0 or recovery_s < 0.0 or stride_s <= 0.0:
        raise ValueError(
            f"fade search: duration_s ({duration_s}) and stride_s ({stride_s}) must be > 0, "
            f"recovery_s ({recovery_s}) >= 0"
        )
    nominal = run_lockstep(scenario, config, seed)
    record = nominal.record
    dt = 1.0 / config.control.rate_hz
    if between_s is not None:
        searched = np.nonzero((record.t_s >= between_s[0]) & (record.t_s <= between_s[1]))[0]
    else:
        on_route = record.phase == PHASE_CODES[Phase.ROUTE]
        searched = np.nonzero(on_route if np.any(on_route) else record.t_s >= scenario.settle_s)[0]
    if not len(searched):
        raise ValueError(f"fade search: no start time to search in scenario {scenario.name!r} ({between_s=})")
    fade_ticks = max(1, round(duration_s / dt))
    recovery_ticks = round(recovery_s / dt)
    stride = max(1, round(stride_s / dt))
    # A fade and its recovery must fit in the flight (a route's hold after it gives them room).
    lo, hi = int(searched[0]), min(int(searched[-1]), len(record.t_s) - 1 - fade_ticks - recovery_ticks)
    if hi < lo:
        raise ValueError(f"fade search: no room for a {duration_s} s fade and {recovery_s} s of recovery")
    coarse = list(range(lo, hi + 1, stride))
    outcomes = _fade_pass(scenario, config, seed, coarse, record, fade_ticks, recovery_ticks)
    done = set(coarse)
    # Refine around distinct hills of the coarse curve (its local maxima), the highest first.
    dev = [o.deviation_m for o in outcomes]
    peaks = [
        i
        for i in range(len(dev))
        if (i == 0 or dev[i] >= dev[i - 1]) and (i == len(dev) - 1 or dev[i] >= dev[i + 1])
    ]
    fine: set[int] = set()
    for i in sorted(peaks, key=lambda i: dev[i], reverse=True)[:refine]:
        k = round(outcomes[i].start_s / dt)
        fine.update(j for j in range(max(lo, k - stride + 1), min(hi, k + stride - 1) + 1) if j not in done)
    if fine:
        outcomes += _fade_pass(scenario, config, seed, sorted(fine), record, fade_ticks, recovery_ticks)
    return FadeSearch(
        duration_s=fade_ticks * dt,
        recovery_s=recovery_ticks * dt,
        nominal=nominal,
        outcomes=tuple(sorted(outcomes, key=lambda o: o.start_s)),
    )
