"""The any-member coverage clip of a tunnel scan-to-submap match (``MatchingConfig.coverage_any_member``,
benchmarks/results/tunnel_drift.md 15): only the scan points no member keyframe of the reference had in view are left
out of the score. Label-free: only the scan's points and the submap's member poses go in."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from fgslam.slam.tunnel import TunnelRadarSlam, TunnelSlamConfig
from frontends.scan import Scan
from frontends.sensor import RadarSensorModel
from frontends.submap import Submap

MOUNT = np.array([0.0, 0.0, math.pi / 2])  # the radar looks to the robot's left


def _slam(**matching) -> TunnelRadarSlam:
    cfg = TunnelSlamConfig()
    return TunnelRadarSlam(replace(cfg, matching=replace(cfg.matching, **matching)), RadarSensorModel(), MOUNT)


def _submap_two_members() -> Submap:
    sm = Submap(np.zeros(3), anchor_index=0)
    pts = np.array([[0.0, 5.0], [1.0, 5.0]])
    sm.insert(Scan(pts), np.zeros(3), index=0)
    sm.insert(Scan(pts), np.array([0.5, 0.0, 0.0]), index=5)
    return sm


def test_any_member_keeps_points_only_one_member_saw() -> None:
    """Members at world x 0 and 0.5, the wall 9 m to the left: each sees ±9·tan 60° = ±15.59 m along the track.
    The scan at x 1: a point 15.9 m ahead of x 0 only the newer member saw, one at -15.3 only the older one; both
    are out with the every-member clip and kept with the any-member clip; a point 16.2 m ahead (no member) is out
    with both, the points straight across kept by both."""
    sm = _submap_two_members()
    pred = np.array([1.0, 0.0, 0.0])
    across = [[0.0, 9.0], [0.5, 9.0], [-1.0, 9.0], [2.0, 9.0]]  # enough points left for the clip (matching.min_points)
    scan = Scan(np.array(across + [[14.9, 9.0], [15.2, 9.0], [-16.3, 9.0], [-17.0, 9.0]]), weights=np.ones(8))
    every = _slam(coverage_clip=True, coverage_any_member=False)._covered(scan, sm, pred)
    anyone = _slam(coverage_clip=True, coverage_any_member=True)._covered(scan, sm, pred)
    np.testing.assert_array_equal(every.weights, [1, 1, 1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(anyone.weights, [1, 1, 1, 1, 1, 0, 1, 0])
    np.testing.assert_array_equal(anyone.points_xy, scan.points_xy)  # only weights change


def test_the_clip_is_opt_in_and_its_variant_any_member() -> None:
    m = TunnelSlamConfig().matching
    assert m.coverage_clip is False and m.coverage_any_member is True
