"""Config: strict keys, typed values, key paths in every error, defaults in one place."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from companion.config import Config, apply_override, load_config, to_builtins
from companion.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_that_default_yaml_documents_exactly_the_built_in_defaults() -> None:
    assert load_config(ROOT / "configs" / "default.yaml") == Config()


def _keys(d: dict, prefix: str = "") -> set[str]:
    out: set[str] = set()
    for k, v in d.items():
        out.add(prefix + k)
        if isinstance(v, dict):
            out |= _keys(v, prefix + k + ".")
    return out


def test_that_default_yaml_names_every_key() -> None:
    import yaml

    documented = _keys(yaml.safe_load((ROOT / "configs" / "default.yaml").read_text()))
    assert documented == _keys(to_builtins(Config()))


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("control.gain=4", "control.gain: unknown key"),
        ("control.rate_hz=fast", "control.rate_hz: expected float, got 'fast'"),
        ("control.paper.k=[4,-1,4]", "control.paper.k[1]: expected float > 0.0, got -1"),
        ("vehicle.mass_kg=.nan", "vehicle.mass_kg: must be a finite number, got nan"),
        ("vehicle.drag_n_per_m_s=.inf", "vehicle.drag_n_per_m_s: must be a finite number, got inf"),
        ("control.law=pid", "control.law: invalid enum value 'pid'"),
        (
            "vehicle.attitude.time_constant_s=[0.1,0.1]",
            "vehicle.attitude.time_constant_s: expected array of length 3",
        ),
        ("control.limits.min_thrust=0.95", "control.limits: min_thrust must be < max_thrust"),
    ],
)
def test_that_bad_values_are_refused_naming_the_key_path_and_value(override: str, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[override])
    assert message in str(info.value)


def test_that_a_file_with_a_misspelled_key_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("control:\n  full_order:\n    horizontal_pole_rad_s: [1, 2, 3, 4]\n")
    with pytest.raises(ConfigError, match=r"control\.full_order\.horizontal_pole_rad_s: unknown key"):
        load_config(f)


def test_that_yaml_syntax_errors_give_the_line(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("control:\n  law: [full_order\n")
    with pytest.raises(ConfigError, match=r"invalid YAML \(line \d+"):
        load_config(f)


def test_that_overrides_win_over_the_file(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("control:\n  law: paper\n  rate_hz: 50\n")
    c = load_config(f, ["control.rate_hz=200", "vehicle.attitude.delay_s=0.05"])
    assert (c.control.law, c.control.rate_hz, c.vehicle.attitude.delay_s) == ("paper", 200.0, 0.05)


def test_that_an_override_into_a_value_is_refused() -> None:
    data: dict = {"control": {"law": "paper"}}
    with pytest.raises(ConfigError, match=r"control\.law is not a section"):
        apply_override(data, "control.law.x=1")
    with pytest.raises(ConfigError, match=r"expected key\.path=value"):
        apply_override(data, "control.law")


@pytest.mark.parametrize(
    "args",
    [
        ["config", "check", "--set", "control.paper.alpha=[4,4,-4]"],
        ["sim", "--lockstep", "--set", "control.rate_hz=abc"],
        ["sim", "--lockstep", "--set", "vehicle.mass_kg=.nan"],
        ["sim", "--lockstep", "--set", "contrl.law=paper"],
    ],
)
def test_that_the_cli_exits_2_with_the_key_path_and_no_traceback(args: list[str]) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "companion.cli", *args], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    key = args[-1].split("=")[0]
    assert key in proc.stderr or key.split(".")[0] + ": unknown key" in proc.stderr


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "configs").glob("*.yaml")))
def test_that_every_shipped_config_loads(name: str) -> None:
    load_config(ROOT / "configs" / name)


def test_that_the_operators_default_socket_is_the_daemons() -> None:
    from companion.config import Config
    from companion.daemon.control_socket import DEFAULT_SOCKET

    assert Config().daemon.control_socket == DEFAULT_SOCKET


def test_that_an_operator_command_loads_neither_scipy_nor_opencv() -> None:
    # companion status is what an operator types on the Pi: it must not pay for the whole stack.
    import subprocess
    import sys

    code = (
        "import sys; from companion import cli; cli.build_parser('status'); "
        "print(sorted(m for m in ('scipy', 'cv2', 'matplotlib', 'numpy') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_that_each_command_built_alone_has_the_options_of_the_full_parser() -> None:
    import argparse

    from companion import cli

    def options(parser: argparse.ArgumentParser, name: str) -> set[str]:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        return {o for action in sub.choices[name]._actions for o in action.option_strings}

    full = cli.build_parser()
    for name in cli.COMMANDS:
        assert options(cli.build_parser(name), name) == options(full, name), name
        assert len(options(full, name)) > 1  # more than --help: the module registered its options
