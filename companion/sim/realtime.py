"""``companion sim``: the real daemon against the embedded simulated vehicle, in real time, on loopback.

1. starts ``companion vehicle-sim`` as a subprocess (a PX4-like MAVLink peer on free loopback UDP ports,
   sending HIL_STATE_QUATERNION truth like PX4's SIH) and ``companion camera-sim`` (renders the markers from
   that truth and streams the frames on a Unix socket, relaying the truth to the daemon for its log);
2. runs the daemon in this process with ``camera.source: ipc`` (the frames the real detector has to find),
   the EKF, the executive in ``auto`` engage mode, and a control socket in a temporary directory;
3. acts as the operator through that socket exactly as ``companion mission upload`` / ``start`` / ``status``
   do: uploads the mission, starts it, follows it to the landing with a progress line on a TTY;
4. stops the daemon and the vehicle, writes the report (figures + metrics.json) of the flight log and
   returns the figures.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.config import Config, load_config
from companion.daemon.app import Daemon
from companion.daemon.control_socket import request
from companion.errors import CompanionError, ConfigError
from companion.missions import load_and_plan
from companion.report import make_report
from companion.sim.scenarios import RouteSpec, Scenario, load_scenario, resolve_mission

ROOT = Path(__file__).resolve().parents[2]
SIM_YAML = ROOT / "configs" / "sim.yaml"


def free_udp_port() -> int:
    """Return a UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@dataclass(frozen=True)
class SimResult:
    """What a real-time simulated flight produced."""

    completed: bool
    outcome: str
    log_dir: Path | None
    metrics: dict[str, Any]
    wall_time_s: float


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
    relayed to ``forward_port`` (the daemon's truth receiver)."""

    def __init__(
        self,
        config_path: Path | None,
        overrides: Sequence[str],
        socket_path: Path,
        truth_port: int,
        forward_port: int,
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
            "--forward-truth", f"udpout:127.0.0.1:{forward_port}",
        ]  # fmt: skip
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


Progress = Callable[[dict[str, Any], float], None]


async def _operate(
    daemon: Daemon,
    socket_path: Path,
    mission_text: str,
    mission_name: str,
    timeout_s: float,
    progress: Progress | None,
    vehicle: VehicleProcess,
) -> tuple[bool, str, str | None]:
    """Act as the operator over the control socket; return (completed, outcome, flight log dir)."""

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
    # Wait for link + estimator, then start.
    while True:
        status = await call({"cmd": "status"})
        if status.get("state") in ("ready", "done"):
            break
        if not vehicle.alive():
            raise CompanionError("the simulated vehicle exited")
        if time.monotonic() - t0 > 30.0:
            raise CompanionError(
                f"not ready to fly within 30 s (state {status.get('state')}: {status.get('reason')})"
            )
        await asyncio.sleep(0.1)
    reply = await call({"cmd": "start"})
    if not reply.get("ok"):
        raise CompanionError(f"start refused: {reply.get('error')}")
    log_dir: str | None = None
    started = time.monotonic()
    while True:
        await asyncio.sleep(0.2)
        status = await call({"cmd": "status"})
        log_dir = status.get("flight_log") or log_dir
        if progress is not None:
            progress(status, time.monotonic() - started)
        state = status.get("state")
        settled = state in ("done", "ready") and time.monotonic() - started > 2.0
        if status.get("flights_completed", 0) >= 1 or settled:
            outcome = str(status.get("last_outcome") or state)
            return outcome == "route complete", outcome, log_dir
        if not vehicle.alive():
            return False, "the simulated vehicle exited", log_dir
        if time.monotonic() - started > timeout_s:
            await call({"cmd": "land"})
            return False, f"timeout after {timeout_s:.0f} s", log_dir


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
) -> SimResult:
    """Fly a mission with the real daemon against the simulated vehicle; return the outcome and figures."""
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
    mission_text = mission_path.read_text(encoding="utf-8")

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
        daemon = Daemon(config, scenario=scenario.name)

        async def main() -> tuple[bool, str, str | None]:
            task = asyncio.create_task(daemon.run(install_signal_handlers=False), name="daemon")
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, daemon.request_stop)
            try:
                op = asyncio.create_task(
                    _operate(
                        daemon,
                        run_dir / "control.sock",
                        mission_text,
                        mission_path.name,
                        timeout_s,
                        progress,
                        vehicle,
                    )
                )
                done, _ = await asyncio.wait({task, op}, return_when=asyncio.FIRST_COMPLETED)
                if op in done:
                    result = op.result()
                else:
                    op.cancel()
                    task.result()
                    result = (False, "the daemon stopped", None)
                return result
            finally:
                daemon.request_stop()
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(task, 60.0)

        try:
            completed, outcome, flight_dir = asyncio.run(main())
        finally:
            vehicle.stop()
            camera.stop()
        log_text = (run_dir / "vehicle-sim.log").read_text(errors="replace")[-2000:]
    metrics: dict[str, Any] = {}
    path = Path(flight_dir) if flight_dir else None
    if path is not None and (path / "flight.csv").exists():
        metrics = make_report(path)
        metrics["completed"] = completed
        metrics["realtime_factor"] = 1.0
        (path / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    elif not completed:
        raise CompanionError(f"the flight did not happen ({outcome}); vehicle-sim said:\n{log_text}")
    return SimResult(completed, outcome, path, metrics, time.monotonic() - wall0)


def progress_line(status: dict[str, Any], elapsed_s: float) -> str:
    """Return the one-line progress shown on a TTY while the simulated flight runs."""
    loop = status.get("loop", {})
    est = status.get("estimator", {})
    link = status.get("link", {})
    age = est.get("fix_age_s")
    age_text = "-" if age is None or not math.isfinite(float(age)) else f"{float(age) * 1000:.0f} ms"
    return (
        f"[{elapsed_s:6.1f} s] {status.get('state', '?'):<10} vehicle {link.get('mode', '?'):<12} "
        f"fix age {age_text:>7}  loop p50 {loop.get('lateness_p50_ms', math.nan):.2f} ms"
    )
