"""Configuration: YAML loaded once into frozen, strictly validated structs.

Every key has its default here (the one place defaults live); ``configs/default.yaml`` documents every key
and is tested to equal these defaults. Unknown keys, wrong types, out-of-range and non-finite values are
refused with a :class:`~companion.errors.ConfigError` naming the full key path and the bad value, e.g.
``control.paper.k[0]: expected float > 0.0, got -1``. ``--set key.path=value`` overrides a key (the value is
parsed as YAML, so ``--set control.paper.k=[2,2,2]`` works).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import msgspec
import numpy as np
import numpy.typing as npt
import yaml

from companion.control.command import ControlLaw, Limits
from companion.control.full_order import FullOrderGains, FullOrderLaw
from companion.control.paper import PaperGains, PaperLaw
from companion.control.thrust import HoverThrustEstimator, ThrustMap
from companion.dynamics import STANDARD_GRAVITY_M_S2, AttitudeResponse, PlantParams
from companion.errors import ConfigError
from companion.estimation import EkfSettings, ProcessNoise
from companion.estimation.tilt_bias import TiltBiasParams
from companion.executive import EngageMode, ExecutiveParams, FailsafeAction
from companion.flight import FlightParams

Positive = Annotated[float, msgspec.Meta(gt=0.0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]
Fraction = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Vec3 = tuple[float, float, float]
Axes3 = tuple[Positive, Positive, Positive]


class Section(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Base of every config section: immutable, unknown keys refused."""


# --- vehicle -----------------------------------------------------------------------------------------


class AttitudeConfig(Section, frozen=True):
    """The autopilot's attitude loop as eq. 2 sees it (per axis roll, pitch, yaw)."""

    time_constant_s: Axes3 = (0.17, 0.17, 0.17)
    damping: Axes3 = (0.35, 0.35, 0.35)
    delay_s: Annotated[float, msgspec.Meta(ge=0.0, le=0.5)] = 0.0

    def response(self) -> AttitudeResponse:
        """Return the core's attitude-loop model."""
        return AttitudeResponse(self.time_constant_s, self.damping, self.delay_s)


class VehicleConfig(Section, frozen=True):
    """The vehicle model (eq. 1-2) the controller and estimator use."""

    mass_kg: Positive = 0.4
    hover_thrust: Annotated[float, msgspec.Meta(gt=0.05, lt=0.95)] = 0.5
    drag_n_per_m_s: NonNegative = 0.0
    gravity_m_s2: Positive = STANDARD_GRAVITY_M_S2
    attitude: AttitudeConfig = AttitudeConfig()

    def plant_params(self) -> PlantParams:
        """Return the core's plant parameters for this vehicle."""
        return PlantParams(
            mass_kg=self.mass_kg,
            gravity_m_s2=self.gravity_m_s2,
            drag_n_per_m_s=self.drag_n_per_m_s,
            attitude=self.attitude.response(),
        )


# --- control -----------------------------------------------------------------------------------------


class PaperLawConfig(Section, frozen=True):
    """Gains of the paper's law (eq. 3-4), 1/s per axis x, y, z."""

    k: Axes3 = (4.0, 4.0, 4.0)
    alpha: Axes3 = (4.0, 4.0, 4.0)

    def gains(self) -> PaperGains:
        """Return the core's paper-law gains."""
        return PaperGains(k=self.k, alpha=self.alpha)


class FullOrderConfig(Section, frozen=True):
    """Poles and clips of the full-order law."""

    horizontal_poles_rad_s: tuple[Positive, Positive, Positive, Positive] = (5.0, 5.0, 5.0, 5.0)
    vertical_poles_rad_s: tuple[Positive, Positive] = (4.0, 4.0)
    max_velocity_error_m_s: Positive = 1.0
    braking_deceleration_m_s2: Positive = 1.0
    max_acceleration_error_m_s2: Positive = 3.0
    max_jerk_error_m_s3: Positive = 20.0
    max_vertical_velocity_error_m_s: Positive = 1.0
    max_vertical_acceleration_error_m_s2: Positive = 3.0

    def gains(self) -> FullOrderGains:
        """Return the core's full-order gains."""
        return FullOrderGains(**msgspec.structs.asdict(self))


class LimitsConfig(Section, frozen=True):
    """Hard limits on commands."""

    max_tilt_deg: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 35.0
    min_thrust: Fraction = 0.05
    max_thrust: Fraction = 0.9

    def __post_init__(self) -> None:
        if self.min_thrust >= self.max_thrust:
            raise ValueError(f"min_thrust must be < max_thrust, got {self.min_thrust} >= {self.max_thrust}")


class HoverThrustConfig(Section, frozen=True):
    """Online hover-thrust estimation (PX4-like)."""

    enabled: bool = True
    process_noise_per_s: NonNegative = 0.0036**2
    accel_noise_m_s2: Positive = 0.5
    gate_sigma: Positive = 3.0
    #: Learn only this far above the take-off point, m (PX4's estimator waits for 1 m; on the ground the
    #: legs carry what the thrust does not, which it would learn as hover thrust).
    min_height_m: NonNegative = 0.5


class ControlConfig(Section, frozen=True):
    """Which law flies, how often, and within which limits."""

    law: Literal["full_order", "paper"] = "full_order"
    rate_hz: Annotated[float, msgspec.Meta(ge=10.0, le=500.0)] = 100.0
    #: Run an extra tick the moment a camera fix arrives (fused and acted on at once, not up to a period
    #: later); the 100 Hz grid is not moved.
    tick_on_fix: bool = True
    paper: PaperLawConfig = PaperLawConfig()
    full_order: FullOrderConfig = FullOrderConfig()
    limits: LimitsConfig = LimitsConfig()
    hover_thrust_estimator: HoverThrustConfig = HoverThrustConfig()


# --- executive -------------------------------------------------------------------------------------------


class GeofenceConfig(Section, frozen=True):
    """An ENU box the vehicle must stay in (m); a breach beyond the margin ends the flight."""

    min_m: Vec3
    max_m: Vec3

    def __post_init__(self) -> None:
        if any(lo >= hi for lo, hi in zip(self.min_m, self.max_m, strict=True)):
            raise ValueError(f"min_m must be below max_m on every axis, got {self.min_m} and {self.max_m}")


class ExecutiveConfig(Section, frozen=True):
    """The mission executive: how OFFBOARD is entered, take-off, and the failsafes."""

    engage: Literal["pilot", "auto"] = "pilot"
    prestream_s: Annotated[float, msgspec.Meta(ge=1.0, le=10.0)] = 1.5
    engage_timeout_s: Positive = 15.0
    request_retry_s: Positive = 1.0
    max_requests: Annotated[int, msgspec.Meta(ge=1, le=100)] = 5
    takeoff_speed_m_s: Positive = 0.5
    takeoff_accel_m_s2: Positive = 0.5
    transfer_speed_m_s: Positive = 0.5
    transfer_accel_m_s2: Positive = 0.5
    max_yaw_rate_deg_s: Positive = 30.0
    failsafe_action: Literal["land", "stop_streaming"] = "land"
    max_fix_age_s: Positive = 2.5
    #: The estimate is unfit to fly on beyond this position standard deviation (largest axis), m.
    max_position_sigma_m: Positive = 0.15
    #: ... or after this many camera fixes in a row refused by the gate.
    max_consecutive_rejections: Annotated[int, msgspec.Meta(ge=1)] = 10
    #: ... or when the newest autopilot attitude fused is older than this (the telemetry went stale), s.
    max_attitude_age_s: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.5
    #: The position sigma must stay above max_position_sigma_m this long before it counts, s (a blip between
    #: two slow fixes on the ground, 4 m from the camera, must not abort a start).
    sigma_grace_s: Annotated[float, msgspec.Meta(ge=0.0, le=5.0)] = 0.3
    #: Taking off, the vehicle counts as in the air (tilt commanded, disturbance states restarted) once the
    #: estimate is this far above where it stood, m.
    lift_off_height_m: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.1
    #: The loop counts as starved of CPU (failsafe) when, over its last 200 ticks (~2 s), more than this
    #: fraction of the 100 Hz ticks was skipped (0.75: the law ran below 25 Hz; at 50 Hz it flies fine) ...
    starved_skipped_fraction: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.75
    #: ... or the ticks' lateness p90 exceeded this, s (30 ms: commands three periods late).
    starved_late_p90_s: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.03
    geofence: GeofenceConfig | None = None
    geofence_margin_m: NonNegative = 0.5
    land_confirm_timeout_s: Positive = 5.0

    def params(self) -> ExecutiveParams:
        """Return the executive's parameters."""
        return ExecutiveParams(
            engage=EngageMode(self.engage),
            prestream_s=self.prestream_s,
            engage_timeout_s=self.engage_timeout_s,
            request_retry_s=self.request_retry_s,
            max_requests=self.max_requests,
            takeoff_speed_m_s=self.takeoff_speed_m_s,
            takeoff_accel_m_s2=self.takeoff_accel_m_s2,
            transfer_speed_m_s=self.transfer_speed_m_s,
            transfer_accel_m_s2=self.transfer_accel_m_s2,
            max_yaw_rate_rad_s=math.radians(self.max_yaw_rate_deg_s),
            failsafe_action=FailsafeAction(self.failsafe_action),
            max_fix_age_s=self.max_fix_age_s,
            geofence_min_m=None if self.geofence is None else self.geofence.min_m,
            geofence_max_m=None if self.geofence is None else self.geofence.max_m,
            geofence_margin_m=self.geofence_margin_m,
            land_confirm_timeout_s=self.land_confirm_timeout_s,
        )


# --- daemon --------------------------------------------------------------------------------------------

FilePath = Annotated[str, msgspec.Meta(min_length=1, max_length=4096, pattern=r"^[^\x00]+$")]


class DaemonFaultsConfig(Section, frozen=True):
    """Fault injection in the daemon itself (testing only; no effect at the defaults)."""

    #: Every flight-log file write sleeps this long (a slow or dying SD card), ms.
    log_write_delay_ms: Annotated[float, msgspec.Meta(ge=0.0, le=10000.0)] = 0.0


class DaemonConfig(Section, frozen=True):
    """Where the daemon keeps its socket, state and logs, and how it shuts down."""

    control_socket: FilePath = "/run/companion/control.sock"  # = control_socket.DEFAULT_SOCKET
    #: Permission bits of the control socket, octal string.
    socket_mode: Annotated[str, msgspec.Meta(pattern=r"^0?[0-7]{3}$")] = "0660"
    #: Group allowed on the control socket besides the daemon's own user and root (null: none).
    socket_group: str | None = None
    max_request_bytes: Annotated[int, msgspec.Meta(ge=1024, le=16 * 1024 * 1024)] = 1024 * 1024
    state_dir: FilePath = "/var/lib/companion"
    log_dir: FilePath = "/var/log/companion"
    log_flush_interval_s: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 1.0
    log_fsync: bool = False
    #: Flight-log rows waiting for the disk at most (60 s at 100 Hz); beyond, rows are dropped and counted.
    log_queue_rows: Annotated[int, msgspec.Meta(ge=10, le=1_000_000)] = 6000
    #: How long SIGTERM waits for a landing before stopping anyway, s.
    shutdown_timeout_s: Positive = 30.0
    #: The ticker wakes this early and yields until the deadline (asyncio's timers are ~1 ms late), ms.
    timer_spin_ms: Annotated[float, msgspec.Meta(ge=0.0, le=5.0)] = 1.5
    #: Python's GIL switch interval in the daemon (the default 5 ms lets the camera threads delay a tick), ms.
    gil_switch_interval_ms: Annotated[float, msgspec.Meta(ge=0.1, le=10.0)] = 0.5
    #: local: wall-clock monotonic time; vehicle: run at the vehicle's pace (PX4 SITL's lockstep clock).
    clock: Literal["local", "vehicle"] = "local"
    faults: DaemonFaultsConfig = DaemonFaultsConfig()


# --- link --------------------------------------------------------------------------------------------


class SigningConfig(Section, frozen=True):
    """MAVLink 2 message signing (off while ``key_file`` is empty)."""

    key_file: str = ""
    link_id: Annotated[int, msgspec.Meta(ge=0, le=255)] = 0
    #: true: the autopilot's unsigned messages are refused (said at start, with what to do); false: they are
    #: accepted while ours are signed. PX4 v1.16's mavlink module does not sign: with it, use false only on
    #: a wired link, or put a MAVLink router that signs beside PX4.
    require: bool = True


class VisionForwardConfig(Section, frozen=True):
    """Forwarding of the camera fix to PX4 (so that PX4's own Land/Hold failsafes have a position)."""

    enabled: bool = False
    message: Literal["vision_position_estimate", "odometry"] = "vision_position_estimate"


class GeodeticOriginConfig(Section, frozen=True):
    """Origin of the simulator's local frame (PX4 SIH: SIH_LOC_LAT0, SIH_LOC_LON0, SIH_LOC_H0)."""

    # SIH keeps SIH_LOC_LAT0/LON0 (47.397742, 8.545594) as float32: these are the values it projects from
    # (decoding with the decimal ones puts the vehicle at rest 13.3 cm north and 1.5 cm east of 0, 0).
    latitude_deg: Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)] = 47.397743225097656
    longitude_deg: Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)] = 8.545594215393066
    altitude_m: float = 489.4


class TruthConfig(Section, frozen=True):
    """Simulator ground truth: HIL_STATE_QUATERNION on PX4 SIH's display link (for the synthetic camera)."""

    enabled: bool = False
    listen: str = "udpin:127.0.0.1:19410"
    #: Requested with SET_MESSAGE_INTERVAL when it differs from SIH's 25 Hz; 0 leaves the rate alone.
    rate_hz: Annotated[float, msgspec.Meta(ge=0.0, le=500.0)] = 25.0
    origin: GeodeticOriginConfig = GeodeticOriginConfig()


class LinkFaultsConfig(Section, frozen=True):
    """Fault injection on the link's transport (testing only; no effect while ``enabled`` is false).

    Each direction (``rx``: autopilot -> companion, ``tx``: companion -> autopilot) draws its own seeded
    faults per packet: independent loss, loss bursts, delay plus jitter, duplication, reordering and
    corrupted bytes (see :mod:`companion.link.faults`).
    """

    enabled: bool = False
    seed: int = 0
    direction: Literal["both", "rx", "tx"] = "both"
    #: Probability that a packet is lost.
    loss: Fraction = 0.0
    #: Loss bursts: they start at this mean rate (Poisson), each loses every packet for ``burst_ms``.
    burst_per_s: Annotated[float, msgspec.Meta(ge=0.0, le=100.0)] = 0.0
    burst_ms: Annotated[float, msgspec.Meta(ge=0.0, le=60000.0)] = 200.0
    #: Bursts start exactly every 1 / burst_per_s instead (start to start): a fade is sure to catch each
    #: second of the flight, its worst moments included.
    burst_regular: bool = False
    #: Every packet is delayed by delay_ms plus a uniform random 0..jitter_ms (reorders when jitter > gap).
    delay_ms: Annotated[float, msgspec.Meta(ge=0.0, le=10000.0)] = 0.0
    jitter_ms: Annotated[float, msgspec.Meta(ge=0.0, le=10000.0)] = 0.0
    #: Probability that a packet is delivered twice.
    duplicate: Fraction = 0.0
    #: Probability that a packet is held back and delivered after the next one.
    reorder: Fraction = 0.0
    #: Probability that a packet has ``corrupt_bytes`` of its bytes changed.
    corrupt: Fraction = 0.0
    corrupt_bytes: Annotated[int, msgspec.Meta(ge=1, le=255)] = 1


#: PX4 v1.16's onboard-link streams (mavlink_main.cpp, MAVLINK_MODE_ONBOARD) that the daemon never reads.
DEFAULT_STOP_STREAMS: tuple[str, ...] = (
    "ATTITUDE_QUATERNION",
    "LOCAL_POSITION_NED",
    "ODOMETRY",
    "GLOBAL_POSITION_INT",
    "ALTITUDE",
    "ATTITUDE_TARGET",
    "POSITION_TARGET_LOCAL_NED",
    "POSITION_TARGET_GLOBAL_INT",
    "NAV_CONTROLLER_OUTPUT",
    "RC_CHANNELS",
    "SERVO_OUTPUT_RAW",
    "VFR_HUD",
    "WIND_COV",
    "DISTANCE_SENSOR",
    "OPTICAL_FLOW_RAD",
    "GIMBAL_DEVICE_SET_ATTITUDE",
    "ORBIT_EXECUTION_STATUS",
    "RAW_RPM",
    "DEBUG",
    "DEBUG_VECT",
    "DEBUG_FLOAT_ARRAY",
    "NAMED_VALUE_FLOAT",
)


#: Streams the daemon reads whatever the attitude message (the clock follows ATTITUDE).
_NEVER_STOPPED = frozenset(
    {"HEARTBEAT", "ATTITUDE", "HIGHRES_IMU", "EXTENDED_SYS_STATE", "SYS_STATUS", "TIMESYNC"}
)


class LinkConfig(Section, frozen=True):
    """The MAVLink link to PX4."""

    backend: Literal["pymavlink", "mavsdk"] = "pymavlink"
    connection: str = "udpin:0.0.0.0:14540"
    system_id: Annotated[int, msgspec.Meta(ge=1, le=255)] = 1
    component_id: Annotated[int, msgspec.Meta(ge=1, le=255)] = 191
    target_system: Annotated[int, msgspec.Meta(ge=0, le=255)] = 1
    target_component: Annotated[int, msgspec.Meta(ge=0, le=255)] = 1
    heartbeat_hz: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 1.0
    #: Nothing from the autopilot (no heartbeat, no telemetry) for this long: the link is lost, s.
    link_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 3.0
    command_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.5
    command_retries: Annotated[int, msgspec.Meta(ge=0, le=10)] = 3
    attitude_message: Literal["ATTITUDE", "ATTITUDE_QUATERNION"] = "ATTITUDE"
    attitude_rate_hz: Annotated[float, msgspec.Meta(ge=0.0, le=500.0)] = 50.0
    imu_rate_hz: Annotated[float, msgspec.Meta(ge=0.0, le=500.0)] = 50.0
    setpoint_timeout_s: Annotated[float, msgspec.Meta(ge=0.0, le=5.0)] = 0.3
    stall_action: Literal["land", "none"] = "land"
    #: PX4 streams ~700 messages/s on its onboard link; these the daemon never reads, so it asks PX4 to stop
    #: them on every connection (MAV_CMD_SET_MESSAGE_INTERVAL -1). Messages that still arrive without a
    #: reader are skipped unparsed. The configured attitude_message is never stopped.
    stop_streams: tuple[str, ...] = DEFAULT_STOP_STREAMS
    signing: SigningConfig = SigningConfig()
    vision: VisionForwardConfig = VisionForwardConfig()
    truth: TruthConfig = TruthConfig()
    faults: LinkFaultsConfig = LinkFaultsConfig()

    def __post_init__(self) -> None:
        from companion.errors import LinkError
        from companion.link.transport import parse_connection

        for key, text in (("connection", self.connection), ("truth.listen", self.truth.listen)):
            try:
                parse_connection(text)
            except LinkError as exc:
                raise ValueError(f"{key}: {exc}") from None
        if self.faults.enabled and self.backend != "pymavlink":
            raise ValueError("faults: fault injection needs the pymavlink backend (MAVSDK owns its sockets)")
        from companion.link.codec import dialect

        for i, name in enumerate(self.stop_streams):
            if not isinstance(getattr(dialect, f"MAVLINK_MSG_ID_{name}", None), int):
                raise ValueError(f"stop_streams[{i}]: {name!r} is not a MAVLink message name")
            if name in (
                "HEARTBEAT",
                "ATTITUDE",
                "HIGHRES_IMU",
                "EXTENDED_SYS_STATE",
                "SYS_STATUS",
                "TIMESYNC",
            ):
                raise ValueError(f"stop_streams[{i}]: {name} is read by the daemon; it cannot be stopped")


# --- estimator ---------------------------------------------------------------------------------------


class EstimatorNoiseConfig(Section, frozen=True):
    """Process noise of the EKF: continuous white-noise densities (square roots of the PSDs)."""

    #: On each velocity axis: unmodelled accelerations (thrust map, discretisation), m/s^2 per sqrt(Hz).
    acceleration_m_s2_per_rt_hz: NonNegative = 0.1
    #: On each attitude-rate state: the autopilot loop's deviation from eq. 2, rad/s^2 per sqrt(Hz).
    euler_acceleration_rad_s2_per_rt_hz: NonNegative = 0.5
    #: Random walk of each disturbance-acceleration state, m/s^2 per sqrt(s).
    disturbance_m_s2_per_rt_s: NonNegative = 0.05


class EstimatorUncontrolledNoiseConfig(Section, frozen=True):
    """Process noise while the pilot or PX4 flies (our commands are not acting; the input is a guess)."""

    acceleration_m_s2_per_rt_hz: NonNegative = 2.0
    euler_acceleration_rad_s2_per_rt_hz: NonNegative = 5.0


class EstimatorInitialConfig(Section, frozen=True):
    """Standard deviations of the EKF's initial estimate (per axis)."""

    position_m: Positive = 0.02
    velocity_m_s: Positive = 0.05
    attitude_deg: Positive = 1.0
    attitude_rate_rad_s: Positive = 0.05
    disturbance_m_s2: Positive = 0.5


class EstimatorCoastConfig(Section, frozen=True):
    """Flying through a pause of the camera fixes: the disturbance estimate held at its recent mean."""

    #: After this long without an accepted fix, s (0: never coast), the disturbance is pulled to its mean...
    after_s: NonNegative = 0.25
    #: ... over the fixes of this long before the pause, s ...
    average_s: Positive = 1.0
    #: ... with this standard deviation per axis, m/s^2 (a prior: smaller pulls harder).
    sigma_m_s2: Positive = 0.05


class EstimatorTiltBiasConfig(Section, frozen=True):
    """The autopilot's tilt bias, seen as its attitude less the camera's (companion.estimation.tilt_bias)."""

    #: Estimate it in the air and point eq. 1's thrust where the vehicle really points (needs fixes with an
    #: attitude: a marker pose). Off by default: it trusts the camera's attitude, which an external camera far
    #: from a small marker measures poorly; configs/sitl.yaml turns it on for PX4 SIH's known tilt error.
    enabled: bool = False
    #: Spread (standard deviation per axis) of the autopilot's tilt error, deg, and its 1/e time, s.
    wander_sigma_deg: Annotated[float, msgspec.Meta(gt=0.0, le=30.0)] = 1.0
    wander_correlation_s: Positive = 3.0
    #: Noise of the camera's roll and pitch per frame, deg (used for every frame while
    #: ``pose_sigma_scale`` is 0).
    camera_sigma_deg: Annotated[float, msgspec.Meta(gt=0.0, le=30.0)] = 0.4
    #: Per frame, the noise is this times the pose fit's own rotation sigma, at least
    #: ``min_camera_sigma_deg``: a marker's tilt is seen 10x better at the image's edge than face-on in its
    #: centre. Measure it for your camera (README "State estimation"); 0: ``camera_sigma_deg`` throughout.
    pose_sigma_scale: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.0
    min_camera_sigma_deg: Annotated[float, msgspec.Meta(gt=0.0, le=30.0)] = 0.05
    #: How far a frame's capture time may be off the autopilot's clock, ms: while the vehicle rotates the
    #: camera's angle and PX4's, compared at that time, differ by the rate times this.
    timing_sigma_ms: Annotated[float, msgspec.Meta(ge=0.0, le=500.0)] = 0.0
    #: Gate on a measurement's innovation, in its standard deviations (ten in a row that agree restart it).
    gate_sigma: Positive = 4.0
    #: A measured bias beyond this is refused outright, deg.
    max_deg: Annotated[float, msgspec.Meta(gt=0.0, le=30.0)] = 5.0


class EstimatorConfig(Section, frozen=True):
    """The extended Kalman filter of eq. 10 (companion.estimation)."""

    #: Three extra states estimating an external acceleration (wind, model error) that the laws cancel.
    disturbance_states: bool = True
    process_noise: EstimatorNoiseConfig = EstimatorNoiseConfig()
    uncontrolled_process_noise: EstimatorUncontrolledNoiseConfig = EstimatorUncontrolledNoiseConfig()
    initial_sigma: EstimatorInitialConfig = EstimatorInitialConfig()
    #: Noise of the autopilot's attitude telemetry as the filter assumes it (ATTITUDE carries none).
    attitude_sigma_deg: Positive = 0.5
    body_rate_sigma_rad_s: Positive = 0.01
    #: Mahalanobis gate in the paper's sigma units (3.5): the chi-square quantile of the same tail mass.
    gate_sigma: Positive = 3.5
    #: After this many autopilot attitude samples in a row refused by the gate, the next is fused ungated
    #: with the attitude covariance opened (the model lost the vehicle: setpoints lost on the link); 0: never.
    attitude_reset_after: Annotated[int, msgspec.Meta(ge=0, le=1000)] = 3
    #: After this many camera fixes in a row refused by the gate that agree on a constant-velocity line, the
    #: position and velocity restart from it (the prediction lost real motion); 0: never. At least 3.
    position_reset_after: Annotated[int, msgspec.Meta(ge=0, le=100)] = 5
    #: Zero-velocity update while PX4 reports the vehicle landed (and we are not taking off), m/s; 0: off.
    zero_velocity_sigma_m_s: NonNegative = 0.05
    coast: EstimatorCoastConfig = EstimatorCoastConfig()
    tilt_bias: EstimatorTiltBiasConfig = EstimatorTiltBiasConfig()
    #: How old a measurement may be and still be applied at its own time, s.
    history_s: Annotated[float, msgspec.Meta(gt=0.0, le=2.0)] = 0.3
    #: Longest single prediction step, s.
    max_predict_step_s: Annotated[float, msgspec.Meta(gt=0.0, le=0.1)] = 0.02

    def __post_init__(self) -> None:
        if self.position_reset_after in (1, 2):
            raise ValueError(
                f"position_reset_after must be 0 (off) or >= 3 (a line needs 3 fixes to be tested), "
                f"got {self.position_reset_after}"
            )


# --- camera and vision ----------------------------------------------------------------------------------

Quaternion = tuple[float, float, float, float]


def _check_quaternion(name: str, q: Quaternion) -> None:
    if math.fsum(c * c for c in q) < 1e-12:
        raise ValueError(f"{name} must be a non-zero quaternion (w, x, y, z), got {list(q)}")


class IntrinsicsConfig(Section, frozen=True):
    """Pinhole intrinsics used when no calibration file is given (and by the synthetic camera)."""

    fx_px: Positive = 600.0
    fy_px: Positive = 600.0
    cx_px: float = 319.5
    cy_px: float = 239.5
    #: OpenCV's (k1, k2, p1, p2[, k3[, k4, k5, k6]]).
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if len(self.distortion) not in (4, 5, 8):
            raise ValueError(f"distortion must have 4, 5 or 8 coefficients, got {len(self.distortion)}")


class SyntheticCameraConfig(Section, frozen=True):
    """How the simulator's camera renders the markers (grey levels are 0-255)."""

    noise_sigma: Annotated[float, msgspec.Meta(ge=0.0, le=50.0)] = 1.0
    blur_sigma_px: Annotated[float, msgspec.Meta(ge=0.0, le=5.0)] = 0.0
    background: Fraction = 0.45
    black: Fraction = 0.06
    white: Fraction = 0.85
    #: Illumination change across the image width, as a fraction of the mean (0 = even lighting).
    illumination_gradient: Annotated[float, msgspec.Meta(ge=-0.9, le=0.9)] = 0.0
    #: Random shapes drawn behind the markers (contours the detector must reject); 0 = a plain background.
    clutter: Annotated[int, msgspec.Meta(ge=0, le=10000)] = 0
    #: Planes are drawn at least this many times finer, then area-averaged (small ones up to 16 times).
    supersample: Annotated[int, msgspec.Meta(ge=1, le=16)] = 4
    seed: int = 0

    def __post_init__(self) -> None:
        if self.black >= self.white:
            raise ValueError(f"black must be < white, got {self.black} >= {self.white}")


class CameraFaultWindow(Section, frozen=True):
    """One injected camera fault: what, and when (s after ``camera.faults.relative_to``)."""

    #: freeze: the last image is delivered again and again (new timestamps); dropout: no frames at all;
    #: false_marker: a marker ``marker_id`` drawn at ``position_px`` (the layout's own id: a decoy twin);
    #: half_out_of_view: the image is shifted so that its border cuts the vehicle's marker in half.
    kind: Literal["freeze", "dropout", "false_marker", "half_out_of_view"]
    start_s: Annotated[float, msgspec.Meta(ge=0.0)]
    duration_s: Annotated[float, msgspec.Meta(gt=0.0)]
    marker_id: Annotated[int, msgspec.Meta(ge=0)] = 7
    position_px: tuple[float, float] = (80.0, 80.0)
    size_px: Annotated[float, msgspec.Meta(ge=8.0, le=1000.0)] = 40.0


class CameraFaultsConfig(Section, frozen=True):
    """Camera fault injection (testing only): time windows of freeze, dropout, false markers, cut markers."""

    #: route: windows count from the start of the current route (each flight's); start: from the first frame.
    relative_to: Literal["route", "start"] = "route"
    windows: tuple[CameraFaultWindow, ...] = ()


CameraSource = Literal["ipc", "v4l2", "gstreamer", "file", "folder", "picamera2", "synthetic"]


class CameraConfig(Section, frozen=True):
    """Where frames come from and the camera's intrinsics."""

    source: CameraSource = "ipc"
    #: v4l2: index or /dev/videoN; gstreamer: pipeline ending in appsink; file: video; folder: dir or glob.
    device: str = "0"
    #: ipc: the Unix socket a camera process streams frames on (companion camera-sim, or your own).
    socket: FilePath = "/run/companion/camera.sock"
    width_px: Annotated[int, msgspec.Meta(ge=16, le=8192)] = 640
    height_px: Annotated[int, msgspec.Meta(ge=16, le=8192)] = 480
    fps: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 30.0
    #: None: the driver's automatic exposure; a number: manual exposure in driver units (V4L2: 100 us).
    exposure: float | None = None
    latency_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    #: OpenCV calibration YAML (camera_matrix, distortion_coefficients, image_width/height); None: intrinsics.
    calibration_file: str | None = None
    intrinsics: IntrinsicsConfig = IntrinsicsConfig()
    synthetic: SyntheticCameraConfig = SyntheticCameraConfig()
    faults: CameraFaultsConfig = CameraFaultsConfig()

    def __post_init__(self) -> None:
        if self.source == "synthetic":
            raise ValueError(
                "source: synthetic: the simulator's camera runs as a process of its own — start "
                "`companion camera-sim --socket PATH` and set camera.source: ipc, camera.socket: PATH "
                "(companion sim and companion sitl do both)"
            )


ArucoDictionary = Literal[
    "DICT_4X4_50", "DICT_4X4_100", "DICT_4X4_250", "DICT_4X4_1000",
    "DICT_5X5_50", "DICT_5X5_100", "DICT_5X5_250", "DICT_5X5_1000",
    "DICT_6X6_50", "DICT_6X6_100", "DICT_6X6_250", "DICT_6X6_1000",
    "DICT_7X7_50", "DICT_7X7_100", "DICT_7X7_250", "DICT_7X7_1000",
    "DICT_ARUCO_ORIGINAL", "DICT_ARUCO_MIP_36h12",
    "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10", "DICT_APRILTAG_36h11",
]  # fmt: skip


class MarkerConfig(Section, frozen=True):
    """One square marker: its id, black-square side, and pose in the geometry's object frame."""

    id: Annotated[int, msgspec.Meta(ge=0)] = 0
    size_m: Positive = 0.1
    #: Centre of the marker: in body FLU (external camera: the offset from the centre of mass) or world ENU.
    position_m: Vec3 = (0.0, 0.0, 0.0)
    #: Marker frame (x right, y up as printed, z out of the face) to body / world, wxyz.
    quaternion_wxyz: Quaternion = (1.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _check_quaternion("quaternion_wxyz", self.quaternion_wxyz)


def _check_marker_ids(markers: tuple[MarkerConfig, ...]) -> None:
    if not markers:
        raise ValueError("markers must list at least one marker")
    ids = [m.id for m in markers]
    if len(set(ids)) != len(ids):
        raise ValueError(f"markers must have distinct ids, got {ids}")


class ExternalCameraConfig(Section, frozen=True):
    """A camera fixed in the world watching markers on the vehicle (the paper's setup)."""

    #: Camera centre in the world, ENU, m.
    camera_position_m: Vec3 = (1.0, 1.0, 4.0)
    #: Camera optical frame (x right, y down, z forward) to world ENU, wxyz; (0, 1, 0, 0) looks straight down.
    camera_quaternion_wxyz: Quaternion = (0.0, 1.0, 0.0, 0.0)
    #: Markers on the vehicle, poses in body FLU relative to the centre of mass.
    markers: tuple[MarkerConfig, ...] = (MarkerConfig(position_m=(0.0, 0.0, 0.05)),)

    def __post_init__(self) -> None:
        _check_quaternion("camera_quaternion_wxyz", self.camera_quaternion_wxyz)
        _check_marker_ids(self.markers)


class OnboardCameraConfig(Section, frozen=True):
    """A camera on the vehicle looking at a marker map in the world."""

    #: Camera centre in body FLU relative to the centre of mass, m.
    camera_position_m: Vec3 = (0.0, 0.0, -0.05)
    #: Camera optical frame to body FLU, wxyz; the default looks down with the image top towards the nose.
    camera_quaternion_wxyz: Quaternion = (0.0, 0.7071067811865476, -0.7071067811865476, 0.0)
    #: The marker map, poses in world ENU.
    markers: tuple[MarkerConfig, ...] = (MarkerConfig(),)

    def __post_init__(self) -> None:
        _check_quaternion("camera_quaternion_wxyz", self.camera_quaternion_wxyz)
        _check_marker_ids(self.markers)


class DetectorConfig(Section, frozen=True):
    """cv2.aruco detector thresholds (tuned for speed at 640x480, see DESIGN.md section 5)."""

    adaptive_thresh_win_size_min: Annotated[int, msgspec.Meta(ge=3)] = 5
    adaptive_thresh_win_size_max: Annotated[int, msgspec.Meta(ge=3)] = 15
    adaptive_thresh_win_size_step: Annotated[int, msgspec.Meta(ge=1)] = 10
    #: Smallest marker perimeter accepted, as a fraction of the larger image side.
    min_marker_perimeter_rate: Annotated[float, msgspec.Meta(gt=0.0, lt=4.0)] = 0.08
    #: Pixels per cell when reading the bits (cv2's default 4 misreads small, blurred markers).
    perspective_remove_pixel_per_cell: Annotated[int, msgspec.Meta(ge=2, le=32)] = 8
    #: A marker with a corner closer than this to the image edge is refused (it may be cut off), px.
    border_margin_px: NonNegative = 3.0

    def __post_init__(self) -> None:
        if self.adaptive_thresh_win_size_min > self.adaptive_thresh_win_size_max:
            raise ValueError(
                "adaptive_thresh_win_size_min must be <= adaptive_thresh_win_size_max, got "
                f"{self.adaptive_thresh_win_size_min} > {self.adaptive_thresh_win_size_max}"
            )


class PoseConfig(Section, frozen=True):
    """Choice between the two IPPE solutions, and the measurement covariance model."""

    #: A solution stays a candidate while its reprojection RMS is <= ratio x the best one + slack_px.
    ambiguity_ratio: Annotated[float, msgspec.Meta(ge=1.0)] = 3.0
    ambiguity_slack_px: NonNegative = 0.5
    #: Corner noise floor, px: the covariance uses max(this, the fit's residual sigma).
    corner_sigma_px: Positive = 0.1
    #: Multiplies the standard deviations (calibration and model errors the fit cannot see).
    covariance_inflation: Annotated[float, msgspec.Meta(ge=1.0)] = 1.5
    #: Floor on each axis' standard deviation, m.
    min_sigma_m: NonNegative = 0.001


class VisionConfig(Section, frozen=True):
    """Marker detection, pose and the camera geometry that turns it into a world position."""

    dictionary: ArucoDictionary = "DICT_4X4_50"
    #: edge: sub-pixel edge fit (no range bias); subpix | contour | apriltag: cv2's; none.
    refinement: Literal["edge", "subpix", "contour", "apriltag", "none"] = "edge"
    geometry: Literal["external", "onboard"] = "external"
    external: ExternalCameraConfig = ExternalCameraConfig()
    onboard: OnboardCameraConfig = OnboardCameraConfig()
    detector: DetectorConfig = DetectorConfig()
    pose: PoseConfig = PoseConfig()
    #: Refuse a new frame whose pixels equal the previous one's: a frozen driver re-delivering its buffer
    #: with fresh timestamps (real sensors are never noise-free; turn off for a noiseless synthetic camera).
    refuse_frozen_frames: bool = True


# --- logging -----------------------------------------------------------------------------------------


class LoggingConfig(Section, frozen=True):
    """Console/journal logging (the flight log is separate)."""

    level: Literal["debug", "info", "warning", "error"] = "info"
    #: auto: readable console output on a TTY, JSON lines otherwise (journald).
    format: Literal["auto", "console", "json"] = "auto"


class Config(Section, frozen=True):
    """The whole configuration of companion."""

    # In the order of the data flow: camera -> markers -> estimator -> controller -> link.
    vehicle: VehicleConfig = VehicleConfig()
    camera: CameraConfig = CameraConfig()
    vision: VisionConfig = VisionConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    control: ControlConfig = ControlConfig()
    executive: ExecutiveConfig = ExecutiveConfig()
    link: LinkConfig = LinkConfig()
    daemon: DaemonConfig = DaemonConfig()
    logging: LoggingConfig = LoggingConfig()


# --- composition helpers -------------------------------------------------------------------------------


def thrust_map(config: Config, hover_thrust: float | None = None) -> ThrustMap:
    """Return the thrust map of the configured vehicle (optionally with an estimated hover thrust)."""
    v, lim = config.vehicle, config.control.limits
    return ThrustMap(
        hover_thrust=v.hover_thrust if hover_thrust is None else hover_thrust,
        mass_kg=v.mass_kg,
        gravity_m_s2=v.gravity_m_s2,
        min_normalised=lim.min_thrust,
        max_normalised=lim.max_thrust,
    )


def command_limits(config: Config) -> Limits:
    """Return the control laws' limits: tilt in rad, thrust in N from the normalised bounds."""
    tm = thrust_map(config)
    return Limits(
        max_tilt_rad=math.radians(config.control.limits.max_tilt_deg),
        min_thrust_n=tm.min_thrust_n,
        max_thrust_n=tm.max_thrust_n,
    )


def hover_thrust_estimator(config: Config) -> HoverThrustEstimator:
    """Return the configured hover-thrust estimator."""
    h = config.control.hover_thrust_estimator
    return HoverThrustEstimator(
        process_noise_per_s=h.process_noise_per_s,
        accel_noise_m_s2=h.accel_noise_m_s2,
        gate_sigma=h.gate_sigma,
        gravity_m_s2=config.vehicle.gravity_m_s2,
    )


def ekf_settings(config: Config) -> EkfSettings:
    """Return the EKF's settings: the configured vehicle as its model, noises, gate and history."""
    e = config.estimator
    n = e.process_noise
    free = e.uncontrolled_process_noise
    return EkfSettings(
        model=config.vehicle.plant_params(),
        noise=ProcessNoise(
            acceleration_psd=n.acceleration_m_s2_per_rt_hz**2,
            euler_acceleration_psd=n.euler_acceleration_rad_s2_per_rt_hz**2,
            disturbance_psd=n.disturbance_m_s2_per_rt_s**2,
        ),
        disturbance_states=e.disturbance_states,
        gate_sigma=e.gate_sigma,
        attitude_reset_after=e.attitude_reset_after,
        position_reset_after=e.position_reset_after,
        history_s=e.history_s,
        max_step_s=e.max_predict_step_s,
        uncontrolled_noise=ProcessNoise(
            acceleration_psd=free.acceleration_m_s2_per_rt_hz**2,
            euler_acceleration_psd=free.euler_acceleration_rad_s2_per_rt_hz**2,
            disturbance_psd=n.disturbance_m_s2_per_rt_s**2,
        ),
    )


def ekf_initial_covariance(config: Config) -> npt.NDArray[np.float64]:
    """Return the EKF's initial covariance P0 (12 or 15 states) from ``estimator.initial_sigma``."""
    s = config.estimator.initial_sigma
    sigmas = [s.position_m] * 3 + [s.velocity_m_s] * 3 + [math.radians(s.attitude_deg)] * 3
    sigmas += [s.attitude_rate_rad_s] * 3
    if config.estimator.disturbance_states:
        sigmas += [s.disturbance_m_s2] * 3
    return np.diag(np.square(sigmas))


def attitude_measurement_covariance(config: Config) -> npt.NDArray[np.float64]:
    """Return R (6x6) of the autopilot's [euler (rad), body rates (rad/s)] as the EKF assumes it."""
    e = config.estimator
    return np.diag([math.radians(e.attitude_sigma_deg) ** 2] * 3 + [e.body_rate_sigma_rad_s**2] * 3)


def control_law(config: Config) -> ControlLaw:
    """Return the configured control law on the configured vehicle model."""
    model = config.vehicle.plant_params()
    limits = command_limits(config)
    if config.control.law == "paper":
        return PaperLaw(config.control.paper.gains(), model, limits)
    return FullOrderLaw(config.control.full_order.gains(), model, limits)


def flight_params(config: Config) -> FlightParams:
    """Return what the daemon's per-tick flight core is built from."""
    ex = config.executive
    return FlightParams(
        ekf=ekf_settings(config),
        P0=ekf_initial_covariance(config),
        R_attitude=attitude_measurement_covariance(config),
        executive=ex.params(),
        thrust=thrust_map(config),
        hte=hover_thrust_estimator(config),
        hte_enabled=config.control.hover_thrust_estimator.enabled,
        hover_thrust=config.vehicle.hover_thrust,
        imu_rate_hz=config.link.imu_rate_hz,
        disturbance_sigma_m_s2=config.estimator.initial_sigma.disturbance_m_s2,
        max_position_sigma_m=ex.max_position_sigma_m,
        max_consecutive_rejections=ex.max_consecutive_rejections,
        max_attitude_age_s=ex.max_attitude_age_s,
        sigma_grace_s=ex.sigma_grace_s,
        lift_off_height_m=ex.lift_off_height_m,
        hte_min_height_m=config.control.hover_thrust_estimator.min_height_m,
        zero_velocity_sigma_m_s=config.estimator.zero_velocity_sigma_m_s,
        coast_after_s=config.estimator.coast.after_s,
        coast_average_s=config.estimator.coast.average_s,
        coast_sigma_m_s2=config.estimator.coast.sigma_m_s2,
        tilt_bias=tilt_bias_params(config),
    )


def tilt_bias_params(config: Config) -> TiltBiasParams | None:
    """Return how the autopilot's tilt bias is estimated, None when ``estimator.tilt_bias`` is off."""
    b = config.estimator.tilt_bias
    if not b.enabled:
        return None
    return TiltBiasParams(
        wander_sigma_rad=math.radians(b.wander_sigma_deg),
        wander_correlation_s=b.wander_correlation_s,
        camera_sigma_rad=math.radians(b.camera_sigma_deg),
        pose_sigma_scale=b.pose_sigma_scale,
        min_camera_sigma_rad=math.radians(b.min_camera_sigma_deg),
        timing_sigma_s=b.timing_sigma_ms / 1000.0,
        gate_sigma=b.gate_sigma,
        max_rad=math.radians(b.max_deg),
    )


# --- loading -------------------------------------------------------------------------------------------

S = TypeVar("S")

_PATH_RE = re.compile(r"\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")


def _split_path(msgspec_path: str) -> list[str | int]:
    """Return the parts of a msgspec error path like ``$.a.b[0]``."""
    return [
        m.group(1) if m.group(1) is not None else int(m.group(2)) for m in _PATH_RE.finditer(msgspec_path)
    ]


def _format_path(parts: Sequence[str | int]) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out or "(top level)"


def _lookup(data: Any, parts: Sequence[str | int]) -> tuple[bool, Any]:
    for p in parts:
        try:
            data = data[p]
        except (KeyError, IndexError, TypeError):
            return False, None
    return True, data


def _non_finite(
    data: Any, parts: tuple[str | int, ...] = ()
) -> Iterator[tuple[tuple[str | int, ...], float]]:
    if isinstance(data, float) and not math.isfinite(data):
        yield parts, data
    elif isinstance(data, dict):
        for k, v in data.items():
            yield from _non_finite(v, (*parts, str(k)))
    elif isinstance(data, list | tuple):
        for i, v in enumerate(data):
            yield from _non_finite(v, (*parts, i))


def decode(data: Any, type_: type[S], source: str = "config") -> S:
    """Return ``data`` (parsed YAML) validated into ``type_``; raise ConfigError naming key path and value."""
    if data is None:
        data = {}
    try:
        for where_bad, value in _non_finite(data):
            raise ConfigError(f"{source}: {_format_path(where_bad)}: must be a finite number, got {value}")
        return msgspec.convert(data, type_)
    except RecursionError:
        raise ConfigError(f"{source}: (top level): nested too deeply") from None
    except msgspec.ValidationError as exc:
        text = str(exc)
        message, _, where = text.rpartition(" - at `")
        if not message:
            message, where = text, "$`"
        parts: list[str | int] = _split_path(where.rstrip("`"))
        unknown = re.match(r"Object contains unknown field `(.+)`", message)
        if unknown:
            parts = [*parts, unknown.group(1)]
            raise ConfigError(f"{source}: {_format_path(parts)}: unknown key") from None
        found, value = _lookup(data, parts)
        got = ""
        if found and not isinstance(value, dict | list):
            # msgspec says "got `str`"; the value itself says more.
            message = re.sub(r", got `[^`]+`$", "", message)
            got = f", got {value!r}"
        message = message[0].lower() + message[1:]
        raise ConfigError(f"{source}: {_format_path(parts)}: {message.replace('`', '')}{got}") from None


def read_yaml(path: Path) -> Any:
    """Return the parsed YAML document at ``path``; raise ConfigError on a missing file or bad syntax."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise ConfigError(f"{path}: invalid YAML{where}: {getattr(exc, 'problem', exc)}") from None
    except RecursionError:
        raise ConfigError(f"{path}: invalid YAML: nested too deeply") from None
    except Exception as exc:  # PyYAML's constructors raise ValueError/AttributeError on bad tagged scalars
        raise ConfigError(f"{path}: invalid YAML: {type(exc).__name__}: {exc}") from None


def apply_override(data: dict[str, Any], assignment: str) -> None:
    """Set ``a.b.c=value`` (value parsed as YAML) in the raw config mapping ``data``, in place."""
    key, sep, raw = assignment.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {assignment!r}: expected key.path=value")
    try:
        value = yaml.safe_load(raw)
    except Exception:  # YAMLError, and what PyYAML's constructors raise on bad tagged scalars
        raise ConfigError(f"--set {key}: cannot parse value {raw!r}") from None
    node = data
    parts = key.split(".")
    for i, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"--set {key}: {'.'.join(parts[: i + 1])} is not a section")
        node = child
    node[parts[-1]] = value


def load_config(
    path: Path | None = None,
    overrides: Sequence[str] = (),
    *,
    sections: Mapping[str, Section] | None = None,
) -> Config:
    """Return the validated config from an optional YAML file, whole ``sections`` replaced, then ``--set``."""
    data: Any = {} if path is None else read_yaml(path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level")
    for name, section in (sections or {}).items():
        data[name] = to_builtins(section)
    for assignment in overrides:
        apply_override(data, assignment)
    return decode(data, Config, source=str(path) if path is not None else "config")


def to_builtins(config: Section) -> dict[str, Any]:
    """Return the config as plain dicts/lists (for printing or JSON)."""
    out: dict[str, Any] = msgspec.to_builtins(config)
    return out
