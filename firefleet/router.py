"""`firefleet router`: a Zenoh router (a zenoh-python session in router mode) that a station, a
simulation world and several swarm hosts join as clients (issue 10 item 4, docs/multi-host.md).

Listens on tcp/127.0.0.1:7447 by default (loopback: nothing reaches it from outside unless asked).
`--config deploy/zenoh/router.json5` runs the shipped ACL/TLS/user-password router instead
(docs/security.md; its listen endpoints stand unless `--listen` is given). Stops on SIGINT or
SIGTERM (exit 0); an endpoint that cannot be opened is one line on stderr (exit 2).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from shared.cliutil import LOG_LEVELS, OneLineParser, fail, stop_on_signals
from shared.errors import TransportError
from shared.transport import TransportConfig, ZenohTransport

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def router_config(listen: list[str] | None = None, config_file: str | None = None) -> TransportConfig:
    """A router session: `listen` (default DEFAULT_LISTEN without a config file), the file's rest."""
    default = [] if config_file else [DEFAULT_LISTEN]
    return TransportConfig(mode="router", listen=list(listen or default), config_file=config_file)


def main(argv: list[str] | None = None, prog: str = "firefleet router") -> int:
    p = OneLineParser(prog=prog, description=(
        "Run a Zenoh router that a station, a simulation world (`firefleet sim world`) and swarm hosts "
        "(`firefleet swarm --world`) connect to as clients."))
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN} without --config)")
    p.add_argument("--config", type=Path, default=None,
                   help="Zenoh JSON5 router config, e.g. deploy/zenoh/router.json5 (ACL, TLS, user/password)")
    p.add_argument("--log-level", default="WARNING", type=str.upper, choices=LOG_LEVELS, help="logging level (default WARNING)")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.config is not None and not args.config.is_file():
        return fail(prog, f"--config: {args.config} not found")
    cfg = router_config(args.listen, str(args.config) if args.config else None)
    stop = stop_on_signals()
    try:
        t = ZenohTransport(cfg).open()
    except TransportError as e:
        return fail(prog, e)
    with t:
        print(f"router listening on {', '.join(cfg.listen) or 'the config file endpoints'}", file=sys.stderr, flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
