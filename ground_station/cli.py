"""`firefleet ground`: run a ground station until Ctrl-C.

Every configuration, flag or endpoint error is one line on stderr and exit status 2."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from pathlib import Path

from ground_station.config import load_station_config
from ground_station.station import Station, station_signer
from shared.clock import WallClock
from shared.cliutil import LOG_LEVELS, OneLineParser, fail, positive_float, stop_on_signals
from shared.errors import ConfigError, TransportError
from shared.heap import fix_mmap_threshold
from shared.transport import TransportConfig, ZenohTransport

STATION_MMAP_THRESHOLD = 1 << 20
"""With `train_process`: blocks of 1 MiB or more get their own mapping (shared.heap.fix_mmap_threshold)."""


def build_parser(prog: str = "firefleet ground") -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=(
        "Run a Firefleet ground station: fuse the drones' reports into a fire map, decompose it "
        "into edge and hotspot activities and assign drones (phase 1); merge their trajectories, "
        "update the shared policies with PPO, export ONNX and announce new versions (phase 2). "
        "`%(prog)s train-detector --help`: train the onboard fire detector CNN; "
        "`%(prog)s train-forecaster --help`: train the station's hotspot forecaster; "
        "`%(prog)s keygen --out DIR`: make the station's signing key pair."))
    p.add_argument("--config", type=Path, help="station TOML (see deploy/ground/station.example.toml); unknown keys are errors")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (default tcp/127.0.0.1:7447 without --zenoh-config; repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to connect to (a router)")
    p.add_argument("--zenoh-config", type=Path,
                   help="Zenoh JSON5 config file: a router client with TLS and user/password, e.g. "
                        "deploy/zenoh/station-client.json5 (docs/security.md); its mode and endpoints stand "
                        "unless --listen/--connect are given")
    p.add_argument("--bank", dest="bank_dir", help="policy bank directory (default runs/bank)")
    p.add_argument("--merge", choices=["best", "hybrid", "weighted"], help="trajectory merge strategy (default weighted)")
    p.add_argument("--detector-dir", help="serve the newest verified fire-detector release in this directory "
                                           "(as written by `train-detector --out`) to the drones")
    p.add_argument("--signing-key", metavar="PATH", help="the station's Ed25519 private key (station.key from "
                   "`keygen`); default BANK/keys/station.key, created on first start (signing_key)")
    p.add_argument("--map-size-m", type=positive_float, help="side of the square incident map in metres (default 4800)")
    p.add_argument("--radio", metavar="URL", default=None,
                   help="also run the telemetry-radio bridge on this pymavlink connection, e.g. /dev/ttyUSB0,57600 "
                        "or udpin:127.0.0.1:14600: radio-borne reports are republished on Zenoh (docs/radio-fallback.md)")
    p.add_argument("--radio-signing-key-file", type=Path, default=None, metavar="PATH",
                   help="MAVLink 2 signing secret shared with the agents (a file of 64 hex digits, mode 0600): "
                        "the radio bridge then refuses unsigned or wrongly signed frames and counts them")
    p.add_argument("--radio-signing-link-id", type=int, default=0, metavar="N",
                   help="signing link id of the bridge's own stream, 0..255 (default 0)")
    add_live_args(p)
    p.add_argument("--log-level", default="INFO", type=str.upper, choices=LOG_LEVELS, help="logging level (default INFO)")
    return p


def add_live_args(p: argparse.ArgumentParser) -> None:
    """--live, --live-host, --live-port: the station's live view (`[live]`; the demo takes them too)."""
    p.add_argument("--live", action="store_true", default=None,
                   help="serve a live view for the Foxglove app (Open connection -> Foxglove WebSocket -> "
                        "ws://127.0.0.1:8765): the recording's channels, as they happen ([live]; docs/recordings.md)")
    p.add_argument("--live-host", default=None, metavar="HOST",
                   help="address the live view binds to (default 127.0.0.1; the protocol has no authentication, so "
                        "another address exposes the station's data to that network)")
    p.add_argument("--live-port", type=int, default=None, metavar="PORT", help="port of the live view (default 8765)")


def live_overrides(args: argparse.Namespace) -> dict:
    """The `[live]` keys the flags set (None: the file's or the default)."""
    return {"enabled": args.live, "host": args.live_host, "port": args.live_port}


def main(argv: list[str] | None = None, prog: str = "firefleet ground") -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "train-detector":
        # A tool, not the service: dispatched before the station's own options are parsed.
        try:
            from ground_station.detector.train import cli_main
        except ImportError as e:
            print(f"{prog} train-detector: missing dependency ({e.name}); it needs torch, onnx, onnxruntime "
                  "and opencv-python-headless", file=sys.stderr)
            return 2
        return cli_main(argv[1:], prog=f"{prog} train-detector")
    if argv and argv[0] == "train-forecaster":
        try:
            from ground_station.forecast.cli import cli_main as forecaster_main
        except ImportError as e:
            print(f"{prog} train-forecaster: missing dependency ({e.name}); it needs torch, onnx and onnxruntime",
                  file=sys.stderr)
            return 2
        return forecaster_main(argv[1:], prog=f"{prog} train-forecaster")
    if argv and argv[0] == "bank":
        from ground_station.bank_cli import main as bank_main

        return bank_main(argv[1:], prog=f"{prog} bank")
    if argv and argv[0] == "keygen":
        return keygen_main(argv[1:], prog=f"{prog} keygen")
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_station_config(args.config, {"bank_dir": args.bank_dir, "merge": args.merge, "map_size_m": args.map_size_m,
                                                 "detector_dir": args.detector_dir, "signing_key": args.signing_key,
                                                 "live": live_overrides(args)})
        if args.zenoh_config is not None and not args.zenoh_config.is_file():
            raise ConfigError(f"--zenoh-config {args.zenoh_config}: no such file")
        signer = station_signer(cfg)
    except ConfigError as e:
        return fail(prog, e)
    except OSError as e:  # the bank's key directory cannot be created or written
        return fail(prog, f"cannot create the signing key under {cfg.bank_dir}/keys: {e.strerror or e} (set signing_key or --signing-key)")
    radio_key = None
    if args.radio_signing_key_file is not None:
        from shared.radio_codec import read_signing_key_file

        try:
            radio_key = read_signing_key_file(str(args.radio_signing_key_file))
        except (OSError, ValueError) as e:
            return fail(prog, f"--radio-signing-key-file: {e}")
        if not 0 <= args.radio_signing_link_id <= 255:
            return fail(prog, "--radio-signing-link-id must be 0..255")
    listen = args.listen if args.listen is not None else ([] if args.zenoh_config else ["tcp/127.0.0.1:7447"])
    tcfg = TransportConfig(listen=listen, connect=args.connect,
                           config_file=str(args.zenoh_config) if args.zenoh_config else None)
    if cfg.train_process:
        # The station alone in its process (its trainer in another): big buffers mapped apart,
        # so that each episode's heap release returns them (shared.heap). Before Zenoh's threads.
        fix_mmap_threshold(STATION_MMAP_THRESHOLD)
    stop = stop_on_signals()
    try:
        transport = ZenohTransport(tcfg).open()
    except TransportError as e:
        return fail(prog, e)
    with transport:
        try:
            # Serving at once: agents that boot meanwhile see the station (no failsafe RTL) and
            # hover on lines whose seed policy is not announced yet.
            station = Station(cfg, transport, WallClock(), signer=signer, background_seeding=True)
        except ConfigError as e:  # e.g. a recording path that cannot be written, the live port taken
            return fail(prog, e)
        except OSError as e:
            return fail(prog, f"policy bank {cfg.bank_dir}: {e.strerror or e}")
        if station.recorder is not None and station.recorder.live is not None:
            print(f"live view: {station.recorder.live.url} (Foxglove: Open connection -> Foxglove WebSocket)",
                  file=sys.stderr, flush=True)
        bridge_thread = None
        if args.radio:
            from ground_station.radio_bridge import RadioBridge, RadioBridgeConfig

            try:
                bridge = RadioBridge(transport, RadioBridgeConfig(url=args.radio, signing_key=radio_key,
                                                                  signing_link_id=args.radio_signing_link_id))
            except Exception as e:  # pymavlink raises what the serial/UDP layer raises
                return fail(prog, f"--radio {args.radio}: {e}")
            bridge_thread = threading.Thread(target=bridge.run, args=(stop,), name="radio-bridge", daemon=True)
            bridge_thread.start()
        station.run(stop)
        if bridge_thread is not None:
            bridge_thread.join(timeout=5)
    return 0


def keygen_main(argv: list[str], prog: str = "firefleet ground keygen") -> int:
    """Write a new station key pair: DIR/station.key (PEM, mode 0600) and DIR/station.pub (hex)."""
    from shared.signing import PRIVATE_KEY_FILE, StationSigner

    p = OneLineParser(prog=prog, description=(
        "Make the ground station's Ed25519 signing key pair: OUT/station.key (the private key, mode 0600; "
        "give it to the station as signing_key / --signing-key) and OUT/station.pub (64 hex characters; "
        "give it to every agent as security.station_public_key). An existing key is never overwritten."))
    p.add_argument("--out", type=Path, required=True, help="directory to write station.key and station.pub into")
    args = p.parse_args(argv)
    if (args.out / PRIVATE_KEY_FILE).exists():
        print(f"{prog}: {args.out / PRIVATE_KEY_FILE} exists; refusing to overwrite a key", file=sys.stderr)
        return 2
    try:
        priv, pub = StationSigner.generate().write(args.out)
    except OSError as e:
        print(f"{prog}: cannot write into {args.out}: {e.strerror or e}", file=sys.stderr)
        return 2
    print(f"private key {priv} (keep it on the station), public key {pub}: {pub.read_text().strip()}")
    return 0
