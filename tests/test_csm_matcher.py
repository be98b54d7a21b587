"""Correlative scan matcher: accuracy, exact acceleration, degeneracy, weights, frames and bad inputs (simulated)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgslam import se2
from fgslam.errors import FgslamError
from frontends.csm import (
    CorrelativeScanMatcher,
    LookupTable,
    LookupTableConfig,
    MatcherConfig,
    SearchMethod,
    SearchWindow,
    cartographer_angular_step,
)
from frontends.scan import Scan
from frontends.sensor import RadarSensorModel
from frontends.sim.csm_pairs import corridor_scene, laser_observe, radar_pair, structured_scene

SIGMA = 0.02  # simulated laser-like point noise (m)
RES = 0.05
WINDOW = SearchWindow(0.4, 0.4, math.radians(5.0))


@pytest.fixture(scope="module")
def room():
    rng = np.random.default_rng(11)
    world = structured_scene(0.005)
    ref = laser_observe(world, np.zeros(3), rng, SIGMA, n_points=2000)
    table = LookupTable.from_scan(ref, LookupTableConfig(resolution=RES, sigma=math.sqrt(2) * SIGMA))
    return world, table


def _local_error(pose, truth):
    return se2.log(se2.between(pose, truth))


def test_accuracy_anywhere_in_window(room):
    """Offsets at the window corners and inside: error well under a cell and under one angular step."""
    world, table = room
    rng = np.random.default_rng(3)
    matcher = CorrelativeScanMatcher(MatcherConfig(window=WINDOW))
    corners = [np.array([sx * 0.37, sy * 0.37, st * math.radians(4.7)]) for sx in (-1, 1) for sy in (-1, 1)
               for st in (-1, 1)]
    inner = [np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), math.radians(rng.uniform(-5, 5))])
             for _ in range(6)]
    for truth in corners + inner:
        scan = laser_observe(world, truth, rng, SIGMA, n_points=300)
        r = matcher.match(scan, table, np.zeros(3))
        e = _local_error(r.pose, truth)
        assert np.hypot(e[0], e[1]) < 0.3 * RES, (truth, r.pose)
        assert abs(e[2]) < r.angular_step, (truth, r.pose)
        assert not r.degenerate.any()
        # the best grid pose is next to the truth (within 1.5 steps per axis)
        assert np.all(np.abs(se2.between(r.best_pose, truth)) < 1.5 * np.array([RES, RES, r.angular_step]))


def test_prior_away_from_origin_and_rotated_reference(room):
    """Frames: the same relative pose is found with a non-zero prior, and the covariance rotates with the pose."""
    world, table = room
    rng = np.random.default_rng(5)
    truth = np.array([0.9, -0.6, 0.8])
    scan = laser_observe(world, truth, rng, SIGMA, n_points=300)
    prior = truth + np.array([0.2, -0.15, math.radians(3)])
    r = CorrelativeScanMatcher(MatcherConfig(window=WINDOW)).match(scan, table, prior)
    e = _local_error(r.pose, truth)
    assert np.hypot(e[0], e[1]) < 0.3 * RES and abs(e[2]) < r.angular_step
    jac = np.eye(3)
    jac[:2, :2] = se2.rotation(r.pose[2]).T
    np.testing.assert_allclose(r.covariance, jac @ r.covariance_table @ jac.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(r.covariance) > 0)


def test_angular_step_rule():
    """Cartographer's rule: the farthest point moves exactly one cell per angular step."""
    for d_max, res in [(20.0, 0.02), (70.0, 0.05), (1.0, 0.1)]:
        step = cartographer_angular_step(d_max, res)
        assert 2 * d_max * math.sin(step / 2) == pytest.approx(res, rel=1e-9)


@pytest.mark.parametrize("seed", range(12))
def test_branch_and_bound_equals_exhaustive(seed):
    """Random scenes, scans and windows: same best pose, score and covariance as exhaustive search."""
    rng = np.random.default_rng(100 + seed)
    sensor = RadarSensorModel()
    truth = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), math.radians(rng.uniform(-2, 2))])
    pair = radar_pair(rng, sensor, truth, int(rng.integers(20, 61)), n_landmarks=int(rng.integers(20, 120)))
    res = float(rng.choice([0.03, 0.05, 0.08]))
    table = LookupTable.from_scan(pair.reference, LookupTableConfig(resolution=res))
    window = SearchWindow(rng.uniform(0.1, 0.8), rng.uniform(0.1, 0.8), math.radians(rng.uniform(0.5, 4)))
    cfg = MatcherConfig(window=window, max_depth=int(rng.integers(1, 7)),
                        angular_step=None if seed % 2 else math.radians(0.25))
    matcher = CorrelativeScanMatcher(cfg)
    prior = truth + rng.normal(0, [0.05, 0.05, 0.01])
    ex = matcher.match(pair.query, table, prior, method=SearchMethod.EXHAUSTIVE)
    bb = matcher.match(pair.query, table, prior, method=SearchMethod.BRANCH_AND_BOUND)
    assert bb.score == pytest.approx(ex.score, rel=1e-12, abs=1e-9)
    if not np.allclose(bb.best_pose, ex.best_pose, atol=1e-12):
        # a tie: the other pose must score the same on the exhaustive surface
        rescored = matcher.match(pair.query, table, bb.best_pose, window=SearchWindow(0.0, 0.0, 1e-9))
        assert rescored.score == pytest.approx(ex.score, abs=1e-9)
    np.testing.assert_allclose(bb.pose, ex.pose, atol=1e-9)
    np.testing.assert_allclose(bb.covariance, ex.covariance, rtol=1e-6, atol=1e-14)
    np.testing.assert_array_equal(bb.degenerate, ex.degenerate)
    assert bb.n_support == ex.n_support
    # one exhaustive pass over the window, plus a local one when the matcher re-searched on its rescaled table and
    # one per widening of the window (n_window is then the widened window's)
    once = ex.variance_factor == 1 and ex.window_doublings == 0
    assert ex.evaluated == ex.n_window if once else ex.evaluated > ex.n_window
    assert bb.evaluated < ex.evaluated


def test_corridor_is_degenerate_along_track():
    """Two long parallel walls: flagged along the corridor (inflated sigma), constrained across it and in heading."""
    rng = np.random.default_rng(7)
    world = corridor_scene(length=80.0, width=4.0, spacing=0.005)
    # the reference (a submap) reaches farther than the scan, so the scan's range limit is no along-track feature
    ref = laser_observe(world, np.zeros(3), rng, SIGMA, n_points=12000, max_range=30.0)
    table = LookupTable.from_scan(ref, LookupTableConfig(resolution=RES, sigma=math.sqrt(2) * SIGMA))
    cfg = MatcherConfig(window=WINDOW, degenerate_sigma_xy=10.0)
    truth = np.array([0.1, 0.07, math.radians(1.0)])
    scan = laser_observe(world, truth, rng, SIGMA, n_points=300)
    r = CorrelativeScanMatcher(cfg).match(scan, table, np.zeros(3))
    np.testing.assert_array_equal(r.degenerate, [True, False, False])
    assert math.sqrt(r.covariance_table[0, 0]) == pytest.approx(10.0, rel=1e-6)
    assert math.sqrt(r.covariance_table[1, 1]) < 0.5 * RES
    assert math.sqrt(r.covariance_table[2, 2]) < math.radians(0.5)
    # body frame: the across-corridor direction (table y) seen from the matched pose stays constrained
    n_body = se2.rotation(r.pose[2]).T @ np.array([0.0, 1.0])
    assert math.sqrt(n_body @ r.covariance[:2, :2] @ n_body) < 0.5 * RES
    assert abs(r.pose[1] - truth[1]) < 0.3 * RES and abs(r.pose[2] - truth[2]) < r.angular_step


def test_oblique_corridor_keeps_across_constraint():
    """A corridor at 30 deg to the table axes: the along-track line hits the x border (y stays inside the window);
    the inflated direction is the corridor's, the across direction stays tight."""
    rng = np.random.default_rng(8)
    rot = np.array([0.0, 0.0, math.radians(30)])
    world = se2.transform_points(rot, corridor_scene(length=80.0, width=4.0, spacing=0.005))
    ref = laser_observe(world, np.zeros(3), rng, SIGMA, n_points=12000, max_range=30.0)
    table = LookupTable.from_scan(ref, LookupTableConfig(resolution=RES, sigma=math.sqrt(2) * SIGMA))
    scan = laser_observe(world, np.array([0.05, -0.05, 0.0]), rng, SIGMA, n_points=300)
    r = CorrelativeScanMatcher(MatcherConfig(window=WINDOW)).match(scan, table, np.zeros(3))
    assert r.degenerate[0] and not r.degenerate[2]
    across = np.array([-math.sin(math.radians(30)), math.cos(math.radians(30))])
    along = np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    # The along-track direction comes from the regression of y on x inside the clipped window, so the across
    # sigma is not as tight as for an axis-aligned corridor (align the table with the rail where it is known).
    sd_across = math.sqrt(across @ r.covariance_table[:2, :2] @ across)
    sd_along = math.sqrt(along @ r.covariance_table[:2, :2] @ along)
    assert sd_along > 5.0 and sd_across < sd_along / 20


def test_zero_weight_points_change_nothing(room):
    world, table = room
    rng = np.random.default_rng(9)
    truth = np.array([0.1, -0.2, math.radians(2.0)])
    scan = laser_observe(world, truth, rng, SIGMA, n_points=200)
    junk = rng.uniform(-5, 5, (60, 2))
    noisy = Scan(np.concatenate([scan.points_xy, junk]), weights=np.concatenate([np.ones(200), np.zeros(60)]))
    matcher = CorrelativeScanMatcher(MatcherConfig(window=WINDOW))
    a = matcher.match(scan, table, np.zeros(3))
    b = matcher.match(noisy, table, np.zeros(3))
    np.testing.assert_array_equal(a.pose, b.pose)
    np.testing.assert_array_equal(a.covariance, b.covariance)
    assert a.score == b.score and b.n_points == 200


def test_down_weighting_outliers_restores_truth(room):
    """A ghost copy of the scene (multipath-like, shifted 0.3 m) biases the match; weighting it down removes that."""
    world, table = room
    rng = np.random.default_rng(10)
    truth = np.array([0.05, 0.05, 0.0])
    scan = laser_observe(world, truth, rng, SIGMA, n_points=120)
    ghost = laser_observe(world, truth + np.array([0.3, 0.0, 0.0]), rng, SIGMA, n_points=300)
    pts = np.concatenate([scan.points_xy, ghost.points_xy])
    matcher = CorrelativeScanMatcher(MatcherConfig(window=WINDOW))
    plain = matcher.match(Scan(pts), table, np.zeros(3))
    weighted = matcher.match(Scan(pts, weights=np.r_[np.ones(120), np.full(300, 0.05)]), table, np.zeros(3))
    err_plain = np.hypot(*_local_error(plain.pose, truth)[:2])
    err_weighted = np.hypot(*_local_error(weighted.pose, truth)[:2])
    assert err_plain > 2 * RES
    assert err_weighted < 0.3 * RES


def test_fewer_weighted_points_give_larger_covariance(room):
    """STMR weights enter the noise model: halving all weights widens the covariance."""
    world, table = room
    rng = np.random.default_rng(12)
    scan = laser_observe(world, np.array([0.1, 0.0, 0.01]), rng, SIGMA, n_points=150)
    matcher = CorrelativeScanMatcher(MatcherConfig(window=WINDOW))
    full = matcher.match(scan, table, np.zeros(3))
    half = matcher.match(Scan(scan.points_xy, weights=np.full(150, 0.5)), table, np.zeros(3))
    assert np.all(np.diag(half.covariance) > np.diag(full.covariance))


def test_bad_inputs_raise(room):
    _, table = room
    matcher = CorrelativeScanMatcher(MatcherConfig(window=WINDOW))
    with pytest.raises(FgslamError):
        LookupTable.from_points(np.zeros((0, 2)))
    with pytest.raises(FgslamError):
        LookupTable.from_points(np.array([[0.0, np.nan]]))
    with pytest.raises(FgslamError):
        SearchWindow(0.0, 0.0, 0.0)
    with pytest.raises(FgslamError):
        SearchWindow(0.1, -0.1, 0.0)
    with pytest.raises(FgslamError):
        SearchWindow(0.1, 0.1, 4.0)
    with pytest.raises(FgslamError):
        LookupTableConfig(resolution=0.0)
    with pytest.raises(FgslamError):
        MatcherConfig(temperature=0.0)
    scan = Scan(np.array([[1.0, 0.0], [0.0, 1.0]]), weights=np.zeros(2))
    with pytest.raises(FgslamError):
        matcher.match(scan, table, np.zeros(3))
    with pytest.raises(FgslamError):
        matcher.match(Scan(np.ones((3, 2))), table, np.array([0.0, np.nan, 0.0]))
    with pytest.raises(FgslamError):
        matcher.match(np.ones((3, 2)), table, np.zeros(3))
    with pytest.raises(FgslamError):
        LookupTable.from_points(np.array([[0.0, 0.0], [1e4, 1e4]]), LookupTableConfig(resolution=0.01))


def test_lookup_values_follow_the_gaussian():
    """Table cells hold -0.5 * Mahalanobis^2 of the nearest point (max over points), floored."""
    cfg = LookupTableConfig(resolution=0.01, sigma=0.1, floor_sigmas=3.0)
    table = LookupTable.from_points(np.array([[0.0, 0.0], [1.0, 0.0]]), cfg)
    var = 0.1**2 + 0.01**2 / 12
    for d in (0.0, 0.05, 0.12, 0.2):
        x = np.array([[d, 0.003]])
        centre = np.array([table.origin_x, table.origin_y]) + (np.floor((x[0] - [table.origin_x, table.origin_y])
                                                                         / 0.01) + 0.5) * 0.01
        assert table.lookup(x)[0] == pytest.approx(-0.5 * centre @ centre / var, rel=1e-5, abs=1e-6)
    assert table.lookup(np.array([[0.5, 0.0], [50.0, 0.0]])).tolist() == [cfg.floor, cfg.floor]


@pytest.mark.parametrize("spacing", [0.3, 0.02])
def test_range_cut_corridor_is_flagged_scan_to_scan_and_to_submap(spacing):
    """Issue 15's case: a 60 m corridor seen to 5 m, true dx 0.30 m, prior 0.25 m, default settings. The range cut
    and the grid ripple make the surface peaky along the track although no geometry constrains it: the old matcher
    returned dx ~0 with sigma_x of millimetres and nothing flagged. Along-track must be degenerate (inflated),
    across-track and heading must stay constrained."""
    rng = np.random.default_rng(15)
    world = corridor_scene(length=60.0, width=4.0, spacing=spacing)
    truth = np.array([0.30, 0.0, 0.0])
    prior = np.array([0.25, 0.0, 0.0])
    matcher = CorrelativeScanMatcher()
    scan = laser_observe(world, truth, rng, SIGMA, max_range=5.0)
    ref = laser_observe(world, np.zeros(3), rng, SIGMA, max_range=5.0)
    from frontends.submap import Submap

    sub = Submap(np.array([-0.6, 0.0, 0.0]))
    for x in (-0.6, -0.3, 0.0):
        sub.insert(laser_observe(world, np.array([x, 0.0, 0.0]), rng, SIGMA, max_range=5.0), np.array([x, 0.0, 0.0]))
    results = [matcher.match(scan, LookupTable.from_scan(ref), prior),
               matcher.match(scan, sub.table, se2.between(sub.anchor_pose, prior))]
    truths = [truth, se2.between(sub.anchor_pose, truth)]
    for r, t in zip(results, truths):
        assert r.degenerate[0] and not r.degenerate[1] and not r.degenerate[2], r.degenerate
        assert math.sqrt(r.covariance_table[0, 0]) > 1.0
        assert math.sqrt(r.covariance_table[1, 1]) < 0.05 and abs(r.pose[1] - t[1]) < 0.05
        assert abs(r.pose[2] - t[2]) < math.radians(1.0)
