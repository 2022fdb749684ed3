"""Real PX4 SITL (SIH quad, headless) with the daemon as its own process (``companion run``), the camera
process, and a ground station on PX4's GCS link: the rig of the fault table's "real PX4" column.

``companion sitl`` flies the daemon inside its own process; a fault test must be able to SIGKILL or SIGTERM
the daemon and restart it while PX4 flies on, and watch PX4 when no daemon is there to ask. The ground
station is a pymavlink connection on 127.0.0.1:14550, where PX4 SITL instance 0 sends its GCS stream: it
reads PX4's HEARTBEAT (the mode), EXTENDED_SYS_STATE (landed) and sends what an operator's GCS would.
"""

from __future__ import annotations

import heapq
import os
import random
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from daemon_harness import ROOT, Notify, SimRig, free_udp_port
from pymavlink import mavutil

from companion.config import load_config
from companion.link import px4 as px4_modes
from companion.link.telemetry import GeodeticOrigin, ground_truth_from_hil
from companion.link.transport import parse_connection
from companion.sim.px4 import (
    CAMERA_TRUTH_RATE_HZ,
    PX4_API_REMOTE_PORT,
    PX4_TRUTH_REMOTE_PORT,
    SITL_YAML,
    Px4Build,
    Px4Process,
    sitl_runtime,
    wait_for_socket,
)
from companion.sim.realtime import CameraProcess

#: Where PX4 SITL instance 0 sends its GCS link (px4-rc.mavlink: -u 18570 -o 14550).
GCS_PORT = 14550


class GroundStation:
    """A pymavlink GCS on PX4's GCS link: the newest mode and landed state, and commands to PX4."""

    def __init__(self, origin: GeodeticOrigin | None = None) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{GCS_PORT}", source_system=255)
        #: SIH's geodetic origin, to turn HIL_STATE_QUATERNION (after :meth:`request_truth`) into ENU.
        self.origin = origin
        #: Every (monotonic s, true ENU position m) SIH reported on this link.
        self.truth: list[tuple[float, tuple[float, float, float]]] = []
        self.mode: str | None = None
        self.armed = False
        self.landed_state: int | None = None
        #: Every (monotonic s, mode, armed) PX4 reported, in order.
        self.history: list[tuple[float, str | None, bool]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            name = msg.get_type()
            if name == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.type != 6:  # 6: a GCS
                mode = px4_modes.mode_of_heartbeat(msg)
                self.mode = mode.name if mode is not None else None
                self.armed = px4_modes.armed_of_heartbeat(msg)
                self.history.append((time.monotonic(), self.mode, self.armed))
            elif name == "EXTENDED_SYS_STATE":
                self.landed_state = int(msg.landed_state)
            elif name == "HIL_STATE_QUATERNION" and self.origin is not None:
                now = time.monotonic()
                p = ground_truth_from_hil(msg, now, self.origin).position_m
                self.truth.append((now, (float(p[0]), float(p[1]), float(p[2]))))

    def request_truth(self, rate_hz: float = 10.0) -> None:
        """Ask PX4 to stream SIH's HIL_STATE_QUATERNION on this link too: the truth with no daemon there."""
        self.conn.mav.command_long_send(
            1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
            mavutil.mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 1e6 / rate_hz, 0, 0, 0, 0, 0,
        )  # fmt: skip

    def wait(self, predicate: Any, timeout_s: float, what: str) -> None:
        """Return once ``predicate(self)`` holds; AssertionError with the mode history after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self):
                return
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}; PX4 said {self.history[-10:]}")

    def set_mode(self, mode: px4_modes.Px4Mode) -> None:
        """Send MAV_CMD_DO_SET_MODE as a GCS's mode button does (PX4 custom main/sub mode)."""
        self.conn.mav.command_long_send(
            1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
            mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode.main, mode.sub, 0, 0, 0, 0,
        )  # fmt: skip

    def heartbeat(self) -> None:
        """Send a GCS heartbeat (PX4 counts a GCS as connected on them)."""
        self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()


#: Where PX4 SITL instance 0 receives its API link (the daemon's datagrams go there).
PX4_API_LOCAL_PORT = 14580


class LinkRelay:
    """A loopback UDP relay between PX4's API link and the daemon that loses, delays and cuts datagrams.

    It owns PX4's remote port (14540) and sends the daemon's datagrams to PX4 from it, so PX4 sees the same
    peer as without it; the daemon listens on ``daemon_port``. Loss and jitter are per datagram and per
    direction (seeded); a blackout drops everything both ways until it ends.
    """

    def __init__(self, daemon_port: int, *, loss: float = 0.0, jitter_s: float = 0.0, seed: int = 1) -> None:
        self.daemon_port = daemon_port
        self.loss, self.jitter_s = loss, jitter_s
        self.rng = random.Random(seed)
        self.px4_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.px4_side.bind(("127.0.0.1", PX4_API_REMOTE_PORT))
        self.daemon_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.daemon_side.bind(("127.0.0.1", 0))
        self.blackout_until = 0.0
        #: Datagrams (to PX4, to the daemon) passed and dropped.
        self.passed = [0, 0]
        self.dropped = [0, 0]
        self._queue: list[tuple[float, int, int, bytes]] = []
        self._seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def blackout(self, duration_s: float) -> None:
        """Drop every datagram both ways for ``duration_s`` from now."""
        self.blackout_until = time.monotonic() + duration_s

    def _take(self, data: bytes, direction: int, now: float) -> None:
        if now < self.blackout_until or self.rng.random() < self.loss:
            self.dropped[direction] += 1
            return
        self._seq += 1
        heapq.heappush(self._queue, (now + self.rng.uniform(0.0, self.jitter_s), self._seq, direction, data))

    def _run(self) -> None:
        socks = [self.px4_side, self.daemon_side]
        while not self._stop.is_set():
            now = time.monotonic()
            wait = max(0.0, min(0.01, self._queue[0][0] - now)) if self._queue else 0.01
            ready, _, _ = select.select(socks, [], [], wait)
            now = time.monotonic()
            for sock in ready:
                data, _ = sock.recvfrom(65535)
                self._take(data, 1 if sock is self.px4_side else 0, now)
            while self._queue and self._queue[0][0] <= now:
                _, _, direction, data = heapq.heappop(self._queue)
                if direction == 0:
                    self.px4_side.sendto(data, ("127.0.0.1", PX4_API_LOCAL_PORT))
                else:
                    self.daemon_side.sendto(data, ("127.0.0.1", self.daemon_port))
                self.passed[direction] += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.px4_side.close()
        self.daemon_side.close()


class Px4Rig(SimRig):
    """PX4 SITL + camera-sim + ``companion run`` (configs/sitl.yaml) in ``tmp``, with a ground station.

    PX4's ports are fixed: run in a private network namespace on a shared machine (tests/test_px4_sitl.py).
    """

    def __init__(
        self,
        tmp: Path,
        build: Px4Build,
        *,
        overrides: tuple[str, ...] = (),
        params: dict[str, str] | None = None,
        relay: dict[str, Any] | None = None,
    ) -> None:
        self.tmp = tmp
        self.build = build
        self.run_dir = tmp / "run"
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.log_dir = tmp / "logs"
        #: With ``relay`` (LinkRelay's keywords), PX4's API link runs through a relay to the daemon's port.
        self.relay_options = relay
        self.daemon_port = free_udp_port() if relay is not None else PX4_API_REMOTE_PORT
        self.relay: LinkRelay | None = None
        self.overrides = [
            *sitl_runtime(self.run_dir, self.log_dir, 0),
            "logging.format=json",
            f"link.connection=udpin:127.0.0.1:{self.daemon_port}",
            *overrides,
        ]
        self.config = load_config(SITL_YAML, self.overrides)
        self.socket = Path(self.config.daemon.control_socket)
        self.state_dir = Path(self.config.daemon.state_dir)
        self.config_path = SITL_YAML
        self.px4 = Px4Process(build, self.run_dir / "px4", params=params)
        forward = (
            parse_connection(self.config.link.truth.listen).port if self.config.link.truth.enabled else None
        )
        self.camera_proc = CameraProcess(
            SITL_YAML,
            self.overrides,
            Path(self.config.camera.socket),
            PX4_TRUTH_REMOTE_PORT,
            forward,
            CAMERA_TRUTH_RATE_HZ,
        )
        self.notify = Notify(tmp / "notify.sock")
        self.vehicle: subprocess.Popen[bytes] | None = None
        self.camera: subprocess.Popen[bytes] | None = None
        self.daemon: subprocess.Popen[bytes] | None = None
        self.daemon_log = tmp / "daemon.log"
        self.gcs: GroundStation | None = None

    def start(self) -> Px4Rig:
        if self.relay_options is not None:
            self.relay = LinkRelay(self.daemon_port, **self.relay_options)
        self.px4.start(self.run_dir / "px4-console.log")
        self.px4.wait_ready(90.0)
        o = self.config.link.truth.origin
        self.gcs = GroundStation(GeodeticOrigin(o.latitude_deg, o.longitude_deg, o.altitude_m))
        self.camera_proc.start(self.run_dir / "camera-sim.log")
        wait_for_socket(
            Path(self.config.camera.socket), self.camera_proc, self.run_dir / "camera-sim.log", 60.0
        )
        self.start_daemon()
        return self

    def start_daemon(self, watchdog_usec: int = 5_000_000) -> None:
        env = dict(os.environ, NOTIFY_SOCKET=str(self.notify.path), WATCHDOG_USEC=str(watchdog_usec))
        args = [sys.executable, "-m", "companion.cli", "run", "--config", str(SITL_YAML)]
        for o in self.overrides:
            args += ["--set", o]
        with self.daemon_log.open("ab") as log:
            self.daemon = subprocess.Popen(args, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)

    def stop(self) -> None:
        if self.daemon is not None and self.daemon.poll() is None:
            self.daemon.terminate()
            try:
                self.daemon.wait(40.0)
            except subprocess.TimeoutExpired:
                self.daemon.kill()
                self.daemon.wait()
        if self.gcs is not None:
            self.gcs.close()
        if self.relay is not None:
            self.relay.close()
        self.camera_proc.stop()
        self.px4.stop()
        self.notify.close()
