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

from companion import __version__, frames
from companion.channels import DropOldestQueue
from companion.config import Config, control_law, flight_params, to_builtins
from companion.control.command import AttitudeThrustCommand
from companion.daemon.clock import Clock, LoopStats, MonotonicClock, Ticker, VehicleClock, Wakeup
from companion.daemon.control_socket import ControlServer
from companion.daemon.cpu import CpuMeter, CpuSnapshot, GcPauses
from companion.daemon.notify import Notifier
from companion.daemon.preflight import check_paths
from companion.daemon.store import StateStore
from companion.daemon.untrusted import load_mission_yaml
from companion.errors import CompanionError, MissionError
from companion.executive import (
    Abort,
    Command,
    Decision,
    ExecutiveState,
    FlightState,
    Land,
    LoadPlan,
    Request,
    Shutdown,
    Start,
    can_start,
)
from companion.flight import AutopilotStatus, FlightCore, TickInput, TickOutput
from companion.flightlog import COLUMNS, FlightLogWriter, new_flight_directory
from companion.link import create_link
from companion.link.telemetry import GroundTruth, LandedState
from companion.link.truth import TruthReceiver
from companion.log import get_logger
from companion.messages import PositionFix
from companion.missions import Mission, decode_mission, mission_plan, plan_mission
from companion.planning.route import Route

#: Flight states during which a flight log is open.
_LOGGED = {
    FlightState.ENGAGING,
    FlightState.TAKEOFF,
    FlightState.ROUTE,
    FlightState.LANDING,
    FlightState.FAILSAFE,
}


class DaemonStopped(Exception):  # noqa: N818 - a control-flow signal, not an error
    """Raised inside the TaskGroup once shutdown has finished, to cancel the remaining tasks."""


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
    """What the log needs beyond the flight core's output: the truth, and which fix was last used."""

    fix_used_s: float = -math.inf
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
        self._starvation_countdown = 0
        self._truth_euler: tuple[object, tuple[float, ...]] = (None, ())
        self._starved = ""
        #: The loop is short of CPU, short of starvation (LoopStats.shortage): named beside a failsafe.
        self._shortage = ""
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
        #: The per-tick flight logic (estimator, executive, setpoint), pure; this class feeds it.
        self.core = FlightCore(flight_params(config), control_law(config))
        #: The last tick's verdict on the estimate ("": fit to fly on), for ``status``.
        self._problem = "no estimate yet"
        self.fixes: DropOldestQueue[PositionFix] = DropOldestQueue("fixes", 16)
        #: A fix that arrives is used at once (an extra tick), not up to a control period later.
        self._fix_wakeup = Wakeup() if config.control.tick_on_fix else None
        self.pending: list[Command] = []
        self.loop_stats = LoopStats()
        self.cpu = CpuMeter()
        self.gc_pauses = GcPauses()
        self._cpu_percent = math.nan
        self._cpu_at_open: CpuSnapshot | None = None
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
        #: When the last camera frame was handed to the vision pipeline (daemon clock), s.
        self._last_frame_s = math.nan
        #: When each camera frame was handed to the daemon (by frame sequence number), for the latency split.
        self._delivered: dict[int, float] = {}
        self._last_decision: Decision | None = None
        #: The last operator start: its number, and what became of it (see _on_state_change).
        self._start: dict[str, Any] | None = None
        self._starts = 0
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
        self.gc_pauses.start()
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
            self.gc_pauses.close()
            self.log.info(
                "companion daemon stopped",
                flights=self.executive.flights_completed,
                gc=self.gc_pauses.summary(),
            )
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
        async for tick in Ticker(self.clock, period, wakeup=self._fix_wakeup):
            work0 = time.perf_counter()
            self.loop_stats.record(tick)
            now = tick.now_s
            if self._stop.is_set() and not shutdown_sent:
                self.pending.append(Shutdown())
                shutdown_sent = True
                shutdown_deadline = now + self.config.daemon.shutdown_timeout_s
            cpu0 = time.thread_time()
            # An extra tick (a fix arrived) has no lateness of its own: NaN in the log keeps the grid's.
            decision = self._tick(now, tick.due_s, math.nan if tick.extra else tick.lateness_s)
            self.cpu.add("tick", time.thread_time() - cpu0)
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
                self._cpu_percent = self.cpu.sample()
            self.loop_stats.record_work(time.perf_counter() - work0)
            if shutdown_sent and (decision.may_exit or now >= shutdown_deadline):
                if not decision.may_exit:
                    self.log.error("shutdown timeout: stopping while the vehicle may still be airborne")
                raise DaemonStopped

    @property
    def executive(self) -> ExecutiveState:
        """Return the mission executive's state (kept by the flight core)."""
        return self.core.executive

    def _starvation(self) -> str:
        """Return the loop's starvation verdict, judged every 10th tick (it sorts ~2 s of lateness)."""
        self._starvation_countdown -= 1
        if self._starvation_countdown <= 0:
            self._starvation_countdown = 10
            ex = self.config.executive
            self._starved = self.loop_stats.starvation(ex.starved_skipped_fraction, ex.starved_late_p90_s)
            self._shortage = self.loop_stats.shortage()
        return self._starved

    def _tick(self, now: float, due: float, lateness_s: float) -> Decision:
        """Run one control tick; return the executive's decision."""
        work0 = time.perf_counter()
        status = self.link.vehicle_status()
        landed = status.landed_state is LandedState.ON_GROUND or (
            status.landed_state is LandedState.UNDEFINED and not status.armed
        )
        if self.truth is not None:
            self.latest.truth = self.truth.truth.peek()
        commands = tuple(self.pending)
        self.pending.clear()
        previous = self.executive.flight
        out = self.core.tick(
            TickInput(
                t_s=now,
                autopilot=AutopilotStatus(status.connected, status.mode_name, status.armed, landed),
                attitude=self.link.attitude.take(),
                fixes=tuple(self.fixes.drain()),
                imu=self.link.imu.take(),
                commands=commands,
                cpu_problem=self._starvation(),
                cpu_note=self._shortage,
            )
        )
        decision = out.decision
        self._problem = out.problem
        self._last_decision = decision
        for note in out.notes:
            self.log.info("flight core", note=note, state=self.executive.flight.value)
            if self.flight_log is not None:
                self.flight_log.event(now, note)
        for text in decision.events:
            self.log.info("executive", transition=text, t_s=round(now, 3))
            if self.flight_log is not None:
                self.flight_log.event(now, text)
            if "no camera fix" in text:
                self._say_why_no_fix(now)
        for text in decision.refusals:
            self.log.warning("executive refused", reason=text)
        if decision.state is not previous:
            self._on_state_change(now, previous, decision.state)
        for request in decision.requests:
            try:
                self._requests.put_nowait(request)
            except asyncio.QueueFull:
                self._requests_dropped += 1
        if out.command is not None:
            self.link.send_setpoint(out.command, out.thrust_normalised)
        self._log_row(now, due, lateness_s, out, work0, status.mode_name)
        return decision

    @property
    def ekf(self) -> Any:
        """Return the flight core's filter (None before the first fix)."""
        return self.core.ekf

    @property
    def hover(self) -> Any:
        """Return the current hover-thrust estimate."""
        return self.core.hover

    # --- flight log ------------------------------------------------------------------------------------

    def _on_state_change(self, now: float, previous: FlightState, new: FlightState) -> None:
        if new is FlightState.ROUTE:
            self._route_started_s = now
        if previous is FlightState.ENGAGING and self._start is not None:
            # What became of the operator's start: engaged, or fell back and why (companion start waits
            # for this and prints it; status keeps the last one).
            engaged = new is FlightState.TAKEOFF
            self._start = {
                **self._start,
                "state": "engaged" if engaged else "fell_back",
                "reason": self.executive.reason,
                "t_s": round(now, 3),
            }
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
        self._cpu_at_open = self.cpu.snapshot(self._sections_timed_elsewhere())
        self.log.info("flight log opened", directory=str(directory))

    def _close_flight_log(self, reason: str, wait_s: float = 0.0) -> None:
        """Close the flight log; from the loop without waiting (its thread finishes writing by itself)."""
        log = self.flight_log
        if log is None:
            return
        self.flight_log = None
        if self._cpu_at_open is not None:
            # Where this flight's CPU went, kept with its log: the figure a Pi's budget is judged by.
            spent = self.cpu.since(self._cpu_at_open, self._sections_timed_elsewhere())
            log.event(self.clock.now(), "cpu", **spent)
            self._cpu_at_open = None
        log.event(self.clock.now(), f"log closed: {reason}")
        log.close(timeout_s=wait_s)
        # A snapshot: rows and events still queued here are written by the log's thread before it closes.
        self.log.info("flight log closing", directory=str(log.directory), **log.stats())

    def _log_row(
        self, now: float, due: float, lateness_s: float, out: TickOutput, work0: float, mode: str
    ) -> None:
        log = self.flight_log
        if log is None:
            return
        nan3 = (math.nan,) * 3
        decision, x, cmd, norm = out.decision, out.state, out.command, out.thrust_normalised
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
            if truth is not self._truth_euler[0]:  # a new sample: its Euler angles once, not every tick
                self._truth_euler = (truth, tuple(frames.euler_from_quaternion(truth.attitude_wxyz)))
            true_e = self._truth_euler[1] if 0.0 <= dt < 0.2 else nan3
        else:
            true_p = true_v = true_e = nan3
        fix = self.core.latest_fix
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
        att = self.core.latest_attitude
        imu = self.core.latest_imu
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
            self.core.hover.hover_thrust,
            lateness_s * 1000.0,
            (time.perf_counter() - work0) * 1000.0,
            latency,
            pipeline,
            out.kind.value,
            (now - att.t_s) * 1000.0 if att is not None else math.nan,
            self._cpu_percent,
            *(tuple(imu.specific_force_flu_m_s2) if imu is not None else nan3),
            (now - truth.t_s) * 1000.0 if truth is not None else math.nan,
            mode,
            *(self.core.ekf.tilt_bias_rad if self.core.ekf is not None else (math.nan, math.nan)),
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
        from companion.vision.camera import ThreadedCapture, open_source
        from companion.vision.faults import FaultyFrameSource
        from companion.vision.pipeline import VisionPipeline

        loop = asyncio.get_running_loop()

        def fault_event(text: str) -> None:  # called in the capture thread
            loop.call_soon_threadsafe(self._camera_fault_event, text)

        try:
            pipeline = VisionPipeline.from_config(self.config)
            source = open_source(self.config, self.clock.now)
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
                self._delivered[frame.seq] = self._last_frame_s = self.clock.now()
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
                    if self._fix_wakeup is not None:
                        self._fix_wakeup.set()
        finally:
            await asyncio.to_thread(capture.stop)

    def _say_why_no_fix(self, now: float) -> None:
        """Log (and put in the flight log) what the camera path last did: frames read, rejected and why."""
        delivered = self._last_frame_s
        counters = self.vision_counters
        rejects = {} if counters is None else {k: v for k, v in asdict(counters).items() if v}
        capture = asdict(self.capture_stats) if self.capture_stats is not None else "none"
        text = (
            f"camera: last frame handed over {now - delivered:.2f} s ago; "
            f"capture (at that frame) {capture}; vision {rejects}"
        )
        self.log.warning("no camera fix", detail=text)
        if self.flight_log is not None:
            self.flight_log.event(now, text)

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
            self._starts += 1
            self._start = {
                "id": self._starts,
                "state": "engaging",
                "reason": "",
                "t_s": round(self.clock.now(), 3),
            }
            return {"ok": True, "message": "starting", "start_id": self._starts}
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
                "hover_thrust": self.core.hover.hover_thrust,
                "hover_thrust_stale_imu": self.core.hte_stale_imu,
                "states": None if self.ekf is None else self.ekf.n,
                "resets": self.core.estimator_resets,
                "airborne": self.core.airborne,
                "tilt_bias": self._tilt_bias_status(),
            },
            "vision": None if self.vision_counters is None else asdict(self.vision_counters),
            "camera_faults": None if self.camera_faults is None else self.camera_faults.stats(),
            "control_socket": asdict(self._server.stats),
            "mission": None if plan is None else self._mission_summary(plan.name, plan.route),
            "loop": self.loop_stats.summary(),
            "cpu": self._cpu_summary(),
            "queues": queues,
            "flights_completed": self.executive.flights_completed,
            "last_outcome": self.executive.last_outcome,
            "last_start": self._start,
            "flight_log": None if self.flight_log is None else str(self.flight_log.directory),
            "previous_run": self.previous_flight,
        }

    def _tilt_bias_status(self) -> dict[str, Any] | None:
        """Return the autopilot's tilt bias as the model applies it (deg) and the camera attitudes used."""
        tilt = self.core.tilt_bias
        if tilt is None:
            return None
        roll, pitch = self.ekf.tilt_bias_rad if self.ekf is not None else tilt.bias_rad
        return {
            "roll_deg": round(math.degrees(roll), 3),
            "pitch_deg": round(math.degrees(pitch), 3),
            "camera_attitudes_used": tilt.accepted,
            "camera_attitudes_refused": tilt.refused,
        }

    def _cpu_summary(self) -> dict[str, Any]:
        out = self.cpu.summary()
        out["gc"] = self.gc_pauses.summary()
        sections = dict(out["loop_sections_cpu_s"])  # type: ignore[call-overload]
        sections.update({k: round(v, 3) for k, v in self._sections_timed_elsewhere().items()})
        out["loop_sections_cpu_s"] = sections
        return out

    def _sections_timed_elsewhere(self) -> dict[str, float]:
        """Return the CPU seconds of the loop sections that the link and the truth receiver time."""
        out: dict[str, float] = {}
        receive = getattr(self.link, "receive_cpu_s", None)
        if receive is not None:
            out["mavlink_receive"] = float(receive)
        if self.truth is not None:
            out["truth_receive"] = self.truth.receive_cpu_s
        return out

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
