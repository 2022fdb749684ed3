"""The simulated vehicle's physics: the plant of eq. 1-2 in NED with SIH's ground (PX4 v1.16, sih.cpp).

State ``x = [p_ned, v_ned, (roll, pitch, yaw) of FRD in NED, their rates]`` (:mod:`companion.state`),
stepped by RK4 at the physics rate with the input ``u = [u1_N, roll_ref, pitch_ref, yaw_ref]`` held.

SIH's "fake ground" (``equations_of_motion``), which this copies:

* contact is *below* the ground (down > 0) while the net force points down; then the ground cancels every
  force, horizontal ones too (no sliding, no drag), and on the step of impact it also stops the vehicle
  (velocity -> 0 in that one step: an acceleration of -v/dt, which SIH's truth carries in its
  ``xacc..zacc``; the position moves on by v dt / 2, SIH's trapezoid);
* above the ground, or below it with the net force pointing up, the vehicle flies: a braking descent
  sinks below the ground (SITL: 14-22 mm at 0.37-2.5 m/s), and the vehicle stays where it stopped
  (a steady descent, with no net force, lands: see ``STEADY_DESCENT_TOLERANCE``);
* attitude and body rates are not touched by the ground: the attitude loop tilts a grounded vehicle as
  commanded (SITL: 11 deg for a 10 deg roll setpoint at thrust 0.3 on the ground);
* without thrust there is no torque: disarmed, or at zero thrust, the rates decay through SIH's angular
  damper (SIH_KDW / SIH_IXX: 1 s) and the attitude stays where it is (it does not level itself).

The vehicle boots at down = 0 exactly, which is not below the ground: it falls one step, then rests
0.16 mm below it (SITL's truth: alt 489.399 for SIH_LOC_H0 489.4).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from companion.dynamics import Derivative, PlantParams, WindField, plant_derivative_ned
from companion.state import EUL, EUL_RATE, POS, VEL

FloatArray = npt.NDArray[np.float64]

#: SIH quad: SIH_IXX / SIH_KDW = 0.025 / 0.025 s, the decay of the body rates without motor torque.
RATE_DAMPING_TIME_S = 1.0
#: A steady descent has no net force, and SIH's test (force down > 0) is then decided by the noise in PX4's
#: thrust: on SITL it touches down within a step. This noise-free plant counts a net upward force below
#: 2 % of the weight as none, so a steady descent lands while a braking one still sinks in.
STEADY_DESCENT_TOLERANCE = 0.02


class SihPhysics:
    """The plant with SIH's ground; ``step`` advances it, the attributes are the truth."""

    def __init__(self, plant: PlantParams, wind_ned: WindField, x0: FloatArray) -> None:
        self.plant = plant
        self.wind_ned = wind_ned
        self.x = np.asarray(x0, dtype=np.float64).copy()
        #: SIH's ``_grounded``: in ground contact after the last step.
        self.grounded = False
        #: The acceleration of the last step (NED, m/s^2): SIH's ``_v_N_dot``, spikes at impact included.
        self.accel_ned: FloatArray = np.zeros(3)

    def specific_force_ned(self) -> FloatArray:
        """Return what an accelerometer measures, in NED (m/s^2): acceleration minus gravity."""
        f: FloatArray = self.accel_ned - np.array([0.0, 0.0, self.plant.gravity_m_s2])
        return f

    def step(self, t_s: float, dt_s: float, u: FloatArray, torque: bool) -> None:
        """Advance by ``dt_s`` under input ``u``; ``torque`` False: no motor torque (disarmed, no thrust)."""
        plant = self.plant
        wind = self.wind_ned(t_s)  # held over the step (4 ms): the wind field is smooth

        def f(tt: float, xx: FloatArray) -> FloatArray:
            d: FloatArray = plant_derivative_ned(tt, xx, u, plant, lambda _t: wind)
            if not torque:
                d[EUL_RATE] = -xx[EUL_RATE] / RATE_DAMPING_TIME_S
            return d

        x = self.x
        k1 = f(t_s, x)
        if x[2] > 0.0 and k1[5] > -STEADY_DESCENT_TOLERANCE * plant.gravity_m_s2:

            def rotation_only(tt: float, xx: FloatArray) -> FloatArray:
                d = f(tt, xx)
                d[POS] = 0.0
                d[VEL] = 0.0
                return d

            k1[POS] = 0.0
            k1[VEL] = 0.0
            x_new = _rk4(rotation_only, t_s, x, dt_s, k1)
            if not self.grounded:
                x_new[POS] = x[POS] + 0.5 * dt_s * x[VEL]
            x_new[VEL] = 0.0
            self.grounded = True
        else:
            x_new = _rk4(f, t_s, x, dt_s, k1)
            self.grounded = False
        self.accel_ned = (x_new[VEL] - x[VEL]) / dt_s
        self.x = x_new

    @property
    def euler_rad(self) -> FloatArray:
        """Return (roll, pitch, yaw) of FRD in NED, rad (yaw unwrapped, as integrated)."""
        return self.x[EUL]


def _rk4(f: Derivative, t_s: float, x: FloatArray, dt_s: float, k1: FloatArray) -> FloatArray:
    """Return classical RK4's x(t + dt) given the first stage ``k1 = f(t, x)`` (already evaluated)."""
    h = dt_s
    k2 = f(t_s + 0.5 * h, x + 0.5 * h * k1)
    k3 = f(t_s + 0.5 * h, x + 0.5 * h * k2)
    k4 = f(t_s + h, x + h * k3)
    out: FloatArray = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return out
