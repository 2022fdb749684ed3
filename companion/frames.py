"""The one module for frames, Euler angles and quaternions.

Conventions (pinned here, used everywhere):

* The core works in **ENU** world axes (x east, y north, z up) and **FLU** body axes (x forward,
  y left, z up): REP-103, and the z-up frame of the paper.
* PX4 and MAVLink use **NED** world (x north, y east, z down) and **FRD** body (x forward, y right,
  z down). Conversions happen only through the functions below, at the MAVLink boundary.
* Euler angles are intrinsic Z-Y-X: ``R_WB = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, the rotation whose third
  column is the thrust direction of the paper's eq. 1. Arrays of Euler angles are ordered
  ``(roll, pitch, yaw)`` in radians. In ENU/FLU a positive pitch tilts the nose *down* (thrust towards +x);
  in NED/FRD a positive pitch is nose *up*. Roll has the same sense in both (right side down).
  Hence ``roll_frd = roll_flu``, ``pitch_frd = -pitch_flu``, ``yaw_ned = pi/2 - yaw_enu``.
* Quaternions are scalar-first ``(w, x, y, z)`` (MAVLink's order), unit norm, and rotate body vectors into
  the world frame: ``v_W = q ⊗ v_B ⊗ q*``. SciPy and ROS use ``(x, y, z, w)``: convert with
  :func:`wxyz_to_xyzw` / :func:`xyzw_to_wxyz`.

Every function accepts a single item (shape ``(3,)``/``(4,)``) or a stack (shape ``(..., 3)``/``(..., 4)``).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

_SQRT_HALF = math.sqrt(0.5)
#: Rotation taking ENU coordinates to NED coordinates (180 deg about the (1, 1, 0) axis), wxyz.
Q_NED_ENU: FloatArray = np.array([0.0, _SQRT_HALF, _SQRT_HALF, 0.0])
#: Rotation taking FRD coordinates to FLU coordinates (180 deg about x), wxyz.
Q_FLU_FRD: FloatArray = np.array([0.0, 1.0, 0.0, 0.0])


def wrap_angle(angle_rad: npt.ArrayLike) -> FloatArray:
    """Return the angle(s) wrapped into [-pi, pi), in radians."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi)


# --- vectors -----------------------------------------------------------------------------------------


def enu_to_ned(v_enu: npt.ArrayLike) -> FloatArray:
    """Return a world vector (position, velocity, acceleration) expressed in NED axes."""
    v = np.asarray(v_enu, dtype=np.float64)
    out = np.empty_like(v)
    out[..., 0] = v[..., 1]
    out[..., 1] = v[..., 0]
    out[..., 2] = -v[..., 2]
    return out


def ned_to_enu(v_ned: npt.ArrayLike) -> FloatArray:
    """Return a world vector expressed in ENU axes (the map is its own inverse)."""
    return enu_to_ned(v_ned)


def flu_to_frd(v_flu: npt.ArrayLike) -> FloatArray:
    """Return a body vector (e.g. body rates in rad/s) expressed in FRD axes."""
    v = np.asarray(v_flu, dtype=np.float64)
    out = np.array(v, dtype=np.float64, copy=True)
    out[..., 1] = -v[..., 1]
    out[..., 2] = -v[..., 2]
    return out


def frd_to_flu(v_frd: npt.ArrayLike) -> FloatArray:
    """Return a body vector expressed in FLU axes (the map is its own inverse)."""
    return flu_to_frd(v_frd)


# --- Euler angles ------------------------------------------------------------------------------------


def euler_enu_to_ned(euler_flu_enu: npt.ArrayLike) -> FloatArray:
    """Return (roll, pitch, yaw) of FRD in NED, in rad, from (roll, pitch, yaw) of FLU in ENU."""
    e = np.asarray(euler_flu_enu, dtype=np.float64)
    out = np.empty_like(e)
    out[..., 0] = e[..., 0]
    out[..., 1] = -e[..., 1]
    out[..., 2] = wrap_angle(0.5 * np.pi - e[..., 2])
    return out


def euler_ned_to_enu(euler_frd_ned: npt.ArrayLike) -> FloatArray:
    """Return (roll, pitch, yaw) of FLU in ENU, in rad, from (roll, pitch, yaw) of FRD in NED."""
    # The map (r, p, y) -> (r, -p, pi/2 - y) is an involution.
    return euler_enu_to_ned(euler_frd_ned)


def yaw_enu_to_ned(yaw_enu_rad: npt.ArrayLike) -> FloatArray:
    """Return the NED heading (from north, clockwise), in rad, of an ENU yaw (from east, anticlockwise)."""
    return wrap_angle(0.5 * np.pi - np.asarray(yaw_enu_rad, dtype=np.float64))


def rotation_matrix_from_euler(euler_rad: npt.ArrayLike) -> FloatArray:
    """Return R_WB = Rz(yaw) Ry(pitch) Rx(roll), shape (..., 3, 3); its 3rd column is eq. 1's thrust axis."""
    e = np.asarray(euler_rad, dtype=np.float64)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    R = np.empty((*e.shape[:-1], 3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def euler_from_rotation_matrix(R_WB: npt.ArrayLike) -> FloatArray:
    """Return (roll, pitch, yaw) in rad of a rotation matrix, pitch in [-pi/2, pi/2]."""
    R = np.asarray(R_WB, dtype=np.float64)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def thrust_axis_from_euler(euler_rad: npt.ArrayLike) -> FloatArray:
    """Return the body z axis in world coordinates (third column of R_WB, eq. 1), shape (..., 3)."""
    e = np.asarray(euler_rad, dtype=np.float64)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    return np.stack([sy * sr + cy * cr * sp, -cy * sr + sy * cr * sp, cr * cp], axis=-1)


def euler_rate_matrix(euler_rad: npt.ArrayLike) -> FloatArray:
    """Return W with d(roll, pitch, yaw)/dt = W @ body_rates for Z-Y-X angles, shape (..., 3, 3).

    Body rates are not Euler rates; W is singular at pitch = +-pi/2.
    """
    e = np.asarray(euler_rad, dtype=np.float64)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, tp = np.cos(e[..., 1]), np.tan(e[..., 1])
    W = np.zeros((*e.shape[:-1], 3, 3))
    W[..., 0, 0] = 1.0
    W[..., 0, 1] = sr * tp
    W[..., 0, 2] = cr * tp
    W[..., 1, 1] = cr
    W[..., 1, 2] = -sr
    W[..., 2, 1] = sr / cp
    W[..., 2, 2] = cr / cp
    return W


def euler_rates_from_body_rates(euler_rad: npt.ArrayLike, body_rates_rad_s: npt.ArrayLike) -> FloatArray:
    """Return d(roll, pitch, yaw)/dt in rad/s from body rates (p, q, r) in rad/s, same body axes."""
    W = euler_rate_matrix(euler_rad)
    return np.asarray(np.einsum("...ij,...j->...i", W, np.asarray(body_rates_rad_s, dtype=np.float64)))


def body_rates_from_euler_rates(euler_rad: npt.ArrayLike, euler_rates_rad_s: npt.ArrayLike) -> FloatArray:
    """Return body rates (p, q, r) in rad/s from Euler-angle rates in rad/s (inverse of W)."""
    e = np.asarray(euler_rad, dtype=np.float64)
    d = np.asarray(euler_rates_rad_s, dtype=np.float64)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    p = d[..., 0] - sp * d[..., 2]
    q = cr * d[..., 1] + sr * cp * d[..., 2]
    r = -sr * d[..., 1] + cr * cp * d[..., 2]
    return np.stack([p, q, r], axis=-1)


# --- quaternions -------------------------------------------------------------------------------------


def quaternion_multiply(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Return the Hamilton product a ⊗ b of wxyz quaternions."""
    qa = np.asarray(a, dtype=np.float64)
    qb = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = qa[..., 0], qa[..., 1], qa[..., 2], qa[..., 3]
    bw, bx, by, bz = qb[..., 0], qb[..., 1], qb[..., 2], qb[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quaternion_conjugate(q: npt.ArrayLike) -> FloatArray:
    """Return the conjugate (inverse rotation for a unit quaternion), wxyz."""
    out = np.array(q, dtype=np.float64, copy=True)
    out[..., 1:] = -out[..., 1:]
    return out


def quaternion_normalise(q: npt.ArrayLike) -> FloatArray:
    """Return the unit quaternion with w >= 0 representing the same rotation."""
    qq = np.asarray(q, dtype=np.float64)
    qq = qq / np.linalg.norm(qq, axis=-1, keepdims=True)
    sign = np.where(qq[..., :1] < 0.0, -1.0, 1.0)
    return np.asarray(qq * sign)


def quaternion_from_euler(euler_rad: npt.ArrayLike) -> FloatArray:
    """Return the unit wxyz quaternion of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    e = np.asarray(euler_rad, dtype=np.float64)
    cr, sr = np.cos(0.5 * e[..., 0]), np.sin(0.5 * e[..., 0])
    cp, sp = np.cos(0.5 * e[..., 1]), np.sin(0.5 * e[..., 1])
    cy, sy = np.cos(0.5 * e[..., 2]), np.sin(0.5 * e[..., 2])
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def euler_from_quaternion(q: npt.ArrayLike) -> FloatArray:
    """Return (roll, pitch, yaw) in rad of a wxyz quaternion (need not be exactly unit)."""
    if np.shape(q) == (4,):
        w, x, y, z = np.asarray(q, dtype=np.float64).tolist()
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if not n > 0.0:  # zero or NaN: no rotation, NaN angles as the stacked path gives
            return np.full(3, math.nan)
        w, x, y, z = w / n, x / n, y / n, z / n
        return np.array(
            (
                math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
                math.asin(min(max(2.0 * (w * y - z * x), -1.0), 1.0)),
                math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
            )
        )
    qq = np.asarray(q, dtype=np.float64)
    qq = qq / np.linalg.norm(qq, axis=-1, keepdims=True)
    w, x, y, z = qq[..., 0], qq[..., 1], qq[..., 2], qq[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def rotation_matrix_from_quaternion(q: npt.ArrayLike) -> FloatArray:
    """Return the 3x3 rotation matrix of a unit wxyz quaternion, shape (..., 3, 3)."""
    qq = np.asarray(q, dtype=np.float64)
    qq = qq / np.linalg.norm(qq, axis=-1, keepdims=True)
    w, x, y, z = qq[..., 0], qq[..., 1], qq[..., 2], qq[..., 3]
    R = np.empty((*qq.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def quaternion_enu_to_ned(q_enu_flu: npt.ArrayLike) -> FloatArray:
    """Return the attitude of FRD in NED (wxyz) from the attitude of FLU in ENU (wxyz)."""
    q = quaternion_multiply(quaternion_multiply(Q_NED_ENU, q_enu_flu), Q_FLU_FRD)
    return quaternion_normalise(q)


def quaternion_ned_to_enu(q_ned_frd: npt.ArrayLike) -> FloatArray:
    """Return the attitude of FLU in ENU (wxyz) from the attitude of FRD in NED (wxyz)."""
    if np.shape(q_ned_frd) == (4,):
        # conj(Q_NED_ENU) ⊗ q ⊗ conj(Q_FLU_FRD) written out: one telemetry sample at 100 Hz costs
        # ~2 us this way against ~40 us through the stacked products.
        w, x, y, z = np.asarray(q_ned_frd, dtype=np.float64).tolist()
        qw, qx, qy, qz = -(w + z), -(x + y), y - x, z - w
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not n > 0.0:
            return np.full(4, math.nan)
        k = (-1.0 if qw < 0.0 else 1.0) / n
        return np.array((qw * k, qx * k, qy * k, qz * k))
    q_enu_ned = quaternion_conjugate(Q_NED_ENU)
    q_frd_flu = quaternion_conjugate(Q_FLU_FRD)
    q = quaternion_multiply(quaternion_multiply(q_enu_ned, q_ned_frd), q_frd_flu)
    return quaternion_normalise(q)


def quaternion_rotated_by_body_rates(
    q_wxyz: npt.ArrayLike, body_rates_rad_s: npt.ArrayLike, dt_s: float
) -> FloatArray:
    """Return the attitude (wxyz) after turning at constant body rates (rad/s, body axes) for dt_s."""
    w = np.asarray(body_rates_rad_s, dtype=np.float64) * dt_s
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.asarray(q_wxyz, dtype=np.float64).copy()
    turn = np.concatenate([[math.cos(0.5 * angle)], math.sin(0.5 * angle) * w / angle])
    return quaternion_normalise(quaternion_multiply(q_wxyz, turn))  # body rates turn on the right


def quaternion_angle_between(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Return the angle in rad of the relative rotation between two wxyz quaternions, in [0, pi]."""
    rel = quaternion_multiply(quaternion_conjugate(a), b)
    # atan2 keeps full precision near zero, where arccos of the dot product does not.
    return np.asarray(2.0 * np.arctan2(np.linalg.norm(rel[..., 1:], axis=-1), np.abs(rel[..., 0])))


def wxyz_to_xyzw(q: npt.ArrayLike) -> FloatArray:
    """Return the quaternion in scalar-last order (SciPy, ROS)."""
    qq = np.asarray(q, dtype=np.float64)
    return np.concatenate([qq[..., 1:], qq[..., :1]], axis=-1)


def xyzw_to_wxyz(q: npt.ArrayLike) -> FloatArray:
    """Return the quaternion in scalar-first order (MAVLink, this project)."""
    qq = np.asarray(q, dtype=np.float64)
    return np.concatenate([qq[..., 3:], qq[..., :3]], axis=-1)
