"""Two opt-in matching settings of the tunnel radar (benchmarks/results/tunnel_drift.md 14, 15): the matching's points
at their mean-unbiased polar-to-Cartesian position (``MatchingConfig.polar_mean``) and the coverage clip of a
scan-to-submap match (``MatchingConfig.coverage_clip``; with ``coverage_any_member`` only the scan points no member
keyframe of the reference had in view are left out). Label-free: only detections and poses go in."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fgslam.errors import ConfigError
from fgslam.slam.tunnel import MatchingConfig, TunnelRadarSlam, TunnelSlamConfig
from frontends.scan import Scan
from frontends.sensor import RadarSensorModel
from frontends.submap import Submap

MOUNT = np.array([0.0, 0.0, math.pi / 2])  # the radar looks to the robot's left


def _slam(**matching) -> TunnelRadarSlam:
    cfg = TunnelSlamConfig()
    return TunnelRadarSlam(replace(cfg, matching=replace(cfg.matching, **matching)), RadarSensorModel(), MOUNT)


@pytest.mark.parametrize("azimuth_deg", [52.0, 58.0])
def test_polar_mean_removes_the_azimuth_noise_pull_towards_the_sensor(azimuth_deg) -> None:
    """Many noisy detections of one scatterer at a large azimuth (ARS408 table: σ_a 3-4.5°): the mean of the plain
    Cartesian points sits closer to the sensor by about r·(1 − exp(−σ_a²/2)); with ``polar_mean`` the mean of the
    matching's points is the true point (within the Monte-Carlo error), and the map's points stay as measured."""
    rng = np.random.default_rng(3)
    sensor = RadarSensorModel()
    r_true, a_true = 13.0, math.radians(azimuth_deg)
    n = 200_000
    sa = float(sensor.azimuth_sigma(np.array([a_true]))[0])
    # the sensor's own noise model, drawn around the true azimuth (σ from the true azimuth, as the simulator)
    r = r_true + rng.normal(0.0, sensor.range_sigma, n)
    a = a_true + rng.normal(0.0, sa, n)
    truth_robot = np.array([-r_true * math.sin(a_true), r_true * math.cos(a_true)])  # sensor x -> robot y
    means = {}
    for on in (False, True):
        slam = _slam(polar_mean=on)
        slam.add_scan(0.0, r, a, np.zeros(n), odometry_xyt=np.zeros(3))
        means[on] = slam._buffer[0].points_xy.mean(axis=0)
        plain = slam._points._a[:n] if slam._points is not None else None
        if plain is not None:  # the map keeps the measured points
            np.testing.assert_allclose(plain[:, 0], r * np.cos(a))
    pull = np.linalg.norm(means[False] - truth_robot)
    # the sensor-side pull the correction is for: r (1 - exp(-σ²/2)) up to the drawn σ's variation along the ray
    assert pull > 0.5 * r_true * (1 - math.exp(-sa**2 / 2)) > 0.005
    mc = 3 * r_true * sa / math.sqrt(n)  # Monte-Carlo error of the mean, cross-range
    assert np.linalg.norm(means[True] - truth_robot) < max(0.25 * pull, mc)


def _submap_two_members() -> Submap:
    sm = Submap(np.zeros(3), anchor_index=0)
    pts = np.array([[0.0, 5.0], [1.0, 5.0]])
    sm.insert(Scan(pts), np.zeros(3), index=0)
    sm.insert(Scan(pts), np.array([0.5, 0.0, 0.0]), index=5)
    return sm


def test_coverage_clip_drops_points_outside_any_members_view() -> None:
    """A point straight across (seen by every member) is kept; a point ahead beyond the oldest member's ±60°
    field of view (9 m lateral, so the view ends 15.6 m ahead of that member) is left out of the score; the
    returned scan keeps its points (only weights change) and the clip narrows further with a margin."""
    slam = _slam(coverage_clip=True, coverage_any_member=False)
    sm = _submap_two_members()
    pred = np.array([1.0, 0.0, 0.0])  # the new keyframe, ahead of both members
    scan = Scan(np.array([[0.0, 9.0], [14.9, 9.0], [15.2, 9.0], [-14.0, 9.0], [3.0, 9.0], [-2.0, 9.0],
                          [0.5, 9.0]]), weights=np.ones(7))
    out = slam._covered(scan, sm, pred)
    np.testing.assert_array_equal(out.points_xy, scan.points_xy)
    # world x = 1 + px; member sensors at x 0 and 0.5; view along the track up to 9·tan 60° = 15.59 m
    np.testing.assert_array_equal(out.weights, [1, 0, 0, 1, 1, 1, 1])  # 15.9 / 16.2 m ahead of member 0: out
    narrow = _slam(coverage_clip=True, coverage_any_member=False, coverage_margin_deg=10.0)._covered(scan, sm, pred)
    # 50° from member 0 ends 10.7 m ahead: 3 m and -2 m and 0 stay; -14 m (15 m behind member 0.5) goes
    np.testing.assert_array_equal(narrow.weights, [1, 0, 0, 0, 1, 1, 1])


def test_coverage_clip_keeps_the_scan_when_too_few_points_remain() -> None:
    slam = _slam(coverage_clip=True, coverage_any_member=False)
    scan = Scan(np.array([[30.0, 9.0], [31.0, 9.0], [0.0, 9.0]]), weights=np.ones(3))
    out = slam._covered(scan, _submap_two_members(), np.array([1.0, 0.0, 0.0]))
    assert out is scan  # one point left < matching.min_points: matched unclipped


@pytest.mark.parametrize("bad", [-1.0, 90.0, float("nan"), True, "5"])
def test_coverage_margin_is_checked(bad) -> None:
    with pytest.raises(ConfigError, match="coverage_margin_deg"):
        MatchingConfig(coverage_margin_deg=bad)


def test_both_are_off_by_default() -> None:
    m = TunnelSlamConfig().matching
    assert m.polar_mean is False and m.coverage_clip is False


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
