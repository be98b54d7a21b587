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
