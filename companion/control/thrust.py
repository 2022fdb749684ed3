"""Thrust in newtons <-> PX4's normalised thrust, and an online hover-thrust estimate.

PX4's offboard attitude setpoint takes thrust in [0, 1]. With linear thrust (PX4's SIH, and the usual
``THR_MDL_FAC = 0`` model) ``u1 = (thrust / hover_thrust) m g``, where ``hover_thrust`` is the normalised
thrust that holds the vehicle up (PX4's MPC_THR_HOVER). A wrong value leaves a height offset, so
:class:`HoverThrustEstimator` refines it in flight from the measured vertical acceleration, as PX4's
``mc_hover_thrust_estimator`` does (which does not run in offboard attitude flight). Like PX4's, it must
only be fed in the air: on the ground the legs carry what the thrust does not, and an estimator fed there
learns the commanded thrust as the hover thrust (the shell decides when the vehicle is in the air).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class ThrustMap:
    """Linear map between total thrust u1 (N) and normalised thrust in [min, max]."""

    hover_thrust: float
    mass_kg: float
    gravity_m_s2: float = 9.80665
    min_normalised: float = 0.05
    max_normalised: float = 0.9

    def normalise(self, thrust_n: float) -> float:
        """Return the normalised thrust for u1 in N, clipped to [min_normalised, max_normalised]."""
        n = thrust_n / (self.mass_kg * self.gravity_m_s2) * self.hover_thrust
        return min(max(n, self.min_normalised), self.max_normalised)

    def newtons(self, normalised: float) -> float:
        """Return u1 in N that a normalised thrust produces under this map."""
        return normalised / self.hover_thrust * self.mass_kg * self.gravity_m_s2

    @property
    def min_thrust_n(self) -> float:
        """Return the smallest total thrust the map allows, N."""
        return self.newtons(self.min_normalised)

    @property
    def max_thrust_n(self) -> float:
        """Return the largest total thrust the map allows, N."""
        return self.newtons(self.max_normalised)

    def with_hover_thrust(self, hover_thrust: float) -> ThrustMap:
        """Return the same map with another hover-thrust value."""
        return replace(self, hover_thrust=hover_thrust)


@dataclass(frozen=True)
class HoverThrustEstimate:
    """A hover-thrust estimate and its variance."""

    hover_thrust: float
    variance: float
    innovation_m_s2: float = 0.0
    rejected: bool = False


@dataclass(frozen=True)
class HoverThrustEstimator:
    """One-state Kalman filter on the hover thrust (after PX4's ``ZeroOrderHoverThrustEkf``).

    Measurement: vertical acceleration (up, m/s^2) ``a_z = g (thrust cos(roll) cos(pitch) / h - 1)``.
    """

    process_noise_per_s: float = 0.0036**2  # PX4's HTE_HT_NOISE squared
    accel_noise_m_s2: float = 0.5  # PX4's HTE_ACC_GATE-era default measurement noise
    gate_sigma: float = 3.0
    min_hover_thrust: float = 0.1
    max_hover_thrust: float = 0.9
    gravity_m_s2: float = 9.80665

    def initial(self, hover_thrust: float) -> HoverThrustEstimate:
        """Return the starting estimate (the configured value, with PX4's initial std 0.1)."""
        return HoverThrustEstimate(hover_thrust=hover_thrust, variance=0.1**2)

    def update(
        self,
        estimate: HoverThrustEstimate,
        dt_s: float,
        vertical_accel_m_s2: float,
        thrust_normalised: float,
        tilt_cos: float,
        noise_scale: float = 1.0,
    ) -> HoverThrustEstimate:
        """Return the estimate after ``dt_s`` of random walk and one acceleration measurement.

        ``noise_scale`` (>= 1) widens the measurement noise, as PX4 does in fast motion (drag and prop wash
        the model does not know): see :func:`motion_noise_scale`.
        """
        h = estimate.hover_thrust
        P = estimate.variance + self.process_noise_per_s * dt_s
        g = self.gravity_m_s2
        thrust_vertical = thrust_normalised * tilt_cos
        predicted = g * (thrust_vertical / h - 1.0)
        H = -g * thrust_vertical / (h * h)
        R = (self.accel_noise_m_s2 * max(noise_scale, 1.0)) ** 2
        S = H * P * H + R
        innovation = vertical_accel_m_s2 - predicted
        if innovation * innovation > self.gate_sigma**2 * S or not math.isfinite(innovation):
            return HoverThrustEstimate(hover_thrust=h, variance=P, innovation_m_s2=innovation, rejected=True)
        K = P * H / S
        h_new = min(max(h + K * innovation, self.min_hover_thrust), self.max_hover_thrust)
        P_new = (1.0 - K * H) * P
        return HoverThrustEstimate(hover_thrust=h_new, variance=P_new, innovation_m_s2=innovation)


def motion_noise_scale(
    horizontal_speed_m_s: float,
    vertical_speed_m_s: float,
    horizontal_threshold_m_s: float = 2.0,
    vertical_threshold_m_s: float = 1.0,
) -> float:
    """Return the hover-thrust measurement-noise scale for the vehicle's speed (PX4's HTE_VXY_THR,
    HTE_VZ_THR: 1 below the thresholds, growing by 1 per m/s beyond)."""
    xy = max(abs(horizontal_speed_m_s) - horizontal_threshold_m_s + 1.0, 1.0)
    z = max(abs(vertical_speed_m_s) - vertical_threshold_m_s + 1.0, 1.0)
    return max(xy, z)
