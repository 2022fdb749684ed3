"""Faults survived end to end: the real daemon and vehicle-sim processes with injected link, camera, vehicle
and disk faults, and hostile input at the daemon's socket and UDP ports (README "Faults and bad input").

Each test flies one rig (the short hop, or a 3.2 m line for the camera faults) and asserts the behaviour the
README's table states, from the flight log and ``status``. Real time on a VM that stalls up to ~0.1 s: the
assertions hold RMS and percentiles with margin, never single worst samples.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from daemon_harness import SHORT_HOP, SimRig

from companion.flightlog import read_events, read_table
from companion.report import make_report

#: A longer mission for the camera fault windows: 2 m east, 1.2 m north at 0.3 m/s (a ~12 s route).
FAULT_LINE = """\
version: 1
name: fault-line
altitude_m: 1.0
speed_m_s: 0.3
max_normal_g: 0.3
accel_m_s2: 0.5
hold_before_s: 1.0
hold_after_s: 1.0
yaw: fixed
yaw_deg: 0.0
points: [[0.0, 0.0], [2.0, 0.0], [2.0, 1.2]]
geofence: {min_x_m: -0.5, max_x_m: 2.5, min_y_m: -0.5, max_y_m: 1.7, min_z_m: 0.2, max_z_m: 2.0}
"""


@pytest.fixture
def make_rig(tmp_path: Path) -> Iterator[Any]:
    rigs: list[SimRig] = []

    def make(name: str = "rig", **extra: dict[str, Any]) -> SimRig:
        (tmp_path / name).mkdir()
        rig = SimRig(tmp_path / name, extra=extra).start()
        rigs.append(rig)
        return rig

    try:
        yield make
    finally:
        for rig in rigs:
            rig.stop()


def _columns(flight: Path) -> dict[str, Any]:
    return read_table(flight / "flight.csv")


def _route_errors(cols: dict[str, Any], source: str = "true") -> tuple[np.ndarray, np.ndarray]:
    """Return (route time since its start, |p - p_ref|) over the route rows with a known position."""
    route = np.array([p == "route" for p in cols["phase"]])
    p = np.stack([cols[f"{source}_{a}_m"] for a in "xyz"], axis=1)[route]
    ref = np.stack([cols[f"ref_{a}_m"] for a in "xyz"], axis=1)[route]
    t = np.asarray(cols["t_s"])[route]
    ok = np.all(np.isfinite(p), axis=1)
    return t[ok] - t[0], np.asarray(np.linalg.norm(p[ok] - ref[ok], axis=1))


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _story(rig: SimRig) -> str:
    """Return the daemon's transitions, warnings and errors (for failure messages)."""
    lines = []
    for e in rig.events():
        if e.get("event") == "executive" or e.get("level") in ("warning", "error"):
            when = str(e.get("timestamp", ""))[11:23]
            lines.append(f"{when} {e.get('event')} {e.get('transition', '')} {e.get('error', '')}")
    return "\n".join(lines[-40:])


def _events(flight: Path) -> list[str]:
    return [str(e["event"]) for e in read_events(flight / "events.jsonl")]


def test_that_the_route_is_flown_within_5_cm_rms_with_10_percent_loss_and_20_ms_jitter(
    make_rig: Any,
) -> None:
    faults = {"enabled": True, "seed": 3, "loss": 0.10, "jitter_ms": 20.0}
    rig = make_rig(link={"faults": faults})
    status = rig.fly(SHORT_HOP)
    assert status["last_outcome"] == "route complete", _story(rig)
    counters = status["link"]["counters"]
    for direction in ("rx", "tx"):
        sent = counters[f"fault_{direction}_packets"]
        lost = counters[f"fault_{direction}_lost"]
        # The faults really happened, at the configured rate (binomial: 5 sigma of n = sent).
        assert sent > 1000 and abs(lost / sent - 0.10) < 5 * np.sqrt(0.09 / sent), (direction, lost, sent)
        assert counters[f"fault_{direction}_delayed"] >= 0.99 * (sent - lost)
    flight = rig.flight_dirs()[-1]
    metrics = make_report(flight)
    _, errors = _route_errors(_columns(flight))
    assert len(errors) > 300
    assert metrics["track_rms_m"] <= 0.05 and _rms(errors) <= 0.05
    assert float(np.percentile(errors, 95)) <= 0.10
    rms_mm, max_mm = metrics["track_rms_m"] * 1000, metrics["track_max_m"] * 1000
    print(f"10 % loss + 20 ms jitter: track RMS {rms_mm:.1f} mm, max {max_mm:.1f} mm")


def _control_socket_garbage(rng: np.random.Generator) -> list[bytes]:
    """Return hostile control-socket lines: random bytes, malformed JSON, wrong types, unknown commands,
    and mission uploads that are aliases bombs, too deep, too big or nonsense (never a valid abort/land)."""
    lines = [
        bytes(rng.integers(0, 256, int(rng.integers(1, 400)), dtype=np.uint8)) + b"\n" for _ in range(60)
    ]
    bomb = "a: &a [x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [{', '.join([f'*{p}'] * 8)}]\n" for p, c in zip("abcdefgh", "bcdefghi", strict=True)
    )
    payloads: list[Any] = [
        [1, 2],
        "status",
        {"cmd": 7},
        {"cmd": None},
        {"cmd": "fly"},
        {"cmd": "STATUS"},
        {"cmd": "mission.upload"},
        {"cmd": "mission.upload", "text": 12},
        {"cmd": "mission.upload", "text": ["a"]},
        {"cmd": "mission.upload", "text": bomb},
        {"cmd": "mission.upload", "text": "[" * 5000},
        {"cmd": "mission.upload", "text": "a: !!timestamp 2001"},
        {"cmd": "mission.upload", "text": "version: 1\npoints: " + "[[0, 0], [1, 1]] " * 30000},
        {"cmd": "mission.upload", "text": "name: x\nversion: 1\npoints: [[0, 0]]"},
        {"cmd": "mission.upload", "text": "\x00\xff"},
        {"cmd": "start"},  # refused: a flight is in progress
        {"cmd": "status", "extra": {"deep": [[[[[]]]]]}},
    ]
    lines += [json.dumps(p).encode() + b"\n" for p in payloads]
    lines.append(b'{"cmd": "status", "pad": "' + b"x" * (1 << 20) + b'"}\n')  # over the 1 MiB limit
    lines.append(b'{"cmd": "status"' + b" " * 5000)  # no newline: an incomplete request
    return lines


def _send_line(path: Path, line: bytes) -> bytes:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10.0)
        s.connect(str(path))
        try:
            s.sendall(line)
            s.shutdown(socket.SHUT_WR)
        except OSError:  # the daemon may close an oversized request before reading it all
            pass
        buf = b""
        try:
            while chunk := s.recv(65536):
                buf += chunk
        except OSError:
            pass
    return buf


def test_that_duplicates_reordering_corruption_a_slow_disk_and_hostile_input_leave_the_flight_flown(
    make_rig: Any,
) -> None:
    faults = {
        "enabled": True,
        "seed": 5,
        "loss": 0.01,
        "jitter_ms": 5.0,
        "duplicate": 0.03,
        "reorder": 0.03,
        "corrupt": 0.02,
        "corrupt_bytes": 2,
    }
    rig = make_rig(
        link={"faults": faults}, daemon={"log_queue_rows": 200, "faults": {"log_write_delay_ms": 20.0}}
    )
    rig.poll(lambda s: s["state"] in ("ready", "done"), 40.0, "the daemon to be ready")
    assert rig.request({"cmd": "mission.upload", "text": SHORT_HOP.read_text()})["ok"]
    assert rig.request({"cmd": "start"})["ok"]
    rig.poll(lambda s: s["state"] == "route", 40.0, "the route to start")

    # Hostile input while flying: the control socket, and datagrams from strangers on both UDP ports.
    rng = np.random.default_rng(11)
    replies = [_send_line(rig.socket, line) for line in _control_socket_garbage(rng)]
    answered = [json.loads(r.splitlines()[0]) for r in replies if r.strip()]
    # Every line got an answer: a clear error, or (for the one well-formed status with extra keys) a status.
    assert all((a.get("ok") is False and a.get("error")) or "state" in a for a in answered), answered
    assert len(answered) >= 70
    errors = " | ".join(a.get("error", "") for a in answered)
    for expected in ("malformed request", "unknown command 'fly'", "aliases", "nested deeper", "larger than"):
        assert expected in errors, expected
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        for k in range(400):
            junk = bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8))
            port = rig.companion_port if k % 2 else rig.truth_port
            stranger.sendto(b"\xfd" + junk if k % 3 == 0 else junk, ("127.0.0.1", port))
            time.sleep(0.002)  # paced: a flood would only measure the OS's socket buffer
    during = rig.poll(lambda s: s["link"]["counters"]["foreign_packets"] >= 100, 5.0, "strangers counted")
    assert during["state"] in ("route", "landing") and during["link"]["ok"]

    status = rig.poll(lambda s: s["flights_completed"] >= 1, 90.0, "the flight to end")
    assert status["last_outcome"] == "route complete", _story(rig)
    counters = status["link"]["counters"]
    for name in (
        "rx_duplicated",
        "rx_reordered",
        "rx_corrupted",
        "tx_duplicated",
        "tx_reordered",
        "tx_corrupted",
    ):
        assert counters[f"fault_{name}"] > 0, name
    # Corrupted frames are refused by the codec's CRC and framing checks, never delivered.
    refused = sum(counters[f"parse_{k}"] for k in ("bad_crc", "garbage_bytes", "truncated", "malformed"))
    assert refused > 0 and counters["parse_frames_ok"] > 1000
    assert status["loop"]["lateness_p50_ms"] < 1.0
    assert status["control_socket"]["errors"] >= 60 and status["control_socket"]["internal_errors"] == 0

    flight = rig.flight_dirs()[-1]
    deadline = time.monotonic() + 30.0  # the slow disk is still writing the queued rows
    while time.monotonic() < deadline and not any(e.startswith("log closed") for e in _events(flight)):
        time.sleep(0.2)
    events = _events(flight)
    transitions = [e.get("transition") for e in rig.events() if e.get("event") == "executive"]
    flown = [t for t in transitions if t and ("engaged" in t or "route complete" in t or "landed" in t)]
    assert flown and all(t in events for t in flown), (flown, events)
    assert events[-1].startswith("log closed")
    closed = [e for e in rig.events() if e.get("event") == "flight log closed"]
    assert closed and closed[-1]["rows_dropped"] > 0, "the slow disk must have cost rows (counted)"
    _, errors_m = _route_errors(_columns(flight))
    assert len(errors_m) > 100 and _rms(errors_m) <= 0.05
    print(f"hostile rig: {closed[-1]['rows_dropped']} rows dropped, route RMS {_rms(errors_m) * 1000:.1f} mm")
