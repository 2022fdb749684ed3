"""Whole flights in lockstep: the daemon's flight core against the embedded PX4-like vehicle, no sockets.

The real-time ``companion sim`` runs the daemon over loopback UDP with rendered camera images; this runs
the same :class:`companion.flight.FlightCore` (estimator, executive, take-off, control law, hover thrust)
against :class:`companion.sim.vehicle.SimulatedVehicle` (PX4's modes, arming, OFFBOARD rules, ground
contact, its MAVLink streams) on a simulated clock, from the ground to the ground, with the real-time
pipeline's timing effects modelled (:class:`PipelineTiming`): camera fixes that arrive 60-150 ms after
capture with range-dependent noise (an external camera looking down, as the synthetic one), loop ticks
that run late, telemetry and setpoints that take time on the wire. So hundreds of take-offs, with seeds
and timings varied, take seconds — which is how a one-in-three take-off failure is caught.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from companion import frames
from companion.config import Config, control_law, flight_params, load_config
from companion.executive import FlightState, LoadPlan, Plan, Request, Start
from companion.flight import AutopilotStatus, FlightCore, TickInput
from companion.link import px4
from companion.link.codec import MavlinkMessage
from companion.link.mavlink_link import stream_requests
from companion.link.telemetry import LandedState, attitude_from_attitude, imu_from_highres
from companion.messages import AttitudeSample, ImuSample, PositionFix
from companion.missions import load_and_plan, mission_plan
from companion.sim.scenarios import Scenario, load_scenario
from companion.sim.vehicle import SimulatedVehicle, VehicleSimConfig
from companion.state import EUL, POS

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PipelineTiming:
    """The real-time pipeline's timing and camera quality, as the lockstep flight models them."""

    #: Camera frame rate, Hz, and the time from capture to the fix reaching the loop, s (uniform range):
    #: exposure + transfer + detection + the hand-over (``companion sim`` on a loaded 2-core VM: capture ->
    #: setpoint median 111 ms, p90 142 ms).
    camera_rate_hz: float = 20.0
    fix_latency_s: tuple[float, float] = (0.07, 0.16)
    #: Camera noise: lateral sigma per metre of range, range sigma per metre squared (an external camera
    #: 4 m above the ground sees the grounded marker at ~1 cm lateral, ~4 cm in range).
    lateral_sigma_per_m: float = 0.0025
    range_sigma_per_m2: float = 0.0022
    #: Where the camera is (ENU, m): fixes get their range-dependent noise from it; it looks straight down.
    camera_position_m: tuple[float, float, float] = (1.0, 1.0, 4.0)
    #: The marker pose's attitude noise per axis, rad (the synthetic camera measured 0.16-0.45 deg).
    attitude_sigma_rad: float = math.radians(0.3)
    #: A tick runs late by up to ``tick_lateness_s`` (uniform); one in ``late_fraction`` by up to
    #: ``late_s`` more (the same run measured lateness p90 5.7 ms, p99 13 ms); and at a tick with
    #: probability ``stall_probability`` the process stalls for up to ``stall_s`` (a host stall, or the
    #: daemon starved of CPU): no tick runs and nothing is received until it ends, then the ticker skips
    #: to the latest grid point and the receive path finds the backlog.
    tick_lateness_s: float = 0.002
    late_fraction: float = 0.1
    late_s: float = 0.012
    stall_probability: float = 0.005
    stall_s: float = 0.12
    #: Autopilot -> companion and companion -> autopilot wire delay, s (uniform range).
    downlink_delay_s: tuple[float, float] = (0.0005, 0.004)
    uplink_delay_s: tuple[float, float] = (0.0005, 0.004)
    #: Camera dropouts: (start, duration) in s after the route starts; frames captured inside are lost.
    dropouts: tuple[tuple[float, float], ...] = ()


@dataclass
class FlightSimResult:
    """How a lockstep flight went: where it ended, what happened, and the per-tick trace."""

    reached_route: bool
    completed: bool
    outcome: str
    events: list[tuple[float, str]]
    #: Per tick (numpy arrays): t, state, setpoint kind, true, estimated and reference position (ENU),
    #: commanded roll/pitch, hover-thrust estimate, whether the core judged the vehicle airborne, the
    #: autopilot's tilt error (its roll, pitch less the true ones, FLU) and the core's estimate of it.
    trace: dict[str, Any] = field(default_factory=dict)

    def first(self, text: str) -> float | None:
        """Return the time of the first event containing ``text``, or None."""
        for t, e in self.events:
            if text in e:
                return t
        return None


class _Camera:
    """Marker fixes of the true centre of mass: range-dependent noise, late arrival."""

    def __init__(self, timing: PipelineTiming, rng: np.random.Generator) -> None:
        self.timing = timing
        self.rng = rng
        self.period_s = 1.0 / timing.camera_rate_hz
        self.next_s = 0.0
        self.seq = 0
        self.cam = np.asarray(timing.camera_position_m, dtype=np.float64)

        #: When the route started (the dropouts' origin), s; inf until it has.
        self.route_start_s = math.inf

    def _dropped(self, t_s: float) -> bool:
        return any(0.0 <= t_s - self.route_start_s - a < d for a, d in self.timing.dropouts)

    def sample(
        self, t_s: float, p_true_enu: FloatArray, euler_true_enu: FloatArray
    ) -> tuple[float, PositionFix] | None:
        """Return (arrival time, fix) when a frame is due at t_s (None too when the frame is dropped)."""
        if t_s + 1e-9 < self.next_s:
            return None
        self.next_s += self.period_s
        self.seq += 1
        if self._dropped(t_s):
            return None
        tm = self.timing
        d = float(np.linalg.norm(p_true_enu - self.cam))
        sigmas = np.array([tm.lateral_sigma_per_m * d] * 2 + [tm.range_sigma_per_m2 * d * d])
        p = p_true_enu + sigmas * self.rng.standard_normal(3)
        euler = euler_true_enu + tm.attitude_sigma_rad * self.rng.standard_normal(3)
        fix = PositionFix(
            t_s=t_s,
            position_m=p,
            covariance_m2=np.diag(sigmas**2),
            attitude_wxyz=frames.quaternion_from_euler(euler),
            frame_seq=self.seq,
        )
        lo, hi = tm.fix_latency_s
        return t_s + self.rng.uniform(lo, hi), fix


class FlightSim:
    """One flight of the flight core against the simulated vehicle (see the module docstring)."""

    def __init__(
        self,
        scenario: Scenario,
        config: Config,
        plan: Plan,
        *,
        seed: int = 0,
        timing: PipelineTiming = PipelineTiming(),
        vehicle_config: VehicleSimConfig | None = None,
    ) -> None:
        self.rng = np.random.default_rng(seed)
        self.timing = timing
        self.config = config
        self.plan = plan
        vconf = vehicle_config or VehicleSimConfig(seed=seed)
        self.vehicle = SimulatedVehicle(scenario, vconf)
        self.physics_dt_s = 1.0 / vconf.physics_rate_hz
        self.core = FlightCore(flight_params(config), control_law(config))
        self.camera = _Camera(timing, self.rng)
        self.link_timeout_s = config.link.link_timeout_s
        # Messages on the wire: (arrival time, order, message), both directions.
        self._down: list[tuple[float, int, MavlinkMessage | PositionFix]] = []
        self._up: list[tuple[float, int, MavlinkMessage]] = []
        self._n = 0
        self._mode = "NONE"
        self._armed = False
        self._landed_state = LandedState.UNDEFINED
        self._last_heartbeat_s = -math.inf
        self._attitude: AttitudeSample | None = None
        self._imu: ImuSample | None = None
        self._fixes: list[PositionFix] = []
        self.events: list[tuple[float, str]] = []
        # What the link asks of PX4 on connecting: attitude and IMU at our rates, the rest stopped.
        for msg_id, rate in stream_requests(config.link):
            self.vehicle.handle(px4.set_message_interval_command(msg_id, rate).message(1, 1))

    def _send_down(self, t: float, msg: MavlinkMessage | PositionFix, delay: tuple[float, float]) -> None:
        self._n += 1
        heapq.heappush(self._down, (t + self.rng.uniform(*delay), self._n, msg))

    def _send_up(self, t: float, msg: MavlinkMessage) -> None:
        self._n += 1
        heapq.heappush(self._up, (t + self.rng.uniform(*self.timing.uplink_delay_s), self._n, msg))

    def _true_position_enu(self) -> FloatArray:
        return frames.ned_to_enu(self.vehicle.x[POS])

    def _physics_until(self, t_end: float) -> None:
        """Step the vehicle to t_end, delivering uplink messages and collecting its streams and fixes."""
        v = self.vehicle
        while v.t_s + 1e-12 < t_end:
            while self._up and self._up[0][0] <= v.t_s:
                msg = heapq.heappop(self._up)[2]
                for reply in v.handle(msg):
                    self._send_down(v.t_s, reply, self.timing.downlink_delay_s)
            v.step(self.physics_dt_s)
            for msg in v.due_messages():
                self._send_down(v.t_s, msg, self.timing.downlink_delay_s)
            shot = self.camera.sample(v.t_s, self._true_position_enu(), frames.euler_ned_to_enu(v.x[EUL]))
            if shot is not None:
                self._n += 1
                heapq.heappush(self._down, (shot[0], self._n, shot[1]))

    def _receive(self, t: float) -> None:
        """Take in every downlink message that has arrived by t (the link's receive path, simplified)."""
        while self._down and self._down[0][0] <= t:
            msg = heapq.heappop(self._down)[2]
            if isinstance(msg, PositionFix):
                self._fixes.append(msg)
                continue
            name = msg.get_type()
            if name == "HEARTBEAT":
                mode = px4.mode_of_heartbeat(msg)
                self._mode = mode.name if mode is not None else "NONE"
                self._armed = px4.armed_of_heartbeat(msg)
                self._last_heartbeat_s = t
            elif name == "ATTITUDE":
                self._attitude = attitude_from_attitude(msg, msg.time_boot_ms * 1e-3)
            elif name == "HIGHRES_IMU":
                self._imu = imu_from_highres(msg, msg.time_usec * 1e-6)
            elif name == "EXTENDED_SYS_STATE":
                self._landed_state = LandedState(int(msg.landed_state))

    def _request(self, t: float, request: Request) -> None:
        if request is Request.ARM:
            cmd = px4.arm_command(True)
        elif request is Request.OFFBOARD:
            cmd = px4.set_mode_command(px4.OFFBOARD)
        else:
            cmd = px4.land_command()
        self._send_up(t, cmd.message(1, 1))

    def run(
        self, *, start_at_s: float = 2.0, timeout_s: float = 120.0, stop_at_route: bool = False
    ) -> FlightSimResult:
        """Fly: upload the plan, start it at ``start_at_s``, run to DONE (or the route's start when
        ``stop_at_route``), at most ``timeout_s``; return what happened."""
        tm = self.timing
        period = 1.0 / self.config.control.rate_hz
        commands: list[Any] = [LoadPlan(self.plan)]
        started = False
        reached = False
        names = (
            "t",
            "state",
            "kind",
            "true",
            "est",
            "ref",
            "cmd",
            "hover",
            "airborne",
            "tilt_error",
            "tilt_bias",
        )
        trace: dict[str, list[Any]] = {k: [] for k in names}
        k = 0
        t_prev = -math.inf
        while True:
            due = k * period
            if due > timeout_s:
                break
            late = self.rng.uniform(0.0, tm.tick_lateness_s)
            if self.rng.random() < tm.late_fraction:
                late += self.rng.uniform(0.0, tm.late_s)
            if self.rng.random() < tm.stall_probability:
                late += self.rng.uniform(0.25 * tm.stall_s, tm.stall_s)
            t = max(due + late, t_prev)
            # The daemon's Ticker: after a stall, run once for the latest grid point due, skip the others.
            k += 1 + int((t - due) // period)
            t_prev = t
            self._physics_until(t)
            self._receive(t)
            if not started and t >= start_at_s and self.core.executive.flight is FlightState.READY:
                commands.append(Start())
                started = True
            landed = self._landed_state is LandedState.ON_GROUND or (
                self._landed_state is LandedState.UNDEFINED and not self._armed
            )
            link_ok = t - self._last_heartbeat_s <= self.link_timeout_s
            out = self.core.tick(
                TickInput(
                    t_s=t,
                    autopilot=AutopilotStatus(link_ok, self._mode, self._armed, landed),
                    attitude=self._attitude,
                    fixes=tuple(self._fixes),
                    imu=self._imu,
                    commands=tuple(commands),
                )
            )
            self._attitude, self._imu, self._fixes, commands = None, None, [], []
            for text in (*out.notes, *out.decision.events):
                self.events.append((t, text))
            for request in out.decision.requests:
                self._request(t, request)
            if out.command is not None:
                msg = px4.set_attitude_target(out.command, out.thrust_normalised, int(t * 1000), 1, 1)
                self._send_up(t, msg)
            state = self.core.executive.flight
            trace["t"].append(t)
            trace["state"].append(state.value)
            trace["kind"].append(out.kind.value)
            trace["true"].append(self._true_position_enu())
            trace["est"].append(out.state.position_m if out.state is not None else np.full(3, np.nan))
            trace["ref"].append(out.reference.position_m if out.reference is not None else np.full(3, np.nan))
            trace["cmd"].append(
                (out.command.roll_rad, out.command.pitch_rad) if out.command is not None else (math.nan,) * 2
            )
            trace["hover"].append(self.core.hover.hover_thrust)
            trace["airborne"].append(self.core.airborne)
            # The autopilot's tilt error (FRD roll, pitch -> FLU) and the core's estimate of it.
            e = self.vehicle.attitude_error.value_rad
            trace["tilt_error"].append((float(e[0]), -float(e[1])))
            ekf = self.core.ekf
            trace["tilt_bias"].append(ekf.tilt_bias_rad if ekf is not None else (math.nan, math.nan))
            if state is FlightState.ROUTE:
                if not reached:
                    self.camera.route_start_s = t
                reached = True
                if stop_at_route:
                    break
            if started and state is FlightState.DONE:
                break
        outcome = self.core.executive.last_outcome or self.core.executive.reason
        completed = self.core.executive.last_outcome == "route complete"
        arrays = {k: np.asarray(v) for k, v in trace.items()}
        return FlightSimResult(reached, completed, outcome, self.events, arrays)


#: The config ``companion sim`` gives the daemon (auto engage, the simulation's geofence and camera).
SIM_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "sim.yaml"


def flight_config(
    scenario: Scenario, config_path: Path | None = None, overrides: Sequence[str] = ()
) -> Config:
    """Return the daemon's config for a lockstep flight of ``scenario``: the file's (default: the one
    ``companion sim`` uses), the scenario's vehicle as the model, auto engage, the caller's overrides."""
    path = config_path or (SIM_CONFIG if SIM_CONFIG.exists() else None)
    runtime = ["executive.engage=auto"]
    return load_config(path, [*scenario.set, *runtime, *overrides], sections={"vehicle": scenario.vehicle})


def fly(
    scenario_name: str,
    mission: Path,
    *,
    seed: int = 0,
    config_path: Path | None = None,
    overrides: Sequence[str] = (),
    timing: PipelineTiming = PipelineTiming(),
    stop_at_route: bool = False,
    timeout_s: float = 120.0,
) -> FlightSimResult:
    """Return the result of flying ``mission`` from the ground on ``scenario_name``'s vehicle in lockstep."""
    scenario = load_scenario(scenario_name)
    config = flight_config(scenario, config_path, overrides)
    m, route = load_and_plan(mission)
    sim = FlightSim(scenario, config, mission_plan(m, route), seed=seed, timing=timing)
    return sim.run(stop_at_route=stop_at_route, timeout_s=timeout_s)
