"""The MAVLink link to PX4: sans-IO codec, transports, PX4 semantics, two backends behind one interface.

Use :func:`create_link` with the ``link`` config section; see :mod:`companion.link.base` for the
:class:`Link` interface and its lifecycle.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from companion.config import LinkConfig
from companion.link.base import Link, SetpointWatchdog, running
from companion.link.px4 import CommandResult, Px4Mode
from companion.link.telemetry import BatteryState, GroundTruth, LandedState, LocalPosition, VehicleStatus

__all__ = [
    "BatteryState",
    "CommandResult",
    "GroundTruth",
    "LandedState",
    "Link",
    "LocalPosition",
    "Px4Mode",
    "SetpointWatchdog",
    "VehicleStatus",
    "create_link",
    "running",
]


def create_link(
    config: LinkConfig,
    clock: Callable[[], float] = time.monotonic,
    time_observer: Callable[[float], None] | None = None,
) -> Link:
    """Return the configured backend (``link.backend``), not yet running.

    ``time_observer`` receives the vehicle's time of each attitude message (both backends), for a clock that
    follows the vehicle.
    """
    if config.backend == "mavsdk":
        from companion.link.mavsdk_link import MavsdkLink

        return MavsdkLink(config, clock, time_observer=time_observer)
    from companion.link.mavlink_link import MavlinkLink

    return MavlinkLink(config, clock, time_observer=time_observer)
