"""How much faster than real time the lockstep simulation runs (target >= 50x), on the EKF and on noisy truth.

The controller flies on the EKF (``state_source: ekf``, the scenarios' default); the same runs on noisy truth
(``state_source: noisy_truth``: the true state plus white noise, no estimator) show what the estimator costs.
Runs alternate between the two so that a noisy machine slows both alike.
"""

from __future__ import annotations

import statistics

import msgspec

from companion.sim.lockstep import run_lockstep, scenario_config
from companion.sim.scenarios import load_scenario


def run() -> dict[str, float]:
    """Return the real-time factors of the hover scenario for both laws, on the EKF and on noisy truth.

    Medians of 3 seeded runs each; ``_ekf_over_noisy_truth_x`` is their ratio.
    """
    out: dict[str, float] = {}
    scenario = load_scenario("hover")
    truth = msgspec.structs.replace(scenario, state_source="noisy_truth")
    for law in ("full_order", "paper"):
        config = scenario_config(scenario, None, [f"control.law={law}"])
        on_ekf, on_truth = [], []
        for seed in range(3):
            on_ekf.append(run_lockstep(scenario, config, seed=seed).realtime_factor)
            on_truth.append(run_lockstep(truth, config, seed=seed).realtime_factor)
        ekf, noisy = statistics.median(on_ekf), statistics.median(on_truth)
        out[f"hover_{law}_realtime_factor_x"] = ekf
        out[f"hover_{law}_noisy_truth_realtime_factor_x"] = noisy
        out[f"hover_{law}_ekf_over_noisy_truth_x"] = ekf / noisy
    return out
