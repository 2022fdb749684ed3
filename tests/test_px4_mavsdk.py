"""The MAVSDK backend against a real PX4 SITL build (v1.16, SIH quad, headless; marker ``px4``).

They need ``COMPANION_PX4_BUILD``: a PX4-Autopilot ``build/px4_sitl_default`` directory (``bin/px4``,
``etc/``). Without one they are skipped, never passed. Each test starts its own PX4 (it answers only the
first peer on each port) from a fresh working directory, on PX4 SITL's fixed UDP ports (14580 -> 14540,
18570, 19450, ...): on a shared machine run them in private network and mount namespaces (PX4 also locks
/tmp/px4_lock-0)::

    unshare -n -m bash -c 'ip link set lo up; mount --make-rprivate /; mount -t tmpfs tmpfs /tmp; \\
        COMPANION_PX4_BUILD=.../build/px4_sitl_default .venv/bin/pytest -m px4 tests/test_px4_mavsdk.py'
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from companion.config import LinkConfig, load_config
from companion.control.command import AttitudeThrustCommand
from companion.daemon.clock import VehicleClock
from companion.link import CommandResult, Link, create_link, px4, running
from companion.link.codec import dialect

pytestmark = [pytest.mark.px4, pytest.mark.slow]
pytest.importorskip("mavsdk", reason="the mavsdk backend needs the optional mavsdk package")

BUILD_ENV = "COMPANION_PX4_BUILD"
#: What PX4 SITL binds (offboard/API link, GCS link, SIH truth) and what the companion binds.
PX4_PORTS = (14580, 18570, 19450)
COMPANION_PORT = 14540
LEVEL = AttitudeThrustCommand(t_s=0.0, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0, thrust_n=0.0)


def _build() -> Path:
    """Return the PX4 build named by $COMPANION_PX4_BUILD; skip (saying why) without a usable one."""
    text = os.environ.get(BUILD_ENV, "")
    if not text:
        pytest.skip(f"{BUILD_ENV} is not set: no PX4 SITL build to run against")
    root = Path(text).expanduser()
    if (
        not (root / "bin" / "px4").is_file()
        and (root / "build" / "px4_sitl_default" / "bin" / "px4").is_file()
    ):
        root = root / "build" / "px4_sitl_default"
    for need in ("bin/px4", "etc/init.d-posix/rcS"):
        if not (root / need).is_file():
            pytest.skip(f"{BUILD_ENV}={text} is not a PX4 SITL build: {need} is missing")
    return root


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@pytest.fixture
def px4_sitl(tmp_path: Path) -> Iterator[Path]:
    """Start PX4 SITL (SIH quad 10040) in a fresh working directory; yield its console log once ready."""
    build = _build()
    taken = [p for p in (*PX4_PORTS, COMPANION_PORT) if not _port_free(p)]
    assert not taken, f"UDP ports {taken} are taken: run in a private network namespace (module docstring)"
    work = tmp_path / "px4"
    work.mkdir()
    console = tmp_path / "px4-console.log"
    env = {
        **os.environ,
        "PX4_SYS_AUTOSTART": "10040",
        "PX4_SIMULATOR": "sihsim",
        "PX4_SIM_MODEL": "sihsim_quadx",
        "PX4_SIM_SPEED_FACTOR": "1.08",  # at 1.0 SIH runs ~8 % slower than wall time
    }
    with console.open("w") as out:
        proc = subprocess.Popen(
            [str(build / "bin" / "px4"), "-d", "-i", "0", "-w", str(work), str(build / "etc")],
            cwd=work, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )  # fmt: skip
    try:
        t_end = time.monotonic() + 60.0
        while "Ready for takeoff" not in console.read_text(errors="replace"):
            assert proc.poll() is None, f"PX4 exited ({proc.returncode}):\n{console.read_text()[-2000:]}"
            assert time.monotonic() < t_end, f"PX4 not ready in 60 s:\n{console.read_text()[-2000:]}"
            time.sleep(0.2)
        yield console
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def mavsdk_config(*overrides: str) -> LinkConfig:
    """Return configs/sitl.yaml's link section with the MAVSDK backend."""
    root = Path(__file__).resolve().parents[1]
    config = load_config(root / "configs" / "sitl.yaml", ["link.backend=mavsdk", *overrides])
    return config.link


async def wait_for(predicate: object, timeout_s: float) -> bool:
    """Poll ``predicate()`` every 20 ms; return whether it became true within ``timeout_s``."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if predicate():  # type: ignore[operator]
            return True
        await asyncio.sleep(0.02)
    return bool(predicate())  # type: ignore[operator]


async def stream(link: Link, seconds: float, thrust: float) -> None:
    """Send level setpoints at 100 Hz on absolute deadlines for ``seconds``."""
    t0 = time.monotonic()
    for k in range(1, round(seconds * 100) + 1):
        link.send_setpoint(LEVEL, thrust)
        await asyncio.sleep(max(0.0, t0 + 0.01 * k - time.monotonic()))


@pytest.mark.asyncio
async def test_that_px4s_attitude_reaches_the_mavsdk_backend_at_the_asked_rate_on_sihs_clock(
    px4_sitl: Path,
) -> None:
    config = mavsdk_config()
    clock = VehicleClock()
    stamps: list[float] = []

    def observe(vehicle_s: float) -> None:
        stamps.append(vehicle_s)
        clock.observe(vehicle_s)

    link = create_link(config, clock.now, observe)
    async with running(link):
        await link.wait_connected(30.0)
        results = link.stream_results  # type: ignore[attr-defined]
        assert await wait_for(lambda: len(results) >= 2, 15.0)
        await asyncio.sleep(1.0)
        stamps.clear()
        ages_s: list[float] = []
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end:
            sample = link.attitude.take()
            if sample is not None:
                ages_s.append(clock.now() - sample.t_s)
            await asyncio.sleep(0.01)
        counters = link.counters()
    assert results[dialect.MAVLINK_MSG_ID_ATTITUDE] is CommandResult.ACCEPTED
    assert results[dialect.MAVLINK_MSG_ID_HIGHRES_IMU] is CommandResult.ACCEPTED
    distinct = np.unique(stamps)
    rate_hz = (len(distinct) - 1) / (distinct[-1] - distinct[0])  # on SIH's clock
    assert 45.0 <= rate_hz <= 55.0, f"{rate_hz:.1f} Hz of ATTITUDE, asked for {config.attitude_rate_hz}"
    assert len(ages_s) >= 0.8 * len(distinct), f"{len(ages_s)} samples taken of {len(distinct)} sent"
    assert np.median(ages_s) <= 0.03, f"median attitude age {np.median(ages_s) * 1000:.1f} ms"
    # SIH runs on its own clock (0.86-1.12x wall time measured): the daemon clock follows it.
    assert clock.model.ready and 0.8 <= clock.model.rate <= 1.25, clock.model.rate
    assert counters["telemetry_rejected"] == 0


@pytest.mark.asyncio
async def test_that_px4_engages_offboard_for_the_mavsdk_backend_and_its_watchdog_lands_a_stall(
    px4_sitl: Path,
) -> None:
    link = create_link(mavsdk_config())
    async with running(link):
        await link.wait_connected(30.0)
        armed = CommandResult.FAILED
        t_end = time.monotonic() + 20.0  # PX4 refuses to arm until its preflight checks pass
        while armed is not CommandResult.ACCEPTED and time.monotonic() < t_end:
            armed = await link.arm()
            if armed is not CommandResult.ACCEPTED:
                await asyncio.sleep(0.5)
        assert armed is CommandResult.ACCEPTED
        await stream(link, 1.2, 0.3)  # below hover thrust (0.49): it stays on the ground
        assert await link.request_offboard() is CommandResult.ACCEPTED
        await stream(link, 1.0, 0.3)
        assert link.vehicle_status().mode == px4.OFFBOARD
        # The controller stalls; MAVSDK keeps re-sending its last setpoint at 20 Hz, so PX4 alone would stay
        # in OFFBOARD. The link's watchdog commands LAND after setpoint_timeout_s (0.3 s).
        assert await wait_for(lambda: link.vehicle_status().mode == px4.AUTO_LAND, 3.0)
        assert link.counters()["watchdog_lands"] == 1
