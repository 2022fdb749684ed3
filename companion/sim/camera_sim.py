"""The simulator's camera as a process of its own: truth in, rendered frames out (``companion camera-sim``).

It listens for the vehicle's ground truth — HIL_STATE_QUATERNION, as PX4 SITL's SIH sends it to
127.0.0.1:19410, or the embedded vehicle — asks for it at ``truth_rate_hz`` (SET_MESSAGE_INTERVAL from the
truth socket, as SIH allows), renders the markers the configured external or onboard camera would see at
``camera.fps`` (the same renderer and photometry as :mod:`companion.sim.camera`), and streams the frames to
the daemon on a Unix socket (:mod:`companion.vision.ipc`, ``camera.source: ipc``). It can forward every
truth datagram to a second port, so the daemon can log the truth for the figures while only one process
owns SIH's truth port.

Rendering costs ~10 ms a frame; in its own process it takes neither the daemon's CPU time nor its GIL.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion import frames
from companion.config import Config, TruthConfig
from companion.link.telemetry import GroundTruth
from companion.link.transport import parse_connection
from companion.link.truth import TruthReceiver
from companion.log import get_logger
from companion.sim.camera import SyntheticCamera
from companion.vision.ipc import encode_frame

#: The truth used for a frame may be at most this old, s; it is extrapolated to the capture time (position by
#: its velocity, attitude by its body rates). Older: no frame. The vehicle's truth comes at ~100 Hz; when it
#: stops (the simulator stalled, the vehicle stopped streaming), the scene at the capture time is not known,
#: and a frame drawn from the last truth but stamped now would put the vehicle where it was (0.1 m behind
#: after a 0.3 s stall at 0.4 m/s).
MAX_TRUTH_AGE_S = 0.05


def pose_at_capture(truth: GroundTruth | None, capture_s: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Return the vehicle's (position ENU m, attitude wxyz) at the capture time: the truth extrapolated by
    its velocity and body rates; None when the truth is older than MAX_TRUTH_AGE_S (the scene is not known:
    no frame)."""
    if truth is None or capture_s - truth.t_s > MAX_TRUTH_AGE_S:
        return None
    dt = max(capture_s - truth.t_s, 0.0)
    # SIH sends its truth at 25 Hz: held, the attitude drawn is up to 40 ms old, 1.1 deg of roll in a
    # corner at 0.5 rad/s, which the daemon would read as the autopilot's tilt error.
    attitude = frames.quaternion_rotated_by_body_rates(truth.attitude_wxyz, truth.body_rates_rad_s, dt)
    return truth.position_m + truth.velocity_m_s * dt, attitude


@dataclass
class CameraSimStats:
    """What the camera process did."""

    frames_rendered: int = 0
    frames_sent: int = 0
    frames_skipped_no_truth: int = 0
    clients: int = 0
    truth_forwarded: int = 0


class FrameServer:
    """A Unix stream socket serving frames to one client at a time (the newest client wins)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        path.parent.mkdir(parents=True, exist_ok=True)
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._listener.bind(str(path))
        path.chmod(0o660)
        self._listener.listen(2)
        self._listener.settimeout(0.2)
        self._client: socket.socket | None = None
        self._lock = threading.Lock()
        self._closed = False
        self.clients = 0

    def accept_loop(self) -> None:
        """Accept clients until closed (run in a thread)."""
        while not self._closed:
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            # About one frame of buffer: a slow reader gets the newest frame, not a queue of old ones.
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 19)
            conn.settimeout(1.0)
            with self._lock:
                old, self._client = self._client, conn
                self.clients += 1
            if old is not None:
                old.close()

    def send(self, data: bytes) -> bool:
        """Send one frame to the client; False when there is none (or it went away)."""
        with self._lock:
            conn = self._client
        if conn is None:
            return False
        try:
            conn.sendall(data)
        except OSError:
            with self._lock:
                if self._client is conn:
                    self._client = None
            conn.close()
            return False
        return True

    def close(self) -> None:
        """Close the listener and the client, remove the socket file."""
        self._closed = True
        self._listener.close()
        with self._lock:
            if self._client is not None:
                self._client.close()
                self._client = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


class CameraSim:
    """Truth receiver + renderer thread + frame server (see the module docstring)."""

    def __init__(
        self, config: Config, socket_path: Path, truth: TruthConfig, forward: str | None = None
    ) -> None:
        self.config = config
        self.camera = SyntheticCamera.from_config(config)
        self.receiver = TruthReceiver(truth, time.monotonic)
        self.server = FrameServer(socket_path)
        self.fps = config.camera.fps
        self.stats = CameraSimStats()
        self._stop = threading.Event()
        self._forward: tuple[str, int] | None = None
        self._forward_sock: socket.socket | None = None
        if forward:
            spec = parse_connection(forward)
            self._forward = (spec.host, spec.port)
            self._forward_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._forward_sock.setblocking(False)
            self.receiver.on_datagram = self._relay
        self._log = get_logger("camera-sim")

    def _relay(self, data: bytes) -> None:
        if self._forward_sock is None or self._forward is None:
            return
        with contextlib.suppress(OSError):
            self._forward_sock.sendto(data, self._forward)
            self.stats.truth_forwarded += 1

    def render_loop(self) -> None:
        """Render and send frames at ``fps`` until stopped (run in a thread)."""
        period = 1.0 / self.fps
        next_s = time.monotonic()
        seq = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_s:
                self._stop.wait(next_s - now)
                continue
            next_s = max(next_s + period, now - period)  # after a stall: no burst of catch-up frames
            t_capture_ns = time.monotonic_ns()
            pose = pose_at_capture(self.receiver.truth.peek(), t_capture_ns * 1e-9)
            if pose is None:
                self.stats.frames_skipped_no_truth += 1
                continue
            position, q = pose
            image = self.camera.render_image(position, q)
            self.stats.frames_rendered += 1
            u, v = self.camera.marker_centres_px(position, q)[0]
            if self.server.send(encode_frame(image, seq, t_capture_ns, (float(u), float(v)))):
                self.stats.frames_sent += 1
            seq += 1
        self.stats.clients = self.server.clients

    async def run(self) -> None:
        """Run until cancelled: truth in the event loop, accept and render in threads."""
        accept = threading.Thread(target=self.server.accept_loop, name="camera-sim-accept", daemon=True)
        render = threading.Thread(target=self.render_loop, name="camera-sim-render", daemon=True)
        accept.start()
        render.start()
        self._log.info(
            "camera-sim up", socket=str(self.server.path), truth=self.receiver.config.listen, fps=self.fps
        )
        try:
            await self.receiver.run()
        finally:
            self._stop.set()
            self.server.close()
            render.join(2.0)
            accept.join(2.0)
            if self._forward_sock is not None:
                self._forward_sock.close()


def run_camera_sim(config: Config, socket_path: Path, truth: TruthConfig, forward: str | None = None) -> int:
    """Run ``companion camera-sim`` until SIGINT/SIGTERM; return the exit code."""
    import signal

    sim = CameraSim(config, socket_path, truth, forward)

    async def main() -> None:
        task = asyncio.create_task(sim.run(), name="camera-sim")
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, task.cancel)
        with contextlib.suppress(asyncio.CancelledError):
            await task

    asyncio.run(main())
    return 0
