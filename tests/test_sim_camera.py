"""The synthetic camera's renderer: drawing only around the markers gives the full-frame image."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from companion.sim.camera import SyntheticCamera
from tests.vision_fixtures import CAMERA_Z_M, external_config, pose_at_range


def _full_frame(camera: SyntheticCamera, position: np.ndarray, q: np.ndarray) -> np.ndarray:
    renderer = camera._renderer
    T_CO = camera.geometry.object_in_camera(position, q)
    return renderer._render_full_frame(camera._planes, T_CO)


def test_that_the_region_rendered_image_equals_the_full_frame_render_with_blur_and_lighting() -> None:
    config = external_config(
        "camera.synthetic.illumination_gradient=0.3", "camera.synthetic.clutter=40", noise=0.0, blur=1.2
    )
    camera = SyntheticCamera.from_config(config)
    rng = np.random.default_rng(3)
    for _ in range(20):
        position, q = pose_at_range(rng, float(rng.uniform(1.0, 3.0)))
        fast = camera.render_image(position, q).astype(int)
        full = _full_frame(camera, position, q).astype(int)
        assert np.abs(fast - full).max() <= 1  # float rounding of the same sums at .5
        assert np.count_nonzero(fast != full) <= 10


def test_that_noise_is_fresh_over_the_marker_and_no_two_frames_in_a_row_are_identical() -> None:
    camera = SyntheticCamera.from_config(external_config(noise=2.0, blur=0.5))
    position, q = np.array([0.0, 0.0, CAMERA_Z_M - 2.05]), np.array([1.0, 0.0, 0.0, 0.0])
    frames = [camera.render_image(position, q) for _ in range(40)]
    for a, b in itertools.pairwise(frames):
        assert np.any(a != b)
    centre = np.array([f[230:250, 310:330].astype(float) for f in frames])
    # Gaussian noise of 2 grey levels, rounded: per-pixel std over the frames near 2, never 0.
    assert 1.6 < float(np.median(centre.std(axis=0))) < 2.4
    away = SyntheticCamera.from_config(external_config(noise=2.0)).render_image
    empty = [away(np.array([50.0, 50.0, 1.0]), q) for _ in range(5)]
    assert all(np.any(a != b) for a, b in itertools.pairwise(empty))


def test_that_the_camera_process_draws_the_vehicle_where_it_is_at_capture_or_draws_nothing() -> None:
    # After a 0.3 s freeze of the simulator the last truth is 0.3 s old: a frame drawn from it but stamped
    # now puts the vehicle 0.12 m behind at 0.4 m/s, and the daemon's filter then flies on a wrong fix.
    from companion.link.telemetry import GroundTruth
    from companion.sim.camera_sim import MAX_TRUTH_AGE_S, pose_at_capture

    truth = GroundTruth(
        t_s=10.0,
        position_m=np.array([2.0, 1.0, 1.0]),
        velocity_m_s=np.array([0.0, 0.4, 0.0]),
        attitude_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
        body_rates_rad_s=np.zeros(3),
        latitude_deg=0.0,
        longitude_deg=0.0,
        altitude_m=0.0,
    )
    pose = pose_at_capture(truth, 10.02)
    assert pose is not None
    np.testing.assert_allclose(pose[0], [2.0, 1.008, 1.0])
    assert pose_at_capture(truth, 10.0 + MAX_TRUTH_AGE_S + 1e-3) is None
    assert pose_at_capture(truth, 10.3) is None
    assert pose_at_capture(None, 10.0) is None


def test_that_the_camera_process_draws_the_attitude_turned_on_to_the_capture_time() -> None:
    # SIH's truth comes at 25 Hz: a roll of 0.5 rad/s held for 40 ms is 1.1 deg the frame's marker would
    # show that the vehicle did not have, read by the daemon as PX4's tilt error.
    from companion import frames
    from companion.link.telemetry import GroundTruth
    from companion.sim.camera_sim import pose_at_capture

    euler0 = np.array([0.10, -0.05, 0.3])
    truth = GroundTruth(
        t_s=10.0,
        position_m=np.zeros(3),
        velocity_m_s=np.zeros(3),
        attitude_wxyz=frames.quaternion_from_euler(euler0),
        body_rates_rad_s=np.array([0.5, 0.0, 0.0]),
        latitude_deg=0.0,
        longitude_deg=0.0,
        altitude_m=0.0,
    )
    pose = pose_at_capture(truth, 10.04)
    assert pose is not None
    e = frames.euler_from_quaternion(pose[1])
    # A body roll rate with pitch -0.05 rad: the Euler roll rate is 0.5 rad/s to within 0.2 %.
    assert e[0] - euler0[0] == pytest.approx(0.5 * 0.04, rel=0.01)
    assert abs(e[1] - euler0[1]) < 1e-3 and abs(e[2] - euler0[2]) < 2e-3
