"""Fuzzing every network decoder and the handlers behind them (issue 8 item 9, CI size).

Properties, for every decode entry point a process runs on network bytes
(tests/faults/fuzzkit.py lists them with the key context each runs under):
* the decoder returns a message of its kind or raises BadMessage with a documented reason,
  never anything else;
* every reject is counted, by reason (100 %);
* the real handlers (the station's ingress, the agent link's poll and fetch, the radio
  bridge's feed) survive the same payloads, count every one they refuse, and still work.

CI size: a few thousand examples in all (`FUZZ_EXAMPLES` per decoder); the 100 000 per
decoder run is `python benchmarks/bench_faults.py` (docs/reliability.md, "Fuzzing").
"""

from __future__ import annotations

import os
import random
import threading
from collections import Counter
from pathlib import Path

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_agent.link import AgentLink
from edge_agent.policy.store import PolicyStore
from edge_agent.runtime import AgentRuntime
from edge_agent.sensors import NullEnvironmentSensor, NullFireSensor
from edge_agent.vehicle.simulated import SimulatedVehicleArray
from ground_station.config import StationConfig
from ground_station.radio_bridge import RadioBridge, RadioBridgeConfig
from ground_station.station import Station
from shared import codec, keys
from shared.clock import ManualClock
from shared.errors import BadMessage
from shared.groups import Group
from shared import batch as batches
from shared.messages import (AgentCommand, Assignment, AssignmentBatch, ReportBatch, SensorReport, StatusBatch,
                             TrajectoryBatch)
from shared.radio_codec import (
    FIREFLEET_TUNNEL_PAYLOAD_TYPE,
    CompactReport,
    agent_tag,
    chunk_body,
)
from shared.signing import SignatureRejected
from shared.testing import example_messages
from tests.conftest import wait_until
from tests.faults.fuzzkit import (
    AGENT,
    MUTATORS,
    REASONS,
    FakeTransport,
    Outcome,
    Target,
    all_seeds,
    deep,
    fuzz_key,
    mutate,
    reseal_radio_body,
    run_one,
    targets,
)

FUZZ_EXAMPLES = int(os.environ.get("FIREFLEET_FUZZ_EXAMPLES", "250"))
"""Hypothesis examples per decoder (11 decoders); raise it locally for a longer run."""

# The CI profile: bounded examples, no deadline (2 shared cores), no example database
# (a CI checkout is fresh anyway, and a local one must not replay another branch's finds).
fuzz = settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])
handler = settings(max_examples=max(40, FUZZ_EXAMPLES // 5), deadline=None, database=None,
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                          HealthCheck.data_too_large])

TARGETS = {t.name: t for t in targets()}
POOL = all_seeds()

pytestmark = pytest.mark.timeout(300)


def _assert_clean(out: Outcome, drops: codec.DropCounter, where: str) -> None:
    assert not out.crashes, f"{where}: {out.crashes}; first: {out.first_crash}"
    assert not out.bad_reasons, f"{where}: undocumented reasons {out.bad_reasons}"
    counted = Counter({k.split("/")[-1]: v for k, v in drops.snapshot().items()})
    assert counted == Counter(out.dropped), "every reject is counted, by reason"
    assert out.accepted + sum(out.dropped.values()) == out.payloads


# -- the decoders ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(TARGETS))
def test_decoder_takes_mutated_payloads_without_crashing(name: str) -> None:
    target = TARGETS[name]
    out, drops = Outcome(), codec.DropCounter()

    @fuzz
    @given(rng=st.randoms(use_true_random=False), how=st.sampled_from(MUTATORS), wrong_key=st.booleans())
    def one(rng: random.Random, how: str, wrong_key: bool) -> None:
        payload = mutate(rng, target, POOL, how)
        key = fuzz_key(rng, target) if wrong_key else target.key_for(AGENT)
        run_one(target, key, payload, out, drops)
        assert not out.crashes, out.first_crash

    one()
    _assert_clean(out, drops, name)
    assert sum(out.dropped.values()) > out.payloads // 3, "the mutations mostly produce rejects"


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_decoder_takes_random_bytes_without_crashing(name: str) -> None:
    target = TARGETS[name]
    out, drops = Outcome(), codec.DropCounter()

    @settings(fuzz, max_examples=max(50, FUZZ_EXAMPLES // 3))
    @given(payload=st.binary(max_size=4096))
    def one(payload: bytes) -> None:
        run_one(target, target.key_for(AGENT), payload, out, drops)

    one()
    _assert_clean(out, drops, name)


@pytest.mark.parametrize("name", [n for n in sorted(TARGETS) if not n.startswith("radio/")])
@pytest.mark.parametrize("depth", [1_000, 3_500])  # under every kind's payload cap
def test_deeply_nested_unknown_field_is_a_counted_reject(name: str, depth: int) -> None:
    """Regression (found by this suite): msgspec skips an unknown field recursively, so a few
    kB of nested arrays raised RecursionError out of decode_ingress; the agent link let it out
    of poll() and the station's trajectory ingress out of step(). Now: undecodable."""
    target = TARGETS[name]
    doc = {**msgspec.msgpack.decode(target.seeds[0]), "deep": None}
    payload = msgspec.msgpack.encode(doc)[:-1] + deep(depth)  # the last value (nil) becomes the nesting
    with pytest.raises(BadMessage) as e:
        target.decode(target.key_for(AGENT), payload)
    assert e.value.reason == codec.UNDECODABLE


def test_the_fixup_reaches_the_radio_parser() -> None:
    """A resealed mutated body passes the CRC: the body parser itself is what gets fuzzed."""
    body = TARGETS["radio/compact_report"].seeds[0]
    mutated = reseal_radio_body(body[:5] + b"\xff" + body[6:])
    with pytest.raises(BadMessage) as e:
        CompactReport.decode(mutated)
    assert "crc" not in e.value.detail
    with pytest.raises(BadMessage, match="crc"):
        CompactReport.decode(body[:5] + b"\xff" + body[6:])


# -- the handlers, without a network (fast: many payloads per second) ----------------------

def _decoder_rejects(target: Target, batch: list[tuple[str, bytes]]) -> Counter[str]:
    c: Counter[str] = Counter()
    for key, payload in batch:
        try:
            target.decode(key, payload)
        except BadMessage as e:
            c[e.reason] += 1
    return c


def _delta(after: dict[str, int], before: dict[str, int], where: str) -> Counter[str]:
    return Counter({k.split("/", 1)[1]: v - before.get(k, 0) for k, v in after.items()
                    if k.startswith(where + "/") and v - before.get(k, 0)})


@pytest.fixture
def fake_station(seeded_bank: Path) -> tuple[Station, FakeTransport]:
    t = FakeTransport()
    return Station(StationConfig(bank_dir=str(seeded_bank), round_timeout_s=0.0), t, ManualClock()), t  # type: ignore[arg-type]


def _push_fuzzed(station: Station, target, inbox, kind: str, rng: random.Random, n: int) -> tuple[list, Counter]:
    """n mutated payloads (30 % under a fuzzed key) into one station inbox, one step; (payloads, drops by reason)."""
    payloads = [(fuzz_key(rng, target) if rng.random() < 0.3 else target.key_for(AGENT), mutate(rng, target, POOL))
                for _ in range(n)]
    before = station.drops.snapshot()
    for key, p in payloads:
        inbox.push(key, p)
    station.step()
    return payloads, _delta(station.drops.snapshot(), before, kind)


def test_station_ingress_counts_every_fuzzed_report_and_keeps_planning(fake_station) -> None:
    station, t = fake_station
    target = TARGETS["station/report"]

    @handler
    @given(rng=st.randoms(use_true_random=False), n=st.integers(1, 20))
    def batch(rng: random.Random, n: int) -> None:
        payloads, got = _push_fuzzed(station, target, station.reports_in, "report", rng, n)
        assert got == _decoder_rejects(target, payloads), "each reject counted once, by the decoder's reason"

    batch()
    d = station.drops.snapshot()
    assert not [k for k in d if k.startswith(("loop/", "round/", "episode/")) or k.endswith("/ingest_error")], d
    # still planning: a valid report from a fresh agent gets its signed assignment
    rep = msgspec.structs.replace(example_messages()["report"], agent_id="sw1-00777", sender="sw1-00777", sent_s=9e5)
    t.puts.clear()
    station.reports_in.push(keys.agent_report("sw1-00777"), codec.encode(rep))
    assert wait_until(lambda: any(k == keys.agent_assignment("sw1-00777") for k, _ in t.puts), 10.0, poll=station.step)


def test_station_ingress_counts_every_fuzzed_trajectory(fake_station) -> None:
    station, _ = fake_station
    target = TARGETS["station/trajectory"]

    @handler
    @given(rng=st.randoms(use_true_random=False), n=st.integers(1, 20))
    def batch(rng: random.Random, n: int) -> None:
        payloads, got = _push_fuzzed(station, target, station.traj_in, "trajectory", rng, n)
        want = _decoder_rejects(target, payloads)
        # no agent is known, so what decodes is refused too: 100 % of the payloads counted
        assert got - Counter({codec.UNKNOWN_AGENT: got[codec.UNKNOWN_AGENT]}) == want
        assert sum(got.values()) == n

    batch()
    assert not [k for k in station.drops.snapshot() if k.startswith(("loop/", "episode/"))]


@pytest.mark.parametrize("name", ["station/report_batch", "station/status_batch"])
def test_station_ingress_counts_every_fuzzed_batch_whole_or_item_by_item(name: str, fake_station) -> None:
    station, _ = fake_station
    target = TARGETS[name]
    inbox, whole, item = ((station.report_batches_in, "report_batch", "report") if name == "station/report_batch"
                          else (station.status_batches_in, "status_batch", "agent_status"))

    @handler
    @given(rng=st.randoms(use_true_random=False), n=st.integers(1, 10))
    def run(rng: random.Random, n: int) -> None:
        payloads = [(fuzz_key(rng, target) if rng.random() < 0.3 else target.key_for(AGENT), mutate(rng, target, POOL))
                    for _ in range(n)]
        want_whole, want_items = Counter(), Counter()
        for key, p in payloads:
            try:
                b = target.decode(key, p)
            except BadMessage as e:
                want_whole[e.reason] += 1
                continue
            host = keys.chunk(key, keys.HOST_ID_CHUNK)
            got = batches.unpack_reports(p, host) if whole == "report_batch" else batches.unpack_statuses(p, host)
            want_items.update(r for r, _ in got.refused)
            assert b is got.batch or b == got.batch
        before = station.drops.snapshot()
        for key, p in payloads:
            inbox.push(key, p)
        station.step()
        after = station.drops.snapshot()
        assert _delta(after, before, whole) == want_whole, "a batch refused whole is counted once, by its reason"
        got_items = _delta(after, before, item)
        # fusion may refuse a patch the checks let through (a malformed raster): "bad_array" on top
        extra = got_items - want_items
        assert set(extra) <= {"bad_array"} and not (want_items - got_items), (got_items, want_items)

    run()
    assert not [k for k in station.drops.snapshot() if k.startswith(("loop/", "round/")) or k.endswith("/ingest_error")]


def test_agent_link_counts_every_fuzzed_assignment_batch(station_signer, trust) -> None:
    t = FakeTransport()
    ids, groups = [AGENT, "sw1-00002"], [Group.SMALL, Group.MEDIUM]
    store = PolicyStore(trust=trust)
    rt = AgentRuntime(ids, groups, SimulatedVehicleArray.from_groups(groups, np.zeros((2, 2))), NullFireSensor(),
                      NullEnvironmentSensor(), store, np.random.default_rng(0))
    link = AgentLink(t, rt, store, id_prefix="sw1")  # type: ignore[arg-type]
    target = TARGETS["agent/assignment_batch"]

    @handler
    @given(rng=st.randoms(use_true_random=False), n=st.integers(1, 8))
    def run(rng: random.Random, n: int) -> None:
        payloads = [_maybe_signed(rng, target, mutate(rng, target, POOL), station_signer) for _ in range(n)]
        verified = items = 0
        for p in payloads:
            try:
                b = batches.decode_assignment_batch(p, link.host_id)
                trust.verify(b)
            except (BadMessage, SignatureRejected):
                continue
            verified += 1
            items += len(b.assignments)
        before, got0 = link.drops.snapshot(), link.assignments_received
        for p in payloads:
            link.assignment_batches_in.push(keys.host_assignments(link.host_id), p)
        link.poll()
        after = link.drops.snapshot()
        assert sum(_delta(after, before, "assignment_batch").values()) + verified == n
        # every item of a verified batch is obeyed or counted (wrong host, replay, bounds, ...)
        assert sum(_delta(after, before, "assignment").values()) + link.assignments_received - got0 == items

    run()


@pytest.fixture
def fake_link(trust) -> tuple[AgentLink, FakeTransport]:
    t = FakeTransport()
    ids, groups = [AGENT, "sw1-00002"], [Group.SMALL, Group.MEDIUM]
    store = PolicyStore(trust=trust)
    rt = AgentRuntime(ids, groups, SimulatedVehicleArray.from_groups(groups, np.zeros((2, 2))), NullFireSensor(),
                      NullEnvironmentSensor(), store, np.random.default_rng(0))
    return AgentLink(t, rt, store, id_prefix="sw1-"), t  # type: ignore[arg-type]


def _maybe_signed(rng: random.Random, target: Target, payload: bytes, signer) -> bytes:
    """Half of the payloads that decode are re-signed by the station: the handler behind the
    signature check (replay rules, the runtime, the policy store) gets fuzzed too."""
    try:
        msg = codec.decode(payload)
    except BadMessage:
        return payload
    if not isinstance(msg, target.kind) or rng.random() < 0.5:
        return payload
    if target.name == "agent/policy_blob":  # a genuine manifest over fuzzed bytes reaches ONNX Runtime
        m = msgspec.structs.replace(msg.manifest, sha256=__import__("hashlib").sha256(msg.onnx).hexdigest(),
                                    size_bytes=len(msg.onnx), obs_dim=38, n_actions=18, obs_layout_version=1,
                                    action_layout_version=1)
        return codec.encode(msgspec.structs.replace(msg, manifest=signer.sign(m)))
    try:
        return codec.encode(signer.sign(msg))
    except (TypeError, ValueError):
        return payload


@pytest.mark.parametrize("name", ["agent/assignment", "agent/command", "agent/station_status",
                                  "agent/policy_announcement", "agent/detector_announcement", "agent/policy_blob"])
def test_agent_link_counts_every_fuzzed_payload_and_keeps_working(name: str, fake_link, station_signer, trust) -> None:
    link, t = fake_link
    target = TARGETS[name]
    where = name.split("/", 1)[1]
    inbox = {"agent/assignment": link.assignments_in, "agent/command": link.commands_in,
             "agent/station_status": link.station_in, "agent/policy_announcement": link.policy_in,
             "agent/detector_announcement": link.detector_in}.get(name)
    if name == "agent/detector_announcement":
        where = "detector_announcement"
    seen = {"accepted": 0}

    def accepted_before() -> int:
        return link.assignments_received + link.commands_received + len(link.store.versions())

    @handler
    @given(rng=st.randoms(use_true_random=False), n=st.integers(1, 8))
    def batch(rng: random.Random, n: int) -> None:
        payloads = []
        for _ in range(n):
            key = fuzz_key(rng, target) if rng.random() < 0.3 else target.key_for(rng.choice([AGENT, "sw1-00002"]))
            payloads.append((key, _maybe_signed(rng, target, mutate(rng, target, POOL), station_signer)))
        before, acc0 = link.drops.snapshot(), accepted_before()
        verified = 0
        for key, p in payloads:
            try:
                msg = target.decode(key, p)
                trust.verify(msg.manifest if name == "agent/policy_blob" else msg)  # a blob's manifest is signed
                verified += 1
            except (BadMessage, SignatureRejected):
                pass
        if inbox is not None:
            for key, p in payloads:
                inbox.push(key, p)
            link.poll()
        else:
            t.replies = payloads
            link.fetch(keys.ALL_POLICY_LATEST)
        drops = sum(_delta(link.drops.snapshot(), before, where).values())
        assert all(k.split("/")[0] in (where, "policy_blob") for k in link.drops.snapshot()), link.drops.snapshot()
        if name in ("agent/assignment", "agent/command", "agent/policy_blob"):
            # every payload ends obeyed/installed or counted (signature, replay, unknown agent, ONNX)
            assert drops + (accepted_before() - acc0) == n
        else:
            assert drops == n - verified
        seen["accepted"] += verified

    batch()
    # still working: a valid signed assignment with a newer round is obeyed
    msg = msgspec.structs.replace(example_messages()["assignment"], round_s=1e9)
    link.assignments_in.push(keys.agent_assignment(AGENT), codec.encode(station_signer.sign(msg)))
    n0 = link.assignments_received
    link.poll()
    assert link.assignments_received == n0 + 1


# -- the radio bridge ----------------------------------------------------------------------

class _NullLink:
    def recv(self, n: int | None = None) -> bytes:
        return b""

    def write(self, buf: bytes) -> None:
        pass


def test_radio_bridge_accounts_for_every_frame_it_parses() -> None:
    from pymavlink.dialects.v20 import ardupilotmega as apm

    t = FakeTransport()
    clock = ManualClock()
    bridge = RadioBridge(t, RadioBridgeConfig(heartbeat_period_s=0), clock=clock, link=_NullLink())  # type: ignore[arg-type]
    mav = apm.MAVLink(None, srcSystem=1, srcComponent=191)
    body_target, chunk_target = TARGETS["radio/compact_report"], TARGETS["radio/chunk"]
    outcomes: Counter[str] = Counter()
    inner = bridge.handle_message

    def classified(m) -> int:
        """Each parsed message ends as exactly one of: a counted drop, a published report, a
        chunk held for reassembly, or a frame that is not ours (the vehicle's telemetry)."""
        st0 = (bridge.drops.total, bridge.stats.reports_published, bridge.stats.tunnel_frames, bridge.stats.frames_in)
        n = inner(m)
        d_drop, d_pub, d_tun, d_frame = (x - y for x, y in zip(
            (bridge.drops.total, bridge.stats.reports_published, bridge.stats.tunnel_frames, bridge.stats.frames_in), st0))
        assert d_drop + d_pub <= 1 and d_pub == n
        if d_drop:
            outcomes["dropped"] += 1
        elif d_pub:
            outcomes["published"] += 1
        elif d_tun:
            outcomes["held"] += 1  # part of a multi-chunk message (expired later: counted as partial)
        else:
            assert d_frame == 1 and m.get_type() != "BAD_DATA", "a bad frame must be counted"
            outcomes["not_ours"] += 1
        return n

    bridge.handle_message = classified  # type: ignore[method-assign]

    def frame(rng: random.Random) -> bytes:
        if rng.random() < 0.5:  # a mutated body in one valid chunk in a valid frame
            chunk = chunk_body(mutate(rng, body_target, POOL)[:121], agent_tag(AGENT), rng.randrange(65536))[0]
        else:
            chunk = mutate(rng, chunk_target, POOL)[:128]
        f = apm.MAVLink_tunnel_message(250, 190, FIREFLEET_TUNNEL_PAYLOAD_TYPE, len(chunk),
                                       chunk + bytes(128 - len(chunk))).pack(mav)
        return mutate(rng, Target("radio/frame", bytes, lambda k, p: p, lambda a: "", [f]), [f]) \
            if rng.random() < 0.3 else f

    @handler
    @given(rng=st.randoms(use_true_random=False), n=st.integers(1, 10))
    def batch(rng: random.Random, n: int) -> None:
        for _ in range(n):
            bridge.feed(frame(rng))
        clock.advance(60.0)  # past the reassembly timeout: held chunks are given up and counted
        bridge.poll_once()
        assert len(bridge.reassembler) == 0

    batch()
    assert outcomes["dropped"] > 0 and outcomes["published"] > 0, outcomes
    for k, p in t.puts:  # what the bridge published is exactly what the station accepts
        codec.decode_ingress(p, SensorReport, sender_in_key=keys.chunk(k, keys.AGENT_ID_CHUNK))


# -- over real Zenoh (the wire path; few payloads) -----------------------------------------

@pytest.mark.timeout(120)
def test_fuzzed_payloads_over_zenoh_are_counted_and_services_keep_serving(zenoh_pair, seeded_bank: Path, trust) -> None:
    st_t, ag_t = zenoh_pair
    station = Station(StationConfig(bank_dir=str(seeded_bank), round_timeout_s=0.5), st_t, ManualClock())
    stop = threading.Event()
    th = threading.Thread(target=station.run, args=(stop,), daemon=True)
    th.start()
    try:
        ids, groups = ["zf-00001", "zf-00002"], [Group.SMALL, Group.LARGE]
        store = PolicyStore(trust=trust)
        rt = AgentRuntime(ids, groups, SimulatedVehicleArray.from_groups(groups, np.array([[0.0, 0.0], [50.0, 0.0]])),
                          NullFireSensor(), NullEnvironmentSensor(), store, np.random.default_rng(0))
        link = AgentLink(ag_t, rt, store, id_prefix="zf-")
        rng = random.Random(8)
        want_station: Counter[str] = Counter()
        want_agent = 0
        rep_t, traj_t, asg_t = TARGETS["station/report"], TARGETS["station/trajectory"], TARGETS["agent/assignment"]
        for _ in range(60):
            # on a real agent's keys, so the ids in the key are valid (Zenoh takes them)
            p = mutate(rng, rep_t, POOL, rng.choice([m for m in MUTATORS if m != "valid"]))
            key = keys.agent_report("zf-00001")
            try:
                rep_t.decode(key, p)
            except BadMessage as e:
                want_station["report/" + e.reason] += 1
            ag_t.put(key, p, keys.QOS_REPORT)
            q = mutate(rng, traj_t, POOL, rng.choice([m for m in MUTATORS if m != "valid"]))
            tkey = keys.agent_trajectory("zf-00002", 0, 0)
            try:
                traj_t.decode(tkey, q)
            except BadMessage as e:
                want_station["trajectory/" + e.reason] += 1
            ag_t.put(tkey, q, keys.QOS_TRAJECTORY)
            a = mutate(rng, asg_t, POOL, rng.choice([m for m in MUTATORS if m != "valid"]))
            st_t.put(keys.agent_assignment("zf-00001"), a, keys.QOS_ASSIGNMENT)  # unsigned: all refused
            want_agent += 1

        def station_counted() -> bool:
            d = station.drops.snapshot()
            return all(d.get(k, 0) >= v for k, v in want_station.items())

        assert wait_until(station_counted, 20.0)
        assert wait_until(lambda: link.drops.total >= want_agent, 20.0, poll=link.poll)
        assert link.assignments_received == 0
        assert not [k for k in station.drops.snapshot() if k.startswith(("loop/", "round/"))]
        # both still serve: policies come, a real report gets a real assignment
        # a fetch under load can miss a reply's timeout: fetch again until all six are held
        assert wait_until(lambda: link.fetch_all_latest() >= 0 and len(store.versions()) == 6, 30.0)
        link.send_reports(1e6)
        assert wait_until(lambda: link.assignments_received >= 2, 15.0, poll=link.poll)
    finally:
        stop.set()
        th.join(timeout=10)


def test_fuzz_profile_is_ci_sized() -> None:
    """The CI run stays a few thousand examples: 19 decoders x (mutations + random bytes)
    (14, then item 4's four world decoders and item 5's sensed patch)."""
    assert 19 * (FUZZ_EXAMPLES + max(50, FUZZ_EXAMPLES // 3)) <= 20_000 or os.environ.get("FIREFLEET_FUZZ_EXAMPLES")
    assert len(TARGETS) == 19 and REASONS >= {"undecodable", "bad_body", "bad_chunk", "duplicate"}
    assert {AgentCommand, Assignment, TrajectoryBatch, SensorReport, ReportBatch, StatusBatch,
            AssignmentBatch} <= {t.kind for t in TARGETS.values()}


def test_an_assignment_with_a_nan_round_or_negative_staged_version_is_refused() -> None:
    import msgspec as _msgspec

    from shared import codec as _codec
    from shared.errors import BadMessage as _Bad
    from shared.testing import example_messages as _examples

    a = _examples()["assignment"]
    for bad in (_msgspec.structs.replace(a, round_s=float("nan")), _msgspec.structs.replace(a, policy_version=-1)):
        with pytest.raises(_Bad) as e:
            _codec.decode_ingress(_codec.encode(bad), type(a), agent_in_key=a.agent_id)
        assert e.value.reason == _codec.BAD_VALUE
