"""Radar pipeline on a short simulated tunnel: fusion vs odometry, scan-to-scan drift, outputs and bad inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fgslam.cli import main
from fgslam.factors_odometry import scaled_odometry_error_and_jacobians
from fgslam.grid import MAP_OCCUPIED, read_map_server
from fgslam.io.tum import read_tum_trajectory_file
from fgslam.drivers.tunnel import radar_metrics, run_log
from fgslam.slam.tunnel import FrontendKind, TunnelSlamConfig
from frontends.sim.tunnel import default_config, simulate_tunnel, write_tunnel_simulation

SEED, LENGTH = 0, 5.0  # ~430 scans (simulated, seed 0)


@pytest.fixture(scope="module")
def sim():
    return simulate_tunnel(default_config(seed=SEED, length=LENGTH))


@pytest.fixture(scope="module")
def runs(sim):
    out = {}
    for name, fe, odo, rail in (
        ("csm", FrontendKind.CSM, True, True),
        ("s2s_bare", FrontendKind.CSM_S2S, False, False),
    ):
        res = run_log(sim.log, TunnelSlamConfig(frontend=fe, use_odometry=odo, use_rail=rail))
        out[name] = radar_metrics(res.trajectory, sim.log.groundtruth)
    return out


def test_scaled_odometry_jacobians_match_numerical() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        pi, pj = rng.normal(0, 1, 3), rng.normal(0, 1, 3)
        scale, m = 1.0 + rng.normal(0, 0.05), rng.normal(0, 0.3, 3)
        _, ji, jj, jc = scaled_odometry_error_and_jacobians(pi, pj, scale, m)
        from fgslam import se2

        def num(f, n):
            eps = 1e-6
            cols = []
            for a in range(n):
                d = np.zeros(n)
                d[a] = eps
                cols.append((f(d) - f(-d)) / (2 * eps))
            return np.column_stack(cols)

        res = lambda a, b, c: scaled_odometry_error_and_jacobians(a, b, c, m)[0]  # noqa: E731
        np.testing.assert_allclose(num(lambda d: res(se2.compose(pi, se2.exp(d)), pj, scale), 3), ji, atol=1e-6)
        np.testing.assert_allclose(num(lambda d: res(pi, se2.compose(pj, se2.exp(d)), scale), 3), jj, atol=1e-6)
        np.testing.assert_allclose(num(lambda d: res(pi, pj, scale + d[0]), 1), jc, atol=1e-6)


def test_fusion_beats_odometry_along_track() -> None:
    """Scan-to-submap CSM + encoder + rail: smaller Error_X and ATE than the biased encoder alone, on 10 m (the
    encoder's 1.5 % scale bias needs a few metres to be observable; measured: 0.033 vs 0.156 m Error_X; on the 5 m
    run 0.059 vs 0.078 m)."""
    sim10 = simulate_tunnel(default_config(seed=SEED, length=10.0))
    res = run_log(sim10.log, TunnelSlamConfig(frontend=FrontendKind.CSM))
    csm = radar_metrics(res.trajectory, sim10.log.groundtruth)
    odo = radar_metrics(sim10.log.odometry, sim10.log.groundtruth)
    assert csm["error_x"] < 0.75 * odo["error_x"]
    assert csm["ate"] < odo["ate"]


def test_scan_to_scan_without_odometry_or_rail_drifts(runs) -> None:
    """Without odometry and rail, scan-to-scan CSM drifts: its heading and position errors exceed the fused run's."""
    bare, fused = runs["s2s_bare"], runs["csm"]
    assert bare["rmse_theta"] > 1.5 * fused["rmse_theta"]
    assert bare["ate"] > 2.0 * fused["ate"]


def test_no_odometry_run_finishes(sim) -> None:
    cfg = TunnelSlamConfig(frontend=FrontendKind.CSM, use_odometry=False)
    res = run_log(sim.log, cfg)
    assert len(res.trajectory) == sim.log.n_scans and np.all(np.isfinite(res.trajectory.poses_xyt))
    n_keyframes = len(range(0, sim.log.n_scans, cfg.scans_per_frame))
    assert res.n_matches > 0.8 * n_keyframes
    m = radar_metrics(res.trajectory, sim.log.groundtruth)
    odo = radar_metrics(sim.log.odometry, sim.log.groundtruth)
    # radar + rail alone (no encoder) beat the biased encoder along the track (5 m, measured Error_X seeds 0/1/2:
    # 0.017/0.008/0.040 vs 0.078/0.065/0.072 m; its ATE does not on seed 1: 0.041 vs 0.038 m)
    assert m["error_x"] < odo["error_x"]


def test_empty_scans_keep_the_chain(sim) -> None:
    """Drop every detection of 30 consecutive scans: the trajectory still has a pose for each, via odometry."""
    log = sim.log
    keep = (log.scan < 100) | (log.scan >= 130)
    from fgslam.io.radarlog import RadarLog

    cut = RadarLog(
        scan=log.scan[keep], t=log.t[keep], range=log.range[keep], azimuth=log.azimuth[keep], rcs=log.rcs[keep],
        doppler=log.doppler[keep], sensor=log.sensor, rail=log.rail, odometry=log.odometry,
        groundtruth=log.groundtruth,
    )
    small = RadarLog(
        scan=cut.scan[cut.scan < 200], t=cut.t[cut.scan < 200], range=cut.range[cut.scan < 200],
        azimuth=cut.azimuth[cut.scan < 200], rcs=cut.rcs[cut.scan < 200], doppler=cut.doppler[cut.scan < 200],
        sensor=log.sensor, rail=log.rail,
        odometry=type(log.odometry)(log.odometry.stamps[:200], log.odometry.poses_xyt[:200]),
        groundtruth=type(log.groundtruth)(log.groundtruth.stamps[:200], log.groundtruth.poses_xyt[:200]),
    )
    res = run_log(small, TunnelSlamConfig())
    gap = res.trajectory.poses_xyt[100:130] - small.groundtruth.poses_xyt[100:130]
    odo_gap = small.odometry.poses_xyt[100:130] - small.groundtruth.poses_xyt[100:130]
    # through the gap the poses move with the odometry increments from the last corrected pose, so the error in
    # the gap is the error at its start plus the odometry's own drift over the gap. (Whether that start beats the
    # odometry after 1.5 m is a coin flip on this short prefix: max |dx| seeds 0/1, without / with the follower
    # filter, 0.009/0.034 and 0.025/0.020 m against odometry 0.020/0.023 m.)
    steps = np.diff(res.trajectory.poses_xyt[99:131, 0]) - np.diff(small.odometry.poses_xyt[99:131, 0])
    assert np.abs(steps).max() < 1e-4
    start = abs(res.trajectory.poses_xyt[99, 0] - small.groundtruth.poses_xyt[99, 0])
    odo_drift = np.abs(odo_gap[:, 0] - (small.odometry.poses_xyt[99, 0] - small.groundtruth.poses_xyt[99, 0]))
    assert np.abs(gap[:, 0]).max() <= start + odo_drift.max() + 0.005


def test_cli_outputs_and_bad_inputs(tmp_path, sim, capsys) -> None:
    log_dir = tmp_path / "log"
    small = simulate_tunnel(default_config(seed=SEED, length=1.5))
    write_tunnel_simulation(log_dir, small)
    out = tmp_path / "out"
    assert main(["run", str(log_dir), "--out", str(out), "--frontend", "csm", "--quiet"]) == 0
    for name in ("trajectory.tum", "map.pgm", "map.yaml", "map.png", "detections.csv", "graph.g2o", "report.json",
                 "config.yaml", "hits.pgm", "hits.yaml"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["counts"]["scans"] == small.log.n_scans
    assert report["counts"]["detections"] == small.log.n_detections
    assert set(report["metrics"]) >= {"error_x", "rmse_y", "rmse_theta", "ate"}
    assert report["timings"]["total_s"] > 0 and report["timings"]["per_scan_ms"] > 0
    traj = read_tum_trajectory_file(out / "trajectory.tum")
    assert len(traj) == small.log.n_scans
    # the map lines up with the world: occupied cells along the far wall (y = 9 m)
    spec, img = read_map_server(out / "map.yaml")
    occ = np.argwhere(img == MAP_OCCUPIED)
    ys = spec.origin_y + (occ[:, 0] + 0.5) * spec.resolution
    assert np.any(np.abs(ys - small.scene.far_wall_y) < 0.3)
    header = (out / "detections.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["class", "weight"]

    # an output directory with earlier results: refused, nothing overwritten
    before = (out / "report.json").read_bytes()
    assert main(["run", str(log_dir), "--out", str(out), "--quiet"]) == 1
    assert "already holds results" in capsys.readouterr().err
    assert (out / "report.json").read_bytes() == before

    # a broken log: one line naming file, row and field; exit 1; no output written
    text = (log_dir / "detections.csv").read_text().splitlines()
    fields = text[3].split(",")
    fields[2] = "nan"
    text[3] = ",".join(fields)
    (log_dir / "detections.csv").write_text("\n".join(text) + "\n")
    bad_out = tmp_path / "bad_out"
    assert main(["run", str(log_dir), "--out", str(bad_out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert "detections.csv:4: field 'range'" in err and "\n" not in err
    assert not bad_out.exists() or not any(bad_out.iterdir())

    # unknown front-end
    assert main(["run", str(log_dir), "--out", str(tmp_path / "x"), "--frontend", "nope"]) == 1
