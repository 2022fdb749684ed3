"""Helpers for the link and vehicle-sim tests: free loopback ports, a vehicle on its own thread, configs."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from contextlib import contextmanager

from companion.config import LinkConfig, VehicleConfig, load_config
from companion.sim.scenarios import Scenario
from companion.sim.vehicle import VehicleSimConfig, VehicleSimThread


def sih_quad_scenario() -> Scenario:
    """Return a hover scenario on the PX4 SIH quad (1 kg, hover 0.49, drag 1, T 0.085, d 0.6, 50 ms)."""
    from companion.config import AttitudeConfig

    vehicle = VehicleConfig(
        mass_kg=1.0,
        hover_thrust=0.49,
        drag_n_per_m_s=1.0,
        attitude=AttitudeConfig(time_constant_s=(0.085,) * 3, damping=(0.6,) * 3, delay_s=0.05),
    )
    return Scenario(name="sih-quad-test", vehicle=vehicle)


def free_udp_port() -> int:
    """Return a UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port


@contextmanager
def vehicle_sim(**options: object) -> Iterator[tuple[VehicleSimThread, int]]:
    """Run a vehicle-sim on free ports; yield (vehicle, companion_port) where the companion should listen."""
    companion_port = free_udp_port()
    opts: dict[str, object] = {
        "port": 0,
        "companion_port": companion_port,
        "truth_port": 0,
        "truth_remote_port": free_udp_port(),
    }
    opts.update(options)
    config = VehicleSimConfig(**opts)  # type: ignore[arg-type]
    sim = VehicleSimThread(sih_quad_scenario(), config).start()
    try:
        yield sim, companion_port
    finally:
        sim.stop()


def link_config(companion_port: int, *overrides: str) -> LinkConfig:
    """Return a link config listening on companion_port, with overrides (key=value under ``link.``)."""
    return load_config(
        overrides=[f"link.connection=udpin:127.0.0.1:{companion_port}", *(f"link.{o}" for o in overrides)]
    ).link
