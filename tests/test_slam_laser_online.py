"""LaserSlam fed one scan at a time on the first Intel scans (real CARMEN log): equal to the driver's replay, the
two input forms agree, reads change nothing, bad inputs are InputErrors."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.drivers.laser import LaserRunConfig, run_laser, synthetic_odometry
from fgslam.errors import InputError
from fgslam.io.carmen import read_carmen_log
from fgslam.slam.laser import LaserSlam, LaserSlamConfig

N = 70  # about 45 m of the Intel lab: enough for several submaps and a first closure attempt


@pytest.fixture(scope="module")
def intel(shared_data):
    log = read_carmen_log(shared_data / "carmen_corrected_logs_radish" / "intel-corrected.log.gz")
    ref = np.array([s.pose_xyt for s in log.scans[:N]])
    inc, odo = synthetic_odometry(ref, LaserSlamConfig())
    return log, inc, odo


def _feed(log, inc, odo, use_ranges=False, poses=False, read=None):
    """Feed the first N scans with the odometry increments (the driver's way) or the integrated poses."""
    slam = LaserSlam() if poses else LaserSlam(origin_xyt=odo[0])
    stamps = log.scan_times()
    ests = []
    for k in range(N):
        s = log.scans[k]
        kw = {"odometry_xyt": odo[k]} if poses else {"odometry_delta_xyt": inc[k - 1] if k else None}
        if use_ranges:  # the laser sits at the robot origin on Intel (offset 0); no return = inf
            r = np.where(s.valid, s.ranges, np.inf)
            ests.append(slam.add_scan(stamps[k], ranges=r, angles=s.angles, **kw))
        else:
            ests.append(slam.add_scan(stamps[k], s.points_xy, **kw))
        if read is not None:
            read(slam)
    return slam, ests


def test_one_by_one_equals_the_driver_and_reads_change_nothing(intel):
    log, inc, odo = intel
    assert log.laser_offset_x == 0.0
    driver = run_laser(log, LaserRunConfig(max_scans=N))
    slam, ests = _feed(log, inc, odo)
    res = slam.finish()
    assert np.array_equal(res.poses_xyt, driver.poses_xyt)
    assert np.array_equal(res.incremental_xyt, driver.incremental_xyt)
    assert res.n_submaps == driver.n_submaps >= 2
    # the answers: keys in order, positive-definite covariances, the submap flags match the count
    assert [e.key for e in ests] == list(range(N))
    assert all(np.all(np.linalg.eigvalsh(e.cov_xyt) > 0) for e in ests)
    assert sum(e.new_submap for e in ests[1:]) == res.n_submaps
    assert sum(e.closures for e in ests) == res.loop_stats["accepted"]
    # ranges + angles give the same run as the points
    slam_r, _ = _feed(log, inc, odo, use_ranges=True)
    assert np.array_equal(slam_r.finish().trajectory.poses_xyt, res.trajectory.poses_xyt)
    # odometry poses instead of increments: the increments come back rounded (1e-16), the run is the same to far
    # below a millimetre on this stretch (closure decisions amplify such rounding on longer runs; with the
    # matcher's flat-beyond-the-border test, 2026-12-18 d, the largest difference is 1.7e-6 m, from scan 62 on)
    slam_p, _ = _feed(log, inc, odo, poses=True)
    assert np.allclose(slam_p.finish().trajectory.poses_xyt, res.trajectory.poses_xyt, rtol=0, atol=1e-5)
    # reading the trajectory and the map after every call changes nothing
    seen = []
    reader, _ = _feed(log, inc, odo, read=lambda s: seen.append(s.trajectory()) if s.n_scans % 10 == 0 else None)
    spec, image = reader.map()
    assert image.shape == (spec.height, spec.width)
    assert np.array_equal(reader.finish().trajectory.poses_xyt, res.trajectory.poses_xyt)
    assert len(seen) == N // 10


def test_frame_is_the_odometry_s(intel):
    log, _, odo = intel
    slam = LaserSlam()
    e = slam.add_scan(0.0, log.scans[0].points_xy, odometry_xyt=odo[0])
    assert np.array_equal(e.pose_xyt, odo[0])
    no_odo = LaserSlam(LaserSlamConfig(use_odometry=False), origin_xyt=[1.0, 2.0, 0.5])
    assert np.array_equal(no_odo.add_scan(0.0, log.scans[0].points_xy).pose_xyt, [1.0, 2.0, 0.5])


def test_bad_inputs_are_input_errors(intel):
    log, inc, odo = intel
    pts = log.scans[0].points_xy
    slam = LaserSlam()
    with pytest.raises(InputError, match=r"points_xy must be \(N,2\)"):
        slam.add_scan(0.0, pts[:, :1], odometry_xyt=odo[0])
    bad = pts.copy()
    bad[4, 1] = np.nan
    with pytest.raises(InputError, match="NaN or inf at point 4"):
        slam.add_scan(0.0, bad, odometry_xyt=odo[0])
    with pytest.raises(InputError, match="either points_xy or ranges"):
        slam.add_scan(0.0, pts, ranges=np.ones(3), angles=np.zeros(3), odometry_xyt=odo[0])
    with pytest.raises(InputError, match="ranges has 3 values but angles has 2"):
        slam.add_scan(0.0, ranges=np.ones(3), angles=np.zeros(2), odometry_xyt=odo[0])
    with pytest.raises(InputError, match="beam 1"):
        slam.add_scan(0.0, ranges=[1.0, np.nan], angles=[0.0, 0.1], odometry_xyt=odo[0])
    with pytest.raises(InputError, match="odometry_xyt must be 3"):
        slam.add_scan(0.0, pts, odometry_xyt=odo[0][:2])
    with pytest.raises(InputError, match="stamp is not finite"):
        slam.add_scan(np.nan, pts, odometry_xyt=odo[0])
    assert slam.n_scans == 0  # nothing above was taken
    slam.add_scan(1.0, pts, odometry_xyt=odo[0])
    with pytest.raises(InputError, match="does not increase"):
        slam.add_scan(0.5, log.scans[1].points_xy, odometry_xyt=odo[1])
    with pytest.raises(InputError, match="odometry_xyt missing"):
        slam.add_scan(2.0, log.scans[1].points_xy)
    slam.add_scan(2.0, log.scans[1].points_xy, odometry_xyt=odo[1])
    slam.finish()
    with pytest.raises(InputError, match="after finish"):
        slam.add_scan(3.0, log.scans[2].points_xy, odometry_xyt=odo[2])
    with pytest.raises(InputError, match="origin_xyt"):
        LaserSlam(origin_xyt=[0.0, 1.0])
    # increments: none on the first scan, then on every scan
    inc_slam = LaserSlam()
    with pytest.raises(InputError, match="no previous scan"):
        inc_slam.add_scan(0.0, pts, odometry_delta_xyt=inc[0])
    inc_slam.add_scan(0.0, pts)
    with pytest.raises(InputError, match="first scan had none"):
        inc_slam.add_scan(1.0, log.scans[1].points_xy, odometry_xyt=odo[1])
    with pytest.raises(InputError, match="not both"):
        inc_slam.add_scan(1.0, log.scans[1].points_xy, odometry_xyt=odo[1], odometry_delta_xyt=inc[0])
    inc_slam.add_scan(1.0, log.scans[1].points_xy, odometry_delta_xyt=inc[0])
    with pytest.raises(InputError, match="odometry_delta_xyt missing"):
        inc_slam.add_scan(2.0, log.scans[2].points_xy)
