"""Multipath revision: signature maths on hand-made scenes, walls, STMR weights, and classification on a simulated
tunnel with ground-truth poses (labels from the simulator)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fgslam import se2
from fgslam.errors import ConfigError
from fgslam.grid import GridSpec
from frontends.multipath import (
    DetectionClass,
    Evidence,
    MultipathConfig,
    RevisionMode,
    behind_walls,
    classify_detections,
    density_baseline,
    fit_walls,
    point_statistics,
    scattering_signature,
    sensor_poses,
    shadowed_by_stronger,
    stmr_weights,
    visibility_hit_ratio,
    visible_scan_counts,
    world_points,
)
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel


def test_signature_of_a_point_seen_from_three_positions():
    """A point at (0, 5) seen from x = -5, 0, 5 spans 90 degrees; a ghost hit once spans 0."""
    sensors = np.array([[-5.0, 0.0, np.pi / 2], [0.0, 0.0, np.pi / 2], [5.0, 0.0, np.pi / 2]])
    target = np.array([0.05, 5.05])  # the centre of a 0.1 m cell
    pts = np.vstack([target, target, target, [3.0, 8.0]])
    scan = np.array([0, 1, 2, 1])
    spec = GridSpec(-10.0, -10.0, 0.1, 200, 200)  # cell centres at multiples of 0.1 plus 0.05
    sig = scattering_signature(scan, pts, sensors, cell_size=0.1, spec=spec)
    expected = np.arctan2(5.05, 0.05 - 5.0) - np.arctan2(5.05, 0.05 + 5.0)
    assert np.allclose(sig.theta_range[:3], expected)
    assert np.isclose(np.degrees(expected), 89.4, atol=0.2)
    assert sig.theta_range[3] == 0.0
    assert list(sig.cell_hits) == [3, 3, 3, 1]


def test_signature_does_not_wrap_around_pi():
    """Azimuths on both sides of ±pi (radar looking along -x) give a small range, not ~2 pi."""
    sensors = np.array([[0.0, -0.5, np.pi], [0.0, 0.5, np.pi]])
    pts = np.array([[-10.05, 0.05], [-10.05, 0.05]])
    sig = scattering_signature(np.array([0, 1]), pts, sensors, 0.1, spec=GridSpec(-20.0, -10.0, 0.1, 400, 200))
    assert 0.05 < sig.theta_range[0] < 0.15


def test_hit_ratio_of_a_steady_and_a_rare_scatterer():
    model = RadarSensorModel()
    n = 40
    xs = np.linspace(-2, 2, n)
    sensors = np.column_stack([xs, np.zeros(n), np.full(n, np.pi / 2)])
    steady = np.tile([0.05, 6.05], (n, 1))  # seen every scan
    rare = np.array([[1.05, 7.05]])  # once
    pts = np.vstack([steady, rare])
    scan = np.concatenate([np.arange(n), [3]])
    sig = scattering_signature(scan, pts, sensors, 0.1, spec=GridSpec(-10.0, -10.0, 0.1, 200, 200))
    ratio = visibility_hit_ratio(sig, scan, sensors, model, neighbourhood=0)
    assert np.allclose(ratio[:n], 1.0)
    assert np.isclose(ratio[n], 1.0 / n)


@pytest.mark.parametrize("block", [0.7, 4.0, 25.0])
def test_indexed_visibility_counts_equal_every_scan(block):
    """The spatial index only skips scans that cannot see a point: the counts equal a test against every scan,
    for a shuttle-like trajectory with turning headings and points inside and outside the field of view."""
    model = RadarSensorModel()
    rng = np.random.default_rng(5)
    n = 600
    x = np.concatenate([np.linspace(0, 60, n // 2), np.linspace(60, 10, n // 2)])
    sensors = np.column_stack([x, rng.normal(0, 0.05, n), np.pi / 2 + rng.normal(0, 0.3, n)])
    pts = np.column_stack([rng.uniform(-80, 140, 3000), rng.uniform(-30, 80, 3000)])
    dx = pts[:, None, 0] - sensors[None, :, 0]
    dy = pts[:, None, 1] - sensors[None, :, 1]
    az = se2.wrap(np.arctan2(dy, dx) - sensors[None, :, 2])
    brute = model.in_view(np.hypot(dx, dy), az).sum(axis=1)
    assert brute.max() > 100 and (brute == 0).sum() > 100  # both seen and unseen points
    np.testing.assert_array_equal(visible_scan_counts(pts, sensors, model, block=block), brute)


def test_shadowed_ghost_behind_its_parent():
    model = RadarSensorModel()
    scan = np.array([0, 0, 0, 1])
    rng = np.array([5.0, 6.2, 9.0, 6.2])
    az = np.array([0.100, 0.1005, -0.4, 0.1005])
    rcs = np.array([8.0, 2.0, 5.0, 2.0])
    sh = shadowed_by_stronger(scan, rng, az, rcs, model.azimuth_sigma(az), 3.0, 2.0, 0.5, 0.0)
    # the ghost (row 1) is behind the stronger row 0; row 3 is alone in its scan; row 2 is at another azimuth
    assert sh.tolist() == [False, True, False, False]


def _wall_points(rng, n=400):
    x = rng.uniform(-5, 45, n)
    return np.column_stack([x, 9.0 + rng.normal(0, 0.05, n)])


def test_walls_fit_and_behind_and_cars_are_not_walls():
    rng = np.random.default_rng(0)
    cfg = MultipathConfig()
    # three parked cars in a row at y = 3.6 (4.5 m long, 15 m apart) are not a wall
    cars = np.vstack([np.column_stack([rng.uniform(c, c + 4.5, 150), 3.6 + rng.normal(0, 0.05, 150)]) for c in (5, 20, 35)])
    walls = fit_walls(np.vstack([_wall_points(rng), cars]), 0.0, cfg, rng)
    assert len(walls) == 1
    w = walls[0]
    assert abs(abs(w.offset) - 9.0) < 0.05 and abs(abs(w.normal_xy[1]) - 1) < 1e-3
    assert w.s_max - w.s_min > 40
    pts = np.array([[10.0, 11.0], [10.0, 8.0], [60.0, 11.0]])  # behind, in front, beyond the wall's extent
    sen = np.array([[10.0, 0.0], [10.0, 0.0], [60.0, 0.0]])
    assert behind_walls(pts, sen, walls, cfg.wall_margin).tolist() == [True, False, False]


def test_a_dense_row_of_cars_in_front_of_the_wall_is_not_a_wall():
    """Bumper-to-bumper cars (more inliers than the far wall, gaps < wall_max_gap) in front of the wall at y = 9:
    the line behind them is the wall, the row in front is dropped."""
    rng = np.random.default_rng(1)
    cfg = MultipathConfig()
    row = np.column_stack([rng.uniform(5, 45, 1500), 3.6 + rng.normal(0, 0.05, 1500)])
    wall = _wall_points(rng, 400)
    pts = np.vstack([row, wall])
    sen = np.column_stack([np.clip(pts[:, 0], 0, 40), np.zeros(len(pts))])
    walls = fit_walls(pts, 0.0, replace(cfg, wall_max_behind=1.0), rng, sen)
    assert len(walls) == 1 and abs(abs(walls[0].offset) - 9.0) < 0.05
    # without the sensor positions nothing says which line is in front: both are kept
    both = fit_walls(pts, 0.0, cfg, np.random.default_rng(1))
    assert sorted(round(abs(w.offset)) for w in both) == [4, 9]


def test_a_short_slanted_line_crossing_the_far_wall_does_not_drop_it():
    """The far wall at y = 9 (x -5..45) and a short line of a few points fitted at a 6.5 deg slant that crosses it at
    x = 33 (y 8.85 at x 32, 10.4 at x 45): behind the wall over most of their common stretch but not all of it.
    The wall stays (held-out narrow 2680 lost its far wall this way); a line behind over the whole stretch (the
    same line moved 1 m back) still drops the wall in front of it."""
    from frontends.multipath import Wall, _drop_occluding

    cfg = MultipathConfig()
    far = Wall(np.array([0.0, -1.0]), -9.0, -5.0, 45.0, 5000)
    ang = np.radians(6.5)
    d = np.array([np.cos(ang), np.sin(ang)])
    nrm = np.array([d[1], -d[0]])  # Wall.direction_xy == d
    p = np.array([33.0, 9.0])
    slant = Wall(nrm, float(nrm @ p), float(d @ np.array([32.0, 8.85])), float(d @ np.array([45.0, 10.4])), 110)
    centre = np.array([20.0, 0.0])
    kept = _drop_occluding([far, slant], centre, cfg.wall_margin)
    assert any(w is far for w in kept)
    back = Wall(nrm, float(nrm @ (p + np.array([0.0, 1.0 / np.cos(ang)]))), slant.s_min, slant.s_max, 110)
    assert not any(w is far for w in _drop_occluding([far, back], centre, cfg.wall_margin))


def test_stmr_weight_is_the_angular_gaussian():
    model = RadarSensorModel()
    sensors = np.array([[0.0, 0.0, np.pi / 2]])
    a0 = np.radians(30.0)
    sig = float(model.azimuth_sigma(a0))
    conf = np.array([[10 * np.cos(np.pi / 2 + a0), 10 * np.sin(np.pi / 2 + a0)]])
    az = np.array([a0 + sig, a0 + 3 * sig, a0 + sig])
    rng_ = np.array([10.0, 10.0, 11.0])  # the last one is 1 m farther: not at the same range
    w = stmr_weights(np.arange(3), rng_, az, np.zeros(3, int), sensors, conf, model, 0.3, 2.0)
    sig_det = float(model.azimuth_sigma(a0 + sig))  # sigma is taken at the detection's azimuth
    assert np.isclose(w[0], np.exp(-0.5 * (sig / sig_det) ** 2), rtol=1e-6)
    assert w[1] == 0.0 and w[2] == 0.0


def test_config_validation():
    with pytest.raises(ConfigError):
        MultipathConfig(cell_size=0.0)
    with pytest.raises(ConfigError):
        MultipathConfig(mode="median")
    assert MultipathConfig(mode="htmr").mode is RevisionMode.HTMR


@pytest.fixture(scope="module")
def small_tunnel():
    cfg = default_config(seed=3, length=20.0)
    return simulate_tunnel(cfg)


def _rates(flag, is_false):
    tp = np.sum(flag & is_false)
    return tp / max(flag.sum(), 1), tp / max(is_false.sum(), 1), float(np.mean(~flag[~is_false]))


def test_classification_against_labels(small_tunnel):
    """With ground-truth poses on a simulated 20 m tunnel (seed 3, 39 % false detections).

    Bounds: on the default 50 m tunnel the full evidence set measures precision 0.94, recall 0.85 and keeps 0.97
    of the true detections (issue note); the bounds leave ~0.05 for a shorter run and another seed, and they
    exclude the plain signature (precision ~0.8 but recall ~0.2-0.3 there) and every single test on its own.
    """
    log, lab = small_tunnel.log, small_tunnel.labels
    model = RadarSensorModel.from_meta(log.sensor)
    is_false = lab.klass != "true"
    assert 0.3 < is_false.mean() < 0.45
    full = classify_detections(log.scan, log.range, log.azimuth, log.rcs, log.groundtruth.poses_xyt, log.mount_xyt,
                               model, MultipathConfig(), track_direction=0.0)
    p, r, kept = _rates(full.classes == DetectionClass.FALSE, is_false)
    assert set(full.timings) >= {"signature_s", "hit_ratio_s", "walls_s", "stmr_s", "total_s"}
    assert p > 0.88 and r > 0.75 and kept > 0.92, (p, r, kept)
    paper = classify_detections(log.scan, log.range, log.azimuth, log.rcs, log.groundtruth.poses_xyt, log.mount_xyt,
                                model,
                                MultipathConfig(use_hit_ratio=False, use_shadow=False, use_echo=False, use_walls=False),
                                track_direction=0.0)
    _, r_paper, _ = _rates(paper.flagged, is_false)
    assert r > r_paper + 0.3
    # STMR keeps more true detections than HTMR on the same evidence, at the same flags
    htmr = classify_detections(log.scan, log.range, log.azimuth, log.rcs, log.groundtruth.poses_xyt, log.mount_xyt,
                               model, MultipathConfig(), track_direction=0.0, mode=RevisionMode.HTMR)
    assert np.array_equal(htmr.flagged, full.flagged)
    assert np.all(htmr.weight[htmr.flagged] == 0)
    _, _, kept_h = _rates(htmr.classes == DetectionClass.FALSE, is_false)
    assert kept > kept_h
    rel = full.classes == DetectionClass.RELIABLE_FALSE
    assert np.all((full.weight[rel] > 0) & (full.weight[rel] <= 1))
    assert np.all((full.evidence[rel] & ~int(Evidence.signature())) == 0)  # only signature flags are rescued
    stats = point_statistics(full.classes)
    assert np.isclose(stats["flagged_false"], stats["reliable_false"] + stats["removed"])
    # the density baseline is much weaker on recall (ghost trails of cars are dense)
    pts = world_points(log.scan, log.range, log.azimuth, sensor_poses(log.groundtruth.poses_xyt, log.mount_xyt))
    _, r_dens, _ = _rates(~density_baseline(pts, 0.5, 10), is_false)
    assert r > r_dens + 0.3


def test_density_baseline_on_a_cluster_and_outliers():
    rng = np.random.default_rng(0)
    pts = np.vstack([rng.normal(0, 0.1, (50, 2)), rng.uniform(5, 50, (10, 2))])
    keep = density_baseline(pts, 0.5, 10)
    assert keep[:50].all() and not keep[50:].any()
    with pytest.raises(ConfigError):
        density_baseline(pts, 0.0, 10)


def test_walls_of_a_curved_tunnel_are_fitted_along_the_rail():
    """Simulated curved tunnel (family curved, seed 6005, 30 m, ground-truth poses): in track coordinates the far
    wall is one straight line at its lateral offset over most of the drive; in the world frame it is a curve, and
    only chords of it are found."""
    from frontends.sim.tunnel import family_config

    sim = simulate_tunnel(family_config("curved", 6005, length=30.0))
    log = sim.log
    model = RadarSensorModel.from_meta(log.sensor)
    args = (log.scan, log.range, log.azimuth, log.rcs, log.groundtruth.poses_xyt, log.mount_xyt, model, MultipathConfig())
    along = classify_detections(*args, track_direction=log.rail.direction, rail=log.rail)
    far = [w for w in along.walls if abs(abs(w.offset) - sim.scene.far_wall_y) < 0.3]
    assert len(far) == 1 and far[0].s_max - far[0].s_min > 25.0
    real = sim.labels.klass == "true"
    world = classify_detections(*args, track_direction=log.rail.direction)
    kept = lambda c: float(np.mean(c.classes[real] != DetectionClass.FALSE))  # noqa: E731
    assert kept(along) >= kept(world) - 0.005
