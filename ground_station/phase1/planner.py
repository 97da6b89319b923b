"""One phase-1 round, written once: the fleet's latest reports + the fused fire map ->
activities -> assignment -> independent check.

The station service calls it for every report round it plans; the in-process evaluation
and training loops (`firefleet eval`, `firefleet train`) call the very same function, so
what is measured there is what the station does.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ground_station.phase1.assign import Distributor
from ground_station.phase1.check import Violations, check_assignment
from ground_station.phase1.decompose import AgentInfo, DecomposeConfig, decompose
from ground_station.phase1.edges import EdgeTracker
from ground_station.phase1.fusion import FireMap
from ground_station.phase1.terrain import Terrain
from shared.activities import Activity
from shared.messages import SensorReport


@dataclass
class RoundPlan:
    agents: list[AgentInfo]
    activities: list[Activity]
    assignment: dict[str, list[Activity]]
    violations: Violations

    def previous(self) -> dict[str, str]:
        """agent id -> the activity it holds first (the distributor's stickiness input)."""
        return {a: acts[0].id for a, acts in self.assignment.items() if acts}


def mean_wind(reports: Mapping[str, SensorReport]) -> np.ndarray:
    """The fleet's mean wind as the vector the air moves towards (east, north), m/s."""
    if not reports:
        return np.zeros(2)
    sp = np.array([r.wind_speed_mps for r in reports.values()])
    frm = np.radians([r.wind_from_deg for r in reports.values()])
    return np.array([-np.mean(sp * np.sin(frm)), -np.mean(sp * np.cos(frm))])


def plan_round(
    firemap: FireMap,
    reports: Mapping[str, SensorReport],
    previous: Mapping[str, str],
    distributor: Distributor,
    round_s: float,
    kappa: int = 1,
    decompose_cfg: DecomposeConfig = DecomposeConfig(),
    tracker: EdgeTracker | None = None,
    terrain: Terrain | None = None,
) -> RoundPlan:
    """Decompose the fused fire into activities and assign the reporting agents to them.

    `tracker` is the caller's memory of the last round's edge segments (edges = "progression";
    keep one per fire map), `terrain` what lies under the map when the caller knows it."""
    agents = [AgentInfo(a, r.group, r.east_m, r.north_m) for a, r in sorted(reports.items())]
    activities = decompose(firemap, agents, mean_wind(reports), round_s, decompose_cfg, tracker, terrain)
    assignment = distributor.assign(activities, agents, kappa=kappa, previous=previous)
    violations = check_assignment(activities, agents, assignment, kappa)
    return RoundPlan(agents, activities, dict(assignment), violations)
