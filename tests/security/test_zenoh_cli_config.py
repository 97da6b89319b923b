"""`--zenoh-config` on ground, agent and swarm: the file's mode and endpoints stand."""

from __future__ import annotations

import argparse
from pathlib import Path

from shared.transport import TransportConfig
from sim import cli as sim_cli

ROOT = Path(__file__).resolve().parents[2]
CLIENT = ROOT / "deploy" / "zenoh" / "swarm-client.json5"


def _swarm_args(*argv: str) -> argparse.Namespace:
    captured: dict[str, argparse.Namespace] = {}

    def grab(self: argparse.ArgumentParser, args: list[str] | None = None, namespace: object = None) -> argparse.Namespace:
        captured["ns"] = argparse.ArgumentParser.parse_known_args(self, args)[0]
        raise SystemExit(0)

    orig = argparse.ArgumentParser.parse_args
    argparse.ArgumentParser.parse_args = grab  # type: ignore[method-assign]
    try:
        sim_cli.main(list(argv))
    except SystemExit:
        pass
    finally:
        argparse.ArgumentParser.parse_args = orig  # type: ignore[method-assign]
    return captured["ns"]


def test_swarm_takes_zenoh_config() -> None:
    t = sim_cli.transport_config_from_args(_swarm_args("--zenoh-config", str(CLIENT)))
    assert t.config_file == str(CLIENT) and t.connect == [] and t.mode is None
    z = t.to_zenoh()
    assert z.get_json("mode") == '"client"' and "router.local" in z.get_json("connect/endpoints")
    plain = sim_cli.transport_config_from_args(_swarm_args())
    assert plain.connect == ["tcp/127.0.0.1:7447"] and plain.to_zenoh().get_json("mode") == '"peer"'


def test_ground_and_agent_keep_the_files_mode() -> None:
    from edge_agent.cli import transport_config
    from edge_agent.config import decode_agent_config

    cfg = decode_agent_config({"zenoh": {"config_file": str(CLIENT)}})
    assert transport_config(cfg).to_zenoh().get_json("mode") == '"client"'
    forced = TransportConfig(mode="peer", config_file=str(CLIENT)).to_zenoh()
    assert forced.get_json("mode") == '"peer"'
    assert TransportConfig(overrides={"connect/timeout_ms": 1234}).to_zenoh().get_json("connect/timeout_ms") == "1234"
