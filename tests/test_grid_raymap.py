"""The map built from chunks of rays (``fgslam.grid.RayMap``, issue 16) against one ``LogOddsGrid.update_rays`` call
and one ``hit_counts`` on every ray at once: the same numbers bit for bit, in the unit-weight count mode and after
a weight other than 1 turns the counts into float sums; and the images made from it block by block."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgslam.errors import InputError
from fgslam.grid import (GridSpec, LogOddsGrid, RayMap, finite_bounds, hit_counts, merge_bounds, normalised_hits,
                         occupancy_to_trinary)

RES, MISS, HIT, MAX_RAY = 0.1, 0.2, 0.85, 30.0


def _rays(seed: int, n: int):
    rng = np.random.default_rng(seed)
    o = np.column_stack([rng.uniform(0, 20, n), rng.normal(0, 0.05, n)])
    a = rng.uniform(0.3, 2.8, n)
    r = rng.uniform(0.05, 40.0, n)  # some within one cell, some beyond max_ray
    p = o + r[:, None] * np.column_stack([np.cos(a), np.sin(a)])
    spec = GridSpec.around(np.vstack([o, p[: n // 2]]), RES, 1.0)  # half the hits fall outside the grid
    return rng, spec, o, p


def _reference(spec, o, p, w):
    grid = LogOddsGrid(spec)
    grid.update_rays(o, p, w, miss=MISS, hit=HIT, max_ray=MAX_RAY)
    return hit_counts(spec, p, w), grid


def _chunked(spec, o, p, w, cuts):
    rays = RayMap(spec, MISS, HIT, MAX_RAY)
    for a, b in zip(cuts[:-1], cuts[1:]):
        rays.add(o[a:b], p[a:b], w[a:b])
    return rays


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["unit", "weighted", "unit then weighted"]),
       st.lists(st.integers(0, 300), max_size=6))
def test_chunks_equal_one_update_bit_for_bit(seed, weights, cuts) -> None:
    n = 300
    rng, spec, o, p = _rays(seed, n)
    w = {"unit": np.ones(n), "weighted": rng.uniform(0.01, 1.0, n),
         "unit then weighted": np.where(np.arange(n) < n // 2, 1.0, rng.uniform(0.01, 1.0, n))}[weights]
    ref_counts, ref = _reference(spec, o, p, w)
    rays = _chunked(spec, o, p, w, sorted({0, n, *cuts}))
    assert rays.counting == (weights == "unit")
    counts, grid = rays.logodds_grid()
    np.testing.assert_array_equal(grid.logodds, ref.logodds)
    np.testing.assert_array_equal(grid.observed, ref.observed)
    np.testing.assert_array_equal(counts, ref_counts)
    assert ref.observed.sum() > 500 and (ref.logodds < 0).any() and (ref.logodds > 0).any()


@pytest.mark.parametrize("unit", [True, False])
def test_images_block_by_block_equal_the_whole_grid(unit) -> None:
    """The images of ``RayMap.images`` (a few rows at a time) are those made from the whole reference grids, as
    the run's writers made them before; the log-odds reach both clamps, so the clamping order is exercised."""
    n = 3000
    rng, spec, o, p = _rays(7, n)
    p[: n // 3] = p[0]  # a thousand hits in one cell: log-odds clamped at +4
    w = np.ones(n) if unit else rng.uniform(0.05, 1.0, n)
    ref_counts, ref = _reference(spec, o, p, w)
    assert ref.logodds.max() == 4.0 and ref.logodds.min() == -4.0
    img = _chunked(spec, o, p, w, [0, 1000, 1001, n]).images(block_cells=3 * spec.width + 5)  # blocks of 3 rows
    prob = ref.probability()
    np.testing.assert_array_equal(img.occupancy, occupancy_to_trinary(prob, ref.observed))
    np.testing.assert_array_equal(img.grey, np.round(255.0 * (1.0 - prob)).astype(np.uint8))
    np.testing.assert_array_equal(img.hits, np.round(254.0 * (1.0 - normalised_hits(ref_counts))).astype(np.uint8))
    assert img.occupancy.dtype == np.uint8 and img.occupancy.shape == spec.shape


def test_count_overflow_turns_to_sums() -> None:
    """Before int32 counts could overflow, the map switches to float sums (same numbers)."""
    n = 200
    _, spec, o, p = _rays(3, n)
    w = np.ones(n)
    rays = RayMap(spec, MISS, HIT, MAX_RAY)
    rays.add(o[:100], p[:100], w[:100])
    rays._n_added = 2**31 - 10  # as if two billion samples had been added
    rays.add(o[100:], p[100:], w[100:])
    assert not rays.counting
    counts, grid = rays.logodds_grid()
    ref_counts, ref = _reference(spec, o, p, w)
    np.testing.assert_array_equal(grid.logodds, ref.logodds)
    np.testing.assert_array_equal(counts, ref_counts)


@pytest.mark.parametrize("cuts", [[0, 70_000], [0, 30_000, 30_001, 65_000, 70_000]])
def test_uint16_counts_turn_to_int32_before_they_overflow(cuts) -> None:
    """70,000 rays along the same line (every crossed cell sampled once or twice per ray, up to 140,000 times) and
    68,000 hits in one cell: the uint16 counts become int32 before one passes 65,535; the same numbers as the
    one-call reference, and a map of a few rays stays uint16 (4 bytes per cell)."""
    n = 70_000
    rng = np.random.default_rng(5)
    o = np.column_stack([np.full(n, 0.05), np.full(n, 0.05)]) + rng.uniform(0, 0.05, (n, 2))
    p = o + np.array([1.2, 0.7])
    p[:68_000] = [1.33, 0.77]
    spec = GridSpec(-0.5, -0.5, RES, 25, 20)
    w = np.ones(n)
    ref_counts, ref = _reference(spec, o, p, w)
    rays = _chunked(spec, o, p, w, cuts)
    assert rays.counting and rays._miss_n.dtype == np.int32 and rays._hit_n.dtype == np.int32
    counts, grid = rays.logodds_grid()
    np.testing.assert_array_equal(grid.logodds, ref.logodds)
    np.testing.assert_array_equal(grid.observed, ref.observed)
    np.testing.assert_array_equal(counts, ref_counts)
    assert counts.max() == 68_000
    small = _chunked(spec, o[:500], p[:500], w[:500], [0, 500])
    assert small._miss_n.dtype == np.uint16 and small._hit_n.dtype == np.uint16


def test_bad_rays_are_input_errors() -> None:
    spec = GridSpec(0.0, 0.0, RES, 10, 10)
    rays = RayMap(spec, MISS, HIT, MAX_RAY)
    with pytest.raises(InputError, match="2 origins but 1 points"):
        rays.add(np.zeros((2, 2)), np.ones((1, 2)), np.ones(1))
    with pytest.raises(InputError, match="weights must be > 0"):
        rays.add(np.zeros((1, 2)), np.ones((1, 2)), np.zeros(1))


def test_bounds_in_chunks_size_the_same_grid() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 30, (500, 2))
    pts[7] = np.nan
    bounds = (None, None)
    for chunk in np.array_split(pts, 9):
        bounds = merge_bounds(bounds, finite_bounds(chunk))
    assert GridSpec.around_bounds(*bounds, 0.1, 2.0) == GridSpec.around(pts, 0.1, 2.0)
    assert merge_bounds(finite_bounds(np.full((2, 2), np.nan)), (None, None)) == (None, None)
    with pytest.raises(InputError, match="zero finite points"):
        GridSpec.around_bounds(None, None, 0.1)
