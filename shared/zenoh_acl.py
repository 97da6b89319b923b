"""Zenoh router access control, TLS and user/password configs for a Firefleet deployment.

Plain data (no zenoh import): the JSON that a Zenoh 1.10 router (`zenohd`, or a Python
session in `mode: "router"`) and its clients take. Key expressions come from `shared.keys`,
so the ACL follows the key space. `deploy/zenoh/` holds the rendered example; regenerate it
with `python -m shared.zenoh_acl` (see `--help`) after a key change.

Who may do what (`default_permission: deny`; everything not listed is refused by the router):

| subject | writes | reads |
| --- | --- | --- |
| agent `{id}` | `agent/{id}/report`, `/status`, `/trajectory/**`, its host token `host/{id}/alive` | its own `assignment` and `command`, `policy/**`, `detector/**`, `station/*/status`, station tokens |
| swarm host (simulator) `{prefix}` | the same for every `agent/{prefix}$*/...`, one host token `host/{prefix}/alive`, its batches `host/{prefix}/reports` and `/statuses`, plus its own `sim/host/{prefix}/**` (join, water drops; token `sim/host/{prefix}/alive`) | the same for its agents, its `host/{prefix}/assignments`, plus the world's `sim/world/**` and its token |
| simulation world `{wid}` (schema 1.9) | `sim/world/**` (announcement, merged drops, ground truth), its token `sim/world/alive` | every host's `sim/host/*/join` and `/drops`, their `sim/host/*/alive` tokens; nothing of the agent, host, policy or station trees |
| vehicle bridge `{id}` (schema 1.10, user `{id}-bridge`, docs/multi-host.md) | its drone's `sim/host/{id}/**` (join, water drops, the drone's `sensed` patch; token `sim/host/{id}/alive`) | the world's `sim/world/**` and its token; nothing of the agent, host, policy or station trees (a bridged agent `{id}` also reads its own `sim/host/{id}/sensed`) |
| station `{sid}` | `agent/*/assignment`, `host/*/assignments`, `agent/*/command`, `agent/*/report` (the radio bridge), `policy/**`, `detector/**`, `station/{sid}/**` | `agent/**`, `station/**`, `host/*/reports`, `host/*/statuses`, host tokens `host/**`; never `sim/**` |

Presence is one liveliness token per host process (issue 10): a drone's is `host/{its id}/alive`,
a swarm host's `host/{its prefix}/alive`, exactly, never a wildcard, so no host can declare
another's token (and make the station keep or drop that host's agents).

Identities are Zenoh user names (`transport/auth/usrpwd`); with mTLS a subject can also
require the certificate's common name (`cert_common_names`, AND-ed with the user name).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from typing import Any

from shared import keys
from shared.ids import check_id

ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]
_SUBSCRIBE = ["declare_subscriber"]
_LIVELINESS_WATCH = ["declare_liveliness_subscriber", "liveliness_query"]
_HOST_BATCHES_IN = [keys.ALL_HOST_REPORTS, keys.ALL_HOST_STATUSES]
"""What the station reads of the host tree besides tokens: the swarm hosts' batches."""


@dataclass(frozen=True)
class Principal:
    """One Zenoh identity: a user name (and optionally a certificate CN) with its role."""

    role: str
    """agent | swarm | station | world | bridge (a simulated drone's vehicle bridge, named for the drone)"""
    name: str
    """agent id (agent), id prefix (swarm), station id (station) or the world's id (world; the
    world's messages name `sim.world_server.WORLD_SENDER` as their sender)."""
    user: str = ""
    """Zenoh user name; default `name`."""
    cert_common_name: str = ""
    """If set, the subject also requires this client-certificate CN (mTLS)."""

    def __post_init__(self) -> None:
        if self.role not in ("agent", "swarm", "station", "world", "bridge"):
            raise ValueError(f"unknown role {self.role!r}")
        check_id(self.name, f"{self.role} name")

    @property
    def username(self) -> str:
        return self.user or self.name

    @property
    def ident(self) -> str:
        return f"{self.role}-{self.name}"


def _rule(rid: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rid, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": key_exprs}


def _agent_rules(p: Principal, bridged: frozenset[str] = frozenset()) -> list[dict[str, Any]]:
    k = keys.agent_keys(p.name) if p.role == "agent" else keys.agent_keys(id_prefix=p.name)
    own_out = [k["report"], k["status"], k["trajectory"]]
    own_in = [k["assignment"], k["command"]]
    if p.role == "swarm":  # it speaks for many: its batches (schema 1.8), exactly its own host keys
        own_out += [keys.host_reports(p.name), keys.host_statuses(p.name)]
        own_in += [keys.host_assignments(p.name)]
    shared_in = [keys.POLICY_TREE, keys.DETECTOR_TREE, keys.ALL_STATION_STATUS]
    # A swarm host is the simulator's other side (schema 1.9): it writes only its own sim keys and
    # reads only the world's, so no host can forge the world's merge or another host's water.
    sim_out = [keys.sim_host_tree(p.name)] if p.role == "swarm" else []
    sim_in = [keys.SIM_WORLD_TREE] if p.role == "swarm" else []
    if p.role == "agent" and p.name in bridged:  # schema 1.10: a drone in a simulated world reads its own patch
        sim_in = [keys.sim_sensed(p.name)]
    tokens = [keys.host_alive(p.name)] + ([keys.sim_host_alive(p.name)] if p.role == "swarm" else [])
    watched = [keys.ALL_STATION_ALIVE] + ([keys.SIM_WORLD_ALIVE] if p.role == "swarm" else [])
    i = p.ident
    return [
        _rule(f"{i}-put", ["put"], "ingress", own_out + sim_out),
        _rule(f"{i}-token", ["liveliness_token"], "ingress", tokens),
        _rule(f"{i}-sub", _SUBSCRIBE, "ingress", own_in + shared_in + sim_in),
        _rule(f"{i}-query", ["query"], "ingress", shared_in),
        _rule(f"{i}-watch", _LIVELINESS_WATCH, "ingress", watched),
        _rule(f"{i}-recv", ["put"], "egress", own_in + shared_in + sim_in),
        _rule(f"{i}-replies", ["reply"], "egress", shared_in),
        _rule(f"{i}-tokens", ["liveliness_token"], "egress", watched),
    ]


def _bridge_rules(p: Principal) -> list[dict[str, Any]]:
    """A real drone's vehicle bridge (schema 1.10, `sim.vehicle_bridge`): a world host of one, named
    for its drone: its own `sim/host/{id}/**` (join, drops, the drone's sensed patch) and the world's
    `sim/world/**`; nothing of the agent, host, policy or station trees (it cannot speak for the drone)."""
    i = p.ident
    return [
        _rule(f"{i}-put", ["put"], "ingress", [keys.sim_host_tree(p.name)]),
        _rule(f"{i}-token", ["liveliness_token"], "ingress", [keys.sim_host_alive(p.name)]),
        _rule(f"{i}-sub", _SUBSCRIBE, "ingress", [keys.SIM_WORLD_TREE]),
        _rule(f"{i}-watch", _LIVELINESS_WATCH, "ingress", [keys.SIM_WORLD_ALIVE]),
        _rule(f"{i}-recv", ["put"], "egress", [keys.SIM_WORLD_TREE]),
        _rule(f"{i}-tokens", ["liveliness_token"], "egress", [keys.SIM_WORLD_ALIVE]),
    ]


def _world_rules(p: Principal) -> list[dict[str, Any]]:
    """The simulation world (schema 1.9): its own `sim/world/**`, every host's join and drops."""
    hosts_in = [keys.ALL_SIM_HOST_JOIN, keys.ALL_SIM_HOST_DROPS]
    i = p.ident
    return [
        _rule(f"{i}-put", ["put"], "ingress", [keys.SIM_WORLD_TREE]),
        _rule(f"{i}-token", ["liveliness_token"], "ingress", [keys.SIM_WORLD_ALIVE]),
        _rule(f"{i}-sub", _SUBSCRIBE, "ingress", hosts_in),
        _rule(f"{i}-watch", _LIVELINESS_WATCH, "ingress", [keys.ALL_SIM_HOST_ALIVE]),
        _rule(f"{i}-recv", ["put"], "egress", hosts_in),
        _rule(f"{i}-tokens", ["liveliness_token"], "egress", [keys.ALL_SIM_HOST_ALIVE]),
    ]


def _station_rules(p: Principal) -> list[dict[str, Any]]:
    own = keys.station_tree(p.name)
    served = [keys.POLICY_TREE, keys.DETECTOR_TREE, own]
    i = p.ident
    return [
        _rule(f"{i}-put", ["put", "delete"], "ingress",
              [keys.ALL_ASSIGNMENTS, keys.ALL_HOST_ASSIGNMENTS, keys.ALL_COMMANDS, keys.ALL_REPORTS, keys.POLICY_TREE,
               keys.DETECTOR_TREE, own]),
        _rule(f"{i}-serve", ["declare_queryable", "reply"], "ingress", served),
        _rule(f"{i}-token", ["liveliness_token"], "ingress", [own]),
        _rule(f"{i}-sub", _SUBSCRIBE, "ingress", [keys.AGENT_TREE, keys.STATION_TREE, *_HOST_BATCHES_IN]),
        _rule(f"{i}-query", ["query"], "ingress", [keys.POLICY_TREE, keys.DETECTOR_TREE, keys.STATION_TREE]),
        _rule(f"{i}-watch", _LIVELINESS_WATCH, "ingress", [keys.HOST_TREE, keys.STATION_TREE]),
        _rule(f"{i}-recv", ["put", "delete"], "egress", [keys.AGENT_TREE, keys.STATION_TREE, *_HOST_BATCHES_IN]),
        _rule(f"{i}-queries", ["query"], "egress", served),
        _rule(f"{i}-replies", ["reply"], "egress", [keys.POLICY_TREE, keys.DETECTOR_TREE, keys.STATION_TREE]),
        _rule(f"{i}-tokens", ["liveliness_token"], "egress", [keys.HOST_TREE, keys.STATION_TREE]),
    ]


def access_control(principals: list[Principal]) -> dict[str, Any]:
    """The router's `access_control` section (default deny) for these identities."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    seen: set[str] = set()
    bridged = frozenset(p.name for p in principals if p.role == "bridge")
    for p in principals:
        if p.ident in seen:
            raise ValueError(f"{p.role} {p.name!r} given twice")
        seen.add(p.ident)
        mine = (_station_rules(p) if p.role == "station" else _world_rules(p) if p.role == "world"
                else _bridge_rules(p) if p.role == "bridge" else _agent_rules(p, bridged))
        rules += mine
        subject: dict[str, Any] = {"id": p.ident, "usernames": [p.username]}
        if p.cert_common_name:
            subject["cert_common_names"] = [p.cert_common_name]
        subjects.append(subject)
        policies.append({"id": p.ident, "rules": [r["id"] for r in mine], "subjects": [p.ident]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


@dataclass
class TlsFiles:
    """Paths of the PEM files `deploy/zenoh/make-certs.sh` writes (relative to `directory`)."""

    directory: str = "/etc/firefleet/zenoh"
    mtls: bool = False

    def path(self, name: str) -> str:
        return f"{self.directory.rstrip('/')}/{name}"


def router_config(principals: list[Principal], listen: list[str], tls: TlsFiles | None = None,
                  passwords_file: str = "/etc/firefleet/zenoh/passwords.txt") -> dict[str, Any]:
    """A router listening on `listen` (use `tls/host:port` endpoints with `tls`), user/password
    authentication against `passwords_file` (lines `user:password`), and the ACL."""
    cfg: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": passwords_file}}},
        "access_control": access_control(principals),
    }
    if tls is not None:
        cfg["transport"]["link"] = {"tls": {
            "root_ca_certificate": tls.path("ca.pem"),
            "listen_certificate": tls.path("router.pem"),
            "listen_private_key": tls.path("router.key"),
            "enable_mtls": tls.mtls,
        }}
    return cfg


def client_config(user: str, password: str, connect: list[str], tls: TlsFiles | None = None,
                  cert_name: str = "") -> dict[str, Any]:
    """A client of the router: `mode: client` (every message passes the router's ACL; a peer
    could reach other peers directly), the user's credentials, and the CA to trust. With
    `tls.mtls` it presents `{cert_name}.pem` / `{cert_name}.key` (Zenoh needs `enable_mtls`
    on the client too, or it sends no certificate)."""
    cfg: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": password}}},
    }
    if tls is not None:
        t: dict[str, Any] = {"root_ca_certificate": tls.path("ca.pem"), "enable_mtls": tls.mtls}
        if tls.mtls:
            name = cert_name or user
            t["connect_certificate"] = tls.path(f"{name}.pem")
            t["connect_private_key"] = tls.path(f"{name}.key")
        cfg["transport"]["link"] = {"tls": t}
    return cfg


HEADER = """// Generated by `python -m shared.zenoh_acl {args}` from shared/keys.py: edit the
// generator, not this file (tests/security checks that the two agree).
// See docs/security.md, section "Zenoh transport security".
"""


def render(cfg: dict[str, Any], args: str) -> str:
    """JSON (which is JSON5) with a header comment."""
    return HEADER.format(args=args) + json.dumps(cfg, indent=2) + "\n"


@dataclass
class Example:
    """The fleet of the committed example in deploy/zenoh/."""

    station: str = "gs1"
    agents: list[str] = field(default_factory=lambda: ["d1", "d2"])
    swarms: list[str] = field(default_factory=lambda: ["sw1"])
    worlds: list[str] = field(default_factory=lambda: ["world"])

    def principals(self) -> list[Principal]:
        return ([Principal("station", self.station)] + [Principal("agent", a) for a in self.agents]
                + [Principal("swarm", s) for s in self.swarms] + [Principal("world", w) for w in self.worlds])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m shared.zenoh_acl", description=(
        "Write a Zenoh router config (TLS, user/password, the Firefleet ACL) or a client config "
        "as JSON5 on stdout."))
    sub = ap.add_subparsers(dest="what", required=True)
    r = sub.add_parser("router", help="the router config")
    r.add_argument("--station", action="append", default=[], help="station id (user name = id; repeatable)")
    r.add_argument("--agent", action="append", default=[], help="agent id (user name = id; repeatable)")
    r.add_argument("--swarm", action="append", default=[], help="swarm host id prefix (user name = prefix; repeatable)")
    r.add_argument("--world", action="append", default=[], help="simulation world id (user name = id; repeatable)")
    r.add_argument("--bridge", action="append", default=[],
                   help="a simulated drone's vehicle bridge, by the drone's agent id (user name = ID-bridge; repeatable)")
    r.add_argument("--listen", action="append", default=None, help="endpoint (default tls/0.0.0.0:7447)")
    r.add_argument("--certs", default="/etc/firefleet/zenoh", help="directory of make-certs.sh output")
    r.add_argument("--passwords", default="/etc/firefleet/zenoh/passwords.txt", help="user:password file")
    r.add_argument("--mtls", action="store_true", help="require client certificates too")
    r.add_argument("--cn", action="store_true", help="with --mtls: each subject also requires CN = its user name")
    c = sub.add_parser("client", help="a client config")
    c.add_argument("--user", required=True)
    c.add_argument("--password", required=True)
    c.add_argument("--connect", action="append", required=True)
    c.add_argument("--certs", default="/etc/firefleet/zenoh")
    c.add_argument("--mtls", action="store_true")
    a = ap.parse_args(argv)
    args = " ".join(sys.argv[1:] if argv is None else argv)
    if a.what == "router":
        tls = TlsFiles(a.certs, a.mtls)
        ps = ([Principal("station", s) for s in a.station] + [Principal("agent", x) for x in a.agent]
              + [Principal("swarm", s) for s in a.swarm] + [Principal("world", w) for w in a.world]
              + [Principal("bridge", b, user=f"{b}-bridge") for b in a.bridge])
        if a.cn:
            ps = [Principal(p.role, p.name, cert_common_name=p.username) for p in ps]
        cfg = router_config(ps, a.listen or ["tls/0.0.0.0:7447"], tls, a.passwords)
    else:
        cfg = client_config(a.user, a.password, a.connect, TlsFiles(a.certs, a.mtls))
    sys.stdout.write(render(cfg, args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
