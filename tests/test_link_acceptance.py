"""Acceptance of the link and the vehicle-sim over loopback UDP, in real time (each test starts its vehicle).

Counts, not timings, are asserted (the VM stalls up to ~0.1 s); margins are wide where real time matters.
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
from link_helpers import free_udp_port, link_config, vehicle_sim

from companion.config import load_config
from companion.control.command import AttitudeThrustCommand
from companion.link import CommandResult, create_link, px4, running
from companion.link.codec import MavlinkCodec, dialect
from companion.link.mavlink_link import MavlinkLink
from companion.link.serial import SerialTransport
from companion.link.truth import TruthReceiver
from companion.sim.vehicle import VehicleSimThread

LEVEL = AttitudeThrustCommand(t_s=0.0, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0, thrust_n=0.0)


async def stream(link: object, seconds: float, thrust: float, command: AttitudeThrustCommand = LEVEL) -> None:
    """Send setpoints at 100 Hz on absolute deadlines for ``seconds``."""
    t0 = time.monotonic()
    k = 0
    while True:
        k += 1
        due = t0 + 0.01 * k
        if due - t0 > seconds:
            return
        link.send_setpoint(command, thrust)  # type: ignore[attr-defined]
        await asyncio.sleep(max(0.0, due - time.monotonic()))


async def wait_for(predicate: object, timeout_s: float) -> bool:
    """Poll ``predicate()`` every 20 ms; return whether it became true within ``timeout_s``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if predicate():  # type: ignore[operator]
            return True
        await asyncio.sleep(0.02)
    return bool(predicate())  # type: ignore[operator]


async def wait_standby(link: object, timeout_s: float = 10.0) -> None:
    """Wait until the vehicle says MAV_STATE_STANDBY: PX4 refuses to arm before its preflight checks pass."""
    standby = int(dialect.MAV_STATE_STANDBY)
    assert await wait_for(lambda: link.vehicle_status().system_status == standby, timeout_s)  # type: ignore[attr-defined]


async def wait_preflight(sim: VehicleSimThread) -> None:
    """Wait until the vehicle's preflight checks pass (for clients that cannot see MAV_STATE)."""
    ready_s = sim.server.config.preflight_ready_s
    assert await wait_for(lambda: sim.snapshot().t_s > ready_s + 0.1, ready_s + 10.0)


@pytest.mark.asyncio
async def test_that_mavsdks_own_offboard_example_arms_sets_one_attitude_and_starts_offboard() -> None:
    # MAVSDK-Python's examples/offboard_attitude.py: arm, one set_attitude, offboard.start() - which PX4
    # accepts (the setpoint is younger than COM_OF_LOSS_T; measured on SITL: started in 2 ms).
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync

    with vehicle_sim() as (sim, port):
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await sdk.first_autopilot(10.0)
            assert system is not None
            await wait_preflight(sim)
            action, offboard = ActionAsync(system), OffboardAsync(system)
            await action.arm()
            await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
            await offboard.start()  # raised OffboardError(COMMAND_DENIED) while a pre-stream was demanded
            await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.6))
            assert await wait_for(lambda: sim.snapshot().position_ned_m[2] < -0.3, 5.0)  # climbs
            snap = sim.snapshot()
            assert snap.mode_name == "OFFBOARD" and snap.armed
            assert await offboard.is_active()
        finally:
            sdk.destroy()


@pytest.mark.asyncio
async def test_that_a_real_mavsdk_client_flies_the_vehicle_and_losing_it_triggers_offboard_loss() -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.autopilot import Autopilot
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync

    with vehicle_sim() as (sim, port):
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(10.0)
        assert system is not None
        assert await system.autopilot_type() == Autopilot.PX4
        action, offboard = ActionAsync(system), OffboardAsync(system)
        await wait_preflight(sim)
        await action.arm()
        await offboard.set_attitude(Attitude(0.0, 0.0, 90.0, 0.6))  # facing east, climbing thrust
        await asyncio.sleep(1.2)  # MAVSDK re-sends it at 20 Hz: the companion's pre-stream
        await offboard.start()
        assert await wait_for(lambda: sim.snapshot().position_ned_m[2] < -0.5, 5.0)  # climbs (NED z < 0)
        snap = sim.snapshot()
        assert snap.mode_name == "OFFBOARD" and snap.armed
        sdk.destroy()  # the client dies: no more setpoints
        assert await wait_for(lambda: sim.snapshot().mode_name != "OFFBOARD", 3.0)
        snap = sim.snapshot()
        assert snap.mode_name == "POSCTL"  # COM_OBL_RC_ACT 0 (Position), flown without sticks (SITL: POSCTL)
        assert snap.failsafe_events[-1] == "offboard loss -> POSCTL"


@pytest.mark.asyncio
async def test_that_offboard_is_refused_without_a_fresh_setpoint_despite_px4s_first_accepted_ack() -> None:
    with vehicle_sim() as (sim, port):
        link = MavlinkLink(link_config(port))
        async with running(link):
            await link.wait_connected(5.0)
            assert await link.request_offboard() is CommandResult.ACCEPTED  # disarmed: PX4 takes any mode
            assert await link.arm() is CommandResult.TEMPORARILY_REJECTED  # booting, then no signal for it
            assert await link.set_mode(px4.AUTO_LOITER) is CommandResult.ACCEPTED
            await wait_standby(link)
            assert await link.arm() is CommandResult.ACCEPTED
            # PX4 acknowledges DO_SET_MODE twice: ACCEPTED from its mavlink receiver, then the commander's
            # TEMPORARILY_REJECTED; the link reports the commander's.
            assert await link.request_offboard() is CommandResult.TEMPORARILY_REJECTED
            await stream(link, 0.05, 0.3)
            assert await link.request_offboard() is CommandResult.ACCEPTED
            assert sim.snapshot().mode_name == "OFFBOARD"


@pytest.mark.asyncio
@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
async def test_that_the_vehicle_receives_at_least_99_percent_of_100_hz_setpoints_for_10_s(
    backend: str,
) -> None:
    with vehicle_sim() as (sim, port):
        link = create_link(link_config(port, f"backend={backend}"))
        async with running(link):
            await link.wait_connected(10.0)
            n = 1000
            thrusts = 0.30 + 1e-4 * np.arange(n)  # each setpoint distinct, so MAVSDK's re-sends do not count
            t0 = time.monotonic()
            for k in range(n):
                link.send_setpoint(LEVEL, float(thrusts[k]))
                await asyncio.sleep(max(0.0, t0 + 0.01 * (k + 1) - time.monotonic()))
            await asyncio.sleep(0.3)
        received = set(np.float32(sim.server.setpoint_thrusts()))
        arrived = sum(1 for t in np.float32(thrusts) if t in received)
        assert arrived >= 0.99 * n, f"{backend}: {arrived} of {n} setpoints arrived"


@pytest.mark.asyncio
async def test_that_a_commanded_east_tilt_in_enu_moves_the_ned_vehicle_east() -> None:
    with vehicle_sim() as (sim, port):
        link = MavlinkLink(link_config(port))
        async with running(link):
            await link.wait_connected(5.0)
            await wait_standby(link)
            assert await link.arm() is CommandResult.ACCEPTED
            await stream(link, 1.1, 0.6)
            assert await link.request_offboard() is CommandResult.ACCEPTED
            await stream(link, 0.8, 0.6)  # lift off level
            start = sim.snapshot().position_ned_m
            tilt_east = AttitudeThrustCommand(
                0.0, 0.0, math.radians(8.0), 0.0, 0.0
            )  # +pitch FLU: thrust to +x
            await stream(link, 1.2, 0.52, tilt_east)
            moved = sim.snapshot().position_ned_m - start
            assert moved[1] > 0.3  # NED y is east
            assert abs(moved[0]) < 0.1 * moved[1]  # and hardly any north
            # The link's own watchdog lands when the controller stops (before PX4's 1 s offboard loss).
            assert await wait_for(lambda: sim.snapshot().mode_name == "AUTO.LAND", 2.0)
            assert link.counters()["watchdog_lands"] == 1
            assert not any("offboard loss" in e for e in sim.snapshot().failsafe_events)


@pytest.mark.asyncio
async def test_that_with_signing_on_unsigned_setpoints_are_refused_and_signed_ones_accepted(
    tmp_path: Path,
) -> None:
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(os.urandom(32).hex())
    key_file.chmod(0o600)
    with vehicle_sim(signing_key_file=str(key_file)) as (sim, port):
        unsigned = MavlinkLink(link_config(port, "command_timeout_s=0.2", "command_retries=1"))
        async with running(unsigned):
            await unsigned.wait_connected(5.0)  # the vehicle's signed heartbeats are readable without a key
            await stream(unsigned, 1.2, 0.3)
            assert await unsigned.request_offboard() is CommandResult.TIMEOUT  # refused: no ACK at all
        snap = sim.snapshot()
        assert snap.setpoints_received == 0 and snap.counters["parse_unsigned_rejected"] >= 100
        signed = MavlinkLink(link_config(port, f"signing.key_file={key_file}"))
        async with running(signed):
            await signed.wait_connected(5.0)
            await stream(signed, 1.2, 0.3)
            assert await signed.request_offboard() is CommandResult.ACCEPTED
        assert sim.snapshot().setpoints_received >= 100


@pytest.mark.asyncio
@pytest.mark.parametrize("stall_action", ["land", "none"])
async def test_that_the_mavsdk_backend_lands_a_stalled_controller_that_mavsdk_would_hide(
    stall_action: str,
) -> None:
    with vehicle_sim() as (sim, port):
        link = create_link(link_config(port, "backend=mavsdk", f"stall_action={stall_action}"))
        async with running(link):
            await link.wait_connected(10.0)
            await wait_preflight(sim)
            assert await link.arm() is CommandResult.ACCEPTED
            await stream(link, 1.2, 0.6)
            assert await link.request_offboard() is CommandResult.ACCEPTED
            await stream(link, 0.6, 0.6)
            # The controller stalls here; MAVSDK keeps re-sending its last setpoint at 20 Hz.
            await asyncio.sleep(2.0)
            snap = sim.snapshot()
        assert not any("offboard loss" in e for e in snap.failsafe_events)  # PX4 never saw the stall
        if stall_action == "land":
            assert snap.mode_name == "AUTO.LAND"
        else:
            assert snap.mode_name == "OFFBOARD"  # the hazard the watchdog exists for


@pytest.mark.asyncio
async def test_that_losing_the_vehicle_is_detected_from_missing_heartbeats() -> None:
    with vehicle_sim() as (sim, port):
        link = MavlinkLink(link_config(port, "link_timeout_s=0.5"))
        async with running(link):
            assert (await link.wait_connected(5.0)).connected
            sim.stop()
            assert await wait_for(lambda: not link.vehicle_status().connected, 3.0)
            assert link.counters()["link_losses"] == 1


@pytest.mark.asyncio
async def test_that_the_truth_channel_is_sihs_and_a_rate_request_raises_it() -> None:
    truth_port = free_udp_port()
    with vehicle_sim(truth_remote_port=truth_port) as (sim, _):
        for rate, lo, hi in ((25.0, 15, 35), (100.0, 60, 130)):
            cfg = load_config(
                overrides=[f"link.truth.listen=udpin:127.0.0.1:{truth_port}", f"link.truth.rate_hz={rate}"]
            ).link.truth
            rx = TruthReceiver(cfg)
            async with running(rx):
                assert await wait_for(lambda rx=rx: rx.received > 0, 3.0)
                if rate != 25.0:
                    assert await wait_for(lambda rx=rx: rx.rate_request_result is not None, 3.0)
                    assert rx.rate_request_result is CommandResult.ACCEPTED
                n0 = rx.received
                await asyncio.sleep(1.0)
                count = rx.received - n0
            assert lo <= count <= hi, (rate, count)
            gt = rx.truth.peek()
            assert gt is not None and gt.time_usec == 0
            snap = sim.snapshot()
            # Decoded with SIH's float32 origin (the default), the resting vehicle reads where it is.
            expected_enu = [snap.position_ned_m[1], snap.position_ned_m[0], 0.0]
            assert np.allclose(gt.position_m, expected_enu, atol=0.02)


@pytest.mark.asyncio
async def test_that_the_serial_transport_carries_mavlink_both_ways_over_a_pty() -> None:
    master, slave = os.openpty()
    try:
        transport = SerialTransport(os.ttyname(slave), 921600)
        got = bytearray()
        await transport.open(got.extend)
        tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 1)
        frame = tx.pack(dialect.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
        os.write(master, frame[:7])
        os.write(master, frame[7:])
        assert await wait_for(lambda: len(got) >= len(frame), 2.0)
        assert [m.get_type() for m in rx.feed(bytes(got))] == ["HEARTBEAT"]
        assert transport.send(frame)
        await asyncio.sleep(0.05)
        assert os.read(master, 1024) == frame
        transport.close()
    finally:
        os.close(master)
        os.close(slave)


def test_that_the_vehicle_sim_starts_and_stops_cleanly_on_free_ports() -> None:
    with vehicle_sim() as (sim, _):
        assert isinstance(sim, VehicleSimThread) and sim.port > 0 and sim.truth_port > 0
        time.sleep(0.2)
        assert sim.snapshot().t_s > 0.1
    assert not sim._thread.is_alive()  # type: ignore[union-attr]
