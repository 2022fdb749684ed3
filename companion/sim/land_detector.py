"""PX4's multicopter land detector (src/modules/land_detector, MulticopterLandDetector, v1.16) on true state.

Three stages, each a hysteresis that turns true only after its condition has held for
``LNDMC_TRIG_TIME / 3 * factor`` and turns false at once:

* ground contact: low throttle (<= MPC_THR_MIN + 0.6 (hover - MPC_THR_MIN), the hover-thrust estimate
  being valid), no vertical movement (|vz| < LNDMC_Z_VEL_MAX, x2.5 once landed), no horizontal movement
  (|v_xy| <= LNDMC_XY_VEL_MAX) and, under climb-rate control, a commanded descent;
* maybe landed: ground contact, minimal thrust (climb-rate control: MPC_THR_MIN + 0.1 (hover -
  MPC_THR_MIN); otherwise MPC_MANTHR_MIN + 0.01, e.g. OFFBOARD attitude), not rotating (|w_xy| <=
  LNDMC_ROT_MAX, x2.5 once landed), no free fall (|specific force| < 2 m/s^2 for 0.3 s);
* landed: maybe landed.

Disarmed, every stage is true. ``factor`` is 3 while the range sensor (SIH has one) reads nothing valid
(on or below the ground), else 1: on the ground each stage takes 1 s. So in OFFBOARD attitude flight
the vehicle is IN_AIR as soon as the thrust setpoint exceeds 0.09, lifted off or not, and ON_GROUND
2 s after the thrust drops to 0 on the ground (SITL: 2.05-2.2 s, 2 runs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.sim.px4_params import Px4Params

#: MulticopterLandDetector.h: FREEFALL_TRIGGER_TIME_US, DIST_FROM_GROUND_THRESHOLD.
_FREEFALL_S = 0.3
_FREEFALL_SPECIFIC_FORCE_M_S2 = 2.0
_CLOSE_TO_GROUND_M = 1.0
#: SIH's range sensor limits (SIH_DISTSNSR_MIN / MAX).
_RANGE_MIN_M = 0.0
_RANGE_MAX_M = 100.0


class Hysteresis:
    """systemlib::Hysteresis with a delay on false -> true only (true -> false is immediate)."""

    def __init__(self, state: bool) -> None:
        self.state = state
        self._requested = state
        self._since_s = 0.0

    def update(self, requested: bool, t_s: float, delay_s: float) -> bool:
        """Return the state after requesting ``requested`` at ``t_s``."""
        if requested != self._requested:
            self._requested = requested
            self._since_s = t_s
        if requested and not self.state:
            if t_s - self._since_s >= delay_s - 1e-9:
                self.state = True
        elif not requested:
            self.state = False
        return self.state


@dataclass(frozen=True)
class LandDetectorInput:
    """What the land detector reads at one instant (true values stand in for EKF2's)."""

    t_s: float
    armed: bool
    #: vehicle_thrust_setpoint, normalised [0, 1].
    thrust: float
    #: flag_control_climb_rate_enabled (PX4's own position/altitude modes, not OFFBOARD attitude).
    climb_rate_control: bool
    #: trajectory_setpoint's downward velocity, m/s (NaN where none).
    velocity_setpoint_down_m_s: float
    velocity_down_m_s: float
    speed_horizontal_m_s: float
    body_rate_xy_rad_s: float
    specific_force_m_s2: float
    #: Height above the ground, m (negative below it: SIH lets the vehicle sink in).
    height_m: float


class LandDetector:
    """Stateful land detector; ``update`` once per physics step."""

    def __init__(self, params: Px4Params, hover_thrust: float) -> None:
        self.params = params
        self.hover_thrust = hover_thrust
        self._freefall = Hysteresis(False)
        self._ground_contact = Hysteresis(True)
        self._maybe_landed = Hysteresis(True)
        self._landed = Hysteresis(True)

    @property
    def landed(self) -> bool:
        """Return vehicle_land_detected.landed."""
        return self._landed.state

    @property
    def maybe_landed(self) -> bool:
        """Return vehicle_land_detected.maybe_landed."""
        return self._maybe_landed.state

    @property
    def ground_contact(self) -> bool:
        """Return vehicle_land_detected.ground_contact."""
        return self._ground_contact.state

    def update(self, i: LandDetectorInput) -> bool:
        """Return ``landed`` after one update with ``i``."""
        p = self.params
        range_valid = _RANGE_MIN_M < i.height_m <= _RANGE_MAX_M
        factor = 1.0 if range_valid else 3.0
        delay = p.value("LNDMC_TRIG_TIME") / 3.0 * factor
        landed = self._landed.state
        falling = i.specific_force_m_s2 < _FREEFALL_SPECIFIC_FORCE_M_S2
        freefall = self._freefall.update(falling, i.t_s, _FREEFALL_S)

        thr_min = p.value("MPC_THR_MIN")
        hover = self.hover_thrust
        low_throttle = i.thrust <= thr_min + (hover - thr_min) * 0.6
        z_vel_max = p.value("LNDMC_Z_VEL_MAX") * (2.5 if landed else 1.0)
        vertical = not abs(i.velocity_down_m_s) < z_vel_max
        horizontal = i.speed_horizontal_m_s > p.value("LNDMC_XY_VEL_MAX")
        close = i.height_m < _CLOSE_TO_GROUND_M if range_valid else True
        contact = low_throttle
        if i.climb_rate_control:
            in_descend = math.isfinite(i.velocity_setpoint_down_m_s) and (
                i.velocity_setpoint_down_m_s >= 1.1 * p.value("LNDMC_Z_VEL_MAX")
            )
            if not self._maybe_landed.state and not landed:
                contact = contact and in_descend
        ground_contact_now = not i.armed or (close and contact and not horizontal and not vertical)
        ground_contact = self._ground_contact.update(ground_contact_now, i.t_s, delay)

        if i.climb_rate_control:
            min_thrust = thr_min + (hover - thr_min) * 0.1
        else:
            min_thrust = p.value("MPC_MANTHR_MIN") + 0.01
        rot_max = math.radians(p.value("LNDMC_ROT_MAX")) * (2.5 if landed else 1.0)
        rotating = i.body_rate_xy_rad_s > rot_max
        quiet = i.thrust <= min_thrust and not freefall and not rotating
        maybe_now = not i.armed or (quiet and ground_contact)
        maybe = self._maybe_landed.update(maybe_now, i.t_s, delay)
        return self._landed.update(not i.armed or maybe, i.t_s, delay)
