"""Flights on a real PX4 SITL build (SIH quad, headless) through ``companion sitl`` (marker ``px4``).

They need ``COMPANION_PX4_BUILD`` (a PX4-Autopilot ``build/px4_sitl_default`` directory) and PX4 SITL's fixed
UDP ports (14540, 14580, 19410, 19450, ...): on a shared machine run them in a private network namespace,
``unshare -n bash -c 'ip link set lo up; pytest -m px4'``. Without a build they are skipped, never passed.

The bounds are about twice as good as PX4's own position controller on vision-quality state (``python -m
bench --only px4``, 4 flights at V = 0.4: tracking RMS 190-265 mm, max 320-452 mm, hover std 25-45 mm) and
above what the daemon measured on this 2-core VM (route A: tracking RMS 40-61 mm, max 86-133 mm; README
"Running against PX4 SITL"): a flight that completes inside them flies better than PX4 alone.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from daemon_harness import ROOT

from companion.errors import CompanionError
from companion.flightlog import read_events
from companion.sim.px4 import BUILD_ENV, Px4Build

pytestmark = [pytest.mark.px4, pytest.mark.slow]

#: Route A (V = 0.4 m/s) on PX4 SITL with the daemon's default law (see the module docstring for why these).
HOVER_STD_MAX_M = 0.02
TRACK_RMS_MAX_M = 0.10
TRACK_MAX_MAX_M = 0.18
#: With 200 ms fades: the embedded vehicle's worst fade moves it ~0.08 m more (README "Uplink fades").
FADE_TRACK_MAX_MAX_M = 0.25


@pytest.fixture(scope="module")
def px4_build() -> Px4Build:
    """Return the PX4 build named by $COMPANION_PX4_BUILD; skip (with the reason) without a usable one."""
    text = os.environ.get(BUILD_ENV, "")
    if not text:
        pytest.skip(f"{BUILD_ENV} is not set: no PX4 SITL build to fly against")
    try:
        return Px4Build.locate(text, {})
    except CompanionError as exc:
        pytest.skip(f"{BUILD_ENV}={text} is not a usable PX4 SITL build: {exc}")


def _fly(
    build: Px4Build, tmp_path: Path, *extra: str
) -> tuple[subprocess.CompletedProcess[str], dict[str, Any]]:
    """Run ``companion sitl`` on route A; return the finished process and its --json figures ({} if none)."""
    out = tmp_path / "metrics.json"
    proc = subprocess.run(
        [sys.executable, "-m", "companion.cli", "sitl", "--px4", str(build.root), "--log", str(tmp_path),
         "--json", str(out), "--timeout", "150", "--set", "logging.format=json", *extra],
        capture_output=True, text=True, cwd=ROOT, timeout=400,
    )  # fmt: skip
    return proc, json.loads(out.read_text()) if out.exists() else {}


def _events(tmp_path: Path) -> list[str]:
    """Return the events of every flight log under ``tmp_path``."""
    events = []
    for flight in (tmp_path / "flights").glob("*"):
        events += [str(e.get("event")) for e in read_events(flight / "events.jsonl")]
    return events


def _why(proc: subprocess.CompletedProcess[str], tmp_path: Path) -> str:
    """Return what a failed flight said: its summary and the events of its flight log."""
    return proc.stdout[-1500:] + proc.stderr[-1500:] + "\nevents:\n" + "\n".join(_events(tmp_path))


def test_that_the_daemon_flies_route_a_on_px4_sitl_within_the_bounds(
    px4_build: Px4Build, tmp_path: Path
) -> None:
    proc, m = _fly(px4_build, tmp_path)
    assert proc.returncode == 0 and m.get("completed") is True, _why(proc, tmp_path)
    assert m["metrics_source"] == "true state"  # SIH's HIL_STATE_QUATERNION, not the estimate
    assert m["hover_std_m"] <= HOVER_STD_MAX_M
    assert m["track_rms_m"] <= TRACK_RMS_MAX_M
    assert m["track_max_m"] <= TRACK_MAX_MAX_M
    flight = Path(m["px4_console"]).parents[1]
    assert "Ready for takeoff" in (flight / "px4" / "console.log").read_text(errors="replace")
    assert Path(m["px4_ulog"]).is_file() and Path(m["px4_ulog"]).parent == flight / "px4"
    for name in ("flight.csv", "events.jsonl", "xy.png", "errors.png", "metrics.json"):
        assert (flight / name).exists(), name


def test_that_the_mavsdk_backend_flies_route_a_on_px4_sitl(px4_build: Px4Build, tmp_path: Path) -> None:
    proc, m = _fly(px4_build, tmp_path, "--set", "link.backend=mavsdk")
    assert proc.returncode == 0 and m.get("completed") is True, _why(proc, tmp_path)


def test_that_200_ms_link_fades_on_px4_sitl_leave_route_a_flown(px4_build: Px4Build, tmp_path: Path) -> None:
    # The loss-burst flight of tests/test_faults_daemon.py on real PX4: 200 ms fades in both directions, one
    # every 5 s on average, injected in the daemon's link. An uplink fade is PX4 holding the last setpoint
    # (its offboard timeout COM_OF_LOSS_T is 1 s); the route must still end "route complete".
    faults = ("enabled=true", "seed=8", "burst_per_s=0.2", "burst_ms=200.0")
    proc, m = _fly(px4_build, tmp_path, *[a for f in faults for a in ("--set", f"link.faults.{f}")])
    assert proc.returncode == 0 and m.get("completed") is True, _why(proc, tmp_path)
    assert m["track_rms_m"] <= TRACK_RMS_MAX_M
    assert m["track_max_m"] <= FADE_TRACK_MAX_MAX_M
