"""``companion sim``: the real daemon against the embedded simulated vehicle, in real time, on loopback.

1. starts ``companion vehicle-sim`` as a subprocess (a PX4-like MAVLink peer on free loopback UDP ports,
   sending HIL_STATE_QUATERNION truth like PX4's SIH) and ``companion camera-sim`` (renders the markers from
   that truth and streams the frames on a Unix socket, relaying the truth to the daemon for its log);
2. runs the daemon in this process with ``camera.source: ipc`` (the frames the real detector has to find),
   the EKF, the executive in ``auto`` engage mode, and a control socket in a temporary directory;
3. acts as the operator through that socket (:mod:`companion.sim.session`, shared with ``companion sitl``):
   uploads the mission, starts it, follows it to the landing with a progress line on a TTY;
4. stops the daemon and the vehicle, writes the report (figures + metrics.json) of the flight log and
   returns the figures.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from companion.config import Config, load_config
from companion.daemon.app import Daemon
from companion.errors import CompanionError, ConfigError
from companion.missions import load_and_plan
from companion.sim.scenarios import RouteSpec, Scenario, load_scenario, resolve_mission
from companion.sim.session import Progress, SimResult, fly, write_report

ROOT = Path(__file__).resolve().parents[2]
SIM_YAML = ROOT / "configs" / "sim.yaml"


def free_udp_port() -> int:
    """Return a UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def sim_config(
    scenario: Scenario,
    config_path: Path | None,
    overrides: Sequence[str],
    *,
    companion_port: int,
    truth_port: int,
    run_dir: Path,
    log_dir: Path,
) -> Config:
    """Return the daemon's config for a simulated flight: the scenario's vehicle as the model, loopback link,
    synthetic camera fed by the vehicle's truth, auto engage, socket and state in ``run_dir``."""
    path: Path | None = config_path or SIM_YAML
    if path is not None and not path.exists():
        path = None  # an installed package without the checkout's configs: built-in defaults
    runtime = [
        f"link.connection=udpin:127.0.0.1:{companion_port}",
        "link.truth.enabled=true",
        f"link.truth.listen=udpin:127.0.0.1:{truth_port}",
        "link.truth.rate_hz=25",  # the camera process asks the vehicle for its rate; this is a relay
        "camera.source=ipc",
        f"camera.socket={run_dir / 'camera.sock'}",
        "executive.engage=auto",
        f"daemon.control_socket={run_dir / 'control.sock'}",
        f"daemon.state_dir={run_dir / 'state'}",
        f"daemon.log_dir={log_dir}",
    ]
    return load_config(path, [*scenario.set, *runtime, *overrides], sections={"vehicle": scenario.vehicle})


class VehicleProcess:
    """The ``companion vehicle-sim`` subprocess."""

    name = "the simulated vehicle"

    def __init__(self, scenario: str, port: int, companion_port: int, truth_port: int, seed: int) -> None:
        self.args = [
            sys.executable, "-m", "companion.cli", "vehicle-sim",
            "--scenario", scenario,
            "--port", str(port),
            "--companion-port", str(companion_port),
            "--seed", str(seed),
            "--sim-set", f"truth_remote_port={truth_port}",
            "--sim-set", f"truth_port={free_udp_port()}",
        ]  # fmt: skip
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, stderr_path: Path) -> None:
        """Start the vehicle; its output goes to ``stderr_path``."""
        self._err = stderr_path.open("wb")
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(self.args, stdout=self._err, stderr=subprocess.STDOUT, env=env, cwd=ROOT)

    def alive(self) -> bool:
        """Return whether the vehicle process still runs."""
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        """Stop the vehicle (SIGINT, then SIGKILL after 5 s)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        with contextlib.suppress(Exception):
            self._err.close()


class CameraProcess:
    """The ``companion camera-sim`` subprocess: truth on ``truth_port``, frames on ``socket_path``, the truth
    relayed to ``forward_port`` (the daemon's truth receiver; None: not relayed)."""

    name = "the camera process (companion camera-sim)"

    def __init__(
        self,
        config_path: Path | None,
        overrides: Sequence[str],
        socket_path: Path,
        truth_port: int,
        forward_port: int | None,
        truth_rate_hz: float = 100.0,
    ) -> None:
        self.args = [sys.executable, "-m", "companion.cli", "camera-sim"]
        if config_path is not None:
            self.args += ["--config", str(config_path)]
        for o in overrides:
            self.args += ["--set", o]
        self.args += [
            "--socket", str(socket_path),
            "--truth", f"udpin:127.0.0.1:{truth_port}",
            "--truth-rate", str(truth_rate_hz),
        ]  # fmt: skip
        if forward_port is not None:
            self.args += ["--forward-truth", f"udpout:127.0.0.1:{forward_port}"]
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, stderr_path: Path) -> None:
        """Start the camera; its output goes to ``stderr_path``."""
        self._err = stderr_path.open("wb")
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(self.args, stdout=self._err, stderr=subprocess.STDOUT, env=env, cwd=ROOT)

    def alive(self) -> bool:
        """Return whether the camera process still runs."""
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        """Stop the camera (SIGINT, then SIGKILL after 5 s)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        with contextlib.suppress(Exception):
            self._err.close()


def run_realtime_sim(
    scenario_name: str = "paper-fig4",
    *,
    mission: Path | None = None,
    config_path: Path | None = None,
    overrides: Sequence[str] = (),
    log_dir: Path = Path("flights"),
    seed: int = 0,
    timeout_s: float = 300.0,
    progress: Progress | None = None,
    daemon_nice: int = 0,
) -> SimResult:
    """Fly a mission with the real daemon against the simulated vehicle; return the outcome and figures.

    ``daemon_nice`` > 0 lowers this process's (the daemon's) scheduling priority by that much once the
    vehicle and camera processes are started: they stand for an autopilot and a camera with their own CPUs,
    and starving them on a shared host fails flights for reasons no vehicle has. Irreversible for the
    calling process: for a command-line run, not for a test process.
    """
    scenario = load_scenario(scenario_name)
    if mission is None:
        if not isinstance(scenario.reference, RouteSpec):
            raise ConfigError(f"scenario {scenario.name!r} has no route: give --mission FILE")
        if not isinstance(scenario.reference.mission, str):
            raise ConfigError(f"scenario {scenario.name!r}: its mission is inline; give --mission FILE")
        mission_path = resolve_mission(scenario.reference.mission)
    else:
        mission_path = mission
    load_and_plan(mission_path)  # refuse a bad mission before starting anything

    vehicle_port, companion_port, truth_port = free_udp_port(), free_udp_port(), free_udp_port()
    camera_truth_port = free_udp_port()
    wall0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="companion-sim-") as tmp:
        run_dir = Path(tmp)
        config = sim_config(
            scenario, config_path, overrides,
            companion_port=companion_port, truth_port=truth_port, run_dir=run_dir, log_dir=log_dir.resolve(),
        )  # fmt: skip
        camera = CameraProcess(
            config_path or (SIM_YAML if SIM_YAML.exists() else None),
            [*scenario.set, *overrides],
            run_dir / "camera.sock",
            camera_truth_port,
            truth_port,
        )
        camera.start(run_dir / "camera-sim.log")
        vehicle = VehicleProcess(scenario_name, vehicle_port, companion_port, camera_truth_port, seed)
        vehicle.start(run_dir / "vehicle-sim.log")
        if daemon_nice > 0:
            os.nice(daemon_nice)
        try:
            daemon = Daemon(config, scenario=scenario.name)
            flight = fly(daemon, mission_path, (vehicle, camera), timeout_s=timeout_s, progress=progress)
        finally:
            vehicle.stop()
            camera.stop()
        log_text = (run_dir / "vehicle-sim.log").read_text(errors="replace")[-2000:]
    metrics: dict[str, Any] = {}
    path = flight.flight_dir
    if path is not None and (path / "flight.csv").exists():
        metrics = write_report(path, flight.completed, {"realtime_factor": 1.0})
    elif not flight.completed:
        raise CompanionError(f"the flight did not happen ({flight.outcome}); vehicle-sim said:\n{log_text}")
    return SimResult(flight.completed, flight.outcome, path, metrics, time.monotonic() - wall0)
