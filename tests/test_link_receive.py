"""The receive path after a stall: it catches up at once on the newest telemetry, never on a backlog.

Take-offs were lost when the daemon was short of CPU: the attitude its estimator fused lagged the vehicle
by 80-860 ms (the flight logs' autopilot attitude against the truth), because the UDP socket was read one
datagram per event-loop turn and every stale sample decoded in order, with control ticks in between.
"""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from companion.config import load_config
from companion.link.codec import MavlinkCodec, dialect
from companion.link.mavlink_link import MavlinkLink


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@pytest.mark.asyncio
async def test_that_after_a_stall_the_first_turn_of_the_loop_delivers_the_newest_attitude() -> None:
    port = _free_port()
    config = load_config(overrides=[f"link.connection=udpin:127.0.0.1:{port}"]).link
    link = MavlinkLink(config, time.monotonic)
    task = asyncio.create_task(link.run())
    try:
        await asyncio.sleep(0.05)  # the socket is bound
        px4 = MavlinkCodec(1, 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            # The daemon stalls (a host stall, a starved CPU) for 0.6 s while PX4 streams as usual:
            # 100 Hz attitude, 50 Hz IMU, a heartbeat, all waiting in the socket when it wakes up.
            for k in range(60):
                frames = px4.pack(dialect.MAVLink_attitude_message(10 * k, 0.01 * k, 0.0, 0.0, 0.0, 0.0, 0.0))
                if k % 2 == 0:
                    imu = dialect.MAVLink_highres_imu_message(
                        10_000 * k, 0.0, 0.0, -9.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1013.0, 0.0, 0.0, 20.0, 0, 0
                    )
                    frames += px4.pack(imu)
                if k == 30:
                    frames += px4.pack(dialect.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3))
                sender.sendto(frames, ("127.0.0.1", port))
            time.sleep(0.1)  # blocks the event loop: nothing is read meanwhile
        decoded_before = link.codec.counters.frames_ok
        await asyncio.sleep(0)  # one turn of the loop: what the next control tick would see
        await asyncio.sleep(0)
        sample = link.attitude.take()
        assert sample is not None, "the backlog was not read in the first turns of the loop"
        assert sample.euler_rad[0] == pytest.approx(0.59, abs=1e-6), "a stale attitude reached the mailbox"
        # Of 60 attitude and 30 IMU samples only the newest of each was decoded.
        assert link.codec.counters.frames_ok - decoded_before == 3
        assert link.codec.counters.superseded == 59 + 29
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task


def test_that_lost_heartbeats_are_no_lost_link_while_the_telemetry_streams() -> None:
    # 10 % loss: two heartbeats lost in a row and a little jitter on the third made 3 s without one, while
    # the attitude streamed at 50 Hz ("link lost" at take-off in the 10 % loss flight, busy second core).
    from companion.link.telemetry import HeartbeatState

    hb = HeartbeatState()
    beat = dialect.MAVLink_heartbeat_message(2, 12, 1, 0x040000, 3, 3)
    hb.on_heartbeat(beat, 0.0)
    for k in range(1, 201):  # 4 s of 50 Hz attitude, no heartbeat
        hb.last_traffic_s = 0.02 * k
        assert not hb.check_timeout(0.02 * k, 3.0), 0.02 * k
    assert hb.connected
    # Then nothing at all: lost one timeout after the last message, as without telemetry.
    lost_at = next(4.0 + 0.02 * k for k in range(1, 400) if hb.check_timeout(4.0 + 0.02 * k, 3.0))
    assert 7.0 < lost_at <= 7.02 + 1e-9 and not hb.connected


def test_that_a_stall_of_our_own_is_not_taken_for_a_lost_link_before_the_queued_heartbeats_are_read() -> None:
    # A 2.4 s host freeze 0.9 s after PX4's last 1 Hz heartbeat: 3.3 s > link_timeout_s (3 s) when the
    # housekeeping woke, with the heartbeats of the freeze still unread in the socket (a sih-quad flight
    # landed on "link lost: PX4's own failsafe acts").
    from companion.link.telemetry import STALL_GRACE_S, HeartbeatState

    hb = HeartbeatState()
    beat = dialect.MAVLink_heartbeat_message(2, 12, 1, 0x040000, 3, 3)
    hb.on_heartbeat(beat, 0.0)
    for k in range(1, 46):  # housekeeping every 20 ms
        assert not hb.check_timeout(0.02 * k, 3.0)
    assert not hb.check_timeout(3.3, 3.0)  # the first wake after the freeze
    hb.on_heartbeat(beat, 3.31)  # read from the backlog right after
    assert not hb.check_timeout(3.32, 3.0) and hb.connected
    # A link that is really gone is still declared lost, once the grace has passed.
    t = 3.32
    while t < 3.31 + 3.0 + STALL_GRACE_S:
        t += 0.02
        if hb.check_timeout(t, 3.0):
            break
    assert not hb.connected and 6.3 < t < 6.4
    # And without a stall, exactly at the timeout.
    hb2 = HeartbeatState()
    hb2.on_heartbeat(beat, 0.0)
    lost_at = next(0.02 * k for k in range(1, 400) if hb2.check_timeout(0.02 * k, 3.0))
    assert 3.0 < lost_at <= 3.02 + 1e-9
