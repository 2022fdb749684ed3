"""A recorded sensor sequence for the estimator's equivalence tests and benchmarks.

Open loop: the paper's vehicle (eq. 1-2) is driven by smooth attitude and thrust commands at 100 Hz,
integrated by RK4 at 200 Hz, and sampled by the simulated sensors (camera fixes at 20 Hz arriving
``latency_s`` late, attitude and body rates at 50 Hz). Everything is deterministic in the seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from companion.dynamics import PlantParams, hover_state, plant_derivative, rk4_step
from companion.messages import AttitudeSample, PositionFix
from companion.sim.scenarios import AttitudeSensorSpec, CameraSensorSpec
from companion.sim.sensors import SensorSuite

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Tick:
    """One control tick of a recorded sequence: what arrived, and the input issued after it."""

    t_s: float
    #: Messages that arrived by t_s, in arrival order.
    arrived: tuple[PositionFix | AttitudeSample, ...]
    #: Input U issued at t_s (u1 in N, angles in rad).
    u: FloatArray
    #: The true state at t_s (12 elements).
    x_true: FloatArray


def record_sequence(
    duration_s: float,
    seed: int = 0,
    *,
    model: PlantParams | None = None,
    camera: CameraSensorSpec | None = None,
    attitude: AttitudeSensorSpec | None = None,
    rate_hz: float = 100.0,
) -> list[Tick]:
    """Return the ticks of an open-loop flight of duration_s under smooth commands (seeded)."""
    plant = model or PlantParams()
    rng = np.random.default_rng(seed)
    sensors = SensorSuite(camera or CameraSensorSpec(), attitude or AttitudeSensorSpec(), rng)
    dt = 1.0 / rate_hz
    substeps = 2
    h = dt / substeps
    x = hover_state((0.0, 0.0, 1.0))
    hover_n = plant.mass_kg * plant.gravity_m_s2
    phases = rng.uniform(0.0, 2.0 * math.pi, 4)
    ticks: list[Tick] = []
    n = math.floor(duration_s / dt + 1e-9) + 1
    for k in range(n):
        t = k * dt
        sensors.sample(t, x)
        arrived = tuple(sensors.arrived(t))
        w = 2.0 * math.pi * np.array([0.3, 0.4, 0.1, 0.5])
        s = np.sin(w * t + phases)
        u = np.array([hover_n * (1.0 + 0.02 * s[0]), 0.03 * s[1], 0.03 * s[2], 0.2 * s[3]])
        ticks.append(Tick(t_s=t, arrived=arrived, u=u, x_true=x.copy()))
        for i in range(substeps):
            if i > 0:
                sensors.sample(t + i * h, x)

            def f(tt: float, xx: FloatArray, u: FloatArray = u) -> FloatArray:
                return plant_derivative(tt, xx, u, plant)

            x = rk4_step(f, t + i * h, x, h)
    return ticks
