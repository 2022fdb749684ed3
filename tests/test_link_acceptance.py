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
from companion.errors import LinkError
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


def _signing_key(tmp_path: Path) -> Path:
    """Return a fresh 32-byte signing key file (hex, mode 600, as the daemon requires)."""
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(os.urandom(32).hex())
    key_file.chmod(0o600)
    return key_file


@pytest.mark.asyncio
async def test_that_with_signing_on_unsigned_setpoints_are_refused_and_signed_ones_accepted(
    tmp_path: Path,
) -> None:
    key_file = _signing_key(tmp_path)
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
async def test_that_signing_against_an_autopilot_that_does_not_sign_says_so_and_refuses_or_goes_on(
    tmp_path: Path,
) -> None:
    # PX4 v1.16 has no MAVLink signing: a daemon with a key must neither hang silently nor fly unprotected
    # without saying so. The embedded vehicle without a key stands in for it.
    key_file = _signing_key(tmp_path)
    with vehicle_sim() as (_sim, port):
        strict = MavlinkLink(link_config(port, f"signing.key_file={key_file}"))
        async with running(strict):
            with pytest.raises(LinkError, match=r"unsigned messages refused \(link.signing.require: true\)"):
                await strict.wait_connected(1.5)
        assert strict.codec.counters.unsigned_rejected > 0 and strict.codec.counters.unsigned_accepted == 0
        trusting = MavlinkLink(link_config(port, f"signing.key_file={key_file}", "signing.require=false"))
        async with running(trusting):
            await trusting.wait_connected(5.0)
            await wait_standby(trusting)
            assert await trusting.arm() is CommandResult.ACCEPTED  # ours are signed; it reads them anyway
        assert (
            trusting.codec.counters.unsigned_accepted > 0 and trusting.codec.counters.unsigned_rejected == 0
        )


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
    yaw_enu_rad = math.radians(30.0)  # 60 deg in NED
    # Away from the origin on every axis, so that a swapped axis or a flipped sign cannot read as right.
    start = {"start_position_m": (1.3, -2.1, 0.0), "start_yaw_deg": 30.0, "com_obl_rc_act": 5}
    with vehicle_sim(truth_remote_port=truth_port, **start) as (sim, port):
        # stall_action none: when the setpoints stop, PX4's own offboard loss holds the vehicle where it is.
        link = MavlinkLink(link_config(port, "stall_action=none"))
        climb = AttitudeThrustCommand(0.0, 0.0, 0.0, yaw_enu_rad, 0.0)
        async with running(link):
            await link.wait_connected(5.0)
            await wait_preflight(sim)
            assert await link.arm() is CommandResult.ACCEPTED
            await stream(link, 1.1, 0.6, climb)
            for _ in range(3):  # a host stall can break the pre-stream PX4 wants: stream on, ask again
                if (offboard := await link.request_offboard()) is CommandResult.ACCEPTED:
                    break
                await stream(link, 1.1, 0.6, climb)
            assert offboard is CommandResult.ACCEPTED
            for _ in range(50):  # climb to ~1 m (SIH's ground holds it until the thrust beats its weight)
                await stream(link, 0.1, 0.6, climb)
                if sim.snapshot().position_ned_m[2] < -0.8:
                    break
        # No more setpoints: after COM_OF_LOSS_T PX4 holds (COM_OBL_RC_ACT 5: AUTO.LOITER) where the vehicle
        # got to (the default, Position, descends without sticks).
        assert await wait_for(lambda: sim.snapshot().mode_name == "AUTO.LOITER", 5.0)
        assert await wait_for(lambda: float(np.linalg.norm(sim.snapshot().velocity_ned_m_s)) < 0.02, 15.0)
        snap = sim.snapshot()
        assert snap.mode_name == "AUTO.LOITER" and np.all(np.abs(snap.position_ned_m) > 0.5), snap
        for rate in (25.0, 100.0):
            cfg = load_config(
                overrides=[f"link.truth.listen=udpin:127.0.0.1:{truth_port}", f"link.truth.rate_hz={rate}"]
            ).link.truth
            rx = TruthReceiver(cfg)
            async with running(rx):
                assert await wait_for(lambda rx=rx: rx.received > 0, 3.0)
                if rate != 25.0:
                    assert await wait_for(lambda rx=rx: rx.rate_request_result is not None, 3.0)
                    assert rx.rate_request_result is CommandResult.ACCEPTED
                n0, before, t0 = rx.received, sim.snapshot(), time.monotonic()
                await asyncio.sleep(1.0)
                count, after, wall_s = rx.received - n0, sim.snapshot(), time.monotonic() - t0
            # The vehicle runs at the rate asked for and sends one truth message per pass of its loop at most:
            # a loop starved of CPU (another process on the core) makes fewer passes than its physics steps,
            # so the count is judged against what it could send, from its own step counters. The receiver
            # shares this process (and its GIL) with the vehicle's thread: a starved one reads late, hence
            # the wide lower margin (at 25 Hz instead of 100, 25 received is still under it).
            assert sim.server.vehicle.truth_interval_s == pytest.approx(1.0 / rate)
            sim_s = after.t_s - before.t_s
            catch_up = after.counters["catch_up_steps"] - before.counters["catch_up_steps"]
            passes = sim_s * sim.server.config.physics_rate_hz - catch_up
            could = min(rate * sim_s, passes)
            assert 0.4 * could - 2 <= count <= 1.3 * rate * wall_s + 2, (rate, count, could, passes)
            gt = rx.truth.peek()
            assert gt is not None and gt.time_usec == 0
            north, east, down = sim.snapshot().position_ned_m
            # ENU from NED, written out here rather than taken from companion.frames: x east, y north, z up.
            assert np.allclose(gt.position_m, [east, north, -down], atol=0.02), (gt.position_m, snap)
            w, x, y, z = gt.attitude_wxyz
            yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
            assert abs(math.remainder(yaw - yaw_enu_rad, math.tau)) < math.radians(1.0), math.degrees(yaw)
            assert abs(math.remainder(snap.euler_frd_ned_rad[2] - math.radians(60.0), math.tau)) < 0.02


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
