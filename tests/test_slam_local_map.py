"""fgslam.slam.local_map: the submap chain in its two policies (finished reference / building reference with
overlap), its bounded memory, the loop-search travel bookkeeping and the track filter's prediction."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.errors import ConfigError
from fgslam.slam.local_map import (LoopSearch, MatchTarget, PredictionConfig, SubmapChain, SubmapChainConfig,
                                   TrackFilter)
from frontends.csm import CorrelativeScanMatcher, LookupTableConfig, MatcherConfig
from frontends.loop_closure import CsmLoopMatcherConfig, LoopClosureConfig
from frontends.scan import Scan
from frontends.submap import SubmapConfig

TABLE = LookupTableConfig(resolution=0.1)


def _scan(k: int) -> Scan:
    return Scan(np.array([[1.0, 0.5 + 0.01 * k], [2.0, -0.5], [3.0, 1.0]]))


def _pose(k: int) -> np.ndarray:
    return np.array([1.0 * k, 0.0, 0.0])


def test_finished_policy_references_the_last_full_submap_and_keeps_a_bounded_window() -> None:
    chain = SubmapChain(SubmapChainConfig(submap=SubmapConfig(max_scans=3, table=TABLE), keep_distance_m=5.0))
    anchors = []
    for k in range(30):
        chain.add(k, _scan(k), _pose(k))
        if chain.ready:
            sm = chain.finish(_pose)
            anchors.append(sm.anchor_index)
            assert chain.reference is sm and sm.n_scans == 3 and sm.scan_indices == [k - 2, k - 1, k]
            # only submaps anchored within 5 m of the newest keyframe are kept (at least the reference)
            assert all(abs(s.anchor_pose[0] - k) <= 5.0 for s in chain.finished[:-1])
            assert len(chain.finished) <= 3
    assert anchors == list(range(0, 30, 3))
    chain.prepare()  # builds the reference table once
    assert chain.reference.table is chain.reference.table


def test_building_policy_matches_the_active_submap_with_overlap() -> None:
    cfg = SubmapChainConfig(submap=SubmapConfig(max_scans=4, table=TABLE), target=MatchTarget.BUILDING,
                            overlap_scans=2, table_every=2)
    chain = SubmapChain(cfg)
    assert chain.active_table() is None
    chain.add(0, _scan(0), _pose(0))
    t0 = chain.active_table()
    assert t0 is not None and chain.active.anchor_index == 0
    chain.add(1, _scan(1), _pose(1), anchor_world=_pose(0))
    assert chain.active_table() is t0  # one insertion: not rebuilt yet (table_every = 2)
    chain.add(2, _scan(2), _pose(2), anchor_world=_pose(0))
    assert chain.active_table() is not t0
    chain.add(3, _scan(3), _pose(3), anchor_world=_pose(0))
    assert chain.ready  # four new keyframes since the anchor
    old = chain.finish(_pose)
    assert old.anchor_index == 0 and old.scan_indices == [0, 1, 2, 3]
    new = chain.active
    # the new submap starts at the keyframe that closed the old one, seeded with the keyframe before it
    assert new.anchor_index == 3 and new.scan_indices == [2, 3]
    assert not chain.ready
    # a keyframe goes in at its pose relative to the anchor's current estimate
    moved_anchor = _pose(3) + np.array([0.2, 0.0, 0.0])
    chain.add(4, _scan(4), _pose(4) + np.array([0.2, 0.0, 0.0]), anchor_world=moved_anchor)
    np.testing.assert_allclose(new.points_xy()[-3:], _scan(4).points_xy + [1.0, 0.0], atol=1e-12)


def test_chain_config_rejects_bad_values() -> None:
    with pytest.raises(ConfigError):
        SubmapChainConfig(overlap_scans=-1)
    with pytest.raises(ConfigError):
        SubmapChainConfig(submap=SubmapConfig(max_scans=3), target=MatchTarget.BUILDING, overlap_scans=3)


def test_loop_search_travel_lookup() -> None:
    ls = LoopSearch(LoopClosureConfig(), CsmLoopMatcherConfig(), CorrelativeScanMatcher(MatcherConfig()))
    for k, m in ((0, 0.0), (5, 1.5), (10, 3.0)):
        ls.record_travel(k, m)
    ls.record_travel(10, 3.5)  # the same key again: updated
    assert [ls.travelled(k) for k in (0, 4, 5, 9, 10, 99)] == [0.0, 0.0, 1.5, 1.5, 3.5, 3.5]


def test_track_filter_predicts_constant_velocity() -> None:
    kf = TrackFilter(PredictionConfig(), np.zeros(3), (0.01, 0.01, 0.002))
    for _ in range(20):
        kf.predict(0.1)
        kf.update_velocity(1.0, 0.03)
    x0 = kf.pose[0]
    kf.predict(0.5)
    assert kf.velocity == pytest.approx(1.0, abs=0.02)
    assert kf.pose[0] - x0 == pytest.approx(0.5, abs=0.02)
    assert kf.pose_covariance.shape == (3, 3) and np.all(np.linalg.eigvalsh(kf.pose_covariance) > 0)
