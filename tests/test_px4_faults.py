"""The README's fault table on real PX4 SITL (marker ``px4``): what PX4 does when the companion fails.

Each test flies route A on PX4 v1.16 SITL (SIH quad) with the daemon as its own process (``companion run``,
configs/sitl.yaml) and a ground station on PX4's GCS link watching what PX4 reports (tests/px4_harness.py).
Skipped without ``COMPANION_PX4_BUILD``; PX4's ports are fixed, so run them in a private network namespace
(``unshare -n``, see tests/test_px4_sitl.py).
"""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from daemon_harness import ROOT
from px4_harness import Px4Rig
from test_link_acceptance import _signing_key
from test_px4_sitl import _events, _fly, _why, px4_build  # noqa: F401  (px4_build: the fixture)

from companion.flightlog import read_events
from companion.link import px4 as px4_modes
from companion.missions import load_mission
from companion.report import make_report
from companion.sim.px4 import Px4Build

pytestmark = [pytest.mark.px4, pytest.mark.slow]

ROUTE_A = ROOT / "configs" / "missions" / "route-a.yaml"
#: MAV_LANDED_STATE_ON_GROUND.
ON_GROUND = 1


@pytest.fixture
def make_rig(px4_build: Px4Build, tmp_path: Path) -> Iterator[Any]:  # noqa: F811
    rigs: list[Px4Rig] = []

    def make(**kwargs: Any) -> Px4Rig:
        rig = Px4Rig(tmp_path, px4_build, **kwargs)
        rigs.append(rig)
        return rig.start()

    yield make
    for rig in rigs:
        rig.stop()


def _on_route(rig: Px4Rig, after_s: float) -> None:
    """Upload route A, start it, and return ``after_s`` into the route."""
    rig.upload_and_start(ROUTE_A)
    rig.poll(lambda s: s["state"] == "route", 90.0, "the route to start")
    time.sleep(after_s)


def _flight_events(rig: Px4Rig) -> list[str]:
    return [str(e.get("event")) for e in read_events(rig.flight_dirs()[-1] / "events.jsonl")]


def test_that_sigterm_mid_route_on_px4_lands_first_then_exits_0_with_a_complete_log(make_rig: Any) -> None:
    rig: Px4Rig = make_rig()
    _on_route(rig, 4.0)
    assert rig.daemon is not None and rig.gcs is not None
    rig.daemon.send_signal(signal.SIGTERM)
    assert rig.daemon.wait(90.0) == 0, rig.daemon_text()[-3000:]
    gcs = rig.gcs
    assert any(mode == "AUTO.LAND" for _, mode, _ in gcs.history), gcs.history[-20:]
    gcs.wait(lambda g: g.landed_state == ON_GROUND and not g.armed, 30.0, "PX4 landed and disarmed")
    events = _flight_events(rig)
    assert any("shutdown: land first" in e for e in events), events
    assert any(e == "touchdown" for e in events) and events[-1].startswith("log closed"), events


def test_that_a_sigkilled_daemon_leaves_px4_to_land_and_the_restarted_one_never_re_engages(
    make_rig: Any,
) -> None:
    # COM_OBL_RC_ACT = 4: on offboard loss PX4 lands (the default, Position, descends without sticks).
    rig: Px4Rig = make_rig(params={"COM_OBL_RC_ACT": "4"})
    assert rig.daemon is not None and rig.gcs is not None
    gcs = rig.gcs
    gcs.request_truth(10.0)
    _on_route(rig, 4.0)
    rig.daemon.kill()  # SIGKILL: no landing, no goodbye
    rig.daemon.wait()
    killed = time.monotonic()
    gcs.wait(lambda g: g.mode not in ("OFFBOARD", None), 5.0, "PX4 to leave OFFBOARD")
    left_s = time.monotonic() - killed
    # COM_OF_LOSS_T is 1 s of PX4 time (1.08 s at the speed factor): PX4 acts on it, not later.
    assert 0.5 <= left_s <= 3.0, left_s
    assert gcs.mode == "AUTO.LAND", gcs.history[-10:]
    gcs.wait(lambda g: g.landed_state == ON_GROUND and not g.armed, 40.0, "PX4 landed and disarmed")
    # Inside route A's geofence (plus the executive's margin) all the way down, by SIH's truth.
    after_kill = [p for t, p in gcs.truth if t >= killed]
    assert len(after_kill) > 20, f"{len(after_kill)} truth samples from PX4 after the kill"
    fence, margin = load_mission(ROUTE_A).geofence, rig.config.executive.geofence_margin_m
    assert fence is not None
    x_lo, x_hi = fence.min_x_m - margin, fence.max_x_m + margin
    y_lo, y_hi = fence.min_y_m - margin, fence.max_y_m + margin
    outside = [p for p in after_kill if not (x_lo <= p[0] <= x_hi and y_lo <= p[1] <= y_hi)]
    highest = max(p[2] for p in after_kill)
    assert not outside and highest <= fence.max_z_m + margin, (outside[:5], highest)

    before = len(rig.events())
    rig.start_daemon()  # what systemd's Restart=on-failure does
    status = rig.poll(lambda s: s["state"] in ("ready", "wait_estimator", "wait_link"), 60.0, "restart")
    assert status["previous_run"]["state"] == "route"
    restarted = time.monotonic()
    time.sleep(5.0)
    assert rig.status()["state"] not in ("engaging", "takeoff", "route")
    after = rig.events()[before:]
    assert not [e for e in after if e.get("event") == "autopilot request"], "no arm/OFFBOARD after a restart"
    assert not [h for h in gcs.history if h[0] > restarted and h[2]], "PX4 armed again after the restart"


def test_that_a_ground_station_taking_over_mid_route_on_px4_is_a_hand_over_never_taken_back(
    make_rig: Any,
) -> None:
    rig: Px4Rig = make_rig()
    _on_route(rig, 3.0)
    assert rig.gcs is not None
    gcs = rig.gcs
    # POSCTL, as the issue asks: PX4 without a pilot (no RC, no joystick) refuses the stick modes, so an
    # operator's GCS takes over with Hold when POSCTL is refused.
    gcs.heartbeat()
    gcs.set_mode(px4_modes.POSCTL)
    time.sleep(1.5)
    took_over_with = "POSCTL"
    if gcs.mode == "OFFBOARD":
        took_over_with = "AUTO.LOITER"
        gcs.set_mode(px4_modes.AUTO_LOITER)
    gcs.wait(lambda g: g.mode == took_over_with, 5.0, f"PX4 in {took_over_with}")
    taken = time.monotonic()
    events_before = len(rig.events())
    status = rig.poll(lambda s: s["state"] == "failsafe" or s["state"] == "done", 10.0, "the hand-over")
    assert "left OFFBOARD" in status["reason"], status["reason"]
    time.sleep(6.0)
    assert not [h for h in gcs.history if h[0] > taken and h[1] == "OFFBOARD"], gcs.history[-20:]
    requests = [e for e in rig.events()[events_before:] if e.get("event") == "autopilot request"]
    assert not requests, "no arm/OFFBOARD request after the hand-over"
    gcs.set_mode(px4_modes.AUTO_LAND)
    gcs.wait(lambda g: g.landed_state == ON_GROUND and not g.armed, 40.0, "PX4 landed and disarmed")


def test_that_a_2_s_camera_dropout_mid_route_on_px4_is_flown_on_prediction(
    px4_build: Px4Build,  # noqa: F811
    tmp_path: Path,
) -> None:
    window = "camera.faults.windows=[{kind: dropout, start_s: 8.0, duration_s: 2.0}]"
    proc, m = _fly(px4_build, tmp_path, "--set", window)
    assert proc.returncode == 0 and m.get("completed") is True, _why(proc, tmp_path)
    # EKF2's tilt error (0.4-1.3 deg, wandering over 1.6-4 s) goes on pushing while nothing is seen: the
    # embedded sih-quad, which flies it, drifts up to 0.36 m over 20 such dropouts with the coasting rule
    # (0.75 m without; tests/test_flight.py). Flown on the last fix's disturbance, PX4's tracking max was
    # 0.56 / 0.62 m (the estimate 0.47 / 0.53 m off in the gap); with the rule 0.19-0.33 m in 3 runs.
    assert m["track_max_m"] <= 0.45


def test_that_a_camera_dropout_longer_than_max_fix_age_on_px4_lands(
    px4_build: Px4Build,  # noqa: F811
    tmp_path: Path,
) -> None:
    window = "camera.faults.windows=[{kind: dropout, start_s: 8.0, duration_s: 8.0}]"
    proc, m = _fly(px4_build, tmp_path, "--set", window)
    assert m.get("completed") is False, _why(proc, tmp_path)
    events = _events(tmp_path)
    assert any("no camera fix for" in e and "land" in e for e in events), events
    assert any(e == "touchdown" for e in events), events


def test_that_10_percent_loss_and_20_ms_jitter_both_ways_on_px4_leave_route_a_flown_within_50_mm(
    make_rig: Any,
) -> None:
    # Through a loopback relay on PX4's API link (not the daemon's own fault injection): PX4 itself sees
    # the lost and late setpoints.
    rig: Px4Rig = make_rig(relay={"loss": 0.1, "jitter_s": 0.02, "seed": 3})
    status = rig.fly(ROUTE_A, timeout_s=200.0)
    assert status["last_outcome"] == "route complete", status["last_outcome"]
    assert rig.relay is not None and min(rig.relay.dropped) > 100, rig.relay.dropped
    metrics = make_report(rig.flight_dirs()[-1])
    assert metrics["metrics_source"] == "true state"
    assert metrics["track_rms_m"] <= 0.05, metrics["track_rms_m"]


def test_that_a_3_s_link_blackout_mid_route_on_px4_is_left_to_px4s_failsafe_and_never_re_engaged(
    make_rig: Any,
) -> None:
    rig: Px4Rig = make_rig(relay={})
    _on_route(rig, 4.0)
    assert rig.relay is not None and rig.gcs is not None
    gcs = rig.gcs
    events_before = len(rig.events())
    cut = time.monotonic()
    rig.relay.blackout(3.0)
    status = rig.poll(lambda s: s["state"] in ("failsafe", "done"), 5.0, "the daemon to see the link lost")
    assert "link lost" in status["reason"], status["reason"]
    gcs.wait(lambda g: g.mode not in ("OFFBOARD", None), 5.0, "PX4 to leave OFFBOARD")
    left = time.monotonic()
    assert left - cut <= 3.0  # COM_OF_LOSS_T (1.08 s here) and a 1 Hz heartbeat, inside the blackout
    time.sleep(max(0.0, cut + 9.0 - time.monotonic()))  # the link is back for 6 s
    # PX4 would take OFFBOARD back by itself if setpoints came again (measured): the daemon sends none.
    assert not [h for h in gcs.history if h[0] > left and h[1] == "OFFBOARD" and h[2]], gcs.history[-20:]
    requests = [e for e in rig.events()[events_before:] if e.get("event") == "autopilot request"]
    assert not requests, "no arm/OFFBOARD request after the link came back"
    # PX4's offboard-loss action (COM_OBL_RC_ACT 0: Position, without sticks a descent) brings it down.
    gcs.wait(lambda g: g.landed_state == ON_GROUND, 60.0, "PX4 to land")


def test_that_a_keyed_daemon_refuses_px4s_unsigned_messages_says_why_and_never_flies(
    make_rig: Any, tmp_path: Path
) -> None:
    # PX4 v1.16's mavlink module has no message signing: with a key and link.signing.require (the default)
    # the daemon must say so at start, stay off the link, and refuse a start with that reason.
    rig: Px4Rig = make_rig(overrides=(f"link.signing.key_file={_signing_key(tmp_path)}",))
    assert rig.gcs is not None
    said = "the autopilot's messages are unsigned: refused (link.signing.require: true)"
    deadline = time.monotonic() + 60.0
    while said not in rig.daemon_text() and time.monotonic() < deadline:
        time.sleep(0.5)
    assert said in rig.daemon_text(), rig.daemon_text()[-3000:]
    assert rig.daemon_text().count(said) == 1, "said once, not per message"
    status = rig.status()
    assert status["state"] == "wait_link", status["state"]
    first = status["link"]["counters"]["parse_unsigned_rejected"]
    assert first > 0, status["link"]
    refused = rig.ops("start")
    assert refused.returncode != 0, refused.stdout
    time.sleep(3.0)
    status = rig.status()
    assert status["state"] == "wait_link", status["state"]
    assert status["link"]["counters"]["parse_unsigned_rejected"] > first, "PX4 goes on sending, refused"
    assert not [h for h in rig.gcs.history if h[2]], "PX4 armed"


def test_that_a_keyed_daemon_told_to_accept_unsigned_flies_route_a_on_px4_with_its_own_messages_signed(
    make_rig: Any, tmp_path: Path
) -> None:
    # link.signing.require: false is the explicit choice for a peer that cannot sign (a wired link): PX4
    # accepts signed MAVLink 2 frames without checking them, so the flight is the usual one.
    key = _signing_key(tmp_path)
    rig: Px4Rig = make_rig(overrides=(f"link.signing.key_file={key}", "link.signing.require=false"))
    status = rig.fly(ROUTE_A, timeout_s=200.0)
    assert status["last_outcome"] == "route complete", status["last_outcome"]
    codec = status["link"]["counters"]
    assert codec["parse_unsigned_accepted"] > 1000 and codec["parse_unsigned_rejected"] == 0, codec
    assert "accepted (link.signing.require: false), ours signed" in rig.daemon_text()
