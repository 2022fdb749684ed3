"""Vehicle identification from one flight: eq. 2's attitude loop per axis, the hover thrust and linear drag.

Pure (numpy/scipy, no files, no clocks): the shell (``companion identify``) reads a flight log into a
:class:`FlightSeries` and prints what :func:`identify` returns.

**Attitude loop** (eq. 2 with a pure delay, per axis): ``T^2 eta'' + 2 d T eta' + eta = eta_ref(t - tau)``.
The commands are held between setpoints (PX4 keeps the last one). On a 1 ms time grid (the rows' own times
jitter with the loop's lateness, so the 100 Hz tick grid is not used) the delayed, held command is a
zero-order-hold input whose switches fall a fraction of a step into an interval; eq. 2 is stepped exactly
across that split (:func:`attitude_filter`) and the whole steps of the delay are a shift, which makes the
simulated angle a smooth function of tau. The fit is output error: the model is simulated from the
commands alone and compared with the measured angle, which stays unbiased in closed loop as long as the
measurement noise is white. Per flown segment the initial angle and rate are free, and one constant offset
per axis takes the autopilot's steady attitude error; those enter linearly and are solved for inside the
residual (variable projection), so ``scipy.optimize.least_squares`` searches only (T, d, tau), started
from the best point of a coarse grid. Parameter standard deviations are ``s^2 (J^T J)^-1`` from the
projected residual's Jacobian, widened by the residual's correlation time (:func:`correlation_time`).

**Hover thrust and drag** (eq. 1 with the thrust map ``u1 = thrust / hover_thrust * m g`` and drag
``-k_d v``): ``a = (g / hover_thrust) * thrust * R e3 - (k_d / m) v + w``, linear in ``g / hover_thrust``
and ``k_d / m``, with a constant horizontal push ``w_x, w_y`` (wind, an attitude-estimate offset) and none
vertically (it could not be told from the hover thrust). The acceleration is the derivative of the measured
velocity; both sides go through the same Gaussian low-pass, so the equation holds between the filtered
signals exactly and the derivative stays quiet on SIH's 1 cm/s velocity quantisation.

Samples: an attitude or velocity column in the log holds the latest value the daemon had at each row, so a
value is a new sample only where it changed (:func:`fresh_samples`), and it arrived some time after the
previous row: it is placed mid-way between the two (:func:`sample_times`). A lockstep log holds the exact
state at the row's time instead.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
from scipy.ndimage import gaussian_filter1d, uniform_filter1d
from scipy.optimize import least_squares
from scipy.signal import lfilter

from companion.dynamics import STANDARD_GRAVITY_M_S2, attitude_transition
from companion.errors import CompanionError
from companion.frames import thrust_axis_from_euler

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

AXES = ("roll", "pitch", "yaw")
#: Executive states in which the vehicle flies our setpoints in OFFBOARD (companion.executive.ENGAGED).
FLOWN_STATES = frozenset({"takeoff", "route"})


class IdentificationError(CompanionError, ValueError):
    """A flight cannot give a vehicle model: the message names what the log lacks."""


@dataclass(frozen=True)
class IdentificationSettings:
    """Bounds, search grid and acceptance thresholds of the fits."""

    #: Bounds of the attitude-loop parameters (T s, d, tau s).
    time_constant_bounds_s: tuple[float, float] = (0.01, 1.0)
    damping_bounds: tuple[float, float] = (0.1, 2.0)
    delay_bounds_s: tuple[float, float] = (0.0, 0.25)
    #: A lone axis is excited when its command's RMS content above ~0.5 Hz (the command minus its own
    #: 1 s moving average) reaches this, rad (1 deg: twice the 0.5 deg attitude noise of DESIGN.md).
    min_excitation_rad: float = math.radians(1.0)
    #: ... and the fit is accepted when T and d are known to this relative standard deviation.
    max_relative_std: float = 0.2
    #: At least this many fresh attitude samples per axis.
    min_samples: int = 300
    #: Flown rows further apart than this split a segment, s (beyond, the command history is unreliable).
    max_gap_s: float = 0.25
    #: Standard deviation of the Gaussian low-pass of the thrust/drag fit, s.
    smoothing_s: float = 0.1
    #: The drag is identified when the horizontal speed's RMS reaches this, m/s.
    min_speed_rms_m_s: float = 0.1
    #: At least this much flown time for the hover-thrust and drag fit, s.
    min_thrust_duration_s: float = 2.0
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2


@dataclass(frozen=True)
class FlightSeries:
    """What identification reads from one flight: the log's rows, N of them, ENU world / FLU body.

    Measured columns hold NaN on rows that carry no new sample (see :func:`fresh_samples`).
    """

    #: (N,) when each row's tick ran (its setpoint was computed, its latest samples read), s.
    t_s: FloatArray
    #: (N,) rows flown in OFFBOARD on our setpoints, airborne (see :func:`flown_rows`).
    flown: BoolArray
    #: (N,) a setpoint was sent at this row.
    sent: BoolArray
    #: (N, 3) commanded roll, pitch, yaw (Z-Y-X), rad.
    cmd_euler_rad: FloatArray
    #: (N,) commanded normalised thrust in [0, 1].
    cmd_thrust_norm: FloatArray
    #: (N, 3) measured roll, pitch, yaw, rad (truth or the autopilot's estimate).
    euler_rad: FloatArray
    #: (N, 3) measured ENU velocity, m/s.
    velocity_m_s: FloatArray
    #: The attitude samples arrived between rows (a daemon log: each row holds the latest one received),
    #: rather than being the state at the row's time (a lockstep log).
    euler_received: bool = True
    #: The same for the velocity (truth in a daemon log: yes; the EKF's estimate at the tick: no).
    velocity_received: bool = False
    #: (N,) when each row's attitude sample was valid, s, where the log says (the autopilot's own timestamp
    #: on the daemon's clock: the row's time minus ``att_age_ms``); NaN or None: placed by the rule above.
    euler_valid_t_s: FloatArray | None = None


@dataclass(frozen=True)
class AxisFit:
    """The attitude loop of one axis (eq. 2 + delay) and how well the flight determined it."""

    axis: str
    identified: bool
    #: Why the axis was not identified (empty when it was).
    reason: str
    time_constant_s: float = math.nan
    damping: float = math.nan
    delay_s: float = math.nan
    #: Constant offset measured - model, rad (the autopilot's steady attitude error).
    offset_rad: float = math.nan
    time_constant_std_s: float = math.nan
    damping_std: float = math.nan
    delay_std_s: float = math.nan
    rms_residual_rad: float = math.nan
    #: Variance accounted for: 1 - var(residual) / var(measured angle).
    vaf: float = math.nan
    n_samples: int = 0
    #: RMS of the command's content above ~0.5 Hz (the command minus its 1 s moving average), rad.
    excitation_rad: float = math.nan
    #: Standard deviation of the commanded angle over the fitted samples, rad.
    command_std_rad: float = math.nan


@dataclass(frozen=True)
class SharedDelayFit:
    """The identified axes refitted together with one delay (the config holds one for all axes)."""

    axes: tuple[str, ...]
    delay_s: float
    delay_std_s: float
    time_constant_s: tuple[float, ...]
    damping: tuple[float, ...]
    time_constant_std_s: tuple[float, ...]
    damping_std: tuple[float, ...]
    rms_residual_rad: tuple[float, ...]
    vaf: tuple[float, ...]


@dataclass(frozen=True)
class ThrustFit:
    """Hover thrust and linear drag from eq. 1, with their quality."""

    hover_thrust: float
    hover_thrust_std: float
    drag_identified: bool
    #: Why the drag was not identified (empty when it was).
    drag_reason: str
    drag_n_per_m_s: float
    drag_std_n_per_m_s: float
    mass_kg: float
    #: Constant horizontal push (ENU x, y), m/s^2.
    push_m_s2: tuple[float, float]
    #: Per ENU axis: RMS residual acceleration (m/s^2) and R^2 of the filtered acceleration.
    rms_residual_m_s2: tuple[float, float, float]
    r_squared: tuple[float, float, float]
    n_samples: int
    #: RMS horizontal speed over the fitted samples, m/s.
    speed_rms_m_s: float


@dataclass(frozen=True)
class Identification:
    """Everything one flight says about the vehicle."""

    axes: tuple[AxisFit, AxisFit, AxisFit]
    shared: SharedDelayFit
    thrust: ThrustFit
    flown_s: float
    n_segments: int
    notes: tuple[str, ...] = field(default=())


# --- the log's rows ----------------------------------------------------------------------------------


def fresh_samples(values: npt.ArrayLike) -> BoolArray:
    """Return, per row of an (N,) or (N, k) column, whether it holds a new sample (finite, and changed)."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    finite = np.all(np.isfinite(v), axis=1)
    changed = np.ones(len(v), dtype=bool)
    if len(v) > 1:
        changed[1:] = np.any(v[1:] != v[:-1], axis=1)
    out: BoolArray = finite & changed
    return out


def flown_rows(
    state: Sequence[str] | npt.NDArray[np.object_],
    stream: npt.ArrayLike,
    height_m: npt.ArrayLike,
    liftoff_height_m: float = 0.1,
) -> BoolArray:
    """Return the rows flown in OFFBOARD on our setpoints and airborne.

    Rows in ``takeoff``/``route`` with a setpoint sent; a take-off counts from where the height first rose
    ``liftoff_height_m`` above its first row (on the ground the legs, not eq. 2, hold the attitude).
    """
    states = np.asarray([str(s) for s in state], dtype=object)
    sent = np.asarray(stream, dtype=np.float64) == 1.0
    z = np.asarray(height_m, dtype=np.float64)
    flown = np.isin(states, list(FLOWN_STATES)) & sent
    takeoff = states == "takeoff"
    i = 0
    n = len(states)
    while i < n:
        if not takeoff[i]:
            i += 1
            continue
        j = i
        while j < n and takeoff[j]:
            j += 1
        z0 = next((z[k] for k in range(i, j) if math.isfinite(z[k])), math.nan)
        lifted = i
        while lifted < j and not (math.isfinite(z[lifted]) and z[lifted] - z0 >= liftoff_height_m):
            lifted += 1
        flown[i:lifted] = False
        i = j
    return np.asarray(flown, dtype=bool)


def sample_times(t_s: npt.ArrayLike, received: bool) -> FloatArray:
    """Return when each row's sample was taken, s: mid-way since the previous row when it was received.

    A received sample is the latest that had arrived by the row; it arrived after the previous row (or it
    would not be new), so its arrival is taken as uniform between the two rows. The daemon's estimator
    stamps an autopilot sample with its arrival too, so a delay measured to that time is the one it sees.
    """
    t = np.asarray(t_s, dtype=np.float64)
    if not received or len(t) < 2:
        return t.copy()
    previous = np.concatenate(([t[0] - (t[1] - t[0])], t[:-1]))
    return np.asarray(0.5 * (t + previous), dtype=np.float64)


def _euler_times(series: FlightSeries) -> FloatArray:
    """Return when each row's attitude sample was valid: the log's stamp where it has one, else the rule."""
    times = sample_times(series.t_s, series.euler_received)
    if series.euler_valid_t_s is not None:
        stamped = np.asarray(series.euler_valid_t_s, dtype=np.float64)
        times = np.where(np.isfinite(stamped), stamped, times)
    return times


@dataclass(frozen=True)
class _Timeline:
    """The flight's time axis: the row period h, and the flown segments as (start, end) times."""

    t0_s: float
    h_s: float
    segments: tuple[tuple[float, float], ...]


def _timeline(series: FlightSeries, settings: IdentificationSettings) -> _Timeline:
    t = np.asarray(series.t_s, dtype=np.float64)
    ok = np.isfinite(t)
    if np.count_nonzero(ok) < 2:
        raise IdentificationError("the log has fewer than two timed rows")
    steps = np.diff(t[ok])
    if not np.any(steps > 0):
        raise IdentificationError("the log's row times do not advance")
    h = float(np.median(steps[steps > 0]))
    flown_t = np.sort(t[series.flown & ok])
    segments: list[tuple[float, float]] = []
    if len(flown_t):
        split = np.nonzero(np.diff(flown_t) > settings.max_gap_s)[0]
        starts = np.concatenate(([0], split + 1))
        ends = np.concatenate((split, [len(flown_t) - 1]))
        segments = [(float(flown_t[a]), float(flown_t[b])) for a, b in zip(starts, ends, strict=True)]
    return _Timeline(float(t[ok][0]), h, tuple(segments))


def _held(switch_t_s: FloatArray, values: FloatArray, t_s: FloatArray) -> FloatArray:
    """Return the value in force at each time t_s: the last one set at or before it (the first before)."""
    i = np.searchsorted(switch_t_s, t_s, side="right") - 1
    return np.asarray(values[np.clip(i, 0, len(values) - 1)], dtype=np.float64)


def _segment_of(timeline: _Timeline, t_s: FloatArray) -> IntArray:
    """Return the segment number of each time (-1 outside every segment)."""
    seg = np.full(len(t_s), -1, dtype=np.int64)
    for s, (a, b) in enumerate(timeline.segments):
        seg[(t_s >= a) & (t_s <= b)] = s
    return seg


# --- the attitude loop -------------------------------------------------------------------------------


def attitude_filter(
    time_constant_s: float, damping: float, delay_s: float, h_s: float
) -> tuple[FloatArray, FloatArray]:
    """Return the digital filter (b, a) from the held command to the angle of eq. 2 delayed by ``delay_s``.

    ``y = lfilter(b, a, u)`` on a grid of step h_s, u held over each step. With ``delay = m h + delta``
    the delayed command switches delta into each step, so ``x[k+1] = Phi(h) x[k] + Gamma_a u[k-m-1] +
    Gamma_b u[k-m]`` with ``Gamma_b = (I - Phi(h - delta)) e1`` and ``Gamma_a = (Phi(h - delta) - Phi(h))
    e1`` (eq. 2 has unit gain); ``y = x_1`` as a transfer function. Exact for the held input.
    """
    T, d, h = time_constant_s, damping, h_s
    m = math.floor(delay_s / h + 1e-12)
    delta = min(max(delay_s - m * h, 0.0), h)
    p11, p12, p21, p22, _, _ = attitude_transition(T, d, h)
    q11, _, q21, _, _, _ = attitude_transition(T, d, h - delta)
    gb1, gb2 = 1.0 - q11, -q21
    ga1, ga2 = q11 - p11, q21 - p21
    b = np.zeros(m + 4)
    b[m + 1] = gb1
    b[m + 2] = ga1 - p22 * gb1 + p12 * gb2
    b[m + 3] = p12 * ga2 - p22 * ga1
    a = np.array([1.0, -(p11 + p22), p11 * p22 - p12 * p21])
    return b, a


def _free_response(time_constant_s: float, damping: float, h_s: float, n: int) -> FloatArray:
    """Return (n, 2): the angle of eq. 2 with no input from unit initial angle, and from unit rate."""
    p11, p12, p21, p22, _, _ = attitude_transition(time_constant_s, damping, h_s)
    a = np.array([1.0, -(p11 + p22), p11 * p22 - p12 * p21])
    impulse = np.zeros(n)
    impulse[0] = 1.0
    # y[k] = C Phi^k x0 obeys the characteristic recursion (Cayley-Hamilton): seed it with y[0], y[1].
    from_angle = lfilter([1.0, p11 - (p11 + p22)], a, impulse)
    from_rate = lfilter([0.0, p12], a, impulse)
    return np.asarray(np.stack([from_angle, from_rate], axis=1), dtype=np.float64)


#: Step of the attitude fit's time grid, s: row and sample times (which jitter with the loop's lateness)
#: fall on it to within half a millisecond.
FINE_STEP_S = 0.001


@dataclass(frozen=True)
class _AxisProblem:
    """One axis prepared for the fit on a fine time grid: the held command and the fresh samples."""

    axis: str
    h_s: float  # the fine grid's step
    u: FloatArray  # (n grid,) the command in force at each grid time, minus u_ref
    u_ref: float
    k: IntArray  # (n,) grid index of each measured sample (its sample time)
    y: FloatArray  # (n,) measured angle, minus u_ref
    segment: IntArray  # (n,) segment number of each sample
    segments: tuple[tuple[int, int], ...]  # (first, last) grid index of each segment


def _axis_problem(series: FlightSeries, timeline: _Timeline, axis: int) -> _AxisProblem:
    t = np.asarray(series.t_s, dtype=np.float64)
    cmd = np.asarray(series.cmd_euler_rad[:, axis], dtype=np.float64)
    meas = np.asarray(series.euler_rad[:, axis], dtype=np.float64)
    sent = series.sent & np.isfinite(cmd) & np.isfinite(t)
    if axis == 2:
        # Yaw: unwrap both, then put the command on the measurement's turn (eq. 2 turns the short way).
        cmd = cmd.copy()
        meas = meas.copy()
        cmd[sent] = np.unwrap(cmd[sent])
        have = np.isfinite(meas)
        meas[have] = np.unwrap(meas[have])
    h = min(FINE_STEP_S, timeline.h_s)
    # The grid starts early enough for the commands that mature inside the first segment.
    t_lo = max(timeline.t0_s, timeline.segments[0][0] - 0.5) if timeline.segments else timeline.t0_s
    t_hi = timeline.segments[-1][1] if timeline.segments else t_lo
    n_grid = round((t_hi - t_lo) / h) + 1
    switch_t, switch_u = t[sent], cmd[sent]
    grid_t: FloatArray = t_lo + h * np.arange(n_grid, dtype=np.float64)
    u = _held(switch_t, switch_u, grid_t) if len(switch_t) else np.full(n_grid, np.nan)
    rows = np.nonzero(np.isfinite(meas) & series.flown & np.isfinite(t))[0]
    segment = _segment_of(timeline, t[rows])
    keep = segment >= 0
    rows, segment = rows[keep], segment[keep]
    taken = _euler_times(series)[rows]
    k = np.round((taken - t_lo) / h).astype(np.int64)
    segments = tuple((round((a - t_lo) / h), round((b - t_lo) / h)) for a, b in timeline.segments)
    # A sample taken before its segment's first grid time (mid-way since the row before) starts it there.
    starts = np.array([a for a, _ in segments], dtype=np.int64)
    k = np.clip(k, starts[segment] if len(segment) else 0, n_grid - 1)
    y = meas[rows]
    if axis == 2 and len(y) and np.all(np.isfinite(u)):
        turns = np.round((np.median(u[k]) - np.median(y)) / (2.0 * math.pi))
        u = u - 2.0 * math.pi * turns
    u_ref = float(np.median(y)) if len(y) else 0.0
    return _AxisProblem(
        axis=AXES[axis],
        h_s=h,
        u=u - u_ref,
        u_ref=u_ref,
        k=k,
        y=y - u_ref,
        segment=segment,
        segments=segments,
    )


def _basis(problem: _AxisProblem, T: float, d: float) -> FloatArray:
    """Return the linear part's columns: free response per segment (angle, rate), then the offset."""
    n_seg = len(problem.segments)
    A = np.zeros((len(problem.k), 2 * n_seg + 1))
    for s, (a, b) in enumerate(problem.segments):
        rows = problem.segment == s
        free = _free_response(T, d, problem.h_s, b - a + 1)
        A[rows, 2 * s : 2 * s + 2] = free[problem.k[rows] - a]
    A[:, -1] = 1.0
    return A


def _linear_part(problem: _AxisProblem, T: float, d: float) -> tuple[FloatArray, FloatArray]:
    """Return (A, Q): the linear part's columns and an orthonormal basis of their span (reduced QR)."""
    A = _basis(problem, T, d)
    Q, _ = np.linalg.qr(A)
    return A, np.asarray(Q, dtype=np.float64)


def _forced(problem: _AxisProblem, T: float, d: float, tau: float) -> FloatArray:
    """Return the model angle at the samples from the commands alone (from rest before the grid)."""
    # The whole steps of the delay are a shift; only its fraction goes into the filter (a short one).
    m = math.floor(tau / problem.h_s + 1e-9)
    b, a = attitude_filter(T, d, max(tau - m * problem.h_s, 0.0), problem.h_s)
    y = lfilter(b, a, problem.u)
    return np.asarray(y[np.maximum(problem.k - m, 0)], dtype=np.float64)


def _axis_residual(problem: _AxisProblem, theta: Sequence[float]) -> tuple[FloatArray, FloatArray]:
    """Return (residual, linear coefficients) of measured - model for theta = (T, d, delay) (varpro)."""
    T, d, tau = float(theta[0]), float(theta[1]), float(theta[2])
    A, Q = _linear_part(problem, T, d)
    target = problem.y - _forced(problem, T, d, tau)
    residual = target - Q @ (Q.T @ target)
    coef, *_ = np.linalg.lstsq(A, target - residual, rcond=None)
    return np.asarray(residual, dtype=np.float64), np.asarray(coef, dtype=np.float64)


def _projected_residual(problem: _AxisProblem, theta: Sequence[float]) -> FloatArray:
    """Return measured - model for theta with the linear part projected out (the search's residual)."""
    T, d, tau = float(theta[0]), float(theta[1]), float(theta[2])
    _, Q = _linear_part(problem, T, d)
    target = problem.y - _forced(problem, T, d, tau)
    return np.asarray(target - Q @ (Q.T @ target), dtype=np.float64)


def _excitation(problem: _AxisProblem) -> tuple[float, float]:
    """Return (RMS of the command above ~0.5 Hz, std of the command) over the fitted samples, rad."""
    if len(problem.k) == 0:
        return 0.0, 0.0
    window = max(3, round(1.0 / problem.h_s))
    fast = problem.u - uniform_filter1d(problem.u, window, mode="nearest")
    return float(np.sqrt(np.mean(fast[problem.k] ** 2))), float(np.std(problem.u[problem.k]))


def correlation_time(residual: npt.ArrayLike, max_lag: int = 500) -> float:
    """Return the residual's integrated autocorrelation time in samples (1 for white noise).

    ``1 + 2 sum rho_k`` summed up to the first lag where the autocorrelation ``rho_k`` is no longer positive:
    n correlated residuals carry the information of n / that many independent ones.
    """
    r = np.asarray(residual, dtype=np.float64)
    r = r - r.mean()
    energy = float(r @ r)
    if len(r) < 3 or energy <= 0.0:
        return 1.0
    total = 1.0
    for k in range(1, min(max_lag, len(r) - 1)):
        rho = float(r[:-k] @ r[k:]) / energy
        if rho <= 0.0:
            break
        total += 2.0 * rho
    return total


def _covariance(jac: FloatArray, residual: FloatArray, n_linear: int) -> FloatArray:
    """Return the parameters' covariance: ``s^2 (J^T J)^-1``, widened by the residual's correlation time.

    The formal value assumes white residuals; timing errors (host stalls), model errors and the low-pass of
    the thrust fit make them correlated, and then the formal value is several times too optimistic.
    """
    n, p = jac.shape
    dof = max(n - p - n_linear, 1)
    s2 = float(residual @ residual) / dof * correlation_time(residual)
    try:
        cov: FloatArray = s2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.inf)
    return cov


def _coarse_start(problem: _AxisProblem, settings: IdentificationSettings) -> tuple[float, float, float]:
    """Return the best (T, d, delay) of a coarse grid: least squares then starts in the right valley."""
    lo_T, hi_T = settings.time_constant_bounds_s
    lo_d, hi_d = settings.damping_bounds
    lo_tau, hi_tau = settings.delay_bounds_s
    Ts = np.geomspace(max(lo_T, 0.03), min(hi_T, 0.4), 7)
    ds = np.clip([0.3, 0.6, 0.9], lo_d, hi_d)
    taus = np.arange(lo_tau, hi_tau + 1e-9, 0.01)
    best = (math.inf, (float(Ts[2]), 0.6, float(taus[0])))
    for T in Ts:
        for d in ds:
            _, Q = _linear_part(problem, float(T), float(d))
            # The grid's delays are whole steps of the fine grid: one filter run, shifted.
            y = lfilter(*attitude_filter(float(T), float(d), 0.0, problem.h_s), problem.u)
            for tau in taus:
                m = round(float(tau) / problem.h_s)
                target = problem.y - y[np.maximum(problem.k - m, 0)]
                r = target - Q @ (Q.T @ target)
                cost = float(r @ r)
                if cost < best[0]:
                    best = (cost, (float(T), float(d), float(tau)))
    return best[1]


def _bounds(settings: IdentificationSettings) -> tuple[list[float], list[float]]:
    (a, b), (c, d), (e, f) = settings.time_constant_bounds_s, settings.damping_bounds, settings.delay_bounds_s
    return [a, c, e], [b, d, f]


def fit_attitude_axis(
    series: FlightSeries, axis: int, settings: IdentificationSettings | None = None
) -> AxisFit:
    """Return eq. 2's T, d and pure delay of one axis (0 roll, 1 pitch, 2 yaw) fitted to the flight."""
    settings = settings or IdentificationSettings()
    timeline = _timeline(series, settings)
    if not timeline.segments:
        return AxisFit(AXES[axis], False, "no flown OFFBOARD segment")
    return _fit_axis(_axis_problem(series, timeline, axis), settings)


def _fit_axis(problem: _AxisProblem, settings: IdentificationSettings) -> AxisFit:
    name = problem.axis
    n = len(problem.k)
    if n < settings.min_samples or not np.all(np.isfinite(problem.u)):
        return AxisFit(
            name, False, f"{n} measured samples in flight (needs {settings.min_samples})", n_samples=n
        )
    excitation, command_std = _excitation(problem)
    unfitted = AxisFit(name, False, "", n_samples=n, excitation_rad=excitation, command_std_rad=command_std)
    if excitation < settings.min_excitation_rad:
        reason = (
            f"not excited: the commanded {name} moved {math.degrees(excitation):.2f} deg RMS above 0.5 Hz "
            f"(needs {math.degrees(settings.min_excitation_rad):.2f} deg: fly turns or attitude steps)"
        )
        return replace(unfitted, reason=reason)
    start = _coarse_start(problem, settings)
    lo, hi = _bounds(settings)
    result = least_squares(
        lambda th: _projected_residual(problem, th),
        start,
        bounds=(lo, hi),
        x_scale=[0.05, 0.3, 0.02],
        method="trf",
    )
    residual, coef = _axis_residual(problem, result.x)
    cov = _covariance(np.asarray(result.jac), residual, len(coef))
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    T, d, tau = (float(v) for v in result.x)
    reason = _check_fit(T, d, tau, float(std[0]), float(std[1]), settings)
    return replace(
        unfitted,
        identified=not reason,
        reason=reason,
        time_constant_s=T,
        damping=d,
        delay_s=tau,
        offset_rad=float(coef[-1]),
        time_constant_std_s=float(std[0]),
        damping_std=float(std[1]),
        delay_std_s=float(std[2]),
        rms_residual_rad=float(np.sqrt(np.mean(residual**2))),
        vaf=1.0 - float(np.var(residual)) / max(float(np.var(problem.y)), 1e-300),
    )


def _check_fit(
    T: float, d: float, tau: float, T_std: float, d_std: float, settings: IdentificationSettings
) -> str:
    """Return why a fit is not accepted (empty when it is)."""
    lo, hi = _bounds(settings)
    for value, low, high, what in zip((T, d, tau), lo, hi, ("T", "d", "delay"), strict=True):
        # No delay at all is a vehicle, not a failed fit.
        at_low = value <= low * (1 + 1e-6) + 1e-9 and not (what == "delay" and low == 0.0)
        if at_low or value >= high * (1 - 1e-6):
            return f"{what} = {value:.4g} ran into its bound [{low}, {high}] (the model does not fit)"
    rel = max(T_std / T, d_std / d)
    if not math.isfinite(rel) or rel > settings.max_relative_std:
        return (
            f"poorly determined (T {T:.4f} +- {T_std:.4f} s, d {d:.3f} +- {d_std:.3f}; needs "
            f"{settings.max_relative_std:.0%}): fly turns or attitude steps"
        )
    return ""


def _fit_shared_delay(
    problems: Sequence[_AxisProblem], starts: Sequence[AxisFit], settings: IdentificationSettings
) -> SharedDelayFit:
    """Return the axes refitted together: T and d per axis, one delay for all (the config has one)."""
    lo1, hi1 = _bounds(settings)
    stds = [f.delay_std_s for f in starts]
    usable = all(math.isfinite(v) and v > 0.0 for v in stds)
    weights = [1.0 / v**2 for v in stds] if usable else [1.0] * len(starts)
    tau0 = float(np.average([f.delay_s for f in starts], weights=weights))
    x0 = [v for f in starts for v in (f.time_constant_s, f.damping)] + [tau0]
    lo = [v for _ in starts for v in lo1[:2]] + [lo1[2]]
    hi = [v for _ in starts for v in hi1[:2]] + [hi1[2]]

    def residual(x: FloatArray) -> FloatArray:
        parts = [_projected_residual(p, (x[2 * i], x[2 * i + 1], x[-1])) for i, p in enumerate(problems)]
        return np.concatenate(parts)

    result = least_squares(residual, np.clip(x0, lo, hi), bounds=(lo, hi), method="trf")
    x = result.x
    per_axis = [_axis_residual(p, (x[2 * i], x[2 * i + 1], x[-1])) for i, p in enumerate(problems)]
    r_all = np.concatenate([r for r, _ in per_axis])
    cov = _covariance(np.asarray(result.jac), r_all, sum(len(c) for _, c in per_axis))
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    n = len(problems)
    return SharedDelayFit(
        axes=tuple(p.axis for p in problems),
        delay_s=float(x[-1]),
        delay_std_s=float(std[-1]),
        time_constant_s=tuple(float(x[2 * i]) for i in range(n)),
        damping=tuple(float(x[2 * i + 1]) for i in range(n)),
        time_constant_std_s=tuple(float(std[2 * i]) for i in range(n)),
        damping_std=tuple(float(std[2 * i + 1]) for i in range(n)),
        rms_residual_rad=tuple(float(np.sqrt(np.mean(r**2))) for r, _ in per_axis),
        vaf=tuple(
            1.0 - float(np.var(r)) / max(float(np.var(p.y)), 1e-300)
            for (r, _), p in zip(per_axis, problems, strict=True)
        ),
    )


# --- hover thrust and drag ---------------------------------------------------------------------------


def _interpolated(times_s: FloatArray, values: FloatArray, t_s: FloatArray) -> FloatArray:
    """Return (len(t_s), k) values linearly interpolated between samples (NaN outside them)."""
    out = np.full((len(t_s), values.shape[1]), np.nan)
    ok = np.isfinite(times_s) & np.all(np.isfinite(values), axis=1)
    if np.count_nonzero(ok) < 2:
        return out
    order = np.argsort(times_s[ok], kind="stable")
    ts, vs = times_s[ok][order], values[ok][order]
    for j in range(values.shape[1]):
        out[:, j] = np.interp(t_s, ts, vs[:, j], left=np.nan, right=np.nan)
    return out


def fit_thrust(
    series: FlightSeries,
    mass_kg: float,
    delay_s: float,
    settings: IdentificationSettings | None = None,
) -> ThrustFit:
    """Return the hover thrust and linear drag (eq. 1) fitted to the flight, thrust delayed by ``delay_s``.

    ``a = beta * thrust(t - delay) * R e3 - kappa v + (w_x, w_y, 0)`` with ``beta = g / hover_thrust``,
    ``kappa = k_d / m``; a from the measured velocity, everything through one Gaussian low-pass.
    """
    settings = settings or IdentificationSettings()
    g = settings.gravity_m_s2
    timeline = _timeline(series, settings)
    if not timeline.segments:
        raise IdentificationError("no flown OFFBOARD segment: the vehicle never flew our setpoints airborne")
    h = timeline.h_s
    sigma = settings.smoothing_s / h
    trim = math.ceil(3.0 * sigma)
    t = np.asarray(series.t_s, dtype=np.float64)
    v_rows = fresh_samples(series.velocity_m_s)
    v_times = sample_times(t, series.velocity_received)[v_rows]
    v_values = np.asarray(series.velocity_m_s, dtype=np.float64)[v_rows]
    euler = np.asarray(series.euler_rad, dtype=np.float64)
    e_rows = np.all(np.isfinite(euler), axis=1) & np.isfinite(t)
    e_times = _euler_times(series)[e_rows]
    e_values = euler[e_rows].copy()
    e_values[:, 2] = np.unwrap(e_values[:, 2])
    sent = series.sent & np.isfinite(series.cmd_thrust_norm) & np.isfinite(t)
    thrust_t, thrust_v = t[sent], np.asarray(series.cmd_thrust_norm, dtype=np.float64)[sent]
    if len(thrust_t) == 0:
        raise IdentificationError("no thrust was commanded (cmd_thrust_norm is NaN on every sent row)")
    rows_A: list[FloatArray] = []
    rows_y: list[FloatArray] = []
    speed: list[FloatArray] = []
    for a, b in timeline.segments:
        t_grid: FloatArray = a + h * np.arange(int((b - a) / h) + 1, dtype=np.float64)
        if len(t_grid) <= 2 * trim + 2:
            continue
        v = _interpolated(v_times, v_values, t_grid)
        e = _interpolated(e_times, e_values, t_grid)
        # The thrust acts with the attitude loop's delay (PX4 applies the whole setpoint at once).
        f = _held(thrust_t, thrust_v, t_grid - delay_s)
        ok = np.all(np.isfinite(v), axis=1) & np.all(np.isfinite(e), axis=1) & np.isfinite(f)
        if not np.all(ok):
            # A gap in the samples: use the longest finite stretch.
            if not np.any(ok):
                continue
            edges = np.diff(np.concatenate(([0], ok.astype(np.int8), [0])))
            starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
            longest = int(np.argmax(ends - starts))
            s0, s1 = int(starts[longest]), int(ends[longest])
            v, e, f = v[s0:s1], e[s0:s1], f[s0:s1]
            if len(f) <= 2 * trim + 2:
                continue
        force = f[:, None] * thrust_axis_from_euler(e)  # normalised thrust along the thrust axis
        acc = gaussian_filter1d(v, sigma, axis=0, order=1, mode="nearest") / h
        v_s = gaussian_filter1d(v, sigma, axis=0, mode="nearest")
        force_s = gaussian_filter1d(force, sigma, axis=0, mode="nearest")
        inner = slice(trim, len(f) - trim)
        acc, v_s, force_s = acc[inner], v_s[inner], force_s[inner]
        m_ = len(acc)
        for j in range(3):
            A = np.zeros((m_, 4))
            A[:, 0] = force_s[:, j]
            A[:, 1] = -v_s[:, j]
            if j < 2:
                A[:, 2 + j] = 1.0
            rows_A.append(A)
            rows_y.append(acc[:, j] + (g if j == 2 else 0.0))
        speed.append(np.hypot(v_s[:, 0], v_s[:, 1]))
    n = sum(len(y) for y in rows_y) // 3
    if n * h < settings.min_thrust_duration_s:
        raise IdentificationError(
            f"only {n * h:.1f} s of flown samples with velocity, attitude and thrust (needs "
            f"{settings.min_thrust_duration_s:.1f} s) for the hover thrust"
        )
    A_all = np.concatenate(rows_A)
    y_all = np.concatenate(rows_y)
    speed_rms = float(np.sqrt(np.mean(np.concatenate(speed) ** 2)))
    drag_reason = ""
    if speed_rms < settings.min_speed_rms_m_s:
        drag_reason = (
            f"not excited: horizontal speed {speed_rms:.3f} m/s RMS (needs {settings.min_speed_rms_m_s} m/s: "
            "fly a route)"
        )
        A_all = A_all[:, [0, 2, 3]]
    coef, *_ = np.linalg.lstsq(A_all, y_all, rcond=None)
    residual = y_all - A_all @ coef
    cov = _covariance(A_all, residual, 0)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    beta, beta_std = float(coef[0]), float(std[0])
    if drag_reason:
        kappa = kappa_std = math.nan
        push = (float(coef[1]), float(coef[2]))
    else:
        kappa, kappa_std = float(coef[1]), float(std[1])
        push = (float(coef[2]), float(coef[3]))
    if not beta > 0.0:
        raise IdentificationError(f"the vertical fit failed (g / hover thrust = {beta:.3g}): check the log")
    r_by_axis = np.split(residual, np.cumsum([len(y) for y in rows_y])[:-1])
    y_by_axis = rows_y
    rms = [0.0, 0.0, 0.0]
    r2 = [0.0, 0.0, 0.0]
    for j in range(3):
        r_j = np.concatenate(r_by_axis[j::3])
        y_j = np.concatenate(y_by_axis[j::3])
        rms[j] = float(np.sqrt(np.mean(r_j**2)))
        r2[j] = 1.0 - float(np.sum(r_j**2)) / max(float(np.sum((y_j - y_j.mean()) ** 2)), 1e-300)
    hover = g / beta
    return ThrustFit(
        hover_thrust=hover,
        hover_thrust_std=hover * beta_std / beta,
        drag_identified=not drag_reason,
        drag_reason=drag_reason,
        drag_n_per_m_s=kappa * mass_kg,
        drag_std_n_per_m_s=kappa_std * mass_kg,
        mass_kg=mass_kg,
        push_m_s2=push,
        rms_residual_m_s2=(rms[0], rms[1], rms[2]),
        r_squared=(r2[0], r2[1], r2[2]),
        n_samples=n,
        speed_rms_m_s=speed_rms,
    )


# --- all of it ---------------------------------------------------------------------------------------


def identify(
    series: FlightSeries, mass_kg: float, settings: IdentificationSettings | None = None
) -> Identification:
    """Return the attitude loop per axis, the shared delay, the hover thrust and the drag of one flight.

    Raises :class:`IdentificationError` naming what is missing when the flight has no flown OFFBOARD
    segment, or roll or pitch was not excited enough to be identified.
    """
    settings = settings or IdentificationSettings()
    timeline = _timeline(series, settings)
    if not timeline.segments:
        raise IdentificationError(
            "no flown OFFBOARD segment: no row in takeoff/route with a setpoint sent and the vehicle airborne"
        )
    problems = [_axis_problem(series, timeline, i) for i in range(3)]
    fits = [_fit_axis(p, settings) for p in problems]
    missing = [f for f in fits[:2] if not f.identified]
    if missing:
        raise IdentificationError("; ".join(f"{f.axis} not identified: {f.reason}" for f in missing))
    chosen = [i for i, f in enumerate(fits) if f.identified]
    shared = _fit_shared_delay([problems[i] for i in chosen], [fits[i] for i in chosen], settings)
    thrust = fit_thrust(series, mass_kg, shared.delay_s, settings)
    flown_s = sum(b - a + timeline.h_s for a, b in timeline.segments)
    notes: list[str] = []
    if not fits[2].identified:
        notes.append(f"yaw not identified: {fits[2].reason}")
    if not thrust.drag_identified:
        notes.append(f"drag not identified: {thrust.drag_reason}")
    return Identification(
        axes=(fits[0], fits[1], fits[2]),
        shared=shared,
        thrust=thrust,
        flown_s=flown_s,
        n_segments=len(timeline.segments),
        notes=tuple(notes),
    )
