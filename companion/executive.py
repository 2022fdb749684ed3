"""The mission executive: a pure state machine ``step(state, observation, commands) -> (state, decision)``.

It decides, once per control tick, whether setpoints stream, what reference the controller tracks, which
requests go to the autopilot (arm, OFFBOARD, LAND), and what is logged. It never touches the link, the clock
or a file: the daemon feeds it observations and carries out its decisions.

Flight states::

    WAIT_LINK -> WAIT_ESTIMATOR -> READY --start--> ENGAGING -> TAKEOFF -> ROUTE -> LANDING -> DONE
                                                       \\            \\        \\
                                                        `-- failsafes: LANDING (action "land") or
                                                            FAILSAFE (action "stop_streaming": PX4's own
                                                            offboard-loss failsafe takes over)

Safety rules carried here (each has a test): a starved CPU (the daemon's loop skipping ticks) lands on
purpose, named as such; setpoints stream for ``prestream_s`` (>= 1 s, PX4 refuses
OFFBOARD otherwise) before OFFBOARD is requested; the reference starts at the current estimate when OFFBOARD
engages (bumpless); once the vehicle leaves OFFBOARD (pilot or PX4 failsafe) the executive stops streaming
and never asks for OFFBOARD again by itself; a stale camera fix, an unhealthy estimator, a geofence breach,
a lost link or an operator abort end the flight with the configured action; shutdown while airborne lands
first.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from companion.planning.reference import HoverReference, ReferenceSample, ReferenceTrajectory
from companion.planning.transfer import ReferenceSequence, TransferReference

FloatArray = npt.NDArray[np.float64]

#: PX4 mode names the executive compares against (as the link reports them).
MODE_OFFBOARD = "OFFBOARD"
MODE_LAND = "AUTO.LAND"
#: PX4 modes in which it refuses to arm (commander's mode_req_prevent_arming), as the link names them.
MODES_PREVENTING_ARMING = frozenset({MODE_LAND, "AUTO.RTL"})
#: The reason logged when a route has been flown to its end (``report`` counts such a flight as completed).
ROUTE_COMPLETE = "route complete"


class FlightState(enum.Enum):
    """Where the executive is in a flight."""

    WAIT_LINK = "wait_link"
    WAIT_ESTIMATOR = "wait_estimator"
    READY = "ready"
    ENGAGING = "engaging"
    TAKEOFF = "takeoff"
    ROUTE = "route"
    LANDING = "landing"
    FAILSAFE = "failsafe"
    DONE = "done"


ENGAGED = frozenset({FlightState.TAKEOFF, FlightState.ROUTE})


class Request(enum.Enum):
    """What the executive asks of the autopilot (the shell sends it as COMMAND_LONG with ACK and retry)."""

    ARM = "arm"
    OFFBOARD = "offboard"
    LAND = "land"


class FailsafeAction(enum.Enum):
    """What a failsafe does."""

    LAND = "land"  # request PX4's LAND mode
    STOP_STREAMING = "stop_streaming"  # stop setpoints: PX4 applies COM_OBL_RC_ACT after COM_OF_LOSS_T


class EngageMode(enum.Enum):
    """How OFFBOARD is entered."""

    PILOT = "pilot"  # the pilot flips the switch while setpoints already stream
    AUTO = "auto"  # the executive arms and requests OFFBOARD, then takes off (simulation, SITL)


@dataclass(frozen=True)
class ExecutiveParams:
    """Thresholds and behaviour of the executive."""

    engage: EngageMode = EngageMode.PILOT
    prestream_s: float = 1.5
    engage_timeout_s: float = 15.0
    request_retry_s: float = 1.0
    max_requests: int = 5
    takeoff_speed_m_s: float = 0.5
    takeoff_accel_m_s2: float = 0.5
    transfer_speed_m_s: float = 0.5
    transfer_accel_m_s2: float = 0.5
    max_yaw_rate_rad_s: float = 0.5
    failsafe_action: FailsafeAction = FailsafeAction.LAND
    max_fix_age_s: float = 2.5
    #: Geofence (ENU box, m); None = only the mission's own.
    geofence_min_m: tuple[float, float, float] | None = None
    geofence_max_m: tuple[float, float, float] | None = None
    geofence_margin_m: float = 0.5
    #: Fall back to PX4's own failsafe if LAND is not confirmed after this long, s.
    land_confirm_timeout_s: float = 5.0


@dataclass(frozen=True)
class Observation:
    """What the daemon knows at the start of a tick."""

    t_s: float
    link_ok: bool
    vehicle_mode: str | None
    armed: bool
    landed: bool
    estimator_ok: bool
    fix_age_s: float
    #: Estimated position (ENU, m) and yaw (rad); None before the estimator has one.
    position_m: FloatArray | None
    yaw_rad: float = 0.0
    #: Why the estimator is not ok (for the transition's reason), e.g. "position sigma 0.21 m > 0.15".
    estimator_problem: str = ""
    #: Why the daemon's own loop cannot keep its rate ("" when it can): a starved CPU lands on purpose,
    #: named as what it is, before it turns into stale telemetry and a lost estimate.
    cpu_problem: str = ""
    #: How the loop is short of CPU without being starved ("" when it is not): flown on, but a failsafe
    #: that follows names it beside its own reason (stale telemetry is then likely our own backlog).
    cpu_note: str = ""


@dataclass(frozen=True)
class Plan:
    """An uploaded mission, planned: the route to fly and its geofence."""

    name: str
    route: ReferenceTrajectory
    geofence_min_m: tuple[float, float, float] | None = None
    geofence_max_m: tuple[float, float, float] | None = None


# --- operator / process commands ---------------------------------------------------------------------


@dataclass(frozen=True)
class Start:
    """Operator: fly the loaded plan."""


@dataclass(frozen=True)
class Abort:
    """Operator: end the flight now with the failsafe action."""

    reason: str = "operator abort"


@dataclass(frozen=True)
class Land:
    """Operator: land now (PX4 LAND)."""


@dataclass(frozen=True)
class LoadPlan:
    """Operator: a new plan for the next flight (a flight in progress keeps its own)."""

    plan: Plan


@dataclass(frozen=True)
class Shutdown:
    """The process is stopping (SIGTERM): land first if airborne."""


Command = Start | Abort | Land | LoadPlan | Shutdown


# --- state and decision ------------------------------------------------------------------------------


@dataclass(frozen=True)
class ActiveReference:
    """A trajectory the controller tracks, started at ``t0_s`` on the daemon's clock."""

    trajectory: ReferenceTrajectory
    t0_s: float

    def sample(self, t_s: float) -> ReferenceSample:
        """Return the trajectory's target at daemon time ``t_s``."""
        return self.trajectory.sample(t_s - self.t0_s)

    @property
    def finished_at_s(self) -> float:
        """Return the daemon time at which the trajectory ends."""
        return self.t0_s + self.trajectory.duration_s


@dataclass(frozen=True)
class ExecutiveState:
    """Everything the executive remembers between ticks."""

    flight: FlightState = FlightState.WAIT_LINK
    since_s: float = 0.0
    plan: Plan | None = None
    flying: Plan | None = None
    reference: ActiveReference | None = None
    last_request: tuple[Request, float, int] | None = None
    stopping: bool = False
    reason: str = ""
    flights_completed: int = 0
    last_outcome: str = ""


@dataclass(frozen=True)
class Decision:
    """What the daemon must do this tick."""

    state: FlightState
    stream: bool
    reference: ActiveReference | None
    reset_controller: bool = False
    requests: tuple[Request, ...] = ()
    events: tuple[str, ...] = ()
    #: True once a requested shutdown may proceed (nothing airborne depends on us any more).
    may_exit: bool = False
    refusals: tuple[str, ...] = field(default_factory=tuple)


def _hold(t_s: float, position_m: npt.ArrayLike, yaw_rad: float) -> ActiveReference:
    """Return a reference that holds one position from ``t_s`` on."""
    x, y, z = (float(v) for v in np.asarray(position_m, dtype=np.float64))
    return ActiveReference(HoverReference((x, y, z), math.inf, yaw_rad), t_s)


def _takeoff(obs: Observation, plan: Plan, params: ExecutiveParams) -> ReferenceSequence:
    """Return the climb to the route's altitude, then the move to its first point (yaw turned on the way)."""
    assert obs.position_m is not None
    first = plan.route.sample(0.0)
    here = tuple(float(v) for v in obs.position_m)
    top = (here[0], here[1], float(first.position_m[2]))
    start = (float(first.position_m[0]), float(first.position_m[1]), float(first.position_m[2]))
    climb = TransferReference.within_limits(
        (here[0], here[1], here[2]),
        top,
        params.takeoff_speed_m_s,
        params.takeoff_accel_m_s2,
        obs.yaw_rad,
        obs.yaw_rad,
    )
    move = TransferReference.within_limits(
        top,
        start,
        params.transfer_speed_m_s,
        params.transfer_accel_m_s2,
        obs.yaw_rad,
        first.yaw_rad,
        params.max_yaw_rate_rad_s,
    )
    return ReferenceSequence((climb, move))


def _with_problem(text: str, obs: Observation) -> str:
    """Return ``text`` with the estimator's problem in parentheses when the daemon named one."""
    if obs.estimator_problem:
        return f"{text} ({obs.estimator_problem})"
    return text


def _outside_fence(p: FloatArray, plan: Plan | None, params: ExecutiveParams) -> str | None:
    """Return a description of the breach, or None when inside every fence (with margin)."""
    boxes = [(params.geofence_min_m, params.geofence_max_m)]
    if plan is not None:
        boxes.append((plan.geofence_min_m, plan.geofence_max_m))
    m = params.geofence_margin_m
    for lo, hi in boxes:
        if lo is None or hi is None:
            continue
        for axis, name in enumerate("xyz"):
            if p[axis] < lo[axis] - m or p[axis] > hi[axis] + m:
                return f"geofence breach: {name} = {p[axis]:.2f} m outside [{lo[axis]:.2f}, {hi[axis]:.2f}] m"
    return None


def can_start(state: ExecutiveState) -> str | None:
    """Return why a Start would be refused now, or None if it would be accepted."""
    if state.plan is None:
        return "no mission loaded"
    if state.stopping:
        return "shutting down"
    if state.flight not in (FlightState.READY, FlightState.DONE):
        return f"not ready (state {state.flight.value})"
    return None


def step(
    state: ExecutiveState,
    obs: Observation,
    commands: tuple[Command, ...] = (),
    params: ExecutiveParams = ExecutiveParams(),
) -> tuple[ExecutiveState, Decision]:
    """Return the next executive state and this tick's decision."""
    t = obs.t_s
    events: list[str] = []
    refusals: list[str] = []
    requests: list[Request] = []
    reset = False
    s = state

    def go(flight: FlightState, reason: str = "", **changes: object) -> None:
        nonlocal s
        text = f"{s.flight.value} -> {flight.value}" + (f": {reason}" if reason else "")
        events.append(text)
        s = replace(s, flight=flight, since_s=t, reason=reason, last_request=None, **changes)  # type: ignore[arg-type]

    def failsafe(reason: str) -> None:
        if obs.cpu_note and not obs.cpu_problem:
            reason = f"{reason}; {obs.cpu_note}"
        if params.failsafe_action is FailsafeAction.LAND:
            hold = _hold(t, obs.position_m, obs.yaw_rad) if obs.position_m is not None else s.reference
            go(FlightState.LANDING, f"failsafe ({reason}): land", reference=hold)
        else:
            go(FlightState.FAILSAFE, f"failsafe ({reason}): stop streaming", reference=None)

    def request(what: Request) -> None:
        """Send ``what`` now and then every request_retry_s, at most max_requests times."""
        nonlocal s
        last = s.last_request
        if last is not None and last[0] is what:
            if t - last[1] < params.request_retry_s:
                return
            if last[2] >= params.max_requests:
                return
            s = replace(s, last_request=(what, t, last[2] + 1))
        else:
            s = replace(s, last_request=(what, t, 1))
        requests.append(what)

    # --- commands ------------------------------------------------------------------------------------
    for cmd in commands:
        if isinstance(cmd, LoadPlan):
            s = replace(s, plan=cmd.plan)
            events.append(f"mission {cmd.plan.name!r} loaded ({cmd.plan.route.duration_s:.1f} s)")
        elif isinstance(cmd, Start):
            why = can_start(s)
            if why is not None:
                refusals.append(f"start refused: {why}")
                continue
            assert s.plan is not None
            go(FlightState.ENGAGING, "operator start", flying=s.plan)
        elif isinstance(cmd, Abort | Land):
            reason = cmd.reason if isinstance(cmd, Abort) else "operator land"
            if s.flight in ENGAGED:
                if isinstance(cmd, Land):
                    hold = (
                        _hold(t, obs.position_m, obs.yaw_rad) if obs.position_m is not None else s.reference
                    )
                    go(FlightState.LANDING, reason, reference=hold)
                else:
                    failsafe(reason)
            elif s.flight is FlightState.ENGAGING:
                if obs.armed and obs.vehicle_mode == MODE_OFFBOARD:
                    failsafe(reason)
                else:
                    go(FlightState.READY, reason, reference=None)
            else:
                refusals.append(f"{'land' if isinstance(cmd, Land) else 'abort'} refused: not flying")
        elif isinstance(cmd, Shutdown):
            s = replace(s, stopping=True)
            events.append("shutdown requested")
            if s.flight in ENGAGED:
                hold = _hold(t, obs.position_m, obs.yaw_rad) if obs.position_m is not None else s.reference
                go(FlightState.LANDING, "shutdown: land first", reference=hold)
            elif s.flight is FlightState.ENGAGING:
                go(FlightState.READY, "shutdown", reference=None)

    # --- conditions that end a flight ------------------------------------------------------------------
    if not obs.link_ok:
        if s.flight in ENGAGED or s.flight is FlightState.ENGAGING:
            go(FlightState.FAILSAFE, "link lost: PX4's own failsafe acts", reference=None)
        elif s.flight in (FlightState.WAIT_ESTIMATOR, FlightState.READY, FlightState.DONE):
            go(FlightState.WAIT_LINK, "link lost")
    elif s.flight in ENGAGED:
        if obs.vehicle_mode != MODE_OFFBOARD:
            # The pilot or PX4 took over: hand over, and never ask for OFFBOARD again by ourselves.
            go(
                FlightState.FAILSAFE,
                f"vehicle left OFFBOARD (now {obs.vehicle_mode}): handing over",
                reference=None,
            )
        elif obs.cpu_problem:
            failsafe(obs.cpu_problem)
        elif obs.fix_age_s > params.max_fix_age_s:
            failsafe(f"no camera fix for {obs.fix_age_s:.1f} s")
        elif not obs.estimator_ok:
            failsafe(_with_problem("estimator unhealthy", obs))
        elif obs.position_m is not None and (breach := _outside_fence(obs.position_m, s.flying, params)):
            failsafe(breach)

    # --- per-state behaviour ------------------------------------------------------------------------------
    stream = False
    f = s.flight
    if f is FlightState.WAIT_LINK:
        if obs.link_ok:
            go(FlightState.WAIT_ESTIMATOR, "link up")
    elif f is FlightState.WAIT_ESTIMATOR:
        if obs.estimator_ok and obs.position_m is not None:
            go(FlightState.READY, "estimator ready")
    elif f in (FlightState.READY, FlightState.DONE):
        if not obs.estimator_ok or obs.position_m is None:
            go(FlightState.WAIT_ESTIMATOR, _with_problem("estimator not ready", obs))
    elif f is FlightState.ENGAGING:
        stream = True
        if obs.position_m is not None:
            # Bumpless: until OFFBOARD engages, the hold target follows the estimate.
            s = replace(s, reference=_hold(t, obs.position_m, obs.yaw_rad))
        if obs.vehicle_mode == MODE_OFFBOARD and obs.armed and obs.position_m is not None:
            assert s.flying is not None
            go(
                FlightState.TAKEOFF,
                "OFFBOARD engaged",
                reference=ActiveReference(_takeoff(obs, s.flying, params), t),
            )
            reset = True
        elif not obs.estimator_ok or obs.position_m is None:
            go(FlightState.READY, _with_problem("estimator not ready", obs), reference=None)
            stream = False
        elif params.engage is EngageMode.AUTO:
            if t - s.since_s >= params.prestream_s:
                # PX4 refuses to arm in Land/Return (mode_req_prevent_arming), where the last flight left
                # it: switch to OFFBOARD first (accepted disarmed while setpoints stream), then arm.
                if obs.armed or obs.vehicle_mode in MODES_PREVENTING_ARMING:
                    request(Request.OFFBOARD)
                else:
                    request(Request.ARM)
            if t - s.since_s > params.engage_timeout_s:
                go(
                    FlightState.READY,
                    f"OFFBOARD not engaged within {params.engage_timeout_s:.0f} s",
                    reference=None,
                )
                stream = False
    elif f is FlightState.TAKEOFF:
        stream = True
        assert s.reference is not None and s.flying is not None
        if t >= s.reference.finished_at_s:
            go(FlightState.ROUTE, "at the route's start", reference=ActiveReference(s.flying.route, t))
    elif f is FlightState.ROUTE:
        stream = True
        assert s.reference is not None
        if t >= s.reference.finished_at_s:
            end = s.reference.sample(t)
            go(FlightState.LANDING, ROUTE_COMPLETE, reference=_hold(t, end.position_m, end.yaw_rad))
    elif f is FlightState.LANDING:
        in_land = obs.vehicle_mode == MODE_LAND
        # Keep the hold setpoint streaming until PX4 confirms LAND, so no offboard-loss gap opens.
        stream = not in_land and obs.vehicle_mode == MODE_OFFBOARD
        if not in_land and obs.armed:
            request(Request.LAND)
            if t - s.since_s > params.land_confirm_timeout_s and stream:
                go(FlightState.FAILSAFE, "LAND not confirmed: stop streaming", reference=None)
                stream = False
        if not obs.armed and obs.landed:
            outcome = s.reason or "landed"
            go(
                FlightState.DONE,
                "landed and disarmed",
                reference=None,
                flights_completed=s.flights_completed + 1,
                last_outcome=outcome,
                flying=None,
            )
            stream = False
    elif f is FlightState.FAILSAFE and not obs.armed and obs.landed:
        go(
            FlightState.DONE,
            "vehicle on the ground after failsafe",
            reference=None,
            last_outcome=s.reason,
            flying=None,
        )

    may_exit = s.stopping and s.flight not in ENGAGED and s.flight is not FlightState.LANDING
    if s.stopping and s.flight is FlightState.LANDING and not obs.armed:
        may_exit = True
    return s, Decision(
        state=s.flight,
        stream=stream,
        reference=s.reference if stream else None,
        reset_controller=reset,
        requests=tuple(requests),
        events=tuple(events),
        may_exit=may_exit,
        refusals=tuple(refusals),
    )
