"""The compiled Doppler fit (frontends/_doppler_kernels.py) against the numpy fit it replaced (kept here as the
reference, unchanged): same random pairs, so the same status and inliers and the velocity, covariance and scale to a
few units in the last place (the kernel's 2x2 solves are closed-form where numpy ran LAPACK's pinv/inv/eigvalsh)."""

from __future__ import annotations

import numpy as np
import pytest

from frontends.doppler import DopplerConfig, DopplerStatus, _radial_spread, estimate_ego_velocity
from frontends.sensor import RadarSensorModel


# ---------------------------------------------------------------------- the numpy reference (the former fit;
# its spread model is the module's own _radial_spread, still used by estimate_scans)
def _solve_weighted(A, b, w):
    AtW = A.T * w
    cov = np.linalg.pinv(AtW @ A)
    return cov @ (AtW @ b), cov


def _unbiased_solve(az, b, spread, azimuth_sigma, fallback, fallback_cov):
    rho = np.exp(-0.5 * azimuth_sigma**2)
    c2, s2 = np.cos(2 * az) / rho**4, np.sin(2 * az) / rho**4
    n = 0.5 * np.array([[np.sum(1 + c2), np.sum(s2)], [np.sum(s2), np.sum(1 - c2)]])
    if np.linalg.eigvalsh(n)[0] <= 1e-6 * np.trace(n):
        return fallback, fallback_cov
    A = -np.stack([np.cos(az), np.sin(az)], axis=1) / rho[:, None]
    n_inv = np.linalg.inv(n)
    meat = (A.T * spread**2) @ A
    return n_inv @ (A.T @ b), n_inv @ meat @ n_inv


def _reference(a, d, cfg, mount, sig, yaw_rate, rng):
    """The numpy ``estimate_ego_velocity`` before the kernel: (status, v_robot, cov_robot, v_sensor, inliers, σ)."""
    n = a.size
    sig_a = np.broadcast_to(np.asarray(sig, dtype=float), a.shape)
    idx = np.flatnonzero(np.isfinite(a) & np.isfinite(d) & np.isfinite(sig_a))
    fail = lambda st: (st, None, None, None, np.zeros(n, dtype=bool), np.nan)  # noqa: E731
    if idx.size < cfg.min_inliers:
        return fail(DopplerStatus.TOO_FEW_DETECTIONS)
    au, du, sau = a[idx], d[idx], sig_a[idx]
    A = -np.stack([np.cos(au), np.sin(au)], axis=1)
    m, k = idx.size, cfg.ransac_iterations
    i1 = rng.integers(0, m, size=k)
    i2 = (i1 + rng.integers(1, m, size=k)) % m
    a11, a12, a21, a22 = A[i1, 0], A[i1, 1], A[i2, 0], A[i2, 1]
    det = a11 * a22 - a12 * a21
    good = np.abs(det) > 1e-3
    if not np.any(good):
        return fail(DopplerStatus.DEGENERATE)
    det = np.where(good, det, 1.0)
    vx = (du[i1] * a22 - a12 * du[i2]) / det
    vy = (a11 * du[i2] - du[i1] * a21) / det
    hyp = np.stack([vx, vy], axis=1)[good]

    def spread(v):
        return _radial_spread(v[..., 0:1], v[..., 1:2], au, sau, cfg.doppler_sigma)[1]

    inl = np.abs(hyp @ A.T - du) < cfg.inlier_sigmas * spread(hyp)
    best = int(np.argmax(inl.sum(axis=1)))
    mask, v = inl[best], hyp[best]
    for _ in range(3):
        if mask.sum() < 2:
            break
        v, cov = _solve_weighted(A[mask], du[mask], 1.0 / spread(v[None])[0][mask] ** 2)
        new = np.abs(A @ v - du) < cfg.inlier_sigmas * spread(v[None])[0]
        if np.array_equal(new, mask):
            break
        mask = new
    n_in = int(mask.sum())
    if n_in < cfg.min_inliers or n_in < cfg.min_inlier_ratio * m:
        return fail(DopplerStatus.NO_CONSENSUS)
    az_in = au[mask]
    if np.degrees(az_in.max() - az_in.min()) < cfg.min_azimuth_spread_deg:
        return fail(DopplerStatus.DEGENERATE)
    s = spread(v[None])[0][mask]
    v, cov_unit = _solve_weighted(A[mask], du[mask], 1.0 / s**2)
    if cfg.unbiased_fit:
        v, cov_unit = _unbiased_solve(au[mask], du[mask], s, sau[mask], v, cov_unit)
    r = (A[mask] @ v - du[mask]) / s
    scale = max(1.0, 1.4826 * float(np.median(np.abs(r - np.median(r)))) * np.sqrt(n_in / max(n_in - 2, 1)))
    cov_s = cov_unit * scale**2
    if float(np.hypot(*v)) > cfg.max_speed:
        return fail(DopplerStatus.TOO_FAST)
    mount = np.zeros(3) if mount is None else np.asarray(mount, dtype=float)
    c, sn = np.cos(mount[2]), np.sin(mount[2])
    R = np.array([[c, -sn], [sn, c]])
    v_robot = R @ v - float(yaw_rate) * np.array([-mount[1], mount[0]])
    cov_robot = R @ cov_s @ R.T
    inliers = np.zeros(n, dtype=bool)
    inliers[idx[mask]] = True
    return (DopplerStatus.OK, v_robot, 0.5 * (cov_robot + cov_robot.T), v, inliers,
            float(scale * cfg.doppler_sigma))


# ---------------------------------------------------------------------- scenes
def _scene(seed, n=30, speed=1.5, outliers=0.3, lo=-60.0, hi=60.0):
    """A side-looking radar's scan: static detections at random azimuths, a share of movers/ghosts, ARS408 azimuth
    noise (as the simulator's sensor model)."""
    rng = np.random.default_rng(seed)
    sens = RadarSensorModel()
    a = np.radians(rng.uniform(lo, hi, n))
    v = np.array([rng.normal(0, 0.1), speed])
    d = -(v[0] * np.cos(a) + v[1] * np.sin(a)) + rng.normal(0, 0.1, n)
    bad = rng.random(n) < outliers
    d[bad] += rng.uniform(-3, 3, bad.sum())
    am = a + rng.normal(0, 1, n) * sens.azimuth_sigma(a)
    return am, d, sens.azimuth_sigma(am)


def _compare(a, d, cfg, mount=None, sig=0.0, yaw_rate=0.0, seed=3, rtol=1e-12):
    rng_r, rng = np.random.default_rng(seed), np.random.default_rng(seed)
    ref = _reference(np.asarray(a, float), np.asarray(d, float), cfg, mount, sig, yaw_rate, rng_r)
    ev = estimate_ego_velocity(a, d, cfg, mount, sig, yaw_rate, rng=rng)
    assert ev.status is ref[0]
    np.testing.assert_array_equal(ev.inliers, ref[4])
    # the same draws: both streams are at the same state afterwards
    assert rng.integers(0, 2**62) == rng_r.integers(0, 2**62)
    if ref[0] is DopplerStatus.OK:
        np.testing.assert_allclose(ev.sensor_velocity_xy, ref[3], rtol=rtol, atol=rtol * 1e-2)
        np.testing.assert_allclose(ev.velocity_xy, ref[1], rtol=rtol, atol=rtol * 1e-2)
        np.testing.assert_allclose(ev.covariance_xy, ref[2], rtol=1e-9, atol=1e-18)
        assert ev.residual_sigma == pytest.approx(ref[5], rel=1e-9)
        assert np.array_equal(ev.covariance_xy, ev.covariance_xy.T)
    else:
        assert np.all(np.isnan(ev.velocity_xy)) and not ev.inliers.any()
    return ev


@pytest.mark.parametrize("seed", range(40))
@pytest.mark.parametrize("unbiased", [False, True])
def test_kernel_equals_numpy_fit(seed, unbiased):
    a, d, sig = _scene(seed, n=10 + seed, outliers=0.1 + 0.01 * seed)
    cfg = DopplerConfig(doppler_sigma=0.1, unbiased_fit=unbiased)
    _compare(a, d, cfg, np.array([0.3, -0.2, np.pi / 2]), sig, yaw_rate=0.05 * (seed % 5), seed=seed)


def test_kernel_equals_numpy_many_scans_one_stream():
    # one RNG over many scans (as OnlineDoppler): the stream stays in step
    rng_k, rng_r = np.random.default_rng(9), np.random.default_rng(9)
    cfg = DopplerConfig(doppler_sigma=0.08)
    statuses = set()
    for seed in range(150):
        a, d, sig = _scene(1000 + seed, n=5 + seed % 40, outliers=0.6 * (seed % 3) / 2)
        ref = _reference(a, d, cfg, None, sig, 0.0, rng_r)
        ev = estimate_ego_velocity(a, d, cfg, None, sig, rng=rng_k)
        statuses.add(ev.status)
        assert ev.status is ref[0]
        np.testing.assert_array_equal(ev.inliers, ref[4])
        if ev.ok:
            np.testing.assert_allclose(ev.velocity_xy, ref[1], rtol=1e-12, atol=1e-14)
    assert DopplerStatus.OK in statuses and len(statuses) >= 2, statuses


def test_too_few_and_nan_detections():
    a, d, sig = _scene(5, n=12)
    d[::2] = np.nan  # 6 usable
    sig = sig.copy()
    sig[1] = np.inf  # 5 usable
    ev = _compare(a, d, DopplerConfig(min_inliers=5, min_inlier_ratio=0.0, min_azimuth_spread_deg=0.0), sig=sig)
    assert not ev.inliers[::2].any() and not ev.inliers[1]
    a[3] = np.nan  # 4 usable
    ev = _compare(a, d, DopplerConfig(min_inliers=5), sig=sig)
    assert ev.status is DopplerStatus.TOO_FEW_DETECTIONS
    assert _compare(np.zeros(0), np.zeros(0), DopplerConfig()).status is DopplerStatus.TOO_FEW_DETECTIONS


def test_all_equal_azimuths():
    d = np.linspace(-1, 1, 10)
    assert _compare(np.full(10, 0.3), d, DopplerConfig()).status is DopplerStatus.DEGENERATE
    # two distinct azimuths, the spread test off: every hypothesis pairs them or fails; rank-2 refits
    a = np.r_[np.full(6, 0.3), np.full(6, -0.5)]
    d = -(0.2 * np.cos(a) + 1.0 * np.sin(a))
    _compare(a, d, DopplerConfig(min_azimuth_spread_deg=0.0, min_inlier_ratio=0.0))
    # almost equal azimuths (det just above the 1e-3 limit): a fit with condition number ~1e7, where any two
    # solvers differ by ~cond x eps (here 1e-11; the kernel's closed form returns the exact (0, 1))
    a = 0.3 + np.r_[0.0, 0.0011, 0.0022, 0.0, 0.0011, 0.0022]
    ev = _compare(a, -np.sin(a), DopplerConfig(min_azimuth_spread_deg=0.0, min_inlier_ratio=0.0, max_speed=1e9),
                  rtol=1e-8)
    assert ev.ok and np.allclose(ev.sensor_velocity_xy, [0.0, 1.0], atol=1e-9)


def test_zero_spread_and_exact_data():
    # noise-free Doppler, zero azimuth noise: residuals of the true pair are (nearly) zero
    a = np.radians(np.linspace(-50, 50, 25))
    d = -(0.1 * np.cos(a) + 2.0 * np.sin(a))
    ev = _compare(a, d, DopplerConfig(doppler_sigma=1e-9))
    assert ev.ok and np.allclose(ev.sensor_velocity_xy, [0.1, 2.0], atol=1e-9)
    # zero speed: the azimuth term of the spread vanishes
    _compare(a, np.zeros_like(a), DopplerConfig(), sig=np.radians(2.0))


def test_no_consensus_and_too_fast():
    rng = np.random.default_rng(2)
    a = rng.uniform(-1, 1, 30)
    assert _compare(a, rng.uniform(-5, 5, 30), DopplerConfig(doppler_sigma=0.01)).status is DopplerStatus.NO_CONSENSUS
    ev = _compare(a, -(30.0 * np.sin(a)), DopplerConfig(max_speed=20.0))
    assert ev.status is DopplerStatus.TOO_FAST


def test_unbiased_fallback_on_a_narrow_fan():
    # azimuths within 0.01 rad: the corrected normal matrix is not positive definite, the weighted fit is kept
    # (itself ill-conditioned, ~1e4: the two solvers agree to ~1e-12 m/s, not to the last place)
    a = 0.4 + np.linspace(0, 0.01, 12)
    d = -(0.0 * np.cos(a) + 1.0 * np.sin(a))
    ev = _compare(a, d, DopplerConfig(unbiased_fit=True, min_azimuth_spread_deg=0.0, max_speed=1e9), sig=0.02,
                  rtol=1e-9)
    assert ev.status is DopplerStatus.OK


def test_input_errors():
    from fgslam.errors import InputError

    with pytest.raises(InputError, match="azimuth has 3 values but doppler has 2"):
        estimate_ego_velocity(np.zeros(3), np.zeros(2))


# ---------------------------------------------------------------------- the pooled noise level
def _pooled_reference(residual, azimuth_term, dof_factor):
    """The numpy ``pooled_doppler_sigma`` before the kernel (50 bisection steps, np.median each)."""
    r2 = np.asarray(residual, dtype=float) ** 2 * np.asarray(dof_factor, dtype=float)
    g2 = np.asarray(azimuth_term, dtype=float) ** 2
    if r2.size == 0:
        return float("nan")
    lo, hi = -12.0, 4.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if np.median(r2 / (np.exp(2 * mid) + g2)) > 0.4549:
            lo = mid
        else:
            hi = mid
    return float(np.exp(0.5 * (lo + hi)))


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7, 8, 51, 400, 4001])
def test_pooled_sigma_equals_numpy_bit_for_bit(n):
    from frontends.doppler import pooled_doppler_sigma

    rng = np.random.default_rng(n)
    for trial in range(6):
        r = rng.normal(0, 10.0 ** rng.uniform(-3, 0), n)
        g = np.abs(rng.normal(0, 10.0 ** rng.uniform(-4, -1), n)) * (trial % 2)  # zero azimuth term on odd trials
        dof = rng.uniform(1, 3, n)
        if trial == 4:  # ties: repeated residuals, so the middle values are equal
            r = np.repeat(r[: max(n // 4, 1)], 4)[:n]
            r = np.resize(r, n)
        assert pooled_doppler_sigma(r, g, dof) == _pooled_reference(r, g, dof)


def test_pooled_sigma_edge_cases_equal_numpy():
    from frontends.doppler import pooled_doppler_sigma

    r = np.array([0.1, np.nan, 0.2, 0.05])
    cases = [
        (r, np.zeros(4), np.ones(4)),  # a NaN residual: np.median is NaN, never above
        (np.zeros(6), np.zeros(6), np.ones(6)),  # all zero: the bracket's lower end
        (np.full(5, 1e3), np.zeros(5), np.ones(5)),  # beyond the bracket's upper end
        (np.array([0.3, 0.3]), np.array([0.0, 0.01]), 2.0),  # scalar dof broadcasts
    ]
    for args in cases:
        got, want = pooled_doppler_sigma(*args), _pooled_reference(*args)
        assert got == want or (np.isnan(got) and np.isnan(want)), (args, got, want)
    assert np.isnan(pooled_doppler_sigma(np.zeros(0), np.zeros(0), np.zeros(0)))


@pytest.mark.parametrize("seed", range(8))
def test_scan_residuals_equal_numpy_bit_for_bit(seed):
    from frontends.doppler import scan_residuals

    a, d, sig = _scene(200 + seed, n=25)
    use = np.random.default_rng(seed).random(25) > 0.2
    if seed % 2:
        d[3] = np.nan
        sig = sig.copy()
        sig[5] = np.inf
    a_fit = np.where(use, a, np.nan)
    sigma = 0.07
    ev = estimate_ego_velocity(a_fit, d, DopplerConfig(doppler_sigma=sigma), azimuth_sigma=sig,
                               rng=np.random.default_rng(seed))
    assert ev.ok
    inlier, r2, g2 = scan_residuals(a, d, sig, ev, sigma, 3.0)
    # the numpy expressions of OnlineDoppler.fit before the kernel
    v = ev.sensor_velocity_xy
    c, s = np.cos(a), np.sin(a)
    pred = -(v[0] * c + v[1] * s)
    g = (v[0] * s - v[1] * c) * sig
    spread = np.sqrt(sigma**2 + g**2)
    ok = np.isfinite(a) & np.isfinite(d) & np.isfinite(sig)
    want = np.zeros(len(a))
    want[ok] = np.abs(d[ok] - pred[ok]) < 3.0 * spread[ok]
    used = ev.inliers & ok & np.isfinite(a_fit)
    n_in = float(ev.inliers.sum())
    np.testing.assert_array_equal(inlier, want)
    np.testing.assert_array_equal(r2, (d[used] - pred[used]) ** 2 * (n_in / max(n_in - 2, 1)))
    np.testing.assert_array_equal(g2, g[used] ** 2)
    # a scalar azimuth sigma broadcasts
    np.testing.assert_array_equal(scan_residuals(a, d, 0.01, ev, sigma, 3.0)[0],
                                  scan_residuals(a, d, np.full(25, 0.01), ev, sigma, 3.0)[0])


def test_pooled_sigma_equals_numpy_on_many_small_pools():
    # many pools, odd and even sizes, with values placed exactly on the χ² level at a bisection point (where the
    # kernel's no-division shortcut must hand over to the exact division)
    from frontends.doppler import pooled_doppler_sigma

    rng = np.random.default_rng(77)
    for trial in range(300):
        n = int(rng.integers(1, 120))
        r = rng.normal(0, 10.0 ** rng.uniform(-3, 0), n)
        g = np.abs(rng.normal(0, 10.0 ** rng.uniform(-5, -1), n)) * (rng.random(n) < 0.7)
        dof = rng.choice([1.0, 1.5, 3.0], n)
        if trial % 3 == 0:  # some residuals exactly at x = 0.4549 for e = exp(2 mid), mid of the first steps
            mid = rng.choice([-4.0, -8.0, -6.0, -5.0])
            k = rng.random(n) < 0.3
            r[k] = np.sqrt(0.4549 * (np.exp(2 * mid) + g[k] ** 2) / dof[k])
        want = _pooled_reference(r, g, dof)
        got = pooled_doppler_sigma(r, g, dof)
        assert got == want, (trial, n, got, want)
