"""The simulated vehicle's MAVLink surface: what PX4 v1.16 SITL says and how it answers, over the vehicle.

Incoming (mavlink_receiver.cpp, commander):

* SET_ATTITUDE_TARGET: ignored unless MAV_FWDEXTSP = 1 and addressed to this vehicle (or 0). With the
  attitude bit clear, or both roll- and pitch-rate bits clear, it publishes offboard_control_mode (the
  OFFBOARD signal, in any mode); the attitude setpoint is taken only in OFFBOARD. THROTTLE_IGNORE leaves
  the thrust at zero (PX4 zero-initialises it), THRUST_BODY_SET takes ``-thrust_body[2]``. A body-rate-only
  setpoint keeps OFFBOARD alive and is counted, not flown (this vehicle has only the attitude loop).
* COMMAND_LONG: one COMMAND_ACK each, except MAV_CMD_DO_SET_MODE, which PX4's mavlink receiver acknowledges
  ACCEPTED at once before the commander's own verdict follows (1-8 ms later on SITL): two ACKs, the
  first ACCEPTED even when the second is TEMPORARILY_REJECTED. SET_MODE gets the commander's ACK only.
  SET_MESSAGE_INTERVAL on HEARTBEAT fails (MAV_RESULT_FAILED, measured); an unknown command is
  UNSUPPORTED; commands for another system get no answer.
* PARAM_REQUEST_LIST / READ / SET, TIMESYNC.

Outgoing: PX4's onboard-link streams at its default rates (SET_MESSAGE_INTERVAL changes them), HEARTBEAT
with base mode flags from the control mode, MAV_STATE from arming, preflight checks and failsafe
(UNINIT disarmed while the checks fail, STANDBY, ACTIVE, CRITICAL in a failsafe), and EXTENDED_SYS_STATE
from the land detector.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from companion import frames
from companion.link import px4
from companion.link.codec import MavlinkMessage, dialect
from companion.sim.commander import FORCE_MAGIC
from companion.sim.failsafe import NavState
from companion.sim.flight_modes import OffboardSetpoint
from companion.sim.sih_truth import SIH_TRUTH_RATE_HZ
from companion.state import EUL, EUL_RATE, POS, VEL

if TYPE_CHECKING:
    from companion.sim.simulated_vehicle import SimulatedVehicle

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

#: ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET (PX4's common.xml; not in pymavlink's yet).
_THRUST_BODY_SET = 32

_MANUAL_MODES = frozenset({NavState.MANUAL, NavState.STAB, NavState.ALTCTL, NavState.POSCTL})
_AUTO_MODES = frozenset({NavState.AUTO_LOITER, NavState.AUTO_LAND, NavState.AUTO_RTL, NavState.DESCEND})
#: The modes SET_MODE / DO_SET_MODE can ask for, by reported custom mode.
_REQUESTABLE = (
    NavState.MANUAL,
    NavState.ALTCTL,
    NavState.POSCTL,
    NavState.STAB,
    NavState.OFFBOARD,
    NavState.AUTO_LOITER,
    NavState.AUTO_RTL,
    NavState.AUTO_LAND,
)


def state_of_mode(mode: px4.Px4Mode) -> NavState | None:
    """Return the navigation state a client's custom mode asks for (None: one not modelled)."""
    for state in _REQUESTABLE:
        if state.mode == mode:
            return state
    return None


def _param_id(msg: MavlinkMessage) -> str:
    pid = msg.param_id
    return pid.decode("ascii", "replace") if isinstance(pid, bytes) else str(pid)


class MavlinkSurface:
    """Streams, command and parameter handling, and setpoint intake of one simulated vehicle."""

    def __init__(self, vehicle: SimulatedVehicle) -> None:
        self.v = vehicle
        config = vehicle.config
        self.intervals_s: dict[int, float] = {}
        self._next_due: dict[int, float] = {}
        for name, rate in ONBOARD_STREAM_RATES_HZ.items():
            msg_id = getattr(dialect, f"MAVLINK_MSG_ID_{name}")
            self.intervals_s[msg_id] = 1.0 / rate
            self._next_due[msg_id] = 0.0
        self.truth_interval_s = 1.0 / config.truth_rate_hz if config.truth_rate_hz > 0 else math.inf
        self.counters: dict[str, int] = {"commands": 0, "commands_rejected": 0}
        self.setpoints_received = 0
        self.setpoints_applied = 0
        self.rate_setpoints_ignored = 0
        sensors = vehicle.scenario.sensors
        self._att_sigma = math.radians(sensors.attitude.sigma_deg)
        self._rate_sigma = sensors.attitude.rate_sigma_rad_s
        self._acc_sigma = sensors.accel_sigma_m_s2
        self._pos_sigma = sensors.state_noise.position_m
        self._vel_sigma = sensors.state_noise.velocity_m_s

    # --- incoming ----------------------------------------------------------------------------------

    def handle(self, msg: MavlinkMessage) -> list[MavlinkMessage]:
        """Return the replies to one incoming message (and apply its effect)."""
        name = msg.get_type()
        if name == "SET_ATTITUDE_TARGET":
            self._on_attitude_target(msg)
            return []
        if name == "COMMAND_LONG":
            return self._on_command(msg)
        if name == "SET_MODE":
            if msg.target_system not in (0, self.v.config.system_id):
                return []
            state = state_of_mode(px4.Px4Mode.from_custom_mode(int(msg.custom_mode)))
            result = self.v.request_mode(state) if state is not None else int(dialect.MAV_RESULT_UNSUPPORTED)
            return [self._ack(dialect.MAV_CMD_DO_SET_MODE, result, msg)]
        if name == "TIMESYNC":
            if msg.tc1 == 0:
                return [dialect.MAVLink_timesync_message(int(self.v.t_s * 1e9), msg.ts1)]
            return []
        params = self.v.params
        if name == "PARAM_REQUEST_LIST":
            names = params.names
            return [self._param_value(n, i, len(names)) for i, n in enumerate(names)]
        if name == "PARAM_REQUEST_READ":
            names = params.names
            pid = names[msg.param_index] if 0 <= msg.param_index < len(names) else _param_id(msg)
            return [self._param_value(pid, names.index(pid), len(names))] if pid in params.values else []
        if name == "PARAM_SET":
            pid = _param_id(msg)
            if pid not in params.values:
                return []
            params.set_from_wire(pid, float(msg.param_value))
            names = params.names
            return [self._param_value(pid, names.index(pid), len(names))]
        return []

    def _param_value(self, name: str, index: int, count: int) -> MavlinkMessage:
        value, ptype = self.v.params.encode(name)
        return dialect.MAVLink_param_value_message(name.encode("ascii"), value, ptype, count, index)

    def _on_attitude_target(self, msg: MavlinkMessage) -> None:
        v = self.v
        if not round(v.params.value("MAV_FWDEXTSP")):
            return
        if msg.target_system not in (0, v.config.system_id) or msg.target_component not in (
            0,
            v.config.component_id,
        ):
            return
        values = [*msg.q, msg.thrust, msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate]
        if not all(math.isfinite(x) for x in values):
            return
        mask = int(msg.type_mask)
        attitude = not mask & dialect.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
        rates = not mask & dialect.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE and not (
            mask & dialect.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
        )
        if not attitude and not rates:
            return
        t = v.t_s
        v.commander.on_offboard_setpoint(t, attitude)
        self.setpoints_received += 1
        v.setpoint_log.append((t, float(msg.thrust)))
        if not attitude:
            self.rate_setpoints_ignored += 1  # PX4 flies it with its rate controller; this vehicle cannot
            return
        q = np.asarray(msg.q, dtype=np.float64)
        n = float(np.linalg.norm(q))
        if n < 1e-6 or v.nav_state is not NavState.OFFBOARD:
            return  # the attitude setpoint is published only in OFFBOARD
        q = q / n
        if mask & _THRUST_BODY_SET:
            # pymavlink's common.xml predates the thrust_body extension: on the wire it is then all zeros.
            thrust = -float(getattr(msg, "thrust_body", (0.0, 0.0, 0.0))[2])
        elif mask & dialect.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            thrust = 0.0  # vehicle_attitude_setpoint's thrust stays zero-initialised
        else:
            thrust = float(msg.thrust)
        thrust = min(max(thrust, 0.0), 1.0)
        v.flight_modes.offboard_setpoint = OffboardSetpoint(
            t, (float(q[0]), float(q[1]), float(q[2]), float(q[3])), thrust, mask
        )
        self.setpoints_applied += 1

    def _ack(self, command: int, result: int, msg: MavlinkMessage) -> MavlinkMessage:
        return dialect.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _on_command(self, msg: MavlinkMessage) -> list[MavlinkMessage]:
        v = self.v
        if msg.target_system not in (0, v.config.system_id):
            return []
        self.counters["commands"] += 1
        cmd = int(msg.command)
        replies: list[MavlinkMessage] = []
        result = int(dialect.MAV_RESULT_UNSUPPORTED)
        # MAVLink fills unused parameters with NaN: read them as 0.
        p = tuple(
            x if math.isfinite(x) else 0.0
            for x in (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        )
        if cmd == dialect.MAV_CMD_COMPONENT_ARM_DISARM:
            action = round(p[0])
            if action in (0, 1):
                result = v.request_arm(action == 1, forced=round(p[1]) == FORCE_MAGIC)
        elif cmd == dialect.MAV_CMD_DO_SET_MODE:
            # mavlink_receiver.cpp acknowledges DO_SET_MODE itself before the commander decides.
            replies.append(self._ack(cmd, int(dialect.MAV_RESULT_ACCEPTED), msg))
            state = None
            if int(p[0]) & dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                state = state_of_mode(px4.Px4Mode(int(p[1]), int(p[2])))
            rejected = int(dialect.MAV_RESULT_TEMPORARILY_REJECTED)
            result = v.request_mode(state) if state is not None else rejected
        elif cmd == dialect.MAV_CMD_NAV_LAND:
            result = v.request_mode(NavState.AUTO_LAND)
        elif cmd == dialect.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = v.request_mode(NavState.AUTO_RTL)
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
        ack = self._ack(cmd, result, msg)
        if cmd == dialect.MAV_CMD_DO_SET_MODE:
            return [*replies, ack]
        return [ack, *replies]

    def set_message_interval(self, msg_id: int, interval_us: float) -> int:
        """Return the MAV_RESULT of SET_MESSAGE_INTERVAL on the main link (0: default, -1: stop)."""
        if msg_id == dialect.MAVLINK_MSG_ID_HEARTBEAT:
            return int(dialect.MAV_RESULT_FAILED)  # PX4 keeps HEARTBEAT at 1 Hz (measured)
        name = dialect.mavlink_map[msg_id].msgname if msg_id in dialect.mavlink_map else None
        if name is None:
            return int(dialect.MAV_RESULT_FAILED)  # PX4: no such stream
        if name not in ONBOARD_STREAM_RATES_HZ:
            # PX4 has a stream for most messages; stopping one this vehicle never sends changes nothing.
            return int(dialect.MAV_RESULT_ACCEPTED if interval_us < 0 else dialect.MAV_RESULT_UNSUPPORTED)
        if interval_us < 0:
            self.intervals_s[msg_id] = math.inf
        elif interval_us == 0:
            self.intervals_s[msg_id] = 1.0 / ONBOARD_STREAM_RATES_HZ[name]
        else:
            self.intervals_s[msg_id] = max(interval_us * 1e-6, 1.0 / self.v.config.physics_rate_hz)
        self._next_due[msg_id] = self.v.t_s
        return int(dialect.MAV_RESULT_ACCEPTED)

    def set_truth_interval(self, interval_us: float) -> int:
        """Return the MAV_RESULT of SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION on the truth socket."""
        config = self.v.config
        if interval_us < 0:
            self.truth_interval_s = math.inf
        elif interval_us == 0:
            rate = config.truth_rate_hz
            self.truth_interval_s = 1.0 / rate if rate > 0 else 1.0 / SIH_TRUTH_RATE_HZ
        else:
            self.truth_interval_s = max(interval_us * 1e-6, 1.0 / config.truth_max_rate_hz)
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
                10040 + self.v.config.system_id,
            )
        if msg_id == dialect.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        return None

    # --- outgoing ----------------------------------------------------------------------------------

    def heartbeat(self) -> MavlinkMessage:
        """Return HEARTBEAT as PX4 fills it (streams/HEARTBEAT.hpp): quadrotor, PX4, flags, MAV_STATE."""
        v = self.v
        c = v.commander
        state = c.nav_state
        base = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if c.armed:
            base |= dialect.MAV_MODE_FLAG_SAFETY_ARMED
        if state in _MANUAL_MODES:
            base |= dialect.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | dialect.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif state in _AUTO_MODES:
            base |= (
                dialect.MAV_MODE_FLAG_AUTO_ENABLED
                | dialect.MAV_MODE_FLAG_GUIDED_ENABLED
                | dialect.MAV_MODE_FLAG_STABILIZE_ENABLED
            )
        elif state is NavState.OFFBOARD and c.setpoint_attitude:
            base |= dialect.MAV_MODE_FLAG_STABILIZE_ENABLED  # control mode from offboard_control_mode
        if state is NavState.TERMINATION:
            status = dialect.MAV_STATE_FLIGHT_TERMINATION
        elif c.armed:
            status = dialect.MAV_STATE_CRITICAL if c.failsafe else dialect.MAV_STATE_ACTIVE
        elif c.preflight_checks_pass(v.t_s):
            status = dialect.MAV_STATE_STANDBY
        else:
            status = dialect.MAV_STATE_UNINIT
        return dialect.MAVLink_heartbeat_message(
            dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_PX4, base, state.mode.custom_mode, status, 3
        )

    def due_messages(self) -> list[MavlinkMessage]:
        """Return the streamed messages whose time has come (PX4 onboard rates or SET_MESSAGE_INTERVAL)."""
        out: list[MavlinkMessage] = []
        t = self.v.t_s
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
        v = self.v
        t = v.t_s
        ms = int(t * 1000.0)
        x = v.physics.x
        rng = v.rng
        if msg_id == dialect.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if msg_id in (dialect.MAVLINK_MSG_ID_ATTITUDE, dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
            euler = x[EUL] + self._att_sigma * rng.standard_normal(3)
            euler[0:2] += v.attitude_error.value_rad  # the autopilot reports its estimate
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
            f_frd = R.T @ v.physics.specific_force_ned() + self._acc_sigma * rng.standard_normal(3)
            gyro = frames.body_rates_from_euler_rates(
                x[EUL], x[EUL_RATE]
            ) + self._rate_sigma * rng.standard_normal(3)
            return dialect.MAVLink_highres_imu_message(
                int(t * 1e6), *f_frd, *gyro, 0.0, 0.0, 0.0, 1013.25, 0.0, 0.0, 20.0, 0x3F, 0
            )
        if msg_id == dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if not v.config.position_estimate:
                return None
            pos = x[POS] + self._pos_sigma * rng.standard_normal(3)
            vel = x[VEL] + self._vel_sigma * rng.standard_normal(3)
            return dialect.MAVLink_local_position_ned_message(ms, *pos, *vel)
        if msg_id == dialect.MAVLINK_MSG_ID_ODOMETRY:
            if not v.config.position_estimate:
                return None
            R = frames.rotation_matrix_from_euler(x[EUL])
            v_body = R.T @ x[VEL]
            estimated = x[EUL].copy()
            estimated[0:2] += v.attitude_error.value_rad
            q = frames.quaternion_from_euler(estimated)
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
            c = v.commander
            remaining = max(0, 100 - int((t - c.armed_at_s) / 60.0)) if c.armed else 100
            sensors = 0x0020_FC2F
            return dialect.MAVLink_sys_status_message(
                sensors, sensors, sensors, 100, 16200, 120 if c.armed else 10, remaining, 0, 0, 0, 0, 0, 0
            )
        if msg_id == dialect.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return dialect.MAVLink_extended_sys_state_message(0, int(v.landed_state()))
        return None
