"""Batched traffic of a host that speaks for many agents (schema 1.8, issue 10 item 2).

A swarm host sends one `ReportBatch` per report round on `keys.host_reports(host)` and its
coalesced status events as one `StatusBatch` on `keys.host_statuses(host)`; the station answers
with one `AssignmentBatch` per host per plan on `keys.host_assignments(host)`. A real drone (a
host of one) keeps the single kinds on its `agent/{id}/...` keys; the station takes both and
answers a batch with a batch, a single with a single.

Why: a Zenoh put costs a fixed ~20 us-1 ms of Python and routing whatever its size, so 3000
singles per round cost about 0.6 s of the station's loop while one 2 MB batch costs under a
millisecond (issue 10; docs/benchmarks.md, "Batched traffic").

Checks (the same rules as for singles, applied per item, so one bad item costs only itself):

- the batch as a whole (`decode_ingress`): the payload cap of its kind before decoding, one
  msgspec decode of the whole batch (a batch that does not decode is refused whole: nothing in
  it can be trusted), the header `sender` and `host_id` = the host id in the key, at most
  `limits.MAX_BATCH_ITEMS` items;
- every item (`check_item`): a valid `agent_id`, its header `sender` = its `agent_id` (what the
  agent's own key would say), its `host_id` = the batch's host and a prefix of its `agent_id`
  (`WRONG_HOST`: the router ACL's rule), the content caps and domains of `codec.check_bounds`;
  a second item for the same agent in one batch is a `DUPLICATE`. Offenders are returned with
  their reason for the caller to count, the rest go on.
- an assignment batch (agent side, `unpack_assignments`): the station's signature over the
  whole batch first (`StationTrust.verify`: one signature covers all, so a tampered item
  refuses the batch), then each assignment for an agent of this host, from the batch's sender.
  The per-agent replay rule (no older `round_s` than the agent's last) is the link's, as for
  singles.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from operator import attrgetter
from typing import Generic, TypeVar

import msgspec
import numpy as np

from shared import codec, limits
from shared.errors import BadMessage, ContractError
from shared.ids import check_id, hosted_by, valid_id
from shared.messages import AgentStatus, Assignment, AssignmentBatch, ReportBatch, SensorReport, StatusBatch
from shared.signing import StationTrust

T = TypeVar("T")


@dataclass
class Unpacked(Generic[T]):
    """What a batch held: the items that passed, and (reason, detail) for each that did not."""

    batch: ReportBatch | StatusBatch | AssignmentBatch
    accepted: list[T] = field(default_factory=list)
    refused: list[tuple[str, str]] = field(default_factory=list)


def check_item(item: SensorReport | AgentStatus, host: str) -> None:
    """One report or status of `host`'s batch, as the station checks a single on its agent key."""
    aid = item.agent_id
    try:
        check_id(aid, "agent id")
    except ContractError as e:
        raise BadMessage(codec.BAD_ID, str(e)) from None
    if item.sender != aid:
        raise BadMessage(codec.SENDER_MISMATCH, f"sender {item.sender!r} for agent {aid!r}")
    if item.host_id != host or not hosted_by(aid, host):
        raise BadMessage(codec.WRONG_HOST, f"host {host!r} cannot speak for agent {aid!r} (host_id {item.host_id!r})")
    codec.check_bounds(item)


def _batch_of(payload: bytes, kind: type, host_in_key: str):
    batch = codec.decode_ingress(payload, kind, sender_in_key=host_in_key)
    if batch.host_id != host_in_key:
        raise BadMessage(codec.SENDER_MISMATCH, f"host_id {batch.host_id!r} on the key of host {host_in_key!r}")
    return batch


def _unpack(batch, items: Sequence, host: str) -> Unpacked:
    out = Unpacked(batch)
    seen: set[str] = set()
    for item in items:
        try:
            check_item(item, host)
            if item.agent_id in seen:
                raise BadMessage(codec.DUPLICATE, f"a second item for {item.agent_id} in one batch")
        except BadMessage as e:
            out.refused.append((e.reason, e.detail))
            continue
        seen.add(item.agent_id)
        out.accepted.append(item)
    return out


def unpack_reports(payload: bytes, host_in_key: str) -> Unpacked[SensorReport]:
    """A `ReportBatch` from the key of `host_in_key`; BadMessage if the batch itself is refused."""
    batch = _batch_of(payload, ReportBatch, host_in_key)
    return _unpack_reports(batch, host_in_key)


_REPORT_FLOATS = ("east_m", "north_m", "up_m", "vel_east_mps", "vel_north_mps", "battery_pct", "water_l", "sent_s")
"""The floats `codec.check_bounds` requires finite in a report (its `_finite("report", ...)`)."""
_PATCH_FLOATS = ("origin_east_m", "origin_north_m", "cell_m")


def _unpack_reports(batch: ReportBatch, host: str) -> Unpacked[SensorReport]:
    """`_unpack` for reports, with the common case checked in one pass: the float domains of all
    reports at once (numpy), the rest with plain comparisons. Only a report this pass accepts
    is accepted without `check_item`, and it accepts nothing `check_item` would refuse; any
    other goes through `check_item` (which then says why, or accepts it)."""
    reps = batch.reports
    out: Unpacked[SensorReport] = Unpacked(batch)
    if not reps:
        return out
    n = len(reps)
    # One column at a time (map + attrgetter, no per-report tuples: they cost the collector's time).
    cols = [np.fromiter(map(attrgetter(name), reps), np.float64, n) for name in _REPORT_FLOATS]
    fires = [r.fire for r in reps]
    if all(f is not None for f in fires):
        cols += [np.fromiter(map(attrgetter(name), fires), np.float64, n) for name in _PATCH_FLOATS]
        cell_ok = cols[-1] > 0
    else:
        cols += [np.fromiter((getattr(f, name) if f is not None else 1.0 for f in fires), np.float64, n)
                 for name in _PATCH_FLOATS]
        cell_ok = cols[-1] > 0
    finite = (np.isfinite(np.stack(cols)).all(axis=0) & cell_ok).tolist()
    text, dets, cells = limits.MAX_TEXT, limits.MAX_DETECTIONS, limits.MAX_FIRE_PATCH_CELLS
    seen: set[str] = set()
    for r, ok in zip(reps, finite):
        aid, f = r.agent_id, r.fire
        if not (ok and r.sender == aid and r.host_id == host and aid.startswith(host) and aid not in seen
                and valid_id(aid) and len(r.state) <= text and (r.activity_id is None or len(r.activity_id) <= text)
                and len(r.detections) <= dets
                and (f is None or (len(sh := f.intensity.shape) == 2 and sh[0] >= 0 and sh[1] >= 0
                                   and sh[0] * sh[1] <= cells))):
            try:
                check_item(r, host)
                if aid in seen:
                    raise BadMessage(codec.DUPLICATE, f"a second item for {aid} in one batch")
            except BadMessage as e:
                out.refused.append((e.reason, e.detail))
                continue
        seen.add(aid)
        out.accepted.append(r)
    return out


def unpack_statuses(payload: bytes, host_in_key: str) -> Unpacked[AgentStatus]:
    batch = _batch_of(payload, StatusBatch, host_in_key)
    return _unpack(batch, batch.statuses, host_in_key)


def unpack_assignments(payload: bytes, host_in_key: str, trust: StationTrust) -> Unpacked[Assignment]:
    """A station's `AssignmentBatch` on the key of `host_in_key` (the agent side). BadMessage if
    the batch does not decode or names another host; `shared.signing.SignatureRejected` if its
    signature does not verify (nothing in it is taken). Items for agents outside the host, from
    another sender than the batch's, or out of bounds are refused one by one."""
    batch = decode_assignment_batch(payload, host_in_key)
    trust.verify(batch)  # before anything in it is looked at
    return assignment_items(batch, host_in_key)


def decode_assignment_batch(payload: bytes, host_in_key: str) -> AssignmentBatch:
    """The batch as a whole: decoded, within its caps, for the host of the key (no signature check)."""
    batch = codec.decode_ingress(payload, AssignmentBatch)
    if batch.host_id != host_in_key:
        raise BadMessage(codec.SENDER_MISMATCH, f"host_id {batch.host_id!r} on the key of host {host_in_key!r}")
    return batch


def assignment_items(batch: AssignmentBatch, host_in_key: str) -> Unpacked[Assignment]:
    """The items of a batch whose signature the caller has verified, checked one by one."""
    out: Unpacked[Assignment] = Unpacked(batch)
    seen: set[str] = set()
    for a in batch.assignments:
        try:
            check_id(a.agent_id, "agent id")
            if not hosted_by(a.agent_id, host_in_key):
                raise BadMessage(codec.WRONG_HOST, f"assignment for {a.agent_id!r} in the batch of host {host_in_key!r}")
            if a.sender != batch.sender:
                raise BadMessage(codec.SENDER_MISMATCH, f"assignment from {a.sender!r} in a batch of {batch.sender!r}")
            if a.agent_id in seen:
                raise BadMessage(codec.DUPLICATE, f"a second assignment for {a.agent_id} in one batch")
            codec.check_bounds(a)
        except BadMessage as e:  # before ContractError: a BadMessage is one
            out.refused.append((e.reason, e.detail))
            continue
        except ContractError as e:  # check_id's
            out.refused.append((codec.BAD_ID, str(e)))
            continue
        seen.add(a.agent_id)
        out.accepted.append(a)
    return out


def encode_chunks(items: Sequence[T], make: Callable[[list[T]], msgspec.Struct], kind: str,
                  max_items: int = limits.MAX_BATCH_ITEMS) -> list[bytes]:
    """`items` as as few encoded batches as the caps allow: at most `max_items` each and within
    the payload cap of `kind` (a batch over it is split in halves). `make(part)` builds (and,
    for the station, signs) one batch. Empty `items`: no batch."""
    cap = limits.MAX_PAYLOAD_BYTES[kind]
    out: list[bytes] = []

    def emit(part: list[T]) -> None:
        data = codec.encode(make(part))
        if len(data) <= cap:
            out.append(data)
        elif len(part) > 1:
            half = len(part) // 2
            emit(part[:half])
            emit(part[half:])
        else:
            raise ValueError(f"one {kind} item encodes to {len(data)} bytes, over the cap of {cap}")

    for i in range(0, len(items), max_items):
        emit(list(items[i:i + max_items]))
    return out


__all__ = ["Unpacked", "assignment_items", "check_item", "decode_assignment_batch", "encode_chunks",
           "unpack_assignments", "unpack_reports", "unpack_statuses"]
