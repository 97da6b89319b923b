"""`firefleet sim <tool>`: simulator tools that run on their own."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None, prog: str = "firefleet sim") -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(f"usage: {prog} vehicle|world|bridge [options]\n\n  vehicle   run a MAVLink vehicle emulator (ArduCopter-like) for MAVSDK clients"
              "\n  world     run the simulation world: one fire shared by several swarm hosts through a router"
              "\n  bridge    join a real drone (ArduPilot SITL or hardware) to a simulation world through its MAVLink stream")
        return 0
    if args[0] == "vehicle":
        from sim.mavlink_emulator import main as vehicle_main

        return int(vehicle_main(args[1:]) or 0)
    if args[0] == "world":
        from sim.world_cli import main as world_main

        return int(world_main(args[1:], prog=f"{prog} world") or 0)
    if args[0] == "bridge":
        from sim.bridge_cli import main as bridge_main

        return int(bridge_main(args[1:], prog=f"{prog} bridge") or 0)
    print(f"{prog}: unknown tool {args[0]!r}", file=sys.stderr)
    return 2
