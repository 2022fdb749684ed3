"""``companion identify LOGDIR``: fit a vehicle model (the config's ``vehicle:`` block) from one flight log.

Reads flight.csv and meta.json, fits eq. 2's attitude loop per axis (T, d, delay) from the commanded vs the
measured attitude, the hover thrust and the linear drag (eq. 1) from the measured velocity
(:mod:`companion.identification`), prints the fit quality and a ``vehicle:`` block ready to paste into a
config. Exit 2 for a missing or unreadable log or missing columns, 1 when the flight cannot give a model
(no OFFBOARD flight, too little excitation).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from companion.config import VehicleConfig, decode
from companion.errors import ConfigError
from companion.flightlog import read_table
from companion.identification import (
    AXES,
    FlightSeries,
    FloatArray,
    Identification,
    IdentificationError,
    flown_rows,
    fresh_samples,
    identify,
)

_REQUIRED = ("t_s", "state", "stream", "cmd_roll_rad", "cmd_pitch_rad", "cmd_yaw_rad", "cmd_thrust_norm")
_SOURCES = {
    # attitude columns, velocity columns, height column
    "truth": ("true_{}_rad", "true_{}_m_s", "true_z_m"),
    "autopilot": ("att_{}_rad", "est_{}_m_s", "est_z_m"),
}
_V = ("vx", "vy", "vz")


class LogError(Exception):
    """The log directory or its columns are unusable (exit 2)."""


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add the ``identify`` subcommand."""
    p = sub.add_parser(
        "identify",
        parents=[common],
        help="fit the vehicle model (attitude loop, hover thrust, drag) from a flight log",
        description="Fit eq. 2's attitude loop (T, d, pure delay) per axis, the hover thrust and the linear "
        "drag from one flight log (companion run/sim writes them) and print a vehicle: block for the config.",
    )
    p.add_argument("log_dir", type=Path, metavar="LOGDIR")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the fit as one JSON object")
    p.add_argument("--mass-kg", type=float, metavar="M", help="vehicle mass (default: the log's config)")
    p.add_argument(
        "--source",
        choices=sorted(_SOURCES),
        help="attitude measured by: truth (the simulator's true_* columns, with truth velocity) or "
        "autopilot (PX4's att_* estimate, with the EKF's velocity); default truth when the log has it",
    )
    p.set_defaults(run=run)


def _read_meta(log_dir: Path) -> dict[str, Any]:
    path = log_dir / "meta.json"
    if not path.is_file():
        return {}
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LogError(f"{path}: unreadable ({exc})") from None
    return meta if isinstance(meta, dict) else {}


def _vehicle_of(meta: dict[str, Any]) -> dict[str, Any]:
    config = meta.get("config")
    vehicle = config.get("vehicle") if isinstance(config, dict) else None
    return vehicle if isinstance(vehicle, dict) else {}


def _header(path: Path) -> list[str]:
    try:
        with path.open(encoding="utf-8", newline="") as f:
            return next(csv.reader(f), [])
    except (OSError, UnicodeDecodeError) as exc:
        raise LogError(f"{path}: unreadable ({exc})") from None


def _finite_any(columns: dict[str, Any], names: list[str]) -> bool:
    return bool(np.any(np.all(np.isfinite(np.stack([columns[n] for n in names], axis=1)), axis=1)))


def load_series(
    log_dir: Path, source: str | None
) -> tuple[FlightSeries, str, dict[str, Any], dict[str, Any]]:
    """Return the flight series of a log, the attitude source used, the log's meta and its columns."""
    if not log_dir.is_dir():
        raise LogError(f"{log_dir}: no such directory")
    table = log_dir / "flight.csv"
    if not table.is_file():
        raise LogError(f"{log_dir}: not a flight log (no flight.csv)")
    header = _header(table)
    missing = [c for c in _REQUIRED if c not in header]
    if missing:
        raise LogError(f"{table}: missing columns {', '.join(missing)}")
    try:
        columns = read_table(table)
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise LogError(f"{table}: unreadable ({exc})") from None
    if len(columns["t_s"]) < 2:
        raise LogError(f"{table}: fewer than two rows")
    meta = _read_meta(log_dir)
    candidates = [source] if source else ["truth", "autopilot"]
    chosen = ""
    for name in candidates:
        att, vel, height = _SOURCES[name]
        need = [att.format(a) for a in AXES] + [vel.format(v) for v in _V] + [height]
        absent = [c for c in need if c not in header]
        if absent:
            if source:
                raise LogError(f"{table}: missing columns {', '.join(absent)} (for --source {name})")
            continue
        if _finite_any(columns, [att.format(a) for a in AXES]) and _finite_any(
            columns, [vel.format(v) for v in _V]
        ):
            chosen = name
            break
        if source:
            what = "truth from the simulator (a real vehicle?)" if name == "truth" else "autopilot attitude"
            raise LogError(
                f"{table}: no {what}: {att.format('roll')} or {vel.format('vx')} is NaN throughout"
            )
    if not chosen:
        raise LogError(f"{table}: no measured attitude and velocity (true_*, att_* and est_* all NaN)")
    att, vel, height = _SOURCES[chosen]
    t = np.asarray(columns["t_s"], dtype=np.float64)
    euler = np.stack([columns[att.format(a)] for a in AXES], axis=1)
    velocity = np.stack([columns[vel.format(v)] for v in _V], axis=1)
    euler = np.where(fresh_samples(euler)[:, None], euler, np.nan)
    velocity = np.where(fresh_samples(velocity)[:, None], velocity, np.nan)
    # A daemon log holds the latest sample that had arrived by each row; a lockstep log the exact state at
    # the tick; the EKF's velocity is computed at the tick.
    received = meta.get("mode") != "lockstep"
    flown = flown_rows(columns["state"], columns["stream"], columns[height])
    kinds = np.asarray([str(k) for k in columns["setpoint"]], dtype=object)
    if np.any(np.isin(kinds, ["none", "idle", "lift_off", "track"])):
        # Newer logs say what each setpoint was: only the control law's ("track") flies eq. 2; idle and
        # lift-off setpoints hold the vehicle level on the ground.
        flown &= kinds == "track"
    valid_t: FloatArray | None = None
    if chosen == "autopilot" and "att_age_ms" in header:
        # The autopilot's own sample time on the daemon's clock, as the EKF uses it.
        valid_t = t - np.asarray(columns["att_age_ms"], dtype=np.float64) / 1000.0
    series = FlightSeries(
        t_s=t,
        flown=flown,
        sent=np.asarray(columns["stream"], dtype=np.float64) == 1.0,
        cmd_euler_rad=np.stack([columns[f"cmd_{a}_rad"] for a in AXES], axis=1),
        cmd_thrust_norm=np.asarray(columns["cmd_thrust_norm"], dtype=np.float64),
        euler_rad=euler,
        velocity_m_s=velocity,
        euler_received=received,
        velocity_received=received and chosen == "truth",
        euler_valid_t_s=valid_t,
    )
    return series, chosen, meta, columns


def _pm(value: float, std: float, digits: int, scale: float = 1.0) -> str:
    return f"{value * scale:.{digits}f} ± {std * scale:.{digits}f}"


def vehicle_block(
    result: Identification, logged: dict[str, Any], mass_note: str
) -> tuple[str, dict[str, Any]]:
    """Return the ``vehicle:`` YAML text (with comments) and the same block as data."""
    shared = result.shared
    attitude = logged.get("attitude") if isinstance(logged.get("attitude"), dict) else {}
    assert isinstance(attitude, dict)
    logged_T = list(attitude.get("time_constant_s", [0.17, 0.17, 0.17]))
    logged_d = list(attitude.get("damping", [0.35, 0.35, 0.35]))
    T: list[float] = []
    d: list[float] = []
    kept: list[str] = []
    for i, axis in enumerate(AXES):
        if axis in shared.axes:
            j = shared.axes.index(axis)
            T.append(round(shared.time_constant_s[j], 4))
            d.append(round(shared.damping[j], 3))
        else:
            T.append(float(logged_T[i]))
            d.append(float(logged_d[i]))
            kept.append(axis)
    thrust = result.thrust
    if thrust.drag_identified:
        drag = round(max(thrust.drag_n_per_m_s, 0.0), 3)
        drag_note = f"± {thrust.drag_std_n_per_m_s:.3f}, identified at mass {thrust.mass_kg:g} kg"
    else:
        drag = float(logged.get("drag_n_per_m_s", 0.0))
        drag_note = "not identified (too little speed): kept from the log's config"
    hover = round(thrust.hover_thrust, 4)
    delay = round(max(shared.delay_s, 0.0), 4)
    kept_note = f"; {', '.join(kept)} not identified: kept from the log's config" if kept else ""
    data = {
        "vehicle": {
            "mass_kg": thrust.mass_kg,
            "hover_thrust": hover,
            "drag_n_per_m_s": drag,
            "attitude": {"time_constant_s": T, "damping": d, "delay_s": delay},
        }
    }
    entries = [
        ("vehicle:", ""),
        (f"  mass_kg: {thrust.mass_kg!r}", f"{mass_note} (not identified)"),
        (f"  hover_thrust: {hover:.4f}", f"± {thrust.hover_thrust_std:.4f}"),
        (f"  drag_n_per_m_s: {drag:.3f}", drag_note),
        ("  attitude:", ""),
        (f"    time_constant_s: [{', '.join(f'{v:.4f}' for v in T)}]", f"roll, pitch, yaw{kept_note}"),
        (f"    damping: [{', '.join(f'{v:.3f}' for v in d)}]", ""),
        (f"    delay_s: {delay:.4f}", f"one delay for {' and '.join(shared.axes)}: fitted jointly"),
    ]
    lines = [f"{text:<48}# {note}" if note else text for text, note in entries]
    return "\n".join(lines) + "\n", data


def report_text(result: Identification, source: str, meta: dict[str, Any], columns: dict[str, Any]) -> str:
    """Return the printed tables: per-axis fit quality, the shared delay, hover thrust and drag."""
    velocity = "truth velocity" if source == "truth" else "the EKF's velocity"
    attitude = "the simulator's truth attitude" if source == "truth" else "the autopilot's attitude (att_*)"
    out = [
        f"{result.flown_s:.1f} s flown in OFFBOARD in {result.n_segments} segment(s); "
        f"attitude from {attitude}, acceleration from {velocity}",
        "",
        "attitude loop, eq. 2 + pure delay, each axis fitted on its own (± std from the Jacobian, widened "
        "for correlated residuals):",
        f"  {'axis':<6}{'T (s)':>18}{'d':>16}{'delay (ms)':>15}{'offset (deg)':>14}{'RMS (deg)':>11}"
        f"{'VAF':>8}{'samples':>9}{'excitation (deg)':>18}",
    ]
    for f in result.axes:
        if math.isfinite(f.time_constant_s):
            out.append(
                f"  {f.axis:<6}{_pm(f.time_constant_s, f.time_constant_std_s, 4):>18}"
                f"{_pm(f.damping, f.damping_std, 3):>16}{_pm(f.delay_s, f.delay_std_s, 1, 1000.0):>15}"
                f"{math.degrees(f.offset_rad):>14.2f}{math.degrees(f.rms_residual_rad):>11.2f}{f.vaf:>8.3f}"
                f"{f.n_samples:>9d}{math.degrees(f.excitation_rad):>18.2f}"
            )
        if not f.identified:
            out.append(f"  {f.axis:<6}not identified: {f.reason}")
    s = result.shared
    out += [
        "",
        f"one delay for all axes (the config has one): {' and '.join(s.axes)} refitted together with a "
        f"shared delay of {_pm(s.delay_s, s.delay_std_s, 1, 1000.0)} ms; with it:",
    ]
    for a, T, Ts, d, ds, r, v in zip(
        s.axes,
        s.time_constant_s,
        s.time_constant_std_s,
        s.damping,
        s.damping_std,
        s.rms_residual_rad,
        s.vaf,
        strict=True,
    ):
        out.append(
            f"  {a:<6}T {_pm(T, Ts, 4)} s, d {_pm(d, ds, 3)} (RMS {math.degrees(r):.2f} deg, VAF {v:.3f})"
        )
    out.append("")
    t = result.thrust
    drag = (
        f"drag {_pm(t.drag_n_per_m_s, t.drag_std_n_per_m_s, 3)} N/(m/s) at mass {t.mass_kg:g} kg"
        if t.drag_identified
        else f"drag not identified: {t.drag_reason}"
    )
    out += [
        f"thrust and drag, eq. 1: hover thrust {_pm(t.hover_thrust, t.hover_thrust_std, 4)}, {drag};",
        f"  push (x, y) {t.push_m_s2[0]:+.3f}, {t.push_m_s2[1]:+.3f} m/s^2; RMS residual x/y/z "
        f"{'/'.join(f'{v:.3f}' for v in t.rms_residual_m_s2)} m/s^2, "
        f"R^2 {'/'.join(f'{v:.3f}' for v in t.r_squared)}, "
        f"{t.n_samples} samples, horizontal speed {t.speed_rms_m_s:.2f} m/s RMS",
    ]
    logged = _vehicle_of(meta)
    hover_col = np.asarray(columns["hover_thrust"], dtype=np.float64)
    hover_col = hover_col[np.isfinite(hover_col)]
    said = f"hover thrust {logged['hover_thrust']}" if "hover_thrust" in logged else ""
    online = f"the daemon's online estimate ended at {hover_col[-1]:.4f}" if len(hover_col) else ""
    if said or online:
        out.append(
            f"  (the log's config said {said}; {online})" if said and online else f"  ({said or online})"
        )
    return "\n".join(out) + "\n"


def _jsonable(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def run(args: argparse.Namespace) -> int:
    """Fit and print the vehicle model; return 2 for an unusable log (a bad flight raises: exit 1)."""
    try:
        series, source, meta, columns = load_series(args.log_dir, args.source)
    except LogError as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return 2
    logged = _vehicle_of(meta)
    if args.mass_kg is not None:
        if not (math.isfinite(args.mass_kg) and args.mass_kg > 0.0):
            print(
                f"companion: error: --mass-kg must be a positive number, got {args.mass_kg}", file=sys.stderr
            )
            return 2
        mass, mass_note = float(args.mass_kg), "from --mass-kg"
    elif isinstance(logged.get("mass_kg"), int | float):
        mass, mass_note = float(logged["mass_kg"]), "from the log's config"
    else:
        print(
            f"companion: error: {args.log_dir}: no vehicle.mass_kg in meta.json: pass --mass-kg",
            file=sys.stderr,
        )
        return 2
    try:
        result = identify(series, mass)
    except IdentificationError as exc:
        seen = list(dict.fromkeys(str(v) for v in columns["state"] if str(v)))
        states = f" (states in the log: {', '.join(seen)})" if not np.any(series.flown) else ""
        raise IdentificationError(f"{args.log_dir}: {exc}{states}") from None
    text, data = vehicle_block(result, logged, mass_note)
    try:
        decode(yaml.safe_load(text)["vehicle"], VehicleConfig, source="identified vehicle")
    except ConfigError as exc:
        # A fit outside what the config accepts (e.g. hover thrust >= 0.95) is refused, not printed.
        raise ConfigError(f"{args.log_dir}: the fitted model is not a valid config: {exc}") from None
    sys.stdout.write(report_text(result, source, meta, columns))
    sys.stdout.write("\n# paste into your config (companion identify " + str(args.log_dir) + "):\n")
    sys.stdout.write(text)
    if args.json:
        payload = {"log_dir": str(args.log_dir), "source": source, **asdict(result), **data}
        args.json.write_text(json.dumps(_jsonable(payload), indent=2) + "\n", encoding="utf-8")
    return 0
