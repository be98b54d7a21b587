"""Long-unclosed loops: right closures the consistency gate rejects (the estimate drifted beyond its marginal) are
held and accepted once several queries agree pairwise; wrong ones that do not agree stay rejected."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import Backend, EdgeKind
from fgslam.errors import ConfigError
from fgslam.types import RobustKernel
from frontends.loop_closure import GlobalMatch, LoopClosureConfig, LoopClosureDetector, SubmapRef

COV = np.diag([0.02, 0.02, 0.005]) ** 2
N = 80


class _TruthMatcher:
    """Returns the true pose of the current query in the submap's anchor frame (a right match), optionally
    displaced by a per-query offset (wrong matches); stands in for CSM."""

    def __init__(self, truth: np.ndarray):
        self.truth = truth
        self.k = 0
        self.offset: dict[int, np.ndarray] = {}

    def __call__(self, submap, points_xy, guess_xyt, window_xy, window_theta):
        z = se2.between(self.truth[submap.anchor], self.truth[self.k])
        if self.k in self.offset:
            z = se2.compose(z, self.offset[self.k])
        return GlobalMatch(z, COV, 0.95)


def _drifted_ring():
    """A circle driven with odometry whose heading is biased 0.03° per step against a noise model of 0.05° per
    step: at the return the estimate is ~0.5 m / 2.4° off, many sigmas for the gate."""
    ang = np.linspace(0, 2 * np.pi * (N - 1) / N, N)
    truth = np.stack([8 * np.cos(ang), 8 * np.sin(ang), se2.wrap(ang + np.pi / 2)], axis=1)
    b = Backend()
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], np.eye(3) * 1e-8)
    est = truth[0]
    for k in range(1, N):
        d = se2.between(truth[k - 1], truth[k]) + np.array([0.0, 0.0, np.deg2rad(0.03)])
        est = se2.compose(est, d)
        b.add_pose(k, est)
        b.add_odometry(k - 1, k, d, np.diag([0.005, 0.005, np.deg2rad(0.05)]) ** 2)
    b.update()
    return b, truth


def _run(scale: float, wrong: dict[int, np.ndarray] | None = None, queries=range(70, 80, 2)):
    b, truth = _drifted_ring()
    cfg = LoopClosureConfig(min_scan_gap=5, min_search_radius_m=6.0, query_distance_m=0.0, max_candidates=1,
                            recheck_sigma_scale=scale, robust_kernel=RobustKernel.NONE)
    m = _TruthMatcher(truth)
    m.offset = wrong or {}
    det = LoopClosureDetector(cfg, m)
    for sid, a in enumerate((0, 4, 8)):
        det.add_submap(SubmapRef(sid, a, a + 3, np.zeros((3, 2))), b.pose(a)[:2])
    for k in queries:
        m.k = k
        before = det.stats.accepted
        det.query(b, k, np.zeros((5, 2)))
        if det.stats.accepted > before:
            b.update()
            det.refresh(b.pose)
    return b, truth, det


def test_off_rejects_the_drifted_right_closures_by_consistency():
    _, _, det = _run(0.0)  # recheck off
    assert det.stats.accepted == 0 and det.stats.rejected_consistency == 5
    assert {c.reason for c in det.candidates} == {"consistency"}


def test_held_right_closures_are_accepted_once_three_queries_agree():
    b, truth, det = _run(3.0)
    first = [c for c in det.candidates if c.accepted]
    # 70, 72, 74 are held (the gate is off by d2 19-21 > 16.27), accepted together at 74; after the update the
    # later queries pass the gate itself
    assert [c.query for c in first] == [70, 72, 74, 76, 78]
    assert det.stats.accepted_recheck == 3 and det.stats.rejected_consistency == 0
    assert all(c.mahalanobis2 > 16.27 for c in first[:3]) and all(c.mahalanobis2 < 16.27 for c in first[3:])
    assert len([e for e in b.edges if e.kind is EdgeKind.LOOP]) == det.stats.accepted == 5
    err = se2.between(truth[N - 1], b.estimate()[N - 1])
    assert np.hypot(err[0], err[1]) < 0.02  # the loop is closed (0.33 m off without the closures)


def test_a_held_candidate_needs_the_recheck_score():
    b, truth = _drifted_ring()
    cfg = LoopClosureConfig(min_scan_gap=5, min_search_radius_m=6.0, query_distance_m=0.0, max_candidates=1,
                            recheck_sigma_scale=3.0, recheck_min_score=0.96)  # the stand-in matcher scores 0.95
    m = _TruthMatcher(truth)
    det = LoopClosureDetector(cfg, m)
    det.add_submap(SubmapRef(0, 0, 3, np.zeros((3, 2))), b.pose(0)[:2])
    for k in range(70, 80, 2):
        m.k = k
        det.query(b, k, np.zeros((5, 2)))
    assert {c.reason for c in det.candidates} == {"consistency"} and det.stats.accepted == 0


def test_wrong_matches_of_different_offsets_are_never_accepted():
    rng = np.random.default_rng(3)
    wrong = {k: np.array([*rng.uniform(-0.8, 0.8, 2), np.deg2rad(rng.uniform(-3, 3))]) for k in range(70, 80, 2)}
    _, _, det = _run(3.0, wrong)
    assert sum(c.reason == "held" for c in det.candidates) >= 3  # the pairwise check is what rejects them
    assert det.stats.accepted == 0 and det.stats.accepted_recheck == 0


def test_recheck_config_is_validated():
    with pytest.raises(ConfigError, match="recheck_sigma_scale"):
        LoopClosureConfig(recheck_sigma_scale=0.5)
    with pytest.raises(ConfigError, match="recheck_min_score"):
        LoopClosureConfig(recheck_min_score=1.5)
    with pytest.raises(ConfigError, match="recheck_support"):
        LoopClosureConfig(recheck_support=0)


def test_mahalanobis_ranking_prefers_anchors_along_the_uncertain_axis():
    det = LoopClosureDetector(LoopClosureConfig(min_scan_gap=0), matcher=None)
    # anchors 3 m along x, 2 m along y from the query
    for sid, xy in enumerate(((3.0, 0.0), (-3.0, 0.0), (0.0, 2.0), (0.0, -2.0))):
        det.add_submap(SubmapRef(sid, 10 * sid, 10 * sid + 1, np.zeros((2, 2))), np.array(xy))
    plain = det.candidate_submaps(100, np.zeros(2), 5.0, count=2)
    assert sorted(s.id for s in plain) == [2, 3]  # nearest by distance: the y anchors
    cov = np.diag([4.0, 0.1])  # the drift is along x
    wide = det.candidate_submaps(100, np.zeros(2), 5.0, count=2, cov_xy=cov)
    assert sorted(s.id for s in wide) == [0, 1]


def _loose_line(n=60, sigma_xy=0.3):
    """A straight drive with loose odometry: the marginal positional sigma grows to ~sigma_xy·sqrt(n)."""
    truth = np.stack([np.arange(n) * 0.5, np.zeros(n), np.zeros(n)], axis=1)
    b = Backend()
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], np.eye(3) * 1e-8)
    for k in range(1, n):
        b.add_pose(k, truth[k])
        b.add_odometry(k - 1, k, se2.between(truth[k - 1], truth[k]), np.diag([sigma_xy, sigma_xy, 0.002]) ** 2)
    b.update()
    return b, truth


@pytest.mark.parametrize("wide_sigma, expected", [(0.0, 2), (0.5, 6)])
def test_wide_search_tries_more_candidates_when_the_marginal_is_large(wide_sigma, expected):
    b, truth = _loose_line()
    sigma = np.sqrt(np.linalg.eigvalsh(b.marginal_covariance(59)[:2, :2]).max())
    assert 2.0 < sigma < 3.0  # > wide_sigma_m: ceil(sigma / 0.5) * 2 >= 10 candidates, capped at 6
    m = _TruthMatcher(truth)
    m.k = 59
    det = LoopClosureDetector(LoopClosureConfig(min_scan_gap=5, query_distance_m=0.0, max_distance_m=10.0,
                                                wide_sigma_m=wide_sigma), m)
    for sid, a in enumerate(range(46, 55)):  # 9 submaps 2.5-6.5 m behind the query, within the 3-sigma radius
        det.add_submap(SubmapRef(sid, a, a, np.zeros((3, 2))), b.pose(a)[:2])
    tried = det.query(b, 59, np.zeros((5, 2)))
    assert len(tried) == expected and det.stats.wide_queries == (wide_sigma > 0)


def test_wide_config_is_validated():
    with pytest.raises(ConfigError, match="max_wide_candidates"):
        LoopClosureConfig(wide_sigma_m=1.0, max_wide_candidates=1)
