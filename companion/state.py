"""The vehicle state of eq. 10 and its named layout.

``X = [p (3), v (3), euler (3), euler rates (3)]`` in the core's ENU world / FLU body convention
(see :mod:`companion.frames`); Euler angles are ordered (roll, pitch, yaw), so the paper's
``[psi, phi, theta]`` appears here as ``[phi, theta, psi]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Slices of the 12-element state vector X (eq. 10).
POS = slice(0, 3)
VEL = slice(3, 6)
EUL = slice(6, 9)
EUL_RATE = slice(9, 12)
N_STATE = 12

ROLL, PITCH, YAW = 0, 1, 2

#: Indices of the input vector U = [u1, roll_ref, pitch_ref, yaw_ref] (eq. 10, reordered like X).
U_THRUST, U_ROLL, U_PITCH, U_YAW = 0, 1, 2, 3
N_INPUT = 4


def _zeros3() -> FloatArray:
    return np.zeros(3)


@dataclass(frozen=True)
class VehicleState:
    """What the controller knows of the vehicle at ``t_s``: an estimate (or the truth in tests).

    All vectors are ENU world / FLU body, shape (3,).
    """

    t_s: float
    position_m: FloatArray
    velocity_m_s: FloatArray
    euler_rad: FloatArray
    euler_rate_rad_s: FloatArray
    #: Estimated external acceleration (wind, model error), m/s^2, ENU.
    disturbance_m_s2: FloatArray = field(default_factory=_zeros3)

    @classmethod
    def from_vector(
        cls, t_s: float, x: npt.ArrayLike, disturbance_m_s2: npt.ArrayLike | None = None
    ) -> VehicleState:
        """Return the state named from a 12-element X (eq. 10 layout)."""
        xx = np.asarray(x, dtype=np.float64)
        w = _zeros3() if disturbance_m_s2 is None else np.asarray(disturbance_m_s2, dtype=np.float64)
        return cls(
            t_s=t_s,
            position_m=xx[POS].copy(),
            velocity_m_s=xx[VEL].copy(),
            euler_rad=xx[EUL].copy(),
            euler_rate_rad_s=xx[EUL_RATE].copy(),
            disturbance_m_s2=w,
        )

    def vector(self) -> FloatArray:
        """Return X, the 12-element state vector (eq. 10 layout)."""
        return np.concatenate([self.position_m, self.velocity_m_s, self.euler_rad, self.euler_rate_rad_s])
