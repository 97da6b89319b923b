"""Edge progression (paper 3.3, Figure 5's "edge progression"): the fire's boundary as
segments that keep their identity across planning cycles, each with how far it advanced
since the last cycle, how hot it burns and what lies ahead of it.

`decompose(cfg.edges="progression", tracker=...)` calls `progression_edges` in place of the
angular contour cut (`cfg.edges="contour"`, the ablation and the default, kept unchanged).

Matching across cycles
  * A *tracked fire* is a connected burning component. A new component inherits the tracked
    fire it overlaps most (burning cells in common with last cycle); failing that, the
    unclaimed fire whose last centroid lies within `track_radius_m`; else it is a new fire.
    A fire that splits keeps its id on the part with the most overlap; of fires that merge,
    the one with the most overlap survives.
  * Each tracked fire has an *anchor*: its centroid when first seen, never moved, so the
    angular bins around it (`N_BINS`, fixed) mean the same stretch of boundary every cycle.
  * A *segment* is a run of consecutive bins. The runs carry over from the last cycle; they
    change only deliberately: a segment with no boundary left is folded into its neighbour,
    and when the fleet allots the fire more (fewer) segments the one with the most cells is
    split at its median (the two smallest neighbours are merged, the bigger keeping its id).
    A split keeps the id on the first half; the second half gets a fresh id.

Advance: per bin, the outermost boundary cell's distance from the anchor; its change since the
last cycle, projected on the bin's outward normal, is how far the boundary moved there; a
segment's advance is the 75th percentile over its bins (metres, + outward: its leading part), its
speed the advance over the time between the cycles, its direction the segment's outward
normal (the direction it moves when the advance is positive).

Ahead: `lookahead_samples` points along the outward normal from the segment's target out to
`lookahead_m`, read in the optional `terrain.Terrain` (fuel 0 = water/rock, value at risk).

Complexity (the danger quotient), with V the edge fire volume of the segment (sum of cell
intensities x cell area in ha -- the contour mode's base, so hotspots and edges compare):

    c(w) = V * (1 + a_w * max(0, n.u) + a_s * max(0, v)) * (f0 + (1 - f0) * F) * (1 + a_r * R)

    n.u  the wind blowing out through the segment, m/s (what is downwind) -- a_w = danger_per_mps
    v    the measured spread speed, m/s                                 -- a_s = complexity_per_speed_mps
    F    mean fuel fraction ahead (1 without terrain)                   -- f0 = inert_ahead_factor
    R    value at risk ahead, max over samples of value x (1 - d / 2L)  -- a_r = value_at_risk_weight

The factor c(w) / V is the segment's danger; one at or above `medium_danger_factor` asks for
a MEDIUM+ drone while there are any to spare (most complex first), so a segment that turns
dangerous -- the wind swings onto it, it speeds up, a village comes within reach -- is handed
to a more capable drone at the next plan (appendix A.3.2's preemption).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ground_station.phase1.fusion import FireMap
from ground_station.phase1.hotspot_ids import HotspotTracker, overlap
from ground_station.phase1.terrain import Terrain
from shared.activities import Activity, ActivityType
from shared.groups import Group

if TYPE_CHECKING:  # decompose imports this module; the config type is only for the checker
    from ground_station.phase1.decompose import DecomposeConfig

N_BINS = 72
"""Angular bins (5 degrees) about a tracked fire's anchor: the units segments are made of."""


@dataclass(frozen=True)
class Segment:
    """One tracked edge segment as last measured (the danger quotient's inputs)."""

    id: str
    fire_id: int
    cells: int
    intensity: float
    """Mean fused intensity of its boundary cells."""
    advance_m: float
    """Outward movement since the previous cycle (negative: it was pushed back)."""
    speed_mps: float
    normal_en: tuple[float, float]
    """Unit outward normal (east, north): the direction a positive advance moves it."""
    downwind_mps: float
    fuel_ahead: float
    value_ahead: float
    value_distance_m: float | None
    """Distance to the first sample ahead with something at risk; None if none within reach."""
    danger: float
    complexity: float


@dataclass
class _Fire:
    id: int
    anchor_rc: tuple[float, float]
    centroid_rc: tuple[float, float]
    seen_s: float
    radius_m: np.ndarray = field(default_factory=lambda: np.full(N_BINS, np.nan))
    cuts: list[int] = field(default_factory=list)
    """Sorted first bins of its segments; bins before cuts[0] belong to the last segment."""
    seg_ids: list[str] = field(default_factory=list)
    next_seg: int = 0

    def new_id(self) -> str:
        self.next_seg += 1
        return f"e-{self.id}-{self.next_seg - 1}"


class EdgeTracker:
    """The memory phase 1 needs between planning cycles (one per station / world): the tracked
    fires and edge segments, and the hotspot ids (`hotspots`)."""

    def __init__(self) -> None:
        self.fires: dict[int, _Fire] = {}
        self.segments: dict[str, Segment] = {}
        """The last cycle's segments by activity id."""
        self._label: np.ndarray | None = None  # tracked fire id + 1 of every burning cell last cycle
        self._origin = (0, 0)  # (row, col) of _label's first cell: it covers the fire's box, not the map
        self._map_shape: tuple[int, int] | None = None
        self._next_fire = 0
        self.hotspots = HotspotTracker()
        """Hotspot ids across cycles (decompose's tracked `hotspot_ids`)."""

    def reset(self) -> None:
        self.__init__()

    # -------------------------------------------------------------- fires across cycles
    def match(self, blab: np.ndarray, n_comp: int, cen_r: np.ndarray, cen_c: np.ndarray, cell_m: float,
              track_radius_m: float, now_s: float, origin: tuple[int, int] = (0, 0),
              map_shape: tuple[int, int] | None = None) -> list[_Fire]:
        """The tracked fire of every component (0-based), creating fires for new ones. `blab` may
        be a block of the map (of `map_shape`, default blab's) whose first cell is `origin`."""
        map_shape = tuple(map_shape) if map_shape is not None else blab.shape
        owner: list[_Fire | None] = [None] * n_comp
        claimed: set[int] = set()
        if self._label is not None and self._map_shape == map_shape and n_comp:
            new_part, old_part = overlap(blab, origin, self._label, self._origin)
            both = (new_part > 0) & (old_part > 0)
            if both.any():
                width = int(self._label.max()) + 1
                key = (new_part[both].astype(np.int64) - 1) * width + old_part[both]
                pairs, counts = np.unique(key, return_counts=True)
                for i in np.argsort(-counts, kind="stable"):
                    comp, fid = divmod(int(pairs[i]), width)
                    fid -= 1
                    if owner[comp] is None and fid not in claimed and fid in self.fires:
                        owner[comp] = self.fires[fid]
                        claimed.add(fid)
        for comp in range(n_comp):
            if owner[comp] is not None:
                continue
            best, best_d = None, track_radius_m / cell_m
            for f in self.fires.values():
                d = math.hypot(f.centroid_rc[0] - cen_r[comp], f.centroid_rc[1] - cen_c[comp])
                if f.id not in claimed and d <= best_d:
                    best, best_d = f, d
            if best is None:
                best = _Fire(self._next_fire, (float(cen_r[comp]), float(cen_c[comp])), (0.0, 0.0), now_s)
                self._next_fire += 1
            claimed.add(best.id)
            owner[comp] = best
        fires = [f for f in owner if f is not None]
        for f, r, c in zip(fires, cen_r, cen_c):
            f.centroid_rc = (float(r), float(c))
        self.fires = {f.id: f for f in fires}  # fires no component claimed are out
        ids = np.array([-1] + [f.id for f in fires], dtype=np.int64)
        self._label = (ids[blab] + 1).astype(np.int32)
        self._origin, self._map_shape = (int(origin[0]), int(origin[1])), map_shape
        return fires



# ------------------------------------------------------------------ segment layout
def _seg_of_bin(cuts: list[int]) -> np.ndarray:
    idx = np.searchsorted(np.asarray(cuts), np.arange(N_BINS), side="right") - 1
    return np.where(idx < 0, len(cuts) - 1, idx)


def _bins_of(cuts: list[int], i: int) -> list[int]:
    start, stop = cuts[i], cuts[(i + 1) % len(cuts)]
    length = (stop - start) % N_BINS or N_BINS
    return [(start + j) % N_BINS for j in range(length)]


def _initial_cuts(counts: np.ndarray, k: int) -> list[int]:
    """k cuts at equal cell counts, starting at the first bin with boundary (due west, as the
    contour mode starts)."""
    cum = np.cumsum(counts)
    n = int(cum[-1])
    ranks = (np.arange(k) * n) // k  # the rank of each segment's first cell
    cuts = np.searchsorted(cum, ranks, side="right")
    return sorted(set(int(b) for b in cuts))


def _split(fire: _Fire, counts: np.ndarray, i: int) -> bool:
    bins = _bins_of(fire.cuts, i)
    cnt = counts[bins]
    if np.count_nonzero(cnt) < 2:
        return False
    cum = np.cumsum(cnt)
    p = int(np.searchsorted(cum, cum[-1] / 2.0)) + 1
    p = min(max(p, int(np.flatnonzero(cnt)[0]) + 1), int(np.flatnonzero(cnt)[-1]))
    fire.cuts.append(bins[p])
    order = np.argsort(fire.cuts, kind="stable")
    new_ids = fire.seg_ids + [fire.new_id()]
    fire.cuts = [fire.cuts[j] for j in order]
    fire.seg_ids = [new_ids[j] for j in order]
    return True


def _remove_cut(fire: _Fire, j: int, keep_id: str) -> None:
    """Fold segment j into its predecessor (j's cut goes); the merged segment is `keep_id`."""
    prev = (j - 1) % len(fire.cuts)
    fire.seg_ids[prev] = keep_id
    del fire.cuts[j]
    del fire.seg_ids[j]


def _layout(fire: _Fire, counts: np.ndarray, k: int) -> None:
    """Carry the fire's segments over to this cycle's boundary and bring them to k."""
    k = min(k, int(np.count_nonzero(counts)))
    if not fire.cuts:
        fire.cuts = _initial_cuts(counts, k)
        fire.seg_ids = [fire.new_id() for _ in fire.cuts]
    sizes = lambda: np.bincount(_seg_of_bin(fire.cuts), weights=counts, minlength=len(fire.cuts))  # noqa: E731
    # segments left without boundary go (their bins join the previous segment)
    while len(fire.cuts) > 1 and (sizes() == 0).any():
        j = int(np.flatnonzero(sizes() == 0)[0])
        _remove_cut(fire, j, fire.seg_ids[(j - 1) % len(fire.cuts)])
    while len(fire.cuts) < k:
        order = np.argsort(-sizes(), kind="stable")
        if not any(_split(fire, counts, int(i)) for i in order):
            break
    while len(fire.cuts) > max(k, 1):
        s = sizes()
        m = len(s)
        pair = min(range(m), key=lambda j: (s[j] + s[(j + 1) % m], j))  # j and j+1, the lightest pair
        nxt = (pair + 1) % m
        keep = fire.seg_ids[pair] if s[pair] >= s[nxt] else fire.seg_ids[nxt]
        _remove_cut(fire, nxt, keep)


# ------------------------------------------------------------------ danger quotient
def _ahead(terrain: Terrain | None, te: np.ndarray, tn: np.ndarray, ue: np.ndarray, un: np.ndarray,
           cfg: DecomposeConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean fuel, value at risk R, distance to the first value) ahead of each point."""
    n = len(te)
    if terrain is None or n == 0:
        return np.ones(n), np.zeros(n), np.full(n, np.nan)
    d = cfg.lookahead_m * np.arange(1, cfg.lookahead_samples + 1) / cfg.lookahead_samples
    fuel, value = terrain.sample(te[:, None] + ue[:, None] * d, tn[:, None] + un[:, None] * d)
    risk = (value * (1.0 - d / (2.0 * cfg.lookahead_m))).max(axis=1)
    hit = value > 0
    dist = np.where(hit.any(axis=1), d[np.argmax(hit, axis=1)], np.nan)
    return fuel.mean(axis=1), risk, dist


def danger_factor(downwind_mps, speed_mps, fuel_ahead, risk, cfg: DecomposeConfig) -> np.ndarray:
    """c(w) / V of the module docstring's formula."""
    push = 1.0 + cfg.danger_per_mps * np.maximum(0.0, downwind_mps) + cfg.complexity_per_speed_mps * np.maximum(0.0, speed_mps)
    fuel = cfg.inert_ahead_factor + (1.0 - cfg.inert_ahead_factor) * np.asarray(fuel_ahead)
    return push * fuel * (1.0 + cfg.value_at_risk_weight * np.asarray(risk))


def hotspot_factor(terrain: Terrain | None, east: np.ndarray, north: np.ndarray, cfg: DecomposeConfig) -> np.ndarray:
    """A hotspot's danger: values at risk within `lookahead_m` in 8 directions, 1 + a_r * R.
    (It has no outward normal and no measured spread; its intensity is already in V.)"""
    if terrain is None or len(east) == 0:
        return np.ones(len(east))
    ang = np.arange(8) * (np.pi / 4)
    risks = [_ahead(terrain, east, north, np.full(len(east), math.cos(a)), np.full(len(east), math.sin(a)), cfg)[1] for a in ang]
    return 1.0 + cfg.value_at_risk_weight * np.max(risks, axis=0)


# ------------------------------------------------------------------ the activities
def _points(east: np.ndarray, north: np.ndarray, cap: int) -> list[float]:
    idx = np.arange(len(east)) if len(east) <= cap else np.linspace(0, len(east) - 1, cap).round().astype(np.int64)
    return np.stack([east[idx], north[idx]], axis=1).ravel().tolist()


def progression_edges(firemap: FireMap, intensity: np.ndarray, blab: np.ndarray, n_comp: int, k: np.ndarray,
                      cen_r: np.ndarray, cen_c: np.ndarray, edge_rc: tuple[np.ndarray, np.ndarray],
                      normals: tuple[np.ndarray, np.ndarray], wind: np.ndarray, medium_budget: int,
                      cfg: DecomposeConfig, tracker: EdgeTracker, terrain: Terrain | None,
                      now_s: float, origin: tuple[int, int] = (0, 0)) -> tuple[list[Activity], int]:
    """The tracked edge segments as activities (k[c] segments for component c) and how many
    MEDIUM+ drones they claimed. `intensity` and `blab` may be a block of the map whose first
    cell is `origin` (row, col); `edge_rc` and the centroids are map cells."""
    fires = tracker.match(blab, n_comp, cen_r, cen_c, firemap.cell_m, cfg.track_radius_m, now_s, origin, firemap.shape)
    er, ec = edge_rc
    elab = blab[er - origin[0], ec - origin[1]] - 1
    rows: list[dict] = []  # per segment: its cells and its measured advance
    for comp in np.flatnonzero(k > 0).tolist():
        fire = fires[comp]
        mine = np.flatnonzero(elab == comp)
        dr, dc = er[mine] - fire.anchor_rc[0], ec[mine] - fire.anchor_rc[1]
        b = ((np.arctan2(dr, dc) + np.pi) / (2 * np.pi) * N_BINS).astype(np.int64) % N_BINS
        counts = np.bincount(b, minlength=N_BINS)
        radius = np.full(N_BINS, -np.inf)
        np.maximum.at(radius, b, np.hypot(dr, dc) * firemap.cell_m)
        radius[counts == 0] = np.nan
        _layout(fire, counts, int(k[comp]))
        sob = _seg_of_bin(fire.cuts)
        # Each bin's outermost point moved along its ray from the anchor; the boundary's own
        # advance there is that times cos(ray, the bin's outward normal) -- exact for a locally
        # straight boundary, so a flank seen obliquely from the anchor does not look like a head.
        bne, bnn = np.bincount(b, weights=normals[0][mine], minlength=N_BINS), np.bincount(b, weights=normals[1][mine], minlength=N_BINS)
        mid = (np.arange(N_BINS) + 0.5) * (2 * np.pi / N_BINS) - np.pi  # each bin's ray, as binned
        bnorm = np.hypot(bne, bnn)
        weak = bnorm < 1e-9  # no net normal (a spike): the ray itself
        cos_rn = np.where(weak, 1.0, (np.cos(mid) * bne + np.sin(mid) * bnn) / np.where(weak, 1.0, bnorm))
        moved = (radius - fire.radius_m) * cos_rn  # NaN where a bin had no boundary now or last cycle
        dt = now_s - fire.seen_s
        seg_cell = sob[b]
        # within a segment, cells in angular order from its first bin (the contour's ordering)
        ang_key = (b - np.asarray(fire.cuts)[seg_cell]) % N_BINS
        for s in range(len(fire.cuts)):
            in_seg = seg_cell == s
            sel = mine[in_seg]
            sel = sel[np.lexsort((ec[sel], er[sel], ang_key[in_seg]))]
            rows.append(dict(id=fire.seg_ids[s], fire=fire.id, cells=sel, moved=moved[sob == s], dt=dt, anchor=fire.anchor_rc))
        fire.radius_m = radius
        fire.seen_s = now_s
    tracker.segments = {}
    if not rows:
        return [], 0

    n = len(rows)
    east_c, north_c = firemap.cell_centre(er, ec)
    nrm_e, nrm_n = normals
    ew = intensity[er - origin[0], ec - origin[1]].astype(np.float64)
    vol = np.array([ew[r["cells"]].sum() for r in rows]) * firemap.cell_area_ha
    mean_i = np.array([ew[r["cells"]].mean() for r in rows])
    me = np.array([east_c[r["cells"]].mean() for r in rows])
    mn = np.array([north_c[r["cells"]].mean() for r in rows])
    ne = np.array([nrm_e[r["cells"]].sum() for r in rows])
    nn = np.array([nrm_n[r["cells"]].sum() for r in rows])
    # no net neighbour normal (a thin spike): the direction from the fire's anchor instead
    ae, an = firemap.cell_centre(np.array([r["anchor"][0] for r in rows]), np.array([r["anchor"][1] for r in rows]))
    weak = np.hypot(ne, nn) < 1e-9
    ne, nn = np.where(weak, me - ae, ne), np.where(weak, mn - an, nn)
    norm = np.hypot(ne, nn)
    ue, un = np.where(norm > 1e-9, ne / np.where(norm > 1e-9, norm, 1.0), 0.0), np.where(norm > 1e-9, nn / np.where(norm > 1e-9, norm, 1.0), 0.0)
    downwind = np.maximum(0.0, ue * wind[0] + un * wind[1])
    # The segment's advance is the 75th percentile of its bins' advances: the part of it that
    # leads (a segment that straddles a corner onto a still flank is as fast as its front) but
    # not one bin's rasterisation noise.
    advance = np.zeros(n)
    for i, r in enumerate(rows):
        ok = np.isfinite(r["moved"])
        if ok.any():
            advance[i] = float(np.percentile(r["moved"][ok], 75))
    speed = np.array([advance[i] / r["dt"] if r["dt"] > 0 else 0.0 for i, r in enumerate(rows)])

    # target: the segment's boundary cell nearest its mean (a real edge cell is where the work is)
    tgt = np.array([r["cells"][np.argmin((east_c[r["cells"]] - me[i]) ** 2 + (north_c[r["cells"]] - mn[i]) ** 2)] for i, r in enumerate(rows)])
    te, tn = east_c[tgt], north_c[tgt]
    fuel, risk, vdist = _ahead(terrain, te, tn, ue, un, cfg)
    danger = danger_factor(downwind, speed, fuel, risk, cfg)
    complexity = vol * danger

    medium = np.zeros(n, dtype=bool)
    cand = np.flatnonzero(danger >= cfg.medium_danger_factor)
    if cand.size and medium_budget > 0:
        cand = cand[np.lexsort((cand, -danger[cand], -complexity[cand]))][:medium_budget]
        medium[cand] = True

    out: list[Activity] = []
    for i, r in enumerate(rows):
        cells = r["cells"]
        radius_m = float(np.hypot(east_c[cells] - te[i], north_c[cells] - tn[i]).max()) + 0.5 * firemap.cell_m
        out.append(Activity(id=r["id"], type=ActivityType.FIGHT_EDGE, target_east_m=float(te[i]), target_north_m=float(tn[i]),
                            radius_m=radius_m, complexity=float(complexity[i]),
                            min_group=Group.MEDIUM if medium[i] else Group.SMALL, required_agents=1,
                            points_en_m=_points(east_c[cells], north_c[cells], cfg.max_points)))
        tracker.segments[r["id"]] = Segment(
            id=r["id"], fire_id=r["fire"], cells=len(cells), intensity=float(mean_i[i]), advance_m=float(advance[i]),
            speed_mps=float(speed[i]), normal_en=(float(ue[i]), float(un[i])), downwind_mps=float(downwind[i]),
            fuel_ahead=float(fuel[i]), value_ahead=float(risk[i]),
            value_distance_m=None if math.isnan(vdist[i]) else float(vdist[i]), danger=float(danger[i]),
            complexity=float(complexity[i]))
    return out, int(medium.sum())


__all__ = ["EdgeTracker", "N_BINS", "Segment", "danger_factor", "hotspot_factor", "progression_edges"]
