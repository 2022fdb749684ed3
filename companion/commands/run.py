"""``companion run --config FILE``: the daemon (what the systemd unit starts)."""

from __future__ import annotations

import argparse
from typing import Any

from companion.config import load_config
from companion.daemon.app import run_daemon
from companion.log import configure_logging


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add the ``run`` subcommand."""
    p = sub.add_parser(
        "run",
        parents=[common],
        help="run the flight-control daemon (systemd's ExecStart)",
        description="Run the daemon until SIGTERM/SIGINT: MAVLink to PX4, camera, EKF, executive, "
        "100 Hz offboard setpoints, the operator's control socket and flight logs. Airborne at SIGTERM it "
        "lands first.",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run the daemon; its exit code is the process's."""
    config = load_config(args.config, args.overrides)
    configure_logging(config.logging)
    return run_daemon(config)
