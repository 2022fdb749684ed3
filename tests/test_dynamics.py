"""The plant of eq. 1-2, in ENU and NED, and its integrator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion import frames
from companion.dynamics import (
    AttitudeResponse,
    CommandDelay,
    ConstantWind,
    GustyWind,
    PlantParams,
    hover_state,
    integrate,
    plant_derivative,
    plant_derivative_ned,
)
from companion.state import EUL, EUL_RATE, POS, VEL

PAPER = PlantParams()


def ned_state(x_enu: np.ndarray) -> np.ndarray:
    """The same physical state written in NED/FRD (Euler rates follow the linear angle map)."""
    x = np.empty(12)
    x[POS] = frames.enu_to_ned(x_enu[POS])
    x[VEL] = frames.enu_to_ned(x_enu[VEL])
    x[EUL] = frames.euler_enu_to_ned(x_enu[EUL])
    x[EUL_RATE] = x_enu[EUL_RATE] * np.array([1.0, -1.0, -1.0])
    return x


def ned_input(u_enu: np.ndarray) -> np.ndarray:
    """The same command in NED/FRD angles."""
    return np.concatenate([[u_enu[0]], frames.euler_enu_to_ned(u_enu[1:])])


def test_that_level_thrust_mg_is_an_equilibrium() -> None:
    x = hover_state([1.0, 2.0, 3.0], yaw_rad=0.4)
    u = np.array([PAPER.mass_kg * PAPER.gravity_m_s2, 0.0, 0.0, 0.4])
    assert np.allclose(plant_derivative(0.0, x, u, PAPER), 0.0, atol=1e-12)


def test_that_a_positive_enu_pitch_accelerates_towards_plus_x_and_ned_sees_plus_east() -> None:
    x = hover_state([0.0, 0.0, 1.0])
    x[EUL] = (0.0, math.radians(10.0), 0.0)  # FLU pitch +10 deg: nose down, thrust leans to +x (east)
    u = np.array([PAPER.mass_kg * PAPER.gravity_m_s2 / math.cos(math.radians(10.0)), 0.0, x[7], 0.0])
    a_enu = plant_derivative(0.0, x, u, PAPER)[VEL]
    assert a_enu[0] > 1.0 and abs(a_enu[1]) < 1e-12 and abs(a_enu[2]) < 1e-9
    a_ned = plant_derivative_ned(0.0, ned_state(x), ned_input(u), PAPER)[VEL]
    assert np.allclose(a_ned, frames.enu_to_ned(a_enu), atol=1e-12)
    assert a_ned[1] > 1.0  # +east in NED


angles = st.floats(-0.6, 0.6)


@given(
    st.tuples(angles, angles, st.floats(-3.1, 3.1)),
    st.tuples(angles, angles, st.floats(-3.1, 3.1)),
    st.floats(1.0, 8.0),
)
def test_that_the_ned_plant_is_the_enu_plant_in_other_axes(e: tuple, e_ref: tuple, thrust: float) -> None:
    params = PlantParams(drag_n_per_m_s=0.3, attitude=AttitudeResponse(delay_s=0.0))
    x = hover_state([0.3, -0.2, 1.1])
    x[VEL] = (0.2, -0.1, 0.05)
    x[EUL] = e
    x[EUL_RATE] = (0.1, -0.2, 0.3)
    u = np.array([thrust, *e_ref])
    wind = ConstantWind((0.1, 0.2, -0.05))
    d_enu = plant_derivative(0.0, x, u, params, wind)
    d_ned = plant_derivative_ned(
        0.0, ned_state(x), ned_input(u), params, lambda t: frames.enu_to_ned(wind(t))
    )
    assert np.allclose(d_ned[POS], frames.enu_to_ned(d_enu[POS]), atol=1e-12)
    assert np.allclose(d_ned[VEL], frames.enu_to_ned(d_enu[VEL]), atol=1e-12)
    assert np.allclose(d_ned[EUL_RATE], d_enu[EUL_RATE] * np.array([1.0, -1.0, -1.0]), atol=1e-9)


def test_that_the_attitude_loop_follows_eq_2_step_response() -> None:
    att = AttitudeResponse((0.17, 0.17, 0.17), (0.35, 0.35, 0.35))
    params = PlantParams(attitude=att)
    x = hover_state([0.0, 0.0, 10.0])
    u = np.array([0.0, 0.1, 0.0, 0.0])  # no thrust: free fall does not matter for the angles
    t_end = 0.5
    x_end = integrate(lambda t, xx: plant_derivative(t, xx, u, params), 0.0, x, t_end, 0.001)
    # Analytic step response of T^2 y'' + 2 d T y' + y = 0.1
    T, d = 0.17, 0.35
    wn = 1.0 / T
    wd = wn * math.sqrt(1 - d * d)
    y = 0.1 * (
        1
        - math.exp(-d * wn * t_end) * (math.cos(wd * t_end) + d / math.sqrt(1 - d * d) * math.sin(wd * t_end))
    )
    assert abs(x_end[6] - y) < 1e-9


def test_that_the_yaw_loop_turns_the_short_way_across_pi() -> None:
    x = hover_state([0.0, 0.0, 1.0], yaw_rad=math.radians(170.0))
    u = np.array([PAPER.mass_kg * PAPER.gravity_m_s2, 0.0, 0.0, math.radians(-170.0)])
    assert plant_derivative(0.0, x, u, PAPER)[EUL_RATE][2] > 0.0  # increasing through +180


def test_that_the_command_delay_holds_the_input_for_the_delay() -> None:
    line = CommandDelay(0.05, [1.0, 0.0, 0.0, 0.0])
    for k in range(10):
        line.push(k * 0.01, [1.0, k * 0.1, 0.0, 0.0])
    assert line.applied(0.0)[1] == 0.0  # nothing matured yet: the initial input
    assert line.applied(0.05)[1] == pytest.approx(0.0)  # the command of t = 0 is applied at 0.05
    assert line.applied(0.0799)[1] == pytest.approx(0.2)
    assert line.applied(0.08)[1] == pytest.approx(0.3)


def test_that_gusty_wind_has_the_requested_mean_and_spread() -> None:
    wind = GustyWind((0.5, 0.0, 0.0), 0.2, seed=3)
    samples = np.array([wind(t) for t in np.arange(0.0, 600.0, 0.05)])
    assert np.allclose(samples.mean(axis=0), (0.5, 0.0, 0.0), atol=0.05)
    assert np.allclose(samples.std(axis=0), 0.2, rtol=0.25)
    assert np.array_equal(GustyWind((0.5, 0.0, 0.0), 0.2, seed=3)(12.3), wind(12.3))


def test_that_linear_drag_limits_the_speed_under_a_constant_push() -> None:
    params = PlantParams(mass_kg=1.0, drag_n_per_m_s=1.0)
    x = hover_state([0.0, 0.0, 1.0])
    u = np.array([params.mass_kg * params.gravity_m_s2, 0.0, 0.0, 0.0])
    wind = ConstantWind((0.4, 0.0, 0.0))
    x_end = integrate(lambda t, xx: plant_derivative(t, xx, u, params, wind), 0.0, x, 20.0, 0.01)
    assert x_end[3] == pytest.approx(0.4, rel=1e-6)  # terminal speed w m / k_d


@given(
    st.tuples(angles, angles, st.floats(-3.1, 3.1)),
    st.tuples(angles, angles, st.floats(-3.1, 3.1)),
    st.floats(2.0, 8.0),
    st.sampled_from([(0.17, 0.35), (0.05, 0.7), (0.085, 0.6), (0.1, 1.0), (0.1, 1.4)]),
)
def test_that_the_exact_attitude_step_matches_a_fine_rk4_integration(
    e: tuple, e_ref: tuple, thrust: float, td: tuple
) -> None:
    from companion.dynamics import plant_step

    params = PlantParams(drag_n_per_m_s=0.4, attitude=AttitudeResponse((td[0],) * 3, (td[1],) * 3))
    x = hover_state([0.3, -0.2, 1.1])
    x[VEL] = (0.2, -0.1, 0.05)
    x[EUL] = e
    x[EUL_RATE] = (0.3, -0.2, 0.1)
    u = np.array([thrust, *e_ref])
    wind = GustyWind((0.1, -0.2, 0.0), 0.3, seed=1)
    got = plant_step(0.7, x, u, 0.005, params, wind)
    fine = integrate(lambda t, xx: plant_derivative(t, xx, u, params, wind), 0.7, x, 0.005, 1e-5)
    fine[8] = (fine[8] + math.pi) % (2 * math.pi) - math.pi
    assert np.allclose(got[EUL], fine[EUL], atol=1e-11) and np.allclose(
        got[EUL_RATE], fine[EUL_RATE], atol=1e-9
    )
    assert np.allclose(got[POS], fine[POS], atol=1e-11) and np.allclose(got[VEL], fine[VEL], atol=1e-9)
