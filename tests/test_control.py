"""Control laws in closed loop on the plant: the paper's law, its flaws, and the full-order law."""

from __future__ import annotations

import math

import numpy as np
import pytest
from closed_loop import FAST_ATTITUDE, INSTANT_ATTITUDE, PAPER_ATTITUDE, fly
from hypothesis import given
from hypothesis import strategies as st

from companion.config import AttitudeConfig, VehicleConfig
from companion.control import (
    AttitudeThrustCommand,
    FullOrderGains,
    Limits,
    PaperGains,
    PaperLaw,
    ThrustMap,
    limit_tilt,
)
from companion.control.paper import attitude_from_demand
from companion.dynamics import PlantParams
from companion.planning.reference import Phase, stationary_sample
from companion.sim.scenarios import HoverSpec, StepSpec
from companion.state import VehicleState


def test_that_the_paper_law_with_instant_attitude_steps_monotonically_and_converges() -> None:
    r = fly(INSTANT_ATTITUDE, "paper", physics_rate_hz=2000.0)
    t, p = r.record.t_s, r.record.true_position_m
    after = t >= 0.5
    assert r.metrics.completed
    assert np.all(np.diff(p[after, 0]) >= -1e-9), "x must approach 1 m without turning back"
    assert np.all(np.diff(p[after, 2]) >= -1e-9), "z must approach 2 m without turning back"
    assert np.max(p[:, 0]) <= 1.0 + 1e-9 and np.max(p[:, 2]) <= 2.0 + 1e-9
    assert abs(p[-1, 0] - 1.0) < 1e-3 and abs(p[-1, 2] - 2.0) < 1e-3


def test_that_the_paper_law_with_the_papers_own_attitude_model_diverges() -> None:
    # A 1 cm nudge: the linearised loop has roots 1.53 +- 6.45j, so the error grows ~e^(1.53 t).
    ref = StepSpec(start_m=(0.0, 0.0, 1.0), end_m=(0.01, 0.0, 1.0), step_at_s=0.5, duration_s=6.0)
    r = fly(PAPER_ATTITUDE, "paper", reference=ref)
    t, e = r.record.t_s, np.abs(r.record.true_position_m[:, 0] - 0.01)
    early = e[(t >= 0.5) & (t < 1.5)].max()
    late = e[(t >= 3.5) & (t < 4.5)].max()
    assert late > 10.0 * early, f"error should grow: {early:.4f} m -> {late:.4f} m"


def test_that_the_papers_linearised_loop_has_the_unstable_roots_quoted_in_the_design() -> None:
    T, d, alpha, k = 0.17, 0.35, 4.0, 4.0
    roots = np.roots([T * T, 2 * d * T, 1.0, alpha + k, alpha * k])
    unstable = sorted((r for r in roots if r.real > 0), key=lambda r: r.imag)
    assert len(unstable) == 2
    assert unstable[1].real == pytest.approx(1.53, abs=0.01) and unstable[1].imag == pytest.approx(
        6.45, abs=0.01
    )

    # Routh's first column needs alpha + k < 2 d / T (= 4.1): necessary, not sufficient.
    def stable(a: float) -> bool:
        return all(r.real < 0 for r in np.roots([T * T, 2 * d * T, 1.0, 2 * a, a * a]))

    assert not stable(2 * d / T / 2 + 0.01)
    assert stable(1.0)


@pytest.mark.parametrize("attitude", [PAPER_ATTITUDE, FAST_ATTITUDE], ids=["paper-attitude", "fast-attitude"])
def test_that_the_full_order_law_settles_the_step_within_a_millimetre_without_overshoot(
    attitude: AttitudeConfig,
) -> None:
    r = fly(attitude, "full_order")
    m = r.metrics.extra
    assert r.metrics.completed
    assert m["step_x_final_error_m"] < 1e-3 and m["step_z_final_error_m"] < 1e-3
    assert m["step_x_overshoot_pct"] < 5.0 and m["step_z_overshoot_pct"] < 5.0


def test_that_a_small_step_follows_the_designed_fourth_order_deviation_equation() -> None:
    # Inside the clips the horizontal error obeys (s + w)^4 e = 0 (the default poles, all at w): from
    # e = -A, e' = e'' = e''' = 0, e(t) = -A (1 + wt + (wt)^2/2 + (wt)^3/6) exp(-wt).
    poles = FullOrderGains().horizontal_poles_rad_s
    assert len(set(poles)) == 1
    A, w = 0.01, poles[0]
    ref = StepSpec(start_m=(0.0, 0.0, 1.0), end_m=(A, 0.0, 1.0), step_at_s=0.5, duration_s=3.0)
    r = fly(PAPER_ATTITUDE, "full_order", reference=ref, physics_rate_hz=1000.0)
    t = r.record.t_s
    after = t >= 0.5
    tau = t[after] - 0.5
    wt = w * tau
    expected = A - A * (1 + wt + wt**2 / 2 + wt**3 / 6) * np.exp(-wt)
    # The law samples at 100 Hz and holds its command: allow a small discretisation difference.
    assert np.max(np.abs(r.record.true_position_m[after, 0] - expected)) < 0.02 * A


def _printed_eq9_law(law: PaperLaw) -> PaperLaw:
    """The paper law with eq. 9's printed roll sign, which is the negative of the correct one."""

    class Printed(PaperLaw):
        def command(self, state: VehicleState, reference):  # type: ignore[no-untyped-def]
            cmd = super().command(state, reference)
            return AttitudeThrustCommand(cmd.t_s, -cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad, cmd.thrust_n)

    return Printed(law.gains, law.plant, law.limits)


def test_that_eq_9_as_printed_pushes_sideways_the_wrong_way_and_the_fixed_sign_does_not() -> None:
    plant = PlantParams()
    law = PaperLaw(PaperGains(), plant, Limits())
    ref = stationary_sample(0.0, (0.0, 1.0, 1.0), 0.0, Phase.ROUTE)  # target 1 m to the north (+y)
    state = VehicleState.from_vector(0.0, np.array([0, 0, 1.0] + [0.0] * 9))
    for candidate, sign in ((law, +1.0), (_printed_eq9_law(law), -1.0)):
        cmd = candidate.command(state, ref)
        # eq. 1: y'' = (-cos psi sin phi + sin psi cos phi sin theta) u1 / m
        ay = -math.sin(cmd.roll_rad) * math.cos(cmd.pitch_rad) * cmd.thrust_n / plant.mass_kg
        assert np.sign(ay) == sign


def test_that_demand_to_attitude_inverts_eq_1_for_any_yaw() -> None:
    A = np.array([-1.2, 0.7, -9.0])
    for yaw in np.linspace(-3.0, 3.0, 13):
        cmd = attitude_from_demand(0.0, A, float(yaw), 0.4, Limits(max_tilt_rad=math.radians(60)))
        r, p, y = cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad
        axis = np.array(
            [
                math.sin(y) * math.sin(r) + math.cos(y) * math.cos(r) * math.sin(p),
                -math.cos(y) * math.sin(r) + math.sin(y) * math.cos(r) * math.sin(p),
                math.cos(r) * math.cos(p),
            ]
        )
        assert np.allclose(axis * cmd.thrust_n / 0.4, -A, atol=1e-9)  # eq. 6


@given(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(0.05, 1.0))
def test_that_the_tilt_limit_holds_and_keeps_the_direction(
    roll: float, pitch: float, max_tilt: float
) -> None:
    r, p, limited = limit_tilt(roll, pitch, max_tilt)
    assert math.cos(r) * math.cos(p) >= math.cos(max_tilt) - 1e-9
    if not limited:
        assert (r, p) == (roll, pitch)
    else:
        assert r * roll >= 0 and p * pitch >= 0
        if abs(roll) > 1e-6:
            assert p / r == pytest.approx(pitch / roll, rel=1e-9)


def test_that_the_full_order_law_respects_tilt_and_thrust_limits_on_a_large_step() -> None:
    ref = StepSpec(start_m=(0.0, 0.0, 1.0), end_m=(6.0, -5.0, 4.0), step_at_s=0.5, duration_s=20.0)
    r = fly(PAPER_ATTITUDE, "full_order", reference=ref, overrides=("control.limits.max_tilt_deg=20",))
    cmd = r.record.cmd_euler_rad
    tilt = np.degrees(np.arccos(np.cos(cmd[:, 0]) * np.cos(cmd[:, 1])))
    assert tilt.max() <= 20.0 + 1e-6
    assert np.all(r.record.cmd_thrust_normalised <= 0.9 + 1e-12)
    assert r.metrics.completed
    assert np.linalg.norm(r.record.true_position_m[-1] - (6.0, -5.0, 4.0)) < 0.01


def test_that_thrust_normalisation_round_trips_and_hovers_at_the_hover_value() -> None:
    tm = ThrustMap(hover_thrust=0.49, mass_kg=1.0)
    assert tm.normalise(1.0 * 9.80665) == pytest.approx(0.49)
    assert tm.newtons(tm.normalise(7.0)) == pytest.approx(7.0)
    assert tm.normalise(1e6) == tm.max_normalised and tm.normalise(-1.0) == tm.min_normalised


@pytest.mark.parametrize("estimator", [True, False])
def test_that_the_hover_thrust_estimate_removes_the_height_offset_of_a_wrong_hover_value(
    estimator: bool,
) -> None:
    # The vehicle really hovers at 0.45; the config says 0.5.
    vehicle = VehicleConfig(attitude=FAST_ATTITUDE, hover_thrust=0.45)
    r = fly(
        FAST_ATTITUDE,
        "full_order",
        vehicle=vehicle,
        reference=HoverSpec(position_m=(0.0, 0.0, 1.0), duration_s=40.0),
        overrides=(
            "vehicle.hover_thrust=0.5",
            f"control.hover_thrust_estimator.enabled={str(estimator).lower()}",
        ),
    )
    z_offset = abs(float(np.mean(r.record.true_position_m[-500:, 2])) - 1.0)
    if estimator:
        assert z_offset < 0.005
        assert r.record.hover_thrust[-1] == pytest.approx(0.45, abs=0.005)
    else:
        assert z_offset > 0.02  # what the estimator is there for


def test_that_the_delay_predictor_matches_a_fine_rk4_integration_of_the_plant() -> None:
    from companion.control.full_order import predict_state
    from companion.dynamics import AttitudeResponse, integrate, plant_derivative

    model = PlantParams(
        mass_kg=1.0, drag_n_per_m_s=1.0, attitude=AttitudeResponse((0.085,) * 3, (0.6,) * 3, 0.05)
    )
    x0 = np.array([0.1, -0.2, 1.0, 0.3, -0.1, 0.05, 0.05, -0.08, 0.3, 0.2, -0.1, 0.05])
    w = (0.2, -0.1, 0.05)
    segments = [(0.01, [10.5, 0.1 * i, -0.05 * i, 0.3 + 0.01 * i]) for i in range(5)]
    got = predict_state(list(x0), segments, model, w)
    x = x0
    t = 0.0
    for h, u in segments:
        u_arr = np.array(u)
        x = integrate(
            lambda tt, xx, u_arr=u_arr: plant_derivative(tt, xx, u_arr, model, lambda _t: np.array(w)),
            t,
            x,
            h,
            1e-4,
        )
        t += h
    assert np.allclose(got[6:], x[6:], atol=1e-9)  # eq. 2 is stepped exactly
    # eq. 1 by trapezoids, with 0.1 rad command steps every 10 ms: micrometres and 0.1 mm/s over 50 ms.
    assert np.allclose(got[:3], x[:3], atol=1e-5)
    assert np.allclose(got[3:6], x[3:6], atol=1e-4)


def test_that_the_full_order_law_predicts_across_a_px4_like_attitude_delay() -> None:
    delayed = AttitudeConfig(time_constant_s=(0.085,) * 3, damping=(0.6,) * 3, delay_s=0.05)
    r = fly(delayed, "full_order")
    m = r.metrics.extra
    assert m["step_x_final_error_m"] < 1e-3 and m["step_x_overshoot_pct"] < 5.0
    # Without the delay in the model the same vehicle is flown worse.
    blind = fly(delayed, "full_order", overrides=("vehicle.attitude.delay_s=0.0",))
    assert blind.metrics.extra["step_x_overshoot_pct"] > m["step_x_overshoot_pct"] + 1.0
