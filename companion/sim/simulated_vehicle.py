"""The sans-IO simulated vehicle: SIH's physics, PX4's commander, land detector and flight modes, and the
MAVLink surface, wired together and stepped on one clock (``t_s``, seconds since boot).

``step(dt)`` runs, in PX4's order: the commander (checks, failsafes, auto-disarm), the mode's controller,
the attitude loop's pure delay (:class:`companion.dynamics.CommandDelay`), SIH's physics, the land
detector. ``handle(msg)`` answers one incoming message; ``due_messages()`` returns the telemetry whose
time has come; ``truth_message()`` builds SIH's HIL_STATE_QUATERNION. Each part is its own module:
:mod:`~companion.sim.physics`, :mod:`~companion.sim.commander` (+ :mod:`~companion.sim.failsafe`),
:mod:`~companion.sim.land_detector`, :mod:`~companion.sim.flight_modes`,
:mod:`~companion.sim.mavlink_surface`, :mod:`~companion.sim.sih_truth`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from companion import frames
from companion.dynamics import CommandDelay, PlantParams
from companion.link.codec import MavlinkMessage
from companion.link.telemetry import GeodeticOrigin, LandedState
from companion.sim.commander import Commander
from companion.sim.failsafe import NavState
from companion.sim.flight_modes import FlightModes, OffboardSetpoint
from companion.sim.land_detector import LandDetector, LandDetectorInput
from companion.sim.mavlink_surface import MavlinkSurface
from companion.sim.physics import SihPhysics
from companion.sim.px4_params import Px4Params
from companion.sim.scenarios import Scenario
from companion.sim.sensors import AttitudeEstimateError
from companion.sim.sih_truth import hil_state_quaternion, sih_origin
from companion.sim.vehicle_config import VehicleSimConfig
from companion.state import EUL, POS, VEL

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class VehicleSnapshot:
    """The simulated vehicle's truth and state at one instant (NED/FRD, SI units)."""

    t_s: float
    position_ned_m: FloatArray
    velocity_ned_m_s: FloatArray
    euler_frd_ned_rad: FloatArray
    armed: bool
    nav_state: NavState
    mode_name: str
    #: PX4's land detector's ``landed`` (what EXTENDED_SYS_STATE reports as ON_GROUND).
    landed: bool
    setpoints_received: int
    setpoints_applied: int
    failsafe_events: tuple[str, ...]
    counters: dict[str, int]


class SimulatedVehicle:
    """Sans-IO PX4-like vehicle (see the module docstring). Time ``t_s`` is seconds since boot."""

    def __init__(self, scenario: Scenario, config: VehicleSimConfig) -> None:
        self.config = config
        self.scenario = scenario
        self.vehicle = scenario.vehicle
        self.plant: PlantParams = scenario.vehicle.plant_params()
        wind_enu = scenario.wind.field()
        self.rng = np.random.default_rng(config.seed)
        #: SIH's geodetic origin (float32 parameters), where the truth's lat/lon/alt are measured from.
        self.origin: GeodeticOrigin = sih_origin(config.origin)
        self.t_s = 0.0
        x = np.zeros(12)
        x[POS] = frames.enu_to_ned(config.start_position_m)
        x[EUL] = (0.0, 0.0, float(frames.yaw_enu_to_ned(math.radians(config.start_yaw_deg))))
        self.physics = SihPhysics(self.plant, lambda t: frames.enu_to_ned(wind_enu(t)), x)
        self.params = Px4Params(config, self.vehicle.hover_thrust)
        self.commander = Commander(self.params, config, x[POS])
        self.land = LandDetector(self.params, self.vehicle.hover_thrust)
        self.flight_modes = FlightModes(
            self.plant,
            self.vehicle.hover_thrust,
            self.params,
            rc_available=config.rc_available,
            position_estimate=config.position_estimate,
            x0=x,
        )
        self._delay = CommandDelay(self.plant.attitude.delay_s, [0.0, 0.0, 0.0, x[8]])
        #: EKF2's tilt error: the attitude loop flies the estimate, ATTITUDE reports it (own random stream).
        error_rng = np.random.default_rng([config.seed, 7])
        self.attitude_error = AttitudeEstimateError(scenario.sensors.attitude, error_rng)
        self.setpoint_log: deque[tuple[float, float]] = deque(maxlen=200_000)
        self.surface = MavlinkSurface(self)

    # --- state ----------------------------------------------------------------------------------------

    @property
    def x(self) -> FloatArray:
        """Return the true state ``[p_ned, v_ned, euler FRD in NED, euler rates]`` (SI units)."""
        return self.physics.x

    @property
    def armed(self) -> bool:
        """Return whether the vehicle is armed."""
        return self.commander.armed

    @property
    def nav_state(self) -> NavState:
        """Return the navigation state PX4 flies (the failsafe's while one acts)."""
        return self.commander.nav_state

    @property
    def landed(self) -> bool:
        """Return the land detector's ``landed``."""
        return self.land.landed

    @property
    def grounded(self) -> bool:
        """Return whether the vehicle is in SIH's ground contact."""
        return self.physics.grounded

    @property
    def home_ned(self) -> FloatArray:
        """Return the home position (NED, m): set at arming and at take-off, as PX4 does."""
        return self.commander.home_ned

    @property
    def offboard_setpoint(self) -> OffboardSetpoint | None:
        """Return the attitude setpoint OFFBOARD flies (the last one received in OFFBOARD)."""
        return self.flight_modes.offboard_setpoint

    @property
    def failsafe_events(self) -> list[str]:
        """Return the mode changes PX4 made by itself and the disarms, oldest first."""
        return self.commander.events

    @property
    def setpoints_received(self) -> int:
        """Return how many SET_ATTITUDE_TARGET were taken as offboard signal."""
        return self.surface.setpoints_received

    @property
    def setpoints_applied(self) -> int:
        """Return how many attitude setpoints were taken for flight (received in OFFBOARD)."""
        return self.surface.setpoints_applied

    @property
    def rate_setpoints_ignored(self) -> int:
        """Return how many body-rate-only setpoints arrived (they keep OFFBOARD alive, are not flown)."""
        return self.surface.rate_setpoints_ignored

    @property
    def counters(self) -> dict[str, int]:
        """Return the command and mode-change counters."""
        return {**self.surface.counters, "mode_changes": self.commander.mode_changes}

    @property
    def intervals_s(self) -> dict[int, float]:
        """Return the stream intervals by message id, s (inf: stopped)."""
        return self.surface.intervals_s

    @property
    def truth_interval_s(self) -> float:
        """Return the HIL_STATE_QUATERNION interval on the truth socket, s."""
        return self.surface.truth_interval_s

    # --- stepping -------------------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        """Advance the vehicle by ``dt_s``: commander, mode control, delay, physics, land detector."""
        t = self.t_s
        c = self.commander
        c.update(t, self.land.landed, self.physics.x[POS])
        cmd = self.flight_modes.command(dt_s, c.nav_state, c.armed, self.physics.x, self.land, c.home_ned)
        self._delay.push(t, cmd.u)
        u = self._delay.applied(t).copy()
        self.attitude_error.step(dt_s)
        # PX4's attitude controller drives its estimate (truth + error) to the command: the truth lands short.
        u[1:3] -= self.attitude_error.value_rad
        if not c.armed or c.nav_state is NavState.TERMINATION:
            u[0] = 0.0
        self.physics.step(t, dt_s, u, torque=u[0] > 0.0)
        self.t_s = t + dt_s
        x = self.physics.x
        self.land.update(
            LandDetectorInput(
                t_s=self.t_s,
                armed=c.armed,
                thrust=cmd.thrust if c.armed else 0.0,
                climb_rate_control=cmd.climb_rate_control,
                velocity_setpoint_down_m_s=cmd.velocity_setpoint_down_m_s,
                velocity_down_m_s=float(x[5]),
                speed_horizontal_m_s=math.hypot(float(x[3]), float(x[4])),
                body_rate_xy_rad_s=_roll_pitch_rate(x),
                specific_force_m_s2=float(np.linalg.norm(self.physics.specific_force_ned())),
                height_m=-float(x[2]),
            )
        )

    # --- requests (what the MAVLink surface asks of the autopilot) -----------------------------------------

    def request_mode(self, state: NavState) -> int:
        """Return the MAV_RESULT of a mode change request, applying it when accepted (PX4 commander)."""
        return self.commander.request_mode(self.t_s, state)

    def request_arm(self, arm: bool, forced: bool) -> int:
        """Return the MAV_RESULT of an arm/disarm request (refused: TEMPORARILY_REJECTED, as PX4)."""
        return self.commander.request_arm(
            self.t_s, arm, forced, self.land.landed, self.land.maybe_landed, self.physics.x[POS]
        )

    def landed_state(self) -> LandedState:
        """Return MAV_LANDED_STATE as PX4's EXTENDED_SYS_STATE reports it (land detector, Land/Return)."""
        if self.land.landed:
            return LandedState.ON_GROUND
        if self.nav_state is NavState.AUTO_LAND or self.flight_modes.rtl_landing:
            return LandedState.LANDING
        return LandedState.IN_AIR

    # --- MAVLink ------------------------------------------------------------------------------------------

    def handle(self, msg: MavlinkMessage) -> list[MavlinkMessage]:
        """Return the replies to one incoming message (and apply its effect)."""
        return self.surface.handle(msg)

    def due_messages(self) -> list[MavlinkMessage]:
        """Return the streamed messages whose time has come (PX4 onboard rates or SET_MESSAGE_INTERVAL)."""
        return self.surface.due_messages()

    def heartbeat(self) -> MavlinkMessage:
        """Return the vehicle's HEARTBEAT (quadrotor, PX4 autopilot, custom mode, flags, MAV_STATE)."""
        return self.surface.heartbeat()

    def set_message_interval(self, msg_id: int, interval_us: float) -> int:
        """Return the MAV_RESULT of SET_MESSAGE_INTERVAL on the main link (0: default, -1: stop)."""
        return self.surface.set_message_interval(msg_id, interval_us)

    def set_truth_interval(self, interval_us: float) -> int:
        """Return the MAV_RESULT of SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION on the truth socket."""
        return self.surface.set_truth_interval(interval_us)

    def truth_message(self) -> MavlinkMessage:
        """Return HIL_STATE_QUATERNION as PX4's SIH display link fills it (:mod:`companion.sim.sih_truth`)."""
        return hil_state_quaternion(self.physics.x, self.physics.accel_ned, self.origin)

    def snapshot(self, counters: dict[str, int] | None = None) -> VehicleSnapshot:
        """Return the vehicle's truth and state now."""
        x = self.physics.x
        return VehicleSnapshot(
            t_s=self.t_s,
            position_ned_m=x[POS].copy(),
            velocity_ned_m_s=x[VEL].copy(),
            euler_frd_ned_rad=x[EUL].copy(),
            armed=self.armed,
            nav_state=self.nav_state,
            mode_name=self.nav_state.mode.name,
            landed=self.landed,
            setpoints_received=self.setpoints_received,
            setpoints_applied=self.setpoints_applied,
            failsafe_events=tuple(self.failsafe_events),
            counters={**self.counters, **(counters or {})},
        )


def _roll_pitch_rate(x: FloatArray) -> float:
    """Return |(p, q)| of the body rates, rad/s, from the Euler angles and rates (Z-Y-X kinematics)."""
    roll, pitch = float(x[6]), float(x[7])
    droll, dpitch, dyaw = float(x[9]), float(x[10]), float(x[11])
    p = droll - math.sin(pitch) * dyaw
    q = math.cos(roll) * dpitch + math.sin(roll) * math.cos(pitch) * dyaw
    return math.hypot(p, q)
