"""An independent checker for an assignment X_t (paper 3.1 constraints).

It deliberately shares no code with `assign.py`: a bug there must not hide here. It checks

* capability -- an agent holds an activity whose min_group exceeds the agent's group;
* coverage   -- slots r(w) left unstaffed although capable agents could have staffed them.
  The bound is the maximum number of (agent, activity) pairs any assignment could make
  under the same rules (capabilities, kappa, at most one seat per agent per activity, at
  most r(w) counted per activity), computed as a max flow source -> group -> activity ->
  sink. Agents of one group are interchangeable for feasibility, so the group-level flow
  equals the agent-level one (wrap-around argument: any group flow with at most n_g units
  per activity splits over n_g agents with at most kappa each, no agent twice on one
  activity). `coverage` = bound - achieved, the avoidable shortfall in agent-slots;
* kappa      -- an agent holds more than kappa activities;
* unknown    -- an assignment entry names an unknown agent, or lists an unknown activity id.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy.sparse import csr_array
from scipy.sparse.csgraph import maximum_flow

from shared.activities import Activity
from shared.groups import Group
from ground_station.phase1.decompose import AgentInfo

log = logging.getLogger(__name__)


@dataclass
class Violations:
    capability: int = 0
    """(agent, activity) pairs where the activity's min_group exceeds the agent's group."""
    coverage: int = 0
    """Avoidable unstaffed slots: max achievable staffed slots minus staffed slots."""
    kappa: int = 0
    """Agents holding more than kappa activities."""
    unknown: int = 0
    """Entries naming unknown agents, plus listed activity ids that are not in the task."""
    details: list[str] = field(default_factory=list)
    short_activities: list[str] = field(default_factory=list)
    """Activity ids with fewer capable agents than r(w), listed when coverage > 0."""

    @property
    def total(self) -> int:
        return self.capability + self.coverage + self.kappa + self.unknown

    def __bool__(self) -> bool:  # "if violations:" reads naturally
        return self.total > 0


def max_coverage(activities: Sequence[Activity], agents: Sequence[AgentInfo], kappa: int) -> int:
    """The most agent-slots any valid assignment can staff (see the module docstring)."""
    if not activities or not agents:
        return 0
    groups = sorted({int(g) for g in Group})
    per_group = Counter(int(a.group) for a in agents)  # one pass over the fleet, not one per group
    n_g = np.array([per_group.get(g, 0) for g in groups], dtype=np.int64)
    m = len(activities)
    g_n = len(groups)
    src, sink = 0, 1 + g_n + m
    r: list[int] = []
    c: list[int] = []
    cap: list[int] = []
    for gi, g in enumerate(groups):
        if n_g[gi] == 0:
            continue
        r.append(src), c.append(1 + gi), cap.append(int(kappa * n_g[gi]))
        for j, w in enumerate(activities):
            if g >= int(w.min_group):
                r.append(1 + gi), c.append(1 + g_n + j), cap.append(int(n_g[gi]))
    for j, w in enumerate(activities):
        r.append(1 + g_n + j), c.append(sink), cap.append(max(1, int(w.required_agents)))
    graph = csr_array((np.array(cap, dtype=np.int32), (np.array(r), np.array(c))), shape=(sink + 1, sink + 1))
    return int(maximum_flow(graph, src, sink).flow_value)


def check_assignment(
    activities: Sequence[Activity],
    agents: Sequence[AgentInfo],
    assignment: Mapping[str, Sequence[Activity]],
    kappa: int = 1,
) -> Violations:
    v = Violations()
    by_agent = {a.agent_id: a for a in agents}
    by_act: dict[str, Activity] = {}
    for w in activities:
        by_act.setdefault(w.id, w)
    staffed: dict[str, set[str]] = {wid: set() for wid in by_act}
    for agent_id, held in assignment.items():
        agent = by_agent.get(agent_id)
        if agent is None:
            v.unknown += 1
            v.details.append(f"unknown agent {agent_id!r}")
            continue
        if len(held) > kappa:
            v.kappa += 1
            v.details.append(f"{agent_id} holds {len(held)} activities > kappa {kappa}")
        for w in held:
            known = by_act.get(w.id)
            if known is None:
                v.unknown += 1
                v.details.append(f"{agent_id} holds unknown activity {w.id!r}")
                continue
            # Judge against the task's own record of the activity, not the copy handed out.
            if int(agent.group) < int(known.min_group):
                v.capability += 1
                v.details.append(f"{agent_id} ({Group(agent.group).key}) on {w.id} needing {Group(known.min_group).key}")
                continue
            staffed[w.id].add(agent_id)
    achieved = sum(min(len(staffed[wid]), max(1, int(w.required_agents))) for wid, w in by_act.items())
    bound = max_coverage(list(by_act.values()), agents, kappa)
    v.coverage = max(0, bound - achieved)
    if v.coverage:
        v.short_activities = sorted(wid for wid, w in by_act.items() if len(staffed[wid]) < max(1, int(w.required_agents)))
        v.details.append(f"{v.coverage} avoidable unstaffed slots (staffed {achieved}, achievable {bound})")
    if v.total:
        log.debug("assignment violations: %s", v.details[:5])
    return v


__all__ = ["Violations", "check_assignment", "max_coverage"]
