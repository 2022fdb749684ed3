"""House rule 1: the core imports only numpy, scipy and the standard library's math-like modules."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "companion"
CORE = [
    "frames.py",
    "state.py",
    "dynamics.py",
    "planning",
    "estimation",
    "control",
    "executive.py",
    "identification.py",
    "flight.py",
    "messages.py",
]
ALLOWED_TOP = {
    "__future__",
    "numpy",
    "scipy",
    "math",
    "cmath",
    "dataclasses",
    "typing",
    "enum",
    "collections",
    "functools",
    "itertools",
    "operator",
    "abc",
    "bisect",
    "heapq",
    "numbers",
    "companion",
}
CORE_MODULES = {
    "companion.frames",
    "companion.state",
    "companion.dynamics",
    "companion.planning",
    "companion.estimation",
    "companion.control",
    "companion.executive",
    "companion.identification",
    "companion.flight",
    "companion.messages",
    "companion.errors",  # exceptions only: imports nothing
}
FORBIDDEN_AT_RUNTIME = [
    "asyncio",
    "cv2",
    "pymavlink",
    "mavsdk",
    "msgspec",
    "yaml",
    "structlog",
    "socket",
    "logging",
    "time",
    "threading",
    "subprocess",
]

#: Run in a fresh interpreter: ``python -c PROBE JUDGED MODULE...``. Imports each MODULE with every import
#: statement watched, then prints every import executed by code of the package JUDGED (whether or not the
#: module imported was already loaded: numpy and scipy load time, logging, socket, threading and
#: subprocess themselves, and the interpreter loads time at start-up) and every module loaded in the end.
PROBE = """
import builtins, importlib, importlib.util, json, sys

judged, modules = sys.argv[1], sys.argv[2:]
direct = []
original_import, original_import_module = builtins.__import__, importlib.import_module


def _judged(importer):
    return importer == judged or importer.startswith(judged + ".")


def watched_import(name, globals=None, locals=None, fromlist=(), level=0):
    # An import statement passes its module's globals; a plain __import__("x") call passes none.
    scope = globals if globals is not None else sys._getframe(1).f_globals
    importer = scope.get("__name__") or ""
    if _judged(importer):
        package = scope.get("__package__") or ""
        target = importlib.util.resolve_name("." * level + name, package) if level else name
        direct.append([importer, target])
    return original_import(name, globals, locals, fromlist, level)


def watched_import_module(name, package=None):
    importer = sys._getframe(1).f_globals.get("__name__") or ""
    if _judged(importer):
        target = importlib.util.resolve_name(name, package) if name.startswith(".") else name
        direct.append([importer, target])
    return original_import_module(name, package)


builtins.__import__ = watched_import
importlib.import_module = watched_import_module
for module in modules:
    original_import_module(module)
print(json.dumps({"direct": direct, "loaded": sorted(sys.modules)}))
"""


def core_files() -> list[Path]:
    files: list[Path] = []
    for entry in CORE:
        p = PKG / entry
        if p.is_dir():
            files += sorted(p.rglob("*.py"))
        elif p.exists():
            files.append(p)
    return files


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[str]:
    """Return the absolute module names imported anywhere in ``path`` (function bodies included)."""
    names: list[str] = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module == "companion":
            names += [f"companion.{a.name}" for a in node.names]  # ``from companion import frames``
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
    return names


def _top(module: str) -> str:
    return module.partition(".")[0]


def probe(judged: str, modules: list[str], path: list[Path] | None = None) -> dict[str, Any]:
    """Return what :data:`PROBE` saw importing ``modules`` in a fresh interpreter (an ImportError fails)."""
    env_path = ":".join(str(p) for p in [*(path or []), ROOT])
    out = subprocess.run(
        [sys.executable, "-c", PROBE, judged, *modules],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=env_path),
        timeout=120,
    )
    assert out.returncode == 0, f"importing {modules} failed:\n{out.stderr[-3000:]}"
    result: dict[str, Any] = json.loads(out.stdout)
    return result


def impurities(
    judged: str, modules: list[str], baseline: set[str], path: list[Path] | None = None
) -> list[str]:
    """Return what importing ``modules`` pulls in that the core must not: forbidden modules imported by the
    judged package's own code, and forbidden modules loaded that numpy and scipy do not load themselves."""
    seen = probe(judged, modules, path)
    bad = [
        f"{importer} imports {target}"
        for importer, target in seen["direct"]
        if _top(target) in FORBIDDEN_AT_RUNTIME
    ]
    pulled = {_top(m) for m in seen["loaded"] if _top(m) in FORBIDDEN_AT_RUNTIME and m not in baseline}
    bad += [f"loaded {top} (numpy and scipy do not)" for top in sorted(pulled)]
    if judged == "companion":
        bad += [
            f"loaded {m}, which is not core"
            for m in seen["loaded"]
            if _top(m) == "companion"
            and m != "companion"
            and not any(m == c or m.startswith(c + ".") for c in CORE_MODULES)
        ]
    return bad


@pytest.fixture(scope="module")
def numeric_baseline() -> set[str]:
    """Return the modules a fresh interpreter holds after importing exactly the numpy/scipy modules the
    core's sources import (whatever of the forbidden list they load themselves is not the core's doing)."""
    numeric = sorted({n for f in core_files() for n in _imports(f) if _top(n) in ("numpy", "scipy")})
    assert "numpy" in numeric
    return set(probe("nothing", numeric)["loaded"])


def test_that_core_sources_import_nothing_but_numpy_scipy_and_math() -> None:
    bad = []
    for f in core_files():
        for name in _imports(f):
            top = _top(name)
            inner_ok = top != "companion" or any(name == m or name.startswith(m + ".") for m in CORE_MODULES)
            if top not in ALLOWED_TOP or not inner_ok:
                bad.append(f"{f.relative_to(ROOT)}: import {name}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("entry", CORE)
def test_that_importing_a_core_module_pulls_in_no_io_in_a_fresh_interpreter(
    entry: str, numeric_baseline: set[str]
) -> None:
    files = sorted((PKG / entry).rglob("*.py")) if (PKG / entry).is_dir() else [PKG / entry]
    modules = [_module_name(f) for f in files]  # the package first, then each of its modules
    assert modules, entry
    bad = impurities("companion", modules, numeric_baseline)
    assert not bad, "\n".join(bad)


def test_that_the_import_probe_catches_time_socket_and_logging_even_though_numpy_loads_them(
    tmp_path: Path, numeric_baseline: set[str]
) -> None:
    # A stand-in core package: direct imports of modules numpy/scipy (or the interpreter) already hold, one
    # in a function called at import time, one by importlib and one by __import__ (invisible to the source
    # check), and asyncio pulled in through a helper outside the package.
    pkg = tmp_path / "fakecore"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("import numpy\nimport scipy.special\nimport time\nfrom . import inner\n")
    (pkg / "inner.py").write_text(
        "import importlib\nimport fakehelper\nfrom logging import getLogger\n\n"
        "def _late():\n    import socket\n    return importlib.import_module('subprocess')\n\n"
        "_late()\n_threads = __import__('threading')\n"
    )
    (tmp_path / "fakehelper.py").write_text("import asyncio\n")
    bad = impurities("fakecore", ["fakecore"], numeric_baseline, path=[tmp_path])
    assert bad == [
        "fakecore imports time",
        "fakecore.inner imports logging",
        "fakecore.inner imports socket",
        "fakecore.inner imports subprocess",
        "fakecore.inner imports threading",
        "loaded asyncio (numpy and scipy do not)",
    ]
