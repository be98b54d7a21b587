"""Ray updates of the log-odds grid without building the samples (issue 16): the same grid, bit for bit, as every
ray sample at once; and the map image."""

from __future__ import annotations

import numpy as np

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


def test_rays_equal_all_at_once_bit_for_bit() -> None:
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
    got.update_rays(o, p, w, miss=MISS, hit=HIT, max_ray=MAX_RAY)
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


def test_map_png_draws_tracks_at_their_cells(tmp_path):
    from PIL import Image

    from fgslam.grid import write_map_png

    spec = GridSpec(-1.0, -2.0, 0.1, 200, 40)  # 20 m x 4 m
    grey = np.full(spec.shape, 128, dtype=np.uint8)
    grey[0, :] = 0  # lowest row black: must end up at the bottom of the image
    track = np.column_stack([np.linspace(0, 15, 50), np.full(50, 1.0)])
    path = write_map_png(tmp_path / "m.png", spec, grey, ((track, (220, 30, 30), "est"),), min_width=800)
    img = np.asarray(Image.open(path).convert("RGB"))
    scale = 4  # ceil(800 / 200)
    assert img.shape == (40 * scale, 200 * scale, 3)
    assert np.all(img[-1, 300:, :] == 0)  # bottom row = lowest y (the scale bar sits at the left)
    row = int(round(img.shape[0] - (1.0 + 2.0) / 0.1 * scale))
    col = int(round((7.0 + 1.0) / 0.1 * scale))
    patch = img[row - 3 : row + 3, col - 1 : col + 2]
    assert np.any(np.all(patch == (220, 30, 30), axis=-1))
