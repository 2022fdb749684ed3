"""PX4's navigation states and its mode requirements, fallbacks and arming rules, as the simulated vehicle
models them (PX4 v1.16: commander/ModeUtil/mode_requirements.cpp, failsafe/failsafe.cpp, framework.cpp).

Two capabilities decide what can run: a position estimate (local and global, which SIH's simulated GPS
gives together) and a pilot (RC or joystick). Attitude and altitude are always there.

* A user's mode switch while armed needs the mode's requirements (``can_run``), a pilot included for the
  stick modes (Manual, Stabilized, Altitude, Position); OFFBOARD needs a fresh setpoint. Disarmed, PX4
  accepts any switch (UserModeIntention) and refuses the arming instead (``can_arm``); Land, Return,
  Descend and Termination prevent arming (mode_req_prevent_arming).
* PX4's failsafe fallback (``mode_fallback``) ignores the pilot (framework.cpp ``modeCanRun``: "manual
  control is handled separately"). After COM_OF_LOSS_T without setpoints it takes COM_OBL_RC_ACT
  (``fromOffboardLossActParam``: 0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, 5 Hold,
  6 Terminate, 7 Disarm), steps Position -> Altitude -> Stabilized while a mode cannot run, sends a mode
  that still cannot run to Return, and then falls through Return -> Land -> Descend -> Terminate.

So the default (Position) is Position itself with a position estimate, and Altitude without: measured on
SITL, offboard loss reports POSCTL with MAV_STATE_CRITICAL. Without sticks PX4's position and altitude
flight tasks cannot run and the flight mode manager flies its Descend task (level, MPC_LAND_SPEED): the
vehicle reports POSCTL and descends. The user's intended mode stays OFFBOARD: when setpoints come back
PX4 returns to OFFBOARD by itself (measured).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from companion.link import px4


class NavState(Enum):
    """The vehicle's navigation state (PX4 ``vehicle_status.nav_state``, the ones modelled)."""

    MANUAL = "MANUAL"
    ALTCTL = "ALTCTL"
    POSCTL = "POSCTL"
    STAB = "STAB"
    OFFBOARD = "OFFBOARD"
    AUTO_LOITER = "AUTO_LOITER"
    AUTO_RTL = "AUTO_RTL"
    AUTO_LAND = "AUTO_LAND"
    DESCEND = "DESCEND"
    TERMINATION = "TERMINATION"

    @property
    def mode(self) -> px4.Px4Mode:
        """Return the custom mode PX4 reports for this state (Descend is reported as AUTO.LAND)."""
        return _REPORTED[self]


_REPORTED: dict[NavState, px4.Px4Mode] = {
    NavState.MANUAL: px4.MANUAL,
    NavState.ALTCTL: px4.ALTCTL,
    NavState.POSCTL: px4.POSCTL,
    NavState.STAB: px4.STABILIZED,
    NavState.OFFBOARD: px4.OFFBOARD,
    NavState.AUTO_LOITER: px4.AUTO_LOITER,
    NavState.AUTO_RTL: px4.AUTO_RTL,
    NavState.AUTO_LAND: px4.AUTO_LAND,
    NavState.DESCEND: px4.AUTO_LAND,
    NavState.TERMINATION: px4.Px4Mode(px4.MainMode.TERMINATION),
}

#: The modes a pilot flies with sticks (mode_req_manual_control).
STICK_MODES = frozenset({NavState.MANUAL, NavState.STAB, NavState.ALTCTL, NavState.POSCTL})
#: The modes PX4 will not arm in (mode_req_prevent_arming).
PREVENT_ARMING = frozenset({NavState.AUTO_LAND, NavState.AUTO_RTL, NavState.DESCEND, NavState.TERMINATION})
_NEED_POSITION = frozenset({NavState.POSCTL, NavState.AUTO_LOITER, NavState.AUTO_RTL, NavState.AUTO_LAND})

#: getSelectedAction's fallthrough order of failsafe actions (framework.cpp).
_CHAIN = (
    NavState.POSCTL,
    NavState.ALTCTL,
    NavState.STAB,
    NavState.AUTO_LOITER,
    NavState.AUTO_RTL,
    NavState.AUTO_LAND,
    NavState.DESCEND,
    NavState.TERMINATION,
)

#: COM_OBL_RC_ACT value -> the action it starts from (7 = Disarm is handled apart).
_OBL_ACTION = {
    0: NavState.POSCTL,
    1: NavState.ALTCTL,
    2: NavState.STAB,
    3: NavState.AUTO_RTL,
    4: NavState.AUTO_LAND,
    5: NavState.AUTO_LOITER,
    6: NavState.TERMINATION,
}

COM_OBL_RC_ACT_DISARM = 7


@dataclass(frozen=True)
class Fallback:
    """A failsafe action: fly ``state`` instead of the user's mode, or disarm."""

    state: NavState | None
    cause: str
    disarm: bool = False


def failsafe_can_run(state: NavState, *, position_estimate: bool) -> bool:
    """Return True if the failsafe may fly ``state`` (framework.cpp modeCanRun: no pilot needed)."""
    return position_estimate or state not in _NEED_POSITION


def can_run(state: NavState, *, rc_available: bool, position_estimate: bool, offboard_signal: bool) -> bool:
    """Return True if an armed vehicle accepts a switch to ``state`` (HealthAndArmingChecks::canRun)."""
    if state in STICK_MODES and not rc_available:
        return False
    if state is NavState.OFFBOARD and not offboard_signal:
        return False
    return failsafe_can_run(state, position_estimate=position_estimate)


def can_arm(state: NavState, *, rc_available: bool, position_estimate: bool, offboard_signal: bool) -> bool:
    """Return True if PX4 arms in ``state`` (canArm: the mode's requirements, no mode_req_prevent_arming)."""
    if state in PREVENT_ARMING:
        return False
    return can_run(
        state, rc_available=rc_available, position_estimate=position_estimate, offboard_signal=offboard_signal
    )


def _first_runnable(start: NavState, position_estimate: bool) -> NavState:
    for state in _CHAIN[_CHAIN.index(start) :]:
        if failsafe_can_run(state, position_estimate=position_estimate):
            return state
    return NavState.TERMINATION


def mode_fallback(
    user_mode: NavState, *, offboard_signal: bool, com_obl_rc_act: int, position_estimate: bool
) -> Fallback | None:
    """Return the failsafe action replacing an armed vehicle's ``user_mode``, or None when it can fly it
    (failsafe.cpp checkModeFallback, then getSelectedAction's fallthrough)."""
    action: NavState | None = None
    cause = ""
    mode = user_mode
    if user_mode is NavState.OFFBOARD and not offboard_signal:
        cause = "offboard loss"
        if com_obl_rc_act == COM_OBL_RC_ACT_DISARM:
            return Fallback(None, cause, disarm=True)
        action = _OBL_ACTION.get(com_obl_rc_act, NavState.POSCTL)  # PX4: unknown values act as Position
        mode = action
    # COM_POSCTL_NAVL = 0: Position -> Altitude -> Stabilized while the mode cannot run.
    if mode is NavState.POSCTL and not failsafe_can_run(mode, position_estimate=position_estimate):
        action = mode = NavState.ALTCTL
    if not failsafe_can_run(mode, position_estimate=position_estimate):
        action, mode = NavState.AUTO_RTL, NavState.AUTO_RTL
        cause = cause or f"{user_mode.mode.name} cannot run"
    if action is None:
        return None
    return Fallback(_first_runnable(action, position_estimate), cause)


def offboard_loss_state(com_obl_rc_act: int, *, position_estimate: bool) -> NavState | None:
    """Return the state PX4 flies after offboard loss, or None for the Disarm action (7)."""
    fb = mode_fallback(
        NavState.OFFBOARD,
        offboard_signal=False,
        com_obl_rc_act=com_obl_rc_act,
        position_estimate=position_estimate,
    )
    assert fb is not None
    return fb.state
