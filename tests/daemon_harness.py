"""A daemon (``companion run``), a simulated vehicle (``companion vehicle-sim``) and its camera
(``companion camera-sim``) as real subprocesses on loopback UDP with free ports, a notify socket standing in
for systemd, and the operator CLI.

The tests talk to the daemon's control socket from their own process (:meth:`SimRig.request`,
:meth:`SimRig.poll`): a ``companion`` CLI process imports scipy and pymavlink, and one every 0.2 s kept about
a core busy while the real-time flight it watched needed it. The CLI runs only where it is under test.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from companion.daemon.control_socket import request
from companion.errors import CompanionError
from companion.sim.realtime import free_udp_port

ROOT = Path(__file__).resolve().parents[1]
SHORT_HOP = ROOT / "configs" / "missions" / "short-hop.yaml"
#: Executive states with no flight in progress.
IDLE_STATES = ("wait_link", "wait_estimator", "ready", "done")


def cli(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    """Run ``companion ARGS`` and return the finished process (text output)."""
    return subprocess.run(
        [sys.executable, "-m", "companion.cli", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=timeout,
    )


class Notify:
    """A datagram socket set as NOTIFY_SOCKET: collects what the daemon tells "systemd".

    A thread reads it all the time, as systemd does: the kernel queues only ``net.unix.max_dgram_qlen``
    datagrams (10 by default), and a test that read only now and then lost the daemon's last ones.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.05)
        self.messages: list[str] = []
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._reader = threading.Thread(target=self._read, name="notify-reader", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while not self._closed.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.append(data.decode())

    def poll(self) -> list[str]:
        """Return every message received so far."""
        with self._lock:
            return list(self.messages)

    def close(self) -> None:
        self._closed.set()
        self._reader.join(1.0)
        self.sock.close()


def exchange(path: Path, data: bytes, timeout_s: float = 10.0) -> bytes:
    """Return everything a control socket answers to ``data`` sent on one connection, then half-closed."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(path))
        try:
            s.sendall(data)
            s.shutdown(socket.SHUT_WR)
        except OSError:  # the server may close an oversized request before reading it all
            pass
        buf = b""
        try:
            while chunk := s.recv(65536):
                buf += chunk
        except OSError:
            pass
    return buf


def replies(path: Path, data: bytes, timeout_s: float = 10.0) -> list[dict[str, Any]]:
    """Return the JSON replies of a control socket to ``data`` (see :func:`exchange`)."""
    return [json.loads(line) for line in exchange(path, data, timeout_s).splitlines() if line.strip()]


def _spawn(args: list[str], log_path: Path, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    """Return a process started from the repository, its stdout and stderr appended to ``log_path``."""
    with log_path.open("ab") as log:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(args, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)


class SimRig:
    """vehicle-sim + companion run, wired on free loopback ports, in ``tmp``."""

    def __init__(
        self, tmp: Path, *, scenario: str = "paper-fig4", extra: dict[str, Any] | None = None
    ) -> None:
        self.tmp = tmp
        self.scenario = scenario
        self.vehicle_port = free_udp_port()
        self.companion_port = free_udp_port()
        self.truth_port = free_udp_port()
        #: Where the vehicle sends its truth: the camera process, which relays it to ``truth_port``.
        self.camera_truth_port = free_udp_port()
        #: The vehicle's own truth socket, fixed: a restarted vehicle sends from where it did (as SIH does).
        self.truth_local_port = free_udp_port()
        self.camera_socket = tmp / "run" / "camera.sock"
        self.socket = tmp / "run" / "control.sock"
        self.state_dir = tmp / "state"
        self.log_dir = tmp / "logs"
        self.config_path = tmp / "companion.yaml"
        config: dict[str, Any] = yaml.safe_load((ROOT / "configs" / "sim.yaml").read_text())
        vehicle = yaml.safe_load((ROOT / "configs" / "scenarios" / f"{scenario}.yaml").read_text())["vehicle"]
        config["vehicle"] = vehicle
        config.setdefault("link", {})["connection"] = f"udpin:127.0.0.1:{self.companion_port}"
        config["link"].setdefault("truth", {}).update(
            enabled=True, listen=f"udpin:127.0.0.1:{self.truth_port}", rate_hz=25.0
        )
        config.setdefault("camera", {}).update(source="ipc", socket=str(self.camera_socket))
        config["daemon"] = {
            "control_socket": str(self.socket),
            "state_dir": str(self.state_dir),
            "log_dir": str(self.log_dir),
            "shutdown_timeout_s": 20.0,
        }
        config["logging"] = {"level": "info", "format": "json"}
        for section, values in (extra or {}).items():
            config.setdefault(section, {}).update(values)
        self.config_path.write_text(yaml.safe_dump(config))
        self.notify = Notify(tmp / "notify.sock")
        self.vehicle: subprocess.Popen[bytes] | None = None
        self.camera: subprocess.Popen[bytes] | None = None
        self.daemon: subprocess.Popen[bytes] | None = None
        self.daemon_log = tmp / "daemon.log"
        self.vehicle_log = tmp / "vehicle-sim.log"
        self.camera_log = tmp / "camera-sim.log"

    def start_vehicle(self) -> None:
        args = [
            sys.executable,
            "-m",
            "companion.cli",
            "vehicle-sim",
            "--scenario",
            self.scenario,
            "--port",
            str(self.vehicle_port),
            "--companion-port",
            str(self.companion_port),
            "--sim-set",
            f"truth_remote_port={self.camera_truth_port}",
            "--sim-set",
            f"truth_port={self.truth_local_port}",
        ]
        # Its output is kept: a vehicle that could not bind its port says so there.
        self.vehicle = _spawn(args, self.vehicle_log)

    def start_camera(self) -> None:
        self.camera_socket.parent.mkdir(parents=True, exist_ok=True)
        args = [
            sys.executable, "-m", "companion.cli", "camera-sim",
            "--config", str(self.config_path),
            "--socket", str(self.camera_socket),
            "--truth", f"udpin:127.0.0.1:{self.camera_truth_port}",
            "--truth-rate", "100",
            "--forward-truth", f"udpout:127.0.0.1:{self.truth_port}",
        ]  # fmt: skip
        self.camera = _spawn(args, self.camera_log)

    def start_daemon(self, watchdog_usec: int = 2_000_000) -> None:
        env = dict(os.environ, NOTIFY_SOCKET=str(self.notify.path), WATCHDOG_USEC=str(watchdog_usec))
        self.daemon = _spawn(
            [sys.executable, "-m", "companion.cli", "run", "--config", str(self.config_path)],
            self.daemon_log,
            env,
        )

    def start(self) -> SimRig:
        self.start_camera()
        self.start_vehicle()
        self.start_daemon()
        return self

    def request(self, payload: dict[str, Any], timeout_s: float = 10.0) -> dict[str, Any]:
        """Send one request to the daemon's socket from this process and return the reply."""
        return request(self.socket, payload, timeout_s)

    def poll(
        self, predicate: Callable[[dict[str, Any]], bool], timeout_s: float, what: str
    ) -> dict[str, Any]:
        """Return the first status (asked in-process every 0.1 s) for which ``predicate`` holds."""
        deadline = time.monotonic() + timeout_s
        last: dict[str, Any] = {}
        while time.monotonic() < deadline:
            if self.socket.exists():
                try:
                    last = self.status()
                except (CompanionError, OSError):  # the daemon is starting, restarting or stopping
                    pass
                else:
                    if predicate(last):
                        return last
            assert self.daemon is not None and self.daemon.poll() is None, self.daemon_text()[-3000:]
            time.sleep(0.1)
        raise AssertionError(
            f"timed out waiting for {what}; last status: {json.dumps(last)[:2000]}\n"
            f"{self.peers_text()}\n{self.daemon_text()[-3000:]}"
        )

    def peers_text(self) -> str:
        """Return whether the vehicle and camera processes run (or how they ended) and their output's tail."""
        lines = []
        for name, proc, path in (
            ("vehicle-sim", self.vehicle, self.vehicle_log),
            ("camera-sim", self.camera, self.camera_log),
        ):
            if proc is None:
                lines.append(f"{name}: not started")
                continue
            rc = proc.poll()
            state = "running" if rc is None else f"exited with {rc}"
            tail = path.read_text(errors="replace")[-1500:] if path.exists() else ""
            lines.append(f"{name} (pid {proc.pid}): {state}; its output ends: {tail!r}")
        return "\n".join(lines)

    def status(self) -> dict[str, Any]:
        """Return the daemon's status (asked in-process)."""
        return self.request({"cmd": "status"})

    def upload_and_start(self, mission: Path = SHORT_HOP) -> int:
        """Upload ``mission`` and start it once the daemon is ready; return the flights completed before."""
        self.poll(lambda s: s["state"] in ("ready", "done"), 40.0, "the daemon to be ready")
        before: int = self.status()["flights_completed"]
        reply = self.request({"cmd": "mission.upload", "text": mission.read_text(), "name": mission.name})
        assert reply["ok"], reply
        self.poll(
            lambda s: s.get("mission") is not None and s["state"] in ("ready", "done"),
            40.0,
            "the mission to load and the daemon to be ready",
        )
        reply = self.request({"cmd": "start"})
        assert reply["ok"], reply
        return before

    def fly(self, mission: Path = SHORT_HOP, timeout_s: float = 120.0) -> dict[str, Any]:
        """Upload ``mission``, start it and return the status once the flight has ended.

        A flight that ends without being counted (a start dropped before take-off, a failsafe that stopped
        streaming) fails at once, with the reason, rather than at the timeout.
        """
        return self._fly(mission, timeout_s)[1]

    def fly_watching(
        self, mission: Path = SHORT_HOP, timeout_s: float = 120.0
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Fly ``mission`` as :meth:`fly`; return (the first status on the route, the status at the end)."""
        route, status = self._fly(mission, timeout_s)
        assert route is not None, f"the flight ended before its route: {status['last_outcome']}"
        return route, status

    def _fly(self, mission: Path, timeout_s: float) -> tuple[dict[str, Any] | None, dict[str, Any]]:
        log_start = self.daemon_log.stat().st_size
        before = self.upload_and_start(mission)
        route: list[dict[str, Any]] = []

        def ended(s: dict[str, Any]) -> bool:
            if s["state"] == "route" and not route:
                route.append(s)
            if s["flights_completed"] > before:
                return True
            # Back to idle, uncounted: the executive's own log line says whether the flight began and ended.
            return s["state"] in IDLE_STATES and self._left_engaging_since(log_start)

        status = self.poll(ended, timeout_s, "the flight to end")
        assert status["flights_completed"] > before, (
            f"no flight counted: back in {status['state']} ({status['reason']}), last outcome "
            f"{status['last_outcome']!r}\n{self.daemon_text()[-3000:]}"
        )
        return (route[0] if route else None), status

    def _left_engaging_since(self, offset: int) -> bool:
        with self.daemon_log.open("rb") as f:
            f.seek(offset)
            text = f.read().decode(errors="replace")
        return any(f'"transition": "{s} -> ' in text for s in ("engaging", "takeoff", "route", "failsafe"))

    def kill_vehicle(self) -> None:
        """SIGKILL the vehicle-sim (a crashed or power-cycled autopilot)."""
        assert self.vehicle is not None
        self.vehicle.kill()
        self.vehicle.wait()

    def ops(self, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
        """Run the operator CLI against this daemon (for tests of the CLI itself)."""
        return cli(*args, "--socket", str(self.socket), timeout=timeout)

    def daemon_text(self) -> str:
        return self.daemon_log.read_text(errors="replace") if self.daemon_log.exists() else ""

    def events(self) -> list[dict[str, Any]]:
        out = []
        for line in self.daemon_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out

    def flight_dirs(self) -> list[Path]:
        root = self.log_dir / "flights"
        return sorted(root.iterdir()) if root.exists() else []

    def stop(self) -> None:
        for proc, sig in (
            (self.daemon, signal.SIGTERM),
            (self.vehicle, signal.SIGINT),
            (self.camera, signal.SIGINT),
        ):
            if proc is not None and proc.poll() is None:
                proc.send_signal(sig)
                try:
                    proc.wait(30.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        self.notify.close()
