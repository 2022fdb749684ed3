"""Edge-fit corners against the exact projected corners of the synthetic camera."""

from __future__ import annotations

import cv2
import numpy as np

from companion.frames import quaternion_from_euler
from companion.sim.camera import SyntheticCamera
from companion.vision.calibration import undistort_points
from companion.vision.markers import aruco_dictionary
from companion.vision.refine import bilinear, refine_corners_by_edges
from tests.vision_fixtures import external_config, pose_at_range


def _true_corners(camera: SyntheticCamera, position: np.ndarray, q: np.ndarray) -> np.ndarray:
    T_CO = camera.geometry.object_in_camera(position, q)
    pts = T_CO.apply(camera.geometry.markers[0].corners_object_m())
    K = camera.calibration.camera_matrix
    return pts[:, :2] / pts[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]


def _raw_corners(image: np.ndarray) -> np.ndarray:
    detector = cv2.aruco.ArucoDetector(aruco_dictionary("DICT_4X4_50"))
    corners, ids, _ = detector.detectMarkers(image)
    assert ids is not None and list(ids.ravel()) == [0]
    return np.asarray(corners[0], dtype=np.float64).reshape(4, 2)


def _outward(error: np.ndarray, truth: np.ndarray) -> np.ndarray:
    radial = truth - truth.mean(axis=0)
    return np.asarray(np.sum(error * radial / np.linalg.norm(radial, axis=1, keepdims=True), axis=1))


def test_that_bilinear_sampling_matches_pixel_centres_and_interpolates_linearly() -> None:
    image = np.arange(12, dtype=np.uint8).reshape(3, 4) * 10
    assert bilinear(image, np.array([2.0, 1.0])) == image[1, 2]
    assert np.isclose(bilinear(image, np.array([2.5, 1.0])), 0.5 * (image[1, 2] + image[1, 3]))
    assert np.isclose(bilinear(image, np.array([2.0, 1.25])), 0.75 * image[1, 2] + 0.25 * image[2, 2])


def test_that_edge_fit_corners_are_exact_where_the_raw_ones_sit_inside_the_edge() -> None:
    camera = SyntheticCamera.from_config(external_config())
    rng = np.random.default_rng(4)
    raw_out, edge_err = [], []
    for _ in range(12):
        position, q = pose_at_range(rng, float(rng.uniform(1.0, 2.5)))
        image = camera.render_image(position, q)
        truth = _true_corners(camera, position, q)
        raw = _raw_corners(image)
        refined = refine_corners_by_edges(image, raw, cells_per_side=6)
        assert refined is not None
        raw_out.append(_outward(raw - truth, truth).mean())
        edge_err.append(np.abs(refined - truth).max())
    # DESIGN.md section 5: cv2's corners sit 0.3-0.6 px inside the true edge.
    assert np.mean(raw_out) < -0.2
    assert max(edge_err) < 0.05


def test_that_axis_aligned_edges_have_no_pixel_phase_bias() -> None:
    camera = SyntheticCamera.from_config(external_config())
    level = quaternion_from_euler([0.0, 0.0, 0.0])
    errors = []
    for dx in np.linspace(0.0, 0.006, 7):  # moves the marker across a pixel at 2 m (1 px = 3.3 mm)
        position = np.array([0.1 + dx, 0.05, 5.0 - 2.0 - 0.05])
        image = camera.render_image(position, level)
        refined = refine_corners_by_edges(image, _raw_corners(image), cells_per_side=6)
        assert refined is not None
        errors.append(np.abs(refined - _true_corners(camera, position, level)).max())
    assert max(errors) < 0.02


def test_that_with_lens_distortion_the_corners_come_back_undistorted() -> None:
    config = external_config("camera.intrinsics.distortion=[-0.25, 0.08, 0.001, -0.0005, 0.0]")
    camera = SyntheticCamera.from_config(config)
    position = np.array([0.55, -0.35, 5.0 - 1.6 - 0.05])  # off-centre, where distortion is strong
    q = quaternion_from_euler(np.radians([4.0, -6.0, 25.0]))
    image = camera.render_image(position, q)
    truth = _true_corners(camera, position, q)  # pinhole (ideal) projection
    raw = _raw_corners(image)
    refined = refine_corners_by_edges(
        image, raw, cells_per_side=6, undistort=lambda p: undistort_points(p, camera.calibration)
    )
    assert refined is not None
    assert np.abs(undistort_points(raw, camera.calibration) - truth).max() > 0.2
    assert np.abs(refined - truth).max() < 0.1


def test_that_a_low_contrast_or_tiny_quad_is_refused() -> None:
    flat = np.full((100, 100), 128, dtype=np.uint8)
    quad = np.array([[40.0, 40.0], [60.0, 40.0], [60.0, 60.0], [40.0, 60.0]])
    assert refine_corners_by_edges(flat, quad, 6) is None
    assert refine_corners_by_edges(flat, quad * 0.05 + 50, 6) is None
