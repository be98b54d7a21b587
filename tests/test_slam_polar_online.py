"""PolarRadarSlam fed one rotation at a time: equal to the driver's replay, the odometry frame, bad inputs, reads
that change nothing. Simulated lake (``frontends.sim.lake``), seed 5."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fgslam import se2
from fgslam.cli import main
from fgslam.drivers.polar import run_polar
from fgslam.errors import InputError
from fgslam.io.polarlog import read_polar_log
from fgslam.io.tum import read_tum_trajectory_file
from fgslam.slam.polar import PolarRadarSlam, PolarSlamConfig
from frontends.sim.lake import LakeConfig, write_lake_log

N = 10


@pytest.fixture(scope="module")
def lake(tmp_path_factory):
    d = tmp_path_factory.mktemp("lake") / "log"
    write_lake_log(d, LakeConfig(seed=5, rotations=N))
    return read_polar_log(d)


def _feed(log, slam: PolarRadarSlam, lookahead_s: float, between=None):
    """Feed every rotation with the odometry/gyro received up to ``lookahead_s`` after its end (a different
    chunking from the driver's)."""
    o, (gt, gr) = log.odometry, log.gyro
    io = ig = 0
    out = []
    for k in range(len(log)):
        s = log.scan(k)
        t = s.times_s()
        jo = int(np.searchsorted(o.stamps, t[-1] + lookahead_s, side="right"))
        jg = int(np.searchsorted(gt, t[-1] + lookahead_s, side="right"))
        out.append(slam.add_rotation(t, s.azimuths_rad(log.sensor), s.power,
                                     odometry_stamps=o.stamps[io:jo], odometry_xyt=o.poses_xyt[io:jo],
                                     gyro_stamps=gt[ig:jg], gyro_yaw_rate=gr[ig:jg]))
        io, ig = jo, jg
        if between is not None:
            between(slam)
    return out


def test_one_by_one_equals_the_driver_and_reads_change_nothing(lake):
    driver = run_polar(lake)
    slam = PolarRadarSlam(lake.sensor)
    ests = _feed(lake, slam, lookahead_s=0.7)
    traj = slam.finish()
    assert np.array_equal(traj.poses_xyt, driver.trajectory.poses_xyt)
    assert np.array_equal(traj.stamps, driver.trajectory.stamps)
    spec_a, grey_a = slam.map().grey()
    spec_b, grey_b = driver.map.grey()
    assert spec_a == spec_b and np.array_equal(grey_a, grey_b)
    # the per-call answers: keys in order, covariances positive definite, submap anchors every L rotations
    L = PolarSlamConfig().rslam.submap_rotations
    assert [e.key for e in ests] == list(range(N))
    assert [e.new_submap for e in ests] == [k % L == 0 for k in range(N)]
    assert all(np.all(np.linalg.eigvalsh(e.cov_xyt) > 0) for e in ests)
    assert not ests[0].matched and all(e.matched for e in ests[1:])

    # a session read after every call (trajectory, map, matches) ends exactly where the unread one did
    seen = []
    reader = PolarRadarSlam(lake.sensor)
    _feed(lake, reader, lookahead_s=0.7, between=lambda s: seen.append((s.trajectory(), s.map(), s.matches)))
    assert np.array_equal(reader.finish().poses_xyt, traj.poses_xyt)
    assert len(seen[-1][0]) == N and len(seen[-1][2]) == N - 1


def test_trajectory_starts_in_the_odometry_frame(lake, tmp_path):
    out = tmp_path / "res"
    assert main(["run", str(lake.path), "--out", str(out), "--quiet"]) == 0
    est = read_tum_trajectory_file(out / "trajectory.tum")
    odo = lake.odometry  # the log's own odometry.tum
    at = np.column_stack([np.interp(est.stamps, odo.stamps, odo.poses_xyt[:, i]) for i in range(2)]
                         + [np.interp(est.stamps, odo.stamps, np.unwrap(odo.poses_xyt[:, 2]))])
    d0 = se2.between(at[0], est.poses_xyt[0])
    assert np.all(np.abs(d0) < [1e-3, 1e-3, 1e-4])  # the first pose is the odometer's (prior sigma 1 cm)
    # and it overlays the odometry afterwards: the drift over the first rotations is small against the 1.5 m
    # a rotation moves, not a whole-frame offset (the start pose here is several metres from the origin)
    assert np.hypot(*at[0, :2]) > 1.0
    assert np.max(np.hypot(*(est.poses_xyt[:5, :2] - at[:5, :2]).T)) < 0.5
    rep_odo = read_tum_trajectory_file(out / "odometry.tum")
    assert np.allclose(rep_odo.poses_xyt[:, :2], at[:, :2], atol=1e-6)
    # without odometry factors the run still starts at the log's odometry pose
    res = run_polar(lake, PolarSlamConfig(use_odometry=False), max_rotations=3)
    assert np.allclose(res.trajectory.poses_xyt[0], at[0], atol=1e-3)


def test_metrics_do_not_depend_on_the_frame(lake):
    """The odometry-only graph (no rasterised matching) in two frames: every metric is the same."""
    cfg = PolarSlamConfig(use_matching=False)
    a = run_polar(lake, cfg).metrics
    b = run_polar(lake, cfg, origin_xyt=np.array([-40.0, 25.0, 2.0])).metrics
    for ref in ("groundtruth", "gps"):
        for name in ("slam", "odometry"):
            for key, va in a[ref][name].items():
                assert va == pytest.approx(b[ref][name][key], rel=1e-6, abs=1e-6), (ref, name, key)


def test_without_odometry_the_first_pose_is_the_origin(lake):
    slam = PolarRadarSlam(lake.sensor, PolarSlamConfig(use_odometry=False))
    s = lake.scan(0)
    e = slam.add_rotation(s.times_s(), s.azimuths_rad(lake.sensor), s.power)
    assert np.array_equal(e.pose_xyt, np.zeros(3))


def test_bad_inputs_are_input_errors(lake):
    s0, s1 = lake.scan(0), lake.scan(1)
    t, az, p = s0.times_s(), s0.azimuths_rad(lake.sensor), s0.power
    o = lake.odometry
    j = int(np.searchsorted(o.stamps, t[-1])) + 1
    odo = dict(odometry_stamps=o.stamps[:j], odometry_xyt=o.poses_xyt[:j])
    slam = PolarRadarSlam(lake.sensor)
    with pytest.raises(InputError, match="power"):
        slam.add_rotation(t, az, p[:, :-1], **odo)  # wrong number of range bins
    with pytest.raises(InputError, match="azimuths_rad"):
        slam.add_rotation(t, az[:-1], p, **odo)
    bad = p.astype(float)
    bad[7, 3] = np.nan
    with pytest.raises(InputError, match="power: row 7"):
        slam.add_rotation(t, az, bad, **odo)
    with pytest.raises(InputError, match="must not decrease"):
        slam.add_rotation(t[::-1], az, p, **odo)
    with pytest.raises(InputError, match="first rotation has no odometry"):
        slam.add_rotation(t, az, p)
    with pytest.raises(InputError, match="odometry: stamps must increase"):
        slam.add_rotation(t, az, p, odometry_stamps=o.stamps[:j][::-1], odometry_xyt=o.poses_xyt[:j])
    with pytest.raises(InputError, match=r"odometry: stamps \(M,\)"):
        slam.add_rotation(t, az, p, odometry_stamps=o.stamps[:j], odometry_xyt=o.poses_xyt[:j, :2])
    assert slam.n_rotations == 0  # nothing above was taken
    slam.add_rotation(t, az, p, **odo)
    with pytest.raises(InputError, match="not after the previous one"):
        slam.add_rotation(t, az, p)
    j1 = int(np.searchsorted(o.stamps, s1.times_s()[-1])) + 1
    with pytest.raises(InputError, match="outside the odometry"):  # odometry that stops before the rotation ends
        slam.add_rotation(s1.times_s(), s1.azimuths_rad(lake.sensor), s1.power,
                          odometry_stamps=o.stamps[j:j1 - 3], odometry_xyt=o.poses_xyt[j:j1 - 3])
    with pytest.raises(InputError, match="from the first rotation on"):
        slam.add_rotation(s1.times_s(), s1.azimuths_rad(lake.sensor), s1.power,
                          gyro_stamps=lake.gyro[0][:5], gyro_yaw_rate=lake.gyro[1][:5])
    slam.finish()
    with pytest.raises(InputError, match="after finish"):
        slam.add_rotation(s1.times_s(), s1.azimuths_rad(lake.sensor), s1.power)
    with pytest.raises(InputError, match="origin_xyt"):
        PolarRadarSlam(lake.sensor, origin_xyt=[0.0, np.nan, 0.0])


def test_gps_factors_put_the_run_in_the_gps_frame(lake):
    """With GPS factors the map frame is the GPS frame: the estimate lies on the fixes without any alignment."""
    cfg = PolarSlamConfig(gps=replace(PolarSlamConfig().gps, enabled=True, align_seconds=30.0))
    res = run_polar(lake, cfg)
    g = lake.gps
    t = g.stamps[g.valid]
    ok = (t >= res.trajectory.stamps[0]) & (t <= res.trajectory.stamps[-1])
    est = np.column_stack([np.interp(t[ok], res.trajectory.stamps, res.trajectory.poses_xyt[:, i]) for i in range(2)])
    err = np.hypot(*(est - g.positions_xy[g.valid][ok]).T)
    assert ok.sum() >= 5 and np.sqrt(np.mean(err**2)) < 3.0
