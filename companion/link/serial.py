"""Serial transport (UART to the autopilot, e.g. ``/dev/serial0:921600`` on a Raspberry Pi).

Uses pyserial through pyserial-asyncio-fast (the maintained asyncio integration of pyserial: non-blocking
reads driven by the event loop, no reader thread). The byte stream is not self-contained, so the codec
keeps partial frames between reads. Overflow policy: writes go to the asyncio transport's buffer; above
64 KiB (the UART cannot keep up) a send is dropped and counted rather than growing memory.
"""

from __future__ import annotations

import asyncio

from companion.errors import LinkError
from companion.link.transport import BatchCallback, ReceiveCallback, TransportCounters

#: Above this many unsent bytes, sends are dropped (about 0.7 s of a 921600 baud UART).
MAX_WRITE_BUFFER_BYTES = 65536


class _Protocol(asyncio.Protocol):
    def __init__(self, owner: SerialTransport) -> None:
        self.owner = owner

    def data_received(self, data: bytes) -> None:
        self.owner._on_data(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.owner._lost = True


class SerialTransport:
    """A serial port as a MAVLink byte stream."""

    datagram = False

    def __init__(self, device: str, baud: int) -> None:
        self.device = device
        self.baud = baud
        self.counters = TransportCounters()
        self._transport: asyncio.Transport | None = None
        self._on_receive: ReceiveCallback | None = None
        self._lost = False

    async def open(self, on_receive: ReceiveCallback, on_batch: BatchCallback | None = None) -> None:
        """Open the port (8N1, no flow control); chunks go to ``on_receive`` as they come (a byte stream
        has no backlog of datagrams to batch: ``on_batch`` is not used)."""
        import serial_asyncio_fast

        self._on_receive = on_receive
        loop = asyncio.get_running_loop()
        try:
            transport, _ = await serial_asyncio_fast.create_serial_connection(
                loop, lambda: _Protocol(self), self.device, baudrate=self.baud
            )
        except Exception as exc:  # pyserial raises SerialException (an OSError) or ValueError
            raise LinkError(f"connection {self.device}:{self.baud}: cannot open serial port: {exc}") from None
        self._transport = transport

    @property
    def connected(self) -> bool:
        """Return True while the port is open."""
        return self._transport is not None and not self._lost

    def _on_data(self, data: bytes) -> None:
        self.counters.packets_in += 1
        self.counters.bytes_in += len(data)
        if self._on_receive is not None:
            self._on_receive(data)

    def send(self, data: bytes) -> bool:
        """Queue bytes for the UART; False (counted) when closed or the buffer is over its bound."""
        t = self._transport
        if t is None or self._lost or t.is_closing() or t.get_write_buffer_size() > MAX_WRITE_BUFFER_BYTES:
            self.counters.send_dropped += 1
            return False
        t.write(data)
        self.counters.packets_out += 1
        self.counters.bytes_out += len(data)
        return True

    def close(self) -> None:
        """Close the port."""
        if self._transport is not None:
            self._transport.close()
            self._transport = None
