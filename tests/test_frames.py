"""The one conventions module: ENU/FLU <-> NED/FRD, Euler <-> quaternion, rates."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from companion import frames

angle = st.floats(-math.pi, math.pi, allow_nan=False)
# Keep pitch away from the Z-Y-X singularity at +-90 deg.
pitch = st.floats(-1.45, 1.45, allow_nan=False)
euler = st.tuples(angle, pitch, angle).map(np.array)
vec3 = arrays(np.float64, 3, elements=st.floats(-1e3, 1e3, allow_nan=False))


@given(euler)
def test_that_euler_survives_a_quaternion_round_trip(e: np.ndarray) -> None:
    q = frames.quaternion_from_euler(e)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    back = frames.euler_from_quaternion(q)
    assert np.allclose(frames.wrap_angle(back - e), 0.0, atol=1e-9)


@given(euler)
def test_that_quaternion_and_euler_give_the_same_rotation_matrix(e: np.ndarray) -> None:
    R_e = frames.rotation_matrix_from_euler(e)
    R_q = frames.rotation_matrix_from_quaternion(frames.quaternion_from_euler(e))
    assert np.allclose(R_e, R_q, atol=1e-12)
    assert np.allclose(R_e @ R_e.T, np.eye(3), atol=1e-12)
    assert np.allclose(frames.thrust_axis_from_euler(e), R_e[:, 2], atol=1e-12)
    assert np.allclose(
        frames.euler_from_rotation_matrix(R_e),
        frames.euler_from_quaternion(frames.quaternion_from_euler(e)),
        atol=1e-9,
    )


def test_that_the_thrust_axis_is_the_paper_eq_1() -> None:
    roll, pitch_, yaw = 0.1, -0.2, 0.7
    s, c = math.sin, math.cos
    eq1 = np.array(
        [
            s(yaw) * s(roll) + c(yaw) * c(roll) * s(pitch_),
            -c(yaw) * s(roll) + s(yaw) * c(roll) * s(pitch_),
            c(roll) * c(pitch_),
        ]
    )
    assert np.allclose(frames.thrust_axis_from_euler([roll, pitch_, yaw]), eq1, atol=1e-15)


@given(vec3)
def test_that_world_and_body_vector_maps_are_involutions(v: np.ndarray) -> None:
    assert np.array_equal(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    assert np.array_equal(frames.frd_to_flu(frames.flu_to_frd(v)), v)


def test_that_enu_east_is_ned_east_and_up_is_minus_down() -> None:
    assert np.array_equal(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    assert np.array_equal(frames.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])


@given(euler)
def test_that_quaternion_frame_change_matches_the_euler_frame_change(e: np.ndarray) -> None:
    q_enu = frames.quaternion_from_euler(e)
    q_ned = frames.quaternion_enu_to_ned(q_enu)
    e_ned = frames.euler_enu_to_ned(e)
    assert frames.quaternion_angle_between(q_ned, frames.quaternion_from_euler(e_ned)) < 1e-9
    back = frames.quaternion_ned_to_enu(q_ned)
    assert frames.quaternion_angle_between(back, q_enu) < 1e-9
    assert np.allclose(frames.wrap_angle(frames.euler_ned_to_enu(e_ned) - e), 0.0, atol=1e-12)


@given(euler, vec3)
def test_that_a_body_vector_maps_to_the_same_world_vector_in_both_conventions(
    e: np.ndarray, v_flu: np.ndarray
) -> None:
    R_enu_flu = frames.rotation_matrix_from_euler(e)
    R_ned_frd = frames.rotation_matrix_from_euler(frames.euler_enu_to_ned(e))
    world_enu = R_enu_flu @ v_flu
    world_ned = R_ned_frd @ frames.flu_to_frd(v_flu)
    assert np.allclose(frames.enu_to_ned(world_enu), world_ned, atol=1e-9 * (1 + np.abs(v_flu).max()))


def test_that_ned_pitch_up_is_enu_pitch_down_and_yaw_is_measured_from_north() -> None:
    # Nose up 10 deg in PX4's convention, heading north-east (45 deg from north).
    e_ned = np.radians([0.0, 10.0, 45.0])
    e_enu = frames.euler_ned_to_enu(e_ned)
    assert np.allclose(np.degrees(e_enu), [0.0, -10.0, 45.0])
    nose_enu = frames.rotation_matrix_from_euler(e_enu)[:, 0]
    assert nose_enu[2] > 0.0  # the nose points up in ENU
    # Facing east in ENU (yaw 0) is heading 90 deg in NED.
    assert math.isclose(float(frames.yaw_enu_to_ned(0.0)), math.pi / 2)


@given(euler, vec3)
def test_that_body_rates_and_euler_rates_are_inverse_maps(e: np.ndarray, w: np.ndarray) -> None:
    w = w / 1e3
    d = frames.euler_rates_from_body_rates(e, w)
    assert np.allclose(frames.body_rates_from_euler_rates(e, d), w, atol=1e-9)


def test_that_euler_rates_differ_from_body_rates_when_tilted() -> None:
    e = np.radians([30.0, 20.0, 0.0])
    w = np.array([0.0, 0.0, 1.0])  # pure body yaw rate
    d = frames.euler_rates_from_body_rates(e, w)
    assert abs(d[1]) > 0.3  # a tilted body yaw rate changes pitch too
    # Check against a numerical derivative of the rotation.
    R = frames.rotation_matrix_from_euler(e)
    dt = 1e-6
    R_next = R @ (np.eye(3) + dt * np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]))
    e_next = frames.euler_from_rotation_matrix(R_next)
    assert np.allclose((e_next - e) / dt, d, atol=1e-4)


@given(
    arrays(np.float64, 4, elements=st.floats(-1, 1, allow_nan=False)).filter(
        lambda q: np.linalg.norm(q) > 0.1
    )
)
def test_that_xyzw_order_round_trips_and_normalise_gives_unit_positive_w(q: np.ndarray) -> None:
    assert np.array_equal(frames.xyzw_to_wxyz(frames.wxyz_to_xyzw(q)), q)
    n = frames.quaternion_normalise(q)
    assert abs(np.linalg.norm(n) - 1.0) < 1e-12 and n[0] >= 0.0
    assert frames.quaternion_angle_between(n, q) < 1e-6


def test_that_functions_accept_stacks() -> None:
    e = np.radians([[10.0, 5.0, 30.0], [0.0, -20.0, 170.0]])
    q = frames.quaternion_from_euler(e)
    assert q.shape == (2, 4)
    assert frames.rotation_matrix_from_euler(e).shape == (2, 3, 3)
    assert np.allclose(frames.euler_from_quaternion(q), e)


quaternion = arrays(np.float64, 4, elements=st.floats(-1.0, 1.0, allow_nan=False)).filter(
    lambda q: float(np.linalg.norm(q)) > 1e-3
)


@given(quaternion)
def test_that_one_quaternion_converts_as_a_stack_of_them_does(q: np.ndarray) -> None:
    # A single sample takes a scalar shortcut (telemetry at 100 Hz); it must be the stacked products exactly.
    stack = np.stack([q, q])
    assert np.allclose(frames.quaternion_ned_to_enu(q), frames.quaternion_ned_to_enu(stack)[0], atol=1e-12)
    one_as_list = frames.quaternion_ned_to_enu(list(q))
    assert np.allclose(one_as_list, frames.quaternion_ned_to_enu(stack)[1], atol=1e-12)
    assert np.allclose(frames.euler_from_quaternion(q), frames.euler_from_quaternion(stack)[0], atol=1e-12)


def test_that_a_zero_or_nan_quaternion_gives_nan_not_an_exception() -> None:
    for q in (np.zeros(4), np.array([np.nan, 0.0, 0.0, 1.0])):
        assert np.all(np.isnan(frames.euler_from_quaternion(q)))
        assert np.all(np.isnan(frames.quaternion_ned_to_enu(q)))
