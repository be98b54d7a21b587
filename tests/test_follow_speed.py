"""The follower filter's compiled vote counter (frontends/follow.py) against the numpy code it replaced: the same
flags, bit for bit, on moving robots with static and following returns, singular covariances and empty scans."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from fgslam import se2
from frontends.follow import FollowerConfig, FollowerFilter, follow_votes
from frontends.sensor import RadarSensorModel


# ---- the former numpy implementation (reference) ---------------------------------------------------------------
def _mahalanobis2(d, c):
    a, b, dd = c[..., 0, 0], c[..., 0, 1], c[..., 1, 1]
    det = a * dd - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (dd * d[..., 0] ** 2 - 2 * b * d[..., 0] * d[..., 1] + a * d[..., 1] ** 2) / det
    return np.where(det > 0, q, np.inf)


def _votes_ref(points_xy, cov_xy, old_points_xy, old_cov_xy, rel_xyt, gate_sigmas, in_view=None):
    n = len(points_xy)
    if n == 0 or len(old_points_xy) == 0:
        return np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
    R = se2.rotation(float(rel_xyt[2]))
    world = points_xy @ R.T + rel_xyt[:2]
    cov_w = R @ cov_xy @ R.T
    g2 = gate_sigmas**2
    informative = _mahalanobis2(world - points_xy, cov_xy + cov_w) >= 4.0 * g2
    if in_view is not None:
        informative &= np.asarray(in_view(world), dtype=bool)
    same = _mahalanobis2(points_xy[:, None, :] - old_points_xy[None, :, :], cov_xy[:, None] + old_cov_xy[None, :])
    stat = _mahalanobis2(world[:, None, :] - old_points_xy[None, :, :], cov_w[:, None] + old_cov_xy[None, :])
    follow = informative & (same.min(axis=1) < g2)
    static = informative & (stat.min(axis=1) < g2)
    return informative, follow, static


def _mask_ref(past, cfg, pts, cov, pose, in_view):
    out = np.zeros(len(pts), dtype=bool)
    usable = [p for p in past if np.hypot(*(pose[:2] - p[2][:2])) >= cfg.min_shift_m]
    if usable and len(pts):
        pick = np.unique(np.linspace(0, len(usable) - 1, min(cfg.max_lags, len(usable))).round().astype(int))
        n_follow = np.zeros(len(pts), dtype=int)
        n_static = np.zeros(len(pts), dtype=int)
        for i in pick:
            old_pts, old_cov, old_pose = usable[i]
            _, f, s = _votes_ref(pts, cov, old_pts, old_cov, se2.between(old_pose, pose), cfg.gate_sigmas, in_view)
            n_follow += f
            n_static += s
        out = (n_follow >= cfg.min_votes) & (n_follow > n_static)
    past.append((pts, cov, pose))
    return out


# ---- scenes ---------------------------------------------------------------------------------------------------
def _scan(rng, sensor, pose, static_w, follow_r):
    """Robot-frame detections of the static world points in view, the following points, and clutter."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = static_w - pose[:2]
    local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    keep = sensor.in_view(np.hypot(*local.T), np.arctan2(local[:, 1], local[:, 0])) & (rng.random(len(local)) < 0.7)
    clutter = rng.uniform([0, -10], [40, 10], (rng.integers(0, 4), 2))
    pts = np.vstack([local[keep], follow_r, clutter])
    r, a = np.hypot(*pts.T), np.arctan2(pts[:, 1], pts[:, 0])
    cov = sensor.point_covariances(r, a)
    pts = pts + rng.normal(0, 0.05, pts.shape)
    return pts, cov


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mask_matches_numpy_code(seed):
    rng = np.random.default_rng(seed)
    sensor = RadarSensorModel()
    in_view = lambda p: sensor.in_view(np.hypot(p[:, 0], p[:, 1]), np.arctan2(p[:, 1], p[:, 0]))  # noqa: E731
    cfg = FollowerConfig(history=20)
    filt = FollowerFilter(cfg, in_view=in_view)
    past: deque = deque(maxlen=cfg.history)
    static_w = np.column_stack([rng.uniform(-5, 80, 120), rng.choice([-3.0, 3.0], 120) + rng.normal(0, 0.2, 120)])
    follow_r = np.array([[6.0, 0.0], [12.0, 2.9]])
    pose = np.zeros(3)
    flagged = 0
    for k in range(150):
        step = 0.0 if 40 <= k < 50 else rng.uniform(0.02, 0.12)  # a stop: no usable lag
        pose = se2.compose(pose, np.array([step, rng.normal(0, 0.005), rng.normal(0, 0.003)]))
        pts, cov = _scan(rng, sensor, pose, static_w, follow_r)
        if k % 37 == 5:
            pts, cov = pts[:0], cov[:0]  # an empty scan
        if k % 29 == 3 and len(cov):
            cov = cov.copy()
            cov[0] = 0.0  # a singular covariance (inf distance)
        got = filt.mask(pts, cov, pose)
        want = _mask_ref(past, cfg, pts, cov, pose, in_view)
        np.testing.assert_array_equal(got, want)
        flagged += int(want.sum())
    assert flagged > 0  # the scene exercises the follow votes


def test_one_lag_votes_match_numpy_code():
    rng = np.random.default_rng(7)
    for trial in range(200):
        n, m = rng.integers(0, 12), rng.integers(0, 12)
        pts = rng.normal(0, 3, (n, 2))
        old = np.vstack([pts[: min(n, m)] + rng.normal(0, 0.05, (min(n, m), 2)), rng.normal(0, 3, (m - min(n, m), 2))])
        a = rng.uniform(0.001, 0.1, (n + m, 2))
        rho = rng.uniform(-0.9, 0.9, n + m)
        cov = np.empty((n + m, 2, 2))
        cov[:, 0, 0], cov[:, 1, 1] = a[:, 0], a[:, 1]
        cov[:, 0, 1] = cov[:, 1, 0] = rho * np.sqrt(a[:, 0] * a[:, 1])
        if trial % 10 == 0 and n:
            cov[0] = 0.0
        rel = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2)])
        view = (lambda p: p[:, 0] > -1.0) if trial % 2 else None
        got = follow_votes(pts, cov[:n], old, cov[n:], rel, 2.5, view)
        want = _votes_ref(pts, cov[:n], old, cov[n:], rel, 2.5, view)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("mount", [(0.0, 0.0, 0.0), (0.4, -0.2, 0.3)])
def test_field_of_view_in_the_kernel_matches_the_callable(mount):
    """RobotFieldOfView (tested inside the compiled kernel, only where a lag is informative) against the numpy mask
    of the sensor's in_view it replaces: the same mask on random points, the same flags on a moving robot."""
    from frontends.follow import RobotFieldOfView

    rng = np.random.default_rng(11)
    sensor = RadarSensorModel()
    view = RobotFieldOfView.of(sensor, mount)
    m = np.asarray(mount)

    def callable_view(p):
        d = p - m[:2]
        c, s = np.cos(m[2]), np.sin(m[2])
        x, y = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        return sensor.in_view(np.hypot(x, y), np.arctan2(y, x))

    pts = rng.uniform(-80, 80, (200_000, 2))
    np.testing.assert_array_equal(view(pts), callable_view(pts))
    cfg = FollowerConfig(history=20)
    a, b = FollowerFilter(cfg, in_view=view), FollowerFilter(cfg, in_view=callable_view)
    static_w = np.column_stack([rng.uniform(-5, 80, 120), rng.choice([-3.0, 3.0], 120) + rng.normal(0, 0.2, 120)])
    follow_r = np.array([[6.0, 0.0], [12.0, 2.9]])
    pose, flagged = np.zeros(3), 0
    for k in range(120):
        pose = se2.compose(pose, np.array([rng.uniform(0.02, 0.12), rng.normal(0, 0.005), rng.normal(0, 0.003)]))
        pts, cov = _scan(rng, sensor, pose, static_w, follow_r)
        got, want = a.mask(pts, cov, pose), b.mask(pts, cov, pose)
        np.testing.assert_array_equal(got, want)
        flagged += int(want.sum())
    assert flagged > 0


def test_field_of_view_of_a_side_looking_radar():
    """The tunnel's mount (yaw pi/2): the same mask as the numpy code on random points."""
    from frontends.follow import RobotFieldOfView

    sensor = RadarSensorModel()
    m = np.array([0.1, 0.2, np.pi / 2])
    pts = np.random.default_rng(12).uniform(-80, 80, (200_000, 2))
    d = pts - m[:2]
    c, s = np.cos(m[2]), np.sin(m[2])
    x, y = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    want = sensor.in_view(np.hypot(x, y), np.arctan2(y, x))
    assert 0 < want.sum() < len(want)
    np.testing.assert_array_equal(RobotFieldOfView.of(sensor, m)(pts), want)


def test_field_of_view_needs_a_band_table():
    from frontends.follow import RobotFieldOfView

    odd = RadarSensorModel(range_limits_deg=((60.0, 20.0), (45.0, 70.0)))  # uppers not increasing
    assert RobotFieldOfView.of(odd, (0.0, 0.0, 0.0)) is None
