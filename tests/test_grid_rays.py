"""LogOddsGrid.update_ray_samples (compiled) against update_cells over the explicitly flattened ray samples: the
same log-odds bit for bit and the same observed cells (random rays, some leaving the grid)."""

import numpy as np

from fgslam.grid import GridSpec, LogOddsGrid


def test_ray_samples_equal_flattened_update_cells():
    rng = np.random.default_rng(2)
    spec = GridSpec(-3.0, -2.0, 0.1, 120, 60)
    n = 500
    o = rng.uniform([-4, -3], [10, 5], (n, 2))
    p = o + rng.normal(0, 4, (n, 2))
    w = rng.uniform(0, 1, n)
    step = 0.1
    lengths = np.maximum(np.linalg.norm(p - o, axis=1), 1e-9)
    n_steps = np.maximum((np.minimum(lengths, 6.0) / step).astype(int) - 1, 0)
    fast, ref = LogOddsGrid(spec), LogOddsGrid(spec)
    prior = rng.integers(0, spec.width * spec.height, 300)
    for g in (fast, ref):  # a prior state, so the clip acts on a sum
        g.update_cells(prior, 3.9)
    fast.update_ray_samples(o, p - o, lengths, n_steps, step, -0.2 * w)
    ray = np.repeat(np.arange(n), n_steps)
    offs = np.arange(n_steps.sum()) - np.repeat(np.cumsum(n_steps) - n_steps, n_steps)
    frac = (offs + 0.5) * step / lengths[ray]
    flat, inside = spec.flat_index(o[ray] + frac[:, None] * (p - o)[ray])
    ref.update_cells(flat[inside], -0.2 * w[ray][inside])
    assert inside.sum() < len(inside)  # some samples left the grid
    assert np.array_equal(fast.logodds, ref.logodds)
    assert np.array_equal(fast.observed, ref.observed)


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
