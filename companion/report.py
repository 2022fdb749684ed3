"""``companion report LOGDIR``: a flight's figures (like the paper's Fig. 3/4) and its metrics JSON.

Figures (PNG, matplotlib Agg): ``xy.png`` path vs reference in the plane, ``z.png`` height vs time,
``velocity.png`` vx and vy estimates (with truth and reference where known), ``errors.png`` tracking and
cross-track error vs time. ``metrics.json`` holds the keys every command reports (DESIGN.md section 4),
taken from the true state when the log has it (simulation) and from the estimate otherwise
(``metrics_source`` says which), plus loop jitter and latency figures from the log.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.executive import ROUTE_COMPLETE
from companion.flightlog import read_events, read_table, record_from_table
from companion.metrics import PHASE_CODES, FlightRecord, compute_metrics, polyline_distance
from companion.planning.reference import Phase


def _percentile(values: np.ndarray, q: float) -> float:
    v = values[np.isfinite(values)]
    return float(np.percentile(v, q)) if len(v) else math.nan


def loop_figures(columns: dict[str, Any]) -> dict[str, float]:
    """Return the control loop's period jitter and lateness percentiles (ms) and latency median (ms)."""
    due = np.asarray(columns["tick_s"], dtype=np.float64)  # the grid time each tick was due
    t = np.asarray(columns["t_s"], dtype=np.float64)  # when it actually ran (the time its values refer to)
    # Extra ticks (run the moment a camera fix arrived) carry no lateness: the grid's figures leave them out.
    grid = np.isfinite(np.asarray(columns["lateness_ms"], dtype=np.float64))
    due, t = due[grid], t[grid]
    out: dict[str, float] = {}
    if len(t) > 2:
        nominal = float(np.median(np.diff(due)))
        jitter = np.abs(np.diff(t) - nominal) * 1000.0
        out["loop_period_ms"] = nominal * 1000.0
        out["loop_jitter_p50_ms"] = _percentile(jitter, 50)
        out["loop_jitter_p90_ms"] = _percentile(jitter, 90)
        out["loop_jitter_p99_ms"] = _percentile(jitter, 99)
        lateness = np.asarray(columns["lateness_ms"], dtype=np.float64)[grid]
        out["extra_ticks"] = float(np.sum(~grid))
        out["loop_lateness_p50_ms"] = _percentile(lateness, 50)
        out["loop_lateness_p99_ms"] = _percentile(lateness, 99)
        out["late_ticks_over_2ms"] = float(np.sum(lateness > 2.0))
        out["work_p50_ms"] = _percentile(np.asarray(columns["work_ms"], dtype=np.float64), 50)
    latency = np.asarray(columns["latency_ms"], dtype=np.float64)
    out["latency_ms_median"] = _percentile(latency, 50)
    out["latency_ms_p90"] = _percentile(latency, 90)
    # What the daemon adds: frame handed over by the camera -> the command that first used its fix.
    pipeline = np.asarray(columns["pipeline_ms"], dtype=np.float64)
    out["added_latency_ms_median"] = _percentile(pipeline, 50)
    out["added_latency_ms_p90"] = _percentile(pipeline, 90)
    # How fresh the autopilot's attitude was when a tick used it, and the daemon's CPU (% of one core).
    out["attitude_age_ms_median"] = _percentile(np.asarray(columns["att_age_ms"], dtype=np.float64), 50)
    out["attitude_age_ms_p90"] = _percentile(np.asarray(columns["att_age_ms"], dtype=np.float64), 90)
    out["daemon_cpu_percent_median"] = _percentile(np.asarray(columns["cpu_pct"], dtype=np.float64), 50)
    return out


def _with_estimate_as_truth(record: FlightRecord) -> FlightRecord:
    return replace(
        record,
        true_position_m=record.est_position_m,
        true_velocity_m_s=record.est_velocity_m_s,
        true_euler_rad=record.est_euler_rad,
    )


def make_report(log_dir: Path, out_dir: Path | None = None, *, settle_s: float = 1.0) -> dict[str, Any]:
    """Write the figures and metrics.json of a flight log; return the metrics."""
    out = out_dir or log_dir
    out.mkdir(parents=True, exist_ok=True)
    columns = read_table(log_dir / "flight.csv")
    record = record_from_table(columns)
    events = read_events(log_dir / "events.jsonl")
    meta: dict[str, Any] = {}
    meta_path = log_dir / "meta.json"
    if meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            meta = {}
    has_truth = bool(np.any(np.all(np.isfinite(record.true_position_m), axis=1)))
    source = "true state" if has_truth else "estimate"
    scored = record if has_truth else _with_estimate_as_truth(record)
    completed = any(ROUTE_COMPLETE in str(e.get("event", "")) for e in events)
    metrics = compute_metrics(
        scored,
        scenario=str(meta.get("scenario", meta.get("mission", log_dir.name))),
        law=str(meta.get("law", "")),
        completed=completed,
        settle_s=settle_s,
    )
    result = metrics.as_json()
    result["metrics_source"] = source
    result["rows"] = len(record.t_s)
    result.update(loop_figures(columns))
    cpu = [e for e in events if e.get("event") == "cpu"]
    if cpu:
        # The daemon's own account of the flight's CPU (per thread and per loop section), written at close.
        result["daemon_cpu_percent_flight"] = cpu[-1].get("percent_of_core")
        result["daemon_cpu_threads_percent"] = cpu[-1].get("threads_percent_of_core")
        result["daemon_cpu_sections_percent"] = cpu[-1].get("sections_percent_of_core")
    result = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in result.items()}
    (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    plot_flight(record, out, title=f"{result['scenario']} (errors from the {source})", has_truth=has_truth)
    return result


def plot_flight(record: FlightRecord, out: Path, *, title: str, has_truth: bool) -> list[Path]:
    """Write xy.png, z.png, velocity.png and errors.png for a flight; return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = record.t_s - record.t_s[0] if len(record.t_s) else record.t_s  # time since the log began
    in_mission = record.phase >= 0
    route = record.phase == PHASE_CODES[Phase.ROUTE]
    vehicle = record.true_position_m if has_truth else record.est_position_m
    paths: list[Path] = []

    def save(fig: Any, name: str) -> None:
        fig.suptitle(title)
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    fig, ax = plt.subplots(figsize=(6, 6))
    ref = record.ref_position_m
    ax.plot(ref[in_mission, 0], ref[in_mission, 1], "k--", lw=1, label="reference")
    ax.plot(
        vehicle[:, 0], vehicle[:, 1], "C0", lw=1, label="vehicle (true)" if has_truth else "vehicle (EKF)"
    )
    if has_truth:
        ax.plot(
            record.est_position_m[:, 0], record.est_position_m[:, 1], "C1", lw=0.6, alpha=0.7, label="EKF"
        )
    ax.set_xlabel("x (east), m")
    ax.set_ylabel("y (north), m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend()
    save(fig, "xy.png")

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, ref[:, 2], "k--", lw=1, label="reference")
    ax.plot(t, vehicle[:, 2], "C0", lw=1, label="vehicle (true)" if has_truth else "vehicle (EKF)")
    ax.set_xlabel("t since the log began, s")
    ax.set_ylabel("z (up), m")
    ax.grid(True, alpha=0.3)
    ax.legend()
    save(fig, "z.png")

    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, ("vx", "vy"), strict=True)):
        ax.plot(t, record.ref_velocity_m_s[:, i], "k--", lw=1, label="reference")
        if has_truth:
            ax.plot(t, record.true_velocity_m_s[:, i], "C0", lw=0.8, label="true")
        ax.plot(t, record.est_velocity_m_s[:, i], "C1", lw=0.8, alpha=0.8, label="EKF estimate")
        ax.set_ylabel(f"{name}, m/s")
        ax.grid(True, alpha=0.3)
    axes[0].legend()
    axes[-1].set_xlabel("t since the log began, s")
    save(fig, "velocity.png")

    fig, ax = plt.subplots(figsize=(8, 3.5))
    err = np.linalg.norm(vehicle - ref, axis=1)
    ax.plot(t[in_mission], err[in_mission] * 1000.0, "C3", lw=0.8, label="tracking |p - p_ref|")
    if np.any(route):
        cross = polyline_distance(vehicle[route], ref[route])
        ax.plot(t[route], cross * 1000.0, "C2", lw=0.8, label="cross-track")
    ax.set_xlabel("t since the log began, s")
    ax.set_ylabel("error, mm")
    ax.grid(True, alpha=0.3)
    ax.legend()
    save(fig, "errors.png")
    return paths
