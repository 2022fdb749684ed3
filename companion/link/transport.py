"""Transport interface and pymavlink-style connection strings.

Accepted strings (as pymavlink's ``mavutil.mavlink_connection`` writes them):

* ``udpin:HOST:PORT`` (alias ``udp:``): bind HOST:PORT and answer the first peer that sends to it, as PX4
  does; datagrams from any other address are counted and ignored.
* ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port; only that address is accepted.
* ``/dev/serial0:921600`` or ``serial:/dev/ttyAMA0:921600``: a serial port at that baud rate.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

from companion.errors import LinkError

ReceiveCallback = Callable[[bytes], None]
#: Called with every datagram that waited in the socket, at once (transports that can: UDP).
BatchCallback = Callable[[list[bytes]], None]


@dataclass(frozen=True)
class ConnectionSpec:
    """A parsed connection string."""

    kind: Literal["udpin", "udpout", "serial"]
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def parse_connection(text: str) -> ConnectionSpec:
    """Return the parsed connection string; LinkError naming the string when it is not understood."""
    s = text.strip()
    scheme, sep, rest = s.partition(":")
    if sep and scheme in ("udpin", "udp", "udpout"):
        host, sep2, port_text = rest.rpartition(":")
        if not sep2 or not host:
            raise LinkError(f"connection {text!r}: expected {scheme}:HOST:PORT")
        port = _port(text, port_text)
        return ConnectionSpec(kind="udpout" if scheme == "udpout" else "udpin", host=host, port=port)
    if scheme == "serial" and sep:
        s = rest
    if s.startswith("/") or s.upper().startswith("COM"):
        device, sep2, baud_text = s.rpartition(":")
        if not sep2:
            device, baud_text = s, "57600"
        try:
            baud = int(baud_text)
        except ValueError:
            raise LinkError(f"connection {text!r}: baud rate {baud_text!r} is not a number") from None
        if baud <= 0:
            raise LinkError(f"connection {text!r}: baud rate must be > 0, got {baud}")
        return ConnectionSpec(kind="serial", device=device, baud=baud)
    raise LinkError(f"connection {text!r}: expected udpin:HOST:PORT, udpout:HOST:PORT or /dev/DEVICE:BAUD")


def _port(text: str, port_text: str) -> int:
    try:
        port = int(port_text)
    except ValueError:
        raise LinkError(f"connection {text!r}: port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise LinkError(f"connection {text!r}: port must be 0-65535, got {port}")
    return port


@dataclass
class TransportCounters:
    """Bytes and packets through a transport, and what it had to drop."""

    packets_in: int = 0
    packets_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    #: Datagrams from an address other than the locked peer.
    foreign_packets: int = 0
    #: Sends attempted before a peer was known, or refused by the OS.
    send_dropped: int = 0


class Transport(Protocol):
    """A byte pipe to the autopilot. ``datagram`` tells the codec whether packets are self-contained."""

    datagram: bool
    counters: TransportCounters

    async def open(self, on_receive: ReceiveCallback, on_batch: BatchCallback | None = None) -> None:
        """Open the transport; ``on_receive`` is called (in the event loop) with every packet/chunk, or,
        where the transport reads several at once (UDP) and ``on_batch`` is given, ``on_batch`` with them."""
        ...

    def send(self, data: bytes) -> bool:
        """Send bytes now (never blocks); return False if dropped (no peer yet, or the OS refused)."""
        ...

    @property
    def connected(self) -> bool:
        """Return True when there is a peer to send to."""
        ...

    def close(self) -> None:
        """Close the transport (idempotent)."""
        ...


def open_transport(spec: ConnectionSpec) -> Transport:
    """Return an unopened transport for ``spec``."""
    if spec.kind == "serial":
        from companion.link.serial import SerialTransport

        return SerialTransport(spec.device, spec.baud)
    from companion.link.udp import UdpTransport

    return UdpTransport(spec)
