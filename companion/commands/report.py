"""``companion report LOGDIR``: write a flight's figures and metrics.json, print the figures."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from companion.errors import CompanionError
from companion.report import make_report


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add the ``report`` subcommand."""
    p = sub.add_parser(
        "report",
        parents=[common],
        help="figures and metrics of a flight log",
        description="Read LOGDIR (flight.csv, events.jsonl, meta.json) and write xy.png, z.png, "
        "velocity.png, errors.png and metrics.json (into LOGDIR unless --out).",
    )
    p.add_argument("log_dir", type=Path, metavar="LOGDIR")
    p.add_argument("--out", type=Path, help="write the figures and metrics here instead")
    p.add_argument("--settle", type=float, default=1.0, help="seconds of the first hold ignored by hover std")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Write the report; exit 1 when the log cannot be read."""
    if not (args.log_dir / "flight.csv").is_file():
        raise CompanionError(f"{args.log_dir}: not a flight log (no flight.csv)")
    try:
        metrics = make_report(args.log_dir, args.out, settle_s=args.settle)
    except (OSError, ValueError) as exc:
        raise CompanionError(f"{args.log_dir}: cannot read the flight log: {exc}") from None
    print(json.dumps(metrics, indent=2))
    return 0
