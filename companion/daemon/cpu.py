"""Where the daemon's CPU goes: the process's share of a core, per thread, per section of the event loop.

A Raspberry Pi core runs Python 4-6x slower than the x86 machines this is developed on (a Pi 3B ~13x), so
the daemon's CPU is a figure like its tracking error: ``status`` and the flight log carry it. Threads are
read from ``/proc/self/task`` (Linux: the Pi's OS); sections of the event-loop thread (the 100 Hz tick, the
MAVLink receive path, the camera hand-off) are timed with ``time.thread_time`` where they run.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from pathlib import Path

_CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def thread_cpu_s() -> dict[str, float]:
    """Return the CPU time (user + system, s) of each live Python thread of this process, by thread name."""
    out: dict[str, float] = {}
    for t in threading.enumerate():
        tid = t.native_id
        if tid is None:
            continue
        try:
            fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        # Fields after the command: state is [0]; utime and stime are the 14th and 15th of stat, [11], [12].
        cpu = (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS
        out[t.name] = out.get(t.name, 0.0) + cpu
    return out


def process_cpu_s() -> float:
    """Return this process's CPU time (user + system, all threads), s."""
    t = os.times()
    return t.user + t.system


class CpuMeter:
    """The process's CPU share over a rolling window, and CPU time by named section of the loop thread."""

    def __init__(self, window_s: float = 5.0) -> None:
        self.window_s = window_s
        self._samples: deque[tuple[float, float]] = deque()
        self._wall0 = time.monotonic()
        self._cpu0 = process_cpu_s()
        self.sections: dict[str, float] = {}

    def add(self, section: str, cpu_s: float) -> None:
        """Count ``cpu_s`` of thread time spent in ``section``."""
        self.sections[section] = self.sections.get(section, 0.0) + cpu_s

    def sample(self) -> float:
        """Record the process CPU now; return its share of one core over the window, percent."""
        now, cpu = time.monotonic(), process_cpu_s()
        self._samples.append((now, cpu))
        while len(self._samples) > 2 and now - self._samples[0][0] > self.window_s:
            self._samples.popleft()
        t0, c0 = self._samples[0]
        return 100.0 * (cpu - c0) / (now - t0) if now > t0 else 0.0

    def summary(self) -> dict[str, object]:
        """Return the CPU figures for ``status``: shares (percent of one core), seconds by thread/section."""
        now, cpu = time.monotonic(), process_cpu_s()
        life = max(now - self._wall0, 1e-9)
        t0, c0 = self._samples[0] if self._samples else (self._wall0, self._cpu0)
        recent = 100.0 * (cpu - c0) / (now - t0) if now > t0 else 0.0
        return {
            "percent_of_core": round(recent, 1),
            "percent_of_core_since_start": round(100.0 * (cpu - self._cpu0) / life, 1),
            "cpu_s": round(cpu - self._cpu0, 3),
            "threads_cpu_s": {k: round(v, 3) for k, v in sorted(thread_cpu_s().items())},
            "loop_sections_cpu_s": {k: round(v, 3) for k, v in sorted(self.sections.items())},
        }
