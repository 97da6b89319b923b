"""Phase 1 perception fusion: FirePatch -> FireMap placement, time ordering, clipping, resampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ground_station.phase1.fusion import FireMap
from shared.codec import pack_array
from shared.errors import BadMessage
from shared.messages import Array, FirePatch


def patch(e0: float, n0: float, cell: float, img) -> FirePatch:
    return FirePatch(origin_east_m=e0, origin_north_m=n0, cell_m=cell, intensity=pack_array(np.asarray(img, dtype=np.uint8)))


def test_patch_lands_on_the_cells_it_covers():
    fm = FireMap(1000.0, 2000.0, 10.0, (20, 30))
    img = np.arange(1, 13, dtype=np.uint8).reshape(3, 4) * 20
    touched = fm.ingest(patch(1050.0, 2030.0, 10.0, img), time_s=7.0)
    assert touched == 12
    expect = np.zeros((20, 30), dtype=np.float32)
    expect[3:6, 5:9] = img / 255.0  # rows go north (30 m = 3 cells), cols east (50 m = 5 cells)
    np.testing.assert_allclose(fm.intensity, expect, rtol=1e-6)
    assert np.all(fm.last_seen_s[3:6, 5:9] == 7.0)
    seen = np.isfinite(fm.last_seen_s)
    assert seen.sum() == 12 and np.all(fm.last_seen_s[~seen] == -np.inf)
    # row 0 of the patch is its southern row: it must be at map row 3, not 5
    assert fm.intensity[3, 5] == pytest.approx(20 / 255.0)
    assert fm.intensity[5, 8] == pytest.approx(240 / 255.0)


def test_newer_overwrites_older_and_older_does_not():
    fm = FireMap(0.0, 0.0, 10.0, (10, 10))
    fm.ingest(patch(0.0, 0.0, 10.0, np.full((4, 4), 200)), time_s=10.0)
    fm.ingest(patch(20.0, 20.0, 10.0, np.full((4, 4), 50)), time_s=20.0)  # overlaps [2:4, 2:4]
    assert fm.intensity[3, 3] == pytest.approx(50 / 255)  # newer, and lower: fire went down
    assert fm.intensity[1, 1] == pytest.approx(200 / 255)
    assert fm.last_seen_s[3, 3] == 20.0 and fm.last_seen_s[1, 1] == 10.0
    # An old report arriving late only fills cells nobody has seen since.
    touched = fm.ingest(patch(0.0, 0.0, 10.0, np.full((8, 8), 255)), time_s=5.0)
    assert fm.intensity[3, 3] == pytest.approx(50 / 255) and fm.intensity[1, 1] == pytest.approx(200 / 255)
    assert fm.intensity[7, 0] == pytest.approx(1.0) and fm.last_seen_s[7, 0] == 5.0
    assert touched == 64 - 16 - 16 + 4
    # Same timestamp: both are true observations, keep the hotter.
    fm.ingest(patch(30.0, 30.0, 10.0, np.full((1, 1), 30)), time_s=20.0)
    assert fm.intensity[3, 3] == pytest.approx(50 / 255)
    fm.ingest(patch(30.0, 30.0, 10.0, np.full((1, 1), 90)), time_s=20.0)
    assert fm.intensity[3, 3] == pytest.approx(90 / 255)


def test_patch_over_the_map_edge_is_clipped_and_outside_is_ignored():
    fm = FireMap(0.0, 0.0, 10.0, (5, 5))
    img = (np.arange(16).reshape(4, 4) + 1) * 10
    touched = fm.ingest(patch(-20.0, 30.0, 10.0, img), time_s=1.0)  # cols -2..1, rows 3..6
    assert touched == 2 * 2
    np.testing.assert_allclose(fm.intensity[3:5, 0:2], img[0:2, 2:4] / 255.0, rtol=1e-6)
    assert np.count_nonzero(fm.intensity) == 4
    before = fm.intensity.copy()
    assert fm.ingest(patch(100.0, 0.0, 10.0, img), time_s=2.0) == 0
    assert fm.ingest(patch(-100.0, -100.0, 10.0, img), time_s=2.0) == 0
    np.testing.assert_array_equal(fm.intensity, before)


def test_coarser_patch_is_resampled_by_nearest_cell_centre():
    fm = FireMap(0.0, 0.0, 10.0, (6, 6))
    img = np.array([[10, 20], [30, 40]], dtype=np.uint8)
    fm.ingest(patch(0.0, 0.0, 20.0, img), time_s=1.0)  # each patch cell -> 2x2 map cells
    expect = np.kron(img, np.ones((2, 2))) / 255.0
    np.testing.assert_allclose(fm.intensity[:4, :4], expect, rtol=1e-6)
    assert np.count_nonzero(fm.intensity) == 16


def test_finer_patch_keeps_the_hottest_subcell():
    fm = FireMap(0.0, 0.0, 10.0, (3, 3))
    img = np.zeros((4, 4), dtype=np.uint8)
    img[1, 0] = 250  # a small intense spot inside map cell (0, 0)
    img[3, 3] = 100
    fm.ingest(patch(0.0, 0.0, 5.0, img), time_s=1.0)
    assert fm.intensity[0, 0] == pytest.approx(250 / 255)
    assert fm.intensity[1, 1] == pytest.approx(100 / 255)
    assert fm.intensity[0, 1] == 0.0 and fm.intensity[1, 0] == 0.0
    assert np.isfinite(fm.last_seen_s[:2, :2]).all() and not np.isfinite(fm.last_seen_s[2]).any()


def _reference(fm_shape, cell, e0, n0, pcell, img):
    """Per-cell reference: what every map cell should hold after one ingest (nan = untouched)."""
    rows, cols = fm_shape
    out = np.full(fm_shape, np.nan)
    if pcell >= cell:
        for r in range(rows):
            for c in range(cols):
                e, n = (c + 0.5) * cell, (r + 0.5) * cell
                pc, pr = math.floor((e - e0) / pcell), math.floor((n - n0) / pcell)
                if 0 <= pr < img.shape[0] and 0 <= pc < img.shape[1]:
                    out[r, c] = img[pr, pc] / 255.0
    else:
        for pr in range(img.shape[0]):
            for pc in range(img.shape[1]):
                e, n = e0 + (pc + 0.5) * pcell, n0 + (pr + 0.5) * pcell
                c, r = math.floor(e / cell), math.floor(n / cell)
                if 0 <= r < rows and 0 <= c < cols:
                    out[r, c] = max(0.0 if np.isnan(out[r, c]) else out[r, c], img[pr, pc] / 255.0)
    return out


@settings(max_examples=60, deadline=None)
@given(
    pcell=st.sampled_from([3.0, 5.0, 7.5, 10.0, 13.0, 20.0, 25.0]),
    e0=st.floats(-60, 120, allow_nan=False),
    n0=st.floats(-60, 120, allow_nan=False),
    shape=st.tuples(st.integers(1, 9), st.integers(1, 9)),
    seed=st.integers(0, 2**16),
)
def test_ingest_matches_a_per_cell_reference(pcell, e0, n0, shape, seed):
    img = np.random.default_rng(seed).integers(0, 256, size=shape, dtype=np.uint8)
    fm = FireMap(0.0, 0.0, 10.0, (8, 10))
    fm.ingest(patch(e0, n0, pcell, img), time_s=1.0)
    ref = _reference(fm.shape, 10.0, e0, n0, pcell, img)
    touched = ~np.isnan(ref)
    # Cell centres that fall exactly on a patch boundary may go either way; skip those.
    if pcell >= 10.0:
        centres_e = (np.arange(10) + 0.5) * 10.0
        centres_n = (np.arange(8) + 0.5) * 10.0
        on_edge_e = np.isclose(((centres_e - e0) / pcell) % 1.0, 0.0, atol=1e-9) | np.isclose(((centres_e - e0) / pcell) % 1.0, 1.0, atol=1e-9)
        on_edge_n = np.isclose(((centres_n - n0) / pcell) % 1.0, 0.0, atol=1e-9) | np.isclose(((centres_n - n0) / pcell) % 1.0, 1.0, atol=1e-9)
        ambiguous = on_edge_n[:, None] | on_edge_e[None, :]
    else:
        ambiguous = np.zeros(fm.shape, dtype=bool)
    ok = ~ambiguous
    np.testing.assert_array_equal(np.isfinite(fm.last_seen_s)[ok], touched[ok])
    np.testing.assert_allclose(fm.intensity[ok & touched], ref[ok & touched], rtol=1e-6)
    assert np.all(fm.intensity[ok & ~touched] == 0.0)


def test_burning_threshold_and_age():
    fm = FireMap(0.0, 0.0, 10.0, (2, 2))
    fm.ingest(patch(0.0, 0.0, 10.0, [[255, 5]]), time_s=0.0)
    fm.ingest(patch(0.0, 10.0, 10.0, [[128, 0]]), time_s=100.0)
    np.testing.assert_array_equal(fm.burning(), [[True, False], [True, False]])
    np.testing.assert_array_equal(fm.burning(0.6), [[True, False], [False, False]])
    np.testing.assert_array_equal(fm.burning(max_age_s=50.0, now_s=120.0), [[False, False], [True, False]])
    with pytest.raises(ValueError):
        fm.burning(max_age_s=50.0)


def test_cell_centre_and_cell_of_round_trip():
    fm = FireMap(-500.0, 250.0, 20.0, (16, 12))
    rows, cols = np.meshgrid(np.arange(16), np.arange(12), indexing="ij")
    e, n = fm.cell_centre(rows, cols)
    assert e[0, 0] == pytest.approx(-490.0) and n[0, 0] == pytest.approx(260.0)
    r2, c2 = fm.cell_of(e, n)
    np.testing.assert_array_equal(r2, rows)
    np.testing.assert_array_equal(c2, cols)
    r, c = fm.cell_of(-500.0 - 1e-6, 250.0)
    assert (int(r), int(c)) == (0, -1) and not fm.in_bounds(r, c)


def test_malformed_patches_are_bad_messages():
    fm = FireMap(0.0, 0.0, 10.0, (4, 4))
    with pytest.raises(BadMessage):
        fm.ingest(FirePatch(0.0, 0.0, 10.0, pack_array(np.zeros((2, 2), dtype=np.float32))), 1.0)
    with pytest.raises(BadMessage):
        fm.ingest(FirePatch(0.0, 0.0, 10.0, Array(dtype="uint8", shape=[2, 2], data=b"\x00")), 1.0)
    with pytest.raises(BadMessage):
        fm.ingest(patch(0.0, 0.0, 0.0, [[1]]), 1.0)
    with pytest.raises(BadMessage):
        fm.ingest(patch(float("nan"), 0.0, 10.0, [[1]]), 1.0)
    assert not fm.intensity.any()


# -- a whole round at once (issue 10 item 2) ------------------------------------------------------

def _random_round(rng: np.random.Generator, n: int, uniform: bool = False) -> tuple[list[FirePatch], list[float]]:
    """Patches like a swarm's (11 x 11 on the map's cell, some over the edge or off the map),
    with a few finer and coarser ones, repeated and older times, and malformed ones; with
    `uniform`, only the swarm's kind (on the grid or not, one time or several)."""
    patches, times = [], []
    one_time = uniform and rng.random() < 0.5
    for i in range(n):
        kind = rng.integers(6) if uniform else rng.integers(10)
        cell = 10.0 if kind < 7 else (4.0 if kind == 7 else 25.0)
        shape = (11, 11) if kind < 6 else tuple(int(x) for x in rng.integers(1, 7, size=2))
        e0, n0 = rng.uniform(-80.0, 260.0, size=2)
        img = rng.integers(0, 256, size=shape, dtype=np.uint8)
        p = patch(float(e0), float(n0), cell, img)
        if kind == 9 and rng.random() < 0.3:
            p = FirePatch(origin_east_m=float(e0), origin_north_m=float(n0), cell_m=cell,
                          intensity=Array(dtype="uint8", shape=[3, 3], data=b"\x00" * 5))  # malformed
        if uniform and rng.random() < 0.7:  # on the map's grid, as the simulated sensor places them
            p = patch(float(np.floor(e0 / 10.0) * 10.0), float(np.floor(n0 / 10.0) * 10.0), cell, img)
        patches.append(p)
        times.append(10.0 if one_time else float(rng.choice([5.0, 10.0, 10.0, 15.0])))
    return patches, times


@pytest.mark.parametrize("uniform", [False, True])
@pytest.mark.parametrize("seed", range(8))
def test_a_round_fused_at_once_equals_one_patch_at_a_time(seed: int, uniform: bool) -> None:
    rng = np.random.default_rng(seed)
    one, many = FireMap(0.0, 0.0, 10.0, (20, 24)), FireMap(0.0, 0.0, 10.0, (20, 24))
    for fm in (one, many):  # a map with history: some cells already seen at 10 s
        fm.ingest(patch(30.0, 30.0, 10.0, np.full((6, 6), 120)), time_s=10.0)
    patches, times = _random_round(rng, 60, uniform)
    bad = set()
    for i, (p, t) in enumerate(zip(patches, times)):
        try:
            one.ingest(p, t)
        except BadMessage:
            bad.add(i)
    _, refused = many.ingest_many(patches, times)
    assert set(refused) == bad and all(e.reason == "bad_array" for e in refused.values())
    np.testing.assert_array_equal(many.intensity, one.intensity)
    np.testing.assert_array_equal(many.last_seen_s, one.last_seen_s)


def test_a_round_fused_at_once_counts_the_cells_it_changed() -> None:
    fm = FireMap(0.0, 0.0, 10.0, (10, 10))
    n, refused = fm.ingest_many([patch(0.0, 0.0, 10.0, np.full((2, 2), 9)), patch(10.0, 10.0, 10.0, np.full((2, 2), 50))],
                                [1.0, 1.0])
    assert refused == {} and n == 7  # two 2 x 2 patches sharing one cell, which keeps the hotter
    assert fm.intensity[1, 1] == pytest.approx(50 / 255) and fm.intensity[0, 0] == pytest.approx(9 / 255)
    assert fm.ingest_many([], []) == (0, {})


def test_a_swarm_round_on_the_grid_inside_the_map_fuses_cell_for_cell() -> None:
    """The swarm's common case (every patch on the map's grid and inside it, one report time)
    takes the shortest path; it must still equal one patch at a time."""
    rng = np.random.default_rng(3)
    one, many = FireMap(0.0, 0.0, 10.0, (40, 40)), FireMap(0.0, 0.0, 10.0, (40, 40))
    patches = [patch(float(c * 10.0), float(r * 10.0), 10.0, rng.integers(0, 256, size=(11, 11), dtype=np.uint8))
               for r, c in rng.integers(0, 29, size=(200, 2))]
    for p in patches:
        one.ingest(p, 15.0)
    n, refused = many.ingest_many(patches, [15.0] * len(patches))
    assert refused == {} and n == int(np.isfinite(one.last_seen_s).sum())
    np.testing.assert_array_equal(many.intensity, one.intensity)
    np.testing.assert_array_equal(many.last_seen_s, one.last_seen_s)
