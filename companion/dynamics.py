"""The plant of the paper: translational dynamics (eq. 1) and the autopilot's attitude loop (eq. 2).

Pure functions of ``(t, x, u, params)``; nothing here keeps time or state. Two equivalent writings:

* :func:`plant_derivative` in the core's ENU world / FLU body frame (z up, the paper's frame);
* :func:`plant_derivative_ned` in PX4's NED world / FRD body frame, used by the simulated vehicle, so that
  the conversion in :mod:`companion.frames` is exercised end to end.

State layout: :mod:`companion.state` (``[p, v, euler, euler rates]``). Input: ``u = [u1_N, roll_ref_rad,
pitch_ref_rad, yaw_ref_rad]``, the *applied* input (a pure delay of the attitude loop is handled by the
caller with :class:`CommandDelay`).
"""

from __future__ import annotations

import cmath
import functools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from companion.state import EUL, EUL_RATE, N_STATE, POS, VEL

FloatArray = npt.NDArray[np.float64]

STANDARD_GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class AttitudeResponse:
    """The autopilot's closed attitude loop, eq. 2: ``T^2 eta'' + 2 d T eta' + eta = eta_ref(t - delay)``.

    Tuples are (roll, pitch, yaw). Paper values: T = 0.17 s, d = 0.35; PX4 v1.16 SIH measured:
    T = 0.085 s, d = 0.6, delay 0.05 s.
    """

    time_constant_s: tuple[float, float, float] = (0.17, 0.17, 0.17)
    damping: tuple[float, float, float] = (0.35, 0.35, 0.35)
    delay_s: float = 0.0


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the multirotor (eq. 1 with optional linear drag)."""

    mass_kg: float = 0.4
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2
    #: Linear drag k_d in N/(m/s): force -k_d v (PX4 SIH quad: 1.0).
    drag_n_per_m_s: float = 0.0
    attitude: AttitudeResponse = field(default_factory=AttitudeResponse)


WindField = Callable[[float], FloatArray]
"""External acceleration in m/s^2 as a function of time in s (ENU for the ENU plant)."""


def no_wind(t_s: float) -> FloatArray:
    """Return zero external acceleration."""
    return np.zeros(3)


@dataclass(frozen=True)
class ConstantWind:
    """A constant external acceleration (m/s^2), e.g. the `wind` scenario's 0.5 m/s^2 push."""

    acceleration_m_s2: tuple[float, float, float]

    def __call__(self, t_s: float) -> FloatArray:
        """Return the external acceleration in m/s^2 at time t_s."""
        return np.asarray(self.acceleration_m_s2, dtype=np.float64)


@dataclass(frozen=True)
class GustyWind:
    """A mean external acceleration plus gusts: a sum of sinusoids with seeded phases (deterministic in t).

    ``amplitude_m_s2`` is the standard deviation of the gust per axis; frequencies span
    ``[0.05, 2] Hz`` so the gusts look like low-passed turbulence.
    """

    mean_m_s2: tuple[float, float, float]
    amplitude_m_s2: float
    seed: int = 0
    n_components: int = 12
    _freq_hz: FloatArray = field(init=False, repr=False)
    _phase_rad: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        object.__setattr__(self, "_freq_hz", np.geomspace(0.05, 2.0, self.n_components))
        object.__setattr__(self, "_phase_rad", rng.uniform(0.0, 2.0 * np.pi, (3, self.n_components)))

    def __call__(self, t_s: float) -> FloatArray:
        """Return the external acceleration in m/s^2 at time t_s."""
        # Each sinusoid has variance a^2/2, so scale for a total standard deviation of amplitude_m_s2.
        scale = self.amplitude_m_s2 * math.sqrt(2.0 / self.n_components)
        gust = scale * np.sin(2.0 * np.pi * self._freq_hz * t_s + self._phase_rad).sum(axis=1)
        out: FloatArray = np.asarray(self.mean_m_s2, dtype=np.float64) + gust
        return out


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _attitude_second_derivative(x: FloatArray, u: FloatArray, att: AttitudeResponse, out: FloatArray) -> None:
    # eq. 2 solved for eta''; the yaw error is wrapped so that a reference across +-pi turns the short way.
    for i in range(3):
        T = att.time_constant_s[i]
        d = att.damping[i]
        eta, rate = x[6 + i], x[9 + i]
        err = u[1 + i] - eta
        if i == 2:
            err = _wrap(err)
        out[9 + i] = (err - 2.0 * d * T * rate) / (T * T)


def plant_derivative(
    t_s: float, x: FloatArray, u: FloatArray, params: PlantParams, wind: WindField = no_wind
) -> FloatArray:
    """Return dX/dt of eq. 1 + eq. 2 in ENU/FLU: [v, a (m/s^2), euler rates, euler accelerations].

    ``a = (u1/m) R e3 - g e_z - (k_d/m) v + w(t)`` where ``R e3`` is eq. 1's thrust axis.
    """
    roll, pitch, yaw = x[6], x[7], x[8]
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    f = u[0] / params.mass_kg
    kd = params.drag_n_per_m_s / params.mass_kg
    w = wind(t_s)
    out = np.empty(N_STATE)
    out[0:3] = x[3:6]
    out[3] = (sy * sr + cy * cr * sp) * f - kd * x[3] + w[0]
    out[4] = (-cy * sr + sy * cr * sp) * f - kd * x[4] + w[1]
    out[5] = cr * cp * f - params.gravity_m_s2 - kd * x[5] + w[2]
    out[6:9] = x[9:12]
    _attitude_second_derivative(x, u, params.attitude, out)
    return out


def plant_derivative_ned(
    t_s: float, x_ned: FloatArray, u_ned: FloatArray, params: PlantParams, wind_ned: WindField = no_wind
) -> FloatArray:
    """Return dX/dt of the same plant written in NED world / FRD body, as PX4 sees it.

    ``x_ned = [p_ned, v_ned, (roll, pitch, yaw) of FRD in NED, their rates]``; ``u_ned = [u1_N, roll_ref,
    pitch_ref, yaw_ref]`` in FRD/NED angles. Thrust acts along -z_FRD: ``a = -(u1/m) R_NED_FRD e3 + g e_z``.
    """
    roll, pitch, yaw = x_ned[6], x_ned[7], x_ned[8]
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    f = u_ned[0] / params.mass_kg
    kd = params.drag_n_per_m_s / params.mass_kg
    w = wind_ned(t_s)
    out = np.empty(N_STATE)
    out[0:3] = x_ned[3:6]
    out[3] = -(cy * sp * cr + sy * sr) * f - kd * x_ned[3] + w[0]
    out[4] = -(sy * sp * cr - cy * sr) * f - kd * x_ned[4] + w[1]
    out[5] = -(cp * cr) * f + params.gravity_m_s2 - kd * x_ned[5] + w[2]
    out[6:9] = x_ned[9:12]
    _attitude_second_derivative(x_ned, u_ned, params.attitude, out)
    return out


@functools.lru_cache(maxsize=256)
def attitude_transition(T_s: float, d: float, h_s: float) -> tuple[float, float, float, float, float, float]:
    """Return the exact zero-order-hold step of eq. 2 over h_s: (phi11, phi12, phi21, phi22, gamma1, gamma2).

    ``[eta, eta'](t + h) = Phi [eta, eta'](t) + Gamma eta_ref`` for
    ``T^2 eta'' + 2 d T eta' + eta = eta_ref``.
    """
    sigma = -d / T_s
    omega = cmath.sqrt(complex((1.0 - d * d) / (T_s * T_s)))  # imaginary part of the poles; real if d > 1
    e_sh = math.exp(sigma * h_s)
    if abs(omega) < 1e-9:  # critically damped: the limit sin(w h)/w -> h
        c, s_over_w = 1.0, h_s
    else:
        c = cmath.cos(omega * h_s).real
        s_over_w = (cmath.sin(omega * h_s) / omega).real
    a21, a22 = -1.0 / (T_s * T_s), -2.0 * d / T_s
    # expm(A h) = e^(sigma h) [cos(w h) I + sin(w h)/w (A - sigma I)], A = [[0, 1], [a21, a22]]
    p11 = e_sh * (c - sigma * s_over_w)
    p12 = e_sh * s_over_w
    p21 = e_sh * s_over_w * a21
    p22 = e_sh * (c + (a22 - sigma) * s_over_w)
    # Gamma = (I - Phi) [1, 0]: the unit-gain steady state is eta = eta_ref, eta' = 0.
    return p11, p12, p21, p22, 1.0 - p11, -p21


def plant_step(
    t_s: float, x: FloatArray, u: FloatArray, dt_s: float, params: PlantParams, wind: WindField = no_wind
) -> FloatArray:
    """Return X(t + dt) of eq. 1-2 (ENU) with the input held: eq. 2 stepped exactly, eq. 1 by RK4.

    The attitude loop is linear, so its zero-order-hold solution is exact at any step; the translation is
    classical RK4 in time with the attitude (hence the thrust direction) taken from that exact solution at
    the stage times. Cheaper and more accurate than RK4 on all twelve states.
    """
    att = params.attitude
    m, g = params.mass_kg, params.gravity_m_s2
    kd = params.drag_n_per_m_s / m
    h = dt_s
    # Python floats throughout: numpy scalars would make every operation below a numpy call (same values).
    xs = x.tolist()
    u0, u1, u2, u3 = u.tolist() if isinstance(u, np.ndarray) else (float(v) for v in u)
    y0 = xs[8]
    refs = (u1, u2, y0 + _wrap(u3 - y0))  # yaw the short way
    Ts, ds = att.time_constant_s, att.damping
    half = [0.0, 0.0, 0.0]
    end = [0.0, 0.0, 0.0]
    end_rate = [0.0, 0.0, 0.0]
    for i in range(3):
        a0, b0, r = xs[6 + i], xs[9 + i], refs[i]
        p11, p12, _, _, g1, _ = attitude_transition(Ts[i], ds[i], 0.5 * h)
        half[i] = p11 * a0 + p12 * b0 + g1 * r
        q11, q12, q21, q22, k1, k2 = attitude_transition(Ts[i], ds[i], h)
        end[i] = q11 * a0 + q12 * b0 + k1 * r
        end_rate[i] = q21 * a0 + q22 * b0 + k2 * r
    f = u0 / m

    def thrust(r_: float, p_: float, y_: float) -> tuple[float, float, float]:
        cr, sr = math.cos(r_), math.sin(r_)
        cp, sp = math.cos(p_), math.sin(p_)
        cy, sy = math.cos(y_), math.sin(y_)
        return (sy * sr + cy * cr * sp) * f, (-cy * sr + sy * cr * sp) * f, cr * cp * f - g

    a0_ = thrust(xs[6], xs[7], y0)
    am_ = thrust(half[0], half[1], half[2])
    a1_ = thrust(end[0], end[1], end[2])
    if wind is no_wind:
        w0 = wm = w1 = (0.0, 0.0, 0.0)
    else:
        w0, wm, w1 = wind(t_s).tolist(), wind(t_s + 0.5 * h).tolist(), wind(t_s + h).tolist()
    out = [0.0] * N_STATE
    hh, h6 = 0.5 * h, h / 6.0
    for i in range(3):
        v0 = xs[3 + i]
        k1 = a0_[i] + w0[i] - kd * v0
        va = v0 + hh * k1
        k2 = am_[i] + wm[i] - kd * va
        vb = v0 + hh * k2
        k3 = am_[i] + wm[i] - kd * vb
        vc = v0 + h * k3
        k4 = a1_[i] + w1[i] - kd * vc
        out[i] = xs[i] + h6 * (v0 + 2.0 * va + 2.0 * vb + vc)
        out[3 + i] = v0 + h6 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    out[6], out[7], out[8] = end[0], end[1], _wrap(end[2])
    out[9], out[10], out[11] = end_rate
    return np.array(out)


Derivative = Callable[[float, FloatArray], FloatArray]


def rk4_step(f: Derivative, t_s: float, x: FloatArray, dt_s: float) -> FloatArray:
    """Return x(t + dt) by one classical Runge-Kutta step of dx/dt = f(t, x) (input held over the step)."""
    k1 = f(t_s, x)
    k2 = f(t_s + 0.5 * dt_s, x + 0.5 * dt_s * k1)
    k3 = f(t_s + 0.5 * dt_s, x + 0.5 * dt_s * k2)
    k4 = f(t_s + dt_s, x + dt_s * k3)
    out: FloatArray = x + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return out


def integrate(f: Derivative, t0_s: float, x0: FloatArray, duration_s: float, dt_s: float) -> FloatArray:
    """Return x(t0 + duration) by fixed RK4 steps of at most dt_s (the last step is shortened)."""
    x = np.asarray(x0, dtype=np.float64)
    t = t0_s
    end = t0_s + duration_s
    while end - t > 1e-12:
        h = min(dt_s, end - t)
        x = rk4_step(f, t, x, h)
        t += h
    return x


def specific_force_world(x: FloatArray, u1_n: float, params: PlantParams) -> FloatArray:
    """Return the accelerometer's specific force in ENU world axes, m/s^2 (thrust only: (u1/m) R e3)."""
    roll, pitch, yaw = x[6], x[7], x[8]
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    f = u1_n / params.mass_kg
    return np.array([(sy * sr + cy * cr * sp) * f, (-cy * sr + sy * cr * sp) * f, cr * cp * f])


def hover_state(position_m: npt.ArrayLike, yaw_rad: float = 0.0) -> FloatArray:
    """Return X of a vehicle hovering still at ``position_m`` (ENU) with the given yaw."""
    x = np.zeros(N_STATE)
    x[POS] = np.asarray(position_m, dtype=np.float64)
    x[EUL] = (0.0, 0.0, yaw_rad)
    x[VEL] = 0.0
    x[EUL_RATE] = 0.0
    return x


class CommandDelay:
    """A pure transport delay for the plant input: ``u_applied(t) = u_commanded(t - delay)``.

    Holds the last commands; before the first one has matured it returns ``initial``.
    """

    def __init__(self, delay_s: float, initial: npt.ArrayLike) -> None:
        self.delay_s = delay_s
        self._pending: deque[tuple[float, FloatArray]] = deque()
        self._applied = np.asarray(initial, dtype=np.float64).copy()

    def push(self, t_s: float, u: npt.ArrayLike) -> None:
        """Record the command issued at t_s."""
        self._pending.append((t_s, np.asarray(u, dtype=np.float64).copy()))

    def applied(self, t_s: float) -> FloatArray:
        """Return the input acting on the plant at t_s."""
        # A small tolerance so a delay that is a whole number of ticks matures on the tick, not one later.
        while self._pending and self._pending[0][0] + self.delay_s <= t_s + 1e-9:
            self._applied = self._pending.popleft()[1]
        return self._applied
