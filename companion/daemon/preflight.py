"""Checks before the daemon starts: the paths of its config are usable (clear errors, not tracebacks).

The config's own validation refuses malformed values (a NUL byte in a daemon path, an empty one); what only
the running system can tell — a state directory that is a file, a log directory this user cannot write, a
socket directory under a file — is checked here, once, at start, with the key path in the message.
"""

from __future__ import annotations

import os
from pathlib import Path

from companion.config import Config
from companion.errors import ConfigError


def check_directory(key: str, path: Path) -> None:
    """Create ``path`` if missing; raise ConfigError naming ``key`` unless it is a writable directory."""
    if "\x00" in str(path):
        raise ConfigError(f"{key}: must not contain a NUL byte")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ConfigError(f"{key}: {path} exists and is not a directory") from None
    except NotADirectoryError:
        raise ConfigError(f"{key}: {path}: a parent of it is a file, not a directory") from None
    except PermissionError:
        raise ConfigError(f"{key}: {path}: permission denied (cannot create it)") from None
    except OSError as exc:
        raise ConfigError(f"{key}: {path}: {exc.strerror or exc}") from None
    if not path.is_dir():
        raise ConfigError(f"{key}: {path} is not a directory")
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(f"{key}: {path} is not writable by this user (uid {os.getuid()})")


def check_paths(config: Config) -> None:
    """Raise ConfigError naming the key of the first configured path the daemon cannot use."""
    d = config.daemon
    check_directory("daemon.state_dir", Path(d.state_dir))
    check_directory("daemon.log_dir", Path(d.log_dir))
    socket_path = Path(d.control_socket)
    check_directory("daemon.control_socket", socket_path.parent)
    if socket_path.is_dir():
        raise ConfigError(f"daemon.control_socket: {socket_path} is a directory")
    for key, value in (
        ("link.signing.key_file", config.link.signing.key_file),
        ("camera.calibration_file", config.camera.calibration_file or ""),
        ("camera.device", config.camera.device),
    ):
        if "\x00" in value:
            raise ConfigError(f"{key}: must not contain a NUL byte")
