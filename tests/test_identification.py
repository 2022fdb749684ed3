"""Vehicle identification: a flight of companion's own dynamics with known parameters is recovered."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.cli import main
from companion.config import load_config, to_builtins
from companion.dynamics import (
    STANDARD_GRAVITY_M_S2,
    AttitudeResponse,
    CommandDelay,
    PlantParams,
    attitude_transition,
    hover_state,
    plant_step,
)
from companion.flightlog import COLUMNS, FlightLogWriter
from companion.identification import (
    FlightSeries,
    IdentificationError,
    attitude_filter,
    flown_rows,
    fresh_samples,
    identify,
)

G = STANDARD_GRAVITY_M_S2
AXES = ("roll", "pitch", "yaw")


@dataclass(frozen=True)
class Vehicle:
    """The truth the synthetic flight is flown with."""

    time_constant_s: tuple[float, float, float] = (0.085, 0.095, 0.12)
    damping: tuple[float, float, float] = (0.6, 0.55, 0.7)
    delay_s: float = 0.05
    hover_thrust: float = 0.49
    drag_n_per_m_s: float = 1.0
    mass_kg: float = 1.0


def synthetic_flight(
    rng: np.random.Generator, vehicle: Vehicle, *, duration_s: float = 30.0, excited: bool = True
) -> dict[str, Any]:
    """Return flight-log columns of an open-loop flight of eq. 1-2 as the daemon would log it.

    The commands are attitude steps of up to 6 deg held 0.3-0.8 s (yaw steps of up to 10 deg) and thrust
    steps of 4 % around the tilt-compensated hover thrust, sent at 100 Hz with up to 0.4 ms of lateness; the
    plant runs at 1 kHz behind a pure delay. Like the daemon's rows, each holds the latest sample that has
    arrived: the autopilot's attitude at 50.3 Hz with 0.5 deg noise (and its age, ``att_age_ms``), the
    simulator's truth at 100.7 Hz (attitude with 0.5 deg noise, velocity quantised to 1 cm/s as SIH sends
    it); the EKF's velocity is the true one plus 0.02 m/s noise, at the tick.
    """
    plant = PlantParams(
        mass_kg=vehicle.mass_kg,
        drag_n_per_m_s=vehicle.drag_n_per_m_s,
        attitude=AttitudeResponse(vehicle.time_constant_s, vehicle.damping, vehicle.delay_s),
    )
    n_rows = int(duration_s / 0.01)
    lateness = rng.uniform(0.0, 0.0004, n_rows)
    tick = np.arange(n_rows) * 0.01
    t_row = tick + lateness
    cmd = np.zeros((n_rows, 3))
    thrust_step = np.zeros(n_rows)
    if excited:
        i = 0
        while i < n_rows:
            hold = int(rng.uniform(0.3, 0.8) / 0.01)
            cmd[i : i + hold, 0:2] = np.radians(rng.uniform(-6.0, 6.0, 2))
            cmd[i : i + hold, 2] = np.radians(rng.uniform(-10.0, 10.0))
            thrust_step[i : i + hold] = rng.uniform(-0.04, 0.04)
            i += hold
    thrust = vehicle.hover_thrust * (1.0 + thrust_step) / (np.cos(cmd[:, 0]) * np.cos(cmd[:, 1]))
    att_period, truth_period = 1.0 / 50.3, 1.0 / 100.7
    next_att, next_truth = rng.uniform(0.0, att_period), rng.uniform(0.0, truth_period)
    sigma_att = math.radians(0.5)
    x = hover_state([0.0, 0.0, 1.0])
    delay = CommandDelay(vehicle.delay_s, [vehicle.mass_kg * G, 0.0, 0.0, 0.0])
    att = np.full(3, np.nan)
    att_t = math.nan
    true_e = np.full(3, np.nan)
    true_v = np.full(3, np.nan)
    out = {name: np.full(n_rows, np.nan) for name in COLUMNS}
    dt = 0.001
    row = 0
    t = 0.0
    while row < n_rows:
        while next_att <= t:
            att = x[6:9] + sigma_att * rng.standard_normal(3)
            att_t = t
            next_att += att_period
        while next_truth <= t:
            true_e = x[6:9] + sigma_att * rng.standard_normal(3)
            true_v = np.round(x[3:6] * 100.0) / 100.0
            next_truth += truth_period
        while row < n_rows and t_row[row] <= t:
            u1 = thrust[row] / vehicle.hover_thrust * vehicle.mass_kg * G
            delay.push(t_row[row], [u1, *cmd[row]])
            out["t_s"][row], out["tick_s"][row] = t_row[row], tick[row]
            out["stream"][row] = 1.0
            for j, a in enumerate(AXES):
                out[f"cmd_{a}_rad"][row] = cmd[row, j]
                out[f"att_{a}_rad"][row] = att[j]
                out["att_age_ms"][row] = (t_row[row] - att_t) * 1000.0
                out[f"true_{a}_rad"][row] = true_e[j]
            for j, v in enumerate(("vx", "vy", "vz")):
                out[f"true_{v}_m_s"][row] = true_v[j]
                out[f"est_{v}_m_s"][row] = x[3 + j] + 0.02 * rng.standard_normal()
            out["true_z_m"][row] = out["est_z_m"][row] = x[2]
            out["cmd_thrust_norm"][row] = thrust[row]
            out["hover_thrust"][row] = vehicle.hover_thrust
            row += 1
        x = plant_step(t, x, delay.applied(t), dt, plant)
        t = round(t + dt, 9)
    # The first half second streams setpoints before OFFBOARD engages, as the executive does.
    state = np.where(tick < 0.5, "engaging", "route").astype(object)
    out["state"] = state
    out["phase"] = np.where(state == "route", "route", "").astype(object)
    out["setpoint"] = np.where(state == "route", "track", "idle").astype(object)
    return out


def series_of(columns: dict[str, Any], source: str = "autopilot") -> FlightSeries:
    """Return the identification input of synthetic columns, as `companion identify` builds it."""
    att = "att_{}_rad" if source == "autopilot" else "true_{}_rad"
    vel = "est_{}_m_s" if source == "autopilot" else "true_{}_m_s"
    euler = np.stack([columns[att.format(a)] for a in AXES], axis=1)
    velocity = np.stack([columns[vel.format(v)] for v in ("vx", "vy", "vz")], axis=1)
    return FlightSeries(
        t_s=columns["t_s"],
        flown=flown_rows(columns["state"], columns["stream"], columns["est_z_m"]),
        sent=columns["stream"] == 1.0,
        cmd_euler_rad=np.stack([columns[f"cmd_{a}_rad"] for a in AXES], axis=1),
        cmd_thrust_norm=columns["cmd_thrust_norm"],
        euler_rad=np.where(fresh_samples(euler)[:, None], euler, np.nan),
        velocity_m_s=np.where(fresh_samples(velocity)[:, None], velocity, np.nan),
        euler_received=True,
        velocity_received=source == "truth",
    )


@pytest.fixture(scope="module")
def flight() -> dict[str, Any]:
    return synthetic_flight(np.random.default_rng(7), Vehicle())


def test_that_the_delayed_attitude_filter_is_eq_2_stepped_exactly_behind_the_delay() -> None:
    rng = np.random.default_rng(1)
    T, d, tau, h = 0.09, 0.55, 0.0537, 0.01
    u = np.repeat(rng.uniform(-0.1, 0.1, 30), 5)  # held commands, 150 steps of h
    from scipy.signal import lfilter

    b, a = attitude_filter(T, d, tau, h)
    fast = lfilter(b, a, u)
    # Reference: eq. 2 stepped exactly at h/100, the command switching tau after each grid time.
    fine = 100
    p11, p12, p21, p22, g1, g2 = attitude_transition(T, d, h / fine)
    x = np.zeros(2)
    lag = round(tau / (h / fine))
    want = np.empty(len(u))
    for j in range(len(u) * fine):
        if j % fine == 0:
            want[j // fine] = x[0]
        k = (j - lag) // fine
        ref = u[k] if k >= 0 else 0.0
        x = np.array([p11 * x[0] + p12 * x[1] + g1 * ref, p21 * x[0] + p22 * x[1] + g2 * ref])
    np.testing.assert_allclose(fast, want, atol=1e-12)


@pytest.mark.parametrize("source", ["autopilot", "truth"])
def test_that_a_flight_of_known_dynamics_is_recovered(flight: dict[str, Any], source: str) -> None:
    # Tolerances: over seeds 0-5 (both sources) the errors were T <= 3.4 %, d <= 1.6 %, delay per axis
    # <= 5 ms (formal std ~2 ms), shared delay <= 2.4 ms (std ~1 ms), hover <= 1e-4, drag <= 1.1 %.
    vehicle = Vehicle()
    result = identify(series_of(flight, source), vehicle.mass_kg)
    for i, fit in enumerate(result.axes):
        assert fit.identified, fit.reason
        assert fit.time_constant_s == pytest.approx(vehicle.time_constant_s[i], rel=0.05)
        assert fit.damping == pytest.approx(vehicle.damping[i], rel=0.05)
        assert fit.delay_s == pytest.approx(vehicle.delay_s, abs=0.006)
        # Stated fit quality: residual at the noise (0.5 deg), most of the variance explained.
        assert math.degrees(fit.rms_residual_rad) == pytest.approx(0.5, rel=0.15)
        assert fit.vaf > 0.9
        assert fit.n_samples > 1000
        # The formal std is honest to within a factor of a few (seeds 0-5: |error| <= 3.1 std).
        assert abs(fit.time_constant_s - vehicle.time_constant_s[i]) < 5.0 * fit.time_constant_std_s
        assert abs(fit.delay_s - vehicle.delay_s) < 5.0 * fit.delay_std_s
    shared = result.shared
    assert shared.axes == AXES
    assert shared.delay_s == pytest.approx(vehicle.delay_s, abs=0.004)
    np.testing.assert_allclose(shared.time_constant_s, vehicle.time_constant_s, rtol=0.05)
    np.testing.assert_allclose(shared.damping, vehicle.damping, rtol=0.05)
    thrust = result.thrust
    assert thrust.hover_thrust == pytest.approx(vehicle.hover_thrust, abs=0.002)
    assert thrust.drag_identified
    assert thrust.drag_n_per_m_s == pytest.approx(vehicle.drag_n_per_m_s, rel=0.03)
    assert min(thrust.r_squared) > 0.9


def test_that_the_autopilots_own_sample_times_are_used_where_the_log_has_them(flight: dict[str, Any]) -> None:
    from dataclasses import replace

    series = series_of(flight)
    stamped = replace(series, euler_valid_t_s=flight["t_s"] - flight["att_age_ms"] / 1000.0)
    # Stamps 10 ms later than the samples were taken read as a loop 10 ms slower to respond.
    late = replace(series, euler_valid_t_s=flight["t_s"] - flight["att_age_ms"] / 1000.0 + 0.010)
    delay = identify(stamped, 1.0).shared.delay_s
    assert delay == pytest.approx(Vehicle().delay_s, abs=0.004)
    assert identify(late, 1.0).shared.delay_s - delay == pytest.approx(0.010, abs=0.001)


def test_that_a_flight_without_excitation_is_refused_naming_the_axes() -> None:
    columns = synthetic_flight(np.random.default_rng(3), Vehicle(), duration_s=10.0, excited=False)
    with pytest.raises(IdentificationError, match=r"roll not identified: not excited.*pitch not identified"):
        identify(series_of(columns), 1.0)


def test_that_a_flight_that_never_flew_offboard_is_refused(flight: dict[str, Any]) -> None:
    columns = dict(flight)
    columns["state"] = np.full(len(columns["t_s"]), "engaging", dtype=object)
    with pytest.raises(IdentificationError, match="no flown OFFBOARD segment"):
        identify(series_of(columns), 1.0)


def test_that_a_takeoff_counts_from_lift_off_and_landing_never() -> None:
    state = ["engaging"] * 3 + ["takeoff"] * 5 + ["route"] * 3 + ["landing"] * 2
    height = [0.0] * 3 + [0.0, 0.02, 0.05, 0.12, 0.3] + [1.0] * 3 + [0.5, 0.1]
    stream = [1] * 12 + [0]
    flown = flown_rows(np.array(state, dtype=object), np.array(stream), np.array(height))
    assert flown.tolist() == [False] * 6 + [True] * 5 + [False] * 2


def test_that_only_rows_with_a_new_sample_count_as_fresh() -> None:
    values = np.array([[1.0, 2.0], [1.0, 2.0], [1.0, 2.5], [np.nan, 2.5], [1.0, 2.5]])
    assert fresh_samples(values).tolist() == [True, False, True, False, True]


def _write_log(directory: Path, columns: dict[str, Any], mass_kg: float) -> Path:
    config = to_builtins(load_config(overrides=[f"vehicle.mass_kg={mass_kg}"]))
    writer = FlightLogWriter(directory, {"mission": "synthetic", "config": config}, queue_rows=10**5)
    for i in range(len(columns["t_s"])):
        writer.row([columns[c][i] if c in columns else math.nan for c in COLUMNS])
    writer.close(timeout_s=60.0)
    return directory


def test_that_the_cli_prints_a_vehicle_block_that_loads_as_a_config(
    flight: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = _write_log(tmp_path / "log", flight, mass_kg=1.0)
    assert main(["identify", str(log), "--json", str(tmp_path / "fit.json")]) == 0
    printed = capsys.readouterr().out
    assert "roll" in printed and "VAF" in printed
    block = printed[printed.index("vehicle:") :]
    (tmp_path / "vehicle.yaml").write_text(block, encoding="utf-8")
    vehicle = load_config(tmp_path / "vehicle.yaml").vehicle
    truth = Vehicle()
    assert vehicle.mass_kg == 1.0
    assert vehicle.hover_thrust == pytest.approx(truth.hover_thrust, abs=0.005)
    assert vehicle.drag_n_per_m_s == pytest.approx(truth.drag_n_per_m_s, rel=0.03)
    np.testing.assert_allclose(vehicle.attitude.time_constant_s, truth.time_constant_s, rtol=0.05)
    np.testing.assert_allclose(vehicle.attitude.damping, truth.damping, rtol=0.05)
    assert vehicle.attitude.delay_s == pytest.approx(truth.delay_s, abs=0.004)
    assert (tmp_path / "fit.json").read_text().count('"hover_thrust"') >= 1


def test_that_the_cli_refuses_a_missing_dir_or_missing_columns_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["identify", str(tmp_path / "nowhere")]) == 2
    assert "no such directory" in capsys.readouterr().err
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "flight.csv").write_text("t_s,state\n0,route\n1,route\n", encoding="utf-8")
    assert main(["identify", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "missing columns" in err and "cmd_roll_rad" in err and len(err.strip().splitlines()) == 1


def test_that_the_cli_refuses_truth_on_a_log_without_it(
    flight: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    columns = {k: v for k, v in flight.items() if not k.startswith("true_")}
    columns["true_z_m"] = flight["true_z_m"]
    log = _write_log(tmp_path / "real", columns, mass_kg=1.0)
    assert main(["identify", str(log), "--source", "truth"]) == 2
    assert "no truth from the simulator" in capsys.readouterr().err


def test_that_the_cli_refuses_an_unexcited_flight_with_exit_1_naming_the_axes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    columns = synthetic_flight(np.random.default_rng(4), Vehicle(), duration_s=8.0, excited=False)
    log = _write_log(tmp_path / "still", columns, mass_kg=1.0)
    assert main(["identify", str(log)]) == 1
    err = capsys.readouterr().err
    assert "roll not identified: not excited" in err and str(log) in err


@pytest.mark.slow
def test_that_a_closed_loop_lockstep_route_of_the_px4_like_vehicle_is_recovered() -> None:
    # The real controller on its EKF flies route A (the attitude commands come from the closed loop, and
    # so depend on the sensor noise); 0.5 deg of noise is added to the logged true attitude. Route A as the
    # paper flies it (corners at 13.8 m/s^3, acceleration steps): the shipped mission's jerk limits leave
    # the attitude too little excitation above 0.5 Hz to identify from (identify says "not excited").
    import msgspec

    from companion.sim.lockstep import run_lockstep, scenario_config
    from companion.sim.scenarios import RouteSpec, load_scenario

    scenario = load_scenario("px4-like")
    route = msgspec.structs.replace(
        scenario.reference, set=["max_normal_jerk_m_s3=null", "ramp_jerk_m_s3=null"]
    )
    assert isinstance(route, RouteSpec)
    scenario = msgspec.structs.replace(scenario, reference=route)
    record = run_lockstep(scenario, scenario_config(scenario), seed=3).record
    rng = np.random.default_rng(5)
    n = len(record.t_s)
    result = identify(
        FlightSeries(
            t_s=record.t_s,
            flown=record.phase >= 0,
            sent=np.ones(n, dtype=bool),
            cmd_euler_rad=record.cmd_euler_rad,
            cmd_thrust_norm=record.cmd_thrust_normalised,
            euler_rad=record.true_euler_rad + math.radians(0.5) * rng.standard_normal((n, 3)),
            velocity_m_s=record.true_velocity_m_s,
            euler_received=False,
            velocity_received=False,
        ),
        scenario.vehicle.mass_kg,
    )
    truth = scenario.vehicle
    shared = result.shared
    assert shared.axes == ("roll", "pitch")  # route A flies with a fixed yaw
    assert not result.axes[2].identified and "not excited" in result.axes[2].reason
    np.testing.assert_allclose(shared.time_constant_s, truth.attitude.time_constant_s[:2], rtol=0.03)
    np.testing.assert_allclose(shared.damping, truth.attitude.damping[:2], rtol=0.03)
    assert shared.delay_s == pytest.approx(truth.attitude.delay_s, abs=0.003)
    assert result.thrust.hover_thrust == pytest.approx(truth.hover_thrust, abs=0.002)
    assert result.thrust.drag_n_per_m_s == pytest.approx(truth.drag_n_per_m_s, rel=0.03)
