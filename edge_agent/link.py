"""The agent side of Zenoh: presence, reports, assignments, policies, trajectory uploads.

One `AgentLink` serves every agent of one runtime (one drone, or one swarm host). Inbound
payloads are queued by Zenoh threads and handled by `poll()` on the owner's loop, so the
runtime's arrays are only ever touched from one thread. Every inbound payload goes through
`shared.codec.decode_ingress`; a bad one is counted in `drops` and dropped.

The fire detector (schema 1.2) travels like a policy: with a `DetectorStore` (an agent
with a camera) the link fetches the latest release at start (`fetch_detector_latest`),
follows `detector/latest` announcements, and installs a newer blob only after every check
`FireDetector` applies; a rejected one is counted as "detector_blob/<reason>" and the
detector in use stays. Without a store (no camera) the link does not even subscribe.

Only the station steers (schema 1.3): assignments, operator commands, policy and
detector announcements and the station status must carry the station's Ed25519 signature
(`shared.signing`), verified with the keys of `trust` (default: the policy store's); the
rest is dropped and counted as "<kind>/<reason>" (no_key, unsigned, bad_signature). An
assignment for an older round than the agent's last one, or a command whose `seq` is not
above the last one obeyed, is a replay ("<kind>/replayed"). Policy and detector blobs are
verified by their stores (signature, version replay and jump).

Staged rollout: an assignment whose `policy_version` names a version newer than the one
installed puts that agent in the candidate's cohort; the link fetches that exact blob (signed,
newer than installed, as any policy) into the store's staged slot, and the runtime flies it
for the agents staged on it, the installed one for the rest.

Own presence (issue 10): one liveliness token per host process, `keys.host_alive(host_id)`,
never one per agent (every token slows each put of the session: docs/benchmarks.md,
"Presence"). The host id is `host_id`, else `id_prefix` (a swarm host), else the one agent's
id (a drone is a host of one); every report, upload and status names it, and the station
learns which agents a host carries from their reports (docs/reliability.md, "Presence").

Station presence: the link watches every station's liveliness token
(`keys.ALL_STATION_ALIVE`); `station_present` and `station_last_seen_s` (on the injected
clock, updated by `poll()`) feed the runtime's link-loss failsafe.

Crash and restart (schema 1.4, docs/reliability.md): the encoded trajectory uploads of each
episode are kept (`edge_agent.retention`, bounded) until a station status lists the episode
as trained or lost. On the first status after the station's liveliness returns, or from a
new station incarnation (`StationStatus.boot_id`), what is still unacknowledged is re-sent;
the station drops parts it already has.

Batched traffic (schema 1.8, issue 10 item 2, `shared.batch`): a host that speaks for other
agents than itself (a swarm host: its host id is not its one agent's id) sends each report
round as one `ReportBatch` on `keys.host_reports(host_id)`, and its status events coalesced:
`send_status` only notes the event, and the next `flush_statuses` (at the end of every `poll`,
before every report round and upload) sends one `StatusBatch` with the latest status of every
agent. The station answers with one `AssignmentBatch` per plan, signed once over all of it;
the link verifies that signature, then takes each assignment under the same per-agent replay
rule as a single. It batches only for a station whose status says it speaks schema
`BATCH_SINCE` or later (an older station gets singles) and keeps listening for singles. A drone
(a host of one) always speaks for itself with the single kinds.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import time
from pathlib import Path
from typing import TYPE_CHECKING

from edge_agent.policy.store import PolicyStore, atomic_write
from edge_agent.retention import RetentionConfig, TrajectoryRetention
from edge_agent.runtime import AgentRuntime
from shared import batch, codec, keys, limits
from shared.errors import BadMessage, PolicyRejected
from shared.messages import (
    BATCH_SINCE,
    AgentCommand,
    AgentStatus,
    Assignment,
    DetectorAnnouncement,
    DetectorBlob,
    PolicyAnnouncement,
    PolicyBlob,
    ReportBatch,
    StationStatus,
    StatusBatch,
    header,
)
from shared.clock import Clock
from shared.ids import check_id, hosted_by
from shared.signing import REPLAYED, SignatureRejected, StationTrust
from shared.transport import Inbox, ZenohTransport

if TYPE_CHECKING:
    from edge_agent.perception.detector_store import DetectorStore
    from edge_agent.radio import RadioFallback

log = logging.getLogger(__name__)


class AgentLink:
    def __init__(self, transport: ZenohTransport, runtime: AgentRuntime, store: PolicyStore,
                 id_prefix: str | None = None, fetch_timeout_s: float = 5.0, clock: Clock | None = None,
                 radio: "RadioFallback | None" = None, detectors: "DetectorStore | None" = None,
                 trust: StationTrust | None = None, retention: RetentionConfig | None = None,
                 command_seq_path: Path | None = None, host_id: str | None = None,
                 inbox_max_messages: int = limits.AGENT_INBOX_MAX_MESSAGES,
                 inbox_max_bytes: int = limits.AGENT_INBOX_MAX_BYTES) -> None:
        self.t = transport
        self.host_id = self._host_id(runtime, host_id, id_prefix)
        """This process's host id: its one liveliness token and the `host_id` of what it sends."""
        runtime.host_id = self.host_id
        self.trust = trust if trust is not None else store.trust
        """The station keys control messages must be signed with."""
        self.command_seq_path = command_seq_path
        """Where the last obeyed command seq per agent is kept, so that a restarted agent still
        refuses a replayed old command (None: memory only)."""
        self._last_command_seq: dict[str, int] = self._load_command_seq()
        self.clock = clock
        self.rt = runtime
        self.store = store
        self.fetch_timeout_s = fetch_timeout_s
        self.drops = codec.DropCounter()
        self.assignments_in = self._inbox("assignment", inbox_max_messages, inbox_max_bytes)
        self.policy_in = self._inbox("policy_announcement", inbox_max_messages, inbox_max_bytes)
        self.station_in = self._inbox("station_status", inbox_max_messages, inbox_max_bytes)
        self.commands_in = self._inbox("agent_command", inbox_max_messages, inbox_max_bytes)
        self.radio = radio
        self.detectors = detectors
        """The drone's fire detector (None: no camera, detector releases are ignored)."""
        self.detector_in = self._inbox("detector_announcement", inbox_max_messages, inbox_max_bytes)
        self._detector_refetch = False
        self._policy_refetch = False
        self._staged_tried: dict[tuple, float] = {}
        """Optional telemetry-radio fallback: reports go there while it says the link is down."""
        self.commands_received = 0
        self.latest_station: StationStatus | None = None
        self.retained = TrajectoryRetention(retention)
        """Sent trajectory uploads not yet acknowledged by the station (re-sent after its restart)."""
        self.station_boots: dict[str, str] = {}
        """station id -> the `boot_id` of its latest accepted status."""
        self.station_restarts = 0
        """New incarnations of a known station seen (its boot_id changed)."""
        self._resend_on_status = False
        self.assignments_received = 0
        self._status_seq = 0
        self.speaks_for_many = self.host_id not in runtime.ids
        """A host of other agents than itself (a swarm host): it batches for a station that takes
        batches. A drone (its host id is its agent id) always sends singles."""
        self._batch_seq = 0
        self._pending_events: list[str] = []
        """Status events noted since the last flush (a batching host coalesces them)."""
        self.status_events_coalesced = 0
        """Status events that went out inside another event's batch instead of on their own."""
        self.assignment_batches_in = self._inbox("assignment_batch", inbox_max_messages, inbox_max_bytes)
        # Presence changes arrive on Zenoh threads; poll() applies them on the owner's thread.
        self._presence_in: queue.SimpleQueue[tuple[str, bool]] = queue.SimpleQueue()
        self.stations_alive: set[str] = set()
        self.station_last_seen_s = float("-inf")
        """Clock time at which a station was last known present (-inf: never)."""
        if id_prefix is not None:
            transport.inbox(keys.assignments_with_prefix(id_prefix), self.assignments_in)
        else:
            for aid in runtime.ids:
                transport.inbox(keys.agent_assignment(aid), self.assignments_in)
        if id_prefix is not None:
            transport.inbox(keys.commands_with_prefix(id_prefix), self.commands_in)
        else:
            for aid in runtime.ids:
                transport.inbox(keys.agent_command(aid), self.commands_in)
        if self.speaks_for_many:
            transport.inbox(keys.host_assignments(self.host_id), self.assignment_batches_in)
        transport.inbox(keys.ALL_POLICY_LATEST, self.policy_in)
        transport.inbox(keys.ALL_STATION_STATUS, self.station_in)
        if detectors is not None and detectors.follows_station:
            transport.inbox(keys.detector_latest(), self.detector_in)
        transport.declare_alive(keys.host_alive(self.host_id))
        transport.watch_alive(keys.ALL_STATION_ALIVE, lambda key, alive: self._presence_in.put((key, alive)))

    def _inbox(self, kind: str, max_messages: int, max_bytes: int) -> Inbox:
        """A bounded inbox: the freshest samples win (a newer plan, status or command supersedes a
        queued one); every eviction is a counted "<kind>/inbox_full" drop."""
        return Inbox(max_messages, max_bytes, "drop_oldest",
                     on_drop=lambda key: self.drops.drop(kind, codec.INBOX_FULL, key))

    @staticmethod
    def _host_id(runtime: AgentRuntime, host_id: str | None, id_prefix: str | None) -> str:
        hid = host_id if host_id is not None else id_prefix if id_prefix is not None else (
            runtime.ids[0] if len(runtime.ids) == 1 else None)
        if hid is None:
            raise ValueError("an AgentLink for several agents needs host_id or id_prefix")
        check_id(hid, "host id")
        # The station drops reports whose host cannot speak for the agent (the ACL's rule).
        strays = [a for a in runtime.ids if not hosted_by(a, hid)]
        if strays:
            raise ValueError(f"host id {hid!r} is not a prefix of agent id(s) {strays[:3]}")
        return hid

    @property
    def station_present(self) -> bool:
        """True while at least one station's liveliness token is alive (as of the last poll)."""
        return bool(self.stations_alive)

    def _poll_presence(self) -> None:
        now = self.clock.now() if self.clock is not None else None
        was = self.station_present
        while True:
            try:
                key, alive = self._presence_in.get_nowait()
            except queue.Empty:
                break
            if alive:
                self.stations_alive.add(key)
            else:
                self.stations_alive.discard(key)
        if now is not None and (self.station_present or was):
            # Present now, or present until this poll saw it go: either way it was here until now.
            self.station_last_seen_s = now
        if self.station_present != was:
            log.log(logging.INFO if self.station_present else logging.WARNING, "station %s",
                    "present" if self.station_present else "lost")
            if self.station_present:
                # A station that (re)appears may serve a detector this agent has not heard
                # announced (it started first, or the link was down): ask once. The same holds
                # for policies announced while this agent could not hear them.
                self._detector_refetch = True
                self._policy_refetch = True
                # Uploads sent while it was away went nowhere; re-send once its status says
                # what it already has (a status also proves its subscribers are up).
                self._resend_on_status = True

    # -- inbound -----------------------------------------------------------------------------
    @property
    def batching(self) -> bool:
        """Whether this link sends batches now: it speaks for many and the station takes them."""
        st = self.latest_station
        return self.speaks_for_many and st is not None and tuple(st.schema) >= BATCH_SINCE

    def poll(self) -> None:
        self._poll_presence()
        for key, payload in self.assignments_in.drain():
            msg = self._addressed("assignment", key, payload, Assignment)
            if msg is not None:
                self._apply_assignment(msg)
        for key, payload in self.assignment_batches_in.drain():
            self._on_assignment_batch(payload)
        self._fetch_staged()
        for key, payload in self.commands_in.drain():
            self._on_command(key, payload)
        for key, payload in self.station_in.drain():
            st = self._signed_ingress("station_status", payload, StationStatus)
            if st is not None:
                self.latest_station = st
                self._on_station_status(st)
        for key, payload in self.policy_in.drain():
            ann = self._signed_ingress("policy_announcement", payload, PolicyAnnouncement)
            if ann is None:
                continue
            m = ann.manifest
            if self.store.version(m.group, m.activity_type) < m.version:
                self.fetch(keys.policy_blob(m.group, m.activity_type, m.version))
        if self._policy_refetch:
            self._policy_refetch = False
            self.fetch_all_latest()
        if self._detector_refetch:
            self._detector_refetch = False
            self.fetch_detector_latest()
        for key, payload in self.detector_in.drain():
            dann = self._signed_ingress("detector_announcement", payload, DetectorAnnouncement)
            if dann is None:
                continue
            if self.detectors is not None and self.detectors.follows_station and self.detectors.version < dann.manifest.version:
                self.fetch_detector(keys.detector_blob(dann.manifest.version))
        self.flush_statuses()  # what this pass installed or changed, in one batch

    def _apply_assignment(self, msg: Assignment) -> None:
        """A verified assignment (single, or out of a verified batch): the per-agent replay rule,
        then the runtime."""
        i = self.rt.index.get(msg.agent_id)
        if i is not None and msg.round_s < self.rt.last_round_s[i]:
            self.drops.drop("assignment", REPLAYED, f"round {msg.round_s} after {self.rt.last_round_s[i]}")
            return
        if not self.rt.on_assignment(msg):
            self.drops.drop("assignment", codec.UNKNOWN_AGENT, msg.agent_id)
            return
        self.assignments_received += 1

    def _on_assignment_batch(self, payload: bytes) -> None:
        """The station's batch for this host: refused whole ("assignment_batch/<reason>") unless it
        decodes, names this host and its one signature verifies; then item by item."""
        try:
            got = batch.unpack_assignments(payload, self.host_id, self.trust)
        except BadMessage as e:
            self.drops.drop("assignment_batch", e.reason, e.detail)
            return
        except SignatureRejected as e:
            self.drops.drop("assignment_batch", e.reason, str(e))
            return
        for reason, detail in got.refused:
            self.drops.drop("assignment", reason, detail)
        for msg in got.accepted:
            self._apply_assignment(msg)

    def _on_station_status(self, st: StationStatus) -> None:
        """Release acknowledged uploads; re-send the rest to a new or returning station."""
        self.retained.acknowledge([*st.episodes_trained, *st.episodes_lost])
        prev = self.station_boots.get(st.station_id)
        self.station_boots[st.station_id] = st.boot_id
        restarted = prev is not None and prev != st.boot_id
        if restarted:
            self.station_restarts += 1
            log.warning("station %s restarted (boot %s -> %s)", st.station_id, prev, st.boot_id)
        if restarted or self._resend_on_status:
            self._resend_on_status = False
            # A new or returning station knows this host by its token but not its agents:
            # their statuses tell it (before the uploads, whose episode waits for every agent).
            self.send_status("station")
            self.resend_unacknowledged()

    def usable_episode(self, episode: int) -> int:
        """`episode`, or the station's `next_episode` if the station already trained or gave up
        `episode` (a restarted agent or swarm counting from 0 again): never reuse a number."""
        st = self.latest_station
        if st is not None and (episode in st.episodes_trained or episode in st.episodes_lost
                               or episode < min(st.episodes_trained + st.episodes_lost, default=0)):
            return max(episode, st.next_episode)
        return episode

    def resend_unacknowledged(self) -> int:
        """Put every kept, unacknowledged upload again; returns how many."""
        self.flush_statuses()  # statuses first: they tell a new station whom the uploads are from
        uploads = self.retained.unacknowledged()
        for key, payload in uploads:
            self.t.put(key, payload, keys.QOS_TRAJECTORY)
        if uploads:
            self.retained.stats.resends += 1
            self.retained.stats.resent_batches += len(uploads)
            log.warning("re-sent %d trajectory uploads of episode(s) %s", len(uploads), self.retained.episodes)
        return len(uploads)

    def _signed_ingress(self, where: str, payload: bytes, kind: type, agent_in_key: str | None = None):
        """Decode a station message and verify its signature; None (counted) if either fails."""
        try:
            msg = codec.decode_ingress(payload, kind, agent_in_key=agent_in_key)
            self.trust.verify(msg)
        except BadMessage as e:
            self.drops.drop(where, e.reason, e.detail)
            return None
        except SignatureRejected as e:
            self.drops.drop(where, e.reason, str(e))
            return None
        return msg

    def _addressed(self, where: str, key: str, payload: bytes, kind: type):
        """Decode a signed message sent to one agent; None (counted) if bad, unsigned or addressed
        to another agent."""
        return self._signed_ingress(where, payload, kind, agent_in_key=keys.chunk(key, keys.AGENT_ID_CHUNK))

    def _load_command_seq(self) -> dict[str, int]:
        if self.command_seq_path is None:
            return {}
        try:
            raw = json.loads(self.command_seq_path.read_text())
            return {str(k): int(v) for k, v in raw.items()}
        except FileNotFoundError:
            return {}
        except (OSError, ValueError, TypeError, AttributeError) as e:
            log.warning("command seq file %s unreadable (%s): a replayed old command could be obeyed once",
                        self.command_seq_path, e)
            return {}

    def _save_command_seq(self) -> None:
        if self.command_seq_path is None:
            return
        try:
            self.command_seq_path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(self.command_seq_path, json.dumps(self._last_command_seq).encode())
        except OSError as e:  # the command is obeyed either way; only the replay guard across a restart is lost
            log.warning("cannot keep the command seq in %s: %s", self.command_seq_path, e)

    def _on_command(self, key: str, payload: bytes) -> None:
        msg = self._addressed("command", key, payload, AgentCommand)
        if msg is None:
            return
        i = self.rt.index.get(msg.agent_id)
        if i is None:
            self.drops.drop("command", codec.UNKNOWN_AGENT, msg.agent_id)
            return
        last = self._last_command_seq.get(msg.agent_id)
        if last is not None and msg.seq <= last:
            self.drops.drop("command", REPLAYED, f"seq {msg.seq} after {last}")
            return
        try:
            self.rt.apply_operator_command(i, msg.command.value)
        except ValueError as e:
            self.drops.drop("command", "bad_command", str(e))
            return
        self._last_command_seq[msg.agent_id] = msg.seq
        self._save_command_seq()
        self.commands_received += 1
        log.warning("operator command %s for %s (%s)", msg.command.value, msg.agent_id, msg.reason)
        self.send_status(f"command {msg.command.value}")

    def fetch(self, selector: str) -> int:
        """Query policy blobs and install the newer ones; returns how many were installed."""
        installed = 0
        for _, payload in self.t.get(selector, timeout_s=self.fetch_timeout_s):
            try:
                blob = codec.decode_ingress(payload, PolicyBlob)
            except BadMessage as e:
                self.drops.drop("policy_blob", e.reason, e.detail)
                continue
            try:
                if self.store.install_blob(blob):
                    installed += 1
                    self.send_status(f"policy {blob.manifest.group.key}/{blob.manifest.activity_type.key} v{blob.manifest.version}")
            except PolicyRejected as e:
                self.drops.drop("policy_blob", e.reason, str(e))
        return installed

    def _fetch_staged(self) -> None:
        """Fetch the staged versions assignments put agents on (a staged rollout), each at
        most once per `fetch_timeout_s` x 10 so a version the station cannot serve is not hammered."""
        now = time.monotonic()
        for g, a, v in sorted(self.rt.missing_staged()):
            if now - self._staged_tried.get((g, a, v), -math.inf) < 10 * self.fetch_timeout_s:
                continue
            self._staged_tried[(g, a, v)] = now
            for _, payload in self.t.get(keys.policy_blob(g, a, v), timeout_s=self.fetch_timeout_s):
                try:
                    blob = codec.decode_ingress(payload, PolicyBlob)
                    if (blob.manifest.group, blob.manifest.activity_type, blob.manifest.version) != (g, a, v):
                        raise BadMessage(codec.SENDER_MISMATCH, f"asked for {g.key}/{a.key} v{v}")
                except BadMessage as e:
                    self.drops.drop("policy_blob", e.reason, e.detail)
                    continue
                try:
                    if self.store.install_staged(blob):
                        self.send_status(f"staged policy {g.key}/{a.key} v{v}")
                except PolicyRejected as e:
                    self.drops.drop("policy_blob", e.reason, str(e))

    def fetch_all_latest(self) -> int:
        return self.fetch(keys.policy_latest_selector())

    def fetch_detector(self, selector: str) -> bool:
        """Query a detector blob and install it if newer and verified; True if installed."""
        if self.detectors is None or not self.detectors.follows_station:
            return False
        # Imported here: a link without a camera (a swarm host) never loads OpenCV for it.
        from edge_agent.perception.fire_detector import DetectorRejected

        installed = False
        for _, payload in self.t.get(selector, timeout_s=self.fetch_timeout_s):
            try:
                blob = codec.decode_ingress(payload, DetectorBlob)
            except BadMessage as e:
                self.drops.drop("detector_blob", e.reason, e.detail)
                continue
            try:
                if self.detectors.install_blob(blob):
                    installed = True
                    self.send_status(f"detector v{blob.manifest.version}")
            except DetectorRejected as e:
                self.drops.drop("detector_blob", e.reason, str(e))
        return installed

    def fetch_detector_latest(self) -> bool:
        """The station's latest detector release (start-up, reconnects); False if none is newer."""
        return self.fetch_detector(keys.detector_latest())

    # -- outbound ----------------------------------------------------------------------------
    def send_reports(self, now_s: float) -> int:
        reps = self.rt.reports(now_s)
        if self.radio is not None and self.radio.active:
            # WiFi is out of range: skip Zenoh entirely so a half-dead link cannot block the loop
            for r in reps:
                self.radio.send(r)
            return len(reps)
        if self.batching:
            self.flush_statuses()

            def make(part: list) -> ReportBatch:
                self._batch_seq += 1
                return ReportBatch(**header(self.host_id, self._batch_seq, now_s), host_id=self.host_id, reports=part)

            for payload in batch.encode_chunks(reps, make, "report_batch"):
                self.t.put(keys.host_reports(self.host_id), payload, keys.QOS_REPORT)
            return len(reps)
        for r in reps:
            self.t.put(keys.agent_report(r.agent_id), codec.encode(r), keys.QOS_REPORT)
        return len(reps)

    def send_trajectories(self, episode: int, now_s: float) -> int:
        self.flush_statuses()
        batches = self.rt.end_episode(episode, now_s)
        uploads = [(keys.agent_trajectory(b.agent_id, b.episode, b.part), codec.encode(b)) for b in batches]
        for key, payload in uploads:
            self.t.put(key, payload, keys.QOS_TRAJECTORY)
        self.retained.keep(episode, uploads)  # until a station status acknowledges the episode
        return len(batches)

    def send_status(self, event: str) -> None:
        """Every agent's status after `event`: at once, one message per agent, for a drone or a
        station that takes no batches; noted and sent with the next `flush_statuses` (one
        `StatusBatch`) by a batching host."""
        if self.speaks_for_many and (self.batching or self.latest_station is None):
            # Before the first station status a host of many does not know yet whether to batch:
            # it holds the events (policies installed at start, say) rather than put one status
            # per agent per event; they go with the first flush after the status.
            self._pending_events.append(event)
            return
        self._put_statuses(event)

    def _put_statuses(self, event: str) -> None:
        for msg in self._statuses(event):
            self.t.put(keys.agent_status(msg.agent_id), codec.encode(msg), keys.QOS_STATUS)

    def flush_statuses(self) -> int:
        """Send the status events noted since the last flush as one batch (as singles to a
        station older than `BATCH_SINCE`); returns the events. Before the first station status
        the events stay noted."""
        if not self._pending_events or self.latest_station is None:
            return 0
        events, self._pending_events = self._pending_events, []
        self.status_events_coalesced += len(events) - 1
        # The statuses say the state now; the events say why, newest last, within the text cap.
        text = "; ".join(dict.fromkeys(events))
        text = text if len(text) <= limits.MAX_TEXT else "..." + text[-(limits.MAX_TEXT - 3):]
        if not self.batching:
            self._put_statuses(text)
            return len(events)

        def make(part: list) -> StatusBatch:
            self._batch_seq += 1
            return StatusBatch(**header(self.host_id, self._batch_seq, 0.0), host_id=self.host_id, statuses=part)

        for payload in batch.encode_chunks(self._statuses(text), make, "status_batch"):
            self.t.put(keys.host_statuses(self.host_id), payload, keys.QOS_STATUS)
        return len(events)

    def _statuses(self, event: str) -> list[AgentStatus]:
        versions = self.store.versions()
        if self.detectors is not None and self.detectors.version > 0:
            versions["detector"] = self.detectors.version
        return [AgentStatus(**header(aid, self.rt.next_seq(i), 0.0), agent_id=aid, group=self.rt.groups[i].item(),
                            state=self.rt.state_of(i), policy_versions=versions, event=event, host_id=self.host_id)
                for i, aid in enumerate(self.rt.ids)]
