"""The one ``Link`` interface the daemon talks to, whichever backend carries it (pymavlink or MAVSDK).

Lifecycle: a link is a coroutine ``run()`` that owns its transport and background work (heartbeat,
command retries, stream requests, watchdog) until cancelled; put it in the daemon's TaskGroup, or use
:func:`running` in tests::

    link = create_link(config.link)
    async with asyncio.TaskGroup() as tg:
        tg.create_task(link.run(), name="mavlink")
        status = await link.wait_connected(timeout_s=10.0)
        ...

Telemetry arrives in latest-wins mailboxes (``link.attitude``, ``link.imu``, ``link.status``,
``link.battery``, ``link.local_position``); each counts what it dropped. Commands are coroutines returning a
:class:`~companion.link.px4.CommandResult` (never raising for a refusal). ``send_setpoint`` is a plain call
(no await) made by the 100 Hz controller tick.

Stalled-controller rule: PX4 leaves OFFBOARD COM_OF_LOSS_T after the last setpoint, so a link must never
re-send a stale setpoint on its own. MAVSDK's offboard plugin does (20 Hz), so both backends run a
:class:`SetpointWatchdog`: while the vehicle is in OFFBOARD and ``send_setpoint`` has not been called for
``setpoint_timeout_s``, the link commands LAND (and, for MAVSDK, stops its re-sending).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Protocol

from companion.channels import LatestMailbox
from companion.control.command import AttitudeThrustCommand
from companion.link.px4 import CommandResult
from companion.link.telemetry import BatteryState, GroundTruth, LocalPosition, VehicleStatus
from companion.messages import AttitudeSample, ImuSample, PositionFix


class Link(Protocol):
    """A MAVLink connection to one PX4 autopilot (see the module docstring for the lifecycle)."""

    attitude: LatestMailbox[AttitudeSample]
    imu: LatestMailbox[ImuSample]
    status: LatestMailbox[VehicleStatus]
    battery: LatestMailbox[BatteryState]
    local_position: LatestMailbox[LocalPosition]

    async def run(self) -> None:
        """Own the connection until cancelled (open, background work, close in ``finally``)."""
        ...

    async def wait_connected(self, timeout_s: float) -> VehicleStatus:
        """Return the status once an autopilot heartbeat arrived; LinkError after ``timeout_s``."""
        ...

    def vehicle_status(self) -> VehicleStatus:
        """Return the latest status (mode, armed, landed state, link alive)."""
        ...

    def send_setpoint(self, command: AttitudeThrustCommand, thrust_normalised: float) -> bool:
        """Send one attitude + thrust setpoint now; return False if it could not be sent."""
        ...

    async def arm(self) -> CommandResult:
        """Arm the vehicle (PX4's checks apply)."""
        ...

    async def disarm(self) -> CommandResult:
        """Disarm the vehicle (PX4 refuses in the air)."""
        ...

    async def request_offboard(self) -> CommandResult:
        """Switch to OFFBOARD (setpoints must already stream)."""
        ...

    async def land(self) -> CommandResult:
        """Switch to AUTO.LAND at the current position."""
        ...

    def forward_position_fix(self, fix: PositionFix) -> bool:
        """Forward a camera fix as VISION_POSITION_ESTIMATE/ODOMETRY when enabled; False if not sent."""
        ...

    def counters(self) -> dict[str, float]:
        """Return every counter of the link (messages, drops, parse errors, watchdog trips) for ``status``."""
        ...


@dataclass
class SetpointWatchdog:
    """Decides when the companion's own setpoints have stopped while the vehicle flies OFFBOARD."""

    timeout_s: float
    last_setpoint_s: float | None = None
    tripped: bool = False
    trips: int = 0

    def fed(self, now_s: float) -> None:
        """Record that the controller sent a setpoint at now_s."""
        self.last_setpoint_s = now_s
        self.tripped = False

    def check(self, now_s: float, in_offboard: bool) -> bool:
        """Return True once (per stall) when setpoints stopped for ``timeout_s`` while in OFFBOARD."""
        if self.timeout_s <= 0.0 or not in_offboard or self.tripped or self.last_setpoint_s is None:
            return False
        if now_s - self.last_setpoint_s > self.timeout_s:
            self.tripped = True
            self.trips += 1
            return True
        return False


class GroundTruthSource(Protocol):
    """A source of simulator truth (HIL_STATE_QUATERNION) for the synthetic camera."""

    truth: LatestMailbox[GroundTruth]

    async def run(self) -> None:
        """Receive until cancelled."""
        ...


class _Runnable(Protocol):
    async def run(self) -> None: ...


@contextlib.asynccontextmanager
async def running(component: _Runnable, name: str = "link") -> AsyncIterator[None]:
    """Run ``component.run()`` as a named task for the duration of the block, then cancel and await it."""
    task = asyncio.create_task(component.run(), name=name)
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
