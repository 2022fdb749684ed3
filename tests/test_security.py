"""Security: who may talk to the control socket (file mode and peer credentials, checked with real
processes running as other users), the signing key file, the paths of the config, and no shell, eval or
pickle anywhere in the package."""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import stat
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.config import load_config
from companion.daemon.control_socket import ControlServer
from companion.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
STRANGER = 4242
NOGROUP = 65534
#: A Python any user may run (the venv's lives under root's home).
SYSTEM_PYTHON = shutil.which("python3", path="/usr/bin:/bin")

#: Connects to the socket given as argv[1], sends a status request, prints the reply or the OS error.
CLIENT = """
import json, socket, sys
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
s.settimeout(5)
try:
    s.connect(sys.argv[1])
except OSError as exc:
    print(json.dumps({"connect_error": exc.__class__.__name__}))
    sys.exit(0)
try:
    s.sendall(b'{"cmd": "status"}\\n')
except OSError:  # a refused peer may be answered and closed before it has written anything
    pass
print(s.recv(65536).decode().strip())
"""


async def _echo(request: dict[str, Any]) -> dict[str, Any]:
    return {"ok": True, "cmd": request["cmd"]}


@pytest.fixture
def shared_dir() -> Iterator[Path]:
    """A directory other users can reach (pytest's tmp_path is 0700)."""
    path = Path(tempfile.mkdtemp(prefix="companion-sec-"))
    path.chmod(0o755)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _as_user(
    socket_path: Path, uid: int, gid: int, mode: int, group: str | None
) -> tuple[dict[str, Any], Any]:
    """Serve ``socket_path`` (mode, group) and return what a client running as uid:gid got, and the stats."""
    if os.geteuid() != 0 or SYSTEM_PYTHON is None:
        pytest.skip("needs root and a system python3 to run a client as another user")

    def client() -> dict[str, Any]:
        out = subprocess.run(
            [SYSTEM_PYTHON, "-I", "-c", CLIENT, str(socket_path)],
            user=uid,
            group=gid,
            extra_groups=[],
            capture_output=True,
            text=True,
            timeout=30,
            cwd="/",
        )
        assert out.returncode == 0, out.stderr
        reply: dict[str, Any] = json.loads(out.stdout)
        return reply

    async def main() -> tuple[dict[str, Any], Any]:
        server = ControlServer(socket_path, _echo, mode=mode, group=group)
        await server.start()
        try:
            return await asyncio.to_thread(client), server.stats
        finally:
            await server.close()

    return asyncio.run(main())


def test_that_a_stranger_cannot_even_connect_to_the_0660_socket(shared_dir: Path) -> None:
    reply, stats = _as_user(shared_dir / "c.sock", STRANGER, STRANGER, 0o660, None)
    assert reply == {"connect_error": "PermissionError"} and stats.connections == 0


def test_that_peer_credentials_refuse_a_stranger_even_on_a_world_writable_socket(shared_dir: Path) -> None:
    reply, stats = _as_user(shared_dir / "c.sock", STRANGER, STRANGER, 0o666, None)
    assert reply == {"ok": False, "error": f"permission denied for uid {STRANGER}"}
    assert stats.refused_peers == 1 and stats.requests == 0


def test_that_a_member_of_the_configured_group_is_served(shared_dir: Path) -> None:
    path = shared_dir / "c.sock"
    reply, stats = _as_user(path, STRANGER + 1, NOGROUP, 0o660, "nogroup")
    assert reply == {"ok": True, "cmd": "status"} and stats.refused_peers == 0


def test_that_the_socket_gets_its_group_and_mode(shared_dir: Path) -> None:
    path = shared_dir / "c.sock"

    async def main() -> os.stat_result:
        server = ControlServer(path, _echo, mode=0o660, group="nogroup")
        await server.start()
        try:
            return path.stat()
        finally:
            await server.close()

    st = asyncio.run(main())
    assert stat.S_IMODE(st.st_mode) == 0o660 and (os.geteuid() != 0 or st.st_gid == NOGROUP)


def test_that_the_peer_decision_allows_root_the_service_user_and_the_group_only(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import grp
    import pwd

    server = ControlServer(Path("/nonexistent.sock"), _echo, group="operators")
    group = grp.struct_group(("operators", "x", 5000, ["alice"]))
    monkeypatch.setattr(
        grp, "getgrnam", lambda name: group if name == "operators" else (_ for _ in ()).throw(KeyError)
    )

    def getpwuid(uid: int) -> Any:
        names = {6001: "alice", 6002: "mallory"}
        if uid not in names:
            raise KeyError(uid)
        return pwd.struct_passwd((names[uid], "x", uid, uid, "", "/", "/bin/sh"))

    monkeypatch.setattr(pwd, "getpwuid", getpwuid)
    assert server._peer_allowed(0, 0), "root"
    assert server._peer_allowed(os.getuid(), 12345), "the service user"
    assert server._peer_allowed(7000, 5000), "primary group = the configured group"
    assert server._peer_allowed(6001, 6001), "a listed (supplementary) member"
    assert not server._peer_allowed(6002, 6002), "a user not in the group"
    assert not server._peer_allowed(9999, 9999), "an unknown uid"
    nobody_group = ControlServer(Path("/x.sock"), _echo, group=None)
    assert not nobody_group._peer_allowed(7000, 5000), "no group configured: nobody else"


# --- the signing key and the config's paths, at daemon start -----------------------------------------------


def _run_daemon(tmp: Path, *overrides: str) -> subprocess.CompletedProcess[str]:
    args = [
        f"daemon.control_socket={tmp / 'run' / 'c.sock'}",
        f"daemon.state_dir={tmp / 'state'}",
        f"daemon.log_dir={tmp / 'logs'}",
        "link.connection=udpin:127.0.0.1:0",
        *overrides,
    ]
    return subprocess.run(
        [sys.executable, "-m", "companion.cli", "run", *(a for o in args for a in ("--set", o))],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )


def test_that_the_daemon_refuses_to_start_with_a_world_readable_signing_key(tmp_path: Path) -> None:
    key = tmp_path / "key"
    key.write_text("ab" * 32)
    key.chmod(0o644)
    out = _run_daemon(tmp_path, f"link.signing.key_file={key}")
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert f"signing key file {key}: mode 0644 lets every user read it; run chmod 600 {key}" in out.stderr
    assert not (tmp_path / "run" / "c.sock").exists(), "refused before opening anything"


@pytest.mark.parametrize(
    ("setup", "override", "message"),
    [
        (
            "file",
            "daemon.state_dir={tmp}/taken",
            "daemon.state_dir: {tmp}/taken exists and is not a directory",
        ),
        (
            "file",
            "daemon.log_dir={tmp}/taken/logs",
            "daemon.log_dir: {tmp}/taken/logs: a parent of it is a file",
        ),
        ("dir", "daemon.control_socket={tmp}/taken", "daemon.control_socket: {tmp}/taken is a directory"),
        ("dir", "link.signing.key_file={tmp}/taken", "signing key file {tmp}/taken: not a regular file"),
        ("", "link.signing.key_file={tmp}/missing", "signing key file {tmp}/missing: no such file"),
    ],
)
def test_that_unusable_paths_stop_the_daemon_at_start_with_the_key_named(
    tmp_path: Path, setup: str, override: str, message: str
) -> None:
    taken = tmp_path / "taken"
    if setup == "file":
        taken.write_text("not a directory")
    elif setup == "dir":
        taken.mkdir()
    out = _run_daemon(tmp_path, override.format(tmp=tmp_path))
    assert out.returncode in (1, 2) and "Traceback" not in out.stderr, out.stderr
    assert message.format(tmp=tmp_path) in out.stderr, out.stderr


@pytest.mark.parametrize("key", ["daemon.state_dir", "daemon.log_dir", "daemon.control_socket"])
def test_that_a_nul_byte_in_a_daemon_path_is_a_config_error(key: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(key)):
        load_config(overrides=[f"{key}=/var/lib/a\x00b"])


def test_that_no_module_uses_a_shell_eval_or_pickle() -> None:
    forbidden = [
        (r"shell\s*=\s*True", "a shell"),
        (r"\bos\.system\(|\bos\.popen\(|\bos\.exec\w*\(", "a shell"),
        (r"(?<![\w.])eval\(|(?<![\w.])exec\(", "eval/exec"),
        (r"\bpickle\b|\bcPickle\b|\bmarshal\b|\bshelve\b|\bdill\b", "pickle"),
        (
            r"yaml\.load\(|yaml\.unsafe_load|yaml\.full_load|Loader\s*=\s*yaml\.(Unsafe|Full)?Loader",
            "unsafe YAML",
        ),
        (r"\b__import__\(|(?<![\w.])compile\(", "dynamic code"),
    ]
    hits = []
    for path in sorted((ROOT / "companion").rglob("*.py")):
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            code = line.split("#", 1)[0]
            for pattern, what in forbidden:
                if re.search(pattern, code):
                    hits.append(f"{path.relative_to(ROOT)}:{n}: {what}: {line.strip()}")
    # importlib only with constant names (the optional picamera2; cli.py's COMMAND_MODULES tuple);
    # subprocess only with argv lists.
    allowed_imports = {("cli.py", "name")}
    for path in sorted((ROOT / "companion").rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        for m in re.finditer(r"import_module\(([^)]*)\)", text):
            constant = re.fullmatch(r'"[\w.]+"', m.group(1).strip())
            if not constant and (path.name, m.group(1).strip()) not in allowed_imports:
                hits.append(f"{path.relative_to(ROOT)}: import_module of a non-constant: {m.group(0)}")
        for m in re.finditer(r"subprocess\.(run|Popen|call|check_output)\(\s*([^\s,]+)", text):
            if not m.group(2).startswith(("[", "self.args", "args")):
                hits.append(f"{path.relative_to(ROOT)}: subprocess with {m.group(2)}")
    assert not hits, "\n".join(hits)


def test_that_connections_are_bounded_and_idle_ones_are_closed(tmp_path: Path) -> None:
    import socket as socket_module

    path = tmp_path / "c.sock"

    def clients() -> tuple[bytes, bytes, bytes]:
        idle = []
        for _ in range(2):
            s = socket_module.socket(socket_module.AF_UNIX, socket_module.SOCK_STREAM)
            s.settimeout(5.0)
            s.connect(str(path))
            idle.append(s)
        extra = socket_module.socket(socket_module.AF_UNIX, socket_module.SOCK_STREAM)
        extra.settimeout(5.0)
        extra.connect(str(path))
        busy = extra.recv(4096)  # answered and closed at once: too many open
        closed = [s.recv(4096) for s in idle]  # b"": the server gave up on them after the idle timeout
        for s in [*idle, extra]:
            s.close()
        return busy, closed[0], closed[1]

    async def main() -> tuple[tuple[bytes, bytes, bytes], Any]:
        server = ControlServer(path, _echo, max_connections=2, idle_timeout_s=0.3)
        await server.start()
        try:
            return await asyncio.to_thread(clients), server.stats
        finally:
            await server.close()

    (busy, first, second), stats = asyncio.run(main())
    assert json.loads(busy) == {"ok": False, "error": "busy: too many open connections"}
    assert first == second == b"" and stats.busy == 1 and stats.idle_closed == 2
