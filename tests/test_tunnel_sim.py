"""Tunnel simulator: determinism, the false-detection share, multipath geometry (eq. 4) and its files."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fgslam import se2
from fgslam.cli import main
from fgslam.io.radarlog import read_radar_log
from frontends.sim.tunnel import Variant, default_config, read_labels, simulate_tunnel


@pytest.fixture(scope="module")
def sim():
    return simulate_tunnel(default_config(seed=1, length=8.0))


def test_deterministic_for_a_seed(sim) -> None:
    again = simulate_tunnel(default_config(seed=1, length=8.0))
    np.testing.assert_array_equal(again.log.range, sim.log.range)
    np.testing.assert_array_equal(again.labels.klass, sim.labels.klass)
    other = simulate_tunnel(default_config(seed=2, length=8.0))
    assert other.log.n_detections != sim.log.n_detections or not np.allclose(other.log.range, sim.log.range)


def test_false_share_default_and_adjustable(sim) -> None:
    assert abs(sim.labels.false_share() - 0.39) < 0.02
    cfg = default_config(seed=1, length=8.0)
    low = simulate_tunnel(replace(cfg, false=replace(cfg.false, false_share=0.2)))
    assert abs(low.labels.false_share() - 0.2) < 0.02
    kinds = set(sim.labels.klass)
    assert kinds == {"true", "multipath", "mirror", "clutter"}


def _geometric_range(sim, rows: np.ndarray) -> np.ndarray:
    log = sim.log
    sensor = se2.compose(log.groundtruth.poses_xyt[log.scan[rows]], np.broadcast_to(log.mount_xyt, (len(rows), 3)))
    pts = sim.scene.points_xy[sim.labels.scatterer[rows]]
    d = np.linalg.norm(pts - sensor[:, :2], axis=1)
    return d - sim.scene.radius[sim.labels.scatterer[rows]]


def test_true_detections_sit_on_their_scatterers(sim) -> None:
    lab = sim.labels
    rows = np.flatnonzero((lab.klass == "true") & (lab.scatterer > 0))  # row 0 (wall) slides, checked below
    resid = sim.log.range[rows] - _geometric_range(sim, rows)
    assert np.abs(np.median(resid)) < 0.05
    assert np.quantile(np.abs(resid), 0.95) < 0.35  # 0.1 m noise + small car bounce offsets
    wall = np.flatnonzero((lab.klass == "true") & (lab.scatterer == 0))
    y_sensor = sim.log.groundtruth.poses_xyt[sim.log.scan[wall], 1]
    np.testing.assert_allclose(sim.log.range[wall], sim.scene.far_wall_y - y_sensor, atol=0.5)


def test_multipath_ghosts_follow_eq4(sim) -> None:
    """n-bounce ghosts lie beyond their target by 0.5 (n-1) R3 with R3 in [r3_min, r3_max], same azimuth."""
    lab, cfg = sim.labels, sim.config.false
    rows = np.flatnonzero(lab.klass == "multipath")
    assert set(np.unique(lab.bounces[rows])) <= {3, 5, 7}
    extra = (sim.log.range[rows] - _geometric_range(sim, rows)) / (0.5 * (lab.bounces[rows] - 1))
    lo, hi = cfg.r3_min, cfg.r3_max
    inside = (extra > lo - 0.3) & (extra < hi + 0.3)  # 0.1 m range noise (two draws) and bounce offsets
    assert inside.mean() > 0.97
    # R3 varies from scan to scan: ghosts of one scatterer spread in range
    sid = np.bincount(lab.scatterer[rows]).argmax()
    same = rows[lab.scatterer[rows] == sid]
    assert np.std(sim.log.range[same] - _geometric_range(sim, same)) > 0.2


def test_encoder_has_the_scale_bias(sim) -> None:
    gt = sim.log.groundtruth.poses_xyt[:, 0]
    odo = sim.log.odometry.poses_xyt[:, 0]
    ratio = (odo[-1] - odo[0]) / (gt[-1] - gt[0])
    assert abs(ratio - (1 + sim.config.encoder.scale_error)) < 0.005
    assert np.all(sim.log.odometry.poses_xyt[:, 1:] == 0)
    sway = sim.log.groundtruth.poses_xyt[:, 1]
    assert 0.003 < np.std(sway) < 0.05


def test_shuttle_revisits() -> None:
    s = simulate_tunnel(default_config(seed=0, variant=Variant.SHUTTLE, length=6.0))
    x = s.log.groundtruth.poses_xyt[:, 0]
    assert np.any(np.diff(x) < -1e-3) and x[-1] == pytest.approx(6.0, abs=0.01)
    assert x.max() == pytest.approx(6.0, abs=0.01)


def test_cli_writes_a_readable_log_and_refuses_to_overwrite(tmp_path, capsys) -> None:
    out = tmp_path / "log"
    assert main(["simulate", "tunnel", str(out), "--seed", "3", "--length", "3"]) == 0
    log = read_radar_log(out)
    labels = read_labels(out / "labels.csv")
    assert len(labels.klass) == log.n_detections
    assert log.meta_extra["simulated"]["seed"] == 3
    assert log.rail is not None and log.odometry is not None and log.groundtruth is not None
    for name in ("scene.csv", "scene.yaml", "sim_config.yaml"):
        assert (out / name).is_file()
    before = (out / "detections.csv").read_bytes()
    assert main(["simulate", "tunnel", str(out), "--seed", "4", "--length", "3"]) == 1
    assert "already holds results" in capsys.readouterr().err
    assert (out / "detections.csv").read_bytes() == before
