"""The Python factors' GTSAM callbacks (scalar fast paths) against their documented residual/Jacobian functions:
the straight rail prior and the scaled odometry give the same residual and Jacobians bit for bit (the functions
themselves are checked against numerical derivatives in tests/test_foundation_rail.py and
tests/test_tunnel_pipeline.py); the straight rail callback also against central differences of
``Rail.residual`` directly."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgslam.backend import pose_key
from fgslam.factors import rail_error_and_jacobian, rail_prior_factor
from fgslam.factors_odometry import scale_key, scaled_odometry_error_and_jacobians, scaled_odometry_factor
from fgslam.types import Rail


def _xyt(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


@pytest.mark.parametrize("seed", [0, 1])
def test_straight_rail_callback_equals_rail_functions(seed, rail_numerical_jacobian):
    rng = np.random.default_rng(seed)
    for trial in range(300):
        phi = rng.uniform(-np.pi, np.pi)
        rail = Rail(rng.normal(0, 30, 2), phi, rng.uniform(0.01, 0.1), rng.uniform(0.002, 0.02))
        # headings near theta - phi = +-pi too (the wrap)
        t = phi + np.pi + rng.normal(0, 1e-3) if trial % 5 == 0 else rng.uniform(-np.pi, np.pi)
        pose = gtsam.Pose2(*rng.normal(0, 200, 2), t)
        values = gtsam.Values()
        values.insert(pose_key(3), pose)
        factor = rail_prior_factor(pose_key(3), rail)
        r, jac = rail_error_and_jacobian(rail, _xyt(pose))
        got = factor.unwhitenedError(values)
        assert got.tobytes() == r.tobytes() == rail.residual(_xyt(pose)).tobytes()
        a, _ = factor.linearize(values).jacobian()
        sig = np.array([[rail.lateral_sigma], [rail.heading_sigma]])
        np.testing.assert_array_equal(a, jac * (1.0 / sig))  # GTSAM whitens with 1/σ
        np.testing.assert_allclose(a * sig, rail_numerical_jacobian(rail, pose), atol=1e-6)


def test_scaled_odometry_callback_equals_function():
    rng = np.random.default_rng(3)
    ki, kj, kc = pose_key(1), pose_key(2), scale_key(4)
    for trial in range(300):
        pi = gtsam.Pose2(*rng.normal(0, 50, 2), rng.uniform(-np.pi, np.pi))
        pj = gtsam.Pose2(*rng.normal(0, 50, 2), rng.uniform(-np.pi, np.pi))
        c = 1.0 + rng.normal(0, 0.05)
        m = rng.normal(0, 0.5, 3)
        if trial % 7 == 0:
            m[2] = pj.theta() - pi.theta() + np.pi  # the heading residual at the wrap
        cov = np.diag(rng.uniform(1e-5, 1e-2, 3))
        values = gtsam.Values()
        values.insert(ki, pi)
        values.insert(kj, pj)
        values.insert(kc, np.array([c]))
        factor = scaled_odometry_factor(ki, kj, m, cov, kc)
        r, ji, jj, jc = scaled_odometry_error_and_jacobians(_xyt(pi), _xyt(pj), c, m)
        assert factor.unwhitenedError(values).tobytes() == r.tobytes()
        lin = factor.linearize(values)
        a, _ = lin.jacobian()
        w = np.linalg.cholesky(np.linalg.inv(cov)).T  # GTSAM whitens with the upper Cholesky factor of Σ⁻¹
        np.testing.assert_allclose(a, w @ np.hstack([ji, jj, jc]), rtol=1e-12, atol=1e-12)
