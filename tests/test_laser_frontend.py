"""LaserSlam's opt-in scan-to-scan factor (``LaserFrontendConfig.scan_to_scan``) on the first Intel scans (real
CARMEN log)."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import EdgeKind
from fgslam.drivers.laser import synthetic_odometry
from fgslam.io.carmen import read_carmen_log
from fgslam.slam.laser import LaserFrontendConfig, LaserSlam, LaserSlamConfig

N = 70  # the stretch of test_slam_laser_online


@pytest.fixture(scope="module")
def intel(shared_data):
    log = read_carmen_log(shared_data / "carmen_corrected_logs_radish" / "intel-corrected.log.gz")
    ref = np.array([s.pose_xyt for s in log.scans[:N]])
    inc, _ = synthetic_odometry(ref, LaserSlamConfig())
    return log, inc, ref[0]


def test_scan_to_scan_adds_one_previous_scan_factor_per_scan(intel):
    """``scan_to_scan``: every scan k >= 1 gets a between(k-1, k) after its submap factor, and that measurement
    agrees with the log's corrected relative pose (median within 5 cm and 1 degree on this stretch)."""
    log, inc, origin = intel
    ref = np.array([s.pose_xyt for s in log.scans[:N]])
    stamps = log.scan_times()
    counts = {}
    for on in (False, True):
        slam = LaserSlam(LaserSlamConfig(frontend=LaserFrontendConfig(scan_to_scan=on)), origin_xyt=origin)
        for k in range(N):
            slam.add_scan(stamps[k], log.scans[k].points_xy, odometry_delta_xyt=inc[k - 1] if k else None)
        edges = [e for e in slam.finish().backend.edges if e.kind is EdgeKind.BETWEEN]
        counts[on] = len(edges)
    assert counts[True] - counts[False] == N - 1  # one per scan after the first
    last = {e.j: e for e in edges}  # the scan-to-scan factor is the last between-factor added for its scan
    assert sorted(last) == list(range(1, N)) and all(e.i == e.j - 1 for e in last.values())
    err = np.array([se2.between(se2.between(ref[j - 1], ref[j]), e.measured_xyt) for j, e in last.items()])
    assert np.median(np.hypot(err[:, 0], err[:, 1])) < 0.05
    assert np.median(np.abs(np.rad2deg(err[:, 2]))) < 1.0


def test_defer_degenerate_holds_a_heading_degenerate_scan_out_for_one_update(intel, monkeypatch):
    """``defer_degenerate``: a scan whose submap match is flagged degenerate in heading is not in the submap the
    next scan is matched against, and after that scan's update it is in, at its then-current estimate relative to
    the anchor's (not where it was estimated at its own update)."""
    import dataclasses

    log, inc, origin = intel
    stamps = log.scan_times()
    flagged = 10  # the match of this scan is reported heading-degenerate
    cfg = LaserSlamConfig(frontend=LaserFrontendConfig(defer_degenerate=True),
                          loop_closure=dataclasses.replace(LaserSlamConfig().loop_closure, enabled=False))
    slam = LaserSlam(cfg, origin_xyt=origin)
    real = slam._matcher.match
    seen = {}

    def match(scan, table, prior, window=None):
        k = slam.n_scans - 1
        seen[k] = list(slam._chain.active.scan_indices)
        r = real(scan, table, prior, window=window)
        return dataclasses.replace(r, degenerate=np.array([False, False, True])) if k == flagged else r

    monkeypatch.setattr(slam._matcher, "match", match)
    for k in range(flagged + 2):
        slam.add_scan(stamps[k], log.scans[k].points_xy, odometry_delta_xyt=inc[k - 1] if k else None)
        if k == flagged:
            at_own_update = se2.between(slam.backend.pose(slam._chain.active.anchor_index), slam.backend.pose(k))
    assert flagged - 1 in seen[flagged] and flagged not in seen[flagged + 1]
    sm = slam._chain.active
    assert sm.scan_indices.count(flagged) == 1
    b = slam.backend
    now = se2.between(b.pose(sm.anchor_index), b.pose(flagged))
    placed = sm.scan_poses[sm.scan_indices.index(flagged)]
    np.testing.assert_allclose(placed, now, atol=1e-9)
    assert np.abs(se2.between(at_own_update, now)).max() > 1e-6  # the next update did move it
