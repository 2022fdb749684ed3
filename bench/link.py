"""Per-message cost of the MAVLink link: SET_ATTITUDE_TARGET pack + send, ATTITUDE parse, both backends.

pymavlink backend: ``MavlinkLink.send_setpoint`` (ENU -> NED quaternion, pack, asyncio UDP ``sendto`` to a
loopback socket) and ``codec.feed`` + conversion to an ``AttitudeSample`` per ATTITUDE frame.
MAVSDK backend: ``Offboard.set_attitude`` into a ``raw://`` connection (MAVSDK packs and hands the bytes
to a Python callback, no socket), and ATTITUDE frames pushed with ``pass_received_raw_bytes`` until the
telemetry callback fires (``parse``: the call, in which MAVSDK parses; ``to_python_callback``: until the
Python callback runs on MAVSDK's callback thread, one frame at a time).
"""

from __future__ import annotations

import asyncio
import socket
import statistics
import threading
import time

from bench.timing import median_call_us
from companion.config import load_config
from companion.control.command import AttitudeThrustCommand
from companion.link.codec import MavlinkCodec, dialect
from companion.link.mavlink_link import MavlinkLink
from companion.link.telemetry import attitude_from_attitude
from companion.link.transport import parse_connection
from companion.link.udp import UdpTransport

COMMAND = AttitudeThrustCommand(t_s=0.0, roll_rad=0.02, pitch_rad=-0.03, yaw_rad=0.1, thrust_n=9.0)


def _pymavlink() -> dict[str, float]:
    out: dict[str, float] = {}
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    port = sink.getsockname()[1]

    async def main() -> None:
        config = load_config(overrides=[f"link.connection=udpout:127.0.0.1:{port}"]).link
        transport = UdpTransport(parse_connection(config.connection))
        await transport.open(lambda data: None)
        link = MavlinkLink(config, transport=transport)
        codec = MavlinkCodec(1, 191)
        msg = dialect.MAVLink_set_attitude_target_message(
            0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5
        )
        out["pymavlink_set_attitude_target_pack_us"] = median_call_us(lambda: codec.pack(msg))

        def send() -> None:
            link.send_setpoint(COMMAND, 0.5)
            try:
                while True:
                    sink.recv(512)
            except BlockingIOError:
                pass

        out["pymavlink_send_setpoint_udp_us"] = median_call_us(send)
        transport.close()

    asyncio.run(main())
    sink.close()
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(1, 191)
    frame = tx.pack(dialect.MAVLink_attitude_message(1000, 0.01, 0.02, 0.3, 0.1, 0.2, 0.3))

    def parse() -> None:
        for m in rx.feed(frame, datagram=True):
            attitude_from_attitude(m, 0.0)

    out["pymavlink_attitude_parse_us"] = median_call_us(parse)
    return out


def _mavsdk() -> dict[str, float]:
    try:
        from mavsdk import Configuration, Mavsdk
        from mavsdk.plugins.offboard import Attitude, Offboard
        from mavsdk.plugins.telemetry import Telemetry
    except ImportError:
        return {}
    sdk = Mavsdk(Configuration.create_manual(1, 191, False))
    sent = [0]
    sdk.subscribe_raw_bytes_to_be_sent(lambda data: sent.__setitem__(0, sent[0] + 1))
    sdk.add_any_connection("raw://")
    vehicle = MavlinkCodec(1, 1)
    heartbeat = vehicle.pack(
        dialect.MAVLink_heartbeat_message(
            dialect.MAV_TYPE_QUADROTOR,
            dialect.MAV_AUTOPILOT_PX4,
            dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            0,
            3,
            3,
        )
    )
    found: list[object] = []
    done = threading.Event()

    def on_system(system: object) -> None:
        found.append(system)
        done.set()

    handle = sdk.first_autopilot_async(5.0, on_system)
    t0 = time.monotonic()
    while not done.is_set() and time.monotonic() - t0 < 5.0:
        sdk.pass_received_raw_bytes(heartbeat)
        done.wait(0.1)
    sdk.cancel_first_autopilot(handle)
    if not found or found[0] is None:
        sdk.destroy()
        return {}
    system = found[0]
    offboard = Offboard(system)
    telemetry = Telemetry(system)
    attitude = Attitude(1.0, -2.0, 5.0, 0.5)
    out = {"mavsdk_set_attitude_raw_us": median_call_us(lambda: offboard.set_attitude(attitude))}
    arrived = threading.Event()
    telemetry.subscribe_attitude_euler(lambda e, _u: arrived.set())
    frames = iter(
        [
            vehicle.pack(dialect.MAVLink_attitude_message(i, 0.01, 0.02, 0.3, 0.1, 0.2, 0.3))
            for i in range(5000)
        ]
    )
    # MAVSDK parses inside pass_received_raw_bytes and queues the Python callback for its callback thread.
    out["mavsdk_attitude_parse_us"] = median_call_us(
        lambda: sdk.pass_received_raw_bytes(next(frames)), repeats=1500, warmup=100
    )
    latencies = []
    for i in range(200):
        arrived.clear()
        frame = vehicle.pack(dialect.MAVLink_attitude_message(10000 + i, 0.01, 0.02, 0.3, 0.1, 0.2, 0.3))
        t0 = time.perf_counter()
        sdk.pass_received_raw_bytes(frame)
        if arrived.wait(0.2):
            latencies.append((time.perf_counter() - t0) * 1e6)
        time.sleep(0.002)
    if latencies:
        out["mavsdk_attitude_to_python_callback_us"] = statistics.median(latencies)
    sdk.destroy()
    return out


def run() -> dict[str, float]:
    """Return microseconds per message for both backends (medians)."""
    return {**_pymavlink(), **_mavsdk()}
