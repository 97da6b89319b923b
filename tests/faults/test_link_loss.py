"""Link loss for 30 % of the agents (issue 8 item 9, CI size: seconds, not 60 s).

Ten single-drone agents (`EdgeAgent`, simulated vehicles, wall clock) talk to a real
station session over real Zenoh on 127.0.0.1; three of them reach it through a TCP relay
that the test cuts (every connection reset, new ones refused) and later restores. The
seam is the network itself: Zenoh notices the dead link, the station's liveliness token
goes, and comes back when the client reconnects. The failsafe config is scaled down
(HOLD at once, RTL after 1.5 s instead of 60 s). Expected: the cut agents go HOLD then RTL
per that config, the others keep flying their policy, and after reconnect every agent's
trajectories of the episode reach the station's trajectory ingress and pass its checks.
"""

from __future__ import annotations

import os
import socket
import threading
import time

import numpy as np
import pytest

from edge_agent.agent import EdgeAgent
from edge_agent.config import load_agent_config
from edge_agent.policy.store import PolicyStore
from ground_station.config import StationConfig
from ground_station.station import Station
from shared import codec, keys
from shared.activities import Activity, ActivityType
from shared.clock import ManualClock, WallClock
from shared.groups import Group
from shared.messages import Assignment, TrajectoryBatch, header
from shared.signing import public_key_hex
from shared.transport import TransportConfig, ZenohTransport, free_tcp_port

N_AGENTS, N_CUT = 10, 3
CUT_FOR_S = float(os.environ.get("FIREFLEET_LINK_CUT_S", "4"))
"""How long the link is down: 4 s in CI; the issue's 60 s with FIREFLEET_LINK_CUT_S=60."""
CUT_AT_S, RTL_AFTER_S = 2.0, 1.5
EPISODE_S = CUT_AT_S + CUT_FOR_S + 8.0
"""The episode ends after the link is back (an episode ending during the cut is item 6's re-send)."""

pytestmark = pytest.mark.timeout(180 + 2 * CUT_FOR_S)


class Relay:
    """A TCP relay to the station's port that can be cut (the radio link of a few drones)."""

    def __init__(self, target_port: int) -> None:
        self.target = ("127.0.0.1", target_port)
        self.ls = socket.socket()
        self.ls.bind(("127.0.0.1", 0))
        self.ls.listen(16)
        self.port = self.ls.getsockname()[1]
        self.up = True
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self.ls.accept()
            except OSError:
                return
            if not self.up:
                c.close()  # the link is down: nothing gets through
                continue
            s = socket.create_connection(self.target)
            with self._lock:
                self._conns += [c, s]
            for a, b in ((c, s), (s, c)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(a: socket.socket, b: socket.socket) -> None:
        try:
            while d := a.recv(65536):
                b.sendall(d)
        except OSError:
            pass
        for x in (a, b):
            try:
                x.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            x.close()

    def cut(self) -> None:
        self.up = False
        with self._lock:
            for x in self._conns:
                try:
                    x.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
            self._conns = []

    def restore(self) -> None:
        self.up = True

    def close(self) -> None:
        self.cut()
        self.ls.close()


def _agent(i: int, endpoint: str, station_pub: str) -> tuple[EdgeAgent, ZenohTransport, list[tuple[float, str]]]:
    aid = f"ll-{i:05d}"
    cfg = load_agent_config(None, {
        "agent": {"id": aid, "group": "medium", "decision_period_s": 0.5, "report_period_s": 1.0,
                  "episode_s": EPISODE_S, "tick_s": 0.05, "seed": i},
        "zenoh": {"connect": [endpoint], "mode": "client"},
        "geofence": {"enabled": False},
        "failsafe": {"link_hold_after_s": 0.0, "link_rtl_after_s": RTL_AFTER_S},
        "security": {"station_public_key": station_pub},
    })
    # client mode, no gossip: a cut agent cannot route around its relay through another peer
    t = ZenohTransport(TransportConfig(mode="client", connect=[endpoint],
                                       overrides={"scouting/gossip/enabled": False})).open()
    agent = EdgeAgent(cfg, t, WallClock(), PolicyStore())
    agent.vehicles.pos_en[0] = (300.0 + 20 * i, 0.0)  # away from home: an RTL has somewhere to go
    # an activity of its own (no fire here for the station to plan on): it flies its policy
    # and records transitions, so there is an episode to deliver
    agent.runtime.on_assignment(Assignment(**header("gs1", 1, 0.0), agent_id=aid, round_s=0.0, activities=[Activity(
        id="h-1", type=ActivityType.FIGHT_HOTSPOT, target_east_m=800.0, target_north_m=400.0, radius_m=30.0,
        complexity=1.0, min_group=Group.MEDIUM)]))
    events: list[tuple[float, str]] = []
    send = agent.link.send_status
    agent.link.send_status = lambda e: (events.append((time.monotonic(), e)), send(e))[1]  # type: ignore[method-assign]
    return agent, t, events


def test_thirty_percent_of_agents_lose_the_link_hold_then_rtl_and_deliver_after_reconnect(seeded_bank, station_signer) -> None:
    port = free_tcp_port()
    with ZenohTransport(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"])) as st_t:
        # the station's session: its liveliness token, its policy queryable, its trajectory inbox
        # (its loop is not run: it would send empty assignments, there being no fire to plan on)
        station = Station(StationConfig(bank_dir=str(seeded_bank)), st_t, ManualClock(), signer=station_signer)
        relays = [Relay(port) for _ in range(N_CUT)]
        pub = public_key_hex(station_signer.public_key)
        agents = [_agent(i, f"tcp/127.0.0.1:{relays[i].port}" if i < N_CUT else f"tcp/127.0.0.1:{port}", pub)
                  for i in range(N_AGENTS)]
        stop = threading.Event()
        threads = [threading.Thread(target=a.run, args=(stop, EPISODE_S + 1.5), daemon=True) for a, _, _ in agents]
        try:
            t0 = time.monotonic()
            for th in threads:
                th.start()
            time.sleep(CUT_AT_S)
            for r in relays:
                r.cut()
            cut_at = time.monotonic()
            time.sleep(CUT_FOR_S)
            mid = [(a.failsafe_action.name, a.link.station_present) for a, _, _ in agents]
            for r in relays:
                r.restore()
            restored_at = time.monotonic()
            for th in threads:
                th.join(timeout=EPISODE_S + 60)
            assert not any(th.is_alive() for th in threads)
        finally:
            stop.set()
            for r in relays:
                r.close()
        for i, (agent, _, events) in enumerate(agents):
            names = [e for _, e in events]
            if i < N_CUT:
                assert mid[i] == ("RTL", False), (i, mid[i], names)
                hold = next(ts for ts, e in events if e == "failsafe link_hold")
                rtl = next(ts for ts, e in events if e == "failsafe link_rtl")
                assert cut_at - 0.5 <= hold < rtl, names
                # Both rules count from when the station was last seen, just before the cut (one
                # 0.5 s decision step of slack); the hold is only noticed at some step after it,
                # so the gap hold -> RTL may be shorter than the config on a loaded machine.
                assert rtl - cut_at >= RTL_AFTER_S - 0.6, "RTL per the config, not before"
                cleared = next(ts for ts, e in events if e == "failsafe cleared")
                assert cleared > restored_at, "the link-loss actions end once the station is back"
                assert agent.failsafe_action.name == "NONE"
            else:
                assert mid[i] == ("NONE", True), (i, mid[i], names)
                assert not [e for e in names if e.startswith("failsafe link")], names
        # after reconnect every agent's episode reaches the station and passes its ingress
        delivered: dict[str, int] = {}
        deadline = time.monotonic() + 15.0
        while len(delivered) < N_AGENTS and time.monotonic() < deadline:
            for key, payload in station.traj_in.drain():
                b = codec.decode_ingress(payload, TrajectoryBatch, sender_in_key=keys.chunk(key, keys.AGENT_ID_CHUNK))
                if b.episode == 0 and b.final:
                    delivered[b.agent_id] = delivered.get(b.agent_id, 0) + int(np.prod(b.actions.shape))
            time.sleep(0.05)
        assert sorted(delivered) == sorted(a.cfg.agent.id for a, _, _ in agents), delivered
        assert all(n > 0 for n in delivered.values()), delivered
        for _, t, _ in agents:
            t.close()
        assert time.monotonic() - t0 < 120 + 2 * CUT_FOR_S
