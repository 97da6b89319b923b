"""`firefleet <command>`: one entry point; each command imports only what it needs, so
`firefleet agent` runs on a drone that has only the `edge` extra installed."""

from __future__ import annotations

import sys

COMMANDS = {
    "agent": ("edge_agent.cli", "run one edge agent (a drone, or a simulated vehicle)"),
    "ground": ("ground_station.cli", "run a ground station (phase 1 + phase 2)"),
    "swarm": ("sim.cli", "run a swarm of virtual agents against a station"),
    "sim": ("sim.cli_tools", "simulator tools (`firefleet sim vehicle`, `firefleet sim world`)"),
    "router": ("firefleet.router", "a Zenoh router for a station, a simulation world and several swarm hosts"),
    "demo": ("firefleet.demo", "station and swarm together on loopback, nothing else to start"),
    "train": ("firefleet.train", "train the policies with the two-phase loop in one process (TOML settings)"),
    "replay": ("ground_station.recording.replay", "play an MCAP recording back onto Zenoh (docs/recordings.md)"),
    "eval": ("firefleet.eval_cli", "evaluate fleets on the held-out scenarios (CSV + Markdown with 95 % CIs)"),
    "experiment": ("firefleet.experiments.cli", "re-measure a result of the paper: CSV, PNGs, a docs/results.md section"),
    "deploy": ("firefleet.deploy", "deployment tools (e.g. `firefleet deploy wheelhouse`: wheels for an offline Pi install)"),
}


def usage() -> str:
    lines = ["usage: firefleet <command> [options]", "", "commands:"]
    lines += [f"  {name:<10} {desc}" for name, (_, desc) in COMMANDS.items()]
    lines += ["", "`firefleet <command> --help` explains each command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        print(usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"firefleet: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module_name, _ = COMMANDS[name]
    import importlib

    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        print(f"firefleet {name}: missing dependency ({e.name}); install the matching extra, "
              f"e.g. pip install 'firefleet[{ {'agent': 'edge', 'ground': 'ground'}.get(name, 'all') }]'", file=sys.stderr)
        return 2
    return int(module.main(rest, prog=f"firefleet {name}") or 0)


if __name__ == "__main__":
    raise SystemExit(main())
