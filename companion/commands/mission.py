"""``companion mission validate|import|upload|show``: mission files offline, and the daemon's mission.

``validate`` and ``import`` work offline; ``upload`` validates locally (the same
:func:`companion.missions.load_and_plan` the daemon uses) and then sends the mission over the control
socket, where the daemon validates and plans it again before storing it; ``show`` prints what it holds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import msgspec
import yaml

from companion.commands import ops
from companion.errors import MissionError
from companion.missions import MISSION_VERSION, load_and_plan, parse_origin, read_qgc_plan


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add the ``mission`` subcommand and its ``validate`` and ``import`` actions."""
    p = sub.add_parser("mission", help="validate, import, upload or show missions")
    actions = p.add_subparsers(dest="mission_command", metavar="ACTION", required=True)

    v = actions.add_parser(
        "validate",
        parents=[common],
        help="check a mission file: exit 0 when it plans, 1 with the reasons otherwise",
    )
    v.add_argument("file", type=Path, metavar="FILE", help="mission file (YAML)")
    v.add_argument("--origin", metavar="LAT,LON[,ALT]", help="local origin for a mission's qgc_plan")
    v.set_defaults(run=run_validate)

    i = actions.add_parser(
        "import",
        parents=[common],
        help="turn a QGroundControl .plan into a mission file (points in local ENU about --origin)",
    )
    i.add_argument("plan", type=Path, metavar="PLAN", help="QGroundControl .plan file")
    i.add_argument("--origin", required=True, metavar="LAT,LON[,ALT]", help="local ENU origin (WGS-84)")
    i.add_argument("--name", help="mission name (default: the plan's file name)")
    i.add_argument("--altitude", type=float, default=1.0, metavar="M", help="flight altitude, m")
    i.add_argument("--speed", type=float, default=0.4, metavar="M_S", help="target speed V, m/s")
    i.add_argument("--max-normal-g", type=float, default=0.3, metavar="N", help="normal g-force limit n")
    i.add_argument("-o", "--out", type=Path, metavar="FILE", help="write here (default: stdout)")
    i.set_defaults(run=run_import)

    u = actions.add_parser(
        "upload",
        parents=[common],
        help="validate a mission here, then upload it to the running daemon (stored for the next flight)",
    )
    u.add_argument("file", type=Path, metavar="FILE", help="mission file (YAML)")
    u.add_argument("--origin", metavar="LAT,LON[,ALT]", help="local origin for a mission's qgc_plan")
    u.add_argument(
        "--socket", type=Path, help="control socket (default: daemon.control_socket of the config)"
    )
    u.set_defaults(run=run_upload)

    s = actions.add_parser("show", parents=[common], help="print the mission the daemon holds")
    s.add_argument(
        "--socket", type=Path, help="control socket (default: daemon.control_socket of the config)"
    )
    s.set_defaults(run=run_show)


def run_validate(args: argparse.Namespace) -> int:
    """Print ``FILE: ok`` with the route's figures (exit 0), or the reasons it is refused (exit 1)."""
    try:
        origin = parse_origin(args.origin) if args.origin else None
        mission, route = load_and_plan(args.file, origin)
    except MissionError as exc:
        print(f"companion: mission invalid: {exc}", file=sys.stderr)
        return 1
    corners = sum(1 for c in route.corners if c.turn != 0)
    print(
        f"{args.file}: ok: mission {mission.name}, {len(route.points_m)} points, {corners} corners, "
        f"length {route.length_m:.3f} m, duration {route.duration_s:.2f} s"
    )
    return 0


def run_import(args: argparse.Namespace) -> int:
    """Write a mission file whose points are the plan's waypoints in local ENU metres."""
    origin = parse_origin(args.origin)
    points = read_qgc_plan(args.plan, origin)
    doc = {
        "version": MISSION_VERSION,
        "name": args.name or args.plan.stem,
        "description": f"imported from {args.plan.name} about origin {origin.lat_deg}, {origin.lon_deg}, "
        f"{origin.alt_m} m",
        "frame": "enu",
        "altitude_m": args.altitude,
        "speed_m_s": args.speed,
        "max_normal_g": args.max_normal_g,
        "accel_m_s2": 0.5,
        "hold_before_s": 3.0,
        "hold_after_s": 3.0,
        "yaw": "fixed",
        "yaw_deg": 0.0,
        "points": [[round(float(x), 4), round(float(y), 4)] for x, y in points],
    }
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
    if args.out:
        args.out.write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


def upload_text(path: Path, origin_text: str | None = None) -> str:
    """Return the YAML text to upload for a mission file: the file itself, or with a QGC plan resolved."""
    origin = parse_origin(origin_text) if origin_text else None
    mission, route = load_and_plan(path, origin)
    if mission.qgc_plan is None:
        return path.read_text(encoding="utf-8")
    # The daemon cannot read files next to the operator's mission: send the imported points instead.
    doc = msgspec.to_builtins(mission)
    for key in ("qgc_plan", "origin"):
        doc.pop(key, None)
    doc["points"] = [[float(x), float(y)] for x, y in route.points_m]
    doc["frame"] = "enu"
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)


def run_upload(args: argparse.Namespace) -> int:
    """Validate FILE locally, upload it; exit 1 with the reason when it is invalid or refused."""
    try:
        text = upload_text(args.file, args.origin)
    except MissionError as exc:
        print(f"companion: mission invalid: {exc}", file=sys.stderr)
        return 1
    reply = ops.call(args, {"cmd": "mission.upload", "text": text, "name": args.file.name})
    print(
        f"uploaded mission {reply.get('name')}: {reply.get('length_m')} m, {reply.get('corners')} corners, "
        f"{reply.get('duration_s')} s"
    )
    return 0


def run_show(args: argparse.Namespace) -> int:
    """Print the daemon's mission text (exit 1 when it holds none)."""
    reply = ops.call(args, {"cmd": "mission.show"})
    sys.stdout.write(str(reply.get("text", "")))
    return 0
