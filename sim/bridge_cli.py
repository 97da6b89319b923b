"""`firefleet sim bridge`: a real drone (ArduPilot SITL or hardware) joins a simulation world.

The drone flies its own edge agent as always; this process listens to the vehicle's MAVLink
stream as a second client (`sim.mavlink_probe.MavlinkProbe`) and joins the world as the drone's
vehicle bridge (`sim.vehicle_bridge.VehicleBridge`): its water lands on the world's fire and the
agent's `[sensors] fire = "world"` reads the world's fire under it. With SITL:

    sim_vehicle.py -v ArduCopter --out udp:127.0.0.1:14550 --out udp:127.0.0.1:14551
    firefleet sim bridge --mavlink udpin:127.0.0.1:14551 --world d1 --group medium

(`firefleet sim vehicle --world d1` does the same for the project's emulator in one process.)
It stops when the world ends; exit 1 if the world or the vehicle is lost, 3 if its replica
diverged from the world's.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
from collections.abc import Sequence

from shared.cliutil import LOG_LEVELS, OneLineParser, fail, positive_float, stop_on_signals
from shared.errors import ContractError, TransportError
from shared.groups import Group
from shared.transport import TransportConfig, ZenohTransport

log = logging.getLogger(__name__)

EXIT_DIVERGED = 3


def add_world_arguments(p: argparse.ArgumentParser) -> None:
    """The world-joining flags every bridge takes (also `firefleet sim vehicle --world`)."""
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh router endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--join-timeout-s", type=positive_float, default=120.0,
                   help="give up if no world starts with this drone within this many seconds (default 120)")


def run_bridge(probe, agent_id: str, args: argparse.Namespace, prog: str, stop: threading.Event) -> int:
    """Join the world as `agent_id`'s bridge reading `probe` until the world ends or `stop`; print
    the result as one JSON line."""
    from sim.vehicle_bridge import VehicleBridge
    from sim.world_link import WorldLost

    try:
        transport = ZenohTransport(TransportConfig(mode="client", connect=args.connect or ["tcp/127.0.0.1:7447"])).open()
    except (TransportError, ContractError, ValueError) as e:
        return fail(prog, e)
    result: list[object] = []

    def bridge() -> None:
        try:
            result.append(VehicleBridge(transport, agent_id, probe, join_timeout_s=args.join_timeout_s).run(stop))
        except (WorldLost, TimeoutError, ContractError) as e:
            result.append(e)

    try:
        th = threading.Thread(target=bridge, name="vehicle-bridge", daemon=True)
        th.start()
        while th.is_alive():
            th.join(0.5)
            if stop.is_set():
                th.join(10.0)
                break
    finally:
        transport.close()
    if result and isinstance(result[0], Exception):
        return fail(prog, result[0], code=1)
    if not result:
        return 0
    r = result[0]
    print(json.dumps({"agent": agent_id, "steps": r.steps, "water_l": r.water_l, "patches": r.patches,
                      "divergences": r.divergences}))
    return EXIT_DIVERGED if r.divergences else 0


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=(
        "Bridge a real drone (ArduPilot SITL or hardware) into a simulation world: read its position and pump "
        "from its MAVLink stream as a second client, send its water to the world's fire."))
    p.add_argument("--mavlink", required=True, metavar="udpin:HOST:PORT",
                   help="where the vehicle's second MAVLink output sends (SITL/MAVProxy `--out udp:HOST:PORT`, "
                        "a mavlink-router UDP endpoint), e.g. udpin:127.0.0.1:14551")
    p.add_argument("--world", required=True, metavar="AGENT_ID", help="the drone's agent id (its host id in the world)")
    p.add_argument("--group", required=True, choices=[g.key for g in Group],
                   help="the drone's capability group: its tank and spray rate")
    p.add_argument("--pump-servo", type=int, default=9, help="the pump's servo output (default 9, as MavsdkVehicle)")
    p.add_argument("--first-fix-timeout-s", type=positive_float, default=60.0,
                   help="give up if the vehicle sends no position within this many seconds (default 60)")
    add_world_arguments(p)
    p.add_argument("--log-level", default="INFO", type=str.upper, choices=LOG_LEVELS, help="logging level (default INFO)")
    return p


def main(argv: Sequence[str] | None = None, prog: str = "firefleet sim bridge") -> int:
    from sim.mavlink_probe import MavlinkProbe

    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        probe = MavlinkProbe(args.mavlink, Group.parse(args.group), pump_servo=args.pump_servo,
                             first_fix_timeout_s=args.first_fix_timeout_s)
        probe.start()
    except (ValueError, OSError) as e:
        return fail(prog, f"--mavlink {args.mavlink}: {e}")
    stop = stop_on_signals()
    try:
        log.info("listening to %s; bridging %s to the simulation world", args.mavlink, args.world)
        return run_bridge(probe, args.world, args, prog, stop)
    finally:
        probe.stop()


if __name__ == "__main__":
    sys.exit(main())
