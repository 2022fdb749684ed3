"""``companion plan FILE``: plan a mission offline, print its corners and totals, write the reference."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import MissionError
from companion.missions import Mission, load_and_plan, parse_origin
from companion.planning.route import Route


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add the ``plan`` subcommand."""
    p = sub.add_parser(
        "plan",
        parents=[common],
        help="plan a mission offline and print its corners, length and duration",
        description="Plan a mission file (configs/missions/) into straight lines and Euler spirals. Prints "
        "per corner the deflection, set-back T, corner cut E, peak curvature, peak normal acceleration and "
        "jerk, and the route's length and duration.",
    )
    p.add_argument("file", type=Path, metavar="FILE", help="mission file (YAML)")
    p.add_argument("--csv", type=Path, metavar="OUT", help="write the sampled reference as CSV")
    p.add_argument("--dt", type=float, default=0.01, metavar="S", help="CSV sample period, s (default 0.01)")
    p.add_argument("--json", action="store_true", help="print the plan as one JSON object instead")
    p.add_argument("--origin", metavar="LAT,LON[,ALT]", help="local origin for a mission's qgc_plan")
    p.set_defaults(run=run)


def plan_summary(mission: Mission, route: Route) -> dict[str, Any]:
    """Return the plan's figures as a JSON-ready dict: the mission's settings, corners and totals."""
    params = route.params
    corners = [
        {
            "point_index": c.point_index,
            "vertex_m": list(c.vertex_m),
            "deflection_deg": math.degrees(c.deflection_rad),
            "turn": {1: "left", -1: "right", 0: "straight"}[c.turn],
            "kind": c.kind,
            "setback_m": c.setback_m,
            "corner_cut_m": c.corner_cut_m,
            "spiral_length_m": c.spiral_length_m,
            "arc_length_m": c.arc_length_m,
            "peak_curvature_1_m": c.peak_curvature_1_m,
            "peak_normal_accel_m_s2": c.peak_normal_accel_m_s2,
            "peak_normal_accel_g": c.peak_normal_accel_m_s2 / params.gravity_m_s2,
            "peak_normal_jerk_m_s3": c.peak_normal_jerk_m_s3,
            "peak_jerk_m_s3": c.peak_jerk_m_s3,
        }
        for c in route.corners
    ]
    return {
        "name": mission.name,
        "points": len(route.points_m),
        "speed_m_s": params.speed_m_s,
        "max_normal_g": params.max_normal_g,
        "max_normal_jerk_m_s3": params.max_normal_jerk_m_s3,
        "curvature_limit_1_m": params.curvature_limit_1_m,
        "accel_m_s2": params.accel_m_s2 if params.ramped else None,
        "ramp_distance_m": params.ramp_distance_m,
        "ramp_time_s": params.ramp_time_s,
        "altitude_m": params.altitude_m,
        "yaw": params.yaw_mode.value,
        "corners": corners,
        "length_m": route.length_m,
        "move_s": route.move_s,
        "hold_before_s": params.hold_before_s,
        "hold_after_s": params.hold_after_s,
        "duration_s": route.duration_s,
        "peak_normal_accel_m_s2": max((c.peak_normal_accel_m_s2 for c in route.corners), default=0.0),
        "peak_normal_jerk_m_s3": max((c.peak_normal_jerk_m_s3 for c in route.corners), default=0.0),
    }


def format_plan(summary: dict[str, Any]) -> str:
    """Return the human-readable table of a plan summary."""
    s = summary
    start = (
        f"ramp {s['accel_m_s2']:g} m/s^2 ({s['ramp_distance_m']:.3f} m, {s['ramp_time_s']:.2f} s)"
        if s["accel_m_s2"]
        else "0 -> V step"
    )
    jerk = f", normal jerk <= {s['max_normal_jerk_m_s3']:g} m/s^3" if s["max_normal_jerk_m_s3"] else ""
    lines = [
        f"mission {s['name']}: {s['points']} points, V {s['speed_m_s']:g} m/s, n {s['max_normal_g']:g} g "
        f"(kappa_lim {s['curvature_limit_1_m']:.2f} 1/m){jerk}, {start}, altitude {s['altitude_m']:g} m, "
        f"yaw {s['yaw']}",
        f"{'corner':>8} {'deflection':>10} {'kind':>8} {'T (m)':>8} {'E (m)':>8} {'kappa (1/m)':>11} "
        f"{'a_n (m/s^2)':>11} {'j_n (m/s^3)':>11}",
    ]
    for c in s["corners"]:
        kind = {"pair": "pair", "clothoid-arc-clothoid": "C-A-C", "straight": "straight"}[c["kind"]]
        lines.append(
            f"{'p[' + str(c['point_index']) + ']':>8} {c['deflection_deg']:9.1f}° {kind:>8} "
            f"{c['setback_m']:8.4f} {c['corner_cut_m']:8.4f} {c['peak_curvature_1_m']:11.2f} "
            f"{c['peak_normal_accel_m_s2']:11.3f} {c['peak_normal_jerk_m_s3']:11.2f}"
        )
    lines.append(
        f"length {s['length_m']:.3f} m, duration {s['duration_s']:.2f} s (moving {s['move_s']:.2f} s, holds "
        f"{s['hold_before_s']:g} + {s['hold_after_s']:g} s); peak normal acceleration "
        f"{s['peak_normal_accel_m_s2']:.3f} m/s^2, peak normal jerk {s['peak_normal_jerk_m_s3']:.2f} m/s^3"
    )
    return "\n".join(lines)


def write_csv(route: Route, path: Path, dt_s: float) -> int:
    """Write the reference sampled every ``dt_s`` and at its end (t, phase, s, p, v, a, jerk, curvature);
    return the rows."""
    n = math.floor(route.duration_s / dt_s + 1e-9) + 1
    t = np.arange(n) * dt_s
    if route.duration_s - t[-1] > 1e-9:
        # The route ends between two samples: end the table on its end, not up to dt_s before it.
        t = np.append(t, route.duration_s)
        n += 1
    m = route.sample_many(t)
    cols = [t, m.phase.astype(np.float64), m.arc_length_m]
    names = ["t_s", "phase", "s_m"]
    for label, arr in (
        ("p", m.position_m),
        ("v", m.velocity_m_s),
        ("a", m.acceleration_m_s2),
        ("jerk", m.jerk_m_s3),
    ):
        for k, axis in enumerate("xyz"):
            cols.append(arr[:, k])
            unit = {"p": "m", "v": "m_s", "a": "m_s2", "jerk": "m_s3"}[label]
            names.append(f"{label}_{axis}_{unit}")
    cols.append(m.curvature_1_m)
    names.append("curvature_1_m")
    table = np.column_stack(cols) + 0.0  # no "-0" in the file
    with path.open("w", encoding="utf-8") as f:
        f.write(",".join(names) + "\n")
        np.savetxt(f, table, delimiter=",", fmt="%.9g")
    return n


def run(args: argparse.Namespace) -> int:
    """Plan the mission and print it; MissionError propagates to the CLI (one line, exit 1)."""
    if not (math.isfinite(args.dt) and args.dt > 0.0):
        raise MissionError(f"--dt: must be > 0, got {args.dt}")
    origin = parse_origin(args.origin) if args.origin else None
    mission, route = load_and_plan(args.file, origin)
    summary = plan_summary(mission, route)
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_plan(summary))
    if args.csv:
        rows = write_csv(route, args.csv, args.dt)
        print(f"wrote {rows} samples every {args.dt:g} s to {args.csv}", file=sys.stderr)
    return 0
