"""One phase-1 round, written once: the fleet's latest reports + the fused fire map ->
activities -> assignment -> independent check.

The station service calls it for every report round it plans; the in-process evaluation
and training loops (`firefleet eval`, `firefleet train`) call the very same function, so
what is measured there is what the station does.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ground_station.phase1.assign import Distributor
from ground_station.phase1.check import Violations, check_assignment
from ground_station.phase1.decompose import AgentInfo, DecomposeConfig, decompose
from ground_station.phase1.edges import EdgeTracker
from ground_station.phase1.fusion import FireMap
from ground_station.phase1.terrain import Terrain
from shared.activities import Activity
from shared.messages import SensorReport

if TYPE_CHECKING:  # onnxruntime is imported only where a forecaster is made
    from ground_station.phase1.forecast import Forecast, Forecaster

HOTSPOT_MODES = ("threshold", "forecast")
"""How phase 1 finds hotspots: "threshold" -- blobs of the current map above the threshold (the
paper's "no transformer" ablation; the default, so every result so far stands); "forecast" -- those
plus the regions the station's forecaster (phase1.forecast) predicts will be hotspots."""


@dataclass
class RoundPlan:
    agents: list[AgentInfo]
    activities: list[Activity]
    assignment: dict[str, list[Activity]]
    violations: Violations
    forecast: "Forecast | None" = None
    """The hotspot forecast this round used (hotspots = "forecast"), else None."""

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


def mean_humidity(reports: Mapping[str, SensorReport]) -> float:
    """The fleet's mean relative humidity, % (the finite reports'; 20 % when none is)."""
    rh = np.array([r.humidity_pct for r in reports.values()], dtype=np.float64)
    rh = rh[np.isfinite(rh)]
    return float(rh.mean()) if rh.size else 20.0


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
    forecaster: "Forecaster | None" = None,
) -> RoundPlan:
    """Decompose the fused fire into activities and assign the reporting agents to them.

    `tracker` is the caller's memory of the last round's edge segments (edges = "progression";
    keep one per fire map), `terrain` what lies under the map when the caller knows it.
    `forecaster` (hotspots = "forecast"; one per fire map) remembers this round's map and adds
    the hotspots it predicts (decompose's `forecast`)."""
    agents = [AgentInfo(a, r.group, r.east_m, r.north_m) for a, r in sorted(reports.items())]
    wind = mean_wind(reports)
    forecast = None
    if forecaster is not None:
        forecaster.observe(firemap, round_s, wind, mean_humidity(reports))
        forecast = forecaster.forecast(firemap, round_s, terrain)
    activities = decompose(firemap, agents, wind, round_s, decompose_cfg, tracker, terrain, forecast=forecast)
    assignment = distributor.assign(activities, agents, kappa=kappa, previous=previous)
    violations = check_assignment(activities, agents, assignment, kappa)
    return RoundPlan(agents, activities, dict(assignment), violations, forecast)
