"""Flight logs: written without blocking, readable after a crash, reported with figures and metrics."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from companion.flightlog import COLUMNS, FlightLogWriter, read_events, read_table, record_from_table
from companion.report import make_report
from companion.sim.lockstep import run_lockstep, scenario_config
from companion.sim.scenarios import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _row(t: float, phase: str = "route") -> list[object]:
    values: dict[str, object] = {c: math.nan for c in COLUMNS}
    values.update(
        {
            "t_s": t,
            "tick_s": t + 0.0003,
            "state": "route",
            "phase": phase,
            "stream": True,
            "ref_x_m": t,
            "true_x_m": t + 0.001,
            "est_x_m": t + 0.002,
            "lateness_ms": 0.3,
        }
    )
    return [values[c] for c in COLUMNS]


def test_that_rows_and_events_round_trip(tmp_path: Path) -> None:
    log = FlightLogWriter(tmp_path / "f", {"mission": "m"})
    for k in range(250):
        log.row(_row(k * 0.01))
    log.event(1.0, "hello", detail=3)
    log.close()
    cols = read_table(tmp_path / "f" / "flight.csv")
    assert len(cols["t_s"]) == 250
    assert np.allclose(cols["true_x_m"], np.arange(250) * 0.01 + 0.001, atol=1e-9)
    assert np.all(np.isnan(cols["true_y_m"]))
    assert read_events(tmp_path / "f" / "events.jsonl")[0]["detail"] == 3
    assert json.loads((tmp_path / "f" / "meta.json").read_text())["mission"] == "m"
    record = record_from_table(cols)
    assert record.true_position_m.shape == (250, 3) and set(record.phase) == {1}


def test_that_a_row_of_the_wrong_width_is_refused(tmp_path: Path) -> None:
    log = FlightLogWriter(tmp_path / "f", {})
    with pytest.raises(ValueError, match="expected"):
        log.row([1.0, 2.0])
    log.close()


def test_that_the_writer_flushes_within_a_second_while_running(tmp_path: Path) -> None:
    log = FlightLogWriter(tmp_path / "f", {}, flush_interval_s=0.2)
    for k in range(100):
        log.row(_row(k * 0.01))
    deadline = time.monotonic() + 5.0
    n = 0
    while time.monotonic() < deadline:
        n = len(read_table(tmp_path / "f" / "flight.csv")["t_s"])
        if n == 100:
            break
        time.sleep(0.05)
    assert n == 100, "rows must reach the file without close()"
    log.close()


def test_that_a_full_queue_drops_and_counts_rows_instead_of_blocking(tmp_path: Path) -> None:
    log = FlightLogWriter(tmp_path / "f", {}, queue_rows=10)
    t0 = time.monotonic()
    for k in range(5000):
        log.row(_row(k * 0.01))
    assert time.monotonic() - t0 < 5.0
    log.close()
    stats = log.stats()
    assert stats["rows_written"] + stats["rows_dropped"] == 5000


def test_that_a_log_killed_mid_write_is_still_readable_by_report(tmp_path: Path) -> None:
    code = f"""
import math, os, sys, time
sys.path.insert(0, {str(ROOT)!r})
from companion.flightlog import COLUMNS, FlightLogWriter
log = FlightLogWriter(__import__('pathlib').Path({str(tmp_path / "k")!r}), {{}}, flush_interval_s=0.1)
for k in range(100000):
    v = {{c: math.nan for c in COLUMNS}}
    v.update(t_s=k * 0.01, tick_s=k * 0.01, state='route', phase='route', stream=1)
    v.update(ref_x_m=0.0, ref_y_m=0.0, ref_z_m=1.0, true_x_m=0.001, true_y_m=0.0, true_z_m=1.0)
    log.row([v[c] for c in COLUMNS])
    time.sleep(0.001)
"""
    proc = subprocess.Popen([sys.executable, "-c", code])
    csv_path = tmp_path / "k" / "flight.csv"
    deadline = time.monotonic() + 60.0  # the child's imports take seconds on a loaded machine
    while time.monotonic() < deadline and (not csv_path.exists() or csv_path.read_text().count("\n") < 300):
        time.sleep(0.1)
    proc.kill()  # SIGKILL mid-write: no close(), no flush at exit
    proc.wait()
    cols = read_table(tmp_path / "k" / "flight.csv")
    assert len(cols["t_s"]) > 100
    metrics = make_report(tmp_path / "k")
    assert metrics["rows"] == len(cols["t_s"])
    assert metrics["track_rms_m"] == pytest.approx(0.001, abs=1e-6)


def test_that_report_of_a_lockstep_run_reproduces_its_metrics_and_draws_the_figures(tmp_path: Path) -> None:
    from companion.flightlog import write_record

    scenario = load_scenario("step")
    result = run_lockstep(scenario, scenario_config(scenario))
    write_record(tmp_path / "s", result.record, {"scenario": "step", "law": "full_order"}, ["route complete"])
    metrics = make_report(tmp_path / "s", settle_s=scenario.settle_s)
    assert metrics["track_rms_m"] == pytest.approx(result.metrics.track_rms_m, rel=1e-5)
    assert metrics["crosstrack_max_m"] == pytest.approx(result.metrics.crosstrack_max_m, rel=1e-5)
    assert metrics["completed"] is True and metrics["metrics_source"] == "true state"
    for name in ("xy.png", "z.png", "velocity.png", "errors.png"):
        assert (tmp_path / "s" / name).stat().st_size > 1000
    assert json.loads((tmp_path / "s" / "metrics.json").read_text()) == metrics


def test_that_report_of_a_missing_log_exits_1_with_a_message(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "companion.cli", "report", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert proc.returncode == 1 and "not a flight log" in proc.stderr and "Traceback" not in proc.stderr
