"""Options of the embedded simulated vehicle (``companion vehicle-sim``, :mod:`companion.sim.vehicle`).

The plant, wind and sensor noise come from a scenario; these are the vehicle's own: its ports (PX4 SITL's),
the PX4 parameters a client can feel (lower-case names), what the simulated autopilot can do (RC,
position estimate) and how it boots.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

from companion.config import GeodeticOriginConfig, Positive, Section, Vec3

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
    #: PX4 parameters (same names, lower case). SITL scales COM_OF_LOSS_T by PX4_SIM_SPEED_FACTOR (1.08 s).
    com_of_loss_t: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 1.0
    com_obl_rc_act: Annotated[int, msgspec.Meta(ge=0, le=7)] = 0
    com_disarm_land: NonNegative = 2.0
    com_disarm_prflt: NonNegative = 10.0
    com_spoolup_time: NonNegative = 1.0
    mpc_land_speed: Positive = 0.7
    mav_fwdextsp: bool = True
    #: Seconds from boot until PX4's preflight checks pass (EKF2 aligned): HEARTBEAT says MAV_STATE_UNINIT
    #: and arming is refused before. SITL: 1.9-2.8 s after its first heartbeat (4 boots measured).
    preflight_ready_s: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 2.5
    rc_available: bool = False
    position_estimate: bool = True
    signing_key_file: str = ""
    seed: int = 0
    start_position_m: Vec3 = (0.0, 0.0, 0.0)
    #: ENU yaw at boot. SIH always boots facing north (NED yaw 0, truth quaternion (-1, 0, 0, 0)): 90.
    start_yaw_deg: float = 90.0
    #: SIH_LOC_LAT0 / LON0 / H0. SIH holds them as float32 parameters, so the truth's geodetic origin is
    #: the float32 value (47.397742 -> 47.39774323): a client that reprojects with the decimal value sees
    #: the vehicle 13.3 cm north and 1.5 cm east of it, as on SITL.
    origin: GeodeticOriginConfig = GeodeticOriginConfig()
