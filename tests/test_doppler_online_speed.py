"""The one-call Doppler fit of the online tunnel (``frontends.doppler.fit_with_residuals``, used by
``fgslam.slam.tunnel.OnlineDoppler``) against the two calls it replaced (``estimate_ego_velocity`` then
``scan_residuals``, kept here as the reference with the former ``OnlineDoppler.fit``), and the pooled noise level's
bisection that drops decided values (``_doppler_kernels.pooled_bisection``) against the plain loop over all values:
byte for byte, the random stream in step."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgslam.slam.tunnel import OnlineDoppler
from frontends import _doppler_kernels as dk
from frontends.doppler import (DopplerConfig, estimate_ego_velocity, fit_with_residuals, pooled_doppler_sigma,
                               scan_residuals)
from frontends.sensor import RadarSensorModel


def _scene(rng, n, outliers, lo=-60.0, hi=60.0):
    sens = RadarSensorModel()
    a = np.radians(rng.uniform(lo, hi, n))
    v = np.array([rng.normal(0, 0.1), rng.uniform(-2, 2)])
    d = -(v[0] * np.cos(a) + v[1] * np.sin(a)) + rng.normal(0, 0.1, n)
    bad = rng.random(n) < outliers
    d[bad] += rng.uniform(-3, 3, bad.sum())
    am = a + rng.normal(0, 1, n) * sens.azimuth_sigma(a)
    return am, d, sens.azimuth_sigma(am)


def _same(x, y):
    x, y = np.asarray(x), np.asarray(y)
    return x.shape == y.shape and x.dtype == y.dtype and x.tobytes() == y.tobytes()


def _mount_cs(mount):
    mx, my, mt = np.asarray(mount, dtype=float).tolist()
    return math.cos(mt), math.sin(mt), mx, my


def _two_calls(a, d, sig, use, cfg, sigma, mount, rng):
    ev = estimate_ego_velocity(np.where(use, a, np.nan), d, replace(cfg, doppler_sigma=sigma), mount, sig, rng=rng)
    if not ev.ok:
        return None, ev.status
    inlier, r2, g2 = scan_residuals(a, d, sig, ev, sigma, cfg.inlier_sigmas)
    return (ev.velocity_xy, ev.covariance_xy, inlier, r2, g2), ev.status


@pytest.mark.parametrize("seed", range(12))
def test_fit_with_residuals_equals_the_two_calls_byte_for_byte(seed):
    rng = np.random.default_rng(seed)
    cfg = DopplerConfig(unbiased_fit=bool(seed % 2), ransac_iterations=[100, 7, 1][seed % 3],
                        min_inliers=[5, 3][seed % 2], min_inlier_ratio=[0.3, 0.0, 0.9][seed % 3])
    mount = np.array([[0.3, -0.2, np.pi / 2], [-0.1, -0.4, -2.0], [0.0, 0.0, 0.0]][seed % 3])
    draws_a, draws_b = np.random.default_rng(100 + seed), np.random.default_rng(100 + seed)
    statuses = set()
    for scan in range(120):
        n = int(rng.integers(0, 60))
        a, d, sig = _scene(rng, n, outliers=rng.uniform(0, 0.8), lo=-60 if scan % 7 else 10, hi=60 if scan % 7 else 12)
        use = rng.random(n) > rng.uniform(0, 0.4)
        if scan % 5 == 1 and n:  # values that are not finite, in and out of use
            d[rng.integers(0, n)] = np.nan
            sig = sig.copy()
            sig[rng.integers(0, n)] = np.inf
            a = a.copy()
            a[rng.integers(0, n)] = np.nan
        if scan % 11 == 3:
            d = np.full(n, 0.25)  # a fit with zero residuals
        sigma = float(rng.choice([0.1, 0.05, 0.0123456789, 0.005]))
        want, status = _two_calls(a, d, sig, use, cfg, sigma, mount, draws_a)
        statuses.add(status)
        got = fit_with_residuals(a, d, sig, use, cfg, sigma, _mount_cs(mount), draws_b)
        assert (got is None) == (want is None), (scan, status)
        if want is not None:
            for g, w in zip(got, want):
                assert _same(g, w), (scan, g, w)
        # the same draws: both streams are at the same state
        assert draws_a.bit_generator.state == draws_b.bit_generator.state
    assert len(statuses) >= 3, statuses


class _FormerOnlineDoppler:
    """``OnlineDoppler.fit`` before the one-call fit (the numpy composition), the reference."""

    def __init__(self, config, mount_xyt, pool_size=4000, refresh_every=10):
        self.config = config
        self.mount = np.asarray(mount_xyt, dtype=float).reshape(3)
        self.sigma = float(config.doppler_sigma)
        self._fit_config = config
        self._rng = np.random.default_rng(config.seed)
        self._r2, self._g2 = [], []
        self._n = 0
        self._pool = pool_size
        self._every = refresh_every
        self._since = 0

    def fit(self, azimuth, doppler, azimuth_sigma, use):
        if self._fit_config.doppler_sigma != self.sigma:
            self._fit_config = replace(self.config, doppler_sigma=self.sigma)
        cfg = self._fit_config
        ev = estimate_ego_velocity(np.where(use, azimuth, np.nan), doppler, cfg, self.mount, azimuth_sigma,
                                   rng=self._rng)
        if not ev.ok:
            return np.full(2, np.nan), np.full((2, 2), np.nan), np.full(len(azimuth), np.nan)
        inlier, r2, g2 = scan_residuals(azimuth, doppler, azimuth_sigma, ev, self.sigma, cfg.inlier_sigmas)
        if r2.size:
            self._r2.append(r2)
            self._g2.append(g2)
            self._n += r2.size
            while self._n - len(self._r2[0]) >= self._pool:
                self._n -= len(self._r2.pop(0))
                self._g2.pop(0)
        self._since += 1
        if self.config.estimate_noise and self._since >= self._every and self._n >= self.config.min_inliers:
            self._since = 0
            est = pooled_doppler_sigma(np.sqrt(np.concatenate(self._r2)), np.sqrt(np.concatenate(self._g2)),
                                       np.ones(self._n))
            self.sigma = max(est, self.config.min_doppler_sigma)
        return ev.velocity_xy, ev.covariance_xy, inlier


# (1, 1, 900): scans larger than the residual pool's buffer (it grows); (1, 1, 50) and (150, 3, 50): it is
# compacted many times; the pool is one buffer now, the former fit a list of per-scan arrays
@pytest.mark.parametrize("pool_size, refresh_every, max_n", [(4000, 10, 50), (150, 3, 50), (1, 1, 50), (1, 1, 900),
                                                             (300, 2, 400)])
def test_online_doppler_equals_the_former_fit_over_a_run(pool_size, refresh_every, max_n):
    rng = np.random.default_rng(pool_size)
    cfg = DopplerConfig(doppler_sigma=0.3, seed=4)
    mount = np.array([0.2, -0.5, np.pi / 2])
    new, old = OnlineDoppler(cfg, mount, pool_size, refresh_every), _FormerOnlineDoppler(cfg, mount, pool_size,
                                                                                         refresh_every)
    sigmas = set()
    for scan in range(400):
        n = int(rng.integers(0, max_n))
        a, d, sig = _scene(rng, n, outliers=0.3)
        use = rng.random(n) > 0.15
        for g, w in zip(new.fit(a, d, sig, use), old.fit(a, d, sig, use)):
            assert _same(g, w), scan
        assert new.sigma == old.sigma
        sigmas.add(new.sigma)
    assert len(sigmas) > 5  # the pooled level moved and both followed it


def _plain_bisection(r2, g2, c, iterations):
    lo, hi = -12.0, 4.0
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if dk._median_above(r2, g2, math.exp(2 * mid), c):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _pool(rng, n, kind):
    r = rng.normal(0, 10.0 ** rng.uniform(-3, 0), n)
    g = np.abs(rng.normal(0, 10.0 ** rng.uniform(-5, -1), n)) * (rng.random(n) < 0.7)
    r2, g2 = r * r * rng.choice([1.0, 1.5, 3.0], n), g * g
    if kind == 1 and n:  # values exactly at c for e of an early midpoint, and repeated values
        e = math.exp(2 * rng.choice([-4.0, -8.0, -6.0, -5.0, -2.0]))
        k = rng.random(n) < 0.3
        r2[k] = 0.4549 * (e + g2[k])
        r2[rng.random(n) < 0.3] = r2[0]
    if kind == 2 and n:  # what the public function can be given: NaN, inf, negative and zero values
        for v in (np.nan, np.inf, -np.inf, -1.0, 0.0, -0.0):
            if rng.random() < 0.3:
                r2[rng.integers(0, n)] = v
        if rng.random() < 0.3:
            g2[rng.integers(0, n)] = rng.choice([np.inf, np.nan, 0.0])
    return r2, g2


@pytest.mark.parametrize("kind", [0, 1, 2])
def test_pooled_bisection_equals_the_plain_loop(kind):
    rng = np.random.default_rng(31 + kind)
    for trial in range(300):
        n = int(rng.choice([0, 1, 2, 3, 4, 5, 6, 31, 32, 400, 4001, 4000]))
        r2, g2 = _pool(rng, n, kind)
        for c in (0.4549, 1e-300, 3.0):
            assert dk.pooled_bisection(r2, g2, c, 50) == _plain_bisection(r2, g2, c, 50), (trial, n, c)
    # c <= 0 takes the plain loop (a negative value can rise above it)
    r2, g2 = _pool(rng, 40, 2)
    for c in (0.0, -0.01, -1e9):
        assert dk.pooled_bisection(r2, g2, c, 50) == _plain_bisection(r2, g2, c, 50)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e3, 1e6, allow_nan=False), st.floats(0, 1e3)), min_size=1, max_size=60),
       st.integers(1, 60))
def test_pooled_bisection_property(pairs, iterations):
    r2, g2 = (np.array(v, dtype=float) for v in zip(*pairs))
    assert dk.pooled_bisection(r2, g2, 0.4549, iterations) == _plain_bisection(r2, g2, 0.4549, iterations)
