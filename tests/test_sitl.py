"""``companion sitl`` without PX4: the build and port checks, the config it flies, how outcomes are named.

The flights on a real PX4 build are in ``test_px4_sitl.py`` (marker ``px4``).
"""

from __future__ import annotations

import fcntl
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from daemon_harness import ROOT

from companion.commands.sitl import parse_px4_params
from companion.errors import CompanionError, ConfigError
from companion.sim.px4 import (
    BUILD_ENV,
    PX4_PORTS,
    Px4Build,
    Px4Process,
    check_ports_free,
    instance_lock_holder,
    lock_holder,
    process_cpu_s,
    sitl_config,
    sitl_ports,
    udp_port_holder,
)
from companion.sim.session import ending_transition


def _fake_build(root: Path, *, px4: bool = True, rcs: bool = True, airframe: bool = True) -> Path:
    """Write a directory shaped like build/px4_sitl_default (without PX4 in it) and return it."""
    (root / "bin").mkdir(parents=True)
    if px4:
        exe = root / "bin" / "px4"
        exe.write_text("#!/bin/sh\nexit 0\n")
        exe.chmod(0o755)
    init = root / "etc" / "init.d-posix"
    (init / "airframes").mkdir(parents=True)
    if rcs:
        (init / "rcS").write_text("")
    if airframe:
        (init / "airframes" / "10040_sihsim_quadx").write_text("")
    return root


def test_that_a_complete_build_directory_is_accepted_from_the_flag_or_the_environment(tmp_path: Path) -> None:
    root = _fake_build(tmp_path / "build")
    assert Px4Build.locate(root, {}).px4 == root.resolve() / "bin" / "px4"
    assert Px4Build.locate(None, {BUILD_ENV: str(root)}).etc == root.resolve() / "etc"


def test_that_a_px4_checkout_is_taken_for_its_sitl_build(tmp_path: Path) -> None:
    build = _fake_build(tmp_path / "PX4-Autopilot" / "build" / "px4_sitl_default")
    assert Px4Build.locate(tmp_path / "PX4-Autopilot", {}).root == build.resolve()


@pytest.mark.parametrize(
    ("missing", "named"),
    [("px4", "bin/px4 is missing"), ("rcs", "etc/init.d-posix/rcS is missing"), ("airframe", "10040_*")],
)
def test_that_an_incomplete_build_directory_is_refused_naming_what_is_missing(
    tmp_path: Path, missing: str, named: str
) -> None:
    root = _fake_build(tmp_path / "build", **{missing: False})
    with pytest.raises(CompanionError, match=r"^PX4 build ") as info:
        Px4Build.locate(root, {})
    assert named in str(info.value)


def test_that_no_build_at_all_is_refused_naming_the_flag_and_the_variable(tmp_path: Path) -> None:
    with pytest.raises(CompanionError, match=f"--px4 BUILD_DIR or set {BUILD_ENV}"):
        Px4Build.locate(None, {})
    with pytest.raises(CompanionError, match="no such directory"):
        Px4Build.locate(tmp_path / "nope", {})


def test_that_a_non_executable_px4_is_refused(tmp_path: Path) -> None:
    root = _fake_build(tmp_path / "build")
    (root / "bin" / "px4").chmod(0o644)
    if os.access(root / "bin" / "px4", os.X_OK):  # root may execute anything with an x bit... or not
        pytest.skip("this user can execute a file without its x bits")
    with pytest.raises(CompanionError, match="not executable"):
        Px4Build.locate(root, {})


def test_that_a_taken_port_is_named_with_its_holder() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        assert udp_port_holder(port) == f"pid {os.getpid()} ({Path('/proc/self/comm').read_text().strip()})"
        with pytest.raises(
            CompanionError, match=f"UDP port {port} \\(the test's port\\) is taken by pid {os.getpid()}"
        ):
            check_ports_free({port: "the test's port"})
    check_ports_free({port: "the test's port"})  # released: free again


def test_that_the_holder_of_a_px4_style_instance_lock_is_named(tmp_path: Path) -> None:
    path = tmp_path / "px4_lock-0"
    assert lock_holder(path) is None  # no file
    with path.open("w") as f:
        assert lock_holder(path) is None  # a file nobody locked (a PX4 that was killed leaves one)
        fcntl.lockf(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # what PX4's main.cpp does (F_SETLK, F_WRLCK)
        assert lock_holder(path) == f"pid {os.getpid()}"
    assert instance_lock_holder(987) is None


def test_that_the_sitl_config_is_configs_sitl_yaml_with_the_run_dir_and_the_users_overrides(
    tmp_path: Path,
) -> None:
    config = sitl_config(None, ["control.law=paper"], run_dir=tmp_path, log_dir=tmp_path / "logs", seed=7)
    assert config.daemon.clock == "vehicle"  # from configs/sitl.yaml
    assert config.vehicle.mass_kg == 1.0
    assert config.daemon.control_socket == str(tmp_path / "control.sock")
    assert config.daemon.log_dir == str(tmp_path / "logs")
    assert config.camera.socket == str(tmp_path / "camera.sock")
    assert config.camera.synthetic.seed == 7
    assert config.control.law == "paper"
    ports = sitl_ports(config)
    # PX4's, the daemon's link, the camera's SIH truth port and the daemon's truth relay (configs/sitl.yaml)
    assert set(PX4_PORTS) <= set(ports) and {14540, 19410, 19411} <= set(ports)


def test_that_a_link_px4_never_sends_to_is_refused_naming_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"link\.connection: .*14540.*udpin:127\.0\.0\.1:14541"):
        sitl_config(None, ["link.connection=udpin:127.0.0.1:14541"], run_dir=tmp_path, log_dir=None, seed=0)
    with pytest.raises(
        ConfigError, match=r"link\.truth\.listen: the camera process owns SIH's truth port 19410"
    ):
        sitl_config(None, ["link.truth.listen=udpin:127.0.0.1:19410"], run_dir=tmp_path, log_dir=None, seed=0)


def test_that_px4_parameters_are_parsed_and_a_malformed_one_is_refused() -> None:
    assert parse_px4_params(["com_rcl_except=4", "EKF2_EV_CTRL=15"]) == {
        "COM_RCL_EXCEPT": "4",
        "EKF2_EV_CTRL": "15",
    }
    for bad in ("COM_RCL_EXCEPT", "=4", "A B=1", "X="):
        with pytest.raises(ConfigError, match="--px4-param"):
            parse_px4_params([bad])


def test_that_the_transition_that_ended_a_flight_is_named_and_a_completed_route_has_none() -> None:
    normal = [
        {"event": "engaging -> takeoff: OFFBOARD engaged"},
        {"event": "takeoff -> route: at the route's start"},
        {"event": "route -> landing: route complete"},
        {"event": "landing -> done: landed and disarmed"},
    ]
    assert ending_transition(normal) is None
    failed = [
        *normal[:2],
        {"event": "lift-off: disturbance estimate restarted"},
        {"event": "route -> landing: failsafe (estimator unhealthy): land"},
        {"event": "landing -> done: landed and disarmed"},
    ]
    assert ending_transition(failed) == "route -> landing: failsafe (estimator unhealthy): land"
    engage = [{"event": "engaging -> ready: estimator not ready (position sigma 0.242 m > 0.15)"}]
    assert ending_transition(engage) == engage[0]["event"]
    assert ending_transition([{"event": "engaging -> failsafe: link lost: PX4's own failsafe acts"}]) == (
        "engaging -> failsafe: link lost: PX4's own failsafe acts"
    )


def test_that_companion_sitl_without_a_build_exits_1_with_one_line(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != BUILD_ENV}
    proc = subprocess.run(
        [sys.executable, "-m", "companion.cli", "sitl", "--px4", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=60,
    )
    assert proc.returncode == 1
    assert proc.stderr.strip() == f"companion: error: PX4 build {tmp_path}: bin/px4 is missing " + (
        "(expected a build/px4_sitl_default directory: make px4_sitl_default)"
    )


def test_that_the_baseline_paces_its_reference_by_the_vehicle_clock_despite_a_growing_receive_backlog() -> (
    None
):
    from bench.px4 import sim_rate

    rng = np.random.default_rng(3)
    vehicle_s = np.arange(0.0, 20.0, 0.01)  # ATTITUDE at 100 Hz on a clock running 1.07x wall time
    local_s = 500.0 + vehicle_s / 1.07
    # Transport jitter, plus a receiver that falls 40 % behind for 8 s and then catches up.
    delay = rng.exponential(0.003, len(vehicle_s)) + np.clip(0.4 * (local_s - 505.0), 0.0, None) * (
        local_s < 513
    )
    pairs = list(zip(vehicle_s, local_s + delay, strict=True))
    assert sim_rate(pairs) == pytest.approx(1.07, abs=0.002)
    slope = np.polyfit(local_s + delay, vehicle_s, 1)[0]
    assert abs(slope - 1.07) > 0.05  # what a least-squares fit over every sample would have made of it


def _script_build(root: Path, body: str) -> Px4Build:
    """Return a build whose bin/px4 is the shell script ``body`` (a stand-in for PX4's console behaviour)."""
    _fake_build(root)
    (root / "bin" / "px4").write_text("#!/bin/sh\n" + body)
    return Px4Build.locate(root, {})


def test_that_px4_exiting_before_it_is_ready_is_reported_with_its_last_output(tmp_path: Path) -> None:
    build = _script_build(
        tmp_path / "build", 'echo "ERROR [px4] Startup script returned with return value: 256"\nexit 3\n'
    )
    px4 = Px4Process(build, tmp_path / "work")
    px4.start(tmp_path / "console.log")
    with pytest.raises(
        CompanionError, match=r"PX4 exited \(code 3\) before it was ready for takeoff"
    ) as info:
        px4.wait_ready(10.0)
    assert "Startup script returned with return value: 256" in str(info.value)
    assert px4.stop() == 3


def test_that_a_px4_that_never_gets_ready_times_out_with_its_last_output_and_is_stopped(
    tmp_path: Path,
) -> None:
    build = _script_build(
        tmp_path / "build",
        'echo "WARN  [health_and_arming_checks] Preflight Fail: ekf2 missing data"\nexec sleep 60\n',
    )
    px4 = Px4Process(build, tmp_path / "work")
    px4.start(tmp_path / "console.log")
    with pytest.raises(CompanionError, match="PX4 was not ready for takeoff within 1 s") as info:
        px4.wait_ready(1.0)
    assert "Preflight Fail: ekf2 missing data" in str(info.value)
    assert px4.stop(timeout_s=5.0) is not None and not px4.alive()  # SIGINT ends sleep


def test_that_a_ready_px4_gets_its_environment_and_arguments_and_its_ulog_path_is_found(
    tmp_path: Path,
) -> None:
    body = (
        'echo "args $*"\n'
        'echo "env $PX4_SYS_AUTOSTART $PX4_SIM_MODEL $PX4_SIM_SPEED_FACTOR $PX4_PARAM_COM_RCL_EXCEPT"\n'
        'echo "INFO  [logger] Opened full log file: ./log/2026-12-17/12_36_34.ulg"\n'
        'printf "INFO  [commander] \\033[32mReady for takeoff!\\033[0m\\n"\nexec sleep 60\n'
    )
    build = _script_build(tmp_path / "build", body)
    work = tmp_path / "work"
    px4 = Px4Process(build, work, speed_factor=1.2, params={"COM_RCL_EXCEPT": "4"})
    px4.start(tmp_path / "console.log")
    px4.wait_ready(10.0)
    cpu_s = process_cpu_s(px4.proc)
    assert cpu_s is not None and 0.0 <= cpu_s < 5.0  # a shell that printed four lines and sleeps
    px4.stop()
    assert process_cpu_s(px4.proc) is None  # gone
    console = (tmp_path / "console.log").read_text()
    assert f"args -d -i 0 -w {work} {build.etc}" in console
    assert "env 10040 sihsim_quadx 1.2 4" in console
    assert px4.ulog_path == work / "log" / "2026-12-17" / "12_36_34.ulg"
