"""Frame -> PositionFix: validation, detection, pose, world transform and covariance, never raising.

The daemon builds one :class:`VisionPipeline` from the config and calls :meth:`VisionPipeline.process` in a
thread executor for each frame (cv2 releases the GIL; detection on the event loop would wreck the 100 Hz
loop, DESIGN.md section 5). A frame that gives no measurement returns None and increments the counter of
its :class:`RejectReason`; :attr:`VisionPipeline.counters` is the snapshot for ``status``.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from enum import StrEnum

import cv2
import numpy as np
import numpy.typing as npt

from companion.config import Config, PoseConfig
from companion.messages import PositionFix
from companion.vision.calibration import CameraCalibration, calibration_from_config
from companion.vision.frame import Frame
from companion.vision.geometry import CameraGeometry, Pose
from companion.vision.markers import (
    MarkerDetector,
    PoseEstimate,
    PoseSolver,
    geometry_from_config,
    rotation_from_rvec,
)

FloatArray = npt.NDArray[np.float64]

#: Steps of the central differences that carry the pose covariance into the world position.
_H_RAD = 1e-6
_H_M = 1e-6


class RejectReason(StrEnum):
    """Why a frame gave no position fix."""

    #: None, not an array, not uint8, not (H, W) / (H, W, 1|3|4), or empty.
    BAD_FRAME = "bad_frame"
    #: Not the calibrated image size (a truncated buffer, or the driver changed mode).
    WRONG_SIZE = "wrong_size"
    #: No marker of the dictionary in view.
    NO_MARKER = "no_marker"
    #: Markers in view, none of them in the configured layout.
    UNKNOWN_ID = "unknown_id"
    #: The layout's markers touch the image border (possibly cut off, so their corners are not trusted).
    AT_BORDER = "at_border"
    #: No valid pose (degenerate fit, behind the camera).
    POSE_FAILED = "pose_failed"
    #: OpenCV raised on this frame.
    CV_ERROR = "cv_error"
    #: A new frame with exactly the previous frame's pixels: a frozen camera re-delivering a stale image.
    FROZEN = "frozen"
    #: The layout's marker seen twice (a decoy or a reflection): no position can be trusted.
    DUPLICATE_ID = "duplicate_id"


@dataclass(frozen=True)
class VisionCounters:
    """Counts since start: frames seen, fixes produced, rejects by reason, and refinement/ambiguity events."""

    frames: int
    fixes: int
    bad_frame: int
    wrong_size: int
    no_marker: int
    unknown_id: int
    at_border: int
    pose_failed: int
    cv_error: int
    frozen: int
    duplicate_id: int
    #: Markers whose edge refinement failed and used the detector's corners instead.
    refine_fallbacks: int
    #: Fixes where the prediction chose an IPPE solution other than the lowest-error one.
    prediction_overrides: int


class VisionPipeline:
    """Turns camera frames into world position fixes of the vehicle's centre of mass."""

    def __init__(
        self,
        detector: MarkerDetector,
        solver: PoseSolver,
        geometry: CameraGeometry,
        calibration: CameraCalibration,
        pose: PoseConfig = PoseConfig(),  # noqa: B008 - frozen, immutable default
        *,
        refuse_frozen: bool = True,
    ) -> None:
        self.detector = detector
        self.refuse_frozen = refuse_frozen
        #: The last frame's number and pixels (to recognise a frozen camera).
        self._previous: tuple[int, npt.NDArray[np.uint8]] | None = None
        self.solver = solver
        self.geometry = geometry
        self.calibration = calibration
        self._pose = pose
        self._rejects: Counter[RejectReason] = Counter()
        self._frames = 0
        self._fixes = 0
        self._refine_fallbacks = 0
        self._overrides = 0
        #: Why the last frame gave no fix (None after a fix).
        self.last_reject: RejectReason | None = None
        #: The last pose estimate (for logging and tests).
        self.last_estimate: PoseEstimate | None = None

    @classmethod
    def from_config(cls, config: Config, calibration: CameraCalibration | None = None) -> VisionPipeline:
        """Return the pipeline of a config (calibration file or intrinsics unless one is given)."""
        calib = calibration_from_config(config.camera) if calibration is None else calibration
        geometry = geometry_from_config(config.vision)
        detector = MarkerDetector(
            config.vision.dictionary,
            [m.marker_id for m in geometry.markers],
            calib,
            config.vision.refinement,
            config.vision.detector,
        )
        solver = PoseSolver(geometry.markers, calib.camera_matrix, config.vision.pose)
        return cls(
            detector,
            solver,
            geometry,
            calib,
            config.vision.pose,
            refuse_frozen=config.vision.refuse_frozen_frames,
        )

    @property
    def counters(self) -> VisionCounters:
        """Return a snapshot of the counters."""
        r = self._rejects
        return VisionCounters(
            frames=self._frames,
            fixes=self._fixes,
            bad_frame=r[RejectReason.BAD_FRAME],
            wrong_size=r[RejectReason.WRONG_SIZE],
            no_marker=r[RejectReason.NO_MARKER],
            unknown_id=r[RejectReason.UNKNOWN_ID],
            at_border=r[RejectReason.AT_BORDER],
            pose_failed=r[RejectReason.POSE_FAILED],
            cv_error=r[RejectReason.CV_ERROR],
            frozen=r[RejectReason.FROZEN],
            duplicate_id=r[RejectReason.DUPLICATE_ID],
            refine_fallbacks=self._refine_fallbacks,
            prediction_overrides=self._overrides,
        )

    def _reject(self, reason: RejectReason) -> None:
        self._rejects[reason] += 1
        self.last_reject = reason

    def _gray(self, frame: object) -> npt.NDArray[np.uint8] | None:
        """Return the frame's image as contiguous grayscale uint8, or None (counted) when it is unusable."""
        image = getattr(frame, "image", None)
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.size == 0:
            self._reject(RejectReason.BAD_FRAME)
            return None
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[:, :, 0]
        if image.ndim == 3 and image.shape[2] in (3, 4):
            if image.shape[:2] != (self.calibration.image_height_px, self.calibration.image_width_px):
                self._reject(RejectReason.WRONG_SIZE)
                return None
            code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            return np.asarray(cv2.cvtColor(np.ascontiguousarray(image), code))
        if image.ndim != 2:
            self._reject(RejectReason.BAD_FRAME)
            return None
        if image.shape != (self.calibration.image_height_px, self.calibration.image_width_px):
            self._reject(RejectReason.WRONG_SIZE)
            return None
        return np.ascontiguousarray(image)

    def process(
        self, frame: Frame | None, predicted_attitude_wxyz: npt.ArrayLike | None = None
    ) -> PositionFix | None:
        """Return the world position fix of the vehicle's centre of mass seen in ``frame``, or None (counted).

        ``predicted_attitude_wxyz`` (FLU in ENU, e.g. the EKF's or the autopilot's attitude) resolves the
        IPPE two-fold ambiguity; without it the lowest reprojection error decides.
        """
        self._frames += 1
        self.last_estimate = None
        gray = self._gray(frame)
        if gray is None or frame is None:
            return None
        t_s, seq = getattr(frame, "t_s", None), getattr(frame, "seq", None)
        if (
            not isinstance(t_s, float | int)
            or not math.isfinite(t_s)
            or not isinstance(seq, int | np.integer)
        ):
            self._reject(RejectReason.BAD_FRAME)  # a fix must carry a usable capture time
            return None
        if self.refuse_frozen:
            previous, self._previous = self._previous, (int(seq), gray.copy())
            # The same frame processed again is not frozen; a *new* frame with identical pixels is.
            if previous is not None and previous[0] != int(seq) and np.array_equal(previous[1], gray):
                self._reject(RejectReason.FROZEN)
                return None
        try:
            detections = self.detector.detect(gray)
            self._refine_fallbacks += detections.refine_fallbacks
            if not detections.observations:
                if detections.duplicate_ids:
                    self._reject(RejectReason.DUPLICATE_ID)
                elif detections.at_border_ids:
                    self._reject(RejectReason.AT_BORDER)
                elif detections.unknown_ids:
                    self._reject(RejectReason.UNKNOWN_ID)
                else:
                    self._reject(RejectReason.NO_MARKER)
                return None
            predicted_R_CO = None
            if predicted_attitude_wxyz is not None:
                q = np.asarray(predicted_attitude_wxyz, dtype=np.float64).reshape(4)
                if np.all(np.isfinite(q)) and float(q @ q) > 1e-12:
                    predicted_R_CO = self.geometry.object_in_camera(np.zeros(3), q).R
            estimate = self.solver.solve(detections.observations, predicted_R_CO)
        except cv2.error:
            self._reject(RejectReason.CV_ERROR)
            return None
        if estimate is None:
            self._reject(RejectReason.POSE_FAILED)
            return None
        T_WB = self.geometry.vehicle_in_world(estimate.T_CO)
        covariance = self._world_covariance(estimate)
        if not (np.all(np.isfinite(T_WB.t_m)) and np.all(np.isfinite(covariance))):
            self._reject(RejectReason.POSE_FAILED)
            return None
        self._fixes += 1
        self._overrides += int(estimate.prediction_overrode_error)
        self.last_reject = None
        self.last_estimate = estimate
        return PositionFix(
            t_s=frame.t_s,
            position_m=T_WB.t_m,
            covariance_m2=covariance,
            attitude_wxyz=T_WB.quaternion_wxyz(),
            marker_ids=estimate.marker_ids,
            reprojection_error_px=estimate.reprojection_rms_px,
            frame_seq=frame.seq,
            attitude_sigma_rad=rotation_sigma_rad(estimate),
        )

    def _world_position(self, x: FloatArray) -> FloatArray:
        return self.geometry.vehicle_in_world(Pose(rotation_from_rvec(x[:3]), x[3:])).t_m

    def _world_covariance(self, estimate: PoseEstimate) -> FloatArray:
        """Return the 3x3 covariance (m^2) of the world position: G Sigma G^T, inflated, with a floor."""
        x0 = np.concatenate([estimate.rvec, estimate.tvec_m])
        G = np.empty((3, 6))
        for i in range(6):
            h = _H_RAD if i < 3 else _H_M
            dx = np.zeros(6)
            dx[i] = h
            G[:, i] = (self._world_position(x0 + dx) - self._world_position(x0 - dx)) / (2.0 * h)
        P = G @ estimate.covariance @ G.T
        P = 0.5 * (P + P.T) * self._pose.covariance_inflation**2  # symmetrise: finite differences are not
        return np.asarray(P + np.eye(3) * self._pose.min_sigma_m**2)


def rotation_sigma_rad(estimate: PoseEstimate) -> float:
    """Return the pose's rotation standard deviation about its worst-determined axis, rad (NaN if not finite).

    A marker seen face-on pins its tilt worst (the two IPPE solutions close in): on configs/sitl.yaml's
    images the roll/pitch error is 0.5 deg RMS in the image's centre and 0.06 deg at its edge, and this
    figure follows it (correlation 0.85 over 216 poses), at about 25x the error's size.
    """
    top = float(np.linalg.eigvalsh(estimate.covariance[:3, :3])[-1])
    return math.sqrt(top) if math.isfinite(top) and top >= 0.0 else math.nan


def sigma_m(fix: PositionFix) -> FloatArray:
    """Return the per-axis standard deviations of a fix's covariance, m."""
    return np.sqrt(np.diag(fix.covariance_m2))
