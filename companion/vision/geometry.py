"""Rigid transforms between the camera, the markers, the vehicle body and the world.

Frames (monograms as in RotorPy: ``T_WC`` is the pose of frame C in frame W, ``x_W = R @ x_C + t``):

* ``W`` world, ENU (x east, y north, z up) and ``B`` body, FLU (x forward, y left, z up), origin at the
  vehicle's centre of mass: the core's frames (:mod:`companion.frames`).
* ``C`` camera, OpenCV's optical frame: x right in the image, y down in the image, z forward along the
  optical axis; the pixel ``(u, v) = (fx x/z + cx, fy y/z + cy)``, integer pixel coordinates at pixel centres.
* ``M`` a marker: origin at the centre of its black square, x to the right and y to the top of the marker
  as printed, z out of the printed face (towards a camera that sees it). Its corners, in ``cv2.aruco`` and
  ``SOLVEPNP_IPPE_SQUARE`` order (clockwise from top-left as printed), are ``(-s/2, s/2)``, ``(s/2, s/2)``,
  ``(s/2, -s/2)``, ``(-s/2, -s/2)`` for a side ``s``.
* ``O`` the object frame that a pose fit returns ``T_CO`` for: the body for an external camera (the markers
  ride on the vehicle), the world for an onboard camera (the markers are a map on the ground or walls).

Two geometries:

* :class:`ExternalCamera` (the paper's): a camera fixed in the world (``T_WC``) watches marker(s) fixed on
  the vehicle (``T_BM``: the marker-to-centre-of-mass offset and orientation in body).
* :class:`OnboardCamera`: a camera on the vehicle (``T_BC``) looks at a marker map in the world (``T_WM``).

Quaternions are wxyz and all rotation/quaternion conversions go through :mod:`companion.frames`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt

from companion.frames import (
    euler_from_rotation_matrix,
    quaternion_from_euler,
    quaternion_normalise,
    rotation_matrix_from_quaternion,
)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Pose:
    """A rigid transform ``x_parent = R @ x_child + t_m``: the pose of a child frame in a parent frame."""

    R: FloatArray
    t_m: FloatArray

    @classmethod
    def identity(cls) -> Pose:
        """Return the identity transform."""
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_position_quaternion(cls, position_m: npt.ArrayLike, q_wxyz: npt.ArrayLike) -> Pose:
        """Return the pose of a frame at ``position_m`` (parent axes) with rotation ``q_wxyz`` to parent."""
        return cls(
            rotation_matrix_from_quaternion(np.asarray(q_wxyz, dtype=np.float64)),
            np.array(position_m, dtype=np.float64).reshape(3),
        )

    def compose(self, other: Pose) -> Pose:
        """Return ``self ∘ other``: with self = T_AB and other = T_BC, the pose T_AC."""
        return Pose(self.R @ other.R, self.R @ other.t_m + self.t_m)

    def inverse(self) -> Pose:
        """Return the inverse transform (T_BA from T_AB)."""
        Rt = self.R.T
        return Pose(Rt, -(Rt @ self.t_m))

    def apply(self, points_m: npt.ArrayLike) -> FloatArray:
        """Return child-frame points (shape (..., 3), m) expressed in the parent frame."""
        p = np.asarray(points_m, dtype=np.float64)
        return np.asarray(p @ self.R.T + self.t_m)

    def quaternion_wxyz(self) -> FloatArray:
        """Return the rotation as a unit wxyz quaternion (w >= 0), through the Z-Y-X Euler angles.

        companion.frames has no matrix-to-quaternion map; the Euler route loses roll/yaw at pitch = +-90 deg
        exactly (not a multirotor attitude).
        """
        return quaternion_normalise(quaternion_from_euler(euler_from_rotation_matrix(self.R)))


def marker_corners_m(size_m: float) -> FloatArray:
    """Return the 4 corners of a square marker in its own frame M, shape (4, 3), IPPE_SQUARE order."""
    h = 0.5 * size_m
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class MarkerSpec:
    """One square marker: its dictionary id, black-square side and pose in the object frame (T_OM)."""

    marker_id: int
    size_m: float
    T_OM: Pose

    def corners_object_m(self) -> FloatArray:
        """Return the marker's corners in the object frame, shape (4, 3), m, IPPE_SQUARE order."""
        return self.T_OM.apply(marker_corners_m(self.size_m))


class CameraGeometry(Protocol):
    """Where the camera and the markers are, and how a marker pose becomes a vehicle pose."""

    @property
    def object_frame(self) -> Literal["body", "world"]:
        """Return "body" when the markers ride on the vehicle, "world" when they are a map."""
        ...

    @property
    def markers(self) -> tuple[MarkerSpec, ...]:
        """Return the markers, with their poses in the object frame."""
        ...

    def object_in_camera(self, position_m: npt.ArrayLike, q_wxyz: npt.ArrayLike) -> Pose:
        """Return T_CO for a vehicle at ``position_m`` (ENU, m) with attitude ``q_wxyz`` (FLU in ENU)."""
        ...

    def vehicle_in_world(self, T_CO: Pose) -> Pose:
        """Return T_WB (centre of mass and attitude of the body in the world) from a fitted T_CO."""
        ...


@dataclass(frozen=True)
class ExternalCamera:
    """A camera fixed in the world (T_WC) watching markers fixed on the vehicle (T_BM), as in the paper."""

    T_WC: Pose
    markers: tuple[MarkerSpec, ...]
    object_frame: Literal["body", "world"] = "body"

    def object_in_camera(self, position_m: npt.ArrayLike, q_wxyz: npt.ArrayLike) -> Pose:
        """Return T_CB = T_WC^-1 ∘ T_WB for the given vehicle pose."""
        return self.T_WC.inverse().compose(Pose.from_position_quaternion(position_m, q_wxyz))

    def vehicle_in_world(self, T_CO: Pose) -> Pose:
        """Return T_WB = T_WC ∘ T_CB."""
        return self.T_WC.compose(T_CO)


@dataclass(frozen=True)
class OnboardCamera:
    """A camera on the vehicle (T_BC) looking at a marker map in the world (T_WM)."""

    T_BC: Pose
    markers: tuple[MarkerSpec, ...]
    object_frame: Literal["body", "world"] = "world"

    def object_in_camera(self, position_m: npt.ArrayLike, q_wxyz: npt.ArrayLike) -> Pose:
        """Return T_CW = (T_WB ∘ T_BC)^-1 for the given vehicle pose."""
        return Pose.from_position_quaternion(position_m, q_wxyz).compose(self.T_BC).inverse()

    def vehicle_in_world(self, T_CO: Pose) -> Pose:
        """Return T_WB = T_CW^-1 ∘ T_BC^-1."""
        return T_CO.inverse().compose(self.T_BC.inverse())
