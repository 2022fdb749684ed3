"""Frozen dataclasses that cross queues between the daemon's stages (camera -> EKF <- MAVLink).

Units are in the field names; vectors are numpy arrays of shape (3,) in the core's ENU world / FLU body
frame (conversion from PX4's NED/FRD happens in the link before these are built). Times ``t_s`` are
seconds on the daemon's clock (the one injected clock), taken when the data was *valid* (camera capture,
autopilot sample), not when it arrived.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PositionFix:
    """A world position of the vehicle's centre of mass from the camera/marker chain."""

    t_s: float
    position_m: FloatArray
    #: 3x3 measurement covariance, m^2.
    covariance_m2: FloatArray
    #: Attitude of the body in the world from the marker pose, when the geometry gives it (wxyz, ENU/FLU).
    attitude_wxyz: FloatArray | None = None
    marker_ids: tuple[int, ...] = ()
    reprojection_error_px: float = 0.0
    #: Standard deviation of that attitude's worst-seen rotation axis from the pose fit (the Gauss-Newton
    #: covariance of the rotation, not inflated), rad; NaN when the fix has no such figure.
    attitude_sigma_rad: float = math.nan
    #: Frame sequence number of the camera frame this came from.
    frame_seq: int = -1


@dataclass(frozen=True)
class AttitudeSample:
    """The autopilot's attitude estimate and body rates (from ATTITUDE / ATTITUDE_QUATERNION)."""

    t_s: float
    #: (roll, pitch, yaw) of FLU in ENU, Z-Y-X, rad.
    euler_rad: FloatArray
    #: Body rates (p, q, r) about the FLU axes, rad/s. Not Euler-angle rates.
    body_rates_rad_s: FloatArray


@dataclass(frozen=True)
class ImuSample:
    """Specific force (accelerometer) in FLU body axes, m/s^2 (from HIGHRES_IMU)."""

    t_s: float
    specific_force_flu_m_s2: FloatArray = field(default_factory=lambda: np.zeros(3))
