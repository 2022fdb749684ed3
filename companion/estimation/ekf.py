"""The extended Kalman filter of eq. 10: textbook kernels, and a multi-rate filter with delays and gating.

Kernels (pure functions, FilterPy's symbols ``x, P, F, H, Q, R, K``): :func:`predict_covariance`,
:func:`gain_and_nis` (and :func:`gain_and_nis_direct` for a measurement of states themselves, the camera
fix), :func:`joseph_update`. The filter object :class:`ExtendedKalmanFilter` adds what the
paper is silent about:

* **Inputs with a delay.** ``set_input(t, u)`` records the command *issued* at t; the model propagates with
  the command acting on the vehicle, i.e. the one issued ``delay_s`` earlier (the semantics of
  :class:`companion.dynamics.CommandDelay`), switching exactly where it matures.
* **Delayed / out-of-sequence measurements.** Every predict and update leaves a node (t, x, P, measurement)
  in a short history. A measurement older than the filter's time is applied at its own time: the filter
  rewinds to the last node at or before it, applies it, and re-propagates through the later nodes,
  re-applying their measurements. The breakpoints are the same as on time, so the result is the same as
  processing it on time (to round-off). A measurement older than the history is refused and counted.
* **Gating.** A measurement whose normalised innovation squared (NIS, Mahalanobis distance squared) exceeds
  the gate is rejected and counted. The default gate carries the paper's 3.5-sigma rule to k dimensions:
  the chi-square(k) quantile with the same tail probability as |N(0, 1)| > 3.5 (4.65e-4), i.e. 17.8 for a
  position fix (k = 3), 24.1 for attitude + body rates (k = 6). The autopilot's attitude cannot lock the
  filter out: after ``attitude_reset_after`` refusals in a row the next sample is fused ungated with the
  attitude covariance opened. Camera fixes re-lock the position only on evidence: after
  ``position_reset_after`` refusals in a row that agree with each other (a constant-velocity line through
  them fits within the same gate, or else a constant-acceleration curve: a setpoint PX4 held through a
  stall), the prediction is what is wrong — the position and velocity restart from that line with their
  covariance opened. A lone decoy, or fixes that scatter, stay refused.
* **Zero-velocity updates.** ``update_velocity`` fuses a velocity measurement (e.g. zero while the
  autopilot says the vehicle is on the ground), gated like the rest.
* **Refusals.** Non-finite inputs, measurements or covariances are refused and counted, never propagated.
* **Health.** :meth:`ExtendedKalmanFilter.health` returns covariance trace, NIS statistics, the age of the
  last fix and the counters, for the executive's failsafes.

Counters and NIS statistics describe each measurement as it *arrived*; replays re-evaluate the gate of the
measurements they re-apply (as on-time processing would) without counting them again.
"""

from __future__ import annotations

import bisect
import enum
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.linalg.lapack import dposv
from scipy.special import chdtri, erfc

from companion.dynamics import PlantParams
from companion.estimation.models import (
    DIST,
    N_ATTITUDE_MEASUREMENT,
    N_POSITION_MEASUREMENT,
    N_STATE_DISTURBANCE,
    YAW_STATE,
    ProcessNoise,
    StepCoefficients,
    attitude_innovation,
    position_jacobian,
    process_noise_covariance,
    state_size,
    step_coefficients,
    thrust_axis_and_jacobian,
    transition,
    wrap,
)
from companion.state import EUL, EUL_RATE, N_INPUT, POS, VEL, VehicleState

FloatArray = npt.NDArray[np.float64]

#: Times closer than this are the same instant, s (float round-off of t = k dt, as in CommandDelay).
TIME_EPS_S = 1e-9
#: Step lengths are rounded to this grid for the step's constants and Q, s. The daemon's steps are as
#: irregular as real time (every predict a new length): computed exactly, eq. 2's transition and Q cost more
#: than the rest of the filter. Rounding moves a step's dynamics by at most 5 us (5 um at 1 m/s); the
#: filter's own time stays exact, and the lockstep's 10 ms and 5 ms steps lie on the grid.
_STEP_GRID_S = 1e-5
_NIS_WINDOW = 50


# --- kernels -----------------------------------------------------------------------------------------


def predict_covariance(P: FloatArray, F: FloatArray, Q: FloatArray) -> FloatArray:
    """Return the predicted covariance F P F^T + Q, shape (n, n), exactly symmetric."""
    # Dense on purpose: a 15x15 BLAS product costs ~0.8 us, little more than numpy's per-call overhead, so
    # F's block structure (constant attitude 2x2s, a 6x6 thrust block) only adds calls: F P F^T by blocks
    # measured 11.9 us against 2.1 us dense.
    # ndarray.dot, not @: the same BLAS product without the matmul ufunc's dispatch, half the cost at 15x15.
    M = F.dot(P).dot(F.T)
    M += Q
    # Round-off makes F P F^T slightly asymmetric; left alone the asymmetry grows and P loses definiteness.
    # (M + M^T) into a new array: an in-place M += M.T would make numpy copy the overlapping operand first.
    P_new: FloatArray = M + M.T
    P_new *= 0.5
    return P_new


def gain_and_nis(P: FloatArray, H: FloatArray, R: FloatArray, y: FloatArray) -> tuple[FloatArray, float]:
    """Return (Kalman gain K = P H^T S^-1 (n, m), NIS = y^T S^-1 y) with S = H P H^T + R.

    NIS is NaN (and K meaningless) when S is not positive definite.
    """
    HP = H.dot(P)
    S = HP.dot(H.T)
    S += R
    return _solve_gain(S, HP, y)


def gain_and_nis_direct(
    P: FloatArray, states: slice, R: FloatArray, y: FloatArray
) -> tuple[FloatArray, float]:
    """Return gain_and_nis for a direct measurement of ``states`` (H = those rows of the identity).

    The camera fix (H = [I 0]): H P and H P H^T are slices of P, not products.
    """
    HP = P[states]
    return _solve_gain(HP[:, states] + R, HP, y)


def _solve_gain(S: FloatArray, HP: FloatArray, y: FloatArray) -> tuple[FloatArray, float]:
    """Return (K, NIS) from S (m, m, overwritten) and H P (m, n)."""
    m, n = HP.shape
    # Cholesky solve (S is symmetric positive definite) against [y | H P] at once: no explicit S^-1, and
    # LAPACK's dposv directly is ~3x cheaper than numpy.linalg.solve at 3x3 / 6x6. Built in Fortran order
    # so that f2py hands it over without a copy.
    rhs = np.empty((m, n + 1), order="F")
    rhs[:, 0] = y
    rhs[:, 1:] = HP
    _, sol, info = dposv(S, rhs, overwrite_a=True, overwrite_b=True)
    if info != 0:
        return np.zeros((n, m)), math.nan
    nis = float(y.dot(sol[:, 0]))
    K: FloatArray = sol[:, 1:].T
    return K, nis


def joseph_update(
    x: FloatArray, P: FloatArray, y: FloatArray, K: FloatArray, H: FloatArray, R: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Return the updated (x + K y, (I - K H) P (I - K H)^T + K R K^T), the latter exactly symmetric."""
    x_new: FloatArray = x + K.dot(y)
    I_KH = _identity(P.shape[0]) - K.dot(H)
    # Joseph form: stays symmetric PSD under round-off and for any gain, unlike (I - K H) P.
    M = I_KH.dot(P).dot(I_KH.T)
    M += K.dot(R).dot(K.T)
    P_new: FloatArray = M + M.T
    P_new *= 0.5
    return x_new, P_new


_IDENTITIES: dict[int, FloatArray] = {}


def _identity(n: int) -> FloatArray:
    eye = _IDENTITIES.get(n)
    if eye is None:
        eye = _IDENTITIES[n] = np.eye(n)
        eye.setflags(write=False)
    return eye


def gate_threshold(gate_sigma: float, dof: int) -> float:
    """Return the NIS gate for a dof-dimensional measurement with the tail probability of a gate_sigma rule.

    P(|N(0,1)| > gate_sigma) = erfc(gate_sigma / sqrt 2); the gate is the chi-square(dof) quantile that
    leaves the same probability above it (dof = 1 gives gate_sigma^2 back).
    """
    return float(chdtri(dof, erfc(gate_sigma / math.sqrt(2.0))))


# --- the filter ----------------------------------------------------------------------------------------


#: Unmodelled acceleration a re-lock line may have left the last accepted fix with, m/s^2.
RELOCK_ACCELERATION_M_S2 = 1.0
#: A re-lock must come within this of the last accepted fix when the refusals began right after it (a
#: steady decoy would otherwise pass once the allowance above has grown), s.
RELOCK_MAX_GAP_S = 0.5


@dataclass(frozen=True)
class EkfSettings:
    """What the filter is built from: the model, its noises, the gate, the history."""

    model: PlantParams
    noise: ProcessNoise
    disturbance_states: bool = True
    #: Gate in the paper's sigma units (see gate_threshold); math.inf disables gating.
    gate_sigma: float = 3.5
    #: How far back delayed measurements are accepted, s.
    history_s: float = 0.3
    #: Longest single prediction step, s (longer intervals are split so the linearisation stays local).
    max_step_s: float = 0.02
    #: Process noise while the input is not ours (the pilot or PX4 flies: accelerations the model cannot
    #: know); None: the same as ``noise``.
    uncontrolled_noise: ProcessNoise | None = None
    #: After this many attitude samples in a row refused by the gate, the next one is fused whatever its
    #: NIS, with the attitude states' covariance opened first (0: never). The autopilot's attitude is its
    #: own estimate, not an outlier-prone sensor: a run of refusals means the model lost the vehicle (a
    #: setpoint lost on its way to PX4 is not flown, while the filter propagates it), and gating those
    #: samples out for good locks the filter out of the truth.
    attitude_reset_after: int = 3
    #: The attitude states' standard deviations once opened for that reset: Euler angles (rad), rates (rad/s).
    attitude_reset_sigma: tuple[float, float] = (math.radians(10.0), 1.0)
    #: After this many camera fixes in a row refused by the gate that agree with each other (a
    #: constant-velocity line through them passes the gate), position and velocity restart from that line
    #: (0: never). Real motion the model missed (a take-off kick, a lost setpoint) must not lock the filter
    #: out of a healthy camera; a lone decoy or scattered fixes do not agree and stay refused.
    position_reset_after: int = 5
    #: Floors on the standard deviations of the re-locked position (m) and velocity (m/s).
    position_reset_sigma: tuple[float, float] = (0.02, 0.1)


class Outcome(enum.Enum):
    """What became of a measurement handed to the filter."""

    ACCEPTED = "accepted"
    REJECTED_GATE = "rejected_gate"
    REJECTED_NON_FINITE = "rejected_non_finite"
    REJECTED_TOO_OLD = "rejected_too_old"


class Sensor(enum.Enum):
    """The filter's measurement kinds."""

    POSITION = "position"
    ATTITUDE = "attitude"
    VELOCITY = "velocity"
    DISTURBANCE = "disturbance"


@dataclass(slots=True)
class _Measurement:
    sensor: Sensor
    t_s: float
    z: FloatArray
    R: FloatArray
    #: Fused ungated after the attitude covariance is opened (EkfSettings.attitude_reset_after).
    reset: bool = False
    #: A position fix that re-locks the filter if the gate refuses it (EkfSettings.position_reset_after):
    #: the line through the refused fixes at this fix's time — position (3), velocity (3) and their 6x6
    #: covariance.
    relock: tuple[FloatArray, FloatArray, FloatArray] | None = None


@dataclass(slots=True)
class _Node:
    """The filter after a predict to ``t_s`` and, if ``measurement`` is set, its update."""

    t_s: float
    x: FloatArray
    P: FloatArray
    measurement: _Measurement | None
    accepted: bool = False


@dataclass(slots=True)
class _SensorStats:
    #: The NIS gate of this sensor (gate_threshold).
    gate: float
    accepted: int = 0
    rejected: int = 0
    too_old: int = 0
    consecutive_rejections: int = 0
    last_accepted_t_s: float = -math.inf
    last_nis: float = math.nan
    window: deque[float] = field(default_factory=lambda: deque(maxlen=_NIS_WINDOW))


@dataclass(frozen=True)
class EstimatorHealth:
    """The filter's self-assessment at ``t_s``, for the executive's failsafes (counters since start)."""

    t_s: float
    #: trace(P) over all states (mixed units: a divergence alarm, not a physical figure).
    covariance_trace: float
    #: sqrt of the largest position variance, m; and of the largest velocity variance, m/s.
    position_sigma_m: float
    velocity_sigma_m_s: float
    #: Time since the last accepted position fix / attitude sample was valid, s (inf if none yet).
    last_fix_age_s: float
    last_attitude_age_s: float
    #: NIS of the last position fix (chi-square, 3 dof) and its mean over the last 50 fixes; same for
    #: attitude (6 dof).
    position_nis: float
    position_nis_mean: float
    attitude_nis: float
    attitude_nis_mean: float
    position_accepted: int
    position_rejected: int
    position_too_old: int
    consecutive_position_rejections: int
    attitude_accepted: int
    attitude_rejected: int
    attitude_too_old: int
    #: Attitude samples fused ungated after a run of refusals (EkfSettings.attitude_reset_after).
    attitude_resets: int
    #: Position re-locks onto refused but mutually consistent fixes (EkfSettings.position_reset_after).
    position_resets: int
    #: Velocity measurements (zero-velocity updates on the ground) accepted / refused by the gate.
    velocity_accepted: int
    velocity_rejected: int
    non_finite_inputs: int
    non_finite_measurements: int
    #: Rewind-and-re-propagate passes run for delayed measurements or late inputs.
    replays: int
    #: x and P finite and P's diagonal positive.
    finite: bool


class ExtendedKalmanFilter:
    """Multi-rate EKF over eq. 1 + eq. 2 with delayed inputs and measurements (see the module docstring).

    Pure: time is passed in, nothing is read from a clock. State layout: companion.state (+ DIST).
    """

    def __init__(
        self, settings: EkfSettings, t0_s: float, x0: npt.ArrayLike, P0: npt.ArrayLike, u0: npt.ArrayLike
    ) -> None:
        n = state_size(settings.disturbance_states)
        x = np.asarray(x0, dtype=np.float64).copy()
        P = np.asarray(P0, dtype=np.float64).copy()
        u = np.asarray(u0, dtype=np.float64).copy()
        if x.shape != (n,) or P.shape != (n, n) or u.shape != (N_INPUT,):
            raise ValueError(
                f"x0 must be ({n},), P0 ({n}, {n}), u0 ({N_INPUT},); got {x.shape}, {P.shape}, {u.shape}"
            )
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P)) and np.all(np.isfinite(u))):
            raise ValueError("x0, P0 and u0 must be finite")
        self.settings = settings
        self.n = n
        self._delay_s = settings.model.attitude.delay_s
        self._t = float(t0_s)
        self._x = x
        self._P = 0.5 * (P + P.T)
        # Applied-input log: action times (issue time + delay) and values; the first entry is u0, forever.
        self._u_times: list[float] = [-math.inf]
        self._u_values: list[FloatArray] = [u]
        self._u_known: list[bool] = [True]
        self._nodes: list[_Node] = [_Node(self._t, self._x, self._P, None)]
        #: The autopilot's attitude less the true one (roll, pitch), rad: see set_tilt_bias.
        self._tilt_bias = (0.0, 0.0)
        self._steps: dict[tuple[float, bool], tuple[StepCoefficients, FloatArray]] = {}
        self._H_position = position_jacobian(n)
        self._H_velocity = np.zeros((3, n))
        self._H_velocity[:, VEL] = np.eye(3)
        self._H_disturbance = np.zeros((3, n))
        if n == N_STATE_DISTURBANCE:
            self._H_disturbance[:, DIST] = np.eye(3)
        # Per sensor (attributes rather than a dict keyed by the enum: Enum.__hash__ is Python code).
        self._position = _SensorStats(gate_threshold(settings.gate_sigma, 3))
        self._attitude = _SensorStats(gate_threshold(settings.gate_sigma, 6))
        self._velocity = _SensorStats(gate_threshold(settings.gate_sigma, 3))
        self._disturbance = _SensorStats(math.inf)  # our own prior, never gated
        self.non_finite_inputs = 0
        self.non_finite_measurements = 0
        self.replays = 0
        self.attitude_resets = 0
        self.position_resets = 0
        #: The camera fixes refused in a row (t, z, R), newest last: the evidence for a re-lock.
        self._refused_fixes: deque[tuple[float, FloatArray, FloatArray]] = deque(
            maxlen=max(settings.position_reset_after, 1)
        )
        #: The newest fix the gate accepted (t, z, R): a re-lock line must continue from it.
        self._last_accepted_fix: tuple[float, FloatArray, FloatArray] | None = None
        self._refusals_began_s = math.inf
        #: NIS of the last measurement handed in (NaN if it was refused before gating).
        self.last_nis = math.nan

    # --- read-outs ---------------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Return the time of the current estimate, s."""
        return self._t

    @property
    def x(self) -> FloatArray:
        """Return a copy of the state estimate, shape (n,)."""
        return self._x.copy()

    @property
    def P(self) -> FloatArray:  # noqa: N802 (the textbook symbol)
        """Return a copy of the estimate's covariance, shape (n, n)."""
        return self._P.copy()

    def position_sigma_m(self) -> float:
        """Return sqrt of the largest position variance of the estimate, m (cheap: no copy of P)."""
        P = self._P
        return math.sqrt(max(P[0, 0], P[1, 1], P[2, 2], 0.0))

    @property
    def tilt_bias_rad(self) -> tuple[float, float]:
        """Return the (roll, pitch) bias of the autopilot's attitude the model applies, rad."""
        return self._tilt_bias

    def set_tilt_bias(self, roll_rad: float, pitch_rad: float) -> None:
        """Set how far the autopilot's attitude (the Euler states) stands off the true one, rad.

        From now on eq. 1's thrust acts along the Euler states less this bias (models.transition); a
        replay re-propagates with the bias of the present (it moves over seconds, a replay spans < 0.3 s).
        Non-finite values are refused (counted as non-finite inputs).
        """
        if not math.isfinite(roll_rad + pitch_rad):
            self.non_finite_inputs += 1
            return
        self._tilt_bias = (float(roll_rad), float(pitch_rad))

    def state(self) -> VehicleState:
        """Return the estimate as the controller's VehicleState, disturbance filled from the DIST states.

        With a tilt bias the disturbance also carries the push it makes at the acting thrust: the control
        law, which points the thrust along the autopilot's attitude, then cancels it like any other.
        """
        x = self._x.copy()  # one private copy; the state's vectors are views on it
        w = x[DIST] if self.n == N_STATE_DISTURBANCE else np.zeros(3)
        if self._tilt_bias != (0.0, 0.0):
            w = w + self._tilt_push(x)
        return VehicleState(self._t, x[POS], x[VEL], x[EUL], x[EUL_RATE], w)

    def _tilt_push(self, x: FloatArray) -> FloatArray:
        """Return the acceleration (ENU, m/s^2) the tilt bias adds at the acting thrust: (u1/m) (R(eta - b)
        - R(eta)) e3 of eq. 1."""
        i = bisect.bisect_right(self._u_times, self._t + TIME_EPS_S) - 1
        u1 = float(self._u_values[i][0])
        roll, pitch, yaw = float(x[EUL.start]), float(x[EUL.start + 1]), float(x[EUL.start + 2])
        br, bp = self._tilt_bias
        true_axis, _ = thrust_axis_and_jacobian(roll - br, pitch - bp, yaw)
        axis, _ = thrust_axis_and_jacobian(roll, pitch, yaw)
        scale = u1 / self.settings.model.mass_kg
        return np.array([scale * (a - b) for a, b in zip(true_axis, axis, strict=True)])

    def finite(self) -> bool:
        """Return whether x and P are finite and P's diagonal positive (health().finite, cheaply)."""
        P = self._P
        return bool(np.isfinite(self._x).all() and np.isfinite(P).all() and (np.diag(P) > 0.0).all())

    @property
    def consecutive_position_rejections(self) -> int:
        """Return how many camera fixes in a row the gate has refused."""
        return self._position.consecutive_rejections

    def health(self) -> EstimatorHealth:
        """Return the filter's health record at its current time."""
        pos, att = self._position, self._attitude
        diag = np.diag(self._P)
        finite = bool(np.all(np.isfinite(self._x)) and np.all(np.isfinite(self._P)) and np.all(diag > 0.0))

        def mean(w: deque[float]) -> float:
            return float(sum(w) / len(w)) if w else math.nan

        return EstimatorHealth(
            t_s=self._t,
            covariance_trace=float(np.sum(diag)),
            position_sigma_m=math.sqrt(max(float(np.max(diag[POS])), 0.0)),
            velocity_sigma_m_s=math.sqrt(max(float(np.max(diag[VEL])), 0.0)),
            last_fix_age_s=self._t - pos.last_accepted_t_s,
            last_attitude_age_s=self._t - att.last_accepted_t_s,
            position_nis=pos.last_nis,
            position_nis_mean=mean(pos.window),
            attitude_nis=att.last_nis,
            attitude_nis_mean=mean(att.window),
            position_accepted=pos.accepted,
            position_rejected=pos.rejected,
            position_too_old=pos.too_old,
            consecutive_position_rejections=pos.consecutive_rejections,
            attitude_accepted=att.accepted,
            attitude_rejected=att.rejected,
            attitude_too_old=att.too_old,
            attitude_resets=self.attitude_resets,
            position_resets=self.position_resets,
            velocity_accepted=self._velocity.accepted,
            velocity_rejected=self._velocity.rejected,
            non_finite_inputs=self.non_finite_inputs,
            non_finite_measurements=self.non_finite_measurements,
            replays=self.replays,
            finite=finite,
        )

    # --- inputs and prediction ---------------------------------------------------------------------

    def set_input(self, t_s: float, u: npt.ArrayLike, known: bool = True) -> bool:
        """Record the input U issued at t_s (acting from t_s + delay); return False if refused (non-finite).

        Inputs must be recorded in time order. One that takes effect before the filter's time (issued late)
        rewinds the filter and re-propagates with it. ``known=False`` marks a guess (the autopilot or the
        pilot is flying, not our commands): it is propagated with the settings' ``uncontrolled_noise``.
        """
        uu = np.array(u, dtype=np.float64)  # a copy: the input log keeps it
        if uu.shape != (N_INPUT,) or not math.isfinite(t_s + sum(uu.tolist())):
            self.non_finite_inputs += 1
            return False
        t_act = t_s + self._delay_s
        # Out-of-order issue times are placed at the end anyway: the newest command wins from its time on.
        t_act = max(t_act, self._u_times[-1])
        self._u_times.append(t_act)
        self._u_values.append(uu)
        self._u_known.append(known)
        if t_act < self._t - TIME_EPS_S:
            self._replay_from(t_act, None)
        return True

    def predict(self, t_s: float) -> None:
        """Propagate the estimate to t_s with the inputs acting over the interval (no-op unless later)."""
        if not math.isfinite(t_s) or t_s <= self._t + TIME_EPS_S:
            return
        self._propagate(t_s)
        self._nodes.append(_Node(self._t, self._x, self._P, None))
        self._prune()

    def _step(self, h: float, known: bool) -> tuple[StepCoefficients, FloatArray]:
        """Return the step constants and Q of a step of about ``h`` s (see _STEP_GRID_S), cached."""
        key = (round(h / _STEP_GRID_S), known)
        cached = self._steps.get(key)
        if cached is None:
            if len(self._steps) > 4096:  # real-time steps are irregular: bound the cache anyway
                self._steps.clear()
            noise = self.settings.noise
            if not known and self.settings.uncontrolled_noise is not None:
                noise = self.settings.uncontrolled_noise
            hq = key[0] * _STEP_GRID_S if key[0] > 0 else h
            cached = (
                step_coefficients(self.settings.model, hq, self.n),
                process_noise_covariance(noise, hq, self.n, self.settings.model),
            )
            self._steps[key] = cached
        return cached

    def _propagate(self, t_to: float) -> None:
        """Advance x, P from the filter's time to t_to, switching inputs exactly where they take effect."""
        times = self._u_times
        t = self._t
        x, P = self._x, self._P
        model, max_step = self.settings.model, self.settings.max_step_s
        steps = self._steps
        bias = self._tilt_bias
        while t_to - t > TIME_EPS_S:
            i = bisect.bisect_right(times, t + TIME_EPS_S) - 1  # the input acting from t on
            u = self._u_values[i]
            known = self._u_known[i]
            seg_end = times[i + 1] if i + 1 < len(times) and times[i + 1] < t_to - TIME_EPS_S else t_to
            while seg_end - t > TIME_EPS_S:
                h = seg_end - t
                if h > max_step:
                    # Equal pieces, so the linearisation stays local without leaving a sliver at the end.
                    h = h / math.ceil(h / max_step - 1e-12)
                cached = steps.get((round(h / _STEP_GRID_S), known))
                coefficients, Q = cached if cached is not None else self._step(h, known)
                x, F = transition(x, u, model, coefficients, wrap_yaw=True, tilt_bias_rad=bias)
                P = predict_covariance(P, F, Q)
                t = seg_end if seg_end - (t + h) <= TIME_EPS_S else t + h
        self._t, self._x, self._P = t_to, x, P

    # --- measurements ------------------------------------------------------------------------------

    def update_position(self, t_meas_s: float, p_m: npt.ArrayLike, R_m2: npt.ArrayLike) -> Outcome:
        """Fuse a camera position fix (ENU, m) valid at t_meas_s with covariance R_m2 (3x3, m^2)."""
        # Copies: the history keeps z and R, and the caller may reuse its arrays.
        z = np.array(p_m, dtype=np.float64)
        return self._measure(Sensor.POSITION, self._position, t_meas_s, z, np.array(R_m2, dtype=np.float64))

    def update_velocity(self, t_meas_s: float, v_m_s: npt.ArrayLike, R_m2_s2: npt.ArrayLike) -> Outcome:
        """Fuse a velocity measurement (ENU, m/s) valid at t_meas_s with covariance R (3x3, m^2/s^2).

        The daemon's zero-velocity update: while the autopilot reports the vehicle on the ground and we are
        not lifting it off, its velocity is zero (the camera fixes' noise must not read as motion).
        """
        z = np.array(v_m_s, dtype=np.float64)
        R = np.array(R_m2_s2, dtype=np.float64)
        return self._measure(Sensor.VELOCITY, self._velocity, t_meas_s, z, R)

    def update_disturbance(self, t_s: float, w_m_s2: npt.ArrayLike, R_m2_s4: npt.ArrayLike) -> Outcome:
        """Fuse a prior on the disturbance states (ENU, m/s^2) at t_s, covariance R (3x3), ungated.

        The flight core's coasting rule: when the camera fixes pause, the disturbance is pulled to its mean
        over the last second of fixes instead of flying on the last fix's value, which at a high disturbance
        noise follows every fix's noise (see FlightParams.coast_after_s). Refused without disturbance states.
        """
        if self.n != N_STATE_DISTURBANCE:
            return Outcome.REJECTED_NON_FINITE
        z = np.array(w_m_s2, dtype=np.float64)
        R = np.array(R_m2_s4, dtype=np.float64)
        return self._measure(Sensor.DISTURBANCE, self._disturbance, t_s, z, R)

    @property
    def last_fix_t_s(self) -> float:
        """Return the validity time of the newest camera fix the filter accepted, s (-inf: none yet)."""
        return self._position.last_accepted_t_s

    def update_attitude(
        self, t_meas_s: float, euler_rad: npt.ArrayLike, body_rates_rad_s: npt.ArrayLike, R: npt.ArrayLike
    ) -> Outcome:
        """Fuse the autopilot's (roll, pitch, yaw) and body rates (FLU, rad/s) valid at t_meas_s; R is 6x6."""
        z = np.concatenate((euler_rad, body_rates_rad_s), dtype=np.float64)  # a fresh array
        return self._measure(Sensor.ATTITUDE, self._attitude, t_meas_s, z, np.array(R, dtype=np.float64))

    def _measure(
        self, sensor: Sensor, stats: _SensorStats, t_s: float, z: FloatArray, R: FloatArray
    ) -> Outcome:
        m = N_ATTITUDE_MEASUREMENT if sensor is Sensor.ATTITUDE else N_POSITION_MEASUREMENT
        # One finiteness test for all of it: a NaN or inf anywhere makes the sum non-finite (Python's sum
        # of the few elements is cheaper than numpy's reduction).
        if (
            z.shape != (m,)
            or R.shape != (m, m)
            or not math.isfinite(t_s + sum(z.tolist()) + sum(R.ravel().tolist()))
        ):
            self.non_finite_measurements += 1
            self.last_nis = math.nan
            return Outcome.REJECTED_NON_FINITE
        meas = _Measurement(sensor, float(t_s), z, R)
        limit = self.settings.attitude_reset_after
        if sensor is Sensor.ATTITUDE and 0 < limit <= stats.consecutive_rejections:
            meas.reset = True
            self.attitude_resets += 1
        if sensor is Sensor.POSITION:
            meas.relock = self._relock_line(meas)
        if t_s < self._t - TIME_EPS_S:
            if t_s < self._nodes[0].t_s - TIME_EPS_S:
                stats.too_old += 1
                self.last_nis = math.nan
                return Outcome.REJECTED_TOO_OLD
            accepted, nis = self._replay_from(t_s, meas)
        else:
            if t_s > self._t + TIME_EPS_S:
                # No node of its own: the measurement's node at the same time is the rewind point.
                self._propagate(t_s)
            accepted, nis = self._apply(meas)
            self._nodes.append(_Node(self._t, self._x, self._P, meas, accepted))
            self._prune()
        self.last_nis = stats.last_nis = nis
        stats.window.append(nis)
        if sensor is Sensor.POSITION:
            if accepted:
                if meas.relock is not None and not nis <= stats.gate:
                    self.position_resets += 1  # counted here: a replay that re-applies it is not a new one
                self._refused_fixes.clear()
                if self._last_accepted_fix is None or meas.t_s >= self._last_accepted_fix[0]:
                    self._last_accepted_fix = (meas.t_s, z, R)
            else:
                if not self._refused_fixes:
                    self._refusals_began_s = meas.t_s
                self._refused_fixes.append((meas.t_s, z, R))
        if accepted:
            stats.accepted += 1
            stats.consecutive_rejections = 0
            if t_s > stats.last_accepted_t_s:
                stats.last_accepted_t_s = t_s
            return Outcome.ACCEPTED
        stats.rejected += 1
        stats.consecutive_rejections += 1
        return Outcome.REJECTED_GATE

    def _relock_line(self, meas: _Measurement) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        """Return the constant-velocity line (or, if none fits, the constant-acceleration curve) through the
        refused fixes and ``meas`` at meas.t_s (position, velocity, their 6x6 covariance), or None unless
        enough of them agree with it (the same gate).

        Weighted least squares of p(t) = a + b (t - t_meas) over the last ``position_reset_after`` fixes;
        they agree when the residuals' chi-square passes the gate's tail probability for 3N - 6 dof. The line
        must also continue from the newest fix the gate accepted (its position there within the same gate):
        a prediction that drifted away from the vehicle leaves fixes that diverge from the last good one
        smoothly, while a decoy (a twin marker, a reflection) or a wrong pose jumps away from it.
        """
        n_needed = self.settings.position_reset_after
        refused = self._refused_fixes
        if n_needed < 3 or len(refused) < n_needed - 1:
            return None
        fixes = [*list(refused)[-(n_needed - 1) :], (meas.t_s, meas.z, meas.R)]
        # A line first; if the fixes bend away from any line (the vehicle accelerated, e.g. flying a setpoint
        # PX4 held through a stall), a parabola: p(t) = a + b dt + c dt^2 / 2.
        for terms in (2, 3) if len(fixes) >= 4 else (2,):
            fit = self._relock_fit(fixes, meas.t_s, terms)
            if fit is not None:
                return fit
        return None

    def _relock_fit(
        self, fixes: list[tuple[float, FloatArray, FloatArray]], t_ref: float, terms: int
    ) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        """Return (position, velocity, 6x6 covariance) at t_ref of the weighted least-squares polynomial in
        time with ``terms`` vector coefficients through ``fixes``, or None unless the fixes agree with it and
        it continues from the last accepted fix (see :meth:`_relock_line`)."""
        n_par = 3 * terms
        A = np.zeros((n_par, n_par))
        rhs = np.zeros(n_par)
        blocks = []
        eye = np.eye(3)
        for t, z, R in fixes:
            W = np.linalg.inv(R)
            dt = t - t_ref
            J = np.hstack([eye, dt * eye, 0.5 * dt * dt * eye][:terms])  # (3, 3 terms)
            A += J.T @ W @ J
            rhs += J.T @ W @ z
            blocks.append((J, W, z))
        try:
            cov: FloatArray = np.linalg.inv(A).astype(np.float64)
        except np.linalg.LinAlgError:
            return None
        theta: FloatArray = cov @ rhs
        chi2 = sum(float((z - J @ theta) @ W @ (z - J @ theta)) for J, W, z in blocks)
        if not chi2 <= gate_threshold(self.settings.gate_sigma, 3 * len(fixes) - n_par):
            return None
        pos_floor, vel_floor = self.settings.position_reset_sigma
        if self._last_accepted_fix is not None:
            t_acc, z_acc, R_acc = self._last_accepted_fix
            # Refusals that began right after the last good fix (no camera gap between): the line must
            # come soon. After a gap (a dropout) the vehicle may have gone anywhere the gap allowed.
            if self._refusals_began_s - t_acc < RELOCK_MAX_GAP_S and t_ref - t_acc > RELOCK_MAX_GAP_S:
                return None
            dt_acc = t_acc - t_ref
            J = np.hstack([eye, dt_acc * eye, 0.5 * dt_acc * dt_acc * eye][:terms])
            gap = z_acc - J @ theta
            # The vehicle may have accelerated since (a take-off, a gust): the constant-velocity line may
            # miss the last good fix by half that acceleration times the gap squared.
            bend = 0.5 * RELOCK_ACCELERATION_M_S2 * (t_ref - t_acc) ** 2 if terms == 2 else 0.0
            S = J @ cov @ J.T + R_acc + eye * (pos_floor**2 + bend**2)
            try:
                jump = float(gap @ np.linalg.solve(S, gap))
            except np.linalg.LinAlgError:
                return None
            if not jump <= gate_threshold(self.settings.gate_sigma, 3):
                return None
        cov = cov[:6, :6].copy()
        cov[:3, :3] += np.eye(3) * pos_floor**2
        cov[3:, 3:] += np.eye(3) * vel_floor**2
        return theta[:3], theta[3:6], cov

    def _apply(self, meas: _Measurement) -> tuple[bool, float]:
        """Gate and fuse ``meas`` into x, P (the filter is at meas.t_s); return (accepted, NIS)."""
        x, P = self._x, self._P
        if meas.sensor is Sensor.POSITION:
            H, gate = self._H_position, self._position.gate
            y = meas.z - x[POS]
            K, nis = gain_and_nis_direct(P, POS, meas.R, y)
            if not (nis <= gate) and meas.relock is not None:
                self._relock(meas.relock)
                return True, nis
        elif meas.sensor is Sensor.VELOCITY:
            H, gate = self._H_velocity, self._velocity.gate
            y = meas.z - x[VEL]
            K, nis = gain_and_nis_direct(P, VEL, meas.R, y)
        elif meas.sensor is Sensor.DISTURBANCE:
            H, gate = self._H_disturbance, math.inf
            y = meas.z - x[DIST]
            K, nis = gain_and_nis_direct(P, DIST, meas.R, y)
        else:
            if meas.reset:
                P = self._opened_attitude(P)
            y, H = attitude_innovation(meas.z, x)
            gate = math.inf if meas.reset else self._attitude.gate
            K, nis = gain_and_nis(P, H, meas.R, y)
        if not (nis <= gate):  # also refuses a NaN NIS (singular S)
            return False, nis
        x, P = joseph_update(x, P, y, K, H, meas.R)
        x[YAW_STATE] = wrap(float(x[YAW_STATE]))
        self._x, self._P = x, P
        return True, nis

    def _relock(self, line: tuple[FloatArray, FloatArray, FloatArray]) -> None:
        """Restart position and velocity from ``line`` (position, velocity, 6x6 covariance), uncorrelated
        with the other states; the disturbance's variance is opened to at least the velocity's."""
        p, v, cov = line
        x, P = self._x.copy(), self._P.copy()
        x[POS] = p
        x[VEL] = v
        pv = slice(POS.start, VEL.stop)
        P[pv, :] = 0.0
        P[:, pv] = 0.0
        P[pv, pv] = cov
        if self.n == N_STATE_DISTURBANCE:
            # A model that lost the vehicle may have learnt a wrong push: let the fixes correct it quickly.
            floor = float(np.max(np.diag(cov)[3:]))
            for i in range(DIST.start, DIST.stop):
                P[i, i] = max(P[i, i], floor)
        self._x, self._P = x, 0.5 * (P + P.T)

    def reset_disturbance(self, sigma_m_s2: float) -> None:
        """Restart the disturbance estimate at zero with standard deviation ``sigma_m_s2``, uncorrelated.

        For lift-off: on the ground the legs carry what the thrust does not, which the model reads as a
        disturbance; carried into the air, that bogus push becomes a height error that takes seconds to decay.
        The history is dropped too (a measurement from before the reset is refused as too old): a replay must
        not rewind through it.
        """
        if not self.settings.disturbance_states:
            return
        x, P = self._x.copy(), self._P.copy()
        x[DIST] = 0.0
        P[DIST, :] = 0.0
        P[:, DIST] = 0.0
        for i in range(DIST.start, DIST.stop):
            P[i, i] = sigma_m_s2**2
        self._x, self._P = x, P
        self._nodes = [_Node(self._t, x, P, None)]

    def _opened_attitude(self, P: FloatArray) -> FloatArray:
        """Return P with the attitude states (Euler angles and rates) uncorrelated and wide open."""
        P = P.copy()
        att = slice(EUL.start, EUL_RATE.stop)
        P[att, :] = 0.0
        P[:, att] = 0.0
        angle_sigma, rate_sigma = self.settings.attitude_reset_sigma
        for i in range(EUL.start, EUL.stop):
            P[i, i] = angle_sigma**2
        for i in range(EUL_RATE.start, EUL_RATE.stop):
            P[i, i] = rate_sigma**2
        return P

    # --- history -----------------------------------------------------------------------------------

    def _replay_from(self, t_s: float, meas: _Measurement | None) -> tuple[bool, float]:
        """Rewind to the last node at or before t_s, apply ``meas`` there, re-propagate to the present.

        Returns (accepted, NIS) of ``meas`` (True, nan when there is none).
        """
        self.replays += 1
        nodes = self._nodes
        # The last node at or before t_s (or the oldest): late data is recent, so search from the end.
        j, limit = len(nodes) - 1, t_s + TIME_EPS_S
        while j > 0 and nodes[j].t_s > limit:
            j -= 1
        later = nodes[j + 1 :]
        del nodes[j + 1 :]
        start = nodes[j]
        self._t, self._x, self._P = start.t_s, start.x, start.P
        accepted, nis = True, math.nan
        if meas is not None:
            if meas.t_s > self._t + TIME_EPS_S:
                self._propagate(meas.t_s)  # no node of its own, as on time
            accepted, nis = self._apply(meas)
            nodes.append(_Node(self._t, self._x, self._P, meas, accepted))
        for node in later:  # re-propagated and re-applied in place
            if node.t_s > self._t + TIME_EPS_S:
                self._propagate(node.t_s)
            if node.measurement is not None:
                node.accepted, _ = self._apply(node.measurement)
            node.t_s, node.x, node.P = self._t, self._x, self._P
            nodes.append(node)
        self._prune()
        return accepted, nis

    def _prune(self) -> None:
        """Drop nodes and inputs older than the history window (keeping the one that starts it)."""
        nodes = self._nodes
        horizon = self._t - self.settings.history_s
        if len(nodes) < 2 or nodes[1].t_s > horizon:
            return
        k = 1
        while k + 1 < len(nodes) and nodes[k + 1].t_s <= horizon:
            k += 1
        del nodes[:k]
        times = self._u_times
        if len(times) > 32:  # amortised: trim the input log now and then
            i = (
                bisect.bisect_right(times, nodes[0].t_s + TIME_EPS_S) - 1
            )  # the input acting at the oldest node
            if i > 0:
                del times[:i]
                del self._u_values[:i]
                del self._u_known[:i]
