"""``companion config show|check``: print the effective configuration, or validate a file."""

from __future__ import annotations

import argparse
import sys
from typing import Any

import yaml

from companion.config import load_config, to_builtins


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add the ``config`` subcommand."""
    p = sub.add_parser("config", parents=[common], help="show or check the configuration")
    p.add_argument(
        "action", choices=["show", "check"], help="show: print the effective config; check: validate"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Print or validate the configuration; ConfigError propagates to the CLI (exit 2)."""
    config = load_config(args.config, args.overrides)
    if args.action == "show":
        yaml.safe_dump(to_builtins(config), sys.stdout, sort_keys=False)
    else:
        print(f"{args.config or 'defaults'}: ok")
    return 0
