"""The ambiguity statistic of a loop match (``CsmGlobalMatcher.ambiguity``) and the rule that uses it
(``LoopClosureConfig.confirm_ambiguity``): at a loose marginal only a match with a rival along its weakest direction
waits for the confirmation; an unambiguous one is accepted at once (benchmarks/results/loop_closure_carmen.md,
2026-12-18 k)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgslam import se2
from fgslam.errors import ConfigError
from fgslam.slam.laser import LaserSlamConfig
from frontends.csm import CorrelativeScanMatcher, LookupTable, LookupTableConfig
from frontends.loop_closure import (CsmGlobalMatcher, CsmLoopMatcherConfig, GlobalMatch, LoopClosureConfig,
                                    SubmapRef, score_profile)
from tests.test_loop_confirm import ALIAS, COV, QUERIES, _alias_matcher, _laser_config, _Matcher, _run


def _wall(x0, y0, x1, y1, step=0.05):
    n = max(int(np.hypot(x1 - x0, y1 - y0) / step), 1)
    s = np.linspace(0, 1, n, endpoint=False)
    return np.stack([x0 + s * (x1 - x0), y0 + s * (y1 - y0)], axis=1)


def _corridor(period: float = 3.0, length: float = 30.0) -> np.ndarray:
    """Two walls 2 m apart along x with a 0.3 m deep door niche every ``period`` metres on both sides."""
    pts = []
    for side in (-1.0, 1.0):
        x = -length / 2
        while x < length / 2:
            pts += [_wall(x, side, x + period - 1.0, side), _wall(x + period - 1.0, side, x + period - 1.0, side * 1.3),
                    _wall(x + period - 1.0, side * 1.3, x + period, side * 1.3), _wall(x + period, side * 1.3, x + period, side)]
            x += period
    return np.concatenate(pts)


def _room() -> np.ndarray:
    """An irregular room: walls of different lengths, a pillar and a shelf."""
    pts = [_wall(-4, -3, 5, -3), _wall(5, -3, 5, 1), _wall(5, 1, 2, 4), _wall(2, 4, -4, 4), _wall(-4, 4, -4, -3),
           _wall(-1, -1, -0.5, -1), _wall(-0.5, -1, -0.5, 0.5), _wall(1.5, 2, 3.5, 2)]
    return np.concatenate(pts)


def _visible(world: np.ndarray, pose: np.ndarray, max_range: float) -> np.ndarray:
    """The points within ``max_range`` of ``pose``, in its robot frame (no occlusion: enough for a score profile)."""
    local = se2.transform_points(se2.inverse(pose), world)
    return local[np.hypot(local[:, 0], local[:, 1]) <= max_range]


def _matcher() -> CsmGlobalMatcher:
    return CsmGlobalMatcher(CorrelativeScanMatcher(LaserSlamConfig().matcher), CsmLoopMatcherConfig())


def _ambiguity(world: np.ndarray, pose: np.ndarray, cov: np.ndarray, max_range: float = 6.0) -> float:
    gm = _matcher()
    sub = SubmapRef(0, 0, 1, world)
    return gm.ambiguity(sub, _visible(world, pose, max_range), GlobalMatch(pose, cov, 0.9), 4.0)


def test_score_profile_peaks_at_the_true_pose_and_repeats_one_period_away():
    world = _corridor(period=3.0)
    pose = np.array([0.4, 0.1, 0.0])
    table = LookupTable.from_points(world, LookupTableConfig(resolution=0.05, sigma=0.07))
    t, score = score_profile(table, _visible(world, pose, 6.0), pose, np.array([1.0, 0.0]), 4.0, 0.05)
    assert score[np.argmin(np.abs(t))] == pytest.approx(score.max(), abs=1e-6)  # a periodic corridor: ties at ±3 m
    for period in (-3.0, 3.0):  # the niches repeat: the rival is one period along the corridor
        near = np.abs(t - period) <= 0.1
        assert score[near].max() > 0.9 * score.max()
    mid = np.abs(np.abs(t) - 1.5) <= 0.1  # half a period off: the niches miss each other
    assert score[mid].max() < 0.9 * score.max()


def test_a_periodic_corridor_match_is_ambiguous_along_it():
    """Weak direction along the corridor (x): the rival one period away scores as well as the match."""
    cov = np.diag([0.03, 0.01, 0.003]) ** 2
    assert _ambiguity(_corridor(), np.array([0.4, 0.1, 0.0]), cov) > 0.9


def test_a_distinctive_room_match_is_not():
    cov = np.diag([0.02, 0.015, 0.003]) ** 2
    for pose in (np.array([0.5, 0.3, 0.2]), np.array([-1.5, 1.0, -0.4])):
        assert _ambiguity(_room(), pose, cov) < 0.8


def test_the_direction_follows_the_covariance_in_the_matched_pose_frame():
    """The same corridor turned by 90° and a heading of 90°: the covariance's body-frame x is then the world's y,
    along the corridor, so the match is ambiguous again; with the weak axis across it is not."""
    world = se2.transform_points(np.array([0.0, 0.0, np.pi / 2]), _corridor())
    pose = np.array([-0.1, 0.4, np.pi / 2])
    assert _ambiguity(world, pose, np.diag([0.03, 0.01, 0.003]) ** 2) > 0.9
    assert _ambiguity(world, pose, np.diag([0.01, 0.03, 0.003]) ** 2) < 0.9


class _RatedMatcher(_Matcher):
    """:class:`_Matcher` with an ambiguity statistic: ``rival`` for every match."""

    def __init__(self, rival: float, **kw):
        super().__init__(np.zeros((80, 3)), **kw)
        self.rival = rival
        self.calls = 0

    def ambiguity(self, submap, points_xy, match, half_length_m):
        self.calls += 1
        return self.rival


def _isolated(rival: float, **changes):
    m = _RatedMatcher(rival)
    m.offset = {74: ALIAS}
    m.silent = {k for k in QUERIES if k != 74}
    return _run(_laser_config(**changes), m, QUERIES)


def test_an_unambiguous_match_at_a_loose_marginal_goes_in_at_once():
    b, truth, det = _isolated(0.6)
    (c,) = det.accepted()
    assert c.query == 74 and c.ambiguity == pytest.approx(0.6)
    assert det.stats.accepted_unambiguous == 1 and det.stats.rejected_unconfirmed == 0


def test_an_ambiguous_one_still_waits():
    """The isolated alias of test_loop_confirm with a rival as good as itself: held, never confirmed."""
    b, truth, det = _isolated(0.97)
    assert det.stats.accepted == 0 and det.stats.rejected_unconfirmed == 1
    assert [c.reason for c in det.candidates if c.measured_xyt is not None] == ["unconfirmed"]


def test_without_the_statistic_or_with_the_rule_off_every_candidate_waits():
    _, _, det = _run(_laser_config(), _alias_matcher(), QUERIES)  # a matcher without ``ambiguity``
    assert det.stats.accepted == 0 and det.stats.rejected_unconfirmed == 1
    b, truth, det = _isolated(0.1, confirm_ambiguity=0.0)
    assert det.stats.accepted == 0 and det.stats.rejected_unconfirmed == 1
    assert np.isnan(det.candidates[0].ambiguity)


def test_a_tight_marginal_never_asks_for_the_statistic():
    m = _RatedMatcher(0.99, score=0.9)
    _, _, det = _run(_laser_config(confirm_sigma_m=5.0), m, [70])
    assert det.stats.accepted == 1 and m.calls == 0


@pytest.mark.parametrize("value", [-0.1, float("nan")])
def test_confirm_ambiguity_is_validated(value):
    with pytest.raises(ConfigError, match="confirm_ambiguity"):
        LoopClosureConfig(confirm_ambiguity=value)


def test_the_profile_settings_are_validated():
    with pytest.raises(ConfigError, match="alias_step_m"):
        CsmLoopMatcherConfig(alias_step_m=0.0)
