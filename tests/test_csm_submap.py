"""Submaps: anchor-frame accumulation, closing rules, lazy table rebuild, scan-to-submap matching (simulated)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgslam import se2
from fgslam.errors import FgslamError
from frontends.csm import CorrelativeScanMatcher, LookupTableConfig, MatcherConfig, SearchWindow
from frontends.scan import Scan
from frontends.sensor import RadarSensorModel
from frontends.sim.csm_pairs import radar_observe, random_scatterers
from frontends.submap import Submap, SubmapConfig, match_scan_to_scan, match_scan_to_submap


def test_points_are_stored_in_the_anchor_frame():
    anchor = np.array([1.0, 2.0, 0.5])
    sub = Submap(anchor, SubmapConfig(max_scans=3))
    scan = Scan(np.array([[1.0, 0.0], [0.0, 1.0]]), cov_xy=np.tile(np.diag([0.01, 0.04]), (2, 1, 1)))
    pose = np.array([2.0, 2.5, 1.0])
    sub.insert(scan, pose)
    world = se2.transform_points(pose, scan.points_xy)
    np.testing.assert_allclose(se2.transform_points(sub.anchor_pose, sub.points_xy()), world)
    rot = se2.rotation(pose[2] - anchor[2])
    np.testing.assert_allclose(sub.cov_xy()[0], rot @ np.diag([0.01, 0.04]) @ rot.T)


def test_closing_by_count_and_distance_and_lazy_rebuild():
    scan = Scan(np.array([[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]]))
    by_count = Submap(np.zeros(3), SubmapConfig(max_scans=2, table=LookupTableConfig(sigma=0.05)))
    by_count.insert(scan, np.zeros(3))
    assert not by_count.is_full
    t1 = by_count.table
    assert by_count.table is t1  # no insertion, no rebuild
    by_count.insert(scan, np.array([0.1, 0.0, 0.0]))
    assert by_count.is_full and by_count.table is not t1 and by_count.table.n_points == 6
    by_dist = Submap(np.zeros(3), SubmapConfig(max_scans=100, max_distance=1.0))
    for x in (0.0, 0.4, 0.8):
        by_dist.insert(scan, np.array([x, 0.0, 0.0]))
    assert not by_dist.is_full
    by_dist.insert(scan, np.array([1.2, 0.0, 0.0]))
    assert by_dist.is_full and by_dist.travelled == pytest.approx(1.2)


def test_empty_submap_and_bad_config_raise():
    with pytest.raises(FgslamError):
        Submap(np.zeros(3)).table
    with pytest.raises(FgslamError):
        SubmapConfig(max_scans=0)
    with pytest.raises(FgslamError):
        Submap(np.array([0.0, np.nan, 0.0]))


def test_scan_to_submap_beats_scan_to_scan():
    """Radar-like trajectories (12 seeds, 2 matches each): a submap of 5 scans gives matches more accurate than the
    last scan alone, on the mean and in the worst case, with no slack. Measured (seeds 21-32): mean 0.036 vs
    0.038 m, worst 0.079 vs 0.117 m -- on this synthetic scene the submap's gain is mostly in the tail; seeds 21-26
    and 27-32 each show it (0.037 vs 0.038, 0.035 vs 0.038)."""
    errs_sub, errs_scan = [], []
    for seed in range(21, 33):
        rng = np.random.default_rng(seed)
        sensor = RadarSensorModel()
        landmarks = random_scatterers(rng, 120, 30.0)
        poses = np.array([[0.3 * k, 0.02 * k, 0.004 * k] for k in range(7)])
        scans = [radar_observe(landmarks, p, sensor, rng, 60, 0.1)[0] for p in poses]
        sub = Submap(poses[0], SubmapConfig(max_scans=5, table=LookupTableConfig(resolution=0.05)))
        for k in range(5):
            sub.insert(scans[k], poses[k])
        matcher = CorrelativeScanMatcher(MatcherConfig(window=SearchWindow(0.4, 0.4, math.radians(3))))
        for k in (5, 6):
            prior = poses[k] + np.array([0.15, -0.1, 0.01])
            r = match_scan_to_submap(scans[k], sub, prior, matcher)
            truth_rel = se2.between(poses[0], poses[k])
            errs_sub.append(np.hypot(*se2.between(r.pose, truth_rel)[:2]))
            rs = match_scan_to_scan(scans[k - 1], scans[k], se2.between(poses[k - 1], prior), matcher,
                                    LookupTableConfig(resolution=0.05))
            errs_scan.append(np.hypot(*se2.between(rs.pose, se2.between(poses[k - 1], poses[k]))[:2]))
            e = se2.log(se2.between(r.pose, truth_rel))
            assert e @ np.linalg.solve(r.covariance, e) < 16.3  # chi2(3) 99.9%
    assert np.mean(errs_sub) < np.mean(errs_scan)
    assert max(errs_sub) < max(errs_scan)
