"""The Euler-spiral route planner: geometry, timing and exact derivatives (properties on random polygons)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import quad

from companion.errors import MissionError
from companion.planning.euler_spiral import clothoid_point, corner_shape
from companion.planning.reference import Phase, ReferenceTrajectory
from companion.planning.route import (
    PieceKind,
    Route,
    RouteParams,
    YawMode,
    plan_route,
)

FloatArray = npt.NDArray[np.float64]
G = 9.80665
ROUTE_A = [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (0.0, 0.0)]


@st.composite
def feasible_routes(draw: st.DrawFn) -> Route:
    """A random polygon (2-7 points, turns up to 170 deg) scaled so that every segment fits its corners."""
    n = draw(st.integers(2, 7))
    speed = draw(st.floats(0.1, 2.0))
    normal_g = draw(st.floats(0.05, 1.0))
    jerk = draw(st.one_of(st.none(), st.floats(0.2, 50.0)))
    accel = draw(st.one_of(st.none(), st.just(0.0), st.floats(0.2, 3.0)))
    ramp_jerk = draw(st.one_of(st.none(), st.floats(0.2, 20.0)))
    yaw = draw(st.sampled_from([YawMode.FIXED, YawMode.ALONG_PATH]))
    params = RouteParams(
        speed_m_s=speed,
        max_normal_g=normal_g,
        altitude_m=draw(st.floats(0.5, 3.0)),
        max_normal_jerk_m_s3=jerk,
        accel_m_s2=accel,
        ramp_jerk_m_s3=ramp_jerk,
        hold_before_s=draw(st.floats(0.0, 3.0)),
        hold_after_s=draw(st.floats(0.0, 3.0)),
        yaw_mode=yaw,
        yaw_rad=draw(st.floats(-3.0, 3.0)),
    )
    turns = [draw(st.floats(-170.0, 170.0)) for _ in range(n - 2)]
    rel = np.array([draw(st.floats(1.0, 3.0)) for _ in range(n - 1)])
    heading0 = draw(st.floats(-math.pi, math.pi))
    shape = corner_shape(np.radians(np.abs(turns)), params.curvature_limit_1_m, params.sharpness_limit_1_m2)
    setback = np.concatenate([[0.0], shape.setback_m, [0.0]])
    need = setback[:-1] + setback[1:]
    need[0] += params.ramp_distance_m
    need[-1] += params.ramp_distance_m
    # Exactly full segments (factor 1: no straight left between two corners) are part of the domain.
    factor = draw(st.one_of(st.just(1.0), st.floats(1.0, 2.0)))
    scale = max(float(np.max(need / rel)), 0.05) * factor * (1.0 + 1e-12)
    headings = heading0 + np.concatenate([[0.0], np.cumsum(np.radians(turns))])
    steps = (rel * scale)[:, None] * np.stack([np.cos(headings), np.sin(headings)], axis=1)
    origin = np.array([draw(st.floats(-10.0, 10.0)), draw(st.floats(-10.0, 10.0))])
    points = origin + np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])
    return plan_route(points, params)


def route_a(**kw: object) -> Route:
    params: dict[str, object] = {
        "speed_m_s": 0.4,
        "max_normal_g": 0.3,
        "altitude_m": 1.0,
        "accel_m_s2": 0.5,
        "hold_before_s": 3.0,
        "hold_after_s": 3.0,
    }
    params.update(kw)
    return plan_route(ROUTE_A, RouteParams(**params))  # type: ignore[arg-type]


def boundary_times(route: Route) -> FloatArray:
    """Times at which some derivative of the reference jumps (piece ends, ramp switches, route ends)."""
    p = route.params
    law_t = [p.hold_before_s, p.hold_before_s + route.move_s]
    ramp = p.ramp_time_s
    law_t += [law_t[0] + ramp, law_t[1] - ramp]
    if p.ramp_jerk_m_s3 is not None:  # the S-curve's jerk switches
        t1 = p.ramp_peak_accel_m_s2 / p.ramp_jerk_m_s3
        law_t += [law_t[0] + t1, law_t[0] + ramp - t1, law_t[1] - t1, law_t[1] - ramp + t1]
    piece_t = [route.time_at_arc_length(p.start_s_m) for p in route.pieces]
    return np.array(law_t + piece_t)


def smooth_times(route: Route, rng: np.random.Generator, margin_s: float, count: int = 40) -> FloatArray:
    """Random times during the route at least ``margin_s`` from any boundary time."""
    start = route.params.hold_before_s
    t = rng.uniform(start, start + route.move_s, size=20 * count)
    bounds = boundary_times(route)
    ok = np.min(np.abs(t[:, None] - bounds[None, :]), axis=1) > margin_s
    return t[ok][:count]


# --- Protocol and basic facts ---------------------------------------------------------------------


def test_that_a_route_is_a_reference_trajectory_with_holds_and_phases() -> None:
    route: ReferenceTrajectory = route_a()
    assert route.sample(0.0).phase is Phase.HOLD_BEFORE
    assert route.sample(2.999).phase is Phase.HOLD_BEFORE
    assert route.sample(3.0).phase is Phase.ROUTE
    assert route.sample(route.duration_s - 3.0 - 1e-6).phase is Phase.ROUTE
    assert route.sample(route.duration_s - 2.999).phase is Phase.HOLD_AFTER
    np.testing.assert_allclose(route.sample(-5.0).position_m, [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(route.sample(1e9).position_m, [0.0, 0.0, 1.0], atol=1e-12)
    held = route.sample(1.0)
    for vec in (held.velocity_m_s, held.acceleration_m_s2, held.jerk_m_s3, held.snap_m_s4):
        assert np.all(vec == 0.0)


def test_that_route_a_has_the_expected_corners() -> None:
    route = route_a()
    assert [c.point_index for c in route.corners] == [1, 2, 3]
    kappa_lim = 0.3 * G / 0.4**2
    for c in route.corners:
        assert c.kind == "pair" and c.turn == 1
        assert c.deflection_rad == pytest.approx(math.pi / 2, abs=1e-15)
        assert c.peak_curvature_1_m == pytest.approx(kappa_lim, rel=1e-12)
        assert c.spiral_length_m == pytest.approx((math.pi / 2) / kappa_lim, rel=1e-12)
        assert c.peak_normal_accel_m_s2 == pytest.approx(0.3 * G, rel=1e-12)
    # Four straights of 2 m, each corner replacing 2T of lines by its curve.
    c = route.corners[0]
    assert route.length_m == pytest.approx(8.0 - 3 * (2 * c.setback_m - c.length_m), abs=1e-12)


def test_that_the_scalar_and_vectorised_samples_agree() -> None:
    route = route_a(yaw_mode=YawMode.ALONG_PATH, max_normal_jerk_m_s3=3.0)
    t = np.linspace(-1.0, route.duration_s + 1.0, 997)
    many = route.sample_many(t)
    for k in range(0, len(t), 7):
        one = route.sample(float(t[k]))
        assert one.phase.value == ("hold_before", "route", "hold_after")[many.phase[k]]
        for name in ("position_m", "velocity_m_s", "acceleration_m_s2", "jerk_m_s3", "snap_m_s4"):
            np.testing.assert_allclose(getattr(one, name), getattr(many, name)[k], rtol=1e-12, atol=1e-12)
        assert one.yaw_rad == pytest.approx(float(many.yaw_rad[k]), abs=1e-12)
        assert one.yaw_rate_rad_s == pytest.approx(float(many.yaw_rate_rad_s[k]), abs=1e-12)
        assert one.yaw_accel_rad_s2 == pytest.approx(float(many.yaw_accel_rad_s2[k]), abs=1e-12)


# --- geometry properties ----------------------------------------------------------------------------


@given(feasible_routes())
def test_that_curvature_is_continuous_and_piecewise_linear_in_arc_length(route: Route) -> None:
    starts = np.array([p.start_s_m for p in route.pieces])
    assert route.pieces[0].start_curvature_1_m == 0.0
    # G0, G1, G2 at every joint: the end of piece j equals the start of piece j + 1.
    for j in range(1, len(route.pieces)):
        before = np.nextafter(starts[j], -np.inf)
        xy0, th0, k0, _ = route.geometry_at([before])
        xy1, th1, k1, _ = route.geometry_at([starts[j]])
        assert np.linalg.norm(xy0 - xy1) < 1e-9
        assert abs(th0[0] - th1[0]) < 1e-9
        # One ulp of arc length before the joint the curvature still differs by sigma * ulp.
        sigma = abs(route.pieces[j - 1].sharpness_1_m2)
        assert abs(k0[0] - k1[0]) < 1e-9 * max(1.0, abs(k1[0])) + 4 * sigma * np.spacing(starts[j])
    xy_end, _, k_end, _ = route.geometry_at([route.length_m])
    assert abs(k_end[0]) < 1e-9
    np.testing.assert_allclose(xy_end[0], route.points_m[-1], atol=1e-9)
    # Linear within each piece: second differences vanish, and the slope is the piece's sharpness.
    for p in route.pieces:
        if p.length_m <= 0.0:
            continue
        s = p.start_s_m + np.linspace(0.0, p.length_m, 9)
        _, _, k, _ = route.geometry_at(s)
        # u = s - s0 carries the rounding of s: sigma * ulp(s) of curvature noise on very sharp clothoids.
        noise = 8 * abs(p.sharpness_1_m2) * float(np.spacing(s[-1]))
        assert np.all(np.abs(np.diff(k, 2)) < 1e-9 * max(1.0, float(np.max(np.abs(k)))) + noise)
        slope = np.diff(k) / np.diff(s)
        np.testing.assert_allclose(
            slope, p.sharpness_1_m2, rtol=1e-6, atol=1e-6 + noise / float(np.min(np.diff(s)))
        )
        if p.kind is PieceKind.LINE:
            assert np.all(k == 0.0)


@given(feasible_routes())
def test_that_the_reported_curvature_is_the_curvature_of_the_positions(route: Route) -> None:
    for p in route.pieces:
        if p.length_m < 1e-2:
            continue  # finite differences of shorter pieces drown in rounding
        s = p.start_s_m + p.length_m * np.array([0.25, 0.5, 0.75])
        h = 1e-3 * p.length_m
        xy_m, _, _, _ = route.geometry_at(s - h)
        xy_0, _, k, _ = route.geometry_at(s)
        xy_p, _, _, _ = route.geometry_at(s + h)
        d1 = (xy_p - xy_m) / (2 * h)
        d2 = (xy_p - 2 * xy_0 + xy_m) / (h * h)
        kappa_fd = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
        np.testing.assert_allclose(kappa_fd, k, rtol=1e-4, atol=1e-4 * max(1.0, float(np.max(np.abs(k)))))


@given(feasible_routes())
def test_that_straight_parts_lie_on_the_input_lines(route: Route) -> None:
    P = route.points_m
    for p in route.pieces:
        if p.kind is not PieceKind.LINE:
            continue
        s = p.start_s_m + np.linspace(0.0, p.length_m, 5)
        xy, _, _, _ = route.geometry_at(s)
        # The segment this line belongs to: the one whose line it is closest to (then check it is on it).
        dists = []
        for i in range(len(P) - 1):
            a, b = P[i], P[i + 1]
            d = (b - a) / np.linalg.norm(b - a)
            rel = xy - a
            along = rel @ d
            off = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0])
            inside = np.all(along >= -1e-9) and np.all(along <= np.linalg.norm(b - a) + 1e-9)
            dists.append(float(np.max(off)) if inside else math.inf)
        assert min(dists) < 1e-9


@given(feasible_routes())
def test_that_each_corner_passes_at_exactly_its_corner_cut(route: Route) -> None:
    for c in route.corners:
        vertex = np.array(c.vertex_m)
        xy_mid, _, _, _ = route.geometry_at([c.mid_s_m])
        assert np.linalg.norm(xy_mid[0] - vertex) == pytest.approx(c.corner_cut_m, abs=1e-9)
        if c.turn == 0:
            continue
        s = np.linspace(c.start_s_m, c.end_s_m, 401)
        xy, _, _, _ = route.geometry_at(s)
        assert float(np.min(np.linalg.norm(xy - vertex, axis=1))) >= c.corner_cut_m - 1e-9
        # The curve's ends are the tangent points, set back T from the vertex along the input lines.
        P = route.points_m
        d_in = (vertex - P[c.point_index - 1]) / np.linalg.norm(vertex - P[c.point_index - 1])
        d_out = (P[c.point_index + 1] - vertex) / np.linalg.norm(P[c.point_index + 1] - vertex)
        ends, _, _, _ = route.geometry_at([c.start_s_m, c.end_s_m])
        np.testing.assert_allclose(ends[0], vertex - c.setback_m * d_in, atol=1e-9)
        np.testing.assert_allclose(ends[1], vertex + c.setback_m * d_out, atol=1e-9)


def test_that_the_clothoid_geometry_matches_numerical_integration_of_the_curvature() -> None:
    rng = np.random.default_rng(7)
    for _ in range(12):
        D = rng.uniform(0.05, math.radians(170.0))
        kappa_lim = rng.uniform(0.5, 25.0)
        sigma_lim = None if rng.uniform() < 0.3 else rng.uniform(0.5, 400.0)
        sh = corner_shape([D], kappa_lim, sigma_lim)
        Ls, La, kp = float(sh.spiral_length_m[0]), float(sh.arc_length_m[0]), float(sh.peak_curvature_1_m[0])
        sg = kp / Ls

        # The corner's curvature as a function of arc length, its heading the integral (a polynomial).
        def heading(s: float, Ls: float = Ls, La: float = La, kp: float = kp, sg: float = sg) -> float:
            if s <= Ls:
                return 0.5 * sg * s * s
            if s <= Ls + La:
                return 0.5 * kp * Ls + kp * (s - Ls)
            r = 2 * Ls + La - s
            return 0.5 * kp * Ls + kp * La + (0.5 * kp * Ls - 0.5 * sg * r * r)

        def integrate(f: object, a: float, b: float) -> float:
            value, _ = quad(f, a, b, epsabs=1e-12, epsrel=1e-12, limit=200)
            return float(value)

        knots = [0.0, Ls, Ls + La, 2 * Ls + La]
        x = y = 0.0
        for a, b in itertools.pairwise(knots):
            if b > a:
                x += integrate(lambda s: math.cos(heading(s)), a, b)
                y += integrate(lambda s: math.sin(heading(s)), a, b)
        xs = integrate(lambda s: math.cos(heading(s)), 0.0, Ls)
        ys = integrate(lambda s: math.sin(heading(s)), 0.0, Ls)
        assert float(sh.spiral_end_x_m[0]) == pytest.approx(xs, abs=1e-9)
        assert float(sh.spiral_end_y_m[0]) == pytest.approx(ys, abs=1e-9)
        cx, cy = clothoid_point(Ls, sg)
        assert float(cx) == pytest.approx(xs, abs=1e-9) and float(cy) == pytest.approx(ys, abs=1e-9)
        # The curve ends on the outgoing line, T from the vertex (T, 0): at vertex + T (cos D, sin D).
        T = float(sh.setback_m[0])
        assert x == pytest.approx(T + T * math.cos(D), abs=1e-9)
        assert y == pytest.approx(T * math.sin(D), abs=1e-9)
        # The midpoint of the curve is E from the vertex.
        xm = integrate(lambda s: math.cos(heading(s)), 0.0, Ls + 0.5 * La)
        ym = integrate(lambda s: math.sin(heading(s)), 0.0, Ls + 0.5 * La)
        assert math.hypot(xm - T, ym) == pytest.approx(float(sh.corner_cut_m[0]), abs=1e-9)

        # And the planned route's pieces agree with the same integral.
        route = plan_route(
            [(-5.0, 0.0), (0.0, 0.0), (5 * math.cos(D), 5 * math.sin(D))],
            RouteParams(speed_m_s=1.0, max_normal_g=kappa_lim / G, altitude_m=1.0,
                        max_normal_jerk_m_s3=sigma_lim),
        )  # fmt: skip
        c = route.corners[0]
        s_local = np.linspace(0.0, c.length_m, 7)
        xy, _, _, _ = route.geometry_at(c.start_s_m + s_local)
        for k, sl in enumerate(s_local):
            ex = -T + sum(
                integrate(lambda s: math.cos(heading(s)), a, min(b, sl))
                for a, b in itertools.pairwise(knots)
                if sl > a
            )
            ey = sum(
                integrate(lambda s: math.sin(heading(s)), a, min(b, sl))
                for a, b in itertools.pairwise(knots)
                if sl > a
            )
            np.testing.assert_allclose(xy[k], [ex, ey], atol=1e-9)


def test_that_the_corner_shapes_follow_the_curvature_and_jerk_limits() -> None:
    kappa_lim, sigma_lim = 10.0, 50.0
    D = np.radians([0.0, 1.0, 20.0, 90.0, 170.0])
    free = corner_shape(D, kappa_lim)
    np.testing.assert_allclose(free.peak_curvature_1_m[1:], kappa_lim)
    np.testing.assert_allclose(free.spiral_length_m[1:], D[1:] / kappa_lim)
    assert np.all(free.arc_length_m == 0.0) and free.setback_m[0] == 0.0
    lim = corner_shape(D, kappa_lim, sigma_lim)
    # sqrt(D sigma_lim) <= kappa_lim for D <= kappa_lim^2 / sigma_lim = 2 rad: pairs at the jerk limit.
    pair = kappa_lim**2 / sigma_lim >= D
    np.testing.assert_allclose(lim.sharpness_1_m2[1:], sigma_lim)
    np.testing.assert_allclose(lim.spiral_length_m[pair][1:], np.sqrt(D[pair][1:] / sigma_lim))
    assert not np.any(lim.has_arc[pair])
    assert lim.has_arc[-1]
    assert lim.peak_curvature_1_m[-1] == kappa_lim
    assert lim.spiral_length_m[-1] == pytest.approx(kappa_lim / sigma_lim)
    assert lim.arc_length_m[-1] == pytest.approx((D[-1] - kappa_lim**2 / sigma_lim) / kappa_lim)
    # Where the free pair is sharper than the limit, the limited corner is longer; where it is gentler
    # (wide turns: sigma = kappa_lim^2 / D), the limited corner uses the allowed jerk and a circular arc.
    sharper = free.sharpness_1_m2 > sigma_lim
    assert np.all(lim.setback_m[sharper] > free.setback_m[sharper])
    assert np.all(lim.sharpness_1_m2 <= sigma_lim * (1 + 1e-12))


# --- dynamics properties ------------------------------------------------------------------------------


@given(feasible_routes())
def test_that_the_normal_acceleration_never_exceeds_n_g(route: Route) -> None:
    t = np.linspace(0.0, route.duration_s, 3001)
    t = np.concatenate([t, [route.time_at_arc_length(c.mid_s_m) for c in route.corners]])
    m = route.sample_many(t)
    speed = np.linalg.norm(m.velocity_m_s, axis=1)
    moving = speed > 1e-9
    tangent = m.velocity_m_s[moving] / speed[moving, None]
    a = m.acceleration_m_s2[moving]
    a_normal = np.linalg.norm(a - np.einsum("ij,ij->i", a, tangent)[:, None] * tangent, axis=1)
    assert np.all(a_normal <= route.params.max_normal_g * G + 1e-9)
    jerk_limit = route.params.max_normal_jerk_m_s3
    for c in route.corners:
        assert c.peak_normal_accel_m_s2 <= route.params.max_normal_g * G + 1e-9
        if jerk_limit is not None:
            assert c.peak_normal_jerk_m_s3 <= jerk_limit * (1 + 1e-9)


@given(feasible_routes())
def test_that_the_speed_is_v_on_the_route_outside_the_ramps(route: Route) -> None:
    p = route.params
    t = np.linspace(0.0, route.duration_s, 4001)
    m = route.sample_many(t)
    speed = np.linalg.norm(m.velocity_m_s, axis=1)
    start, stop = p.hold_before_s, p.hold_before_s + route.move_s
    cruise = (t >= start + p.ramp_time_s) & (t < stop - p.ramp_time_s)
    np.testing.assert_allclose(speed[cruise], p.speed_m_s, rtol=1e-12)
    assert np.all(speed[(t < start) | (t >= stop)] == 0.0)
    ramps = ~cruise & (m.phase == 1)
    assert np.all(speed[ramps] <= p.speed_m_s * (1 + 1e-12))
    assert (
        np.all(m.phase[t < start] == 0) and np.all(m.phase[cruise] == 1) and np.all(m.phase[t >= stop] == 2)
    )


@given(feasible_routes())
def test_that_the_duration_is_the_length_over_v_plus_the_ramp_terms(route: Route) -> None:
    p = route.params
    ramp = 0.0
    if p.accel_m_s2:  # V / a, and a / j more on an S-curve whose acceleration reaches a = min(a, sqrt(V j))
        j = p.ramp_jerk_m_s3
        a = p.accel_m_s2 if j is None else min(p.accel_m_s2, math.sqrt(p.speed_m_s * j))
        ramp = p.speed_m_s / a + (0.0 if j is None else a / j)
    assert route.move_s == pytest.approx(route.length_m / p.speed_m_s + ramp, rel=1e-12)
    assert route.duration_s == pytest.approx(p.hold_before_s + route.move_s + p.hold_after_s, rel=1e-12)
    end = route.sample(p.hold_before_s + route.move_s)
    np.testing.assert_allclose(end.position_m[:2], route.points_m[-1], atol=1e-9)
    assert end.position_m[2] == p.altitude_m
    # The arc length travelled is the integral of the speed.
    t = np.linspace(0.0, route.duration_s, 20001)
    m = route.sample_many(t)
    speed = np.linalg.norm(m.velocity_m_s, axis=1)
    travelled = float(np.sum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t)))
    # The trapezoid rule misses up to one sample interval of a speed step (the paper's 0 -> V) at each end.
    step_error = 2.0 * p.speed_m_s * (t[1] - t[0])
    assert travelled == pytest.approx(route.length_m, rel=1e-3, abs=step_error + 1e-6)


@given(feasible_routes(), st.integers(0, 2**32 - 1))
def test_that_finite_differences_of_the_samples_agree_with_the_exact_derivatives(
    route: Route, seed: int
) -> None:
    h = 1e-5 * max(1.0, route.move_s) / max(1.0, route.params.speed_m_s)
    t = smooth_times(route, np.random.default_rng(seed), margin_s=4 * h)
    if len(t) == 0:
        return
    lo, mid, hi = (route.sample_many(t + k * h) for k in (-1, 0, 1))
    pairs = [
        ("position_m", "velocity_m_s"),
        ("velocity_m_s", "acceleration_m_s2"),
        ("acceleration_m_s2", "jerk_m_s3"),
        ("jerk_m_s3", "snap_m_s4"),
    ]
    for low, high in pairs:
        fd = (getattr(hi, low) - getattr(lo, low)) / (2 * h)
        exact = getattr(mid, high)
        scale = max(1.0, float(np.max(np.abs(exact))))
        np.testing.assert_allclose(fd, exact, rtol=0, atol=2e-5 * scale, err_msg=f"d/dt {low} vs {high}")
    # Second differences of p itself give the acceleration too.
    fd2 = (hi.position_m - 2 * mid.position_m + lo.position_m) / (h * h)
    scale = max(1.0, float(np.max(np.abs(mid.acceleration_m_s2))))
    np.testing.assert_allclose(fd2, mid.acceleration_m_s2, rtol=0, atol=2e-3 * scale)
    if route.params.yaw_mode is YawMode.ALONG_PATH:
        dyaw = np.angle(np.exp(1j * (hi.yaw_rad - lo.yaw_rad))) / (2 * h)
        np.testing.assert_allclose(dyaw, mid.yaw_rate_rad_s, atol=2e-5 * max(1.0, np.max(np.abs(dyaw))))
        drate = (hi.yaw_rate_rad_s - lo.yaw_rate_rad_s) / (2 * h)
        scale = max(1.0, float(np.max(np.abs(mid.yaw_accel_rad_s2))))
        np.testing.assert_allclose(drate, mid.yaw_accel_rad_s2, atol=2e-5 * scale)
    else:
        assert np.all(mid.yaw_rad == route.params.yaw_rad) and np.all(mid.yaw_rate_rad_s == 0.0)


def test_that_route_a_sample_derivatives_match_finite_differences_at_the_corners() -> None:
    # The acceptance check on the scenario route itself, densely through each corner.
    route = route_a()
    h = 1e-5
    for c in route.corners:
        t0, t1 = route.time_at_arc_length(c.start_s_m), route.time_at_arc_length(c.end_s_m)
        t = np.linspace(t0, t1, 50)[1:-1]
        t = t[np.min(np.abs(t[:, None] - boundary_times(route)[None, :]), axis=1) > 4 * h]
        lo, mid, hi = (route.sample_many(t + k * h) for k in (-1, 0, 1))
        np.testing.assert_allclose((hi.jerk_m_s3 - lo.jerk_m_s3) / (2 * h), mid.snap_m_s4, atol=1e-4)
        np.testing.assert_allclose(
            (hi.acceleration_m_s2 - lo.acceleration_m_s2) / (2 * h), mid.jerk_m_s3, atol=1e-6
        )


def test_that_the_step_start_jumps_to_v_and_the_ramp_does_not() -> None:
    step = route_a(accel_m_s2=None)
    assert step.params.ramp_time_s == 0.0
    assert np.linalg.norm(step.sample(3.0).velocity_m_s) == pytest.approx(0.4)
    assert step.move_s == pytest.approx(step.length_m / 0.4)
    ramp = route_a()
    assert np.linalg.norm(ramp.sample(3.0).velocity_m_s) == 0.0
    assert np.linalg.norm(ramp.sample(3.4).velocity_m_s) == pytest.approx(0.2)
    np.testing.assert_allclose(ramp.sample(3.4).acceleration_m_s2, [0.5, 0.0, 0.0])
    assert ramp.move_s == pytest.approx(ramp.length_m / 0.4 + 0.8)


def test_that_an_s_curve_ramp_raises_the_acceleration_at_the_ramp_jerk_and_never_steps_it() -> None:
    ramp = route_a(ramp_jerk_m_s3=2.0)
    # 0.25 s of jerk 2 to 0.5 m/s^2, 0.55 s at 0.5, 0.25 s back to 0: 1.05 s and 0.21 m per ramp.
    assert ramp.params.ramp_time_s == pytest.approx(0.4 / 0.5 + 0.5 / 2.0, rel=1e-12)
    assert ramp.params.ramp_distance_m == pytest.approx(0.5 * 0.4 * 1.05, rel=1e-12)
    start, stop = 3.0, 3.0 + ramp.move_s
    t = np.concatenate([np.linspace(2.5, 4.5, 2001), np.linspace(stop - 1.5, stop + 0.5, 2001)])
    m = ramp.sample_many(t)
    # Route A starts along +x and ends along -y: tangential acceleration and jerk.
    a = np.where(t < 5.0, m.acceleration_m_s2[:, 0], -m.acceleration_m_s2[:, 1])
    j = np.where(t < 5.0, m.jerk_m_s3[:, 0], -m.jerk_m_s3[:, 1])
    assert np.max(np.abs(a)) == pytest.approx(0.5, rel=1e-12)
    assert np.max(np.abs(j)) == pytest.approx(2.0, rel=1e-12)
    # Continuous acceleration: no step between samples 1 ms apart (a trapezoid steps by 0.5).
    assert np.max(np.abs(np.diff(a))) <= 2.0 * 1e-3 * (1 + 1e-9)
    np.testing.assert_allclose(ramp.sample(start + 0.1).jerk_m_s3, [2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ramp.sample(start + 0.5).acceleration_m_s2, [0.5, 0.0, 0.0], atol=1e-12)
    # Braking: the deceleration rises at the jerk, holds, and falls back to 0 at the stop.
    np.testing.assert_allclose(ramp.sample(stop - 1.0).jerk_m_s3, [0.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ramp.sample(stop - 0.5).acceleration_m_s2, [0.0, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(ramp.sample(stop - 0.1).jerk_m_s3, [0.0, -2.0, 0.0], atol=1e-12)
    assert np.linalg.norm(ramp.sample(start + 1.05).velocity_m_s) == pytest.approx(0.4, rel=1e-12)
    assert ramp.time_at_arc_length(0.21) == pytest.approx(start + 1.05, abs=1e-9)
    assert ramp.time_at_arc_length(2.0 * 0.25**3 / 6.0) == pytest.approx(start + 0.25, abs=1e-9)
    # A jerk too low to reach the acceleration before V: a triangle peaking at sqrt(V j).
    slow = route_a(ramp_jerk_m_s3=0.25)
    assert slow.params.ramp_peak_accel_m_s2 == pytest.approx(math.sqrt(0.4 * 0.25), rel=1e-12)
    assert slow.params.ramp_time_s == pytest.approx(2.0 * math.sqrt(0.4 / 0.25), rel=1e-12)


def test_that_yaw_along_the_path_follows_the_heading() -> None:
    route = route_a(yaw_mode=YawMode.ALONG_PATH)
    assert route.sample(0.0).yaw_rad == 0.0
    mid = route.sample(route.time_at_arc_length(3.0))  # on the second side, heading north
    assert mid.yaw_rad == pytest.approx(math.pi / 2)
    c = route.corners[0]
    peak = route.sample(route.time_at_arc_length(c.mid_s_m))
    assert peak.yaw_rate_rad_s == pytest.approx(0.4 * c.peak_curvature_1_m)
    assert route.sample(route.duration_s).yaw_rad == pytest.approx(-math.pi / 2)


# --- refusals ------------------------------------------------------------------------------------------

PARAMS = RouteParams(speed_m_s=0.4, max_normal_g=0.3, altitude_m=1.0, accel_m_s2=0.5)


@pytest.mark.parametrize(
    ("points", "message"),
    [
        ([(0.0, 0.0)], "at least 2 points, got 1"),
        ([], "at least 2 points, got 0"),
        ([(0.0, 0.0), (1.0, 0.0), (1.0, 0.0), (2.0, 1.0)], "points[2] (1, 0) repeats points[1]"),
        ([(0.0, 0.0), (1.0, math.nan)], "points[1]: must be finite"),
        ([(0.0, 0.0), (math.inf, 0.0)], "points[1]: must be finite"),
        (
            [(0.0, 0.0), (2.0, 0.0), (0.0, 0.01)],
            "corner at points[1] (2, 0): deflection 179.7 deg is a reversal",
        ),
        ([(0.0, 0.0), (2.0, 0.0), (0.0, 0.0)], "deflection 180.0 deg is a reversal"),
    ],
)
def test_that_bad_points_are_refused_with_a_message_naming_the_point(
    points: list[tuple[float, float]], message: str
) -> None:
    with pytest.raises(MissionError) as exc:
        plan_route(np.array(points, dtype=np.float64).reshape(-1, 2), PARAMS)
    assert message in str(exc.value)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"speed_m_s": 0.0}, "speed_m_s: must be > 0, got 0"),
        ({"speed_m_s": -1.0}, "speed_m_s: must be > 0, got -1"),
        ({"max_normal_g": 0.0}, "max_normal_g: must be > 0"),
        ({"max_normal_jerk_m_s3": -2.0}, "max_normal_jerk_m_s3: must be > 0, got -2"),
        ({"accel_m_s2": -0.5}, "accel_m_s2: must be >= 0"),
        ({"ramp_jerk_m_s3": 0.0}, "ramp_jerk_m_s3: must be > 0"),
        ({"speed_m_s": math.nan}, "speed_m_s: must be a finite number"),
        ({"hold_before_s": -1.0}, "hold_before_s: must be >= 0"),
    ],
)
def test_that_bad_flight_parameters_are_refused(change: dict[str, float], message: str) -> None:
    params = RouteParams(**{**PARAMS.__dict__, **change})
    with pytest.raises(MissionError, match=message.replace("(", r"\(").replace(")", r"\)")):
        plan_route(ROUTE_A, params)


def test_that_a_segment_too_short_for_its_corners_says_what_would_fit() -> None:
    points = [(0.0, 0.0), (2.0, 0.0), (2.0, 0.15), (0.0, 0.15)]  # a 0.15 m side between two 90 deg corners
    with pytest.raises(MissionError) as exc:
        plan_route(points, PARAMS)
    text = str(exc.value)
    assert "segment points[1] (2, 0) -> points[2] (2, 0.15) is 0.15 m long but needs 0.2034 m" in text
    assert "corner at points[1] sets back 0.1017 m, corner at points[2] sets back 0.1017 m" in text
    v_max = float(text.split("speed_m_s <= ")[1].split(",")[0])
    g_min = float(text.split("max_normal_g >= ")[1].split(",")[0])
    assert "a segment of at least 0.2034 m" in text
    # The hints are right: just inside them it plans, just outside it does not.
    ok = RouteParams(**{**PARAMS.__dict__, "speed_m_s": v_max * 0.999})
    plan_route(points, ok)
    with pytest.raises(MissionError):
        plan_route(points, RouteParams(**{**PARAMS.__dict__, "speed_m_s": v_max * 1.01}))
    plan_route(points, RouteParams(**{**PARAMS.__dict__, "max_normal_g": g_min * 1.001}))
    with pytest.raises(MissionError):
        plan_route(points, RouteParams(**{**PARAMS.__dict__, "max_normal_g": g_min * 0.99}))


def test_that_a_ramp_that_does_not_fit_beside_the_first_corner_is_refused() -> None:
    points = [(0.0, 0.0), (0.2, 0.0), (0.2, 2.0), (3.0, 2.0)]
    with pytest.raises(MissionError) as exc:
        plan_route(points, PARAMS)
    text = str(exc.value)
    assert "segment points[0] (0, 0) -> points[1] (0.2, 0)" in text and "start ramp 0.16 m" in text
    a_min = float(text.split("accel_m_s2 >= ")[1].split(",")[0])
    plan_route(points, RouteParams(**{**PARAMS.__dict__, "accel_m_s2": a_min * 1.001}))
    # The paper's step needs no room.
    plan_route(points, RouteParams(**{**PARAMS.__dict__, "accel_m_s2": 0.0}))


def test_that_an_s_curve_ramp_that_does_not_fit_says_what_acceleration_or_jerk_would() -> None:
    # 0.19 m beside the corner's 0.1017 m set-back: the S-curve needs 0.21 m (0.4 (0.8 + 0.25) / 2), the
    # trapezoid 0.16 m, and no acceleration can take the S-curve under V sqrt(V / j) = 0.179 m.
    points = [(0.0, 0.0), (0.29, 0.0), (0.29, 2.0), (3.0, 2.0)]
    params = RouteParams(**{**PARAMS.__dict__, "ramp_jerk_m_s3": 2.0})
    with pytest.raises(MissionError) as exc:
        plan_route(points, params)
    text = str(exc.value)
    assert "start ramp 0.21 m" in text
    a_min = float(text.split("accel_m_s2 >= ")[1].split(",")[0])
    j_min = float(text.split("ramp_jerk_m_s3 >= ")[1].split(",")[0])
    plan_route(points, RouteParams(**{**params.__dict__, "accel_m_s2": a_min * 1.001}))
    plan_route(points, RouteParams(**{**params.__dict__, "ramp_jerk_m_s3": j_min * 1.001}))
    for worse in ({"accel_m_s2": a_min * 0.99}, {"ramp_jerk_m_s3": j_min * 0.99}):
        with pytest.raises(MissionError):
            plan_route(points, RouteParams(**{**params.__dict__, **worse}))


def test_that_a_jerk_limited_corner_that_a_higher_jerk_limit_would_fit_names_it() -> None:
    points = [(0.0, 0.0), (2.0, 0.0), (2.0, 0.4), (0.0, 0.4)]
    params = RouteParams(**{**PARAMS.__dict__, "max_normal_jerk_m_s3": 2.0})
    with pytest.raises(MissionError) as exc:
        plan_route(points, params)
    j_min = float(str(exc.value).split("max_normal_jerk_m_s3 >= ")[1].split(",")[0])
    plan_route(points, RouteParams(**{**params.__dict__, "max_normal_jerk_m_s3": j_min * 1.001}))
    with pytest.raises(MissionError):
        plan_route(points, RouteParams(**{**params.__dict__, "max_normal_jerk_m_s3": j_min * 0.99}))


def test_that_a_jerk_limited_corner_that_no_g_can_fit_says_so() -> None:
    points = [(0.0, 0.0), (1.0, 0.0), (1.0, 0.3), (0.0, 0.3)]
    params = RouteParams(speed_m_s=1.0, max_normal_g=0.3, altitude_m=1.0, max_normal_jerk_m_s3=1.0)
    with pytest.raises(MissionError, match="no max_normal_g fits at this speed"):
        plan_route(points, params)


def test_that_collinear_points_pass_straight_through() -> None:
    route = plan_route([(0.0, 0.0), (1.0, 0.0), (3.0, 0.0)], PARAMS)
    assert route.corners[0].kind == "straight" and route.corners[0].setback_m == 0.0
    assert route.length_m == pytest.approx(3.0)
    assert all(p.kind is PieceKind.LINE for p in route.pieces)
