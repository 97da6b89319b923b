"""`firefleet sim world`: the simulation world that owns the one fire and simulated time of a run
several swarm hosts share through a Zenoh router (`sim.world_server`, docs/multi-host.md).

Flag errors and an endpoint that cannot be opened are one line on stderr (exit 2); hosts that do
not join in time, one line (exit 1). Prints the world's result (hosts, digest rounds, divergences,
hosts given up on, fire per iteration) as JSON on stdout; exit 3 if any replica diverged.
"""

from __future__ import annotations

import argparse
import json
import math
import logging
import sys
from pathlib import Path

from shared.cliutil import LOG_LEVELS, OneLineParser, fail, positive_float, positive_int, stop_on_signals
from shared.errors import ConfigError, ContractError, TransportError
from shared.geo import SITL_HOME, GeoOrigin
from shared.transport import TransportConfig, ZenohTransport
from sim.cli import add_scenario_args, scenario_from_args
from sim.world_server import WorldError, WorldServer, WorldServerConfig

EXIT_DIVERGED = 3


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=(
        "Run the simulation world: the one fire (built from --seed and the scenario flags) and simulated "
        "time that every swarm host joined with `firefleet swarm --world` replicates in lockstep; every "
        "fire step it merges the hosts' water and sends it to all of them."))
    add_scenario_args(p)
    for action in p._actions:  # the swarm's flags the world has no use for: the hosts fly the drones
        if action.dest in ("agents", "reward"):
            action.help = argparse.SUPPRESS
    p.add_argument("--hosts", type=positive_int, default=2, help="swarm hosts to wait for before the first step (default 2)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh router endpoint (default tcp/127.0.0.1:7447 without --zenoh-config)")
    p.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 client config (e.g. deploy/zenoh/world-client.json5)")
    p.add_argument("--join-timeout-s", type=positive_float, default=120.0,
                   help="give up if the hosts have not all joined within this many seconds (default 120)")
    p.add_argument("--host-timeout-s", type=positive_float, default=900.0,
                   help="go on without a host silent this long (it may be waiting for training; default 900)")
    p.add_argument("--realtime", action="store_true",
                   help="pace the fire to wall time (one simulated second per second): needed when a real drone flies")
    p.add_argument("--origin", type=_geo_origin, default=SITL_HOME, metavar="LAT,LON,AMSL",
                   help="the geodetic point of the fire's ENU (0, 0): a real drone's bridge and `[home]` use it "
                        f"(default {SITL_HOME.lat_deg},{SITL_HOME.lon_deg},{SITL_HOME.amsl_m}, SITL's CMAC)")
    p.add_argument("--log-level", default="WARNING", type=str.upper, choices=LOG_LEVELS, help="logging level (default WARNING)")
    return p


def _geo_origin(text: str) -> GeoOrigin:
    try:
        lat, lon, amsl = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,AMSL (degrees, degrees, metres), got {text!r}") from None
    if not (abs(lat) < 89.0 and abs(lon) <= 180.0 and math.isfinite(amsl)):
        raise argparse.ArgumentTypeError(f"latitude within +-89, longitude within +-180, AMSL finite: got {text!r}")
    return GeoOrigin(lat, lon, amsl)


def main(argv: list[str] | None = None, prog: str = "firefleet sim world") -> int:
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        scenario = scenario_from_args(args)
        cfg = WorldServerConfig(hosts=args.hosts, iterations=args.iterations, episode_s=args.episode_s,
                                join_timeout_s=args.join_timeout_s, host_timeout_s=args.host_timeout_s,
                                realtime=args.realtime, origin=args.origin)
    except (ConfigError, ContractError, ValueError) as e:
        return fail(prog, e)
    default = [] if args.zenoh_config else ["tcp/127.0.0.1:7447"]
    tcfg = TransportConfig(mode=None if args.zenoh_config else "client", connect=args.connect or default,
                           config_file=str(args.zenoh_config) if args.zenoh_config else None)
    stop = stop_on_signals()
    try:
        t = ZenohTransport(tcfg).open()
    except TransportError as e:
        return fail(prog, e)
    with t:
        server = WorldServer(scenario, cfg, t,
                             progress=lambda label, f: print(f"\r{label}: {100 * f:5.1f} %", end="", file=sys.stderr))
        print(f"world {server.world_id}: waiting for {cfg.hosts} swarm host(s) on {', '.join(tcfg.connect)}",
              file=sys.stderr, flush=True)
        try:
            res = server.run(stop)
        except WorldError as e:
            return fail(prog, e, code=1)
    print(file=sys.stderr)
    out = dict(res.__dict__)
    out["digests"] = {str(k): v for k, v in res.digests.items()}
    print(json.dumps(out, indent=2))
    return EXIT_DIVERGED if res.divergences else 0
