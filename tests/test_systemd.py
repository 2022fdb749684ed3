"""The systemd unit and its install script."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "companion.service"


def unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read_string(UNIT.read_text())
    return parser


def test_that_the_unit_is_a_watched_notify_service_with_its_own_user_and_directories() -> None:
    s = unit()["Service"]
    assert s["Type"] == "notify" and s["WatchdogSec"] and s["Restart"] == "on-failure"
    assert s["User"] == "companion" and set(s["SupplementaryGroups"].split()) == {"dialout", "video"}
    for key in ("RuntimeDirectory", "StateDirectory", "LogsDirectory"):
        assert s[key] == "companion"
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "ProtectKernelModules", "RestrictSUIDSGID"):
        assert s[key] == "yes"
    assert s["ProtectSystem"] == "strict"
    assert "companion run --config /etc/companion/companion.yaml" in s["ExecStart"]
    # Stopping lands first (daemon.shutdown_timeout_s defaults to 30 s): systemd must wait longer.
    assert int(s["TimeoutStopSec"].rstrip("s")) > 30


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_that_systemd_analyze_verify_accepts_the_unit(tmp_path: Path) -> None:
    # verify checks that ExecStart exists and the user resolves: point them at this machine's.
    text = UNIT.read_text().replace(
        "/opt/companion/venv/bin/companion", str(Path(sys.executable).parent / "companion")
    )
    text = text.replace("User=companion", "User=root").replace("Group=companion", "Group=root")
    local = tmp_path / "companion.service"
    local.write_text(text)
    proc = subprocess.run(
        ["systemd-analyze", "verify", str(local)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert "companion.service" not in proc.stderr, proc.stderr


def test_that_the_install_script_parses_and_documents_itself() -> None:
    script = ROOT / "systemd" / "install.sh"
    assert subprocess.run(["bash", "-n", str(script)], timeout=30).returncode == 0
    out = subprocess.run(["bash", str(script), "--help"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "systemd service" in out.stdout
    bad = subprocess.run(["bash", str(script), "--bogus"], capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "unknown option" in bad.stderr
