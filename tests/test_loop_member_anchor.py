"""A closure against a bent submap is attached to the member scan it matched, not to the anchor.

Simulated scene (seed 3): a submap of 10 scans along a straight 9 m track whose estimated member poses bend by
0.8° per metre against the truth (7.2° at the far end), as a drifting scan-to-submap chain leaves them. A query
seen only near the far end matches the far members' points; relative to the anchor that match carries the bend.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from fgslam import se2
from fgslam.backend import Backend
from fgslam.config import from_dict
from fgslam.errors import ConfigError, InputError
from frontends.csm import CorrelativeScanMatcher, MatcherConfig
from frontends.loop_closure import (ClosureAttach, CsmGlobalMatcher, CsmLoopMatcherConfig, GlobalMatch, LoopClosureConfig, LoopClosureDetector, ReachSearch,
                                    SubmapRef)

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
                            min_score=0.0, attach=ClosureAttach.NEAREST, search_submap_reach=ReachSearch.ALWAYS)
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


def test_reach_search_finds_the_far_end_the_anchor_search_misses():
    """With ReachSearch.OFF the anchor 9 m away is outside a 2 m search radius; ALWAYS and FALLBACK (the default)
    count the submap's reach and find it."""
    world, truth, query_truth, submap, b = _case()
    matcher = CsmGlobalMatcher(CorrelativeScanMatcher(MatcherConfig()))
    base = dict(min_scan_gap=5, query_distance_m=0.0, max_candidates=1, max_mahalanobis2=1e9, min_score=0.0,
                max_distance_m=2.0, min_search_radius_m=2.0)
    assert LoopClosureConfig().search_submap_reach is ReachSearch.FALLBACK
    det = LoopClosureDetector(LoopClosureConfig(**base, search_submap_reach=ReachSearch.OFF), matcher)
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
    with pytest.raises(ConfigError, match="attach"):
        from_dict(LoopClosureConfig, {"attach": "member"}, "config.yaml loop_closure")
    with pytest.raises(ConfigError, match="search_submap_reach"):
        from_dict(LoopClosureConfig, {"search_submap_reach": "sometimes"}, "config.yaml loop_closure")
    assert from_dict(LoopClosureConfig, {"search_submap_reach": "fallback"}).search_submap_reach is ReachSearch.FALLBACK


# ------------------------------------------------------------------ attach by overlap, min_overlap gate
def _case_with_point_members():
    world, truth, query_truth, submap, b = _case()
    counts = [len(_scan(world, truth[i])) for i in range(10)]
    rows = np.repeat(np.arange(10), counts)
    return world, truth, query_truth, dataclasses.replace(submap, point_members=rows), b


def test_overlap_counts_each_query_point_once_per_member():
    """Two members: points of member 0 on x in [0, 1), member 1 on x in [2, 3) (10 each, 0.1 m apart); a query of
    10 points 2.2 cm from member 1's points."""
    pts = np.column_stack([np.r_[np.arange(0, 1, 0.1), np.arange(2, 3, 0.1)], np.zeros(20)])
    s = SubmapRef(0, 0, 1, pts, member_keys=np.array([0, 7]), members_xyt=np.array([[0, 0, 0], [2, 0, 0.0]]),
                  point_members=np.repeat([0, 1], 10))
    tree = cKDTree(pts)
    q = np.column_stack([np.arange(2, 3, 0.1) + 0.01, np.full(10, 0.02)])
    assert s.overlap(tree, np.zeros(3), q, 0.05) == (1, 1.0)
    # the pose moves the query: shifted back by the pose it is on member 1 again; placed 0.9 m further only its
    # first point (x = 2.91) is within 0.05 m of member 1; 2 m further, none is on anything
    assert s.overlap(tree, np.array([1.0, 0.0, 0.0]), q - [1.0, 0.0], 0.05) == (1, pytest.approx(1.0))
    assert s.overlap(tree, np.array([0.9, 0.0, 0.0]), q, 0.05) == (1, pytest.approx(0.1))
    assert s.overlap(tree, np.array([2.0, 0.0, 0.0]), q, 0.05) == (-1, 0.0)
    # without point_members the whole submap is one member: the anchor, fraction of points on any point
    bare = SubmapRef(0, 0, 1, pts)
    assert bare.overlap(tree, np.zeros(3), np.r_[q, [[10.0, 10.0]]], 0.05) == (-1, pytest.approx(10 / 11))
    assert s.member(-1)[0] == 0 and s.member(1)[0] == 7


def test_overlap_attach_keeps_the_right_closure_and_min_overlap_rejects_the_wrong_one():
    """Simulated (seed 3). The far-end query of the bent submap through CSM: attached by overlap it goes to a far
    member and is right (attached to the anchor the same match is > 5° off, see above). Then the same query with a
    wrong match, 0.5 m / 6° off the truth in the attached member's frame, scored high and with a tight covariance
    (what passes the score, degeneracy and loose consistency gates): few of its points lie on any member, so the
    min_overlap gate rejects it, while the right closure passes it."""
    world, truth, query_truth, submap, b = _case_with_point_members()
    scan = _scan(world, query_truth)
    cfg = LoopClosureConfig(min_scan_gap=5, query_distance_m=0.0, max_candidates=1, max_mahalanobis2=1e9,
                            min_score=0.0, attach=ClosureAttach.OVERLAP, min_overlap=0.3,
                            search_submap_reach=ReachSearch.ALWAYS)
    det = LoopClosureDetector(cfg, CsmGlobalMatcher(CorrelativeScanMatcher(MatcherConfig())))
    det.add_submap(submap, np.zeros(2))
    (right,) = det.query(b, 50, scan)
    assert right.accepted and right.anchor in (8, 9) and right.overlap >= 0.5
    err = se2.between(se2.between(truth[right.anchor], query_truth), right.measured_xyt)
    assert np.hypot(err[0], err[1]) < 0.1 and abs(np.rad2deg(err[2])) < 1.5

    off = np.array([0.4, -0.3, np.deg2rad(6.0)])
    wrong_pose = se2.compose(se2.compose(submap.members_xyt[right.anchor], se2.between(truth[right.anchor],
                                                                                      query_truth)), off)
    stub = lambda *_: GlobalMatch(wrong_pose, np.diag([0.02, 0.02, 0.005]) ** 2, 0.9)  # noqa: E731
    det2 = LoopClosureDetector(cfg, stub)
    det2.add_submap(submap, np.zeros(2))
    (wrong,) = det2.query(b, 50, scan)
    assert wrong.reason == "overlap" and not wrong.accepted and wrong.overlap < 0.3
    truth_rel = se2.between(truth[wrong.anchor], query_truth)
    werr = se2.between(truth_rel, wrong.measured_xyt)
    assert np.hypot(werr[0], werr[1]) > 0.3  # against the truth of the member it would have joined: wrong
    assert det2.stats.rejected_overlap == 1 and det2.stats.accepted == 0


def test_overlap_options_are_checked():
    for bad in ({"overlap_radius_m": 0.0}, {"overlap_radius_m": -0.1}, {"min_overlap": 1.5},
                {"min_overlap": -0.1}, {"min_overlap": 0.3, "attach": ClosureAttach.ANCHOR},
                {"min_overlap": 0.3, "attach": ClosureAttach.NEAREST}):
        with pytest.raises(ConfigError):
            LoopClosureConfig(**bad)
    assert from_dict(LoopClosureConfig, {"attach": "overlap", "min_overlap": 0.3}).attach is ClosureAttach.OVERLAP
    pts = np.zeros((4, 2))
    with pytest.raises(InputError, match="point_members"):
        SubmapRef(0, 0, 1, pts, member_keys=np.array([0]), members_xyt=np.zeros((1, 3)),
                  point_members=np.array([0, 0, 1, 0]))  # row 1 of a 1-member submap
    with pytest.raises(InputError, match="point_members"):
        SubmapRef(0, 0, 1, pts, member_keys=np.array([0]), members_xyt=np.zeros((1, 3)), point_members=np.zeros(3))
    with pytest.raises(InputError, match="member_keys"):
        SubmapRef(0, 0, 1, pts, member_keys=np.array([0, 1]), members_xyt=np.zeros((1, 3)))


def test_loop_search_passes_each_points_member_row():
    """LoopSearch.add_submap: every point's member row follows the scan it came from; a scan without an index
    (None) is no member (-1)."""
    from fgslam.slam.local_map import LoopSearch
    from frontends.scan import Scan
    from frontends.submap import Submap

    sm = Submap(np.zeros(3), anchor_index=4)
    sm.insert(Scan(np.array([[1.0, 0.0], [2.0, 0.0]])), np.zeros(3), index=4)
    sm.insert(Scan(np.array([[1.0, 1.0], [1.0, 1.5]])), np.array([0.5, 0.0, 0.0]), index=None)
    sm.insert(Scan(np.array([[1.0, 2.0], [1.0, 3.0], [1.0, 4.0]])), np.array([1.0, 0.0, 0.0]), index=6)
    ls = LoopSearch(LoopClosureConfig(), CsmLoopMatcherConfig(), CorrelativeScanMatcher(MatcherConfig()))
    ls.add_submap(sm, 6)
    (ref,) = ls.detector.submaps
    assert ref.member_keys.tolist() == [4, 6]
    assert ref.point_members.tolist() == [0, 0, -1, -1, 1, 1, 1]
    assert np.allclose(ref.points_xy[4], [2.0, 2.0])
