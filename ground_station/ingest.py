"""The station's ingress of reports and statuses, single or batched (issue 10 item 2).

A real drone speaks for itself: one `SensorReport` on `agent/{id}/report`, one `AgentStatus` on
`agent/{id}/status`. A swarm host speaks for many agents: one `ReportBatch` per round on
`host/{host}/reports`, one `StatusBatch` per flush on `host/{host}/statuses` (`shared.batch`).
Both arrive here, are checked item by item with the same rules (a refused item is counted as
"report/<reason>" or "agent_status/<reason>" and costs only itself; a batch refused whole is
"report_batch/<reason>" or "status_batch/<reason>"), and go the same way: fused into the fire
map, heard by presence, offered to the periodic planner. `batched` remembers which agents
reported in a host's batch, so the plan answers them in that host's `AssignmentBatch` and the
others with single assignments.

Cost (what the ≤ 50 ms target of a 3000-report round is about; `benchmarks/bench_ingest.py`):
a batch is one msgspec decode of the whole round, the patches of everything drained in one
step are fused together (`FireMap.ingest_many`), and what stays per report is the checks
and the bookkeeping of presence and the planner.

Everything here runs on the station's loop thread.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import msgspec

from ground_station.phase1.fusion import FireMap
from ground_station.phase1.periodic import PeriodicPlanner
from ground_station.presence import HostPresence
from shared import batch, codec, keys
from shared.clock import Clock
from shared.errors import BadMessage
from shared.messages import AgentStatus, SensorReport


@dataclass
class IngestCounters:
    reports: int = 0
    """Reports accepted (single and batched)."""
    batches: int = 0
    """Report batches accepted (whole or in part)."""
    statuses: int = 0


@dataclass
class ReportIngest:
    firemap: FireMap
    presence: HostPresence
    planner: PeriodicPlanner
    drops: codec.DropCounter
    plan_clock: Clock
    batched: dict[str, str] = field(default_factory=dict)
    """Agent -> the host in whose batch it last reported (answered in that host's batch)."""
    counters: IngestCounters = field(default_factory=IngestCounters)

    # -- reports -------------------------------------------------------------------------
    def reports(self, singles: list[tuple[str, bytes]], batches: list[tuple[str, bytes]]) -> int:
        """Check, fuse and plan-offer what the inboxes held; returns the reports accepted."""
        accepted: list[tuple[SensorReport, str]] = []
        for key, payload in singles:
            try:
                rep = codec.decode_ingress(payload, SensorReport, sender_in_key=keys.chunk(key, keys.AGENT_ID_CHUNK))
            except BadMessage as e:
                self.drops.drop("report", e.reason, e.detail)
                continue
            host = self.host_speaks("report", rep, radio=rep.radio)
            if host is not None:
                self.batched.pop(rep.agent_id, None)  # it speaks for itself now: answered with a single
                accepted.append((rep, host))
        for key, payload in batches:
            host = keys.chunk(key, keys.HOST_ID_CHUNK)
            try:
                got = batch.unpack_reports(payload, host)
            except BadMessage as e:
                self.drops.drop("report_batch", e.reason, e.detail)
                continue
            for reason, detail in got.refused:
                self.drops.drop("report", reason, detail)
            if self.presence.recently_gone(host):
                for rep in got.accepted:
                    self.drops.drop("report", codec.HOST_ABSENT, f"{rep.agent_id} of host {host}")
                continue
            self.counters.batches += 1
            for rep in got.accepted:
                self.batched[rep.agent_id] = host
                accepted.append((rep, host))
        accepted = self._fuse(accepted)
        now = self.plan_clock.now()
        by_host: dict[str, list[SensorReport]] = {}
        for rep, host in accepted:
            by_host.setdefault(host, []).append(rep)
        offer, replace = self.planner.offer, msgspec.structs.replace
        for host, reps in by_host.items():
            self.presence.heard_reports(reps, host)
            for rep in reps:
                # The fleet keeps what planning needs, not the patch (it is fused into the map).
                offer(replace(rep, fire=None, detections=[]), host, now)
        self.counters.reports += len(accepted)
        return len(accepted)

    def _fuse(self, accepted: list[tuple[SensorReport, str]]) -> list[tuple[SensorReport, str]]:
        """Fuse every patch at once; a report whose patch is malformed is dropped ("report/bad_array")."""
        with_patch = [i for i, (rep, _) in enumerate(accepted) if rep.fire is not None]
        if not with_patch:
            return accepted
        try:
            _, refused = self.firemap.ingest_many([accepted[i][0].fire for i in with_patch],  # type: ignore[misc]
                                                  [accepted[i][0].sent_s for i in with_patch])
        except Exception as e:  # fusion must not take the station down for one round
            self.drops.drop("report", "ingest_error", repr(e))
            return self._fuse_one_by_one(accepted)
        if not refused:
            return accepted
        bad = {with_patch[j] for j in refused}
        for j, err in refused.items():
            self.drops.drop("report", err.reason, err.detail)
        return [x for i, x in enumerate(accepted) if i not in bad]

    def _fuse_one_by_one(self, accepted: list[tuple[SensorReport, str]]) -> list[tuple[SensorReport, str]]:
        """The per-patch path, where the round's fusion failed as a whole: find the culprit."""
        out = []
        for rep, host in accepted:
            try:
                if rep.fire is not None:
                    self.firemap.ingest(rep.fire, rep.sent_s)
            except BadMessage as e:
                self.drops.drop("report", e.reason, e.detail)
                continue
            except Exception as e:
                self.drops.drop("report", "ingest_error", repr(e))
                continue
            out.append((rep, host))
        return out

    # -- statuses ------------------------------------------------------------------------
    def statuses(self, singles: list[tuple[str, bytes]], batches: list[tuple[str, bytes]]) -> int:
        """Statuses say which agents a host carries before they report (at start, and to a
        restarted station before the uploads it must wait for)."""
        n = 0
        for key, payload in singles:
            try:
                st = codec.decode_ingress(payload, AgentStatus, sender_in_key=keys.chunk(key, keys.AGENT_ID_CHUNK))
            except BadMessage as e:
                self.drops.drop("agent_status", e.reason, e.detail)
                continue
            host = self.host_speaks("agent_status", st)
            if host is not None:
                self.presence.heard(st.agent_id, host)
                n += 1
        for key, payload in batches:
            host = keys.chunk(key, keys.HOST_ID_CHUNK)
            try:
                got = batch.unpack_statuses(payload, host)
            except BadMessage as e:
                self.drops.drop("status_batch", e.reason, e.detail)
                continue
            for reason, detail in got.refused:
                self.drops.drop("agent_status", reason, detail)
            for st in got.accepted:
                if self.host_speaks("agent_status", st) is not None:
                    self.presence.heard(st.agent_id, host)
                    n += 1
        self.counters.statuses += n
        return n

    def host_speaks(self, where: str, msg: SensorReport | AgentStatus, radio: bool = False) -> str | None:
        """The host of an accepted message; None (counted as "<where>/host_absent") if the
        host's token has just gone: its agents left the fleet, a report still in flight must not
        bring a ghost back. Radio-borne reports are exempt (their drone is off Zenoh)."""
        host = msg.host_id or msg.agent_id  # "": its own host (schema 1.5, the radio bridge)
        if not radio and self.presence.recently_gone(host):
            self.drops.drop(where, codec.HOST_ABSENT, f"{msg.agent_id} of host {host}")
            return None
        return host

    def forget(self, agent_id: str) -> None:
        self.batched.pop(agent_id, None)


__all__ = ["IngestCounters", "ReportIngest"]
