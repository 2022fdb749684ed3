"""PX4 semantics on top of the codec: custom modes, commands with ACK/timeout/retry, setpoint encoding.

PX4's flight mode travels in HEARTBEAT.custom_mode as ``main_mode << 16 | sub_mode << 24`` (the union in
PX4's ``src/modules/commander/px4_custom_mode.h``). Mode changes are ``MAV_CMD_DO_SET_MODE`` with
``param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``, ``param2 = main``, ``param3 = sub``; PX4's commander answers
``MAV_RESULT_TEMPORARILY_REJECTED`` when the mode cannot run (e.g. OFFBOARD without a recent setpoint
stream) and the same for a refused arming.

Attitude setpoints: SET_ATTITUDE_TARGET with the attitude of FRD in NED as a wxyz quaternion, normalised
thrust in [0, 1] and ``type_mask = 7`` (body roll/pitch/yaw rates ignored). PX4 v1.16's mavlink receiver
uses the quaternion whenever ATTITUDE_IGNORE (bit 7) is clear, takes the body rates as a rate setpoint
only when the attitude is ignored, and reads a yaw rate (bit 2 clear) as a yaw feed-forward; 7 is the
mask every PX4 version reads as a plain attitude + thrust setpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from companion import frames
from companion.control.command import AttitudeThrustCommand
from companion.link.codec import MavlinkMessage, dialect

# --- custom modes (px4_custom_mode.h) ----------------------------------------------------------------


class MainMode(IntEnum):
    """PX4_CUSTOM_MAIN_MODE."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8
    TERMINATION = 9


class AutoSubMode(IntEnum):
    """PX4_CUSTOM_SUB_MODE_AUTO."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    FOLLOW_TARGET = 8
    PRECLAND = 9
    VTOL_TAKEOFF = 10


@dataclass(frozen=True)
class Px4Mode:
    """A PX4 flight mode as (main mode, sub mode); ``name`` is PX4's own spelling (e.g. ``AUTO.LAND``)."""

    main: int
    sub: int = 0

    @property
    def custom_mode(self) -> int:
        """Return the HEARTBEAT.custom_mode value of this mode."""
        return (self.main & 0xFF) << 16 | (self.sub & 0xFF) << 24

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Px4Mode:
        """Return the mode encoded in a HEARTBEAT.custom_mode value."""
        return cls(main=(custom_mode >> 16) & 0xFF, sub=(custom_mode >> 24) & 0xFF)

    @property
    def name(self) -> str:
        """Return the mode's name, e.g. ``OFFBOARD``, ``AUTO.LOITER``, ``POSCTL``, or ``UNKNOWN(m,s)``."""
        try:
            main = MainMode(self.main)
        except ValueError:
            return f"UNKNOWN({self.main},{self.sub})"
        if main is MainMode.AUTO:
            try:
                return f"AUTO.{AutoSubMode(self.sub).name}"
            except ValueError:
                return f"AUTO.UNKNOWN({self.sub})"
        if main is MainMode.POSCTL and self.sub:
            return {1: "POSCTL.ORBIT", 2: "POSCTL.SLOW"}.get(self.sub, f"POSCTL.UNKNOWN({self.sub})")
        return main.name

    def __str__(self) -> str:
        return self.name


MANUAL = Px4Mode(MainMode.MANUAL)
ALTCTL = Px4Mode(MainMode.ALTCTL)
POSCTL = Px4Mode(MainMode.POSCTL)
STABILIZED = Px4Mode(MainMode.STABILIZED)
OFFBOARD = Px4Mode(MainMode.OFFBOARD)
AUTO_LOITER = Px4Mode(MainMode.AUTO, AutoSubMode.LOITER)
AUTO_LAND = Px4Mode(MainMode.AUTO, AutoSubMode.LAND)
AUTO_RTL = Px4Mode(MainMode.AUTO, AutoSubMode.RTL)
AUTO_TAKEOFF = Px4Mode(MainMode.AUTO, AutoSubMode.TAKEOFF)

#: Modes by name (PX4 spelling).
MODES_BY_NAME: dict[str, Px4Mode] = {
    m.name: m
    for m in (MANUAL, ALTCTL, POSCTL, STABILIZED, OFFBOARD, AUTO_LOITER, AUTO_LAND, AUTO_RTL, AUTO_TAKEOFF)
}


def mode_of_heartbeat(msg: MavlinkMessage) -> Px4Mode | None:
    """Return the PX4 mode of a HEARTBEAT, or None if it does not use PX4 custom modes."""
    if not msg.base_mode & dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return None
    return Px4Mode.from_custom_mode(int(msg.custom_mode))


def armed_of_heartbeat(msg: MavlinkMessage) -> bool:
    """Return True if a HEARTBEAT says the vehicle is armed."""
    return bool(msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)


# --- commands ------------------------------------------------------------------------------------------


class CommandResult(IntEnum):
    """MAV_RESULT, plus outcomes seen only by the sender."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6
    #: No COMMAND_ACK after every retry.
    TIMEOUT = 100
    #: The link was not connected (no peer).
    NO_LINK = 101

    @property
    def ok(self) -> bool:
        """Return True for ACCEPTED."""
        return self is CommandResult.ACCEPTED


@dataclass(frozen=True)
class CommandLong:
    """One COMMAND_LONG: the MAV_CMD id and its seven parameters."""

    command: int
    params: tuple[float, float, float, float, float, float, float]

    @property
    def name(self) -> str:
        """Return the MAV_CMD name (e.g. ``MAV_CMD_COMPONENT_ARM_DISARM``)."""
        entry = dialect.enums["MAV_CMD"].get(self.command)
        return entry.name if entry is not None else f"MAV_CMD_{self.command}"

    def message(self, target_system: int, target_component: int, confirmation: int = 0) -> MavlinkMessage:
        """Return the COMMAND_LONG message; ``confirmation`` counts retransmissions, as MAVLink asks."""
        return dialect.MAVLink_command_long_message(
            target_system, target_component, self.command, confirmation, *self.params
        )


def _params(*values: float) -> tuple[float, float, float, float, float, float, float]:
    p = [*values, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    return (p[0], p[1], p[2], p[3], p[4], p[5], p[6])


def arm_command(arm: bool = True, force: bool = False) -> CommandLong:
    """Return MAV_CMD_COMPONENT_ARM_DISARM (param2 21196 skips PX4's checks; never used by default)."""
    return CommandLong(
        dialect.MAV_CMD_COMPONENT_ARM_DISARM, _params(1.0 if arm else 0.0, 21196.0 if force else 0.0)
    )


def set_mode_command(mode: Px4Mode) -> CommandLong:
    """Return MAV_CMD_DO_SET_MODE selecting a PX4 custom mode."""
    return CommandLong(
        dialect.MAV_CMD_DO_SET_MODE,
        _params(float(dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(mode.main), float(mode.sub)),
    )


def land_command() -> CommandLong:
    """Return MAV_CMD_NAV_LAND at the current position (PX4: switch to AUTO.LAND)."""
    nan = math.nan
    return CommandLong(dialect.MAV_CMD_NAV_LAND, _params(0.0, 0.0, 0.0, nan, nan, nan, nan))


def set_message_interval_command(message_id: int, rate_hz: float) -> CommandLong:
    """Return MAV_CMD_SET_MESSAGE_INTERVAL: stream ``message_id`` at ``rate_hz`` (0: stop, < 0: default)."""
    if rate_hz == 0.0:
        interval_us = -1.0
    elif rate_hz < 0.0:
        interval_us = 0.0
    else:
        interval_us = 1e6 / rate_hz
    return CommandLong(dialect.MAV_CMD_SET_MESSAGE_INTERVAL, _params(float(message_id), interval_us))


def request_message_command(message_id: int) -> CommandLong:
    """Return MAV_CMD_REQUEST_MESSAGE for one message (e.g. AUTOPILOT_VERSION)."""
    return CommandLong(dialect.MAV_CMD_REQUEST_MESSAGE, _params(float(message_id)))


@dataclass
class PendingCommand:
    """A command waiting for its ACK: how often it was sent and when it is due again (sender's clock, s)."""

    command: CommandLong
    target_system: int
    target_component: int
    attempts: int
    next_send_s: float
    #: When a DO_SET_MODE got its mavlink receiver's ACCEPTED and waits for the commander's verdict.
    provisional_s: float | None = None


class CommandTracker:
    """Sans-IO COMMAND_LONG retransmission: ``start`` -> bytes to send; ``on_ack``/``poll``/``settled`` ->
    results.

    One outstanding command per MAV_CMD id (MAVLink's rule); IN_PROGRESS acks extend the deadline.
    PX4 v1.16 acknowledges MAV_CMD_DO_SET_MODE twice: its mavlink receiver answers ACCEPTED at once, then
    the commander its verdict (1-8 ms later on SITL), TEMPORARILY_REJECTED for an OFFBOARD it refuses. So
    a first ACCEPTED for DO_SET_MODE is provisional: the next ACK decides, and without one ``settled``
    reports ACCEPTED ``verdict_wait_s`` later (autopilots that answer once).
    """

    def __init__(self, timeout_s: float = 0.5, retries: int = 3, verdict_wait_s: float = 0.15) -> None:
        self.timeout_s = timeout_s
        self.retries = retries
        self.verdict_wait_s = verdict_wait_s
        self.pending: dict[int, PendingCommand] = {}
        self.sent = 0
        self.retransmitted = 0
        self.timeouts = 0

    def start(
        self, command: CommandLong, target_system: int, target_component: int, now_s: float
    ) -> MavlinkMessage:
        """Register ``command`` and return the first COMMAND_LONG to send."""
        self.pending[command.command] = PendingCommand(
            command, target_system, target_component, attempts=1, next_send_s=now_s + self.timeout_s
        )
        self.sent += 1
        return command.message(target_system, target_component, 0)

    def on_ack(self, msg: MavlinkMessage, now_s: float) -> tuple[CommandLong, CommandResult] | None:
        """Return (command, result) when a COMMAND_ACK finishes a pending command, else None."""
        p = self.pending.get(int(msg.command))
        if p is None:
            return None
        try:
            result = CommandResult(int(msg.result))
        except ValueError:
            result = CommandResult.FAILED
        if result is CommandResult.IN_PROGRESS:
            p.next_send_s = now_s + self.timeout_s
            return None
        if (
            result is CommandResult.ACCEPTED
            and p.command.command == dialect.MAV_CMD_DO_SET_MODE
            and p.provisional_s is None
        ):
            p.provisional_s = now_s
            return None
        del self.pending[p.command.command]
        return p.command, result

    def settled(self, now_s: float) -> list[tuple[CommandLong, CommandResult]]:
        """Return the provisionally accepted commands whose verdict did not come within verdict_wait_s."""
        done: list[tuple[CommandLong, CommandResult]] = []
        for key, p in list(self.pending.items()):
            if p.provisional_s is not None and now_s - p.provisional_s >= self.verdict_wait_s:
                del self.pending[key]
                done.append((p.command, CommandResult.ACCEPTED))
        return done

    def poll(self, now_s: float) -> tuple[list[MavlinkMessage], list[CommandLong]]:
        """Return (retransmissions due now, commands that timed out after the last retry)."""
        resend: list[MavlinkMessage] = []
        expired: list[CommandLong] = []
        for key, p in list(self.pending.items()):
            if now_s < p.next_send_s or p.provisional_s is not None:
                continue  # (an acknowledged command waiting for its verdict is not resent)
            if p.attempts > self.retries:
                del self.pending[key]
                expired.append(p.command)
                self.timeouts += 1
                continue
            resend.append(p.command.message(p.target_system, p.target_component, p.attempts))
            p.attempts += 1
            p.next_send_s = now_s + self.timeout_s
            self.retransmitted += 1
        return resend, expired

    def cancel(self, command_id: int) -> None:
        """Forget a pending command (its caller gave up)."""
        self.pending.pop(command_id, None)


# --- setpoints -----------------------------------------------------------------------------------------

#: SET_ATTITUDE_TARGET type_mask: ignore body roll, pitch and yaw rates -> attitude + thrust setpoint.
TYPE_MASK_ATTITUDE_THRUST = (
    dialect.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | dialect.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | dialect.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)


def attitude_quaternion_ned(command: AttitudeThrustCommand) -> np.ndarray:
    """Return the wxyz attitude of FRD in NED for the core's ENU/FLU Z-Y-X command angles."""
    # Converting the three angles and building one quaternion is the same rotation as converting the ENU
    # quaternion (frames tests both), at half the cost of the two quaternion products: this runs at 100 Hz.
    euler_ned = frames.euler_enu_to_ned([command.roll_rad, command.pitch_rad, command.yaw_rad])
    return frames.quaternion_from_euler(euler_ned)


def set_attitude_target(
    command: AttitudeThrustCommand,
    thrust_normalised: float,
    time_boot_ms: int,
    target_system: int,
    target_component: int,
) -> MavlinkMessage:
    """Return SET_ATTITUDE_TARGET for ``command`` with the caller's normalised thrust (clipped to [0, 1])."""
    q = attitude_quaternion_ned(command)
    thrust = min(max(float(thrust_normalised), 0.0), 1.0)
    return dialect.MAVLink_set_attitude_target_message(
        time_boot_ms & 0xFFFFFFFF,
        target_system,
        target_component,
        TYPE_MASK_ATTITUDE_THRUST,
        [float(q[0]), float(q[1]), float(q[2]), float(q[3])],
        0.0,
        0.0,
        0.0,
        thrust,
    )


def companion_heartbeat() -> MavlinkMessage:
    """Return the companion's HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, no autopilot, active)."""
    return dialect.MAVLink_heartbeat_message(
        dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID, 0, 0, dialect.MAV_STATE_ACTIVE, 3
    )
