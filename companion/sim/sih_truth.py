"""SIH's ground-truth side channel: HIL_STATE_QUATERNION as PX4 v1.16 SITL fills and sends it.

PX4 SITL with SIH starts a MAVLink instance on 19450 sending to 19410 (px4-rc.mavlink) and streams
HIL_STATE_QUATERNION on it at 25 Hz of simulated time (``mavlink stream -r 25``); a SET_MESSAGE_INTERVAL
sent from the receiving socket raises it (to ~100 Hz measured). The message (streams/HIL_STATE_QUATERNION.hpp
from SIH's ground-truth topics, sih.cpp ``publish_ground_truth``), measured on SITL over 2 flights:

* ``time_usec = 0``; ``lat``/``lon`` from SIH's geodetic position, ``x 1e7`` truncated to int32
  (1e-7 deg: 11 mm north, 7.5 mm east at 47 deg); ``alt`` from a float32 altitude, ``x 1e3`` in float32,
  truncated (at rest 489399 mm for SIH_LOC_H0 = 489.4: the vehicle rests 0.16 mm below the ground);
* the origin is SIH_LOC_LAT0/LON0/H0 as float32: decoded with the decimal defaults the vehicle sits
  13.3 cm north and 1.5 cm east of the origin;
* ``vx..vz``: float32 m/s x 100 truncated to int16 (cm/s); ``xacc..zacc``: SIH's acceleration in m/s^2
  truncated to int16 (PX4 copies m/s^2 into the mG fields) - 0 in calm flight, and the impact spike
  -v/dt at touchdown (SITL: (-25, 56, -92) at 0.37 m/s, (-7, 61, -616) at 2.5 m/s);
* ``attitude_quaternion`` continuous from boot with w < 0 (exactly (-1, 0, 0, 0) until the first torque:
  roll, pitch and yaw exactly 0 while grounded before the first arming); body rates from SIH's gyro truth;
* on the ground the position stays where the vehicle stopped, below the ground after a touchdown
  (+14 to +22 mm down measured), and the attitude moves with the attitude loop.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from companion import frames
from companion.config import GeodeticOriginConfig
from companion.link.codec import MavlinkMessage, dialect
from companion.link.telemetry import GeodeticOrigin, reproject_to_geodetic
from companion.state import EUL, EUL_RATE, POS, VEL

FloatArray = npt.NDArray[np.float64]

#: The rate SIH's display link streams HIL_STATE_QUATERNION at without a request (simulated time), Hz.
SIH_TRUTH_RATE_HZ = 25.0


def _f32(v: float) -> np.float32:
    return np.float32(v)


def sih_origin(config: GeodeticOriginConfig) -> GeodeticOrigin:
    """Return SIH's geodetic origin: SIH_LOC_LAT0/LON0/H0 are float32 parameters."""
    return GeodeticOrigin(
        float(_f32(config.latitude_deg)), float(_f32(config.longitude_deg)), float(_f32(config.altitude_m))
    )


def _int16(v: float | np.floating[Any]) -> int:
    return max(-32768, min(32767, int(v)))  # C's float -> int16 conversion truncates toward zero


def hil_state_quaternion(x_ned: FloatArray, accel_ned: FloatArray, origin: GeodeticOrigin) -> MavlinkMessage:
    """Return HIL_STATE_QUATERNION of the true state ``x_ned`` as SIH's display link fills it."""
    north, east, down = (float(v) for v in x_ned[POS])
    lat, lon = reproject_to_geodetic(north, east, origin)
    alt = _f32(origin.altitude_m - down)  # vehicle_global_position.alt is float32
    # SIH's quaternion is continuous from (-1, 0, 0, 0) at boot: the same rotation, the other hemisphere.
    q = -frames.quaternion_from_euler(x_ned[EUL])
    w_b = frames.body_rates_from_euler_rates(x_ned[EUL], x_ned[EUL_RATE])
    vel = x_ned[VEL]
    return dialect.MAVLink_hil_state_quaternion_message(
        0,  # SIH's stream never sets time_usec
        [float(v) for v in q],
        float(w_b[0]),
        float(w_b[1]),
        float(w_b[2]),
        int(lat * 1e7),
        int(lon * 1e7),
        int(alt * _f32(1e3)),
        _int16(_f32(vel[0]) * _f32(1e2)),
        _int16(_f32(vel[1]) * _f32(1e2)),
        _int16(_f32(vel[2]) * _f32(1e2)),
        0,
        0,
        _int16(accel_ned[0]),  # PX4 copies m/s^2 into the mG fields: truncated to whole m/s^2
        _int16(accel_ned[1]),
        _int16(accel_ned[2]),
    )
