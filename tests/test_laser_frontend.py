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
