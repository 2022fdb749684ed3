"""The simulated vehicle's PX4 parameters: names, PX4 v1.16 defaults, and their PARAM_* wire encoding.

PX4 sends INT32 parameters bytewise in PARAM_VALUE's float field (MAV_PARAM_TYPE_INT32); REAL32 ones as
floats. The commander, the land detector and the flight modes read their values here, so a PARAM_SET from
a client changes the vehicle's behaviour as on PX4.
"""

from __future__ import annotations

import struct

from companion.link.codec import dialect
from companion.sim.vehicle_config import VehicleSimConfig

#: Defaults of the parameters that are not vehicle-sim options (PX4 v1.16 source, airframe 10040).
PX4_DEFAULTS: dict[str, float | int] = {
    "MPC_THR_MIN": 0.12,  # multicopter_position_control_limits_params.c
    "MPC_MANTHR_MIN": 0.08,  # multicopter_stabilized_mode_params.c
    "MPC_LAND_CRWL": 0.3,  # crawl speed below MPC_LAND_ALT3 with a range sensor
    "MPC_LAND_ALT3": 1.0,
    "LNDMC_TRIG_TIME": 1.0,  # land_detector_params_mc.c
    "LNDMC_Z_VEL_MAX": 0.25,
    "LNDMC_XY_VEL_MAX": 1.5,
    "LNDMC_ROT_MAX": 20.0,
    "SYS_HITL": 0,
    "SYS_AUTOSTART": 10040,
}


class Px4Params:
    """Parameter table: ``value(name)`` for the model, ``encode``/``set_from_wire`` for PARAM_*."""

    def __init__(self, config: VehicleSimConfig, hover_thrust: float) -> None:
        self.values: dict[str, float | int] = {
            "COM_OF_LOSS_T": float(config.com_of_loss_t),
            "COM_OBL_RC_ACT": int(config.com_obl_rc_act),
            "COM_DISARM_LAND": float(config.com_disarm_land),
            "COM_DISARM_PRFLT": float(config.com_disarm_prflt),
            "COM_SPOOLUP_TIME": float(config.com_spoolup_time),
            "MPC_LAND_SPEED": float(config.mpc_land_speed),
            "MPC_THR_HOVER": float(hover_thrust),
            "MAV_FWDEXTSP": int(config.mav_fwdextsp),
            "MAV_SYS_ID": int(config.system_id),
            "MAV_COMP_ID": int(config.component_id),
            **PX4_DEFAULTS,
        }

    def value(self, name: str) -> float:
        """Return the parameter's current value as a float."""
        return float(self.values[name])

    @property
    def names(self) -> list[str]:
        """Return the parameter names in PARAM_VALUE index order."""
        return list(self.values)

    def encode(self, name: str) -> tuple[float, int]:
        """Return (wire float, MAV_PARAM_TYPE) of a parameter as PX4 sends it."""
        v = self.values[name]
        if isinstance(v, int):
            return struct.unpack("<f", struct.pack("<i", v))[0], dialect.MAV_PARAM_TYPE_INT32
        return float(v), dialect.MAV_PARAM_TYPE_REAL32

    def set_from_wire(self, name: str, wire_value: float) -> None:
        """Store a PARAM_SET value (INT32 parameters arrive bytewise in the float)."""
        if isinstance(self.values[name], int):
            self.values[name] = struct.unpack("<i", struct.pack("<f", wire_value))[0]
        else:
            self.values[name] = float(wire_value)
