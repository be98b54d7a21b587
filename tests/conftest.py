"""Shared test fixtures: where the real datasets are (and a skip when they are absent), the rail-recovery check and
the rail residual's numerical Jacobian."""

from __future__ import annotations

from pathlib import Path

import math

import os

import numpy as np
import pytest
from hypothesis import settings

# CI (.ci/run sets HYPOTHESIS_PROFILE=ci) replays the same examples every run, so a landing never hangs on a draw;
# a developer's plain `pytest` keeps drawing new ones, which is how hypothesis finds the cases worth an @example
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real public datasets in ../shared/data (skipped with a reason only when the folder is absent)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real datasets not available: {SHARED_DATA} is absent")
    return SHARED_DATA


@pytest.fixture
def scanner_on_true_poses():
    """Factory ``(family, seed, max_poses, cfg) -> (slam, log, known_poses_xyt, spec)``: a ``ScannerSlam`` fed every
    revolution of a simulated scanner-family log (one scan per pose) at its true poses, SLAM off (``cfg``'s other
    settings kept), and the grid spec of its calibrated-ASR points."""
    import dataclasses

    from fgslam.drivers.hallway import HallwayRunConfig, revolutions
    from fgslam.slam.scanners import ScannerSlam, Technique, grid_spec_from_points, to_world
    from frontends.scanners.radar import FmcwRadarModel
    from frontends.sim.hallway import simulate_family_log

    def build(family: str, seed: int, max_poses: int, cfg: HallwayRunConfig | None = None):
        log = simulate_family_log(family, seed, max_poses=max_poses, scans_per_pose=1)
        cfg = cfg or HallwayRunConfig()
        cfg = dataclasses.replace(cfg, slam=dataclasses.replace(cfg.slam, enabled=False))
        slam = ScannerSlam(cfg, FmcwRadarModel.from_mapping(log.sensor, source=log.source), log.scanner)
        for rev, _, gt in revolutions(log):
            slam.add_revolution(rev, None, gt)
        known = log.groundtruth.poses_xyt
        tp = slam.points(Technique.ASR_CALIBRATED)
        return slam, log, known, grid_spec_from_points(to_world(known[tp.pose], tp.points_xy), known, cfg.map)

    return build


def _rail_recovery_rms(rail, truth_xyt: np.ndarray, odometry_xyt: np.ndarray, odometry_sigma: np.ndarray):
    """Batch-optimise a chain of ``odometry_xyt (N-1,3)`` increments (start fixed at ``truth_xyt[0]``) without and with
    a rail prior on every pose; RMS of the rail residual's error against the truth for each:
    ``((lateral, heading) without the rail, (lateral, heading) with it)``."""
    from fgslam import se2
    from fgslam.backend import Backend

    n = len(truth_xyt)

    def solve(with_rail: bool) -> np.ndarray:
        b = Backend()
        pose = truth_xyt[0].copy()
        b.add_pose(0, pose)
        b.add_prior(0, truth_xyt[0], np.eye(3) * 1e-10)
        for k in range(1, n):
            pose = se2.compose(pose, odometry_xyt[k - 1])
            b.add_pose(k, pose)
            b.add_odometry(k - 1, k, odometry_xyt[k - 1], np.diag(odometry_sigma**2))
            if with_rail:
                b.add_rail_prior(k, rail)
        return b.optimize_batch(from_initial=True).poses_xyt

    def rms(est: np.ndarray) -> tuple[float, float]:
        r = rail.residual(est) - rail.residual(truth_xyt)
        return float(np.sqrt(np.mean(r[:, 0] ** 2))), float(np.sqrt(np.mean(se2.wrap(r[:, 1]) ** 2)))

    return rms(solve(False)), rms(solve(True))


@pytest.fixture
def calibrated_asr_on_off():
    """``(slam, log, known, spec, **map_changes) -> (quality_on, quality_off)``: ``map_quality`` of the calibrated-ASR
    map at the known poses with ``slam``'s config as it is and with ``map_changes`` applied to its map config (a
    ``scanner_on_true_poses`` result), checking that the lateration map does not change with them."""
    import dataclasses

    from fgslam.slam.scanners import Technique
    from frontends.scanners.evaluate import map_quality

    def compare(slam, log, known, spec, **map_changes):
        cfg = slam.config
        on = slam.map(Technique.ASR_CALIBRATED, known, spec)[1].probability()
        lat = slam.map(Technique.LATERATION, known, spec)[1].logodds
        slam.config = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, **map_changes))
        off = slam.map(Technique.ASR_CALIBRATED, known, spec)[1].probability()
        assert np.array_equal(slam.map(Technique.LATERATION, known, spec)[1].logodds, lat)
        return (map_quality(spec, on, log.scene, known, cfg.evaluation),
                map_quality(spec, off, log.scene, known, cfg.evaluation))

    return compare


@pytest.fixture
def rail_recovery_rms():
    """:func:`_rail_recovery_rms`: odometry alone vs odometry + rail prior, scored on the rail residual."""
    return _rail_recovery_rms


def _rail_numerical_jacobian(rail, pose, h: float = 1e-6) -> np.ndarray:
    """Central differences ``(2,3)`` of ``rail.residual`` along GTSAM's own retraction of the Pose2 tangent
    (``pose``: a ``gtsam.Pose2``), the heading difference wrapped."""
    from fgslam import se2

    jac = np.zeros((2, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        plus, minus = pose.retract(d), pose.retract(-d)
        rp = rail.residual(np.array([plus.x(), plus.y(), plus.theta()]))
        rm = rail.residual(np.array([minus.x(), minus.y(), minus.theta()]))
        diff = rp - rm
        diff[1] = se2.wrap(diff[1])
        jac[:, k] = diff / (2 * h)
    return jac


@pytest.fixture(scope="session")
def rail_numerical_jacobian():
    """:func:`_rail_numerical_jacobian` (session scope, so hypothesis tests may use it)."""
    return _rail_numerical_jacobian


def _match_factor_bias(edges, poses_true_xyt: np.ndarray) -> tuple[float, float, int]:
    """Along-track bias of a run's constrained between-factors against the truth: the least-squares slope of the
    measured dx error on the true dx (relative, e.g. -0.01 = matches under-state the motion by 1 %), the RMS of the
    dx error (m) and the number of edges used (those with sigma_x < 1 m, i.e. not flagged degenerate)."""
    from fgslam import se2
    from fgslam.backend import EdgeKind

    err, base = [], []
    for e in edges:
        if e.kind is EdgeKind.BETWEEN and math.sqrt(e.covariance[0, 0]) < 1.0:
            truth = se2.between(poses_true_xyt[e.i], poses_true_xyt[e.j])
            err.append(e.measured_xyt[0] - truth[0])
            base.append(truth[0])
    err, base = np.array(err), np.array(base)
    return float(err @ base / (base @ base)), float(np.sqrt(np.mean(err**2))), len(err)


@pytest.fixture(scope="session")
def match_factor_bias():
    """:func:`_match_factor_bias` (the tunnel tests' along-track bias of the match factors)."""
    return _match_factor_bias
