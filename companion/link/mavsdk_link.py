"""The MAVSDK backend of :class:`~companion.link.base.Link` (optional: ``pip install 'companion[mavsdk]'``).

Uses the PyPI ``mavsdk`` 4.x package: a ctypes binding of MAVSDK's C API with the library bundled (no
``mavsdk_server``). MAVSDK owns the MAVLink side: its own threads receive and parse, send its HEARTBEAT as a
companion computer, retry commands and re-send the offboard setpoint.

Telemetry is *read* from MAVSDK, not subscribed to. MAVSDK runs every subscription callback on one thread of
its own through a queue of at most 100 callbacks (``call_user_callback``, drops beyond); a Python callback
there must take the GIL, several times (the callback, the struct's destroy call, the hand-off to the event
loop). In the daemon, where the loop and the vision thread hold the GIL most of the time, that thread fell
behind PX4's telemetry (~250 callbacks a second on SITL, half of them the body rates twice, from ATTITUDE and
from ATTITUDE_QUATERNION), and each sample reached the loop late but was stamped with its arrival there, as
if fresh. So the attitude and IMU mailboxes read through: ``take()`` (the 100 Hz tick)
first copies MAVSDK's latest value (a getter is a locked copy, 8-20 us, no I/O) and keeps it when its
vehicle timestamp moved (``time_boot_ms`` of ATTITUDE/ATTITUDE_QUATERNION, ``time_usec`` of HIGHRES_IMU).
The timestamp is mapped onto the daemon clock (:class:`~companion.link.telemetry.RemoteClock`) and handed to
``time_observer``, so that the daemon's vehicle clock follows PX4's, as with the pymavlink backend. The
link's own task reads them too every ``_STATUS_PERIOD_S`` (for a consumer that takes rarely), with mode,
arming, landed state, the link, battery and local position.

Streams are configured as the pymavlink backend configures them (:func:`~companion.link.mavlink_link.
stream_requests`: the attitude message and HIGHRES_IMU at the configured rates, ``link.stop_streams``
stopped), one SET_MESSAGE_INTERVAL at a time through MAVSDK's MavlinkDirect plugin, which exists only while
they are sent: alive, it converts every incoming message to JSON.

Calls that wait for an ACK (arm, offboard start, land) run in the default thread executor;
``Offboard.set_attitude`` only stores and sends, so it is called directly.

MAVSDK's offboard plugin re-sends the last setpoint at 20 Hz on its own: without care a dead controller
would keep PX4 in OFFBOARD forever. The :class:`~companion.link.base.SetpointWatchdog` checks that
``send_setpoint`` keeps being called; when it stops for ``setpoint_timeout_s`` while the vehicle is armed in
OFFBOARD the link commands LAND (PX4 leaves OFFBOARD, and MAVSDK stops re-sending once the heartbeats show
another mode); if LAND is refused it calls ``Offboard.stop()`` (stops the re-sending and asks for Hold).
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from companion import frames
from companion.channels import LatestMailbox
from companion.config import LinkConfig
from companion.control.command import AttitudeThrustCommand
from companion.errors import LinkError
from companion.link import px4
from companion.link.base import SetpointWatchdog
from companion.link.mavlink_link import stream_requests
from companion.link.px4 import CommandResult
from companion.link.telemetry import BatteryState, LandedState, LocalPosition, RemoteClock, VehicleStatus
from companion.link.transport import parse_connection
from companion.log import get_logger
from companion.messages import AttitudeSample, ImuSample, PositionFix

Clock = Callable[[], float]
T = TypeVar("T")

#: How often the link's task reads MAVSDK's state (mode, arming, landed state, link, battery, local position,
#: and attitude and IMU for a consumer that takes rarely) and runs the setpoint watchdog, s.
_STATUS_PERIOD_S = 0.02
#: A telemetry sample mapped later than its arrival by more than this carries a bad stamp, s.
_FUTURE_TOLERANCE_S = 0.01

_FLIGHT_MODES: dict[str, px4.Px4Mode] = {
    "READY": px4.Px4Mode(px4.MainMode.AUTO, px4.AutoSubMode.READY),
    "TAKEOFF": px4.AUTO_TAKEOFF,
    "HOLD": px4.AUTO_LOITER,
    "MISSION": px4.Px4Mode(px4.MainMode.AUTO, px4.AutoSubMode.MISSION),
    "RETURN_TO_LAUNCH": px4.AUTO_RTL,
    "LAND": px4.AUTO_LAND,
    "OFFBOARD": px4.OFFBOARD,
    "MANUAL": px4.MANUAL,
    "ALTCTL": px4.ALTCTL,
    "POSCTL": px4.POSCTL,
    "ACRO": px4.Px4Mode(px4.MainMode.ACRO),
    "STABILIZED": px4.STABILIZED,
}


def mavsdk_url(connection: str) -> str:
    """Return MAVSDK's connection URL for a pymavlink-style connection string."""
    spec = parse_connection(connection)
    if spec.kind == "serial":
        return f"serial://{spec.device}:{spec.baud}"
    return f"{spec.kind}://{spec.host}:{spec.port}"


def _import_mavsdk() -> Any:
    try:
        import mavsdk
    except ImportError:
        raise LinkError(
            "link.backend = mavsdk needs the optional mavsdk package: pip install 'companion[mavsdk]'"
        ) from None
    return mavsdk


def command_long_json(command: px4.CommandLong, target_system: int, target_component: int) -> str:
    """Return the COMMAND_LONG fields of ``command`` as the JSON object MAVSDK's MavlinkDirect sends."""
    fields: dict[str, float | int] = {
        "target_system": target_system,
        "target_component": target_component,
        "command": command.command,
        "confirmation": 0,
    }
    fields.update({f"param{i + 1}": float(p) for i, p in enumerate(command.params)})
    return json.dumps(fields)


def result_of_ack(fields_json: str) -> CommandResult:
    """Return the MAV_RESULT of a COMMAND_ACK given as MavlinkDirect's JSON fields (FAILED if unreadable)."""
    try:
        value = int(json.loads(fields_json)["result"])
    except (ValueError, KeyError, TypeError):
        return CommandResult.FAILED
    try:
        return CommandResult(value)
    except ValueError:
        return CommandResult.FAILED


class ReadThroughMailbox(LatestMailbox[T]):
    """A latest-wins mailbox that reads the newest value from its source first (``refresh``: MAVSDK's
    latest telemetry, a locked copy in memory) whenever it is taken or peeked, so a consumer gets the sample
    that MAVSDK holds at that moment and not one that waited for another task to run."""

    def __init__(self, name: str, refresh: Callable[[], None]) -> None:
        super().__init__(name)
        self._refresh = refresh

    def take(self) -> T | None:
        """Return the unread value after reading the source, and mark it read (None when nothing new)."""
        self._refresh()
        return super().take()

    def peek(self) -> T | None:
        """Return the latest value after reading the source, without consuming it."""
        self._refresh()
        return super().peek()

    async def get(self) -> T:
        """Return the next unread value, reading the source every ``_STATUS_PERIOD_S`` until there is one."""
        while True:
            value = self.take()
            if value is not None:
                return value
            await asyncio.sleep(_STATUS_PERIOD_S)


class MavsdkLink:
    """Link to PX4 through MAVSDK (see the module docstring)."""

    def __init__(
        self,
        config: LinkConfig,
        clock: Clock = time.monotonic,
        url: str | None = None,
        time_observer: Callable[[float], None] | None = None,
    ) -> None:
        if config.signing.key_file:
            raise LinkError("link.signing: the mavsdk backend does not sign; use link.backend = pymavlink")
        self._mavsdk = _import_mavsdk()
        self.config = config
        self.clock = clock
        #: Called with the vehicle's own time (s) of every new attitude sample, so a clock can follow it.
        self.time_observer = time_observer
        self.url = url if url is not None else mavsdk_url(config.connection)
        self.attitude: LatestMailbox[AttitudeSample] = ReadThroughMailbox("attitude", self._read_attitude)
        self.imu: LatestMailbox[ImuSample] = ReadThroughMailbox("imu", self._read_imu)
        self.status: LatestMailbox[VehicleStatus] = LatestMailbox("status")
        self.battery: LatestMailbox[BatteryState] = LatestMailbox("battery")
        self.local_position: LatestMailbox[LocalPosition] = LatestMailbox("local_position")
        self._watchdog = SetpointWatchdog(config.setpoint_timeout_s)
        self._remote_clock = RemoteClock()
        self._connected = asyncio.Event()
        self._sdk: Any = None
        self._system: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._telemetry: Any = None
        self._mocap: Any = None
        self._quaternion = config.attitude_message == "ATTITUDE_QUATERNION"
        self._mode: px4.Px4Mode | None = None
        self._armed = False
        self._landed = LandedState.UNDEFINED
        self._link_up = False
        #: Vehicle timestamps (us) of the last attitude and IMU samples taken: a sample is new when it moves.
        self._attitude_stamp_us = 0
        self._imu_stamp_us = 0
        self._last_battery: tuple[float, float, float] | None = None
        self._last_position: tuple[float, ...] | None = None
        self._streams_task: asyncio.Task[None] | None = None
        self._error: BaseException | None = None
        self._log = get_logger("link.mavsdk")
        self.setpoints_sent = 0
        self.setpoints_dropped = 0
        self.vision_sent = 0
        self.watchdog_lands = 0
        self.watchdog_stops = 0
        #: MAVSDK reads of the attitude and of the IMU (a read finds a new sample or not).
        self.attitude_reads = 0
        self.imu_reads = 0
        #: Telemetry samples dropped: non-finite values or an outlier timestamp.
        self.telemetry_rejected = 0
        #: Thread CPU time spent reading telemetry from MAVSDK (getters -> mailboxes), s.
        self.receive_cpu_s = 0.0
        #: PX4's answers to the stream-rate requests of this connection, by message id.
        self.stream_results: dict[int, CommandResult] = {}

    # --- lifecycle ---------------------------------------------------------------------------------------

    async def run(self) -> None:
        """Create MAVSDK, wait for the autopilot, then poll telemetry and watch setpoints until cancelled."""
        m = self._mavsdk
        try:
            cfg = m.Configuration.create_manual(self.config.system_id, self.config.component_id, True)
            self._sdk = m.Mavsdk(cfg)
            self._sdk.add_any_connection_with_handle(self.url)
        except Exception as exc:
            self._error = LinkError(f"connection {self.url}: {exc}")
            self._connected.set()
            raise self._error from None
        try:
            system = await self._first_autopilot()
            self._attach(system)
            while True:
                now = self.clock()
                self._read_status(now)
                self._read_attitude()
                self._read_imu()
                # Armed only: after a landing disarm PX4 reports its mode from before LAND again (OFFBOARD).
                in_offboard = self._mode == px4.OFFBOARD and self._armed
                if self._watchdog.check(now, in_offboard) and self.config.stall_action == "land":
                    await self._stall_failsafe()
                await asyncio.sleep(_STATUS_PERIOD_S)
        finally:
            if self._streams_task is not None:
                self._streams_task.cancel()
            sdk, self._sdk = self._sdk, None
            if sdk is not None:
                await asyncio.get_running_loop().run_in_executor(None, sdk.destroy)

    async def _first_autopilot(self) -> Any:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()

        def deliver(system: Any) -> None:
            if not fut.done():
                fut.set_result(system)

        def on_result(system: Any) -> None:  # on MAVSDK's thread, once
            loop.call_soon_threadsafe(deliver, system)

        handle = self._sdk.first_autopilot_async(-1.0, on_result)
        try:
            return await fut
        finally:
            self._sdk.cancel_first_autopilot(handle)

    def _attach(self, system: Any) -> None:
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.mocap import Mocap
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        self._system = system
        self._action = Action(system)
        self._offboard = Offboard(system)
        self._telemetry = Telemetry(system)
        self._mocap = Mocap(system)
        self._read_status(self.clock())
        self._connected.set()

    async def wait_connected(self, timeout_s: float) -> VehicleStatus:
        """Return the status once MAVSDK found the autopilot; LinkError after ``timeout_s``."""
        try:
            await asyncio.wait_for(self._connected.wait(), timeout_s)
        except TimeoutError:
            raise LinkError(f"connection {self.url}: no autopilot within {timeout_s:.1f} s") from None
        if self._error is not None:
            raise LinkError(str(self._error)) from self._error
        return self.vehicle_status()

    def vehicle_status(self) -> VehicleStatus:
        """Return the latest status."""
        return VehicleStatus(
            t_s=self.clock(),
            mode=self._mode,
            armed=self._armed,
            landed_state=self._landed,
            system_status=0,
            connected=self._link_up,
            autopilot=12 if self._system is not None else 0,
        )

    # --- telemetry (event loop) ----------------------------------------------------------------------------

    def _read_attitude(self) -> None:
        """Put MAVSDK's latest attitude sample into ``attitude`` if it is one not seen before."""
        tel = self._telemetry
        if tel is None:
            return
        cpu0 = time.thread_time()
        self.attitude_reads += 1
        if self._quaternion:
            q = tel.attitude_quaternion()
            if q.timestamp_us != self._attitude_stamp_us:
                self._attitude_stamp_us = q.timestamp_us
                self._take_quaternion(q, tel.attitude_angular_velocity_body(), self.clock())
        else:
            e = tel.attitude_euler()
            if e.timestamp_us != self._attitude_stamp_us:
                self._attitude_stamp_us = e.timestamp_us
                self._take_euler(e, tel.attitude_angular_velocity_body(), self.clock())
        self.receive_cpu_s += time.thread_time() - cpu0

    def _read_imu(self) -> None:
        """Put MAVSDK's latest HIGHRES_IMU sample into ``imu`` if it is one not seen before."""
        tel = self._telemetry
        if tel is None:
            return
        cpu0 = time.thread_time()
        self.imu_reads += 1
        imu = tel.imu()
        if imu.timestamp_us != self._imu_stamp_us:
            self._imu_stamp_us = imu.timestamp_us
            self._take_imu(imu, self.clock())
        self.receive_cpu_s += time.thread_time() - cpu0

    def _stamp(self, vehicle_us: int, now: float) -> float:
        """Return the daemon time of a sample stamped ``vehicle_us`` (vehicle clock) seen at ``now``."""
        return self._remote_clock.to_local(vehicle_us * 1e-6, now)

    def _usable(self, values: tuple[float, ...], t_s: float, now: float) -> bool:
        """Return whether a sample is finite and not from the future; otherwise count it as rejected."""
        if all(math.isfinite(v) for v in values) and t_s <= now + _FUTURE_TOLERANCE_S:  # also refuses NaN
            return True
        self.telemetry_rejected += 1
        return False

    def _take_euler(self, e: Any, w: Any, now: float) -> None:
        # ATTITUDE: MAVSDK sets the Euler angles and the body rates from the same message.
        values = (e.roll_deg, e.pitch_deg, e.yaw_deg, w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s)
        if self.time_observer is not None:
            self.time_observer(e.timestamp_us * 1e-6)
        t = self._stamp(e.timestamp_us, now)
        if not self._usable(values, t, now):
            return
        euler_ned = np.radians(np.array(values[:3], dtype=np.float64))
        rates_frd = np.array(values[3:], dtype=np.float64)
        self.attitude.put(
            AttitudeSample(
                t_s=t,
                euler_rad=frames.euler_ned_to_enu(euler_ned),
                body_rates_rad_s=frames.frd_to_flu(rates_frd),
            )
        )

    def _take_quaternion(self, q: Any, w: Any, now: float) -> None:
        values = (q.w, q.x, q.y, q.z, w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s)
        if self.time_observer is not None:
            self.time_observer(q.timestamp_us * 1e-6)
        t = self._stamp(q.timestamp_us, now)
        if not self._usable(values, t, now):
            return
        q_ned = np.array(values[:4], dtype=np.float64)
        if float(q_ned @ q_ned) < 0.5:
            self.telemetry_rejected += 1  # not a rotation (PX4 sends unit quaternions)
            return
        self.attitude.put(
            AttitudeSample(
                t_s=t,
                euler_rad=frames.euler_from_quaternion(frames.quaternion_ned_to_enu(q_ned)),
                body_rates_rad_s=frames.frd_to_flu(np.array(values[4:], dtype=np.float64)),
            )
        )

    def _take_imu(self, imu: Any, now: float) -> None:
        a = imu.acceleration_frd
        values = (a.forward_m_s2, a.right_m_s2, a.down_m_s2)
        t = self._stamp(imu.timestamp_us, now)
        if not self._usable(values, t, now):
            return
        self.imu.put(
            ImuSample(t_s=t, specific_force_flu_m_s2=frames.frd_to_flu(np.array(values, dtype=np.float64)))
        )

    def _read_status(self, now: float) -> None:
        """Read mode, arming, landed state and the link (a status is put when one changed), battery and
        local position (put when they changed), and (re)configure the streams on a new connection."""
        tel, system = self._telemetry, self._system
        if tel is None or system is None:
            return
        cpu0 = time.thread_time()
        connected = bool(system.is_connected())
        mode = _FLIGHT_MODES.get(tel.flight_mode().name)
        armed = bool(tel.armed())
        value = int(tel.landed_state())
        landed = LandedState(value) if value in LandedState._value2member_map_ else LandedState.UNDEFINED
        if connected and not self._link_up:
            self._log.info("autopilot connected", url=self.url, mode=mode.name if mode else "NONE")
            self._configure_streams()
        elif self._link_up and not connected:
            self._log.warning("autopilot link lost", url=self.url)
        if (connected, mode, armed, landed) != (self._link_up, self._mode, self._armed, self._landed):
            self._link_up, self._mode, self._armed, self._landed = connected, mode, armed, landed
            self.status.put(self.vehicle_status())
        b = tel.battery()
        battery = (float(b.voltage_v), float(b.current_battery_a), float(b.remaining_percent) / 100.0)
        if battery != self._last_battery and not all(math.isnan(x) for x in battery):
            self._last_battery = battery
            self.battery.put(BatteryState(now, *battery))
        pv = tel.position_velocity_ned()
        p, v = pv.position, pv.velocity
        ned = (p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s)
        if ned != self._last_position and all(math.isfinite(x) for x in ned):
            self._last_position = ned
            self.local_position.put(
                LocalPosition(
                    t_s=now,
                    position_m=frames.ned_to_enu(np.array(ned[:3], dtype=np.float64)),
                    velocity_m_s=frames.ned_to_enu(np.array(ned[3:], dtype=np.float64)),
                )
            )
        self.receive_cpu_s += time.thread_time() - cpu0

    # --- streams -----------------------------------------------------------------------------------------

    def _configure_streams(self) -> None:
        if self._streams_task is not None and not self._streams_task.done():
            self._streams_task.cancel()
        self._streams_task = asyncio.get_running_loop().create_task(
            self._request_streams(), name="mavsdk-streams"
        )

    async def _request_streams(self) -> None:
        """Send the connection's SET_MESSAGE_INTERVAL requests one by one (MAVLink allows one outstanding
        command per MAV_CMD id) and record PX4's answers; MavlinkDirect lives only for as long."""
        from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage

        loop = asyncio.get_running_loop()
        direct = MavlinkDirect(self._system)
        target = (self.config.target_system or 1, self.config.target_component)
        try:
            for msg_id, rate_hz in stream_requests(self.config):
                cmd = px4.set_message_interval_command(msg_id, rate_hz)
                message = MavlinkMessage("COMMAND_LONG", 0, 0, *target, command_long_json(cmd, *target))
                try:
                    ack = await loop.run_in_executor(None, direct.send_command, message)
                except Exception as exc:  # MavlinkDirectError: no final ACK (timeout, no system)
                    result = _result_of(exc)
                else:
                    result = result_of_ack(ack.fields_json)
                self.stream_results[msg_id] = result
        finally:
            await loop.run_in_executor(None, direct.destroy)

    # --- commands -----------------------------------------------------------------------------------------

    async def _call(self, fn: Callable[[], Any]) -> CommandResult:
        if self._system is None:
            return CommandResult.NO_LINK
        try:
            await asyncio.get_running_loop().run_in_executor(None, fn)
        except Exception as exc:  # MAVSDK raises ActionError/OffboardError carrying a result enum
            return _result_of(exc)
        return CommandResult.ACCEPTED

    async def arm(self) -> CommandResult:
        """Arm the vehicle."""
        return await self._call(lambda: self._action.arm())

    async def disarm(self) -> CommandResult:
        """Disarm the vehicle."""
        return await self._call(lambda: self._action.disarm())

    async def request_offboard(self) -> CommandResult:
        """Switch to OFFBOARD (MAVSDK refuses locally until a setpoint was set)."""
        return await self._call(lambda: self._offboard.start())

    async def land(self) -> CommandResult:
        """Switch to AUTO.LAND."""
        return await self._call(lambda: self._action.land())

    async def _stall_failsafe(self) -> None:
        self._log.error("setpoints stopped in OFFBOARD: commanding LAND", timeout_s=self._watchdog.timeout_s)
        self.watchdog_lands += 1
        result = await self.land()
        if not result.ok:
            self._log.error("LAND refused: stopping MAVSDK's offboard re-sending", result=result.name)
            self.watchdog_stops += 1
            await self._call(lambda: self._offboard.stop())

    # --- send ---------------------------------------------------------------------------------------------

    def send_setpoint(self, command: AttitudeThrustCommand, thrust_normalised: float) -> bool:
        """Set the offboard attitude (MAVSDK sends it now and re-sends it at 20 Hz); feeds the watchdog."""
        self._watchdog.fed(self.clock())
        if self._offboard is None:
            self.setpoints_dropped += 1
            return False
        from mavsdk.plugins.offboard import Attitude

        euler_ned = frames.euler_enu_to_ned([command.roll_rad, command.pitch_rad, command.yaw_rad])
        thrust = min(max(float(thrust_normalised), 0.0), 1.0)
        try:
            self._offboard.set_attitude(
                Attitude(
                    math.degrees(euler_ned[0]), math.degrees(euler_ned[1]), math.degrees(euler_ned[2]), thrust
                )
            )
        except Exception:
            self.setpoints_dropped += 1
            return False
        self.setpoints_sent += 1
        return True

    def forward_position_fix(self, fix: PositionFix) -> bool:
        """Forward a fix through MAVSDK's mocap plugin (VISION_POSITION_ESTIMATE) when enabled."""
        if not self.config.vision.enabled or self._mocap is None:
            return False
        from mavsdk.plugins.mocap import AngleBody, Covariance, PositionBody, VisionPositionEstimate

        p = frames.enu_to_ned(fix.position_m)
        if fix.attitude_wxyz is not None:
            e = frames.euler_enu_to_ned(frames.euler_from_quaternion(fix.attitude_wxyz))
        else:
            e = np.array([math.nan, math.nan, math.nan])
        c = np.asarray(fix.covariance_m2)[np.ix_([1, 0, 2], [1, 0, 2])]
        cov = [math.nan] * 21
        cov[0], cov[1], cov[2], cov[6], cov[7], cov[11] = c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2]
        try:
            self._mocap.set_vision_position_estimate(
                VisionPositionEstimate(
                    int(fix.t_s * 1e6),
                    PositionBody(float(p[0]), float(p[1]), float(p[2])),
                    AngleBody(float(e[0]), float(e[1]), float(e[2])),
                    Covariance(cov),
                    0,
                )
            )
        except Exception:
            return False
        self.vision_sent += 1
        return True

    def counters(self) -> dict[str, float]:
        """Return the link's counters for ``status``."""
        out: dict[str, float] = {
            "setpoints_sent": self.setpoints_sent,
            "setpoints_dropped": self.setpoints_dropped,
            "vision_sent": self.vision_sent,
            "watchdog_trips": self._watchdog.trips,
            "watchdog_lands": self.watchdog_lands,
            "watchdog_stops": self.watchdog_stops,
            "attitude_reads": self.attitude_reads,
            "imu_reads": self.imu_reads,
            "telemetry_rejected": self.telemetry_rejected,
            "clock_outliers": self._remote_clock.outliers,
            "streams_configured": sum(1 for r in self.stream_results.values() if r.ok),
            "streams_refused": sum(1 for r in self.stream_results.values() if not r.ok),
        }
        for box in (self.attitude, self.imu, self.status, self.battery, self.local_position):
            out[f"mailbox_{box.name}_drops"] = box.drops
        return out


def _result_of(exc: Exception) -> CommandResult:
    name = getattr(getattr(exc, "result", None), "name", "")
    return {
        "SUCCESS": CommandResult.ACCEPTED,
        "COMMAND_DENIED": CommandResult.TEMPORARILY_REJECTED,
        "COMMAND_DENIED_NOT_LANDED": CommandResult.TEMPORARILY_REJECTED,
        "COMMAND_DENIED_LANDED_STATE_UNKNOWN": CommandResult.TEMPORARILY_REJECTED,
        "TIMEOUT": CommandResult.TIMEOUT,
        "NO_SYSTEM": CommandResult.NO_LINK,
        "CONNECTION_ERROR": CommandResult.NO_LINK,
        "UNSUPPORTED": CommandResult.UNSUPPORTED,
        "NO_SETPOINT_SET": CommandResult.DENIED,
        "BUSY": CommandResult.TEMPORARILY_REJECTED,
    }.get(name, CommandResult.FAILED)
