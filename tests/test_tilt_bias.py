"""The autopilot's tilt bias, measured as its attitude less the camera's at the frame's capture time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.estimation.tilt_bias import TiltBiasEstimator, TiltBiasParams

DEG = math.radians(1.0)
PARAMS = TiltBiasParams()  # spread 1 deg, 3 s; camera 0.4 deg; gate 4 sigma; restart after 10
R = PARAMS.camera_sigma_rad**2


def _true_attitude(t_s: float) -> tuple[float, float]:
    """Return a vehicle rocking through a route's corners: (roll, pitch), rad."""
    return 3.0 * DEG * math.sin(1.3 * t_s), 2.0 * DEG * math.cos(0.7 * t_s)


def _fly(
    bias_rad: tuple[float, float], seconds: float, sigma_rad: float, seed: int = 0
) -> tuple[TiltBiasEstimator, np.ndarray]:
    """Return an estimator fed 50 Hz autopilot attitude (truth + bias) and 20 Hz camera attitude (truth +
    noise), the camera's capture time 60 ms behind the newest autopilot sample as in the daemon, and its
    estimate after each frame (n, 2)."""
    rng = np.random.default_rng(seed)
    est = TiltBiasEstimator(PARAMS)
    history = []
    for k in range(int(seconds * 100)):
        t = k * 0.01
        if k % 2 == 0:
            r, p = _true_attitude(t)
            est.add_attitude(t, r + bias_rad[0], p + bias_rad[1])
        if k % 5 == 0 and t >= 0.06:
            tc = t - 0.06
            r, p = _true_attitude(tc)
            est.add_camera(tc, r + sigma_rad * rng.standard_normal(), p + sigma_rad * rng.standard_normal())
            history.append(est.bias_rad)
    return est, np.array(history)


def _settled(seconds: float = 20.0) -> TiltBiasEstimator:
    """Return an estimator settled at a bias of 0 by 2 s of 20 Hz frames (autopilot samples: ``seconds``)."""
    est = TiltBiasEstimator(TiltBiasParams(history_s=seconds + 1.0))
    for k in range(int(seconds * 100) + 1):
        est.add_attitude(k * 0.01, 0.0, 0.0)
    for k in range(40):
        est.add_camera(k * 0.05, 0.0, 0.0)
    return est


def test_that_a_constant_bias_is_found_through_the_cameras_noise() -> None:
    est, history = _fly((1.0 * DEG, -0.6 * DEG), seconds=6.0, sigma_rad=0.3 * DEG)
    assert est.refused == 0 and est.accepted == 118  # every frame from 0.1 s to 5.95 s
    # Within 0.5 s it is there; from then on it scatters by the camera's noise over the few frames it
    # weighs (a bias that wanders over seconds must be followed), 0.13 deg at 0.3 deg per frame.
    settled = history[10:]
    np.testing.assert_allclose(settled.mean(axis=0), (1.0 * DEG, -0.6 * DEG), atol=0.05 * DEG)
    assert float(np.max(settled.std(axis=0))) < 0.2 * DEG
    assert est.sigma_rad < 0.3 * DEG


def test_that_without_a_bias_the_estimate_stays_within_the_cameras_averaged_noise() -> None:
    _, history = _fly((0.0, 0.0), seconds=6.0, sigma_rad=0.3 * DEG, seed=3)
    assert float(np.max(np.abs(history[10:].mean(axis=0)))) < 0.05 * DEG


def test_that_the_autopilots_attitude_is_interpolated_at_the_capture_time() -> None:
    est = TiltBiasEstimator(PARAMS)
    est.add_attitude(1.00, 0.010, -0.020)
    est.add_attitude(1.02, 0.030, 0.000)
    assert est.autopilot_at(1.01) == pytest.approx((0.020, -0.010))
    assert est.autopilot_at(1.00) == pytest.approx((0.010, -0.020))
    # Before the oldest sample: unknown; a little past the newest: the newest; further: unknown.
    assert est.autopilot_at(0.99) is None
    assert est.autopilot_at(1.035) == pytest.approx((0.030, 0.000))
    assert est.autopilot_at(1.05) is None
    # An older or repeated sample does not enter the history.
    est.add_attitude(1.01, 1.0, 1.0)
    assert est.autopilot_at(1.01) == pytest.approx((0.020, -0.010))


def test_that_a_bias_beyond_the_limit_a_missing_sample_or_nan_is_refused_and_counted() -> None:
    est = TiltBiasEstimator(PARAMS)
    assert not est.add_camera(1.0, 0.0, 0.0)  # no autopilot sample yet
    est.add_attitude(1.0, 0.0, 0.0)
    est.add_attitude(1.02, 0.0, 0.0)
    assert not est.add_camera(1.01, 6.0 * DEG, 0.0)  # a wrong pose: 6 deg off the autopilot
    assert not est.add_camera(1.01, math.nan, 0.0)
    assert est.refused == 3 and est.accepted == 0 and est.bias_rad == (0.0, 0.0)
    # The first one used is weighed against the whole spread of the autopilot's error, not taken whole.
    assert est.add_camera(1.01, -1.0 * DEG, 0.5 * DEG)
    k = DEG**2 / (DEG**2 + R)
    assert est.bias_rad == pytest.approx((k * DEG, -k * 0.5 * DEG))


def test_that_after_a_gap_the_uncertainty_grows_to_the_spread_and_no_further() -> None:
    # PX4 SITL: a bad pose of a marker at the image's edge 0.7 s after the last good one (3.3 deg off) was
    # taken almost whole by a low-pass whose gain followed the gap, and pushed the vehicle out of view.
    est = _settled()
    assert est.sigma_rad < 0.35 * DEG
    assert not est.add_camera(2.7, -3.3 * DEG, 0.0)
    # However long the gap, one measurement moves the estimate by at most spread / (spread + camera).
    assert est.add_camera(19.0, -1.5 * DEG, 0.0)
    assert est.bias_rad[0] == pytest.approx(DEG**2 / (DEG**2 + R) * 1.5 * DEG, rel=1e-3)


def test_that_an_outlier_beyond_the_gate_is_refused_and_a_real_jump_is_taken_after_ten_that_agree() -> None:
    est = _settled()
    assert not est.add_camera(2.0, -3.3 * DEG, 0.0)  # 3.3 deg off the estimate of 0: a wrong pose
    assert est.bias_rad == (0.0, 0.0) and est.refused == 1
    # Scattered outliers never restart it ...
    for k in range(41, 47):
        assert not est.add_camera(k * 0.05, (-4.5 if k % 2 else 4.5) * DEG, 0.0)
    assert est.bias_rad == (0.0, 0.0) and est.restarts == 0
    # ... ten that agree do (EKF2 reset its attitude, say): the estimate restarts at their mean. (Nothing
    # used for 0.85 s: the gate has opened from 2.0 to 3.2 deg by then, still short of 4.2.)
    used = [est.add_camera(k * 0.05, (-4.2 + 0.1 * (k % 2)) * DEG, 0.4 * DEG) for k in range(47, 57)]
    assert used == [False] * 9 + [True]
    assert est.bias_rad == pytest.approx((4.15 * DEG, -0.4 * DEG)) and est.restarts == 1
    assert est.sigma_rad == pytest.approx(PARAMS.camera_sigma_rad / math.sqrt(10))


def test_that_a_restart_forgets_the_bias() -> None:
    est, _ = _fly((1.0 * DEG, -0.6 * DEG), seconds=2.0, sigma_rad=0.3 * DEG)
    est.restart()
    assert est.bias_rad == (0.0, 0.0) and est.sigma_rad == pytest.approx(DEG)


def test_that_a_frame_whose_pose_fits_its_tilt_poorly_weighs_less_than_a_sharp_one() -> None:
    # A marker seen face-on (image centre) pins its tilt ~10x worse than one seen obliquely; the pose fit's
    # own rotation sigma says which is which, scaled to the camera's real error.
    params = TiltBiasParams(pose_sigma_scale=0.04, min_camera_sigma_rad=0.05 * DEG)
    moved = {}
    for name, pose_sigma in (("sharp", 1.3 * DEG), ("blurred", 3.8 * DEG), ("unknown", math.nan)):
        est = TiltBiasEstimator(params)
        est.add_attitude(1.0, 0.0, 0.0)
        est.add_attitude(1.02, 0.0, 0.0)
        assert est.add_camera(1.01, -1.0 * DEG, 0.0, pose_sigma)
        moved[name] = est.bias_rad[0] / DEG
        assert est.camera_sigma_rad(1.01, pose_sigma)[0] == pytest.approx(
            params.camera_sigma_rad if math.isnan(pose_sigma) else 0.04 * pose_sigma
        )
    assert moved["sharp"] > moved["blurred"] > moved["unknown"] > 0.0  # the unknown one: 0.4 deg, the default
    # The floor: a pose sigma of zero cannot make a frame the truth.
    est = TiltBiasEstimator(params)
    assert est.camera_sigma_rad(1.0, 0.0) == (params.min_camera_sigma_rad, params.min_camera_sigma_rad)


def test_that_while_the_vehicle_rotates_the_capture_times_uncertainty_widens_that_axis_only() -> None:
    params = TiltBiasParams(timing_sigma_s=0.02)
    est = TiltBiasEstimator(params)
    for k in range(11):  # rolling at 0.5 rad/s, pitch still
        est.add_attitude(1.0 + 0.01 * k, 0.5 * 0.01 * k, 0.0)
    roll_sigma, pitch_sigma = est.camera_sigma_rad(1.05)
    assert pitch_sigma == pytest.approx(params.camera_sigma_rad)
    assert roll_sigma == pytest.approx(math.hypot(params.camera_sigma_rad, 0.5 * 0.02))
    # A frame 2.3 deg off in roll mid-turn (0.5 rad/s): without the timing term the gate (2.0 deg) refuses
    # it; with it the gate is 3.0 deg on that axis, and the frame is weighed lightly.
    for timing_s, used in ((0.0, False), (0.02, True)):
        turning = TiltBiasEstimator(TiltBiasParams(timing_sigma_s=timing_s, history_s=5.0))
        for k in range(211):
            turning.add_attitude(k * 0.01, 0.0 if k < 200 else 0.5 * 0.01 * (k - 200), 0.0)
        for k in range(40):
            assert turning.add_camera(k * 0.05, 0.0, 0.0)
        assert turning.add_camera(2.05, 0.025 - 2.3 * DEG, 0.0) is used
        assert abs(turning.bias_rad[0]) < 0.5 * DEG
