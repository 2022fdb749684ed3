"""The lockstep simulator end to end through the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from companion.sim.lockstep import run_lockstep, scenario_config
from companion.sim.scenarios import available_scenarios, load_scenario

ROOT = Path(__file__).resolve().parents[1]
REQUIRED_KEYS = {
    "scenario",
    "law",
    "completed",
    "hover_std_m",
    "track_rms_m",
    "track_max_m",
    "crosstrack_rms_m",
    "crosstrack_max_m",
    "duration_s",
    "realtime_factor",
}


def test_that_the_shipped_scenarios_load() -> None:
    names = available_scenarios()
    assert {"hover", "step"} <= set(names)
    for name in names:
        assert load_scenario(name).name == name


def test_that_hover_holds_within_a_centimetre_on_noisy_state() -> None:
    scenario = load_scenario("hover")
    result = run_lockstep(scenario, scenario_config(scenario), seed=1)
    assert result.metrics.completed
    assert result.metrics.hover_std_m < 0.01
    assert result.metrics.duration_s >= 59.9


def test_that_sim_lockstep_prints_the_figures_and_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "m.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "sim",
            "--lockstep",
            "--scenario",
            "step",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "tracking" in proc.stdout and "cross-track" in proc.stdout and "hover std" in proc.stdout
    figures = json.loads(out.read_text())
    assert set(figures) >= REQUIRED_KEYS
    assert figures["scenario"] == "step" and figures["law"] == "full_order" and figures["completed"] is True
    assert figures["step_x_overshoot_pct"] < 5.0


def test_that_a_diverging_run_exits_1_and_says_so(tmp_path: Path) -> None:
    out = tmp_path / "m.json"
    scenario = tmp_path / "long-step.yaml"
    scenario.write_text(
        "name: long-step\nreference: {kind: step, end_m: [1.0, 0.0, 1.0], duration_s: 40.0}\n"
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "companion.cli",
            "sim",
            "--lockstep",
            "--scenario",
            str(scenario),
            "--law",
            "paper",
            "--set",
            "control.limits.max_tilt_deg=60",
            "--set",
            "control.paper.k=[8,8,4]",
            "--set",
            "control.paper.alpha=[8,8,4]",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    figures = json.loads(out.read_text())
    assert proc.returncode == 1
    assert figures["completed"] is False and "DIVERGED" in proc.stdout


def test_that_an_unknown_scenario_lists_the_known_ones() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "companion.cli", "sim", "--lockstep", "--scenario", "nope"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert proc.returncode == 2 and "hover" in proc.stderr and "Traceback" not in proc.stderr
