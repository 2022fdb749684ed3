"""Uplink fades in the lockstep simulator: the plant holds the last command it got, the search finds the
worst moment, and the shipped route keeps its commands off the tilt limit and a worst-moment fade well
inside the geofence margin."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from companion.config import command_limits
from companion.sim.lockstep import (
    LockstepSim,
    UplinkFade,
    command_tilt_rad,
    run_lockstep,
    scenario_config,
    search_fades,
)
from companion.sim.scenarios import HoverSpec, Scenario, load_scenario


def _hover(duration_s: float = 6.0) -> Scenario:
    return msgspec.structs.replace(load_scenario("hover"), reference=HoverSpec(duration_s=duration_s))


def _without_jerk_limits(scenario: Scenario) -> Scenario:
    """Return route A with the corners and ramps the missions had before their jerk limits (13.8 m/s^3)."""
    ref = scenario.reference
    assert isinstance(ref, type(scenario.reference)) and hasattr(ref, "set")
    unlimited = msgspec.structs.replace(
        ref,
        set=[*ref.set, "max_normal_jerk_m_s3=null", "ramp_jerk_m_s3=null"],  # type: ignore[attr-defined]
    )
    return msgspec.structs.replace(scenario, reference=unlimited)


def test_that_a_fork_flies_on_exactly_as_the_run_it_was_forked_from() -> None:
    scenario = _hover()
    sim = LockstepSim(scenario, scenario_config(scenario), seed=3)
    for _ in range(250):
        sim.step()
    twin = sim.fork()
    for _ in range(200):
        sim.step()
        twin.step()
    assert twin.k == sim.k
    np.testing.assert_array_equal(twin.x, sim.x)
    assert sim.estimation is not None and twin.estimation is not None
    np.testing.assert_array_equal(twin.estimation.ekf.x, sim.estimation.ekf.x)
    # The fork starts with empty logs; the original keeps its own.
    assert len(twin.truth_log) == 200 and len(sim.truth_log) == 450


def test_that_in_an_uplink_fade_the_vehicle_holds_the_last_command_while_the_law_and_filter_go_on() -> None:
    scenario = _hover()
    config = scenario_config(scenario)
    sim = LockstepSim(scenario, config, seed=1)
    for _ in range(300):
        sim.step()
    held = sim.delay.applied(sim.t_s).copy()  # the command of the last tick, now acting (no delay)
    faded = sim.fork([UplinkFade(sim.t_s - 0.005, 0.2)])
    applied, sent = [], []
    for _ in range(20):
        faded.step()
        applied.append(faded.delay.applied(faded.t_s - faded.h).copy())
        sent.append(faded.scalar_log[-1][1:3])
    # Every command of the fade was lost: the plant flew the one from before it all along ...
    assert all(np.array_equal(u, held) for u in applied)
    # ... while the law kept commanding (the commands differ from tick to tick) and the filter was told so.
    assert len({tuple(s) for s in sent}) == 20
    assert faded.estimation is not None
    told = faded.estimation.ekf._u_values[-1]
    np.testing.assert_allclose(told[1:3], sent[-1])
    faded.step()  # the first tick after the fade reaches the vehicle again
    assert not np.array_equal(faded.delay.applied(faded.t_s - faded.h), held)
    whole = run_lockstep(scenario, config, seed=1, fades=[UplinkFade(3.0, 0.2)])
    assert whole.metrics.extra["commands_lost"] == 20.0


def test_that_the_fade_search_covers_the_hold_at_its_stride_and_every_tick_around_the_worst() -> None:
    # Searched after settle_s = 5 s until the fade and its recovery no longer fit (7.3 s): starts 5.0, 5.5,
    # ... 7.0, then every tick around the worst of those.
    hover = _hover(8.0)
    search = search_fades(hover, scenario_config(hover), stride_s=0.5, refine=1, recovery_s=0.5)
    ticks = [round(o.start_s * 100) for o in search.outcomes]
    coarse = list(range(500, 731, 50))
    assert ticks == sorted(ticks) and set(coarse) <= set(ticks)
    worst = max((o for o in search.outcomes if round(o.start_s * 100) in coarse), key=lambda o: o.deviation_m)
    k = round(worst.start_s * 100)
    fine = set(range(max(500, k - 49), min(730, k + 49) + 1)) - set(coarse)
    assert set(ticks) == set(coarse) | fine
    # Each fade was flown: it moved the vehicle; its error is at most the nominal one plus that move.
    assert all(0.0 < o.displacement_m < 0.1 for o in search.outcomes)
    assert all(o.deviation_m <= o.nominal_m + o.displacement_m + 1e-3 for o in search.outcomes)
    assert search.worst.deviation_m == max(o.deviation_m for o in search.outcomes)


@pytest.mark.slow
def test_that_the_search_finds_the_fade_that_throws_route_a_off_without_jerk_limits() -> None:
    # Route A at the paper's settings with nothing but n limiting the corners: 13.8 m/s^3 of normal jerk,
    # commands at the 35 deg tilt limit through each corner. A fade there is what landed the real-time flight.
    scenario = _without_jerk_limits(load_scenario("paper-fig4"))
    config = scenario_config(scenario)
    nominal = run_lockstep(scenario, config)
    tilt = command_tilt_rad(nominal.record.cmd_euler_rad)
    assert np.mean(tilt >= command_limits(config).max_tilt_rad - 1e-6) > 0.02
    first_corner = (7.4, 8.9)
    search = search_fades(scenario, config, stride_s=0.1, refine=2, between_s=first_corner)
    assert search.worst.deviation_m > 0.5


@pytest.mark.slow
def test_that_route_a_never_commands_the_tilt_limit_and_a_200_ms_fade_at_its_worst_moment_stays_near() -> (
    None
):
    # Route A at the paper's Fig. 4 settings on the paper's vehicle, flown on the EKF, as shipped.
    scenario = load_scenario("paper-fig4")
    config = scenario_config(scenario)
    search = search_fades(scenario, config, duration_s=0.2, stride_s=0.1)
    record = search.nominal.record
    assert search.nominal.metrics.completed
    # The commands stay 10 deg clear of the 35 deg limit all flight (the corners need 6.5 deg of tilt).
    tilt = command_tilt_rad(record.cmd_euler_rad)
    assert float(np.max(tilt)) < command_limits(config).max_tilt_rad - math.radians(10.0)
    # The whole route was searched, at 0.1 s and then tick by tick around the three worst starts.
    route = record.t_s[record.phase == 1]
    starts = np.array([o.start_s for o in search.outcomes])
    assert starts[0] == pytest.approx(route[0]) and starts[-1] > route[-1] - 0.1
    assert len(starts) > 200
    # The bound: at the worst moment (a corner apex, where the normal jerk turns from +j to -j and the fade
    # keeps the vehicle from turning its tilt rate round) the error reaches 75-98 mm (seeds 0-2). 0.15 m
    # leaves room for the seed and still keeps 0.35 m of the geofence's 0.5 m margin around the route.
    # Without the jerk limits the same search finds fades that throw it over 0.5 m off (the test above).
    assert search.worst.deviation_m <= 0.15, search.worst
