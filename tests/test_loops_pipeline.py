"""Laser SLAM on a real CARMEN log (first 150 Intel scans) and loop-closure acceptance / robustness."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import Backend, EdgeKind
from fgslam.cli import main
from fgslam.errors import ConfigError
from fgslam.io.carmen import read_carmen_log, write_carmen_log
from fgslam.drivers.laser import LaserRunConfig, ate_rmse, run_laser
from fgslam.types import Robust, RobustKernel
from frontends.loop_closure import GlobalMatch, LoopClosureConfig, LoopClosureDetector, SubmapRef

N_SCANS = 150  # about 100 m of the Intel lab: one loop around the central block


@pytest.fixture(scope="module")
def intel_small(shared_data):
    log = read_carmen_log(shared_data / "carmen_corrected_logs_radish" / "intel-corrected.log.gz")
    result = run_laser(log, LaserRunConfig(max_scans=N_SCANS))
    return log, result


@pytest.mark.slow
def test_small_real_log_accuracy_and_closures(intel_small):
    log, r = intel_small
    assert len(r.poses_xyt) == N_SCANS
    # Reference = GMapping's corrected poses, themselves a few cm off the truth; synthetic odometry drifts by
    # metres over this loop. 0.15 m is 3x the ATE we measure (0.04 m) and ~10x below the odometry's.
    assert r.metrics["odometry_ate_rmse_m"] > 0.8
    assert r.metrics["ate_rmse_m"] < 0.15
    assert r.loop_stats["accepted"] >= 1
    loops = [e for e in r.backend.edges if e.kind is EdgeKind.LOOP]
    assert len(loops) == r.loop_stats["accepted"]
    # every accepted closure agrees with the reference relative pose (closure precision on this log)
    for c in r.closures:
        if c.accepted:
            truth = se2.between(r.reference_xyt[c.anchor], r.reference_xyt[c.query])
            err = se2.between(truth, c.measured_xyt)
            assert np.hypot(err[0], err[1]) < 0.3 and abs(err[2]) < np.deg2rad(3.0)


@pytest.mark.slow
def test_loop_closure_helps_against_no_loop_closure(intel_small, shared_data):
    log, with_lc = intel_small
    cfg = LaserRunConfig(max_scans=N_SCANS)
    cfg = dataclasses.replace(cfg, slam=dataclasses.replace(cfg.slam, loop_closure=dataclasses.replace(
        cfg.slam.loop_closure, enabled=False)))
    without = run_laser(log, cfg)
    assert without.loop_stats["queries"] == 0
    assert not [e for e in without.backend.edges if e.kind is EdgeKind.LOOP]
    assert with_lc.metrics["ate_rmse_m"] < without.metrics["ate_rmse_m"]


def _graph_copy(result, wrong: np.ndarray, robust: Robust | None) -> Backend:
    """The run's graph plus one wrong closure between two far-apart poses."""
    b = Backend()
    for k, p in zip(result.backend.indices, result.poses_xyt):
        b.add_pose(int(k), p)
    for e in result.backend.edges:
        if e.kind is EdgeKind.PRIOR:
            b.add_prior(e.i, e.measured_xyt, e.covariance)
        else:
            b.add_between(e.i, e.j, e.measured_xyt, e.covariance, robust=e.robust, kind=e.kind)
    b.add_between(20, 120, wrong, np.diag([0.05, 0.05, 0.01]) ** 2, robust=robust, kind=EdgeKind.LOOP)
    return b


def test_injected_wrong_closure_is_downweighted(intel_small):
    _, r = intel_small
    truth = se2.between(r.reference_xyt[20], r.reference_xyt[120])
    wrong = se2.compose(truth, np.array([3.0, -2.0, 0.6]))
    plain = _graph_copy(r, wrong, None).optimize_batch()
    cauchy = _graph_copy(r, wrong, Robust(RobustKernel.CAUCHY, 1.0)).optimize_batch()
    gnc = _graph_copy(r, wrong, None).optimize_batch(gnc=True)
    base = r.metrics["ate_rmse_m"]
    ate_plain = ate_rmse(plain.poses_xyt, r.reference_xyt)
    ate_cauchy = ate_rmse(cauchy.poses_xyt, r.reference_xyt)
    ate_gnc = ate_rmse(gnc.poses_xyt, r.reference_xyt)
    assert ate_plain > base + 0.2  # a Gaussian wrong closure bends the map
    assert ate_cauchy < base + 0.05  # Cauchy keeps it harmless
    assert ate_gnc < base + 0.05  # so does GNC (TLS) without any kernel


class _FixedMatcher:
    """Returns a preset match for every candidate (stands in for CSM)."""

    def __init__(self, pose_xyt, score=0.95):
        self.pose, self.score = np.asarray(pose_xyt, float), score

    def __call__(self, submap, points_xy, guess_xyt, window_xy, window_theta):
        return GlobalMatch(self.pose, np.diag([0.02, 0.02, 0.005]) ** 2, self.score)


def _chain(n=60, step=0.5):
    b = Backend()
    poses = np.zeros((n, 3))
    poses[:, 0] = np.arange(n) * step
    b.add_pose(0, poses[0])
    b.add_prior(0, poses[0], np.eye(3) * 1e-8)
    for k in range(1, n):
        b.add_pose(k, poses[k])
        b.add_odometry(k - 1, k, [step, 0, 0], np.diag([0.01, 0.01, 0.002]) ** 2)
    b.update()
    return b, poses


def test_detector_rejects_inconsistent_and_accepts_consistent_match():
    b, poses = _chain()
    cfg = LoopClosureConfig(min_scan_gap=5, max_distance_m=5.0, query_distance_m=0.0)
    truth_rel = se2.between(poses[47], poses[50])
    cases = (
        (se2.compose(truth_rel, [1.5, 1.0, 0.4]), 0.95, "consistency"),  # a confident match 1.8 m / 23 deg off
        (truth_rel, 0.2, "score"),
        (truth_rel, 0.95, "accepted"),
    )
    for pose, score, expect in cases:
        det = LoopClosureDetector(cfg, _FixedMatcher(pose, score))
        det.add_submap(SubmapRef(0, 47, 44, np.zeros((3, 2))), poses[47, :2])
        tried = det.query(b, 50, np.zeros((5, 2)))
        assert len(tried) == 1 and tried[0].reason == expect
        assert det.stats.accepted == (expect == "accepted") and det.stats.rejected == (expect != "accepted")
        loops = [e for e in b.edges if e.kind is EdgeKind.LOOP]
        assert len(loops) == (1 if expect == "accepted" else 0)


def test_candidate_search_radius_gap_and_cap():
    cfg = LoopClosureConfig(min_scan_gap=10, max_candidates=2, max_distance_m=5.0)
    det = LoopClosureDetector(cfg, _FixedMatcher(np.zeros(3)))
    rng = np.random.default_rng(0)
    anchors = rng.uniform(-50, 50, (500, 2))
    for i, a in enumerate(anchors):
        det.add_submap(SubmapRef(i, 10 * i, 10 * i + 9, np.zeros((2, 2))), a)
    query = np.array([1.0, 2.0])
    got = det.candidate_submaps(10_000, query, 5.0)
    d = np.linalg.norm(anchors - query, axis=1)
    expected = np.argsort(d)[: min(2, int(np.sum(d <= 5.0)))]
    assert [s.id for s in got] == expected.tolist()
    # submaps too recent for the query are skipped
    assert all(10_000 - s.last >= 10 for s in det.candidate_submaps(10_000, query, 5.0))
    assert det.candidate_submaps(5, query, 5.0) == []
    with pytest.raises(ConfigError):
        LoopClosureConfig(min_search_radius_m=20.0, max_distance_m=5.0)


def test_cli_runs_carmen_log_and_refuses_overwrite(shared_data, tmp_path):
    log = read_carmen_log(shared_data / "carmen_corrected_logs_radish" / "aces-corrected.log.gz")
    small = write_carmen_log(tmp_path / "aces40.log.gz", log.scans[:40], log.params)
    out = tmp_path / "out"
    # the copy has no NEFF lines, so its odometry fields (corrected poses) would pass for real odometry: ask for noise
    assert main(["run", str(small), "--out", str(out), "--frontend", "csm", "--quiet", "--no-loop-closure",
                 "--odometry", "synthetic"]) == 0
    for name in ("trajectory.tum", "map.pgm", "map.yaml", "map.png", "graph.g2o", "report.json", "config.yaml"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["counts"]["loop_closure"]["queries"] == 0
    # SLAM against the log's odometry on the same 40 scans (measured: 0.028 vs 0.205 m ATE)
    assert report["n_scans"] == 40 and report["metrics"]["ate_rmse_m"] < 0.5 * report["metrics"]["odometry_ate_rmse_m"]
    assert main(["run", str(small), "--out", str(out), "--quiet"]) == 1  # never overwrite without --force
    assert main(["run", str(small), "--out", str(out), "--frontend", "htmr-csm", "--force", "--quiet"]) == 1
    bad = tmp_path / "bad.log"
    bad.write_text("FLASER 3 1 2\n")
    assert main(["run", str(bad), "--out", str(tmp_path / "o2"), "--quiet"]) == 1


def test_keyframe_loop_closer_builds_submaps_and_closes():
    from frontends.loop_closure import KeyframeLoopCloser

    b, poses = _chain()
    cfg = LoopClosureConfig(min_scan_gap=5, max_distance_m=10.0, min_search_radius_m=8.0, query_distance_m=0.0)
    # the matcher always reports the true relative pose of anchor 40 -> scan 54 (and is only asked for it:
    # the submap of scans 40..49 is the only finished one and scan 54 the first with min_scan_gap to scan 49)
    truth = se2.between(poses[40], poses[54])
    closer = KeyframeLoopCloser(LoopClosureDetector(cfg, _FixedMatcher(truth)), submap_scans=10)
    pts = np.array([[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]])
    tried = []
    for k in range(40, 55):
        tried += closer.step(b, k, pts)
    assert [s.anchor for s in closer.detector.submaps] == [40]
    assert closer.detector.submaps[0].points_xy.shape == (30, 2)
    assert len(tried) == 1 and tried[0].accepted and tried[0].anchor == 40 and tried[0].query == 54
