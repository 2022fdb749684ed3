"""PX4's commander rules for the simulated vehicle: modes, arming, OFFBOARD acceptance, failsafes,
auto-disarm.

Sans-IO and clock-free: every call gets the vehicle time ``t_s``. What it follows (PX4 v1.16 commander):

* The user's intended mode and the flown mode differ: ``nav_state`` is the user's mode unless a failsafe
  replaces it (:func:`companion.sim.failsafe.mode_fallback`); the failsafe clears when its cause does, so
  OFFBOARD comes back by itself when setpoints return (UserModeIntention, failsafe framework).
* Mode switches: accepted disarmed whatever the mode; armed only if the mode can run (OFFBOARD: a fresh
  setpoint); Land always (forced); never out of Termination. Refused: MAV_RESULT_TEMPORARILY_REJECTED.
* OFFBOARD's signal (offboardCheck.cpp): the last SET_ATTITUDE_TARGET is younger than COM_OF_LOSS_T.
  The commander re-evaluates it in its 10 Hz health checks, and at once when a setpoint arrives while the
  signal was lost. No pre-stream duration: one setpoint makes OFFBOARD acceptable (SITL: accepted 20 ms,
  0.5 s and 0.95 s after one setpoint, refused 1.25 s after; COM_OF_LOSS_T 1.08 there).
* Arming: refused until the preflight checks pass (``preflight_ready_s`` after boot) and where the mode
  cannot arm (:func:`companion.sim.failsafe.can_arm`); MAVLink's force flag (21196) does not skip the
  checks for an external command (``arm(reason, cmd.from_external || !forced)``). Disarming needs the land
  detector's landed or maybe-landed unless forced.
* Auto-disarm (handleAutoDisarm): COM_DISARM_LAND after the land detector says landed, once it has said
  in-air since arming; else COM_SPOOLUP_TIME + COM_DISARM_PRFLT after arming. After a disarm the user's
  mode returns to the last one that allows arming (Land and Return do not).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from companion.link.codec import dialect
from companion.sim.failsafe import PREVENT_ARMING, Fallback, NavState, can_arm, can_run, mode_fallback
from companion.sim.px4_params import Px4Params
from companion.sim.vehicle_config import VehicleSimConfig

FloatArray = npt.NDArray[np.float64]

#: Commander runs its health and arming checks at 10 Hz.
_CHECK_PERIOD_S = 0.1
#: MAV_CMD_COMPONENT_ARM_DISARM's param2 that asks PX4 to force the (dis)arm.
FORCE_MAGIC = 21196

ACCEPTED = int(dialect.MAV_RESULT_ACCEPTED)
TEMPORARILY_REJECTED = int(dialect.MAV_RESULT_TEMPORARILY_REJECTED)


class Commander:
    """The simulated autopilot's commander state (see the module docstring)."""

    def __init__(self, params: Px4Params, config: VehicleSimConfig, home_ned: FloatArray) -> None:
        self.params = params
        self.rc_available = config.rc_available
        self.position_estimate = config.position_estimate
        self.preflight_ready_s = config.preflight_ready_s
        self.armed = False
        self.armed_at_s = -math.inf
        self.taken_off = False
        self.user_mode = NavState.AUTO_LOITER
        self._mode_after_disarm = NavState.AUTO_LOITER
        self.fallback: Fallback | None = None
        self.home_ned = np.asarray(home_ned, dtype=np.float64).copy()
        self.last_setpoint_s = -math.inf
        #: Whether the last offboard_control_mode asked for attitude (None: none ever published).
        self.setpoint_attitude: bool | None = None
        self._signal = False
        self._next_check_s = 0.0
        self._was_landed = True
        self._landed_since_s = -math.inf
        self.events: list[str] = []
        self.mode_changes = 0

    # --- state ----------------------------------------------------------------------------------------

    @property
    def nav_state(self) -> NavState:
        """Return the flown mode: the failsafe's while one acts, else the user's."""
        if self.armed and self.fallback is not None and self.fallback.state is not None:
            return self.fallback.state
        return self.user_mode

    @property
    def failsafe(self) -> bool:
        """Return vehicle_status.failsafe: a failsafe action replaces the user's mode."""
        return self.armed and self.fallback is not None

    @property
    def offboard_signal(self) -> bool:
        """Return the commander's view of the OFFBOARD signal (not offboard_control_signal_lost)."""
        return self._signal

    def _can_arm(self, state: NavState) -> bool:
        return can_arm(
            state,
            rc_available=self.rc_available,
            position_estimate=self.position_estimate,
            offboard_signal=self._signal,
        )

    def preflight_checks_pass(self, t_s: float) -> bool:
        """Return vehicle_status.pre_flight_checks_pass: booted and the mode allows arming."""
        return t_s >= self.preflight_ready_s and self._can_arm(self.nav_state)

    # --- inputs ---------------------------------------------------------------------------------------

    def on_offboard_setpoint(self, t_s: float, attitude: bool) -> None:
        """Take an offboard_control_mode publication (a SET_ATTITUDE_TARGET with attitude or rates)."""
        self.last_setpoint_s = t_s
        self.setpoint_attitude = attitude
        if not self._signal:
            self._check_signal(t_s)  # Commander::offboardControlCheck: run the checks at once
            self._update_fallback()

    def _check_signal(self, t_s: float) -> None:
        self._signal = t_s < self.last_setpoint_s + self.params.value("COM_OF_LOSS_T")

    def update(self, t_s: float, landed: bool, position_ned: FloatArray) -> None:
        """Run the commander at ``t_s``: health checks (10 Hz), take-off detection, failsafes, auto-disarm."""
        while t_s >= self._next_check_s - 1e-9:
            self._check_signal(t_s)
            self._next_check_s += _CHECK_PERIOD_S
        if self.armed:
            if self._was_landed and not landed:
                self.taken_off = True
                self.home_ned = np.asarray(position_ned, dtype=np.float64).copy()
            if landed and not self._was_landed:
                self._landed_since_s = t_s
        self._was_landed = landed
        self._update_fallback()
        self._auto_disarm(t_s, landed)

    def _update_fallback(self) -> None:
        if not self.armed:
            self.fallback = None
            return
        fb = mode_fallback(
            self.user_mode,
            offboard_signal=self._signal,
            com_obl_rc_act=round(self.params.value("COM_OBL_RC_ACT")),
            position_estimate=self.position_estimate,
        )
        if fb == self.fallback:
            return
        if fb is not None and fb.disarm:
            self._disarm(f"{fb.cause} (COM_OBL_RC_ACT = Disarm)")
            return
        before = self.nav_state
        self.fallback = fb
        if self.nav_state is not before:
            self.mode_changes += 1
            cause = fb.cause if fb is not None else "failsafe cleared"
            self.events.append(f"{cause} -> {self.nav_state.mode.name}")

    def _auto_disarm(self, t_s: float, landed: bool) -> None:
        if not self.armed:
            return
        p = self.params
        if self.taken_off:
            disarm_land = p.value("COM_DISARM_LAND")
            if disarm_land > 0 and landed and t_s - self._landed_since_s >= disarm_land - 1e-9:
                self._disarm("landing")
        elif p.value("COM_DISARM_PRFLT") > 0:
            delay = p.value("COM_SPOOLUP_TIME") + p.value("COM_DISARM_PRFLT")
            if t_s - self.armed_at_s >= delay - 1e-9:
                self._disarm("auto preflight disarming")

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.fallback = None
        if self.user_mode is not self._mode_after_disarm:
            self.user_mode = self._mode_after_disarm
            self.mode_changes += 1
        self.events.append(f"disarmed: {reason}")

    # --- requests -------------------------------------------------------------------------------------

    def request_mode(self, t_s: float, state: NavState) -> int:
        """Return the MAV_RESULT of a user's mode switch to ``state``, applying it when accepted."""
        del t_s  # the signal is the one of the last health check or setpoint, as in PX4
        forced = state is NavState.AUTO_LAND  # "always allow to switch into it ... as emergency mode"
        allowed = (
            forced
            or not self.armed
            or can_run(
                state,
                rc_available=self.rc_available,
                position_estimate=self.position_estimate,
                offboard_signal=self._signal,
            )
        )
        if not allowed or self.nav_state is NavState.TERMINATION:
            return TEMPORARILY_REJECTED
        before = self.nav_state
        self.user_mode = state
        if state not in PREVENT_ARMING or state is NavState.TERMINATION:
            self._mode_after_disarm = state
        self.fallback = None  # a user's switch takes over from a failsafe
        if self.nav_state is not before:
            self.mode_changes += 1
        self._update_fallback()
        return ACCEPTED

    def request_arm(
        self, t_s: float, arm: bool, forced: bool, landed: bool, maybe_landed: bool, position_ned: FloatArray
    ) -> int:
        """Return the MAV_RESULT of MAV_CMD_COMPONENT_ARM_DISARM from a client, applying it when accepted."""
        if arm:
            if self.armed:
                return ACCEPTED
            if not self.preflight_checks_pass(t_s):
                return TEMPORARILY_REJECTED
            self.armed = True
            self.armed_at_s = t_s
            self.taken_off = False
            self._was_landed = landed
            self.home_ned = np.asarray(position_ned, dtype=np.float64).copy()
            self._update_fallback()
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not forced and not (landed or maybe_landed):
            return TEMPORARILY_REJECTED
        self._disarm("external command")
        return ACCEPTED
