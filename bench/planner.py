"""Cost of planning a long mission and of sampling a route (targets: plan 1000 points < 50 ms,
vectorised sample of 10^5 times < 5 ms)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from bench.timing import median_call_us
from companion.planning.route import Route, RouteParams, plan_route


def thousand_points(seed: int = 0) -> np.ndarray:
    """Return a random 1000-point walk (segments 2-5 m, turns up to 120 deg) that plans at V 0.4, n 0.3."""
    rng = np.random.default_rng(seed)
    headings = np.cumsum(np.radians(rng.uniform(-120.0, 120.0, size=999)))
    steps = rng.uniform(2.0, 5.0, size=999)[:, None] * np.stack([np.cos(headings), np.sin(headings)], axis=1)
    return np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    """Return the median wall time of ``fn`` in milliseconds."""
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples) * 1000.0


def run() -> dict[str, float]:
    """Return plan and sample timings (route A and a 1000-point mission, with and without a jerk limit)."""
    points = thousand_points()
    params = RouteParams(speed_m_s=0.4, max_normal_g=0.3, altitude_m=1.0, accel_m_s2=0.5)
    jerk = RouteParams(
        speed_m_s=0.4, max_normal_g=0.3, altitude_m=1.0, accel_m_s2=0.5, max_normal_jerk_m_s3=2.0
    )
    route_a = [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (0.0, 0.0)]
    out: dict[str, float] = {
        "plan_1000_points_ms": median_ms(lambda: plan_route(points, params), 21),
        "plan_1000_points_jerk_limited_ms": median_ms(lambda: plan_route(points, jerk), 21),
        "plan_route_a_ms": median_ms(lambda: plan_route(route_a, params), 51),
    }
    long_route: Route = plan_route(points, params)
    short_route: Route = plan_route(route_a, params)
    rng = np.random.default_rng(1)
    for name, route in (("route_a", short_route), ("1000_points", long_route)):
        t = np.sort(rng.uniform(0.0, route.duration_s, size=100_000))
        out[f"sample_many_1e5_{name}_ms"] = median_ms(lambda r=route, t=t: r.sample_many(t), 21)
    # What the machine charges for the result alone: fresh arrays of the same size (5 x (N, 3) + 8 x (N,)
    # floats, 18 MB), written once. On a VM whose page faults are slow this is most of sample_many's time.
    x = rng.uniform(size=100_000)

    def fill_outputs() -> list[np.ndarray]:
        outs = []
        for _ in range(5):
            o = np.empty((3, len(x)))
            o[0], o[1], o[2] = x, x, x
            outs.append(o)
        outs += [x.copy() for _ in range(8)]
        return outs

    out["result_arrays_1e5_alloc_and_fill_ms"] = median_ms(fill_outputs, 21)
    out["sample_one_route_a_us"] = median_call_us(lambda: short_route.sample(10.0), repeats=5000)
    out["sample_one_1000_points_us"] = median_call_us(lambda: long_route.sample(1234.5), repeats=5000)
    return out
