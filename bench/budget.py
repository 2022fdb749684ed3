"""The daemon on a CPU budget: route A flown with the daemon in a cgroup CPU quota (a slower board).

A Pi 4 core runs Python 4-6x slower than these machines (a Pi 3B ~13x). The daemon (``companion run``, a
subprocess) is put in a cgroup with a CPU quota of 1.0, 0.5, 0.25 and 0.12 of one core (cgroup v1
``cpu.cfs_quota_us`` / ``cpu.cfs_period_us`` = 1000 us, or cgroup v2 ``cpu.max``; the kernel refuses a quota
under 1 ms, so a share under one core gets the shortest period that allows it: 2, 4 and 8.3 ms); the
simulated vehicle and the camera process run outside it, as the autopilot and the camera do on a real
vehicle. Per quota: did the route complete (or why not), tracking RMS / max from the truth, the loop's
lateness p50 / p90, the age of the autopilot's attitude when the loop used it (p90), the daemon's CPU (% of
one core over the flight).

Opt-in (``python -m bench --only budget``): it flies for ~4 minutes; ``COMPANION_BUDGET_QUOTAS`` (comma
separated) picks other quotas. Where no cgroup can be made (not root, no cpu controller) it says so and
returns no figures.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from companion.config import to_builtins
from companion.daemon.control_socket import request
from companion.flightlog import read_events, read_table
from companion.report import make_report
from companion.sim.cpu_quota import CpuQuota, period_us
from companion.sim.realtime import CameraProcess, VehicleProcess, free_udp_port, sim_config
from companion.sim.scenarios import load_scenario

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "configs" / "missions" / "route-a.yaml"
QUOTAS = (1.0, 0.5, 0.25, 0.12)


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def fly_with_quota(quota: float | None, seed: int = 0, timeout_s: float = 120.0) -> dict[str, Any]:
    """Fly route A with the daemon under ``quota`` (None: unlimited); return the figures."""
    scenario = load_scenario("paper-fig4")
    vehicle_port, companion_port, truth_port, cam_truth = (free_udp_port() for _ in range(4))
    with tempfile.TemporaryDirectory(prefix="companion-budget-") as tmp:
        run_dir = Path(tmp)
        config = sim_config(
            scenario, None, ["logging.format=json"],
            companion_port=companion_port, truth_port=truth_port, run_dir=run_dir, log_dir=run_dir / "logs",
        )  # fmt: skip
        config_path = run_dir / "companion.yaml"
        config_path.write_text(yaml.safe_dump(to_builtins(config)))
        camera = CameraProcess(config_path, [], run_dir / "camera.sock", cam_truth, truth_port)
        # The quota first: a cgroup the kernel refuses must not leave the vehicle and camera running.
        cg = CpuQuota(quota, name="companion-budget") if quota is not None else None
        camera.start(run_dir / "camera-sim.log")
        vehicle = VehicleProcess("paper-fig4", vehicle_port, companion_port, cam_truth, seed=seed)
        vehicle.start(run_dir / "vehicle-sim.log")
        argv = [sys.executable, "-m", "companion.cli", "run", "--config", str(config_path)]
        with (run_dir / "daemon.log").open("wb") as log:
            daemon = subprocess.Popen(
                cg.wrap(argv) if cg is not None else argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT
            )
        socket_path = run_dir / "control.sock"
        try:
            outcome, cpu_percent = _operate(daemon.pid, socket_path, timeout_s)
        finally:
            with contextlib.suppress(Exception):
                daemon.terminate()
                daemon.wait(60.0)
            if daemon.poll() is None:
                daemon.kill()
                daemon.wait()
            vehicle.stop()
            camera.stop()
            if cg is not None:
                cg.remove()
        flights = sorted((run_dir / "logs" / "flights").glob("*"))
        figures: dict[str, Any] = {
            "quota": quota,
            "period_us": period_us(quota) if quota is not None else None,
            "outcome": outcome,
            "daemon_cpu_percent": cpu_percent,
        }
        if flights:
            metrics = make_report(flights[-1])
            table = read_table(flights[-1] / "flight.csv")
            lateness = table["lateness_ms"]
            age = table["att_age_ms"][np.isfinite(table["att_age_ms"])]
            figures.update(
                completed=bool(metrics.get("completed")),
                track_rms_m=metrics.get("track_rms_m"),
                track_max_m=metrics.get("track_max_m"),
                lateness_p50_ms=float(np.nanpercentile(lateness, 50)),
                lateness_p90_ms=float(np.nanpercentile(lateness, 90)),
                attitude_age_p90_ms=float(np.percentile(age, 90)) if age.size else math.nan,
                events=[e["event"] for e in read_events(flights[-1] / "events.jsonl")][-3:],
            )
        return figures


def _operate(pid: int, socket_path: Path, timeout_s: float) -> tuple[str, float]:
    """Upload route A, start it, wait for the end; return (outcome, daemon CPU % of one core in flight)."""

    def status() -> dict[str, Any]:
        return request(socket_path, {"cmd": "status"}, 10.0)

    deadline = time.monotonic() + 90.0
    while True:
        with contextlib.suppress(Exception):
            if status().get("state") in ("ready", "done"):
                break
        if time.monotonic() > deadline:
            return "never ready", math.nan
        time.sleep(0.5)
    reply = request(socket_path, {"cmd": "mission.upload", "text": MISSION.read_text(), "name": "route-a"})
    if not reply.get("ok"):
        return f"upload refused: {reply.get('error')}", math.nan
    time.sleep(1.0)
    cpu0, wall0 = _cpu_s(pid), time.monotonic()
    request(socket_path, {"cmd": "start"})
    end = time.monotonic() + timeout_s
    outcome = "timeout"
    while time.monotonic() < end:
        time.sleep(1.0)
        with contextlib.suppress(Exception):
            s = status()
            if s.get("flights_completed", 0) >= 1:
                outcome = str(s.get("last_outcome"))
                break
    cpu = 100.0 * (_cpu_s(pid) - cpu0) / (time.monotonic() - wall0)
    return outcome, cpu


def run() -> dict[str, float]:
    """Return the figures per quota (keys q<quota>_<figure>)."""
    text = os.environ.get("COMPANION_BUDGET_QUOTAS")
    quotas = tuple(float(q) for q in text.split(",")) if text else QUOTAS
    try:
        CpuQuota(1.0).remove()
    except OSError as exc:
        print(f"[budget] skipped: cannot make a cgroup ({exc})", file=sys.stderr)
        return {}
    out: dict[str, float] = {}
    for q in quotas:
        f = fly_with_quota(q)
        print(f"[budget] quota {q}: {json.dumps(f)}", file=sys.stderr)
        tag = f"q{q:g}"
        out[f"{tag}_completed"] = 1.0 if f.get("completed") else 0.0
        for key in ("track_rms_m", "track_max_m", "lateness_p50_ms", "lateness_p90_ms"):
            out[f"{tag}_{key}"] = float(f.get(key) or math.nan)
        out[f"{tag}_attitude_age_p90_ms"] = float(f.get("attitude_age_p90_ms") or math.nan)
        out[f"{tag}_daemon_cpu_percent"] = float(f.get("daemon_cpu_percent") or math.nan)
    return out
