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
from daemon_harness import SHORT_HOP, SimRig, exchange

from companion.flightlog import read_events, read_table
from companion.report import make_report

#: A longer mission for the camera fault windows (a ~12 s route), kept 0.5 m inside the camera's view so
#: that a drift on prediction does not also put the marker at the image border.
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
points: [[0.0, 0.5], [2.0, 0.5], [2.0, 1.7]]
geofence: {min_x_m: -0.5, max_x_m: 2.5, min_y_m: -0.5, max_y_m: 2.2, min_z_m: 0.2, max_z_m: 2.0}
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


def test_that_loss_bursts_keep_the_estimate_and_the_route_flown_within_the_geofence_margin(
    make_rig: Any,
) -> None:
    # 200 ms radio fades, one starting every 0.77 s in each direction: every second of the flight has one,
    # so its worst moments (the corner, the ramps) are caught, not left to the luck of a Poisson draw (one
    # every 5 s on average put 2 fades on the route, and the old corners passed). Not every 1.0 s: locked to
    # the 1 Hz heartbeat's phase, such fades can swallow every heartbeat (seen: "link lost" 4 times on the
    # ground); 0.77 s slides 0.23 s past it each beat, so no two in a row are lost. A fade on the uplink is
    # invisible to the daemon: PX4 holds the last setpoint it got while the filter propagates the commands it
    # sent, and the autopilot's attitude is refused by the gate until the filter re-locks onto it
    # (estimator.attitude_reset_after). The commands must never be so far from what the vehicle does that
    # holding one for a fade throws it off: with the shipped missions' jerk-limited corners and ramps a
    # 200 ms fade at the worst moment moves the vehicle ~0.08 m in lockstep (README "Uplink fades"), so the
    # route is flown to its end, its worst error well inside the geofence's 0.5 m margin.
    faults = {"enabled": True, "seed": 8, "burst_per_s": 1.3, "burst_ms": 200.0, "burst_regular": True}
    rig = make_rig(link={"faults": faults})
    rig.poll(lambda s: s["state"] in ("ready", "done"), 40.0, "the daemon to be ready")
    assert rig.request({"cmd": "mission.upload", "text": SHORT_HOP.read_text(), "name": SHORT_HOP.name})["ok"]
    rig.poll(lambda s: s.get("mission") is not None, 10.0, "the mission to load")
    assert rig.request({"cmd": "start"})["ok"]
    # Uplink fades that began during the route (the counters at its start and end): for the printout.
    ended = lambda s: s["flights_completed"] >= 1  # noqa: E731
    on_route = rig.poll(lambda s: s["state"] == "route" or ended(s), 60.0, "the route")
    after_route = rig.poll(lambda s: s["state"] != "route" or ended(s), 60.0, "the end of the route")
    status = rig.poll(ended, 60.0, "the flight to end")
    outcome = status["last_outcome"]
    assert outcome == "route complete", _story(rig)
    assert status["link"]["armed"] is False and status["link"]["landed_state"] == "ON_GROUND"
    counters = status["link"]["counters"]
    assert counters["fault_rx_bursts"] >= 1 and counters["fault_tx_bursts"] >= 1, counters
    flight = rig.flight_dirs()[-1]
    cols = _columns(flight)
    # On the route (1 m up, 3 m from the camera); the takeoff starts on the ground 4 m away, where the
    # fixes themselves scatter by centimetres.
    route_rows = np.array([s == "route" for s in cols["state"]])
    est_err = _norm(cols, "est", "true", route_rows)
    assert len(est_err) > 300 and float(np.percentile(est_err, 95)) < 0.05
    metrics = make_report(flight)
    _, errors = _route_errors(cols)
    assert len(errors) > 300
    # Bounds: DESIGN's real-time bars without faults are RMS 30 mm, max 80 mm; a worst-moment fade adds
    # ~0.08 m (lockstep) and a host stall of ~0.1 s on top of it is a longer fade. 0.2 m keeps 0.3 m of the
    # 0.5 m geofence margin; a fade that throws the vehicle off (as 13.8 m/s^3 corners did) costs metres.
    # (RMS 50 mm, as for 10 % loss: the fades take 26 % of every second; 17-36 mm in 3 runs, busy core.)
    assert metrics["track_rms_m"] <= 0.05 and _rms(errors) <= 0.05
    assert metrics["track_max_m"] <= 0.2
    health = status["estimator"]["health"]
    route_bursts = (
        after_route["link"]["counters"]["fault_tx_bursts"] - on_route["link"]["counters"]["fault_tx_bursts"]
    )
    assert route_bursts >= 8, route_bursts  # 1.3 a second on a route of 7.8 s (status is polled at ~5 Hz)
    print(
        f"bursts: {outcome}; {route_bursts} uplink fades began on the route; estimate error p95 "
        f"{np.percentile(est_err, 95) * 1000:.1f} mm, route RMS {metrics['track_rms_m'] * 1000:.1f} mm, "
        f"max {metrics['track_max_m'] * 1000:.1f} mm, attitude resets {health['attitude_resets']}"
    )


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


def _request_lines(data: bytes) -> int:
    """Return how many requests the control socket reads in ``data``: each newline ends one, and a last
    line without a newline is one when it holds more than whitespace."""
    *full, tail = data.split(b"\n")
    return len(full) + (1 if tail.strip() else 0)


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
    rig.upload_and_start(SHORT_HOP)
    on_route = rig.poll(lambda s: s["state"] == "route", 40.0, "the route to start")

    # Hostile input while flying: the control socket, and datagrams from strangers on both UDP ports.
    rng = np.random.default_rng(11)
    lines = _control_socket_garbage(rng)
    replies = [exchange(rig.socket, line).splitlines() for line in lines]
    # One reply per request line (random bytes often hold several newlines); a request over the size limit
    # is answered once and its connection closed.
    wanted = [1 if len(line) > 1 << 20 else _request_lines(line) for line in lines]
    pairs = enumerate(zip(replies, wanted, strict=True))
    unanswered = [(i, len(r), n, lines[i][:40]) for i, (r, n) in pairs if len(r) != n]
    assert not unanswered, f"not one reply per request (line, replies, requests, start): {unanswered}"
    answered = [json.loads(reply) for r in replies for reply in r]
    # Each answer is a clear error, but for the one well-formed status with extra keys: a status.
    statuses = [a for a in answered if "state" in a]
    assert len(statuses) == 1 and statuses[0]["ok"] is True, statuses
    assert all(a.get("ok") is False and a.get("error") for a in answered if "state" not in a), answered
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
    # The hostile lines and stranger datagrams do not hold the loop up: its lateness p50 over the flight stays
    # < 1 ms, or near what it was before them on a host that makes it later (10-28 % steal this stop:
    # 1.0-3.8 ms p50 with another process busy on the second core, before and after this stop's changes).
    before = on_route["loop"]["lateness_p50_ms"]
    assert status["loop"]["lateness_p50_ms"] < max(1.0, 1.5 * before + 0.5), (before, status["loop"])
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
    closed = [e for e in rig.events() if e.get("event") == "flight log closing"]
    assert closed and closed[-1]["rows_dropped"] > 0, "the slow disk must have cost rows (counted)"
    _, errors_m = _route_errors(_columns(flight))
    assert len(errors_m) > 100 and _rms(errors_m) <= 0.05
    print(f"hostile rig: {closed[-1]['rows_dropped']} rows dropped, route RMS {_rms(errors_m) * 1000:.1f} mm")


def _window_rows(cols: dict[str, Any], t0: float, t1: float) -> np.ndarray:
    """Return a mask of the rows whose time since the route state began is in [t0, t1)."""
    state = np.array([s == "route" for s in cols["state"]])
    t = np.asarray(cols["t_s"])
    start = t[state][0]
    return np.asarray(state & (t - start >= t0) & (t - start < t1))


def _norm(cols: dict[str, Any], a: str, b: str, rows: np.ndarray) -> np.ndarray:
    d = np.stack([cols[f"{a}_{k}_m"] - cols[f"{b}_{k}_m"] for k in "xyz"], axis=1)[rows]
    return np.asarray(np.linalg.norm(d[np.all(np.isfinite(d), axis=1)], axis=1))


#: The camera faults of one flight, in seconds after the route state begins (its moving part is 1-12.3 s).
CAMERA_WINDOWS = [
    {"kind": "false_marker", "start_s": 1.2, "duration_s": 0.8, "marker_id": 7},
    {"kind": "dropout", "start_s": 2.0, "duration_s": 2.0},
    {"kind": "freeze", "start_s": 6.0, "duration_s": 1.0},
    {"kind": "false_marker", "start_s": 7.6, "duration_s": 0.5, "marker_id": 0},
    {"kind": "half_out_of_view", "start_s": 8.6, "duration_s": 1.0},
    {
        "kind": "false_marker",
        "start_s": 8.9,
        "duration_s": 0.3,
        "marker_id": 0,
        "position_px": [420.0, 120.0],
    },
]


def _fault_spans(flight: Path) -> list[tuple[float, float]]:
    """Return (start, end) of each camera fault window from the flight's events, in the order they began."""
    started: dict[str, list[float]] = {}
    spans: list[tuple[float, float]] = []
    for e in read_events(flight / "events.jsonl"):
        words = str(e["event"]).split()
        if words[:2] == ["camera", "fault"] and words[3] == "started":
            started.setdefault(words[2], []).append(e["t_s"])
        elif words[:2] == ["camera", "fault"] and words[3] == "ended":
            spans.append((started[words[2]].pop(0), e["t_s"]))
    return sorted(spans)


def test_that_camera_dropout_freeze_decoys_and_a_cut_marker_are_flown_through_on_prediction(
    make_rig: Any, tmp_path: Path
) -> None:
    mission = tmp_path / "fault-line.yaml"
    mission.write_text(FAULT_LINE)
    rig = make_rig(camera={"faults": {"relative_to": "route", "windows": CAMERA_WINDOWS}})
    on_route, status = rig.fly_watching(mission)
    assert status["last_outcome"] == "route complete", _story(rig)
    flight = rig.flight_dirs()[-1]
    cols = _columns(flight)
    age = np.asarray(cols["fix_age_s"])
    # The frame rate the camera really kept over the flight (a loaded host renders fewer than the nominal
    # 20 fps), from the daemon's counters: fix ages and fault counts are judged against it.
    span_s = status["t_s"] - on_route["t_s"]
    delivered = status["camera_faults"]["frames"] - on_route["camera_faults"]["frames"]
    fps = delivered / span_s
    # A fix is at most two frame periods and its capture -> use latency old: the latency as this flight
    # measured it (its p90, as the ages are judged at their p90). 50 ms was assumed: a busy second core
    # made the p90 age 159 ms against 150; with the flight's median latency, 165.2 against 164.8 ms.
    latency_s = float(np.nanpercentile(np.asarray(cols["latency_ms"], dtype=np.float64), 90)) / 1000.0
    fresh_s = 2.0 / fps + latency_s
    report: list[str] = [f"camera {fps:.1f} fps, capture -> use {latency_s * 1000:.0f} ms"]

    def window(t0: float, t1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = _window_rows(cols, t0, t1)
        return age[rows], _norm(cols, "true", "ref", rows), _norm(cols, "est", "true", rows)

    # A stray marker (id 7): ignored, fixes keep coming at the camera's rate.
    a, track, est = window(1.3, 2.0)
    assert np.percentile(a, 90) < fresh_s and _rms(track) < 0.04
    # 2 s without any frame (under max_fix_age_s 2.5): flown on prediction (dead reckoning drifts ~0.2 m),
    # then the first fixes are accepted at once and the vehicle is back on the route within a second.
    a, track, est = window(2.0, 4.0)
    assert a.max() > 1.8, "the dropout really starved the estimator"
    assert float(np.percentile(track, 95)) < 0.30 and float(np.percentile(est, 95)) < 0.30
    report.append(f"dropout 2 s: drift p95 {np.percentile(est, 95) * 1000:.0f} mm")
    a, track, est = window(4.3, 5.0)
    assert np.percentile(a, 90) < fresh_s and float(np.percentile(est, 95)) < 0.03, "the estimate recovered"
    a, track, est = window(5.3, 6.0)
    assert float(np.percentile(track, 95)) < 0.06, "back on the route"
    # A frozen camera (the same image, fresh timestamps): refused, flown on prediction like a dropout.
    a, track, est = window(6.2, 7.0)
    assert a.max() > 0.7 and float(np.percentile(est, 95)) < 0.12
    report.append(f"freeze 1 s: est p95 {np.percentile(est, 95) * 1000:.0f} mm")
    # A twin of the vehicle's marker in view: both refused (fixes stop), flown on prediction.
    a, track, est = window(7.6, 8.1)
    assert a.max() > 0.4 and float(np.percentile(est, 95)) < 0.12
    # The marker cut by the image border: no fix (never a wrong one) ...
    a, track, est = window(8.65, 8.9)
    assert a.min() > 0.05 and float(np.percentile(est, 95)) < 0.12
    # ... while a lone decoy offers positions ~1 m off: the EKF's gate refuses them, the estimate holds.
    a, track, est = window(8.9, 9.6)
    assert float(np.percentile(est, 95)) < 0.12 and float(np.percentile(track, 95)) < 0.15
    offered = _norm(cols, "fix", "true", _window_rows(cols, 8.95, 9.2))
    assert float(np.median(offered)) > 0.3, "the decoy really offered wrong positions"
    report.append(f"cut marker + decoy: est p95 {np.percentile(est, 95) * 1000:.0f} mm")
    # The windows happened where and as long as configured: each started at its first frame inside and
    # ended at the first frame after (a frame period and a host stall late at most).
    events_t = read_events(flight / "events.jsonl")
    route_start = next(e["t_s"] for e in events_t if e["event"].endswith("at the route's start"))
    for w, (t0, t1) in zip(CAMERA_WINDOWS, _fault_spans(flight), strict=True):
        late_s = t0 - (route_start + w["start_s"])
        assert 0.0 <= late_s <= 0.2 and abs((t1 - t0) - w["duration_s"]) <= 0.2, (w, late_s, t1 - t0)
    # ... and held every frame the camera delivered in them (at the rate it kept); the vision thread took
    # its share of the frames offered to it (the newest frame wins).
    offered = delivered - (status["camera_faults"]["dropped"] - on_route["camera_faults"]["dropped"])
    share = (status["vision"]["frames"] - on_route["vision"]["frames"]) / offered

    def frames_in(kind: str, cut_s: float = 0.0) -> float:
        return fps * (sum(w["duration_s"] for w in CAMERA_WINDOWS if w["kind"] == kind) - cut_s)

    faults, vision = status["camera_faults"], status["vision"]
    counted = {
        "dropped": (faults["dropped"], frames_in("dropout")),
        "frozen": (faults["frozen"], frames_in("freeze")),
        "false markers": (faults["false_markers"], frames_in("false_marker")),
        # Refused by the vision pipeline (a cut marker: but where the lone decoy stands in for it).
        "frozen seen": (vision["frozen"], share * frames_in("freeze")),
        "twins seen": (vision["duplicate_id"], share * fps * 0.5),
        "cut seen": (vision["no_marker"] + vision["at_border"], share * frames_in("half_out_of_view", 0.3)),
    }
    report.append(f"vision took {share:.0%}")
    for name, (count, expected) in counted.items():
        assert count >= 0.8 * expected - 1, (name, count, expected, fps, share)
        if not name.endswith("seen"):  # the vision counts include frames from before the flight
            assert count <= 1.2 * expected + 1, (name, count, expected, fps)
        report.append(f"{name} {count} of {expected:.1f}")
    events = _events(flight)
    assert sum(e.startswith("camera fault") for e in events) == 2 * len(CAMERA_WINDOWS)
    a, track, est = window(10.8, 12.3)
    assert float(np.percentile(track, 95)) < 0.03, "the end of the route is flown as without faults"
    print("camera faults:", "; ".join(report))


def test_that_a_camera_dropout_longer_than_max_fix_age_lands_after_flying_on_prediction(
    make_rig: Any,
) -> None:
    windows = [{"kind": "dropout", "start_s": 2.5, "duration_s": 2.0}]
    rig = make_rig(camera={"faults": {"windows": windows}}, executive={"max_fix_age_s": 1.0})
    status = rig.fly(SHORT_HOP)
    assert status["last_outcome"].startswith("failsafe (no camera fix for 1."), _story(rig)
    assert status["last_outcome"].endswith(": land") and status["link"]["armed"] is False
    flight = rig.flight_dirs()[-1]
    cols = _columns(flight)
    transitions = [(e["t_s"], e["event"]) for e in read_events(flight / "events.jsonl")]
    start = next(t for t, e in transitions if e.endswith("at the route's start"))
    dropout = next(t for t, e in transitions if e.startswith("camera fault dropout started"))
    failsafe = next(t for t, e in transitions if "failsafe (no camera fix" in e)
    # The log says what the camera path was doing when the fixes stopped: when the last frame was handed
    # over, and the capture and vision counters.
    why = next(e for _, e in transitions if e.startswith("camera: last frame handed over"))
    assert "capture (at that frame) {'frames':" in why and "vision {'frames':" in why, why
    assert "nan" not in why.split(";")[0], why
    # Timed from what happened, not from the nominal camera rate: the dropout began at its first dropped
    # frame (a frame period and a host stall after 2.5 s at most), and the last fix is the one the flight log
    # holds at the failsafe (captured before the dropout, by a loaded camera maybe well before).
    assert 0.0 <= dropout - (start + 2.5) <= 0.2, dropout - start
    t_s, age = np.asarray(cols["t_s"]), np.asarray(cols["fix_age_s"])
    last = np.flatnonzero(t_s < failsafe)[-1]
    last_fix = float(t_s[last] - age[last])
    assert dropout - 0.5 <= last_fix <= dropout, (last_fix - start, dropout - start)
    # Until the fix was 1 s old the route was flown on prediction, streaming setpoints...
    rows = (t_s >= dropout) & (t_s < failsafe)
    assert np.count_nonzero(rows) >= 40 and np.all(np.asarray(cols["stream"])[rows] == 1)
    assert float(np.percentile(_norm(cols, "true", "ref", rows), 95)) < 0.15
    # ... then the failsafe asked PX4 to land once the fix was 1 s old (later by a tick and a host stall at
    # most), and nothing asked for OFFBOARD again. The failsafe counts from the newest fix the filter fused,
    # the log's fix_age_s from the newest it received: when the gate refused the last one before the
    # dropout (seen: 0.95 s) the log's is a frame (0.05 s) later.
    assert 1.0 - 0.06 <= failsafe - last_fix <= 1.15, failsafe - last_fix
    after = [e for t, e in transitions if t > failsafe and e.startswith("request")]
    assert after and all(e.startswith("request land") for e in after), after
    assert any(e.endswith("landed and disarmed") for _, e in transitions)
    print(
        f"dropout -> failsafe: last fix {dropout - last_fix:.3f} s before the dropout, failsafe "
        f"{failsafe - last_fix:.3f} s after it"
    )


def test_that_a_vehicle_restarted_mid_flight_is_handed_over_and_never_re_engaged(make_rig: Any) -> None:
    rig = make_rig()
    rig.poll(lambda s: s["state"] in ("ready", "done"), 40.0, "the daemon to be ready")
    assert rig.request({"cmd": "mission.upload", "text": SHORT_HOP.read_text()})["ok"]
    assert rig.request({"cmd": "start"})["ok"]
    rig.poll(lambda s: s["state"] == "route", 40.0, "the route to start")
    rig.kill_vehicle()  # the autopilot crashes (or is power-cycled) mid-route
    killed = len(rig.events())
    lost = rig.poll(lambda s: not s["link"]["ok"], 10.0, "the link loss to be seen")
    assert lost["state"] == "failsafe" and "link lost" in lost["reason"], lost["reason"]
    sent = lost["link"]["counters"]["setpoints_sent"]
    time.sleep(1.0)
    assert rig.request({"cmd": "status"})["link"]["counters"]["setpoints_sent"] == sent, "no stale setpoints"

    rig.start_vehicle()  # it comes back: disarmed on the ground, as a rebooted PX4
    back = rig.poll(lambda s: s["link"]["ok"], 30.0, "the link to come back")
    settled = rig.poll(
        lambda s: s["state"] in ("ready", "wait_estimator", "done"), 30.0, "the daemon to settle"
    )
    assert settled["last_outcome"].startswith("link lost"), settled["last_outcome"]
    time.sleep(3.0)
    final = rig.request({"cmd": "status"})
    assert final["state"] in ("ready", "wait_estimator", "done") and final["link"]["ok"]
    assert final["link"]["mode"] != "OFFBOARD" and final["link"]["armed"] is False
    assert final["link"]["counters"]["setpoints_sent"] == sent, "nothing streamed after the restart"
    after = rig.events()[killed:]
    assert not [e for e in after if e.get("event") == "autopilot request"], "no arm/OFFBOARD/LAND by itself"
    assert back["link"]["counters"]["link_losses"] >= 1
    events = _events(rig.flight_dirs()[-1])
    assert any("link lost" in e for e in events) and events[-1].startswith("log closed")
