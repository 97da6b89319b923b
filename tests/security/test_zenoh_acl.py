"""The shipped Zenoh security (deploy/zenoh/) on a real router: a Python session in router mode
on tls/127.0.0.1 with the committed router config, clients with the committed client configs
(certificates made at test time by deploy/zenoh/make-certs.sh). Every forbidden action is sent
next to an allowed one that must arrive, so a silent network cannot pass for a refusal."""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from shared import keys
from shared.activities import ActivityType
from shared.groups import Group
from shared.transport import Inbox, TransportConfig, ZenohTransport, free_tcp_port
from shared.zenoh_acl import Example, client_config, render, router_config, TlsFiles, access_control

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy" / "zenoh"
PASSWORDS = {"gs1": "pw-gs1", "d1": "pw-d1", "d2": "pw-d2", "sw1": "pw-sw1", "world": "pw-world"}
CLIENT_FILE = {"gs1": "station-client.json5", "d1": "agent-client.json5", "d2": "agent-client.json5",
               "sw1": "swarm-client.json5", "world": "world-client.json5"}
SETTLE_S = 0.3
WAIT_S = 5.0
pytestmark = pytest.mark.timeout(120)


def _strip_comments(text: str) -> str:
    return "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("//"))


def wait_for(pred: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def keys_in(box: Inbox, seen: list[str]) -> list[str]:
    seen += [k for k, _ in box.drain()]
    return seen


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    subprocess.run([str(DEPLOY / "make-certs.sh"), str(d), "--", "gs1", "d1", "nobody"], check=True,
                   capture_output=True, timeout=60)
    (d / "passwords.txt").write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    return d


def _router(certs: Path, mtls: bool = False) -> tuple[ZenohTransport, str]:
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    t = ZenohTransport(TransportConfig(config_file=str(DEPLOY / "router.json5"), listen=[ep], overrides={
        "transport/auth/usrpwd/dictionary_file": str(certs / "passwords.txt"),
        "transport/link/tls/root_ca_certificate": str(certs / "ca.pem"),
        "transport/link/tls/listen_certificate": str(certs / "router.pem"),
        "transport/link/tls/listen_private_key": str(certs / "router.key"),
        "transport/link/tls/enable_mtls": mtls,
    })).open()
    return t, ep


def _client(certs: Path, ep: str, user: str, password: str | None = None, cert: str | None = None,
            timeout_ms: int = 3000) -> ZenohTransport:
    over: dict[str, object] = {
        "transport/auth/usrpwd/user": user,
        "transport/auth/usrpwd/password": PASSWORDS.get(user, "") if password is None else password,
        "transport/link/tls/root_ca_certificate": str(certs / "ca.pem"),
        "connect/timeout_ms": timeout_ms,
    }
    if cert:
        over |= {"transport/link/tls/enable_mtls": True,
                 "transport/link/tls/connect_certificate": str(certs / f"{cert}.pem"),
                 "transport/link/tls/connect_private_key": str(certs / f"{cert}.key")}
    return ZenohTransport(TransportConfig(config_file=str(DEPLOY / CLIENT_FILE.get(user, "agent-client.json5")),
                                          connect=[ep], overrides=over)).open()


@dataclass
class Net:
    gs: ZenohTransport
    d1: ZenohTransport
    d2: ZenohTransport
    sw: ZenohTransport
    sw_b: ZenohTransport
    """A second session with the swarm host's credentials (the simulator's other side)."""
    world: ZenohTransport
    """The simulation world (schema 1.9)."""


@pytest.fixture(scope="module")
def net(certs: Path) -> Iterator[Net]:
    router, ep = _router(certs)
    ts = [_client(certs, ep, u) for u in ("gs1", "d1", "d2", "sw1", "sw1", "world")]
    try:
        yield Net(*ts)
    finally:
        for t in reversed(ts):
            t.close()
        router.close()


def test_committed_configs_are_what_the_generator_writes() -> None:
    """deploy/zenoh/ follows shared/keys.py (regenerate with `python -m shared.zenoh_acl`)."""
    router = json.loads(_strip_comments((DEPLOY / "router.json5").read_text()))
    ex = Example()
    assert router["access_control"] == access_control(ex.principals())
    assert router == router_config(ex.principals(), ["tls/0.0.0.0:7447"], TlsFiles())
    for user, name in (("gs1", "station-client.json5"), ("d1", "agent-client.json5"), ("sw1", "swarm-client.json5"),
                       ("world", "world-client.json5")):
        got = json.loads(_strip_comments((DEPLOY / name).read_text()))
        assert got == client_config(user, f"CHANGE-ME-{user}", ["tls/router.local:7447"], TlsFiles())
    assert render(router, "x").startswith("//")


def test_agent_reports_only_under_its_own_key(net: Net) -> None:
    reports = net.gs.inbox(keys.ALL_REPORTS)
    time.sleep(SETTLE_S)
    net.d1.put(keys.agent_report("d2"), b"spoof", keys.QOS_REPORT)   # forbidden
    net.d1.put(keys.agent_report("d1"), b"own", keys.QOS_REPORT)     # allowed (control)
    net.sw.put(keys.agent_report("d1"), b"spoof", keys.QOS_REPORT)   # outside the swarm's prefix
    net.sw.put(keys.agent_report("sw1-00001"), b"own", keys.QOS_REPORT)
    seen: list[str] = []
    assert wait_for(lambda: {keys.agent_report("d1"), keys.agent_report("sw1-00001")} <= set(keys_in(reports, seen)))
    time.sleep(SETTLE_S)
    keys_in(reports, seen)
    assert seen.count(keys.agent_report("d1")) == 1 and keys.agent_report("d2") not in seen


def test_host_batches_only_under_the_swarm_hosts_own_keys(net: Net) -> None:
    """Schema 1.8 batches: only the swarm host writes its `host/sw1/reports` and `/statuses`
    (not an agent, not under another host id); only the station writes `host/sw1/assignments`,
    which only the swarm host reads."""
    gs_in = [net.gs.inbox(keys.ALL_HOST_REPORTS), net.gs.inbox(keys.ALL_HOST_STATUSES)]
    sw_asg = net.sw_b.inbox(keys.host_assignments("sw1"))
    d1_asg = net.d1.inbox(keys.host_assignments("sw1"))
    time.sleep(SETTLE_S)
    for k in (keys.host_reports("sw1"), keys.host_statuses("sw1")):
        net.d1.put(k, b"forged", keys.QOS_REPORT)                      # an agent posing as the host
    net.sw.put(keys.host_reports("d1"), b"forged", keys.QOS_REPORT)      # another host's key
    net.sw.put(keys.host_assignments("sw1"), b"forged", keys.QOS_ASSIGNMENT)  # a host steering itself
    net.d1.put(keys.host_assignments("sw1"), b"forged", keys.QOS_ASSIGNMENT)
    for k in (keys.host_reports("sw1"), keys.host_statuses("sw1")):
        net.sw.put(k, b"own", keys.QOS_REPORT)                         # allowed (control)
    net.gs.put(keys.host_assignments("sw1"), b"station", keys.QOS_ASSIGNMENT)
    seen: list[list[str]] = [[], []]
    assert wait_for(lambda: all(len(keys_in(b, s)) >= 1 for b, s in zip(gs_in, seen)))
    assert wait_for(lambda: len(sw_asg) >= 1)
    time.sleep(SETTLE_S)
    for b, s in zip(gs_in, seen):
        keys_in(b, s)
    assert seen == [[keys.host_reports("sw1")], [keys.host_statuses("sw1")]]
    assert [p for _, p in sw_asg.drain()] == [b"station"]
    # d1 sees its own forged put (a session dispatches locally), never the station's batch
    assert [p for _, p in d1_asg.drain()] == [b"forged"]


def test_only_the_station_steers(net: Net) -> None:
    """Assignments, commands, policy and detector announcements from an agent never arrive."""
    d2_in = [net.d2.inbox(keys.agent_assignment("d2")), net.d2.inbox(keys.agent_command("d2")),
             net.d2.inbox(keys.ALL_POLICY_LATEST), net.d2.inbox(keys.detector_latest())]
    sw_in = net.sw.inbox(keys.ALL_POLICY_LATEST)
    gs_in = net.gs.inbox(keys.ALL_ASSIGNMENTS)
    time.sleep(SETTLE_S)
    forged = [keys.agent_assignment("d2"), keys.agent_command("d2"),
              keys.policy_latest(Group.SMALL, ActivityType.FIGHT_EDGE), keys.detector_latest()]
    for k in forged:
        net.d1.put(k, b"forged", keys.QOS_COMMAND)
        net.d1.put(keys.agent_assignment("d1"), b"forged", keys.QOS_ASSIGNMENT)  # not even its own
    for k in forged:
        net.gs.put(k, b"station", keys.QOS_COMMAND)
    seen: list[list[str]] = [[] for _ in d2_in]
    assert wait_for(lambda: all(len(keys_in(b, s)) >= 1 for b, s in zip(d2_in, seen)))
    sw_seen: list[str] = []
    assert wait_for(lambda: keys.policy_latest(Group.SMALL, ActivityType.FIGHT_EDGE) in keys_in(sw_in, sw_seen))
    time.sleep(SETTLE_S)
    for b, s in zip(d2_in, seen):
        keys_in(b, s)
        assert len(s) == 1, s  # the station's one, not the forged one
    gs_seen = keys_in(gs_in, [])
    assert keys.agent_assignment("d1") not in gs_seen and gs_seen.count(keys.agent_assignment("d2")) == 1


def test_agent_reads_only_its_own_assignment(net: Net) -> None:
    """Another agent's assignment never reaches this agent's session, whatever it subscribes to
    (a wide subscriber sees only what the session's allowed subscription brings in)."""
    wide = net.d1.inbox(keys.ALL_ASSIGNMENTS)
    other = net.d1.inbox(keys.agent_assignment("d2"))
    mine = net.d1.inbox(keys.agent_assignment("d1"))
    theirs = net.d2.inbox(keys.agent_assignment("d2"))
    time.sleep(SETTLE_S)
    net.gs.put(keys.agent_assignment("d2"), b"for d2", keys.QOS_ASSIGNMENT)
    net.gs.put(keys.agent_assignment("d1"), b"for d1", keys.QOS_ASSIGNMENT)
    assert wait_for(lambda: len(theirs) == 1 and len(mine) == 1)
    time.sleep(SETTLE_S)
    assert [k for k, _ in wide.drain()] == [keys.agent_assignment("d1")] and len(other) == 0


def test_policy_queries_reach_only_the_station(net: Net) -> None:
    """An agent cannot serve policy blobs (a queryable of its own), the station can."""
    blob = keys.policy_blob(Group.MEDIUM, ActivityType.FIGHT_HOTSPOT, 3)
    evil = keys.policy_blob(Group.MEDIUM, ActivityType.FIGHT_HOTSPOT, 9999)
    net.d1.queryable(keys.ALL_POLICY_BLOBS, lambda k, p: [(evil, b"evil")])
    net.gs.queryable(keys.ALL_POLICY_BLOBS, lambda k, p: [(blob, b"station")])
    time.sleep(SETTLE_S)
    replies = net.d2.get(keys.ALL_POLICY_BLOBS, timeout_s=3.0)
    assert replies == [(blob, b"station")]


def test_presence_tokens(net: Net) -> None:
    """The station sees hosts' tokens (one per drone or swarm host) and agents the station's; an
    agent cannot pose as a station, nor declare another host's token, nor a swarm host one per agent."""
    stations: list[tuple[str, bool]] = []
    hosts: list[tuple[str, bool]] = []
    net.d2.watch_alive(keys.ALL_STATION_ALIVE, lambda k, a: stations.append((k, a)))
    net.gs.watch_alive(keys.ALL_HOSTS_ALIVE, lambda k, a: hosts.append((k, a)))
    net.d1.declare_alive(keys.station_alive("fake"))        # forbidden
    net.d1.declare_alive(keys.host_alive("d2"))             # forbidden: another drone's token
    net.d1.declare_alive(keys.host_alive("d1"))
    net.sw.declare_alive(keys.host_alive("sw1-00001"))      # forbidden: a host token is per host, not per agent
    net.sw.declare_alive(keys.host_alive("sw1"))
    net.gs.declare_alive(keys.station_alive("gs1"))
    assert wait_for(lambda: (keys.station_alive("gs1"), True) in stations)
    assert wait_for(lambda: {(keys.host_alive("d1"), True), (keys.host_alive("sw1"), True)} <= set(hosts))
    time.sleep(SETTLE_S)
    assert (keys.station_alive("fake"), True) not in stations
    assert (keys.host_alive("d2"), True) not in hosts and (keys.host_alive("sw1-00001"), True) not in hosts


def test_only_the_simulator_writes_and_reads_sim(net: Net) -> None:
    """Schema 1.9: only the world writes `sim/world/**` (its merge, its ground truth), which the swarm
    host reads; a swarm host writes only its own `sim/host/{prefix}/**`, which the world reads; the
    station and the agents neither write nor read any of it."""
    truth = net.sw_b.inbox(keys.SIM_WORLD_TREE)
    station_snoop = net.gs.inbox(keys.SIM_TREE)
    world_in = net.world.inbox(keys.ALL_SIM_HOST_DROPS)
    time.sleep(SETTLE_S)
    for who, t in (("station", net.gs), ("agent", net.d1), ("swarm", net.sw)):
        t.put(keys.sim_truth("fire"), who.encode(), keys.QOS_STATUS)
        t.put(keys.SIM_WORLD_DROPS, who.encode(), keys.QOS_SIM_STEP)   # forging the world's merge
    net.world.put(keys.sim_truth("fire"), b"world", keys.QOS_STATUS)
    net.world.put(keys.SIM_WORLD_DROPS, b"world", keys.QOS_SIM_STEP)
    net.d1.put(keys.sim_host_drops("sw1"), b"agent", keys.QOS_SIM_STEP)  # an agent posing as the host
    net.sw.put(keys.sim_host_drops("d1"), b"other", keys.QOS_SIM_STEP)   # another host's key
    net.sw.put(keys.sim_host_drops("sw1"), b"own", keys.QOS_SIM_STEP)
    got: list[bytes] = []
    assert wait_for(lambda: got.extend(p for _, p in truth.drain()) or len(got) >= 2)
    w_got: list[bytes] = []
    assert wait_for(lambda: w_got.extend(p for _, p in world_in.drain()) or w_got == [b"own"])
    time.sleep(SETTLE_S)
    got += [p for _, p in truth.drain()]
    w_got += [p for _, p in world_in.drain()]
    assert got == [b"world", b"world"] and w_got == [b"own"]
    # the station's own puts are delivered in-session (refused by the router); nothing from outside
    assert sorted(p for _, p in station_snoop.drain()) == [b"station", b"station"]


def test_world_and_host_tokens_only_under_their_own_keys(net: Net) -> None:
    """The world watches the hosts' `sim/host/*/alive` (and gives up on one whose token goes); a host
    watches `sim/world/alive`. Nobody else can declare either."""
    world_sees: list[tuple[str, bool]] = []
    host_sees: list[tuple[str, bool]] = []
    net.world.watch_alive(keys.ALL_SIM_HOST_ALIVE, lambda k, a: world_sees.append((k, a)))
    net.sw_b.watch_alive(keys.SIM_WORLD_ALIVE, lambda k, a: host_sees.append((k, a)))
    time.sleep(SETTLE_S)
    net.d1.declare_alive(keys.sim_host_alive("d1"))      # an agent is no sim host
    net.sw.declare_alive(keys.sim_host_alive("sw2"))     # another host's token
    net.gs.declare_alive(keys.SIM_WORLD_ALIVE)           # the station posing as the world
    net.sw.declare_alive(keys.sim_host_alive("sw1"))     # allowed (control)
    net.world.declare_alive(keys.SIM_WORLD_ALIVE)
    assert wait_for(lambda: (keys.sim_host_alive("sw1"), True) in world_sees and (keys.SIM_WORLD_ALIVE, True) in host_sees)
    time.sleep(SETTLE_S)
    assert {k for k, _ in world_sees} == {keys.sim_host_alive("sw1")}
    assert host_sees.count((keys.SIM_WORLD_ALIVE, True)) == 1


def test_credentials_are_required(certs: Path, net: Net) -> None:
    ep = net.gs.config.connect[0]
    with _client(certs, ep, "d1") as ok:  # control: the right password on the same router
        assert ok.session.info.zid() is not None
    for user, pw in (("d1", "wrong"), ("d1", ""), ("mallory", "pw-d1")):
        t0 = time.monotonic()
        with pytest.raises(Exception, match="Timeout|Unable to connect"):
            _client(certs, ep, user, pw, timeout_ms=1500)
        assert time.monotonic() - t0 < 10


def test_mtls_client_certificate_required(certs: Path) -> None:
    router, ep = _router(certs, mtls=True)
    try:
        with _client(certs, ep, "d1", cert="d1") as ok:
            assert ok.session.info.zid() is not None
        with pytest.raises(Exception, match="Timeout|Unable to connect"):
            _client(certs, ep, "d1", timeout_ms=1500)  # no certificate
    finally:
        router.close()


def test_a_bridge_speaks_only_for_its_drones_sim_host_and_the_drone_reads_only_its_patch() -> None:
    """Schema 1.10 (issue 10 item 5), the generated rules (the committed example has no bridge): a
    vehicle bridge writes its own `sim/host/{id}/**` and reads `sim/world/**`, nothing of the agent
    tree; its drone, and only a bridged drone, may read its own `sim/host/{id}/sensed`."""
    from shared.zenoh_acl import Principal

    acl = access_control([Principal("station", "gs1"), Principal("agent", "d1"), Principal("agent", "d2"),
                          Principal("bridge", "d1", user="d1-bridge"), Principal("world", "world")])
    rules = {r["id"]: r for r in acl["rules"]}
    bridge = [r for rid, r in rules.items() if rid.startswith("bridge-d1-")]
    assert {k for r in bridge for k in r["key_exprs"]} == {keys.sim_host_tree("d1"), keys.sim_host_alive("d1"),
                                                           keys.SIM_WORLD_TREE, keys.SIM_WORLD_ALIVE}
    assert rules["bridge-d1-put"]["key_exprs"] == [keys.sim_host_tree("d1")]
    assert keys.sim_sensed("d1") in rules["agent-d1-sub"]["key_exprs"]
    assert keys.sim_sensed("d1") in rules["agent-d1-recv"]["key_exprs"]
    assert not any("sim/" in k for k in rules["agent-d2-sub"]["key_exprs"] + rules["agent-d1-put"]["key_exprs"])
    assert {s["id"]: s["usernames"] for s in acl["subjects"]}["bridge-d1"] == ["d1-bridge"]
