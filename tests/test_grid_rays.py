"""Streamed ray updates of the log-odds grid (issue 16): the same grid, bit for bit, as every ray sample at once."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.grid import GridSpec, LogOddsGrid

RES, MISS, HIT, MAX_RAY = 0.1, 0.2, 0.85, 30.0


def _all_at_once(spec, o, p, w):
    """The algorithm ``detection_maps`` used before streaming (4dad50f): every sample of every ray in one array,
    with the grid update of that commit written out (``(logodds, observed)``)."""
    n = spec.width * spec.height
    logodds, observed = np.zeros(spec.shape), np.zeros(spec.shape, dtype=bool)

    def update(flat, inc):
        nonlocal logodds
        logodds = np.clip(logodds + np.bincount(flat, weights=inc, minlength=n).reshape(spec.shape), -4.0, 4.0)
        observed[...] |= np.bincount(flat, minlength=n).reshape(spec.shape) > 0

    length = np.minimum(np.linalg.norm(p - o, axis=1), MAX_RAY)
    n_steps = np.maximum((length / RES).astype(int) - 1, 0)
    if n_steps.sum() > 0:
        ray = np.repeat(np.arange(len(o)), n_steps)
        offs = np.arange(n_steps.sum()) - np.repeat(np.cumsum(n_steps) - n_steps, n_steps)
        frac = (offs + 0.5) * RES / np.maximum(np.linalg.norm(p - o, axis=1), 1e-9)[ray]
        flat, inside = spec.flat_index(o[ray] + frac[:, None] * (p - o)[ray])
        update(flat[inside], -MISS * w[ray][inside])
    flat, inside = spec.flat_index(p)
    update(flat[inside], HIT * w[inside])
    return logodds, observed


@pytest.mark.parametrize("max_samples", [1, 37, 1000, 1 << 18])
def test_streamed_rays_equal_all_at_once_bit_for_bit(max_samples) -> None:
    rng = np.random.default_rng(4)
    n = 400
    o = np.column_stack([rng.uniform(0, 20, n), rng.normal(0, 0.05, n)])
    a = rng.uniform(0.3, 2.8, n)
    r = rng.uniform(0.05, 40.0, n)  # some shorter than a cell, some beyond max_ray
    p = o + r[:, None] * np.column_stack([np.cos(a), np.sin(a)])
    w = rng.uniform(0, 1, n)
    spec = GridSpec.around(np.vstack([o, p[: n // 2]]), RES, 1.0)  # half the hits fall outside the grid
    ref = _all_at_once(spec, o, p, w)
    got = LogOddsGrid(spec)
    got.update_rays(o, p, w, miss=MISS, hit=HIT, max_ray=MAX_RAY, max_samples=max_samples)
    ref_logodds, ref_observed = ref
    np.testing.assert_array_equal(got.logodds, ref_logodds)
    np.testing.assert_array_equal(got.observed, ref_observed)
    assert ref_observed.sum() > 1000 and (ref_logodds < 0).any() and (ref_logodds > 0).any()
    assert got.logodds.shape == spec.shape and got.logodds.flags.c_contiguous


def test_streamed_rays_without_rays() -> None:
    spec = GridSpec.around(np.array([[0.0, 0.0], [1.0, 1.0]]), RES, 1.0)
    grid = LogOddsGrid(spec)
    grid.update_rays(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), miss=MISS, hit=HIT, max_ray=MAX_RAY)
    assert not grid.observed.any()
    grid.update_rays(np.zeros((1, 2)), np.array([[0.05, 0.0]]), np.ones(1), miss=MISS, hit=HIT, max_ray=MAX_RAY)
    assert grid.observed.sum() == 1 and grid.logodds.max() == HIT  # a hit within one cell: no free samples
    grid.update_cells(np.array([0, 0, 5]), np.array([3.0, 3.0, -9.0]))  # repeated cells add up, then clamp
    assert grid.logodds.reshape(-1)[0] == 4.0 and grid.logodds.reshape(-1)[5] == -4.0
    assert grid.observed.reshape(-1)[[0, 5]].all()
