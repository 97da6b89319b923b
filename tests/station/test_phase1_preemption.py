"""Preemption, appendix A.3.2: "a small drone may be assigned to a fire edge that was initially of
low risk. However, due to a change in wind direction, that fire edge is now flagged as high risk,
causing it to be assigned to another potent medium or high capacity drone." The segment keeps its
id, its required group rises to MEDIUM, and every distributor moves a MEDIUM+ drone onto it at
the next plan although the small one there is sticky (the capability constraint is hard; the
stickiness bonus only breaks ties between feasible choices)."""

from __future__ import annotations

import numpy as np
import pytest

from ground_station.phase1.assign import DISTRIBUTORS, make_distributor
from ground_station.phase1.check import check_assignment
from ground_station.phase1.decompose import AgentInfo, DecomposeConfig, decompose
from ground_station.phase1.edges import EdgeTracker
from ground_station.phase1.fusion import FireMap
from shared.activities import ActivityType
from shared.codec import pack_array
from shared.groups import Group
from shared.messages import FirePatch

CELL = 20.0


def disk_map() -> FireMap:
    yy, xx = np.mgrid[0:96, 0:96]
    img = np.where(np.hypot(yy - 48, xx - 48) <= 20, 0.4, 0.0)  # no hotspot: edges only
    fm = FireMap(0.0, 0.0, CELL, img.shape)
    fm.ingest(FirePatch(0.0, 0.0, CELL, pack_array((img * 255).astype(np.uint8))), 0.0)
    return fm


def fleet() -> list[AgentInfo]:
    """Six small drones round the fire, one medium far to the west (it starts on a west segment)."""
    centre = 48 * CELL
    ring = [AgentInfo(f"s{k}", Group.SMALL, centre + 700 * np.cos(a), centre + 700 * np.sin(a))
            for k, a in enumerate(np.linspace(0, 2 * np.pi, 6, endpoint=False))]
    return ring + [AgentInfo("m0", Group.MEDIUM, centre - 1500.0, centre)]


@pytest.mark.parametrize("edges", ["progression", "contour"])
@pytest.mark.parametrize("name", sorted(DISTRIBUTORS))
def test_a_segment_turned_dangerous_gets_a_more_capable_drone(name, edges):
    cfg = DecomposeConfig(edges=edges)
    tracker, dist, fm = EdgeTracker(), make_distributor(name), disk_map()
    agents = fleet()
    calm = decompose(fm, agents, (0.0, 0.0), 0.0, cfg, tracker)
    assert calm and all(w.type == ActivityType.FIGHT_EDGE and w.min_group == Group.SMALL for w in calm)
    first = dist.assign(calm, agents, previous={})
    assert check_assignment(calm, agents, first, 1).total == 0
    previous = {a: ws[0].id for a, ws in first.items() if ws}
    by_id = {w.id: w for w in calm}
    # the drones flew to their activities; then the wind rises to 8 m/s, blowing out through
    # the segment of the small drone farthest from the medium one (what the wind swings onto)
    centre = np.array([48 * CELL + CELL / 2] * 2)
    pos = {w.id: np.array([w.target_east_m, w.target_north_m]) for w in calm}
    far = max((w for a, w in previous.items() if a != "m0"), key=lambda w: (np.hypot(*(pos[w] - pos[previous["m0"]])), w))
    wind = 8.0 * (pos[far] - centre) / np.hypot(*(pos[far] - centre))
    flown = [AgentInfo(a.agent_id, a.group, *pos[previous[a.agent_id]]) for a in agents]
    windy = decompose(fm, flown, wind, 60.0, cfg, tracker)
    hot = [w for w in windy if w.min_group >= Group.MEDIUM]
    assert len(hot) == 1  # one medium drone in the fleet: one segment asks for it
    seg = hot[0]
    assert seg.id in by_id  # the same segment (stable id), now dangerous
    assert np.dot(pos[seg.id] - centre, wind) > 0  # on the downwind side
    was = [a for a, w in previous.items() if w == seg.id]
    assert was and all(a.startswith("s") for a in was)  # a small drone held it
    second = dist.assign(windy, flown, previous=previous)
    assert check_assignment(windy, flown, second, 1).total == 0
    holders = [a for a, ws in second.items() if any(w.id == seg.id for w in ws)]
    assert holders == ["m0"]  # the medium drone preempts, though the small one was sticky there
    for a in was:
        assert second[a] and second[a][0].id != seg.id  # the small drone goes on to other work
    # the other segments stay where they were: reassignment is deliberate, not churn
    kept = sum(1 for a, ws in second.items() if a not in was and a != "m0" and ws and ws[0].id == previous.get(a))
    assert kept >= 4


@pytest.mark.parametrize("name", sorted(DISTRIBUTORS))
def test_a_hotspot_grown_heavy_keeps_its_id_and_gets_a_more_capable_drone(name):
    """The same for a hotspot: it flares past `heavy_hotspot_complexity`, its tracked id stays."""
    cfg = DecomposeConfig(edges="progression")
    tracker, dist = EdgeTracker(), make_distributor(name)

    def fire(peak: float, half: int) -> FireMap:
        yy, xx = np.mgrid[0:96, 0:96]
        img = np.where(np.hypot(yy - 48, xx - 48) <= 20, 0.4, 0.0)
        img[48 - half : 49 + half, 58 - half : 59 + half] = peak  # east of the centre
        fm = FireMap(0.0, 0.0, CELL, img.shape)
        fm.ingest(FirePatch(0.0, 0.0, CELL, pack_array((img * 255).astype(np.uint8))), 0.0)
        return fm

    agents = [AgentInfo("s0", Group.SMALL, 58 * CELL + CELL / 2, 48 * CELL + CELL / 2)] + fleet()[1:]  # s0 over the spot
    light = decompose(fire(1.0, 1), agents, (0.0, 0.0), 0.0, cfg, tracker)  # 9 cells: 0.36 ha-intensity, light
    (h1,) = [w for w in light if w.type == ActivityType.FIGHT_HOTSPOT]
    assert h1.min_group == Group.SMALL
    first = dist.assign(light, agents, previous={})
    previous = {a: ws[0].id for a, ws in first.items() if ws}
    was = [a for a, w in previous.items() if w == h1.id]
    assert was and all(a.startswith("s") for a in was)
    pos = {w.id: (w.target_east_m, w.target_north_m) for w in light}
    flown = [AgentInfo(a.agent_id, a.group, *pos[previous[a.agent_id]]) for a in agents]
    heavy = decompose(fire(0.95, 2), flown, (0.0, 0.0), 60.0, cfg, tracker)  # 25 cells: 0.95
    (h2,) = [w for w in heavy if w.type == ActivityType.FIGHT_HOTSPOT]
    assert h2.id == h1.id and h2.min_group == Group.MEDIUM
    second = dist.assign(heavy, flown, previous=previous)
    assert check_assignment(heavy, flown, second, 1).total == 0
    assert [a for a, ws in second.items() if any(w.id == h2.id for w in ws)] == ["m0"]
