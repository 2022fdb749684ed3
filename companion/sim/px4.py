"""``companion sitl``: the real daemon against a real PX4 SITL build (SIH quad, headless), in real time.

1. checks the PX4 build directory (``build/px4_sitl_default``: ``bin/px4``, ``etc/``) and that the UDP ports
   PX4 and the daemon bind are free (naming the holder of a taken one);
2. starts PX4 with the SIH quad (airframe 10040) in a fresh temporary working directory, exactly as
   PX4's docs run it headless, and waits for "Ready for takeoff";
3. starts ``companion camera-sim`` on SIH's HIL_STATE_QUATERNION truth (19410; it renders the marker the
   real detector has to find and relays the truth to the daemon's ``link.truth.listen`` for the figures),
   runs the daemon in this process with ``configs/sitl.yaml`` (link on 14540, frames from the camera's
   socket) and operates it as ``companion sim`` does (:mod:`companion.sim.session`): upload, start, follow
   to the landing;
4. stops PX4 (SIGINT, then SIGKILL after a timeout), keeps its console output and its ULog in the flight
   directory, and writes the report.

PX4 facts used here are from PX4 v1.16's source: ``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink`` (ports),
``platforms/posix/src/px4/common/main.cpp`` (the ``/tmp/px4_lock-N`` instance lock),
``src/modules/commander/Commander.cpp`` ("Ready for takeoff!").
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import resource
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.config import Config, load_config
from companion.daemon.app import Daemon
from companion.errors import CompanionError, ConfigError
from companion.link.transport import parse_connection
from companion.missions import load_and_plan
from companion.sim.cpu_quota import CpuQuota
from companion.sim.realtime import CameraProcess
from companion.sim.session import Progress, SimResult, fly, write_report

ROOT = Path(__file__).resolve().parents[2]
SITL_YAML = ROOT / "configs" / "sitl.yaml"
#: Environment variable naming the PX4 build directory (``.../PX4-Autopilot/build/px4_sitl_default``).
BUILD_ENV = "COMPANION_PX4_BUILD"
#: PX4's SIH quadrotor X airframe (``etc/init.d-posix/airframes/10040_sihsim_quadx``).
SIH_AIRFRAME = "10040"
#: SIH at factor 1.0 runs ~8 % slower than wall time (``usleep`` overshoot, /work/shared/PX4_SITL.md).
DEFAULT_SPEED_FACTOR = 1.08
#: UDP ports PX4 SITL instance 0 binds (px4-rc.mavlink), with what each is.
PX4_PORTS: Mapping[int, str] = {
    18570: "PX4's GCS link",
    14580: "PX4's offboard/API link",
    14280: "PX4's payload link",
    13030: "PX4's gimbal link",
    19450: "PX4's SIH display link (truth)",
}
#: Where PX4 SITL instance 0 sends its API link and SIH's HIL_STATE_QUATERNION truth (the camera's port).
PX4_API_REMOTE_PORT = 14540
PX4_TRUTH_REMOTE_PORT = 19410
#: The truth rate the camera process asks SIH for, Hz (SIH sends 25 Hz unless asked; up to ~100 Hz).
CAMERA_TRUTH_RATE_HZ = 100.0
_READY_TEXT = "Ready for takeoff"
_BOOTED_TEXT = "Startup script returned successfully"
_ULOG_RE = re.compile(r"Opened full log file: (\S+\.ulg)")
_ANSI_RE = re.compile(r"\x1b\[[0-9;]*m")


@dataclass(frozen=True)
class Px4Build:
    """A PX4 SITL build directory: ``bin/px4`` and the ``etc/`` tree it boots from."""

    root: Path

    @property
    def px4(self) -> Path:
        """Return the PX4 executable."""
        return self.root / "bin" / "px4"

    @property
    def etc(self) -> Path:
        """Return the ROMFS ``etc`` directory PX4 boots from."""
        return self.root / "etc"

    @classmethod
    def locate(cls, path: Path | str | None, environ: Mapping[str, str] | None = None) -> Px4Build:
        """Return the build at ``path`` (else $COMPANION_PX4_BUILD); CompanionError naming what is missing.

        A PX4-Autopilot checkout is taken for its ``build/px4_sitl_default``."""
        env = os.environ if environ is None else environ
        text = str(path) if path is not None else env.get(BUILD_ENV, "")
        if not text:
            raise CompanionError(
                f"no PX4 build given: pass --px4 BUILD_DIR or set {BUILD_ENV} "
                "(a PX4-Autopilot build/px4_sitl_default directory)"
            )
        build = cls(Path(text).expanduser().resolve())
        inside = cls(build.root / "build" / "px4_sitl_default")
        if not build.px4.exists() and inside.px4.exists():
            build = inside
        problem = build.problem()
        if problem is not None:
            raise CompanionError(f"PX4 build {build.root}: {problem}")
        return build

    def problem(self) -> str | None:
        """Return what makes this directory unusable as a PX4 SIH build, or None when it looks complete."""
        if not self.root.is_dir():
            return "no such directory"
        if not self.px4.is_file():
            return "bin/px4 is missing (expected a build/px4_sitl_default directory: make px4_sitl_default)"
        if not os.access(self.px4, os.X_OK):
            return "bin/px4 is not executable"
        if not (self.etc / "init.d-posix" / "rcS").is_file():
            return "etc/init.d-posix/rcS is missing (the build's ROMFS was not generated)"
        airframes = self.etc / "init.d-posix" / "airframes"
        if not any(airframes.glob(f"{SIH_AIRFRAME}_*")):
            return f"etc/init.d-posix/airframes has no {SIH_AIRFRAME}_* airframe (SIH quad X)"
        return None


def udp_port_holder(port: int, proc: Path = Path("/proc")) -> str | None:
    """Return "pid N (name)" of the process bound to UDP ``port`` (from /proc), or None if unknown."""
    inodes: set[str] = set()
    for table in ("udp", "udp6"):
        try:
            lines = (proc / "net" / table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 9 and int(fields[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(fields[9])
    if not inodes:
        return None
    targets = {f"socket:[{inode}]" for inode in inodes}
    for pid_dir in proc.iterdir():
        if not pid_dir.name.isdigit():
            continue
        try:
            for fd in (pid_dir / "fd").iterdir():
                if str(fd.readlink()) in targets:
                    name = (pid_dir / "comm").read_text().strip()
                    return f"pid {pid_dir.name} ({name})"
        except OSError:  # gone, or not ours to look at
            continue
    return None


def check_ports_free(ports: Mapping[int, str]) -> None:
    """Return when every UDP port is free to bind; CompanionError naming a taken one and its holder."""
    for port, what in ports.items():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("0.0.0.0", port))
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    raise
                holder = udp_port_holder(port) or "another process"
                raise CompanionError(
                    f"UDP port {port} ({what}) is taken by {holder}: stop it, or run PX4 and companion in a "
                    "private network namespace (unshare -n)"
                ) from None


def lock_holder(path: Path, proc: Path = Path("/proc")) -> str | None:
    """Return "pid N" of the process holding a POSIX lock on ``path`` (from /proc/locks), or None."""
    try:
        st = path.stat()
        locks = (proc / "locks").read_text().splitlines()
    except OSError:
        return None
    # "1: POSIX  ADVISORY  WRITE 1234 fe:01:5678 0 EOF": device major:minor in hex, then the inode
    file_id = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    for line in locks:
        fields = line.split()
        if len(fields) >= 6 and fields[1] == "POSIX" and fields[5] == file_id:
            return f"pid {fields[4]}"
    return None


def instance_lock_holder(instance: int = 0) -> str | None:
    """Return "pid N" of a PX4 already running as ``instance`` on this machine, or None.

    PX4 takes a POSIX lock on /tmp/px4_lock-N and refuses to start a second server for the same instance
    (main.cpp, get_server_running), in any network namespace."""
    return lock_holder(Path(f"/tmp/px4_lock-{instance}"))


class Px4Process:
    """PX4 SITL with the SIH quad, headless, in its own working directory; its console kept in a file."""

    name = "PX4"

    def __init__(
        self,
        build: Px4Build,
        workdir: Path,
        *,
        speed_factor: float = DEFAULT_SPEED_FACTOR,
        params: Mapping[str, str] | None = None,
    ) -> None:
        self.build = build
        self.workdir = workdir
        self.env = dict(os.environ)
        self.env.update(
            PX4_SYS_AUTOSTART=SIH_AIRFRAME,
            PX4_SIMULATOR="sihsim",
            PX4_SIM_MODEL="sihsim_quadx",
            PX4_SIM_SPEED_FACTOR=f"{speed_factor:g}",
        )
        for name, value in (params or {}).items():
            self.env[f"PX4_PARAM_{name}"] = value  # applied at boot (px4-rc.params)
        self.args = [str(build.px4), "-d", "-i", "0", "-w", str(workdir), str(build.etc)]
        self.proc: subprocess.Popen[bytes] | None = None
        self.console_path: Path | None = None
        #: The ULog PX4 writes (absolute), once its logger said where.
        self.ulog_path: Path | None = None
        self._tail: deque[str] = deque(maxlen=40)
        self._ready = threading.Event()
        self._booted = threading.Event()
        self._reader: threading.Thread | None = None

    def start(self, console_path: Path) -> None:
        """Start PX4; its console output goes to ``console_path``."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.console_path = console_path
        # Its own session: a Ctrl-C meant for companion must not kill PX4 before the daemon has landed.
        self.proc = subprocess.Popen(
            self.args,
            cwd=self.workdir,
            env=self.env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self._reader = threading.Thread(target=self._read, name="px4-console", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None and self.console_path is not None
        with self.proc.stdout as pipe, self.console_path.open("wb") as out:
            for raw in pipe:
                out.write(raw)
                out.flush()
                line = _ANSI_RE.sub("", raw.decode(errors="replace")).rstrip()
                self._tail.append(line)
                if _READY_TEXT in line:
                    self._ready.set()
                if _BOOTED_TEXT in line:
                    self._booted.set()
                if (m := _ULOG_RE.search(line)) is not None:
                    self.ulog_path = (self.workdir / m.group(1)).resolve()

    def tail(self) -> str:
        """Return PX4's last lines of console output."""
        return "\n".join(self._tail)

    def alive(self) -> bool:
        """Return whether PX4 still runs."""
        return self.proc is not None and self.proc.poll() is None

    def wait_ready(self, timeout_s: float) -> float:
        """Return the seconds PX4 took to say "Ready for takeoff"; CompanionError with its last output."""
        return self.wait_output(self._ready, "ready for takeoff", timeout_s)

    def wait_booted(self, timeout_s: float) -> float:
        """Return the seconds PX4 took to run its startup script; CompanionError with its last output."""
        return self.wait_output(self._booted, "booted", timeout_s)

    def wait_output(self, seen: threading.Event, what: str, timeout_s: float) -> float:
        """Return the seconds until PX4's console showed ``seen``; CompanionError with its last output."""
        t0 = time.monotonic()
        while not seen.wait(0.1):
            if not self.alive():
                code = self.proc.returncode if self.proc is not None else None
                if self._reader is not None:
                    self._reader.join(2.0)
                said = self.tail()
                raise CompanionError(f"PX4 exited (code {code}) before it was {what}; it said:\n{said}")
            if time.monotonic() - t0 > timeout_s:
                raise CompanionError(f"PX4 was not {what} within {timeout_s:.0f} s; it said:\n{self.tail()}")
        return time.monotonic() - t0

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """Stop PX4 (SIGINT, then SIGKILL after ``timeout_s``); return its exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._reader is not None:
            self._reader.join(5.0)
        return self.proc.returncode


def sitl_config(
    config_path: Path | None, overrides: Sequence[str], *, run_dir: Path, log_dir: Path | None, seed: int
) -> Config:
    """Return the daemon's config for a SITL flight: ``configs/sitl.yaml`` (or ``config_path``), the control
    socket, the camera socket and the state in ``run_dir``, the camera seed, then the user's ``--set``."""
    path = config_path or SITL_YAML
    if not path.exists():
        raise ConfigError(f"{path}: no such config file (give --config FILE, a copy of configs/sitl.yaml)")
    config = load_config(path, [*sitl_runtime(run_dir, log_dir, seed), *overrides])
    link = parse_connection(config.link.connection)
    if link.kind != "udpin" or link.port != PX4_API_REMOTE_PORT:
        raise ConfigError(
            f"link.connection: PX4 SITL sends its API link to UDP {PX4_API_REMOTE_PORT}: expected "
            f"udpin:127.0.0.1:{PX4_API_REMOTE_PORT}, got {config.link.connection!r}"
        )
    if config.link.truth.enabled:
        truth = parse_connection(config.link.truth.listen)
        if truth.kind != "udpin" or truth.port == PX4_TRUTH_REMOTE_PORT:
            raise ConfigError(
                f"link.truth.listen: the camera process owns SIH's truth port {PX4_TRUTH_REMOTE_PORT} and "
                "relays the truth to the daemon: expected udpin:127.0.0.1:PORT with another port "
                f"(configs/sitl.yaml: 19411), got {config.link.truth.listen!r}"
            )
    return config


def sitl_runtime(run_dir: Path, log_dir: Path | None, seed: int) -> list[str]:
    """Return the ``--set`` assignments a SITL flight adds before the user's (sockets and state in
    ``run_dir``, flight logs in ``log_dir``, the synthetic camera's seed)."""
    runtime = [
        f"daemon.control_socket={run_dir / 'control.sock'}",
        f"daemon.state_dir={run_dir / 'state'}",
        f"camera.socket={run_dir / 'camera.sock'}",
        f"camera.synthetic.seed={seed}",
    ]
    if log_dir is not None:
        runtime.append(f"daemon.log_dir={log_dir}")
    return runtime


def sitl_ports(config: Config) -> dict[int, str]:
    """Return every UDP port a SITL flight binds (PX4's, the camera's, the daemon's) with what it is for."""
    ports = dict(PX4_PORTS)
    ports[PX4_API_REMOTE_PORT] = "companion's link to PX4 (link.connection)"
    ports[PX4_TRUTH_REMOTE_PORT] = "companion camera-sim's SIH truth receiver"
    if config.link.truth.enabled:
        ports[parse_connection(config.link.truth.listen).port] = "companion's truth relay (link.truth.listen)"
    return ports


def wait_for_socket(path: Path, camera: CameraProcess, log: Path, timeout_s: float) -> None:
    """Return once the camera process serves frames on ``path``; CompanionError with its output otherwise.

    The daemon's ipc camera retries its connection for 10 s and then gives up for good; on a loaded host the
    camera process (Python, numpy, cv2) took longer than that to start."""
    t0 = time.monotonic()
    while not path.exists():
        if not camera.alive() or time.monotonic() - t0 > timeout_s:
            said = log.read_text(errors="replace")[-2000:] if log.exists() else ""
            what = "exited" if not camera.alive() else f"did not open {path} within {timeout_s:.0f} s"
            raise CompanionError(f"the camera process (companion camera-sim) {what}; it said:\n{said}")
        time.sleep(0.05)


def _cpu_s(usage: resource.struct_rusage) -> float:
    """Return the user + system CPU seconds of a resource usage record."""
    return float(usage.ru_utime + usage.ru_stime)


def process_cpu_s(proc: subprocess.Popen[bytes] | None) -> float | None:
    """Return the user + system CPU seconds a running child has used so far (/proc/PID/stat), or None."""
    if proc is None or proc.poll() is not None:
        return None
    try:
        stat = Path(f"/proc/{proc.pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # after "pid (comm)": state is field 3, utime 14, stime 15
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_px4_sitl(
    build: Px4Build,
    *,
    mission: Path | None = None,
    config_path: Path | None = None,
    overrides: Sequence[str] = (),
    log_dir: Path | None = None,
    seed: int = 0,
    timeout_s: float = 300.0,
    speed_factor: float = DEFAULT_SPEED_FACTOR,
    px4_params: Mapping[str, str] | None = None,
    ready_timeout_s: float = 60.0,
    progress: Progress | None = None,
    daemon_cpu_quota: float | None = None,
) -> SimResult:
    """Fly a mission with the real daemon against PX4 SITL (SIH); return the outcome and the figures.

    ``daemon_cpu_quota``: once PX4 and the camera process run, this process (the daemon and its harness)
    moves into a cgroup limited to that share of one core (:mod:`companion.sim.cpu_quota`; root only).
    """
    if not speed_factor > 0.0:
        raise ConfigError(f"--speed-factor: must be > 0, got {speed_factor}")
    if daemon_cpu_quota is not None and not 0.0 < daemon_cpu_quota <= 64.0:
        raise ConfigError(f"--daemon-cpu-quota: must be a share of a core in (0, 64], got {daemon_cpu_quota}")
    mission_path = mission or ROOT / "configs" / "missions" / "route-a.yaml"
    load_and_plan(mission_path)  # refuse a bad mission before starting anything
    wall0 = time.monotonic()
    load0 = os.getloadavg()[0]  # real-time figures depend on what else the machine runs: say so
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    with tempfile.TemporaryDirectory(prefix="companion-sitl-") as tmp:
        run_dir = Path(tmp)
        config = sitl_config(
            config_path, overrides, run_dir=run_dir, log_dir=log_dir.resolve() if log_dir else None, seed=seed
        )
        if (holder := instance_lock_holder(0)) is not None:
            raise CompanionError(
                f"PX4 SITL instance 0 already runs on this machine ({holder} holds /tmp/px4_lock-0): "
                "stop it first (PX4 refuses a second instance 0)"
            )
        check_ports_free(sitl_ports(config))
        px4 = Px4Process(build, run_dir / "px4", speed_factor=speed_factor, params=px4_params)
        console = run_dir / "px4-console.log"
        forward = parse_connection(config.link.truth.listen).port if config.link.truth.enabled else None
        camera = CameraProcess(
            config_path or SITL_YAML,
            [*sitl_runtime(run_dir, None, seed), *overrides],
            Path(config.camera.socket),
            PX4_TRUTH_REMOTE_PORT,
            forward,
            CAMERA_TRUTH_RATE_HZ,
        )
        px4.start(console)
        quota: CpuQuota | None = None
        try:
            ready_s = px4.wait_ready(ready_timeout_s)
            camera.start(run_dir / "camera-sim.log")
            wait_for_socket(Path(config.camera.socket), camera, run_dir / "camera-sim.log", ready_timeout_s)
            if daemon_cpu_quota is not None:
                # Only now: PX4 and the camera process, children started before, stay outside the quota.
                try:
                    quota = CpuQuota(daemon_cpu_quota, name="companion-sitl")
                    quota.join(os.getpid())
                except OSError as exc:
                    raise CompanionError(f"--daemon-cpu-quota: cannot make or join a cgroup ({exc})") from exc
            daemon = Daemon(config, scenario=mission_path.stem)
            flight = fly(
                daemon,
                mission_path,
                (px4, camera),
                timeout_s=timeout_s,
                ready_timeout_s=ready_timeout_s,
                progress=progress,
            )
        finally:
            if quota is not None:
                quota.leave(os.getpid())
                quota.remove()
            camera_cpu_s, px4_cpu_s = process_cpu_s(camera.proc), process_cpu_s(px4.proc)
            camera.stop()
            px4_code = px4.stop()
        # The rate (vehicle s per local s) the daemon's vehicle clock fitted; not a measure of SIH's own.
        clock_rate = daemon.vehicle_clock.model.rate if daemon.vehicle_clock is not None else None
        path = flight.flight_dir
        extra: dict[str, Any] = {
            "vehicle": "px4-sitl-sih",
            "px4_build": str(build.root),
            "px4_sim_speed_factor": speed_factor,
            "daemon_cpu_quota": daemon_cpu_quota,
            "px4_ready_s": ready_s,
            "px4_exit_code": px4_code,
            "daemon_clock_rate": clock_rate,
            "start_refusals": len(flight.start_refusals),
            "outcome": flight.outcome,
            "host_loadavg_1m_start": load0,
            "host_loadavg_1m_end": os.getloadavg()[0],
            "companion_cpu_s": _cpu_s(resource.getrusage(resource.RUSAGE_SELF)) - _cpu_s(cpu0),
            "px4_cpu_s": px4_cpu_s,
            "camera_cpu_s": camera_cpu_s,
            "wall_s": time.monotonic() - wall0,
        }
        if path is None:
            if not flight.completed:
                raise CompanionError(f"the flight did not happen ({flight.outcome}); PX4 said:\n{px4.tail()}")
        else:
            keep = path / "px4"
            keep.mkdir(exist_ok=True)
            shutil.copyfile(console, keep / "console.log")
            extra["px4_console"] = str(keep / "console.log")
            with contextlib.suppress(OSError):
                shutil.copyfile(run_dir / "camera-sim.log", path / "camera-sim.log")
            if px4.ulog_path is not None and px4.ulog_path.exists():
                ulog = keep / px4.ulog_path.name
                shutil.move(px4.ulog_path, ulog)
                extra["px4_ulog"] = str(ulog)
    metrics: dict[str, Any] = {}
    if path is not None and (path / "flight.csv").exists():
        metrics = write_report(path, flight.completed, extra)
    return SimResult(flight.completed, flight.outcome, path, metrics, time.monotonic() - wall0)
