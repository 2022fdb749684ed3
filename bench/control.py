"""Per-call cost of the control laws (one command from a state and a reference sample)."""

from __future__ import annotations

import numpy as np

from bench.timing import median_call_us
from companion.config import control_law, load_config
from companion.planning.reference import Phase, stationary_sample
from companion.state import VehicleState


def run() -> dict[str, float]:
    """Return the median microseconds per command for each law, with and without a modelled delay."""
    state = VehicleState.from_vector(
        0.0, np.array([0.01, -0.02, 1.0, 0.1, 0.05, 0.0, 0.02, -0.03, 0.1, 0.1, -0.2, 0.0])
    )
    ref = stationary_sample(0.0, (0.0, 0.0, 1.0), 0.0, Phase.ROUTE)
    out: dict[str, float] = {}
    for law in ("paper", "full_order"):
        controller = control_law(load_config(overrides=[f"control.law={law}"]))
        out[f"{law}_command_us"] = median_call_us(lambda c=controller: c.command(state, ref))
    delayed = control_law(load_config(overrides=["vehicle.attitude.delay_s=0.05"]))
    t = [0.0]

    def tick() -> None:
        t[0] += 0.01
        delayed.command(VehicleState.from_vector(t[0], state.vector()), ref)

    out["full_order_with_50ms_delay_prediction_us"] = median_call_us(tick)
    return out
