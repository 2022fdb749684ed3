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

#: Command -> (its module, its one-line help). A module (``register(subparsers, common)`` and a ``run(args)
#: -> int`` set as default) is imported only when its command runs: an operator's ``companion status`` must
#: not pay for scipy, OpenCV and matplotlib (it took 3.5 s of CPU here, ~40 s on a Pi 3B).
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("companion.commands.run", "run the flight-control daemon (systemd's ExecStart)"),
    "sim": ("companion.commands.sim", "fly a scenario in simulation and print the figures"),
    "sitl": (
        "companion.commands.sitl",
        "fly a mission against a real PX4 SITL build (SIH quad, headless) and print the figures",
    ),
    "config": ("companion.commands.config_cmd", "show or check the configuration"),
    "report": ("companion.commands.report", "figures and metrics of a flight log"),
    "start": ("companion.commands.ops", "fly the uploaded mission"),
    "abort": ("companion.commands.ops", "end the flight now with the failsafe action"),
    "land": ("companion.commands.ops", "land now (PX4 LAND)"),
    "status": (
        "companion.commands.ops",
        "show the daemon's state, estimator, link, rates, queue drops and loop jitter",
    ),
    "plan": ("companion.commands.plan", "plan a mission offline and print its corners, length and duration"),
    "mission": ("companion.commands.mission", "validate, import, upload or show missions"),
    "vehicle-sim": (
        "companion.commands.vehicle_sim",
        "run the PX4-like simulated vehicle (MAVLink on UDP) until Ctrl-C",
    ),
    "camera-sim": (
        "companion.commands.camera_sim",
        "run the simulator's camera: render frames from the vehicle's truth, stream them to the daemon",
    ),
    "calibrate": ("companion.commands.calibrate", "calibrate the camera from ChArUco board images"),
    "identify": (
        "companion.commands.identify",
        "fit the vehicle model (attitude loop, hover thrust, drag) from a flight log",
    ),
}
#: Every command module (for tests and docs that want them all).
COMMAND_MODULES = tuple(dict.fromkeys(module for module, _ in COMMANDS.values()))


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


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Return the argument parser: every command in full, or only ``command``'s module in full (the
    others listed by name and help, without importing them)."""
    parser = argparse.ArgumentParser(
        prog="companion",
        description="Flight-control daemon for a PX4 companion computer.",
    )
    parser.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    common = common_options()
    wanted = COMMAND_MODULES if command is None else (COMMANDS[command][0],)
    for name in wanted:
        importlib.import_module(name).register(sub, common)
    for name, (_, text) in COMMANDS.items():
        if name not in sub.choices:
            sub.add_parser(name, help=text, description=text)
    return parser


def _command_of(argv: Sequence[str]) -> str | None:
    """Return the command named in ``argv`` (the first word that is one), or None."""
    for word in argv:
        if word in COMMANDS:
            return word
        if not word.startswith("-"):
            return None
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the process exit code."""
    words = list(sys.argv[1:] if argv is None else argv)
    command = _command_of(words)
    parser = build_parser(command) if command is not None else build_parser("status")
    args = parser.parse_args(words)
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
