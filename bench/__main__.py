"""Run the benchmark groups and print one JSON object of figures (units in the keys: _us, _ms, _fps, _x)."""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

#: Benchmark groups: module bench.<name> with ``run() -> dict[str, float]``.
GROUPS = [
    "control",
    "lockstep",
    "planner",
    "ekf",
    "vision",
    "link",
    "loop",
    "scenarios",
    "fades",
    "soak",
    "budget",
    "px4",
]
#: Groups that run only when named with --only (long: soak flies for COMPANION_SOAK_MINUTES, default 30;
#: budget flies route A four times under CPU quotas; fades searches a fade's worst moment in every scenario,
#: about an hour on a loaded 2-core VM; px4 needs a PX4 SITL build in COMPANION_PX4_BUILD and flies
#: real-time flights on it).
OPT_IN = {"fades", "soak", "budget", "px4"}


def machine() -> dict[str, Any]:
    """Return a description of the machine the figures come from."""
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the selected groups; print and optionally write the figures."""
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    parser.add_argument(
        "--only", nargs="+", choices=GROUPS, metavar="NAME", help=f"groups to run ({', '.join(GROUPS)})"
    )
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the figures as one JSON object")
    args = parser.parse_args(argv)
    figures: dict[str, Any] = {"machine": machine()}
    for name in args.only or [g for g in GROUPS if g not in OPT_IN]:
        t0 = time.perf_counter()
        module = importlib.import_module(f"bench.{name}")
        group: dict[str, float] = module.run()
        figures[name] = group
        print(f"[{name}] ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
        for key, value in group.items():
            print(f"  {key:42s} {value:12.3f}", file=sys.stderr)
    text = json.dumps(figures, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
