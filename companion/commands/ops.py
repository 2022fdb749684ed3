"""Operator commands against the running daemon: ``companion start|abort|land|status``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from companion.config import load_config
from companion.daemon.control_socket import request
from companion.errors import CompanionError


def _socket_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--socket", type=Path, help="control socket (default: daemon.control_socket of the config)"
    )


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add ``start``, ``abort``, ``land`` and ``status``."""
    for name, text in (
        ("start", "fly the uploaded mission"),
        ("abort", "end the flight now with the failsafe action"),
        ("land", "land now (PX4 LAND)"),
        ("status", "show the daemon's state, estimator, link, rates, queue drops and loop jitter"),
    ):
        p = sub.add_parser(name, parents=[common], help=text, description=text)
        _socket_option(p)
        if name == "status":
            p.add_argument("--json", action="store_true", help="print the raw status object")
        if name == "start":
            p.add_argument(
                "--wait",
                type=float,
                default=30.0,
                metavar="S",
                help="wait this long for OFFBOARD to engage (exit 1 if the start falls back; 0: do not wait)",
            )
        p.set_defaults(run=run, op=name)


def socket_path(args: argparse.Namespace) -> Path:
    """Return the control socket the CLI should talk to."""
    if getattr(args, "socket", None):
        return Path(args.socket)
    return Path(load_config(args.config, args.overrides).daemon.control_socket)


def call(args: argparse.Namespace, payload: dict[str, Any]) -> dict[str, Any]:
    """Send a request; raise CompanionError with the daemon's message when it refuses."""
    reply = request(socket_path(args), payload)
    if not reply.get("ok"):
        raise CompanionError(str(reply.get("error", "refused")))
    return reply


def format_status(s: dict[str, Any]) -> str:
    """Return the human-readable status."""
    lines = [f"state        {s.get('state')}  ({s.get('reason', '')})"]
    link = s.get("link", {})
    up = "up" if link.get("ok") else "DOWN"
    lines.append(f"vehicle      mode {link.get('mode')}, armed {link.get('armed')}, link {up}")
    est = s.get("estimator", {})
    verdict = "ok" if est.get("ok") else f"NOT READY ({est.get('problem') or 'unknown'})"
    lines.append(f"estimator    {verdict}, last fix {est.get('fix_age_s')} s ago")
    if s.get("mission"):
        lines.append(f"mission      {s['mission'].get('name')} ({s['mission'].get('duration_s')} s)")
    loop = s.get("loop", {})
    if loop:
        p50, p99 = loop.get("lateness_p50_ms", 0.0), loop.get("lateness_p99_ms", 0.0)
        lines.append(
            f"loop         lateness p50 {p50:.2f} ms, p99 {p99:.2f} ms, "
            f"{int(loop.get('late_ticks', 0))} ticks > 2 ms, {int(loop.get('skipped_ticks', 0))} skipped"
        )
    cpu = s.get("cpu")
    if cpu:
        threads = ", ".join(f"{k} {v:.1f} s" for k, v in cpu.get("threads_cpu_s", {}).items())
        sections = ", ".join(f"{k} {v:.1f} s" for k, v in cpu.get("loop_sections_cpu_s", {}).items())
        lines.append(
            f"cpu          {cpu.get('percent_of_core')} % of a core now, "
            f"{cpu.get('percent_of_core_since_start')} % since start; threads: {threads}; loop: {sections}"
        )
    for name, q in s.get("queues", {}).items():
        lines.append(f"queue        {name}: {q}")
    start = s.get("last_start")
    if start:
        why = f": {start['reason']}" if start.get("reason") else ""
        lines.append(f"last start   #{start.get('id')} {start.get('state')}{why}")
    if s.get("flights_completed") is not None:
        lines.append(f"flights      {s['flights_completed']} completed; last: {s.get('last_outcome') or '-'}")
    return "\n".join(lines)


def wait_for_start(args: argparse.Namespace, start_id: int, wait_s: float) -> int:
    """Follow start ``start_id`` until OFFBOARD engages (0) or the start falls back (1, printing why)."""
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        start = call(args, {"cmd": "status"}).get("last_start") or {}
        if start.get("id") == start_id and start.get("state") == "engaged":
            print("OFFBOARD engaged: taking off")
            return 0
        if start.get("id") == start_id and start.get("state") == "fell_back":
            print(f"companion: start failed: {start.get('reason') or 'the start fell back'}", file=sys.stderr)
            return 1
        time.sleep(0.1)
    print(f"still engaging after {wait_s:g} s (waiting for OFFBOARD: the pilot's switch, or PX4)")
    return 0


def run(args: argparse.Namespace) -> int:
    """Send the operator command; exit 1 with the daemon's message when it refuses or is not running."""
    reply = call(args, {"cmd": args.op})
    if args.op == "status":
        print(json.dumps(reply, indent=2, default=str) if args.json else format_status(reply))
        return 0
    print(reply.get("message", "ok"), file=sys.stdout)
    if args.op == "start" and args.wait > 0 and isinstance(reply.get("start_id"), int):
        return wait_for_start(args, int(reply["start_id"]), args.wait)
    return 0
