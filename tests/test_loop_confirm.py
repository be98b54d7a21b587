"""Closures a loose gate cannot check: after a long unclosed drive the marginal of the query is metres wide, so a
perceptual alias of the old pass (a match metres off along a corridor, tight surface covariance) passes the
consistency gate with a small d² (ACES, default noise, draws 1-3: query 242 -> submap 0, 3.66 m off, gate d² 0.80,
σ_xy 2.85 m; benchmarks/results/loop_closure_carmen.md, 2026-12-18 j). With ``confirm_sigma_m`` such a candidate
is held until candidates of more than ``recheck_support`` queries agree with it pairwise."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import Backend, EdgeKind
from fgslam.errors import ConfigError
from fgslam.slam.laser import LaserSlamConfig
from frontends.loop_closure import GlobalMatch, LoopClosureConfig, LoopClosureDetector, SubmapRef

COV = np.diag([0.02, 0.02, 0.004]) ** 2  # the alias's surface is as tight as a right match's
N = 80


class _Matcher:
    """The true pose of the query in the submap's anchor frame, displaced by ``offset[k]`` (an alias) for the
    queries listed; queries in ``silent`` find nothing (no match), as most queries near an alias do."""

    def __init__(self, truth: np.ndarray, score: float = 0.68):
        self.truth, self.score = truth, score
        self.k = 0
        self.offset: dict[int, np.ndarray] = {}
        self.silent: set[int] = set()

    def __call__(self, submap, points_xy, guess_xyt, window_xy, window_theta):
        if self.k in self.silent:
            return None
        z = se2.between(self.truth[submap.anchor], self.truth[self.k])
        if self.k in self.offset:
            z = se2.compose(z, self.offset[self.k])
        return GlobalMatch(z, COV, self.score)


def _loose_ring():
    """A circle of radius 8 m driven with loose odometry (0.15 m per step along and across): at the return the
    marginal positional sigma is ~1.5-2 m, while the estimate itself follows the truth."""
    ang = np.linspace(0, 2 * np.pi * (N - 1) / N, N)
    truth = np.stack([8 * np.cos(ang), 8 * np.sin(ang), se2.wrap(ang + np.pi / 2)], axis=1)
    b = Backend()
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], np.eye(3) * 1e-8)
    for k in range(1, N):
        b.add_pose(k, truth[k])
        b.add_odometry(k - 1, k, se2.between(truth[k - 1], truth[k]), np.diag([0.15, 0.15, 0.002]) ** 2)
    b.update()
    return b, truth


def _laser_config(**changes) -> LoopClosureConfig:
    """The laser's loop-closure defaults, with the search fitted to the ring (every query tries submap 0)."""
    base = LaserSlamConfig().loop_closure
    return dataclasses.replace(base, min_scan_gap=5, min_search_radius_m=7.0, query_distance_m=0.0, max_candidates=1,
                               **changes)


def _run(cfg: LoopClosureConfig, matcher: _Matcher, queries):
    b, truth = _loose_ring()
    matcher.truth = truth
    det = LoopClosureDetector(cfg, matcher)
    det.add_submap(SubmapRef(0, 0, 3, np.zeros((3, 2))), b.pose(0)[:2])
    for k in queries:
        matcher.k = k
        before = det.stats.accepted
        det.query(b, k, np.zeros((5, 2)))
        if det.stats.accepted > before:
            b.update()
            det.refresh(b.pose)
    return b, truth, det


ALIAS = np.array([3.0, 0.0, 0.0])  # 3 m along the driving direction: a corridor's next door
QUERIES = list(range(72, 80, 2))


def _alias_matcher() -> _Matcher:
    m = _Matcher(np.zeros((N, 3)))
    m.offset = {74: ALIAS}
    m.silent = {k for k in QUERIES if k != 74}
    return m


def test_the_isolated_alias_passes_the_gate_at_the_loose_marginal():
    """The premise: the gate alone (confirmation off) accepts the alias, d² small because Σ_k is metres wide."""
    b, truth, det = _run(_laser_config(confirm_sigma_m=0.0), _alias_matcher(), QUERIES)
    sigma = np.sqrt(np.linalg.eigvalsh(_loose_ring()[0].marginal_covariance(74)[:2, :2]).max())
    assert sigma > 1.0
    (c,) = det.accepted()
    assert c.query == 74 and c.mahalanobis2 < 16.27
    err = se2.between(se2.between(truth[c.anchor], truth[c.query]), c.measured_xyt)
    assert np.hypot(err[0], err[1]) > 2.9  # wrong by the alias


def test_the_laser_defaults_hold_the_isolated_alias_back():
    """Fails on the code before confirm_sigma_m (the laser accepted the alias): one query, nothing agrees with it."""
    b, truth, det = _run(_laser_config(), _alias_matcher(), QUERIES)
    assert det.stats.accepted == 0 and det.stats.accepted_confirmed == 0
    assert [c.reason for c in det.candidates if c.measured_xyt is not None] == ["unconfirmed"]
    assert det.stats.rejected_unconfirmed == 1
    assert not [e for e in b.edges if e.kind is EdgeKind.LOOP]


def test_right_closures_of_three_queries_confirm_each_other():
    m = _Matcher(np.zeros((N, 3)), score=0.9)
    b, truth, det = _run(_laser_config(), m, [70, 72, 74, 76, 78])
    acc = det.accepted()
    # 70 and 72 wait; 74 makes three agreeing queries, the group goes in; after the update the marginal is tight
    # and 76, 78 are accepted alone
    assert [c.query for c in acc] == [70, 72, 74, 76, 78]
    assert det.stats.accepted_confirmed == 3 and det.stats.rejected_unconfirmed == 0
    assert np.sqrt(np.linalg.eigvalsh(b.marginal_covariance(78)[:2, :2]).max()) < 0.5


def test_aliases_that_repeat_at_different_offsets_never_confirm():
    m = _Matcher(np.zeros((N, 3)))
    rng = np.random.default_rng(5)
    m.offset = {k: np.array([rng.choice([-1, 1]) * rng.uniform(2.0, 5.0), rng.uniform(-0.3, 0.3), 0.0])
                for k in range(70, 80, 2)}
    _, _, det = _run(_laser_config(), m, range(70, 80, 2))
    assert sum(c.reason == "unconfirmed" for c in det.candidates) == 5
    assert det.stats.accepted == 0


def test_a_tight_marginal_needs_no_confirmation():
    """Below confirm_sigma_m a candidate passing the gate goes in alone (the gate itself rejects a 3 m alias)."""
    m = _Matcher(np.zeros((N, 3)), score=0.9)
    m.silent = {72, 76, 78}
    _, _, det = _run(_laser_config(confirm_sigma_m=5.0), m, [70])
    assert det.stats.accepted == 1 and det.stats.rejected_unconfirmed == 0


@pytest.mark.parametrize("value", [-0.5, float("nan")])
def test_confirm_sigma_is_validated(value):
    with pytest.raises(ConfigError, match="confirm_sigma_m"):
        LoopClosureConfig(confirm_sigma_m=value)
