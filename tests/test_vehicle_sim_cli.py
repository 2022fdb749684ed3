"""``companion vehicle-sim`` and ``configs/sitl.yaml``."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from link_helpers import free_udp_port

from companion.config import load_config
from companion.sim.vehicle import udp_port_holders

ROOT = Path(__file__).resolve().parents[1]


def test_that_vehicle_sim_runs_until_sigint_and_exits_0() -> None:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "vehicle-sim",
            "--scenario",
            "sih-quad",
            "--port",
            "0",
            "--companion-port",
            str(free_udp_port()),
            "--sim-set",
            "truth_port=0",
            "--sim-set",
            f"truth_remote_port={free_udp_port()}",
        ],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        t0 = time.monotonic()
        line = ""
        while "MAVLink on udp" not in line and time.monotonic() - t0 < 20:
            line = proc.stderr.readline() if proc.stderr else ""
        assert "scenario sih-quad" in line
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stderr:
            proc.stderr.close()


def _vehicle_sim(port: int, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "vehicle-sim",
            "--scenario",
            "sih-quad",
            "--port",
            str(port),
            "--companion-port",
            str(free_udp_port()),
            "--sim-set",
            "truth_port=0",
            "--sim-set",
            f"truth_remote_port={free_udp_port()}",
            *extra,
        ],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_banner(proc: subprocess.Popen[str], timeout_s: float = 30.0) -> str:
    t0 = time.monotonic()
    line = ""
    while "MAVLink on udp" not in line and time.monotonic() - t0 < timeout_s:
        line = proc.stderr.readline() if proc.stderr else ""
        if not line and proc.poll() is not None:
            break
    return line


def test_that_vehicle_sim_on_a_taken_udp_port_names_the_port_and_its_holder_and_exits_1() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        proc = _vehicle_sim(port)
        try:
            _, err = proc.communicate(timeout=60)  # it used to hang here for ever
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 1, err
    assert f"UDP port {port} on 127.0.0.1" in err and "already in use" in err
    assert f"held by pid {os.getpid()} (" in err  # this test process holds it
    assert "Traceback" not in err


def test_that_vehicle_sim_ends_at_once_on_sigterm_and_on_sigint_and_exits_0() -> None:
    for sig in (signal.SIGTERM, signal.SIGINT):
        proc = _vehicle_sim(0)
        try:
            assert "scenario sih-quad" in _wait_for_banner(proc)
            proc.send_signal(sig)
            assert proc.wait(timeout=10) == 0, sig
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if proc.stderr:
                proc.stderr.close()


def test_that_the_port_holder_is_found_from_proc_net_udp() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        holders = udp_port_holders(port)
    assert len(holders) == 1 and holders[0].startswith(f"pid {os.getpid()} (")
    assert udp_port_holders(port) == []  # closed: nobody holds it


def test_that_a_bad_vehicle_sim_option_exits_2_naming_it() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "companion.cli", "vehicle-sim", "--sim-set", "com_obl_rc_act=9"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert proc.returncode == 2 and "com_obl_rc_act" in proc.stderr and "Traceback" not in proc.stderr


def test_that_the_sitl_config_describes_px4_sih_quad() -> None:
    c = load_config(ROOT / "configs" / "sitl.yaml")
    assert (c.vehicle.mass_kg, c.vehicle.hover_thrust, c.vehicle.drag_n_per_m_s) == (1.0, 0.49, 1.0)
    assert c.vehicle.attitude.time_constant_s == (0.085,) * 3 and c.vehicle.attitude.delay_s == 0.05
    assert c.link.connection == "udpin:127.0.0.1:14540" and c.link.truth.enabled
