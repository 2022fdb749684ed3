"""Flat routes through turning points: straight lines joined by Euler spirals, flown at constant speed V.

``plan_route(points, params)`` turns the turning points into pieces (line, clothoid, arc; see
:mod:`companion.planning.euler_spiral` for each corner's shape) and a time law (hold, optional tangential
ramp 0 -> V, cruise at V, ramp V -> 0, hold; a ramp's acceleration steps to ``accel_m_s2``, or, with
``ramp_jerk_m_s3``, rises to it at that rate: an S-curve), and returns a :class:`Route`: a
:class:`~companion.planning.reference.ReferenceTrajectory` sampled exactly, from closed forms and the Fresnel
integrals, with no numerical differentiation.

Along a plane curve with unit tangent t(theta), normal n = t rotated +90 deg, curvature kappa, sharpness
sigma = dkappa/ds (piecewise constant), arc length s(t) with speed s' and tangential acceleration s''
(constant off the ramps, so s''' = 0 there), the Frenet-Serret formulas give
``dt/dt = s' kappa n``, ``dn/dt = -s' kappa t``, ``dkappa/dt = s' sigma`` and hence

    p'    = s' t
    p''   = s'' t + s'^2 kappa n
    p'''  = -s'^3 kappa^2 t + (3 s' s'' kappa + s'^3 sigma) n
    p'''' = -(6 s'^2 s'' kappa^2 + 3 s'^4 kappa sigma) t + (3 s''^2 kappa + 6 s'^2 s'' sigma - s'^4 kappa^3) n

The ramps lie on the first and last straights (kappa = 0), where p'' = s'' t, p''' = s''' t (0 on the
trapezoid, +-j on an S-curve's jerk phases) and the snap vanishes between the ramp's switches.
Yaw is fixed, or along the path: heading theta, rate s' kappa, acceleration s'' kappa + s'^2 sigma.
"""

from __future__ import annotations

import bisect
import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
from scipy.special import fresnel

from companion.dynamics import STANDARD_GRAVITY_M_S2
from companion.errors import MissionError
from companion.planning.euler_spiral import STRAIGHT_THROUGH_RAD, CornerShape, corner_shape
from companion.planning.reference import Phase, ReferenceSample

FloatArray = npt.NDArray[np.float64]

#: Deflections above this are reversals the planner refuses (the set-back grows like tan(D/2)), deg.
MAX_DEFLECTION_DEG = 175.0
#: Consecutive points closer than this are the same point, m.
MIN_POINT_SEPARATION_M = 1e-6
#: Slack allowed when a segment is exactly filled by its corners and ramps, m.
FIT_TOLERANCE_M = 1e-9
#: Phase codes of :class:`RouteSamples` (the same as ``companion.metrics.PHASE_CODES``).
PHASES: tuple[Phase, Phase, Phase] = (Phase.HOLD_BEFORE, Phase.ROUTE, Phase.HOLD_AFTER)

_TWO_PI = 2.0 * math.pi


class YawMode(enum.Enum):
    """How the yaw reference is set along a route."""

    FIXED = "fixed"
    ALONG_PATH = "along_path"


class PieceKind(enum.Enum):
    """The geometric primitive of one piece of the path."""

    LINE = 0
    ARC = 1
    CLOTHOID = 2


@dataclass(frozen=True)
class RouteParams:
    """How a route is flown: speed, bounds on normal g and jerk, start and stop, altitude, yaw, holds."""

    speed_m_s: float
    #: n: the largest normal acceleration on turns, in g (paper: n_enable).
    max_normal_g: float
    altitude_m: float
    #: j: the largest rate of change of the normal acceleration, m/s^3; None for no limit.
    max_normal_jerk_m_s3: float | None = None
    #: Tangential acceleration of the start and stop ramps, m/s^2; None or 0 for the paper's 0 -> V step.
    accel_m_s2: float | None = None
    #: Rate at which a ramp's acceleration rises and falls, m/s^3 (an S-curve); None: it steps (trapezoid).
    ramp_jerk_m_s3: float | None = None
    hold_before_s: float = 0.0
    hold_after_s: float = 0.0
    yaw_mode: YawMode = YawMode.FIXED
    #: The yaw reference with YawMode.FIXED (ENU, from east, anticlockwise), rad.
    yaw_rad: float = 0.0
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2

    @property
    def curvature_limit_1_m(self) -> float:
        """Return kappa_lim = n g / V^2, 1/m."""
        return self.max_normal_g * self.gravity_m_s2 / self.speed_m_s**2

    @property
    def sharpness_limit_1_m2(self) -> float | None:
        """Return sigma_lim = j / V^3 (1/m^2), or None without a normal-jerk limit."""
        j = self.max_normal_jerk_m_s3
        return None if j is None else j / self.speed_m_s**3

    @property
    def ramped(self) -> bool:
        """Return True when the speed ramps (otherwise it steps 0 -> V -> 0)."""
        return self.accel_m_s2 is not None and self.accel_m_s2 > 0.0

    @property
    def ramp_peak_accel_m_s2(self) -> float:
        """Return the largest tangential acceleration of the ramps, m/s^2 (0 for a step).

        ``accel_m_s2``, or ``sqrt(V j)`` when the ramp jerk j brings the speed to V before the acceleration
        gets there.
        """
        if not self.ramped:
            return 0.0
        assert self.accel_m_s2 is not None
        j = self.ramp_jerk_m_s3
        return self.accel_m_s2 if j is None else min(self.accel_m_s2, math.sqrt(self.speed_m_s * j))

    @property
    def ramp_distance_m(self) -> float:
        """Return the distance each ramp takes, V t_ramp / 2 (V^2 / 2a on the trapezoid; 0 for a step), m."""
        return 0.5 * self.speed_m_s * self.ramp_time_s

    @property
    def ramp_time_s(self) -> float:
        """Return the time each ramp takes, s: V / a, plus a / j with a ramp jerk j (0 for a step)."""
        a = self.ramp_peak_accel_m_s2
        if a == 0.0:
            return 0.0
        j = self.ramp_jerk_m_s3
        return self.speed_m_s / a + (0.0 if j is None else a / j)


@dataclass(frozen=True)
class Corner:
    """The curve planned at one turning point (ENU metres, arc lengths along the route)."""

    point_index: int
    vertex_m: tuple[float, float]
    #: D, the angle between the incoming and outgoing lines, rad (>= 0).
    deflection_rad: float
    #: +1 turning left (anticlockwise), -1 turning right, 0 straight through.
    turn: int
    #: "pair" (two clothoids), "clothoid-arc-clothoid", or "straight" (no curve).
    kind: str
    setback_m: float
    corner_cut_m: float
    spiral_length_m: float
    arc_length_m: float
    peak_curvature_1_m: float
    sharpness_1_m2: float
    peak_normal_accel_m_s2: float
    #: V^3 sigma: the rate of change of the normal acceleration on the clothoids, m/s^3.
    peak_normal_jerk_m_s3: float
    #: The largest |p'''| on the corner, V^3 sqrt(kappa_peak^4 + sigma^2), m/s^3.
    peak_jerk_m_s3: float
    start_s_m: float
    mid_s_m: float
    end_s_m: float

    @property
    def length_m(self) -> float:
        """Return the length of the corner's curve, m."""
        return self.end_s_m - self.start_s_m


@dataclass(frozen=True)
class Piece:
    """One primitive of the path: curvature ``kappa0 + sigma u`` for u in [0, length] from ``start_xy_m``."""

    kind: PieceKind
    start_s_m: float
    length_m: float
    start_xy_m: tuple[float, float]
    #: Heading at the start (ENU, from east, unwrapped along the route), rad.
    start_heading_rad: float
    start_curvature_1_m: float
    sharpness_1_m2: float


@dataclass(frozen=True)
class RouteSamples:
    """A route sampled at many times: arrays of shape (N,) or (N, 3) (ENU)."""

    t_s: FloatArray
    #: Index into :data:`PHASES` (0 hold before, 1 route, 2 hold after).
    phase: npt.NDArray[np.int8]
    arc_length_m: FloatArray
    speed_m_s: FloatArray
    #: Heading of the path (ENU, unwrapped along the route), rad.
    heading_rad: FloatArray
    curvature_1_m: FloatArray
    position_m: FloatArray
    velocity_m_s: FloatArray
    acceleration_m_s2: FloatArray
    jerk_m_s3: FloatArray
    snap_m_s4: FloatArray
    yaw_rad: FloatArray
    yaw_rate_rad_s: FloatArray
    yaw_accel_rad_s2: FloatArray


def _wrap(a: float) -> float:
    return (a + math.pi) % _TWO_PI - math.pi


def _fmt_xy(p: FloatArray | tuple[float, float]) -> str:
    return f"({float(p[0]):.4g}, {float(p[1]):.4g})"


# --- the time law ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class _TimeLaw:
    """Arc length s(t) of the target: hold, ramp up, cruise, ramp down, hold.

    A ramp takes the speed from 0 to V in ``ramp_s``: at ``accel_m_s2`` throughout (``jerk_m_s3`` 0: the
    trapezoid), or as an S-curve whose acceleration rises at ``jerk_m_s3`` to ``accel_m_s2``, holds, and falls
    back to 0. Either way the speed is antisymmetric about V/2 at mid-ramp, so a ramp covers ``V ramp_s / 2``;
    the stop ramp is the start ramp mirrored in time.
    """

    hold_before_s: float
    move_s: float
    ramp_s: float
    accel_m_s2: float
    speed_m_s: float
    length_m: float
    jerk_m_s3: float = 0.0

    def _ramp(self, tau: float) -> tuple[float, float, float, float]:
        """Return (s, s', s'', s''') at ``tau`` in [0, ramp_s] into the start ramp."""
        a, V, j, tr = self.accel_m_s2, self.speed_m_s, self.jerk_m_s3, self.ramp_s
        if j == 0.0:
            return 0.5 * a * tau * tau, a * tau, a, 0.0
        t1 = a / j  # the length of each jerk phase
        if tau < t1:
            return j * tau**3 / 6.0, 0.5 * j * tau * tau, j * tau, j
        r = tr - tau
        if r < t1:  # the first jerk phase turned about (tr/2, V/2)
            return 0.5 * V * tr - V * r + j * r**3 / 6.0, V - 0.5 * j * r * r, j * r, -j
        u = tau - t1
        return a * t1 * t1 / 6.0 + 0.5 * a * t1 * u + 0.5 * a * u * u, 0.5 * a * t1 + a * u, a, 0.0

    def scalar(self, t: float) -> tuple[int, float, float, float, float]:
        """Return (phase code, s, s', s'', s''') at time t."""
        # Phases are decided on t itself (not t - hold) so that t == end is after the route, exactly.
        end = self.hold_before_s + self.move_s
        if t < self.hold_before_s:
            return 0, 0.0, 0.0, 0.0, 0.0
        if t >= end:
            return 2, self.length_m, 0.0, 0.0, 0.0
        tau = t - self.hold_before_s
        V, tr = self.speed_m_s, self.ramp_s
        if tau < tr:
            s, v, a, j = self._ramp(tau)
            return 1, s, v, a, j
        r = end - t
        if r < tr:
            s, v, a, j = self._ramp(r)
            return 1, self.length_m - s, v, -a, j
        return 1, 0.5 * V * tr + V * (tau - tr), V, 0.0, 0.0

    def _ramp_vector(self, tau: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Return (s, s', s'', s''') at each ``tau`` in [0, ramp_s] into an S-curve start ramp."""
        a, V, j, tr = self.accel_m_s2, self.speed_m_s, self.jerk_m_s3, self.ramp_s
        t1 = a / j
        first, last = tau < t1, tau > tr - t1
        r, u = tr - tau, tau - t1
        middle = a * t1 * t1 / 6.0 + 0.5 * a * t1 * u + 0.5 * a * u * u
        s = np.where(first, j * tau**3 / 6.0, np.where(last, 0.5 * V * tr - V * r + j * r**3 / 6.0, middle))
        sd = np.where(first, 0.5 * j * tau * tau, np.where(last, V - 0.5 * j * r * r, 0.5 * a * t1 + a * u))
        sdd = np.where(first, j * tau, np.where(last, j * r, a))
        sddd = np.where(first, j, np.where(last, -j, 0.0))
        return s, sd, sdd, sddd

    def vector(
        self, t: FloatArray
    ) -> tuple[npt.NDArray[np.int8], FloatArray, FloatArray, FloatArray, FloatArray]:
        """Return (phase codes, s, s', s'', s''') at each time of ``t``.

        The trapezoid branch-free: with ``tau1 = clip(tau, 0, tr)``, ``tau2 = clip(tau - tr, 0, move - 2 tr)``
        and ``tau3 = clip(tau - (move - tr), 0, tr)``, ``s = a tau1^2 / 2 + V tau2 + V tau3 - a tau3^2 / 2``
        and ``s' = a (tau1 - tau3)`` (V tau2 alone for the step).
        """
        end = self.hold_before_s + self.move_s
        a, V, tr, move = self.accel_m_s2, self.speed_m_s, self.ramp_s, self.move_s
        after = t >= end
        phase = (t >= self.hold_before_s).view(np.int8) + after.view(np.int8)
        tau = np.where(after, move, t - self.hold_before_s)  # t == end is after the route, exactly
        sddd = np.zeros_like(t)
        if tr > 0.0 and self.jerk_m_s3 > 0.0:
            # Cruise everywhere, then the ramps' samples only (most samples are holds or cruise).
            s = 0.5 * V * tr + V * (tau - tr)
            sd = np.full_like(t, V)
            sdd = np.zeros_like(t)
            before = tau < 0.0
            up = np.flatnonzero(~before & (tau < tr))
            down = np.flatnonzero((tau >= tr) & (tau > move - tr) & ~after)
            if up.size:
                s[up], sd[up], sdd[up], sddd[up] = self._ramp_vector(tau[up])
            if down.size:
                s_dn, sd[down], a_dn, sddd[down] = self._ramp_vector(move - tau[down])
                s[down], sdd[down] = self.length_m - s_dn, -a_dn
            s[before] = 0.0
            still = before | after
            sd[still] = 0.0
        elif tr > 0.0:
            tau1 = np.clip(tau, 0.0, tr)
            tau2 = np.clip(tau - tr, 0.0, move - 2.0 * tr)
            tau3 = np.clip(tau - (move - tr), 0.0, tr)
            s = (0.5 * a) * (tau1 * tau1 - tau3 * tau3) + V * (tau2 + tau3)
            sd = a * (tau1 - tau3)
            sd[after] = 0.0  # tau1 - tau3 is only nearly 0 there: tr and move - (move - tr) round apart
            sdd = a * ((tau >= 0.0) & (tau < tr)) - a * ((tau >= move - tr) & ~after)
        else:
            s = V * np.clip(tau, 0.0, move)
            sd = V * (phase == 1)
            sdd = np.zeros_like(t)
        s = np.where(after, self.length_m, s)
        return phase, s, sd, sdd, sddd

    def ramp_time_at(self, s: float) -> float:
        """Return the time into the start ramp (s) at which it has covered ``s`` (0 <= s <= V ramp_s / 2)."""
        if self.jerk_m_s3 == 0.0:
            return math.sqrt(2.0 * s / self.accel_m_s2)
        lo, hi = 0.0, self.ramp_s
        for _ in range(60):  # bisection: s(tau) increases along the ramp
            mid = 0.5 * (lo + hi)
            if self._ramp(mid)[0] < s:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)


# --- the route ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Route:
    """A planned flat route: pieces, corners and a time law; samples it exactly at any time.

    Time starts at 0 at the beginning of the hold before; ``duration_s`` includes both holds.
    """

    params: RouteParams
    #: The turning points, (N, 2) ENU m.
    points_m: FloatArray
    corners: tuple[Corner, ...]
    pieces: tuple[Piece, ...]
    length_m: float
    #: Time from leaving the first point to stopping at the last, s: length / V + V / a (ramps) or length / V.
    move_s: float
    duration_s: float
    _law: _TimeLaw = field(repr=False)
    _arrays: dict[str, FloatArray] = field(repr=False)
    _starts: list[float] = field(repr=False)

    # -- geometry at arc length --

    def _evaluate(
        self, s: FloatArray
    ) -> tuple[
        FloatArray,
        FloatArray,
        FloatArray,
        FloatArray,
        FloatArray,
        FloatArray,
        FloatArray,
        npt.NDArray[np.intp],
    ]:
        """Return (x, y, heading, cos, sin, kappa, sigma, curved indices) at arc lengths ``s`` (clamped).

        Most samples lie on lines, whose heading, cos and sin are per-piece constants: only the samples on
        arcs and clothoids pay for trigonometry and Fresnel integrals.
        """
        A = self._arrays
        i = np.searchsorted(A["s0"], s, side="right") - 1
        np.clip(i, 0, len(self.pieces) - 1, out=i)
        u = np.minimum(s - A["s0"][i], A["length"][i])
        heading = A["th0"][i]
        ct, st = A["c0"][i], A["s0dir"][i]
        x = A["x0"][i] + u * ct
        y = A["y0"][i] + u * st
        kappa = np.zeros_like(s)
        sigma = np.zeros_like(s)
        curved = np.flatnonzero(A["kind"][i])
        if curved.size:
            ic, uc = i[curved], u[curved]
            k0, sg, th0 = A["k0"][ic], A["sg"][ic], heading[curved]
            th = th0 + k0 * uc + 0.5 * sg * uc * uc
            heading[curved] = th
            kappa[curved] = k0 + sg * uc
            sigma[curved] = sg
            ct[curved], st[curved] = np.cos(th), np.sin(th)
            kind = A["kind"][ic]
            arc = kind == PieceKind.ARC.value
            if np.any(arc):
                j, ka, ua = ic[arc], k0[arc], uc[arc]
                half = 0.5 * ka * ua
                chord = 2.0 * np.sin(half) / ka
                mid = th0[arc] + half
                x[curved[arc]] = A["x0"][j] + chord * np.cos(mid)
                y[curved[arc]] = A["y0"][j] + chord * np.sin(mid)
            clo = ~arc
            if np.any(clo):
                j = ic[clo]
                a, sgn = A["a"][j], A["sgn"][j]
                S, C = fresnel((uc[clo] + A["w0"][j]) / a)
                dx, dy = a * C - A["F0x"][j], sgn * a * S - A["F0y"][j]
                cphi, sphi = A["cphi"][j], A["sphi"][j]
                x[curved[clo]] = A["x0"][j] + cphi * dx - sphi * dy
                y[curved[clo]] = A["y0"][j] + sphi * dx + cphi * dy
        return x, y, heading, ct, st, kappa, sigma, curved

    def geometry_at(self, s_m: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Return (xy (N, 2) m, heading rad, curvature 1/m, sharpness 1/m^2) at arc lengths ``s_m`` (N,)."""
        s = np.clip(np.atleast_1d(np.asarray(s_m, dtype=np.float64)), 0.0, self.length_m)
        x, y, heading, _, _, kappa, sigma, _ = self._evaluate(s)
        return np.stack([x, y], axis=1), heading, kappa, sigma

    def _geometry_scalar(self, s: float) -> tuple[float, float, float, float, float]:
        """Return (x, y, heading, kappa, sigma) at arc length s (already clamped)."""
        j = max(0, min(bisect.bisect_right(self._starts, s) - 1, len(self.pieces) - 1))
        A = self._arrays
        u = min(max(s - float(A["s0"][j]), 0.0), float(A["length"][j]))
        th0, k0, sg = float(A["th0"][j]), float(A["k0"][j]), float(A["sg"][j])
        x0, y0 = float(A["x0"][j]), float(A["y0"][j])
        kind = int(A["kind"][j])
        if kind == PieceKind.LINE.value:
            x, y = x0 + u * float(A["c0"][j]), y0 + u * float(A["s0dir"][j])
        elif kind == PieceKind.ARC.value:
            half = 0.5 * k0 * u
            chord = 2.0 * math.sin(half) / k0
            x, y = x0 + chord * math.cos(th0 + half), y0 + chord * math.sin(th0 + half)
        else:
            a, sgn = float(A["a"][j]), float(A["sgn"][j])
            S, C = fresnel((u + float(A["w0"][j])) / a)
            dx, dy = a * float(C) - float(A["F0x"][j]), sgn * a * float(S) - float(A["F0y"][j])
            cphi, sphi = float(A["cphi"][j]), float(A["sphi"][j])
            x, y = x0 + cphi * dx - sphi * dy, y0 + sphi * dx + cphi * dy
        return x, y, th0 + k0 * u + 0.5 * sg * u * u, k0 + sg * u, sg

    # -- sampling in time --

    def sample(self, t_s: float) -> ReferenceSample:
        """Return the target at ``t_s`` (clamped to [0, duration_s]): p, v, a, jerk, snap (ENU) and yaw."""
        t = min(max(float(t_s), 0.0), self.duration_s)
        code, s, v, acc, jerk_t = self._law.scalar(t)
        x, y, th, k, sg = self._geometry_scalar(s)
        ct, st = math.cos(th), math.sin(th)
        vT, aT, aN, jT, jN, sT, sN = _frenet(k, sg, v, acc)
        jT += jerk_t  # s''' t: only on the ramps, which lie on straights (module doc)
        z = self.params.altitude_m
        if self.params.yaw_mode is YawMode.ALONG_PATH:
            yaw, yaw_rate, yaw_accel = _wrap(th), v * k, acc * k + v * v * sg
        else:
            yaw, yaw_rate, yaw_accel = self.params.yaw_rad, 0.0, 0.0
        return ReferenceSample(
            t_s=t,
            position_m=np.array([x, y, z]),
            velocity_m_s=np.array([vT * ct, vT * st, 0.0]),
            acceleration_m_s2=np.array([aT * ct - aN * st, aT * st + aN * ct, 0.0]),
            jerk_m_s3=np.array([jT * ct - jN * st, jT * st + jN * ct, 0.0]),
            snap_m_s4=np.array([sT * ct - sN * st, sT * st + sN * ct, 0.0]),
            yaw_rad=yaw,
            yaw_rate_rad_s=yaw_rate,
            yaw_accel_rad_s2=yaw_accel,
            phase=PHASES[code],
        )

    def sample_many(self, t_s: npt.ArrayLike) -> RouteSamples:
        """Return the route sampled at each time of ``t_s`` (shape (N,), clamped to [0, duration_s]).

        Fastest with sorted times (the piece lookup is a binary search per sample).
        """
        t = np.clip(np.atleast_1d(np.asarray(t_s, dtype=np.float64)), 0.0, self.duration_s)
        n = len(t)
        phase, s, v, acc, jerk_t = self._law.vector(t)
        x, y, th, ct, st, k, sg, curved = self._evaluate(s)
        # Vectors are built as (3, N) rows (contiguous writes) and handed out as (N, 3) views.
        position = np.empty((3, n))
        position[0], position[1], position[2] = x, y, self.params.altitude_m
        velocity = np.zeros((3, n))
        np.multiply(v, ct, out=velocity[0])
        np.multiply(v, st, out=velocity[1])
        acceleration = np.zeros((3, n))
        np.multiply(acc, ct, out=acceleration[0])
        np.multiply(acc, st, out=acceleration[1])
        jerk = np.zeros((3, n))
        snap = np.zeros((3, n))
        if self._law.jerk_m_s3 > 0.0:  # s''' t on the ramps (straights)
            np.multiply(jerk_t, ct, out=jerk[0])
            np.multiply(jerk_t, st, out=jerk[1])
        if curved.size:
            # On lines kappa = sigma = 0: p'' = s'' t and no jerk or snap; the rest only where it curves.
            _, _, aN, jT, jN, sT, sN = _frenet(k[curved], sg[curved], v[curved], acc[curved])
            cc, sc = ct[curved], st[curved]
            acceleration[0, curved] -= aN * sc
            acceleration[1, curved] += aN * cc
            jerk[0, curved] += jT * cc - jN * sc
            jerk[1, curved] += jT * sc + jN * cc
            snap[0, curved], snap[1, curved] = sT * cc - sN * sc, sT * sc + sN * cc
        if self.params.yaw_mode is YawMode.ALONG_PATH:
            yaw = th - _TWO_PI * np.floor((th + math.pi) / _TWO_PI)  # [-pi, pi), as _wrap
            yaw_rate, yaw_accel = v * k, acc * k + v * v * sg
        else:
            yaw, yaw_rate, yaw_accel = np.full(n, self.params.yaw_rad), np.zeros(n), np.zeros(n)
        return RouteSamples(
            t_s=t,
            phase=phase,
            arc_length_m=s,
            speed_m_s=v,
            heading_rad=th,
            curvature_1_m=k,
            position_m=position.T,
            velocity_m_s=velocity.T,
            acceleration_m_s2=acceleration.T,
            jerk_m_s3=jerk.T,
            snap_m_s4=snap.T,
            yaw_rad=yaw,
            yaw_rate_rad_s=yaw_rate,
            yaw_accel_rad_s2=yaw_accel,
        )

    def time_at_arc_length(self, s_m: float) -> float:
        """Return the first time (s) at which the target is at arc length ``s_m`` along the route."""
        law = self._law
        s = min(max(s_m, 0.0), self.length_m)
        V, tr = law.speed_m_s, law.ramp_s
        d_r = 0.5 * V * tr
        if tr > 0.0 and s < d_r:
            tau = law.ramp_time_at(s)
        elif tr > 0.0 and s > self.length_m - d_r:
            tau = law.move_s - law.ramp_time_at(self.length_m - s)
        else:
            tau = tr + (s - d_r) / V
        return law.hold_before_s + tau


_Num = float | FloatArray


def _frenet(k: _Num, sg: _Num, v: _Num, a: _Num) -> tuple[_Num, _Num, _Num, _Num, _Num, _Num, _Num]:
    """Return the tangential/normal parts (vT, aT, aN, jT, jN, snapT, snapN) of p' .. p'''' (module doc)."""
    v2 = v * v
    v3 = v2 * v
    v4 = v2 * v2
    kk = k * k
    return (
        v,
        a,
        v2 * k,
        -v3 * kk,
        3.0 * v * a * k + v3 * sg,
        -6.0 * v2 * a * kk - 3.0 * v4 * k * sg,
        3.0 * a * a * k + 6.0 * v2 * a * sg - v4 * kk * k,
    )


# --- planning ----------------------------------------------------------------------------------------


def _check_params(params: RouteParams) -> None:
    """Raise MissionError for non-finite or out-of-range flight parameters."""
    checks: list[tuple[str, float | None, bool]] = [
        ("speed_m_s", params.speed_m_s, True),
        ("max_normal_g", params.max_normal_g, True),
        ("max_normal_jerk_m_s3", params.max_normal_jerk_m_s3, True),
        ("gravity_m_s2", params.gravity_m_s2, True),
        ("accel_m_s2", params.accel_m_s2, False),
        ("ramp_jerk_m_s3", params.ramp_jerk_m_s3, True),
        ("hold_before_s", params.hold_before_s, False),
        ("hold_after_s", params.hold_after_s, False),
    ]
    for name, value, strictly in checks:
        if value is None:
            continue
        if not math.isfinite(value):
            raise MissionError(f"{name}: must be a finite number, got {value}")
        if (strictly and value <= 0.0) or value < 0.0:
            raise MissionError(f"{name}: must be {'> 0' if strictly else '>= 0'}, got {value:g}")
    for name, value in (("altitude_m", params.altitude_m), ("yaw_rad", params.yaw_rad)):
        if not math.isfinite(value):
            raise MissionError(f"{name}: must be a finite number, got {value}")


def _check_points(points: FloatArray) -> None:
    """Raise MissionError for too few, non-finite or repeated consecutive points."""
    if points.ndim != 2 or points.shape[1] != 2:
        raise MissionError(f"points: expected a list of [x, y] pairs, got an array of shape {points.shape}")
    if len(points) < 2:
        raise MissionError(f"points: a route needs at least 2 points, got {len(points)}")
    bad = np.nonzero(~np.all(np.isfinite(points), axis=1))[0]
    if len(bad):
        i = int(bad[0])
        raise MissionError(f"points[{i}]: must be finite numbers, got {_fmt_xy(points[i])}")
    gaps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    same = np.nonzero(gaps < MIN_POINT_SEPARATION_M)[0]
    if len(same):
        i = int(same[0])
        raise MissionError(
            f"points[{i + 1}] {_fmt_xy(points[i + 1])} repeats points[{i}]: consecutive points must be at "
            f"least {MIN_POINT_SEPARATION_M:g} m apart"
        )


def _shapes(deflection: FloatArray, speed: float, normal_g: float, params: RouteParams) -> CornerShape:
    V = speed
    kappa_lim = normal_g * params.gravity_m_s2 / (V * V)
    j = params.max_normal_jerk_m_s3
    return corner_shape(deflection, kappa_lim, None if j is None else j / V**3)


def _largest(fits: Callable[[float], bool], lo: float, hi: float) -> float:
    """Return the largest x in [lo, hi] with fits(x), for fits true at lo and monotone (bisection)."""
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if fits(mid):
            lo = mid
        else:
            hi = mid
    return lo


def _segment_problem(
    i: int,
    points: FloatArray,
    seg_len: FloatArray,
    deflection: FloatArray,
    shape: CornerShape,
    params: RouteParams,
) -> str | None:
    """Return why segment i (points[i] -> points[i+1]) cannot hold its corners and ramps, or None."""
    last = len(points) - 2
    length = float(seg_len[i])
    # Corner c (at points[c], 1 <= c <= N-2) is entry c - 1 of the corner arrays.
    ends = [c for c in (i, i + 1) if 1 <= c <= last]

    def need(speed: float, normal_g: float, accel: float | None, jerk: float | None = -1.0) -> float:
        """Return the length the segment needs (``jerk`` -1: the mission's normal-jerk limit)."""
        corner = params if jerk == -1.0 else replace(params, max_normal_jerk_m_s3=jerk)
        sh = _shapes(deflection, speed, normal_g, corner) if ends else None
        total = sum(float(sh.setback_m[c - 1]) for c in ends) if sh is not None else 0.0
        if accel is not None and accel > 0.0:
            ramp = RouteParams(speed, normal_g, 0.0, accel_m_s2=accel, ramp_jerk_m_s3=params.ramp_jerk_m_s3)
            total += (int(i == 0) + int(i == last)) * ramp.ramp_distance_m
        return total

    V, n, acc = params.speed_m_s, params.max_normal_g, params.accel_m_s2
    needed = sum(float(shape.setback_m[c - 1]) for c in ends) + (int(i == 0) + int(i == last)) * (
        params.ramp_distance_m
    )
    if needed <= length + FIT_TOLERANCE_M:
        return None
    parts = [f"corner at points[{c}] sets back {float(shape.setback_m[c - 1]):.4g} m" for c in ends]
    if params.ramped and i == 0:
        parts.append(f"start ramp {params.ramp_distance_m:.4g} m")
    if params.ramped and i == last:
        parts.append(f"stop ramp {params.ramp_distance_m:.4g} m")
    hints = []
    v_max = _largest(lambda v: need(v, n, acc) <= length, 0.0, V)
    hints.append(f"speed_m_s <= {v_max:.4g}")
    if ends:
        g_top = 100.0
        if need(V, g_top, acc) <= length:
            g_min = 1.0 / _largest(lambda inv: need(V, 1.0 / inv, acc) <= length, 1.0 / g_top, 1.0 / n)
            hints.append(f"max_normal_g >= {g_min:.4g}")
        else:
            hints.append("no max_normal_g fits at this speed")
        jn = params.max_normal_jerk_m_s3
        if jn is not None and need(V, n, acc, None) <= length:
            # A corner with a higher jerk limit sets back less, down to what n alone allows.
            j_min = 1.0 / _largest(lambda inv: need(V, n, acc, 1.0 / inv) <= length, 0.0, 1.0 / jn)
            hints.append(f"max_normal_jerk_m_s3 >= {j_min:.4g}")
    if params.ramped and i in (0, last):
        room = length - need(V, n, None)
        ramps = int(i == 0) + int(i == last)
        jr = params.ramp_jerk_m_s3

        def ramps_m(accel: float, jerk: float | None) -> float:
            return ramps * RouteParams(V, n, 0.0, accel_m_s2=accel, ramp_jerk_m_s3=jerk).ramp_distance_m

        # A ramp shortens with a larger acceleration, down to what its jerk allows (V sqrt(V / j)).
        if room > 0.0 and ramps_m(1e12, jr) < room:
            a_min = 1.0 / _largest(lambda inv: ramps_m(1.0 / inv, jr) <= room, 0.0, 1e9)
            hints.append(f"accel_m_s2 >= {a_min:.4g}")
        if room > 0.0 and jr is not None and acc is not None and ramps_m(acc, None) < room:
            j_min = 1.0 / _largest(lambda inv: ramps_m(acc, 1.0 / inv) <= room, 0.0, 1.0 / jr)
            hints.append(f"ramp_jerk_m_s3 >= {j_min:.4g}")
    hints.append(f"a segment of at least {needed:.4g} m")
    return (
        f"segment points[{i}] {_fmt_xy(points[i])} -> points[{i + 1}] {_fmt_xy(points[i + 1])} is "
        f"{length:.4g} m long but needs {needed:.4g} m ({', '.join(parts)}); it would fit with "
        + ", or ".join(hints)
    )


def plan_route(points_m: npt.ArrayLike, params: RouteParams) -> Route:
    """Return the route through ``points_m`` ((N, 2) ENU m, N >= 2) flown with ``params``.

    Raises MissionError naming the point, corner or segment and what would fit when the route is infeasible:
    too few, non-finite or repeated points, a reversal (deflection above MAX_DEFLECTION_DEG), segments too
    short for the set-backs of their corners and the ramps, or flight parameters <= 0.
    """
    _check_params(params)
    P = np.array(points_m, dtype=np.float64)
    if P.ndim == 1 and P.size == 0:
        P = P.reshape(0, 2)
    _check_points(P)
    seg = np.diff(P, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    d = seg / seg_len[:, None]
    cross = d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]
    dot = np.einsum("ij,ij->i", d[:-1], d[1:])
    signed = np.arctan2(cross, dot)  # signed deflection at points[1..N-2]
    deflection = np.abs(signed)
    too_sharp = np.nonzero(deflection > math.radians(MAX_DEFLECTION_DEG))[0]
    if len(too_sharp):
        c = int(too_sharp[0]) + 1
        raise MissionError(
            f"corner at points[{c}] {_fmt_xy(P[c])}: deflection {math.degrees(deflection[c - 1]):.1f} deg "
            f"is a reversal; at most {MAX_DEFLECTION_DEG:g} deg can be planned (add a point beside it to "
            "turn in two corners)"
        )
    shape = _shapes(deflection, params.speed_m_s, params.max_normal_g, params)
    problems = [
        p
        for i in range(len(seg_len))
        if (p := _segment_problem(i, P, seg_len, deflection, shape, params)) is not None
    ]
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        raise MissionError("; ".join(problems[:3]) + more)
    return _build(P, d, seg_len, signed, shape, params)


def _build(
    P: FloatArray,
    d: FloatArray,
    seg_len: FloatArray,
    signed: FloatArray,
    shape: CornerShape,
    params: RouteParams,
) -> Route:
    """Return the Route from feasible, checked geometry."""
    V = params.speed_m_s
    n_seg = len(seg_len)
    setback = np.concatenate([[0.0], shape.setback_m, [0.0]])  # per point
    pieces: list[Piece] = []
    corners: list[Corner] = []
    s = 0.0
    heading = math.atan2(d[0, 1], d[0, 0])
    for i in range(n_seg):
        if i > 0:
            heading = _unwrap_near(math.atan2(d[i, 1], d[i, 0]), heading)
        start = P[i] + setback[i] * d[i]
        line_len = float(seg_len[i] - setback[i] - setback[i + 1])
        if line_len > 0.0:
            pieces.append(
                Piece(PieceKind.LINE, s, line_len, (float(start[0]), float(start[1])), heading, 0.0, 0.0)
            )
            s += max(line_len, 0.0)
        if i + 1 > n_seg - 1:
            break
        c = i  # corner at points[i + 1]
        D = float(shape.deflection_rad[c])
        turn = 0 if D == 0.0 else (1 if signed[c] > 0 else -1)
        Ls, La = float(shape.spiral_length_m[c]), float(shape.arc_length_m[c])
        kp, sg = float(shape.peak_curvature_1_m[c]), float(shape.sharpness_1_m2[c])
        vertex = P[i + 1]
        c_start = s
        if turn != 0:
            entry = vertex - setback[i + 1] * d[i]
            xs, ys = float(shape.spiral_end_x_m[c]), float(shape.spiral_end_y_m[c])
            ch, sh = math.cos(heading), math.sin(heading)
            pieces.append(
                Piece(PieceKind.CLOTHOID, s, Ls, (float(entry[0]), float(entry[1])), heading, 0.0, turn * sg)
            )
            # End of the entry clothoid: its local end point, mirrored for a right turn, rotated.
            ax, ay = float(entry[0]) + ch * xs - sh * turn * ys, float(entry[1]) + sh * xs + ch * turn * ys
            th = heading + turn * 0.5 * kp * Ls
            s += Ls
            if La > 0.0:
                pieces.append(Piece(PieceKind.ARC, s, La, (ax, ay), th, turn * kp, 0.0))
                half = 0.5 * kp * La
                chord = 2.0 * math.sin(half) / kp
                ax, ay = ax + chord * math.cos(th + turn * half), ay + chord * math.sin(th + turn * half)
                th += turn * kp * La
                s += La
            pieces.append(Piece(PieceKind.CLOTHOID, s, Ls, (ax, ay), th, turn * kp, -turn * sg))
            s += Ls
        jerk_n = V**3 * sg
        corners.append(
            Corner(
                point_index=i + 1,
                vertex_m=(float(vertex[0]), float(vertex[1])),
                deflection_rad=D,
                turn=turn,
                kind="straight" if turn == 0 else ("clothoid-arc-clothoid" if La > 0.0 else "pair"),
                setback_m=float(setback[i + 1]),
                corner_cut_m=float(shape.corner_cut_m[c]),
                spiral_length_m=Ls,
                arc_length_m=La,
                peak_curvature_1_m=kp,
                sharpness_1_m2=sg,
                peak_normal_accel_m_s2=V * V * kp,
                peak_normal_jerk_m_s3=jerk_n,
                peak_jerk_m_s3=V**3 * math.sqrt(kp**4 + sg * sg),
                start_s_m=c_start,
                mid_s_m=0.5 * (c_start + s),
                end_s_m=s,
            )
        )
    if not pieces:  # cannot happen for checked points, kept for the invariant "at least one piece"
        pieces.append(Piece(PieceKind.LINE, 0.0, 0.0, (float(P[0, 0]), float(P[0, 1])), heading, 0.0, 0.0))
    length = s
    ramp_s = params.ramp_time_s
    move_s = length / V + ramp_s  # two ramps each cost half their time over cruising at V
    jerk = params.ramp_jerk_m_s3
    law = _TimeLaw(
        hold_before_s=params.hold_before_s,
        move_s=move_s,
        ramp_s=ramp_s,
        accel_m_s2=params.ramp_peak_accel_m_s2,
        speed_m_s=V,
        length_m=length,
        jerk_m_s3=jerk if params.ramped and jerk is not None else 0.0,
    )
    return Route(
        params=params,
        points_m=P,
        corners=tuple(corners),
        pieces=tuple(pieces),
        length_m=length,
        move_s=move_s,
        duration_s=params.hold_before_s + move_s + params.hold_after_s,
        _law=law,
        _arrays=_piece_arrays(pieces),
        _starts=[p.start_s_m for p in pieces],
    )


def _unwrap_near(angle: float, reference: float) -> float:
    """Return ``angle`` + 2 pi k closest to ``reference``."""
    return angle + _TWO_PI * round((reference - angle) / _TWO_PI)


def _piece_arrays(pieces: list[Piece]) -> dict[str, FloatArray]:
    """Return the per-piece constants of the evaluation kernels as arrays (clothoids in standard form).

    A clothoid with curvature ``k0 + sg u`` is the standard one ``exp(i sg w^2 / 2)`` with ``w = u + k0/sg``,
    rotated by ``phi = th0 - k0^2 / (2 sg)``: ``p(u) = p0 + R(phi) (F(u + w0) - F(w0))``,
    ``F(w) = a (C(w/a), sign(sg) S(w/a))``, ``a = sqrt(pi / |sg|)``.
    """
    n = len(pieces)
    A = {
        name: np.zeros(n)
        for name in (
            "s0", "length", "x0", "y0", "th0", "k0", "sg", "kind", "c0", "s0dir",
            "a", "sgn", "w0", "F0x", "F0y", "cphi", "sphi",
        )
    }  # fmt: skip
    A["kind"] = np.zeros(n, dtype=np.int8)
    for j, p in enumerate(pieces):
        A["s0"][j], A["length"][j] = p.start_s_m, p.length_m
        A["x0"][j], A["y0"][j] = p.start_xy_m
        A["th0"][j], A["k0"][j], A["sg"][j] = p.start_heading_rad, p.start_curvature_1_m, p.sharpness_1_m2
        A["kind"][j] = p.kind.value
        A["c0"][j], A["s0dir"][j] = math.cos(p.start_heading_rad), math.sin(p.start_heading_rad)
        if p.kind is PieceKind.CLOTHOID:
            sg, k0 = p.sharpness_1_m2, p.start_curvature_1_m
            a = math.sqrt(math.pi / abs(sg))
            sgn = math.copysign(1.0, sg)
            w0 = k0 / sg
            S0, C0 = fresnel(w0 / a)
            phi = p.start_heading_rad - k0 * k0 / (2.0 * sg)
            A["a"][j], A["sgn"][j], A["w0"][j] = a, sgn, w0
            A["F0x"][j], A["F0y"][j] = a * float(C0), sgn * a * float(S0)
            A["cphi"][j], A["sphi"][j] = math.cos(phi), math.sin(phi)
    return A


__all__ = [
    "MAX_DEFLECTION_DEG",
    "PHASES",
    "STRAIGHT_THROUGH_RAD",
    "Corner",
    "Piece",
    "PieceKind",
    "Route",
    "RouteParams",
    "RouteSamples",
    "YawMode",
    "plan_route",
]
