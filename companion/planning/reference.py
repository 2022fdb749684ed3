"""What a reference trajectory gives the controller at an instant: p, v, a, jerk, snap and yaw, exactly."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class Phase(enum.Enum):
    """Which part of a flight plan an instant belongs to (metrics are taken per phase)."""

    HOLD_BEFORE = "hold_before"
    ROUTE = "route"
    HOLD_AFTER = "hold_after"


@dataclass(frozen=True)
class ReferenceSample:
    """The target's state at ``t_s``: ENU vectors of shape (3,) and the yaw reference (ENU, from east)."""

    t_s: float
    position_m: FloatArray
    velocity_m_s: FloatArray
    acceleration_m_s2: FloatArray
    jerk_m_s3: FloatArray
    snap_m_s4: FloatArray
    yaw_rad: float
    yaw_rate_rad_s: float
    yaw_accel_rad_s2: float
    phase: Phase


class ReferenceTrajectory(Protocol):
    """A time-parametrised target, sampled exactly (no numerical differentiation)."""

    @property
    def duration_s(self) -> float:
        """Total time of the plan in s, holds included."""
        ...

    def sample(self, t_s: float) -> ReferenceSample:
        """Return the target at ``t_s`` (clamped to [0, duration_s])."""
        ...


_Z3 = np.zeros(3)


def stationary_sample(t_s: float, position_m: npt.ArrayLike, yaw_rad: float, phase: Phase) -> ReferenceSample:
    """Return a reference sample that holds ``position_m`` still with the given yaw."""
    return ReferenceSample(
        t_s=t_s,
        position_m=np.asarray(position_m, dtype=np.float64),
        velocity_m_s=_Z3,
        acceleration_m_s2=_Z3,
        jerk_m_s3=_Z3,
        snap_m_s4=_Z3,
        yaw_rad=yaw_rad,
        yaw_rate_rad_s=0.0,
        yaw_accel_rad_s2=0.0,
        phase=phase,
    )


@dataclass(frozen=True)
class HoverReference:
    """Hold one position (ENU, m) with a fixed yaw (rad) for ``duration_s``; the whole plan is a hold."""

    position_m: tuple[float, float, float]
    duration_s: float
    yaw_rad: float = 0.0

    def sample(self, t_s: float) -> ReferenceSample:
        """Return the held target."""
        return stationary_sample(t_s, self.position_m, self.yaw_rad, Phase.HOLD_BEFORE)


@dataclass(frozen=True)
class StepReference:
    """Hold ``start_m``, then at ``step_at_s`` jump to ``end_m`` (a raw step: v, a, jerk stay zero)."""

    start_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    step_at_s: float
    duration_s: float
    yaw_rad: float = 0.0

    def sample(self, t_s: float) -> ReferenceSample:
        """Return the start target before the step and the end target after it (phase ROUTE)."""
        if t_s < self.step_at_s:
            return stationary_sample(t_s, self.start_m, self.yaw_rad, Phase.HOLD_BEFORE)
        return stationary_sample(t_s, self.end_m, self.yaw_rad, Phase.ROUTE)
