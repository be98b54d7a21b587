"""Lateration front-end (seed paper 002, eqs. 2-4 and 6): least-squares position, ghost rejection, error model."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgslam.io.hallwaylog import HallwayScene, ScannerMeta
from frontends.scanners.cycles import cycle_table
from frontends.scanners.lateration import (
    gauss_newton_positions,
    intersect_two_circles,
    lateration_points,
    linearised_lateration,
    position_sigma,
)
from frontends.scanners.radar import FmcwRadarModel
from frontends.sim.hallway import HallwaySimConfig, simulate_scene_log

coord = st.floats(-5, 5, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(coord, coord), min_size=3, max_size=6), st.tuples(coord, coord))
def test_linearised_least_squares_is_exact_for_exact_ranges(sensors, target):
    s = np.asarray(sensors)[None]
    t = np.asarray(target)
    # skip degenerate (collinear or coincident) sensor sets: eq. 3 has no unique solution there
    d = s[0, :-1] - s[0, -1]
    if np.linalg.matrix_rank(d, tol=0.2) < 2 or np.linalg.cond(d.T @ d) > 1e4:
        return
    r = np.hypot(*(s[0] - t).T)[None]
    p = linearised_lateration(s, r)
    assert np.allclose(p[0], t, atol=1e-6 * max(1.0, np.abs(t).max()))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_linearised_least_squares_regression_with_noise_beats_two_circles(seed):
    """12 ranges with 2 cm noise: the least-squares position is more accurate than the two-circle intersection of
    the same ranges from the best-conditioned pair (sensors 90 degrees apart; measured RMSE 0.014 vs 0.029 m on
    seeds 0-2, an adjacent pair gives 0.05 m)."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    s = np.column_stack([3 * np.cos(ang), 3 * np.sin(ang)])[None].repeat(500, axis=0)
    t = np.array([0.5, -0.3])
    r = np.hypot(*(s - t).transpose(2, 0, 1)) + rng.normal(scale=0.02, size=(500, 12))
    p = linearised_lateration(s, r)
    rmse = np.sqrt(np.mean(np.sum((p - t) ** 2, axis=1)))
    i, j = 0, 3
    mid = 0.5 * (s[:, i] + s[:, j])
    p2, ok = intersect_two_circles(s[:, i], r[:, i], s[:, j], r[:, j], np.arctan2(t[1] - mid[:, 1], t[0] - mid[:, 0]))
    assert ok.all()
    rmse_two = np.sqrt(np.mean(np.sum((p2 - t) ** 2, axis=1)))
    assert rmse < 0.7 * rmse_two


def test_two_circle_intersection_picks_the_facing_side():
    s1, s2 = np.array([[0.0, 0.4]]), np.array([[0.0, -0.4]])
    t = np.array([3.0, 0.7])
    r1, r2 = np.hypot(*(s1 - t).T), np.hypot(*(s2 - t).T)
    p, ok = intersect_two_circles(s1, r1, s2, r2, np.array([0.0]))
    assert ok[0] and np.allclose(p[0], t)
    p, ok = intersect_two_circles(s1, r1, s2, r2, np.array([np.pi]))
    assert ok[0] and np.allclose(p[0], [-3.0, 0.7])
    _, ok = intersect_two_circles(s1, np.array([1.0]), s2, np.array([2.0]), np.array([0.0]))
    assert not ok[0]  # |r1 - r2| > baseline: the circles do not meet


def test_eq6_sigma_grows_as_alpha_shrinks_and_matches_monte_carlo_order():
    s1, s2 = np.array([[0.0, 0.4]]), np.array([[0.0, -0.4]])
    near, far = np.array([[1.5, 0.0]]), np.array([[6.0, 0.0]])
    sn, an = position_sigma(near, s1, s2, np.array([0.02]))
    sf, af = position_sigma(far, s1, s2, np.array([0.02]))
    assert af[0] < an[0] and sf[0] > sn[0]
    assert af[0] == pytest.approx(2 * np.arctan(0.4 / 6.0))
    rng = np.random.default_rng(1)
    n = 20000
    r1 = np.hypot(*(s1 - far).T) + rng.normal(scale=0.02, size=n)
    r2 = np.hypot(*(s2 - far).T) + rng.normal(scale=0.02, size=n)
    p, ok = intersect_two_circles(np.repeat(s1, n, 0), r1, np.repeat(s2, n, 0), r2, np.zeros(n))
    spread = np.sqrt(np.linalg.eigvalsh(np.cov((p[ok] - far).T)).max())
    # eq. 6 is the order of the long axis of the ambiguity rhomb (exact first order: sqrt(2)/(2 sin(a/2)) sigma)
    assert 0.5 * sf[0] < spread < 2.0 * sf[0]


def test_gauss_newton_refines_a_perturbed_start():
    rng = np.random.default_rng(2)
    s = rng.uniform(-1, 1, size=(50, 8, 2))
    t = rng.uniform(2, 4, size=(50, 2))
    r = np.hypot(*(s - t[:, None]).transpose(2, 0, 1))
    x = gauss_newton_positions(t + 0.2, s, r, np.ones(r.shape), iterations=6)
    assert np.allclose(x, t, atol=1e-6)


@pytest.fixture(scope="module")
def two_reflector_log():
    """Two corner reflectors (no walls), a 2 m bar so that wrong pairings (ghosts) are geometrically possible."""
    tg = np.array([[2.5, 0.3, 0.0], [3.6, -0.3, 0.0]])
    scene = HallwayScene("two_reflectors", np.zeros((0, 4)), (), (), tg, ("ref_a", "ref_b"), np.array([5.0, 5.0]),
                         ("swerling0", "swerling0"), {})
    cfg = HallwaySimConfig(scene="office", seed=3, scanner=ScannerMeta(scans_per_pose=2, lateration_baseline=2.0))
    return simulate_scene_log(scene, np.zeros((1, 3)), cfg), tg


def test_error_grid_association_rejects_ghosts_and_keeps_real_targets(two_reflector_log):
    log, tg = two_reflector_log
    lp = lateration_points(cycle_table(log, 0), FmcwRadarModel.from_mapping(log.sensor))
    ghost = log.labels[lp.rows[:, 0]] != log.labels[lp.rows[:, 1]]
    d = np.min(np.hypot(*(lp.points_xy[:, None, :] - tg[None, :, :2]).transpose(2, 0, 1)), axis=1)
    assert ghost.sum() >= 10  # the scene does produce ghost candidates ...
    assert np.all(d[ghost] > 0.5)  # ... away from both reflectors
    assert not np.any(lp.accepted & ghost)  # E(x, y) rejects every one of them
    real = ~ghost & lp.accepted
    assert real.sum() >= 0.4 * (~ghost).sum()
    assert d[real].max() < 0.15


def test_error_grid_minimum_is_at_the_real_target(two_reflector_log):
    from frontends.scanners.lateration import error_grid

    log, tg = two_reflector_log
    table = cycle_table(log, 0)
    model = FmcwRadarModel.from_mapping(log.sensor)
    # the cycle where the bar faces reflector a
    step = int(round(np.arctan2(tg[0, 1], tg[0, 0]) / log.scanner.step_angle)) % log.scanner.steps_per_rev
    xs, ys = np.meshgrid(np.arange(1.5, 4.5, 0.02), np.arange(-1.0, 1.2, 0.02))
    grid = np.stack([xs, ys], axis=-1)
    e = error_grid(grid, step, table, model)
    near_a = np.hypot(xs - tg[0, 0], ys - tg[0, 1]) < 0.1
    assert e[near_a].min() < 0.05
    best = grid.reshape(-1, 2)[np.argmin(e)]
    assert np.hypot(*(best - tg[0, :2])) < 0.1 or np.hypot(*(best - tg[1, :2])) < 0.1
