"""The sans-IO codec: frames in and out, bad bytes counted never raised, signing, key files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.errors import LinkError
from companion.link.codec import MAX_FRAME_LEN, MavlinkCodec, dialect, load_signing_key

KEY = bytes(range(32))


def heartbeat_frame(codec: MavlinkCodec) -> bytes:
    return codec.pack(dialect.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))


def attitude_frame(codec: MavlinkCodec, ms: int = 1234) -> bytes:
    return codec.pack(dialect.MAVLink_attitude_message(ms, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03))


def test_that_a_packed_message_decodes_to_the_same_fields() -> None:
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(255, 190)
    (msg,) = rx.feed(attitude_frame(tx))
    assert msg.get_type() == "ATTITUDE"
    assert (msg.time_boot_ms, msg.get_srcSystem(), msg.get_srcComponent()) == (1234, 1, 1)
    assert msg.roll == pytest.approx(0.1) and msg.yawspeed == pytest.approx(0.03)
    assert rx.counters.frames_ok == 1 and rx.counters.by_name["ATTITUDE"] == 1


def test_that_frames_are_mavlink_2_and_the_sequence_advances() -> None:
    tx = MavlinkCodec(1, 1)
    a, b = heartbeat_frame(tx), heartbeat_frame(tx)
    assert a[0] == 0xFD and b[0] == 0xFD
    assert (b[4] - a[4]) % 256 == 1


def test_that_a_frame_split_across_stream_reads_is_reassembled() -> None:
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 1)
    frame = attitude_frame(tx)
    out = []
    for i in range(len(frame)):
        out += rx.feed(frame[i : i + 1])
    assert len(out) == 1 and rx.counters.truncated == 0


def test_that_a_datagram_cut_short_is_counted_as_truncated_and_the_next_one_still_decodes() -> None:
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 1)
    frame = attitude_frame(tx)
    assert rx.feed(frame[:-3], datagram=True) == []
    assert rx.counters.truncated == 1
    assert len(rx.feed(attitude_frame(tx), datagram=True)) == 1


def test_that_a_wrong_crc_is_counted_and_the_parser_resynchronises_on_the_next_frame() -> None:
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 1)
    bad = bytearray(attitude_frame(tx))
    bad[12] ^= 0xFF
    good = heartbeat_frame(tx)
    out = rx.feed(bytes(bad) + good)
    assert [m.get_type() for m in out] == ["HEARTBEAT"]
    assert rx.counters.bad_crc == 1


def test_that_an_unknown_message_id_is_counted_not_delivered() -> None:
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 1)
    frame = bytearray(heartbeat_frame(tx))
    frame[7], frame[8], frame[9] = 0x34, 0x12, 0x7F  # msgid 0x7F1234: in no dialect
    out = rx.feed(bytes(frame) + heartbeat_frame(tx))
    assert [m.get_type() for m in out] == ["HEARTBEAT"]
    assert rx.counters.unknown_id == 1


def test_that_garbage_between_frames_is_counted_and_skipped() -> None:
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 1)
    out = rx.feed(b"hello" + heartbeat_frame(tx) + b"\x00\x01\x02" + heartbeat_frame(tx))
    assert len(out) == 2
    assert rx.counters.garbage_bytes == 8


@given(st.binary(max_size=2000))
def test_that_random_bytes_never_raise_and_the_buffer_stays_bounded(data: bytes) -> None:
    rx = MavlinkCodec(2, 1)
    for datagram in (False, True):
        for i in range(0, len(data), 97):
            rx.feed(data[i : i + 97], datagram=datagram)
        assert len(rx._buf) <= MAX_FRAME_LEN
    c = rx.counters
    assert min(c.as_dict().values()) >= 0
    assert c.bytes_in == 2 * len(data)


@given(st.binary(max_size=600).filter(lambda b: b"\xfd" not in b and b"\xfe" not in b), st.integers(0, 2**31))
def test_that_a_valid_frame_after_garbage_is_always_found(garbage: bytes, ms: int) -> None:
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 1)
    out = rx.feed(garbage + attitude_frame(tx, ms))
    assert [m.time_boot_ms for m in out] == [ms]


@given(st.binary(min_size=1, max_size=400), st.integers(0, 2**31))
def test_that_a_valid_datagram_decodes_whatever_came_in_the_datagram_before(garbage: bytes, ms: int) -> None:
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 1)
    rx.feed(garbage, datagram=True)
    out = rx.feed(attitude_frame(tx, ms), datagram=True)
    assert [m.time_boot_ms for m in out] == [ms]


@given(st.integers(0, 200), st.integers(0, 255))
def test_that_any_single_byte_corruption_is_dropped_and_counted(position: int, flip: int) -> None:
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 1)
    frame = bytearray(attitude_frame(tx))
    i = position % len(frame)
    frame[i] ^= flip or 0x55
    before = rx.counters.as_dict()
    out = rx.feed(bytes(frame), datagram=True)
    assert out == []
    after = rx.counters.as_dict()
    assert any(after[k] > before[k] for k in after if k not in ("bytes_in", "frames_ok"))


def test_that_signed_frames_are_accepted_and_unsigned_ones_refused_with_a_key() -> None:
    signed_tx = MavlinkCodec(1, 1, signing_key=KEY)
    plain_tx = MavlinkCodec(1, 2)
    rx = MavlinkCodec(2, 1, signing_key=KEY)
    frame = attitude_frame(signed_tx)
    assert frame[2] & 0x01 and len(frame) == len(attitude_frame(plain_tx)) + 13
    assert len(rx.feed(frame, datagram=True)) == 1
    assert rx.feed(attitude_frame(plain_tx), datagram=True) == []
    assert rx.counters.unsigned_rejected == 1


def test_that_a_frame_signed_with_another_key_is_refused() -> None:
    rx = MavlinkCodec(2, 1, signing_key=KEY)
    other = MavlinkCodec(1, 1, signing_key=bytes(32))
    assert rx.feed(attitude_frame(other), datagram=True) == []
    assert rx.counters.bad_signature == 1


def test_that_a_replayed_signed_frame_is_refused() -> None:
    tx, rx = MavlinkCodec(1, 1, signing_key=KEY), MavlinkCodec(2, 1, signing_key=KEY)
    frame = attitude_frame(tx)
    assert len(rx.feed(frame, datagram=True)) == 1
    assert rx.feed(frame, datagram=True) == []


def test_that_a_codec_without_a_key_still_reads_signed_frames() -> None:
    tx, rx = MavlinkCodec(1, 1, signing_key=KEY), MavlinkCodec(2, 1)
    assert len(rx.feed(attitude_frame(tx), datagram=True)) == 1


def test_that_key_files_are_read_as_hex_or_raw(tmp_path: Path) -> None:
    hex_file = tmp_path / "k.hex"
    hex_file.write_text(KEY.hex() + "\n")
    hex_file.chmod(0o600)
    raw_file = tmp_path / "k.bin"
    raw_file.write_bytes(KEY)
    raw_file.chmod(0o600)
    assert load_signing_key(hex_file) == KEY == load_signing_key(raw_file)


def test_that_a_world_readable_key_file_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "k.hex"
    f.write_text(KEY.hex())
    f.chmod(0o644)
    with pytest.raises(LinkError, match=r"mode 0644 lets every user read it"):
        load_signing_key(f)


@pytest.mark.parametrize("content", [b"short", b"z" * 64, b"\x00" * 31])
def test_that_a_malformed_key_file_is_refused_naming_the_file(tmp_path: Path, content: bytes) -> None:
    f = tmp_path / "k"
    f.write_bytes(content)
    f.chmod(0o600)
    with pytest.raises(LinkError, match=str(f)):
        load_signing_key(f)


def test_that_a_missing_key_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(LinkError, match="no such file"):
        load_signing_key(tmp_path / "nope")


def test_that_pack_and_parse_are_inverse_for_random_attitudes() -> None:
    rng = np.random.default_rng(3)
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 1)
    values = rng.uniform(-3, 3, (50, 6)).astype(np.float32)
    data = b"".join(
        tx.pack(dialect.MAVLink_attitude_message(i, *map(float, v))) for i, v in enumerate(values)
    )
    out = rx.feed(data)
    got = np.array([[m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed] for m in out])
    assert np.array_equal(got.astype(np.float32), values)


def test_that_messages_nobody_reads_are_skipped_unparsed_and_the_read_ones_still_arrive() -> None:
    tx = MavlinkCodec(1, 1)
    wanted = frozenset({dialect.MAVLINK_MSG_ID_ATTITUDE})
    rx = MavlinkCodec(1, 191, wanted=wanted)
    # PX4 packs several messages into one datagram: skipped ones must not swallow the ones behind them.
    odometry = dialect.MAVLink_local_position_ned_message(5, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3)
    datagram = tx.pack(odometry) + attitude_frame(tx, 7) + tx.pack(odometry) + attitude_frame(tx, 8)
    out = rx.feed(datagram, datagram=True)
    assert [m.time_boot_ms for m in out] == [7, 8]
    assert rx.counters.skipped == 2 and rx.counters.frames_ok == 2
    assert rx.counters.garbage_bytes == 0 and rx.counters.truncated == 0


def test_that_a_connection_asks_for_the_streams_it_reads_and_stops_the_ones_it_does_not() -> None:
    from companion.config import load_config
    from companion.link.mavlink_link import stream_requests

    config = load_config().link
    requests = stream_requests(config)
    assert requests[:2] == [
        (dialect.MAVLINK_MSG_ID_ATTITUDE, 50.0),
        (dialect.MAVLINK_MSG_ID_HIGHRES_IMU, 50.0),
    ]
    stopped = {msg_id for msg_id, rate in requests if rate == 0.0}
    assert (
        dialect.MAVLINK_MSG_ID_ODOMETRY in stopped and dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION in stopped
    )
    # The attitude message in use is never stopped, even when the stop list names it.
    quat = load_config(overrides=["link.attitude_message=ATTITUDE_QUATERNION"]).link
    q_requests = stream_requests(quat)
    assert q_requests[0] == (dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50.0)
    assert (dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 0.0) not in q_requests


def test_that_a_stop_list_naming_an_unknown_or_needed_message_is_refused_naming_the_entry() -> None:
    from companion.config import load_config
    from companion.errors import ConfigError

    with pytest.raises(ConfigError, match=r"stop_streams\[1\]: 'NOT_A_MESSAGE'"):
        load_config(overrides=["link.stop_streams=[ODOMETRY, NOT_A_MESSAGE]"])
    with pytest.raises(ConfigError, match=r"stop_streams\[0\]: HEARTBEAT is read by the daemon"):
        load_config(overrides=["link.stop_streams=[HEARTBEAT]"])
