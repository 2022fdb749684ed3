"""Frames from another process over a Unix socket: the camera as a separate program.

``camera.source: ipc`` reads frames that a camera process streams: ``companion camera-sim`` (the simulator's
synthetic camera, rendered from the vehicle's truth), or an integrator's own capture program (a ROS bridge,
a vendor SDK). The daemon then spends no CPU, threads or GIL on producing images — what it costs is what
it would cost on the Pi with a real camera.

Protocol (version 1): the camera process listens on a Unix stream socket; the daemon connects and reads
frames, each a 40-byte little-endian header followed by the pixels::

    offset  type     field
    0       4s       magic b"CFR1"
    4       uint16   header length (40)
    6       uint16   flags (0)
    8       uint64   frame sequence number
    16      int64    capture time, ns, CLOCK_MONOTONIC of the host (Python's time.monotonic_ns)
    24      uint16   width, px
    26      uint16   height, px
    28      uint8    channels (1 grayscale, 3 BGR)
    29      uint8    dtype (0 = uint8)
    30      2 bytes  padding
    32      float32  u of the first marker's centre, px (NaN when the producer does not know it)
    36      float32  v, px
    40      ...      width * height * channels bytes, row-major

The producer keeps its socket buffer to about one frame, so a daemon that reads slowly gets the newest
frame, not a queue of old ones; the reader thread of :class:`~companion.vision.camera.ThreadedCapture`
keeps only the newest as well.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from companion.errors import VisionError
from companion.vision.frame import Frame

MAGIC = b"CFR1"
HEADER = struct.Struct("<4sHHQqHHBBxxff")
HEADER_LEN = HEADER.size  # 40
#: The largest frame accepted, px (a bigger header is a broken stream).
MAX_PIXELS = 4096 * 4096

Clock = Callable[[], float]


@dataclass(frozen=True)
class FrameHeader:
    """The header of one frame on the wire."""

    seq: int
    t_capture_ns: int
    width_px: int
    height_px: int
    channels: int
    marker_u_px: float = math.nan
    marker_v_px: float = math.nan

    def pack(self) -> bytes:
        """Return the 40 header bytes."""
        return HEADER.pack(
            MAGIC,
            HEADER_LEN,
            0,
            self.seq,
            self.t_capture_ns,
            self.width_px,
            self.height_px,
            self.channels,
            0,
            self.marker_u_px,
            self.marker_v_px,
        )

    @classmethod
    def unpack(cls, data: bytes) -> FrameHeader:
        """Return the header in ``data`` (40 bytes); VisionError naming the field when it is not one."""
        magic, length, _flags, seq, t_ns, w, h, ch, dtype, u, v = HEADER.unpack(data)
        if magic != MAGIC:
            raise VisionError(f"camera ipc: bad magic {magic!r} (expected {MAGIC!r}): not a frame stream")
        if length != HEADER_LEN:
            raise VisionError(f"camera ipc: header length {length}, expected {HEADER_LEN}")
        if ch not in (1, 3):
            raise VisionError(f"camera ipc: channels {ch}, expected 1 or 3")
        if dtype != 0:
            raise VisionError(f"camera ipc: dtype {dtype}, expected 0 (uint8)")
        if not (w > 0 and h > 0 and w * h <= MAX_PIXELS):
            raise VisionError(f"camera ipc: frame size {w}x{h} px out of range")
        return cls(seq, t_ns, w, h, ch, u, v)

    @property
    def payload_bytes(self) -> int:
        """Return the size of the pixels that follow, bytes."""
        return self.width_px * self.height_px * self.channels


def encode_frame(
    image: npt.NDArray[np.uint8], seq: int, t_capture_ns: int, marker_px: tuple[float, float] | None = None
) -> bytes:
    """Return the wire bytes of one frame (header + pixels)."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    channels = 1 if img.ndim == 2 else img.shape[2]
    u, v = marker_px if marker_px is not None else (math.nan, math.nan)
    header = FrameHeader(seq, t_capture_ns, img.shape[1], img.shape[0], channels, u, v)
    return header.pack() + img.tobytes()


class IpcFrameSource:
    """A FrameSource reading the frames a camera process streams on a Unix socket (see the module docs).

    ``read`` (in the capture thread) connects on first use — the camera process may start after the daemon,
    so it retries, for ``connect_timeout_s`` (None: for ever) — and then blocks for the next frame. A camera
    process that closes the stream ends it (None), unless ``reconnect``: then it is waited for again, as a
    restarted camera process comes back (the daemon's choice: no frames meanwhile, which its failsafes
    see as a camera gap). The capture time becomes ``t_s`` on the injected clock: ``clock()`` minus how long
    ago, on CLOCK_MONOTONIC, the frame was captured.
    """

    def __init__(
        self,
        path: str | Path,
        clock: Clock,
        *,
        connect_timeout_s: float | None = 10.0,
        reconnect: bool = False,
        monotonic_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.path = str(path)
        self._clock = clock
        self._mono_ns = monotonic_ns
        self._timeout_s = connect_timeout_s
        self._reconnect = reconnect
        #: Times the stream was (re)connected.
        self.connections = 0
        self._sock: socket.socket | None = None
        self._closed = False
        self._last: FrameHeader | None = None
        #: Frames received, and bytes.
        self.frames = 0
        self.bytes_in = 0

    def _connect(self) -> socket.socket | None:
        """Return a connected socket, or None once this source is closed while it waits for one."""
        deadline = math.inf if self._timeout_s is None else time.monotonic() + self._timeout_s
        last_error = ""
        while not self._closed:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                sock.connect(self.path)
            except OSError as exc:
                sock.close()
                last_error = exc.strerror or str(exc)
                if time.monotonic() >= deadline:
                    raise VisionError(
                        f"camera.device: no camera process on {self.path} ({last_error}); "
                        f"start one (companion camera-sim --socket {self.path}) or pick another camera.source"
                    ) from None
                time.sleep(0.05)
                continue
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self.connections += 1
            return sock
        return None  # closed while waiting for the camera process: the stream ends, it does not fail

    def _read_exactly(self, sock: socket.socket, n: int) -> bytearray | None:
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        while got < n:
            k = sock.recv_into(view[got:], n - got)
            if k == 0:
                return None  # the camera process closed the stream
            got += k
        return buf

    def read(self) -> Frame | None:
        """Return the next frame, or None once the camera process has closed the stream (and no
        ``reconnect``) or this source was closed."""
        while not self._closed:
            frame = self._read_one()
            if frame is not None or not self._reconnect or self._closed:
                return frame
            self._drop_socket()  # the camera process went away: wait for it to come back
        return None

    def _drop_socket(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None

    def _read_one(self) -> Frame | None:
        if self._sock is None:
            self._sock = self._connect()
        sock = self._sock
        if sock is None:
            return None
        try:
            head = self._read_exactly(sock, HEADER_LEN)
            if head is None:
                return None
            header = FrameHeader.unpack(bytes(head))
            pixels = self._read_exactly(sock, header.payload_bytes)
        except OSError:
            if self.closed or self._reconnect:
                return None  # closed under a blocked read, or a broken stream to reconnect
            raise
        if pixels is None:
            return None
        shape: tuple[int, ...] = (header.height_px, header.width_px)
        if header.channels == 3:
            shape = (*shape, 3)
        image = np.frombuffer(pixels, dtype=np.uint8).reshape(shape)
        age_s = max(0, self._mono_ns() - header.t_capture_ns) * 1e-9
        self._last = header
        self.frames += 1
        self.bytes_in += HEADER_LEN + header.payload_bytes
        return Frame(t_s=self._clock() - age_s, seq=header.seq, image=image)

    def marker_centre_px(self) -> tuple[float, float] | None:
        """Return where the producer says the first marker's centre is in the last frame, px, if it said."""
        h = self._last
        if h is None or not (math.isfinite(h.marker_u_px) and math.isfinite(h.marker_v_px)):
            return None
        return h.marker_u_px, h.marker_v_px

    @property
    def closed(self) -> bool:
        """Return whether close() was called."""
        return self._closed

    def close(self) -> None:
        """Disconnect (a blocked ``read`` returns None)."""
        self._closed = True
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.shutdown(socket.SHUT_RDWR)
            self._sock.close()
