"""`firefleet agent`: run one edge agent. Needs only the `edge` extra (no torch).

Configuration comes from `--config agent.toml` (see deploy/rpi/agent.example.toml) on top
of the embedded defaults; the flags below override single keys of it.
`firefleet agent check --config FILE` checks the config and the hardware it names instead
(`edge_agent.preflight`).

Exit status: 0 stopped as asked; 1 a vehicle/link/camera/sensor failure (systemd restarts);
2 a bad config or flag; 78 a config that must not fly a real vehicle (the example, no id,
no home, the example's fence). 2 and 78 are not restarted by the unit.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from edge_agent.agent import EdgeAgent
from edge_agent.config import AgentConfig, flight_refusals, load_agent_config
from edge_agent.env_sensors import SensorError
from edge_agent.policy.store import PolicyStore
from edge_agent.startup import StartupWait
from shared.clock import WallClock
from shared.cliutil import EXIT_NOT_CONFIGURED, LOG_LEVELS, OneLineParser, fail, positive_float, stop_on_signals
from shared.sd_notify import SystemdNotifier
from shared.errors import ConfigError, FirefleetError, TransportError, TransportUnreachable, VehicleError
from shared.groups import Group
from shared.transport import TransportConfig, ZenohTransport

log = logging.getLogger(__name__)


def build_parser(prog: str = "firefleet agent") -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=(
        "Run one Firefleet edge agent: it reports every 15 s, takes assignments from the ground "
        "station, flies them with the ONNX policy for its (group, activity) and uploads its "
        "trajectories. Failsafes (station link loss, geofence, battery reserve, empty tank) run "
        "on the agent. --vehicle simulated flies a kinematic point mass; --vehicle mavsdk an "
        "ArduPilot Copter through MAVSDK (vehicle.url in the config, or --vehicle-url)."))
    p.add_argument("--config", type=Path, default=None, help="agent TOML config (default: the embedded defaults)")
    p.add_argument("--id", default=None, help="agent id, one key chunk: [a-z0-9_-]{1,32} (agent.id)")
    p.add_argument("--group", default=None, choices=[g.key for g in Group], help="capability group (agent.group; default medium)")
    p.add_argument("--vehicle", default=None, choices=["simulated", "mavsdk"], help="vehicle backend (vehicle.backend; default simulated)")
    p.add_argument("--vehicle-url", default=None, metavar="URL",
                   help="MAVSDK connection URL, e.g. serial:///dev/serial0:921600 or udpin://0.0.0.0:14550 (vehicle.url)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint of the station, e.g. tcp/127.0.0.1:7447 (repeatable; zenoh.connect)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to listen on (zenoh.listen)")
    p.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 config file: routers, TLS, ACL (zenoh.config_file)")
    p.add_argument("--home", nargs=2, type=float, default=None, metavar=("EAST_M", "NORTH_M"),
                   help="home / refill point in metres about the incident origin (home.east_m, home.north_m)")
    p.add_argument("--episode-s", type=positive_float, default=None, help="seconds between trajectory uploads (agent.episode_s; default 300)")
    p.add_argument("--duration-s", type=positive_float, default=None, help="stop after this many seconds (default: run until Ctrl-C)")
    p.add_argument("--policy-cache", type=Path, default=None, help="directory to keep verified policies across restarts (agent.policy_cache_dir)")
    p.add_argument("--camera", default=None, metavar="SOURCE",
                   help="camera for the onboard fire detector: picamera2 (the Pi camera), a V4L2 device index or "
                        "/dev/video0, GStreamer pipeline, image directory, video or .mcap file (camera.source; "
                        "default none)")
    p.add_argument("--detector-dir", type=Path, default=None,
                   help="local detector release directory; default: the detector the station serves (camera.detector_dir)")
    p.add_argument("--station-public-key", default=None, metavar="HEX|PATH",
                   help="the ground station's Ed25519 public key, 64 hex characters or a station.pub file "
                        "(security.station_public_key); without it nothing from the network is accepted")
    p.add_argument("--log-level", default="INFO", type=str.upper, choices=LOG_LEVELS, help="logging level (default INFO)")
    return p


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The config keys the flags set (None: not given, the config or default stands)."""
    return {
        "agent": {"id": args.id, "group": args.group, "episode_s": args.episode_s, "duration_s": args.duration_s,
                  "policy_cache_dir": str(args.policy_cache) if args.policy_cache else None},
        "vehicle": {"backend": args.vehicle, "url": args.vehicle_url},
        "zenoh": {"connect": args.connect or None, "listen": args.listen or None,
                  "config_file": str(args.zenoh_config) if args.zenoh_config else None},
        "home": {"east_m": args.home[0], "north_m": args.home[1]} if args.home else {},
        "camera": {"source": args.camera, "detector_dir": str(args.detector_dir) if args.detector_dir else None},
        "security": {"station_public_key": args.station_public_key},
    }


def transport_config(cfg: AgentConfig) -> TransportConfig:
    z = cfg.zenoh
    return TransportConfig(mode=z.mode, listen=list(z.listen), connect=list(z.connect), lease_ms=z.lease_ms,
                           config_file=z.config_file or None)


def main(argv: list[str] | None = None, prog: str = "firefleet agent") -> int:
    if argv and argv[0] == "check":
        from edge_agent.preflight import main as check_main

        return check_main(argv[1:], prog=f"{prog} check")
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_agent_config(args.config, overrides_from_args(args))
        if cfg.radio.enabled:
            cfg.radio.signing_secret()  # an unreadable key file is a config error, said now
        if cfg.zenoh.config_file and not Path(cfg.zenoh.config_file).is_file():
            raise ConfigError(f"`zenoh.config_file` (--zenoh-config) {cfg.zenoh.config_file}: no such file")
        store = PolicyStore(Path(cfg.agent.policy_cache_dir) if cfg.agent.policy_cache_dir else None,
                            trust=cfg.security.trust())
    except ConfigError as e:
        return fail(prog, e)
    except OSError as e:
        return fail(prog, f"`agent.policy_cache_dir` {cfg.agent.policy_cache_dir}: {e.strerror or e}")
    refusals = flight_refusals(cfg)
    if refusals:
        where = args.config or "the embedded defaults"
        return fail(prog, f"refusing to fly: {where} is not configured for this drone: {'; '.join(refusals)} "
                          "(see deploy/README.md)", EXIT_NOT_CONFIGURED)
    stop = stop_on_signals()
    notifier = SystemdNotifier()
    # READY before the waits below: systemd's start timeout must not kill an agent that is
    # rightly waiting for its router or flight controller; the watchdog covers the waits.
    notifier.ready(f"agent {cfg.agent.id} starting")
    wait = StartupWait(cfg.agent.startup_wait_s, stop, notifier)
    tc = transport_config(cfg)
    try:
        transport = wait.retry("the Zenoh router", lambda: ZenohTransport(tc).open(), (TransportUnreachable,))
    except TransportUnreachable as e:
        log.error("%s", e)
        return 1  # restartable: the router may come up later
    except TransportError as e:
        return fail(prog, e)  # a malformed endpoint or one in use: retrying will not help
    if transport is None:
        return 0  # stopped while waiting
    log.info("agent %s (%s, %s vehicle)", cfg.agent.id, cfg.agent.group, cfg.vehicle.backend)
    try:
        with transport:
            agent = EdgeAgent(cfg, transport, WallClock(), store, notifier=notifier)
            agent.run(stop)
    except VehicleError as e:
        # Exit non-zero so systemd (Restart=on-failure) tries again.
        log.error("vehicle: %s", e)
        return 1
    except SensorError as e:
        # A configured BME280 that is not there (no /dev/i2c-N, no permission, nothing or
        # another chip at the address): one line, non-zero; the operator fixes [sensors].
        log.error("sensors: %s", e)
        return 1
    except FirefleetError as e:
        # A camera that does not open or a local detector that does not verify (CameraError,
        # DetectorRejected): stop, non-zero, rather than fly believing it can see fire.
        log.error("camera/detector: %s", e)
        return 1
    finally:
        notifier.stopping()
        notifier.close()
    return 0
