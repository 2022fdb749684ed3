"""Vision acceptance: synthetic images -> detector -> pose -> world position, against the truth."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import load_config
from companion.frames import (
    quaternion_angle_between,
    quaternion_from_euler,
    quaternion_multiply,
)
from companion.sim.camera import SyntheticCamera
from companion.vision.markers import MarkerObservation, rotation_angle_rad
from companion.vision.pipeline import VisionPipeline
from tests.vision_fixtures import external_config, pose_at_range

RANGES_M = (1.0, 1.5, 2.0, 2.5, 3.0)


def _errors_mm(
    config_overrides: tuple[str, ...], range_m: float, n: int, seed: int, **kw: float
) -> np.ndarray:
    config = external_config(*config_overrides, **kw)
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    rng = np.random.default_rng(seed)
    errors = []
    for _ in range(n):
        position, q = pose_at_range(rng, range_m)
        fix = pipeline.process(camera.render(0.0, position, q), q)
        assert fix is not None, pipeline.last_reject
        errors.append(1000.0 * np.linalg.norm(fix.position_m - position))
    return np.array(errors)


def test_that_a_noise_free_10cm_marker_is_located_within_5mm_at_2m_and_the_table_is_reported() -> None:
    table = {r: _errors_mm((), r, n=12, seed=int(10 * r)) for r in RANGES_M}
    for r, e in table.items():
        print(f"range {r:.1f} m: mean {e.mean():.2f} mm, max {e.max():.2f} mm")
    assert table[2.0].max() < 5.0
    # Not only at 2 m: the edge refinement keeps the whole 1-3 m span below a millimetre on average.
    assert all(e.mean() < 1.0 for e in table.values())


def test_that_the_edge_refinement_removes_the_range_bias_of_the_raw_corners() -> None:
    raw = _errors_mm(("vision.refinement=none",), 2.0, n=8, seed=3)
    edge = _errors_mm((), 2.0, n=8, seed=3)
    # DESIGN.md section 5: cv2's raw corners put a 10 cm marker tens of mm off at 2 m.
    assert raw.mean() > 20.0
    assert edge.mean() < raw.mean() / 10.0


def test_that_with_noise_and_blur_the_error_stays_within_a_few_mm_up_to_2m() -> None:
    for r in (1.0, 2.0):
        e = _errors_mm((), r, n=12, seed=7, noise=2.0, blur=0.8)
        print(f"noise 2, blur 0.8 px, range {r} m: mean {e.mean():.2f} p95 {np.percentile(e, 95):.2f} mm")
        assert np.percentile(e, 95) < 5.0


def test_that_a_good_prediction_never_yields_a_flipped_pose() -> None:
    config = external_config(noise=3.0, blur=0.6)
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    rng = np.random.default_rng(42)
    ambiguous = flipped_without_prediction = 0
    # Out to 4.5 m, where a blind choice goes wrong for a few percent of the views.
    for _ in range(200):
        position, q_true = pose_at_range(rng, float(rng.uniform(1.0, 4.5)), tilt_deg=30.0, spread=0.2)
        # A good prediction: the truth rotated by up to ~3 deg about a random axis.
        axis = rng.normal(size=3)
        error_rad = np.radians(rng.uniform(0.0, 3.0))
        half = 0.5 * error_rad
        q_err = np.concatenate([[np.cos(half)], np.sin(half) * axis / np.linalg.norm(axis)])
        q_predicted = quaternion_multiply(q_true, q_err)
        frame = camera.render(0.0, position, q_true)
        R_true = pipeline.geometry.object_in_camera(position, q_true).R
        fix = pipeline.process(frame, q_predicted)
        if fix is None:
            continue
        est = pipeline.last_estimate
        assert est is not None and est.alternative_rotation_co is not None
        chosen_err = rotation_angle_rad(est.T_CO.R, R_true)
        other_err = rotation_angle_rad(est.alternative_rotation_co, R_true)
        # Two candidates closer together than twice the prediction's error cannot be told apart by it
        # (a 3.7 deg pair with a 2.6 deg prediction error is a coin toss, not a flip).
        if rotation_angle_rad(est.T_CO.R, est.alternative_rotation_co) > 2.0 * error_rad + np.radians(2.0):
            ambiguous += 1
            assert chosen_err < other_err, f"flipped at {position}"
        # The same frame without a prediction: lowest reprojection error alone.
        blind = VisionPipeline.from_config(config)
        blind.process(frame)
        b = blind.last_estimate
        assert b is not None
        if rotation_angle_rad(b.T_CO.R, R_true) > np.radians(5.0) + chosen_err:
            flipped_without_prediction += 1
    # The set really contains ambiguous views that the reprojection error alone gets wrong.
    assert ambiguous > 50
    assert flipped_without_prediction > 0
    print(f"ambiguous views {ambiguous}; flipped without a prediction {flipped_without_prediction}")


def test_that_the_round_trip_recovers_the_truth_with_the_external_camera() -> None:
    config = load_config(
        overrides=["camera.synthetic.noise_sigma=0"]
    )  # default: camera at (1, 1, 4) looking down
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    rng = np.random.default_rng(5)
    for k in range(15):
        position = np.array([rng.uniform(0.0, 2.0), rng.uniform(0.0, 2.0), rng.uniform(0.8, 1.5)])
        q = quaternion_from_euler(
            np.radians([rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(-180, 180)])
        )
        frame = camera.render(0.1 * k, position, q)
        fix = pipeline.process(frame, q)
        assert fix is not None, pipeline.last_reject
        assert np.linalg.norm(fix.position_m - position) < 0.01
        assert fix.attitude_wxyz is not None
        assert np.degrees(quaternion_angle_between(fix.attitude_wxyz, q)) < 2.0
        assert (fix.t_s, fix.frame_seq, fix.marker_ids) == (frame.t_s, frame.seq, (0,))


def test_that_the_round_trip_recovers_the_truth_with_an_onboard_camera_over_a_marker_map() -> None:
    grid = [
        {
            "id": i,
            "size_m": 0.15,
            "position_m": [0.5 * (i % 3), 0.5 * (i // 3), 0.0],
            "quaternion_wxyz": [1, 0, 0, 0],
        }
        for i in range(6)
    ]
    config = load_config(
        overrides=[
            "vision.geometry=onboard",
            f"vision.onboard.markers={grid}",
            "vision.onboard.camera_position_m=[0.03, -0.02, -0.06]",
            "camera.synthetic.noise_sigma=1",
        ]
    )
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    rng = np.random.default_rng(8)
    seen_many = 0
    for _ in range(15):
        position = np.array([rng.uniform(0.3, 0.7), rng.uniform(0.1, 0.4), rng.uniform(0.8, 1.6)])
        q = quaternion_from_euler(np.radians([rng.uniform(-8, 8), rng.uniform(-8, 8), rng.uniform(-30, 30)]))
        fix = pipeline.process(camera.render(0.0, position, q), q)
        assert fix is not None, pipeline.last_reject
        seen_many += len(fix.marker_ids) > 1
        assert np.linalg.norm(fix.position_m - position) < 0.01
        assert fix.attitude_wxyz is not None
        assert np.degrees(quaternion_angle_between(fix.attitude_wxyz, q)) < 1.0
    assert seen_many > 10  # the multi-marker (board) path was exercised


def test_that_markers_on_two_planes_use_the_general_solver_and_still_round_trip() -> None:
    markers = [
        {"id": 0, "size_m": 0.15, "position_m": [0.0, 0.0, 0.0], "quaternion_wxyz": [1, 0, 0, 0]},
        # A marker on a 30 deg ramp: not coplanar with the first.
        {
            "id": 1,
            "size_m": 0.15,
            "position_m": [0.4, 0.0, 0.05],
            "quaternion_wxyz": [0.9659258, 0, -0.258819, 0],
        },
    ]
    config = load_config(overrides=["vision.geometry=onboard", f"vision.onboard.markers={markers}"])
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    position = np.array([0.2, 0.0, 1.2])
    q = quaternion_from_euler(np.radians([2.0, -3.0, 10.0]))
    fix = pipeline.process(camera.render(0.0, position, q), q)
    assert fix is not None, pipeline.last_reject
    assert set(fix.marker_ids) == {0, 1}
    assert np.linalg.norm(fix.position_m - position) < 0.01


def test_that_the_covariance_grows_with_distance_and_does_not_understate_the_error() -> None:
    config = external_config(noise=2.0, blur=0.8)
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    rng = np.random.default_rng(11)
    sigma_z = {}
    for r in (1.0, 3.0):
        nees = []
        sz = []
        for _ in range(15):
            position, q = pose_at_range(rng, r)
            fix = pipeline.process(camera.render(0.0, position, q), q)
            assert fix is not None
            e = fix.position_m - position
            nees.append(float(e @ np.linalg.solve(fix.covariance_m2, e)))
            sz.append(np.sqrt(fix.covariance_m2[2, 2]))
            assert np.allclose(fix.covariance_m2, fix.covariance_m2.T)
            assert np.all(np.linalg.eigvalsh(fix.covariance_m2) > 0.0)
        sigma_z[r] = float(np.mean(sz))
        assert np.mean(nees) < 3.0  # a consistent covariance gives 3; a conservative one less
    # Range variance grows like d^4 (sigma like d^2): 1 m -> 3 m is ~9x.
    assert sigma_z[3.0] > 5.0 * sigma_z[1.0]


def test_that_the_covariance_grows_with_the_reprojection_error() -> None:
    config = external_config()
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    position, q = pose_at_range(np.random.default_rng(2), 1.5)
    pipeline.process(camera.render(0.0, position, q), q)
    est = pipeline.last_estimate
    assert est is not None
    corners_c = est.T_CO.apply(pipeline.geometry.markers[0].corners_object_m())
    K = pipeline.calibration.camera_matrix
    clean = corners_c[:, :2] / corners_c[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    noisy = clean + np.random.default_rng(0).normal(0.0, 1.5, (4, 2))
    predicted = pipeline.geometry.object_in_camera(np.zeros(3), q).R
    a = pipeline.solver.solve([MarkerObservation(0, clean)], predicted)
    b = pipeline.solver.solve([MarkerObservation(0, noisy)], predicted)
    assert a is not None and b is not None
    assert b.reprojection_rms_px > a.reprojection_rms_px
    assert np.trace(b.covariance[3:, 3:]) > 4.0 * np.trace(a.covariance[3:, 3:])


@pytest.mark.parametrize("refinement", ["subpix", "contour", "none"])
def test_that_the_other_refinements_still_give_a_fix(refinement: str) -> None:
    e = _errors_mm((f"vision.refinement={refinement}",), 1.0, n=3, seed=1)
    assert e.max() < 50.0


def test_that_a_distorted_camera_still_round_trips_through_undistortion() -> None:
    # Strong barrel distortion (a wide-angle lens): the marker is rendered through it, found, undistorted.
    e = _errors_mm(("camera.intrinsics.distortion=[-0.25, 0.08, 0.001, -0.0005, 0.0]",), 1.5, n=8, seed=9)
    assert e.max() < 2.0
