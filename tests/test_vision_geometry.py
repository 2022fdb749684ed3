"""Camera geometry: transforms round-trip, and the documented axes are the real ones."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from companion.config import load_config
from companion.frames import quaternion_angle_between, quaternion_normalise
from companion.vision.geometry import ExternalCamera, MarkerSpec, OnboardCamera, Pose
from companion.vision.markers import geometry_from_config

finite = st.floats(-5.0, 5.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
quat = (
    st.tuples(finite, finite, finite, finite)
    .filter(lambda q: sum(c * c for c in q) > 0.01)
    .map(lambda q: quaternion_normalise(np.array(q)))
)


@given(vec3, quat, vec3, quat)
def test_that_pose_inverse_and_compose_are_consistent(t1, q1, t2, q2) -> None:  # type: ignore[no-untyped-def]
    A = Pose.from_position_quaternion(t1, q1)
    B = Pose.from_position_quaternion(t2, q2)
    identity = A.compose(A.inverse())
    assert np.allclose(identity.R, np.eye(3), atol=1e-12) and np.allclose(identity.t_m, 0.0, atol=1e-12)
    p = np.array([0.3, -0.2, 1.1])
    assert np.allclose(A.compose(B).apply(p), A.apply(B.apply(p)), atol=1e-12)


@given(vec3, quat)
def test_that_pose_quaternion_round_trips(t, q) -> None:  # type: ignore[no-untyped-def]
    assert quaternion_angle_between(Pose.from_position_quaternion(t, q).quaternion_wxyz(), q) < 1e-6


@given(vec3, quat, vec3, quat)
def test_that_both_geometries_invert_their_own_projection(p_cam, q_cam, p_body, q_body) -> None:  # type: ignore[no-untyped-def]
    marker = (MarkerSpec(0, 0.1, Pose.identity()),)
    for geometry in (
        ExternalCamera(Pose.from_position_quaternion(p_cam, q_cam), marker),
        OnboardCamera(Pose.from_position_quaternion(p_cam, q_cam), marker),
    ):
        T_WB = geometry.vehicle_in_world(geometry.object_in_camera(p_body, q_body))
        assert np.allclose(T_WB.t_m, p_body, atol=1e-9)
        assert quaternion_angle_between(T_WB.quaternion_wxyz(), q_body) < 1e-6


def _pixel(point_c: np.ndarray) -> np.ndarray:
    return point_c[:2] / point_c[2] * 600.0 + np.array([319.5, 239.5])


def test_that_the_default_external_camera_looks_down_with_east_right_and_north_up() -> None:
    g = geometry_from_config(load_config().vision)
    assert isinstance(g, ExternalCamera)
    level = np.array([1.0, 0.0, 0.0, 0.0])
    below = g.object_in_camera([1.0, 1.0, 1.0], level).t_m  # the CoM straight below the camera at (1, 1, 4)
    assert np.allclose(below[:2], 0.0) and below[2] > 0.0
    east = _pixel(g.object_in_camera([1.5, 1.0, 1.0], level).t_m)
    north = _pixel(g.object_in_camera([1.0, 1.5, 1.0], level).t_m)
    assert east[0] > 319.5 + 50 and abs(east[1] - 239.5) < 1e-9  # east -> image right
    assert north[1] < 239.5 - 50 and abs(north[0] - 319.5) < 1e-9  # north -> image up


def test_that_the_default_onboard_camera_looks_down_with_the_nose_up_in_the_image() -> None:
    g = geometry_from_config(load_config(overrides=["vision.geometry=onboard"]).vision)
    level = np.array([1.0, 0.0, 0.0, 0.0])  # nose east
    T_CW = g.object_in_camera([0.0, 0.0, 1.0], level)
    ahead = _pixel(T_CW.apply([0.5, 0.0, 0.0]))  # a floor point ahead of the nose
    left = _pixel(T_CW.apply([0.0, 0.5, 0.0]))  # a floor point to the left (north)
    assert ahead[1] < 239.5 - 50  # ahead -> image up
    assert left[0] < 319.5 - 50  # left -> image left
    assert T_CW.apply([0.0, 0.0, 0.0])[2] > 0.9  # the floor is ~1.05 m in front of the lens
