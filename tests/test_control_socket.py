"""The control socket: JSON lines, size limits, bad requests answered, never raised."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from daemon_harness import replies as raw
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.daemon.control_socket import ControlServer, request
from companion.errors import CompanionError

ROOT = Path(__file__).resolve().parents[1]


async def echo(req: dict[str, Any]) -> dict[str, Any]:
    if req["cmd"] == "start" and req.get("fail"):
        raise CompanionError("start refused: no mission loaded")
    if req["cmd"] == "mission.upload" and not isinstance(req.get("text"), str):
        raise TypeError("'text' must be a string")
    return {"ok": True, "cmd": req["cmd"]}


def serve_and(path: Path, fn: Any, **kw: Any) -> Any:
    async def main() -> Any:
        server = ControlServer(path, echo, max_request_bytes=kw.get("limit", 4096))
        await server.start()
        try:
            return await asyncio.to_thread(fn, server)
        finally:
            await server.close()

    return asyncio.run(main())


def test_that_requests_are_answered_and_the_socket_has_mode_0660(tmp_path: Path) -> None:
    path = tmp_path / "c.sock"

    def check(server: ControlServer) -> None:
        assert stat.S_IMODE(path.stat().st_mode) == 0o660
        assert request(path, {"cmd": "status"}) == {"ok": True, "cmd": "status"}
        assert request(path, {"cmd": "start", "fail": True}) == {
            "ok": False,
            "error": "start refused: no mission loaded",
        }

    serve_and(path, check)
    assert not path.exists(), "the socket file is removed on close"


@pytest.mark.parametrize(
    ("data", "error"),
    [
        (b"not json\n", "malformed request"),
        (b"[1, 2]\n", "expected a JSON object"),
        (b'{"cmd": 3}\n', "'cmd' must be a string"),
        (b'{"cmd": "fly"}\n', "unknown command 'fly'"),
        (b'{"cmd": "mission.upload", "text": 5}\n', "bad request for mission.upload"),
        (b"\xff\xfe\n", "malformed request"),
    ],
)
def test_that_bad_requests_get_an_error_reply(tmp_path: Path, data: bytes, error: str) -> None:
    path = tmp_path / "c.sock"
    replies = serve_and(path, lambda _s: raw(path, data))
    assert replies[0]["ok"] is False and error in replies[0]["error"]


def test_that_an_oversized_request_is_refused_and_the_server_keeps_serving(tmp_path: Path) -> None:
    path = tmp_path / "c.sock"

    def check(server: ControlServer) -> None:
        replies = raw(path, b'{"cmd": "status", "pad": "' + b"x" * 10000 + b'"}\n')
        assert replies[0]["ok"] is False and "larger than 4096 bytes" in replies[0]["error"]
        assert request(path, {"cmd": "status"})["ok"] is True
        assert server.stats.oversized == 1

    serve_and(path, check)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=600))
def test_that_random_bytes_never_break_the_server(tmp_path: Path, data: bytes) -> None:
    path = tmp_path / f"r{os.getpid()}.sock"

    def check(server: ControlServer) -> None:
        # Whatever the reply to garbage, the server must still answer the next client.
        with contextlib.suppress(json.JSONDecodeError, OSError):
            raw(path, data)
        assert request(path, {"cmd": "status"})["ok"] is True

    serve_and(path, check)


def test_that_a_stale_socket_is_replaced_but_a_regular_file_is_not(tmp_path: Path) -> None:
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()
    assert serve_and(stale, lambda _s: request(stale, {"cmd": "status"}))["ok"]
    regular = tmp_path / "file.sock"
    regular.write_text("important")
    with pytest.raises(CompanionError, match="not a socket"):
        serve_and(regular, lambda _s: None)
    assert regular.read_text() == "important"


def test_that_peers_other_than_root_owner_or_group_are_refused(tmp_path: Path) -> None:
    server = ControlServer(tmp_path / "x.sock", echo, group=None)
    assert server._peer_allowed(0, 0) and server._peer_allowed(os.getuid(), os.getgid())
    assert not server._peer_allowed(54321, 54321)


def test_that_the_cli_says_the_daemon_is_not_running(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "companion.cli", "status", "--socket", str(tmp_path / "none.sock")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert proc.returncode == 1 and "daemon is not running" in proc.stderr and "Traceback" not in proc.stderr


def test_that_the_human_status_says_what_is_wrong_with_the_estimate() -> None:
    from companion.commands.ops import format_status

    text = format_status(
        {
            "state": "wait_estimator",
            "reason": "estimator not ready",
            "estimator": {"ok": False, "problem": "no fix for 3.0 s", "fix_age_s": 3.0},
        }
    )
    assert "estimator    NOT READY (no fix for 3.0 s), last fix 3.0 s ago" in text
    assert "estimator    ok," in format_status({"estimator": {"ok": True, "problem": "", "fix_age_s": 0.04}})


@pytest.mark.parametrize(
    ("after", "code", "said"),
    [
        ({"state": "engaged", "reason": "OFFBOARD engaged"}, 0, "OFFBOARD engaged: taking off"),
        (
            {"state": "fell_back", "reason": "estimator not ready (position sigma 0.183 m > 0.15)"},
            1,
            "start failed: estimator not ready (position sigma 0.183 m > 0.15)",
        ),
    ],
)
def test_that_companion_start_waits_for_offboard_and_says_why_a_start_fell_back(
    tmp_path: Path, after: dict[str, Any], code: int, said: str
) -> None:
    # A daemon whose start engages (or falls back) on the third status poll after it was accepted.
    path = tmp_path / "c.sock"
    polls = {"n": 0}

    async def daemon(req: dict[str, Any]) -> dict[str, Any]:
        if req["cmd"] == "start":
            return {"ok": True, "message": "starting", "start_id": 4}
        polls["n"] += 1
        start = {"id": 4, "state": "engaging", "reason": ""} if polls["n"] < 3 else {"id": 4, **after}
        return {"ok": True, "state": "engaging", "last_start": start}

    async def main() -> subprocess.CompletedProcess[str]:
        server = ControlServer(path, daemon)
        await server.start()
        try:
            return await asyncio.to_thread(
                subprocess.run,
                [sys.executable, "-m", "companion.cli", "start", "--socket", str(path), "--wait", "30"],
                capture_output=True,
                text=True,
                cwd=ROOT,
                timeout=120,
            )
        finally:
            await server.close()

    proc = asyncio.run(main())
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert said in proc.stdout + proc.stderr
    assert polls["n"] >= 3
