"""The mission executive as a pure state machine, driven by a scripted vehicle."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from companion.executive import (
    MODE_LAND,
    MODE_OFFBOARD,
    Abort,
    Command,
    Decision,
    EngageMode,
    ExecutiveParams,
    ExecutiveState,
    FailsafeAction,
    FlightState,
    Land,
    LoadPlan,
    Observation,
    Plan,
    Request,
    Shutdown,
    Start,
    step,
)
from companion.planning.reference import HoverReference

DT = 0.01
PLAN = Plan(
    "square", HoverReference((1.0, 0.0, 1.0), 5.0), geofence_min_m=(-1, -1, 0), geofence_max_m=(3, 3, 3)
)


@dataclass
class FakeVehicle:
    """Reacts to the executive's requests one tick later, like PX4 would after an ACK."""

    mode: str = "AUTO.LOITER"
    armed: bool = False
    landed: bool = True
    position: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0]))
    requests_seen: list[Request] = field(default_factory=list)

    def apply(self, decision: Decision) -> None:
        for r in decision.requests:
            self.requests_seen.append(r)
            if r is Request.ARM:
                self.armed = True
            elif r is Request.OFFBOARD and decision.stream:
                self.mode = MODE_OFFBOARD
            elif r is Request.LAND:
                self.mode = MODE_LAND
        if self.mode == MODE_LAND and self.armed:
            self.position[2] = max(0.0, self.position[2] - 0.05)
            if self.position[2] == 0.0:
                self.landed, self.armed = True, False
        elif decision.reference is not None and self.mode == MODE_OFFBOARD:
            # A perfect controller: the vehicle is where the reference says.
            self.position = decision.reference.sample(self.t).position_m.copy()
            self.landed = self.position[2] < 0.02

    t: float = 0.0


@dataclass
class Harness:
    params: ExecutiveParams = field(default_factory=lambda: ExecutiveParams(engage=EngageMode.AUTO))
    state: ExecutiveState = field(default_factory=ExecutiveState)
    vehicle: FakeVehicle = field(default_factory=FakeVehicle)
    t: float = 0.0
    link_ok: bool = True
    estimator_ok: bool = True
    estimator_problem: str = ""
    fix_age_s: float = 0.05
    log: list[Decision] = field(default_factory=list)

    def tick(self, *commands: Command) -> Decision:
        obs = Observation(
            t_s=self.t,
            link_ok=self.link_ok,
            vehicle_mode=self.vehicle.mode,
            armed=self.vehicle.armed,
            landed=self.vehicle.landed,
            estimator_ok=self.estimator_ok,
            fix_age_s=self.fix_age_s,
            position_m=self.vehicle.position.copy(),
            estimator_problem=self.estimator_problem,
        )
        self.state, d = step(self.state, obs, tuple(commands), self.params)
        self.vehicle.t = self.t
        self.vehicle.apply(d)
        self.log.append(d)
        self.t += DT
        return d

    def run_until(self, flight: FlightState, limit_s: float = 60.0) -> Decision:
        end = self.t + limit_s
        while self.t < end:
            d = self.tick()
            if d.state is flight:
                return d
        raise AssertionError(f"never reached {flight}, stuck in {self.state.flight}")


def ready() -> Harness:
    h = Harness()
    h.tick()
    h.tick()
    assert h.state.flight is FlightState.READY
    return h


def test_that_the_executive_waits_for_link_and_estimator_before_it_is_ready() -> None:
    h = Harness(link_ok=False)
    assert h.tick().state is FlightState.WAIT_LINK
    h.link_ok, h.estimator_ok = True, False
    assert h.tick().state is FlightState.WAIT_ESTIMATOR
    assert h.tick().state is FlightState.WAIT_ESTIMATOR
    h.estimator_ok = True
    assert h.tick().state is FlightState.READY
    assert not any(d.stream for d in h.log)


def test_that_start_is_refused_without_a_mission_and_accepted_with_one() -> None:
    h = ready()
    d = h.tick(Start())
    assert d.refusals == ("start refused: no mission loaded",) and d.state is FlightState.READY
    d = h.tick(LoadPlan(PLAN), Start())
    assert d.state is FlightState.ENGAGING and d.stream


def test_that_setpoints_stream_for_the_prestream_time_before_arm_and_offboard_are_requested() -> None:
    h = ready()
    h.tick(LoadPlan(PLAN), Start())
    t_start = h.t - DT
    d = h.run_until(FlightState.TAKEOFF)
    first_request_at = next(i for i, x in enumerate(h.log) if x.requests)
    streamed_before = [x.stream for x in h.log[first_request_at - int(1.0 / DT) : first_request_at]]
    assert all(streamed_before), "setpoints must already stream for >= 1 s"
    assert h.log[first_request_at].requests == (Request.ARM,)
    assert (first_request_at * DT) - t_start >= h.params.prestream_s - 1e-9
    assert h.vehicle.requests_seen[:2] == [Request.ARM, Request.OFFBOARD]
    assert d.reset_controller


def test_that_the_reference_starts_at_the_current_estimate_when_offboard_engages() -> None:
    h = ready()
    h.vehicle.position = np.array([0.3, -0.2, 0.0])
    h.tick(LoadPlan(PLAN), Start())
    d = h.run_until(FlightState.TAKEOFF)
    assert d.reference is not None
    assert np.allclose(d.reference.sample(h.t - DT).position_m, [0.3, -0.2, 0.0])
    assert np.allclose(d.reference.sample(h.t - DT).velocity_m_s, 0.0)


def test_that_a_whole_flight_takes_off_flies_the_route_lands_and_is_done() -> None:
    h = ready()
    h.tick(LoadPlan(PLAN), Start())
    h.run_until(FlightState.ROUTE)
    assert np.allclose(h.vehicle.position, [1.0, 0.0, 1.0], atol=1e-6)
    h.run_until(FlightState.LANDING)
    d = h.tick()
    assert Request.LAND in d.requests and d.stream, "the hold streams until PX4 confirms LAND"
    d = h.tick()
    assert h.vehicle.mode == MODE_LAND and not d.stream, "once PX4 is in LAND no setpoints are sent"
    d = h.run_until(FlightState.DONE)
    assert h.state.flights_completed == 1 and h.state.last_outcome == "route complete"
    # A second flight can start from DONE.
    assert h.tick(Start()).state is FlightState.ENGAGING


def test_that_leaving_offboard_hands_over_and_offboard_is_never_requested_again() -> None:
    h = ready()
    h.tick(LoadPlan(PLAN), Start())
    h.run_until(FlightState.ROUTE)
    h.vehicle.mode = "POSCTL"  # the pilot takes over
    d = h.tick()
    assert d.state is FlightState.FAILSAFE and not d.stream
    n_offboard = h.vehicle.requests_seen.count(Request.OFFBOARD)
    for _ in range(500):
        d = h.tick()
        assert not d.stream
    assert h.vehicle.requests_seen.count(Request.OFFBOARD) == n_offboard


@pytest.mark.parametrize(
    ("action", "expected"),
    [(FailsafeAction.LAND, FlightState.LANDING), (FailsafeAction.STOP_STREAMING, FlightState.FAILSAFE)],
)
@pytest.mark.parametrize("fault", ["fix", "estimator", "geofence", "abort"])
def test_that_each_failsafe_ends_the_flight_with_the_configured_action(
    action: FailsafeAction, expected: FlightState, fault: str
) -> None:
    h = ready()
    h.params = replace(h.params, failsafe_action=action)
    h.tick(LoadPlan(PLAN), Start())
    h.run_until(FlightState.ROUTE)
    commands: tuple[Command, ...] = ()
    if fault == "fix":
        h.fix_age_s = 3.0
    elif fault == "estimator":
        h.estimator_ok, h.estimator_problem = False, "position sigma 0.200 m > 0.15"
    elif fault == "geofence":
        h.vehicle.position = np.array([5.0, 0.0, 1.0])
    else:
        commands = (Abort(),)
    d = h.tick(*commands)
    assert d.state is expected
    assert any("failsafe" in e for e in d.events)
    if fault == "estimator":  # the reason names what is wrong with the estimate
        assert any("estimator unhealthy (position sigma 0.200 m > 0.15)" in e for e in d.events), d.events
    if expected is FlightState.FAILSAFE:
        assert not d.stream
    else:
        assert Request.LAND in d.requests


def test_that_a_short_camera_gap_is_ridden_through() -> None:
    h = ready()
    h.tick(LoadPlan(PLAN), Start())
    h.run_until(FlightState.ROUTE)
    h.fix_age_s = 2.0  # below max_fix_age_s = 2.5
    for _ in range(50):
        assert h.tick().state is FlightState.ROUTE


def test_that_a_lost_link_stops_streaming() -> None:
    h = ready()
    h.tick(LoadPlan(PLAN), Start())
    h.run_until(FlightState.ROUTE)
    h.link_ok = False
    d = h.tick()
    assert d.state is FlightState.FAILSAFE and not d.stream


def test_that_shutdown_while_airborne_lands_first_and_only_then_may_exit() -> None:
    h = ready()
    h.tick(LoadPlan(PLAN), Start())
    h.run_until(FlightState.ROUTE)
    d = h.tick(Shutdown())
    assert d.state is FlightState.LANDING and not d.may_exit
    while not d.may_exit:
        d = h.tick()
        assert h.t < 100
    assert not h.vehicle.armed and h.vehicle.landed


def test_that_shutdown_on_the_ground_may_exit_at_once() -> None:
    h = ready()
    assert h.tick(Shutdown()).may_exit


def test_that_in_pilot_mode_nothing_is_requested_and_the_pilot_switch_engages() -> None:
    h = ready()
    h.params = replace(h.params, engage=EngageMode.PILOT)
    h.vehicle.armed, h.vehicle.landed = True, False  # the pilot took off in POSCTL
    h.vehicle.mode = "POSCTL"
    h.vehicle.position = np.array([0.5, 0.5, 0.8])
    h.tick(LoadPlan(PLAN), Start())
    for _ in range(1000):
        d = h.tick()
        assert d.stream and not d.requests and d.state is FlightState.ENGAGING
    h.vehicle.mode = MODE_OFFBOARD
    d = h.tick()
    assert d.state is FlightState.TAKEOFF and d.reset_controller
    assert np.allclose(d.reference.sample(h.t - DT).position_m, [0.5, 0.5, 0.8])


def test_that_land_requests_are_retried_and_bounded() -> None:
    h = ready()
    h.tick(LoadPlan(PLAN), Start())
    h.run_until(FlightState.ROUTE)
    h.vehicle.apply = lambda decision: None  # type: ignore[method-assign] # PX4 ignores us
    h.tick(Land())
    for _ in range(int(10.0 / DT)):
        h.tick()
    sent = sum(d.requests.count(Request.LAND) for d in h.log)
    assert sent == h.params.max_requests or h.state.flight is FlightState.FAILSAFE
    assert 2 <= sent <= h.params.max_requests


def test_that_abort_before_offboard_goes_back_to_ready_without_streaming() -> None:
    h = ready()
    h.tick(LoadPlan(PLAN), Start())
    d = h.tick(Abort())
    assert d.state is FlightState.READY and not d.stream
