"""How much faster than real time the lockstep simulation runs (target >= 50x)."""

from __future__ import annotations

from companion.sim.lockstep import run_lockstep, scenario_config
from companion.sim.scenarios import load_scenario


def run() -> dict[str, float]:
    """Return the real-time factor of the hover scenario for both laws (median of 3 runs)."""
    out: dict[str, float] = {}
    scenario = load_scenario("hover")
    for law in ("full_order", "paper"):
        config = scenario_config(scenario, None, [f"control.law={law}"])
        factors = sorted(run_lockstep(scenario, config, seed=s).realtime_factor for s in range(3))
        out[f"hover_{law}_realtime_factor_x"] = factors[1]
    return out
