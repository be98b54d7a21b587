"""Rail-prior factor (fgslam/docs/factors.md): Jacobians, zero along-track information, recovery on a simulated chain."""

from __future__ import annotations

import gtsam
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fgslam import se2
from fgslam.backend import pose_key
from fgslam.factors import rail_error_and_jacobian, rail_prior_factor
from fgslam.types import Rail

coord = st.floats(-100.0, 100.0, allow_nan=False)
angle = st.floats(-3.1, 3.1, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(coord, coord, angle, coord, coord, angle)
def test_jacobian_matches_numerical_derivative(rail_numerical_jacobian, x, y, t, px, py, phi):
    rail = Rail(np.array([px, py]), phi, 0.05, 0.01)
    pose = gtsam.Pose2(x, y, t)
    _, jac = rail_error_and_jacobian(rail, np.array([x, y, t]))
    np.testing.assert_allclose(jac, rail_numerical_jacobian(rail, pose), atol=1e-6)
    # and through GTSAM: the linearised CustomFactor carries the whitened analytic Jacobian
    values = gtsam.Values()
    values.insert(pose_key(0), pose)
    lin = rail_prior_factor(pose_key(0), rail).linearize(values)
    a, _ = lin.jacobian()
    np.testing.assert_allclose(a, jac / np.array([[0.05], [0.01]]), rtol=1e-9, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(coord, coord, angle, st.floats(-500, 500), angle)
def test_moving_along_the_rail_does_not_change_the_error(x, y, t, s, phi):
    rail = Rail(np.array([1.0, -2.0]), phi, 0.05, 0.01)
    factor = rail_prior_factor(pose_key(0), rail)
    moved = np.array([x + s * np.cos(phi), y + s * np.sin(phi), t])
    errors = []
    for p in (np.array([x, y, t]), moved):
        values = gtsam.Values()
        values.insert(pose_key(0), gtsam.Pose2(*p))
        errors.append(factor.error(values))
    assert abs(errors[0] - errors[1]) <= 1e-9 * max(1.0, errors[0])
    # zero information along the track: the along-track direction is in the null space of the Jacobian
    _, jac = rail_error_and_jacobian(rail, np.array([x, y, t]))
    along_body = se2.rotation(-t) @ np.array([np.cos(phi), np.sin(phi)])
    assert np.abs(jac[:, :2] @ along_body).max() < 1e-12


def test_prior_with_huge_along_track_sigma_is_not_equivalent():
    phi = 0.3
    rail = Rail(np.array([0.0, 0.0]), phi, 0.05, 0.01)
    anchor = gtsam.Pose2(0.0, 0.0, phi)
    # a huge sigma along the track (body x of the anchor), the rail sigmas across it
    prior = gtsam.PriorFactorPose2(pose_key(0), anchor, gtsam.noiseModel.Diagonal.Sigmas(np.array([1e6, 0.05, 0.01])))
    rail_f = rail_prior_factor(pose_key(0), rail)
    n = rail.normal_xy
    d = np.array([np.cos(phi), np.sin(phi)])

    def errors(s: float) -> tuple[float, float]:
        t = s * d + 0.03 * n  # 3 cm off the rail, s metres along it, heading 0.02 rad off
        values = gtsam.Values()
        values.insert(pose_key(0), gtsam.Pose2(t[0], t[1], phi + 0.02))
        return rail_f.error(values), prior.error(values)

    rail_near, prior_near = errors(0.0)
    rail_far, prior_far = errors(50.0)
    assert abs(rail_near - rail_far) < 1e-9
    # the prior's chart (Pose2 Logmap) couples the along-track offset into its lateral residual
    assert abs(prior_far - prior_near) > 0.5 * rail_near


def test_rail_prior_and_odometry_recover_lateral_and_heading_truth(rail_recovery_rms):
    """Simulated (seed 7): a robot sways around a straight rail; odometry drifts; the rail prior pulls back."""
    rng = np.random.default_rng(7)
    rail = Rail(np.array([2.0, 1.0]), 0.4, lateral_sigma=0.02, heading_sigma=0.005)
    n = 60
    s = np.arange(n) * 0.5
    lateral = rng.normal(scale=rail.lateral_sigma, size=n)
    heading = rail.direction + rng.normal(scale=rail.heading_sigma, size=n)
    d, nn = np.array([np.cos(rail.direction), np.sin(rail.direction)]), rail.normal_xy
    truth = np.column_stack([rail.point_xy + s[:, None] * d + lateral[:, None] * nn, heading])
    odo_sig = np.array([0.02, 0.02, 0.01])
    odo = se2.between(truth[:-1], truth[1:]) + rng.normal(scale=odo_sig, size=(n - 1, 3))

    (lat_odo, head_odo), (lat_rail, head_rail) = rail_recovery_rms(rail, truth, odo, odo_sig)
    assert lat_rail < 0.3 * lat_odo and head_rail < 0.5 * head_odo
    # close to the truth: within about the rail's own sigmas
    assert lat_rail < 2 * rail.lateral_sigma and head_rail < 2 * rail.heading_sigma
