"""The drift benchmark's simulator ablations (benchmarks/bench_tunnel_drift.py ``ablated``, diagnosis only,
benchmarks/results/tunnel_drift.md 15): without the yaw wobble the true headings are the straight rail's; without
azimuth noise the detections lie at their true azimuth; an unknown name stops the bench."""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_tunnel_drift import ablated  # noqa: E402
from frontends.sim.tunnel import default_config, simulate_tunnel  # noqa: E402


def test_noyaw_leaves_the_rail_heading_and_noaz_the_true_azimuth() -> None:
    cfg = default_config(seed=3, length=4.0)
    plain = simulate_tunnel(cfg)
    assert np.ptp(plain.log.groundtruth.poses_xyt[:, 2]) > 1e-3  # the wobble is there as simulated
    flat = simulate_tunnel(ablated(cfg, "noyaw"))
    np.testing.assert_allclose(flat.log.groundtruth.poses_xyt[:, 2], flat.log.groundtruth.poses_xyt[0, 2], atol=1e-12)
    both = ablated(cfg, "noyaw+noaz")
    assert both.motion.yaw_amplitude == 0.0 and both.detection.azimuth_sigma_scale < 1e-5
    assert both.detection.noise_scale == cfg.detection.noise_scale  # range noise kept
    assert ablated(cfg, "") == cfg


def test_unknown_ablation_stops() -> None:
    with pytest.raises(SystemExit, match="unknown simulation ablation"):
        ablated(default_config(seed=0, length=4.0), "nowalls")
