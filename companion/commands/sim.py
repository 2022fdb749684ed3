"""``companion sim``: fly a scenario against the simulated vehicle and print the tracking figures."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.config import load_config, to_builtins
from companion.executive import ROUTE_COMPLETE
from companion.flightlog import write_record
from companion.log import configure_logging
from companion.metrics import FlightMetrics
from companion.sim.lockstep import run_lockstep, scenario_config
from companion.sim.scenarios import available_scenarios, load_scenario


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add the ``sim`` subcommand."""
    p = sub.add_parser(
        "sim",
        parents=[common],
        help="fly a scenario in simulation and print the figures",
        description="Without --lockstep: start the embedded simulated vehicle (a PX4-like MAVLink peer on "
        "loopback UDP), run the real daemon against it with the synthetic camera, upload the scenario's "
        "mission, fly it to the landing, write the flight log and its report, print the figures. "
        "With --lockstep: step the pure core on a simulated clock, faster than real time.",
    )
    p.add_argument(
        "--lockstep", action="store_true", help="batch simulation on a simulated clock (no sockets)"
    )
    p.add_argument(
        "--scenario",
        help=f"scenario name or file (default: paper-fig4, hover with --lockstep; known: "
        f"{', '.join(available_scenarios())})",
    )
    p.add_argument("--mission", type=Path, metavar="FILE", help="fly this mission instead of the scenario's")
    p.add_argument("--timeout", type=float, default=300.0, metavar="S", help="give up (and land) after S")
    p.add_argument("--law", choices=["full_order", "paper"], help="control law (default: from the config)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the figures as one JSON object")
    p.add_argument(
        "--log", type=Path, metavar="DIR", help="write the run as a flight log (see `companion report`)"
    )
    p.add_argument(
        "--daemon-nice",
        type=int,
        default=5,
        metavar="N",
        help="real time: run the daemon N nice levels below the simulated vehicle and camera, which stand "
        "for hardware with its own CPU (default 5; 0: same priority)",
    )
    p.set_defaults(run=run)


def _mm(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x * 1000:.1f} mm"


def format_metrics(m: FlightMetrics) -> str:
    """Return the human-readable summary of a run's figures."""
    status = "completed" if m.completed else f"DIVERGED at t = {m.extra.get('diverged_at_s', math.nan):.2f} s"
    sx, sy, sz = m.hover_std_xyz_m
    lines = [
        f"scenario {m.scenario} (law {m.law}): {status}, {m.duration_s:.1f} s flown",
        f"  hover std    {_mm(m.hover_std_m)} (x {_mm(sx)}, y {_mm(sy)}, z {_mm(sz)})",
        f"  tracking     RMS {_mm(m.track_rms_m)}, max {_mm(m.track_max_m)}",
        f"  cross-track  RMS {_mm(m.crosstrack_rms_m)}, max {_mm(m.crosstrack_max_m)}",
    ]
    for key, value in m.extra.items():
        if key.startswith("step_") and key.endswith("overshoot_pct"):
            axis = key.split("_")[1]
            final = m.extra.get(f"step_{axis}_final_error_m", math.nan)
            settle = m.extra.get(f"step_{axis}_settling_time_s", math.nan)
            lines.append(
                f"  step {axis}       overshoot {value:.1f} %, final error {_mm(final)}, "
                f"2 % settling {settle:.2f} s"
            )
    if "realtime_factor" in m.extra:
        lines.append(f"  speed        {m.extra['realtime_factor']:.0f}x real time")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the simulation; exit 0 when the flight completed, 1 when it diverged."""
    overrides = list(args.overrides)
    if args.law:
        overrides.append(f"control.law={args.law}")
    base = load_config(args.config, overrides)  # validates the user's file and --set before anything runs
    configure_logging(base.logging)
    if not args.lockstep:
        return run_realtime(args, overrides)
    scenario = load_scenario(args.scenario or "hover")
    config = scenario_config(scenario, args.config, overrides)
    result = run_lockstep(scenario, config, seed=args.seed)
    print(format_metrics(result.metrics))
    if args.json:
        args.json.write_text(json.dumps(result.metrics.as_json(), indent=2) + "\n", encoding="utf-8")
    if args.log:
        meta = {
            "scenario": scenario.name,
            "law": config.control.law,
            "mode": "lockstep",
            "seed": args.seed,
            "config": to_builtins(config),
        }
        events = [ROUTE_COMPLETE] if result.metrics.completed else ["diverged"]
        write_record(args.log, result.record, meta, events)
        print(f"  flight log   {args.log}")
    return 0 if result.metrics.completed else 1


def run_realtime(args: argparse.Namespace, overrides: list[str]) -> int:
    """Fly the scenario's mission with the real daemon against the simulated vehicle; exit 0 on success."""
    from companion.sim.realtime import run_realtime_sim

    progress = tty_progress()
    log_root = (args.log or Path.cwd()).resolve()
    result = run_realtime_sim(
        args.scenario or "paper-fig4",
        mission=args.mission,
        config_path=args.config,
        overrides=overrides,
        log_dir=log_root,
        seed=args.seed,
        timeout_s=args.timeout,
        progress=progress,
        daemon_nice=max(0, args.daemon_nice),
    )
    if progress is not None:
        print()
    name = args.scenario or "paper-fig4"
    print(f"scenario {name} (law {result.metrics.get('law', '?')}), real time over UDP: {result.outcome}")
    print_flight_figures(result.metrics, result.log_dir)
    if args.json and result.metrics:
        args.json.write_text(json.dumps(result.metrics, indent=2) + "\n", encoding="utf-8")
    return 0 if result.completed else 1


def tty_progress() -> Callable[[dict[str, Any], float], None] | None:
    """Return a progress callback that redraws one status line on a TTY (None when stdout is not one)."""
    from companion.sim.session import progress_line

    if not sys.stdout.isatty():
        return None

    def progress(status: dict[str, Any], elapsed_s: float) -> None:
        print("\r" + progress_line(status, elapsed_s), end="", flush=True)

    return progress


def print_flight_figures(m: dict[str, Any], log_dir: Path | None) -> None:
    """Print the figures of a real-time flight's metrics (``companion sim`` and ``companion sitl``)."""
    if not m:
        return

    def mm(key: str) -> str:
        v = m.get(key)
        return "n/a" if v is None else f"{float(v) * 1000:.1f} mm"

    def ms(key: str) -> str:
        v = m.get(key)
        return "n/a" if v is None else f"{float(v):.2f} ms"

    print(f"  hover std    {mm('hover_std_m')}")
    print(f"  tracking     RMS {mm('track_rms_m')}, max {mm('track_max_m')}")
    print(f"  cross-track  RMS {mm('crosstrack_rms_m')}, max {mm('crosstrack_max_m')}")
    print(
        f"  loop         jitter p50 {ms('loop_jitter_p50_ms')}, p90 {ms('loop_jitter_p90_ms')}, "
        f"p99 {ms('loop_jitter_p99_ms')}; {int(m.get('late_ticks_over_2ms') or 0)} ticks > 2 ms late"
    )
    print(
        f"  latency      capture -> setpoint median {ms('latency_ms_median')}, "
        f"p90 {ms('latency_ms_p90')}; added by the daemon (frame -> setpoint) "
        f"median {ms('added_latency_ms_median')}"
    )
    print(
        f"  cpu          daemon {m.get('daemon_cpu_percent_median') or float('nan'):.0f} % of one core "
        f"(median over the flight); autopilot attitude age when used median "
        f"{ms('attitude_age_ms_median')}, p90 {ms('attitude_age_ms_p90')}"
    )
    parts = cpu_parts_line(m)
    if parts:
        print(f"  cpu by part  {parts}")
    print(f"  report       {log_dir} (xy.png, z.png, velocity.png, errors.png, metrics.json)")


def cpu_parts_line(metrics: dict[str, Any]) -> str:
    """Return the flight's CPU by thread and by loop section (percent of one core), or "" if not logged."""
    threads = metrics.get("daemon_cpu_threads_percent") or {}
    sections = metrics.get("daemon_cpu_sections_percent") or {}
    if not threads and not sections:
        return ""

    def top(shares: dict[str, float]) -> str:
        ranked = sorted(shares.items(), key=lambda kv: -kv[1])
        return ", ".join(f"{k} {v:.1f}" for k, v in ranked if v >= 0.05)

    total = metrics.get("daemon_cpu_percent_flight")
    head = f"{total:.0f} % over the flight; " if isinstance(total, int | float) else ""
    return f"{head}threads: {top(threads)}; loop sections: {top(sections)} (% of one core)"
