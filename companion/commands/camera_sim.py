"""``companion camera-sim``: the simulator's camera as a process — vehicle truth in, rendered frames out.

Listens for HIL_STATE_QUATERNION (PX4 SITL's SIH sends it to 127.0.0.1:19410; so does
``companion vehicle-sim``), renders what the configured camera sees (``camera``, ``vision`` sections of the
config: geometry, markers, intrinsics, photometry, fps) and streams the frames on a Unix socket to the
daemon (``camera.source: ipc``, ``camera.socket``). ``--forward-truth`` relays the truth datagrams to the
daemon's own truth port (``link.truth.listen``) for its flight log.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from companion.config import load_config
from companion.errors import CompanionError
from companion.log import configure_logging


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add the ``camera-sim`` subcommand."""
    p = sub.add_parser(
        "camera-sim",
        parents=[common],
        help="run the simulator's camera: render frames from the vehicle's truth, stream them to the daemon",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--socket", type=Path, metavar="PATH", help="Unix socket to serve frames on (default: camera.socket)"
    )
    p.add_argument(
        "--truth",
        metavar="CONN",
        help="where the truth arrives (default: link.truth.listen, e.g. udpin:127.0.0.1:19410)",
    )
    p.add_argument(
        "--truth-rate", type=float, metavar="HZ", help="truth rate to ask for (default: link.truth.rate_hz)"
    )
    p.add_argument(
        "--forward-truth", metavar="CONN", help="relay every truth datagram here, e.g. udpout:127.0.0.1:19411"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Serve frames until SIGINT/SIGTERM; exit 0 (1 when a socket cannot be opened)."""
    from msgspec.structs import replace

    from companion.sim.camera_sim import run_camera_sim

    config = load_config(args.config, args.overrides)
    configure_logging(config.logging)
    truth = config.link.truth
    if args.truth:
        truth = replace(truth, listen=args.truth)
    if args.truth_rate is not None:
        truth = replace(truth, rate_hz=args.truth_rate)
    path = args.socket or Path(config.camera.socket)
    try:
        return run_camera_sim(config, path, truth, args.forward_truth)
    except (CompanionError, OSError) as exc:
        print(f"companion camera-sim: {exc}", file=sys.stderr)
        return 1
