"""The ``companion`` command line: one subcommand per module in :mod:`companion.commands`.

Every subcommand takes ``--config FILE`` and repeatable ``--set key.path=value``. Errors the user can fix
(bad config, bad mission, unknown scenario) print one line naming the problem and exit 2 (config) or 1.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path

from companion import __version__
from companion.errors import CompanionError, ConfigError

#: Subcommand modules, each with ``register(subparsers, common)`` and a ``run(args) -> int`` set as default.
COMMAND_MODULES = (
    "companion.commands.run",
    "companion.commands.sim",
    "companion.commands.config_cmd",
    "companion.commands.report",
    "companion.commands.ops",
    "companion.commands.plan",
    "companion.commands.mission",
    "companion.commands.vehicle_sim",
    "companion.commands.camera_sim",
    "companion.commands.calibrate",
)


def common_options() -> argparse.ArgumentParser:
    """Return the parent parser holding the options every subcommand shares."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--config", type=Path, metavar="FILE", help="YAML config file (default: built-in defaults)"
    )
    common.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config key, e.g. --set control.law=paper (repeatable; value parsed as YAML)",
    )
    return common


def build_parser() -> argparse.ArgumentParser:
    """Return the full argument parser."""
    parser = argparse.ArgumentParser(
        prog="companion",
        description="Flight-control daemon for a PX4 companion computer.",
    )
    parser.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    common = common_options()
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub, common)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.run(args)
    except ConfigError as exc:
        print(f"companion: config error: {exc}", file=sys.stderr)
        return 2
    except CompanionError as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
