"""Process and measurement models of the EKF (eq. 10): f from eq. 1 + eq. 2, h for camera and autopilot.

State layout: the 12 states of :mod:`companion.state` (``POS, VEL, EUL, EUL_RATE``), optionally followed by
three disturbance-acceleration states ``DIST`` (ENU, m/s^2, a random walk) so that a constant push such as
wind is estimated and cancelled. Input: ``U = [u1_N, roll_ref, pitch_ref, yaw_ref]`` (ENU/FLU), the input
*acting on the vehicle* (a pure attitude delay is the filter's business, not the model's).

Discretisation (the filter's ``x_{k+1} = F_d(x_k, u_k)``, input held over the step):

* eq. 2 is linear, so the attitude part is stepped *exactly* (zero-order hold), with the same coefficients
  as the controller's delay predictor (:func:`companion.dynamics.attitude_transition`);
* eq. 1 by the trapezoid rule on the thrust acceleration (between the attitude at both ends of the step) and
  Crank-Nicolson on the linear drag — the controller's :func:`~companion.control.full_order.predict_state`
  exactly; at 10 ms steps its error is micrometres, far below the process noise;
* the Jacobian ``F = dF_d/dx`` is the exact derivative of that map (tested against finite differences).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.linalg import expm

from companion.dynamics import PlantParams, attitude_transition, plant_derivative
from companion.state import EUL, EUL_RATE, N_STATE, POS, U_THRUST, VEL, YAW

FloatArray = npt.NDArray[np.float64]

#: Disturbance-acceleration states (ENU, m/s^2), present when the filter has 15 states.
DIST = slice(N_STATE, N_STATE + 3)
N_STATE_DISTURBANCE = N_STATE + 3
#: Index of yaw in the state vector (its residuals and its value are wrapped).
YAW_STATE = EUL.start + YAW
#: Rows of the attitude measurement z = [euler (3), body rates (3)].
Z_EULER = slice(0, 3)
Z_BODY_RATES = slice(3, 6)
N_ATTITUDE_MEASUREMENT = 6
N_POSITION_MEASUREMENT = 3
#: The state columns the attitude measurement depends on (euler angles and their rates): H is zero elsewhere.
ATTITUDE_COLUMNS = slice(EUL.start, EUL_RATE.stop)

_TWO_PI = 2.0 * math.pi


def state_size(disturbance_states: bool) -> int:
    """Return the length of the filter's state vector: 12, or 15 with disturbance states."""
    return N_STATE_DISTURBANCE if disturbance_states else N_STATE


def wrap(angle_rad: float) -> float:
    """Return the angle wrapped into [-pi, pi), rad (scalar fast path of frames.wrap_angle)."""
    return (angle_rad + math.pi) % _TWO_PI - math.pi


# --- continuous model --------------------------------------------------------------------------------


def process_derivative(x: FloatArray, u: FloatArray, model: PlantParams) -> FloatArray:
    """Return dX/dt of eq. 1 + eq. 2 (the plant of companion.dynamics), disturbance states held constant.

    ``x`` has 12 or 15 elements; with 15 the disturbance acts as the plant's wind.
    """
    n = x.shape[0]
    w = x[DIST].copy() if n == N_STATE_DISTURBANCE else np.zeros(3)
    out = np.zeros(n)
    out[:N_STATE] = plant_derivative(0.0, x[:N_STATE], u, model, lambda _t: w)
    return out


def thrust_axis_and_jacobian(
    roll: float, pitch: float, yaw: float
) -> tuple[tuple[float, float, float], tuple[tuple[float, float, float], ...]]:
    """Return eq. 1's thrust axis R e3 and its 3x3 Jacobian in (roll, pitch, yaw) as nested tuples."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    axis = (sy * sr + cy * cr * sp, -cy * sr + sy * cr * sp, cr * cp)
    jac = (
        (sy * cr - cy * sr * sp, cy * cr * cp, cy * sr - sy * cr * sp),
        (-cy * cr - sy * sr * sp, sy * cr * cp, sy * sr + cy * cr * sp),
        (-sr * cp, -cr * sp, 0.0),
    )
    return axis, jac


def process_jacobian(x: FloatArray, u: FloatArray, model: PlantParams) -> FloatArray:
    """Return A = d(process_derivative)/dX, shape (n, n), analytic."""
    n = x.shape[0]
    A = np.zeros((n, n))
    A[POS, VEL] = np.eye(3)
    kd = model.drag_n_per_m_s / model.mass_kg
    A[VEL, VEL] = -kd * np.eye(3)
    _, jac = thrust_axis_and_jacobian(float(x[6]), float(x[7]), float(x[8]))
    A[VEL, EUL] = (float(u[U_THRUST]) / model.mass_kg) * np.asarray(jac)
    if n == N_STATE_DISTURBANCE:
        A[VEL, DIST] = np.eye(3)
    A[EUL, EUL_RATE] = np.eye(3)
    att = model.attitude
    for i in range(3):
        T, d = att.time_constant_s[i], att.damping[i]
        # eq. 2: eta'' = (eta_ref - eta - 2 d T eta') / T^2; the wrap of the yaw error has slope 1.
        A[EUL.start + i, EUL.start + i] = 0.0
        A[EUL_RATE.start + i, EUL.start + i] = -1.0 / (T * T)
        A[EUL_RATE.start + i, EUL_RATE.start + i] = -2.0 * d / T
    return A


# --- discrete model ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepCoefficients:
    """What one step of length h has independent of the state: eq. 2's exact ZOH, F's constant entries."""

    h_s: float
    #: Per axis (roll, pitch, yaw): (phi11, phi12, phi21, phi22, gamma1, gamma2) of eq. 2 over h.
    attitude: tuple[tuple[float, float, float, float, float, float], ...]
    #: F with its state-independent entries filled (position/velocity rows vs attitude left zero), (n, n).
    F_template: FloatArray
    #: Crank-Nicolson on the drag over h: v1 = v0 * velocity_decay + h_times_c * (acceleration).
    velocity_decay: float
    h_times_c: float
    #: The model's 1/m and g, for the thrust and gravity accelerations.
    inverse_mass_per_kg: float
    gravity_m_s2: float


def step_coefficients(model: PlantParams, h_s: float, n: int) -> StepCoefficients:
    """Return the state-independent part of one step of h_s seconds for an n-state filter."""
    att = model.attitude
    coeffs = tuple(attitude_transition(att.time_constant_s[i], att.damping[i], h_s) for i in range(3))
    k = 0.5 * model.drag_n_per_m_s / model.mass_kg * h_s
    c = 1.0 / (1.0 + k)
    dvv = (1.0 - k) * c  # Crank-Nicolson on the drag: v1 = v0 (1 - k) / (1 + k) + ...
    F = np.zeros((n, n))
    for i in range(3):
        p, v, e, r = POS.start + i, VEL.start + i, EUL.start + i, EUL_RATE.start + i
        a11, a12, a21, a22, _, _ = coeffs[i]
        F[p, p] = 1.0
        F[p, v] = 0.5 * h_s * (1.0 + dvv)
        F[v, v] = dvv
        F[e, e], F[e, r], F[r, e], F[r, r] = a11, a12, a21, a22
        if n == N_STATE_DISTURBANCE:
            w = DIST.start + i
            F[p, w] = 0.5 * h_s * h_s * c
            F[v, w] = h_s * c
            F[w, w] = 1.0
    F.setflags(write=False)
    return StepCoefficients(
        h_s=h_s,
        attitude=coeffs,
        F_template=F,
        velocity_decay=dvv,
        h_times_c=h_s * c,
        inverse_mass_per_kg=1.0 / model.mass_kg,
        gravity_m_s2=model.gravity_m_s2,
    )


#: Flat indices of F's position and velocity rows against the attitude columns, per state size.
_VA_INDEX = {
    n: np.array([r * n + c for r in range(POS.start, VEL.stop) for c in range(EUL.start, EUL_RATE.stop)])
    for n in (N_STATE, N_STATE_DISTURBANCE)
}


def transition(
    x: FloatArray,
    u: FloatArray,
    model: PlantParams,
    coefficients: StepCoefficients,
    *,
    wrap_yaw: bool = False,
    tilt_bias_rad: tuple[float, float] = (0.0, 0.0),
) -> tuple[FloatArray, FloatArray]:
    """Return (x after a step of ``coefficients.h_s`` with u held, F = its Jacobian in x), (n,), (n, n).

    eq. 2 exactly; eq. 1 by trapezoids on thrust, Crank-Nicolson on drag (see the module docstring).
    The yaw reference is taken the short way round from the current yaw, as in eq. 2's wrapped error.
    ``model`` must be the one ``coefficients`` were made for (step_coefficients). ``wrap_yaw`` wraps the
    new yaw into [-pi, pi) (F is unchanged: the wrap has slope 1). ``tilt_bias_rad`` (roll, pitch) is how
    far the autopilot's attitude, which the Euler states follow, stands off the true one (see
    :mod:`companion.estimation.tilt_bias`): eq. 1's thrust acts along the Euler states less that bias.
    """
    n = x.shape[0]
    xs = x.tolist()
    px, py, pz, vx, vy, vz, r0, p0, y0, rd0, pd0, yd0 = xs[:N_STATE]
    wx, wy, wz = xs[N_STATE:] if n == N_STATE_DISTURBANCE else (0.0, 0.0, 0.0)
    u1, r_ref, p_ref, y_ref = u.tolist()
    y_ref = y0 + wrap(y_ref - y0)  # d(y_ref)/d(yaw) = 0 away from the branch cut
    c = coefficients
    a11r, a12r, a21r, a22r, g1r, g2r = c.attitude[0]
    a11p, a12p, a21p, a22p, g1p, g2p = c.attitude[1]
    a11y, a12y, a21y, a22y, g1y, g2y = c.attitude[2]
    r1 = a11r * r0 + a12r * rd0 + g1r * r_ref
    p1 = a11p * p0 + a12p * pd0 + g1p * p_ref
    y1 = a11y * y0 + a12y * yd0 + g1y * y_ref
    br, bp = tilt_bias_rad

    # eq. 1's thrust axis R e3 at both ends of the step and its Jacobian J in (roll, pitch, yaw), written
    # out (thrust_axis_and_jacobian's formulas; d/dyaw of the x, y components is -t_y, t_x), at the true
    # attitude (the bias is a constant offset of the states: J is the derivative in them as well).
    cr, sr = math.cos(r0 - br), math.sin(r0 - br)
    cp, sp = math.cos(p0 - bp), math.sin(p0 - bp)
    cy, sy = math.cos(y0), math.sin(y0)
    crsp, srsp, crcp = cr * sp, sr * sp, cr * cp
    t0x, t0y, t0z = sy * sr + cy * crsp, -cy * sr + sy * crsp, crcp
    j00, j01, j10, j11 = sy * cr - cy * srsp, cy * crcp, -cy * cr - sy * srsp, sy * crcp
    j20, j21 = -sr * cp, -crsp
    cr, sr = math.cos(r1 - br), math.sin(r1 - br)
    cp, sp = math.cos(p1 - bp), math.sin(p1 - bp)
    cy, sy = math.cos(y1), math.sin(y1)
    crsp, srsp, crcp = cr * sp, sr * sp, cr * cp
    t1x, t1y, t1z = sy * sr + cy * crsp, -cy * sr + sy * crsp, crcp
    k00, k01, k10, k11 = sy * cr - cy * srsp, cy * crcp, -cy * cr - sy * srsp, sy * crcp
    k20, k21 = -sr * cp, -crsp

    fm = u1 * c.inverse_mass_per_kg
    dvv, hc = c.velocity_decay, c.h_times_c
    hh = 0.5 * c.h_s
    fm2 = 0.5 * fm
    nvx = vx * dvv + hc * (fm2 * (t0x + t1x) + wx)
    nvy = vy * dvv + hc * (fm2 * (t0y + t1y) + wy)
    nvz = vz * dvv + hc * (fm2 * (t0z + t1z) - c.gravity_m_s2 + wz)
    out = [
        px + hh * (vx + nvx),
        py + hh * (vy + nvy),
        pz + hh * (vz + nvz),
        nvx,
        nvy,
        nvz,
        r1,
        p1,
        wrap(y1) if wrap_yaw else y1,
        a21r * r0 + a22r * rd0 + g2r * r_ref,
        a21p * p0 + a22p * pd0 + g2p * p_ref,
        a21y * y0 + a22y * yd0 + g2y * y_ref,
    ]
    if n == N_STATE_DISTURBANCE:
        out += [wx, wy, wz]

    # dv1/d(euler0, rates0) = (h/2)(u1/m) c [J(eta0) + J(eta1) Phi11, J(eta1) Phi12]: thrust at both ends,
    # the end attitude through eq. 2's transition; the position rows are h/2 times these.
    g = hc * fm2
    ga, gb, gc = g * a11r, g * a11p, g * a11y
    gd, ge, gf = g * a12r, g * a12p, g * a12y
    # J[0][2] = -t_y, J[1][2] = t_x, J[2][2] = 0
    dv = [
        g * j00 + ga * k00, g * j01 + gb * k01, -(g * t0y + gc * t1y), gd * k00, ge * k01, -gf * t1y,
        g * j10 + ga * k10, g * j11 + gb * k11, g * t0x + gc * t1x, gd * k10, ge * k11, gf * t1x,
        g * j20 + ga * k20, g * j21 + gb * k21, 0.0, gd * k20, ge * k21, 0.0,
    ]  # fmt: skip
    F = c.F_template.copy()
    F.put(_VA_INDEX[n], [hh * v for v in dv] + dv)  # rows POS then VEL, columns EUL..EUL_RATE
    return np.array(out), F


@dataclass(frozen=True)
class ProcessNoise:
    """Continuous white-noise power spectral densities driving the model (the W of eq. 10)."""

    #: Acceleration noise on each velocity axis, (m/s^2)^2/Hz.
    acceleration_psd: float
    #: Euler-angle acceleration noise on each attitude-rate state, (rad/s^2)^2/Hz.
    euler_acceleration_psd: float
    #: Random-walk rate of each disturbance state, (m/s^2)^2/s.
    disturbance_psd: float = 0.0


def process_noise_covariance(
    noise: ProcessNoise, h_s: float, n: int, model: PlantParams | None = None
) -> FloatArray:
    """Return the discrete Q of one step h_s driven by the white noises, shape (n, n).

    With ``model``: the exact ``int_0^h e^{A s} G Qc G^T e^{A^T s} ds`` (Van Loan's matrix exponential) for
    the model's linear part A — p <- v with drag, v <- w, and eq. 2's attitude loop per axis (euler <- rate
    with its -1/T^2 and -2d/T feedback). This is what the filter uses: eq. 2's damping takes 4 % (paper
    attitude, 10 ms) off the rate noise accumulated by the end of a step; without it the filter overstated
    its attitude-rate variance and the attitude NIS came out low (5.94 for 6 dof on paper-fig4). Left out:
    the state-dependent thrust coupling (euler noise reaching the velocity within the step), at hover a
    velocity-rate noise correlation of 1e-3 at 10 ms (4e-3 at 20 ms); F carries it from the next step on.

    Without ``model``: the closed forms for the bare integrator chains p <- v <- (accel noise + w <- w noise)
    and euler <- rate <- (euler-accel noise), no feedback inside the step.
    """
    if model is not None:
        # Exact on a 1 ms grid of step lengths, linear in between: scipy's expm costs 0.1-8 ms (a Pi: ~10x),
        # and the daemon's steps are as irregular as real time (every one a new length). Q is smooth in h
        # (its v and rate variances grow as q h): between grid points linear interpolation is off by
        # < 0.1 % at 10 ms; below 1 ms the grid value is scaled by h / 1 ms. About 40 expm calls per noise
        # setting in a daemon's life instead of one per 0.1 ms of step length; the lockstep's 10 ms and
        # 5 ms steps lie on the grid and use their exact Q.
        att = model.attitude
        key = (
            (noise.acceleration_psd, noise.euler_acceleration_psd, noise.disturbance_psd),
            model.drag_n_per_m_s / model.mass_kg,
            tuple(zip(att.time_constant_s, att.damping, strict=True)),
        )
        k = h_s / Q_GRID_S
        lo = math.floor(k + 1e-9)
        if lo < 1:
            return _van_loan_q(*key, Q_GRID_S, n) * (h_s / Q_GRID_S)
        Q_lo = _van_loan_q(*key, lo * Q_GRID_S, n)
        frac = k - lo
        if frac < 1e-9:
            return Q_lo.copy()
        Q_hi = _van_loan_q(*key, (lo + 1) * Q_GRID_S, n)
        out: FloatArray = Q_lo + (Q_hi - Q_lo) * frac
        return out
    h, h2, h3 = h_s, h_s**2, h_s**3
    Q = np.zeros((n, n))
    qa, qe = noise.acceleration_psd, noise.euler_acceleration_psd
    for i in range(3):
        p, v, e, r = POS.start + i, VEL.start + i, EUL.start + i, EUL_RATE.start + i
        Q[p, p], Q[p, v], Q[v, p], Q[v, v] = qa * h3 / 3.0, qa * h2 / 2.0, qa * h2 / 2.0, qa * h
        Q[e, e], Q[e, r], Q[r, e], Q[r, r] = qe * h3 / 3.0, qe * h2 / 2.0, qe * h2 / 2.0, qe * h
    if n == N_STATE_DISTURBANCE:
        qw = noise.disturbance_psd
        h4, h5 = h_s**4, h_s**5
        for i in range(3):
            p, v, w = POS.start + i, VEL.start + i, DIST.start + i
            # Triple integrator p <- v <- w <- white noise.
            Q[p, p] += qw * h5 / 20.0
            Q[p, v] += qw * h4 / 8.0
            Q[v, p] += qw * h4 / 8.0
            Q[p, w] = Q[w, p] = qw * h3 / 6.0
            Q[v, v] += qw * h3 / 3.0
            Q[v, w] = Q[w, v] = qw * h2 / 2.0
            Q[w, w] = qw * h
    return Q


def linear_process_matrix(model: PlantParams, n: int) -> FloatArray:
    """Return the state-independent part of A = d(process_derivative)/dX (thrust term left out), (n, n)."""
    att = model.attitude
    return _linear_matrix(
        model.drag_n_per_m_s / model.mass_kg, tuple(zip(att.time_constant_s, att.damping, strict=True)), n
    )


def _linear_matrix(kd: float, attitude: tuple[tuple[float, float], ...], n: int) -> FloatArray:
    A = np.zeros((n, n))
    for i in range(3):
        p, v, e, r = POS.start + i, VEL.start + i, EUL.start + i, EUL_RATE.start + i
        T, d = attitude[i]
        A[p, v] = 1.0
        A[v, v] = -kd
        A[e, r] = 1.0
        A[r, e] = -1.0 / (T * T)
        A[r, r] = -2.0 * d / T
        if n == N_STATE_DISTURBANCE:
            A[v, DIST.start + i] = 1.0
    return A


#: Grid of step lengths on which the exact process noise is computed and cached, s.
Q_GRID_S = 1e-3


@functools.lru_cache(maxsize=512)
def _van_loan_q(
    psd: tuple[float, float, float],
    drag_per_s: float,
    attitude: tuple[tuple[float, float], ...],
    h_s: float,
    n: int,
) -> FloatArray:
    """Return the exact discrete noise of the model's linear part over h_s (cached on plain numbers)."""
    qa, qe, qw = psd
    Qc = np.zeros((n, n))
    Qc[VEL, VEL] = qa * np.eye(3)
    Qc[EUL_RATE, EUL_RATE] = qe * np.eye(3)
    if n == N_STATE_DISTURBANCE:
        Qc[DIST, DIST] = qw * np.eye(3)
    Q = van_loan_discrete_noise(_linear_matrix(drag_per_s, attitude, n), Qc, h_s)
    Q.setflags(write=False)
    return Q


def van_loan_discrete_noise(A: FloatArray, Qc: FloatArray, h_s: float) -> FloatArray:
    """Return int_0^h e^{A s} Qc e^{A^T s} ds for dx = A x dt + dW, E[dW dW^T] = Qc dt (Van Loan, 1978).

    expm([[-A, Qc], [0, A^T]] h) = [[., Phi^-1 Q], [0, Phi^T]], so Q = Phi (Phi^-1 Q); exactly symmetric.
    """
    m = A.shape[0]
    C = np.zeros((2 * m, 2 * m))
    C[:m, :m] = -A
    C[:m, m:] = Qc
    C[m:, m:] = A.T
    E = expm(C * h_s)
    Q: FloatArray = E[m:, m:].T @ E[:m, m:]
    return 0.5 * (Q + Q.T)


# --- measurement models ------------------------------------------------------------------------------


def position_measurement(x: FloatArray) -> FloatArray:
    """Return h(x) of the camera fix: the world position of the centre of mass, m (ENU), shape (3,)."""
    out: FloatArray = x[POS].copy()
    return out


def position_jacobian(n: int) -> FloatArray:
    """Return H of the camera fix, shape (3, n): the position rows are an identity."""
    H = np.zeros((N_POSITION_MEASUREMENT, n))
    H[:, POS] = np.eye(3)
    return H


def body_rate_matrix(roll: float, pitch: float) -> tuple[tuple[float, float, float], ...]:
    """Return M with body_rates = M @ euler_rates, Z-Y-X angles (inverse of frames.euler_rate_matrix)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    return ((1.0, 0.0, -sp), (0.0, cr, sr * cp), (0.0, -sr, cr * cp))


def attitude_measurement(x: FloatArray) -> FloatArray:
    """Return h(x) of the autopilot's telemetry: [roll, pitch, yaw (rad), body rates p, q, r (rad/s)].

    Body rates are not Euler rates: ``omega = M(euler) euler'`` (see frames.body_rates_from_euler_rates).
    """
    r, p, y, rd, pd, yd = x[6:12].tolist()
    cr, sr = math.cos(r), math.sin(r)
    cp, sp = math.cos(p), math.sin(p)
    return np.array([r, p, y, rd - sp * yd, cr * pd + sr * cp * yd, -sr * pd + cr * cp * yd])


def attitude_jacobian(x: FloatArray) -> FloatArray:
    """Return H = d(attitude_measurement)/dx, shape (6, n), analytic."""
    return attitude_model(x)[1]


def attitude_model(x: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Return (h(x), H) of the attitude measurement together: they share the trigonometry."""
    n = x.shape[0]
    r, p, y, rd, pd, yd = x[6:12].tolist()
    cr, sr = math.cos(r), math.sin(r)
    cp, sp = math.cos(p), math.sin(p)
    hx = np.array([r, p, y, rd - sp * yd, cr * pd + sr * cp * yd, -sr * pd + cr * cp * yd])
    H = _ATTITUDE_H_TEMPLATE[n].copy()
    # Body-rate rows: d(M(euler) euler')/d(euler) (yaw does not enter), and M itself for the rates.
    H[Z_BODY_RATES, ATTITUDE_COLUMNS] = (
        (0.0, -cp * yd, 0.0, 1.0, 0.0, -sp),
        (-sr * pd + cr * cp * yd, -sr * sp * yd, 0.0, 0.0, cr, sr * cp),
        (-cr * pd - sr * cp * yd, -cr * sp * yd, 0.0, 0.0, -sr, cr * cp),
    )
    return hx, H


def _attitude_h_template(n: int) -> FloatArray:
    H = np.zeros((N_ATTITUDE_MEASUREMENT, n))
    H[Z_EULER, EUL] = np.eye(3)
    H.setflags(write=False)
    return H


_ATTITUDE_H_TEMPLATE = {n: _attitude_h_template(n) for n in (N_STATE, N_STATE_DISTURBANCE)}


def attitude_innovation(z: FloatArray, x: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Return (y = z - h(x) with the angles wrapped (6,), H (6, n)): attitude_model and attitude_residual.

    The same numbers in one pass over the trigonometry (the filter's per-sample path).
    """
    n = x.shape[0]
    r, p, y, rd, pd, yd = x[6:12].tolist()
    z0, z1, z2, z3, z4, z5 = z.tolist()
    cr, sr = math.cos(r), math.sin(r)
    cp, sp = math.cos(p), math.sin(p)
    srcp, crcp = sr * cp, cr * cp
    innovation = np.array(
        [
            wrap(z0 - r),
            wrap(z1 - p),
            wrap(z2 - y),
            z3 - (rd - sp * yd),
            z4 - (cr * pd + sr * cp * yd),
            z5 - (-sr * pd + cr * cp * yd),
        ]
    )
    H = _ATTITUDE_H_TEMPLATE[n].copy()
    # The body-rate rows on the euler and rate columns (attitude_model's block), by flat index.
    H.put(
        _BODY_RATE_H_INDEX[n],
        (
            0.0, -cp * yd, 0.0, 1.0, 0.0, -sp,
            -sr * pd + crcp * yd, -sr * sp * yd, 0.0, 0.0, cr, srcp,
            -cr * pd - srcp * yd, -cr * sp * yd, 0.0, 0.0, -sr, crcp,
        ),
    )  # fmt: skip
    return innovation, H


_BODY_RATE_H_INDEX = {
    n: np.array([r * n + c for r in range(Z_BODY_RATES.start, Z_BODY_RATES.stop) for c in range(6, 12)])
    for n in (N_STATE, N_STATE_DISTURBANCE)
}


def attitude_residual(z: FloatArray, hx: FloatArray) -> FloatArray:
    """Return z - h(x) with the three angle residuals wrapped into [-pi, pi) (yaw crosses +-pi)."""
    d = (z - hx).tolist()
    return np.array([wrap(d[0]), wrap(d[1]), wrap(d[2]), d[3], d[4], d[5]])
