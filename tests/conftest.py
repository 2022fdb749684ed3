"""Shared fixtures, hypothesis profiles and the two-worker split of real-time and lockstep tests."""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci", max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
settings.register_profile("dev", max_examples=100, deadline=None, derandomize=True)
settings.load_profile("ci" if os.environ.get("CI") else "dev")

# `make test` runs the suite on two xdist workers (`-n 2 --dist loadgroup`). The tests that run in real time
# (a daemon, a vehicle process, a ticker or a socket against the wall clock) all go to one worker, one at a
# time, as they would in a serial run; the deterministic rest (lockstep flights, Monte Carlo runs, pure
# functions) go to the other worker, which lowers its own priority so that it only takes the CPU the
# real-time flights leave. A real-time test therefore never shares the machine with another real-time test,
# and what it sees of the second worker is a niced neighbour, gentler than the busy second core the suite
# is proven against. Modules not listed here count as real time: a new test is safe by default.
LOCKSTEP_MODULES = frozenset(
    {
        "test_config",
        "test_dynamics",
        "test_estimation",
        "test_estimation_loop",
        "test_executive",
        "test_fades",
        "test_flight",
        "test_frames",
        "test_identification",
        "test_link_codec",
        "test_lockstep",
        "test_missions",
        "test_purity",
        "test_route",
        "test_sim_camera",
        "test_tilt_bias",
        "test_transfer",
        "test_vehicle_sim",
        "test_vision_geometry",
        "test_vision_pipeline",
        "test_vision_pose",
        "test_vision_refine",
    }
)
LOCKSTEP_NICENESS = 10
_niced = False


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Put each test in the xdist group of its module's kind: ``lockstep`` or ``realtime``."""
    for item in items:
        group = "lockstep" if item.path.stem in LOCKSTEP_MODULES else "realtime"
        item.add_marker(pytest.mark.xdist_group(group))


def pytest_runtest_setup(item: pytest.Item) -> None:
    """On the lockstep worker of a two-worker run, lower this process's priority once."""
    global _niced
    if _niced or int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) < 2:
        return
    if item.path.stem in LOCKSTEP_MODULES:
        # With exactly two groups, loadgroup gives each its own worker: this one never runs a real-time test.
        os.nice(LOCKSTEP_NICENESS)
        _niced = True
