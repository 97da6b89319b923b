"""`firefleet swarm`: run N virtual drones (the real agent runtime) against a station.

Flag errors, a bad station key, an endpoint that cannot be opened and a station that never
answers are each one line on stderr (exit 2; 1 for the station that never answered)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from shared.cliutil import LOG_LEVELS, OneLineParser, fail, nonnegative_int, positive_float, positive_int
from shared.errors import ConfigError, ContractError, TransportError
from shared.ids import check_id
from shared.signing import StationTrust
from shared.transport import TransportConfig, ZenohTransport
from sim.scenario import ScenarioConfig, build_scenario
from sim.lockstep import scenario_config
from sim.swarm import ASSIGNMENT_MODES, TRAINING_MODES, SwarmConfig, SwarmHost
from sim.world_link import WorldLink, WorldLost

DEFAULT_STATION_PUB = "runs/bank/keys/station.pub"


def add_scenario_args(p: argparse.ArgumentParser, agents_default: int = 300) -> None:
    p.add_argument("--agents", type=nonnegative_int, default=agents_default, help=f"virtual drones, fleet mix 50:35:15 (default {agents_default})")
    p.add_argument("--iterations", type=positive_int, default=3, help="two-phase iterations (episodes) to run (default 3)")
    p.add_argument("--episode-s", type=positive_float, default=300.0, help="simulated seconds per iteration (default 300)")
    p.add_argument("--seed", type=int, default=1, help="scenario and swarm seed (default 1)")
    p.add_argument("--hotspots", type=nonnegative_int, default=10, help="hotspots in the initial fire (default 10)")
    p.add_argument("--fire-units", type=positive_float, default=1.0, help="initial burning area in fire units, 1 unit = 1 km^2 (default 1.0)")
    p.add_argument("--grid-cells", type=positive_int, default=200, help="fire grid side in cells of 30 m (default 200)")
    p.add_argument("--reward", default="onboard", choices=["onboard", "threat"],
                   help="the drones' training reward: onboard (the paper's, from each drone's own sensing) or threat "
                        "(the fire threat each drone's own water removed, from the simulator; grid fire only) (default onboard)")
    p.add_argument("--fire-model", default="grid", choices=["grid", "rothermel"],
                   help="grid: the fast stochastic grid fire; rothermel: Rothermel spread, weather, energy-balance water (default grid)")


def add_pacing_args(p: argparse.ArgumentParser) -> None:
    """A swarm host's `SwarmConfig.training` and `.assignments` (not the world's: it waits for neither)."""
    p.add_argument("--training", default="wait", choices=list(TRAINING_MODES),
                   help="wait: simulated time stops while the station trains on an episode (the next one flies the new "
                        "versions from its start); overlap: the next episode flies on and agents swap to the new versions "
                        "when they are announced, as a real fleet would (default wait)")
    p.add_argument("--assignments", default="at_report", choices=list(ASSIGNMENT_MODES),
                   help="at_report: a round's plan is flown from the decision at the report instant (the host waits for "
                        "it before deciding); next_decision: from the decision after it, as the edge agent flies it "
                        "(the station plans while the host flies one decision period) (default at_report)")


def scenario_from_args(args: argparse.Namespace):
    """The scenario of the flags; ConfigError (one line) if the generator refuses them."""
    try:
        return build_scenario(ScenarioConfig(seed=args.seed, hotspots=args.hotspots, fire_units=args.fire_units,
                                             grid_cells=args.grid_cells, fire_model=args.fire_model))
    except (ValueError, ContractError) as e:
        raise ConfigError(f"--fire-units/--hotspots/--grid-cells: {e}") from None


def swarm_config_from_args(args: argparse.Namespace, prefix: str = "sw1") -> SwarmConfig:
    if args.reward == "threat" and args.fire_model != "grid":
        raise ConfigError("--reward threat needs --fire-model grid (it reads the grid fire's spread kernel)")
    return SwarmConfig(agents=args.agents, iterations=args.iterations, episode_s=args.episode_s,
                       seed=args.seed, id_prefix=prefix, reward=args.reward, training=args.training,
                       assignments=args.assignments)


def transport_config_from_args(args: argparse.Namespace) -> TransportConfig:
    default = [] if args.zenoh_config else ["tcp/127.0.0.1:7447"]
    return TransportConfig(connect=args.connect or default,
                           config_file=str(args.zenoh_config) if args.zenoh_config else None)


def _join_world(t: ZenohTransport, scfg: SwarmConfig, timeout_s: float):
    """Join the simulation world on `t`; (the link, the world's scenario), the swarm config set to
    the world's run (iterations, episode length, fire step)."""
    link = WorldLink(t, scfg.id_prefix, scfg.agents, join_timeout_s=timeout_s,
                     world_timeout_s=max(900.0, scfg.training_timeout_s + 300.0))
    ann = link.join()
    scfg.iterations, scfg.episode_s, scfg.fire_dt_s = ann.iterations, ann.episode_s, ann.fire_dt_s
    if scfg.reward == "threat" and ann.scenario.fire_model != "grid":
        raise ValueError("--reward threat needs the grid fire; the world runs the rothermel one")
    return link, build_scenario(scenario_config(ann.scenario))


def main(argv: list[str] | None = None, prog: str = "firefleet swarm") -> int:
    p = OneLineParser(prog=prog, description=(
        "Run a swarm of virtual drones against a running ground station. Each drone is the real "
        "edge-agent runtime flying a simulated vehicle over a simulated fire, on simulated time."))
    add_scenario_args(p)
    add_pacing_args(p)
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint of the station or router (default tcp/127.0.0.1:7447 without --zenoh-config)")
    p.add_argument("--zenoh-config", type=Path,
                   help="Zenoh JSON5 config file: a router client with TLS and user/password, e.g. "
                        "deploy/zenoh/swarm-client.json5 (docs/security.md); its mode and endpoints stand "
                        "unless --connect is given")
    p.add_argument("--prefix", default="sw1", help="agent id prefix of this swarm host (default sw1)")
    p.add_argument("--station-public-key", default=DEFAULT_STATION_PUB, metavar="HEX|PATH",
                   help="the station's Ed25519 public key, 64 hex characters or a station.pub file; the agents "
                        f"accept only what it signed (default {DEFAULT_STATION_PUB}, where `firefleet ground` "
                        "with the default bank keeps it)")
    p.add_argument("--world", action="store_true",
                   help="fly over the simulation world's fire (`firefleet sim world` on the same router): the scenario, "
                        "--iterations and --episode-s come from the world and the scenario flags are ignored; this host's "
                        "fire is a lockstep replica of the world's (docs/multi-host.md)")
    p.add_argument("--world-timeout-s", type=positive_float, default=120.0,
                   help="with --world: give up if no world starts with this host within this many seconds (default 120)")
    p.add_argument("--station-timeout-s", type=positive_float, default=30.0,
                   help="give up if no ground station answers within this many seconds (default 30)")
    p.add_argument("--log-level", default="WARNING", type=str.upper, choices=LOG_LEVELS, help="logging level (default WARNING)")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # One line per episode, what the host keeps resident after it (shared.heap), at any level:
    # the memory trend of a long run, without the agents' INFO lines (thousands per episode).
    logging.getLogger("shared.heap").setLevel(min(logging.INFO, logging.getLevelName(args.log_level)))
    try:
        check_id(args.prefix, "--prefix")
        try:
            StationTrust.parse(args.station_public_key)
        except ConfigError as e:
            if args.station_public_key == DEFAULT_STATION_PUB:
                raise ConfigError(f"--station-public-key: {DEFAULT_STATION_PUB} not found; give the station's station.pub "
                                  "(written by `firefleet ground keygen`, or under BANK/keys/ at the station's first start)") from None
            raise ConfigError(f"--station-public-key: {e}") from None
        scenario = None if args.world else scenario_from_args(args)
    except ConfigError as e:
        return fail(prog, e)
    except ContractError as e:
        return fail(prog, e)
    scfg = swarm_config_from_args(args, args.prefix)
    scfg.release_heap = True  # this process is the host alone
    scfg.station_public_key = args.station_public_key
    scfg.station_timeout_s = args.station_timeout_s
    tcfg = transport_config_from_args(args)
    try:
        t = ZenohTransport(tcfg).open()
    except TransportError as e:
        return fail(prog, e)
    with t:
        world = None
        try:
            if args.world:
                world, scenario = _join_world(t, scfg, args.world_timeout_s)
            res = SwarmHost(scenario, scfg, t,
                            progress=lambda label, f: print(f"\r{label}: {100 * f:5.1f} %", end="", file=sys.stderr),
                            world=world).run()
        except (TimeoutError, WorldLost) as e:
            return fail(prog, f"{e} (connect {', '.join(tcfg.connect)})", code=1)
        except (ValueError, ContractError) as e:
            return fail(prog, f"the world's scenario: {e}", code=1)
    print(file=sys.stderr)
    # the timeline (ground truth every round) as its own dict: the result's only non-JSON field
    print(json.dumps({**res.__dict__, "timeline": res.timeline.as_dict()}, indent=2))
    return 0
