"""Keyframes of the tunnel radar SLAM: motion compensation, per-scan interpolation, Doppler factors, bad config."""

from __future__ import annotations


import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import EdgeKind
from fgslam.errors import ConfigError
from fgslam.drivers.tunnel import detections_world, radar_metrics, run_log
from fgslam.slam.tunnel import FrontendKind, TunnelRadarSlam, TunnelSlamConfig, interpolate_scans
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel


@pytest.fixture(scope="module")
def log():
    return simulate_tunnel(default_config(seed=2, length=2.0)).log  # simulated, seed 2


def test_frame_scan_is_motion_compensated(log) -> None:
    """With the true poses as 'odometry', a keyframe's points, placed at the keyframe's true pose, are exactly the
    frame's detections placed at each scan's own true pose."""
    gt = log.groundtruth.poses_xyt
    model = RadarSensorModel.from_meta(log.sensor)
    s0, s1 = 42, 48  # keyframe 7 of 6 scans

    def keyframe_scan(weights):
        # the frame is the first keyframe of a new object: its scans are placed with the unscaled odometry
        slam = TunnelRadarSlam(TunnelSlamConfig(scans_per_frame=6, use_rail=False), model, log.mount_xyt)
        for k in range(s0, s1):
            rows = log.scan_rows(k)
            slam.add_scan(log.scan_stamps[k], log.range[rows], log.azimuth[rows], log.rcs[rows], None, gt[k],
                          weights[rows])
        return slam.submaps.building[0]

    key, fs = keyframe_scan(np.ones(log.n_detections))
    assert key == 0  # the first keyframe of this object
    a, b = int(log.scan_starts[s0]), int(log.scan_starts[s1])
    world, _ = detections_world(log, log.groundtruth)
    shadow = np.concatenate([TunnelSlamConfig().matching.shadow.mask(log.range[log.scan_rows(k)],
                                                                      log.azimuth[log.scan_rows(k)],
                                                                      log.rcs[log.scan_rows(k)], model)
                             for k in range(s0, s1)])
    np.testing.assert_allclose(se2.transform_points(gt[s0], fs.points_xy), world[a:b][~shadow], atol=1e-9)
    assert fs.cov_xy.shape == (int((~shadow).sum()), 2, 2)
    # zero weights drop rows (and the remaining rows stay in log order)
    w = np.ones(log.n_detections)
    first = a + np.flatnonzero(~shadow)[:3]
    w[first] = 0.0
    _, fs2 = keyframe_scan(w)
    np.testing.assert_allclose(fs2.points_xy, fs.points_xy[3:])


def test_interpolation_reproduces_consistent_keyframes(log) -> None:
    """Keyframes taken from a trajectory and 'odometry' equal to it: the interpolation gives it back per scan; with
    a scaled odometry, the keyframe mismatch is spread over the frame (still exact at the keyframes)."""
    gt = log.groundtruth.poses_xyt
    stamps = log.scan_stamps
    starts = np.arange(0, log.n_scans, 5)
    out = interpolate_scans(stamps, starts, gt[starts], gt, 1.0)
    np.testing.assert_allclose(out, gt, atol=1e-9)
    out2 = interpolate_scans(stamps, starts, gt[starts], gt, 0.97)
    np.testing.assert_allclose(out2[starts], gt[starts], atol=1e-9)
    assert np.abs(out2 - gt)[:, 0].max() < 0.01  # a 3 % scale error over one frame (< 0.2 m)


def test_keyframe_run_has_one_node_per_frame_and_one_pose_per_scan(log) -> None:
    cfg = TunnelSlamConfig(scans_per_frame=4, use_doppler=True)
    res = run_log(log, cfg)
    n_frames = len(range(0, log.n_scans, 4))
    assert res.backend.n_poses == n_frames
    assert np.array_equal(res.backend.indices, np.arange(0, log.n_scans, 4))
    assert len(res.trajectory) == log.n_scans and np.all(np.isfinite(res.trajectory.poses_xyt))
    vel = [e for e in res.backend.edges if e.kind is EdgeKind.VELOCITY]
    assert len(vel) >= n_frames - 3 and all(e.j - e.i == 4 for e in vel)
    m = radar_metrics(res.trajectory, log.groundtruth)
    odo = radar_metrics(log.odometry, log.groundtruth)
    assert m["ate"] < 0.1 and m["rmse_y"] < 0.05  # 2 m run: stays on the track
    assert odo["ate"] > 0  # (sanity: the encoder is biased)


@pytest.mark.parametrize("bad", [0, -2, 2.5, True])
def test_bad_scans_per_frame(bad) -> None:
    with pytest.raises(ConfigError, match="scans_per_frame"):
        TunnelSlamConfig(scans_per_frame=bad)


def test_scan_to_scan_matches_consecutive_keyframes(log) -> None:
    res = run_log(log, TunnelSlamConfig(frontend=FrontendKind.CSM_S2S, scans_per_frame=5))
    assert res.backend.n_poses == len(range(0, log.n_scans, 5))
    between = [e for e in res.backend.edges if e.kind is EdgeKind.BETWEEN]
    assert between and all(e.j - e.i == 5 for e in between)


def test_run_cli_delegates_revised_frontends(tmp_path) -> None:
    """``fgslam run LOG --frontend htmr-csm`` goes through the multipath revision loop (report has its section)."""
    import json

    from fgslam.cli import main
    from frontends.sim.tunnel import write_tunnel_simulation

    write_tunnel_simulation(tmp_path / "log", simulate_tunnel(default_config(seed=1, length=1.5)))
    (tmp_path / "cfg.yaml").write_text("multipath:\n  max_passes: 2\n", encoding="utf-8")
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "log"), "--out", str(out), "--frontend", "htmr-csm", "--config",
                 str(tmp_path / "cfg.yaml"), "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["frontend"] == "htmr-csm" and report["revision"]["passes"] == 2
