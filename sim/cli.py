"""`firefleet swarm`: run N virtual drones (the real agent runtime) against a station."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from shared.transport import TransportConfig, ZenohTransport
from sim.scenario import ScenarioConfig, build_scenario
from sim.swarm import SwarmConfig, SwarmHost


def add_scenario_args(p: argparse.ArgumentParser, agents_default: int = 300) -> None:
    p.add_argument("--agents", type=int, default=agents_default, help=f"virtual drones, fleet mix 50:35:15 (default {agents_default})")
    p.add_argument("--iterations", type=int, default=3, help="two-phase iterations (episodes) to run (default 3)")
    p.add_argument("--episode-s", type=float, default=300.0, help="simulated seconds per iteration (default 300)")
    p.add_argument("--seed", type=int, default=1, help="scenario and swarm seed (default 1)")
    p.add_argument("--hotspots", type=int, default=10, help="hotspots in the initial fire (default 10)")
    p.add_argument("--fire-units", type=float, default=1.0, help="initial burning area in fire units, 1 unit = 1 km^2 (default 1.0)")
    p.add_argument("--grid-cells", type=int, default=200, help="fire grid side in cells of 30 m (default 200)")
    p.add_argument("--fire-model", default="grid", choices=["grid", "rothermel"],
                   help="grid: the fast stochastic grid fire; rothermel: Rothermel spread, weather, energy-balance water (default grid)")


def scenario_from_args(args: argparse.Namespace):
    return build_scenario(ScenarioConfig(seed=args.seed, hotspots=args.hotspots, fire_units=args.fire_units,
                                         grid_cells=args.grid_cells, fire_model=args.fire_model))


def swarm_config_from_args(args: argparse.Namespace, prefix: str = "sw1") -> SwarmConfig:
    if args.agents < 0 or args.iterations < 1 or args.episode_s <= 0:
        raise SystemExit("--agents must be >= 0, --iterations >= 1, --episode-s > 0")
    return SwarmConfig(agents=args.agents, iterations=args.iterations, episode_s=args.episode_s,
                       seed=args.seed, id_prefix=prefix)


def transport_config_from_args(args: argparse.Namespace) -> TransportConfig:
    default = [] if args.zenoh_config else ["tcp/127.0.0.1:7447"]
    return TransportConfig(connect=args.connect or default,
                           config_file=str(args.zenoh_config) if args.zenoh_config else None)


def main(argv: list[str] | None = None, prog: str = "firefleet swarm") -> int:
    p = argparse.ArgumentParser(prog=prog, description=(
        "Run a swarm of virtual drones against a running ground station. Each drone is the real "
        "edge-agent runtime flying a simulated vehicle over a simulated fire, on simulated time."))
    add_scenario_args(p)
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint of the station or router (default tcp/127.0.0.1:7447 without --zenoh-config)")
    p.add_argument("--zenoh-config", type=Path,
                   help="Zenoh JSON5 config file: a router client with TLS and user/password, e.g. "
                        "deploy/zenoh/swarm-client.json5 (docs/security.md); its mode and endpoints stand "
                        "unless --connect is given")
    p.add_argument("--prefix", default="sw1", help="agent id prefix of this swarm host (default sw1)")
    p.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    scenario = scenario_from_args(args)
    tcfg = transport_config_from_args(args)
    with ZenohTransport(tcfg) as t:
        res = SwarmHost(scenario, swarm_config_from_args(args, args.prefix), t,
                        progress=lambda label, f: print(f"\r{label}: {100 * f:5.1f} %", end="", file=sys.stderr)).run()
    print(file=sys.stderr)
    print(json.dumps(res.__dict__, indent=2))
    return 0
