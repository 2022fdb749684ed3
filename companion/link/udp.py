"""UDP transport on asyncio datagrams, locking onto the first peer like PX4's mavlink module.

Overflow policy: the OS socket buffer is the only queue. Sends never block: a full buffer or a missing
peer drops the datagram and counts it (``send_dropped``).
"""

from __future__ import annotations

import asyncio
import socket

from companion.errors import LinkError
from companion.link.transport import ConnectionSpec, ReceiveCallback, TransportCounters


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.owner._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable when the peer is not (yet) listening: count, keep going.
        self.owner.counters.send_dropped += 1


class UdpTransport:
    """``udpin``: listen and answer the first sender; ``udpout``: talk to a fixed address."""

    datagram = True

    def __init__(self, spec: ConnectionSpec) -> None:
        if spec.kind not in ("udpin", "udpout"):
            raise LinkError(f"UdpTransport: not a UDP connection: {spec}")
        self.spec = spec
        self.counters = TransportCounters()
        self._transport: asyncio.DatagramTransport | None = None
        self._peer: tuple[str, int] | None = (spec.host, spec.port) if spec.kind == "udpout" else None
        self._on_receive: ReceiveCallback | None = None

    async def open(self, on_receive: ReceiveCallback) -> None:
        """Bind the socket (udpin) or create it (udpout)."""
        self._on_receive = on_receive
        loop = asyncio.get_running_loop()
        try:
            if self.spec.kind == "udpin":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(self),
                    local_addr=(self.spec.host, self.spec.port),
                    family=socket.AF_INET,
                )
            else:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(self), local_addr=("0.0.0.0", 0), family=socket.AF_INET
                )
        except OSError as exc:
            raise LinkError(
                f"connection {self.spec}: cannot open UDP socket: {exc.strerror or exc}"
            ) from None
        self._transport = transport

    @property
    def local_port(self) -> int:
        """Return the bound local port (useful with port 0)."""
        if self._transport is None:
            return 0
        port: int = self._transport.get_extra_info("sockname")[1]
        return port

    @property
    def peer(self) -> tuple[str, int] | None:
        """Return the address datagrams go to, None before the first peer spoke (udpin)."""
        return self._peer

    @property
    def connected(self) -> bool:
        """Return True when a peer is known."""
        return self._peer is not None and self._transport is not None

    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        if self._peer is None:
            self._peer = (addr[0], addr[1])
        elif (addr[0], addr[1]) != self._peer:
            self.counters.foreign_packets += 1
            return
        self.counters.packets_in += 1
        self.counters.bytes_in += len(data)
        if self._on_receive is not None:
            self._on_receive(data)

    def send(self, data: bytes) -> bool:
        """Send one datagram to the peer; False (counted) when there is none yet."""
        if self._transport is None or self._peer is None or self._transport.is_closing():
            self.counters.send_dropped += 1
            return False
        try:
            self._transport.sendto(data, self._peer)
        except OSError:
            self.counters.send_dropped += 1
            return False
        self.counters.packets_out += 1
        self.counters.bytes_out += len(data)
        return True

    def close(self) -> None:
        """Close the socket."""
        if self._transport is not None:
            self._transport.close()
            self._transport = None
