"""The daemon's state directory: the uploaded mission and the flight marker, written atomically.

``mission.yaml``  the mission last uploaded (validated and planned before it is stored)
``flight.json``   what the daemon was doing, updated on every executive state change: after a crash or a
                  SIGKILL the restarted daemon reads it, reports the interrupted flight in ``status`` and does
                  *not* resume it by itself.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import threading
from pathlib import Path
from typing import Any

MISSION_FILE = "mission.yaml"
FLIGHT_FILE = "flight.json"


def write_atomic(path: Path, text: str, mode: int = 0o640) -> None:
    """Write ``text`` to ``path`` so that a reader sees either the old or the new file, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        Path(tmp).chmod(mode)
        Path(tmp).replace(path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            Path(tmp).unlink()
        raise
    # The rename must reach the disk too, or a power cut can bring back the old file.
    with contextlib.suppress(OSError):
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


class StateStore:
    """Reads and writes the daemon's files under ``state_dir``.

    ``save_flight_soon`` hands the flight record to a writer thread (latest wins): the record is written
    and fsync'ed off the control loop, which must not wait for an SD card at every state change.
    """

    def __init__(self, state_dir: Path) -> None:
        self.state_dir = state_dir
        state_dir.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()  # held while the record file is written
        self._slot_lock = threading.Lock()  # held only to swap the pending record (never across a write)
        self._pending: dict[str, Any] | None = None
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.write_errors = 0
        self.records_written = 0

    @property
    def mission_path(self) -> Path:
        """Return the path of the stored mission."""
        return self.state_dir / MISSION_FILE

    def save_mission(self, text: str) -> None:
        """Store an uploaded (already validated) mission's YAML text."""
        write_atomic(self.mission_path, text)

    def load_mission_text(self) -> str | None:
        """Return the stored mission's text, or None when none was uploaded."""
        try:
            return self.mission_path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None

    def save_flight(self, record: dict[str, Any]) -> None:
        """Record the executive's current state (and log directory) for the next start to read, now."""
        with self._lock:
            with self._slot_lock:
                self._pending = None  # this record is newer than any still waiting
            write_atomic(self.state_dir / FLIGHT_FILE, json.dumps(record, default=str) + "\n", mode=0o640)
            self.records_written += 1

    def save_flight_soon(self, record: dict[str, Any]) -> None:
        """Hand the record to the writer thread (never blocks; a newer record replaces an unwritten one)."""
        with self._slot_lock:
            self._pending = record
        if self._thread is None:
            self._thread = threading.Thread(target=self._writer, name="state-store", daemon=True)
            self._thread.start()
        self._wake.set()

    def _writer(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                with self._slot_lock:
                    record, self._pending = self._pending, None
                if record is None:
                    continue
                try:
                    text = json.dumps(record, default=str) + "\n"
                    write_atomic(self.state_dir / FLIGHT_FILE, text, mode=0o640)
                    self.records_written += 1
                except OSError:
                    self.write_errors += 1

    def load_flight(self) -> dict[str, Any] | None:
        """Return the flight record left by the previous run, or None (missing or unreadable)."""
        try:
            data = json.loads((self.state_dir / FLIGHT_FILE).read_text(encoding="utf-8"))
        except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
            return None
        return data if isinstance(data, dict) else None
