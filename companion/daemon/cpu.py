"""Where the daemon's CPU goes: the process's share of a core, per thread, per section of the event loop.

A Raspberry Pi core runs Python 4-6x slower than the x86 machines this is developed on (a Pi 3B ~13x), so
the daemon's CPU is a figure like its tracking error: ``status`` and the flight log carry it. Threads are
read from ``/proc/self/task`` (Linux: the Pi's OS); sections of the event-loop thread (the 100 Hz tick, the
MAVLink receive path, the camera hand-off) are timed with ``time.thread_time`` where they run.
"""

from __future__ import annotations

import gc
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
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

    def snapshot(self, extra_sections: dict[str, float] | None = None) -> CpuSnapshot:
        """Return the counters now (``extra_sections``: sections timed elsewhere, e.g. the link's receive)."""
        sections = dict(self.sections)
        sections.update(extra_sections or {})
        return CpuSnapshot(time.monotonic(), process_cpu_s(), thread_cpu_s(), sections)

    def since(self, before: CpuSnapshot, extra_sections: dict[str, float] | None = None) -> dict[str, object]:
        """Return the CPU spent since ``before``, each as percent of one core: process, threads, sections."""
        now = self.snapshot(extra_sections)
        span = max(now.wall_s - before.wall_s, 1e-9)

        def percent(after: dict[str, float], earlier: dict[str, float]) -> dict[str, float]:
            return {k: round(100.0 * (v - earlier.get(k, 0.0)) / span, 2) for k, v in sorted(after.items())}

        return {
            "span_s": round(span, 3),
            "cpu_s": round(now.cpu_s - before.cpu_s, 3),
            "percent_of_core": round(100.0 * (now.cpu_s - before.cpu_s) / span, 1),
            "threads_percent_of_core": percent(now.threads_cpu_s, before.threads_cpu_s),
            "sections_percent_of_core": percent(now.sections_cpu_s, before.sections_cpu_s),
        }


@dataclass(frozen=True)
class CpuSnapshot:
    """The process's CPU counters at one moment: what :meth:`CpuMeter.since` measures a span from."""

    wall_s: float
    cpu_s: float
    threads_cpu_s: dict[str, float]
    sections_cpu_s: dict[str, float]


class GcPauses:
    """The garbage collector's pauses of this process: how many per generation, their total and longest, ms.

    A full (generation 2) collection walks every tracked object: ~0.1 s with the daemon's ~110 000 objects on
    this x86 VM, several times that on a Pi, with no thread running Python. Measured over a route-A flight
    here: ~40 young collections (<= 20 ms each), no full one. Installed as a ``gc.callbacks`` hook.
    """

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.total_ms = [0.0, 0.0, 0.0]
        self.max_ms = [0.0, 0.0, 0.0]
        self._t0 = 0.0

    def start(self) -> None:
        """Install the hook."""
        if self._on_gc not in gc.callbacks:
            gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        g = min(max(int(info.get("generation", 0)), 0), 2)
        ms = (time.perf_counter() - self._t0) * 1000.0
        self.count[g] += 1
        self.total_ms[g] += ms
        self.max_ms[g] = max(self.max_ms[g], ms)

    def close(self) -> None:
        """Remove the hook."""
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)

    def summary(self) -> dict[str, object]:
        """Return the pauses for ``status``: per generation 0/1/2, count, total and longest, ms."""
        return {
            "collections": list(self.count),
            "total_ms": [round(v, 1) for v in self.total_ms],
            "max_ms": [round(v, 1) for v in self.max_ms],
        }
