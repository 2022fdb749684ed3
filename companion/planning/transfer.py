"""A smooth point-to-point transfer (take-off climb, move to the route's first point).

The path is the straight segment from ``start`` to ``end``; progress along it is the degree-7 polynomial
``s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7`` (tau = t / duration), whose velocity, acceleration
and jerk are zero at both ends, so the full-order law gets a continuous jerk and a bounded snap. The
duration is the shortest that keeps the peak speed and acceleration within the given limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from companion.planning.reference import Phase, ReferenceSample

FloatArray = npt.NDArray[np.float64]

# Peaks of s'(tau) and s''(tau) of the degree-7 profile on [0, 1].
_PEAK_VELOCITY = 35.0 / 16.0
_PEAK_ACCELERATION = 7.513188404


def _profile(tau: float) -> tuple[float, float, float, float, float]:
    """Return s and its first four derivatives with respect to tau."""
    t2 = tau * tau
    t3 = t2 * tau
    t4 = t3 * tau
    t5 = t4 * tau
    t6 = t5 * tau
    t7 = t6 * tau
    s = 35 * t4 - 84 * t5 + 70 * t6 - 20 * t7
    s1 = 140 * t3 - 420 * t4 + 420 * t5 - 140 * t6
    s2 = 420 * t2 - 1680 * t3 + 2100 * t4 - 840 * t5
    s3 = 840 * tau - 5040 * t2 + 8400 * t3 - 4200 * t4
    s4 = 840 - 10080 * tau + 25200 * t2 - 16800 * t3
    return s, s1, s2, s3, s4


def transfer_duration_s(distance_m: float, max_speed_m_s: float, max_accel_m_s2: float) -> float:
    """Return the shortest duration of a transfer over ``distance_m`` within the speed/acceleration limits."""
    if distance_m <= 0.0:
        return 0.0
    by_speed = _PEAK_VELOCITY * distance_m / max_speed_m_s
    by_accel = math.sqrt(_PEAK_ACCELERATION * distance_m / max_accel_m_s2)
    return max(by_speed, by_accel)


@dataclass(frozen=True)
class TransferReference:
    """Move from ``start_m`` to ``end_m`` (ENU) in ``duration_s`` on a straight line, turning the yaw from
    ``start_yaw_rad`` to ``end_yaw_rad`` (the short way) on the same profile."""

    start_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    duration_s: float
    start_yaw_rad: float = 0.0
    end_yaw_rad: float = 0.0
    phase: Phase = Phase.HOLD_BEFORE
    _delta: FloatArray = field(init=False, repr=False)
    _yaw_delta: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_delta", np.subtract(self.end_m, self.start_m, dtype=np.float64))
        turn = (self.end_yaw_rad - self.start_yaw_rad + math.pi) % (2.0 * math.pi) - math.pi
        object.__setattr__(self, "_yaw_delta", turn)

    @classmethod
    def within_limits(
        cls,
        start_m: tuple[float, float, float],
        end_m: tuple[float, float, float],
        max_speed_m_s: float,
        max_accel_m_s2: float,
        start_yaw_rad: float = 0.0,
        end_yaw_rad: float = 0.0,
        max_yaw_rate_rad_s: float = 1.0,
    ) -> TransferReference:
        """Return the fastest transfer between two poses within speed, acceleration and yaw-rate limits."""
        distance = float(np.linalg.norm(np.subtract(end_m, start_m)))
        turn = abs((end_yaw_rad - start_yaw_rad + math.pi) % (2.0 * math.pi) - math.pi)
        duration = max(
            transfer_duration_s(distance, max_speed_m_s, max_accel_m_s2),
            _PEAK_VELOCITY * turn / max_yaw_rate_rad_s,
        )
        return cls(start_m, end_m, duration, start_yaw_rad, end_yaw_rad)

    def sample(self, t_s: float) -> ReferenceSample:
        """Return the target at ``t_s`` (held at the ends outside [0, duration_s])."""
        D = self.duration_s
        tau = 0.0 if D <= 0.0 else min(max(t_s / D, 0.0), 1.0)
        s, s1, s2, s3, s4 = _profile(tau)
        inside = 0.0 < tau < 1.0 and D > 0.0
        k1 = 1.0 / D if D > 0.0 else 0.0
        d = self._delta
        dy = self._yaw_delta
        yaw = (self.start_yaw_rad + s * dy + math.pi) % (2.0 * math.pi) - math.pi
        return ReferenceSample(
            t_s=t_s,
            position_m=np.asarray(self.start_m, dtype=np.float64) + s * d,
            velocity_m_s=(s1 * k1 if inside else 0.0) * d,
            acceleration_m_s2=(s2 * k1**2 if inside else 0.0) * d,
            jerk_m_s3=(s3 * k1**3 if inside else 0.0) * d,
            snap_m_s4=(s4 * k1**4 if inside else 0.0) * d,
            yaw_rad=yaw,
            yaw_rate_rad_s=(s1 * k1 if inside else 0.0) * dy,
            yaw_accel_rad_s2=(s2 * k1**2 if inside else 0.0) * dy,
            phase=self.phase,
        )


@dataclass(frozen=True)
class ReferenceSequence:
    """Several references flown one after the other; each is sampled from its own time zero."""

    parts: tuple[TransferReference, ...]

    @property
    def duration_s(self) -> float:
        """Return the summed duration of the parts, s."""
        return sum(p.duration_s for p in self.parts)

    def sample(self, t_s: float) -> ReferenceSample:
        """Return the target of the part flown at ``t_s`` (the last part's end after the sequence)."""
        start = 0.0
        for part in self.parts[:-1]:
            if t_s < start + part.duration_s:
                return replace(part.sample(t_s - start), t_s=t_s)
            start += part.duration_s
        return replace(self.parts[-1].sample(t_s - start), t_s=t_s)
