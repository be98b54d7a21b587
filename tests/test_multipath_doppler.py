"""Doppler ego-velocity fit and the between-translation (velocity) factor."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgslam import se2
from fgslam.backend import Backend, EdgeKind
from fgslam.errors import ConfigError, InputError
from fgslam.factors_doppler import translation_error_and_jacobians, velocity_translation_factor
from fgslam.types import Rail
from frontends.doppler import DopplerConfig, DopplerStatus, estimate_ego_velocity, estimate_scans


def _scan(rng, v_sensor, n=40, outliers=0.3, sigma=0.1, fov=np.radians(60)):
    a = rng.uniform(-fov, fov, n)
    d = -(v_sensor[0] * np.cos(a) + v_sensor[1] * np.sin(a)) + rng.normal(0, sigma, n)
    bad = rng.random(n) < outliers
    d[bad] += rng.choice([-1, 1], bad.sum()) * rng.uniform(1.0, 8.0, bad.sum())  # moving objects, ghosts
    return a, d, bad


def test_fit_recovers_velocity_and_rejects_outliers():
    rng = np.random.default_rng(1)
    v = np.array([0.3, -1.2])
    a, d, bad = _scan(rng, v)
    ev = estimate_ego_velocity(a, d)
    assert ev.ok
    err = ev.sensor_velocity_xy - v
    assert err @ np.linalg.solve(ev.covariance_xy, err) < 13.8  # chi2(2) 99.9 %
    assert np.linalg.norm(err) < 0.1
    assert not np.any(ev.inliers & bad)  # every outlier is off by >= 1 m/s = 10 sigma
    assert ev.inliers[~bad].mean() > 0.9


def test_covariance_is_calibrated():
    """Mean NEES over many random scans is close to 2 (two degrees of freedom)."""
    rng = np.random.default_rng(7)
    nees = []
    for _ in range(300):
        v = rng.uniform(-2, 2, 2)
        a, d, _ = _scan(rng, v, n=int(rng.integers(10, 60)), outliers=0.2)
        ev = estimate_ego_velocity(a, d, rng=rng)
        if ev.ok:
            e = ev.sensor_velocity_xy - v
            nees.append(e @ np.linalg.solve(ev.covariance_xy, e))
    assert len(nees) > 280
    # the MAD floor makes it slightly conservative, never over-confident
    assert 1.4 < np.mean(nees) < 2.6, np.mean(nees)


def test_mount_rotation_to_robot_frame():
    rng = np.random.default_rng(2)
    v_robot = np.array([1.5, 0.0])  # along the rail; the radar looks to the left (mount yaw 90 deg)
    mount = np.array([0.0, 0.0, np.pi / 2])
    v_sensor = se2.rotation(-mount[2]) @ v_robot
    a, d, _ = _scan(rng, v_sensor, outliers=0.0)
    ev = estimate_ego_velocity(a, d, mount_xyt=mount)
    assert np.allclose(ev.velocity_xy, v_robot, atol=0.08)
    # the along-track velocity is the sensor's v_y, seen through sin(a): well determined
    assert np.sqrt(ev.covariance_xy[0, 0]) < 0.1


def test_lever_arm_with_yaw_rate():
    rng = np.random.default_rng(3)
    mount = np.array([0.5, 0.0, 0.0])
    v_robot, w = np.array([1.0, 0.0]), 0.4
    v_sensor = v_robot + w * np.array([-mount[1], mount[0]])
    a, d, _ = _scan(rng, v_sensor, outliers=0.0, sigma=0.02)
    ev = estimate_ego_velocity(a, d, mount_xyt=mount, yaw_rate=w)
    assert np.allclose(ev.velocity_xy, v_robot, atol=0.03)


def test_too_few_and_nan_and_degenerate():
    rng = np.random.default_rng(4)
    a, d, _ = _scan(rng, [1.0, 0.0], n=4, outliers=0.0)
    assert estimate_ego_velocity(a, d).status is DopplerStatus.TOO_FEW_DETECTIONS
    a, d, _ = _scan(rng, [1.0, 0.0], n=30, outliers=0.0)
    d_nan = d.copy()
    d_nan[:27] = np.nan
    ev = estimate_ego_velocity(a, d_nan)
    assert ev.status is DopplerStatus.TOO_FEW_DETECTIONS and not ev.inliers.any()
    assert np.all(np.isnan(ev.velocity_xy))
    d_nan[:] = np.nan
    assert estimate_ego_velocity(a, d_nan).status is DopplerStatus.TOO_FEW_DETECTIONS
    narrow = np.full(20, 0.2) + rng.normal(0, 1e-3, 20)  # all detections in one direction
    ev = estimate_ego_velocity(narrow, -np.cos(narrow))
    assert ev.status is DopplerStatus.DEGENERATE
    with pytest.raises(InputError):
        estimate_ego_velocity(a, d[:-1])
    with pytest.raises(ConfigError):
        DopplerConfig(min_inliers=2)


def test_estimate_scans_groups_by_scan():
    rng = np.random.default_rng(5)
    vs = {0: np.array([1.0, 0.2]), 3: np.array([-0.5, 0.7])}
    rows = [(_scan(rng, v, n=25), k) for k, v in vs.items()]
    scan = np.concatenate([np.full(25, k) for _, k in rows])
    a = np.concatenate([r[0][0] for r in rows])
    d = np.concatenate([r[0][1] for r in rows])
    perm = rng.permutation(scan.size)  # order of rows must not matter
    inl, fits, _ = estimate_scans(scan[perm], a[perm], d[perm])
    assert set(fits) == {0, 3}
    for k, v in vs.items():
        assert np.linalg.norm(fits[k].sensor_velocity_xy - v) < 0.15
    assert inl.shape == (50,) and inl.mean() > 0.5


def _table(rng, n_scans, sigma, n=20, outliers=0.2):
    vs = rng.uniform(-1.5, 1.5, (n_scans, 2))
    rows = [_scan(rng, v, n=n, outliers=outliers, sigma=sigma) for v in vs]
    scan = np.repeat(np.arange(n_scans), n)
    return vs, scan, np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows])


def test_noise_level_pooled_from_the_log():
    """The configured 0.1 m/s is only the start: a 0.03 m/s sensor is measured as such and its fits are
    calibrated (a fixed 0.1 m/s would give a mean NEES near 2·0.03²/0.1² = 0.18)."""
    rng = np.random.default_rng(21)
    vs, scan, a, d = _table(rng, 150, sigma=0.03)
    _, fits, sigma = estimate_scans(scan, a, d)
    assert abs(sigma - 0.03) < 0.004, sigma
    nees = [(f.sensor_velocity_xy - vs[k]) @ np.linalg.solve(f.covariance_xy, f.sensor_velocity_xy - vs[k])
            for k, f in fits.items() if f.ok]
    assert len(nees) > 140 and 1.4 < np.mean(nees) < 2.8, np.mean(nees)
    _, _, fixed = estimate_scans(scan, a, d, DopplerConfig(estimate_noise=False))
    assert fixed == 0.1


def test_use_mask_keeps_biased_rows_out_of_the_fit_but_flags_them():
    """Ghost-like rows whose Doppler is off by 1.5 sigma pass the gate and bias the fit; ``use`` keeps them out,
    and every row still gets an inlier flag against its scan's fit."""
    rng = np.random.default_rng(22)
    n_scans, n_good, n_bad, sig = 120, 20, 12, 0.05
    v = np.array([0.0, 0.5])
    a = rng.uniform(-1.0, 1.0, (n_scans, n_good + n_bad))
    d = -(v[0] * np.cos(a) + v[1] * np.sin(a)) + rng.normal(0, sig, a.shape)
    d[:, n_good:] += 1.5 * sig * np.sign(np.sin(a[:, n_good:]))  # biased towards a higher speed
    bad = np.zeros(a.shape, dtype=bool)
    bad[:, n_good:] = True
    scan = np.repeat(np.arange(n_scans), n_good + n_bad)
    cfg = DopplerConfig(estimate_noise=False, doppler_sigma=sig)
    _, all_fits, _ = estimate_scans(scan, a.ravel(), d.ravel(), cfg)
    inl, fits, _ = estimate_scans(scan, a.ravel(), d.ravel(), cfg, use=~bad.ravel())
    err_all = np.array([f.sensor_velocity_xy[1] - v[1] for f in all_fits.values()])
    err = np.array([f.sensor_velocity_xy[1] - v[1] for f in fits.values()])
    se = err.std() / np.sqrt(n_scans)
    assert err_all.mean() < -5 * se  # v_r = -v_y sin a: the biased rows pull the fitted v_y down
    assert abs(err.mean()) < 3 * se
    assert inl[~bad.ravel()].mean() > 0.95  # excluded rows are still tested: the consistent ones pass
    with pytest.raises(InputError):
        estimate_scans(scan, a.ravel(), d.ravel(), use=np.ones(3, dtype=bool))


# ---------------------------------------------------------------- factor
def _numerical_jacobians(pi, pj, m, eps=1e-6):
    ji = np.zeros((2, 3))
    jj = np.zeros((2, 3))
    for k in range(3):
        xi = np.zeros(3)
        xi[k] = eps
        rp, _, _ = translation_error_and_jacobians(se2.compose(pi, se2.exp(xi)), pj, m)
        rm, _, _ = translation_error_and_jacobians(se2.compose(pi, se2.exp(-xi)), pj, m)
        ji[:, k] = (rp - rm) / (2 * eps)
        rp, _, _ = translation_error_and_jacobians(pi, se2.compose(pj, se2.exp(xi)), m)
        rm, _, _ = translation_error_and_jacobians(pi, se2.compose(pj, se2.exp(-xi)), m)
        jj[:, k] = (rp - rm) / (2 * eps)
    return ji, jj


pose_st = st.tuples(
    st.floats(-20, 20), st.floats(-20, 20), st.floats(-np.pi, np.pi)
).map(lambda t: np.array(t))


@settings(max_examples=60, deadline=None)
@given(pi=pose_st, pj=pose_st, m=st.tuples(st.floats(-3, 3), st.floats(-3, 3)))
def test_factor_jacobians_match_numerical(pi, pj, m):
    r, ji, jj = translation_error_and_jacobians(pi, pj, np.array(m))
    assert np.allclose(r, se2.between(pi, pj)[:2] - np.array(m), atol=1e-9)
    ni, nj = _numerical_jacobians(pi, pj, np.array(m))
    assert np.allclose(ji, ni, atol=1e-5)
    assert np.allclose(jj, nj, atol=1e-5)


def test_gtsam_factor_error_and_linearisation():
    pi, pj = np.array([1.0, -2.0, 0.7]), np.array([2.5, -1.0, 1.1])
    m = np.array([1.0, -0.5])
    cov = np.array([[0.04, 0.01], [0.01, 0.09]])
    f = velocity_translation_factor(1, 2, m, cov)
    vals = gtsam.Values()
    vals.insert(1, gtsam.Pose2(*pi))
    vals.insert(2, gtsam.Pose2(*pj))
    r, ji, jj = translation_error_and_jacobians(pi, pj, m)
    assert np.isclose(f.error(vals), 0.5 * r @ np.linalg.solve(cov, r))
    lin = f.linearize(vals)
    A, b = lin.jacobian()
    L = np.linalg.cholesky(np.linalg.inv(cov)).T  # whitening: any W with WᵀW = Σ⁻¹
    assert np.allclose(A.T @ A, np.hstack([ji, jj]).T @ np.linalg.inv(cov) @ np.hstack([ji, jj]), atol=1e-9)
    assert np.allclose(np.linalg.norm(b), np.linalg.norm(L @ r), atol=1e-9)


def test_backend_velocity_factor_fixes_along_track_drift():
    """Rail prior + Doppler velocities alone recover an along-track trajectory (no scan matching)."""
    rng = np.random.default_rng(11)
    n, dt, v = 30, 0.1, 1.2
    gt = np.stack([np.arange(n) * v * dt, np.zeros(n), np.zeros(n)], axis=1)
    be = Backend()
    rail = Rail(np.zeros(2), 0.0, 0.02, 0.006)
    sig = 0.05
    for k in range(n):
        be.add_pose(k, gt[k] + np.array([rng.normal(0, 0.3), 0.0, 0.0]))
        be.add_rail_prior(k, rail)
    be.add_prior(0, gt[0], np.diag([1e-6, 1e-6, 1e-6]))
    for k in range(n - 1):
        vm = np.array([v, 0.0]) + rng.normal(0, sig, 2)
        be.add_velocity(k, k + 1, vm, np.eye(2) * sig**2, dt)
    est = be.estimate()
    # the along-track error is a random walk of n steps of sigma*dt
    assert abs(est[-1, 0] - gt[-1, 0]) < 4 * sig * dt * np.sqrt(n)
    assert sum(e.kind is EdgeKind.VELOCITY for e in be.edges) == n - 1
    with pytest.raises(InputError):
        be.add_velocity(0, 1, [np.nan, 0.0], np.eye(2), dt)
    with pytest.raises(InputError):
        be.add_velocity(0, 1, [1.0, 0.0], np.eye(2), 0.0)
