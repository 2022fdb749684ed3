"""The CPU quota that stands in for a slower board: periods the kernel accepts, and a process held to it."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.sim.cpu_quota import CpuQuota, period_us


def test_that_a_share_under_one_core_gets_a_period_with_a_quota_of_at_least_1_ms() -> None:
    # This kernel refuses cpu.cfs_quota_us under 1000 us (EINVAL): the 0.5 / 0.25 / 0.12 of issue 12 at a
    # 1 ms period failed at the first write.
    assert [period_us(q) for q in (2.0, 1.0, 0.5, 0.25, 0.12)] == [1000, 1000, 2000, 4000, 8334]
    assert all(round(q * period_us(q)) >= 1000 for q in (1.0, 0.5, 0.25, 0.12, 0.01))
    with pytest.raises(ValueError, match="quota"):
        period_us(0.0)


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_that_a_process_moved_into_the_quota_is_held_to_it_and_can_leave() -> None:
    try:
        quota = CpuQuota(0.2, name="companion-test")
    except OSError as exc:
        pytest.skip(f"no cgroup CPU quota can be made here ({exc})")
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        try:
            quota.join(spinner.pid)
        except OSError as exc:  # a container may let us make a cgroup but not move a process into it
            pytest.skip(f"cannot move a process into a cgroup here ({exc})")
        assert str(spinner.pid) in (quota.path / "cgroup.procs").read_text().split()
        time.sleep(0.2)
        cpu0, t0 = _cpu_s(spinner.pid), time.monotonic()
        time.sleep(1.5)
        share = (_cpu_s(spinner.pid) - cpu0) / (time.monotonic() - t0)
        assert 0.0 < share < 0.45, share  # held to ~0.2 of a core (a busy machine only gives it less)
        quota.leave(spinner.pid)
        assert str(spinner.pid) not in (quota.path / "cgroup.procs").read_text().split()
    finally:
        spinner.kill()
        spinner.wait()
        quota.remove()
    assert not quota.path.exists()
