"""One control tick of a flight, pure: measurements in, the setpoint and the executive's decision out.

:class:`FlightCore` is what the daemon's 100 Hz loop does between reading its mailboxes and writing to the
link, with no clock, socket, thread or file: the daemon (:mod:`companion.daemon.app`) and the lockstep
flight simulation (:mod:`companion.sim.flight`) both drive it, so what is tested in lockstep is what flies.
Per tick it

1. fuses the measurements that arrived (camera fixes, the autopilot's attitude) in validity-time order into
   the EKF and predicts to the tick (starting the filter from the first fix, restarting it when the camera
   refuses it off the route); each accepted fix's marker attitude, against the autopilot's at its capture
   time, updates the autopilot's tilt bias the model applies (:mod:`companion.estimation.tilt_bias`);
2. judges the estimate (finite, tight enough, fixes arriving) and runs the mission executive;
3. turns the executive's reference into a setpoint by the phase of the flight (:class:`SetpointKind`):
   *idle* on the ground before take-off, *lift-off* (level, thrust from the height law) until the vehicle
   has left the ground, then *track* (the control law);
4. tells the EKF what acts on the vehicle (our command in OFFBOARD; on the ground, the ground carries what
   the thrust does not) and refines the hover thrust, only in the air.

Ground rules (each has a test): the filter's velocity is held at zero while the autopilot reports the
vehicle landed and we are not lifting it off (zero-velocity update), so camera noise on the ground never
reads as motion; no tilt is commanded while the vehicle is on the ground; the disturbance states restart
and the hover-thrust estimator starts learning only once the vehicle is in the air (PX4's
mc_hover_thrust_estimator waits for 1 m above ground; here ``hte_min_height_m``); the autopilot's tilt bias
is estimated only in the air, from zero at each lift-off (on the ground the legs hold the tilt).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from companion import frames
from companion.control.command import AttitudeThrustCommand, ControlLaw
from companion.control.thrust import HoverThrustEstimate, HoverThrustEstimator, ThrustMap, motion_noise_scale
from companion.estimation import DIST, EkfSettings, EstimatorHealth, ExtendedKalmanFilter, Outcome
from companion.estimation.tilt_bias import TiltBiasEstimator, TiltBiasParams
from companion.executive import (
    MODE_OFFBOARD,
    Command,
    Decision,
    ExecutiveParams,
    ExecutiveState,
    FlightState,
    Observation,
    step,
)
from companion.messages import AttitudeSample, ImuSample, PositionFix
from companion.planning.reference import ReferenceSample
from companion.state import EUL, N_STATE, POS, VehicleState

FloatArray = npt.NDArray[np.float64]

#: A camera fix younger than this means fixes are arriving (the estimate's sigma is then judged), s.
FRESH_FIX_S = 0.5
#: Zero-velocity updates while landed come at the camera's rate, not the loop's (an update costs a predict).
ZERO_VELOCITY_PERIOD_S = 0.05


class SetpointKind(enum.Enum):
    """What the setpoint of a tick is made of."""

    NONE = "none"  # nothing streams
    IDLE = "idle"  # on the ground before take-off: level, minimum thrust
    LIFT_OFF = "lift_off"  # taking off, still on the ground: level, thrust from the height law
    TRACK = "track"  # the control law on the estimate


@dataclass(frozen=True)
class FlightParams:
    """Everything a :class:`FlightCore` is built from (the shell builds it from the config)."""

    ekf: EkfSettings
    #: Initial covariance of the filter, (n, n).
    P0: FloatArray
    #: Covariance of the autopilot's [euler, body rates] sample, (6, 6).
    R_attitude: FloatArray
    executive: ExecutiveParams
    thrust: ThrustMap
    hte: HoverThrustEstimator
    hte_enabled: bool
    #: The hover thrust the estimator starts from (the configured vehicle.hover_thrust).
    hover_thrust: float
    #: Expected IMU rate, Hz (the hover-thrust estimator's step).
    imu_rate_hz: float
    #: Standard deviation the disturbance states restart with at lift-off, m/s^2.
    disturbance_sigma_m_s2: float
    max_position_sigma_m: float = 0.15
    max_consecutive_rejections: int = 10
    #: The autopilot's attitude is stale (the link fell behind, or it stopped) beyond this age, s.
    max_attitude_age_s: float = 0.5
    sigma_grace_s: float = 0.3
    #: The vehicle is in the air once the estimate is this far above where it stood, m (and PX4 no longer
    #: reports it landed: either makes it airborne for the setpoint; both for the estimators).
    lift_off_height_m: float = 0.1
    #: The hover-thrust estimator learns only this far above the take-off point, m (PX4: 1 m).
    hte_min_height_m: float = 0.5
    #: The hover-thrust estimator takes an IMU sample only while it is at most this old, s: it pairs the
    #: sample with the thrust acting at the sample's time, and a starved receive path (IMU 100-340 ms old
    #: on real PX4) paired with a climb's thrust ramp taught it 0.62 for a true 0.49.
    hte_max_imu_age_s: float = 0.1
    #: Zero-velocity update noise while landed, m/s per axis (0: no zero-velocity updates).
    zero_velocity_sigma_m_s: float = 0.05
    #: Coasting: once no camera fix has been accepted for this long, s (0: never), the disturbance estimate
    #: is pulled (``coast_sigma_m_s2``, per axis) to its mean over the ``coast_average_s`` before the pause.
    coast_after_s: float = 0.25
    coast_average_s: float = 1.0
    coast_sigma_m_s2: float = 0.05
    #: The autopilot's tilt bias seen through the camera's attitude (None: not estimated, eq. 1 trusts the
    #: autopilot's attitude): see companion.estimation.tilt_bias.
    tilt_bias: TiltBiasParams | None = None


#: A gap between two ticks longer than this is a stall of the loop (not of the autopilot), s.
LOOP_STALL_S = 0.1


@dataclass(frozen=True)
class AutopilotStatus:
    """What the autopilot last said about itself, as the flight core needs it."""

    link_ok: bool
    mode: str
    armed: bool
    #: PX4's land detector says ON_GROUND (or, before it reports, the vehicle is disarmed).
    landed: bool


@dataclass(frozen=True)
class TickInput:
    """What arrived since the last tick."""

    t_s: float
    autopilot: AutopilotStatus
    #: The newest attitude sample, if one arrived.
    attitude: AttitudeSample | None = None
    fixes: tuple[PositionFix, ...] = ()
    #: The newest IMU sample, if one arrived.
    imu: ImuSample | None = None
    commands: tuple[Command, ...] = ()
    #: The shell's verdict on its own loop ("" when it keeps its rate): see Observation.cpu_problem.
    cpu_problem: str = ""
    #: The shell's note that its loop is short of CPU, short of starvation: see Observation.cpu_note.
    cpu_note: str = ""


@dataclass(frozen=True)
class TickOutput:
    """What the shell must do and log this tick."""

    decision: Decision
    kind: SetpointKind
    #: The estimate the setpoint was computed from (None before the filter has started).
    state: VehicleState | None
    #: The setpoint to send (None: send nothing) and its normalised thrust (NaN when none).
    command: AttitudeThrustCommand | None
    thrust_normalised: float
    #: The reference the command tracked (sampled ahead by the law's lookahead), for the log.
    reference: ReferenceSample | None
    #: Why the estimate is unfit to fly on ("" when fit).
    problem: str
    health: EstimatorHealth | None
    #: Things that happened inside the core this tick (estimator started/reset, lift-off, re-lock).
    notes: tuple[str, ...] = field(default_factory=tuple)


class FlightCore:
    """The daemon's per-tick logic without I/O (see the module docstring)."""

    def __init__(self, params: FlightParams, law: ControlLaw) -> None:
        self.params = params
        self.law = law
        self.executive = ExecutiveState()
        self.ekf: ExtendedKalmanFilter | None = None
        self.hover: HoverThrustEstimate = params.hte.initial(params.hover_thrust)
        self.estimator_resets = 0
        self.position_resets_seen = 0
        #: The newest measurements used (for the log and the camera's ambiguity resolution).
        self.latest_fix: PositionFix | None = None
        self.latest_attitude: AttitudeSample | None = None
        self.latest_imu: ImuSample | None = None
        #: When attitude or IMU telemetry last arrived (inf: not yet, so silence is not judged before).
        self._telemetry_at_s = math.inf
        self._last_tick_s = math.inf
        self._telemetry_grace_until_s = -math.inf
        #: How long the loop's last stall lasted, s (not counted in the camera's age during the grace).
        self._stall_s = 0.0
        self._sigma_high_since: float | None = None
        self._was_landed = True
        self._airborne = False
        #: The estimate's height where the vehicle last stood on the ground, m.
        self._ground_z_m: float | None = None
        self._last_zero_velocity_s = -math.inf
        #: (fix time, disturbance estimate just after it) of recent accepted fixes: the coasting mean's data.
        self._disturbance_seen: deque[tuple[float, FloatArray]] = deque()
        #: The newest accepted fix's time when the disturbance last coasted (once per pause).
        self._coasted_after_fix_s = -math.inf
        #: (time, normalised thrust) of the recent setpoints: the thrust an IMU sample was taken under.
        self._thrust_sent: deque[tuple[float, float]] = deque(maxlen=128)
        #: IMU samples the hover-thrust estimator skipped as too old (hte_max_imu_age_s).
        self.hte_stale_imu = 0
        self.tilt_bias: TiltBiasEstimator | None = (
            TiltBiasEstimator(params.tilt_bias) if params.tilt_bias is not None else None
        )

    # --- the tick ------------------------------------------------------------------------------------

    def tick(self, inp: TickInput) -> TickOutput:
        """Return this tick's decision and setpoint after fusing what arrived (see the module docstring)."""
        t = inp.t_s
        ap = inp.autopilot
        notes: list[str] = []
        state = self._estimate(t, inp, notes)
        health = self.ekf.health() if self.ekf is not None else None
        self._track_ground(t, ap, state, notes)
        if t - self._last_tick_s > LOOP_STALL_S:
            # The loop itself stalled (the host froze, seen for 1.6-3.6 s): telemetry and frames had no
            # chance to arrive and are judged again once they have had max_attitude_age_s to; until then
            # the camera's age does not count the stall (a 3.6 s freeze ended a flight on "no camera fix").
            self._telemetry_grace_until_s = t + self.params.max_attitude_age_s
            self._stall_s = t - self._last_tick_s
        self._last_tick_s = t
        link_ok = ap.link_ok and not self._autopilot_silent(t)
        problem = self._estimator_problem(health) if link_ok else ""
        obs = Observation(
            t_s=t,
            link_ok=link_ok,
            vehicle_mode=ap.mode if link_ok else None,
            armed=ap.armed,
            landed=ap.landed,
            estimator_ok=not problem,
            estimator_problem=problem,
            fix_age_s=self._fix_age(t, health),
            position_m=None if state is None else state.position_m,
            yaw_rad=0.0 if state is None else float(state.euler_rad[2]),
            cpu_problem=inp.cpu_problem,
            cpu_note=inp.cpu_note,
        )
        self.executive, decision = step(self.executive, obs, inp.commands, self.params.executive)
        if decision.reset_controller:
            self.law.reset()
        kind, cmd, ref = self._setpoint(t, decision, state, ap)
        norm = math.nan if cmd is None else self.thrust_map().normalise(cmd.thrust_n)
        self._record_input(t, cmd, norm, ap)
        if math.isfinite(norm):
            self._thrust_sent.append((t, norm))
        self._update_hover_thrust(t, state, inp.imu, ap)
        return TickOutput(decision, kind, state, cmd, norm, ref, problem, health, tuple(notes))

    def _thrust_at(self, t_s: float) -> float:
        """Return the normalised thrust of the newest setpoint issued at or before t_s (NaN if none kept)."""
        for t_sent, norm in reversed(self._thrust_sent):
            if t_sent <= t_s:
                return norm
        return math.nan

    def thrust_map(self) -> ThrustMap:
        """Return the thrust map with the current hover-thrust estimate."""
        return self.params.thrust.with_hover_thrust(self.hover.hover_thrust)

    @property
    def airborne(self) -> bool:
        """Return whether the vehicle is judged to be in the air (see ``lift_off_height_m``)."""
        return self._airborne

    # --- estimation ----------------------------------------------------------------------------------

    def _estimate(self, t: float, inp: TickInput, notes: list[str]) -> VehicleState | None:
        """Fuse what arrived, in validity-time order, and predict to ``t``; None before the filter starts."""
        tilt = self.tilt_bias
        if inp.attitude is not None:
            self.latest_attitude = inp.attitude
            if tilt is not None:
                e = inp.attitude.euler_rad
                tilt.add_attitude(inp.attitude.t_s, float(e[0]), float(e[1]))
        if inp.imu is not None:
            self.latest_imu = inp.imu
        if inp.attitude is not None or inp.imu is not None:
            self._telemetry_at_s = t
        fixes = list(inp.fixes)
        ekf = self.ekf
        if ekf is not None and self._needs_restart(ekf):
            # The gate refuses every fix and they do not agree on a new line either (or the filter is not
            # finite): off the route, start again from the camera; on it, the executive's failsafe acts.
            notes.append("estimator reset: camera fixes refused in a row")
            self.estimator_resets += 1
            ekf = self.ekf = None
        if ekf is None:
            ekf = self.ekf = self._start_filter(fixes, notes)
            self._disturbance_seen.clear()
            if ekf is None:
                return None
            fixes = []
        measurements: list[AttitudeSample | PositionFix] = [*fixes]
        if inp.attitude is not None:
            measurements.append(inp.attitude)
        measurements.sort(key=lambda m: m.t_s)
        for m in measurements:
            if isinstance(m, AttitudeSample):
                ekf.update_attitude(m.t_s, m.euler_rad, m.body_rates_rad_s, self.params.R_attitude)
            else:
                outcome = ekf.update_position(m.t_s, m.position_m, m.covariance_m2)
                self.latest_fix = m
                if (
                    tilt is not None
                    and self._airborne
                    and outcome is Outcome.ACCEPTED
                    and m.attitude_wxyz is not None
                ):
                    e = frames.euler_from_quaternion(m.attitude_wxyz)
                    if tilt.add_camera(m.t_s, float(e[0]), float(e[1]), m.attitude_sigma_rad):
                        ekf.set_tilt_bias(*tilt.bias_rad)
        if ekf.position_resets != self.position_resets_seen:
            self.position_resets_seen = ekf.position_resets
            notes.append("estimator re-locked onto the camera: fixes agreed on a line the prediction missed")
        self._coast_disturbance(t, ekf, bool(fixes))
        if self._zero_velocity(inp.autopilot) and t - self._last_zero_velocity_s >= ZERO_VELOCITY_PERIOD_S:
            sigma = self.params.zero_velocity_sigma_m_s
            ekf.update_velocity(t, np.zeros(3), np.eye(3) * sigma**2)
            self._last_zero_velocity_s = t
        ekf.predict(t)
        return ekf.state()

    def _coast_disturbance(self, t: float, ekf: ExtendedKalmanFilter, fused_fixes: bool) -> None:
        """Record the disturbance after fixes; once they pause, pull it to its recent mean (once per pause).

        With a disturbance noise high enough to follow PX4's own tilt error (configs/sitl.yaml), the estimate
        also follows each fix's noise: +-0.4 m/s^2 from fix to fix on SIH. Flown on for a 2 s camera dropout,
        the last fix's value drifted the estimate 0.56-0.62 m; its mean over the second before is the better
        prediction of the push that goes on while nothing is seen.
        """
        after = self.params.coast_after_s
        if after <= 0.0 or ekf.n <= N_STATE:
            return
        last_fix = ekf.last_fix_t_s
        seen = self._disturbance_seen
        if fused_fixes and (not seen or last_fix > seen[-1][0]):
            seen.append((last_fix, ekf.x[DIST]))
            while seen and seen[0][0] < last_fix - self.params.coast_average_s:
                seen.popleft()
        if t - last_fix < after or self._coasted_after_fix_s == last_fix or not seen:
            return
        self._coasted_after_fix_s = last_fix
        mean = np.mean([w for _, w in seen], axis=0)
        ekf.update_disturbance(t, mean, np.eye(3) * self.params.coast_sigma_m_s2**2)

    def _autopilot_silent(self, t: float) -> bool:
        """Return whether the autopilot's telemetry (attitude and IMU alike) stopped 0.8 x
        ``max_attitude_age_s`` ago after it had flowed: the link is gone (PX4 streams both at 50-100 Hz),
        whatever the 1 Hz heartbeat's timeout says yet, and that is a link loss, not a stale estimator input.
        Judged before the attitude's own staleness, so that a dead link is not named a stale attitude a few
        milliseconds earlier."""
        silent_s = 0.8 * self.params.max_attitude_age_s
        return t - self._telemetry_at_s > silent_s and t >= self._telemetry_grace_until_s

    def _zero_velocity(self, ap: AutopilotStatus) -> bool:
        """Return whether the vehicle is held still by the ground: landed, and we are not lifting it off."""
        if self.params.zero_velocity_sigma_m_s <= 0.0 or not ap.landed or self._airborne:
            return False
        return self.executive.flight not in (FlightState.TAKEOFF, FlightState.ROUTE)

    def _needs_restart(self, ekf: ExtendedKalmanFilter) -> bool:
        """Return whether the filter must restart: not finite, or fixes refused in a row off the route."""
        if not ekf.finite():
            return True
        if self.executive.flight in (FlightState.TAKEOFF, FlightState.ROUTE):
            return False
        return ekf.consecutive_position_rejections >= self.params.max_consecutive_rejections

    def _start_filter(self, fixes: list[PositionFix], notes: list[str]) -> ExtendedKalmanFilter | None:
        """Return the filter started at the newest fix with the latest attitude (velocity zero, P0), or None
        while either is missing."""
        att = self.latest_attitude
        if fixes:
            self.latest_fix = fixes[-1]
        if not fixes or att is None:
            return None
        fix = fixes[-1]
        P0 = self.params.P0
        x0 = np.zeros(P0.shape[0])
        x0[POS] = fix.position_m
        x0[EUL] = att.euler_rad
        x0[EUL.stop : N_STATE] = frames.euler_rates_from_body_rates(att.euler_rad, att.body_rates_rad_s)
        t0 = max(fix.t_s, att.t_s)
        notes.append("estimator started at " + ", ".join(f"{float(v):.3f}" for v in fix.position_m) + " m")
        self.position_resets_seen = 0
        ekf = ExtendedKalmanFilter(self.params.ekf, t0, x0, P0, self.hold_input(att.euler_rad))
        if self.tilt_bias is not None:
            ekf.set_tilt_bias(*self.tilt_bias.bias_rad)
        return ekf

    def hold_input(self, euler: npt.ArrayLike) -> FloatArray:
        """Return the input that models 'the autopilot holds this attitude at level thrust'."""
        e = np.asarray(euler, dtype=np.float64)
        model = self.params.ekf.model
        tilt = max(math.cos(float(e[0])) * math.cos(float(e[1])), 0.2)
        return np.array([model.mass_kg * model.gravity_m_s2 / tilt, float(e[0]), float(e[1]), float(e[2])])

    def _fix_age(self, t: float, health: EstimatorHealth | None) -> float:
        """Return the camera's age as the failsafes judge it, s: right after a stall of our own loop, less
        the stall (the frames it kept us from reading are in the socket; the next tick reads them)."""
        if health is None:
            return math.inf
        if t < self._telemetry_grace_until_s:
            return max(health.last_fix_age_s - self._stall_s, 0.0)
        return health.last_fix_age_s

    def _estimator_problem(self, health: EstimatorHealth | None) -> str:
        """Return why the estimate is unfit to fly on ("" when it is fit: finite, tight enough, fixes not
        all refused).

        "Tight enough" is judged while fixes arrive, and only a sigma that stays high for ``sigma_grace_s``
        counts. During a camera gap the position sigma grows by design (the disturbance states' random walk:
        ~0.15 m after 1.3 s) and the gap is bounded by ``max_fix_age_s`` instead.
        """
        if health is None:
            return "no estimate yet"
        p = self.params
        if not health.finite:
            return "not finite"
        fresh = health.last_fix_age_s <= FRESH_FIX_S
        if fresh and health.position_sigma_m > p.max_position_sigma_m:
            if self._sigma_high_since is None:
                self._sigma_high_since = health.t_s
            if health.t_s - self._sigma_high_since >= p.sigma_grace_s:
                return f"position sigma {health.position_sigma_m:.3f} m > {p.max_position_sigma_m:g}"
        else:
            self._sigma_high_since = None
        if not fresh and (age := self._fix_age(health.t_s, health)) > p.executive.max_fix_age_s:
            return f"no fix for {age:.1f} s"
        if health.last_attitude_age_s > p.max_attitude_age_s and health.t_s >= self._telemetry_grace_until_s:
            # A stale input, not a filter failure: say so (the link fell behind, or PX4 stopped streaming).
            return f"autopilot attitude stale ({health.last_attitude_age_s:.2f} s old)"
        if health.consecutive_position_rejections >= p.max_consecutive_rejections:
            return f"{health.consecutive_position_rejections} fixes in a row refused by the gate"
        return ""

    # --- ground and air ------------------------------------------------------------------------------

    def _track_ground(
        self, t: float, ap: AutopilotStatus, state: VehicleState | None, notes: list[str]
    ) -> None:
        """Follow on the ground -> in the air -> on the ground; restart the disturbance states at lift-off.

        On the ground the estimate's height is the ground's (frozen once our take-off starts). The vehicle
        is in the air once the estimate is ``lift_off_height_m`` above it — or, when we are not taking it off
        ourselves (the pilot flew it up, or the daemon started in flight), once PX4 stops reporting it
        landed. It is on the ground again when PX4 reports a touchdown.
        """
        z = None if state is None else float(state.position_m[2])
        lifting = self.executive.flight is FlightState.TAKEOFF
        if not self._airborne:
            if z is not None and ap.landed and not lifting:
                self._ground_z_m = z
            if self._height_above_ground(state) > self.params.lift_off_height_m or (
                not ap.landed and not lifting
            ):
                self._airborne = True
                if self.ekf is not None:
                    self.ekf.reset_disturbance(self.params.disturbance_sigma_m_s2)
                    self._disturbance_seen.clear()
                self._restart_tilt_bias()
                notes.append("lift-off: disturbance estimate restarted")
        elif ap.landed and not self._was_landed:
            self._airborne = False
            self._ground_z_m = z
            self._restart_tilt_bias()
            notes.append("touchdown")
        if not ap.armed:
            self.hover = self.params.hte.initial(self.params.hover_thrust)  # PX4 resets it when disarmed
        self._was_landed = ap.landed

    def _restart_tilt_bias(self) -> None:
        """Forget the autopilot's tilt bias (the ground holds the vehicle's tilt, not the thrust)."""
        if self.tilt_bias is not None:
            self.tilt_bias.restart()
            if self.ekf is not None:
                self.ekf.set_tilt_bias(0.0, 0.0)

    def _height_above_ground(self, state: VehicleState | None) -> float:
        """Return the estimate's height above where the vehicle last stood, m (unknown: inf in the air, 0
        on the ground)."""
        if state is None or self._ground_z_m is None:
            return math.inf if self._airborne else 0.0
        return float(state.position_m[2]) - self._ground_z_m

    # --- the setpoint --------------------------------------------------------------------------------

    def _setpoint(
        self, t: float, decision: Decision, state: VehicleState | None, ap: AutopilotStatus
    ) -> tuple[SetpointKind, AttitudeThrustCommand | None, ReferenceSample | None]:
        """Return the setpoint of this tick by the flight's phase (see :class:`SetpointKind`)."""
        if not decision.stream or decision.reference is None or state is None:
            return SetpointKind.NONE, None, None
        yaw = float(state.euler_rad[2])
        on_ground = not self._airborne
        flight = decision.state
        if flight is FlightState.ENGAGING and on_ground and ap.landed:
            # Before OFFBOARD: what PX4 gets on the ground must not be feedback on a noisy ground estimate.
            floor = self.params.thrust.min_thrust_n
            return SetpointKind.IDLE, AttitudeThrustCommand(t, 0.0, 0.0, yaw, floor), None
        ref = decision.reference.sample(t + self.law.lookahead_s)
        cmd = self.law.command(state, ref)
        if flight is FlightState.TAKEOFF and on_ground:
            # Leave the ground level: tilt commanded on the ground tips the vehicle at lift-off (the legs
            # pivot, the horizontal loop then sees an error it made itself). The height law sets the thrust.
            tilt_cos = max(math.cos(cmd.roll_rad) * math.cos(cmd.pitch_rad), 0.2)
            level = AttitudeThrustCommand(t, 0.0, 0.0, ref.yaw_rad, cmd.thrust_n * tilt_cos)
            return SetpointKind.LIFT_OFF, level, ref
        return SetpointKind.TRACK, cmd, ref

    def _record_input(
        self, t: float, cmd: AttitudeThrustCommand | None, norm: float, ap: AutopilotStatus
    ) -> None:
        """Tell the EKF what acts on the vehicle: our command in OFFBOARD (on the ground, at least the weight:
        the ground carries what the thrust does not); otherwise a guess ('attitude held at level thrust')
        marked unknown, so the filter widens its process noise and the camera carries it through the pilot's
        or PX4's manoeuvres."""
        ekf = self.ekf
        if ekf is None:
            return
        if cmd is not None and ap.mode == MODE_OFFBOARD and math.isfinite(norm):
            u1 = self.thrust_map().newtons(norm)
            if not self._airborne:
                model = self.params.ekf.model
                u1 = max(u1, model.mass_kg * model.gravity_m_s2)
            ekf.set_input(t, np.array([u1, cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad]))
            return
        att = self.latest_attitude
        euler = att.euler_rad if att is not None else ekf.state().euler_rad
        ekf.set_input(t, self.hold_input(euler), known=False)

    def _update_hover_thrust(
        self, t: float, state: VehicleState | None, imu: ImuSample | None, ap: AutopilotStatus
    ) -> None:
        """Refine the hover thrust from the IMU's vertical acceleration against the thrust we commanded when
        it was measured, in the air only (PX4's rule: on the ground the estimator would learn the ground's
        support) and from fresh samples only."""
        p = self.params
        if not p.hte_enabled or imu is None or state is None:
            return
        if ap.mode != MODE_OFFBOARD or ap.landed or not self._airborne:
            return
        if self._height_above_ground(state) < p.hte_min_height_m:
            return
        if t - imu.t_s > p.hte_max_imu_age_s:
            self.hte_stale_imu += 1
            return
        # The thrust acting when the sample was taken: commanded the model's delay earlier (the EKF's rule).
        norm = self._thrust_at(imu.t_s - p.ekf.model.attitude.delay_s)
        if not math.isfinite(norm):
            return
        R = frames.rotation_matrix_from_euler(state.euler_rad)
        accel_up = float((R @ imu.specific_force_flu_m_s2)[2]) - p.ekf.model.gravity_m_s2
        tilt_cos = math.cos(float(state.euler_rad[0])) * math.cos(float(state.euler_rad[1]))
        v = state.velocity_m_s
        scale = motion_noise_scale(math.hypot(float(v[0]), float(v[1])), float(v[2]))
        self.hover = p.hte.update(self.hover, 1.0 / max(p.imu_rate_hz, 1.0), accel_up, norm, tilt_cos, scale)
