"""The daemon's composition root: one asyncio process, one TaskGroup, structured shutdown.

Data flow (each arrow a bounded, counted hand-off)::

    camera thread --latest--> vision (thread executor) --queue--> |
    MAVLink rx --latest mailboxes (attitude, IMU, status)-------> | 100 Hz control loop: EKF -> executive
    operator socket --commands--------------------------------->  |   -> control law -> SET_ATTITUDE_TARGET
                                                                     -> flight log (writer thread)

Tasks: ``mavlink`` (the link: transport, heartbeat, retries, watchdog), ``truth`` (simulator ground truth,
when configured), ``vision`` (frames -> fixes), ``control`` (the loop), ``requests`` (arm / OFFBOARD / LAND
commands with ACK), plus the control socket server. SIGTERM/SIGINT only set an event; the control loop then
tells the executive to shut down (landing first when airborne, bounded by ``daemon.shutdown_timeout_s``),
closes the flight log and ends the group. An unexpected exception in any task ends the process non-zero
(crash-only: systemd restarts it).
"""

from __future__ import annotations

import asyncio
import functools
import math
import signal
import sys
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from companion import __version__, frames
from companion.channels import DropOldestQueue
from companion.config import (
    Config,
    attitude_measurement_covariance,
    ekf_initial_covariance,
    ekf_settings,
    hover_thrust_estimator,
    thrust_map,
    to_builtins,
)
from companion.control.command import AttitudeThrustCommand
from companion.daemon.clock import Clock, LoopStats, MonotonicClock, Ticker, VehicleClock
from companion.daemon.control_socket import ControlServer
from companion.daemon.notify import Notifier
from companion.daemon.preflight import check_paths
from companion.daemon.store import StateStore
from companion.daemon.untrusted import load_mission_yaml
from companion.errors import CompanionError, MissionError
from companion.estimation import EstimatorHealth, ExtendedKalmanFilter
from companion.executive import (
    MODE_OFFBOARD,
    Abort,
    Command,
    Decision,
    ExecutiveState,
    FlightState,
    Land,
    LoadPlan,
    Observation,
    Plan,
    Request,
    Shutdown,
    Start,
    can_start,
    step,
)
from companion.flightlog import COLUMNS, FlightLogWriter, new_flight_directory
from companion.link import create_link
from companion.link.telemetry import GroundTruth, LandedState
from companion.link.truth import TruthReceiver
from companion.log import get_logger
from companion.messages import AttitudeSample, PositionFix
from companion.missions import Mission, decode_mission, plan_mission
from companion.planning.reference import ReferenceSample
from companion.planning.route import Route
from companion.sim.lockstep import build_law
from companion.state import EUL, N_STATE, POS, VehicleState

#: Flight states during which a flight log is open.
_LOGGED = {
    FlightState.ENGAGING,
    FlightState.TAKEOFF,
    FlightState.ROUTE,
    FlightState.LANDING,
    FlightState.FAILSAFE,
}


#: A camera fix younger than this means fixes are arriving (the estimate's sigma is then judged), s.
_FRESH_FIX_S = 0.5


class DaemonStopped(Exception):  # noqa: N818 - a control-flow signal, not an error
    """Raised inside the TaskGroup once shutdown has finished, to cancel the remaining tasks."""


def mission_plan(mission: Mission, route: Route) -> Plan:
    """Return the executive's plan of a planned mission (its geofence as ENU boxes)."""
    fence = mission.geofence
    lo = hi = None
    if fence is not None:
        lo = (fence.min_x_m, fence.min_y_m, fence.min_z_m)
        hi = (fence.max_x_m, fence.max_y_m, fence.max_z_m)
    return Plan(mission.name, route, lo, hi)


def plan_mission_text(text: str, base_dir: Path, source: str = "upload") -> tuple[Mission, Route]:
    """Return a mission given as YAML text and its planned route; MissionError naming what is wrong.

    The text comes from an operator over the socket: aliases, deep nesting and oversized text are refused
    (:mod:`companion.daemon.untrusted`)."""
    mission = decode_mission(load_mission_yaml(text, source), source)
    if mission.qgc_plan is not None:
        raise MissionError(f"{source}: qgc_plan: upload the imported points (companion mission import)")
    return mission, plan_mission(mission, base_dir)


@dataclass
class _Latest:
    """The newest measurement of each kind the loop has used, for the log and the status."""

    fix: PositionFix | None = None
    fix_used_s: float = -math.inf
    attitude: AttitudeSample | None = None
    truth: GroundTruth | None = None


class Daemon:
    """companion's flight-control daemon (see the module docstring)."""

    def __init__(
        self,
        config: Config,
        *,
        clock: Clock | None = None,
        environ: Mapping[str, str] | None = None,
        scenario: str = "",
    ) -> None:
        self.config = config
        check_paths(config)  # a clear ConfigError now rather than a traceback from the first write
        local = MonotonicClock(spin_window_s=config.daemon.timer_spin_ms / 1000.0)
        self.vehicle_clock = VehicleClock(local=local) if config.daemon.clock == "vehicle" else None
        self.clock: Clock = clock or self.vehicle_clock or local
        self.log = get_logger("daemon")
        self.notifier = Notifier(dict(environ) if environ is not None else None)
        self.store = StateStore(Path(config.daemon.state_dir))
        self.log_root = Path(config.daemon.log_dir) / "flights"
        self.scenario = scenario
        observer = self.vehicle_clock.observe if self.vehicle_clock is not None and clock is None else None
        self.link = create_link(config.link, self.clock.now, observer)
        self.truth = TruthReceiver(config.link.truth, self.clock.now) if config.link.truth.enabled else None
        self.law = build_law(config)
        self.thrust = thrust_map(config)
        self.hte = hover_thrust_estimator(config)
        self.hover = self.hte.initial(config.vehicle.hover_thrust)
        self.hte_on = config.control.hover_thrust_estimator.enabled
        self.ekf: ExtendedKalmanFilter | None = None
        self.estimator_resets = 0
        self._sigma_high_since: float | None = None
        #: The last tick's verdict on the estimate ("": fit to fly on), for ``status``.
        self._problem = "no estimate yet"
        self._was_landed = True
        self.R_attitude = attitude_measurement_covariance(config)
        self.fixes: DropOldestQueue[PositionFix] = DropOldestQueue("fixes", 16)
        self.pending: list[Command] = []
        self.executive = ExecutiveState()
        self.params = config.executive.params()
        self.loop_stats = LoopStats()
        self.flight_log: FlightLogWriter | None = None
        self.latest = _Latest()
        self.previous_flight = self.store.load_flight()
        self.vision_counters: Any = None
        self.capture_stats: Any = None
        self._requests: asyncio.Queue[Request] = asyncio.Queue(maxsize=8)
        self._requests_dropped = 0
        self._upload_lock = asyncio.Lock()
        self._request_results: dict[str, str] = {}
        self._stop = asyncio.Event()
        self._started_wall = datetime.now(UTC)
        self._last_cmd: AttitudeThrustCommand | None = None
        self._last_norm = math.nan
        #: When each camera frame was handed to the daemon (by frame sequence number), for the latency split.
        self._delivered: dict[int, float] = {}
        self._last_decision: Decision | None = None
        #: When the current (or last) route started on the daemon clock: the epoch of camera fault windows.
        self._route_started_s: float | None = None
        self.camera_faults: Any = None
        self._server = ControlServer(
            Path(config.daemon.control_socket),
            self._handle,
            mode=int(config.daemon.socket_mode, 8),
            group=config.daemon.socket_group,
            max_request_bytes=config.daemon.max_request_bytes,
        )

    # --- lifecycle -----------------------------------------------------------------------------------

    def request_stop(self) -> None:
        """Ask the daemon to shut down (what SIGTERM/SIGINT do)."""
        self._stop.set()

    async def run(self, install_signal_handlers: bool = True) -> int:
        """Run until shut down; return the process exit code."""
        loop = asyncio.get_running_loop()
        # The camera and vision threads run Python too; with the default 5 ms GIL switch interval a tick
        # can wait that long for the interpreter. 0.5 ms keeps the loop's lateness well under a millisecond.
        sys.setswitchinterval(self.config.daemon.gil_switch_interval_ms / 1000.0)
        if install_signal_handlers:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, self.request_stop)
        self._load_stored_mission()
        if self.previous_flight and self.previous_flight.get("state") in {s.value for s in _LOGGED}:
            self.log.warning(
                "previous run ended during a flight; not resuming it",
                state=self.previous_flight.get("state"),
                since=self.previous_flight.get("wall_time"),
                log_dir=self.previous_flight.get("log_dir"),
            )
        await self._server.start()
        self.log.info(
            "companion daemon started",
            version=__version__,
            socket=str(self._server.path),
            connection=self.config.link.connection,
            law=self.config.control.law,
        )
        vision_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vision")
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self.link.run(), name="mavlink")
                if self.truth is not None:
                    tg.create_task(self.truth.run(), name="truth")
                tg.create_task(self._vision_task(vision_pool), name="vision")
                tg.create_task(self._request_task(), name="requests")
                tg.create_task(self._control_task(), name="control")
        except* DaemonStopped:
            pass
        finally:
            self.notifier.stopping()
            self._close_flight_log("daemon stopped", wait_s=5.0)
            await self._server.close()
            vision_pool.shutdown(wait=False, cancel_futures=True)
            self.store.save_flight(self._flight_record())
            self.log.info("companion daemon stopped", flights=self.executive.flights_completed)
        return 0

    def _load_stored_mission(self) -> None:
        text = self.store.load_mission_text()
        if text is None:
            return
        try:
            mission, route = plan_mission_text(text, self.store.state_dir, str(self.store.mission_path))
        except MissionError as exc:
            self.log.error("stored mission no longer plans; ignoring it", error=str(exc))
            return
        self.pending.append(LoadPlan(mission_plan(mission, route)))

    # --- the 100 Hz loop -------------------------------------------------------------------------------

    async def _control_task(self) -> None:
        period = 1.0 / self.config.control.rate_hz
        ready_sent = False
        shutdown_sent = False
        shutdown_deadline = math.inf
        next_watchdog = 0.0
        next_status = 0.0
        async for tick in Ticker(self.clock, period):
            work0 = time.perf_counter()
            self.loop_stats.record(tick)
            now = tick.now_s
            if self._stop.is_set() and not shutdown_sent:
                self.pending.append(Shutdown())
                shutdown_sent = True
                shutdown_deadline = now + self.config.daemon.shutdown_timeout_s
            decision = self._tick(now, tick.due_s, tick.lateness_s)
            if not ready_sent:
                self.notifier.ready(f"state {decision.state.value}")
                ready_sent = True
            wd = self.notifier.watchdog_interval_s
            if wd is not None and now >= next_watchdog:
                self.notifier.watchdog()  # from the loop itself: a hung loop is restarted by systemd
                next_watchdog = now + wd
            if now >= next_status:
                self.notifier.status(self._status_line())
                next_status = now + 1.0
            self.loop_stats.record_work(time.perf_counter() - work0)
            if shutdown_sent and (decision.may_exit or now >= shutdown_deadline):
                if not decision.may_exit:
                    self.log.error("shutdown timeout: stopping while the vehicle may still be airborne")
                raise DaemonStopped

    def _tick(self, now: float, due: float, lateness_s: float) -> Decision:
        """Run one control tick; return the executive's decision."""
        work0 = time.perf_counter()
        status = self.link.vehicle_status()
        state = self._estimate(now)
        health = self.ekf.health() if self.ekf is not None else None
        commands = tuple(self.pending)
        self.pending.clear()
        landed = status.landed_state is LandedState.ON_GROUND or (
            status.landed_state is LandedState.UNDEFINED and not status.armed
        )
        if self._was_landed and not landed and self.ekf is not None:
            self.ekf.reset_disturbance(self.config.estimator.initial_sigma.disturbance_m_s2)
            if self.flight_log is not None:
                self.flight_log.event(now, "lift-off: disturbance estimate restarted")
        self._was_landed = landed
        self._problem = problem = self._estimator_problem(health)
        obs = Observation(
            t_s=now,
            link_ok=status.connected,
            vehicle_mode=status.mode_name if status.connected else None,
            armed=status.armed,
            landed=landed,
            estimator_ok=not problem,
            estimator_problem=problem,
            fix_age_s=health.last_fix_age_s if health is not None else math.inf,
            position_m=None if state is None else state.position_m,
            yaw_rad=0.0 if state is None else float(state.euler_rad[2]),
        )
        previous = self.executive.flight
        self.executive, decision = step(self.executive, obs, commands, self.params)
        self._last_decision = decision
        for text in decision.events:
            self.log.info("executive", transition=text, t_s=round(now, 3))
            if self.flight_log is not None:
                self.flight_log.event(now, text)
        for text in decision.refusals:
            self.log.warning("executive refused", reason=text)
        if decision.state is not previous:
            self._on_state_change(now, previous, decision.state)
        for request in decision.requests:
            try:
                self._requests.put_nowait(request)
            except asyncio.QueueFull:
                self._requests_dropped += 1
        if decision.reset_controller:
            self.law.reset()

        cmd: AttitudeThrustCommand | None = None
        ref: ReferenceSample | None = None
        norm = math.nan
        if decision.stream and decision.reference is not None and state is not None:
            ref = decision.reference.sample(now + self.law.lookahead_s)
            cmd = self.law.command(state, ref)
            norm = self.thrust_map_now().normalise(cmd.thrust_n)
            self.link.send_setpoint(cmd, norm)
        self._record_input(now, cmd, norm, status.mode_name)
        self._update_hover_thrust(now, norm, state)
        self._log_row(now, due, lateness_s, decision, state, cmd, norm, work0)
        self._last_cmd, self._last_norm = cmd, norm
        return decision

    def thrust_map_now(self) -> Any:
        """Return the thrust map with the current hover-thrust estimate."""
        return self.thrust.with_hover_thrust(self.hover.hover_thrust)

    def _estimate(self, now: float) -> VehicleState | None:
        """Fuse what arrived since the last tick, in validity-time order, and predict to ``now``."""
        attitude = self.link.attitude.take()
        fixes = self.fixes.drain()
        if attitude is not None:
            self.latest.attitude = attitude
        if self.truth is not None:
            self.latest.truth = self.truth.truth.peek()
        ekf = self.ekf
        if ekf is not None and self._needs_reset(ekf):
            # The gate refuses every fix: the estimate ran away (e.g. touchdown while PX4 flew the landing and
            # the filter assumed a hover). Off the route, start again from the camera; on it, the executive's
            # estimator failsafe has already acted.
            self.log.warning(
                "estimator reset: camera fixes refused in a row", state=self.executive.flight.value
            )
            if self.flight_log is not None:
                self.flight_log.event(now, "estimator reset: camera fixes refused in a row")
            self.estimator_resets += 1
            ekf = self.ekf = None
        if ekf is None:
            ekf = self.ekf = self._init_ekf(fixes)
            if ekf is None:
                return None
            fixes = []
        measurements: list[AttitudeSample | PositionFix] = [*fixes]
        if attitude is not None:
            measurements.append(attitude)
        measurements.sort(key=lambda m: m.t_s)
        for m in measurements:
            if isinstance(m, AttitudeSample):
                ekf.update_attitude(m.t_s, m.euler_rad, m.body_rates_rad_s, self.R_attitude)
            else:
                ekf.update_position(m.t_s, m.position_m, m.covariance_m2)
                self.latest.fix = m
        ekf.predict(now)
        return ekf.state()

    def _needs_reset(self, ekf: ExtendedKalmanFilter) -> bool:
        """Return whether the filter must restart: fixes refused in a row while we are not flying a route."""
        if self.executive.flight in (FlightState.TAKEOFF, FlightState.ROUTE):
            return False
        health = ekf.health()
        return (not health.finite) or (
            health.consecutive_position_rejections >= self.config.executive.max_consecutive_rejections
        )

    def _init_ekf(self, fixes: list[PositionFix]) -> ExtendedKalmanFilter | None:
        """Return the filter started at the newest fix with the latest attitude (velocity zero, P0 from
        the config), or None while either is missing."""
        att = self.latest.attitude
        if not fixes or att is None:
            if fixes:
                self.latest.fix = fixes[-1]
            return None
        fix = fixes[-1]
        self.latest.fix = fix
        P0 = ekf_initial_covariance(self.config)
        n = P0.shape[0]
        x0 = np.zeros(n)
        x0[POS] = fix.position_m
        x0[EUL] = att.euler_rad
        x0[EUL.stop : N_STATE] = frames.euler_rates_from_body_rates(att.euler_rad, att.body_rates_rad_s)
        t0 = max(fix.t_s, att.t_s)
        u0 = self._hold_input(att.euler_rad)
        self.log.info("estimator started", position_m=[round(float(v), 3) for v in fix.position_m])
        return ExtendedKalmanFilter(ekf_settings(self.config), t0, x0, P0, u0)

    def _hold_input(self, euler: np.ndarray) -> np.ndarray:
        """Return the input that models 'the autopilot holds this attitude at level thrust'."""
        m, g = self.config.vehicle.mass_kg, self.config.vehicle.gravity_m_s2
        tilt = max(math.cos(float(euler[0])) * math.cos(float(euler[1])), 0.2)
        return np.array([m * g / tilt, float(euler[0]), float(euler[1]), float(euler[2])])

    def _record_input(self, now: float, cmd: AttitudeThrustCommand | None, norm: float, mode: str) -> None:
        """Tell the EKF what acts on the vehicle: our command in OFFBOARD; otherwise a guess ('attitude
        held at level thrust') marked unknown, so the filter widens its process noise and the camera fixes
        carry it through the pilot's or PX4's manoeuvres (a touchdown under LAND, a pilot's POSCTL flight)."""
        if self.ekf is None:
            return
        if cmd is not None and mode == MODE_OFFBOARD:
            u = np.array([self.thrust_map_now().newtons(norm), cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad])
            self.ekf.set_input(now, u)
            return
        att = self.latest.attitude
        euler = att.euler_rad if att is not None else self.ekf.state().euler_rad
        self.ekf.set_input(now, self._hold_input(euler), known=False)

    def _update_hover_thrust(self, now: float, norm: float, state: VehicleState | None) -> None:
        """Refine the hover thrust from the IMU's vertical acceleration while we command the thrust."""
        imu = self.link.imu.take()
        if not self.hte_on or imu is None or state is None or not math.isfinite(norm):
            return
        if self.link.vehicle_status().mode_name != MODE_OFFBOARD:
            return
        R = frames.rotation_matrix_from_euler(state.euler_rad)
        accel_up = float((R @ imu.specific_force_flu_m_s2)[2]) - self.config.vehicle.gravity_m_s2
        tilt_cos = math.cos(float(state.euler_rad[0])) * math.cos(float(state.euler_rad[1]))
        self.hover = self.hte.update(self.hover, 1.0 / self.link_imu_rate(), accel_up, norm, tilt_cos)

    def link_imu_rate(self) -> float:
        """Return the expected IMU rate, Hz (the step of the hover-thrust random walk)."""
        return max(self.config.link.imu_rate_hz, 1.0)

    def _estimator_problem(self, health: EstimatorHealth | None) -> str:
        """Return why the estimate is unfit to fly on ("" when it is fit: finite, tight enough, fixes not
        all refused).

        "Tight enough" is judged while fixes arrive, and only a sigma that stays high for
        ``executive.sigma_grace_s`` counts. During a camera gap the position sigma grows by design
        (the disturbance states' random walk: ~0.15 m after 1.3 s) and the gap is bounded by
        ``executive.max_fix_age_s`` instead — judging the sigma there too landed every gap longer than
        ~1.3 s, whatever max_fix_age_s said.
        """
        if health is None:
            return "no estimate yet"
        ex = self.config.executive
        if not health.finite:
            return "not finite"
        fresh = health.last_fix_age_s <= _FRESH_FIX_S
        if fresh and health.position_sigma_m > ex.max_position_sigma_m:
            if self._sigma_high_since is None:
                self._sigma_high_since = health.t_s
            if health.t_s - self._sigma_high_since >= ex.sigma_grace_s:
                return f"position sigma {health.position_sigma_m:.3f} m > {ex.max_position_sigma_m:g}"
        else:
            self._sigma_high_since = None
        if not fresh and health.last_fix_age_s > ex.max_fix_age_s:
            return f"no fix for {health.last_fix_age_s:.1f} s"
        if health.consecutive_position_rejections >= ex.max_consecutive_rejections:
            return f"{health.consecutive_position_rejections} fixes in a row refused by the gate"
        return ""

    # --- flight log ------------------------------------------------------------------------------------

    def _on_state_change(self, now: float, previous: FlightState, new: FlightState) -> None:
        if new is FlightState.ROUTE:
            self._route_started_s = now
        if new in _LOGGED and self.flight_log is None:
            self._open_flight_log(now)
        elif new not in _LOGGED and self.flight_log is not None:
            self._close_flight_log(f"{previous.value} -> {new.value}")
        # Written (and fsync'ed) by the store's thread: the loop never waits for the disk here.
        self.store.save_flight_soon(self._flight_record())

    def _flight_record(self) -> dict[str, Any]:
        return {
            "state": self.executive.flight.value,
            "reason": self.executive.reason,
            "wall_time": datetime.now(UTC).isoformat(),
            "log_dir": str(self.flight_log.directory) if self.flight_log is not None else None,
            "flights_completed": self.executive.flights_completed,
        }

    def _open_flight_log(self, now: float) -> None:
        plan = self.executive.flying or self.executive.plan
        name = plan.name if plan is not None else "flight"
        directory = new_flight_directory(self.log_root, name)
        meta = {
            "version": __version__,
            "mission": name,
            "scenario": self.scenario or name,
            "law": self.config.control.law,
            "started": datetime.now(UTC).isoformat(),
            "t0_s": now,
            "config": to_builtins(self.config),
            "mission_text": self.store.load_mission_text(),
        }
        delay_s = self.config.daemon.faults.log_write_delay_ms / 1000.0
        slow_disk = functools.partial(time.sleep, delay_s) if delay_s > 0.0 else None  # fault injection
        try:
            self.flight_log = FlightLogWriter(
                directory,
                meta,
                flush_interval_s=self.config.daemon.log_flush_interval_s,
                fsync=self.config.daemon.log_fsync,
                queue_rows=self.config.daemon.log_queue_rows,
                before_write=slow_disk,
            )
        except OSError as exc:
            self.log.error(
                "cannot open the flight log; flying without it", directory=str(directory), error=str(exc)
            )
            return
        self.log.info("flight log opened", directory=str(directory))

    def _close_flight_log(self, reason: str, wait_s: float = 0.0) -> None:
        """Close the flight log; from the loop without waiting (its thread finishes writing by itself)."""
        log = self.flight_log
        if log is None:
            return
        self.flight_log = None
        log.event(self.clock.now(), f"log closed: {reason}")
        log.close(timeout_s=wait_s)
        # A snapshot: rows and events still queued here are written by the log's thread before it closes.
        self.log.info("flight log closing", directory=str(log.directory), **log.stats())

    def _log_row(
        self,
        now: float,
        due: float,
        lateness_s: float,
        decision: Decision,
        state: VehicleState | None,
        cmd: AttitudeThrustCommand | None,
        norm: float,
        work0: float,
    ) -> None:
        log = self.flight_log
        if log is None:
            return
        nan3 = (math.nan,) * 3
        ref = decision.reference.sample(now) if decision.reference is not None else None
        phase = ""
        if self.executive.flight is FlightState.ROUTE and ref is not None:
            phase = ref.phase.value
        truth = self.latest.truth
        if truth is not None and math.isfinite(truth.t_s):
            # Extrapolate the (10-40 ms old) truth to this tick so metrics compare like with like.
            dt = now - truth.t_s
            true_p = tuple(truth.position_m + truth.velocity_m_s * dt) if 0.0 <= dt < 0.2 else nan3
            true_v = tuple(truth.velocity_m_s) if 0.0 <= dt < 0.2 else nan3
            true_e = tuple(frames.euler_from_quaternion(truth.attitude_wxyz)) if 0.0 <= dt < 0.2 else nan3
        else:
            true_p = true_v = true_e = nan3
        fix = self.latest.fix
        fix_p = tuple(fix.position_m) if fix is not None else nan3
        fix_age = now - fix.t_s if fix is not None else math.nan
        latency = pipeline = math.nan
        if fix is not None and cmd is not None and fix.t_s > self.latest.fix_used_s:
            sent = self.clock.now()
            latency = (sent - fix.t_s) * 1000.0  # capture -> this command sent
            delivered = self._delivered.pop(fix.frame_seq, None)
            if delivered is not None:
                pipeline = (sent - delivered) * 1000.0  # frame handed over -> command: what the daemon adds
            self.latest.fix_used_s = fix.t_s
        att = self.latest.attitude
        x = state
        w = tuple(x.disturbance_m_s2) if x is not None else nan3
        row = (
            now,
            due,
            self.executive.flight.value,
            phase,
            1 if decision.stream else 0,
            *(tuple(ref.position_m) if ref is not None else nan3),
            *(tuple(ref.velocity_m_s) if ref is not None else nan3),
            ref.yaw_rad if ref is not None else math.nan,
            *(tuple(x.position_m) if x is not None else nan3),
            *(tuple(x.velocity_m_s) if x is not None else nan3),
            *(tuple(x.euler_rad) if x is not None else nan3),
            *w,
            *true_p,
            *true_v,
            *true_e,
            *fix_p,
            fix_age,
            *(tuple(att.euler_rad) if att is not None else nan3),
            *((cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad) if cmd is not None else nan3),
            cmd.thrust_n if cmd is not None else math.nan,
            norm,
            self.hover.hover_thrust,
            lateness_s * 1000.0,
            (time.perf_counter() - work0) * 1000.0,
            latency,
            pipeline,
        )
        assert len(row) == len(COLUMNS)
        log.row(row)

    # --- autopilot requests ------------------------------------------------------------------------------

    async def _request_task(self) -> None:
        calls = {
            Request.ARM: self.link.arm,
            Request.OFFBOARD: self.link.request_offboard,
            Request.LAND: self.link.land,
        }
        while True:
            request = await self._requests.get()
            result = await calls[request]()
            self._request_results[request.value] = str(result)
            self.log.info("autopilot request", request=request.value, result=str(result))
            if self.flight_log is not None:
                self.flight_log.event(self.clock.now(), f"request {request.value}: {result}")

    # --- vision --------------------------------------------------------------------------------------------

    async def _vision_task(self, pool: ThreadPoolExecutor) -> None:
        from companion.sim.camera import TruePose
        from companion.vision.camera import ThreadedCapture, open_source
        from companion.vision.faults import FaultyFrameSource
        from companion.vision.pipeline import VisionPipeline

        def true_pose() -> TruePose | None:
            truth = self.truth.truth.peek() if self.truth is not None else None
            if truth is None:
                return None
            now = self.clock.now()
            dt = min(max(now - truth.t_s, 0.0), 0.1)
            return TruePose(now, truth.position_m + truth.velocity_m_s * dt, truth.attitude_wxyz)

        loop = asyncio.get_running_loop()

        def fault_event(text: str) -> None:  # called in the capture thread
            loop.call_soon_threadsafe(self._camera_fault_event, text)

        try:
            pipeline = VisionPipeline.from_config(self.config)
            source = open_source(self.config, self.clock.now, truth=true_pose)
            if self.config.camera.faults.windows:
                synthetic = self.config.camera.synthetic
                source = self.camera_faults = FaultyFrameSource(
                    source,
                    self.config.camera.faults,
                    self.clock.now,
                    epoch=lambda: self._route_started_s,
                    dictionary=self.config.vision.dictionary,
                    levels=(synthetic.black, synthetic.white),
                    on_event=fault_event,
                )
        except CompanionError as exc:
            self.log.error("camera unavailable: flying is refused until it works", error=str(exc))
            await self._stop.wait()
            return
        capture = ThreadedCapture(source)
        capture.start()
        try:
            while True:
                frame = await capture.next()
                self.capture_stats = capture.stats
                if frame is None:
                    self.log.error("camera stream ended", error=capture.last_error)
                    await self._stop.wait()
                    return
                self._delivered[frame.seq] = self.clock.now()
                while len(self._delivered) > 64:  # frames whose fix was refused are never looked up
                    self._delivered.pop(next(iter(self._delivered)))
                predicted = None
                if self.ekf is not None:
                    predicted = frames.quaternion_from_euler(self.ekf.state().euler_rad)
                fix = await loop.run_in_executor(pool, pipeline.process, frame, predicted)
                self.vision_counters = pipeline.counters
                if fix is not None:
                    self.fixes.put(fix)
                    self.link.forward_position_fix(fix)
        finally:
            await asyncio.to_thread(capture.stop)

    def _camera_fault_event(self, text: str) -> None:
        self.log.warning("injected fault", fault=text)
        if self.flight_log is not None:
            self.flight_log.event(self.clock.now(), text)

    # --- operator requests ---------------------------------------------------------------------------------

    async def _handle(self, request: dict[str, Any]) -> dict[str, Any]:
        cmd = request["cmd"]
        if cmd == "status":
            return {"ok": True, **self.status()}
        if cmd == "start":
            # A plan uploaded a moment ago waits in ``pending`` for the next tick: judge with it loaded.
            state = self.executive
            for command in self.pending:
                if isinstance(command, LoadPlan):
                    state = replace(state, plan=command.plan)
            why = can_start(state)
            if why is not None:
                return {"ok": False, "error": f"start refused: {why}"}
            self.pending.append(Start())
            return {"ok": True, "message": "starting"}
        if cmd == "abort":
            self.pending.append(Abort("operator abort"))
            return {"ok": True, "message": "abort requested"}
        if cmd == "land":
            self.pending.append(Land())
            return {"ok": True, "message": "landing requested"}
        if cmd == "mission.upload":
            text = request.get("text")
            if not isinstance(text, str):
                raise TypeError("'text' must be a string holding the mission YAML")
            name = str(request.get("name", "upload"))[:200]
            # Parsing and planning take up to ~1 s for a big mission: in a thread, never on the loop, and
            # one at a time (a flood of uploads queues here instead of loading every core).
            async with self._upload_lock:
                mission, route = await asyncio.to_thread(plan_mission_text, text, self.store.state_dir, name)
                await asyncio.to_thread(self.store.save_mission, text)  # fsync'ed: off the loop too
            self.pending.append(LoadPlan(mission_plan(mission, route)))
            return {"ok": True, **self._mission_summary(mission.name, route)}
        if cmd == "mission.show":
            stored = self.store.load_mission_text()
            if stored is None:
                return {"ok": False, "error": "no mission uploaded"}
            plan = self.executive.plan
            summary = self._mission_summary(plan.name, plan.route) if plan is not None else {}
            return {"ok": True, "text": stored, **summary}
        return {"ok": False, "error": f"unknown command {cmd!r}"}

    @staticmethod
    def _mission_summary(name: str, route: Any) -> dict[str, Any]:
        out: dict[str, Any] = {"name": name, "duration_s": round(float(route.duration_s), 3)}
        if isinstance(route, Route):
            out["length_m"] = round(route.length_m, 4)
            out["corners"] = sum(1 for c in route.corners if c.turn != 0)
        return out

    def status(self) -> dict[str, Any]:
        """Return the daemon's status: state, link, estimator, rates, queue drops, loop jitter, counters."""
        st = self.link.vehicle_status()
        now = self.clock.now()
        health = self.ekf.health() if self.ekf is not None else None
        plan = self.executive.plan
        queues: dict[str, Any] = {
            "fixes": self.fixes.stats(),
            "attitude_mailbox": {"puts": self.link.attitude.puts, "drops": self.link.attitude.drops},
            "imu_mailbox": {"puts": self.link.imu.puts, "drops": self.link.imu.drops},
            "requests": {"depth": self._requests.qsize(), "drops": self._requests_dropped},
            "delivered_frames": {"depth": len(self._delivered)},
        }
        if self.capture_stats is not None:
            queues["camera"] = asdict(self.capture_stats)
        if self.flight_log is not None:
            queues["flight_log"] = self.flight_log.stats()
        return {
            "state": self.executive.flight.value,
            "reason": self.executive.reason,
            "t_s": now,
            "uptime_s": (datetime.now(UTC) - self._started_wall).total_seconds(),
            "link": {
                "ok": st.connected,
                "mode": st.mode_name,
                "armed": st.armed,
                "landed_state": st.landed_state.name,
                "counters": self.link.counters(),
                "requests": dict(self._request_results),
            },
            "estimator": {
                "ok": not self._problem,
                "problem": self._problem,
                "fix_age_s": None if health is None else round(health.last_fix_age_s, 3),
                "health": None if health is None else {k: v for k, v in asdict(health).items()},
                "hover_thrust": self.hover.hover_thrust,
                "states": None if self.ekf is None else self.ekf.n,
                "resets": self.estimator_resets,
            },
            "vision": None if self.vision_counters is None else asdict(self.vision_counters),
            "camera_faults": None if self.camera_faults is None else self.camera_faults.stats(),
            "control_socket": asdict(self._server.stats),
            "mission": None if plan is None else self._mission_summary(plan.name, plan.route),
            "loop": self.loop_stats.summary(),
            "queues": queues,
            "flights_completed": self.executive.flights_completed,
            "last_outcome": self.executive.last_outcome,
            "flight_log": None if self.flight_log is None else str(self.flight_log.directory),
            "previous_run": self.previous_flight,
        }

    def _status_line(self) -> str:
        st = self.link.vehicle_status()
        return f"{self.executive.flight.value}; vehicle {st.mode_name} {'armed' if st.armed else 'disarmed'}"


def run_daemon(config: Config, *, scenario: str = "") -> int:
    """Run the daemon in this process until SIGTERM/SIGINT; return the exit code."""
    daemon = Daemon(config, scenario=scenario)
    code = 1
    try:
        code = asyncio.run(daemon.run())
    except* CompanionError as group:
        for exc in group.exceptions:
            print(f"companion: error: {exc}", file=sys.stderr)
    return code
