"""The revision driver over the radar pipeline: no-Doppler logs, scans with every detection removed, outputs."""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace

import numpy as np
import pytest

from fgslam.backend import EdgeKind
from fgslam.io.radarlog import RadarLog
from fgslam.drivers.tunnel import run_log, run_revised_cli
from fgslam.slam.multipath import Frontend, MultipathRunConfig, doppler_available, doppler_track, run_revised
from fgslam.slam.tunnel import FrontendKind, MatchingConfig, TunnelSlamConfig
from frontends.doppler import DopplerConfig
from frontends.multipath import MultipathConfig
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel


@pytest.fixture(scope="module")
def tiny_log() -> RadarLog:
    cfg = default_config(seed=5, length=1.5)
    cfg = replace(cfg, motion=replace(cfg.motion, n_stops=0))
    return simulate_tunnel(cfg).log


def _without_doppler(log: RadarLog) -> RadarLog:
    return replace(log, doppler=np.full(log.n_detections, np.nan))


def test_doppler_track_on_simulated_scans(tiny_log):
    track = doppler_track(tiny_log, DopplerConfig(), RadarSensorModel.from_meta(tiny_log.sensor))
    gt = tiny_log.groundtruth.poses_xyt
    v_gt = np.gradient(gt[:, 0]) * tiny_log.rate_hz
    ok = track.ok
    assert ok.mean() > 0.9
    assert np.sqrt(np.mean((track.velocity_xy[ok, 0] - v_gt[ok]) ** 2)) < 0.05


def test_no_doppler_log_warns_and_runs(tiny_log, caplog):
    log = _without_doppler(tiny_log)
    assert not doppler_available(log)
    cfg = MultipathRunConfig(multipath=MultipathConfig(max_passes=2))
    with caplog.at_level(logging.WARNING):
        res = run_revised(log, Frontend.STMR_CSM_DOPPLER, cfg)
    assert "Doppler disabled" in caplog.text
    assert not res.doppler_used and res.passes == 2
    assert not any(e.kind is EdgeKind.VELOCITY for e in res.final.backend.edges)
    assert np.all(np.isfinite(res.final.trajectory.poses_xyt))


def test_scans_with_every_detection_removed_stay_connected(tiny_log):
    """Zero weights on a block of 20 scans: no match there and no Doppler fit either (the fits use only weighted
    detections, as after a revision that removed them); the odometry chain keeps every pose on the track, and
    without odometry the weak constant-velocity chain keeps the graph connected (drifting by < 0.4 m over the
    1.2 s gap)."""
    log = tiny_log
    w = np.ones(log.n_detections)
    gone = (log.scan >= 20) & (log.scan < 40)
    w[gone] = 0.0
    for use_odo in (True, False):
        cfg = replace(TunnelSlamConfig(), frontend=FrontendKind.STMR_CSM, use_odometry=use_odo, use_doppler=True,
                      velocity_inflation=2.0)
        res = run_log(log, cfg, weights=w)
        traj = res.trajectory.poses_xyt
        assert len(traj) == log.n_scans and np.all(np.isfinite(traj))
        err = np.abs(traj[:, 0] - log.groundtruth.poses_xyt[:, 0])
        assert err.max() < (0.1 if use_odo else 0.4), (use_odo, err.max())
        vel_edges = [e for e in res.backend.edges if e.kind is EdgeKind.VELOCITY]
        n_keyframes = len(range(0, log.n_scans, cfg.scans_per_frame))  # one pose node per keyframe
        n_gone = len(range(20, 40, cfg.scans_per_frame))  # keyframes whose fits all have zero weight
        assert len(vel_edges) >= n_keyframes - n_gone - 4


def test_cli_writes_revision_columns(tiny_log, tmp_path, capsys):
    from fgslam.io.radarlog import write_radar_log

    src = tmp_path / "log"
    write_radar_log(src, _without_doppler(tiny_log))
    cfg_path = tmp_path / "cfg.yaml"
    cfg_path.write_text("multipath:\n  max_passes: 2\n", encoding="utf-8")
    args = argparse.Namespace(log=str(src), out=str(tmp_path / "out"), frontend="stmr-csm-doppler",
                              config=str(cfg_path), force=False, no_rail=False, no_odometry=False, quiet=True)
    assert run_revised_cli(args) == 0
    assert "Doppler disabled" in capsys.readouterr().out
    header = (tmp_path / "out" / "detections.csv").read_text().splitlines()[0].split(",")
    for col in ("class", "weight", "theta_range", "evidence"):
        assert col in header
    for name in ("trajectory.tum", "map.pgm", "map.yaml", "report.json", "config.yaml", "graph.g2o"):
        assert (tmp_path / "out" / name).is_file()


def test_keyframe_velocity_factors_are_calibrated_against_ground_truth():
    """Doppler-only graph (no matches) on a simulated 6 m tunnel: the keyframe velocity factors' NEES against the
    true keyframe translations is near 2 (2 dof); the former fixed 0.1 m/s noise with inflation 2 gives 0.87."""
    cfg = default_config(seed=8, length=6.0)
    log = simulate_tunnel(replace(cfg, motion=replace(cfg.motion, n_stops=0))).log
    # no match is accepted (the mean-score floor is out of reach), so only odometry, rail and Doppler remain
    cfg = TunnelSlamConfig(use_doppler=True, matching=MatchingConfig(min_mean_score=1e9))
    res = run_log(log, cfg)
    gt = log.groundtruth.poses_xyt
    nees = []
    for e in res.backend.edges:
        if e.kind is EdgeKind.VELOCITY:
            c, s = np.cos(gt[e.i, 2]), np.sin(gt[e.i, 2])
            d = gt[e.j, :2] - gt[e.i, :2]
            r = e.translation_xy - np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
            nees.append(r @ np.linalg.solve(e.translation_cov, r))
    assert len(nees) > 40
    assert 1.3 < np.mean(nees) < 3.0, np.mean(nees)
