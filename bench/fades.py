"""Uplink fades in lockstep (opt-in, ~10-20 min): for every shipped scenario and the short-hop mission, the
peak commanded tilt, the fraction of ticks at the tilt limit, and the worst tracking error after a 200 ms
uplink fade at the worst moment of the flight (searched: ``companion.sim.lockstep.search_fades``).

Each is measured twice: as shipped ("after"), and as the project was before the missions' jerk limits and the
gentler poles ("before": corners and ramps without jerk limits, poles (s + 6)^4). A fade is searched every
0.05 s of the route (every span / 200 on the long holds), then at every tick around the five highest local
maxima of those, each followed for 1.5 s after it ends; seed 0, the controller on the EKF.
"""

from __future__ import annotations

import math
import sys

import msgspec

from companion.config import command_limits
from companion.sim.lockstep import scenario_config, search_fades
from companion.sim.scenarios import RouteSpec, Scenario, available_scenarios, load_scenario

#: Mission keys and config overrides that undo this project's answer to the fades.
BEFORE_MISSION = ("max_normal_jerk_m_s3=null", "ramp_jerk_m_s3=null")
BEFORE_CONFIG = ("control.full_order.horizontal_poles_rad_s=[6,6,6,6]",)
FADE_S = 0.2


def _short_hop() -> Scenario:
    """Return the short-hop mission (the end-to-end tests' flight) on the paper-fig4 vehicle."""
    base = load_scenario("paper-fig4")
    return msgspec.structs.replace(
        base, name="short-hop", reference=RouteSpec(mission="short-hop.yaml"), settle_s=0.5
    )


def _before(scenario: Scenario) -> Scenario:
    """Return the scenario with its route's jerk limits removed (a hover or step is unchanged)."""
    ref = scenario.reference
    if not isinstance(ref, RouteSpec):
        return scenario
    return msgspec.structs.replace(
        scenario, reference=msgspec.structs.replace(ref, set=[*ref.set, *BEFORE_MISSION])
    )


def figures(scenario: Scenario, overrides: tuple[str, ...] = ()) -> dict[str, float]:
    """Return the tilt and fade figures of one scenario (degrees, percent, millimetres, seconds)."""
    config = scenario_config(scenario, None, list(overrides))
    if isinstance(scenario.reference, RouteSpec):
        stride = 0.05
    else:  # a hold or a step: no route, the span after settle_s is searched
        stride = max(0.05, (scenario.trajectory().duration_s - scenario.settle_s) / 200.0)
    search = search_fades(scenario, config, duration_s=FADE_S, stride_s=stride)
    extra = search.nominal.metrics.extra
    worst = search.worst
    moved = max(search.outcomes, key=lambda o: o.displacement_m)
    return {
        "cmd_tilt_max_deg": math.degrees(extra["cmd_tilt_max_rad"]),
        "cmd_tilt_limit_deg": math.degrees(command_limits(config).max_tilt_rad),
        "at_tilt_limit_pct": 100.0 * extra["cmd_tilt_at_limit_fraction"],
        "track_rms_mm": 1000.0 * search.nominal.metrics.track_rms_m,
        "track_max_mm": 1000.0 * search.nominal.metrics.track_max_m,
        "fade_worst_deviation_mm": 1000.0 * worst.deviation_m,
        "fade_worst_at_s": worst.start_s,
        "fade_worst_displacement_mm": 1000.0 * moved.displacement_m,
        "fades_searched": float(len(search.outcomes)),
    }


def _mm(x: float) -> str:
    return f"{x:.0f} mm" if math.isfinite(x) else "lost (> 10 m)"


def row(name: str, before: dict[str, float], after: dict[str, float]) -> str:
    """Return the README table's row of one scenario, before -> after."""
    return (
        f"| {name} | {before['cmd_tilt_max_deg']:.1f} -> {after['cmd_tilt_max_deg']:.1f} deg "
        f"| {before['at_tilt_limit_pct']:.2f} % -> {after['at_tilt_limit_pct']:.2f} % "
        f"| {_mm(before['fade_worst_deviation_mm'])} ({before['fade_worst_at_s']:.2f} s) -> "
        f"{_mm(after['fade_worst_deviation_mm'])} ({after['fade_worst_at_s']:.2f} s) "
        f"| {_mm(before['fade_worst_displacement_mm'])} -> {_mm(after['fade_worst_displacement_mm'])} |"
    )


def run() -> dict[str, float]:
    """Return the figures keyed scenario_{before,after}_figure; print the README's table to stderr."""
    out: dict[str, float] = {}
    scenarios = [load_scenario(name) for name in available_scenarios()] + [_short_hop()]
    print(
        "| scenario | peak tilt command | ticks at the 35 deg limit | worst deviation after a 200 ms fade "
        "(its start) | most the fade moved the vehicle |\n| --- | --- | --- | --- | --- |",
        file=sys.stderr,
    )
    for scenario in scenarios:
        before = figures(_before(scenario), BEFORE_CONFIG)
        after = figures(scenario)
        for tag, figs in (("before", before), ("after", after)):
            for key, value in figs.items():
                out[f"{scenario.name}_{tag}_{key}"] = value if math.isfinite(value) else -1.0
        print(row(scenario.name, before, after), file=sys.stderr, flush=True)
    return out
