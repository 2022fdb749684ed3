"""PX4 SITL (opt-in: ``python -m bench --only px4``): route A on a real PX4 SITL build (SIH quad), flown

(a) by companion's daemon and its law, through ``companion sitl`` (offboard attitude + thrust, the synthetic
    camera rendered from SIH's truth, the EKF), and
(b) by PX4's own position controller, the baseline a user would pick instead: a client streams
    SET_POSITION_TARGET_LOCAL_NED with position + velocity + acceleration sampled exactly from companion's
    planned route (companion.missions / companion.planning) at 50 Hz in OFFBOARD, while EKF2 is fed SIH's
    truth as external vision (ODOMETRY built from HIL_STATE_QUATERNION: position, velocity, attitude), with
    GNSS, baro and magnetometer fusion off (``BASELINE_PX4_PARAMS``), so PX4 flies on vision-quality state;
(c) by the daemon against the embedded ``sih-quad`` vehicle (``companion sim``, the same config): the
    project's prediction of (a), whose RMS should be within 30 % of (a)'s.

at V = 0.4 m/s (n = 0.3, ``configs/missions/route-a.yaml``) and V = 1.0 m/s (n = 0.5, ``route-a-fast.yaml``).
Tracking error ``|p - p_ref|`` and cross-track error come from SIH's truth through the same metric code as
every companion figure (:func:`companion.metrics.compute_metrics`, settling 1 s as ``companion report``).

Needs a PX4 build: ``COMPANION_PX4_BUILD`` (a ``build/px4_sitl_default`` directory); without it the group is
skipped with a message. ``COMPANION_PX4_BENCH_REPEATS`` (default 1) flights per case, each on a fresh PX4.
Every flight binds PX4 SITL's fixed ports (14540, 14580, 19410, 19450, ...): on a shared machine run it in a
private network namespace (``unshare -n``).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from msgspec.structs import replace
from scipy.optimize import linprog

from companion import frames
from companion.config import DEFAULT_STOP_STREAMS, Config
from companion.daemon.clock import MonotonicClock, Ticker
from companion.errors import CompanionError
from companion.link.base import running
from companion.link.codec import MavlinkMessage, dialect
from companion.link.mavlink_link import MavlinkLink
from companion.link.px4 import OFFBOARD, CommandResult, set_message_interval_command
from companion.link.telemetry import GroundTruth
from companion.link.truth import TruthReceiver
from companion.metrics import NO_PHASE, PHASE_CODES, FlightRecord, compute_metrics
from companion.missions import load_and_plan
from companion.planning.reference import ReferenceSample
from companion.planning.route import Route
from companion.planning.transfer import ReferenceSequence, TransferReference
from companion.sim.px4 import (
    CAMERA_TRUTH_RATE_HZ,
    PX4_TRUTH_REMOTE_PORT,
    Px4Build,
    Px4Process,
    check_ports_free,
    sitl_config,
    sitl_ports,
)

ROOT = Path(__file__).resolve().parents[1]
#: The cases: (label, mission file).
CASES = (
    ("V=0.4 n=0.3", ROOT / "configs" / "missions" / "route-a.yaml"),
    ("V=1.0 n=0.5", ROOT / "configs" / "missions" / "route-a-fast.yaml"),
)
#: PX4 parameters (src/modules/ekf2/params_*.yaml, v1.16) that make EKF2 fly on the vision truth alone.
BASELINE_PX4_PARAMS = {
    "EKF2_EV_CTRL": "15",  # fuse vision: horizontal position, vertical position, velocity, yaw (bits 0-3)
    "EKF2_HGT_REF": "3",  # height reference: vision (else GNSS/baro would own the height)
    "EKF2_GPS_CTRL": "0",  # no GNSS: the local frame is the vision frame
    "EKF2_BARO_CTRL": "0",  # no barometric height
    "EKF2_MAG_TYPE": "5",  # no magnetometer: yaw from vision
    "EKF2_EV_NOISE_MD": "1",  # observation noise from the parameters below, not the message
    "EKF2_EVP_NOISE": "0.01",  # m, the parameter's minimum
    "EKF2_EVV_NOISE": "0.01",  # m/s, the parameter's minimum
    "EKF2_EVA_NOISE": "0.05",  # rad, the parameter's minimum
    "EKF2_EV_DELAY": "0",  # ms: ODOMETRY is stamped on arrival (no time sync), a few ms after SIH sent it
}
SETPOINT_RATE_HZ = 50.0
#: Streams PX4's onboard link sends by default (~600 messages/s in all) that this client does not read:
#: stopped, so that parsing them does not delay the vision truth on a loaded machine. Kept: HEARTBEAT,
#: ATTITUDE (the sim/wall rate), LOCAL_POSITION_NED (EKF2's convergence), EXTENDED_SYS_STATE, COMMAND_ACK.
UNUSED_STREAMS = (
    "GLOBAL_POSITION_INT", "HIGHRES_IMU", "ATTITUDE_QUATERNION", "ODOMETRY", "ALTITUDE", "DISTANCE_SENSOR",
    "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED", "SERVO_OUTPUT_RAW", "VFR_HUD", "GPS_RAW_INT",
)  # fmt: skip
#: SET_POSITION_TARGET_LOCAL_NED type_mask: position, velocity, acceleration and yaw used, yaw rate ignored.
TYPE_MASK_PVA_YAW = dialect.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
#: Take-off climb and move to the route's start, as the daemon's executive does (executive defaults).
TAKEOFF_SPEED_M_S = 0.5
TAKEOFF_ACCEL_M_S2 = 0.5


def odometry_from_truth(truth: GroundTruth, usec: int) -> MavlinkMessage:
    """Return ODOMETRY (NED pose + NED velocity + FRD rates, vision estimator) carrying SIH's true state."""
    p = frames.enu_to_ned(truth.position_m)
    v = frames.enu_to_ned(truth.velocity_m_s)
    q = frames.quaternion_enu_to_ned(truth.attitude_wxyz)
    w = frames.flu_to_frd(truth.body_rates_rad_s)
    pose_cov = [0.0] * 21
    for i in (0, 6, 11):  # x, y, z variances (upper-triangle row-major 6x6)
        pose_cov[i] = 1e-4
    for i in (15, 18, 20):  # roll, pitch, yaw variances
        pose_cov[i] = 1e-4
    vel_cov = [0.0] * 21
    for i in (0, 6, 11):
        vel_cov[i] = 1e-4
    return dialect.MAVLink_odometry_message(
        usec,
        dialect.MAV_FRAME_LOCAL_NED,
        dialect.MAV_FRAME_LOCAL_NED,  # velocity in NED too (mavlink_receiver.cpp handles both frames)
        *(float(x) for x in p),
        [float(x) for x in q],
        *(float(x) for x in v),
        *(float(x) for x in w),
        pose_cov,
        vel_cov,
        0,
        dialect.MAV_ESTIMATOR_TYPE_VISION,
        100,
    )


def position_target(sample: ReferenceSample, time_boot_ms: int) -> MavlinkMessage:
    """Return SET_POSITION_TARGET_LOCAL_NED (position + velocity + acceleration + yaw, NED) for a sample."""
    p = frames.enu_to_ned(sample.position_m)
    v = frames.enu_to_ned(sample.velocity_m_s)
    a = frames.enu_to_ned(sample.acceleration_m_s2)
    return dialect.MAVLink_set_position_target_local_ned_message(
        time_boot_ms,
        1,
        1,
        dialect.MAV_FRAME_LOCAL_NED,
        TYPE_MASK_PVA_YAW,
        *(float(x) for x in p),
        *(float(x) for x in v),
        *(float(x) for x in a),
        float(frames.yaw_enu_to_ned(sample.yaw_rad)),
        0.0,
    )


def sim_rate(samples: list[tuple[float, float]], bin_s: float = 1.0) -> float:
    """Return the vehicle clock's rate against the local clock from (vehicle_s, local_s) arrival pairs.

    A message arrives after it was stamped, so ``vehicle - rate * local <= offset`` for every sample, with
    equality for an undelayed one: the line ``vehicle = offset + rate * local`` lies on the upper convex hull
    of the samples. It is the supporting line closest to them (a linear programme over the least delayed
    sample of each ``bin_s``), which a receive backlog that grows and drains does not bend, unlike a
    least-squares fit over every sample."""
    a = np.asarray(samples, dtype=np.float64).reshape(-1, 2)
    if len(a) < 2:
        return 1.0
    bins = np.floor((a[:, 1] - a[0, 1]) / bin_s)
    lead = a[:, 0] - a[:, 1]
    best = [int(np.flatnonzero(bins == b)[np.argmax(lead[bins == b])]) for b in np.unique(bins)]
    if len(best) < 3:
        return 1.0
    local = a[best, 1] - a[best, 1].mean()
    vehicle = a[best, 0]
    # minimise sum(offset + rate * local - vehicle) subject to offset + rate * local >= vehicle
    result = linprog(
        c=[len(local), float(local.sum())],
        A_ub=-np.column_stack([np.ones_like(local), local]),
        b_ub=-vehicle,
        bounds=[(None, None), (0.5, 2.0)],
    )
    return float(result.x[1]) if result.success else 1.0


@dataclass
class _Active:
    """The reference being flown: from when (client clock), at which pace (vehicle s per local s), and
    whether it is the route (metrics phases)."""

    reference: Route | ReferenceSequence
    t0_s: float
    rate: float
    is_route: bool

    def time_s(self, local_s: float) -> float:
        """Return the reference's time (the vehicle's seconds since it began) at local time ``local_s``."""
        return self.rate * (local_s - self.t0_s)


@dataclass
class _Recorder:
    """Truth samples against the active reference (one row per HIL_STATE_QUATERNION)."""

    active: _Active | None = None
    rows: list[tuple[float, ...]] = field(default_factory=list)

    def add(self, truth: GroundTruth) -> None:
        a = self.active
        if a is None:
            return
        ref = a.reference.sample(a.time_s(truth.t_s))
        phase = PHASE_CODES[ref.phase] if a.is_route else NO_PHASE
        euler = frames.euler_from_quaternion(truth.attitude_wxyz)
        self.rows.append(
            (
                truth.t_s,
                phase,
                *ref.position_m,
                *ref.velocity_m_s,
                *truth.position_m,
                *truth.velocity_m_s,
                *euler,
            )
        )

    def record(self) -> FlightRecord:
        """Return the rows as a flight record (no estimate or command columns: NaN)."""
        a = np.asarray(self.rows, dtype=np.float64).reshape(-1, 17)
        nan3 = np.full((len(a), 3), np.nan)
        return FlightRecord(
            t_s=a[:, 0],
            phase=a[:, 1].astype(np.int8),
            ref_position_m=a[:, 2:5],
            ref_velocity_m_s=a[:, 5:8],
            true_position_m=a[:, 8:11],
            true_velocity_m_s=a[:, 11:14],
            true_euler_rad=a[:, 14:17],
            est_position_m=nan3,
            est_velocity_m_s=nan3,
            est_euler_rad=nan3,
            cmd_euler_rad=nan3,
            cmd_thrust_n=np.full(len(a), np.nan),
            cmd_thrust_normalised=np.full(len(a), np.nan),
            hover_thrust=np.full(len(a), np.nan),
        )


async def _offboard_flight(
    config: Config, route: Route, recorder: _Recorder, px4: Px4Process
) -> tuple[bool, str, float]:
    """Fly ``route`` with PX4's position controller; return (completed, outcome, PX4 sim/wall rate).

    The reference runs on the vehicle's time (SIH's lockstep clock is not wall time), as the daemon's does:
    its pace is fitted to ATTITUDE.time_boot_ms while EKF2 converges, then held for the flight."""
    clock = MonotonicClock()
    stamps: list[tuple[float, float]] = []
    link = MavlinkLink(config.link, clock.now, time_observer=lambda v: stamps.append((v, clock.now())))

    def on_truth(truth: GroundTruth) -> None:
        link.send_message(odometry_from_truth(truth, int(truth.t_s * 1e6)))  # the link's clock: its timesync
        recorder.add(truth)

    # No camera process here: this client owns SIH's truth port and asks for 100 Hz itself.
    truth_config = replace(
        config.link.truth, listen=f"udpin:127.0.0.1:{PX4_TRUTH_REMOTE_PORT}", rate_hz=CAMERA_TRUTH_RATE_HZ
    )
    truth_rx = TruthReceiver(truth_config, clock.now, on_truth)
    t_boot = clock.now()

    def send(sample: ReferenceSample) -> None:
        link.send_message(position_target(sample, int((clock.now() - t_boot) * 1000.0)))

    async with running(link, "mavlink"), running(truth_rx, "truth"):
        await link.wait_connected(30.0)
        ids = [getattr(dialect, f"MAVLINK_MSG_ID_{name}") for name in UNUSED_STREAMS]
        await asyncio.gather(*(link.set_message_rate(i, 0.0) for i in ids))
        # SIH's display link also sends HIL_ACTUATOR_CONTROLS at 200 Hz: stop it from the truth socket.
        stop_actuators = set_message_interval_command(dialect.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS, 0.0)
        # EKF2 on the vision truth: wait until PX4's local position agrees with the truth for 2 s.
        agreed_since: float | None = None
        deadline = clock.now() + 60.0
        while True:
            await asyncio.sleep(0.1)
            if truth_rx.transport.connected:
                truth_rx.transport.send(truth_rx.codec.pack(stop_actuators.message(1, 1)))
            truth, est = truth_rx.truth.peek(), link.local_position.peek()
            now = clock.now()
            close = (
                truth is not None
                and est is not None
                and now - est.t_s < 0.5
                and float(np.linalg.norm(est.position_m - truth.position_m)) < 0.05
            )
            agreed_since = (agreed_since or now) if close else None
            if agreed_since is not None and now - agreed_since > 2.0:
                break
            if now > deadline or not px4.alive():
                raise CompanionError(
                    f"EKF2 did not converge on the vision truth within 60 s; PX4 said:\n{px4.tail()}"
                )
        rate = sim_rate(stamps)
        start = truth_rx.truth.peek()
        assert start is not None
        x0, y0, z0 = (float(x) for x in start.position_m)
        here = (x0, y0, z0)
        yaw0 = float(frames.euler_from_quaternion(start.attitude_wxyz)[2])
        first = route.sample(0.0)
        top = (x0, y0, float(first.position_m[2]))
        gx, gy, gz = (float(x) for x in first.position_m)
        goal = (gx, gy, gz)
        climb = TransferReference.within_limits(here, top, TAKEOFF_SPEED_M_S, TAKEOFF_ACCEL_M_S2, yaw0, yaw0)
        move = TransferReference.within_limits(
            top, goal, TAKEOFF_SPEED_M_S, TAKEOFF_ACCEL_M_S2, yaw0, first.yaw_rad
        )
        takeoff = ReferenceSequence((climb, move))
        ticker = Ticker(clock, 1.0 / SETPOINT_RATE_HZ)
        # Stream the hold on the ground first (PX4 accepts OFFBOARD only with a fresh setpoint), then switch.
        hold = takeoff.sample(0.0)
        engaged_at: float | None = None
        pending: asyncio.Task[CommandResult] | None = None  # in a task: the setpoint stream never waits
        async for tick in ticker:
            send(hold)
            status = link.vehicle_status()
            if status.mode == OFFBOARD and status.armed:
                break
            if engaged_at is None and tick.index >= int(1.5 * SETPOINT_RATE_HZ):
                engaged_at = tick.now_s
            if engaged_at is not None and (pending is None or pending.done()):
                pending = asyncio.create_task(
                    link.request_offboard() if status.mode != OFFBOARD else link.arm()
                )
            if engaged_at is not None and tick.now_s - engaged_at > 15.0:
                return False, f"OFFBOARD + arm not accepted within 15 s (mode {status.mode_name})", rate
        outcome = ""
        for reference, is_route in ((takeoff, False), (route, True)):
            recorder.active = active = _Active(reference, clock.now(), rate, is_route)
            async for tick in ticker:
                t = active.time_s(tick.now_s)
                send(reference.sample(t))
                if link.vehicle_status().mode != OFFBOARD:
                    outcome = f"left OFFBOARD (now {link.vehicle_status().mode_name})"
                    break
                if t >= reference.duration_s:
                    break
            if outcome:
                break
        completed = not outcome
        recorder.active = None
        await link.land()
        deadline = clock.now() + 40.0
        while link.vehicle_status().armed and clock.now() < deadline:
            await asyncio.sleep(0.2)
        return completed, outcome or "route complete", rate


def fly_px4_position(
    build: Px4Build, mission: Path, *, speed_factor: float = 1.08, keep_dir: Path | None = None
) -> dict[str, Any]:
    """Fly ``mission`` with PX4's own position controller on vision truth; return the metrics.

    With ``keep_dir``: the record (truth vs reference, ``record.csv``), PX4's console and ULog stay there."""
    mission_obj, route = load_and_plan(mission)
    recorder = _Recorder()
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-px4-") as tmp:
        run_dir = Path(tmp)
        # The link stops PX4's streams it does not read on connect; this client reads LOCAL_POSITION_NED.
        keep = [name for name in DEFAULT_STOP_STREAMS if name != "LOCAL_POSITION_NED"]
        config = sitl_config(
            None, [f"link.stop_streams=[{', '.join(keep)}]"], run_dir=run_dir, log_dir=None, seed=0
        )
        check_ports_free(sitl_ports(config))
        px4 = Px4Process(build, run_dir / "px4", speed_factor=speed_factor, params=BASELINE_PX4_PARAMS)
        px4.start(run_dir / "console.log")
        try:
            px4.wait_booted(60.0)
            completed, outcome, rate = asyncio.run(_offboard_flight(config, route, recorder, px4))
        finally:
            px4.stop()
            if keep_dir is not None:
                keep_dir.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(run_dir / "console.log", keep_dir / "console.log")
                if px4.ulog_path is not None and px4.ulog_path.exists():
                    shutil.copyfile(px4.ulog_path, keep_dir / px4.ulog_path.name)
                header = "t_s,phase,ref_x,ref_y,ref_z,ref_vx,ref_vy,ref_vz,x,y,z,vx,vy,vz,roll,pitch,yaw"
                np.savetxt(keep_dir / "record.csv", np.asarray(recorder.rows), delimiter=",", header=header)
    metrics = compute_metrics(
        recorder.record(), scenario=mission_obj.name, law="px4_position", completed=completed, settle_s=1.0
    ).as_json()
    metrics.update(outcome=outcome, px4_sim_to_wall_rate=rate, host_loadavg_1m_start=load0)
    return metrics


def _fly_cli(args: list[str], prefix: str) -> dict[str, Any]:
    """Run ``companion ARGS --json F --log DIR`` in a scratch folder; return its figures, or why none."""
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        out = Path(tmp) / "m.json"
        proc = subprocess.run(
            [sys.executable, "-m", "companion.cli", *args, "--json", str(out),
             "--log", str(Path(tmp) / "logs"), "--set", "logging.level=warning"],
            cwd=ROOT, capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        if not out.exists():
            last = (proc.stderr.strip().splitlines() or ["(no output)"])[0]
            return {"completed": False, "outcome": last}
        metrics: dict[str, Any] = json.loads(out.read_text())
        metrics.setdefault("outcome", "route complete" if metrics.get("completed") else "not completed")
        return metrics


def fly_daemon(build: Px4Build, mission: Path) -> dict[str, Any]:
    """Fly ``mission`` with the daemon through ``companion sitl``; return its metrics (its --json)."""
    return _fly_cli(["sitl", "--px4", str(build.root), "--mission", str(mission)], "bench-sitl-")


def fly_embedded(build: Px4Build, mission: Path) -> dict[str, Any]:
    """Fly ``mission`` with the daemon against the embedded ``sih-quad`` vehicle (same config, real time):
    the project's prediction of the PX4 flight; return its metrics. ``build`` is not used."""
    del build
    config = str(ROOT / "configs" / "sitl.yaml")
    return _fly_cli(
        ["sim", "--config", config, "--scenario", "sih-quad", "--mission", str(mission)], "bench-sihquad-"
    )


def _summary(runs: list[dict[str, Any]], key: str) -> tuple[float, float, float]:
    """Return median, min and max of ``key`` over the completed runs (NaN when there are none)."""
    values = [float(r[key]) for r in runs if r.get("completed") and r.get(key) is not None]
    if not values:
        return math.nan, math.nan, math.nan
    return float(np.median(values)), min(values), max(values)


def run() -> dict[str, float]:
    """Fly both controllers on both cases, and the embedded vehicle's prediction of the daemon's flight;
    print one table with the ratios; return the figures (m, medians)."""
    try:
        build = Px4Build.locate(None)
    except CompanionError as exc:
        print(f"  px4: skipped: {exc}", file=sys.stderr)
        return {"skipped": 1.0}
    repeats = int(os.environ.get("COMPANION_PX4_BENCH_REPEATS", "1"))
    controllers = (
        ("companion (daemon, full_order)", "daemon", fly_daemon),
        ("PX4 position control", "px4", fly_px4_position),
        ("companion on embedded sih-quad", "sihquad", fly_embedded),
    )
    results: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for label, mission in CASES:
        for _, key, fly in controllers:
            for _ in range(repeats):
                t0 = time.monotonic()
                m = fly(build, mission)
                print(
                    f"  px4: {label} {key}: {m.get('outcome', '?')} ({time.monotonic() - t0:.0f} s)",
                    file=sys.stderr,
                )
                results.setdefault((label, key), []).append(m)
    figures: dict[str, float] = {"repeats": float(repeats)}
    lines = [
        f"{'case':12s} {'controller':32s} {'done':>5s} {'track RMS (mm)':>22s} {'track max (mm)':>22s} "
        f"{'cross-track RMS (mm)':>22s} {'hover std (mm)':>16s}"
    ]

    def cell(runs: list[dict[str, Any]], key: str) -> str:
        med, lo, hi = _summary(runs, key)
        if math.isnan(med):
            return "n/a"
        return f"{med * 1000:.0f} ({lo * 1000:.0f}-{hi * 1000:.0f})" if len(runs) > 1 else f"{med * 1000:.1f}"

    for label, _ in CASES:
        for name, key, _ in controllers:
            runs = results[(label, key)]
            done = sum(1 for r in runs if r.get("completed"))
            lines.append(
                f"{label:12s} {name:32s} {done:>2d}/{len(runs):<2d} {cell(runs, 'track_rms_m'):>22s} "
                f"{cell(runs, 'track_max_m'):>22s} {cell(runs, 'crosstrack_rms_m'):>22s} "
                f"{cell(runs, 'hover_std_m'):>16s}"
            )
            tag = f"{key}_v{label[2:5]}"
            figures[f"{tag}_completed"] = float(done)
            for metric in (
                "track_rms_m",
                "track_max_m",
                "crosstrack_rms_m",
                "crosstrack_max_m",
                "hover_std_m",
            ):
                median = _summary(runs, metric)[0]
                if math.isfinite(median):  # no figure without a completed flight (and no NaN in the JSON)
                    figures[f"{tag}_{metric}_median"] = median
            for i, r in enumerate(runs):
                if not r.get("completed"):
                    print(f"  px4: {label} {key} run {i + 1} failed: {r.get('outcome')}", file=sys.stderr)
    for label, _ in CASES:
        tag = label[2:5]
        daemon = figures.get(f"daemon_v{tag}_track_rms_m_median", math.nan)
        px4 = figures.get(f"px4_v{tag}_track_rms_m_median", math.nan)
        embedded = figures.get(f"sihquad_v{tag}_track_rms_m_median", math.nan)
        figures[f"px4_over_daemon_v{tag}_rms_ratio"] = px4 / daemon
        figures[f"embedded_over_px4_daemon_v{tag}_rms_ratio"] = embedded / daemon
        lines.append(
            f"{label:12s} tracking RMS: PX4 position control / daemon {px4 / daemon:.1f}x; "
            f"embedded sih-quad / daemon on PX4 {embedded / daemon:.2f} (the prediction, issue bar 0.7-1.3)"
        )
    figures = {k: v for k, v in figures.items() if math.isfinite(v)}
    print("\n".join("  " + line for line in lines), file=sys.stderr)
    return figures
