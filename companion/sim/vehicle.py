"""The embedded simulated vehicle: a PX4 v1.16 SITL (SIH quad, airframe 10040) stand-in on loopback UDP.

The daemon, MAVSDK or QGroundControl can be pointed at it with only the connection string changed; it
flies the plant of eq. 1-2 in NED and behaves, wherever a client can tell, like PX4 SITL as measured
(see each module). The layers, one module each:

* :mod:`companion.sim.physics` - the plant with SIH's ground contact;
* :mod:`companion.sim.commander` with :mod:`companion.sim.failsafe` - PX4's commander rules: modes,
  arming, OFFBOARD acceptance (a setpoint younger than COM_OF_LOSS_T, no pre-stream), failsafes
  (offboard loss -> COM_OBL_RC_ACT), auto-disarm;
* :mod:`companion.sim.land_detector` - PX4's multicopter land detector (EXTENDED_SYS_STATE);
* :mod:`companion.sim.flight_modes` - what each mode flies;
* :mod:`companion.sim.mavlink_surface` - streams, commands, parameters; :mod:`companion.sim.sih_truth` -
  SIH's HIL_STATE_QUATERNION truth channel;
* :mod:`companion.sim.simulated_vehicle` - :class:`SimulatedVehicle`, the sans-IO composition;
* :mod:`companion.sim.vehicle_server` - :class:`VehicleSimServer` (asyncio, UDP, real time) and
  :class:`VehicleSimThread`; options in :mod:`companion.sim.vehicle_config` (:class:`VehicleSimConfig`).

This module is the public entry point and re-exports them.
"""

from __future__ import annotations

from companion.sim.mavlink_surface import ONBOARD_STREAM_RATES_HZ
from companion.sim.simulated_vehicle import SimulatedVehicle, VehicleSnapshot
from companion.sim.vehicle_config import VehicleSimConfig
from companion.sim.vehicle_server import (
    UdpPortInUseError,
    VehicleSimServer,
    VehicleSimThread,
    udp_port_holders,
)

__all__ = [
    "ONBOARD_STREAM_RATES_HZ",
    "SimulatedVehicle",
    "UdpPortInUseError",
    "VehicleSimConfig",
    "VehicleSimServer",
    "VehicleSimThread",
    "VehicleSnapshot",
    "udp_port_holders",
]
