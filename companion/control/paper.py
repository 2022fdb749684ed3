"""The paper's law, eq. 3-9, with the roll sign of eq. 9 corrected and hard limits added.

Per axis ``S = e' + k e`` (eq. 3) with ``S' = -alpha S`` (eq. 4) gives the demand vector A (eq. 7),
``u1 = m |A|`` (eq. 8) and the angles of eq. 9. Solving eq. 6 (``R e3 u1 = -m A``) for roll gives
``sin(phi_ref) = -(Ax sin psi - Ay cos psi) / |A|``: the sign printed in the paper's eq. 9 is the
opposite one, which makes the lateral loop positive feedback.

The law assumes the attitude follows its reference instantly. On the paper's own attitude model (eq. 2 with
T = 0.17 s, d = 0.35) the linearised loop ``T^2 s^4 + 2dT s^3 + s^2 + (alpha+k) s + alpha k`` is unstable for
alpha = k = 4 (Routh: needs alpha + k < 2d/T = 4.1); use :mod:`companion.control.full_order` there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from companion.control.command import AttitudeThrustCommand, Limits, limit_tilt
from companion.dynamics import PlantParams
from companion.planning.reference import ReferenceSample
from companion.state import VehicleState

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PaperGains:
    """Coefficients k and alpha of eq. 3-4 per axis (x, y, z), 1/s. Paper: all 4.0."""

    k: tuple[float, float, float] = (4.0, 4.0, 4.0)
    alpha: tuple[float, float, float] = (4.0, 4.0, 4.0)


def demand_vector(
    state: VehicleState, reference: ReferenceSample, gains: PaperGains, plant: PlantParams
) -> FloatArray:
    """Return A of eq. 7 in m/s^2 (ENU), with the known drag and the estimated disturbance added to the model.

    With no drag and no disturbance this is eq. 7 exactly: ``A = (alpha+k)(v - v_ref) + alpha k (p - p_ref)
    - a_ref - g e_z``; the required specific thrust vector is ``-A``.
    """
    k = np.asarray(gains.k)
    alpha = np.asarray(gains.alpha)
    e = state.position_m - reference.position_m
    e_dot = state.velocity_m_s - reference.velocity_m_s
    A: FloatArray = (alpha + k) * e_dot + alpha * k * e - reference.acceleration_m_s2
    A[2] -= plant.gravity_m_s2
    # The model's other accelerations (-k_d/m v + w) must be cancelled by thrust as well.
    A -= (plant.drag_n_per_m_s / plant.mass_kg) * state.velocity_m_s - state.disturbance_m_s2
    return A


def attitude_from_demand(
    t_s: float, A: FloatArray, yaw_rad: float, mass_kg: float, limits: Limits
) -> AttitudeThrustCommand:
    """Return the command of eq. 8-9 for demand A (m/s^2) and yaw (rad), tilt and thrust limited.

    The tilt limit shrinks the horizontal part of A, keeping its vertical part (height has priority).
    """
    Ax, Ay, Az = float(A[0]), float(A[1]), float(A[2])
    # Thrust must point up: Az < 0. Keep at least 10 % of g of upward demand so the angles stay defined.
    az_min = 0.1 * 9.80665
    if Az > -az_min:
        Az = -az_min
    horizontal = math.hypot(Ax, Ay)
    max_horizontal = -Az * math.tan(limits.max_tilt_rad)
    tilt_limited = horizontal > max_horizontal
    if tilt_limited:
        Ax, Ay = Ax * max_horizontal / horizontal, Ay * max_horizontal / horizontal
    norm = math.sqrt(Ax * Ax + Ay * Ay + Az * Az)  # g_u of eq. 8
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    pitch = math.atan((Ax * c + Ay * s) / Az)  # eq. 9, theta_ref
    roll = math.asin(max(-1.0, min(1.0, -(Ax * s - Ay * c) / norm)))  # eq. 6 solved: sign fixed vs eq. 9
    roll, pitch, limited_again = limit_tilt(roll, pitch, limits.max_tilt_rad)
    u1 = mass_kg * norm  # eq. 8
    thrust = min(max(u1, limits.min_thrust_n), limits.max_thrust_n)
    return AttitudeThrustCommand(
        t_s=t_s,
        roll_rad=roll,
        pitch_rad=pitch,
        yaw_rad=yaw_rad,
        thrust_n=thrust,
        tilt_limited=tilt_limited or limited_again,
        thrust_limited=thrust != u1,
    )


class PaperLaw:
    """Eq. 3-9 with the roll sign fixed; stateless."""

    lookahead_s = 0.0

    def __init__(self, gains: PaperGains, plant: PlantParams, limits: Limits) -> None:
        self.gains = gains
        self.plant = plant
        self.limits = limits

    def command(self, state: VehicleState, reference: ReferenceSample) -> AttitudeThrustCommand:
        """Return the command of eq. 8-9 for the current state and reference."""
        A = demand_vector(state, reference, self.gains, self.plant)
        return attitude_from_demand(state.t_s, A, reference.yaw_rad, self.plant.mass_kg, self.limits)

    def reset(self) -> None:
        """Nothing to forget: the paper law has no memory."""
