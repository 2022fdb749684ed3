"""``companion sitl``: fly a mission with the real daemon against a real PX4 SITL build (SIH, headless)."""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

from companion.commands.sim import print_flight_figures, tty_progress
from companion.errors import ConfigError
from companion.log import configure_logging
from companion.sim.px4 import BUILD_ENV, DEFAULT_SPEED_FACTOR


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add the ``sitl`` subcommand."""
    p = sub.add_parser(
        "sitl",
        parents=[common],
        help="fly a mission against a real PX4 SITL build (SIH quad, headless) and print the figures",
        description="Check the PX4 build and the UDP ports, start PX4 SITL with the SIH quad (airframe "
        "10040) headless in a fresh temporary working directory, run the real daemon with "
        "configs/sitl.yaml (or --config FILE) against it, upload the mission, fly it to the landing, "
        "stop PX4, write the flight log with its report, PX4's console output and its ULog, print the "
        "figures (from SIH's HIL_STATE_QUATERNION truth). Exit 0 when the route was completed, 1 otherwise.",
    )
    p.add_argument(
        "--px4",
        type=Path,
        metavar="BUILD_DIR",
        help=f"PX4 build directory holding bin/px4 and etc/ (PX4-Autopilot/build/px4_sitl_default; "
        f"default: ${BUILD_ENV})",
    )
    p.add_argument(
        "--mission", type=Path, metavar="FILE", help="mission to fly (default: configs/missions/route-a.yaml)"
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the figures as one JSON object")
    p.add_argument(
        "--log", type=Path, metavar="DIR", help="flight logs go to DIR/flights/ (default: daemon.log_dir)"
    )
    p.add_argument("--timeout", type=float, default=300.0, metavar="S", help="give up (and land) after S")
    p.add_argument(
        "--speed-factor",
        type=float,
        default=DEFAULT_SPEED_FACTOR,
        metavar="F",
        help=f"PX4_SIM_SPEED_FACTOR (default {DEFAULT_SPEED_FACTOR}: at 1.0 SIH runs ~8 %% slower than "
        "wall time)",
    )
    p.add_argument("--law", choices=["full_order", "paper"], help="control law (default: from the config)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic camera's noise")
    p.add_argument(
        "--daemon-cpu-quota",
        type=float,
        metavar="CORES",
        help="once PX4 and the camera process run, limit this process (the daemon) to CORES of one core "
        "with a cgroup CPU quota, a slower board's stand-in (root; e.g. 0.25)",
    )
    p.add_argument(
        "--px4-param",
        dest="px4_params",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a PX4 parameter at boot (PX4_PARAM_NAME=VALUE; repeatable)",
    )
    p.set_defaults(run=run)


def parse_px4_params(items: list[str]) -> dict[str, str]:
    """Return ``NAME=VALUE`` items as a mapping; ConfigError naming a malformed one."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name or not value or not name.replace("_", "").isalnum():
            raise ConfigError(f"--px4-param: expected NAME=VALUE (e.g. COM_RCL_EXCEPT=4), got {item!r}")
        out[name.upper()] = value
    return out


def run(args: argparse.Namespace) -> int:
    """Fly the mission on PX4 SITL; exit 0 when the route was completed, 1 otherwise."""
    from companion.sim.px4 import Px4Build, run_px4_sitl, sitl_config

    overrides = list(args.overrides)
    if args.law:
        overrides.append(f"control.law={args.law}")
    params = parse_px4_params(args.px4_params)
    build = Px4Build.locate(args.px4)
    with tempfile.TemporaryDirectory() as tmp:  # validate the config and --set before PX4 starts
        base = sitl_config(args.config, overrides, run_dir=Path(tmp), log_dir=args.log, seed=args.seed)
    configure_logging(base.logging)
    progress = tty_progress()
    result = run_px4_sitl(
        build,
        mission=args.mission,
        config_path=args.config,
        overrides=overrides,
        log_dir=args.log,
        seed=args.seed,
        timeout_s=args.timeout,
        speed_factor=args.speed_factor,
        px4_params=params,
        progress=progress,
        daemon_cpu_quota=args.daemon_cpu_quota,
    )
    if progress is not None:
        print()
    m = result.metrics
    mission = (args.mission or Path("route-a")).stem
    print(f"mission {mission} (law {m.get('law', '?')}) on PX4 SITL (SIH), real time: {result.outcome}")
    print_flight_figures(m, result.log_dir)
    if m:
        rate = m.get("daemon_clock_rate")
        rate_text = "n/a (daemon.clock: local)" if rate is None else f"{float(rate):.3f}"
        quota = f"; daemon in a CPU quota of {args.daemon_cpu_quota:g} core" if args.daemon_cpu_quota else ""
        print(
            f"  PX4          speed factor {args.speed_factor:g}; "
            f"daemon's vehicle clock rate {rate_text}{quota}"
        )
        print(f"               ULog {m.get('px4_ulog')}, console {m.get('px4_console')}")
    if args.json and m:
        args.json.write_text(json.dumps(m, indent=2) + "\n", encoding="utf-8")
    return 0 if result.completed else 1
