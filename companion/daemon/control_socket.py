"""The operator's control socket: a Unix stream socket speaking JSON lines, one request -> one reply.

Request: ``{"cmd": "status" | "start" | "abort" | "land" | "mission.upload" | "mission.show", ...}``.
Reply: ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. Requests larger than the size limit,
malformed JSON, wrong types and unknown commands get an error reply (and oversized ones a closed
connection); nothing a client sends can raise out of the server. Peers are checked with SO_PEERCRED:
root, the daemon's own user, or members of the configured group.
"""

from __future__ import annotations

import asyncio
import contextlib
import grp
import json
import os
import socket
import stat
import struct
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.errors import CompanionError
from companion.log import get_logger

#: Where the daemon listens unless daemon.control_socket says otherwise.
DEFAULT_SOCKET = "/run/companion/control.sock"

Handler = Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]

COMMANDS = ("status", "start", "abort", "land", "mission.upload", "mission.show")


@dataclass
class SocketStats:
    """Counters of the control socket for ``status``."""

    connections: int = 0
    requests: int = 0
    errors: int = 0
    refused_peers: int = 0
    oversized: int = 0
    #: Connections refused because ``max_connections`` were open, or closed after ``idle_timeout_s``.
    busy: int = 0
    idle_closed: int = 0
    #: Handler failures that are bugs (answered with an error and logged, never raised).
    internal_errors: int = 0


def peer_credentials(sock: socket.socket) -> tuple[int, int, int]:
    """Return (pid, uid, gid) of the process at the other end of a Unix socket."""
    data = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", data)
    return pid, uid, gid


def _group_members(group: str | None) -> tuple[int | None, set[str]]:
    if not group:
        return None, set()
    try:
        g = grp.getgrnam(group)
    except KeyError:
        return None, set()
    return g.gr_gid, set(g.gr_mem)


class ControlServer:
    """Serves JSON-line requests on a Unix socket and hands valid ones to ``handler``."""

    def __init__(
        self,
        path: Path,
        handler: Handler,
        *,
        mode: int = 0o660,
        group: str | None = None,
        max_request_bytes: int = 1 << 20,
        max_connections: int = 16,
        idle_timeout_s: float = 30.0,
    ) -> None:
        self.path = path
        self.handler = handler
        self.mode = mode
        self.group = group
        self.max_request_bytes = max_request_bytes
        #: Open connections at most (each is a file descriptor the flight log may need), and how long a
        #: connection may wait for its next request line.
        self.max_connections = max_connections
        self.idle_timeout_s = idle_timeout_s
        self.stats = SocketStats()
        self._server: asyncio.AbstractServer | None = None
        self._open = 0
        self._log = get_logger("control")

    def _peer_allowed(self, uid: int, gid: int) -> bool:
        if uid in (0, os.getuid()):
            return True
        group_gid, members = _group_members(self.group)
        if group_gid is None:
            return False
        if gid == group_gid:
            return True
        try:
            import pwd

            return pwd.getpwuid(uid).pw_name in members
        except KeyError:
            return False

    async def start(self) -> None:
        """Create the socket (replacing a stale one) with the configured mode and group."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            st = self.path.lstat()
            if not stat.S_ISSOCK(st.st_mode):
                raise CompanionError(f"{self.path}: exists and is not a socket; refusing to replace it")
            self.path.unlink()
        self._server = await asyncio.start_unix_server(
            self._serve, path=str(self.path), limit=self.max_request_bytes + 1
        )
        self.path.chmod(self.mode)
        if self.group:
            gid, _ = _group_members(self.group)
            if gid is not None:
                with contextlib.suppress(PermissionError):
                    os.chown(self.path, -1, gid)

    async def close(self) -> None:
        """Stop accepting and remove the socket file."""
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.stats.connections += 1
        self._open += 1
        try:
            if self._open > self.max_connections:
                self.stats.busy += 1
                await self._reply(writer, {"ok": False, "error": "busy: too many open connections"})
                return
            sock = writer.get_extra_info("socket")
            if sock is not None:
                _, uid, gid = peer_credentials(sock)
                if not self._peer_allowed(uid, gid):
                    self.stats.refused_peers += 1
                    await self._reply(writer, {"ok": False, "error": f"permission denied for uid {uid}"})
                    return
            while True:
                try:
                    line = await asyncio.wait_for(reader.readuntil(b"\n"), self.idle_timeout_s)
                except TimeoutError:
                    self.stats.idle_closed += 1
                    return
                except asyncio.IncompleteReadError as exc:
                    if not exc.partial.strip():
                        return
                    line = exc.partial
                except asyncio.LimitOverrunError:
                    self.stats.oversized += 1
                    await self._reply(
                        writer, {"ok": False, "error": f"request larger than {self.max_request_bytes} bytes"}
                    )
                    return
                if len(line) > self.max_request_bytes:
                    self.stats.oversized += 1
                    await self._reply(
                        writer, {"ok": False, "error": f"request larger than {self.max_request_bytes} bytes"}
                    )
                    return
                await self._reply(writer, await self._handle_line(line))
        except (ConnectionError, OSError):
            self.stats.errors += 1
        finally:
            self._open -= 1
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def _handle_line(self, line: bytes) -> dict[str, Any]:
        self.stats.requests += 1
        try:
            request = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            self.stats.errors += 1
            return {"ok": False, "error": f"malformed request: {exc}"}
        if not isinstance(request, dict):
            self.stats.errors += 1
            return {"ok": False, "error": "malformed request: expected a JSON object"}
        cmd = request.get("cmd")
        if not isinstance(cmd, str):
            self.stats.errors += 1
            return {"ok": False, "error": "malformed request: 'cmd' must be a string"}
        if cmd not in COMMANDS:
            self.stats.errors += 1
            return {"ok": False, "error": f"unknown command {cmd!r} (known: {', '.join(COMMANDS)})"}
        try:
            return await self.handler(request)
        except CompanionError as exc:
            return {"ok": False, "error": str(exc)}
        except (TypeError, ValueError, KeyError) as exc:
            self.stats.errors += 1
            return {"ok": False, "error": f"bad request for {cmd}: {exc}"}
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a bug in a handler: answer, log, keep flying
            self.stats.internal_errors += 1
            self._log.exception("control request failed", cmd=cmd)
            return {"ok": False, "error": f"internal error handling {cmd}: {type(exc).__name__}"}

    async def _reply(self, writer: asyncio.StreamWriter, reply: dict[str, Any]) -> None:
        writer.write(json.dumps(reply, default=str).encode("utf-8") + b"\n")
        await writer.drain()


def request(path: Path, payload: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one request to the daemon's socket and return its reply (blocking; for the CLI)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        try:
            sock.connect(str(path))
        except FileNotFoundError:
            raise CompanionError(f"the daemon is not running (no control socket at {path})") from None
        except ConnectionRefusedError:
            raise CompanionError(f"the daemon is not running (nothing listens on {path})") from None
        except PermissionError:
            raise CompanionError(f"permission denied on {path} (are you in the service's group?)") from None
        sock.sendall(json.dumps(payload).encode("utf-8") + b"\n")
        buf = b""
        try:
            while not buf.endswith(b"\n"):
                chunk = sock.recv(65536)
                if not chunk:
                    break
                buf += chunk
        except TimeoutError:
            raise CompanionError(f"the daemon did not answer within {timeout_s:.0f} s") from None
    if not buf:
        raise CompanionError("the daemon closed the connection without answering")
    try:
        reply: dict[str, Any] = json.loads(buf.decode("utf-8"))
    except json.JSONDecodeError:
        raise CompanionError("the daemon sent a malformed reply") from None
    return reply
