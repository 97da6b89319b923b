"""Phase 1 at planning speed (issue 9 item 6): decomposition works on the fire's box of the map,
the forecast says where its rasters are non-zero, lsap solves short problems exactly on each
activity's nearest agents, and extras are placed by the same greedy as before. None of it may
change a plan: these tests hold each shortcut against what it replaces."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ground_station.phase1.assign import AssignConfig, LsapDistributor
from ground_station.phase1.check import check_assignment
from ground_station.phase1.costs import build_problem, pair_cost, place_extras, staffing_objective
from ground_station.phase1.decompose import AgentInfo, DecomposeConfig, decompose
from ground_station.phase1.edges import EdgeTracker
from ground_station.phase1.exact import ExactDistributor
from ground_station.phase1.forecast import Forecast
from ground_station.phase1.fusion import FireMap
from ground_station.phase1.terrain import Terrain
from shared.activities import Activity, ActivityType
from shared.groups import Group, fleet_groups

CELL = 30.0
SHAPE = (260, 300)  # the map; the fire's box is ~40 x 60 cells and moves every cycle


def _fire(k: int) -> np.ndarray:
    """Cycle k of a fire that grows and drifts east, with three hot spots (two drifting with
    it), a hole (edge cells inside the fire) and, from cycle 3, a second fire on the map's
    south edge (its edge runs off the map; the fire's box jumps)."""
    yy, xx = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    cr, cc = 120, 150 + 4 * k
    img = np.where(np.hypot(yy - cr, xx - cc) <= 14 + 2 * k, 0.3, 0.0)
    for r, c in ((cr - 6, cc - 6), (cr, 140)):
        img = np.maximum(img, 0.95 * np.exp(-((yy - r) ** 2 + (xx - c) ** 2) / 5.0))
    # a hot region that moves farther each cycle than the tracked-id radius: only its overlap
    # with the last cycle's cells keeps its id (on the map's cells, not the box's)
    img = np.where(np.hypot(yy - (cr + 6), xx - (cc + 6)) <= 5, 0.9, img)
    img[cr - 1:cr + 2, cc - 1:cc + 2] = 0.0
    if k >= 3:
        img[0:4, 40:55] = 0.7
    return img.astype(np.float32)


def _predicted(k: int) -> tuple[np.ndarray, np.ndarray]:
    """A forecast with regions outside the burning area (north of it, and west by the map's
    edge) and one on a current hot spot (not a new activity)."""
    prob = np.zeros(SHAPE, np.float32)
    prob[150:155, 170 + k:175 + k] = 0.8
    prob[90:95, 0:5] = 0.7
    prob[113:116, 147 + 4 * k:150 + 4 * k] = 0.9
    return prob, np.where(prob > 0, 0.85, 0.0).astype(np.float32)


def _run(cfg: DecomposeConfig, use_forecast: bool, window_hint: bool, terrain_on: bool):
    """Six cycles of decompose, each with the activities and the tracker's segments."""
    fm = FireMap(100.0, -50.0, CELL, SHAPE)
    terrain = None
    if terrain_on:
        rng = np.random.default_rng(1)
        terrain = Terrain(0.0, 0.0, 60.0, rng.uniform(0, 1, (140, 160)), (rng.uniform(0, 1, (140, 160)) > 0.98) * 1.0)
    tracker = EdgeTracker()
    agents = [AgentInfo(f"a{i:03d}", g, 4000.0 + 7.0 * i, 3000.0 + 3.0 * i) for i, g in enumerate(fleet_groups(90))]
    out = []
    for k in range(6):
        fm.intensity[:] = _fire(k)
        fm.last_seen_s[:] = 30.0 * k
        fm.last_seen_s[120, 140] = -1000.0  # an old observation of one hot spot: dropped with max_age_s
        forecast = None
        if use_forecast:
            prob, inten = _predicted(k)
            rows, cols = np.nonzero(prob)
            window = (int(rows.min()), int(rows.max()) + 1, int(cols.min()), int(cols.max()) + 1) if window_hint else None
            forecast = Forecast(30.0 * k, 120.0, prob, inten, 0.5, window)
        acts = decompose(fm, agents, (2.0, 1.0), 30.0 * k, cfg, tracker, terrain, forecast=forecast)
        out.append((acts, dict(tracker.segments)))
    return out


@pytest.mark.parametrize("edges, use_forecast, window_hint, terrain_on, max_age", [
    ("contour", False, False, False, None),
    ("contour", True, False, False, None),
    ("contour", True, True, False, 100.0),
    ("progression", True, True, True, None),
    ("progression", False, False, True, 100.0),
])
def test_decompose_on_the_fires_box_equals_the_whole_map(monkeypatch, edges, use_forecast, window_hint, terrain_on, max_age):
    """Every activity and tracked segment, to the bit, over cycles in which the box moves, a
    second fire appears at the map's edge and predicted regions lie outside what burns."""
    cfg = DecomposeConfig(edges=edges, max_age_s=max_age, hotspot_track_radius_m=60.0)
    windowed = _run(cfg, use_forecast, window_hint, terrain_on)
    import ground_station.phase1.decompose as dmod

    real = dmod._window
    monkeypatch.setattr(dmod, "_window", lambda fm, c, f: None if real(fm, c, f) is None else (0, fm.shape[0], 0, fm.shape[1]))
    whole = _run(cfg, use_forecast, window_hint, terrain_on)
    assert any(a.predicted for a in whole[-1][0]) == use_forecast
    assert len({a.id for a in whole[-1][0]} ^ {a.id for a in whole[0][0]}) > 0  # the plan changes over the cycles
    for (acts_w, segs_w), (acts_m, segs_m) in zip(windowed, whole):
        assert len(acts_m) > 5
        assert acts_w == acts_m
        assert segs_w == segs_m


def test_the_forecast_window_holds_everything_it_predicts():
    """With the forecast's `window` decompose reads only that block; a hint that is right changes
    nothing against no hint."""
    prob, inten = _predicted(0)
    fm = FireMap(0.0, 0.0, CELL, SHAPE)
    fm.intensity[:] = _fire(0)
    agents = [AgentInfo(f"a{i}", g, 3000.0, 6000.0) for i, g in enumerate(fleet_groups(40))]
    f = Forecast(0.0, 120.0, prob, inten, 0.5, (90, 155, 0, 175))
    with_hint = decompose(fm, agents, (1.0, 0.0), 0.0, forecast=f)
    without = decompose(fm, agents, (1.0, 0.0), 0.0, forecast=dataclasses.replace(f, window=None))
    assert with_hint == without and sum(a.predicted for a in with_hint) >= 2


def test_the_box_is_every_true_cell_and_no_more():
    from ground_station.phase1.decompose import _bbox

    rng = np.random.default_rng(6)
    assert _bbox(np.zeros((5, 7), bool)) is None
    for _ in range(200):
        mask = rng.uniform(size=(int(rng.integers(1, 90)), int(rng.integers(1, 90)))) > rng.uniform(0.9, 1.0)
        r, c = int(rng.integers(0, mask.shape[0])), int(rng.integers(0, mask.shape[1]))
        mask[r:, :] = mask[:, c:] = False
        mask[r, c] = True  # alone in the last row and the last column
        rows, cols = np.nonzero(mask)
        assert _bbox(mask) == (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1)


def test_the_forecasters_window_is_the_box_of_both_frames_plus_the_margin():
    from ground_station.phase1.forecast import Forecaster

    fc = object.__new__(Forecaster)  # _window needs only these two settings, not a session
    fc.burning_threshold, fc.margin_cells = 0.05, 24
    rng = np.random.default_rng(5)
    for _ in range(200):
        shape = (int(rng.integers(30, 200)), int(rng.integers(30, 200)))
        frames = [np.where(rng.uniform(size=shape) > rng.uniform(0.97, 1.0), 0.5, 0.0).astype(np.float32) for _ in range(2)]
        # one cell past the rest, in both directions: the box's last row and column are its own
        r, c = int(rng.integers(shape[0] // 2, shape[0])), int(rng.integers(shape[1] // 2, shape[1]))
        frames[1][r:, :] = frames[1][:, c:] = frames[0][r:, :] = frames[0][:, c:] = 0.0
        frames[1][r, c] = 0.5
        rows, cols = np.nonzero((frames[0] >= 0.05) | (frames[1] >= 0.05))
        r0, c0 = max(0, int(rows.min()) - 24) // 4 * 4, max(0, int(cols.min()) - 24) // 4 * 4
        r1, c1 = min(shape[0], int(rows.max()) + 25), min(shape[1], int(cols.max()) + 25)
        want = (r0, r0 + -(-(r1 - r0) // 4) * 4, c0, c0 + -(-(c1 - c0) // 4) * 4)
        assert fc._window(frames, shape) == want


# ---------------------------------------------------------------------------- assignment
def _instance(rng, n: int, m: int, layout: str) -> tuple[list[Activity], list[AgentInfo], dict[str, str]]:
    """layout "spread"; "base" (every agent at one point: all distances tie); "one spot" (every
    activity at one point: they all want the same nearest agents, the case where each needs
    its S nearest)."""
    groups = rng.choice(3, n, p=[0.5, 0.35, 0.15])
    pos = np.full((n, 2), 500.0) if layout == "base" else rng.uniform(0.0, 4000.0, (n, 2))
    spot = np.full((m, 2), 2000.0) if layout == "one spot" else rng.uniform(1000, 3000, (m, 2))
    agents = [AgentInfo(f"a{i:04d}", Group(int(g)), float(x), float(y)) for i, (g, (x, y)) in enumerate(zip(groups, pos))]
    acts = [Activity(id=f"w{j}", type=ActivityType.FIGHT_EDGE, target_east_m=float(spot[j, 0]),
                     target_north_m=float(spot[j, 1]), radius_m=10.0, complexity=float(rng.uniform(0, 3)),
                     min_group=Group(int(rng.choice(3, p=[0.7, 0.2, 0.1]))), required_agents=int(rng.integers(1, 3)))
            for j in range(m)]
    previous = {a.agent_id: f"w{int(rng.integers(0, m))}" for a in agents if rng.uniform() < 0.3}
    return acts, agents, previous


@pytest.mark.parametrize("seed, layout", [(0, "spread"), (1, "spread"), (2, "base"), (3, "one spot")])
def test_lsap_on_many_agents_and_few_slots_is_the_exact_optimum(seed, layout):
    """2000 agents x ~150 slots: lsap's dense solve on each activity's nearest agents of every
    group (plus the previous pairs) reaches the exact distributor's objective."""
    rng = np.random.default_rng(seed)
    acts, agents, previous = _instance(rng, 2000, 100, layout)
    slots = sum(w.required_agents for w in acts)
    cfg = AssignConfig()
    assert len(agents) * slots > cfg.dense_max_pairs and slots <= cfg.dense_short_side  # the path under test
    got = LsapDistributor().assign(acts, agents, previous=previous)
    want = ExactDistributor().assign(acts, agents, previous=previous)
    assert check_assignment(acts, agents, got).total == 0
    p = build_problem(acts, agents, previous)
    idx = {w.id: j for j, w in enumerate(acts)}

    def objective(asg):
        return staffing_objective(cfg, p, [[idx[w.id] for w in asg[a.agent_id]] for a in agents])

    o_got, o_want = objective(got), objective(want)
    assert o_got.staffed == o_want.staffed == slots
    assert o_got.total == pytest.approx(o_want.total, abs=1e-6)
    # and so is the dense solve on every pair
    full = LsapDistributor(AssignConfig(dense_candidates=False)).assign(acts, agents, previous=previous)
    assert objective(full).total == pytest.approx(o_got.total, abs=1e-6)


def test_extras_follow_the_one_at_a_time_greedy():
    """place_extras against the rule written out plainly: nearest first, each to the first of its
    candidates with the least travel + extra_balance_s x extras already there."""
    rng = np.random.default_rng(4)
    for trial in range(30):
        n, m = int(rng.integers(50, 600)), int(rng.integers(1, 60))
        acts = [Activity(id=f"w{j}", type=ActivityType.FIGHT_EDGE, target_east_m=float(x), target_north_m=float(y),
                         radius_m=10.0, complexity=1.0, min_group=Group(int(rng.choice(3, p=[0.6, 0.3, 0.1]))))
                for j, (x, y) in enumerate(rng.uniform(0, 3000, (m, 2)))]
        agents = [AgentInfo(f"a{i}", Group(int(rng.integers(0, 3))), float(x), float(y)) for i, (x, y) in enumerate(rng.uniform(0, 3000, (n, 2)))]
        cfg = AssignConfig(extra_balance_s=float(rng.choice([0.0, 30.0, 400.0])), extra_candidates=int(rng.integers(1, 9)))
        p = build_problem(acts, agents, {})
        held = [[int(rng.integers(0, m))] if rng.uniform() < 0.3 else [] for _ in range(n)]
        want = [list(h) for h in held]
        # the reference: brute-force nearest feasible activities, then the sequential greedy
        idle = [i for i, h in enumerate(held) if not h]
        options = {}
        for i in idle:
            feas = np.flatnonzero(p.act_min <= p.group[i])
            if feas.size == 0:
                continue
            d = np.hypot(*(p.act_pos[feas] - p.pos[i]).T)
            cj = feas[np.argsort(d, kind="stable")[: cfg.extra_candidates]]
            options[i] = (cj, pair_cost(cfg, p, p.pos, np.full(cj.size, i), cj))
        count = np.zeros(m, np.int64)
        for i in sorted(options, key=lambda i: (options[i][1].min(), i)):
            cj, base = options[i]
            j = int(cj[np.argmin(base + cfg.extra_balance_s * count[cj])])
            want[i].append(j)
            count[j] += 1
        got = [list(h) for h in held]
        place_extras(cfg, p, got)
        assert got == want, trial
