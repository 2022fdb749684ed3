"""The daemon end to end: real processes on loopback UDP, the real detector on rendered images.

Each test starts ``companion vehicle-sim`` and ``companion run`` itself (free ports) and talks to the daemon's
control socket from the test process; the operator CLI runs once, where its own refusal is under test.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from daemon_harness import ROOT, SHORT_HOP, SimRig, cli

from companion.flightlog import read_events, read_table
from companion.report import make_report


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[SimRig]:
    r = SimRig(tmp_path).start()
    try:
        yield r
    finally:
        r.stop()


def _tracking_errors(flight: Path) -> np.ndarray:
    cols = read_table(flight / "flight.csv")
    route = np.array([p == "route" for p in cols["phase"]])
    p = np.stack([cols[f"true_{a}_m"] for a in "xyz"], axis=1)[route]
    ref = np.stack([cols[f"ref_{a}_m"] for a in "xyz"], axis=1)[route]
    ok = np.all(np.isfinite(p), axis=1)
    return np.asarray(np.linalg.norm(p[ok] - ref[ok], axis=1))


def test_that_companion_sim_flies_a_mission_lands_and_reports(tmp_path: Path) -> None:
    out_json = tmp_path / "metrics.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "sim",
            "--mission",
            str(SHORT_HOP),
            "--log",
            str(tmp_path),
            "--json",
            str(out_json),
            "--timeout",
            "90",
            "--set",
            "estimator.tilt_bias.enabled=true",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    assert "route complete" in proc.stdout and "tracking" in proc.stdout
    metrics = json.loads(out_json.read_text())
    assert metrics["completed"] is True
    flight = next((tmp_path / "flights").iterdir())
    for name in (
        "xy.png",
        "z.png",
        "velocity.png",
        "errors.png",
        "metrics.json",
        "flight.csv",
        "events.jsonl",
    ):
        assert (flight / name).exists(), name
    # The bar of the full route A run (README): RMS <= 30 mm. The VM stalls for up to ~0.1 s, which shows in
    # single worst samples only, so the test holds the RMS and the 95th percentile, not the maximum.
    errors = _tracking_errors(flight)
    assert len(errors) > 300
    assert metrics["track_rms_m"] <= 0.03
    assert float(np.percentile(errors, 95)) <= 0.06
    # The grid is kept: half the ticks within 3 ms of their 10 ms period. (Here the vehicle and camera
    # processes take ~110 % of the two cores beside the daemon's ~75 %, and the daemon's loop waits for a core
    # now and then: p50 0.9-2.4 ms measured; alone on its Pi there is no simulator beside it.)
    assert metrics["latency_ms_median"] is not None and metrics["loop_jitter_p50_ms"] < 3.0
    # The flight's CPU, by thread and loop section, as the daemon logged it at close and the figures print it.
    assert metrics["daemon_cpu_percent_flight"] > 0.0
    assert metrics["daemon_cpu_threads_percent"]["MainThread"] > 0.0
    assert metrics["daemon_cpu_sections_percent"]["tick"] > 0.0
    assert "cpu by part" in proc.stdout
    # The camera's marker attitude reaches the tilt-bias estimate in the air: this vehicle's autopilot has no
    # tilt error, so the estimate is the camera's noise averaged (0.45 deg per frame on these images).
    cols = read_table(flight / "flight.csv")
    route = np.array([p == "route" for p in cols["phase"]])
    bias = np.stack([cols["tilt_bias_roll_rad"], cols["tilt_bias_pitch_rad"]], axis=1)[route]
    assert np.all(np.isfinite(bias)) and np.any(bias != 0.0)
    assert float(np.max(np.abs(bias))) < np.radians(1.0)


def test_that_the_daemon_speaks_sd_notify_and_a_bad_mission_is_refused_without_harm(rig: SimRig) -> None:
    rig.poll(lambda s: s["state"] in ("ready", "wait_estimator"), 40.0, "link up")
    messages = rig.notify.poll()
    assert any(m.startswith("READY=1") for m in messages)
    time.sleep(2.5)
    messages = rig.notify.poll()[len(messages) :]  # what came in those 2.5 s
    assert sum(m == "WATCHDOG=1" for m in messages) >= 2, messages  # WATCHDOG_USEC 2 s: pet every second
    assert any(m.startswith("STATUS=") for m in messages)

    bad = rig.tmp / "bad.yaml"
    bad.write_text(SHORT_HOP.read_text().replace("speed_m_s: 0.4", "speed_m_s: -0.4"))
    out = rig.ops("mission", "upload", str(bad))  # the CLI's own check, before the daemon sees it
    assert out.returncode == 1 and "speed_m_s" in out.stderr and "Traceback" not in out.stderr
    # The same refusal from the daemon itself, bypassing the CLI's check:
    reply = rig.request({"cmd": "mission.upload", "text": bad.read_text()})
    assert reply["ok"] is False and "speed_m_s" in reply["error"]
    status = rig.status()
    assert status["mission"] is None and status["state"] in ("ready", "wait_estimator", "wait_link")
    good = rig.request({"cmd": "mission.upload", "text": SHORT_HOP.read_text(), "name": SHORT_HOP.name})
    assert good["ok"] and good["name"] == "short-hop", good
    shown = rig.request({"cmd": "mission.show"})
    assert shown["ok"] and shown["text"] == SHORT_HOP.read_text()

    assert rig.daemon is not None
    rig.daemon.send_signal(signal.SIGTERM)
    assert rig.daemon.wait(30.0) == 0
    assert "STOPPING=1" in rig.notify.poll()


def test_that_sigterm_mid_flight_lands_first_and_leaves_a_complete_log(rig: SimRig) -> None:
    rig.upload_and_start()
    rig.poll(lambda s: s["state"] == "route", 40.0, "the route to start")
    assert rig.daemon is not None
    rig.daemon.send_signal(signal.SIGTERM)
    assert rig.daemon.wait(40.0) == 0
    texts = [e.get("transition", "") for e in rig.events()]
    assert any("shutdown: land first" in t for t in texts), texts
    assert any("landed and disarmed" in t for t in texts), texts
    flight = rig.flight_dirs()[-1]
    events = [e["event"] for e in read_events(flight / "events.jsonl")]
    assert any("shutdown: land first" in e for e in events) and events[-1].startswith("log closed")
    metrics = make_report(flight)
    assert metrics["rows"] > 200 and metrics["completed"] is False


def test_that_a_killed_daemon_leaves_a_readable_log_and_the_restarted_one_does_not_resume(
    rig: SimRig,
) -> None:
    rig.upload_and_start()
    rig.poll(lambda s: s["state"] == "route", 40.0, "the route to start")
    time.sleep(3.0)
    assert rig.daemon is not None
    rig.daemon.kill()  # SIGKILL: nothing is flushed or closed on the way out
    rig.daemon.wait()
    flight = rig.flight_dirs()[-1]
    cols = read_table(flight / "flight.csv")
    route_rows = sum(1 for p in cols["phase"] if p == "route")
    # Rows are written in 10 Hz batches and flushed every second: a kill loses ~1.1 s of them, more when
    # the writer thread waits for the GIL on a loaded host (CI lost 1.35 s of 2 s once). Of 3 s of route,
    # at least 1 s (100 rows at 100 Hz) must be on disk.
    assert route_rows >= 100, (
        f"the log holds {route_rows} route rows of ~300: it must keep the route to ~2 s before a kill"
    )
    assert make_report(flight)["rows"] == len(cols["t_s"])

    before = len(rig.events())
    rig.start_daemon()  # what systemd's Restart=on-failure does
    status = rig.poll(lambda s: s["state"] in ("ready", "wait_estimator", "wait_link"), 40.0, "restart")
    assert status["previous_run"]["state"] == "route"
    time.sleep(3.0)
    status = rig.status()
    assert status["state"] not in ("engaging", "takeoff", "route"), "it must not resume the flight by itself"
    # PX4 left OFFBOARD on the lost setpoints (POSCTL: down without sticks) and, once landed and disarmed,
    # reports the user's intended mode (OFFBOARD) again: not flying it is what counts.
    link = status["link"]
    assert not (link["armed"] and link["mode"] == "OFFBOARD"), link
    after = rig.events()[before:]
    assert any(e.get("event") == "previous run ended during a flight; not resuming it" for e in after)
    assert not [e for e in after if e.get("event") == "autopilot request"], "no arm/OFFBOARD after a restart"


def test_that_one_daemon_flies_two_missions_in_a_row_each_into_its_own_readable_log(rig: SimRig) -> None:
    # The second mission flies the short hop back from where the first one landed.
    there = "points: [[0.0, 0.0], [1.5, 0.0], [1.5, 0.5]]"
    assert there in SHORT_HOP.read_text()
    back = rig.tmp / "hop-back.yaml"
    back.write_text(
        SHORT_HOP.read_text()
        .replace("name: short-hop", "name: hop-back")
        .replace(there, "points: [[1.5, 0.5], [1.5, 0.0], [0.0, 0.0]]")
    )
    first = rig.fly(SHORT_HOP)
    assert first["last_outcome"] == "route complete", first["last_outcome"]
    assert first["flights_completed"] == 1 and first["link"]["armed"] is False
    (log1,) = rig.flight_dirs()
    second = rig.fly(back)
    assert second["last_outcome"] == "route complete", second["last_outcome"]
    assert second["flights_completed"] == 2 and second["link"]["armed"] is False
    gc_pauses = second["cpu"]["gc"]  # the collector's pauses over two flights, for the CPU budget
    assert gc_pauses["collections"][0] > 0 and gc_pauses["max_ms"][0] > 0.0, gc_pauses
    log1_again, log2 = rig.flight_dirs()
    assert log1_again == log1 and log2 != log1
    for log, mission in ((log1, SHORT_HOP), (log2, back)):
        meta = json.loads((log / "meta.json").read_text())
        assert meta["mission"] == mission.stem and meta["mission_text"] == mission.read_text(), log
        events = [e["event"] for e in read_events(log / "events.jsonl")]
        assert sum("at the route's start" in e for e in events) == 1, events  # one flight per log
        assert events[-1].startswith("log closed"), events
    # The second log starts after the first one ended, and holds only its own rows.
    t1, t2 = read_table(log1 / "flight.csv")["t_s"], read_table(log2 / "flight.csv")["t_s"]
    assert t2[0] > t1[-1] and np.all(np.diff(t2) > 0)
    report = cli("report", str(log2))
    assert report.returncode == 0, report.stderr
    metrics = json.loads(report.stdout)
    assert metrics["completed"] is True and metrics["rows"] == len(t2)
    assert all((log2 / f).is_file() for f in ("metrics.json", "xy.png", "z.png", "errors.png"))
    assert make_report(log1)["completed"] is True
