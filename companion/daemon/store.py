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
    """Reads and writes the daemon's files under ``state_dir``."""

    def __init__(self, state_dir: Path) -> None:
        self.state_dir = state_dir
        state_dir.mkdir(parents=True, exist_ok=True)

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
        """Record the executive's current state (and log directory) for the next start to read."""
        write_atomic(self.state_dir / FLIGHT_FILE, json.dumps(record, default=str) + "\n", mode=0o640)

    def load_flight(self) -> dict[str, Any] | None:
        """Return the flight record left by the previous run, or None (missing or unreadable)."""
        try:
            data = json.loads((self.state_dir / FLIGHT_FILE).read_text(encoding="utf-8"))
        except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
            return None
        return data if isinstance(data, dict) else None
