"""House rule 1: the core imports only numpy, scipy and the standard library's math-like modules."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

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


def core_files() -> list[Path]:
    files: list[Path] = []
    for entry in CORE:
        p = PKG / entry
        if p.is_dir():
            files += sorted(p.rglob("*.py"))
        elif p.exists():
            files.append(p)
    return files


def test_that_core_sources_import_nothing_but_numpy_scipy_and_math() -> None:
    bad = []
    for f in core_files():
        for node in ast.walk(ast.parse(f.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                top = name.split(".")[0]
                inner_ok = top != "companion" or any(
                    name == m or name.startswith(m + ".") for m in CORE_MODULES
                )
                if top not in ALLOWED_TOP or not inner_ok:
                    bad.append(f"{f.relative_to(ROOT)}: import {name}")
    assert not bad, "\n".join(bad)


def test_that_importing_the_core_pulls_in_no_io_in_a_fresh_interpreter() -> None:
    code = f"""
import sys, json
import numpy, scipy, scipy.special, scipy.linalg
before = set(sys.modules)
import companion.frames, companion.state, companion.dynamics, companion.planning, companion.control
try:
    import companion.estimation
except ImportError:
    pass
new = set(sys.modules) - before
print(json.dumps(sorted(m for m in {FORBIDDEN_AT_RUNTIME!r} if m in new)))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert json.loads(out.stdout) == []
