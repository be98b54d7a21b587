"""The loop-closure revisit filter (``min_travel_m``): on a rail every older submap is close in space, so only a
submap reached again after a detour may become a candidate; and the radar pipeline wires it for shuttle runs."""

from __future__ import annotations

import dataclasses

import numpy as np

from fgslam.drivers.tunnel import run_log
from fgslam.slam.tunnel import TunnelSlamConfig
from frontends.loop_closure import LoopClosureConfig, LoopClosureDetector, SubmapRef
from frontends.sim.tunnel import default_config, simulate_tunnel


def _detector(min_travel_m: float) -> LoopClosureDetector:
    det = LoopClosureDetector(LoopClosureConfig(min_scan_gap=0, min_travel_m=min_travel_m, max_candidates=5), matcher=None)
    for i, x in enumerate((0.0, 2.0, 4.0)):  # submaps along a straight track, last scans 10, 20, 30
        det.add_submap(SubmapRef(i, anchor=10 * i, last=10 * (i + 1), points_xy=np.zeros((2, 2))), np.array([x, 0.0]))
    return det


def test_straight_driving_is_no_revisit() -> None:
    travelled = lambda k: 0.2 * k  # 0.2 m per scan straight ahead: path distance == straight-line distance  # noqa: E731
    det = _detector(min_travel_m=4.0)
    assert det.candidate_submaps(50, np.array([6.0, 0.0]), radius=10.0, travelled=travelled) == []
    # without the filter the same submaps are candidates
    assert len(_detector(0.0).candidate_submaps(50, np.array([6.0, 0.0]), radius=10.0, travelled=travelled)) == 3


def test_coming_back_after_a_detour_is_a_revisit() -> None:
    # drove to x = 10 and back to x = 3: 17 m travelled at scan 85; the submap at x = 2 (last scan 20, 4 m along
    # the path) is 13 m behind along the path but 1 m away: a detour of 12 m (10 m and 12 m for the others)
    travelled = lambda k: 0.2 * k  # noqa: E731
    got = _detector(min_travel_m=4.0).candidate_submaps(85, np.array([3.0, 0.0]), radius=10.0, travelled=travelled)
    assert {s.id for s in got} == {0, 1, 2}
    # a detour shorter than min_travel_m is not enough
    got = _detector(min_travel_m=11.0).candidate_submaps(85, np.array([3.0, 0.0]), radius=10.0, travelled=travelled)
    assert {s.id for s in got} == {0, 1}


def test_shuttle_run_queries_loop_closures_and_straight_run_finds_none() -> None:
    cfg = TunnelSlamConfig()
    shuttle = simulate_tunnel(default_config(seed=1, variant="shuttle", length=8.0)).log
    res = run_log(shuttle, cfg)
    assert res.loop_closure["queries"] > 0 and res.loop_closure["candidates"] > 0
    straight = simulate_tunnel(default_config(seed=1, length=8.0)).log
    res = run_log(straight, cfg)
    assert res.loop_closure["candidates"] == 0
    off = dataclasses.replace(cfg, loop_closure=dataclasses.replace(cfg.loop_closure, enabled=False))
    assert run_log(straight, off).loop_closure == {}
