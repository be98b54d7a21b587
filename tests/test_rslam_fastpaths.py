"""R-SLAM fast paths (issue 7, speed): the upsampled merge of a coarser rendering, and the per-version caches of
the map's pyramid level and box means, against their direct definitions."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.errors import InputError
from frontends.rslam import PowerMap, PowerMapConfig
from frontends.rslam.render import Patch


def test_upsampled_merge_is_bilinear_in_the_coarse_patch():
    cfg = PowerMapConfig(resolution=0.2, hit_level=0.5, confidence_k=1e-9)  # every cell a hit: value = mean power
    H, W = 6, 8
    iy, ix = np.mgrid[0:H, 0:W]
    ramp = (3.0 + 0.5 * ix + 0.25 * iy).astype(np.float32)  # linear in the coarse cell centres
    pm = PowerMap(cfg)
    pm.add(Patch(3, -2, 0.4, ramp, np.ones_like(ramp, bool)))
    fine = pm.crop(6, -4, 2 * W, 2 * H)  # the 0.2 m cells under the patch
    fy, fx = np.mgrid[0 : 2 * H, 0 : 2 * W]
    cx, cy = (fx + 0.5) / 2 - 0.5, (fy + 0.5) / 2 - 0.5  # fine centres in coarse cell coordinates
    inner = (cx >= 0) & (cx <= W - 1) & (cy >= 0) & (cy <= H - 1)
    assert np.allclose(fine[inner], (3.0 + 0.5 * cx + 0.25 * cy)[inner], atol=1e-5)
    assert int(pm.n_obs.sum()) == 4 * H * W
    with pytest.raises(InputError):
        pm.add(Patch(0, 0, 0.3, ramp, np.ones_like(ramp, bool)))


def test_cached_pyramid_and_box_means_follow_the_map():
    rng = np.random.default_rng(0)
    pm = PowerMap(PowerMapConfig(resolution=0.2, hit_level=5.0))
    vals = rng.uniform(0, 20, (300, 300)).astype(np.float32)
    pm.add(Patch(-40, 17, 0.2, vals, np.ones_like(vals, bool)))
    for _ in range(2):  # the second pass reads the caches after a new merge: they must have been refreshed
        direct = np.zeros((64 * 8, 64 * 8), np.float32)
        direct[:] = pm.crop(-256, -256, 64 * 8, 64 * 8)
        assert np.allclose(pm.crop(-256, -256, 64, 64, factor=8),
                           direct.reshape(64, 8, 64, 8).mean(axis=(1, 3)), atol=1e-5)
        box = pm.crop(-50, 10, 120, 90, box=2)
        raw = pm.crop(-50, 10, 121, 91)
        assert np.allclose(box, (raw[:-1, :-1] + raw[1:, :-1] + raw[:-1, 1:] + raw[1:, 1:]) / 4, atol=1e-5)
        pm.add(Patch(-40, 17, 0.2, vals[::-1].copy(), np.ones_like(vals, bool)))
