"""Flight metrics (DESIGN.md section 4) from a 100 Hz flight record, the same for lockstep runs and logs.

* hover std: per-axis standard deviation of the true position while holding (after a settling time),
  the maximum over axes is reported;
* tracking error: time-aligned ``|p - p_ref|`` during the route (RMS, max);
* cross-track error: distance from p to the reference *path* during the route (RMS, max).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from companion.planning.reference import Phase

FloatArray = npt.NDArray[np.float64]

PHASE_CODES: dict[Phase, int] = {Phase.HOLD_BEFORE: 0, Phase.ROUTE: 1, Phase.HOLD_AFTER: 2}
#: Phase code of samples outside a mission (take-off, landing, idle).
NO_PHASE = -1


@dataclass(frozen=True)
class FlightRecord:
    """A flight sampled at the control rate; vectors are (N, 3) ENU, NaN where unknown."""

    t_s: FloatArray
    phase: npt.NDArray[np.int8]
    ref_position_m: FloatArray
    ref_velocity_m_s: FloatArray
    true_position_m: FloatArray
    true_velocity_m_s: FloatArray
    true_euler_rad: FloatArray
    est_position_m: FloatArray
    est_velocity_m_s: FloatArray
    est_euler_rad: FloatArray
    cmd_euler_rad: FloatArray
    cmd_thrust_n: FloatArray
    cmd_thrust_normalised: FloatArray
    hover_thrust: FloatArray


def polyline_distance(points: FloatArray, polyline: FloatArray) -> FloatArray:
    """Return the distance (m) from each point (M, 3) to the polyline through ``polyline`` (N, 3); NaN for
    a point that is not finite (a gap in the truth), and the polyline's non-finite vertices are left out."""
    points = np.asarray(points, dtype=np.float64)
    polyline = np.asarray(polyline, dtype=np.float64)
    polyline = polyline[np.all(np.isfinite(polyline), axis=1)]
    finite = np.all(np.isfinite(points), axis=1)
    if not np.all(finite) or len(polyline) == 0:
        out = np.full(len(points), np.nan)
        if len(polyline) and np.any(finite):
            out[finite] = polyline_distance(points[finite], polyline)
        return out
    if len(polyline) == 1:
        return np.asarray(np.linalg.norm(points - polyline[0], axis=1))
    tree = cKDTree(polyline)
    k = min(4, len(polyline))
    _, idx = tree.query(points, k=k)
    idx = np.asarray(idx).reshape(len(points), k)
    best = np.full(len(points), np.inf)
    for j in range(k):
        for lo in (idx[:, j] - 1, idx[:, j]):
            lo = np.clip(lo, 0, len(polyline) - 2)
            a, b = polyline[lo], polyline[lo + 1]
            ab = b - a
            denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
            s = np.clip(np.einsum("ij,ij->i", points - a, ab) / denom, 0.0, 1.0)
            d = np.linalg.norm(points - (a + s[:, None] * ab), axis=1)
            best = np.minimum(best, d)
    return best


@dataclass(frozen=True)
class FlightMetrics:
    """The figures every run reports; NaN where a phase did not occur."""

    scenario: str
    law: str
    completed: bool
    hover_std_m: float
    hover_std_xyz_m: tuple[float, float, float]
    track_rms_m: float
    track_max_m: float
    crosstrack_rms_m: float
    crosstrack_max_m: float
    duration_s: float
    extra: dict[str, float] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        """Return a JSON-ready dict (NaN becomes null), extra figures merged at the top level."""
        d = asdict(self)
        extra = d.pop("extra")
        d.update(extra)

        def clean(v: Any) -> Any:
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, tuple | list):
                return [clean(x) for x in v]
            return v

        return {k: clean(v) for k, v in d.items()}


def _rms(x: FloatArray) -> float:
    return float(np.sqrt(np.mean(x * x))) if len(x) else math.nan


def _max(x: FloatArray) -> float:
    return float(np.max(x)) if len(x) else math.nan


def compute_metrics(
    record: FlightRecord, *, scenario: str, law: str, completed: bool, settle_s: float = 5.0
) -> FlightMetrics:
    """Return hover std, tracking and cross-track errors of a flight record (true state vs reference)."""
    t = record.t_s
    p = record.true_position_m
    ref = record.ref_position_m
    in_hold = record.phase == PHASE_CODES[Phase.HOLD_BEFORE]
    # The settling time counts from the start of the hold (a daemon log starts before take-off).
    hold_start = t[in_hold][0] if np.any(in_hold) else 0.0
    hold = in_hold & (t >= hold_start + settle_s)
    route = record.phase == PHASE_CODES[Phase.ROUTE]
    finite = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(ref), axis=1)
    hold &= finite
    route &= finite
    if np.any(hold):
        std = np.std(p[hold], axis=0)
        hover_std = (float(std[0]), float(std[1]), float(std[2]))
    else:
        hover_std = (math.nan, math.nan, math.nan)
    # Without a route (hover scenario) the tracking figures are taken over the settled hold.
    window = route if np.any(route) else hold
    err = np.linalg.norm(p[window] - ref[window], axis=1)
    cross = polyline_distance(p[window], ref[window]) if np.any(window) else np.zeros(0)
    return FlightMetrics(
        scenario=scenario,
        law=law,
        completed=completed,
        hover_std_m=max(hover_std) if np.any(hold) else math.nan,
        hover_std_xyz_m=hover_std,
        track_rms_m=_rms(err),
        track_max_m=_max(err),
        crosstrack_rms_m=_rms(cross),
        crosstrack_max_m=_max(cross),
        duration_s=float(t[-1] - t[0]) if len(t) else 0.0,
    )


def step_response_figures(
    t_s: FloatArray, position: FloatArray, start: float, end: float, step_at_s: float
) -> dict[str, float]:
    """Return overshoot (% of the step), final error (m) and 2 % settling time (s) of one axis."""
    after = t_s >= step_at_s
    x = position[after]
    amplitude = end - start
    if abs(amplitude) < 1e-12 or not len(x):
        return {}
    progress = (x - start) / amplitude
    overshoot = max(0.0, float(np.max(progress)) - 1.0) * 100.0
    outside = np.nonzero(np.abs(progress - 1.0) > 0.02)[0]
    settle = float(t_s[after][outside[-1]] - step_at_s) if len(outside) else 0.0
    return {"overshoot_pct": overshoot, "final_error_m": float(abs(x[-1] - end)), "settling_time_s": settle}
