"""R-SLAM front-end: de-skew, correlation matcher (accuracy, covariance, degeneracy), map merging."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgslam import se2
from fgslam.io.polarlog import PolarScan, PolarSensor
from frontends.rslam import (MatcherConfig, OdometrySource, PolarRenderer, PowerMap, PowerMapConfig, RSlamConfig,
                             RSlamFrontend, row_poses_from_odometry, scan_intensity)
from frontends.rslam.render import Patch
from frontends.sim.lake import LakeConfig, simulate_lake

SENSOR = PolarSensor(azimuths=360, range_bins=97, range_resolution=1.0, min_range=3.0, encoder_counts=5760)


def _wall_scan(end_pose, speed=3.0, yaw_rate_deg=15.0, wall_y=20.0):
    """A rotation seeing the wall y = wall_y while the sensor drives along x and turns: rows from many poses."""
    A = SENSOR.azimuths
    t = -(A - 1 - np.arange(A)) / A  # row times, end at 0
    w = math.radians(yaw_rate_deg)
    # constant-twist motion ending at end_pose
    rel = se2.exp(np.column_stack([speed * t, np.zeros(A), w * t]))
    poses = se2.compose(end_pose, rel)
    az = 2 * np.pi * np.arange(A) / A
    beam = poses[:, 2] + az
    sinb = np.sin(beam)
    rho = np.where(sinb > 0.05, (wall_y - poses[:, 1]) / np.where(sinb > 0.05, sinb, 1.0), np.inf)
    centres = SENSOR.bin_centres()
    power = 40.0 * np.exp(-0.5 * ((centres[None, :] - rho[:, None]) / 0.6) ** 2)
    scan = PolarScan(np.round((100.0 + t) * 1e6).astype(np.int64), (np.arange(A) * 16).astype(np.uint16),
                     np.ones(A, bool), (20 + power).clip(0, 255).astype(np.uint8))
    return scan, se2.between(end_pose, poses), poses


def _wall_points(patch, level):
    iy, ix = np.nonzero(patch.values > level)
    return np.column_stack([(patch.gx0 + ix + 0.5) * patch.resolution, (patch.gy0 + iy + 0.5) * patch.resolution])


def test_deskew_recovers_a_straight_wall():
    end = np.array([5.0, 0.0, 0.3])
    scan, row_poses, _ = _wall_scan(end)
    r = PolarRenderer(SENSOR, 0.2, max_range=60.0)
    inten = scan_intensity(scan.power)
    az = scan.azimuths_rad(SENSOR)
    fixed = _wall_points(r.render(inten, az, row_poses, end), 20.0)
    skewed = _wall_points(r.render(inten, az, None, end), 20.0)
    near = lambda p: p[np.hypot(p[:, 0] - end[0], p[:, 1] - end[1]) < 50]  # noqa: E731
    fixed, skewed = near(fixed), near(skewed)
    rms_fixed = float(np.sqrt(np.mean((fixed[:, 1] - 20.0) ** 2)))
    rms_skewed = float(np.sqrt(np.mean((skewed[:, 1] - 20.0) ** 2)))
    # the wall is straight again: its points lie on y = 20 within a bin, and much better than uncorrected
    assert rms_fixed < 0.5
    assert rms_skewed > 3 * rms_fixed
    # and the straight-line fit of the corrected points has the wall's slope (0)
    slope = np.polyfit(fixed[:, 0], fixed[:, 1], 1)[0]
    assert abs(slope) < 0.01


def test_degenerate_direction_is_flagged_and_inflated():
    """A long uniform wall fixes y and θ but not x: the match must say so, not return the window-clipped value."""
    from frontends.rslam import CorrelationMatcher

    pm = PowerMap(PowerMapConfig(resolution=0.2))
    H = 1200
    band = np.zeros((H, H), np.float32)
    band[:, :] = 0.0
    band[H // 2 + 100 : H // 2 + 103, :] = 30.0  # wall along x at y = 20 m, 0.6 m thick
    for _ in range(3):
        pm.add(Patch(-H // 2, -H // 2, 0.2, band, np.ones_like(band, bool)))
    S = 251
    scan = np.zeros((S, S), np.float32)
    scan[S // 2 + 50 : S // 2 + 52, :] = 30.0  # the same wall in a 0.4 m scan image (y = 20 m)
    patch = Patch(-(S // 2), -(S // 2), 0.4, scan, np.ones_like(scan, bool))
    m = CorrelationMatcher().match(patch, pm, np.array([0.0, 0.3, 0.0]))
    cfg = MatcherConfig()
    assert m.degenerate[0] and not m.degenerate[1]
    assert m.cov_xyt[0, 0] >= 0.9 * cfg.degenerate_sigma_xy**2
    assert abs(m.pose_xyt[1]) < 0.25  # the constrained direction is still recovered (the scan was 0.3 m off)


@pytest.fixture(scope="module")
def lake_small():
    run = simulate_lake(LakeConfig(rotations=14, seed=3))
    return run, list(run.scans())


def test_matcher_recovers_known_offsets(lake_small):
    run, scans = lake_small
    gt = run.groundtruth.poses_xyt
    odo = OdometrySource(run.odometry, run.gyro)
    fe = RSlamFrontend(run.sensor, RSlamConfig(looks=1))
    preps = [fe.prepare(s.power, s.azimuths_rad(run.sensor), s.times_s()[-1],
                        row_poses_from_odometry(s.times_s(), run.sensor, odo.relative)) for s in scans]
    for k in range(10):
        fe.commit(preps[k], gt[k])
    fe.finish()
    k = 11
    # offsets inside the search windows (±6.4 m, ±1.5°); near the rotation border the match is (rightly) flagged
    for off in ([0.0, 0.0, 0.0], [1.1, -0.7, 0.9], [-2.5, 1.5, -0.4], [0.35, 0.45, 0.3]):
        pred = gt[k] + np.array([off[0], off[1], math.radians(off[2])])
        m = fe.match(preps[k], pred)
        e = se2.between(gt[k], m.pose_xyt)
        assert np.hypot(e[0], e[1]) < 0.2, (off, e)  # within one 20 cm cell
        assert abs(math.degrees(e[2])) < 0.5, (off, e)
        assert np.all(np.linalg.eigvalsh(m.cov_xyt) > 0)
        assert not m.degenerate.any(), (off, m.degenerate)


def test_merging_rule_rewards_repeated_observation():
    pm = PowerMap(PowerMapConfig(resolution=0.2, hit_level=10.0, confidence_k=2.0))
    vals = np.zeros((4, 4), np.float32)
    obs = np.ones((4, 4), bool)
    once = vals.copy()
    once[0, 0] = 30.0  # a speckle spike, seen once
    pm.add(Patch(0, 0, 0.2, once, obs))
    steady = vals.copy()
    steady[2, 2] = 30.0  # a target seen every time
    for _ in range(9):
        pm.add(Patch(0, 0, 0.2, steady, obs))
    v = pm.crop(0, 0, 4, 4)
    # mean power × n_hit / (n_hit + κ): 30/10 × 1/3 vs 30·9/10 × 9/11
    assert v[0, 0] == pytest.approx(30 / 10 * 1 / 3, rel=1e-5)
    assert v[2, 2] == pytest.approx(27 * 9 / 11, rel=1e-5)
    assert v[1, 1] == 0.0


def test_merged_map_converges_to_the_shore(lake_small):
    """The distance from the true shore line (the part within 80 m of the run) to the map's strong cells decreases
    as rotations are merged at their true poses, while those cells stay on the scene (shore, vegetation, rocks)."""
    from scipy.spatial import cKDTree

    run, scans = lake_small
    gt = run.groundtruth.poses_xyt
    odo = OdometrySource(run.odometry, run.gyro)
    shore = run.scene.shoreline_xy
    shore = shore[cKDTree(gt[:, :2]).query(shore)[0] < 80.0]
    scene_tree = cKDTree(run.scene.points_xy)
    fe = RSlamFrontend(run.sensor, RSlamConfig(looks=1))
    shore_to_map, map_to_scene = [], []
    for k, s in enumerate(scans):
        fe.commit(fe.prepare(s.power, s.azimuths_rad(run.sensor), s.times_s()[-1],
                             row_poses_from_odometry(s.times_s(), run.sensor, odo.relative)), gt[k])
        if k in (0, 4, 13):
            fe.finish()
            spec, sl = fe.map.extent()
            iy, ix = np.nonzero(fe.map.value[sl] > fe.map.config.occupied_level)
            pts = np.column_stack([spec.origin_x + (ix + 0.5) * spec.resolution,
                                   spec.origin_y + (iy + 0.5) * spec.resolution])
            shore_to_map.append(float(np.mean(cKDTree(pts).query(shore)[0])))
            map_to_scene.append(float(np.mean(scene_tree.query(pts)[0])))
    assert shore_to_map[0] > shore_to_map[1] >= shore_to_map[2] - 1e-9, shore_to_map
    assert shore_to_map[2] < 0.5, shore_to_map
    assert max(map_to_scene) < 1.5, map_to_scene  # strong cells lie on scatterers, not on open water
