"""UDP transport on a non-blocking socket, locking onto the first peer like PX4's mavlink module.

Receive: every time the socket is readable, everything waiting in it is read at once (up to
``MAX_BATCH`` datagrams) and handed over in one call — to ``on_batch`` when the receiver takes batches, else
datagram by datagram — so a receive path that fell behind (a stall, a starved CPU) catches up in one go
instead of one datagram per event-loop turn, with control ticks reading half-processed telemetry between
them. Overflow policy: the OS socket buffer is the only queue. Sends never block: a full buffer or a
missing peer drops the datagram and counts it (``send_dropped``).
"""

from __future__ import annotations

import asyncio
import socket

from companion.errors import LinkError
from companion.link.transport import BatchCallback, ConnectionSpec, ReceiveCallback, TransportCounters

#: Most datagrams read in one readiness event (more wait for the next turn of the loop).
MAX_BATCH = 4096
_MAX_DATAGRAM = 65535


class UdpTransport:
    """``udpin``: listen and answer the first sender; ``udpout``: talk to a fixed address."""

    datagram = True

    def __init__(self, spec: ConnectionSpec) -> None:
        if spec.kind not in ("udpin", "udpout"):
            raise LinkError(f"UdpTransport: not a UDP connection: {spec}")
        self.spec = spec
        self.counters = TransportCounters()
        self._peer: tuple[str, int] | None = (spec.host, spec.port) if spec.kind == "udpout" else None
        self._on_receive: ReceiveCallback | None = None
        self._on_batch: BatchCallback | None = None
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        #: Readiness events and the largest batch read in one (how far the receive path had fallen behind).
        self.batches = 0
        self.max_batch = 0

    async def open(self, on_receive: ReceiveCallback, on_batch: BatchCallback | None = None) -> None:
        """Bind the socket (udpin) or create it (udpout); deliver to ``on_batch`` if given."""
        self._on_receive = on_receive
        self._on_batch = on_batch
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            if self.spec.kind == "udpin":
                sock.bind((self.spec.host, self.spec.port))
            else:
                sock.bind(("0.0.0.0", 0))
        except OSError as exc:
            sock.close()
            raise LinkError(
                f"connection {self.spec}: cannot open UDP socket: {exc.strerror or exc}"
            ) from None
        self._sock = sock
        self._loop = loop
        loop.add_reader(sock.fileno(), self._read_ready)

    @property
    def local_port(self) -> int:
        """Return the bound local port (useful with port 0)."""
        if self._sock is None:
            return 0
        port: int = self._sock.getsockname()[1]
        return port

    @property
    def peer(self) -> tuple[str, int] | None:
        """Return the address datagrams go to, None before the first peer spoke (udpin)."""
        return self._peer

    @property
    def connected(self) -> bool:
        """Return True when a peer is known."""
        return self._peer is not None and self._sock is not None

    def _read_ready(self) -> None:
        sock = self._sock
        if sock is None:
            return
        batch: list[bytes] = []
        counters = self.counters
        for _ in range(MAX_BATCH):
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable from an earlier send: count it, keep reading
                counters.send_dropped += 1
                continue
            if self._peer is None:
                self._peer = (addr[0], addr[1])
            elif (addr[0], addr[1]) != self._peer:
                counters.foreign_packets += 1
                continue
            counters.packets_in += 1
            counters.bytes_in += len(data)
            batch.append(data)
        if not batch:
            return
        self.batches += 1
        self.max_batch = max(self.max_batch, len(batch))
        if self._on_batch is not None:
            self._on_batch(batch)
        elif self._on_receive is not None:
            for data in batch:
                self._on_receive(data)

    def send(self, data: bytes) -> bool:
        """Send one datagram to the peer; False (counted) when there is none yet or the OS refused."""
        if self._sock is None or self._peer is None:
            self.counters.send_dropped += 1
            return False
        try:
            self._sock.sendto(data, self._peer)
        except OSError:  # BlockingIOError (socket buffer full), ECONNREFUSED (peer not listening), ...
            self.counters.send_dropped += 1
            return False
        self.counters.packets_out += 1
        self.counters.bytes_out += len(data)
        return True

    def close(self) -> None:
        """Close the socket."""
        if self._sock is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None
