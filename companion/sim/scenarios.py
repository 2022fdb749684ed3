"""Benchmark scenarios (DESIGN.md section 4): the simulated vehicle, sensors, wind and reference.

A scenario is a YAML file in ``configs/scenarios/``; ``--scenario NAME`` finds ``NAME.yaml`` there (or takes a
path). Its ``vehicle`` section is the simulated truth and, unless ``set`` says otherwise, also the model the
controller uses; ``set`` lists config overrides (``key.path=value``) applied for the run, e.g. a model error.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

import msgspec

from companion.config import Fraction, Positive, Section, Vec3, VehicleConfig, decode, read_yaml
from companion.dynamics import ConstantWind, GustyWind, WindField, no_wind
from companion.errors import ConfigError
from companion.missions import Mission, decode_mission, load_and_plan, plan_mission
from companion.planning.reference import HoverReference, ReferenceTrajectory, StepReference


class HoverSpec(Section, frozen=True, tag_field="kind", tag="hover"):
    """Hold one position."""

    position_m: Vec3 = (0.0, 0.0, 1.0)
    duration_s: Positive = 60.0
    yaw_deg: float = 0.0


class StepSpec(Section, frozen=True, tag_field="kind", tag="step"):
    """Hold ``start_m``, then a raw step to ``end_m`` at ``step_at_s``."""

    start_m: Vec3 = (0.0, 0.0, 1.0)
    end_m: Vec3 = (1.0, 0.0, 2.0)
    step_at_s: Annotated[float, msgspec.Meta(ge=0.0)] = 1.0
    duration_s: Positive = 10.0
    yaw_deg: float = 0.0


class RouteSpec(Section, frozen=True, tag_field="kind", tag="route"):
    """Fly a mission: a mission file (relative to the scenario file's directory, else configs/missions/) or an
    inline mission, with ``set`` overrides of its keys (``key=value``, e.g. ``speed_m_s=1.0``)."""

    mission: str | Mission
    set: list[str] = msgspec.field(default_factory=list)

    def route(self) -> ReferenceTrajectory:
        """Return the planned route; MissionError if the mission is invalid or infeasible."""
        if isinstance(self.mission, Mission):
            mission = self.mission
            if self.set:
                mission = decode_mission(msgspec.to_builtins(mission), "inline mission", self.set)
            return plan_mission(mission, mission_dirs()[0])
        return load_and_plan(resolve_mission(self.mission), overrides=self.set)[1]


ReferenceSpec = HoverSpec | StepSpec | RouteSpec


class WindSpec(Section, frozen=True):
    """External acceleration on the vehicle (ENU, m/s^2): a mean plus optional gusts."""

    mean_m_s2: Vec3 = (0.0, 0.0, 0.0)
    gust_std_m_s2: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0
    seed: int = 0

    def field(self) -> WindField:
        """Return the wind as a function of time."""
        if self.gust_std_m_s2 > 0.0:
            return GustyWind(self.mean_m_s2, self.gust_std_m_s2, self.seed)
        if any(self.mean_m_s2):
            return ConstantWind(self.mean_m_s2)
        return no_wind


class CameraSensorSpec(Section, frozen=True):
    """Marker position fixes (DESIGN.md section 4: 0.01 m per axis, 20 Hz, 50 ms old on arrival)."""

    sigma_m: Annotated[float, msgspec.Meta(ge=0.0)] = 0.01
    rate_hz: Positive = 20.0
    latency_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.05
    #: Latency varies uniformly by +- this, s (DESIGN.md: 30-80 ms); fixes may then arrive out of order.
    latency_jitter_s: Annotated[float, msgspec.Meta(ge=0.0, le=0.5)] = 0.0
    #: Random dropout bursts: starts per second (Poisson) and the length of each, s.
    dropout_rate_hz: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0
    dropout_duration_s: Annotated[float, msgspec.Meta(ge=0.0)] = 0.5
    #: Scheduled dropouts: [start_s, duration_s] pairs with no fixes.
    dropouts_s: list[tuple[float, float]] = msgspec.field(default_factory=list)
    #: Random outliers: probability per fix, and how far an outlier is displaced, m (random direction).
    outlier_probability: Fraction = 0.0
    outlier_m: Annotated[float, msgspec.Meta(ge=0.0)] = 0.5
    #: Scheduled outliers: the first fix captured at or after each of these times is displaced.
    outliers_at_s: list[float] = msgspec.field(default_factory=list)


_ErrorDeg = Annotated[float, msgspec.Meta(ge=0.0, le=10.0)]


class AttitudeSensorSpec(Section, frozen=True):
    """The autopilot's attitude and body-rate telemetry (0.5 deg, 0.01 rad/s, 50 Hz)."""

    sigma_deg: Annotated[float, msgspec.Meta(ge=0.0)] = 0.5
    rate_sigma_rad_s: Annotated[float, msgspec.Meta(ge=0.0)] = 0.01
    rate_hz: Positive = 50.0
    #: The autopilot's own attitude estimate error (EKF2's tilt error), roll and pitch, deg: a Gauss-Markov
    #: process of this standard deviation and correlation time. PX4's attitude controller tracks its
    #: estimate, so the true attitude is the command minus this error, and ATTITUDE reports the truth plus
    #: it. Flown by the PX4-like SimulatedVehicle (`companion vehicle-sim`, companion.sim.flight); the
    #: estimator-only lockstep (companion.sim.lockstep's sensors) ignores it. 0: a perfect estimate.
    estimate_error_deg: tuple[_ErrorDeg, _ErrorDeg] = (0.0, 0.0)
    estimate_error_correlation_s: Positive = 3.0


class StateNoiseSpec(Section, frozen=True):
    """White noise added to the true state that the controller sees (standing in for an estimator)."""

    position_m: Annotated[float, msgspec.Meta(ge=0.0)] = 0.002
    velocity_m_s: Annotated[float, msgspec.Meta(ge=0.0)] = 0.005
    attitude_deg: Annotated[float, msgspec.Meta(ge=0.0)] = 0.5
    attitude_rate_rad_s: Annotated[float, msgspec.Meta(ge=0.0)] = 0.01


class ProcessNoiseSpec(Section, frozen=True):
    """White noise driving the simulated truth (off by default): the W of eq. 10 made real.

    Used by the estimator's consistency tests, which need a truth generated by the model the filter assumes.
    """

    acceleration_m_s2_per_rt_hz: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0
    euler_acceleration_rad_s2_per_rt_hz: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0
    #: Random walk of an extra external acceleration (wind), m/s^2 per sqrt(s).
    disturbance_m_s2_per_rt_s: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0


class SensorsSpec(Section, frozen=True):
    """What the simulated vehicle's sensors deliver."""

    camera: CameraSensorSpec = CameraSensorSpec()
    attitude: AttitudeSensorSpec = AttitudeSensorSpec()
    #: Vertical-acceleration noise of the IMU feeding the hover-thrust estimator, m/s^2.
    accel_sigma_m_s2: Annotated[float, msgspec.Meta(ge=0.0)] = 0.1
    state_noise: StateNoiseSpec = StateNoiseSpec()


class Scenario(Section, frozen=True):
    """One benchmark scenario."""

    name: str
    description: str = ""
    vehicle: VehicleConfig = VehicleConfig()
    reference: ReferenceSpec = HoverSpec()
    wind: WindSpec = WindSpec()
    sensors: SensorsSpec = SensorsSpec()
    #: Physics integration rate of the lockstep simulation, Hz (RK4).
    physics_rate_hz: Annotated[float, msgspec.Meta(ge=50.0, le=5000.0)] = 200.0
    #: Time after the start that hover statistics ignore (transients), s.
    settle_s: Annotated[float, msgspec.Meta(ge=0.0)] = 5.0
    #: Config overrides for this run, ``key.path=value``.
    set: list[str] = msgspec.field(default_factory=list)
    #: What the controller flies on: the EKF fed by the simulated sensors, or the truth plus
    #: ``sensors.state_noise`` (for control-law tests that need the exact state).
    state_source: Literal["ekf", "noisy_truth"] = "ekf"
    process_noise: ProcessNoiseSpec = ProcessNoiseSpec()

    def trajectory(self) -> ReferenceTrajectory:
        """Return the reference the scenario flies."""
        ref = self.reference
        if isinstance(ref, HoverSpec):
            return HoverReference(ref.position_m, ref.duration_s, math.radians(ref.yaw_deg))
        if isinstance(ref, RouteSpec):
            return ref.route()
        return StepReference(ref.start_m, ref.end_m, ref.step_at_s, ref.duration_s, math.radians(ref.yaw_deg))


def scenario_dirs() -> list[Path]:
    """Return where named scenarios are looked up: the checkout's configs/, then /etc/companion."""
    repo = Path(__file__).resolve().parents[2] / "configs" / "scenarios"
    return [repo, Path("/etc/companion/scenarios")]


def mission_dirs() -> list[Path]:
    """Return where mission files named by scenarios are looked up after the scenario's own directory."""
    return [Path(__file__).resolve().parents[2] / "configs" / "missions"]


def resolve_mission(name: str, base_dir: Path | None = None) -> Path:
    """Return the mission file ``name``: as given if absolute, else in ``base_dir``, else in mission_dirs."""
    path = Path(name)
    if path.is_absolute():
        return path
    for d in ([base_dir] if base_dir is not None else []) + mission_dirs():
        if (d / path).exists():
            return d / path
    return path


def available_scenarios() -> list[str]:
    """Return the names of the scenarios found in :func:`scenario_dirs`."""
    names: set[str] = set()
    for d in scenario_dirs():
        if d.is_dir():
            names.update(p.stem for p in d.glob("*.yaml"))
    return sorted(names)


def load_scenario(name_or_path: str) -> Scenario:
    """Return the scenario named ``name_or_path`` (or read from that path); ConfigError if unknown/invalid."""
    path = Path(name_or_path)
    if not (path.suffix in (".yaml", ".yml") and path.exists()):
        for d in scenario_dirs():
            candidate = d / f"{name_or_path}.yaml"
            if candidate.exists():
                path = candidate
                break
        else:
            known = ", ".join(available_scenarios()) or "none found"
            raise ConfigError(f"scenario {name_or_path!r}: not found (known: {known})")
    scenario = decode(read_yaml(path), Scenario, source=str(path))
    ref = scenario.reference
    if isinstance(ref, RouteSpec) and isinstance(ref.mission, str):
        # A mission path is relative to the scenario file: pin it now, while that is known.
        resolved = resolve_mission(ref.mission, path.resolve().parent)
        scenario = msgspec.structs.replace(
            scenario, reference=msgspec.structs.replace(ref, mission=str(resolved))
        )
    return scenario
