"""The full-order law: the paper's structural synthesis carried through the attitude model (eq. 2).

The paper's law (eq. 3-9) asks the attitude to follow its reference instantly. Through the second-order
attitude loop of eq. 2 a horizontal axis is a fourth-order system (position <- acceleration <- tilt <- tilt
reference), so the deviation equation must be of fourth order too. We chain the paper's construction:

    S1 = e' + k1 e,   S2 = S1' + k2 S1,   S3 = S2' + k3 S2,   S3' = -k4 S3            (cf. eq. 3-4)

which is ``e'''' + c3 e''' + c2 e'' + c1 e' + c0 e = 0`` with characteristic polynomial
``(s + k1)(s + k2)(s + k3)(s + k4)``: the gains *are* the closed-loop poles. Each intermediate target
(velocity, acceleration and jerk errors) is clipped, so a large error is flown out at bounded speed and
tilt instead of winding a linear fourth-order loop into the tilt limit (nested saturation).

The height is relative degree two through the thrust (eq. 1): the paper's ``S_z`` law, exact for any tilt
because ``u1 = m c / (cos(roll) cos(pitch))`` with ``c`` the wanted vertical specific thrust.

Horizontally the acceleration is ``a_h = c R2(psi) tau(roll, pitch) - (k_d/m) v_h + w_h`` with
``tau = [tan(pitch), -tan(roll)/cos(pitch)]`` (from eq. 1 with thrust fixing the vertical component). Its
first derivative (the jerk, from the estimated attitude rates) closes the loop at third order; its second
derivative is linear in the Euler accelerations, which eq. 2 gives in terms of the attitude reference: the
model inversion ``eta_ref = eta + 2 d T eta' + T^2 eta''_wanted``.

A pure delay of the attitude loop (PX4: ~50 ms) is handled by predicting the state across it with the plant
model and the commands already sent, and aiming at the reference ``delay`` ahead.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from companion.control.command import AttitudeThrustCommand, Limits, limit_tilt
from companion.dynamics import AttitudeResponse, PlantParams, attitude_transition
from companion.planning.reference import ReferenceSample
from companion.state import VehicleState

FloatArray = npt.NDArray[np.float64]

_TWO_PI = 2.0 * math.pi


def _wrap(a: float) -> float:
    return (a + math.pi) % _TWO_PI - math.pi


@dataclass(frozen=True)
class FullOrderGains:
    """Closed-loop poles (rad/s, as positive numbers) and the clips of the nested saturation."""

    #: k1..k4: the horizontal deviation equation has roots -k1..-k4. At (s + 5)^4 rather than (s + 6)^4 the
    #: camera-noise part of the command (through c1 T^2 / g on the velocity estimate) is 35 % smaller, so
    #: the command stays nearer the attitude the vehicle has, for the same tracking on the EKF (lockstep
    #: paper-fig4: RMS 11.0 mm both; README "Uplink fades").
    horizontal_poles_rad_s: tuple[float, float, float, float] = (5.0, 5.0, 5.0, 5.0)
    #: k, alpha of the vertical S_z law (eq. 3-4): roots -k, -alpha.
    vertical_poles_rad_s: tuple[float, float] = (4.0, 4.0)
    max_velocity_error_m_s: float = 1.0
    #: Deceleration of the braking curve that closes large horizontal errors, m/s^2.
    braking_deceleration_m_s2: float = 1.0
    max_acceleration_error_m_s2: float = 3.0
    max_jerk_error_m_s3: float = 20.0
    max_vertical_velocity_error_m_s: float = 1.0
    max_vertical_acceleration_error_m_s2: float = 3.0


def _clip(x: float, limit: float) -> tuple[float, float]:
    """Return (x clipped to +-limit, gate): the gate is 1 where x was inside, i.e. d(clip)/dx."""
    if x > limit:
        return limit, 0.0
    if x < -limit:
        return -limit, 0.0
    return x, 1.0


def braking_velocity(
    e: float, k: float, brake_m_s2: float, v_max_m_s: float
) -> tuple[float, float, float, float]:
    """Return the wanted closing speed psi(e) (m/s) for position error e (m) and its 1st-3rd derivatives in e.

    Linear ``k e`` near zero, then the braking curve ``sqrt(2 a (|e| - e*/2))`` of constant deceleration a,
    capped at v_max (the shape of PX4's sqrt-linear position law). Value and slope agree at ``e* = a / k^2``.
    psi is odd in e.
    """
    ae = abs(e)
    sign = 1.0 if e >= 0.0 else -1.0
    e_star = brake_m_s2 / (k * k)
    if ae <= e_star:
        phi, d1, d2, d3 = k * ae, k, 0.0, 0.0
    else:
        root = math.sqrt(2.0 * brake_m_s2 * (ae - 0.5 * e_star))
        phi, d1 = root, brake_m_s2 / root
        d2 = -(brake_m_s2**2) / root**3
        d3 = 3.0 * brake_m_s2**3 / root**5
    if phi >= v_max_m_s:
        return sign * v_max_m_s, 0.0, 0.0, 0.0
    return sign * phi, d1, sign * d2, d3


def snap_error_for_axis(e: float, e1: float, e2: float, e3: float, gains: FullOrderGains) -> float:
    """Return the wanted fourth derivative of one axis' position error, m/s^4.

    ``e..e3`` are the error and its first three derivatives. Near the trajectory this is
    ``-(c3 e''' + c2 e'' + c1 e' + c0 e)`` with the polynomial ``prod(s + k_i)``; far from it the wanted
    closing speed follows a braking curve and the wanted acceleration and jerk errors are clipped.
    """
    k1, k2, k3, k4 = gains.horizontal_poles_rad_s
    psi, psi1, psi2, psi3 = braking_velocity(
        e, k1, gains.braking_deceleration_m_s2, gains.max_velocity_error_m_s
    )
    w1 = -psi  # wanted e'
    w1_d = -psi1 * e1
    w1_dd = -(psi2 * e1 * e1 + psi1 * e2)
    w1_ddd = -(psi3 * e1 * e1 * e1 + 3.0 * psi2 * e1 * e2 + psi1 * e3)
    s1, s1_d, s1_dd = e1 - w1, e2 - w1_d, e3 - w1_dd
    w2, g2 = _clip(w1_d - k2 * s1, gains.max_acceleration_error_m_s2)  # wanted e''
    w2_d, w2_dd = g2 * (w1_dd - k2 * s1_d), g2 * (w1_ddd - k2 * s1_dd)
    s2, s2_d = e2 - w2, e3 - w2_d
    w3, g3 = _clip(w2_d - k3 * s2, gains.max_jerk_error_m_s3)  # wanted e'''
    w3_d = g3 * (w2_dd - k3 * s2_d)
    s3 = e3 - w3
    return w3_d - k4 * s3


def fourth_order_snap_error(
    e: FloatArray, e1: FloatArray, e2: FloatArray, e3: FloatArray, gains: FullOrderGains
) -> FloatArray:
    """Return :func:`snap_error_for_axis` for each axis of the error arrays, m/s^4."""
    return np.array(
        [
            snap_error_for_axis(float(a), float(b), float(c), float(d), gains)
            for a, b, c, d in zip(e, e1, e2, e3, strict=True)
        ]
    )


def predict_state(
    x: list[float],
    segments: list[tuple[float, list[float]]],
    model: PlantParams,
    disturbance_m_s2: tuple[float, float, float],
) -> list[float]:
    """Return X after applying each (duration_s, U) segment in turn: eq. 2 exactly, eq. 1 by trapezoids.

    Used to predict across the attitude loop's pure delay; cheap because it stays in Python floats.
    """
    att: AttitudeResponse = model.attitude
    m, g = model.mass_kg, model.gravity_m_s2
    kd = model.drag_n_per_m_s / m
    wx, wy, wz = disturbance_m_s2
    px, py, pz, vx, vy, vz, r, p, y, rd, pd, yd = x

    def thrust_accel(u1: float, r: float, p: float, y: float) -> tuple[float, float, float]:
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
        f = u1 / m
        return (sy * sr + cy * cr * sp) * f, (-cy * sr + sy * cr * sp) * f, cr * cp * f

    for h, u in segments:
        if h <= 0.0:
            continue
        u1 = u[0]
        f0 = thrust_accel(u1, r, p, y)
        refs = (u[1], u[2], y + _wrap(u[3] - y))  # yaw reference taken the short way round
        angles = [r, p, y]
        rates = [rd, pd, yd]
        for i in range(3):
            p11, p12, p21, p22, g1, g2 = attitude_transition(att.time_constant_s[i], att.damping[i], h)
            a0, b0 = angles[i], rates[i]
            angles[i] = p11 * a0 + p12 * b0 + g1 * refs[i]
            rates[i] = p21 * a0 + p22 * b0 + g2 * refs[i]
        r, p, y = angles
        rd, pd, yd = rates
        f1 = thrust_accel(u1, r, p, y)
        # Trapezoid on the thrust acceleration, implicit on the linear drag.
        k = 0.5 * kd * h
        nvx = (vx * (1.0 - k) + h * (0.5 * (f0[0] + f1[0]) + wx)) / (1.0 + k)
        nvy = (vy * (1.0 - k) + h * (0.5 * (f0[1] + f1[1]) + wy)) / (1.0 + k)
        nvz = (vz * (1.0 - k) + h * (0.5 * (f0[2] + f1[2]) - g + wz)) / (1.0 + k)
        px += 0.5 * h * (vx + nvx)
        py += 0.5 * h * (vy + nvy)
        pz += 0.5 * h * (vz + nvz)
        vx, vy, vz = nvx, nvy, nvz
    return [px, py, pz, vx, vy, vz, r, p, y, rd, pd, yd]


class FullOrderLaw:
    """Fourth-order horizontal / second-order vertical tracking law through the attitude model (eq. 2).

    Keeps the commands of the last ``delay`` seconds to predict across the attitude loop's pure delay.
    """

    def __init__(self, gains: FullOrderGains, model: PlantParams, limits: Limits) -> None:
        self.gains = gains
        self.model = model
        self.limits = limits
        self._history: deque[tuple[float, list[float]]] = deque()

    @property
    def lookahead_s(self) -> float:
        """Return the modelled pure delay of the attitude loop, s."""
        return self.model.attitude.delay_s

    def reset(self) -> None:
        """Forget the sent commands (prediction starts from 'attitude holds')."""
        self._history.clear()

    def _segments(self, t0: float, x: list[float]) -> list[tuple[float, list[float]]]:
        """Return the (duration, applied U) pieces from t0 to t0 + delay, from the commands already sent."""
        delay = self.model.attitude.delay_s
        eps = 1e-9
        history = self._history
        while len(history) > 1 and history[1][0] + delay <= t0 + eps:
            history.popleft()  # superseded before t0
        if history and history[0][0] + delay <= t0 + eps:
            u = history[0][1]
        else:  # nothing has reached the vehicle yet: assume it holds its attitude at level thrust
            c = max(math.cos(x[6]) * math.cos(x[7]), 0.2)
            u = [self.model.mass_kg * self.model.gravity_m_s2 / c, x[6], x[7], x[8]]
        t1 = t0 + delay
        segments = []
        t = t0
        for t_i, u_i in history:
            t_on = t_i + delay
            if t0 + eps < t_on < t1 - eps:
                segments.append((t_on - t, u))
                t, u = t_on, u_i
        segments.append((t1 - t, u))
        return segments

    def command(self, state: VehicleState, reference: ReferenceSample) -> AttitudeThrustCommand:
        """Return the attitude/thrust command; ``reference`` is sampled at ``state.t_s + lookahead_s``."""
        model, gains = self.model, self.gains
        now = state.t_s
        wx, wy, wz = (float(a) for a in state.disturbance_m_s2)
        x = [float(a) for a in state.vector()]
        if model.attitude.delay_s > 0.0:
            x = predict_state(x, self._segments(now, x), model, (wx, wy, wz))
        px, py, pz, vx, vy, vz, roll, pitch, yaw, roll_d, pitch_d, yaw_d = x
        T = model.attitude.time_constant_s
        d = model.attitude.damping
        g = model.gravity_m_s2
        kd_m = model.drag_n_per_m_s / model.mass_kg
        rp, rv, ra = reference.position_m, reference.velocity_m_s, reference.acceleration_m_s2
        rj, rs = reference.jerk_m_s3, reference.snap_m_s4

        # --- yaw: invert eq. 2 on the reference so the yaw loop follows it without lag.
        yaw_cmd = _wrap(
            reference.yaw_rad
            + 2.0 * d[2] * T[2] * reference.yaw_rate_rad_s
            + T[2] ** 2 * reference.yaw_accel_rad_s2
        )
        yaw_dd = (_wrap(yaw_cmd - yaw) - 2.0 * d[2] * T[2] * yaw_d) / T[2] ** 2

        # --- height: the paper's S_z law (eq. 3-5) gives the wanted vertical acceleration.
        kz1, kz2 = gains.vertical_poles_rad_s
        ez, ez1 = pz - float(rp[2]), vz - float(rv[2])
        wz1, gz1 = _clip(-kz1 * ez, gains.max_vertical_velocity_error_m_s)
        ez2, gz2 = _clip(-kz1 * gz1 * ez1 - kz2 * (ez1 - wz1), gains.max_vertical_acceleration_error_m_s2)
        gate_z = gz1 * gz2
        # Derivatives of the wanted vertical acceleration, assuming the thrust achieves it (linear region).
        ez3 = gate_z * (-(kz1 + kz2) * ez2 - kz1 * kz2 * ez1)
        ez4 = gate_z * (-(kz1 + kz2) * ez3 - kz1 * kz2 * ez2)
        az = float(ra[2]) + ez2
        az_d = float(rj[2]) + ez3
        az_dd = float(rs[2]) + ez4
        # c: wanted vertical specific thrust (u1/m) cos(roll) cos(pitch); c', c'' its derivatives.
        c = max(g + az + kd_m * vz - wz, 0.1 * g)
        c_d = az_d + kd_m * az
        c_dd = az_dd + kd_m * az_d

        # --- horizontal: the vehicle's acceleration and jerk from attitude and its rates.
        sp, cp = math.sin(pitch), math.cos(pitch)
        sr, cr = math.sin(roll), math.cos(roll)
        tp, secp, tr, secr = sp / cp, 1.0 / cp, sr / cr, 1.0 / cr
        tau0, tau1 = tp, -tr * secp
        # J = d tau / d(roll, pitch) = [[0, j01], [j10, j11]]
        j01 = secp * secp
        j10 = -secr * secr * secp
        j11 = -tr * secp * tp
        tau0_d = j01 * pitch_d
        tau1_d = j10 * roll_d + j11 * pitch_d
        # Second-order terms H of tau'' = J eta'' + H(eta', eta').
        h0 = 2.0 * secp * secp * tp * pitch_d * pitch_d
        d_rr = -2.0 * secr * secr * tr * secp
        d_rp = -secr * secr * secp * tp
        d_pp = -tr * (secp * tp * tp + secp**3)
        h1 = d_rr * roll_d * roll_d + 2.0 * d_rp * roll_d * pitch_d + d_pp * pitch_d * pitch_d
        cy, sy = math.cos(yaw), math.sin(yaw)

        def rot(a: float, b: float) -> tuple[float, float]:  # R2(yaw) @ [a, b]
            return cy * a - sy * b, sy * a + cy * b

        # R2' v = yaw' R2 S v and R2'' v = R2 (yaw'' S - yaw'^2) v, with S v = [-v1, v0].
        def rot_d(a: float, b: float) -> tuple[float, float]:
            return rot(-yaw_d * b, yaw_d * a)

        def rot_dd(a: float, b: float) -> tuple[float, float]:
            return rot(-yaw_dd * b - yaw_d * yaw_d * a, yaw_dd * a - yaw_d * yaw_d * b)

        Rt = rot(tau0, tau1)
        Rdt = rot_d(tau0, tau1)
        Rtd = rot(tau0_d, tau1_d)
        Rddt = rot_dd(tau0, tau1)
        Rdtd = rot_d(tau0_d, tau1_d)
        RH = rot(h0, h1)
        snap_wanted = [0.0, 0.0]
        a_h_d = [0.0, 0.0]
        for i, (p_i, v_i, w_i) in enumerate(((px, vx, wx), (py, vy, wy))):
            a_i = c * Rt[i] - kd_m * v_i + w_i
            a_d_i = c_d * Rt[i] + c * (Rdt[i] + Rtd[i]) - kd_m * a_i
            a_h_d[i] = a_d_i
            snap_wanted[i] = float(rs[i]) + snap_error_for_axis(
                p_i - float(rp[i]), v_i - float(rv[i]), a_i - float(ra[i]), a_d_i - float(rj[i]), gains
            )
        # a_h'' = known + c R2 J eta''; solve for the wanted roll/pitch accelerations.
        b = [
            snap_wanted[i]
            - (
                c_dd * Rt[i]
                + 2.0 * c_d * (Rdt[i] + Rtd[i])
                + c * (Rddt[i] + 2.0 * Rdtd[i] + RH[i])
                - kd_m * a_h_d[i]
            )
            for i in range(2)
        ]
        # R2^T b / c, then J^{-1}
        q0 = (cy * b[0] + sy * b[1]) / c
        q1 = (-sy * b[0] + cy * b[1]) / c
        pitch_dd = q0 / j01
        roll_dd = (q1 - j11 * pitch_dd) / j10

        # Model inversion of eq. 2: the reference that produces eta'' now.
        roll_cmd = roll + 2.0 * d[0] * T[0] * roll_d + T[0] ** 2 * roll_dd
        pitch_cmd = pitch + 2.0 * d[1] * T[1] * pitch_d + T[1] ** 2 * pitch_dd
        roll_cmd, pitch_cmd, tilt_limited = limit_tilt(roll_cmd, pitch_cmd, self.limits.max_tilt_rad)

        u1 = model.mass_kg * c / max(cr * cp, 0.2)
        thrust = min(max(u1, self.limits.min_thrust_n), self.limits.max_thrust_n)
        if model.attitude.delay_s > 0.0:
            self._history.append((now, [thrust, roll_cmd, pitch_cmd, yaw_cmd]))
        return AttitudeThrustCommand(
            t_s=now,
            roll_rad=roll_cmd,
            pitch_rad=pitch_cmd,
            yaw_rad=yaw_cmd,
            thrust_n=thrust,
            tilt_limited=tilt_limited,
            thrust_limited=thrust != u1,
        )
