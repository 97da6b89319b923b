"""Issue 8 items 3 and 4: only the station steers the fleet.

Signed artifacts (policies, detectors) and signed control (assignments, commands,
announcements, status) with the station's Ed25519 key; agents refuse what is unsigned,
tampered, signed by another key or replayed, keep what they have, and count the refusal.
The over-the-wire cases run on real Zenoh on 127.0.0.1.
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from edge_agent.perception.detector_store import DetectorStore
from edge_agent.perception.fire_detector import DetectorRejected
from edge_agent.policy.store import PolicyStore
from ground_station.config import StationConfig
from ground_station.phase2.bank import PolicyBank, parse_bank_key
from ground_station.station import Station
from shared import codec, keys, signing
from shared.activities import ActivityType
from shared.clock import ManualClock
from shared.detector import manifest_from_release
from shared.errors import ConfigError, PolicyRejected
from shared.groups import Group
from shared.messages import (
    AgentCommand,
    Assignment,
    CommandKind,
    DetectorBlob,
    PolicyAnnouncement,
    PolicyBlob,
    StationStatus,
    header,
)
from shared.signing import StationSigner, StationTrust
from shared.testing import example_activity, example_messages
from tests.conftest import wait_until
from tests.detector_fixtures import oracle_detector, release_manifest

ROOT = Path(__file__).resolve().parents[2]
G, A = Group.SMALL, ActivityType.FIGHT_EDGE


# -- the primitive ---------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["assignment", "agent_command", "policy_announcement", "detector_announcement",
                                  "station_status"])
def test_every_control_message_verifies_only_as_signed(kind: str, station_signer, trust) -> None:
    msg = station_signer.sign(example_messages()[kind])
    back = codec.decode(codec.encode(msg))  # what the agent verifies is what came off the wire
    trust.verify(back)
    field = {"assignment": "round_s", "agent_command": "seq", "policy_announcement": "sent_s",
             "detector_announcement": "sent_s", "station_status": "known_agents"}[kind]
    tampered = msgspec.structs.replace(back, **{field: getattr(back, field) + 1})
    with pytest.raises(signing.SignatureRejected, match=signing.BAD_SIGNATURE):
        trust.verify(tampered)
    with pytest.raises(signing.SignatureRejected, match=signing.UNSIGNED):
        trust.verify(msgspec.structs.replace(back, signature=""))
    with pytest.raises(signing.SignatureRejected, match=signing.BAD_SIGNATURE):
        trust.verify(StationSigner.generate().sign(example_messages()[kind]))  # another key
    with pytest.raises(signing.SignatureRejected, match=signing.NO_KEY):
        signing.NO_TRUST.verify(msg)


def test_a_signature_is_bound_to_its_message_type(station_signer, trust) -> None:
    m = station_signer.sign(example_messages()["policy_announcement"].manifest)
    trust.verify(m)
    # the manifest's signature pasted into an announcement does not make the announcement signed
    ann = msgspec.structs.replace(example_messages()["policy_announcement"], manifest=m, signature=m.signature)
    with pytest.raises(signing.SignatureRejected, match=signing.BAD_SIGNATURE):
        trust.verify(ann)


def test_public_keys_load_from_hex_or_file_and_garbage_is_a_config_error(tmp_path: Path, station_signer) -> None:
    pub = tmp_path / "station.pub"
    pub.write_text(station_signer.public_hex + "\n")
    for spec in (station_signer.public_hex, str(pub), [str(pub), StationSigner.generate().public_hex]):
        StationTrust.parse(spec).verify(station_signer.sign(example_messages()["assignment"]))
    with pytest.raises(ConfigError, match="nope"):
        StationTrust.parse(str(tmp_path / "nope"))
    (tmp_path / "bad.pub").write_text("not a key")
    with pytest.raises(ConfigError, match="bad.pub"):
        StationTrust.parse(str(tmp_path / "bad.pub"))


# -- policies --------------------------------------------------------------------------------
def _blob(bank_dir: Path, signer: StationSigner | None, **manifest_over) -> PolicyBlob:
    entry = PolicyBank(bank_dir).latest(G, A)
    m = msgspec.structs.replace(entry.manifest, **manifest_over)
    if signer is not None:
        m = signer.sign(m)
    return PolicyBlob(**header("gs1", 0, 0.0), manifest=m, onnx=entry.onnx)


def test_policy_store_refuses_unsigned_tampered_wrong_key_and_replayed(seeded_bank, station_signer, trust,
                                                                       tmp_path) -> None:
    store = PolicyStore(tmp_path / "cache", trust=StationTrust(trust.keys, max_version_jump=10))
    assert store.install_blob(_blob(seeded_bank, station_signer, version=5))
    assert not store.install_blob(_blob(seeded_bank, station_signer, version=5))  # the same again: a no-op
    assert store.refused == {}
    cases = [
        (_blob(seeded_bank, None, version=6), signing.UNSIGNED),
        (_blob(seeded_bank, StationSigner.generate(), version=6), signing.BAD_SIGNATURE),
        (msgspec.structs.replace(_blob(seeded_bank, station_signer, version=6), onnx=b"\x08" * 100), "sha256"),
        (_blob(seeded_bank, station_signer, version=4), signing.REPLAYED),
        (_blob(seeded_bank, station_signer, version=5, sha256="0" * 64), signing.REPLAYED),  # another "v5"
        (_blob(seeded_bank, station_signer, version=16), signing.IMPLAUSIBLE_VERSION),
    ]
    signed_v6 = _blob(seeded_bank, station_signer, version=6)
    cases.append((msgspec.structs.replace(signed_v6, manifest=msgspec.structs.replace(signed_v6.manifest, version=7)),
                  signing.BAD_SIGNATURE))  # a signed manifest whose version was raised
    for blob, reason in cases:
        with pytest.raises(PolicyRejected) as e:
            store.install_blob(blob)
        assert e.value.reason == reason
        assert store.version(G, A) == 5  # it keeps flying what it has
    assert sum(store.refused.values()) == len(cases) == store.rejected
    assert store.install_blob(_blob(seeded_bank, station_signer, version=15))  # within the jump
    # the signed cache is used again at the next start; a cache entry whose signature fails is not
    assert PolicyStore(tmp_path / "cache", trust=trust).version(G, A) == 15
    man = next((tmp_path / "cache").glob("*.manifest.json"))
    raw = msgspec.json.decode(man.read_bytes())
    man.write_bytes(msgspec.json.encode({**raw, "version": 16}))
    assert PolicyStore(tmp_path / "cache", trust=trust).version(G, A) == 0


def test_a_store_without_a_key_installs_nothing_from_the_network(seeded_bank, station_signer) -> None:
    store = PolicyStore()
    with pytest.raises(PolicyRejected, match=signing.NO_KEY):
        store.install_blob(_blob(seeded_bank, station_signer))
    assert store.versions() == {} and store.refused == {signing.NO_KEY: 1}


# -- detectors -------------------------------------------------------------------------------
def _detector_blob(version: int, signer: StationSigner | None, onnx: bytes) -> DetectorBlob:
    m = manifest_from_release(release_manifest(onnx, version))
    return DetectorBlob(**header("gs1", 0, 0.0), manifest=signer.sign(m) if signer else m, onnx=onnx)


def test_detector_store_refuses_unsigned_wrong_key_replayed_and_implausible(station_signer, trust) -> None:
    onnx = oracle_detector()
    store = DetectorStore(trust=StationTrust(trust.keys, max_version_jump=100))
    assert store.install_blob(_detector_blob(3, station_signer, onnx))
    assert not store.install_blob(_detector_blob(3, station_signer, onnx))
    for blob, reason in [(_detector_blob(4, None, onnx), signing.UNSIGNED),
                         (_detector_blob(4, StationSigner.generate(), onnx), signing.BAD_SIGNATURE),
                         (_detector_blob(2, station_signer, onnx), signing.REPLAYED),
                         (_detector_blob(104, station_signer, onnx), signing.IMPLAUSIBLE_VERSION)]:
        with pytest.raises(DetectorRejected) as e:
            store.install_blob(blob)
        assert e.value.reason == reason and store.version == 3
    assert sum(store.refused.values()) == 4
    with pytest.raises(DetectorRejected, match=signing.NO_KEY):
        DetectorStore().install_blob(_detector_blob(1, station_signer, onnx))


# -- keys on disk ----------------------------------------------------------------------------
def test_keygen_writes_a_private_key_only_its_owner_reads_and_never_overwrites(tmp_path: Path) -> None:
    out = tmp_path / "keys"
    r = subprocess.run([sys.executable, "-m", "firefleet", "ground", "keygen", "--out", str(out)], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(os.stat(out / "station.key").st_mode) == 0o600
    signer = StationSigner.from_file(out / "station.key")
    assert (out / "station.pub").read_text().strip() == signer.public_hex
    r = subprocess.run([sys.executable, "-m", "firefleet", "ground", "keygen", "--out", str(out)], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "refusing to overwrite" in r.stderr and "Traceback" not in r.stderr
    assert StationSigner.from_file(out / "station.key").public_hex == signer.public_hex


def test_a_station_without_a_configured_key_makes_one_in_its_bank_and_keeps_it(zenoh_pair, tmp_path,
                                                                               _seeded_bank_template) -> None:
    import shutil

    bank = tmp_path / "bank"
    shutil.copytree(_seeded_bank_template, bank, ignore=shutil.ignore_patterns("keys"))
    st_t, _ = zenoh_pair
    first = Station(StationConfig(bank_dir=str(bank)), st_t, ManualClock())
    assert stat.S_IMODE(os.stat(bank / "keys" / "station.key").st_mode) == 0o600
    assert (bank / "keys" / "station.pub").read_text().strip() == first.signer.public_hex
    assert signing.load_or_create_signer(bank / "keys").public_hex == first.signer.public_hex


@pytest.mark.timeout(120)
def test_the_stations_signed_blob_cache_is_bounded_and_an_evicted_version_is_served_again(
        zenoh_pair, seeded_bank, trust, monkeypatch) -> None:
    """A long run trains many versions; the station keeps only the most recently asked-for
    signed blobs built (it held every version before) and rebuilds an evicted one, equal to the first."""
    import ground_station.station as station_mod

    monkeypatch.setattr(station_mod, "_SERVED_CACHE_ENTRIES", 2)
    st_t, _ = zenoh_pair
    station = Station(StationConfig(bank_dir=str(seeded_bank)), st_t, ManualClock())
    try:
        _check_bounded_blob_cache(station, trust)
    finally:
        station.close()


def _check_bounded_blob_cache(station: Station, trust: StationTrust) -> None:
    line = next(iter(station.bank.versions()))
    group, activity = parse_bank_key(line)
    source = station.bank.served(group, activity)
    versions = [source.manifest.version] + [station.bank.adopt(group, activity, source, "test").version
                                            for _ in range(3)]

    def fetch(version: int) -> PolicyBlob:
        [(key, payload)] = station._serve_policy(keys.policy_blob(group, activity, version), "")
        assert key == keys.policy_blob(group, activity, version)
        blob = codec.decode(payload)
        trust.verify(blob.manifest)
        assert blob.manifest.version == version and blob.onnx == source.onnx
        return blob

    first = fetch(versions[0])
    for v in versions[1:]:
        fetch(v)
    assert len(station._blob_cache) == 2 and len(station._signed_manifests) == 2
    assert station._blob_cache.evicted == 2
    assert fetch(versions[0]).manifest == first.manifest  # rebuilt after eviction, the same signed manifest


# -- over Zenoh: a rogue peer on the network ----------------------------------------------------
@pytest.fixture
def fleet(station_and_agent):
    station, link, st_t, _ = station_and_agent
    return station, link, st_t


@pytest.mark.timeout(120)
def test_a_rogue_policy_v9999_is_refused_and_the_fleet_keeps_the_stations(fleet) -> None:
    station, link, st_t = fleet
    link.fetch_all_latest()
    assert link.store.versions() == {k: 1 for k in station.bank.versions()}
    # the rogue serves a v9999 whose sha256 matches its own manifest, signed with its own key
    rogue = StationSigner.generate()
    entry = station.bank.latest(G, A)
    m9999 = rogue.sign(msgspec.structs.replace(entry.manifest, version=9999, parent_version=1))
    blob = PolicyBlob(**header("gs1", 0, 0.0), manifest=m9999, onnx=entry.onnx)
    st_t.queryable(keys.policy_blob(G, A, 9999), lambda k, p: [(keys.policy_blob(G, A, 9999), codec.encode(blob))])
    for ann in (PolicyAnnouncement(**header("gs1", 99, 0.0), manifest=m9999),  # unsigned
                rogue.sign(PolicyAnnouncement(**header("gs1", 99, 0.0), manifest=m9999))):  # wrong key
        st_t.put(keys.policy_latest(G, A), codec.encode(ann), keys.QOS_POLICY)
    assert wait_until(lambda: link.drops.snapshot().get("policy_announcement/unsigned") == 1
                      and link.drops.snapshot().get("policy_announcement/bad_signature") == 1, 10.0, poll=link.poll)
    assert link.drops.snapshot().get("policy_blob/bad_signature") is None  # refused announcements fetch nothing
    assert link.fetch(keys.policy_blob(G, A, 9999)) == 0  # fetched anyway: the blob's signature fails too
    assert link.drops.snapshot().get("policy_blob/bad_signature") == 1
    assert link.store.version(G, A) == 1 and link.store.refused == {"bad_signature": 1}


@pytest.mark.timeout(120)
def test_spoofed_and_replayed_control_is_refused_and_counted(fleet) -> None:
    station, link, st_t = fleet
    rt = link.rt
    # the station's signed status has arrived: the agent's subscriptions are routed (a put
    # before that could be lost, and a lost message proves nothing)
    assert wait_until(lambda: link.latest_station is not None, 10.0, poll=link.poll)
    rogue = StationSigner.generate()
    land = AgentCommand(**header("gs1", 10**18, 0.0), agent_id="ag-00001", command=CommandKind.LAND, reason="rogue")
    st_t.put(keys.agent_command("ag-00001"), codec.encode(land), keys.QOS_COMMAND)
    st_t.put(keys.agent_command("ag-00001"), codec.encode(rogue.sign(land)), keys.QOS_COMMAND)
    far = Assignment(**header("gs1", 1, 0.0), agent_id="ag-00001", round_s=0.0, activities=[
        msgspec.structs.replace(example_activity(), target_east_m=20_000.0)])
    st_t.put(keys.agent_assignment("ag-00001"), codec.encode(far), keys.QOS_ASSIGNMENT)
    st_t.put(keys.agent_assignment("ag-00001"), codec.encode(rogue.sign(far)), keys.QOS_ASSIGNMENT)
    fake = StationStatus(**header("gs1", 1, 0.0), station_id="gs1", round_s=0.0, known_agents=0, episodes_trained=[0, 1, 2],
                         policy_versions={}, drops={}, assignments_sent=0, assignment_violations=0, agents_on_latest_policy=0)
    st_t.put(keys.station_status("gs9"), codec.encode(fake), keys.QOS_STATUS)
    want = {"command/unsigned": 1, "command/bad_signature": 1, "assignment/unsigned": 1, "assignment/bad_signature": 1,
            "station_status/unsigned": 1}
    assert wait_until(lambda: all(link.drops.snapshot().get(k) == v for k, v in want.items()), 10.0, poll=link.poll)
    assert link.commands_received == 0 and link.assignments_received == 0
    assert link.latest_station is None or 2 not in link.latest_station.episodes_trained
    rt.decide(0.0)
    assert rt.state_of(0) != "failsafe" and not rt.has_activity[0]

    # the station's own command is obeyed once; the same bytes again are a replay
    cmd = station.send_command("ag-00001", CommandKind.HOLD, "smoke")
    assert wait_until(lambda: link.commands_received == 1, 10.0, poll=link.poll)
    st_t.put(keys.agent_command("ag-00001"), codec.encode(cmd), keys.QOS_COMMAND)
    assert wait_until(lambda: link.drops.snapshot().get("command/replayed") == 1, 10.0, poll=link.poll)
    assert link.commands_received == 1
    resume = station.send_command("ag-00001", CommandKind.RESUME)
    assert resume.seq > cmd.seq
    assert wait_until(lambda: link.commands_received == 2, 10.0, poll=link.poll)

    # real rounds: assignments are signed and obeyed; an older round replayed is refused
    link.send_reports(15.0)
    assert wait_until(lambda: link.assignments_received >= 2, 10.0, poll=link.poll)
    old = station.signer.sign(msgspec.structs.replace(far, round_s=0.0, sender="gs1"))
    st_t.put(keys.agent_assignment("ag-00001"), codec.encode(old), keys.QOS_ASSIGNMENT)
    assert wait_until(lambda: link.drops.snapshot().get("assignment/replayed") == 1, 10.0, poll=link.poll)
    assert rt.last_round_s[0] == 15.0 and not np.any(rt.target_en[:, 0] > 10_000.0)
    # and the station's signed status is taken
    assert wait_until(lambda: link.latest_station is not None and link.latest_station.round_s == 15.0, 10.0,
                      poll=link.poll)
