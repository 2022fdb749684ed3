"""One flight of the real daemon in this process, operated over its control socket, and its report.

Shared by ``companion sim`` (against the embedded simulated vehicle, :mod:`companion.sim.realtime`) and
``companion sitl`` (against a real PX4 SITL, :mod:`companion.sim.px4`): the vehicle differs, the operator
and the figures do not.

The operator does exactly what ``companion mission upload`` / ``start`` / ``status`` do: upload the mission,
wait until the daemon is ready, start it, follow the flight to the landing (a progress line on a TTY), and
return how it ended: the executive's outcome or, when a flight ended early, the transition that ended it
as the flight log's ``events.jsonl`` recorded it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import signal
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

from companion.daemon.app import Daemon
from companion.daemon.control_socket import request
from companion.errors import CompanionError
from companion.executive import ROUTE_COMPLETE
from companion.flightlog import read_events
from companion.report import make_report

#: Called with each status the operator polls and the seconds since the start.
Progress = Callable[[dict[str, Any], float], None]

#: Daemon states during which a started flight is still going on (``status`` names them so).
FLYING_STATES = frozenset({"engaging", "takeoff", "route", "landing", "failsafe"})
#: Transitions of a flight that went as planned (from, to); ``route -> landing`` only with ROUTE_COMPLETE.
_NORMAL_TRANSITIONS = frozenset({("engaging", "takeoff"), ("takeoff", "route")})


class Peer(Protocol):
    """A process a flight depends on (the embedded simulated vehicle, PX4 SITL, the camera process)."""

    #: How messages name it ("the simulated vehicle", "PX4").
    name: str

    def alive(self) -> bool:
        """Return whether it still runs."""
        ...


@dataclass(frozen=True)
class SimResult:
    """What a real-time flight against a simulated vehicle produced."""

    completed: bool
    outcome: str
    log_dir: Path | None
    metrics: dict[str, Any]
    wall_time_s: float


@dataclass(frozen=True)
class FlightOutcome:
    """How the operated flight ended: route completed or not, the reason, the flight log directory."""

    completed: bool
    outcome: str
    flight_dir: Path | None
    start_refusals: tuple[str, ...] = ()


def ending_transition(events: Iterable[Mapping[str, Any]]) -> str | None:
    """Return the first executive transition that ended a flight early (``"route -> landing: ..."``), or
    None when the flight log shows none (the route was completed, or the flight never left the ground)."""
    for event in events:
        text = str(event.get("event", ""))
        head, sep, reason = text.partition(": ")
        src, arrow, dst = head.partition(" -> ")
        if not arrow or src not in ("engaging", "takeoff", "route"):
            continue
        if (src, dst) in _NORMAL_TRANSITIONS or (src == "route" and reason == ROUTE_COMPLETE):
            continue
        return text if sep else head
    return None


def _exited(peers: Sequence[Peer]) -> str | None:
    """Return the name of the first of ``peers`` that no longer runs, or None."""
    return next((p.name for p in peers if not p.alive()), None)


async def operate(
    socket_path: Path,
    mission_text: str,
    mission_name: str,
    peers: Sequence[Peer],
    *,
    timeout_s: float,
    ready_timeout_s: float = 30.0,
    progress: Progress | None = None,
) -> FlightOutcome:
    """Act as the operator over the control socket: upload, start when ready, follow to the landing."""

    async def call(payload: dict[str, Any]) -> dict[str, Any]:
        return await asyncio.to_thread(request, socket_path, payload, 10.0)

    t0 = time.monotonic()
    while not socket_path.exists():
        if time.monotonic() - t0 > 10.0:
            raise CompanionError("the daemon did not open its control socket within 10 s")
        await asyncio.sleep(0.05)
    reply = await call({"cmd": "mission.upload", "text": mission_text, "name": mission_name})
    if not reply.get("ok"):
        raise CompanionError(f"mission upload refused: {reply.get('error')}")
    # Wait for link + estimator, then start; a start refused because the daemon left READY between our
    # status and our start is retried until the ready timeout.
    refusals: list[str] = []
    before = 0
    while True:
        status = await call({"cmd": "status"})
        before = int(status.get("flights_completed", 0))
        if status.get("state") in ("ready", "done"):
            reply = await call({"cmd": "start"})
            if reply.get("ok"):
                break
            refusals.append(str(reply.get("error")))
        if (gone := _exited(peers)) is not None:
            raise CompanionError(f"{gone} exited before the flight started")
        if time.monotonic() - t0 > ready_timeout_s:
            last = f"; start refused {len(refusals)} times, last: {refusals[-1]}" if refusals else ""
            problem = (status.get("estimator") or {}).get("problem")
            why = f"; estimator: {problem}" if problem else ""
            raise CompanionError(
                f"not ready to fly within {ready_timeout_s:.0f} s "
                f"(state {status.get('state')}: {status.get('reason')}{why}){last}"
            )
        await asyncio.sleep(0.1)
    flight_dir: str | None = None
    started = time.monotonic()

    def ended(outcome: str, completed: bool = False) -> FlightOutcome:
        path = Path(flight_dir) if flight_dir else None
        return FlightOutcome(completed, outcome, path, tuple(refusals))

    while True:
        await asyncio.sleep(0.2)
        status = await call({"cmd": "status"})
        flight_dir = status.get("flight_log") or flight_dir
        if progress is not None:
            progress(status, time.monotonic() - started)
        state = status.get("state")
        if int(status.get("flights_completed", 0)) > before or (
            state not in FLYING_STATES and time.monotonic() - started > 2.0
        ):
            outcome = str(status.get("last_outcome") or "")
            if outcome == ROUTE_COMPLETE:
                return ended(outcome, completed=True)
            return ended(outcome or f"{state}: {status.get('reason')}")
        if (gone := _exited(peers)) is not None:
            return ended(f"{gone} exited during the flight")
        if time.monotonic() - started > timeout_s:
            await call({"cmd": "land"})
            return ended(f"timeout after {timeout_s:.0f} s")


def fly(
    daemon: Daemon,
    mission_path: Path,
    peers: Sequence[Peer],
    *,
    timeout_s: float,
    ready_timeout_s: float = 30.0,
    progress: Progress | None = None,
) -> FlightOutcome:
    """Run ``daemon`` in this process and fly ``mission_path`` with it; return how the flight ended (early,
    naming it, when one of ``peers`` exits).

    SIGINT/SIGTERM ask the daemon to stop (it lands first when airborne); the daemon is stopped at the end.
    """
    socket_path = Path(daemon.config.daemon.control_socket)
    mission_text = mission_path.read_text(encoding="utf-8")
    # A flight that ends within a status poll never shows its log directory there: find it on disk.
    log_root = daemon.log_root
    before = set(log_root.glob("*")) if log_root.is_dir() else set()

    async def main() -> FlightOutcome:
        task = asyncio.create_task(daemon.run(install_signal_handlers=False), name="daemon")
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, daemon.request_stop)
        op = asyncio.create_task(
            operate(
                socket_path,
                mission_text,
                mission_path.name,
                peers,
                timeout_s=timeout_s,
                ready_timeout_s=ready_timeout_s,
                progress=progress,
            ),
            name="operator",
        )
        try:
            done, _ = await asyncio.wait({task, op}, return_when=asyncio.FIRST_COMPLETED)
            if op in done:
                return op.result()
            op.cancel()
            task.result()
            return FlightOutcome(False, "the daemon stopped", None)
        finally:
            daemon.request_stop()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(task, 60.0)

    result = asyncio.run(main())
    if result.flight_dir is None and log_root.is_dir():
        new = sorted(set(log_root.glob("*")) - before)
        if new:
            result = replace(result, flight_dir=new[-1])
    if result.completed or result.flight_dir is None:
        return result
    # The daemon has closed the flight log: its events name the transition that ended the flight.
    reason = ending_transition(read_events(result.flight_dir / "events.jsonl"))
    return replace(result, outcome=reason) if reason else result


def write_report(flight_dir: Path, completed: bool, extra: Mapping[str, Any]) -> dict[str, Any]:
    """Write the figures and metrics.json of a flown log (with ``completed`` and ``extra``); return them."""
    metrics = make_report(flight_dir)
    metrics["completed"] = completed
    metrics.update(extra)
    (flight_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    return metrics


def progress_line(status: dict[str, Any], elapsed_s: float) -> str:
    """Return the one-line progress shown on a TTY while a flight runs."""
    loop = status.get("loop", {})
    est = status.get("estimator", {})
    link = status.get("link", {})
    age = est.get("fix_age_s")
    age_text = "-" if age is None or not math.isfinite(float(age)) else f"{float(age) * 1000:.0f} ms"
    return (
        f"[{elapsed_s:6.1f} s] {status.get('state', '?'):<10} vehicle {link.get('mode', '?'):<12} "
        f"fix age {age_text:>7}  loop p50 {loop.get('lateness_p50_ms', math.nan):.2f} ms"
    )
