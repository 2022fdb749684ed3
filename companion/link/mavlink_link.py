"""The pymavlink backend of :class:`~companion.link.base.Link`: transport + sans-IO codec + PX4 rules.

Receive path (in the event loop, no queue): transport callback -> codec -> typed telemetry -> mailboxes.
Over UDP everything that waited in the socket arrives as one batch, of which only the newest frame of each
latest-wins stream is decoded (``_LATEST_ONLY``): a receive path that fell behind catches up at once on
fresh telemetry instead of feeding the estimator samples hundreds of milliseconds old (which is what lost
take-offs when the daemon was short of CPU: the attitude it fused lagged the vehicle by 80-860 ms).
Background (``run``): companion HEARTBEAT at ``heartbeat_hz``, link-loss detection, COMMAND_LONG
retransmission, stream-rate requests on every (re)connection, the setpoint watchdog, TIMESYNC replies.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from companion import frames
from companion.channels import LatestMailbox
from companion.config import LinkConfig
from companion.control.command import AttitudeThrustCommand
from companion.errors import LinkError
from companion.link import px4
from companion.link.base import SetpointWatchdog
from companion.link.codec import MavlinkCodec, MavlinkMessage, dialect, load_signing_key
from companion.link.faults import FaultyTransport
from companion.link.px4 import CommandLong, CommandResult, CommandTracker
from companion.link.telemetry import (
    BatteryState,
    HeartbeatState,
    LandedState,
    LocalPosition,
    RemoteClock,
    VehicleStatus,
    attitude_from_attitude,
    attitude_from_quaternion,
    battery_from_sys_status,
    imu_from_highres,
    is_autopilot_heartbeat,
    local_position_from_ned,
)
from companion.link.transport import Transport, open_transport, parse_connection
from companion.log import get_logger
from companion.messages import AttitudeSample, ImuSample, PositionFix

Clock = Callable[[], float]

_HOUSEKEEPING_PERIOD_S = 0.02
#: A telemetry sample mapped later than its arrival by more than this carries a bad stamp, s.
_FUTURE_TOLERANCE_S = 0.01
_ATTITUDE_FIELDS = ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")
#: The messages this link reads (``_on_message``); every other id is skipped by the codec without decoding.
_READ_MESSAGES = (
    "HEARTBEAT",
    "ATTITUDE",
    "ATTITUDE_QUATERNION",
    "HIGHRES_IMU",
    "LOCAL_POSITION_NED",
    "SYS_STATUS",
    "EXTENDED_SYS_STATE",
    "COMMAND_ACK",
    "TIMESYNC",
)
#: Streams where only the newest sample matters (everything else, e.g. COMMAND_ACK, is decoded in full).
_LATEST_ONLY = frozenset(
    getattr(dialect, f"MAVLINK_MSG_ID_{name}")
    for name in (
        "HEARTBEAT",
        "ATTITUDE",
        "ATTITUDE_QUATERNION",
        "HIGHRES_IMU",
        "LOCAL_POSITION_NED",
        "SYS_STATUS",
        "EXTENDED_SYS_STATE",
        "TIMESYNC",
    )
)
_QUATERNION_FIELDS = ("q1", "q2", "q3", "q4", "rollspeed", "pitchspeed", "yawspeed")


class MavlinkLink:
    """Link to PX4 over pymavlink's generated dialect (see :mod:`companion.link.base`)."""

    def __init__(
        self,
        config: LinkConfig,
        clock: Clock = time.monotonic,
        transport: Transport | None = None,
        time_observer: Callable[[float], None] | None = None,
    ) -> None:
        self.config = config
        self.clock = clock
        #: Called with the vehicle's own time (s) of every stamped message, so a clock can follow it.
        self.time_observer = time_observer
        raw = transport if transport is not None else open_transport(parse_connection(config.connection))
        # Fault injection (tests, benches) sits between the socket and the codec; off: not even built.
        self._transport: Transport = FaultyTransport(raw, config.faults) if config.faults.enabled else raw
        key = load_signing_key(Path(config.signing.key_file)) if config.signing.key_file else None
        self.codec = MavlinkCodec(
            config.system_id,
            config.component_id,
            signing_key=key,
            link_id=config.signing.link_id,
            require_signed=config.signing.require,
            wanted=frozenset(getattr(dialect, f"MAVLINK_MSG_ID_{name}") for name in _READ_MESSAGES),
        )
        self.attitude: LatestMailbox[AttitudeSample] = LatestMailbox("attitude")
        self.imu: LatestMailbox[ImuSample] = LatestMailbox("imu")
        self.status: LatestMailbox[VehicleStatus] = LatestMailbox("status")
        self.battery: LatestMailbox[BatteryState] = LatestMailbox("battery")
        self.local_position: LatestMailbox[LocalPosition] = LatestMailbox("local_position")
        self._hb = HeartbeatState()
        self._remote_clock = RemoteClock()
        self._tracker = CommandTracker(config.command_timeout_s, config.command_retries)
        self._waiters: dict[int, asyncio.Future[CommandResult]] = {}
        self._watchdog = SetpointWatchdog(config.setpoint_timeout_s)
        self._connected_event = asyncio.Event()
        self._target_system = config.target_system
        self._target_component = config.target_component
        self._streams_requested = False
        self._t0 = clock()
        self._error: BaseException | None = None
        self._log = get_logger("link")
        self.setpoints_sent = 0
        self.setpoints_dropped = 0
        self.vision_sent = 0
        self.watchdog_lands = 0
        self.timesync_replies = 0
        #: Telemetry samples dropped: non-finite values or an outlier timestamp.
        self.telemetry_rejected = 0
        #: SET_MESSAGE_INTERVAL requests still to send on this connection, and PX4's answers by message id.
        self._stream_requests: list[tuple[int, float]] = []
        #: Thread CPU time spent in the receive path (bytes -> mailboxes), s.
        self.receive_cpu_s = 0.0
        self.stream_results: dict[int, CommandResult] = {}
        self._unsigned_said = False

    # --- lifecycle -------------------------------------------------------------------------------------

    async def run(self) -> None:
        """Open the transport and do the background work until cancelled."""
        try:
            await self._transport.open(self._on_bytes, self._on_batch)
        except BaseException as exc:
            self._error = exc
            self._connected_event.set()
            raise
        next_heartbeat = self.clock()
        period = 1.0 / self.config.heartbeat_hz
        try:
            while True:
                now = self.clock()
                if now >= next_heartbeat:
                    self._send(px4.companion_heartbeat())
                    next_heartbeat = now + period
                self._housekeeping(now)
                await asyncio.sleep(_HOUSEKEEPING_PERIOD_S)
        finally:
            for fut in self._waiters.values():
                if not fut.done():
                    fut.set_result(CommandResult.NO_LINK)
            self._waiters.clear()
            self._transport.close()

    async def wait_connected(self, timeout_s: float) -> VehicleStatus:
        """Return the status once an autopilot heartbeat arrived; LinkError after ``timeout_s``."""
        try:
            await asyncio.wait_for(self._connected_event.wait(), timeout_s)
        except TimeoutError:
            refused = self.codec.counters.unsigned_rejected
            why = (
                f"; {refused} unsigned messages refused (link.signing.require: true). {UNSIGNED_HINT}"
                if refused
                else ""
            )
            raise LinkError(
                f"connection {self.config.connection}: no autopilot heartbeat within {timeout_s:.1f} s{why}"
            ) from None
        if self._error is not None:
            raise LinkError(f"connection {self.config.connection}: {self._error}") from self._error
        return self.vehicle_status()

    def vehicle_status(self) -> VehicleStatus:
        """Return the latest status."""
        return self._hb.snapshot(self.clock())

    # --- receive -----------------------------------------------------------------------------------------

    def _on_bytes(self, data: bytes) -> None:
        cpu0 = time.thread_time()
        now = self.clock()
        for msg in self.codec.feed(data, datagram=self._transport.datagram):
            self._on_message(msg, now)
        self.receive_cpu_s += time.thread_time() - cpu0

    def _on_batch(self, datagrams: list[bytes]) -> None:
        cpu0 = time.thread_time()
        now = self.clock()
        for msg in self.codec.feed_latest(datagrams, _LATEST_ONLY):
            self._on_message(msg, now)
        self.receive_cpu_s += time.thread_time() - cpu0

    def _on_message(self, msg: MavlinkMessage, now: float) -> None:
        name = msg.get_type()
        src_system = msg.get_srcSystem()
        if name == "HEARTBEAT":
            if not is_autopilot_heartbeat(msg):
                return
            was_connected = self._hb.connected
            self._hb.on_heartbeat(msg, now)
            if self._target_system == 0:
                self._target_system = src_system
            if not was_connected:
                self._log.info(
                    "autopilot connected", system=src_system, mode=self._hb.snapshot(now).mode_name
                )
                self._streams_requested = False
            self._connected_event.set()
            self.status.put(self._hb.snapshot(now))
            return
        if self._target_system and src_system != self._target_system:
            return
        self._hb.last_traffic_s = now
        if name == "ATTITUDE" and self.time_observer is not None:
            self.time_observer(msg.time_boot_ms * 1e-3)
        if name == "ATTITUDE":
            if self.config.attitude_message == "ATTITUDE" and self._finite(msg, _ATTITUDE_FIELDS):
                t = self._remote_clock.to_local(msg.time_boot_ms * 1e-3, now)
                if self._in_time(t, now):
                    self.attitude.put(attitude_from_attitude(msg, t))
        elif name == "ATTITUDE_QUATERNION":
            wanted = self.config.attitude_message == "ATTITUDE_QUATERNION"
            if wanted and self._finite(msg, _QUATERNION_FIELDS):
                if math.fsum(getattr(msg, f) ** 2 for f in ("q1", "q2", "q3", "q4")) < 0.5:
                    self.telemetry_rejected += 1  # not a rotation (PX4 sends unit quaternions)
                    return
                t = self._remote_clock.to_local(msg.time_boot_ms * 1e-3, now)
                if self._in_time(t, now):
                    self.attitude.put(attitude_from_quaternion(msg, t))
        elif name == "HIGHRES_IMU":
            if self._finite(msg, ("xacc", "yacc", "zacc")):
                t = self._remote_clock.to_local(msg.time_usec * 1e-6, now)
                if self._in_time(t, now):
                    self.imu.put(imu_from_highres(msg, t))
        elif name == "LOCAL_POSITION_NED":
            if self._finite(msg, ("x", "y", "z", "vx", "vy", "vz")):
                t = self._remote_clock.to_local(msg.time_boot_ms * 1e-3, now)
                self.local_position.put(local_position_from_ned(msg, t))
        elif name == "SYS_STATUS":
            self.battery.put(battery_from_sys_status(msg, now))
        elif name == "EXTENDED_SYS_STATE":
            try:
                landed = LandedState(int(msg.landed_state))
            except ValueError:
                landed = LandedState.UNDEFINED
            if landed is not self._hb.landed_state:
                self._hb.landed_state = landed
                self.status.put(self._hb.snapshot(now))
        elif name == "COMMAND_ACK":
            done = self._tracker.on_ack(msg, now)
            if done is not None:
                self._finish(done[0], done[1])
        elif name == "TIMESYNC" and msg.tc1 == 0:
            # Answer PX4's time sync requests so that it can map our timestamps (vision fixes).
            self._send(dialect.MAVLink_timesync_message(int(now * 1e9), msg.ts1))
            self.timesync_replies += 1

    def _finite(self, msg: MavlinkMessage, fields: tuple[str, ...]) -> bool:
        """Return whether the message's fields are finite numbers; otherwise drop it and count it."""
        if all(math.isfinite(getattr(msg, f)) for f in fields):
            return True
        self.telemetry_rejected += 1
        return False

    def _in_time(self, t_s: float, now: float) -> bool:
        """Return whether a sample's mapped time is usable (not in the future: a stamp the remote clock
        refused as an outlier); otherwise drop it and count it."""
        if t_s <= now + _FUTURE_TOLERANCE_S:  # also refuses NaN
            return True
        self.telemetry_rejected += 1
        return False

    # --- background ---------------------------------------------------------------------------------------

    def _housekeeping(self, now: float) -> None:
        if self.codec.signing and not self._unsigned_said:
            self._say_unsigned()
        if self._hb.check_timeout(now, self.config.link_timeout_s):
            self._log.warning("autopilot link lost", timeout_s=self.config.link_timeout_s)
            self.status.put(self._hb.snapshot(now))
        if self._hb.connected and not self._streams_requested:
            self._streams_requested = True
            self._request_streams()
        resend, expired = self._tracker.poll(now)
        for m in resend:
            self._send(m)
        for cmd in expired:
            self._finish(cmd, CommandResult.TIMEOUT)
        for cmd, result in self._tracker.settled(now):
            self._finish(cmd, result)
        # Armed only: after a landing disarm PX4 reports its mode from before LAND again (OFFBOARD), and a
        # disarmed vehicle needs no LAND.
        in_offboard = self._hb.mode == px4.OFFBOARD and self._hb.armed
        if self._watchdog.check(now, in_offboard) and self.config.stall_action == "land":
            self._log.error(
                "setpoints stopped in OFFBOARD: commanding LAND", timeout_s=self._watchdog.timeout_s
            )
            self.watchdog_lands += 1
            self._start_command(px4.land_command())

    def _say_unsigned(self) -> None:
        """Say once, clearly, that the autopilot sends unsigned messages and what the link does with them."""
        c = self.codec.counters
        if c.unsigned_rejected and self.config.signing.require:
            self._unsigned_said = True
            self._log.error(
                "the autopilot's messages are unsigned: refused (link.signing.require: true)",
                refused=c.unsigned_rejected,
                hint=UNSIGNED_HINT,
            )
        elif c.unsigned_accepted and not self.config.signing.require:
            self._unsigned_said = True
            self._log.warning(
                "the autopilot's messages are unsigned: accepted (link.signing.require: false), ours signed",
                hint=UNSIGNED_HINT,
            )

    def _request_streams(self) -> None:
        """Queue the stream-rate requests of a (re)connection: the ones we read at our rates, the ones we
        never read stopped. MAVLink allows one outstanding command per MAV_CMD id, so they go one by one
        (the next when the previous is answered or timed out): see ``_next_stream_request``."""
        self._stream_requests = stream_requests(self.config)
        self._next_stream_request()

    def _next_stream_request(self) -> None:
        if not self._stream_requests or not self._transport.connected:
            return
        msg_id, rate = self._stream_requests.pop(0)
        fut = self._start_command(px4.set_message_interval_command(msg_id, rate))
        fut.add_done_callback(lambda f: self._stream_request_done(msg_id, f))

    def _stream_request_done(self, msg_id: int, fut: asyncio.Future[CommandResult]) -> None:
        result = fut.result()
        self.stream_results[msg_id] = result
        if result is not CommandResult.CANCELLED:
            self._next_stream_request()

    # --- commands ------------------------------------------------------------------------------------------

    def _start_command(self, command: CommandLong) -> asyncio.Future[CommandResult]:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[CommandResult] = loop.create_future()
        if not self._transport.connected:
            fut.set_result(CommandResult.NO_LINK)
            return fut
        old = self._waiters.pop(command.command, None)
        if old is not None and not old.done():
            old.set_result(CommandResult.CANCELLED)
        self._waiters[command.command] = fut
        self._send(self._tracker.start(command, self._target_system, self._target_component, self.clock()))
        return fut

    def _finish(self, command: CommandLong, result: CommandResult) -> None:
        fut = self._waiters.pop(command.command, None)
        if fut is not None and not fut.done():
            fut.set_result(result)
        if not result.ok:
            self._log.warning("command not accepted", command=command.name, result=result.name)

    async def command(self, command: CommandLong) -> CommandResult:
        """Send a COMMAND_LONG and return PX4's result (or TIMEOUT after the retries)."""
        return await self._start_command(command)

    async def arm(self) -> CommandResult:
        """Arm the vehicle."""
        return await self.command(px4.arm_command(True))

    async def disarm(self) -> CommandResult:
        """Disarm the vehicle."""
        return await self.command(px4.arm_command(False))

    async def request_offboard(self) -> CommandResult:
        """Switch to OFFBOARD."""
        return await self.command(px4.set_mode_command(px4.OFFBOARD))

    async def set_mode(self, mode: px4.Px4Mode) -> CommandResult:
        """Switch to any PX4 mode."""
        return await self.command(px4.set_mode_command(mode))

    async def land(self) -> CommandResult:
        """Switch to AUTO.LAND."""
        return await self.command(px4.land_command())

    async def set_message_rate(self, message_id: int, rate_hz: float) -> CommandResult:
        """Ask PX4 to stream ``message_id`` at ``rate_hz``."""
        return await self.command(px4.set_message_interval_command(message_id, rate_hz))

    # --- send ------------------------------------------------------------------------------------------

    def _send(self, msg: MavlinkMessage) -> bool:
        return self._transport.send(self.codec.pack(msg))

    def send_message(self, msg: MavlinkMessage) -> bool:
        """Send any MAVLink message on this link now (tools, benches); return False if it was not sent."""
        return self._send(msg)

    def _time_boot_ms(self) -> int:
        return int((self.clock() - self._t0) * 1000.0)

    def send_setpoint(self, command: AttitudeThrustCommand, thrust_normalised: float) -> bool:
        """Send SET_ATTITUDE_TARGET (type_mask 7) for ``command``; feeds the watchdog."""
        self._watchdog.fed(self.clock())
        msg = px4.set_attitude_target(
            command, thrust_normalised, self._time_boot_ms(), self._target_system, self._target_component
        )
        ok = self._send(msg)
        if ok:
            self.setpoints_sent += 1
        else:
            self.setpoints_dropped += 1
        return ok

    def forward_position_fix(self, fix: PositionFix) -> bool:
        """Forward a camera fix (ENU) as VISION_POSITION_ESTIMATE or ODOMETRY (NED) when enabled."""
        if not self.config.vision.enabled:
            return False
        ok = self._send(vision_message(fix, self.config.vision.message))
        if ok:
            self.vision_sent += 1
        return ok

    def counters(self) -> dict[str, float]:
        """Return the link's counters for ``status``."""
        out: dict[str, float] = {f"parse_{k}": float(v) for k, v in self.codec.counters.as_dict().items()}
        tc = self._transport.counters
        out.update(
            packets_in=tc.packets_in,
            packets_out=tc.packets_out,
            foreign_packets=tc.foreign_packets,
            send_dropped=tc.send_dropped,
            setpoints_sent=self.setpoints_sent,
            setpoints_dropped=self.setpoints_dropped,
            vision_sent=self.vision_sent,
            heartbeats_in=self._hb.heartbeats,
            link_losses=self._hb.link_losses,
            commands_sent=self._tracker.sent,
            commands_retransmitted=self._tracker.retransmitted,
            commands_timed_out=self._tracker.timeouts,
            watchdog_trips=self._watchdog.trips,
            watchdog_lands=self.watchdog_lands,
            timesync_replies=self.timesync_replies,
            telemetry_rejected=self.telemetry_rejected,
            clock_outliers=self._remote_clock.outliers,
            receive_batches=getattr(self._transport, "batches", 0),
            receive_max_batch=getattr(self._transport, "max_batch", 0),
            streams_configured=sum(1 for r in self.stream_results.values() if r.ok),
            streams_refused=sum(1 for r in self.stream_results.values() if not r.ok),
        )
        for box in (self.attitude, self.imu, self.status, self.battery, self.local_position):
            out[f"mailbox_{box.name}_drops"] = box.drops
        if isinstance(self._transport, FaultyTransport):
            out.update(self._transport.stats())
        return out


#: What to do about an autopilot that does not sign (said with the refusal).
UNSIGNED_HINT = (
    "PX4 v1.16 does not sign its MAVLink (its mavlink module has no SETUP_SIGNING): on a wired link set "
    "link.signing.require: false, or sign between a MAVLink router beside PX4 and this daemon"
)


def stream_requests(config: LinkConfig) -> list[tuple[int, float]]:
    """Return the (message id, rate Hz; 0 = stop) requests of a connection: attitude and IMU at the
    configured rates first, then every stream in ``stop_streams`` except the attitude message in use."""
    out: list[tuple[int, float]] = []
    att_id = getattr(dialect, f"MAVLINK_MSG_ID_{config.attitude_message}")
    if config.attitude_rate_hz > 0.0:
        out.append((att_id, config.attitude_rate_hz))
    if config.imu_rate_hz > 0.0:
        out.append((dialect.MAVLINK_MSG_ID_HIGHRES_IMU, config.imu_rate_hz))
    for name in config.stop_streams:
        msg_id = getattr(dialect, f"MAVLINK_MSG_ID_{name}")
        if msg_id != att_id:
            out.append((msg_id, 0.0))
    return out


def vision_message(fix: PositionFix, kind: str) -> MavlinkMessage:
    """Return VISION_POSITION_ESTIMATE or ODOMETRY (NED/FRD, time in us of the daemon clock) for a fix."""
    p = frames.enu_to_ned(fix.position_m)
    cov_enu = np.asarray(fix.covariance_m2, dtype=np.float64)
    # Swapping x and y turns an ENU covariance into NED (the sign of z does not change a variance).
    perm = [1, 0, 2]
    cov = cov_enu[np.ix_(perm, perm)]
    usec = int(fix.t_s * 1e6)
    nan = math.nan
    if kind == "odometry":
        q = (
            frames.quaternion_enu_to_ned(fix.attitude_wxyz)
            if fix.attitude_wxyz is not None
            else np.array([nan, 0.0, 0.0, 0.0])
        )
        pose_cov = [nan] * 21
        pose_cov[0], pose_cov[1], pose_cov[2] = cov[0, 0], cov[0, 1], cov[0, 2]
        pose_cov[6], pose_cov[7], pose_cov[11] = cov[1, 1], cov[1, 2], cov[2, 2]
        return dialect.MAVLink_odometry_message(
            usec,
            dialect.MAV_FRAME_LOCAL_NED,
            dialect.MAV_FRAME_BODY_FRD,
            float(p[0]),
            float(p[1]),
            float(p[2]),
            [float(v) for v in q],
            nan,
            nan,
            nan,
            nan,
            nan,
            nan,
            pose_cov,
            [nan] * 21,
            0,
            dialect.MAV_ESTIMATOR_TYPE_VISION,
            0,
        )
    euler = (
        frames.euler_enu_to_ned(frames.euler_from_quaternion(fix.attitude_wxyz))
        if fix.attitude_wxyz is not None
        else np.array([nan, nan, nan])
    )
    covariance = [nan] * 21
    covariance[0], covariance[1], covariance[2] = cov[0, 0], cov[0, 1], cov[0, 2]
    covariance[6], covariance[7], covariance[11] = cov[1, 1], cov[1, 2], cov[2, 2]
    return dialect.MAVLink_vision_position_estimate_message(
        usec,
        float(p[0]),
        float(p[1]),
        float(p[2]),
        float(euler[0]),
        float(euler[1]),
        float(euler[2]),
        covariance,
    )
