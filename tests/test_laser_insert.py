"""Which scans LaserSlam inserts into the submap being built (``LaserFrontendConfig.degenerate_insert``), on the
first Intel scans (real CARMEN log): a scan whose scan-to-submap match left the chosen axes unconstrained stays out
of every submap, every other scan goes in."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import EdgeKind
from fgslam.drivers.laser import synthetic_odometry
from fgslam.io.carmen import read_carmen_log
from fgslam.slam.laser import DegenerateInsert, LaserFrontendConfig, LaserSlam, LaserSlamConfig
from frontends.submap import Submap

N = 70  # the stretch of test_slam_laser_online: it has x-degenerate and theta-degenerate local matches


@pytest.fixture(scope="module")
def intel(shared_data):
    log = read_carmen_log(shared_data / "carmen_corrected_logs_radish" / "intel-corrected.log.gz")
    ref = np.array([s.pose_xyt for s in log.scans[:N]])
    inc, _ = synthetic_odometry(ref, LaserSlamConfig())
    return log, inc, ref[0]


def _run(intel, mode: DegenerateInsert, monkeypatch) -> tuple[dict[int, np.ndarray], set[int]]:
    """Feed the scans; return every scan's local-match degeneracy flags and the scan keys inserted into submaps."""
    log, inc, origin = intel
    inserted: set[int] = set()
    real_insert = Submap.insert

    def insert(self, scan, pose, index=None):
        inserted.add(index)
        real_insert(self, scan, pose, index=index)

    monkeypatch.setattr(Submap, "insert", insert)
    cfg = LaserSlamConfig(frontend=LaserFrontendConfig(degenerate_insert=mode))
    slam = LaserSlam(cfg, origin_xyt=origin)
    flags: dict[int, np.ndarray] = {}
    real_match = slam._matcher.match
    key = [0]

    def match(*args, **kwargs):
        r = real_match(*args, **kwargs)
        flags.setdefault(key[0], np.array(r.degenerate))  # the first match of a call is the local one
        return r

    slam._matcher.match = match
    stamps = log.scan_times()
    for k in range(N):
        key[0] = k
        slam.add_scan(stamps[k], log.scans[k].points_xy, odometry_delta_xyt=inc[k - 1] if k else None)
    slam.finish()
    monkeypatch.undo()
    return flags, inserted


def test_all_scans_go_in_by_default(intel, monkeypatch):
    assert LaserFrontendConfig().degenerate_insert is DegenerateInsert.ALL
    flags, inserted = _run(intel, DegenerateInsert.ALL, monkeypatch)
    assert sorted(flags) == list(range(1, N))  # every scan after the first was matched
    assert inserted == set(range(N))


@pytest.mark.parametrize("mode, axes", [(DegenerateInsert.SKIP_THETA, [2]), (DegenerateInsert.SKIP_ANY, [0, 1, 2])])
def test_unconstrained_scans_stay_out(intel, monkeypatch, mode, axes):
    flags, inserted = _run(intel, mode, monkeypatch)
    skipped = {k for k, f in flags.items() if f[axes].any()}
    assert skipped, "the stretch has no such match: the test could not fail"
    assert inserted == set(range(N)) - skipped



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
