"""Helpers that fly a scenario in the lockstep simulator with the exact state (no noise, no EKF)."""

from __future__ import annotations

from companion.config import AttitudeConfig, VehicleConfig
from companion.sim.lockstep import LockstepResult, run_lockstep, scenario_config
from companion.sim.scenarios import HoverSpec, Scenario, SensorsSpec, StateNoiseSpec, StepSpec, WindSpec

EXACT = SensorsSpec(
    state_noise=StateNoiseSpec(position_m=0.0, velocity_m_s=0.0, attitude_deg=0.0, attitude_rate_rad_s=0.0),
    accel_sigma_m_s2=0.0,
)

PAPER_ATTITUDE = AttitudeConfig(time_constant_s=(0.17,) * 3, damping=(0.35,) * 3)
FAST_ATTITUDE = AttitudeConfig(time_constant_s=(0.05,) * 3, damping=(0.7,) * 3)
#: "Instantaneous" attitude (T -> 0): well below the 10 ms control period.
INSTANT_ATTITUDE = AttitudeConfig(time_constant_s=(0.002,) * 3, damping=(0.9,) * 3)


def fly(
    attitude: AttitudeConfig,
    law: str,
    *,
    reference: StepSpec | HoverSpec | None = None,
    overrides: tuple[str, ...] = (),
    wind: WindSpec | None = None,
    physics_rate_hz: float = 200.0,
    vehicle: VehicleConfig | None = None,
) -> LockstepResult:
    """Return the lockstep result of flying ``reference`` (default: the 1 m x/z step) with exact state."""
    scenario = Scenario(
        name="test",
        vehicle=vehicle or VehicleConfig(attitude=attitude),
        reference=reference
        or StepSpec(start_m=(0.0, 0.0, 1.0), end_m=(1.0, 0.0, 2.0), step_at_s=0.5, duration_s=10.0),
        sensors=EXACT,
        wind=wind or WindSpec(),
        physics_rate_hz=physics_rate_hz,
        settle_s=0.0,
        state_source="noisy_truth",
    )
    config = scenario_config(scenario, None, [f"control.law={law}", *overrides])
    return run_lockstep(scenario, config)
