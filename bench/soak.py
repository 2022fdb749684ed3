"""Soak (opt-in: ``python -m bench --only soak``): the real daemon flies the short hop again and again against
the simulated vehicle for ``COMPANION_SOAK_MINUTES`` (default 30) and we watch its memory and its queues.

Both are real processes (``companion vehicle-sim`` and ``companion run``, loopback UDP, the synthetic camera
and the real detector), driven over the control socket as an operator would. Reported:

* ``rss_*_mb``: the daemon's resident set (``VmRSS`` of /proc/PID/status) after the first flight (warm:
  imports and caches are in), at the end, the growth between them and the largest seen;
* ``max_depth_*``: the deepest each bounded hand-off got in ``status`` (polled every second);
* ``flights``, ``flights_completed_route``, ``loop_lateness_p50_ms`` (the daemon's own, at the end).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from companion.config import to_builtins
from companion.daemon.control_socket import request
from companion.sim.realtime import CameraProcess, VehicleProcess, free_udp_port, sim_config
from companion.sim.scenarios import load_scenario

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "configs" / "missions" / "short-hop.yaml"


def rss_mb(pid: int) -> float:
    """Return the resident set size of process ``pid``, MB (VmRSS)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def _depths(status: dict[str, Any]) -> dict[str, float]:
    q = status.get("queues", {})
    log = q.get("flight_log", {})
    return {
        "fixes": float(q.get("fixes", {}).get("max_depth", 0)),
        "requests": float(q.get("requests", {}).get("depth", 0)),
        "delivered_frames": float(q.get("delivered_frames", {}).get("depth", 0)),
        "flight_log_rows": float(log.get("max_queue_depth", 0)),
        "flight_log_events": float(log.get("events_pending", 0)),
    }


def soak(minutes: float) -> dict[str, float]:
    """Fly the short hop repeatedly for ``minutes``; return the memory and queue figures."""
    scenario = load_scenario("paper-fig4")
    vehicle_port, companion_port, truth_port = free_udp_port(), free_udp_port(), free_udp_port()
    with tempfile.TemporaryDirectory(prefix="companion-soak-") as tmp:
        run_dir = Path(tmp)
        config = sim_config(
            scenario, None, ["logging.format=json"],
            companion_port=companion_port, truth_port=truth_port, run_dir=run_dir, log_dir=run_dir / "logs",
        )  # fmt: skip
        config_path = run_dir / "companion.yaml"
        config_path.write_text(yaml.safe_dump(to_builtins(config)))
        socket_path = run_dir / "control.sock"
        camera_truth_port = free_udp_port()
        camera = CameraProcess(config_path, [], run_dir / "camera.sock", camera_truth_port, truth_port)
        camera.start(run_dir / "camera-sim.log")
        vehicle = VehicleProcess("paper-fig4", vehicle_port, companion_port, camera_truth_port, seed=1)
        vehicle.start(run_dir / "vehicle-sim.log")
        with (run_dir / "daemon.log").open("wb") as log:
            daemon = subprocess.Popen(
                [sys.executable, "-m", "companion.cli", "run", "--config", str(config_path)],
                cwd=ROOT,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        try:
            return _fly_repeatedly(daemon, vehicle, socket_path, minutes)
        finally:
            if daemon.poll() is None:
                daemon.send_signal(signal.SIGTERM)
                try:
                    daemon.wait(60.0)
                except subprocess.TimeoutExpired:
                    daemon.kill()
            vehicle.stop()
            camera.stop()


def _fly_repeatedly(
    daemon: subprocess.Popen[bytes], vehicle: VehicleProcess, socket_path: Path, minutes: float
) -> dict[str, float]:
    def status() -> dict[str, Any]:
        return request(socket_path, {"cmd": "status"}, 10.0)

    deadline = time.monotonic() + 60.0
    while True:
        with contextlib.suppress(Exception):
            if status().get("state") in ("ready", "done"):
                break
        if time.monotonic() > deadline or daemon.poll() is not None or not vehicle.alive():
            raise RuntimeError("the daemon did not become ready")
        time.sleep(0.5)
    reply = request(socket_path, {"cmd": "mission.upload", "text": MISSION.read_text(), "name": "short-hop"})
    if not reply.get("ok"):
        raise RuntimeError(f"upload refused: {reply}")
    end = time.monotonic() + 60.0 * minutes
    depths: dict[str, float] = {}
    rss: list[float] = []
    rss_warm: float | None = None
    flights = route_complete = 0
    next_rss = 0.0
    last: dict[str, Any] = {}
    while time.monotonic() < end:
        if daemon.poll() is not None or not vehicle.alive():
            raise RuntimeError("a process died during the soak")
        last = status()
        for k, v in _depths(last).items():
            depths[k] = max(depths.get(k, 0.0), v)
        if time.monotonic() >= next_rss:
            rss.append(rss_mb(daemon.pid))
            next_rss = time.monotonic() + 10.0
        done = int(last.get("flights_completed", 0))
        if done > flights:
            flights = done
            route_complete += last.get("last_outcome") == "route complete"
            if rss_warm is None:
                rss_warm = rss_mb(daemon.pid)
        if last.get("state") in ("ready", "done"):
            request(socket_path, {"cmd": "start"})
        time.sleep(1.0)
    rss_end = rss_mb(daemon.pid)
    warm = rss_warm if rss_warm is not None else rss[0]
    out = {
        "duration_min": minutes,
        "flights": float(flights),
        "flights_completed_route": float(route_complete),
        "rss_first_sample_mb": rss[0],
        "rss_after_first_flight_mb": warm,
        "rss_end_mb": rss_end,
        "rss_growth_mb": rss_end - warm,
        "rss_max_mb": max([*rss, rss_end]),
        "vehicle_sim_rss_mb": rss_mb(vehicle.proc.pid) if vehicle.proc is not None else float("nan"),
        "loop_lateness_p50_ms": float(last.get("loop", {}).get("lateness_p50_ms", float("nan"))),
        "link_setpoints_sent": float(last.get("link", {}).get("counters", {}).get("setpoints_sent", 0)),
    }
    out.update({f"max_depth_{k}": v for k, v in depths.items()})
    return out


def run() -> dict[str, float]:
    """Return the soak figures (``COMPANION_SOAK_MINUTES``, default 30)."""
    return soak(float(os.environ.get("COMPANION_SOAK_MINUTES", "30")))
