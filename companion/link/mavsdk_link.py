"""The MAVSDK backend of :class:`~companion.link.base.Link` (optional: ``pip install 'companion[mavsdk]'``).

Uses the PyPI ``mavsdk`` 4.x package: a ctypes binding of MAVSDK's C API with the library bundled (no
``mavsdk_server``). Its synchronous plugins are used directly: telemetry callbacks arrive on MAVSDK's own
thread and are handed to the event loop with ``call_soon_threadsafe`` into the same latest-wins mailboxes
as the pymavlink backend; calls that wait for an ACK (arm, offboard start, land) run in the default
thread executor; ``Offboard.set_attitude`` only stores and sends, so it is called directly.

MAVSDK owns the MAVLink side (its own HEARTBEAT as a companion computer, command retries, message-rate
requests). Its offboard plugin re-sends the last setpoint at 20 Hz on its own: without care a dead
controller would keep PX4 in OFFBOARD forever. The :class:`~companion.link.base.SetpointWatchdog` checks
that ``send_setpoint`` keeps being called; when it stops for ``setpoint_timeout_s`` in OFFBOARD the link
commands LAND (PX4 leaves OFFBOARD, and MAVSDK stops re-sending once the heartbeats show another mode);
if LAND is refused it calls ``Offboard.stop()`` (stops the re-sending and asks for Hold).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from companion import frames
from companion.channels import LatestMailbox
from companion.config import LinkConfig
from companion.control.command import AttitudeThrustCommand
from companion.errors import LinkError
from companion.link import px4
from companion.link.base import SetpointWatchdog
from companion.link.px4 import CommandResult
from companion.link.telemetry import BatteryState, LandedState, LocalPosition, VehicleStatus
from companion.link.transport import parse_connection
from companion.log import get_logger
from companion.messages import AttitudeSample, ImuSample, PositionFix

Clock = Callable[[], float]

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


class MavsdkLink:
    """Link to PX4 through MAVSDK (see the module docstring)."""

    def __init__(self, config: LinkConfig, clock: Clock = time.monotonic, url: str | None = None) -> None:
        if config.signing.key_file:
            raise LinkError("link.signing: the mavsdk backend does not sign; use link.backend = pymavlink")
        self._mavsdk = _import_mavsdk()
        self.config = config
        self.clock = clock
        self.url = url if url is not None else mavsdk_url(config.connection)
        self.attitude: LatestMailbox[AttitudeSample] = LatestMailbox("attitude")
        self.imu: LatestMailbox[ImuSample] = LatestMailbox("imu")
        self.status: LatestMailbox[VehicleStatus] = LatestMailbox("status")
        self.battery: LatestMailbox[BatteryState] = LatestMailbox("battery")
        self.local_position: LatestMailbox[LocalPosition] = LatestMailbox("local_position")
        self._watchdog = SetpointWatchdog(config.setpoint_timeout_s)
        self._connected = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sdk: Any = None
        self._system: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._telemetry: Any = None
        self._mocap: Any = None
        self._mode: px4.Px4Mode | None = None
        self._armed = False
        self._landed = LandedState.UNDEFINED
        self._link_up = False
        self._last_euler: tuple[float, float, float] | None = None
        self._error: BaseException | None = None
        self._log = get_logger("link.mavsdk")
        self.setpoints_sent = 0
        self.setpoints_dropped = 0
        self.vision_sent = 0
        self.watchdog_lands = 0
        self.watchdog_stops = 0
        self.callbacks = 0

    # --- lifecycle ---------------------------------------------------------------------------------------

    async def run(self) -> None:
        """Create MAVSDK, wait for the autopilot, subscribe, and watch the setpoints until cancelled."""
        m = self._mavsdk
        self._loop = asyncio.get_running_loop()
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
                if (
                    self._watchdog.check(now, self._mode == px4.OFFBOARD and self._armed)
                    and self.config.stall_action == "land"
                ):
                    await self._stall_failsafe()
                await asyncio.sleep(0.02)
        finally:
            sdk, self._sdk = self._sdk, None
            if sdk is not None:
                await asyncio.get_running_loop().run_in_executor(None, sdk.destroy)

    async def _first_autopilot(self) -> Any:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()

        def deliver(system: Any) -> None:
            if not fut.done():
                fut.set_result(system)

        def on_result(system: Any) -> None:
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
        tel = self._telemetry
        post = self._post
        tel.subscribe_attitude_euler(lambda e, _u: post(self._on_euler, e))
        tel.subscribe_attitude_angular_velocity_body(lambda w, _u: post(self._on_rates, w))
        tel.subscribe_imu(lambda i, _u: post(self._on_imu, i))
        tel.subscribe_flight_mode(lambda f, _u: post(self._on_flight_mode, f))
        tel.subscribe_armed(lambda a, _u: post(self._on_armed, a))
        tel.subscribe_landed_state(lambda s, _u: post(self._on_landed, s))
        tel.subscribe_battery(lambda b, _u: post(self._on_battery, b))
        tel.subscribe_position_velocity_ned(lambda p, _u: post(self._on_position, p))
        system.subscribe_is_connected(lambda c, _u: post(self._on_connected, c))
        if self.config.attitude_rate_hz > 0:
            self._in_executor(tel.set_rate_attitude_euler, self.config.attitude_rate_hz)
        if self.config.imu_rate_hz > 0:
            self._in_executor(tel.set_rate_imu, self.config.imu_rate_hz)
        self._link_up = True
        self._connected.set()

    def _in_executor(self, fn: Callable[..., Any], *args: Any) -> None:
        assert self._loop is not None
        fut = self._loop.run_in_executor(None, fn, *args)
        fut.add_done_callback(lambda f: f.exception())  # a refused rate request is not fatal

    def _post(self, fn: Callable[[Any], None], value: Any) -> None:
        # Called on MAVSDK's thread: hand over to the event loop, never touch state here.
        loop = self._loop
        if loop is not None and not loop.is_closed():
            self.callbacks += 1
            loop.call_soon_threadsafe(fn, value)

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

    def _on_euler(self, e: Any) -> None:
        self._last_euler = (
            math.radians(e.roll_deg),
            math.radians(e.pitch_deg),
            math.radians(e.yaw_deg),
        )

    def _on_rates(self, w: Any) -> None:
        if self._last_euler is None:
            return
        euler_ned = np.array(self._last_euler)
        rates_frd = np.array([w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s])
        self.attitude.put(
            AttitudeSample(
                t_s=self.clock(),
                euler_rad=frames.euler_ned_to_enu(euler_ned),
                body_rates_rad_s=frames.frd_to_flu(rates_frd),
            )
        )

    def _on_imu(self, imu: Any) -> None:
        a = imu.acceleration_frd
        self.imu.put(
            ImuSample(
                t_s=self.clock(),
                specific_force_flu_m_s2=frames.frd_to_flu(
                    np.array([a.forward_m_s2, a.right_m_s2, a.down_m_s2])
                ),
            )
        )

    def _on_flight_mode(self, mode: Any) -> None:
        self._mode = _FLIGHT_MODES.get(getattr(mode, "name", str(mode)))
        self.status.put(self.vehicle_status())

    def _on_armed(self, armed: bool) -> None:
        if armed != self._armed:
            self._armed = bool(armed)
            self.status.put(self.vehicle_status())

    def _on_landed(self, state: Any) -> None:
        value = int(state)
        landed = LandedState(value) if value in {s.value for s in LandedState} else LandedState.UNDEFINED
        if landed is not self._landed:
            self._landed = landed
            self.status.put(self.vehicle_status())

    def _on_battery(self, b: Any) -> None:
        self.battery.put(
            BatteryState(
                t_s=self.clock(),
                voltage_v=float(b.voltage_v),
                current_a=float(b.current_battery_a),
                remaining_fraction=float(b.remaining_percent) / 100.0,
            )
        )

    def _on_position(self, pv: Any) -> None:
        p, v = pv.position, pv.velocity
        self.local_position.put(
            LocalPosition(
                t_s=self.clock(),
                position_m=frames.ned_to_enu(np.array([p.north_m, p.east_m, p.down_m])),
                velocity_m_s=frames.ned_to_enu(np.array([v.north_m_s, v.east_m_s, v.down_m_s])),
            )
        )

    def _on_connected(self, connected: bool) -> None:
        self._link_up = bool(connected)
        self.status.put(self.vehicle_status())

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
            "mavsdk_callbacks": self.callbacks,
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
