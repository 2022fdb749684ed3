"""The mission executive as a pure state machine, driven against the embedded PX4-like vehicle.

The vehicle is :class:`companion.sim.vehicle.SimulatedVehicle` stepped in-process: PX4's rules apply
(OFFBOARD only with setpoints streaming, no arming in LAND, the land detector, auto-disarm), and it flies
the executive's reference through the full-order law on its true state (the estimator is not under test
here: the observation's position is the truth plus ``estimate_offset_m``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from companion import frames
from companion.config import control_law, load_config, thrust_map
from companion.control.command import ControlLaw
from companion.control.thrust import ThrustMap
from companion.executive import (
    MODE_LAND,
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
from companion.link import px4
from companion.link.telemetry import LandedState
from companion.planning.reference import HoverReference
from companion.sim.scenarios import load_scenario
from companion.sim.vehicle import SimulatedVehicle, VehicleSimConfig
from companion.state import EUL, EUL_RATE, POS, VEL, VehicleState

DT = 0.01
PHYSICS_STEPS = 3  # 300 Hz
PLAN = Plan(
    "square", HoverReference((1.0, 0.0, 1.0), 5.0), geofence_min_m=(-1, -1, 0), geofence_max_m=(3, 3, 3)
)


@dataclass
class Px4Vehicle:
    """The embedded PX4-like vehicle, answering the executive's requests and flying its setpoints."""

    sim: SimulatedVehicle
    law: ControlLaw
    thrust: ThrustMap
    #: PX4 ignores us (commands lost on the link).
    deaf: bool = False
    requests_seen: list[Request] = field(default_factory=list)

    @classmethod
    def create(cls, **sim_options: object) -> Px4Vehicle:
        config = load_config()
        options = {"physics_rate_hz": PHYSICS_STEPS / DT, "rc_available": True, **sim_options}
        sim = SimulatedVehicle(load_scenario("paper-fig4"), VehicleSimConfig(**options))  # type: ignore[arg-type]
        return cls(sim, control_law(config), thrust_map(config))

    def command(self, cmd: px4.CommandLong) -> int:
        """Send a COMMAND_LONG as the link would; return PX4's MAV_RESULT."""
        replies = self.sim.handle(cmd.message(1, 1))
        return int(replies[0].result) if replies else -1

    @property
    def mode(self) -> str:
        mode = px4.mode_of_heartbeat(self.sim.heartbeat())
        return mode.name if mode is not None else "NONE"

    @property
    def armed(self) -> bool:
        return bool(self.sim.armed)

    @property
    def landed(self) -> bool:
        return self.sim.landed_state() is LandedState.ON_GROUND

    @property
    def position(self) -> np.ndarray:
        return frames.ned_to_enu(self.sim.x[POS])

    def true_state(self, t_s: float) -> VehicleState:
        x = self.sim.x
        euler = frames.euler_ned_to_enu(x[EUL])
        rates = frames.euler_rates_from_body_rates(
            euler, frames.frd_to_flu(frames.body_rates_from_euler_rates(x[EUL], x[EUL_RATE]))
        )
        return VehicleState(t_s, frames.ned_to_enu(x[POS]), frames.ned_to_enu(x[VEL]), euler, rates)

    def apply(self, decision: Decision, t_s: float) -> None:
        for r in decision.requests:
            self.requests_seen.append(r)
            if self.deaf:
                continue
            if r is Request.ARM:
                self.command(px4.arm_command(True))
            elif r is Request.OFFBOARD:
                self.command(px4.set_mode_command(px4.OFFBOARD))
            else:
                self.command(px4.land_command())
        if decision.stream and decision.reference is not None:
            ref = decision.reference.sample(t_s + self.law.lookahead_s)
            cmd = self.law.command(self.true_state(t_s), ref)
            norm = self.thrust.normalise(cmd.thrust_n)
            self.sim.handle(px4.set_attitude_target(cmd, norm, int(t_s * 1000), 1, 1))
        for _ in range(PHYSICS_STEPS):
            self.sim.step(DT / PHYSICS_STEPS)


@dataclass
class Harness:
    params: ExecutiveParams = field(default_factory=lambda: ExecutiveParams(engage=EngageMode.AUTO))
    state: ExecutiveState = field(default_factory=ExecutiveState)
    vehicle: Px4Vehicle = field(default_factory=Px4Vehicle.create)
    t: float = 0.0
    link_ok: bool = True
    estimator_ok: bool = True
    estimator_problem: str = ""
    fix_age_s: float = 0.05
    #: The estimate's error: the observed position is the truth plus this (m, ENU).
    estimate_offset_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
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
            position_m=self.vehicle.position + self.estimate_offset_m,
            estimator_problem=self.estimator_problem,
        )
        self.state, d = step(self.state, obs, tuple(commands), self.params)
        self.vehicle.apply(d, self.t)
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
    # PX4 refuses to arm until its preflight checks pass (~2.5 s after boot): ARM is retried, and OFFBOARD is
    # asked for only once armed.
    seen = h.vehicle.requests_seen
    first_offboard = seen.index(Request.OFFBOARD)
    assert seen[0] is Request.ARM and set(seen[:first_offboard]) == {Request.ARM}
    assert d.reset_controller


def test_that_the_reference_starts_at_the_current_estimate_when_offboard_engages() -> None:
    h = Harness(vehicle=Px4Vehicle.create(start_position_m=(0.3, -0.2, 0.0)))
    h.tick()
    h.tick()
    h.tick(LoadPlan(PLAN), Start())
    d = h.run_until(FlightState.TAKEOFF)
    assert d.reference is not None
    assert np.allclose(d.reference.sample(h.t - DT).position_m, h.vehicle.position, atol=1e-9)
    assert np.allclose(h.vehicle.position, [0.3, -0.2, 0.0], atol=0.01)
    assert np.allclose(d.reference.sample(h.t - DT).velocity_m_s, 0.0)


def test_that_a_whole_flight_takes_off_flies_the_route_lands_and_is_done() -> None:
    h = ready()
    h.tick(LoadPlan(PLAN), Start())
    h.run_until(FlightState.ROUTE)
    assert np.allclose(h.vehicle.position, [1.0, 0.0, 1.0], atol=0.05)  # flown there, on PX4's rules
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
    assert h.vehicle.command(px4.set_mode_command(px4.POSCTL)) == 0  # the pilot takes over (RC)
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
        h.estimate_offset_m = np.array([4.0, 0.0, 0.0])  # the estimate puts it 1.5 m outside the fence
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
    # The pilot armed after PX4's preflight checks and flew up in POSCTL to hold 0.8 m (the sticks are not
    # modelled: the vehicle is put at 0.8 m and POSCTL entered there, holding it).
    vehicle = Px4Vehicle.create(start_position_m=(0.5, 0.5, 0.0))
    h = Harness(params=ExecutiveParams(engage=EngageMode.PILOT), vehicle=vehicle)
    for _ in range(int(3.0 / DT) * PHYSICS_STEPS):
        vehicle.sim.step(DT / PHYSICS_STEPS)
    assert vehicle.command(px4.arm_command(True)) == 0
    vehicle.sim.x[POS] = frames.enu_to_ned([0.5, 0.5, 0.8])
    assert vehicle.command(px4.set_mode_command(px4.POSCTL)) == 0
    for _ in range(int(2.0 / DT) * PHYSICS_STEPS):  # holding: the land detector sees it in the air
        vehicle.sim.step(DT / PHYSICS_STEPS)
    h.tick()
    h.tick()
    assert h.state.flight is FlightState.READY and not vehicle.landed
    h.tick(LoadPlan(PLAN), Start())
    for _ in range(1000):
        d = h.tick()
        assert d.stream and not d.requests and d.state is FlightState.ENGAGING
    assert vehicle.mode == "POSCTL"  # the stream alone never takes the vehicle
    assert vehicle.command(px4.set_mode_command(px4.OFFBOARD)) == 0  # the pilot's switch
    d = h.tick()
    assert d.state is FlightState.TAKEOFF and d.reset_controller
    assert np.allclose(d.reference.sample(h.t - DT).position_m, vehicle.position, atol=0.01)
    assert np.allclose(vehicle.position, [0.5, 0.5, 0.8], atol=0.1)


def test_that_land_requests_are_retried_and_bounded() -> None:
    h = ready()
    h.tick(LoadPlan(PLAN), Start())
    h.run_until(FlightState.ROUTE)
    h.vehicle.deaf = True  # PX4 ignores us: the LAND requests are lost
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
