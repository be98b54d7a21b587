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


def test_default_scene_is_the_default_family_and_families_differ() -> None:
    from frontends.sim.tunnel import FAMILIES, family_config

    base = default_config(seed=7, length=6.0)
    fam = family_config("default", 7, length=6.0)
    a, b = simulate_tunnel(base), simulate_tunnel(fam)
    np.testing.assert_array_equal(a.log.range, b.log.range)
    assert b.log.meta_extra["simulated"]["family"] == "default" and "family" not in a.log.meta_extra["simulated"]
    widths = {name: family_config(name, f.first_seed, length=6.0).scene.width for name, f in FAMILIES.items()}
    assert widths["wide"] > 10.5 and widths["narrow"] < 7.6
    # the same seed always gives the same family scene; the seed range is enforced
    assert family_config("wide", 1003).scene.width == family_config("wide", 1003).scene.width
    from fgslam.errors import ConfigError

    with pytest.raises(ConfigError, match="seeds 1000..1999"):
        family_config("wide", 3)
    with pytest.raises(ConfigError, match="unknown tunnel family"):
        family_config("cave", 3)


def test_harsh_family_limits_detections_and_has_moving_objects() -> None:
    from frontends.sim.tunnel import family_config

    cfg = family_config("harsh", 4002, length=12.0)
    sim = simulate_tunnel(cfg)
    per_scan = np.bincount(sim.log.scan)
    assert per_scan.max() <= cfg.detection.max_detections
    moving = sim.labels.klass == "moving"
    assert moving.any() and np.all(sim.labels.scatterer[moving] <= -2)
    kinds = set(sim.scene.kind_of(np.arange(len(sim.scene.kind))))
    assert {"road", "near_wall"} <= kinds
    # the mount yaw in meta.yaml is the yawed installation, the truth differs by the calibration error
    assert abs(sim.log.mount_xyt[2] - (np.pi / 2 + np.radians(cfg.detection.mount_yaw_offset_deg))) < 1e-9


def test_stopgo_encoder_slips_and_lags() -> None:
    from frontends.sim.tunnel import family_config

    cfg = family_config("stopgo", 5001, length=12.0)
    sim = simulate_tunnel(cfg)
    gt = sim.log.groundtruth.poses_xyt[:, 0]
    odo = sim.log.odometry.poses_xyt[:, 0]
    ratio = (odo[-1] - odo[0]) / (gt[-1] - gt[0])
    assert ratio < 1 + cfg.encoder.scale_error - 0.01  # slip episodes lose motion
    # without slips and scale error, the clock offset alone delays the encoder by time_offset_s
    enc = replace(cfg.encoder, slip_episodes=0, scale_error=0.0, sigma_per_sqrt_m=0.0)
    lag = simulate_tunnel(replace(cfg, encoder=enc))
    moving = np.flatnonzero(np.abs(np.gradient(gt)) > 1e-3)
    t = lag.log.groundtruth.stamps
    expected = np.interp(t - enc.time_offset_s, t, gt)
    np.testing.assert_allclose(lag.log.odometry.poses_xyt[moving, 0], expected[moving], atol=1e-9)


def test_curved_family_follows_its_polyline_rail() -> None:
    from frontends.sim.tunnel import family_config

    sim = simulate_tunnel(family_config("curved", 6001, length=30.0))
    log = sim.log
    assert not log.rail.is_straight
    gt = log.groundtruth.poses_xyt
    lat = log.rail.residual(gt)
    assert np.sqrt(np.mean(lat[:, 0] ** 2)) < 0.05 and np.sqrt(np.mean(lat[:, 1] ** 2)) < 0.01
    np.testing.assert_allclose(log.rail.residual(log.odometry.poses_xyt), 0.0, atol=1e-9)
    assert abs(gt[-1, 2]) > 0.05  # the track turned
    # true detections still sit on their scatterers (curved geometry, ranges in the world frame)
    lab = sim.labels
    rows = np.flatnonzero((lab.klass == "true") & (lab.scatterer > 0))
    resid = log.range[rows] - _geometric_range(sim, rows)
    assert np.abs(np.median(resid)) < 0.05 and np.quantile(np.abs(resid), 0.95) < 0.35
    # the far wall's return lies at the wall offset across the track
    wall = np.flatnonzero((lab.klass == "true") & (lab.scatterer == 0))
    across = sim.scene.far_wall_y - log.rail.locate(gt[log.scan[wall], :2])[3]
    np.testing.assert_allclose(log.range[wall], across, atol=0.5)


def test_cli_family_option(tmp_path) -> None:
    out = tmp_path / "curved"
    assert main(["simulate", "tunnel", str(out), "--family", "curved", "--seed", "6002", "--length", "4"]) == 0
    log = read_radar_log(out)
    assert log.meta_extra["simulated"]["family"] == "curved" and not log.rail.is_straight
    assert main(["simulate", "tunnel", str(tmp_path / "x"), "--family", "wide", "--seed", "5"]) == 1
