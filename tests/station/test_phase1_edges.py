"""Edge progression (phase1.edges): tracked segments, measured advance, the danger quotient."""

from __future__ import annotations

import hashlib

import msgspec
import numpy as np
import pytest

from ground_station.phase1.decompose import DecomposeConfig, decompose
from ground_station.phase1.edges import EdgeTracker, N_BINS
from ground_station.phase1.fusion import FireMap
from ground_station.phase1.terrain import Terrain
from shared.activities import ActivityType
from shared.codec import pack_array
from shared.errors import ConfigError
from shared.groups import Group
from shared.messages import FirePatch
from sim.scenario import ScenarioConfig, build_scenario
from tests.station.test_phase1_decompose import CELL, blob, firemap_from, fleet

PROGRESSION = DecomposeConfig(edges="progression")
YY, XX = np.mgrid[0:128, 0:128]


def moving_fire(step: int, cells_per_step: int = 3) -> np.ndarray:
    """A wind-driven ellipse: its west (back) stays put, its east (head) runs `cells_per_step`
    a cycle, its flanks a fifth of that."""
    s = cells_per_step * step
    a, b = 15 + s / 2, 15 + s / 10
    return np.where(((XX - (40 + s / 2)) / a) ** 2 + ((YY - 64) / b) ** 2 <= 1.0, 0.4, 0.0)


def run_cycles(n: int, agents: int = 12, wind=(2.0, 0.0), dt: float = 60.0):
    tracker = EdgeTracker()
    out = []
    for step in range(n):
        acts = decompose(firemap_from(moving_fire(step), t=dt * step), fleet(agents), wind, dt * step, PROGRESSION, tracker)
        out.append((acts, dict(tracker.segments)))
    return out


# ---------------------------------------------------------------- the ablation is today's output
@pytest.mark.parametrize("n,wind,digest", [
    (60, (3.0, 1.0), "1bdf33f569cb73704f332b86a664cb13f5f878907f3e2b1133fa8f3b40360d75"),
    (7, (0.0, -2.0), "4c5f4c8f896f751404b29a8f98b3148280b024a94dece8767e65f26d6c16f912"),
    (400, (1.0, 1.0), "256da8a692ad7a071b649a3b432483e9dd42f2b053c9e9ea8d1b799cea7d56ba"),
])
def test_contour_mode_reproduces_the_decomposition_before_edge_progression(n, wind, digest):
    # digests of decompose's output on this fixture taken before edges.py existed
    fm = firemap_from(blob())
    for cfg in (DecomposeConfig(), DecomposeConfig(edges="contour")):
        acts = decompose(fm, fleet(n), wind, 0.0, cfg, tracker=EdgeTracker())  # contour ignores a tracker
        assert hashlib.sha256(msgspec.json.encode(acts)).hexdigest() == digest


def test_unknown_edge_mode_is_refused():
    with pytest.raises(ConfigError):
        DecomposeConfig(edges="outline")


# ---------------------------------------------------------------- tracking and measuring
def test_segments_keep_their_ids_while_the_fire_grows():
    cycles = run_cycles(6)
    ids = [[a.id for a in acts if a.type == ActivityType.FIGHT_EDGE] for acts, _ in cycles]
    assert len(ids[0]) == 12 and len(set(ids[0])) == 12
    assert all(i == ids[0] for i in ids)
    # and each id stays on the same side of the fire
    for acts, segs in cycles[1:]:
        for sid, seg in segs.items():
            first = cycles[0][1][sid]
            assert np.dot(seg.normal_en, first.normal_en) > 0.7, sid


def test_head_segment_speed_direction_and_complexity():
    for acts, segs in run_cycles(5)[1:]:  # the first cycle has no history: no advance yet
        head = max(segs.values(), key=lambda s: s.complexity)
        assert head.normal_en[0] > 0.9  # faces east, downwind and the way the fire runs
        # the tip runs at 1 m/s; a segment either side of it averages a little less
        assert 0.75 < head.speed_mps < 1.05
        back = min(segs.values(), key=lambda s: s.normal_en[0])  # the west side does not move
        half_cell = 0.5 * CELL / 60.0  # what one cycle's rasterisation can fake
        assert abs(back.speed_mps) < half_cell
        assert all(s.speed_mps > -half_cell for s in segs.values())
        by_id = {a.id: a for a in acts}
        assert by_id[head.id].complexity == max(a.complexity for a in acts if a.type == ActivityType.FIGHT_EDGE)
        assert by_id[head.id].min_group >= Group.MEDIUM  # the fleet has medium drones to spare
        assert by_id[back.id].min_group == Group.SMALL


def test_a_straight_head_front_is_measured_to_within_eight_percent():
    tracker = EdgeTracker()
    for step in range(5):
        img = np.zeros((128, 128))
        img[49:80, 25 : 56 + 3 * step] = 0.4  # the east side runs 3 cells (60 m) a minute
        decompose(firemap_from(img, t=60.0 * step), fleet(8), (2.0, 0.0), 60.0 * step, PROGRESSION, tracker)
        head = max(tracker.segments.values(), key=lambda s: s.complexity)
        assert head.normal_en[0] > 0.7  # the two segments on the east face lead
        if step:
            assert head.speed_mps == pytest.approx(1.0, rel=0.08)  # cells on a 5-degree ray grid
            assert head.advance_m == pytest.approx(60.0, rel=0.08)
            north = max(tracker.segments.values(), key=lambda s: s.normal_en[1])
            assert abs(north.speed_mps) < 0.1


def test_simulated_wind_driven_fire_head_faces_downwind_and_matches_the_model():
    sc = build_scenario(ScenarioConfig(seed=3, grid_cells=120, fire_units=0.3, hotspots=0, wind_speed_mps=6.0, wind_to_deg=90.0))
    fire, cell = sc.fire, sc.config.cell_m
    tracker, fm = EdgeTracker(), FireMap(0.0, 0.0, cell, fire.shape)
    heads, truth, ids = [], [], []
    east_most = None
    for cyc in range(6):
        img = (np.clip(fire.intensity, 0, 1) * 255).astype(np.uint8)
        fm.ingest(FirePatch(0.0, 0.0, cell, pack_array(img)), 60.0 * cyc)
        decompose(fm, fleet(8), (6.0, 0.0), 60.0 * cyc, PROGRESSION, tracker)
        ids.append(set(tracker.segments))
        front = float(np.nonzero(fm.burning(PROGRESSION.burning_threshold).any(axis=0))[0].max()) * cell
        if cyc:
            heads.append(max(tracker.segments.values(), key=lambda s: s.complexity))
            truth.append((front - east_most) / 60.0)
        east_most = front
        for _ in range(60):
            fire.step(1.0)
    for head in heads:
        assert head.normal_en[0] > 0.9  # the wind blows towards the east
    measured = np.mean([h.speed_mps for h in heads])
    assert measured == pytest.approx(np.mean(truth), rel=0.35)  # the model's own head run
    for a, b in zip(ids, ids[1:]):
        assert b <= a  # only deliberate merges (hotspots take agents): no new ids, nothing renamed


def test_more_agents_split_and_fewer_merge_deliberately():
    tracker = EdgeTracker()
    fm = firemap_from(moving_fire(0))
    first = {a.id for a in decompose(fm, fleet(12), (0.0, 0.0), 0.0, PROGRESSION, tracker)}
    more = {a.id for a in decompose(fm, fleet(16), (0.0, 0.0), 60.0, PROGRESSION, tracker)}
    assert first < more and len(more) == 16  # every old segment is still there, 4 split off
    fewer = {a.id for a in decompose(fm, fleet(12), (0.0, 0.0), 120.0, PROGRESSION, tracker)}
    assert fewer < more and len(fewer) == 12


def test_a_second_fire_is_tracked_apart():
    tracker = EdgeTracker()
    one = moving_fire(0)
    decompose(firemap_from(one), fleet(12), (0.0, 0.0), 0.0, PROGRESSION, tracker)
    before = {s.fire_id for s in tracker.segments.values()}
    two = np.maximum(one, np.where(np.hypot(YY - 100, XX - 100) <= 8, 0.4, 0.0))
    decompose(firemap_from(two, t=60.0), fleet(12), (0.0, 0.0), 60.0, PROGRESSION, tracker)
    fires = {s.fire_id for s in tracker.segments.values()}
    assert before < fires and len(fires) == 2


def test_no_history_means_no_advance():
    decompose(firemap_from(moving_fire(2)), fleet(12), (0.0, 0.0), 0.0, PROGRESSION)  # a fresh tracker inside
    tracker = EdgeTracker()
    decompose(firemap_from(moving_fire(2)), fleet(12), (0.0, 0.0), 0.0, PROGRESSION, tracker)
    assert all(s.speed_mps == 0.0 and s.advance_m == 0.0 for s in tracker.segments.values())
    assert N_BINS >= 12


# ---------------------------------------------------------------- what lies ahead
def still_fire_with_terrain():
    """A calm, still disk fire; water east of it, a settlement west of it."""
    img = np.where(np.hypot(YY - 64, XX - 64) <= 15, 0.4, 0.0)
    fuel = np.ones((128, 128))
    value = np.zeros((128, 128))
    fuel[:, 84:] = 0.0  # a lake from 5 cells east of the fire's east edge
    value[:, :44] = 1.0  # a village from 5 cells west of its west edge
    return img, Terrain(0.0, 0.0, CELL, fuel, value)


def test_a_settlement_ahead_is_more_complex_than_water_ahead():
    img, terrain = still_fire_with_terrain()
    tracker = EdgeTracker()
    acts = decompose(firemap_from(img), fleet(12), (0.0, 0.0), 0.0, PROGRESSION, tracker, terrain)
    segs = tracker.segments.values()
    west = min(segs, key=lambda s: s.normal_en[0])
    east = max(segs, key=lambda s: s.normal_en[0])
    assert west.value_ahead > 0.5 and west.value_distance_m is not None and west.value_distance_m <= 150.0
    assert east.fuel_ahead < 0.5 and east.value_ahead == 0.0
    assert west.complexity > east.complexity
    by_id = {a.id: a for a in acts}
    assert by_id[west.id].min_group >= Group.MEDIUM and by_id[east.id].min_group == Group.SMALL
    # without terrain both sides are alike
    tracker2 = EdgeTracker()
    decompose(firemap_from(img), fleet(12), (0.0, 0.0), 0.0, PROGRESSION, tracker2)
    c = {s.id: s.complexity for s in tracker2.segments.values()}
    assert c[west.id] == pytest.approx(c[east.id], rel=0.2)


def test_a_hotspot_near_a_settlement_is_more_complex():
    img = blob(spots=[(56, 30), (56, 90)])
    value = np.zeros((128, 128))
    value[50:62, 10:20] = 1.0  # a village 200 m west of the western spot
    terrain = Terrain(0.0, 0.0, CELL, np.ones((128, 128)), value)
    acts = decompose(firemap_from(img), fleet(60), (0.0, 0.0), 0.0, PROGRESSION, EdgeTracker(), terrain)
    hot = sorted((a for a in acts if a.type == ActivityType.FIGHT_HOTSPOT), key=lambda a: a.target_east_m)
    assert len(hot) == 2 and hot[0].complexity > 1.5 * hot[1].complexity


def test_a_wind_shift_hands_the_newly_dangerous_segment_to_a_medium_drone():
    img = np.where(np.hypot(YY - 64, XX - 64) <= 15, 0.4, 0.0)
    tracker = EdgeTracker()
    agents = fleet(12)
    east_wind = {a.id: a for a in decompose(firemap_from(img), agents, (6.0, 0.0), 0.0, PROGRESSION, tracker)}
    west = min(tracker.segments.values(), key=lambda s: s.normal_en[0]).id
    assert east_wind[west].min_group == Group.SMALL
    west_wind = {a.id: a for a in decompose(firemap_from(img, t=60.0), agents, (-6.0, 0.0), 60.0, PROGRESSION, tracker)}
    assert west in west_wind and west_wind[west].min_group >= Group.MEDIUM  # same segment, now dangerous


def test_terrain_validates_and_samples_outside_as_unknown():
    with pytest.raises(ValueError):
        Terrain(0.0, 0.0, CELL, np.ones((4, 4)), np.zeros((3, 4)))
    t = Terrain(0.0, 0.0, 10.0, np.zeros((2, 2)), np.ones((2, 2)))
    fuel, value = t.sample([5.0, -5.0, 25.0], [5.0, 5.0, 5.0])
    assert fuel.tolist() == [0.0, 1.0, 1.0] and value.tolist() == [1.0, 0.0, 0.0]
