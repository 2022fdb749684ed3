"""Camera calibration: OpenCV's YAML file format, and ChArUco calibration from board images.

The file is what OpenCV's own calibration sample writes (read and written through ``cv2.FileStorage``)::

    image_width: 640
    image_height: 480
    camera_matrix: !!opencv-matrix {rows: 3, cols: 3, dt: d, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_coefficients: !!opencv-matrix {rows: 1, cols: 5, dt: d, data: [k1, k2, p1, p2, k3]}
    avg_reprojection_error: 0.12      # optional, px

ChArUco calibration uses the 4.7+ API (``CharucoDetector.detectBoard`` -> ``CharucoBoard.matchImagePoints``
-> ``cv2.calibrateCamera``); ``cv2.aruco.calibrateCameraCharuco`` no longer exists.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from companion.config import CameraConfig
from companion.errors import VisionError

FloatArray = npt.NDArray[np.float64]
UInt8Array = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class CameraCalibration:
    """Pinhole intrinsics with OpenCV's distortion model, for images of one size."""

    #: 3x3 [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], px.
    camera_matrix: FloatArray
    #: OpenCV's (k1, k2, p1, p2[, k3[, k4, k5, k6]]), shape (n,).
    distortion: FloatArray
    image_width_px: int
    image_height_px: int
    #: RMS reprojection error of the calibration that produced this, px (None when unknown).
    rms_px: float | None = None

    @property
    def has_distortion(self) -> bool:
        """Return True when any distortion coefficient is non-zero."""
        return bool(np.any(self.distortion != 0.0))

    @property
    def image_size(self) -> tuple[int, int]:
        """Return (width, height) in pixels, OpenCV's order."""
        return (self.image_width_px, self.image_height_px)

    @classmethod
    def pinhole(
        cls,
        fx_px: float,
        fy_px: float,
        cx_px: float,
        cy_px: float,
        image_size: tuple[int, int],
        distortion: npt.ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
    ) -> CameraCalibration:
        """Return a calibration from focal lengths and principal point, px."""
        K = np.array([[fx_px, 0.0, cx_px], [0.0, fy_px, cy_px], [0.0, 0.0, 1.0]])
        return cls(
            K, np.asarray(distortion, dtype=np.float64).ravel(), int(image_size[0]), int(image_size[1])
        )


def calibration_from_config(camera: CameraConfig) -> CameraCalibration:
    """Return the calibration file's intrinsics, or the config's ``camera.intrinsics`` when there is none."""
    if camera.calibration_file is not None:
        calib = read_calibration(Path(camera.calibration_file))
        if calib.image_size != (camera.width_px, camera.height_px):
            raise VisionError(
                f"{camera.calibration_file}: calibrated for {calib.image_width_px}x{calib.image_height_px}, "
                f"but camera.width_px x height_px is {camera.width_px}x{camera.height_px}"
            )
        return calib
    i = camera.intrinsics
    return CameraCalibration.pinhole(
        i.fx_px, i.fy_px, i.cx_px, i.cy_px, (camera.width_px, camera.height_px), i.distortion
    )


_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-7)


def undistort_points(points_px: npt.ArrayLike, calibration: CameraCalibration) -> FloatArray:
    """Return (N, 2) observed (distorted) pixel coordinates as ideal pinhole pixel coordinates."""
    pts = np.ascontiguousarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
    K = calibration.camera_matrix
    iterative = getattr(cv2, "undistortPointsIter", None)  # OpenCV 4.x; 5.x folds it into undistortPoints
    if iterative is not None:
        out = iterative(pts, K, calibration.distortion, None, K, _UNDISTORT_CRITERIA)
    else:
        out = cv2.undistortPoints(pts, K, calibration.distortion, None, None, K, _UNDISTORT_CRITERIA)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


@contextmanager
def _quiet_opencv() -> Iterator[None]:
    """Silence OpenCV's own stderr logging; its errors are re-raised as VisionError by the caller."""
    previous = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(previous)


def read_calibration(path: Path) -> CameraCalibration:
    """Return the calibration in an OpenCV YAML/XML/JSON file; raise VisionError naming what is wrong."""
    if not path.is_file():
        raise VisionError(f"{path}: no such calibration file")
    try:
        with _quiet_opencv():
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:
        raise VisionError(f"{path}: not an OpenCV calibration file ({str(exc).strip()[:120]})") from None
    try:
        if not fs.isOpened():
            raise VisionError(f"{path}: cannot be opened by cv2.FileStorage")
        K = _read_matrix(fs, path, "camera_matrix")
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise VisionError(f"{path}: camera_matrix must be a finite 3x3 with fx, fy > 0, got {K.tolist()}")
        dist = _read_matrix(fs, path, "distortion_coefficients").ravel()
        if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise VisionError(f"{path}: distortion_coefficients must be 4, 5, 8, 12 or 14 finite numbers")
        width = _read_int(fs, path, "image_width")
        height = _read_int(fs, path, "image_height")
        rms_node = fs.getNode("avg_reprojection_error")
        rms = None if rms_node.empty() else float(rms_node.real())
    finally:
        fs.release()
    return CameraCalibration(np.asarray(K, dtype=np.float64), dist.astype(np.float64), width, height, rms)


def _read_matrix(fs: Any, path: Path, key: str) -> FloatArray:
    node = fs.getNode(key)
    if node.empty():
        raise VisionError(f"{path}: missing {key}")
    m = node.mat()
    if m is None:
        raise VisionError(f"{path}: {key} is not an !!opencv-matrix")
    return np.asarray(m, dtype=np.float64)


def _read_int(fs: Any, path: Path, key: str) -> int:
    node = fs.getNode(key)
    if node.empty():
        raise VisionError(f"{path}: missing {key}")
    value = node.real()
    if not (value >= 1 and float(value).is_integer()):
        raise VisionError(f"{path}: {key} must be a positive integer, got {value}")
    return int(value)


def write_calibration(path: Path, calibration: CameraCalibration) -> None:
    """Write the calibration in OpenCV's YAML format (readable by cv2.FileStorage and this module)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("image_width", calibration.image_width_px)
        fs.write("image_height", calibration.image_height_px)
        fs.write("camera_matrix", calibration.camera_matrix)
        fs.write("distortion_coefficients", calibration.distortion.reshape(1, -1))
        if calibration.rms_px is not None:
            fs.write("avg_reprojection_error", float(calibration.rms_px))
    finally:
        fs.release()


# --- ChArUco ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CharucoBoardSpec:
    """A ChArUco board: squares across and down, square and marker sides (m), dictionary name."""

    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float
    dictionary: str = "DICT_5X5_100"
    #: Boards from OpenCV < 4.6 (and calib.io) with an even number of rows use the legacy layout.
    legacy: bool = False

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise VisionError(f"board must be at least 2x2 squares, got {self.squares_x}x{self.squares_y}")
        if not 0.0 < self.marker_m < self.square_m:
            raise VisionError(
                f"marker side must be in (0, square side), got {self.marker_m} >= {self.square_m}"
            )

    def board(self) -> Any:
        """Return the cv2.aruco.CharucoBoard (its frame: origin at the top-left corner, x right, y down)."""
        from companion.vision.markers import aruco_dictionary

        board = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, aruco_dictionary(self.dictionary)
        )
        board.setLegacyPattern(self.legacy)
        return board

    @property
    def size_m(self) -> tuple[float, float]:
        """Return the board's (width, height) in m."""
        return (self.squares_x * self.square_m, self.squares_y * self.square_m)


@dataclass(frozen=True)
class CalibrationResult:
    """What a ChArUco calibration produced, and from how many views."""

    calibration: CameraCalibration
    rms_px: float
    views_used: int
    #: Names of the images in which no usable board was found.
    views_rejected: tuple[str, ...]
    #: ChArUco corners used in total.
    corners_used: int


def calibrate_charuco(
    images: Iterable[tuple[str, UInt8Array]], board_spec: CharucoBoardSpec, *, min_corners: int = 6
) -> CalibrationResult:
    """Return the intrinsics fitted to ChArUco board views (name, image) with the RMS reprojection error, px.

    Views with fewer than ``min_corners`` corners, or with collinear corners, are skipped and named in the
    result; fewer than 3 usable views raise VisionError.
    """
    board = board_spec.board()
    detector = cv2.aruco.CharucoDetector(board)
    object_points: list[npt.NDArray[np.float32]] = []
    image_points: list[npt.NDArray[np.float32]] = []
    rejected: list[str] = []
    size: tuple[int, int] | None = None
    first_name = ""
    for name, image in images:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        this_size = (int(gray.shape[1]), int(gray.shape[0]))
        if size is None:
            size, first_name = this_size, name
        elif this_size != size:
            raise VisionError(
                f"{name}: image is {this_size[0]}x{this_size[1]}, but {first_name} is {size[0]}x{size[1]}"
            )
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < min_corners or board.checkCharucoCornersCollinear(ids):
            rejected.append(name)
            continue
        obj, img = board.matchImagePoints(corners, ids)
        object_points.append(np.asarray(obj, dtype=np.float32).reshape(-1, 1, 3))
        image_points.append(np.asarray(img, dtype=np.float32).reshape(-1, 1, 2))
    if size is None:
        raise VisionError("no images to calibrate from")
    if len(object_points) < 3:
        raise VisionError(
            f"a usable board was found in {len(object_points)} image(s) (need >= 3 with >= {min_corners} "
            f"corners); check --board (squares {board_spec.squares_x}x{board_spec.squares_y}, "
            f"{board_spec.dictionary}, legacy={board_spec.legacy})"
        )
    rms, K, dist, _, _ = cv2.calibrateCamera(object_points, image_points, size, None, None)
    if not math.isfinite(rms):
        raise VisionError("calibration did not converge")
    calibration = CameraCalibration(
        np.asarray(K, dtype=np.float64),
        np.asarray(dist, dtype=np.float64).ravel(),
        size[0],
        size[1],
        float(rms),
    )
    return CalibrationResult(
        calibration=calibration,
        rms_px=float(rms),
        views_used=len(object_points),
        views_rejected=tuple(rejected),
        corners_used=int(sum(len(p) for p in object_points)),
    )
