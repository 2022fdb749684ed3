"""The MAVSDK backend: telemetry read through from MAVSDK, stamped with the vehicle's own time, and streams
configured as the pymavlink backend does (real MAVSDK against the vehicle-sim over loopback UDP, real time).

Counts and percentiles with wide margins, not single timings: the VM stalls up to ~0.1 s.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from link_helpers import free_udp_port, link_config, sih_quad_scenario, vehicle_sim

from companion.daemon.clock import VehicleClock
from companion.link import create_link, px4, running
from companion.link.codec import dialect
from companion.link.mavlink_link import stream_requests
from companion.link.mavsdk_link import ReadThroughMailbox, command_long_json, result_of_ack
from companion.link.px4 import CommandResult
from companion.sim.vehicle import VehicleSimConfig, VehicleSimServer, VehicleSimThread

pytest.importorskip("mavsdk", reason="the mavsdk backend needs the optional mavsdk package")

ROOT = Path(__file__).resolve().parents[1]


def busy_python(seconds: float) -> None:
    """Hold the GIL in pure Python for ``seconds`` (as the daemon's tick and detector do to other threads)."""
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        sum(i * i for i in range(100))


@contextmanager
def vehicle_sim_process() -> Iterator[int]:
    """Run ``companion vehicle-sim`` in a process of its own (as PX4 is); yield the companion's port."""
    port = free_udp_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion.cli", "vehicle-sim", "--scenario", "sih-quad", "--port", "0",
         "--companion-port", str(port), "--sim-set", "truth_enabled=false"],
        cwd=ROOT, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        t_end = time.monotonic() + 30.0
        line = ""
        while "MAVLink on udp" not in line and time.monotonic() < t_end and proc.poll() is None:
            line = proc.stderr.readline() if proc.stderr else ""
        assert "MAVLink on udp" in line, "vehicle-sim did not start"
        yield port
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if proc.stderr:
            proc.stderr.close()


@pytest.mark.asyncio
@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
async def test_that_a_busy_loop_gets_attitude_about_one_stream_period_old_from_either_backend(
    backend: str,
) -> None:
    # The daemon's thread spends much of each 10 ms tick in Python. The newest attitude a tick gets must
    # lag the vehicle by what the 50 Hz stream itself leaves (0-20 ms) plus the transport, whichever
    # thread received it (pymavlink: the event loop; MAVSDK: its own, read through at the tick).
    with vehicle_sim_process() as port:
        seen: list[tuple[float, float]] = []  # (vehicle time, when the link saw it)
        link = create_link(
            link_config(port, f"backend={backend}"),
            time_observer=lambda v: seen.append((v, time.monotonic())),
        )
        async with running(link):
            await link.wait_connected(10.0)
            await asyncio.sleep(1.5)  # the 50 Hz rate request is answered
            seen.clear()
            newest: list[tuple[float, float]] = []  # (tick, vehicle time of the newest sample seen by then)
            taken = 0
            t_end = time.monotonic() + 4.0
            while time.monotonic() < t_end:
                taken += link.attitude.take() is not None
                if seen:
                    newest.append((time.monotonic(), seen[-1][0]))
                busy_python(0.005)
                await asyncio.sleep(0.005)
    stamps = {v for v, _ in seen}
    assert taken >= 0.8 * len(stamps), f"{backend}: {taken} samples taken of {len(stamps)} seen"
    # The vehicle-sim's clock runs at wall rate: the least delayed sample gives its offset.
    offset_s = min(arrival - v for v, arrival in seen)
    lag_ms = 1000.0 * np.array([tick - (v + offset_s) for tick, v in newest])
    assert np.median(lag_ms) <= 40.0, f"{backend}: median lag {np.median(lag_ms):.1f} ms"
    assert np.percentile(lag_ms, 90) <= 100.0, f"{backend}: p90 lag {np.percentile(lag_ms, 90):.1f} ms"


@pytest.mark.asyncio
@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
async def test_that_the_daemon_clock_follows_a_vehicle_clock_that_runs_ten_percent_fast(backend: str) -> None:
    # PX4 SITL's SIH runs on its own clock (0.86-1.12x wall time measured): the daemon's vehicle clock must
    # be fed the vehicle's timestamps by either backend.
    t0 = time.monotonic()
    port = free_udp_port()
    config = VehicleSimConfig(port=0, companion_port=port, truth_enabled=False)
    sim = VehicleSimThread(sih_quad_scenario(), config)
    sim.server = VehicleSimServer(
        sih_quad_scenario(), config, clock=lambda: t0 + 1.1 * (time.monotonic() - t0)
    )
    with sim:
        clock = VehicleClock()
        link = create_link(link_config(port, f"backend={backend}"), clock.now, clock.observe)
        async with running(link):
            await link.wait_connected(10.0)
            ages_s = []
            t_end = time.monotonic() + 6.0
            while time.monotonic() < t_end:
                sample = link.attitude.take()
                if sample is not None:
                    ages_s.append(clock.now() - sample.t_s)
                await asyncio.sleep(0.01)
    assert clock.model.ready
    assert clock.model.rate == pytest.approx(1.1, abs=0.03), f"{backend}: fitted rate {clock.model.rate:.3f}"
    assert min(ages_s) >= -0.011  # never from the future (the tolerance of the link's check)


@pytest.mark.asyncio
async def test_that_the_mavsdk_backend_asks_for_the_pymavlink_backends_streams_and_records_the_answers() -> (
    None
):
    with vehicle_sim() as (_, port):
        config = link_config(port, "backend=mavsdk", "imu_rate_hz=25")
        link = create_link(config)
        async with running(link):
            await link.wait_connected(10.0)
            wanted = {msg_id for msg_id, _ in stream_requests(config)}
            t_end = time.monotonic() + 10.0
            while set(link.stream_results) != wanted and time.monotonic() < t_end:  # type: ignore[attr-defined]
                await asyncio.sleep(0.05)
            counters = link.counters()
    assert set(link.stream_results) == wanted  # type: ignore[attr-defined]
    assert counters["streams_configured"] == len(wanted) and counters["streams_refused"] == 0


def test_that_a_command_long_for_mavlink_direct_carries_every_parameter_and_the_target() -> None:
    cmd = px4.set_message_interval_command(dialect.MAVLINK_MSG_ID_ATTITUDE, 50.0)
    fields = json.loads(command_long_json(cmd, 1, 1))
    assert fields["command"] == dialect.MAV_CMD_SET_MESSAGE_INTERVAL
    assert (fields["target_system"], fields["target_component"], fields["confirmation"]) == (1, 1, 0)
    assert [fields[f"param{i}"] for i in range(1, 8)] == [30.0, 20000.0, 0.0, 0.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("fields_json", "result"),
    [
        ('{"command": 511, "result": 0}', CommandResult.ACCEPTED),
        ('{"command": 511, "result": 4}', CommandResult.FAILED),
        ('{"command": 511, "result": 3}', CommandResult.UNSUPPORTED),
        ('{"command": 511, "result": 77}', CommandResult.FAILED),
        ('{"command": 511}', CommandResult.FAILED),
        ("", CommandResult.FAILED),
    ],
)
def test_that_a_mavlink_direct_ack_becomes_its_command_result(
    fields_json: str, result: CommandResult
) -> None:
    assert result_of_ack(fields_json) is result


def test_that_a_read_through_mailbox_reads_its_source_before_it_is_taken_or_peeked() -> None:
    source = iter(range(1, 100))
    box: ReadThroughMailbox[int] = ReadThroughMailbox("attitude", lambda: box.put(next(source)))
    assert box.take() == 1
    assert box.peek() == 2 and box.take() == 3  # a peek reads too, and leaves the value unread
    box._refresh = lambda: None  # the source has nothing new
    assert box.take() is None and box.peek() == 3
    assert box.puts == 3 and box.drops == 1
