"""What a control law returns, the limits every law obeys, and the interface the shell calls."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from companion.planning.reference import ReferenceSample
from companion.state import VehicleState

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Limits:
    """Hard limits on what a law may command."""

    #: Largest angle between the body z axis and the world vertical, rad.
    max_tilt_rad: float = math.radians(35.0)
    #: Total thrust bounds u1 in N.
    min_thrust_n: float = 0.0
    max_thrust_n: float = math.inf


@dataclass(frozen=True)
class AttitudeThrustCommand:
    """An attitude + total-thrust command (eq. 8, 9): ENU/FLU Z-Y-X angles in rad, thrust u1 in N."""

    t_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    thrust_n: float
    tilt_limited: bool = False
    thrust_limited: bool = False

    def input_vector(self) -> FloatArray:
        """Return U = [u1_N, roll_ref, pitch_ref, yaw_ref] (eq. 10 input, reordered like the state)."""
        return np.array([self.thrust_n, self.roll_rad, self.pitch_rad, self.yaw_rad])


class ControlLaw(Protocol):
    """A trajectory-tracking law: state estimate + reference -> attitude/thrust command."""

    @property
    def lookahead_s(self) -> float:
        """How far ahead of the state's time the reference must be sampled, s (the predicted delay)."""
        ...

    def command(self, state: VehicleState, reference: ReferenceSample) -> AttitudeThrustCommand:
        """Return the command to send now; ``reference`` is sampled at ``state.t_s + lookahead_s``."""
        ...

    def reset(self) -> None:
        """Forget any command history (e.g. when offboard engages)."""
        ...


def limit_tilt(roll_rad: float, pitch_rad: float, max_tilt_rad: float) -> tuple[float, float, bool]:
    """Return (roll, pitch, limited): the angles scaled together so the tilt stays within max_tilt_rad."""
    # cos(tilt) = cos(roll) cos(pitch) for Z-Y-X angles: the body z axis' angle from the world vertical.
    c = math.cos(roll_rad) * math.cos(pitch_rad)
    if c >= math.cos(max_tilt_rad) and abs(roll_rad) < math.pi / 2 and abs(pitch_rad) < math.pi / 2:
        return roll_rad, pitch_rad, False
    lo, hi = 0.0, 1.0
    for _ in range(40):  # bisection on the common scale: tilt is monotone in it
        mid = 0.5 * (lo + hi)
        if math.cos(mid * roll_rad) * math.cos(mid * pitch_rad) >= math.cos(max_tilt_rad):
            lo = mid
        else:
            hi = mid
    return lo * roll_rad, lo * pitch_rad, True
