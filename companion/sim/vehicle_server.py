"""The simulated vehicle on UDP: PX4 SITL's sockets and a real-time loop around :class:`SimulatedVehicle`.

* :class:`VehicleSimServer` (asyncio): binds the MAVLink socket (PX4's offboard link: 14580, first sending
  to 14540, then to whoever talked first) and SIH's truth socket (19450 -> 19410), steps the vehicle at
  ``physics_rate_hz`` on absolute deadlines (catching up after a stall, bounded), sends its streams.
  A port that is taken ends :meth:`VehicleSimServer.run` with :class:`UdpPortInUseError`, which names
  the port and, where ``/proc`` tells, the process holding it.
* :class:`VehicleSimThread`: the server on its own event loop in a thread (tests, ``companion sim``).
"""

from __future__ import annotations

import asyncio
import errno
import threading
import time
from pathlib import Path
from typing import Any

from companion.errors import LinkError
from companion.link.codec import MavlinkCodec, dialect, load_signing_key
from companion.log import get_logger
from companion.sim.scenarios import Scenario
from companion.sim.simulated_vehicle import SimulatedVehicle, VehicleSnapshot
from companion.sim.vehicle_config import VehicleSimConfig


class UdpPortInUseError(LinkError):
    """A UDP port the vehicle must bind is taken; the message names it and, where known, its holder."""

    def __init__(self, host: str, port: int, what: str, holder: str | None) -> None:
        self.host = host
        self.port = port
        self.holder = holder
        held = f", held by {holder}" if holder else " (no process found holding it in /proc)"
        super().__init__(f"UDP port {port} on {host} ({what}) is already in use{held}")


def udp_port_holders(port: int, proc: Path = Path("/proc")) -> list[str]:
    """Return 'pid N (command line)' of every process with a UDP socket bound to ``port`` (Linux /proc)."""
    inodes: set[str] = set()
    for table in ("net/udp", "net/udp6"):
        try:
            lines = (proc / table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 9 and int(fields[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(fields[9])
    targets = {f"socket:[{inode}]" for inode in inodes if inode != "0"}
    holders: list[str] = []
    if not targets:
        return holders
    for pid_dir in proc.iterdir():
        if not pid_dir.name.isdigit():
            continue
        try:
            fds = list((pid_dir / "fd").iterdir())
        except OSError:
            continue  # gone, or not ours to read
        for fd in fds:
            try:
                link = str(fd.readlink())
            except OSError:
                continue
            if link in targets:
                try:
                    cmd = (pid_dir / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                except OSError:
                    cmd = "?"
                cmd = cmd.strip() or "?"
                holders.append(f"pid {pid_dir.name} ({cmd if len(cmd) <= 160 else cmd[:157] + '...'})")
                break
    return holders


class _PeerSocket(asyncio.DatagramProtocol):
    """A UDP endpoint that sends to a default address until the first peer talks, then only to it (PX4)."""

    def __init__(self, default_peer: tuple[str, int], on_data: Any) -> None:
        self.peer = default_peer
        self.locked = False
        self.on_data = on_data
        self.transport: asyncio.DatagramTransport | None = None
        self.foreign = 0
        self.sent = 0
        self.send_errors = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if not self.locked:
            self.peer = (addr[0], addr[1])
            self.locked = True
        elif (addr[0], addr[1]) != self.peer:
            self.foreign += 1
            return
        self.on_data(data)

    def error_received(self, exc: Exception) -> None:
        self.send_errors += 1

    def send(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, self.peer)
            self.sent += 1


async def _bind(proto: _PeerSocket, host: str, port: int, what: str) -> tuple[asyncio.BaseTransport, int]:
    loop = asyncio.get_running_loop()
    try:
        transport, _ = await loop.create_datagram_endpoint(lambda: proto, local_addr=(host, port))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            holders = udp_port_holders(port)
            raise UdpPortInUseError(host, port, what, "; ".join(holders) or None) from None
        raise
    bound: int = transport.get_extra_info("sockname")[1]
    return transport, bound


class VehicleSimServer:
    """The simulated vehicle on UDP sockets, in real time on the running event loop."""

    def __init__(self, scenario: Scenario, config: VehicleSimConfig, clock: Any = time.monotonic) -> None:
        self.vehicle = SimulatedVehicle(scenario, config)
        self.config = config
        self.clock = clock
        key = load_signing_key(Path(config.signing_key_file)) if config.signing_key_file else None
        self.codec = MavlinkCodec(config.system_id, config.component_id, signing_key=key)
        self.truth_codec = MavlinkCodec(config.system_id, config.component_id)
        self._main: _PeerSocket | None = None
        self._truth: _PeerSocket | None = None
        self.lock = threading.Lock()
        self.port = 0
        self.truth_port = 0
        self.ready = asyncio.Event()
        self._stop = asyncio.Event()
        self.steps = 0
        self.catch_up_steps = 0
        self.handler_errors = 0
        self._log = get_logger("vehicle-sim")

    def _on_main(self, data: bytes) -> None:
        assert self._main is not None
        with self.lock:
            for msg in self.codec.feed(data, datagram=True):
                try:
                    replies = self.vehicle.handle(msg)
                except Exception:  # a message we cannot make sense of never stops the vehicle
                    self.handler_errors += 1
                    self._log.exception("message handler failed", message=msg.get_type())
                    continue
                for reply in replies:
                    self._main.send(self.codec.pack(reply))

    def _on_truth(self, data: bytes) -> None:
        assert self._truth is not None
        with self.lock:
            for msg in self.truth_codec.feed(data, datagram=True):
                if msg.get_type() == "COMMAND_LONG":
                    result = int(dialect.MAV_RESULT_UNSUPPORTED)
                    if (
                        int(msg.command) == dialect.MAV_CMD_SET_MESSAGE_INTERVAL
                        and int(msg.param1) == dialect.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
                    ):
                        result = self.vehicle.set_truth_interval(float(msg.param2))
                    ack = dialect.MAVLink_command_ack_message(
                        int(msg.command), result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                    )
                    self._truth.send(self.truth_codec.pack(ack))

    async def run(self) -> None:
        """Bind the sockets and fly in real time until cancelled or :meth:`request_stop`."""
        cfg = self.config
        main_proto = _PeerSocket((cfg.companion_host, cfg.companion_port), self._on_main)
        main_t, self.port = await _bind(main_proto, cfg.bind_host, cfg.port, "MAVLink")
        self._main = main_proto
        truth_t: asyncio.BaseTransport | None = None
        try:
            if cfg.truth_enabled:
                truth_proto = _PeerSocket((cfg.truth_remote_host, cfg.truth_remote_port), self._on_truth)
                truth_t, self.truth_port = await _bind(
                    truth_proto, cfg.bind_host, cfg.truth_port, "SIH truth"
                )
                self._truth = truth_proto
            self.ready.set()
            self._log.info(
                "vehicle-sim up", port=self.port, truth_port=self.truth_port, sends_to=main_proto.peer
            )
            await self._fly(main_proto)
        finally:
            main_t.close()
            if truth_t is not None:
                truth_t.close()

    async def _fly(self, main_proto: _PeerSocket) -> None:
        dt = 1.0 / self.config.physics_rate_hz
        t0 = self.clock()
        next_truth = 0.0
        next_truth_heartbeat = 0.0
        while not self._stop.is_set():
            elapsed = self.clock() - t0
            with self.lock:
                v = self.vehicle
                n = 0
                # Real time: run every physics step that is due; after a VM stall catch up (bounded).
                while v.t_s + dt <= elapsed + 1e-9 and n < 100:
                    v.step(dt)
                    n += 1
                if n > 1:
                    self.catch_up_steps += n - 1
                if v.t_s + dt <= elapsed:
                    t0 = self.clock() - v.t_s  # too far behind: drop the lost time, keep going
                self.steps += n
                for m in v.due_messages():
                    main_proto.send(self.codec.pack(m))
                if self._truth is not None:
                    if v.t_s >= next_truth:
                        self._truth.send(self.truth_codec.pack(v.truth_message()))
                        next_truth = max(next_truth + v.truth_interval_s, v.t_s)
                    if v.t_s >= next_truth_heartbeat:
                        self._truth.send(self.truth_codec.pack(v.heartbeat()))
                        next_truth_heartbeat = v.t_s + 1.0
                wake = t0 + v.t_s + dt
            await asyncio.sleep(max(0.0, wake - self.clock()))

    def request_stop(self) -> None:
        """Ask :meth:`run` to return (call in the server's loop; also before the sockets are bound)."""
        self._stop.set()

    def snapshot(self) -> VehicleSnapshot:
        """Return the vehicle's state (thread-safe)."""
        with self.lock:
            c = self.codec.counters
            extra = {
                "parse_frames_ok": c.frames_ok,
                "parse_unsigned_rejected": c.unsigned_rejected,
                "parse_bad_signature": c.bad_signature,
                "parse_bad_crc": c.bad_crc,
                "foreign_packets": self._main.foreign if self._main else 0,
                "catch_up_steps": self.catch_up_steps,
                "handler_errors": self.handler_errors,
                "rate_setpoints_ignored": self.vehicle.rate_setpoints_ignored,
            }
            return self.vehicle.snapshot(extra)

    def setpoint_thrusts(self) -> list[float]:
        """Return the thrust of every SET_ATTITUDE_TARGET received (thread-safe copy)."""
        with self.lock:
            return [thrust for _, thrust in self.vehicle.setpoint_log]


class VehicleSimThread:
    """The vehicle-sim server on its own asyncio loop in a daemon thread (tests, ``companion sim``)."""

    def __init__(self, scenario: Scenario, config: VehicleSimConfig) -> None:
        self.server = VehicleSimServer(scenario, config)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None

    def start(self, timeout_s: float = 5.0) -> VehicleSimThread:
        """Start the thread and return once the sockets are bound; raise what the server raised."""
        self._thread = threading.Thread(target=self._main, name="vehicle-sim", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise RuntimeError("vehicle-sim did not start in time")
        if self._error is not None:
            raise self._error
        return self

    def _main(self) -> None:
        async def body() -> None:
            self._loop = asyncio.get_running_loop()
            task = asyncio.create_task(self.server.run(), name="vehicle-sim")
            ready = asyncio.create_task(self.server.ready.wait())
            done, _ = await asyncio.wait({task, ready}, return_when=asyncio.FIRST_COMPLETED)
            if task in done:
                ready.cancel()
                self._error = task.exception()
                self._started.set()
                return
            self._started.set()
            await task

        try:
            asyncio.run(body())
        except BaseException as exc:  # reported to start() or kept for stop()
            self._error = exc
            self._started.set()

    @property
    def port(self) -> int:
        """Return the vehicle's MAVLink UDP port."""
        return self.server.port

    @property
    def truth_port(self) -> int:
        """Return the local port of the truth (SIH display) socket."""
        return self.server.truth_port

    def snapshot(self) -> VehicleSnapshot:
        """Return the vehicle's state (thread-safe)."""
        return self.server.snapshot()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the server and join the thread."""
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self.server.request_stop)
            self._thread.join(timeout_s)

    def __enter__(self) -> VehicleSimThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
