"""Flight logs: one directory per flight with a 100 Hz table, an events file and the run's metadata.

Layout of ``LOGDIR``::

    flight.csv    one row per control tick, columns :data:`COLUMNS` (units in the names; NaN = unknown)
    events.jsonl  one JSON object per line: {"t_s", "wall_time", "event", ...}
    meta.json     version, config, mission, start time

Rows and events go to a writer thread, so a slow disk never stalls the control loop; the writer flushes
to the OS at least every ``flush_interval_s`` (a crash of the process loses at most that much; ``fsync``
optionally protects against power loss too). When the row queue is full (the disk is slower than 100
rows/s for longer than the queue lasts) rows are dropped and counted, never blocking the loop; events have
their own queue and are written first.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt

from companion.metrics import NO_PHASE, PHASE_CODES, FlightRecord
from companion.planning.reference import Phase

FloatArray = npt.NDArray[np.float64]

_XYZ = ("x", "y", "z")
_V = ("vx", "vy", "vz")
_E = ("roll", "pitch", "yaw")

#: The columns of flight.csv, in order. ``t_s`` is when the tick ran (every value of the row refers to it),
#: ``tick_s`` when it was due on the 100 Hz grid. String columns: ``state``, ``phase``, ``setpoint`` (what the
#: setpoint was made of: none, idle, lift_off, track; companion.flight.SetpointKind), ``px4_mode`` (PX4's
#: mode as last reported). ``imu_f*`` is the newest IMU specific force (FLU body), ``truth_age_ms`` the age
#: of the simulator truth sample the true_* columns were extrapolated from, ``tilt_bias_*`` the autopilot's
#: attitude less the camera's as the model applies it (companion.estimation.tilt_bias; 0 when off).
COLUMNS: tuple[str, ...] = (
    "t_s",
    "tick_s",
    "state",
    "phase",
    "stream",
    *(f"ref_{a}_m" for a in _XYZ),
    *(f"ref_{a}_m_s" for a in _V),
    "ref_yaw_rad",
    *(f"est_{a}_m" for a in _XYZ),
    *(f"est_{a}_m_s" for a in _V),
    *(f"est_{a}_rad" for a in _E),
    *(f"est_w{a}_m_s2" for a in _XYZ),
    *(f"true_{a}_m" for a in _XYZ),
    *(f"true_{a}_m_s" for a in _V),
    *(f"true_{a}_rad" for a in _E),
    *(f"fix_{a}_m" for a in _XYZ),
    "fix_age_s",
    *(f"att_{a}_rad" for a in _E),
    *(f"cmd_{a}_rad" for a in _E),
    "cmd_thrust_n",
    "cmd_thrust_norm",
    "hover_thrust",
    "lateness_ms",
    "work_ms",
    "latency_ms",
    "pipeline_ms",
    "setpoint",
    "att_age_ms",
    "cpu_pct",
    *(f"imu_f{a}_m_s2" for a in _XYZ),
    "truth_age_ms",
    "px4_mode",
    "tilt_bias_roll_rad",
    "tilt_bias_pitch_rad",
)
_STRING_COLUMNS = {"state", "phase", "setpoint", "px4_mode"}


def _format(value: object) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float | int | np.floating | np.integer):
        v = float(value)
        # 10 significant digits: microseconds on a monotonic clock of days, micrometres on positions.
        return "nan" if not math.isfinite(v) else f"{v:.10g}"
    raise TypeError(f"cannot log {type(value).__name__}")


class FlightLogWriter:
    """Writes one flight's log directory from the daemon without blocking it.

    Two hand-offs to the writer thread, neither of which ever blocks the caller: rows (bounded at
    ``queue_rows``; when full, new rows are dropped and counted) and events (rare and precious: they wait
    in their own queue, which only a disk hung for hours could fill — then they too are counted as
    dropped). ``before_write`` runs before every file write, in the writer thread (fault injection: a
    slow SD card sleeps there).
    """

    def __init__(
        self,
        directory: Path,
        meta: dict[str, Any],
        *,
        flush_interval_s: float = 1.0,
        queue_rows: int = 6000,
        fsync: bool = False,
        before_write: Callable[[], object] | None = None,
        max_events: int = 10_000,
    ) -> None:
        self.directory = directory
        directory.mkdir(parents=True, exist_ok=True)
        (directory / "meta.json").write_text(json.dumps(meta, indent=2, default=str) + "\n", encoding="utf-8")
        self.flush_interval_s = flush_interval_s
        self.fsync = fsync
        self.before_write = before_write
        self.queue_rows = queue_rows
        self.max_events = max_events
        # deque append/popleft are atomic: the loop appends, the writer thread pops; no lock on the loop.
        self._rows: deque[tuple[object, ...]] = deque()
        self._pending_events: deque[dict[str, Any]] = deque()
        self._wake = threading.Event()
        self._stopping = False
        self.rows_written = 0
        self.rows_dropped = 0
        self.max_row_depth = 0
        self.events_written = 0
        self.events_dropped = 0
        self.write_errors = 0
        self._table: TextIO = (directory / "flight.csv").open("w", encoding="utf-8", newline="")
        self._events: TextIO = (directory / "events.jsonl").open("a", encoding="utf-8")
        self._csv = csv.writer(self._table)
        self._csv.writerow(COLUMNS)
        self._table.flush()
        self._thread = threading.Thread(target=self._run, name=f"flightlog:{directory.name}", daemon=True)
        self._thread.start()

    def row(self, values: Sequence[object]) -> None:
        """Queue one table row (values in :data:`COLUMNS` order); dropped and counted if the queue is full."""
        if len(values) != len(COLUMNS):
            raise ValueError(f"flight log row has {len(values)} values, expected {len(COLUMNS)}")
        depth = len(self._rows)
        if depth >= self.queue_rows or self._stopping:
            self.rows_dropped += 1
            return
        self._rows.append(tuple(values))
        self.max_row_depth = max(self.max_row_depth, depth + 1)
        if depth + 1 >= self.queue_rows // 2:
            # Rows are otherwise written in batches when the writer wakes by itself (10 Hz): waking its
            # thread for each of 100 rows a second cost ~5 % of the daemon's CPU.
            self._wake.set()

    def event(self, t_s: float, text: str, **fields: Any) -> None:
        """Queue one event line; never blocks (events wait in their own queue while the disk is slow)."""
        record = {"t_s": round(t_s, 4), "wall_time": datetime.now(UTC).isoformat(), "event": text, **fields}
        if len(self._pending_events) >= self.max_events:
            self.events_dropped += 1
            return
        self._pending_events.append(record)
        self._wake.set()

    def _write(self, f: TextIO, text: str) -> None:
        if self.before_write is not None:
            self.before_write()
        f.write(text)

    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            # Rows are batched (the writer wakes at 10 Hz, not per row) but the flush stays on time: a
            # crash loses at most flush_interval_s plus one 0.1 s batch.
            due = last_flush + self.flush_interval_s - time.monotonic()
            self._wake.wait(max(0.0, min(0.1, due)))
            self._wake.clear()
            stopping = self._stopping
            # Events first: a slow disk delays them behind at most the row being written.
            while self._pending_events or self._rows:
                while self._pending_events:
                    record = self._pending_events.popleft()
                    try:
                        self._write(self._events, json.dumps(record, default=str) + "\n")
                        self.events_written += 1
                    except (OSError, TypeError, ValueError):
                        self.write_errors += 1
                if self._rows:
                    values = self._rows.popleft()
                    try:
                        if self.before_write is not None:
                            self.before_write()
                        self._csv.writerow([_format(v) for v in values])
                        self.rows_written += 1
                    except (OSError, TypeError, ValueError):
                        self.write_errors += 1
                if time.monotonic() - last_flush >= self.flush_interval_s:
                    self._flush()
                    last_flush = time.monotonic()
            if time.monotonic() - last_flush >= self.flush_interval_s:
                self._flush()
                last_flush = time.monotonic()
            if stopping:
                break
        self._flush()
        for f in (self._table, self._events):
            with contextlib.suppress(OSError):
                f.close()

    def _flush(self) -> None:
        for f in (self._table, self._events):
            try:
                f.flush()
                if self.fsync:
                    os.fsync(f.fileno())
            except OSError:
                self.write_errors += 1

    def close(self, timeout_s: float = 5.0) -> None:
        """Write what is queued, flush and close the files; wait at most ``timeout_s`` (0: do not wait —
        the writer thread finishes and closes the files by itself)."""
        self._stopping = True
        self._wake.set()
        if timeout_s > 0.0:
            self._thread.join(timeout_s)

    @property
    def closed(self) -> bool:
        """Return whether everything queued has been written and the files are closed."""
        return not self._thread.is_alive()

    def stats(self) -> dict[str, int]:
        """Return the writer's counters for ``status``."""
        return {
            "rows_written": self.rows_written,
            "rows_dropped": self.rows_dropped,
            "queue_depth": len(self._rows),
            "max_queue_depth": self.max_row_depth,
            "events_written": self.events_written,
            "events_pending": len(self._pending_events),
            "events_dropped": self.events_dropped,
            "write_errors": self.write_errors,
        }


def new_flight_directory(root: Path, name: str, now: datetime | None = None) -> Path:
    """Return a fresh directory name under ``root`` for a flight: ``YYYYmmdd-HHMMSS-name``."""
    stamp = (now or datetime.now(UTC)).strftime("%Y%m%d-%H%M%S")
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in name)[:40] or "flight"
    path = root / f"{stamp}-{safe}"
    n = 1
    while path.exists():
        n += 1
        path = root / f"{stamp}-{safe}-{n}"
    return path


# --- reading -----------------------------------------------------------------------------------------


def read_table(path: Path) -> dict[str, Any]:
    """Return the columns of a flight.csv as arrays (floats; ``state``/``phase`` as string arrays).

    A last line cut short by a crash is ignored; unknown columns are kept, missing ones are NaN.
    """
    with path.open(encoding="utf-8", newline="") as f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path}: empty flight table") from None
        rows = [r for r in reader if len(r) == len(header)]
    columns: dict[str, Any] = {}
    for i, name in enumerate(header):
        values = [r[i] for r in rows]
        if name in _STRING_COLUMNS:
            columns[name] = np.array(values, dtype=object)
        else:
            columns[name] = np.array([_parse_float(v) for v in values], dtype=np.float64)
    n = len(rows)
    for name in COLUMNS:
        if name not in columns:
            columns[name] = (
                np.full(n, np.nan) if name not in _STRING_COLUMNS else np.array([""] * n, dtype=object)
            )
    return columns


def _parse_float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def _stack(columns: dict[str, Any], names: Sequence[str]) -> FloatArray:
    return np.stack([np.asarray(columns[n], dtype=np.float64) for n in names], axis=1)


def record_from_table(columns: dict[str, Any]) -> FlightRecord:
    """Return the flight record (the input of :func:`companion.metrics.compute_metrics`) of a flight table."""
    codes = {p.value: c for p, c in PHASE_CODES.items()}
    phase = np.array([codes.get(str(v), NO_PHASE) for v in columns["phase"]], dtype=np.int8)
    return FlightRecord(
        t_s=np.asarray(columns["t_s"], dtype=np.float64),
        phase=phase,
        ref_position_m=_stack(columns, [f"ref_{a}_m" for a in _XYZ]),
        ref_velocity_m_s=_stack(columns, [f"ref_{a}_m_s" for a in _V]),
        true_position_m=_stack(columns, [f"true_{a}_m" for a in _XYZ]),
        true_velocity_m_s=_stack(columns, [f"true_{a}_m_s" for a in _V]),
        true_euler_rad=_stack(columns, [f"true_{a}_rad" for a in _E]),
        est_position_m=_stack(columns, [f"est_{a}_m" for a in _XYZ]),
        est_velocity_m_s=_stack(columns, [f"est_{a}_m_s" for a in _V]),
        est_euler_rad=_stack(columns, [f"est_{a}_rad" for a in _E]),
        cmd_euler_rad=_stack(columns, [f"cmd_{a}_rad" for a in _E]),
        cmd_thrust_n=np.asarray(columns["cmd_thrust_n"], dtype=np.float64),
        cmd_thrust_normalised=np.asarray(columns["cmd_thrust_norm"], dtype=np.float64),
        hover_thrust=np.asarray(columns["hover_thrust"], dtype=np.float64),
    )


def read_events(path: Path) -> list[dict[str, Any]]:
    """Return the events of an events.jsonl (a line cut short by a crash is skipped)."""
    events: list[dict[str, Any]] = []
    if not path.exists():
        return events
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            item = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(item, dict):
            events.append(item)
    return events


def write_record(
    directory: Path, record: FlightRecord, meta: dict[str, Any], events: Sequence[str] = ()
) -> Path:
    """Write a finished flight record (e.g. a lockstep run) as a flight log directory; return it."""
    names = {code: p.value for p, code in PHASE_CODES.items()}
    writer = FlightLogWriter(directory, meta, queue_rows=len(record.t_s) + 16)
    vectors = {
        "ref_{}_m": record.ref_position_m,
        "ref_{}_m_s": record.ref_velocity_m_s,
        "est_{}_m": record.est_position_m,
        "est_{}_m_s": record.est_velocity_m_s,
        "true_{}_m": record.true_position_m,
        "true_{}_m_s": record.true_velocity_m_s,
    }
    angles = {
        "est_{}_rad": record.est_euler_rad,
        "true_{}_rad": record.true_euler_rad,
        "cmd_{}_rad": record.cmd_euler_rad,
    }
    for i in range(len(record.t_s)):
        phase = names.get(int(record.phase[i]), "")
        values: dict[str, object] = dict.fromkeys(COLUMNS, math.nan)
        values.update(
            t_s=record.t_s[i], tick_s=record.t_s[i], state="route" if phase else "", phase=phase, stream=1
        )
        for pattern, array in vectors.items():
            for j, axis in enumerate(("vx", "vy", "vz") if pattern.endswith("_m_s") else _XYZ):
                values[pattern.format(axis)] = array[i, j]
        for pattern, array in angles.items():
            for j, axis in enumerate(_E):
                values[pattern.format(axis)] = array[i, j]
        values.update(
            cmd_thrust_n=record.cmd_thrust_n[i],
            cmd_thrust_norm=record.cmd_thrust_normalised[i],
            hover_thrust=record.hover_thrust[i],
        )
        writer.row([values[c] for c in COLUMNS])
    for text in events:
        writer.event(float(record.t_s[-1]) if len(record.t_s) else 0.0, text)
    writer.close(timeout_s=300.0)
    return directory


def phase_name(phase: Phase | None) -> str:
    """Return the string stored in the ``phase`` column (empty outside a mission)."""
    return "" if phase is None else phase.value
