"""A closure against a bent submap is attached to the member scan it matched, not to the anchor.

Simulated scene (seed 3): a submap of 10 scans along a straight 9 m track whose estimated member poses bend by
0.8° per metre against the truth (7.2° at the far end), as a drifting scan-to-submap chain leaves them. A query
seen only near the far end matches the far members' points; relative to the anchor that match carries the bend.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import Backend
from fgslam.config import from_dict
from fgslam.errors import ConfigError
from frontends.csm import CorrelativeScanMatcher, MatcherConfig
from frontends.loop_closure import CsmGlobalMatcher, LoopClosureConfig, LoopClosureDetector, ReachSearch, SubmapRef

BEND = np.deg2rad(0.8)  # per 1 m member step
RANGE = 3.0


def _world(rng):
    """Short wall pieces (2 cm point spacing) scattered over a 16 m x 8 m area."""
    pieces = []
    for _ in range(160):
        c = rng.uniform([-3.0, -4.0], [13.0, 4.0])
        a = rng.uniform(0, np.pi)
        t = np.arange(-0.4, 0.4, 0.02)[:, None]
        pieces.append(c + t * np.array([np.cos(a), np.sin(a)]))
    return np.concatenate(pieces)


def _scan(world, pose):
    local = se2.transform_points(se2.inverse(pose), world)
    return local[np.hypot(local[:, 0], local[:, 1]) < RANGE]


def _case():
    rng = np.random.default_rng(3)
    world = _world(rng)
    truth = np.array([[float(i), 0.0, 0.0] for i in range(10)])
    est = [np.zeros(3)]  # member poses in the anchor frame as the chain estimated them: each step turns by BEND
    for i in range(1, 10):
        est.append(se2.compose(est[-1], np.array([1.0, 0.0, BEND])))
    est = np.array(est)
    points = np.concatenate([se2.transform_points(est[i], _scan(world, truth[i])) for i in range(10)])
    query_truth = np.array([8.7, 0.15, np.deg2rad(10.0)])
    submap = SubmapRef(0, 0, 9, points, member_keys=np.arange(10), members_xyt=est)
    # the backend holds the estimate: members as estimated, the query where that estimate puts it
    b = Backend()
    poses = {i: est[i] for i in range(10)}
    poses[50] = se2.compose(est[9], se2.between(truth[9], query_truth))
    for k, p in poses.items():
        b.add_pose(k, p)
        b.add_prior(k, p, np.diag([0.05, 0.05, 0.02]) ** 2)
    b.update()
    return world, truth, query_truth, submap, b


def test_closure_on_a_bent_submap_is_attached_to_the_matched_member():
    world, truth, query_truth, submap, b = _case()
    matcher = CsmGlobalMatcher(CorrelativeScanMatcher(MatcherConfig()))
    cfg = LoopClosureConfig(min_scan_gap=5, query_distance_m=0.0, max_candidates=1, max_mahalanobis2=1e9,
                            min_score=0.0, attach_to_nearest_member=True, search_submap_reach=ReachSearch.ALWAYS)
    det = LoopClosureDetector(cfg, matcher)
    det.add_submap(submap, np.zeros(2))
    (c,) = det.query(b, 50, _scan(world, query_truth))
    assert c.accepted and c.anchor in (8, 9)
    err = se2.between(se2.between(truth[c.anchor], query_truth), c.measured_xyt)
    assert np.hypot(err[0], err[1]) < 0.1 and abs(np.rad2deg(err[2])) < 1.5
    # the same match held against the anchor is off by the submap's bend there (what a closure to the anchor
    # would have put into the graph)
    raw = se2.compose(submap.members_xyt[c.anchor], c.measured_xyt)
    anchor_err = se2.between(se2.between(truth[0], query_truth), raw)
    assert abs(np.rad2deg(anchor_err[2])) > 5.0


def test_without_members_the_anchor_is_used_and_reach_is_zero():
    _, _, _, submap, _ = _case()
    bare = SubmapRef(0, 0, 9, submap.points_xy)
    assert bare.reach_m == 0.0 and bare.nearest_member(np.array([9.0, 0.0, 0.0]))[0] == 0
    assert submap.reach_m > 8.5 and submap.nearest_member(np.array([4.2, 0.3, 0.0]))[0] == 4


def test_default_attaches_to_the_anchor_and_ignores_reach():
    """The member attachment and the reach search are opt-in (see LoopClosureConfig): by default the closure goes
    to the anchor, and the anchor 9 m away is outside a 2 m search radius."""
    world, truth, query_truth, submap, b = _case()
    matcher = CsmGlobalMatcher(CorrelativeScanMatcher(MatcherConfig()))
    base = dict(min_scan_gap=5, query_distance_m=0.0, max_candidates=1, max_mahalanobis2=1e9, min_score=0.0,
                max_distance_m=2.0, min_search_radius_m=2.0)
    det = LoopClosureDetector(LoopClosureConfig(**base), matcher)
    det.add_submap(submap, np.zeros(2))
    assert det.candidate_submaps(50, query_truth[:2], 2.0) == []
    for mode in (ReachSearch.ALWAYS, ReachSearch.FALLBACK):
        reach = LoopClosureDetector(LoopClosureConfig(**base, search_submap_reach=mode), matcher)
        reach.add_submap(submap, np.zeros(2))
        assert len(reach.candidate_submaps(50, query_truth[:2], 2.0)) == 1, mode


def test_reach_fallback_adds_no_candidate_where_an_anchor_is_near():
    """FALLBACK uses the reach only when no anchor is within the radius: with a second, short submap anchored next
    to the query, only that one is a candidate (ALWAYS takes both)."""
    _, _, query_truth, submap, _ = _case()
    matcher = CsmGlobalMatcher(CorrelativeScanMatcher(MatcherConfig()))
    near = SubmapRef(1, 9, 9, submap.points_xy)
    base = dict(min_scan_gap=5, query_distance_m=0.0, max_candidates=2, max_distance_m=2.0, min_search_radius_m=2.0)
    found = {}
    for mode in (ReachSearch.FALLBACK, ReachSearch.ALWAYS):
        det = LoopClosureDetector(LoopClosureConfig(**base, search_submap_reach=mode), matcher)
        det.add_submap(submap, np.zeros(2))
        det.add_submap(near, query_truth[:2] + np.array([0.5, 0.0]))
        found[mode] = [s.id for s in det.candidate_submaps(50, query_truth[:2], 2.0)]
    assert found[ReachSearch.FALLBACK] == [1]
    assert sorted(found[ReachSearch.ALWAYS]) == [0, 1]


def test_member_options_are_checked():
    with pytest.raises(ConfigError, match="attach_to_nearest_member"):
        from_dict(LoopClosureConfig, {"attach_to_nearest_member": "false"}, "config.yaml loop_closure")
    with pytest.raises(ConfigError, match="search_submap_reach"):
        from_dict(LoopClosureConfig, {"search_submap_reach": "sometimes"}, "config.yaml loop_closure")
    assert from_dict(LoopClosureConfig, {"search_submap_reach": "fallback"}).search_submap_reach is ReachSearch.FALLBACK
