"""The decomposition function D (paper 3.1, A.3.2): the fused fire map -> activities W(t).

Two kinds of activity come out:

* FIGHT_HOTSPOT -- one per connected blob of high intensity. Its complexity c(w) is the
  "fire volume" (intensity x area in hectares); r(w) grows with its area, and a heavy one
  needs at least a MEDIUM drone (a 10 L drone cannot hold it).
* FIGHT_EDGE -- the fire's perimeter, cut by angle into segments. The number of segments is
  what makes the decomposition fit the fleet: the paper asks for |W_g(t)| >= |A_g| (full
  utilisation) and the assignment asks for sum r(w) <= |A| (every activity can be staffed),
  so the edge gets exactly the agents the hotspots leave. A segment facing downwind spreads
  the fire fastest: its danger (outward normal . wind) raises its complexity, and the most
  dangerous segments ask for MEDIUM drones while there are medium/large drones to spare.

Everything is numpy / scipy.ndimage over the raster; the only Python loop is the one that
builds one `Activity` per result, which is inherent. The raster is the fire's box of the map
(`_window`), not the whole map: on a 1024 x 1024 map with a fire in one corner the whole-map
passes cost ~90 ms a cycle, the box's a few.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np
from scipy import ndimage

from shared.activities import PREDICTED_PREFIX, Activity, ActivityType
from shared.errors import ConfigError
from shared.groups import Group
from ground_station.phase1.edges import EdgeTracker, hotspot_factor, progression_edges
from ground_station.phase1.fusion import FireMap
from ground_station.phase1.hotspot_ids import HotspotTracker
from ground_station.phase1.terrain import Terrain

if TYPE_CHECKING:
    from ground_station.phase1.forecast import Forecast

log = logging.getLogger(__name__)

_EIGHT = np.ones((3, 3), dtype=bool)  # 8-connectivity: diagonal cells belong to the same fire


@dataclass(frozen=True)
class AgentInfo:
    """What phase 1 needs to know about one drone (from its latest sensor report)."""

    agent_id: str
    group: Group
    east_m: float
    north_m: float


EDGE_MODES = ("contour", "progression")
HOTSPOT_ID_MODES = ("auto", "tracked", "centroid")


@dataclass(frozen=True)
class DecomposeConfig:
    burning_threshold: float = 0.05
    """Fused intensity at or above which a cell burns."""
    max_age_s: float | None = None
    """Ignore cells not observed for this long (None: trust every observation forever)."""
    hotspot_threshold: float = 0.6
    min_hotspot_cells: int = 3
    """Smaller high-intensity blobs are noise or part of the edge's work, not a hotspot."""
    heavy_hotspot_complexity: float = 0.5
    """Intensity-hectares above which a hotspot needs a MEDIUM+ drone."""
    cells_per_agent: int = 16
    """r(w) of a hotspot = ceil(cells / cells_per_agent), clamped."""
    max_agents_per_hotspot: int = 8
    min_edge_cells_per_segment: int = 1
    """Never cut the edge finer than this; surplus agents then double up as extras."""
    max_edge_segments: int | None = None
    danger_per_mps: float = 0.25
    """Edge complexity = edge fire volume x (1 + danger_per_mps x outward wind in m/s)."""
    medium_danger_mps: float = 1.0
    """Edge segments whose outward wind is at least this are candidates for MEDIUM."""
    max_points: int = 64
    edges: str = "contour"
    """How the boundary is cut: "contour" -- by angle about each component's current centroid,
    afresh every cycle (the paper's contour ablation; the default, so every result so far
    stands); "progression" -- tracked segments with their measured advance and what lies
    ahead (`edges.py`; needs the caller's `EdgeTracker` to remember the last cycle)."""
    track_radius_m: float = 300.0
    """progression: a component with no overlap inherits an unclaimed fire whose last
    centroid is this close."""
    lookahead_m: float = 300.0
    """progression: how far ahead of a segment (along its outward normal) the terrain is read."""
    lookahead_samples: int = 6
    complexity_per_speed_mps: float = 5.0
    """progression: c(w) gains this x the measured spread speed in m/s (0.2 m/s doubles it)."""
    inert_ahead_factor: float = 0.25
    """progression: c(w) x this when only water/rock lies ahead (fuel fraction 0)."""
    value_at_risk_weight: float = 2.0
    """progression: c(w) x (1 + this x R), R the value at risk ahead (1 = a settlement at the edge)."""
    medium_danger_factor: float = 1.5
    """progression: segments whose c(w) / V is at least this are candidates for MEDIUM."""
    hotspot_ids: str = "auto"
    """How hotspots are named across cycles: "tracked" -- matched to last cycle's by overlap
    (`hotspot_ids.HotspotTracker`, kept in the caller's `EdgeTracker`), so an id lasts as long as
    the hotspot and a predicted region keeps its id when it flares; "centroid" -- "h-ROW-COL" of
    the weighted centroid's cell, afresh every cycle (changes when the centroid crosses a cell);
    "auto" (default) -- tracked under edges = "progression" or with a forecast, centroid
    otherwise, so the default contour/threshold path and every result so far stand."""
    hotspot_track_radius_m: float = 100.0
    """tracked hotspot ids: a region with no overlap inherits an unclaimed id whose last
    centroid is this close."""

    def __post_init__(self) -> None:
        if self.edges not in EDGE_MODES:
            raise ConfigError(f"edges must be one of {EDGE_MODES}, got {self.edges!r}")
        if self.hotspot_ids not in HOTSPOT_ID_MODES:
            raise ConfigError(f"hotspot_ids must be one of {HOTSPOT_ID_MODES}, got {self.hotspot_ids!r}")
        if not self.hotspot_track_radius_m >= 0:
            raise ConfigError("hotspot_track_radius_m must be >= 0")
        if self.lookahead_samples < 1 or not self.lookahead_m > 0 or self.track_radius_m < 0:
            raise ConfigError("need lookahead_samples >= 1, lookahead_m > 0, track_radius_m >= 0")
        if min(self.complexity_per_speed_mps, self.value_at_risk_weight, self.medium_danger_factor) < 0 \
                or not 0.0 <= self.inert_ahead_factor <= 1.0:
            raise ConfigError("progression weights must be >= 0 and inert_ahead_factor in [0, 1]")
        if not 0.0 < self.burning_threshold <= self.hotspot_threshold <= 1.0:
            raise ConfigError("need 0 < burning_threshold <= hotspot_threshold <= 1")
        for name in ("min_hotspot_cells", "cells_per_agent", "max_agents_per_hotspot", "min_edge_cells_per_segment", "max_points"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1")
        if self.max_edge_segments is not None and self.max_edge_segments < 0:
            raise ConfigError("max_edge_segments must be >= 0")
        if self.danger_per_mps < 0 or self.heavy_hotspot_complexity < 0:
            raise ConfigError("danger_per_mps and heavy_hotspot_complexity must be >= 0")


def decompose_config_from(table: Mapping[str, object], src: str = "decompose", **fixed) -> DecomposeConfig:
    """A `DecomposeConfig` from a config file's table (the station's `[decompose]`): unknown
    keys, keys set elsewhere (`fixed`, e.g. edges from the top level) and wrong types are a
    ConfigError that names the key."""
    fields = {f.name: f for f in dataclasses.fields(DecomposeConfig)}
    out: dict[str, object] = dict(fixed)
    for key, value in table.items():
        if key not in fields or key in fixed:
            where = "is set at the top level" if key in fixed else f"is not one of {sorted(set(fields) - set(fixed))}"
            raise ConfigError(f"{src}: `{key}` {where}")
        default = fields[key].default
        if isinstance(value, bool) or (value is None and default is not None):
            ok = False
        elif isinstance(default, float) or default is None:
            ok = value is None or isinstance(value, (int, float))
            value = None if value is None else float(value)
        elif isinstance(default, int):
            ok = isinstance(value, int)
        else:
            ok = isinstance(value, type(default))
        if not ok:
            raise ConfigError(f"{src}: `{key}` must be like {default!r}, got {value!r}")
        out[key] = value
    if "max_edge_segments" in out and out["max_edge_segments"] is not None:
        if float(out["max_edge_segments"]) != int(out["max_edge_segments"]):  # type: ignore[arg-type]
            raise ConfigError(f"{src}: `max_edge_segments` must be a whole number")
        out["max_edge_segments"] = int(out["max_edge_segments"])  # type: ignore[arg-type]
    try:
        return DecomposeConfig(**out)  # type: ignore[arg-type]
    except ConfigError as e:
        raise ConfigError(f"{src}: {e}") from None


def _subsample(n: int, cap: int) -> np.ndarray:
    """Up to `cap` evenly spread indices into range(n), so geometry stays representative."""
    if n <= cap:
        return np.arange(n)
    return np.linspace(0, n - 1, cap).round().astype(np.int64)


def _points(east: np.ndarray, north: np.ndarray, cap: int) -> list[float]:
    idx = _subsample(len(east), cap)
    return np.stack([east[idx], north[idx]], axis=1).ravel().tolist()


@dataclass
class _Budget:
    """Agents not yet promised to an activity: all of them, and the MEDIUM+ ones."""

    total: int
    medium: int


def decompose(
    firemap: FireMap,
    agents: Sequence[AgentInfo],
    wind_en_mps,
    now_s: float,
    cfg: DecomposeConfig = DecomposeConfig(),
    tracker: EdgeTracker | None = None,
    terrain: Terrain | None = None,
    forecast: "Forecast | None" = None,
) -> list[Activity]:
    """Cut the current fire into activities sized to the fleet `agents`.

    With a `forecast` (phase1.forecast, hotspots = "forecast"), the predicted hotspot regions
    that touch no hotspot of the current map become hotspot activities too (ids "p-ROW-COL":
    `Activity.predicted`), staffed after the current hotspots and before the edge, sized like them
    from the predicted intensity: drones get there before the region flares.

    With `cfg.edges == "progression"` the edge segments are `tracker`'s (a fresh one if None:
    no history, so no measured advance) and `terrain`, when given, says what lies ahead of
    each segment and around each hotspot; "contour" ignores both.

    Guarantees: sum of r(w) <= len(agents); sum of r(w) over activities needing MEDIUM+ <=
    the number of MEDIUM and LARGE agents (so an assignment can staff every slot); ids match
    [a-z0-9_-]{1,32} and are stable while the fire's shape is; no fire (or no agents) -> [].
    """
    wind = np.asarray(wind_en_mps, dtype=np.float64).reshape(2)
    if not np.all(np.isfinite(wind)):
        log.warning("non-finite wind %s: using calm", wind)
        wind = np.zeros(2)
    win = _window(firemap, cfg, forecast)
    if win is None:
        return []
    burning = firemap.burning(cfg.burning_threshold, cfg.max_age_s, now_s, window=win)
    if not burning.any():
        return []
    if not agents:
        log.info("fire burns but no agents are known: no activities")
        return []
    origin = (win[0], win[2])
    intensity = np.where(burning, firemap.intensity[win[0]:win[1], win[2]:win[3]], np.float32(0.0))
    budget = _Budget(total=len(agents), medium=sum(1 for a in agents if a.group >= Group.MEDIUM))

    blab, n_comp = ndimage.label(burning, structure=_EIGHT)
    progression = cfg.edges == "progression"
    tracked = cfg.hotspot_ids == "tracked" or (cfg.hotspot_ids == "auto" and (progression or forecast is not None))
    if (progression or tracked) and tracker is None:
        tracker = EdgeTracker()
    names = tracker.hotspots if tracked and tracker is not None else None
    if names is not None:
        names.begin(burning.shape, origin, firemap.shape)
    hotspots = _hotspots(firemap, intensity, budget, cfg, n_edge_components=n_comp, terrain=terrain if progression else None,
                         names=names, origin=origin)
    if forecast is not None:
        hotspots += _predicted_hotspots(firemap, intensity, forecast, budget, cfg, n_comp, terrain if progression else None, names,
                                        window=win)
    if names is not None:
        names.commit()
    edges = _edges(firemap, intensity, burning, blab, n_comp, wind, budget, cfg, tracker if progression else None, terrain, now_s,
                   origin=origin)
    log.debug("decomposed: %d hotspots, %d edge segments, %d agents", len(hotspots), len(edges), len(agents))
    return hotspots + edges


# ---------------------------------------------------------------------------- the fire's box
def _bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(r0, r1, c0, c1) of the True cells of `mask`; None if there are none."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    r0, r1 = int(rows[0]), int(rows[-1]) + 1
    cols = np.flatnonzero(mask[r0:r1].any(axis=0))
    return r0, r1, int(cols[0]), int(cols[-1]) + 1


def _window(firemap: FireMap, cfg: DecomposeConfig, forecast: "Forecast | None") -> tuple[int, int, int, int] | None:
    """The block of the map that decomposition works on: every cell burning now (by intensity;
    the age filter only removes cells) and every cell the forecast calls a hotspot. Outside it
    nothing burns and nothing is predicted, so labels (numbered in raster order, which a block
    keeps), edges (outside the map counts as not burning, as outside the block does) and every
    figure are what the whole map gives, at the cost of the fire's size (issue 9 item 6)."""
    box = _bbox(firemap.intensity >= np.float32(cfg.burning_threshold))
    if box is None:
        return None
    if forecast is not None and forecast.prob.shape == firemap.shape:
        fw = forecast.window if forecast.window is not None and forecast.prob_threshold > 0 else (0, firemap.shape[0], 0, firemap.shape[1])
        pbox = _bbox(forecast.prob[fw[0]:fw[1], fw[2]:fw[3]] >= np.float32(forecast.prob_threshold))
        if pbox is not None:
            box = (min(box[0], fw[0] + pbox[0]), max(box[1], fw[0] + pbox[1]),
                   min(box[2], fw[2] + pbox[2]), max(box[3], fw[2] + pbox[3]))
    return box


# ---------------------------------------------------------------------------- hotspots
def _predicted_hotspots(firemap: FireMap, intensity: np.ndarray, forecast: "Forecast", budget: _Budget,
                        cfg: DecomposeConfig, n_edge_components: int, terrain: Terrain | None,
                        names: HotspotTracker | None = None, window: tuple[int, int, int, int] | None = None) -> list[Activity]:
    """Hotspot activities for the forecast's hotspot regions that are not hotspots yet
    (`intensity` and the labels are the `window` block of the map; None: the whole map)."""
    if forecast.prob.shape != firemap.shape:
        log.warning("forecast of shape %s for a map of %s: ignored", forecast.prob.shape, firemap.shape)
        return []
    r0, r1, c0, c1 = window if window is not None else (0, firemap.shape[0], 0, firemap.shape[1])
    pred = forecast.prob[r0:r1, c0:c1] >= np.float32(forecast.prob_threshold)
    lab, n = ndimage.label(pred, structure=_EIGHT)
    if n == 0:
        return []
    old = np.zeros(n + 1, dtype=bool)
    old[np.unique(lab[intensity >= np.float32(cfg.hotspot_threshold)])] = True
    old[0] = True
    new = ~old[lab]
    return _hotspots(firemap, np.where(new, np.maximum(forecast.intensity[r0:r1, c0:c1], np.float32(cfg.hotspot_threshold)),
                                       np.float32(0.0)),
                     budget, cfg, n_edge_components, terrain, hot=new, predicted=True, names=names, origin=(r0, c0))


def _hotspots(firemap: FireMap, intensity: np.ndarray, budget: _Budget, cfg: DecomposeConfig, n_edge_components: int,
              terrain: Terrain | None = None, hot: np.ndarray | None = None, predicted: bool = False,
              names: HotspotTracker | None = None, origin: tuple[int, int] = (0, 0)) -> list[Activity]:
    """Hotspot activities for the blobs of `hot` (default: the map at or above the threshold),
    weighted by `intensity`; `predicted` ones (from a forecast) get ids "p-..." (Activity.predicted).
    With `names` (tracked hotspot ids) the ids are the tracker's, else the centroid cell's.
    `intensity` and `hot` may be a block of the map whose first cell is `origin` (row, col)."""
    if hot is None:
        hot = intensity >= np.float32(cfg.hotspot_threshold)
    lab, n = ndimage.label(hot, structure=_EIGHT)
    if n == 0:
        return []
    flat = np.flatnonzero(lab)
    labels = lab.ravel()[flat]
    rows, cols = np.divmod(flat, lab.shape[1])
    # map cells from here on (integers, so every figure below is the whole map's to the bit)
    rows += origin[0]
    cols += origin[1]
    w = intensity.ravel()[flat].astype(np.float64)
    cells = np.bincount(labels, minlength=n + 1)[1:]
    wsum = np.bincount(labels, weights=w, minlength=n + 1)[1:]
    r_mean = np.bincount(labels, weights=w * rows, minlength=n + 1)[1:] / wsum
    c_mean = np.bincount(labels, weights=w * cols, minlength=n + 1)[1:] / wsum
    complexity = wsum * firemap.cell_area_ha
    if terrain is not None:  # progression: values at risk nearby make a hotspot more dangerous
        complexity = complexity * hotspot_factor(terrain, *firemap.cell_centre(r_mean, c_mean), cfg)
    keep = np.flatnonzero(cells >= cfg.min_hotspot_cells)  # component index (label - 1)
    if keep.size == 0:
        return []
    # Every region big enough is named before the fleet budget cuts: one left unstaffed this
    # cycle keeps its id for the next.
    tracked_ids = names.name(lab, cells >= cfg.min_hotspot_cells, r_mean, c_mean, predicted,
                             cfg.hotspot_track_radius_m / firemap.cell_m) if names is not None else None
    r_cell = np.rint(r_mean).astype(np.int64)
    c_cell = np.rint(c_mean).astype(np.int64)
    # Most complex first: with fewer agents than hotspots, the most complex are kept.
    keep = keep[np.lexsort((c_cell[keep], r_cell[keep], -complexity[keep]))]
    keep = keep[: max(0, budget.total)]
    want = np.clip(-(-cells[keep] // cfg.cells_per_agent), 1, cfg.max_agents_per_hotspot)
    heavy = complexity[keep] > cfg.heavy_hotspot_complexity

    # Pass 1: one agent each, MEDIUM where heavy and a MEDIUM+ agent is still unpromised.
    # A heavy hotspot in a fleet without spare medium/large drones is downgraded to SMALL:
    # D must produce activities the fleet can do (paper 3.1), and small drones on it beat none.
    k = len(keep)
    req = np.ones(k, dtype=np.int64)
    medium = np.zeros(k, dtype=bool)
    for i in range(k):
        if heavy[i] and budget.medium > 0:
            medium[i] = True
            budget.medium -= 1
    budget.total -= k
    if (heavy & ~medium).any():
        log.info("%d heavy hotspots downgraded to SMALL: no medium/large drones left", int((heavy & ~medium).sum()))
    # Pass 2: grow towards r(w), keeping one agent per burning component for its edge.
    spare = max(0, budget.total - min(budget.total, n_edge_components))
    for i in range(k):
        extra = min(int(want[i]) - 1, spare, budget.medium if medium[i] else spare)
        if extra <= 0:
            continue
        req[i] += extra
        spare -= extra
        budget.total -= extra
        if medium[i]:
            budget.medium -= extra

    member_order = np.argsort(labels, kind="stable")
    starts = np.concatenate([[0], np.cumsum(cells)])
    out: list[Activity] = []
    seen_ids: dict[str, int] = {}
    area_m2 = firemap.cell_area_m2
    for i, comp in enumerate(keep.tolist()):
        members = member_order[starts[comp] : starts[comp + 1]]
        east, north = firemap.cell_centre(rows[members], cols[members])
        ce, cn = firemap.cell_centre(r_mean[comp], c_mean[comp])
        if tracked_ids is not None:
            hid = tracked_ids[comp]  # unique by construction
        else:
            hid = f"{PREDICTED_PREFIX if predicted else 'h-'}{r_cell[comp]}-{c_cell[comp]}"
            if hid in seen_ids:  # two blobs with centroids in one cell (a ring around a spot)
                seen_ids[hid] += 1
                hid = f"{hid}-{seen_ids[hid]}"
            else:
                seen_ids[hid] = 0
        out.append(
            Activity(
                id=hid,
                type=ActivityType.FIGHT_HOTSPOT,
                target_east_m=float(ce),
                target_north_m=float(cn),
                radius_m=float(math.sqrt(cells[comp] * area_m2 / math.pi)),
                complexity=float(complexity[comp]),
                min_group=Group.MEDIUM if medium[i] else Group.SMALL,
                required_agents=int(req[i]),
                points_en_m=_points(east, north, cfg.max_points),
            )
        )
    return out


# ---------------------------------------------------------------------------- edges
def _allocate_segments(n_edge: np.ndarray, weight: np.ndarray, total: int, min_cells: int) -> np.ndarray:
    """Segments per component: >= 1 each where possible, the rest proportional to edge length,
    never more than the component's edge can carry (largest remainders, deterministic)."""
    k = np.zeros(len(n_edge), dtype=np.int64)
    if total <= 0 or len(n_edge) == 0:
        return k
    cap = np.maximum(1, n_edge // min_cells)
    if total < len(n_edge):
        # Not enough agents for every fire: the components with the most edge fire win.
        k[np.lexsort((np.arange(len(n_edge)), -weight))[:total]] = 1
        return k
    total = min(total, int(cap.sum()))
    quota = total * n_edge / n_edge.sum()
    k = np.clip(np.floor(quota).astype(np.int64), 1, cap)
    while k.sum() > total:  # the >= 1 floor overshot: take back where most over quota
        k[np.argmax(np.where(k > 1, k - quota, -np.inf))] -= 1
    while k.sum() < total:
        room = k < cap
        order = np.lexsort((np.arange(len(k)), -(quota - k)))
        order = order[room[order]][: total - int(k.sum())]
        k[order] += 1
    return k


def _edges(
    firemap: FireMap,
    intensity: np.ndarray,
    burning: np.ndarray,
    blab: np.ndarray,
    n_comp: int,
    wind: np.ndarray,
    budget: _Budget,
    cfg: DecomposeConfig,
    tracker: EdgeTracker | None = None,
    terrain: Terrain | None = None,
    now_s: float = 0.0,
    origin: tuple[int, int] = (0, 0),
) -> list[Activity]:
    """Edge activities; `intensity`, `burning` and `blab` may be a block of the map whose first
    cell is `origin` (row, col)."""
    if n_comp == 0 or budget.total <= 0:
        return []
    # Outside the map counts as not burning: a fire running off the known area still has an
    # edge there, which is where drones should look.
    p = np.pad(burning, 1, constant_values=False)
    not_n, not_s = ~p[2:, 1:-1], ~p[:-2, 1:-1]  # rows go north
    not_e, not_w = ~p[1:-1, 2:], ~p[1:-1, :-2]
    edge = burning & (not_n | not_s | not_e | not_w)
    er, ec = np.nonzero(edge)
    if er.size == 0:
        return []
    elab = blab[er, ec] - 1
    # Per-cell outward normal: towards the non-burning 4-neighbours.
    nrm_e = (not_e[er, ec].astype(np.float64) - not_w[er, ec])
    nrm_n = (not_n[er, ec].astype(np.float64) - not_s[er, ec])
    ew = intensity[er, ec].astype(np.float64)
    er, ec = er + origin[0], ec + origin[1]  # map cells from here on

    comp_cells = np.bincount(blab.ravel(), minlength=n_comp + 1)[1:]
    allr, allc = np.nonzero(burning)
    alab = blab[allr, allc] - 1
    allr, allc = allr + origin[0], allc + origin[1]
    cen_r = np.bincount(alab, weights=allr, minlength=n_comp) / np.maximum(comp_cells, 1)
    cen_c = np.bincount(alab, weights=allc, minlength=n_comp) / np.maximum(comp_cells, 1)
    n_edge = np.bincount(elab, minlength=n_comp)
    edge_fire = np.bincount(elab, weights=ew, minlength=n_comp)

    total = budget.total
    if cfg.max_edge_segments is not None:
        total = min(total, cfg.max_edge_segments)
    k = _allocate_segments(n_edge, edge_fire, total, cfg.min_edge_cells_per_segment)
    if k.sum() == 0:
        return []
    if tracker is not None:
        acts, medium_used = progression_edges(firemap, intensity, blab, n_comp, k, cen_r, cen_c, (er, ec), (nrm_e, nrm_n),
                                              wind, budget.medium, cfg, tracker, terrain, now_s, origin=origin)
        budget.medium -= medium_used
        budget.total -= len(acts)
        return acts

    # Order each component's edge cells by angle around its centroid, starting due west
    # (-pi): segment j of a component then keeps roughly the same stretch round to round.
    ang = np.arctan2(er - cen_r[elab], ec - cen_c[elab])
    order = np.lexsort((ec, er, ang, elab))
    keep = k[elab[order]] > 0
    order = order[keep]
    er, ec, elab, ew, nrm_e, nrm_n = er[order], ec[order], elab[order], ew[order], nrm_e[order], nrm_n[order]
    comp_start = np.concatenate([[0], np.cumsum(np.where(k > 0, n_edge, 0))])
    rank = np.arange(er.size) - comp_start[elab]
    seg_local = rank * k[elab] // n_edge[elab]  # balanced cut: equal cell counts per segment
    seg_offset = np.concatenate([[0], np.cumsum(k)])
    seg = seg_offset[elab] + seg_local
    n_seg = int(k.sum())

    east, north = firemap.cell_centre(er, ec)
    cnt = np.bincount(seg, minlength=n_seg).astype(np.float64)
    mean_e = np.bincount(seg, weights=east, minlength=n_seg) / cnt
    mean_n = np.bincount(seg, weights=north, minlength=n_seg) / cnt
    fire = np.bincount(seg, weights=ew, minlength=n_seg)
    ne = np.bincount(seg, weights=nrm_e, minlength=n_seg)
    nn = np.bincount(seg, weights=nrm_n, minlength=n_seg)
    seg_comp = np.repeat(np.arange(n_comp), k)
    # Where the neighbour normals cancel (a one-cell fire, a thin spike), fall back to the
    # direction from the component's centroid to the segment.
    cen_e, cen_n = firemap.cell_centre(cen_r[seg_comp], cen_c[seg_comp])
    weak = np.hypot(ne, nn) < 1e-9
    ne = np.where(weak, mean_e - cen_e, ne)
    nn = np.where(weak, mean_n - cen_n, nn)
    norm = np.hypot(ne, nn)
    norm[norm < 1e-9] = np.inf  # no direction at all: no danger
    danger = np.maximum(0.0, (ne * wind[0] + nn * wind[1]) / norm)
    complexity = fire * firemap.cell_area_ha * (1.0 + cfg.danger_per_mps * danger)

    # Target: the segment's edge cell nearest its mean (the mean of a curved stretch can lie
    # inside the fire or outside it; a real edge cell is where the work is).
    starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
    d2 = (east - mean_e[seg]) ** 2 + (north - mean_n[seg]) ** 2
    tgt = np.lexsort((d2, seg))[starts]
    te, tn = east[tgt], north[tgt]
    radius = np.maximum.reduceat(np.hypot(east - te[seg], north - tn[seg]), starts) + 0.5 * firemap.cell_m

    medium = np.zeros(n_seg, dtype=bool)
    cand = np.flatnonzero(danger >= cfg.medium_danger_mps)
    if cand.size and budget.medium > 0:
        cand = cand[np.lexsort((cand, -complexity[cand], -danger[cand]))][: budget.medium]
        medium[cand] = True
        budget.medium -= cand.size
    budget.total -= n_seg

    comp_of = seg_comp + 1  # the ndimage label, 1-based, as in the id
    local = np.arange(n_seg) - seg_offset[seg_comp]
    bounds = np.r_[starts, er.size]
    out: list[Activity] = []
    for s in range(n_seg):
        a, b = bounds[s], bounds[s + 1]
        out.append(
            Activity(
                id=f"e-{comp_of[s]}-{local[s]}",
                type=ActivityType.FIGHT_EDGE,
                target_east_m=float(te[s]),
                target_north_m=float(tn[s]),
                radius_m=float(radius[s]),
                complexity=float(complexity[s]),
                min_group=Group.MEDIUM if medium[s] else Group.SMALL,
                required_agents=1,
                points_en_m=_points(east[a:b], north[a:b], cfg.max_points),
            )
        )
    return out


__all__ = ["EDGE_MODES", "HOTSPOT_ID_MODES", "AgentInfo", "DecomposeConfig", "decompose", "decompose_config_from"]
