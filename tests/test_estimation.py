"""The EKF of eq. 10: Jacobians, kernels, delayed measurements, gating, refusals, and FilterPy equivalence."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.config import Config, attitude_measurement_covariance, ekf_initial_covariance, ekf_settings
from companion.control.full_order import predict_state
from companion.dynamics import AttitudeResponse, PlantParams, integrate
from companion.estimation import (
    DIST,
    EkfSettings,
    ExtendedKalmanFilter,
    Outcome,
    ProcessNoise,
    attitude_innovation,
    attitude_jacobian,
    attitude_measurement,
    attitude_model,
    attitude_residual,
    gain_and_nis,
    gain_and_nis_direct,
    gate_threshold,
    linear_process_matrix,
    position_jacobian,
    process_derivative,
    process_jacobian,
    process_noise_covariance,
    step_coefficients,
    transition,
)
from companion.frames import body_rates_from_euler_rates, euler_rate_matrix
from companion.messages import AttitudeSample, PositionFix
from companion.sim.recorded import Tick, record_sequence
from companion.sim.scenarios import CameraSensorSpec

CONFIG = Config()
SETTINGS = ekf_settings(CONFIG)
P0 = ekf_initial_covariance(CONFIG)
R_ATT = attitude_measurement_covariance(CONFIG)
HOVER_U = np.array([0.4 * 9.80665, 0.0, 0.0, 0.0])


def _central_difference(fn, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:  # type: ignore[no-untyped-def]
    cols = []
    for j in range(len(x)):
        d = np.zeros(len(x))
        d[j] = eps
        cols.append((fn(x + d) - fn(x - d)) / (2.0 * eps))
    return np.column_stack(cols)


def _assert_jacobian(analytic: np.ndarray, numeric: np.ndarray) -> None:
    scale = max(1.0, float(np.max(np.abs(analytic))))
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-6 * scale)


angles = st.floats(-1.2, 1.2)
states = st.tuples(
    st.lists(st.floats(-5, 5), min_size=6, max_size=6),  # p, v
    st.tuples(angles, angles, st.floats(-3.1, 3.1)),  # roll, pitch, yaw
    st.lists(st.floats(-3, 3), min_size=3, max_size=3),  # euler rates
    st.lists(st.floats(-2, 2), min_size=3, max_size=3),  # disturbance
)
models = st.builds(
    lambda m, kd, T, d: PlantParams(mass_kg=m, drag_n_per_m_s=kd, attitude=AttitudeResponse(T, d, 0.0)),
    st.floats(0.2, 2.0),
    st.floats(0.0, 1.5),
    st.tuples(st.floats(0.03, 0.3), st.floats(0.03, 0.3), st.floats(0.03, 0.3)),
    st.tuples(st.floats(0.2, 1.5), st.floats(0.2, 1.5), st.floats(0.2, 1.5)),
)
inputs = st.tuples(st.floats(0.5, 20.0), angles, angles, st.floats(-3.0, 3.0))


def _x(s: tuple) -> np.ndarray:  # type: ignore[type-arg]
    pv, eul, rates, w = s
    return np.array([*pv, *eul, *rates, *w], dtype=np.float64)


def _u(x: np.ndarray, u: tuple) -> np.ndarray:  # type: ignore[type-arg]
    uu = np.array(u, dtype=np.float64)
    # Keep the yaw reference off the wrap's branch cut, where eq. 2's error is not differentiable.
    if abs(math.remainder(uu[3] - x[8], 2 * math.pi)) > math.pi - 0.2:
        uu[3] = x[8]
    return uu


@given(states, inputs, models)
def test_that_the_continuous_jacobian_equals_central_differences(
    s: tuple, u: tuple, model: PlantParams
) -> None:  # type: ignore[type-arg]
    x = _x(s)
    uu = _u(x, u)
    _assert_jacobian(
        process_jacobian(x, uu, model), _central_difference(lambda xx: process_derivative(xx, uu, model), x)
    )
    x12 = x[:12]
    _assert_jacobian(
        process_jacobian(x12, uu, model),
        _central_difference(lambda xx: process_derivative(xx, uu, model), x12),
    )


@given(states, inputs, models, st.floats(0.001, 0.03))
def test_that_the_transition_jacobian_equals_central_differences(
    s: tuple,  # type: ignore[type-arg]
    u: tuple,  # type: ignore[type-arg]
    model: PlantParams,
    h: float,
) -> None:
    x = _x(s)
    uu = _u(x, u)
    for n in (12, 15):
        c = step_coefficients(model, h, n)
        xn = x[:n]
        _, F = transition(xn, uu, model, c)
        _assert_jacobian(F, _central_difference(lambda xx, c=c: transition(xx, uu, model, c)[0], xn))
    # With the autopilot's tilt bias applied: still the exact derivative.
    c = step_coefficients(model, h, 15)
    b = (0.03, -0.02)
    _, F = transition(x, uu, model, c, tilt_bias_rad=b)
    _assert_jacobian(F, _central_difference(lambda xx: transition(xx, uu, model, c, tilt_bias_rad=b)[0], x))


def test_that_a_tilt_bias_points_the_thrust_along_the_true_attitude() -> None:
    # The Euler states follow the autopilot's attitude; the vehicle points that less the bias. A step with
    # the bias moves position and velocity as a step of the true attitude (states and references shifted by
    # the bias: eq. 2 is linear with unit gain) does, and leaves the Euler states the autopilot's.
    model = SETTINGS.model
    c = step_coefficients(model, 0.01, 15)
    x = np.array([0.1, 0.2, 1.0, 0.3, -0.1, 0.05, 0.04, -0.03, 0.5, 0.1, 0.2, -0.1, 0.1, 0.0, -0.2])
    u = np.array([0.45 * 9.80665, 0.06, -0.02, 0.5])
    b = np.array([0.02, -0.015])
    biased, F_biased = transition(x, u, model, c, tilt_bias_rad=(float(b[0]), float(b[1])))
    x_true, u_true = x.copy(), u.copy()
    x_true[6:8] -= b
    u_true[1:3] -= b
    true, F_true = transition(x_true, u_true, model, c)
    np.testing.assert_allclose(biased[:6], true[:6], rtol=0, atol=1e-15)
    np.testing.assert_allclose(biased[6:8], true[6:8] + b, rtol=0, atol=1e-15)
    np.testing.assert_allclose(F_biased, F_true, rtol=0, atol=1e-15)
    # And it is not a no-op: 1 deg of roll bias at hover thrust is 0.17 m/s^2 sideways.
    unbiased, _ = transition(x, u, model, c)
    assert abs(float(biased[4] - unbiased[4])) > 1e-4


@given(states)
def test_that_the_attitude_measurement_jacobian_equals_central_differences(s: tuple) -> None:  # type: ignore[type-arg]
    x = _x(s)
    _assert_jacobian(attitude_jacobian(x), _central_difference(attitude_measurement, x))
    _assert_jacobian(position_jacobian(15), _central_difference(lambda xx: xx[:3].copy(), x))


@given(states)
def test_that_body_rates_come_from_euler_rates_through_the_kinematic_matrix(s: tuple) -> None:  # type: ignore[type-arg]
    x = _x(s)
    z = attitude_measurement(x)
    np.testing.assert_allclose(z[3:], body_rates_from_euler_rates(x[6:9], x[9:12]), atol=1e-12)
    # ... which is the inverse of W: W @ body rates gives the Euler rates back.
    np.testing.assert_allclose(euler_rate_matrix(x[6:9]) @ z[3:], x[9:12], atol=1e-9)


def test_that_the_transition_is_the_controllers_delay_predictor_and_close_to_fine_rk4() -> None:
    model = PlantParams(
        mass_kg=1.0, drag_n_per_m_s=1.0, attitude=AttitudeResponse((0.085,) * 3, (0.6,) * 3, 0.0)
    )
    x = np.array([0.1, -0.2, 1.0, 0.3, -0.1, 0.05, 0.05, -0.08, 0.3, 0.2, -0.1, 0.05, 0.2, -0.1, 0.05])
    u = np.array([10.5, 0.1, -0.05, 0.3])
    x1, _ = transition(x, u, model, step_coefficients(model, 0.01, 15))
    same = predict_state(list(x[:12]), [(0.01, list(u))], model, (0.2, -0.1, 0.05))
    np.testing.assert_allclose(x1[:12], same, atol=1e-14)
    fine = integrate(lambda _t, xx: process_derivative(xx, u, model), 0.0, x, 0.01, 1e-5)
    np.testing.assert_allclose(x1[6:], fine[6:], atol=1e-10)  # eq. 2 exactly
    # eq. 1 by trapezoids (thrust direction changing at ~1 rad/s here): micrometres and ~10 um/s.
    np.testing.assert_allclose(x1[:3], fine[:3], atol=1e-6)
    np.testing.assert_allclose(x1[3:6], fine[3:6], atol=1e-5)


def test_that_q_is_the_white_noise_integral_of_the_integrator_chains() -> None:
    noise = ProcessNoise(acceleration_psd=0.3, euler_acceleration_psd=0.7, disturbance_psd=0.2)
    h = 0.01
    Q = process_noise_covariance(noise, h, 15)
    # Brute force: integrate e^{A s} G Qc G^T e^{A^T s} over [0, h] for p <- v <- w and e <- r chains.
    from scipy.linalg import expm

    A = np.zeros((15, 15))
    A[0:3, 3:6] = np.eye(3)
    A[3:6, 12:15] = np.eye(3)
    A[6:9, 9:12] = np.eye(3)
    Qc = np.diag([0, 0, 0, 0.3, 0.3, 0.3, 0, 0, 0, 0.7, 0.7, 0.7, 0.2, 0.2, 0.2])
    s = np.linspace(0.0, h, 2001)
    vals = np.array([expm(A * si) @ Qc @ expm(A * si).T for si in s])
    brute = np.trapezoid(vals, s, axis=0)
    np.testing.assert_allclose(Q, brute, rtol=1e-6, atol=1e-18)


@pytest.mark.parametrize(
    ("model", "h", "n"),
    [
        (PlantParams(), 0.01, 15),  # the paper vehicle
        (
            PlantParams(mass_kg=1.0, drag_n_per_m_s=1.0, attitude=AttitudeResponse((0.085,) * 3, (0.6,) * 3)),
            0.01,
            15,
        ),
        (PlantParams(attitude=AttitudeResponse((0.05, 0.17, 0.3), (0.7, 0.35, 1.2))), 0.02, 12),
    ],
)
def test_that_the_model_q_is_the_white_noise_integral_of_the_linear_model(
    model: PlantParams, h: float, n: int
) -> None:
    noise = ProcessNoise(acceleration_psd=0.3, euler_acceleration_psd=0.7, disturbance_psd=0.2)
    Q = process_noise_covariance(noise, h, n, model)
    # Independently: Q(t) solves the Lyapunov equation Q' = A Q + Q A^T + Qc, Q(0) = 0 (fine RK4, no expm).
    A = linear_process_matrix(model, n)
    Qc = np.diag(([0.0] * 3 + [0.3] * 3 + [0.0] * 3 + [0.7] * 3 + [0.2] * 3)[:n])

    def dq(q: np.ndarray) -> np.ndarray:
        return A @ q + q @ A.T + Qc

    q, steps = np.zeros((n, n)), 2000
    dt = h / steps
    for _ in range(steps):
        k1 = dq(q)
        k2 = dq(q + 0.5 * dt * k1)
        k3 = dq(q + 0.5 * dt * k2)
        k4 = dq(q + dt * k3)
        q = q + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    np.testing.assert_allclose(Q, q, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(q))))
    assert np.array_equal(Q, Q.T) and np.min(np.linalg.eigvalsh(Q)) > 0.0
    # eq. 2's damping inside the step: less rate noise than the bare chain's q h (4 % at 10 ms, paper T, d).
    chain = process_noise_covariance(noise, h, n)
    assert np.all(np.diag(Q)[9:12] < np.diag(chain)[9:12])


def test_that_the_filters_structured_kernels_give_the_dense_numbers() -> None:
    rng = np.random.default_rng(11)
    A = rng.standard_normal((15, 15)) * 0.05
    P = A @ A.T + np.diag(rng.uniform(1e-5, 1e-3, 15))
    x = rng.uniform(-0.5, 0.5, 15)
    # The camera fix: H P and H P H^T as slices of P.
    R_pos, y_pos = np.eye(3) * 1e-4, rng.standard_normal(3) * 0.01
    K_dense, nis_dense = gain_and_nis(P, position_jacobian(15), R_pos, y_pos)
    K_direct, nis_direct = gain_and_nis_direct(P, slice(0, 3), R_pos, y_pos)
    np.testing.assert_allclose(K_direct, K_dense, rtol=1e-12, atol=1e-15)
    assert nis_direct == pytest.approx(nis_dense, rel=1e-12)
    # The attitude sample: innovation and H in one pass are attitude_model + attitude_residual.
    for n in (12, 15):
        xx = x[:n].copy()
        z = attitude_measurement(xx) + rng.standard_normal(6) * 0.01
        if n == 12:  # the yaw residual across the cut: measured just below +pi, estimated just above -pi
            z[2], xx[8] = math.pi - 0.001, -math.pi + 0.001
        y, H = attitude_innovation(z, xx)
        hx, H_model = attitude_model(xx)
        np.testing.assert_array_equal(H, H_model)
        np.testing.assert_allclose(y, attitude_residual(z, hx), rtol=0, atol=1e-15)
        assert abs(y[2]) < 0.01


def test_that_wrap_yaw_only_wraps_the_yaw() -> None:
    model = SETTINGS.model
    x = np.zeros(15)
    x[2], x[8], x[11] = 1.0, math.pi - 0.001, 0.5  # turning through +pi
    c = step_coefficients(model, 0.01, 15)
    u = np.array([HOVER_U[0], 0.0, 0.0, math.pi - 0.001])
    plain, F = transition(x, u, model, c)
    wrapped, F_w = transition(x, u, model, c, wrap_yaw=True)
    assert plain[8] > math.pi and -math.pi <= wrapped[8] < math.pi
    assert wrapped[8] == pytest.approx(plain[8] - 2.0 * math.pi, abs=1e-15)
    np.testing.assert_array_equal(np.delete(wrapped, 8), np.delete(plain, 8))
    np.testing.assert_array_equal(F_w, F)


def test_that_the_gate_carries_the_papers_three_and_a_half_sigma_to_k_dimensions() -> None:
    assert gate_threshold(3.5, 1) == pytest.approx(3.5**2)
    assert gate_threshold(3.5, 3) == pytest.approx(17.8, abs=0.1)
    assert gate_threshold(3.5, 6) == pytest.approx(24.1, abs=0.2)


def test_that_the_yaw_residual_is_wrapped_across_pi() -> None:
    z = np.array([0.0, 0.0, -math.pi + 0.01, 0.0, 0.0, 0.0])
    hx = np.array([0.0, 0.0, math.pi - 0.01, 0.0, 0.0, 0.0])
    assert attitude_residual(z, hx)[2] == pytest.approx(0.02)
    x0 = np.zeros(15)
    x0[2], x0[8] = 1.0, math.pi - 0.01
    f = ExtendedKalmanFilter(SETTINGS, 0.0, x0, P0, [HOVER_U[0], 0.0, 0.0, math.pi - 0.01])
    out = f.update_attitude(0.0, [0.0, 0.0, -math.pi + 0.01], [0.0, 0.0, 0.0], R_ATT)
    assert out is Outcome.ACCEPTED
    assert abs(math.remainder(f.x[8] - math.pi, 2 * math.pi)) < 0.02


# --- the filter on a recorded sequence -----------------------------------------------------------------


def _new_filter(ticks: list[Tick], settings: EkfSettings = SETTINGS) -> ExtendedKalmanFilter:
    x0 = np.zeros(15)
    x0[:12] = ticks[0].x_true
    return ExtendedKalmanFilter(settings, 0.0, x0, P0, HOVER_U)


def _feed(f: ExtendedKalmanFilter, message: PositionFix | AttitudeSample) -> Outcome:
    if isinstance(message, AttitudeSample):
        return f.update_attitude(message.t_s, message.euler_rad, message.body_rates_rad_s, R_ATT)
    return f.update_position(message.t_s, message.position_m, message.covariance_m2)


def _fly(f: ExtendedKalmanFilter, ticks: list[Tick]) -> list[np.ndarray]:
    out = []
    for tick in ticks:
        for message in sorted(tick.arrived, key=lambda m: m.t_s):
            _feed(f, message)
        f.predict(tick.t_s)
        f.set_input(tick.t_s, tick.u)
        out.append(f.x)
    return out


def _on_time(ticks: list[Tick]) -> list[Tick]:
    """The same messages, each delivered at the tick of its own time (attitude before camera at a tie)."""
    by_tick: dict[int, list[PositionFix | AttitudeSample]] = {}
    for tick in ticks:
        for m in tick.arrived:
            by_tick.setdefault(round(m.t_s * 100), []).append(m)
    return [
        Tick(
            tk.t_s,
            tuple(sorted(by_tick.get(k, []), key=lambda m: isinstance(m, PositionFix))),
            tk.u,
            tk.x_true,
        )
        for k, tk in enumerate(ticks)
    ]


def test_that_a_fix_50_ms_late_gives_the_same_state_as_on_time_to_1e_9() -> None:
    late = record_sequence(4.0, seed=3, camera=CameraSensorSpec(latency_s=0.05))
    f_late, f_now = _new_filter(late), _new_filter(late)
    xs_late = _fly(f_late, late)
    xs_now = _fly(f_now, _on_time(late))
    assert f_late.replays > 50 and f_now.replays == 0
    # At the end both filters hold the same fixes (every one applied late by one, on time by the other).
    # In between they legitimately differ: the on-time filter already knows the fix still in flight.
    np.testing.assert_allclose(xs_late[-1], xs_now[-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(f_late.P, f_now.P, rtol=1e-9, atol=1e-15)
    assert f_late.health().position_accepted == f_now.health().position_accepted == 80


def test_that_out_of_order_fixes_give_the_same_state_as_in_order() -> None:
    jitter = record_sequence(3.0, seed=4, camera=CameraSensorSpec(latency_s=0.06, latency_jitter_s=0.03))
    fix_times = [m.t_s for tk in jitter for m in tk.arrived if isinstance(m, PositionFix)]
    swapped = sum(1 for a, b in itertools.pairwise(fix_times) if b < a)
    f_jit, f_now = _new_filter(jitter), _new_filter(jitter)
    xs_jit = _fly(f_jit, jitter)
    xs_now = _fly(f_now, _on_time(jitter))
    assert swapped > 0
    np.testing.assert_allclose(xs_jit[-1], xs_now[-1], rtol=0, atol=1e-9)


def test_that_a_fix_older_than_the_history_is_refused_and_counted() -> None:
    ticks = record_sequence(1.0, seed=5, camera=CameraSensorSpec(latency_s=0.0))
    f = _new_filter(ticks)
    _fly(f, ticks)
    before = f.x
    assert f.update_position(f.t_s - 0.5, [0.0, 0.0, 1.0], np.eye(3) * 1e-4) is Outcome.REJECTED_TOO_OLD
    assert f.health().position_too_old == 1
    np.testing.assert_array_equal(f.x, before)


def test_that_an_injected_half_metre_outlier_is_rejected_and_counted() -> None:
    ticks = record_sequence(2.0, seed=6, camera=CameraSensorSpec(latency_s=0.05))
    f = _new_filter(ticks)
    _fly(f, ticks)
    truth = ticks[-1].x_true[:3]
    before = f.x
    outcome = f.update_position(
        f.t_s - 0.05, truth + np.array([0.3, -0.3, 0.3]) * 0.5 / math.sqrt(0.27), np.eye(3) * 1e-4
    )
    assert outcome is Outcome.REJECTED_GATE
    h = f.health()
    assert h.position_rejected == 1 and h.consecutive_position_rejections == 1 and h.position_nis > 17.8
    np.testing.assert_allclose(f.x, before, atol=1e-12)  # a rejected fix leaves no trace
    assert f.update_position(f.t_s, truth, np.eye(3) * 1e-4) is Outcome.ACCEPTED
    assert f.health().consecutive_position_rejections == 0


def test_that_non_finite_inputs_and_measurements_are_refused_counted_and_never_propagated() -> None:
    ticks = record_sequence(0.5, seed=7)
    f = _new_filter(ticks)
    _fly(f, ticks)
    assert not f.set_input(f.t_s, [math.nan, 0.0, 0.0, 0.0])
    assert not f.set_input(f.t_s, [1.0, 0.0, math.inf, 0.0])
    assert not f.set_input(math.nan, [1.0, 0.0, 0.0, 0.0])
    assert f.update_position(f.t_s, [0.0, math.nan, 1.0], np.eye(3) * 1e-4) is Outcome.REJECTED_NON_FINITE
    assert (
        f.update_attitude(f.t_s, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], np.where(np.eye(6) > 0, R_ATT, math.nan))
        is Outcome.REJECTED_NON_FINITE
    )
    f.predict(f.t_s + 1.0)
    h = f.health()
    assert (h.non_finite_inputs, h.non_finite_measurements) == (3, 2)
    assert h.finite and np.all(np.isfinite(f.x))


def test_that_the_covariance_stays_symmetric_positive_definite() -> None:
    ticks = record_sequence(5.0, seed=8, camera=CameraSensorSpec(latency_s=0.05, outlier_probability=0.05))
    f = _new_filter(ticks)
    for tick in ticks:
        for message in sorted(tick.arrived, key=lambda m: m.t_s):
            _feed(f, message)
        f.predict(tick.t_s)
        f.set_input(tick.t_s, tick.u)
        P = f.P
        assert np.array_equal(P, P.T)
    assert np.min(np.linalg.eigvalsh(f.P)) > 0.0
    assert f.health().position_rejected > 0  # the 5 % outliers were gated out


def test_that_an_input_acts_only_after_the_modelled_delay() -> None:
    delayed = EkfSettings(
        model=PlantParams(attitude=AttitudeResponse((0.17,) * 3, (0.35,) * 3, 0.05)), noise=SETTINGS.noise
    )
    x0 = np.zeros(15)
    x0[2] = 1.0
    f = ExtendedKalmanFilter(delayed, 0.0, x0, P0, HOVER_U)
    f.set_input(0.0, [HOVER_U[0], 0.0, 0.2, 0.0])  # pitch step issued at t = 0
    f.predict(0.05)
    assert f.x[7] == pytest.approx(0.0, abs=1e-15)  # nothing acted yet
    f.predict(0.1)
    fresh = ExtendedKalmanFilter(SETTINGS, 0.0, x0, P0, [HOVER_U[0], 0.0, 0.2, 0.0])
    fresh.predict(0.05)
    assert f.x[7] == pytest.approx(fresh.x[7], rel=1e-12)  # then it acts exactly as issued 50 ms later


def test_that_a_late_input_rewinds_and_gives_the_on_time_result() -> None:
    x0 = np.zeros(15)
    x0[2] = 1.0
    u = [4.5, 0.1, 0.0, 0.0]
    on_time = ExtendedKalmanFilter(SETTINGS, 0.0, x0, P0, HOVER_U)
    late = ExtendedKalmanFilter(SETTINGS, 0.0, x0, P0, HOVER_U)
    for k in range(1, 11):
        t = 0.01 * k
        on_time.predict(t)
        late.predict(t)
        if k == 2:
            on_time.set_input(t, u)
        if k == 5:
            late.set_input(0.02, u)  # issued at 0.02, recorded only at 0.05
    assert late.replays == 1
    np.testing.assert_allclose(late.x, on_time.x, atol=1e-12)
    np.testing.assert_allclose(late.P, on_time.P, rtol=1e-12, atol=1e-18)


def test_that_the_output_state_carries_the_disturbance_estimate() -> None:
    x0 = np.zeros(15)
    x0[DIST] = (0.5, -0.1, 0.0)
    f = ExtendedKalmanFilter(SETTINGS, 0.0, x0, P0, HOVER_U)
    assert tuple(f.state().disturbance_m_s2) == (0.5, -0.1, 0.0)
    twelve = ExtendedKalmanFilter(
        EkfSettings(model=SETTINGS.model, noise=SETTINGS.noise, disturbance_states=False),
        0.0,
        x0[:12],
        P0[:12, :12],
        HOVER_U,
    )
    assert tuple(twelve.state().disturbance_m_s2) == (0.0, 0.0, 0.0)


def test_that_the_output_state_carries_the_push_of_the_tilt_bias_at_the_acting_thrust() -> None:
    # Level in the autopilot's eyes, rolled -b in truth: the thrust pushes (u1/m)(0, sin b, cos b - 1) (ENU,
    # yaw 0), which the control law must cancel like any disturbance; the filter's states stay as they are.
    x0 = np.zeros(15)
    x0[DIST] = (0.5, -0.1, 0.0)
    f = ExtendedKalmanFilter(SETTINGS, 0.0, x0, P0, HOVER_U)
    b = math.radians(1.0)
    f.set_tilt_bias(b, 0.0)
    assert f.tilt_bias_rad == (b, 0.0)
    a = HOVER_U[0] / SETTINGS.model.mass_kg
    np.testing.assert_allclose(
        f.state().disturbance_m_s2, (0.5, -0.1 + a * math.sin(b), a * (math.cos(b) - 1.0)), atol=1e-12
    )
    np.testing.assert_array_equal(f.x[DIST], (0.5, -0.1, 0.0))
    f.set_tilt_bias(math.nan, 0.0)  # refused, counted, the bias kept
    assert f.tilt_bias_rad == (b, 0.0) and f.health().non_finite_inputs == 1


# --- FilterPy ------------------------------------------------------------------------------------------


def test_that_filterpy_gives_the_same_results_within_1e_9_on_a_recorded_sequence() -> None:
    from filterpy.kalman import ExtendedKalmanFilter as FilterPyEKF

    ticks = record_sequence(3.0, seed=9, camera=CameraSensorSpec(latency_s=0.0))
    ours = _new_filter(ticks)
    model, noise = SETTINGS.model, SETTINGS.noise

    class Model(FilterPyEKF):  # type: ignore[misc]
        """FilterPy's EKF with our process model (FilterPy's predict_x is F x + B u)."""

        x_next: np.ndarray

        def predict_x(self, u: object = 0) -> None:
            self.x = self.x_next

    fp = Model(dim_x=15, dim_z=3)
    fp.x, fp.P = ours.x, ours.P
    t_prev, u_prev = 0.0, HOVER_U
    H_pos = position_jacobian(15)

    def fp_predict(t: float) -> None:
        nonlocal t_prev
        h = t - t_prev
        if h <= 1e-9:
            return
        fp.x_next, fp.F = transition(fp.x, u_prev, model, step_coefficients(model, h, 15))
        fp.Q = process_noise_covariance(noise, h, 15, model)
        fp.predict()
        t_prev = t

    updates = 0
    for tick in ticks:
        for m in tick.arrived:
            fp_predict(m.t_s)
            if isinstance(m, PositionFix):
                fp.update(m.position_m, lambda _x: H_pos, lambda x: x[:3], R=m.covariance_m2)
            else:
                z = np.concatenate([m.euler_rad, m.body_rates_rad_s])
                fp.update(z, attitude_jacobian, attitude_measurement, R=R_ATT, residual=attitude_residual)
            assert _feed(ours, m) is Outcome.ACCEPTED
            updates += 1
        fp_predict(tick.t_s)
        ours.predict(tick.t_s)
        np.testing.assert_allclose(ours.x, fp.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours.P, fp.P, rtol=1e-9, atol=1e-15)
        ours.set_input(tick.t_s, tick.u)
        u_prev = tick.u
    assert updates > 200


def test_that_an_input_marked_unknown_is_propagated_with_the_uncontrolled_process_noise() -> None:
    # While the pilot or PX4 flies, the filter's input is a guess: over one second of prediction the
    # velocity variance must grow by the uncontrolled acceleration PSD, not the (much smaller) controlled one.
    assert SETTINGS.uncontrolled_noise is not None
    grown = {}
    for known in (True, False):
        x0 = np.zeros(P0.shape[0])
        x0[2] = 1.0
        f = ExtendedKalmanFilter(SETTINGS, 0.0, x0, P0, HOVER_U)
        for k in range(1, 101):
            f.set_input(k * 0.01, HOVER_U, known=known)
            f.predict(k * 0.01)
        grown[known] = f.P[5, 5] - P0[5, 5]  # vertical: no tilt coupling at level flight
    # Var(v) grows by q t (plus the disturbance states' share, the same in both runs).
    q_known, q_free = SETTINGS.noise.acceleration_psd, SETTINGS.uncontrolled_noise.acceleration_psd
    assert grown[False] - grown[True] == pytest.approx(q_free - q_known, rel=0.02)
    assert grown[False] > 10.0 * grown[True]


def test_that_a_run_of_refused_attitude_samples_re_locks_the_filter_onto_the_autopilots_attitude() -> None:
    # A converged filter is told that a 35-degree pitch command acts for 0.2 s; the vehicle never got it (the
    # setpoints were lost on the way to PX4) and reports level flight throughout. The gate refuses the first
    # samples; without the reset it refuses them for good and keeps following the command it believes in.
    from dataclasses import replace

    final = {}
    for after in (0, 3):
        x0 = np.zeros(15)
        x0[2] = 1.0
        f = ExtendedKalmanFilter(replace(SETTINGS, attitude_reset_after=after), 0.0, x0, P0, HOVER_U)
        outcomes = []
        for k in range(1, 151):
            t = k * 0.01
            if k == 100:
                f.set_input(t, [HOVER_U[0], 0.0, math.radians(35.0), 0.0])
            if k == 120:
                f.set_input(t, HOVER_U)
            f.predict(t)
            if k % 2 == 0:  # 50 Hz attitude samples: level, still
                outcomes.append(f.update_attitude(t, np.zeros(3), np.zeros(3), R_ATT))
        final[after] = (outcomes, f.x[7], f.health())
    locked, pitch_locked, health_locked = final[0]
    assert locked[-20:] == [Outcome.REJECTED_GATE] * 20 and pitch_locked > math.radians(10.0)
    assert health_locked.attitude_resets == 0
    relocked, pitch, health = final[3]
    first = relocked.index(Outcome.REJECTED_GATE)
    # Three refusals in a row, then the next sample is fused and the filter follows the autopilot again.
    assert relocked[first : first + 4] == [Outcome.REJECTED_GATE] * 3 + [Outcome.ACCEPTED]
    assert relocked[-10:] == [Outcome.ACCEPTED] * 10 and abs(pitch) < math.radians(0.5)
    assert health.attitude_resets >= 1


def test_that_reset_disturbance_zeroes_the_push_uncorrelated_and_refuses_older_measurements() -> None:
    x0 = np.zeros(15)
    x0[2] = 1.0
    f = ExtendedKalmanFilter(SETTINGS, 0.0, x0, P0, HOVER_U)
    for k in range(1, 101):  # the vehicle holds its height against a model that says it should climb
        t = k * 0.01
        f.set_input(t, [HOVER_U[0] * 1.1, 0.0, 0.0, 0.0])
        f.predict(t)
        if k % 5 == 0:
            f.update_position(t, [0.0, 0.0, 1.0], np.eye(3) * 1e-4)
    assert f.x[DIST][2] < -0.3  # it learnt a downward push
    f.reset_disturbance(0.5)
    assert np.all(f.x[DIST] == 0.0) and np.allclose(np.diag(f.P)[DIST], 0.25)
    assert np.all(f.P[DIST, :12] == 0.0) and np.all(f.P[:12, DIST] == 0.0)
    assert f.update_position(0.95, [0.0, 0.0, 1.0], np.eye(3) * 1e-4) is Outcome.REJECTED_TOO_OLD
    assert f.update_position(1.0, [0.0, 0.0, 1.0], np.eye(3) * 1e-4) is Outcome.ACCEPTED


def _hovering_filter(position_reset_after: int) -> ExtendedKalmanFilter:
    """Return a converged filter at (0, 0, 1) that believes the vehicle hovers still."""
    from dataclasses import replace

    x0 = np.zeros(15)
    x0[2] = 1.0
    f = ExtendedKalmanFilter(
        replace(SETTINGS, position_reset_after=position_reset_after), 0.0, x0, P0 * 0.01, HOVER_U
    )
    for k in range(1, 51):
        t = k * 0.01
        f.predict(t)
        if k % 5 == 0:
            f.update_position(t, [0.0, 0.0, 1.0], np.eye(3) * 1e-4)
        if k % 2 == 0:
            f.update_attitude(t, np.zeros(3), np.zeros(3), R_ATT)
    return f


def _fly_fixes(
    f: ExtendedKalmanFilter,
    fix_at: Callable[[float], np.ndarray],
    first_tick: int = 51,
    ticks: int = 100,
    fix_sigma_m: float = 0.01,
) -> list[Outcome]:
    """Return the outcomes of ``ticks`` hover-filter ticks of 10 ms from tick ``first_tick`` (t = 0.51 s):
    attitude at 50 Hz, and at 20 Hz a fix ``fix_at(t_fix)`` (covariance fix_sigma_m^2 per axis) captured
    50 ms before it arrives."""
    outcomes = []
    for k in range(first_tick, first_tick + ticks):
        t = k * 0.01
        f.predict(t)
        if k % 2 == 0:
            f.update_attitude(t, np.zeros(3), np.zeros(3), R_ATT)
        if k % 5 == 0:
            t_fix = t - 0.05
            outcomes.append(f.update_position(t_fix, fix_at(t_fix), np.eye(3) * fix_sigma_m**2))
    return outcomes


def test_that_fixes_that_agree_on_motion_the_model_missed_re_lock_position_and_velocity() -> None:
    # The vehicle was kicked: from where it hovered it moves off at 1 m/s along x while the model says it
    # hovers (a take-off kick, a setpoint PX4 flew and we did not predict). Camera fixes (1 cm) show the
    # motion at 20 Hz, 50 ms late: they leave the last accepted fix smoothly.
    rng = np.random.default_rng(3)
    results = {}
    for after in (0, 5):
        f = _hovering_filter(after)
        outcomes = _fly_fixes(
            f, lambda t_fix: np.array([1.0 * (t_fix - 0.5), 0.0, 1.0]) + 0.01 * rng.standard_normal(3)
        )
        results[after] = (outcomes, f.x, f.health())
    locked, _, h_locked = results[0]
    assert locked[-5:] == [Outcome.REJECTED_GATE] * 5 and h_locked.position_resets == 0
    relocked, x, h = results[5]
    first = relocked.index(Outcome.REJECTED_GATE)
    # Four refusals, then the fifth fix re-locks onto their line; from then on fixes are fused again.
    assert relocked[first : first + 5] == [Outcome.REJECTED_GATE] * 4 + [Outcome.ACCEPTED]
    assert relocked[-5:] == [Outcome.ACCEPTED] * 5 and h.position_resets == 1
    assert abs(x[0] - 1.0) < 0.03 and abs(x[3] - 1.0) < 0.1  # position and velocity found
    assert h.consecutive_position_rejections == 0


def test_that_fixes_of_an_acceleration_the_model_missed_re_lock_onto_a_curve_where_no_line_fits() -> None:
    # A stall of the autopilot's link: PX4 flew a tilt it held (3 m/s^2) while the model says hover. Fixes
    # of 2 mm at 20 Hz bend ~1.5 cm off any line through five of them: a line-only re-lock came late or never
    # (13-22 refusals in a row for seeds 0-5), past the executive's limit of 10, and it landed a vehicle the
    # camera saw well (a real-time flight with three 0.3 s freezes of the simulated vehicle).
    for seed in range(4):
        rng = np.random.default_rng(seed)
        f = _hovering_filter(5)

        def curve(t_fix: float, rng: np.random.Generator = rng) -> np.ndarray:
            return np.array([1.5 * max(t_fix - 0.5, 0.0) ** 2, 0.0, 1.0]) + 0.002 * rng.standard_normal(3)

        outcomes = _fly_fixes(f, curve, ticks=120, fix_sigma_m=0.002)
        runs = "".join("r" if o is Outcome.REJECTED_GATE else "." for o in outcomes).split(".")
        assert f.health().position_resets >= 1 and max(len(r) for r in runs) < 10, (seed, outcomes)
        # Still accelerating, unmodelled: it re-locks again now and then, and stays within a fix period's
        # travel (3.6 m/s x 50 ms) of the vehicle.
        assert abs(f.x[0] - 1.5 * (1.7 - 0.5) ** 2) < 0.2


def test_that_a_steady_decoy_that_agrees_with_itself_never_re_locks_the_position() -> None:
    # The vehicle's marker is cut by the image border while a twin 1 m off stays in view for 1 s: 20 fixes
    # on a perfect constant-velocity line (v = 0) that jumps 1 m from the last accepted fix. A line through
    # refused fixes alone would re-lock onto it (seen in the camera-fault flight: estimate 1.25 m off).
    rng = np.random.default_rng(5)
    f = _hovering_filter(5)
    outcomes = _fly_fixes(f, lambda t_fix: np.array([1.0, 0.0, 1.0]) + 0.005 * rng.standard_normal(3))
    assert outcomes == [Outcome.REJECTED_GATE] * 20
    assert f.health().position_resets == 0 and abs(f.x[0]) < 0.05


def test_that_a_lone_decoy_and_scattered_fixes_never_re_lock_the_position() -> None:
    rng = np.random.default_rng(4)
    f = _hovering_filter(5)

    def own_fixes_and_a_decoy(t_fix: float) -> np.ndarray:
        p = np.array([0.0, 0.0, 1.0]) + 0.01 * rng.standard_normal(3)
        return p + np.array([1.0, 0.0, 0.0]) if abs(t_fix - 0.95) < 1e-9 else p  # one decoy 1 m off

    _fly_fixes(f, own_fixes_and_a_decoy, first_tick=51, ticks=99)
    assert f.health().position_rejected == 1  # the decoy, alone
    assert np.linalg.norm(f.x[:3] - [0.0, 0.0, 1.0]) < 0.02
    # Then only fixes scattered 0.5 m around (a broken detector): no line through them.
    scattered = _fly_fixes(
        f, lambda _t: np.array([0.0, 0.0, 1.0]) + 0.5 * rng.standard_normal(3), first_tick=150, ticks=101
    )
    assert f.health().position_resets == 0
    # Now and then one passes as the prediction widens, but no run of them is ever taken for motion.
    assert scattered.count(Outcome.REJECTED_GATE) >= 0.7 * len(scattered)


def test_that_a_zero_velocity_update_holds_a_still_vehicle_and_refuses_real_motion() -> None:
    x0 = np.zeros(15)
    f = ExtendedKalmanFilter(SETTINGS, 0.0, x0, P0, HOVER_U)
    rng = np.random.default_rng(5)
    still = []
    for k in range(1, 201):  # on the ground: fixes with 4 cm of range noise, velocity held at zero
        t = k * 0.01
        f.predict(t)
        if k % 5 == 0:
            f.update_position(t, 0.04 * rng.standard_normal(3), np.eye(3) * 0.04**2)
        if k % 1 == 0:
            f.update_velocity(t, np.zeros(3), np.eye(3) * 0.05**2)
        still.append(np.linalg.norm(f.x[3:6]))
    assert max(still[50:]) < 0.05  # the fixes' noise never reads as motion
    assert f.health().velocity_accepted == 200 and f.health().velocity_rejected == 0
    f2 = ExtendedKalmanFilter(SETTINGS, 0.0, np.r_[0.0, 0, 0, 2.0, 0, 0, np.zeros(9)], P0 * 0.01, HOVER_U)
    assert f2.update_velocity(0.0, np.zeros(3), np.eye(3) * 0.05**2) is Outcome.REJECTED_GATE
