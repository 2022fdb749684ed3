"""Square-marker detection (cv2.aruco) and pose (solvePnP), with the IPPE ambiguity resolved.

Detection is ``cv2.aruco.ArucoDetector`` on one dictionary, with thresholds tuned for speed at 640x480
(DESIGN.md section 5) and one of these corner refinements:

* ``edge`` (default): :func:`companion.vision.refine.refine_corners_by_edges` — line fits to the four edges;
  removes the range bias of cv2's corners (which sit 0.3-0.6 px inside the true edge);
* ``subpix``, ``contour``, ``apriltag``: cv2's own ``CORNER_REFINE_*``; ``none``: the raw corners.

Pose: one marker by ``SOLVEPNP_IPPE_SQUARE``, several coplanar markers by ``SOLVEPNP_IPPE`` on all their
corners, non-coplanar ones by ``SOLVEPNP_SQPNP``; each candidate is polished by two Gauss-Newton steps. A
planar target has two IPPE solutions (a reflection about the line of sight; they are hard to tell apart
when the target is small or seen face-on). The choice: every solution whose reprojection RMS is within
``ambiguity_ratio`` x the best + ``ambiguity_slack_px`` stays a candidate, and the one closest in
rotation to the predicted pose wins; without a prediction, the lowest reprojection error wins.

The covariance of the fitted pose is the Gauss-Newton one, ``sigma^2 (J^T J)^-1`` with J the Jacobian of
the reprojected corners by (rvec, tvec), and ``sigma = max(corner_sigma_px, residual sigma)``: it grows
with distance (laterally with d^2, in range with d^4 in variance) and with the reprojection error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from companion.config import DetectorConfig, PoseConfig, VisionConfig
from companion.errors import ConfigError
from companion.vision.calibration import CameraCalibration, undistort_points
from companion.vision.geometry import (
    CameraGeometry,
    ExternalCamera,
    MarkerSpec,
    OnboardCamera,
    Pose,
    marker_corners_m,
)
from companion.vision.refine import refine_corners_by_edges

FloatArray = npt.NDArray[np.float64]
UInt8Array = npt.NDArray[np.uint8]

#: Gauss-Newton steps that polish each closed-form PnP solution.
_GN_STEPS = 2

_CV_REFINEMENT = {
    "edge": cv2.aruco.CORNER_REFINE_NONE,
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}


def aruco_dictionary(name: str) -> Any:
    """Return the predefined cv2.aruco dictionary called ``name`` (e.g. DICT_4X4_50, DICT_APRILTAG_36h11)."""
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise ConfigError(f"vision.dictionary: unknown ArUco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def _marker_specs(markers: Sequence[Any]) -> tuple[MarkerSpec, ...]:
    return tuple(
        MarkerSpec(m.id, m.size_m, Pose.from_position_quaternion(m.position_m, m.quaternion_wxyz))
        for m in markers
    )


def geometry_from_config(vision: VisionConfig) -> CameraGeometry:
    """Return the configured camera geometry (external camera or onboard camera) with its markers."""
    if vision.geometry == "external":
        e = vision.external
        return ExternalCamera(
            Pose.from_position_quaternion(e.camera_position_m, e.camera_quaternion_wxyz),
            _marker_specs(e.markers),
        )
    o = vision.onboard
    return OnboardCamera(
        Pose.from_position_quaternion(o.camera_position_m, o.camera_quaternion_wxyz), _marker_specs(o.markers)
    )


# --- detection -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MarkerObservation:
    """One detected marker of the layout: id and its 4 corners in ideal (undistorted) pixels, shape (4, 2)."""

    marker_id: int
    corners_px: FloatArray


@dataclass(frozen=True)
class Detections:
    """What one image showed: the layout's markers, and ids seen but not used (and why)."""

    observations: tuple[MarkerObservation, ...]
    #: Dictionary markers not in the layout.
    unknown_ids: tuple[int, ...] = ()
    #: Layout markers refused because a corner was within the border margin (possibly cut off).
    at_border_ids: tuple[int, ...] = ()
    #: Markers whose edge refinement failed, kept with the detector's corners.
    refine_fallbacks: int = 0
    #: Layout ids seen more than once in the image (a decoy, a reflection): every copy is refused, since
    #: fitting one marker's corners to two places gives a pose that is neither.
    duplicate_ids: tuple[int, ...] = ()


class MarkerDetector:
    """cv2.aruco detection of a layout's markers with the configured corner refinement."""

    def __init__(
        self,
        dictionary_name: str,
        marker_ids: Sequence[int],
        calibration: CameraCalibration,
        refinement: str = "edge",
        detector: DetectorConfig = DetectorConfig(),  # noqa: B008 - frozen, immutable default
    ) -> None:
        dictionary = aruco_dictionary(dictionary_name)
        n_ids = int(dictionary.bytesList.shape[0])
        for marker_id in marker_ids:
            if marker_id >= n_ids:
                raise ConfigError(
                    f"vision markers: id {marker_id} is not in {dictionary_name} (ids 0..{n_ids - 1})"
                )
        if refinement not in _CV_REFINEMENT:
            raise ConfigError(f"vision.refinement: unknown refinement {refinement!r}")
        params = cv2.aruco.DetectorParameters()
        params.adaptiveThreshWinSizeMin = detector.adaptive_thresh_win_size_min
        params.adaptiveThreshWinSizeMax = detector.adaptive_thresh_win_size_max
        params.adaptiveThreshWinSizeStep = detector.adaptive_thresh_win_size_step
        params.minMarkerPerimeterRate = detector.min_marker_perimeter_rate
        params.perspectiveRemovePixelPerCell = detector.perspective_remove_pixel_per_cell
        params.cornerRefinementMethod = _CV_REFINEMENT[refinement]
        self._detector = cv2.aruco.ArucoDetector(dictionary, params)
        self._ids = frozenset(int(i) for i in marker_ids)
        self._refinement = refinement
        self._cells_per_side = int(dictionary.markerSize) + 2
        self._border_px = detector.border_margin_px
        self._calibration = calibration
        self._distorted = calibration.has_distortion
        self._size = calibration.image_size

    @property
    def cv_detector(self) -> Any:
        """Return the underlying cv2.aruco.ArucoDetector (for benchmarks and diagnostics)."""
        return self._detector

    def _undistort(self, points_px: FloatArray) -> FloatArray:
        """Return (N, 2) distorted pixel coordinates as ideal pinhole pixel coordinates."""
        return undistort_points(points_px, self._calibration)

    def detect(self, gray: UInt8Array) -> Detections:
        """Return the layout's markers found in a grayscale uint8 image of the calibrated size."""
        corners, ids, _ = self._detector.detectMarkers(gray)
        if ids is None or len(ids) == 0:
            return Detections(())
        w, h = self._size
        m = self._border_px
        observations: list[MarkerObservation] = []
        unknown: list[int] = []
        at_border: list[int] = []
        fallbacks = 0
        undistort = self._undistort if self._distorted else None
        seen = [int(i) for i in ids.ravel()]
        duplicates = sorted({i for i in seen if i in self._ids and seen.count(i) > 1})
        for marker_corners, mid in zip(corners, seen, strict=True):
            if mid not in self._ids:
                unknown.append(mid)
                continue
            if mid in duplicates:
                continue
            c = np.asarray(marker_corners, dtype=np.float64).reshape(4, 2)
            if (
                np.any(c[:, 0] < m)
                or np.any(c[:, 1] < m)
                or np.any(c[:, 0] > w - 1 - m)
                or np.any(c[:, 1] > h - 1 - m)
            ):
                at_border.append(mid)
                continue
            refined: FloatArray | None = None
            if self._refinement == "edge":
                refined = refine_corners_by_edges(gray, c, self._cells_per_side, undistort)
                if refined is None:
                    fallbacks += 1
            if refined is None:
                refined = c if undistort is None else undistort(c)
            observations.append(MarkerObservation(mid, refined))
        return Detections(tuple(observations), tuple(unknown), tuple(at_border), fallbacks, tuple(duplicates))


# --- pose ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseEstimate:
    """The chosen pose of the object frame in the camera (T_CO) and how well it fits."""

    T_CO: Pose
    rvec: FloatArray
    tvec_m: FloatArray
    #: RMS over corners of the reprojection error (distance), px.
    reprojection_rms_px: float
    #: The other IPPE solution's rotation R_CO and RMS, px (None when the solver gives one solution).
    alternative_rotation_co: FloatArray | None
    alternative_rms_px: float | None
    #: 6x6 covariance of (rvec [rad], tvec [m]) of T_CO.
    covariance: FloatArray
    marker_ids: tuple[int, ...]
    #: True when the prediction chose a solution that was not the lowest-error one.
    prediction_overrode_error: bool


def rotation_from_rvec(rvec: npt.ArrayLike) -> FloatArray:
    """Return the rotation matrix of an OpenCV rotation vector (Rodrigues), shape (3, 3)."""
    return np.asarray(cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0], dtype=np.float64)


def rotation_angle_rad(Ra: FloatArray, Rb: FloatArray) -> float:
    """Return the angle of the relative rotation Ra^T Rb, rad, in [0, pi]."""
    c = 0.5 * (float(np.trace(Ra.T @ Rb)) - 1.0)
    return math.acos(min(1.0, max(-1.0, c)))


class PoseSolver:
    """Fits T_CO to observed marker corners (ideal pixels) and picks between ambiguous solutions."""

    def __init__(
        self,
        markers: Sequence[MarkerSpec],
        camera_matrix: FloatArray,
        settings: PoseConfig = PoseConfig(),  # noqa: B008 - frozen, immutable default
    ) -> None:
        self._markers = {m.marker_id: m for m in markers}
        self._K = np.asarray(camera_matrix, dtype=np.float64)
        self._settings = settings

    def solve(
        self, observations: Sequence[MarkerObservation], predicted_R_CO: FloatArray | None = None
    ) -> PoseEstimate | None:
        """Return the pose of the object frame in the camera, or None when no valid pose fits."""
        if not observations:
            return None
        specs = [self._markers[o.marker_id] for o in observations]
        object_points = np.concatenate([s.corners_object_m() for s in specs])
        image_points = np.concatenate([o.corners_px for o in observations])
        candidates = self._candidates(specs, observations, object_points, image_points)
        candidates = [c for c in candidates if c[1][2] > 0.0]  # in front of the camera
        if not candidates:
            return None
        candidates.sort(key=lambda c: c[2])
        best_rms = candidates[0][2]
        chosen = candidates[0]
        if predicted_R_CO is not None and len(candidates) > 1:
            s = self._settings
            admissible = [
                c for c in candidates if c[2] <= s.ambiguity_ratio * best_rms + s.ambiguity_slack_px
            ]
            chosen = min(
                admissible, key=lambda c: rotation_angle_rad(rotation_from_rvec(c[0]), predicted_R_CO)
            )
        rvec, tvec, rms = chosen
        others = [c for c in candidates if c is not chosen]
        covariance = self._covariance(object_points, image_points, rvec, tvec)
        if covariance is None:
            return None
        return PoseEstimate(
            T_CO=Pose(rotation_from_rvec(rvec), tvec.copy()),
            rvec=rvec,
            tvec_m=tvec,
            reprojection_rms_px=rms,
            alternative_rotation_co=rotation_from_rvec(others[0][0]) if others else None,
            alternative_rms_px=others[0][2] if others else None,
            covariance=covariance,
            marker_ids=tuple(o.marker_id for o in observations),
            prediction_overrode_error=chosen is not candidates[0],
        )

    def _candidates(
        self,
        specs: Sequence[MarkerSpec],
        observations: Sequence[MarkerObservation],
        object_points: FloatArray,
        image_points: FloatArray,
    ) -> list[tuple[FloatArray, FloatArray, float]]:
        """Return the (rvec, tvec, rms) solutions of T_CO, each polished by Gauss-Newton."""
        raw: list[tuple[FloatArray, FloatArray]] = []
        if len(specs) == 1:
            spec = specs[0]
            _, rvecs, tvecs, _ = cv2.solvePnPGeneric(
                marker_corners_m(spec.size_m),
                observations[0].corners_px,
                self._K,
                None,
                flags=cv2.SOLVEPNP_IPPE_SQUARE,
            )
            T_MO = spec.T_OM.inverse()
            for r, t in zip(rvecs, tvecs, strict=True):
                T_CM = Pose(rotation_from_rvec(r), np.asarray(t, dtype=np.float64).reshape(3))
                T_CO = T_CM.compose(T_MO)
                raw.append((np.asarray(cv2.Rodrigues(T_CO.R)[0], dtype=np.float64).reshape(3), T_CO.t_m))
        else:
            centred = object_points - object_points.mean(axis=0)
            sv = np.linalg.svd(centred, compute_uv=False)
            planar = sv[2] <= 1e-6 * sv[0]
            flags = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
            _, rvecs, tvecs, _ = cv2.solvePnPGeneric(object_points, image_points, self._K, None, flags=flags)
            raw = [
                (np.asarray(r, dtype=np.float64).reshape(3), np.asarray(t, dtype=np.float64).reshape(3))
                for r, t in zip(rvecs, tvecs, strict=True)
            ]
        out: list[tuple[FloatArray, FloatArray, float]] = []
        for r, t in raw:
            r2, t2 = self._gauss_newton(object_points, image_points, r, t)
            out.append((r2, t2, self._rms(object_points, image_points, r2, t2)))
        return out

    def _gauss_newton(
        self, object_points: FloatArray, image_points: FloatArray, r: FloatArray, t: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Return (rvec, tvec) polished by Gauss-Newton on the reprojection error (the ML pose for iid
        corner noise). IPPE's closed form is close to it; two steps converge (cheaper than
        solvePnPRefineLM, which costs ~0.4 ms here for the same result)."""
        x = np.concatenate([r, t])
        for _ in range(_GN_STEPS):
            projected, jacobian = cv2.projectPoints(object_points, x[:3], x[3:], self._K, None)
            J = np.asarray(jacobian, dtype=np.float64)[:, :6]
            residual = image_points.reshape(-1) - np.asarray(projected, dtype=np.float64).reshape(-1)
            try:
                step = np.linalg.solve(J.T @ J, J.T @ residual)
            except np.linalg.LinAlgError:
                break  # degenerate geometry: keep the closed-form solution
            if not np.all(np.isfinite(step)):
                break
            x = x + step
        return x[:3].copy(), x[3:].copy()

    def _rms(
        self, object_points: FloatArray, image_points: FloatArray, r: FloatArray, t: FloatArray
    ) -> float:
        projected, _ = cv2.projectPoints(object_points, r, t, self._K, None)
        d = projected.reshape(-1, 2) - image_points
        return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))

    def _covariance(
        self, object_points: FloatArray, image_points: FloatArray, r: FloatArray, t: FloatArray
    ) -> FloatArray | None:
        """Return the Gauss-Newton covariance of (rvec, tvec), or None when J^T J is singular."""
        projected, jacobian = cv2.projectPoints(object_points, r, t, self._K, None)
        J = np.asarray(jacobian, dtype=np.float64)[:, :6]
        residual = projected.reshape(-1) - image_points.reshape(-1)
        dof = max(residual.size - 6, 1)
        sigma2 = max(self._settings.corner_sigma_px**2, float(residual @ residual) / dof)
        try:
            # Cholesky fails unless J^T J is positive definite, i.e. the pose is observable.
            L_inv = np.linalg.inv(np.linalg.cholesky(J.T @ J))
        except np.linalg.LinAlgError:
            return None
        covariance = sigma2 * (L_inv.T @ L_inv)
        return covariance if bool(np.all(np.isfinite(covariance))) else None
