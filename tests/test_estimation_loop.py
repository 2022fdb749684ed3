"""The controller flying on the EKF in the lockstep simulator: dropouts, outliers, wind, consistency."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from companion.sim.consistency import run_consistency
from companion.sim.lockstep import LockstepResult, run_lockstep, scenario_config
from companion.sim.scenarios import CameraSensorSpec, HoverSpec, SensorsSpec, WindSpec, load_scenario


def _hover(duration_s: float, **changes: object) -> LockstepResult:
    scenario = msgspec.structs.replace(load_scenario("hover"), reference=HoverSpec(duration_s=duration_s))
    overrides = [str(o) for o in changes.pop("overrides", [])]  # type: ignore[attr-defined]
    scenario = msgspec.structs.replace(scenario, **changes)
    return run_lockstep(scenario, scenario_config(scenario, None, overrides))


def test_that_a_one_second_camera_dropout_is_ridden_through_and_recovered_within_half_a_second() -> None:
    r = _hover(16.0, sensors=SensorsSpec(camera=CameraSensorSpec(dropouts_s=[(10.0, 1.0)])))
    est = r.estimation
    assert est is not None and r.metrics.completed
    t, err, sigma = est.t_s, est.position_error_m, est.position_sigma_m
    before = (t >= 5.0) & (t < 10.0)
    during = (t >= 10.0) & (t < 11.05)
    returned = 11.05  # the fix captured at 11.0 arrives 50 ms later
    after = (t >= returned + 0.5) & (t < 16.0)
    assert est.camera_dropped == 20 and est.health.position_rejected == 0  # the returning fixes are taken
    # Ridden through: the filter says it is unsure (sigma grows) and is right to (error within 3 sigma).
    assert sigma[during].max() > 5.0 * sigma[before].max()
    assert np.all(err[during] < 3.0 * np.sqrt(3.0) * sigma[during])
    held = r.record.t_s >= 5.0
    deviation = np.linalg.norm(r.record.true_position_m[held] - r.record.ref_position_m[held], axis=1)
    assert deviation.max() < 0.06  # 2 cm before, 4 cm while the drift is corrected
    # Recovered within 0.5 s: covariance and error back to their level before the dropout.
    assert sigma[after].max() < 1.2 * sigma[before].max()
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    assert rms(err[after]) < 1.5 * rms(err[before])


def test_that_an_injected_half_metre_outlier_in_flight_is_rejected() -> None:
    r = _hover(12.0, sensors=SensorsSpec(camera=CameraSensorSpec(outliers_at_s=[8.0])))
    est = r.estimation
    assert est is not None
    assert est.camera_outliers == 1 and est.health.position_rejected == 1
    window = (est.t_s >= 7.0) & (est.t_s < 9.0)
    assert est.position_error_m[window].max() < 0.04  # untouched by a 0.5 m jump


@pytest.mark.parametrize("disturbance_states", [True, False])
def test_that_disturbance_states_remove_the_steady_error_of_a_constant_push(disturbance_states: bool) -> None:
    r = _hover(
        30.0,
        wind=WindSpec(mean_m_s2=(0.5, 0.0, 0.0)),
        overrides=[f"estimator.disturbance_states={str(disturbance_states).lower()}"],
    )
    last = r.record.t_s >= 20.0
    steady = float(
        np.linalg.norm(np.mean(r.record.true_position_m[last] - r.record.ref_position_m[last], axis=0))
    )
    if disturbance_states:
        assert steady <= 0.01
        est = r.estimation
        assert est is not None
    else:
        assert steady > 0.05  # what the disturbance states are there for


@pytest.mark.slow
def test_that_the_filter_is_consistent_over_fifty_monte_carlo_runs_of_the_step() -> None:
    report = run_consistency("step", runs=50, seed=100, workers=2)
    assert report.completed_runs == 50
    assert report.nees_inside, report
    assert report.nees_fraction_inside > 0.85
    # Innovations: their averages over ~10^4 updates sit in (or within 5 % of) the chi-square band.
    assert (
        report.position_nis_band[0] * 0.95 <= report.position_nis_mean <= report.position_nis_band[1] * 1.05
    )
    assert (
        report.attitude_nis_band[0] * 0.95 <= report.attitude_nis_mean <= report.attitude_nis_band[1] * 1.05
    )


@pytest.mark.slow
def test_that_the_filter_is_consistent_over_fifty_monte_carlo_runs_of_paper_fig4() -> None:
    # The acceptance run: route A at 0.4 m/s (corners at 0.3 g), controller on the estimate.
    report = run_consistency("paper-fig4", runs=50, workers=2)
    assert report.completed_runs == 50
    assert report.nees_inside, report
    assert report.nees_fraction_inside > 0.9
    # With the exact discrete Q (and the truth drawn with it) the innovations sit inside their bands too.
    assert report.position_nis_band[0] <= report.position_nis_mean <= report.position_nis_band[1], report
    assert report.attitude_nis_band[0] <= report.attitude_nis_mean <= report.attitude_nis_band[1], report
