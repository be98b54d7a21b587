"""The run's map outputs built from the log in chunks of scans (issue 16) equal the images of the all-at-once
build on a simulated run whose keyframes are marginalised (a 20 m window on a 60 m tunnel, simulated, seed 11),
and the log's chunks are its rows."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.drivers.tunnel import map_images, run_log
from fgslam.errors import InputError
from fgslam.grid import GridSpec, LogOddsGrid, hit_counts, normalised_hits, occupancy_to_trinary
from fgslam.slam.tunnel import TunnelSlamConfig, WindowConfig, detection_points_world
from frontends.sim.tunnel import default_config, simulate_tunnel


@pytest.fixture(scope="module")
def run():
    log = simulate_tunnel(default_config(seed=11, length=60.0)).log  # simulated, seed 11
    res = run_log(log, TunnelSlamConfig(window=WindowConfig(length_m=20.0, every_m=5.0)))
    return log, res


def _all_at_once(log, traj, weights, cfg):
    """The map build of the run's writers before issue 16's chunks: every detection's world point at once, one
    ``update_rays`` call, whole-grid probability and images."""
    world, origin = detection_points_world(traj.poses_xyt, log.scan, log.points_sensor_xy(), log.mount_xyt)
    keep = weights > 0
    spec = GridSpec.around(np.vstack([world[keep], traj.poses_xyt[:, :2]]), cfg.resolution, cfg.margin)
    hits = normalised_hits(hit_counts(spec, world[keep], weights[keep]))
    grid = LogOddsGrid(spec)
    grid.update_rays(origin[keep], world[keep], weights[keep], miss=cfg.miss, hit=cfg.hit, max_ray=cfg.max_ray)
    p = grid.probability()
    return (spec, occupancy_to_trinary(p, grid.observed), np.round(254.0 * (1.0 - hits)).astype(np.uint8),
            np.round(255.0 * (1.0 - p)).astype(np.uint8))


@pytest.mark.parametrize("weights", ["run", "revised"])
def test_chunked_map_equals_all_at_once_with_marginalised_keyframes(run, weights, monkeypatch) -> None:
    log, res = run
    assert len(res.backend.frozen_indices) > 100  # the window froze most keyframes of the run
    cfg = TunnelSlamConfig().map
    w = res.weights
    if weights == "revised":  # weights of a multipath revision: some 0 (left out), the rest in (0, 1]
        w = np.random.default_rng(0).choice([0.0, 0.3, 1.0], size=len(w))
    spec, occ, hits, grey = _all_at_once(log, res.trajectory, w, cfg)
    original = log.detection_chunks
    monkeypatch.setattr(type(log), "detection_chunks", lambda self, w_, **_: original(w_, scans_per_chunk=97))
    img = map_images(log, res.trajectory, w, cfg)
    assert img.spec == spec
    np.testing.assert_array_equal(img.occupancy, occ)
    np.testing.assert_array_equal(img.hits, hits)
    np.testing.assert_array_equal(img.grey, grey)
    assert (occ == 0).sum() > 100 and (occ == 254).sum() > 1000  # occupied and free cells in the map


def test_detection_chunks_are_the_rows_of_the_log(run) -> None:
    log, _ = run
    w = np.linspace(0.0, 1.0, log.n_detections)
    parts = list(log.detection_chunks(w, scans_per_chunk=250)())
    assert len(parts) == -(-log.n_scans // 250)
    np.testing.assert_array_equal(np.concatenate([p[0] for p in parts]), log.scan)
    np.testing.assert_array_equal(np.vstack([p[1] for p in parts]), log.points_sensor_xy())
    np.testing.assert_array_equal(np.concatenate([p[2] for p in parts]), w)
    with pytest.raises(InputError, match="weights must have"):
        log.detection_chunks(w[:-1])
