"""Calibration files (OpenCV YAML) and ChArUco calibration on synthetic board images."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.config import load_config
from companion.errors import VisionError
from companion.frames import rotation_matrix_from_euler
from companion.sim.camera import PlaneRenderer, RenderSettings, charuco_plane
from companion.vision.calibration import (
    CameraCalibration,
    CharucoBoardSpec,
    calibrate_charuco,
    calibration_from_config,
    read_calibration,
    write_calibration,
)
from companion.vision.geometry import Pose
from companion.vision.pipeline import VisionPipeline

ROOT = Path(__file__).resolve().parents[1]
TRUE = CameraCalibration.pinhole(612.0, 608.0, 323.0, 236.5, (640, 480), (-0.12, 0.05, 0.0005, -0.0003, 0.0))
BOARD = CharucoBoardSpec(7, 5, 0.04, 0.03, "DICT_5X5_100")


def board_views(n: int, seed: int = 0) -> list[tuple[str, np.ndarray]]:
    """Return n synthetic views of BOARD through the TRUE camera, tilted up to 35 deg, 0.45-0.75 m away."""
    rng = np.random.default_rng(seed)
    plane = charuco_plane(BOARD.board(), BOARD.size_m)
    renderer = PlaneRenderer(TRUE, RenderSettings(noise_sigma=1.0, blur_sigma_px=0.5, seed=seed))
    views = []
    for k in range(n):
        R = rotation_matrix_from_euler(np.radians(rng.uniform(-35, 35, 3) * [1.0, 1.0, 0.5]))
        centre = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), rng.uniform(0.45, 0.75)])
        t = centre - R @ np.array([BOARD.size_m[0] / 2, BOARD.size_m[1] / 2, 0.0])
        views.append((f"view{k:02d}.png", renderer.render([plane], Pose(R, t))))
    return views


def test_that_a_calibration_file_round_trips(tmp_path: Path) -> None:
    calib = CameraCalibration(TRUE.camera_matrix, TRUE.distortion, 640, 480, rms_px=0.21)
    write_calibration(tmp_path / "c.yaml", calib)
    text = (tmp_path / "c.yaml").read_text()
    assert "camera_matrix: !!opencv-matrix" in text and "distortion_coefficients" in text
    back = read_calibration(tmp_path / "c.yaml")
    assert np.array_equal(back.camera_matrix, calib.camera_matrix)
    assert np.array_equal(back.distortion, calib.distortion)
    assert (back.image_width_px, back.image_height_px, back.rms_px) == (640, 480, 0.21)


def test_that_a_file_written_by_opencv_itself_is_read(tmp_path: Path) -> None:
    path = tmp_path / "opencv.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.zeros((5, 1)))
    fs.release()
    calib = read_calibration(path)
    assert calib.camera_matrix[0, 0] == 500.0 and calib.rms_px is None and not calib.has_distortion


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n", "missing camera_matrix"),
        (
            "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n"
            "   rows: 3\n   cols: 3\n   dt: d\n   data: [0., 0., 1., 0., 1., 1., 0., 0., 1.]\n",
            "fx, fy > 0",
        ),
        ("%YAML:1.0\n---\ncamera_matrix: [1, 2\n", "not an OpenCV calibration file"),
    ],
)
def test_that_bad_calibration_files_are_refused_with_the_reason(
    tmp_path: Path, text: str, message: str
) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(VisionError, match=message):
        read_calibration(path)


def test_that_a_missing_file_or_a_size_mismatch_is_refused(tmp_path: Path) -> None:
    with pytest.raises(VisionError, match="no such calibration file"):
        read_calibration(tmp_path / "nope.yaml")
    write_calibration(tmp_path / "c.yaml", CameraCalibration.pinhole(600, 600, 640, 360, (1280, 720)))
    config = load_config(overrides=[f"camera.calibration_file={tmp_path / 'c.yaml'}"])
    with pytest.raises(VisionError, match="calibrated for 1280x720"):
        calibration_from_config(config.camera)


def test_that_charuco_calibration_on_synthetic_views_recovers_the_focal_length_within_1_percent() -> None:
    result = calibrate_charuco(board_views(14), BOARD)
    K = result.calibration.camera_matrix
    print(f"fx {K[0, 0]:.2f} (true 612) fy {K[1, 1]:.2f} (608), RMS {result.rms_px:.3f} px")
    assert abs(K[0, 0] / 612.0 - 1.0) < 0.01
    assert abs(K[1, 1] / 608.0 - 1.0) < 0.01
    assert abs(K[0, 2] - 323.0) < 3.0 and abs(K[1, 2] - 236.5) < 3.0
    assert result.rms_px < 0.3
    assert result.views_used == 14 and result.views_rejected == ()


def test_that_views_without_a_board_are_named_and_too_few_views_refused() -> None:
    views = [*board_views(2), ("blank.png", np.full((480, 640), 120, np.uint8))]
    with pytest.raises(VisionError, match=r"a usable board was found in 2 image\(s\)"):
        calibrate_charuco(views, BOARD)


def test_that_the_calibrate_command_writes_a_file_the_pipeline_uses(tmp_path: Path) -> None:
    for name, image in board_views(10, seed=3):
        cv2.imwrite(str(tmp_path / name), image)
    out = tmp_path / "camera.yaml"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "calibrate",
            "--images",
            str(tmp_path / "view*.png"),
            "--board",
            "7x5",
            "--square-m",
            "0.04",
            "--marker-m",
            "0.03",
            "--dictionary",
            "DICT_5X5_100",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "reprojection RMS" in proc.stdout
    calib = read_calibration(out)
    assert abs(calib.camera_matrix[0, 0] / 612.0 - 1.0) < 0.01
    pipeline = VisionPipeline.from_config(load_config(overrides=[f"camera.calibration_file={out}"]))
    assert pipeline.calibration.rms_px is not None


def test_that_the_calibrate_command_refuses_a_wrong_board_without_a_traceback(tmp_path: Path) -> None:
    for name, image in board_views(3, seed=4):
        cv2.imwrite(str(tmp_path / name), image)
    proc = subprocess.run(
        [
            *(
                sys.executable,
                "-m",
                "companion.cli",
                "calibrate",
                "--images",
                str(tmp_path),
                "--board",
                "5x7",
            ),
            *("--dictionary", "DICT_4X4_50", "--out", str(tmp_path / "c.yaml")),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr and "usable board" in proc.stderr
