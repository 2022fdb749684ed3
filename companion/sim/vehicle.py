"""The embedded simulated vehicle: a PX4-flavoured MAVLink peer that flies the plant of eq. 1-2 in NED.

It stands in for PX4 SITL (v1.16, SIH quad) on loopback UDP, so that the daemon, MAVSDK or QGroundControl
can be pointed at it with only the connection string changed. Three layers:

* :class:`SimulatedVehicle` (sans-IO): physics, modes and MAVLink semantics. ``step(dt)`` advances the
  plant; ``handle(msg)`` answers one incoming message; ``due_messages()`` returns the telemetry whose time
  has come; ``truth_message()`` builds SIH's HIL_STATE_QUATERNION.
* :class:`VehicleSimServer` (asyncio): the sockets and the real-time loop (absolute deadlines at
  ``physics_rate_hz``, catching up after a stall).
* :class:`VehicleSimThread`: the server on its own event loop in a thread, for tests and for
  ``companion sim`` (``start()`` returns once the sockets are bound, ``stop()`` joins).

What it models (each from PX4's source, see docs in the functions):

* physics: :func:`companion.dynamics.plant_derivative_ned` (eq. 1 with drag, eq. 2 attitude loop) by RK4
  at ``physics_rate_hz`` (>= 250 Hz), the attitude loop's pure delay (:class:`CommandDelay`), the true
  thrust map ``u1 = thrust / hover_thrust * m g``, wind from the scenario (ENU -> NED), ground contact at
  down = 0 (SIH's "fake ground": the vehicle stops on impact and cannot sink), landed state after 1 s on
  the ground, seeded sensor noise on the attitude/IMU/position streams;
* modes: boots disarmed in AUTO.LOITER; MANUAL/ALTCTL/POSCTL/STABILIZED need RC (refused without);
  OFFBOARD needs a setpoint stream (below); AUTO.LOITER holds position, AUTO.LAND descends at
  MPC_LAND_SPEED (Descend without a position estimate), AUTO.RTL flies to home then lands; auto-disarm
  COM_DISARM_LAND after landing and COM_DISARM_PRFLT after arming without taking off;
* offboard: SET_ATTITUDE_TARGET is read like PX4 v1.16's mavlink receiver (attitude whenever bit 7 is
  clear; a body-rate setpoint when the attitude is ignored, which this vehicle counts and does not fly);
  it acts only in OFFBOARD and only when MAV_FWDEXTSP = 1. OFFBOARD is accepted when the last setpoint is
  younger than COM_OF_LOSS_T (PX4's offboardCheck) *and* setpoints have streamed without a gap > 0.5 s
  for ``offboard_prestream_s`` (default 1 s, the PX4 docs' rule; 0 gives exactly PX4's check); refused
  with MAV_RESULT_TEMPORARILY_REJECTED like PX4's commander. After COM_OF_LOSS_T without setpoints it
  takes COM_OBL_RC_ACT through :mod:`companion.sim.failsafe`;
* link: MAVLink 2 (optionally signed), answers the first peer that talks to it, streams at PX4's
  onboard-link rates, honours SET_MESSAGE_INTERVAL, COMMAND_ACK for every COMMAND_LONG, AUTOPILOT_VERSION,
  PARAM_*, TIMESYNC;
* truth: HIL_STATE_QUATERNION exactly as PX4's SIH display link sends it (px4-rc.mavlink: its own
  socket, to 127.0.0.1:19410 at 25 Hz, ``time_usec = 0``, lat/lon from MapProjection::reproject as
  int32 1e-7 deg, alt mm, velocity cm/s, accelerations truncated to int); SET_MESSAGE_INTERVAL from that
  socket raises it (up to ``truth_max_rate_hz``, ~100 Hz as measured on SITL).
"""

from __future__ import annotations

import asyncio
import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import msgspec
import numpy as np
import numpy.typing as npt

from companion import frames
from companion.config import GeodeticOriginConfig, Positive, Section, Vec3
from companion.dynamics import CommandDelay, PlantParams, plant_derivative_ned, rk4_step
from companion.link import px4
from companion.link.codec import MavlinkCodec, MavlinkMessage, dialect, load_signing_key
from companion.link.telemetry import GeodeticOrigin, LandedState, reproject_to_geodetic
from companion.log import get_logger
from companion.sim.failsafe import NavState, mode_can_run, offboard_loss_state
from companion.sim.scenarios import Scenario
from companion.state import EUL, EUL_RATE, POS, VEL

FloatArray = npt.NDArray[np.float64]

NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]
Port = Annotated[int, msgspec.Meta(ge=0, le=65535)]


class VehicleSimConfig(Section, frozen=True):
    """Options of the simulated vehicle itself (the plant, wind and noise come from a scenario)."""

    #: Where the vehicle listens (PX4 SITL's offboard link: 14580) and first sends to (14540).
    bind_host: str = "127.0.0.1"
    port: Port = 14580
    companion_host: str = "127.0.0.1"
    companion_port: Port = 14540
    #: SIH's display link: local port 19450, sending HIL_STATE_QUATERNION to 19410.
    truth_enabled: bool = True
    truth_port: Port = 19450
    truth_remote_host: str = "127.0.0.1"
    truth_remote_port: Port = 19410
    truth_rate_hz: Annotated[float, msgspec.Meta(ge=0.0, le=1000.0)] = 25.0
    truth_max_rate_hz: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 100.0
    physics_rate_hz: Annotated[float, msgspec.Meta(ge=250.0, le=2000.0)] = 250.0
    system_id: Annotated[int, msgspec.Meta(ge=1, le=255)] = 1
    component_id: Annotated[int, msgspec.Meta(ge=1, le=255)] = 1
    #: PX4 parameters (same names, lower case).
    com_of_loss_t: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 1.0
    com_obl_rc_act: Annotated[int, msgspec.Meta(ge=0, le=7)] = 0
    com_disarm_land: NonNegative = 2.0
    com_disarm_prflt: NonNegative = 10.0
    mpc_land_speed: Positive = 0.7
    mav_fwdextsp: bool = True
    #: Continuous setpoint stream required before OFFBOARD is accepted, s (0: PX4's check exactly).
    offboard_prestream_s: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 1.0
    rc_available: bool = False
    position_estimate: bool = True
    signing_key_file: str = ""
    seed: int = 0
    start_position_m: Vec3 = (0.0, 0.0, 0.0)
    start_yaw_deg: float = 0.0
    origin: GeodeticOriginConfig = GeodeticOriginConfig()


#: PX4's onboard-link default rates (mavlink_main.cpp, MAVLINK_MODE_ONBOARD), Hz.
ONBOARD_STREAM_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "HIGHRES_IMU": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "ODOMETRY": 30.0,
    "TIMESYNC": 10.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
}

_LAND_DETECT_S = 1.0
_SETPOINT_GAP_S = 0.5
_MAX_TILT_RAD = math.radians(35.0)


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
    landed: bool
    setpoints_received: int
    setpoints_applied: int
    failsafe_events: tuple[str, ...]
    counters: dict[str, int]


@dataclass
class _Setpoint:
    t_s: float
    q: tuple[float, float, float, float]
    thrust: float
    type_mask: int


@dataclass
class _Params:
    """Parameters exposed over PARAM_* (PX4 names); ints travel bytewise in the float field, as PX4 does."""

    values: dict[str, float | int] = field(default_factory=dict)

    def encode(self, name: str) -> tuple[float, int]:
        v = self.values[name]
        if isinstance(v, int):
            return struct.unpack("<f", struct.pack("<i", v))[0], dialect.MAV_PARAM_TYPE_INT32
        return float(v), dialect.MAV_PARAM_TYPE_REAL32


class SimulatedVehicle:
    """Sans-IO PX4-like vehicle (see the module docstring). Time ``t_s`` is seconds since boot."""

    def __init__(self, scenario: Scenario, config: VehicleSimConfig) -> None:
        self.config = config
        self.scenario = scenario
        self.vehicle = scenario.vehicle
        self.plant: PlantParams = scenario.vehicle.plant_params()
        wind_enu = scenario.wind.field()
        self._wind_ned = lambda t: frames.enu_to_ned(wind_enu(t))
        self.rng = np.random.default_rng(config.seed)
        self.origin = GeodeticOrigin(
            config.origin.latitude_deg, config.origin.longitude_deg, config.origin.altitude_m
        )
        self.t_s = 0.0
        x = np.zeros(12)
        x[POS] = frames.enu_to_ned(config.start_position_m)
        x[EUL] = (0.0, 0.0, float(frames.yaw_enu_to_ned(math.radians(config.start_yaw_deg))))
        self.x = x
        self.home_ned = x[POS].copy()
        self._delay = CommandDelay(self.plant.attitude.delay_s, [0.0, 0.0, 0.0, x[8]])
        self.armed = False
        self.nav_state = NavState.AUTO_LOITER
        self.grounded = x[2] >= -1e-6
        self._grounded_since = 0.0 if self.grounded else math.inf
        self.landed = self.grounded
        self._armed_at = -math.inf
        self._taken_off_since_arming = False
        self._hold_ned = x[POS].copy()
        self._hold_yaw = x[8]
        self._setpoint: _Setpoint | None = None
        self._stream_start_s = -math.inf
        self._last_setpoint_s = -math.inf
        self.setpoints_received = 0
        self.setpoints_applied = 0
        self.rate_setpoints_ignored = 0
        self.setpoint_log: deque[tuple[float, float]] = deque(maxlen=200_000)
        self.failsafe_events: list[str] = []
        self._u1 = 0.0
        self._accel_ned = np.zeros(3)
        self.params = _Params(
            {
                "COM_OF_LOSS_T": float(config.com_of_loss_t),
                "COM_OBL_RC_ACT": int(config.com_obl_rc_act),
                "COM_DISARM_LAND": float(config.com_disarm_land),
                "COM_DISARM_PRFLT": float(config.com_disarm_prflt),
                "MPC_LAND_SPEED": float(config.mpc_land_speed),
                "MPC_THR_HOVER": float(self.vehicle.hover_thrust),
                "MAV_FWDEXTSP": int(config.mav_fwdextsp),
                "MAV_SYS_ID": int(config.system_id),
                "MAV_COMP_ID": int(config.component_id),
                "SYS_HITL": 0,
                "SYS_AUTOSTART": 10040,
            }
        )
        self.intervals_s: dict[int, float] = {}
        self._next_due: dict[int, float] = {}
        for name, rate in ONBOARD_STREAM_RATES_HZ.items():
            msg_id = getattr(dialect, f"MAVLINK_MSG_ID_{name}")
            self.intervals_s[msg_id] = 1.0 / rate
            self._next_due[msg_id] = 0.0
        self.truth_interval_s = 1.0 / config.truth_rate_hz if config.truth_rate_hz > 0 else math.inf
        self.counters: dict[str, int] = {"commands": 0, "commands_rejected": 0, "mode_changes": 0}
        sensors = scenario.sensors
        self._att_sigma = math.radians(sensors.attitude.sigma_deg)
        self._rate_sigma = sensors.attitude.rate_sigma_rad_s
        self._acc_sigma = sensors.accel_sigma_m_s2
        self._pos_sigma = sensors.state_noise.position_m
        self._vel_sigma = sensors.state_noise.velocity_m_s

    # --- parameters -----------------------------------------------------------------------------------

    def _param(self, name: str) -> float:
        return float(self.params.values[name])

    # --- physics ---------------------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        """Advance the vehicle by ``dt_s`` (one RK4 physics step plus the mode logic)."""
        t = self.t_s
        self._update_modes(t)
        u_cmd = self._control(t)
        self._delay.push(t, u_cmd)
        u = self._delay.applied(t)
        if not self.armed or self.nav_state is NavState.TERMINATION:
            u = np.array([0.0, u[1], u[2], u[3]])
        self._u1 = float(u[0])

        def f(tt: float, xx: FloatArray) -> FloatArray:
            return plant_derivative_ned(tt, xx, u, self.plant, self._wind_ned)

        x_new = rk4_step(f, t, self.x, dt_s)
        # SIH's "fake ground" at down = 0: the ground cancels any downward net force and stops the vehicle.
        if x_new[2] >= 0.0:
            acc_down = f(t + dt_s, x_new)[5]
            if acc_down >= 0.0 or x_new[5] > 0.0:
                x_new[2] = 0.0
                x_new[VEL] = 0.0
                x_new[6:8] = 0.0
                x_new[9:11] = 0.0
                x_new[11] = 0.0
                if not self.grounded:
                    self._grounded_since = t + dt_s
                self.grounded = True
            else:
                self.grounded = False
        else:
            self.grounded = False
        if not self.grounded:
            self._grounded_since = math.inf
            if self.armed:
                self._taken_off_since_arming = True
        self._accel_ned = (x_new[VEL] - self.x[VEL]) / dt_s
        self.x = x_new
        self.t_s = t + dt_s
        self.landed = self.grounded and self.t_s - self._grounded_since >= _LAND_DETECT_S
        self._auto_disarm()

    def _auto_disarm(self) -> None:
        if not self.armed:
            return
        t = self.t_s
        if self._taken_off_since_arming:
            if self.landed and t - (self._grounded_since + _LAND_DETECT_S) >= self._param("COM_DISARM_LAND"):
                self._disarm("landing")
        elif self._param("COM_DISARM_PRFLT") > 0 and t - self._armed_at >= self._param("COM_DISARM_PRFLT"):
            self._disarm("auto preflight disarming")

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.failsafe_events.append(f"disarmed: {reason}")

    # --- controllers (PX4's own flight modes, simplified) -------------------------------------------------

    def _control(self, t: float) -> FloatArray:
        """Return the commanded [u1_N, roll, pitch, yaw] (FRD in NED) of the current mode."""
        m, g = self.plant.mass_kg, self.plant.gravity_m_s2
        yaw_now = float(self.x[8])
        if not self.armed:
            return np.array([0.0, 0.0, 0.0, yaw_now])
        state = self.nav_state
        if state is NavState.OFFBOARD:
            sp = self._setpoint
            if sp is None:
                return np.array([0.0, 0.0, 0.0, yaw_now])
            euler = frames.euler_from_quaternion(np.asarray(sp.q))
            thrust_n = sp.thrust / self.vehicle.hover_thrust * m * g
            return np.array([thrust_n, euler[0], euler[1], euler[2]])
        if self.landed and state not in (NavState.MANUAL, NavState.STAB):
            # PX4 keeps the motors at idle while landed in the position-controlled modes.
            return np.array([0.0, 0.0, 0.0, yaw_now])
        if state in (NavState.MANUAL, NavState.STAB):
            # Centred sticks: level attitude, hover throttle.
            return np.array([m * g, 0.0, 0.0, self._hold_yaw])
        hold_xy = self.config.position_estimate and state is not NavState.DESCEND
        v_down_sp: float | None = None
        target = self._hold_ned.copy()
        if state in (NavState.AUTO_LAND, NavState.DESCEND):
            v_down_sp = self._param("MPC_LAND_SPEED")
        elif state is NavState.AUTO_RTL:
            target[0:2] = self.home_ned[0:2]
            if np.linalg.norm(self.x[0:2] - self.home_ned[0:2]) < 0.5:
                self._set_nav(NavState.AUTO_LAND, "RTL reached home")
        elif state is NavState.ALTCTL:
            hold_xy = False
        return self._position_control(target, v_down_sp, hold_xy)

    def _position_control(self, target_ned: FloatArray, v_down_sp: float | None, hold_xy: bool) -> FloatArray:
        m, g = self.plant.mass_kg, self.plant.gravity_m_s2
        p, v = self.x[POS], self.x[VEL]
        a = np.zeros(3)
        if hold_xy:
            a[0:2] = 1.5 * (target_ned[0:2] - p[0:2]) - 2.0 * v[0:2]
        else:
            a[0:2] = -2.0 * v[0:2] if self.config.position_estimate else 0.0
        n = float(np.linalg.norm(a[0:2]))
        if n > 3.0:
            a[0:2] *= 3.0 / n
        if v_down_sp is None:
            a[2] = 2.0 * (target_ned[2] - p[2]) - 3.0 * v[2]
        else:
            a[2] = 3.0 * (v_down_sp - v[2])
        a[2] = min(max(a[2], -4.0), 4.0)
        # Cancel the linear drag (PX4's velocity controller does it with its integrator).
        a += (self.plant.drag_n_per_m_s / m) * v
        # Body z (FRD, down) must oppose the specific force a - g e_down (eq. 1 in NED).
        b = -(a - np.array([0.0, 0.0, g]))
        u1 = m * float(np.linalg.norm(b))
        yaw = self._hold_yaw
        cy, sy = math.cos(yaw), math.sin(yaw)
        bx = cy * b[0] + sy * b[1]
        by = -sy * b[0] + cy * b[1]
        norm = float(np.linalg.norm(b))
        roll = math.asin(min(max(-by / norm, -1.0), 1.0))
        pitch = math.atan2(bx, b[2])
        roll = min(max(roll, -_MAX_TILT_RAD), _MAX_TILT_RAD)
        pitch = min(max(pitch, -_MAX_TILT_RAD), _MAX_TILT_RAD)
        return np.array([u1, roll, pitch, yaw])

    # --- modes --------------------------------------------------------------------------------------------

    def _offboard_signal(self, t: float) -> bool:
        if t - self._last_setpoint_s > self._param("COM_OF_LOSS_T"):
            return False
        return t - self._stream_start_s >= self.config.offboard_prestream_s

    def _set_nav(self, state: NavState, reason: str = "") -> None:
        if state is self.nav_state:
            return
        # PX4 lands where LAND was commanded (AUTO.LAND holds the position at the switch), not at the last
        # Hold point: without AUTO_LAND here the vehicle flew back towards its take-off spot while landing.
        if state in (
            NavState.AUTO_LOITER,
            NavState.POSCTL,
            NavState.ALTCTL,
            NavState.AUTO_RTL,
            NavState.AUTO_LAND,
        ):
            self._hold_ned = self.x[POS].copy()
        self._hold_yaw = float(self.x[8])
        self.nav_state = state
        self.counters["mode_changes"] += 1
        if reason:
            self.failsafe_events.append(f"{reason} -> {state.mode.name}")

    def _update_modes(self, t: float) -> None:
        lost = t - self._last_setpoint_s > self._param("COM_OF_LOSS_T")
        if self.nav_state is NavState.OFFBOARD and self.armed and lost:
            act = int(self._param("COM_OBL_RC_ACT"))
            target = offboard_loss_state(
                act,
                rc_available=self.config.rc_available,
                position_estimate=self.config.position_estimate,
            )
            if target is None:
                self._disarm("offboard loss (COM_OBL_RC_ACT = Disarm)")
            else:
                self._set_nav(target, "offboard loss")
        if self.nav_state is NavState.AUTO_LOITER and self.armed and not self.config.position_estimate:
            self._set_nav(NavState.DESCEND, "Hold without position estimate")

    def request_mode(self, state: NavState) -> int:
        """Return the MAV_RESULT of a mode change request, applying it when accepted (PX4 commander)."""
        t = self.t_s
        if state is NavState.OFFBOARD:
            ok = self._offboard_signal(t)
        elif state in (NavState.AUTO_LAND, NavState.DESCEND):
            ok = True
            if not self.config.position_estimate:
                state = NavState.DESCEND
        else:
            ok = mode_can_run(
                state, rc_available=self.config.rc_available, position_estimate=self.config.position_estimate
            )
        if not ok:
            return int(dialect.MAV_RESULT_TEMPORARILY_REJECTED)
        self._set_nav(state)
        return int(dialect.MAV_RESULT_ACCEPTED)

    def request_arm(self, arm: bool, forced: bool) -> int:
        """Return the MAV_RESULT of an arm/disarm request (PX4: refused -> TEMPORARILY_REJECTED)."""
        if arm:
            if self.armed:
                return int(dialect.MAV_RESULT_ACCEPTED)
            # mode_req_prevent_arming: PX4 does not arm in Land, Descend, Return or Termination.
            if not forced and self.nav_state in (
                NavState.AUTO_LAND,
                NavState.DESCEND,
                NavState.AUTO_RTL,
                NavState.TERMINATION,
            ):
                return int(dialect.MAV_RESULT_TEMPORARILY_REJECTED)
            self.armed = True
            self._armed_at = self.t_s
            self._taken_off_since_arming = False
            self.home_ned = self.x[POS].copy()
            return int(dialect.MAV_RESULT_ACCEPTED)
        if not self.armed:
            return int(dialect.MAV_RESULT_ACCEPTED)
        if not (self.landed or self.grounded or forced):
            return int(dialect.MAV_RESULT_TEMPORARILY_REJECTED)
        self._disarm("external command")
        return int(dialect.MAV_RESULT_ACCEPTED)

    # --- incoming messages -------------------------------------------------------------------------------

    def handle(self, msg: MavlinkMessage) -> list[MavlinkMessage]:
        """Return the replies to one incoming message (and apply its effect)."""
        name = msg.get_type()
        if name == "SET_ATTITUDE_TARGET":
            self._on_attitude_target(msg)
            return []
        if name == "COMMAND_LONG":
            return self._on_command(msg)
        if name == "SET_MODE":
            mode = px4.Px4Mode.from_custom_mode(int(msg.custom_mode))
            state = _state_of_mode(mode)
            if state is not None:
                self.request_mode(state)
            return []
        if name == "TIMESYNC":
            if msg.tc1 == 0:
                return [dialect.MAVLink_timesync_message(int(self.t_s * 1e9), msg.ts1)]
            return []
        if name == "PARAM_REQUEST_LIST":
            names = list(self.params.values)
            return [self._param_value(n, i, len(names)) for i, n in enumerate(names)]
        if name == "PARAM_REQUEST_READ":
            names = list(self.params.values)
            pid = (
                msg.param_id.decode("ascii", "replace")
                if isinstance(msg.param_id, bytes)
                else str(msg.param_id)
            )
            if 0 <= msg.param_index < len(names):
                pid = names[msg.param_index]
            if pid in self.params.values:
                return [self._param_value(pid, names.index(pid), len(names))]
            return []
        if name == "PARAM_SET":
            names = list(self.params.values)
            pid = (
                msg.param_id.decode("ascii", "replace")
                if isinstance(msg.param_id, bytes)
                else str(msg.param_id)
            )
            if pid not in self.params.values:
                return []
            if isinstance(self.params.values[pid], int):
                self.params.values[pid] = struct.unpack("<i", struct.pack("<f", msg.param_value))[0]
            else:
                self.params.values[pid] = float(msg.param_value)
            return [self._param_value(pid, names.index(pid), len(names))]
        return []

    def _param_value(self, name: str, index: int, count: int) -> MavlinkMessage:
        value, ptype = self.params.encode(name)
        return dialect.MAVLink_param_value_message(name.encode("ascii"), value, ptype, count, index)

    def _on_attitude_target(self, msg: MavlinkMessage) -> None:
        if not int(self._param("MAV_FWDEXTSP")):
            return
        if msg.target_system not in (0, self.config.system_id) or msg.target_component not in (
            0,
            self.config.component_id,
        ):
            return
        values = [*msg.q, msg.thrust, msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate]
        if not all(math.isfinite(v) for v in values):
            return
        mask = int(msg.type_mask)
        attitude = not mask & dialect.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
        rates = not mask & dialect.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE and not (
            mask & dialect.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
        )
        if not attitude and not rates:
            return
        t = self.t_s
        if t - self._last_setpoint_s > _SETPOINT_GAP_S:
            self._stream_start_s = t
        self._last_setpoint_s = t
        self.setpoints_received += 1
        self.setpoint_log.append((t, float(msg.thrust)))
        if not attitude:
            # A body-rate setpoint (PX4 flies it with its rate controller; this vehicle has only eq. 2).
            self.rate_setpoints_ignored += 1
            return
        q = np.asarray(msg.q, dtype=np.float64)
        n = float(np.linalg.norm(q))
        if n < 1e-6:
            return
        q = q / n
        thrust = min(max(float(msg.thrust), 0.0), 1.0)
        if mask & dialect.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE and self._setpoint is not None:
            thrust = self._setpoint.thrust
        self._setpoint = _Setpoint(t, (float(q[0]), float(q[1]), float(q[2]), float(q[3])), thrust, mask)
        if self.nav_state is NavState.OFFBOARD:
            self.setpoints_applied += 1

    def _on_command(self, msg: MavlinkMessage) -> list[MavlinkMessage]:
        self.counters["commands"] += 1
        cmd = int(msg.command)
        if msg.target_system not in (0, self.config.system_id):
            return []
        replies: list[MavlinkMessage] = []
        result = int(dialect.MAV_RESULT_UNSUPPORTED)
        # MAVLink fills unused parameters with NaN: read them as 0.
        p = tuple(
            v if math.isfinite(v) else 0.0
            for v in (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        )
        if cmd == dialect.MAV_CMD_COMPONENT_ARM_DISARM:
            action = round(p[0])
            if action in (0, 1):
                result = self.request_arm(action == 1, forced=round(p[1]) == 21196)
            else:
                result = int(dialect.MAV_RESULT_DENIED)
        elif cmd == dialect.MAV_CMD_DO_SET_MODE:
            state = None
            if int(p[0]) & dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                state = _state_of_mode(px4.Px4Mode(int(p[1]), int(p[2])))
            result = (
                self.request_mode(state)
                if state is not None
                else int(dialect.MAV_RESULT_TEMPORARILY_REJECTED)
            )
        elif cmd == dialect.MAV_CMD_NAV_LAND:
            result = self.request_mode(NavState.AUTO_LAND)
        elif cmd == dialect.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = self.request_mode(NavState.AUTO_RTL)
        elif cmd == dialect.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self.set_message_interval(int(p[0]), float(p[1]))
        elif cmd == dialect.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0])
            interval = self.intervals_s.get(msg_id)
            us = -1 if interval is None or math.isinf(interval) else int(interval * 1e6)
            replies.append(dialect.MAVLink_message_interval_message(msg_id, us))
            result = int(dialect.MAV_RESULT_ACCEPTED)
        elif cmd in (dialect.MAV_CMD_REQUEST_MESSAGE, dialect.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            wanted = (
                int(p[0])
                if cmd == dialect.MAV_CMD_REQUEST_MESSAGE
                else dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            )
            reply = self._requested_message(wanted)
            if reply is not None:
                replies.append(reply)
                result = int(dialect.MAV_RESULT_ACCEPTED)
        if result != dialect.MAV_RESULT_ACCEPTED:
            self.counters["commands_rejected"] += 1
        ack = dialect.MAVLink_command_ack_message(
            cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        return [ack, *replies]

    def set_message_interval(self, msg_id: int, interval_us: float) -> int:
        """Return the MAV_RESULT of SET_MESSAGE_INTERVAL on the main link (0: default, -1: stop)."""
        name = dialect.mavlink_map[msg_id].msgname if msg_id in dialect.mavlink_map else None
        if name not in ONBOARD_STREAM_RATES_HZ:
            return int(dialect.MAV_RESULT_UNSUPPORTED)
        if interval_us < 0:
            self.intervals_s[msg_id] = math.inf
        elif interval_us == 0:
            self.intervals_s[msg_id] = 1.0 / ONBOARD_STREAM_RATES_HZ[name]
        else:
            self.intervals_s[msg_id] = max(interval_us * 1e-6, 1.0 / self.config.physics_rate_hz)
        self._next_due[msg_id] = self.t_s
        return int(dialect.MAV_RESULT_ACCEPTED)

    def _requested_message(self, msg_id: int) -> MavlinkMessage | None:
        if msg_id == dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                dialect.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | dialect.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | dialect.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | dialect.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            )
            version = (1 << 24) | (16 << 16) | (0 << 8) | 255  # v1.16.0, FIRMWARE_VERSION_TYPE_OFFICIAL
            return dialect.MAVLink_autopilot_version_message(
                caps,
                version,
                0,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0x26AC,
                0x0011,
                10040 + self.config.system_id,
            )
        if msg_id == dialect.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        return None

    # --- outgoing telemetry ---------------------------------------------------------------------------

    def heartbeat(self) -> MavlinkMessage:
        """Return the vehicle's HEARTBEAT (quadrotor, PX4 autopilot, custom mode, armed flag)."""
        base = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= dialect.MAV_MODE_FLAG_SAFETY_ARMED
        if self.nav_state in (NavState.AUTO_LOITER, NavState.AUTO_LAND, NavState.DESCEND, NavState.AUTO_RTL):
            base |= dialect.MAV_MODE_FLAG_AUTO_ENABLED | dialect.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.nav_state is not NavState.MANUAL:
            base |= dialect.MAV_MODE_FLAG_STABILIZE_ENABLED
        status = dialect.MAV_STATE_ACTIVE if self.armed else dialect.MAV_STATE_STANDBY
        return dialect.MAVLink_heartbeat_message(
            dialect.MAV_TYPE_QUADROTOR,
            dialect.MAV_AUTOPILOT_PX4,
            base,
            self.nav_state.mode.custom_mode,
            status,
            3,
        )

    def landed_state(self) -> LandedState:
        """Return MAV_LANDED_STATE as PX4's land detector would report it."""
        if self.landed:
            return LandedState.ON_GROUND
        if self.nav_state in (NavState.AUTO_LAND, NavState.DESCEND):
            return LandedState.LANDING
        return LandedState.IN_AIR

    def due_messages(self) -> list[MavlinkMessage]:
        """Return the streamed messages whose time has come (PX4 onboard rates or SET_MESSAGE_INTERVAL)."""
        out: list[MavlinkMessage] = []
        t = self.t_s
        for msg_id, due in self._next_due.items():
            if t + 1e-9 < due:
                continue
            interval = self.intervals_s[msg_id]
            if math.isinf(interval):
                continue
            # Keep the phase; after a stall skip missed slots rather than bursting them.
            nxt = due + interval
            self._next_due[msg_id] = nxt if nxt > t else t + interval
            m = self._stream_message(msg_id)
            if m is not None:
                out.append(m)
        return out

    def _stream_message(self, msg_id: int) -> MavlinkMessage | None:
        t = self.t_s
        ms = int(t * 1000.0)
        x = self.x
        rng = self.rng
        if msg_id == dialect.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if msg_id in (dialect.MAVLINK_MSG_ID_ATTITUDE, dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
            euler = x[EUL] + self._att_sigma * rng.standard_normal(3)
            rates = frames.body_rates_from_euler_rates(
                x[EUL], x[EUL_RATE]
            ) + self._rate_sigma * rng.standard_normal(3)
            if msg_id == dialect.MAVLINK_MSG_ID_ATTITUDE:
                yaw = float(frames.wrap_angle(euler[2]))
                return dialect.MAVLink_attitude_message(
                    ms, euler[0], euler[1], yaw, rates[0], rates[1], rates[2]
                )
            q = frames.quaternion_from_euler(euler)
            return dialect.MAVLink_attitude_quaternion_message(
                ms, q[0], q[1], q[2], q[3], rates[0], rates[1], rates[2]
            )
        if msg_id == dialect.MAVLINK_MSG_ID_HIGHRES_IMU:
            R = frames.rotation_matrix_from_euler(x[EUL])
            f_ned = self._accel_ned - np.array([0.0, 0.0, self.plant.gravity_m_s2])
            f_frd = R.T @ f_ned + self._acc_sigma * rng.standard_normal(3)
            gyro = frames.body_rates_from_euler_rates(
                x[EUL], x[EUL_RATE]
            ) + self._rate_sigma * rng.standard_normal(3)
            return dialect.MAVLink_highres_imu_message(
                int(t * 1e6), *f_frd, *gyro, 0.0, 0.0, 0.0, 1013.25, 0.0, 0.0, 20.0, 0x3F, 0
            )
        if msg_id == dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if not self.config.position_estimate:
                return None
            p = x[POS] + self._pos_sigma * rng.standard_normal(3)
            v = x[VEL] + self._vel_sigma * rng.standard_normal(3)
            return dialect.MAVLink_local_position_ned_message(ms, *p, *v)
        if msg_id == dialect.MAVLINK_MSG_ID_ODOMETRY:
            if not self.config.position_estimate:
                return None
            R = frames.rotation_matrix_from_euler(x[EUL])
            v_body = R.T @ x[VEL]
            q = frames.quaternion_from_euler(x[EUL])
            rates = frames.body_rates_from_euler_rates(x[EUL], x[EUL_RATE])
            nan21 = [math.nan] * 21
            return dialect.MAVLink_odometry_message(
                int(t * 1e6),
                dialect.MAV_FRAME_LOCAL_NED,
                dialect.MAV_FRAME_BODY_FRD,
                *x[POS],
                list(q),
                *v_body,
                *rates,
                nan21,
                nan21,
                0,
                dialect.MAV_ESTIMATOR_TYPE_NAIVE,
                100,
            )
        if msg_id == dialect.MAVLINK_MSG_ID_TIMESYNC:
            return dialect.MAVLink_timesync_message(0, int(t * 1e9))
        if msg_id == dialect.MAVLINK_MSG_ID_SYS_STATUS:
            remaining = max(0, 100 - int((t - self._armed_at) / 60.0)) if self.armed else 100
            sensors = 0x0020_FC2F
            return dialect.MAVLink_sys_status_message(
                sensors, sensors, sensors, 100, 16200, 120 if self.armed else 10, remaining, 0, 0, 0, 0, 0, 0
            )
        if msg_id == dialect.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return dialect.MAVLink_extended_sys_state_message(0, int(self.landed_state()))
        return None

    def truth_message(self) -> MavlinkMessage:
        """Return HIL_STATE_QUATERNION as PX4's SIH display link fills it (HIL_STATE_QUATERNION.hpp)."""
        x = self.x
        # SIH keeps its local position in float32 and reprojects it with MapProjection.
        north, east, down = (float(np.float32(v)) for v in x[POS])
        lat, lon = reproject_to_geodetic(north, east, self.origin)
        alt = self.origin.altitude_m - down
        q = frames.quaternion_from_euler(x[EUL])
        w_b = frames.body_rates_from_euler_rates(x[EUL], x[EUL_RATE])
        vel = x[VEL]
        acc = self._accel_ned

        def i16(v: float) -> int:
            return max(-32768, min(32767, int(v)))

        return dialect.MAVLink_hil_state_quaternion_message(
            0,  # SIH's stream never sets time_usec
            [float(v) for v in q],
            float(w_b[0]),
            float(w_b[1]),
            float(w_b[2]),
            int(lat * 1e7),
            int(lon * 1e7),
            int(alt * 1e3),
            i16(vel[0] * 1e2),
            i16(vel[1] * 1e2),
            i16(vel[2] * 1e2),
            0,
            0,
            i16(acc[0]),  # PX4 copies m/s^2 into the mG fields: truncated to whole m/s^2
            i16(acc[1]),
            i16(acc[2]),
        )

    def set_truth_interval(self, interval_us: float) -> int:
        """Return the MAV_RESULT of SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION on the truth socket."""
        if interval_us < 0:
            self.truth_interval_s = math.inf
        elif interval_us == 0:
            rate = self.config.truth_rate_hz
            self.truth_interval_s = 1.0 / rate if rate > 0 else math.inf
        else:
            self.truth_interval_s = max(interval_us * 1e-6, 1.0 / self.config.truth_max_rate_hz)
        return int(dialect.MAV_RESULT_ACCEPTED)

    def snapshot(self, counters: dict[str, int] | None = None) -> VehicleSnapshot:
        """Return the vehicle's truth and state now."""
        return VehicleSnapshot(
            t_s=self.t_s,
            position_ned_m=self.x[POS].copy(),
            velocity_ned_m_s=self.x[VEL].copy(),
            euler_frd_ned_rad=self.x[EUL].copy(),
            armed=self.armed,
            nav_state=self.nav_state,
            mode_name=self.nav_state.mode.name,
            landed=self.landed,
            setpoints_received=self.setpoints_received,
            setpoints_applied=self.setpoints_applied,
            failsafe_events=tuple(self.failsafe_events),
            counters={**self.counters, **(counters or {})},
        )


def _state_of_mode(mode: px4.Px4Mode) -> NavState | None:
    for state in (
        NavState.MANUAL,
        NavState.ALTCTL,
        NavState.POSCTL,
        NavState.STAB,
        NavState.OFFBOARD,
        NavState.AUTO_LOITER,
        NavState.AUTO_RTL,
        NavState.AUTO_LAND,
    ):
        if state.mode == mode:
            return state
    return None


# --- asyncio server ----------------------------------------------------------------------------------------


class _PeerSocket(asyncio.DatagramProtocol):
    """A UDP endpoint that sends to a default address until the first peer talks, then only to it (PX4)."""

    def __init__(self, default_peer: tuple[str, int], on_data: Any) -> None:
        self.peer = default_peer
        self.locked = False
        self.on_data = on_data
        self.transport: asyncio.DatagramTransport | None = None
        self.foreign = 0
        self.sent = 0
        self.send_errors = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if not self.locked:
            self.peer = (addr[0], addr[1])
            self.locked = True
        elif (addr[0], addr[1]) != self.peer:
            self.foreign += 1
            return
        self.on_data(data)

    def error_received(self, exc: Exception) -> None:
        self.send_errors += 1

    def send(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, self.peer)
            self.sent += 1


class VehicleSimServer:
    """The simulated vehicle on UDP sockets, in real time on the running event loop."""

    def __init__(self, scenario: Scenario, config: VehicleSimConfig, clock: Any = time.monotonic) -> None:
        self.vehicle = SimulatedVehicle(scenario, config)
        self.config = config
        self.clock = clock
        key = load_signing_key(Path(config.signing_key_file)) if config.signing_key_file else None
        self.codec = MavlinkCodec(config.system_id, config.component_id, signing_key=key)
        self.truth_codec = MavlinkCodec(config.system_id, config.component_id)
        self._main: _PeerSocket | None = None
        self._truth: _PeerSocket | None = None
        self.lock = threading.Lock()
        self.port = 0
        self.truth_port = 0
        self.ready = asyncio.Event()
        self._stop: asyncio.Event | None = None
        self.steps = 0
        self.catch_up_steps = 0
        self.handler_errors = 0
        self._log = get_logger("vehicle-sim")

    def _on_main(self, data: bytes) -> None:
        assert self._main is not None
        with self.lock:
            for msg in self.codec.feed(data, datagram=True):
                try:
                    replies = self.vehicle.handle(msg)
                except Exception:  # a message we cannot make sense of never stops the vehicle
                    self.handler_errors += 1
                    self._log.exception("message handler failed", message=msg.get_type())
                    continue
                for reply in replies:
                    self._main.send(self.codec.pack(reply))

    def _on_truth(self, data: bytes) -> None:
        assert self._truth is not None
        with self.lock:
            for msg in self.truth_codec.feed(data, datagram=True):
                if msg.get_type() == "COMMAND_LONG":
                    result = int(dialect.MAV_RESULT_UNSUPPORTED)
                    if (
                        int(msg.command) == dialect.MAV_CMD_SET_MESSAGE_INTERVAL
                        and int(msg.param1) == dialect.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
                    ):
                        result = self.vehicle.set_truth_interval(float(msg.param2))
                    ack = dialect.MAVLink_command_ack_message(
                        int(msg.command), result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                    )
                    self._truth.send(self.truth_codec.pack(ack))

    async def run(self) -> None:
        """Bind the sockets and fly in real time until cancelled or :meth:`request_stop`."""
        loop = asyncio.get_running_loop()
        cfg = self.config
        self._stop = asyncio.Event()
        main_proto = _PeerSocket((cfg.companion_host, cfg.companion_port), self._on_main)
        main_t, _ = await loop.create_datagram_endpoint(
            lambda: main_proto, local_addr=(cfg.bind_host, cfg.port)
        )
        self._main = main_proto
        self.port = main_t.get_extra_info("sockname")[1]
        truth_t: asyncio.BaseTransport | None = None
        if cfg.truth_enabled:
            truth_proto = _PeerSocket((cfg.truth_remote_host, cfg.truth_remote_port), self._on_truth)
            truth_t, _ = await loop.create_datagram_endpoint(
                lambda: truth_proto, local_addr=(cfg.bind_host, cfg.truth_port)
            )
            self._truth = truth_proto
            self.truth_port = truth_t.get_extra_info("sockname")[1]
        self.ready.set()
        self._log.info("vehicle-sim up", port=self.port, truth_port=self.truth_port, sends_to=main_proto.peer)
        dt = 1.0 / cfg.physics_rate_hz
        t0 = self.clock()
        next_truth = 0.0
        next_truth_heartbeat = 0.0
        try:
            while not self._stop.is_set():
                elapsed = self.clock() - t0
                with self.lock:
                    v = self.vehicle
                    n = 0
                    # Real time: run every physics step that is due; after a VM stall catch up (bounded).
                    while v.t_s + dt <= elapsed + 1e-9 and n < 100:
                        v.step(dt)
                        n += 1
                    if n > 1:
                        self.catch_up_steps += n - 1
                    if v.t_s + dt <= elapsed:
                        t0 = self.clock() - v.t_s  # too far behind: drop the lost time, keep going
                    self.steps += n
                    for m in v.due_messages():
                        main_proto.send(self.codec.pack(m))
                    if self._truth is not None:
                        if v.t_s >= next_truth:
                            self._truth.send(self.truth_codec.pack(v.truth_message()))
                            next_truth = max(next_truth + v.truth_interval_s, v.t_s)
                        if v.t_s >= next_truth_heartbeat:
                            self._truth.send(self.truth_codec.pack(v.heartbeat()))
                            next_truth_heartbeat = v.t_s + 1.0
                    wake = t0 + v.t_s + dt
                await asyncio.sleep(max(0.0, wake - self.clock()))
        finally:
            main_t.close()
            if truth_t is not None:
                truth_t.close()

    def request_stop(self) -> None:
        """Ask :meth:`run` to return (call in the server's loop)."""
        if self._stop is not None:
            self._stop.set()

    def snapshot(self) -> VehicleSnapshot:
        """Return the vehicle's state (thread-safe)."""
        with self.lock:
            c = self.codec.counters
            extra = {
                "parse_frames_ok": c.frames_ok,
                "parse_unsigned_rejected": c.unsigned_rejected,
                "parse_bad_signature": c.bad_signature,
                "parse_bad_crc": c.bad_crc,
                "foreign_packets": self._main.foreign if self._main else 0,
                "catch_up_steps": self.catch_up_steps,
                "handler_errors": self.handler_errors,
                "rate_setpoints_ignored": self.vehicle.rate_setpoints_ignored,
            }
            return self.vehicle.snapshot(extra)

    def setpoint_thrusts(self) -> list[float]:
        """Return the thrust of every SET_ATTITUDE_TARGET received (thread-safe copy)."""
        with self.lock:
            return [thrust for _, thrust in self.vehicle.setpoint_log]


class VehicleSimThread:
    """The vehicle-sim server on its own asyncio loop in a daemon thread (tests, ``companion sim``)."""

    def __init__(self, scenario: Scenario, config: VehicleSimConfig) -> None:
        self.server = VehicleSimServer(scenario, config)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None

    def start(self, timeout_s: float = 5.0) -> VehicleSimThread:
        """Start the thread and return once the sockets are bound; raise what the server raised."""
        self._thread = threading.Thread(target=self._main, name="vehicle-sim", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise RuntimeError("vehicle-sim did not start in time")
        if self._error is not None:
            raise self._error
        return self

    def _main(self) -> None:
        async def body() -> None:
            self._loop = asyncio.get_running_loop()
            task = asyncio.create_task(self.server.run(), name="vehicle-sim")
            ready = asyncio.create_task(self.server.ready.wait())
            done, _ = await asyncio.wait({task, ready}, return_when=asyncio.FIRST_COMPLETED)
            if task in done:
                ready.cancel()
                self._error = task.exception()
                self._started.set()
                return
            self._started.set()
            await task

        try:
            asyncio.run(body())
        except BaseException as exc:  # reported to start() or kept for stop()
            self._error = exc
            self._started.set()

    @property
    def port(self) -> int:
        """Return the vehicle's MAVLink UDP port."""
        return self.server.port

    @property
    def truth_port(self) -> int:
        """Return the local port of the truth (SIH display) socket."""
        return self.server.truth_port

    def snapshot(self) -> VehicleSnapshot:
        """Return the vehicle's state (thread-safe)."""
        return self.server.snapshot()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the server and join the thread."""
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self.server.request_stop)
            self._thread.join(timeout_s)

    def __enter__(self) -> VehicleSimThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
