"""The lockstep table: every benchmark scenario (DESIGN.md section 4) for both laws, flying on the EKF, with
the peak commanded tilt and the share of ticks at the tilt limit.

Prints one row per (scenario, law) to stderr as well, like the README's table. Also the `wind` push with the
EKF's disturbance states switched off (what they are there for), and the steady error of the `hover-wind`
scenario with and without them.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from companion.sim.lockstep import run_lockstep, scenario_config
from companion.sim.scenarios import load_scenario

SCENARIOS = ("hover", "paper-fig3", "paper-fig4", "paper-fig4-step", "fast", "wind", "px4-like")


def _row(name: str, law: str, overrides: tuple[str, ...] = ()) -> dict[str, float]:
    scenario = load_scenario(name)
    result = run_lockstep(scenario, scenario_config(scenario, None, [f"control.law={law}", *overrides]))
    m = result.metrics
    out = {
        "hover_std_mm": m.hover_std_m * 1000.0,
        "track_rms_mm": m.track_rms_m * 1000.0,
        "track_max_mm": m.track_max_m * 1000.0,
        "crosstrack_rms_mm": m.crosstrack_rms_m * 1000.0,
        "crosstrack_max_mm": m.crosstrack_max_m * 1000.0,
        "completed": 1.0 if m.completed else 0.0,
        # How close the commands come to the tilt limit (a fade holds whatever was last sent: bench.fades).
        "cmd_tilt_max_deg": math.degrees(m.extra["cmd_tilt_max_rad"]),
        "at_tilt_limit_pct": 100.0 * m.extra["cmd_tilt_at_limit_fraction"],
    }
    print(
        f"  {name:16s} {law:10s} {' '.join(overrides):38s} hover {out['hover_std_mm']:6.1f}  "
        f"track {out['track_rms_mm']:6.1f} / {out['track_max_mm']:6.1f}  "
        f"cross {out['crosstrack_rms_mm']:6.1f} / {out['crosstrack_max_mm']:6.1f} mm  "
        f"tilt {out['cmd_tilt_max_deg']:4.1f} deg, {out['at_tilt_limit_pct']:4.2f} % at the limit",
        file=sys.stderr,
    )
    return out


def steady_error_mm(name: str, overrides: tuple[str, ...] = ()) -> float:
    """Return |mean(p - p_ref)| over the last half of a hover scenario, mm."""
    scenario = load_scenario(name)
    result = run_lockstep(scenario, scenario_config(scenario, None, list(overrides)))
    r = result.record
    half = r.t_s >= r.t_s[-1] / 2.0
    err = np.mean(r.true_position_m[half] - r.ref_position_m[half], axis=0)
    return float(np.linalg.norm(err)) * 1000.0


def run() -> dict[str, float]:
    """Return the table's figures (mm), keyed scenario_law_figure."""
    out: dict[str, float] = {}
    for name in SCENARIOS:
        for law in ("full_order", "paper"):
            for key, value in _row(name, law).items():
                out[f"{name}_{law}_{key}"] = value
    # The paper's law with gains its attitude loop can bear (alpha + k well under 2 d / T): 1 on the paper's
    # T = 0.17 s, and DESIGN.md's alpha = k = 2 on the PX4-like loop.
    for name, gain in (("paper-fig4", 1.0), ("px4-like", 2.0)):
        gains = (f"control.paper.k=[{gain},{gain},4]", f"control.paper.alpha=[{gain},{gain},4]")
        for key, value in _row(name, "paper", gains).items():
            out[f"{name}_paper_gain_{gain:g}_{key}"] = value
    for key, value in _row("wind", "full_order", ("estimator.disturbance_states=false",)).items():
        out[f"wind_full_order_no_disturbance_states_{key}"] = value
    on = steady_error_mm("hover-wind")
    off = steady_error_mm("hover-wind", ("estimator.disturbance_states=false",))
    out["hover_wind_steady_error_mm"] = on
    out["hover_wind_steady_error_no_disturbance_states_mm"] = off
    print(
        f"  hover-wind steady error: {on:.1f} mm with disturbance states, {off:.1f} mm without",
        file=sys.stderr,
    )
    return {k: (v if math.isfinite(v) else -1.0) for k, v in out.items()}
