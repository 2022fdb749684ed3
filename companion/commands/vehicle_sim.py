"""``companion vehicle-sim``: run the embedded PX4-like simulated vehicle on loopback UDP until Ctrl-C.

Point the daemon (``link.connection: udpin:0.0.0.0:14540``), MAVSDK (``udpin://0.0.0.0:14540``) or
QGroundControl at it exactly as at PX4 SITL: it listens on 14580, sends to 14540 until a peer talks, then
answers that peer; SIH's ground truth goes to 127.0.0.1:19410.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
from pathlib import Path
from typing import Any

from companion.config import apply_override, decode, load_config, read_yaml
from companion.errors import ConfigError
from companion.log import configure_logging
from companion.sim.scenarios import available_scenarios, load_scenario
from companion.sim.vehicle import UdpPortInUseError, VehicleSimConfig, VehicleSimServer


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Add the ``vehicle-sim`` subcommand."""
    p = sub.add_parser(
        "vehicle-sim",
        parents=[common],
        help="run the PX4-like simulated vehicle (MAVLink on UDP) until Ctrl-C",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--scenario",
        default="hover",
        help=f"scenario giving vehicle, wind and sensor noise (known: {', '.join(available_scenarios())})",
    )
    p.add_argument("--sim-config", type=Path, metavar="FILE", help="YAML file of vehicle-sim options")
    p.add_argument(
        "--sim-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one vehicle-sim option, e.g. --sim-set com_obl_rc_act=4 (repeatable)",
    )
    p.add_argument("--port", type=int, help="UDP port the vehicle listens on (default 14580)")
    p.add_argument("--companion-port", type=int, help="UDP port it first sends to (default 14540)")
    p.add_argument("--seed", type=int, help="seed of the sensor noise")
    p.set_defaults(run=run)


def sim_config(args: argparse.Namespace) -> VehicleSimConfig:
    """Return the vehicle-sim options from --sim-config, --sim-set and the shortcuts."""
    data: Any = {} if args.sim_config is None else read_yaml(args.sim_config)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{args.sim_config}: expected a mapping of vehicle-sim options")
    for assignment in args.sim_set:
        apply_override(data, assignment)
    for key, value in (("port", args.port), ("companion_port", args.companion_port), ("seed", args.seed)):
        if value is not None:
            data[key] = value
    return decode(data, VehicleSimConfig, source=str(args.sim_config or "vehicle-sim"))


def run(args: argparse.Namespace) -> int:
    """Run the vehicle until SIGINT/SIGTERM (exit 0); a UDP port already taken ends it at once (exit 1)."""
    base = load_config(args.config, args.overrides)
    configure_logging(base.logging)
    scenario = load_scenario(args.scenario)
    config = sim_config(args)
    server = VehicleSimServer(scenario, config)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError):
                loop.add_signal_handler(sig, stop.set)
        task = asyncio.create_task(server.run(), name="vehicle-sim")
        ready = asyncio.create_task(server.ready.wait(), name="vehicle-sim ready")
        stopped = asyncio.create_task(stop.wait(), name="vehicle-sim stop")
        try:
            await asyncio.wait({task, ready, stopped}, return_when=asyncio.FIRST_COMPLETED)
            if ready.done() and not task.done():
                print(
                    f"vehicle-sim: scenario {scenario.name}, MAVLink on udp {config.bind_host}:{server.port} "
                    f"(sending to {config.companion_host}:{config.companion_port} until a peer talks)"
                    + (
                        f", truth to {config.truth_remote_host}:{config.truth_remote_port}"
                        if config.truth_enabled
                        else ""
                    ),
                    file=sys.stderr,
                )
                await asyncio.wait({task, stopped}, return_when=asyncio.FIRST_COMPLETED)
            # A signal, whether the sockets are bound yet or not, ends the run.
            server.request_stop()
            await task
        finally:
            for t in (ready, stopped):
                t.cancel()

    try:
        asyncio.run(main())
    except UdpPortInUseError as exc:
        print(f"companion vehicle-sim: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"companion vehicle-sim: cannot open UDP port: {exc.strerror or exc}", file=sys.stderr)
        return 1
    return 0
