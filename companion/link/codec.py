"""Sans-IO MAVLink 2 codec over pymavlink's generated ``common`` dialect: bytes in, messages out, and back.

No sockets, no clock, no event loop: a transport hands :meth:`MavlinkCodec.feed` the bytes it received and
sends the bytes :meth:`MavlinkCodec.pack` returns. Bad input never raises: garbage bytes, truncated
frames, wrong CRCs, unknown message ids, bad or missing signatures are counted in
:class:`ParseCounters` and skipped.

Framing is done here rather than with pymavlink's ``parse_char`` because pymavlink consumes a whole
claimed frame length when a frame fails its CRC (a stray 0xFD in garbage can swallow the valid frames
behind it) and raises on a bad prefix; this parser resynchronises one byte after a failed frame. Each
candidate frame is then decoded (CRC, signature, payload) by pymavlink's generated ``MAVLink.decode``.

Signing (MAVLink 2, https://mavlink.io/en/guide/message_signing.html): with a key, outgoing frames are
signed and incoming frames without a valid signature are refused (counted, not delivered). The key lives
in a file: 32 raw bytes or 64 hex characters; a world-readable key file is refused.
"""

from __future__ import annotations

import stat
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.errors import LinkError

#: The generated dialect module; use its MAV_* constants and message classes.
dialect = mavlink2
MavlinkMessage = Any
"""A decoded pymavlink message object (``mavlink2.MAVLink_*_message``)."""

_STX_V2 = 0xFD
_STX_V1 = 0xFE
_HEADER_V2 = 10
_HEADER_V1 = 6
_SIGNATURE_LEN = 13
_IFLAG_SIGNED = 0x01
#: Largest possible MAVLink 2 frame (header + 255 payload + CRC + signature).
MAX_FRAME_LEN = _HEADER_V2 + 255 + 2 + _SIGNATURE_LEN
#: Signing timestamps count 10 us ticks since 2015-01-01 00:00 UTC.
_SIGNING_EPOCH_UNIX_S = 1420070400


@dataclass
class ParseCounters:
    """What the parser saw: every byte is either in a delivered frame or counted as a problem."""

    bytes_in: int = 0
    frames_ok: int = 0
    garbage_bytes: int = 0
    bad_crc: int = 0
    truncated: int = 0
    unknown_id: int = 0
    malformed: int = 0
    unsigned_rejected: int = 0
    #: Unsigned messages let through while signing (``require_signed`` false, or ``accept_unsigned``).
    unsigned_accepted: int = 0
    bad_signature: int = 0
    #: Well-framed messages of ids nobody reads (MavlinkCodec's ``wanted``), skipped without decoding.
    skipped: int = 0
    #: Latest-wins messages skipped undecoded because a newer one of the same id came in the same batch.
    superseded: int = 0
    by_name: Counter[str] = field(default_factory=Counter)

    def as_dict(self) -> dict[str, int]:
        """Return the counters as plain integers (for status output)."""
        return {
            "bytes_in": self.bytes_in,
            "frames_ok": self.frames_ok,
            "garbage_bytes": self.garbage_bytes,
            "bad_crc": self.bad_crc,
            "truncated": self.truncated,
            "unknown_id": self.unknown_id,
            "malformed": self.malformed,
            "unsigned_rejected": self.unsigned_rejected,
            "unsigned_accepted": self.unsigned_accepted,
            "bad_signature": self.bad_signature,
            "skipped": self.skipped,
            "superseded": self.superseded,
        }


def load_signing_key(path: Path) -> bytes:
    """Return the 32-byte signing key in ``path``; LinkError if missing, malformed or world-readable."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise LinkError(f"signing key file {path}: no such file") from None
    except OSError as exc:
        raise LinkError(f"signing key file {path}: cannot read: {exc.strerror}") from None
    except ValueError:  # a NUL byte in the path
        raise LinkError(f"signing key file {str(path)!r}: not a valid path") from None
    if not stat.S_ISREG(st.st_mode):
        raise LinkError(f"signing key file {path}: not a regular file")
    if st.st_mode & (stat.S_IROTH | stat.S_IWOTH):
        raise LinkError(
            f"signing key file {path}: mode {stat.S_IMODE(st.st_mode):04o} lets every user read it; "
            f"run chmod 600 {path}"
        )
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise LinkError(f"signing key file {path}: cannot read: {exc.strerror}") from None
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(raw) == 32:
        return raw
    raise LinkError(
        f"signing key file {path}: expected 32 raw bytes or 64 hex characters, got {len(raw)} bytes"
    )


def signing_timestamp_now(unix_s: float | None = None) -> int:
    """Return the MAVLink signing timestamp (10 us ticks since 2015-01-01) for a Unix time."""
    t = time.time() if unix_s is None else unix_s
    return max(0, int((t - _SIGNING_EPOCH_UNIX_S) * 100_000))


class MavlinkCodec:
    """MAVLink 2 encoder/decoder for one link end (one system/component id, one optional signing key)."""

    def __init__(
        self,
        system_id: int,
        component_id: int,
        *,
        signing_key: bytes | None = None,
        link_id: int = 0,
        accept_unsigned: frozenset[int] = frozenset(),
        require_signed: bool = True,
        wanted: frozenset[int] | None = None,
    ) -> None:
        #: Message ids to decode (None: all); others are skipped unparsed and counted (``skipped``): decoding
        #: is most of the receive path's cost, and PX4 streams many messages a companion never reads.
        self.wanted = wanted
        self._mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav.robust_parsing = True
        self._buf = bytearray()
        self.counters = ParseCounters()
        self.frames_out = 0
        self.signing = signing_key is not None
        if signing_key is not None:
            if len(signing_key) != 32:
                raise LinkError(f"signing key: expected 32 bytes, got {len(signing_key)}")
            s = self._mav.signing
            s.secret_key = signing_key
            s.link_id = link_id
            s.timestamp = signing_timestamp_now()
            s.sign_outgoing = True
            # Unsigned frames are refused unless their id is listed (the spec allows e.g. RADIO_STATUS) or
            # the link does not require signing (an autopilot that cannot sign, on a link trusted anyway).
            counters = self.counters

            def allow_unsigned(_mav: object, msg_id: int) -> bool:
                if require_signed and msg_id not in accept_unsigned:
                    return False
                counters.unsigned_accepted += 1
                return True

            s.allow_unsigned_callback = allow_unsigned

    @property
    def system_id(self) -> int:
        """Return the MAVLink system id this codec sends as."""
        sysid: int = self._mav.srcSystem
        return sysid

    @property
    def component_id(self) -> int:
        """Return the MAVLink component id this codec sends as."""
        compid: int = self._mav.srcComponent
        return compid

    @property
    def mav(self) -> Any:
        """Return pymavlink's MAVLink object (its ``*_encode`` builders make messages for :meth:`pack`)."""
        return self._mav

    # --- outgoing ------------------------------------------------------------------------------------

    def pack(self, msg: MavlinkMessage) -> bytes:
        """Return the wire bytes of ``msg`` (MAVLink 2, signed when a key is set); advances the sequence."""
        buf: bytes = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.frames_out += 1
        return buf

    # --- incoming ------------------------------------------------------------------------------------

    def feed_latest(self, datagrams: list[bytes], latest_only: frozenset[int]) -> list[MavlinkMessage]:
        """Return the messages of a batch of datagrams (everything that waited in the socket), in order,
        decoding of each id in ``latest_only`` only its newest frame (the others are counted as superseded).

        A receive path that fell behind must not work through its backlog of stale telemetry: only the
        newest attitude is worth its decode, while every COMMAND_ACK still counts.
        """
        headers = [_frame_headers(d) for d in datagrams]
        newest: dict[int, tuple[int, int]] = {}
        for di, frames in enumerate(headers):
            for offset, msg_id in frames:
                if msg_id in latest_only:
                    newest[msg_id] = (di, offset)
        out: list[MavlinkMessage] = []
        for di, data in enumerate(datagrams):
            stale = {
                offset
                for offset, msg_id in headers[di]
                if msg_id in latest_only and newest[msg_id] != (di, offset)
            }
            out += self.feed(data, datagram=True, superseded=stale)
        return out

    def feed(
        self, data: bytes, *, datagram: bool = False, superseded: set[int] | None = None
    ) -> list[MavlinkMessage]:
        """Return the messages completed by ``data``.

        ``datagram=True`` (UDP) treats ``data`` as self-contained: a frame cut off at its end is counted
        as truncated and dropped instead of waiting for more bytes (the next datagram starts afresh).
        ``superseded``: offsets in ``data`` (a datagram) of frames to skip undecoded (see feed_latest).
        """
        self.counters.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[MavlinkMessage] = []
        pos = 0
        n = len(buf)
        c = self.counters
        while pos < n:
            i2 = buf.find(b"\xfd", pos)
            i1 = buf.find(b"\xfe", pos)
            if i2 < 0 and i1 < 0:
                c.garbage_bytes += n - pos
                pos = n
                break
            i = i1 if i2 < 0 else i2 if i1 < 0 else min(i1, i2)
            c.garbage_bytes += i - pos
            pos = i
            if buf[i] == _STX_V2:
                if n - i < 3:
                    break
                plen, incompat = buf[i + 1], buf[i + 2]
                if incompat & ~_IFLAG_SIGNED:
                    # No MAVLink 2 frame sets unknown incompatibility flags: not a frame start.
                    c.garbage_bytes += 1
                    pos = i + 1
                    continue
                total = _HEADER_V2 + plen + 2 + (_SIGNATURE_LEN if incompat & _IFLAG_SIGNED else 0)
            else:
                if n - i < 2:
                    break
                total = _HEADER_V1 + buf[i + 1] + 2
            if n - i < total:
                break
            stale = superseded is not None and i in superseded
            msg = _SUPERSEDED if stale else self._decode(bytearray(buf[i : i + total]))
            if msg is _UNKNOWN or msg is _SKIPPED or msg is _SUPERSEDED:
                if msg is _UNKNOWN:
                    c.unknown_id += 1
                elif msg is _SKIPPED:
                    c.skipped += 1
                else:
                    c.superseded += 1
                end = i + total
                # Trust the claimed length only when it lands on the next frame start (or the end).
                pos = end if end == n or buf[end] in (_STX_V1, _STX_V2) else i + 1
            elif msg is None:
                pos = i + 1
            else:
                out.append(msg)
                pos = i + total
        if pos < n and datagram:
            c.truncated += 1
            pos = n
        del buf[:pos]
        if len(buf) > MAX_FRAME_LEN:
            # Cannot happen with a correct length check; keeps memory bounded whatever arrives.
            c.garbage_bytes += len(buf)
            buf.clear()
        return out

    def _decode(self, frame: bytearray) -> MavlinkMessage | None:
        c = self.counters
        signed = frame[0] == _STX_V2 and bool(frame[2] & _IFLAG_SIGNED)
        msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16) if frame[0] == _STX_V2 else frame[5]
        if msg_id not in mavlink2.mavlink_map:
            return _UNKNOWN
        if self.wanted is not None and msg_id not in self.wanted:
            return _SKIPPED
        try:
            msg = self._mav.decode(frame)
        except mavlink2.MAVError as exc:
            reason = exc.message
            if "CRC" in reason:
                c.bad_crc += 1
            elif "signature" in reason:
                if signed:
                    c.bad_signature += 1
                else:
                    c.unsigned_rejected += 1
            else:
                c.malformed += 1
            return None
        except Exception:  # pymavlink raises struct/index errors on some malformed payloads
            c.malformed += 1
            return None
        c.frames_ok += 1
        c.by_name[msg.get_type()] += 1
        return msg

    def reset(self) -> None:
        """Forget any partial frame (e.g. after a serial reconnect)."""
        if self._buf:
            self.counters.truncated += 1
        self._buf.clear()


class _Unknown:
    pass


_UNKNOWN: Any = _Unknown()
_SKIPPED: Any = _Unknown()
_SUPERSEDED: Any = _Unknown()


def _frame_headers(data: bytes) -> list[tuple[int, int]]:
    """Return (offset, message id) of the frames a datagram appears to hold, by their headers alone.

    No CRC is checked: this only chooses which frames are worth decoding; the decoder still checks every
    frame it decodes, and a frame skipped here is skipped only if the real framing finds it at that offset.
    """
    out: list[tuple[int, int]] = []
    pos, n = 0, len(data)
    while pos + _HEADER_V1 <= n:
        stx = data[pos]
        if stx == _STX_V2 and pos + _HEADER_V2 <= n:
            plen, incompat = data[pos + 1], data[pos + 2]
            msg_id = data[pos + 7] | (data[pos + 8] << 8) | (data[pos + 9] << 16)
            total = _HEADER_V2 + plen + 2 + (_SIGNATURE_LEN if incompat & _IFLAG_SIGNED else 0)
        elif stx == _STX_V1:
            msg_id = data[pos + 5]
            total = _HEADER_V1 + data[pos + 1] + 2
        else:
            break  # not where a frame starts: leave the rest to the real parser
        out.append((pos, msg_id))
        pos += total
    return out
