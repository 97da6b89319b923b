"""Hotspot ids across planning cycles (issue 9 item 3): tracked by overlap, deliberate on split
and merge, a predicted region keeps its id when it flares, the default contour path unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from ground_station.phase1.assign import make_distributor
from ground_station.phase1.decompose import AgentInfo, DecomposeConfig, decompose
from ground_station.phase1.edges import EdgeTracker
from ground_station.phase1.forecast import Forecast
from ground_station.phase1.fusion import FireMap
from shared.activities import ActivityType
from shared.codec import pack_array
from shared.errors import ConfigError
from shared.groups import Group, fleet_groups
from shared.messages import FirePatch

CELL = 20.0
SHAPE = (96, 96)
TRACKED = DecomposeConfig(hotspot_ids="tracked")


def firemap_from(img: np.ndarray) -> FireMap:
    fm = FireMap(0.0, 0.0, CELL, img.shape)
    fm.ingest(FirePatch(0.0, 0.0, CELL, pack_array((np.clip(img, 0, 1) * 255).astype(np.uint8))), 0.0)
    return fm


def base_fire() -> np.ndarray:
    img = np.zeros(SHAPE, np.float32)
    img[10:86, 10:86] = 0.3
    return img


def fleet(n: int) -> list[AgentInfo]:
    return [AgentInfo(f"a-{i:03d}", g, 900.0, 900.0) for i, g in enumerate(fleet_groups(n))]


def hotspots(img, tracker, cfg=TRACKED, forecast=None) -> dict[tuple[int, int], str]:
    """(row, col) of each hotspot's target -> its id."""
    fm = firemap_from(img)
    acts = decompose(fm, fleet(40), (0.0, 0.0), 0.0, cfg, tracker, forecast=forecast)
    out = {}
    for a in acts:
        if a.type == ActivityType.FIGHT_HOTSPOT:
            r, c = fm.cell_of(a.target_east_m, a.target_north_m)
            out[(int(r), int(c))] = a.id
    return out


def test_a_drifting_growing_hotspot_keeps_its_id_where_the_centroid_id_changes():
    tracker, ids_tracked, ids_centroid = EdgeTracker(), [], []
    for k in range(5):
        img = base_fire()
        img[30 + k : 36 + 2 * k, 30 + k : 36 + 2 * k] = 0.9  # moves and grows one cell a cycle
        ids_tracked.append(list(hotspots(img, tracker).values()))
        ids_centroid.append(list(hotspots(img, EdgeTracker(), DecomposeConfig()).values()))
    assert all(len(x) == 1 for x in ids_tracked)
    assert len({x[0] for x in ids_tracked}) == 1  # one id for its whole life
    assert len({x[0] for x in ids_centroid}) == 5  # the ablation's "h-ROW-COL" follows the centroid


def test_split_keeps_the_id_on_the_larger_part_and_merge_keeps_the_larger_overlap():
    tracker = EdgeTracker()
    img = base_fire()
    img[30:40, 20:60] = 0.9
    (first,) = hotspots(img, tracker).values()
    img = base_fire()
    img[30:40, 20:45] = 0.9  # the larger part
    img[30:40, 50:60] = 0.9
    split = hotspots(img, tracker)
    big = [i for (r, c), i in split.items() if c < 47]
    small = [i for (r, c), i in split.items() if c > 47]
    assert big == [first] and len(small) == 1 and small[0] != first
    img = base_fire()
    img[30:40, 20:60] = 0.9  # they merge again: the larger overlap (first) survives
    assert list(hotspots(img, tracker).values()) == [first]
    img = base_fire()
    img[30:40, 20:45] = 0.9
    img[30:40, 50:60] = 0.9
    again = hotspots(img, tracker)
    assert first in again.values() and small[0] not in again.values()  # a new part is a new id


def test_new_hotspots_get_new_ids_and_no_overlap_inherits_within_the_radius():
    tracker = EdgeTracker()
    img = base_fire()
    img[20:25, 20:25] = 0.9
    (a,) = hotspots(img, tracker).values()
    img = base_fire()
    img[20:25, 27:32] = 0.9  # no overlap, 7 cells = 140 m > 100 m: new
    img[60:65, 60:65] = 0.9
    second = hotspots(img, tracker)
    assert a not in second.values() and len(set(second.values())) == 2
    img = base_fire()
    img[20:25, 30:35] = 0.9  # 3 cells = 60 m from the last centroid, no overlap: inherits
    img[60:65, 60:65] = 0.9
    third = hotspots(img, tracker)
    assert sorted(third.values()) == sorted(second.values())


def _forecast(mask: np.ndarray) -> Forecast:
    prob = mask.astype(np.float32)
    return Forecast(time_s=0.0, horizon_s=60.0, prob=prob, intensity=np.where(mask, 0.9, 0.0).astype(np.float32),
                    prob_threshold=0.5)


def test_a_predicted_region_keeps_its_id_when_it_flares_and_its_drone_stays():
    tracker, dist = EdgeTracker(), make_distributor("lsap")
    mask = np.zeros(SHAPE, bool)
    mask[40:46, 40:46] = True
    img = base_fire()
    fm = firemap_from(img)
    agents = fleet(12)
    acts = decompose(fm, agents, (0.0, 0.0), 0.0, DecomposeConfig(), tracker, forecast=_forecast(mask))
    (pred,) = [a for a in acts if a.predicted]
    assign = dist.assign(acts, agents, previous={})
    holder = next(a for a, ws in assign.items() if ws and ws[0].id == pred.id)
    previous = {a: ws[0].id for a, ws in assign.items() if ws}
    # the region flares; drones flew to their activities
    img[40:46, 40:46] = 0.9
    fm = firemap_from(img)
    where = {w.id: w for w in acts}
    moved = [AgentInfo(a.agent_id, a.group, where[previous[a.agent_id]].target_east_m, where[previous[a.agent_id]].target_north_m)
             for a in agents]
    acts2 = decompose(fm, moved, (0.0, 0.0), 30.0, DecomposeConfig(), tracker, forecast=_forecast(np.zeros(SHAPE, bool)))
    hot = [a for a in acts2 if a.type == ActivityType.FIGHT_HOTSPOT]
    assert [a.id for a in hot] == [pred.id]  # the same activity, now burning
    assign2 = dist.assign(acts2, moved, previous=previous)
    assert assign2[holder][0].id == pred.id


def test_the_default_contour_path_keeps_centroid_ids_even_with_a_tracker():
    img = base_fire()
    img[30:36, 50:56] = 0.9
    fm = firemap_from(img)
    a = decompose(fm, fleet(20), (0.0, 0.0), 0.0, DecomposeConfig(), EdgeTracker())
    b = decompose(fm, fleet(20), (0.0, 0.0), 0.0, DecomposeConfig())
    assert a == b
    assert [w.id for w in a if w.type == ActivityType.FIGHT_HOTSPOT] == ["h-32-52"]


def test_progression_tracks_hotspot_ids_and_config_is_checked():
    tracker = EdgeTracker()
    prog = DecomposeConfig(edges="progression")
    img = base_fire()
    img[30:36, 50:56] = 0.9
    first = hotspots(img, tracker, prog)
    img[36, 50:57] = 0.9
    assert list(hotspots(img, tracker, prog).values()) == list(first.values()) == ["h-0"]
    with pytest.raises(ConfigError):
        DecomposeConfig(hotspot_ids="sticky")
    with pytest.raises(ConfigError):
        DecomposeConfig(hotspot_track_radius_m=-1.0)


def test_a_hotspot_left_unstaffed_keeps_its_id():
    """A hotspot the fleet cannot staff this cycle keeps its id for when it can."""
    tracker = EdgeTracker()
    img = base_fire()
    img[20:30, 20:30] = 0.95
    img[60:63, 60:63] = 0.7
    fm = firemap_from(img)
    few = [AgentInfo("a-0", Group.LARGE, 0.0, 0.0)]
    acts = decompose(fm, few, (0.0, 0.0), 0.0, TRACKED, tracker)
    assert [a.id for a in acts if a.type == ActivityType.FIGHT_HOTSPOT] == ["h-0"]
    both = hotspots(img, tracker)
    assert sorted(both.values()) == ["h-0", "h-1"]


# ---------------------------------------------------------------------------- configuration
def test_the_station_config_sets_required_capability_and_r_w(tmp_path):
    from ground_station.config import decompose_config, load_station_config

    p = tmp_path / "station.toml"
    p.write_text('edges = "progression"\n[decompose]\ncells_per_agent = 4\nmax_agents_per_hotspot = 3\n'
                 'heavy_hotspot_complexity = 0\nmedium_danger_factor = 2\nhotspot_ids = "tracked"\n')
    dc = decompose_config(load_station_config(p))
    assert (dc.edges, dc.cells_per_agent, dc.max_agents_per_hotspot, dc.hotspot_ids) == ("progression", 4, 3, "tracked")
    assert dc.heavy_hotspot_complexity == 0.0 and dc.medium_danger_factor == 2.0
    img = base_fire()
    img[30:36, 50:56] = 0.9  # 36 cells: r(w) = ceil(36 / 4) = 9, clamped to 3; heavy at any volume
    acts = decompose(firemap_from(img), fleet(40), (0.0, 0.0), 0.0, dc)
    (h,) = [a for a in acts if a.type == ActivityType.FIGHT_HOTSPOT]
    assert h.required_agents == 3 and h.min_group == Group.MEDIUM
    assert decompose_config(load_station_config(None)) == DecomposeConfig()
    for bad, word in (('[decompose]\nedges = "contour"\n', "top level"), ('[decompose]\ncells_per_agnt = 4\n', "cells_per_agnt"),
                      ('[decompose]\ncells_per_agent = "4"\n', "cells_per_agent"), ('[decompose]\ncells_per_agent = 0\n', ">= 1"),
                      ('[decompose]\nhotspot_ids = "x"\n', "hotspot_ids")):
        p.write_text(bad)
        with pytest.raises(ConfigError, match=word):
            load_station_config(p)
