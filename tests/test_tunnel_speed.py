"""The per-scan hot path of the tunnel radar SLAM (fgslam/slam/tunnel.py) against the numpy code it replaced: the
shadow gate's compiled pair test gives the masks of the former (N,N) comparison, bit for bit, on random scans with
NaN RCS, repeated azimuths, ranges within the margin and the small sizes (0, 1, 2 detections)."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.slam.tunnel import ShadowGateConfig, _shadowed_one_scan


def _shadowed_ref(r, a, rcs, azimuth_sigma, cfg, max_neighbours=8):
    """The former numpy implementation (one (N,N) comparison)."""
    q = np.where(np.isnan(rcs), -np.inf, rcs)
    gate = np.minimum(cfg.sigmas * np.sqrt(2.0) * np.asarray(azimuth_sigma, dtype=float), np.radians(cfg.window_deg))
    order = np.argsort(a, kind="stable")
    r_o, a_o, q_o, g_o = r[order], a[order], q[order], gate[order]
    idx = np.arange(len(order))
    near = np.abs(idx[:, None] - idx[None, :])
    cond = ((near >= 1) & (near <= max_neighbours) & (np.abs(a_o[None, :] - a_o[:, None]) < g_o[:, None])
            & (r_o[None, :] < r_o[:, None] - cfg.margin) & (q_o[None, :] >= q_o[:, None] - cfg.rcs_db))
    out = np.zeros(len(order), dtype=bool)
    out[order] = cond.any(axis=1)
    return out


@pytest.mark.parametrize("seed", range(6))
def test_shadow_gate_matches_numpy_code(seed) -> None:
    rng = np.random.default_rng(seed)
    configs = [ShadowGateConfig(), ShadowGateConfig(sigmas=1.0, window_deg=1.0, margin=0.0, rcs_db=3.0),
               ShadowGateConfig(margin=2.0, rcs_db=-5.0)]
    flagged = 0
    for trial in range(300):
        n = int(rng.choice([0, 1, 2, 3, 10, 40, 120]))
        a = rng.uniform(-1.0, 1.0, n)
        if n > 3 and trial % 3 == 0:
            a[: n // 2] = np.round(a[: n // 2], 2)  # repeated azimuths: the stable sort decides the neighbours
        r = rng.uniform(0.5, 40.0, n)
        if n > 3 and trial % 4 == 0:
            r[1::2] = r[::2][: len(r[1::2])] - 0.3  # exactly at the margin
        q = rng.normal(5.0, 8.0, n)
        q[rng.random(n) < 0.2] = np.nan
        sig = rng.uniform(0.002, 0.05, n)
        for cfg in configs:
            got = _shadowed_one_scan(r, a, q, sig, cfg)
            np.testing.assert_array_equal(got, _shadowed_ref(r, a, q, sig, cfg))
            flagged += int(got.sum())
    assert flagged > 100  # the scenes do shadow detections (the comparison is not all-False)
