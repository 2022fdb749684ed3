"""Typed telemetry from the link, converted from PX4's NED/FRD to the core's ENU/FLU (``companion.frames``).

Every record is a frozen dataclass with units in its field names. ``t_s`` is the daemon's clock at the
moment the sample was *valid*: the vehicle's ``time_boot_ms``/``time_usec`` mapped through
:class:`RemoteClock` (so the daemon can follow the vehicle's clock, which drifts from wall time in SITL).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import numpy.typing as npt

from companion import frames
from companion.link.codec import MavlinkMessage, dialect
from companion.link.px4 import Px4Mode, armed_of_heartbeat, mode_of_heartbeat
from companion.messages import AttitudeSample, ImuSample

FloatArray = npt.NDArray[np.float64]

#: PX4's MapProjection uses a spherical Earth of this radius (CONSTANTS_RADIUS_OF_EARTH), m.
EARTH_RADIUS_M = 6371000.0


class LandedState(IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True)
class VehicleStatus:
    """The vehicle's mode, arming and landed state as last reported, and whether the link is alive."""

    t_s: float
    mode: Px4Mode | None
    armed: bool
    landed_state: LandedState
    system_status: int
    connected: bool
    autopilot: int = 0

    @property
    def mode_name(self) -> str:
        """Return the PX4 mode name, or ``NONE`` before the first heartbeat."""
        return self.mode.name if self.mode is not None else "NONE"


@dataclass(frozen=True)
class BatteryState:
    """Battery voltage, current and remaining charge (SYS_STATUS); NaN where the autopilot sends none."""

    t_s: float
    voltage_v: float
    current_a: float
    remaining_fraction: float


@dataclass(frozen=True)
class LocalPosition:
    """The autopilot's local position estimate (LOCAL_POSITION_NED) in ENU, m and m/s."""

    t_s: float
    position_m: FloatArray
    velocity_m_s: FloatArray


@dataclass(frozen=True)
class GroundTruth:
    """The simulator's true state (HIL_STATE_QUATERNION on the SIH display link), in ENU/FLU.

    ``position_m`` is relative to the geodetic origin given to :func:`ground_truth_from_hil`, computed from
    the quantised lat/lon/alt (1e-7 deg ~ 1.1 cm, 1 mm), exactly as a consumer of PX4 SITL sees it.
    ``t_s`` is the arrival time on the daemon's clock: SIH sends ``time_usec = 0``.
    """

    t_s: float
    position_m: FloatArray
    velocity_m_s: FloatArray
    attitude_wxyz: FloatArray
    body_rates_rad_s: FloatArray
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    time_usec: int = 0


@dataclass(frozen=True)
class GeodeticOrigin:
    """Origin of the local frame (PX4 SIH defaults: SIH_LOC_LAT0/LON0/H0)."""

    latitude_deg: float = 47.397742
    longitude_deg: float = 8.545594
    altitude_m: float = 489.4


class RemoteClock:
    """Maps the vehicle's boot clock onto the daemon's clock.

    The offset ``local - remote`` is the smallest value seen over the last ``window_s`` (the sample that
    travelled fastest: transport jitter does not move timestamps), a sliding minimum, so drift is followed
    in both directions within one window. PX4 SITL's clock is SIH's lockstep clock: under CPU load it runs
    ~10 % slower for seconds, the offset then grows ~0.1 s per s, and a minimum held for 5 s dated fresh
    ATTITUDE messages up to 0.5 s old (the "autopilot attitude stale" landings on real PX4). A jump back of
    the remote clock (a reboot) resets it.
    """

    def __init__(self, window_s: float = 0.5, max_jump_s: float = 1.0) -> None:
        self.window_s = window_s
        #: A sample that would pull the offset down by more than this is an outlier (a stamp far in the
        #: future: a corrupted frame that passed the CRC); it is mapped with the current offset, not adopted.
        self.max_jump_s = max_jump_s
        #: (arrival, offset) with increasing offsets: the front is the window's minimum.
        self._window: deque[tuple[float, float]] = deque()
        self._last_remote_s = -math.inf
        self.resets = 0
        self.outliers = 0

    def to_local(self, remote_s: float, arrival_s: float) -> float:
        """Return the daemon time of a sample stamped ``remote_s`` (vehicle clock) at ``arrival_s``.

        The result is never later than ``arrival_s`` except for an outlier stamp, which maps into the
        future (callers drop samples from the future).
        """
        if not math.isfinite(remote_s):
            self.outliers += 1
            return math.nan
        window = self._window
        if remote_s < self._last_remote_s - 1.0:
            window.clear()
            self.resets += 1
        offset = arrival_s - remote_s
        if window and offset < window[0][1] - self.max_jump_s:
            self.outliers += 1
            return remote_s + window[0][1]
        self._last_remote_s = remote_s
        while window and window[-1][1] >= offset:
            window.pop()
        window.append((arrival_s, offset))
        while window[0][0] < arrival_s - self.window_s:
            window.popleft()
        return remote_s + window[0][1]

    @property
    def offset_s(self) -> float | None:
        """Return the current offset local - remote, s (None before the first sample)."""
        return self._window[0][1] if self._window else None


# --- conversions ----------------------------------------------------------------------------------------


def attitude_from_attitude(msg: MavlinkMessage, t_s: float) -> AttitudeSample:
    """Return an AttitudeSample (ENU/FLU Euler, FLU body rates) from ATTITUDE (NED/FRD)."""
    euler_ned = np.array([msg.roll, msg.pitch, msg.yaw], dtype=np.float64)
    rates_frd = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)
    return AttitudeSample(
        t_s=t_s, euler_rad=frames.euler_ned_to_enu(euler_ned), body_rates_rad_s=frames.frd_to_flu(rates_frd)
    )


def attitude_from_quaternion(msg: MavlinkMessage, t_s: float) -> AttitudeSample:
    """Return an AttitudeSample from ATTITUDE_QUATERNION (q = FRD in NED, wxyz)."""
    q_ned = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64)
    q_enu = frames.quaternion_ned_to_enu(q_ned)
    rates_frd = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)
    return AttitudeSample(
        t_s=t_s, euler_rad=frames.euler_from_quaternion(q_enu), body_rates_rad_s=frames.frd_to_flu(rates_frd)
    )


def imu_from_highres(msg: MavlinkMessage, t_s: float) -> ImuSample:
    """Return the specific force in FLU from HIGHRES_IMU (FRD, m/s^2)."""
    acc_frd = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=np.float64)
    return ImuSample(t_s=t_s, specific_force_flu_m_s2=frames.frd_to_flu(acc_frd))


def local_position_from_ned(msg: MavlinkMessage, t_s: float) -> LocalPosition:
    """Return the LOCAL_POSITION_NED estimate in ENU."""
    return LocalPosition(
        t_s=t_s,
        position_m=frames.ned_to_enu(np.array([msg.x, msg.y, msg.z], dtype=np.float64)),
        velocity_m_s=frames.ned_to_enu(np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)),
    )


def battery_from_sys_status(msg: MavlinkMessage, t_s: float) -> BatteryState:
    """Return the battery state in SYS_STATUS (mV, cA, % -> V, A, fraction; unknown -> NaN)."""
    voltage = math.nan if msg.voltage_battery == 0xFFFF else msg.voltage_battery / 1000.0
    current = math.nan if msg.current_battery == -1 else msg.current_battery / 100.0
    remaining = math.nan if msg.battery_remaining == -1 else msg.battery_remaining / 100.0
    return BatteryState(t_s=t_s, voltage_v=voltage, current_a=current, remaining_fraction=remaining)


def project_to_local(
    latitude_deg: float, longitude_deg: float, origin: GeodeticOrigin
) -> tuple[float, float]:
    """Return (north_m, east_m) of a lat/lon: PX4's MapProjection::project (azimuthal equidistant)."""
    lat0, lon0 = math.radians(origin.latitude_deg), math.radians(origin.longitude_deg)
    lat, lon = math.radians(latitude_deg), math.radians(longitude_deg)
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    cos_d_lon = math.cos(lon - lon0)
    arg = min(max(math.sin(lat0) * sin_lat + math.cos(lat0) * cos_lat * cos_d_lon, -1.0), 1.0)
    c = math.acos(arg)
    k = c / math.sin(c) if abs(c) > 0.0 else 1.0
    north = k * (math.cos(lat0) * sin_lat - math.sin(lat0) * cos_lat * cos_d_lon) * EARTH_RADIUS_M
    east = k * cos_lat * math.sin(lon - lon0) * EARTH_RADIUS_M
    return north, east


def reproject_to_geodetic(north_m: float, east_m: float, origin: GeodeticOrigin) -> tuple[float, float]:
    """Return (lat_deg, lon_deg) of a local north/east offset: PX4's MapProjection::reproject."""
    lat0, lon0 = math.radians(origin.latitude_deg), math.radians(origin.longitude_deg)
    x = north_m / EARTH_RADIUS_M
    y = east_m / EARTH_RADIUS_M
    c = math.hypot(x, y)
    if c == 0.0:
        return origin.latitude_deg, origin.longitude_deg
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    return math.degrees(lat), math.degrees(lon)


def ground_truth_from_hil(msg: MavlinkMessage, t_s: float, origin: GeodeticOrigin) -> GroundTruth:
    """Return the true state in ENU/FLU from HIL_STATE_QUATERNION (lat/lon 1e-7 deg, alt mm, v cm/s)."""
    lat = msg.lat * 1e-7
    lon = msg.lon * 1e-7
    alt = msg.alt * 1e-3
    north, east = project_to_local(lat, lon, origin)
    q_ned = [float(c) for c in msg.attitude_quaternion]
    if not all(map(math.isfinite, q_ned)) or math.fsum(c * c for c in q_ned) < 1e-12:
        q_ned = [1.0, 0.0, 0.0, 0.0]
    return GroundTruth(
        t_s=t_s,
        position_m=frames.ned_to_enu((north, east, origin.altitude_m - alt)),
        velocity_m_s=frames.ned_to_enu((msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0)),
        attitude_wxyz=frames.quaternion_ned_to_enu(q_ned),
        body_rates_rad_s=frames.frd_to_flu((msg.rollspeed, msg.pitchspeed, msg.yawspeed)),
        latitude_deg=lat,
        longitude_deg=lon,
        altitude_m=alt,
        time_usec=int(msg.time_usec),
    )


#: A gap this long between two link-loss checks means our own process stalled (a host freeze), s.
CHECK_STALL_S = 0.25
#: After such a stall the heartbeats it kept us from reading are still queued: no loss is declared for this
#: long, so that the receive path drains the socket first (a 2.4 s freeze ended a flight on "link lost"), s.
STALL_GRACE_S = 0.5


@dataclass
class HeartbeatState:
    """What the last autopilot HEARTBEAT said (mutable tracking state inside the link)."""

    last_heartbeat_s: float = -math.inf
    mode: Px4Mode | None = None
    armed: bool = False
    system_status: int = 0
    autopilot: int = 0
    landed_state: LandedState = LandedState.UNDEFINED
    heartbeats: int = 0
    link_losses: int = 0
    connected: bool = False
    extra: dict[str, int] = field(default_factory=dict)
    last_check_s: float = -math.inf
    grace_until_s: float = -math.inf
    #: When anything else last arrived from the autopilot (its telemetry): a sign of life too.
    last_traffic_s: float = -math.inf

    def on_heartbeat(self, msg: MavlinkMessage, now_s: float) -> None:
        """Update from an autopilot HEARTBEAT received at now_s."""
        self.last_heartbeat_s = now_s
        self.mode = mode_of_heartbeat(msg)
        self.armed = armed_of_heartbeat(msg)
        self.system_status = int(msg.system_status)
        self.autopilot = int(msg.autopilot)
        self.heartbeats += 1
        self.connected = True

    def check_timeout(self, now_s: float, timeout_s: float) -> bool:
        """Mark the link lost if nothing came from the autopilot for ``timeout_s`` (no heartbeat, no
        telemetry); return True when it was just lost.

        Telemetry counts: at 3 s and 1 Hz two heartbeats lost in a row (1 % of beats at 10 % loss) and a
        little jitter on the third made a "link lost" while the attitude streamed at 50 Hz. MAVLink's
        heartbeat protocol judges a link by the messages expected of it; the connection itself still takes
        a heartbeat. Called every few tens of ms; right after a stall of our own (CHECK_STALL_S between two
        calls) the loss is judged only STALL_GRACE_S later: what arrived meanwhile is read first."""
        if now_s - self.last_check_s > CHECK_STALL_S:
            self.grace_until_s = now_s + STALL_GRACE_S
        self.last_check_s = now_s
        last_s = max(self.last_heartbeat_s, self.last_traffic_s)
        if self.connected and now_s >= self.grace_until_s and now_s - last_s > timeout_s:
            self.connected = False
            self.link_losses += 1
            return True
        return False

    def snapshot(self, t_s: float) -> VehicleStatus:
        """Return the status as a frozen record."""
        return VehicleStatus(
            t_s=t_s,
            mode=self.mode,
            armed=self.armed,
            landed_state=self.landed_state,
            system_status=self.system_status,
            connected=self.connected,
            autopilot=self.autopilot,
        )


def is_autopilot_heartbeat(msg: MavlinkMessage) -> bool:
    """Return True for a HEARTBEAT sent by an autopilot (not a GCS, companion or camera)."""
    return int(msg.autopilot) != dialect.MAV_AUTOPILOT_INVALID and int(msg.type) not in (
        dialect.MAV_TYPE_GCS,
        dialect.MAV_TYPE_ONBOARD_CONTROLLER,
        dialect.MAV_TYPE_CAMERA,
        dialect.MAV_TYPE_GIMBAL,
    )
