"""PX4's navigation states and the offboard-loss fallback chain, as the simulated vehicle models them.

After COM_OF_LOSS_T without setpoints PX4 takes the COM_OBL_RC_ACT action (failsafe.cpp
``fromOffboardLossActParam``: 0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, 5 Hold,
6 Terminate, 7 Disarm) and, when that mode cannot run, falls through framework.cpp's order
Position -> Altitude -> Stabilized -> Hold -> Return -> Land -> Descend -> Terminate.

What can run here (mode_requirements.cpp, simplified to the vehicle's two capabilities):

* stick modes (Position, Altitude, Stabilized) need a pilot: with no RC/joystick (the embedded vehicle has
  none unless ``rc_available``) PX4 does not fly them as a failsafe (its manual-control-loss fallback);
  Position also needs a position estimate;
* Hold, Return and Land need a position estimate (Hold/Return a global one: the simulated vehicle has one
  exactly when it has a local one, like SIH with its simulated GPS);
* Descend needs only attitude. PX4 reports Descend as AUTO.LAND in HEARTBEAT.custom_mode.

So the default (Position) becomes Hold with a position estimate and Land (Descend) without one: "Position
mode, which degrades to Land without a position estimate".
"""

from __future__ import annotations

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

#: framework.cpp's fallthrough order of failsafe actions.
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

#: COM_OBL_RC_ACT value -> first action of the chain (7 = Disarm is handled by the caller).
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


def mode_can_run(state: NavState, *, rc_available: bool, position_estimate: bool) -> bool:
    """Return True if ``state`` can run with these capabilities (see the module docstring)."""
    if state in (NavState.MANUAL, NavState.STAB, NavState.ALTCTL):
        return rc_available
    if state is NavState.POSCTL:
        return rc_available and position_estimate
    if state in (NavState.AUTO_LOITER, NavState.AUTO_RTL, NavState.AUTO_LAND):
        return position_estimate
    return True


def offboard_loss_state(
    com_obl_rc_act: int, *, rc_available: bool, position_estimate: bool
) -> NavState | None:
    """Return the state PX4 ends in after offboard loss, or None for the Disarm action (7)."""
    if com_obl_rc_act == COM_OBL_RC_ACT_DISARM:
        return None
    first = _OBL_ACTION.get(com_obl_rc_act, NavState.POSCTL)  # PX4: unknown values act as Position
    for state in _CHAIN[_CHAIN.index(first) :]:
        if mode_can_run(state, rc_available=rc_available, position_estimate=position_estimate):
            return state
    return NavState.TERMINATION
