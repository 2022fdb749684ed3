"""A CPU quota for the daemon: a cgroup limiting processes to a share of one core (a slower board's stand-in).

A Pi 4 core runs Python 4-6x slower than the x86 machines this is developed on (a Pi 3B ~13x). Linux's CFS
bandwidth control stands in for it: cgroup v1 ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us`` or cgroup v2
``cpu.max``, root only. The kernel refuses a quota under 1 ms per period (EINVAL), so a share under one
core gets a longer period (0.25: 4 ms). Used by ``python -m bench --only budget`` (the daemon as its own
process) and ``companion sitl --daemon-cpu-quota`` (the harness process holding the daemon, moved in once
PX4 and the camera process, its children, run outside it).
"""

from __future__ import annotations

import contextlib
import math
import os
import shlex
from pathlib import Path

#: The period for a whole core, us (issue 12's 1 ms).
PERIOD_US = 1000
#: The kernel refuses a quota under 1 ms per period (EINVAL): a smaller share gets a longer period instead.
MIN_QUOTA_US = 1000

_V1 = Path("/sys/fs/cgroup/cpu")
_V2 = Path("/sys/fs/cgroup")


def period_us(quota: float) -> int:
    """Return the cgroup period, us, for a share of one core: 1 ms, or longer so its quota is >= 1 ms."""
    if not quota > 0.0:
        raise ValueError(f"a CPU quota must be > 0 cores, got {quota}")
    return max(PERIOD_US, math.ceil(MIN_QUOTA_US / quota))


class CpuQuota:
    """A cgroup limited to ``quota`` of one core; processes join it by :meth:`wrap` or :meth:`join`."""

    def __init__(self, quota: float, name: str = "companion") -> None:
        self.quota = quota
        self.period_us = period_us(quota)
        quota_us = round(quota * self.period_us)
        leaf = f"{name}-{os.getpid()}-{int(quota * 1000)}"
        if (_V1 / "cpu.cfs_quota_us").exists():
            self._root = _V1
            limits = {"cpu.cfs_period_us": str(self.period_us), "cpu.cfs_quota_us": str(quota_us)}
        elif (_V2 / "cgroup.controllers").exists() and "cpu" in (_V2 / "cgroup.controllers").read_text():
            self._root = _V2
            limits = {"cpu.max": f"{quota_us} {self.period_us}"}
        else:
            raise OSError("no cgroup cpu controller (v1 /sys/fs/cgroup/cpu or v2 cpu.max)")
        self.path = self._root / leaf
        self.path.mkdir(exist_ok=True)
        try:
            for knob, value in limits.items():
                (self.path / knob).write_text(value)
        except OSError:
            self.remove()  # a limit the kernel refused leaves no empty cgroup behind
            raise

    def wrap(self, argv: list[str]) -> list[str]:
        """Return a command line that joins the cgroup, then runs ``argv`` (its imports are limited too)."""
        procs = self.path / "cgroup.procs"
        return ["sh", "-c", f"echo $$ > {shlex.quote(str(procs))} && exec {shlex.join(argv)}"]

    def join(self, pid: int) -> None:
        """Move process ``pid`` (all its threads; not its children already running) into the quota."""
        (self.path / "cgroup.procs").write_text(str(pid))

    def leave(self, pid: int) -> None:
        """Move process ``pid`` back to the root cgroup (before :meth:`remove`)."""
        with contextlib.suppress(OSError):
            (self._root / "cgroup.procs").write_text(str(pid))

    def remove(self) -> None:
        """Remove the cgroup (its processes must have left or exited)."""
        with contextlib.suppress(OSError):
            self.path.rmdir()
