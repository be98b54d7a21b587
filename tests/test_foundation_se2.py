"""SE(2) helpers against gtsam.Pose2 (property tests over random poses)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
import scipy.linalg
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fgslam import se2
from fgslam.errors import InputError

coord = st.floats(-50.0, 50.0, allow_nan=False)
angle = st.floats(-3.1, 3.1, allow_nan=False)
poses = st.tuples(coord, coord, angle).map(np.array)
small = st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3.0, 3.0)).map(np.array)


def g(p: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(*map(float, p))


def v(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def same_pose(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> None:
    np.testing.assert_allclose(a[:2], b[:2], atol=atol)
    assert abs(se2.wrap(a[2] - b[2])) < atol


@settings(max_examples=60, deadline=None)
@given(poses, poses)
def test_compose_between_match_gtsam(a, b):
    same_pose(se2.compose(a, b), v(g(a).compose(g(b))))
    same_pose(se2.between(a, b), v(g(a).between(g(b))))
    same_pose(se2.inverse(a), v(g(a).inverse()))
    same_pose(se2.compose(a, se2.between(a, b)), b)


@settings(max_examples=60, deadline=None)
@given(small, poses)
# found by hypothesis in CI (2026-12-18): (1 - cos w) / w cancelled to 0 at w = 1e-8 and exp lost x = -5e-9
@example(xi=np.array([0.0, 1.0, 1e-8]), p=np.zeros(3))
@example(xi=np.array([1.0, 1.0, 5.426924098747071e-10]), p=np.zeros(3))
def test_exp_log_match_gtsam(xi, p):
    # GTSAM's sin(w) / w and (1 - cos w) / w lose about eps·|v|/|w| near w = 0 (found by hypothesis: xi = (1, 1,
    # 5.4e-10) gives GTSAM x = 0.99999986, exact 1 - 2.7e-10) where our series does not: compare within that, and
    # to the matrix exponential of the twist (scipy's expm: no such cancellation) at 1e-9
    exp_atol = 1e-8 + 1e-15 * float(np.hypot(xi[0], xi[1])) / max(abs(float(xi[2])), 1e-300)
    same_pose(se2.exp(xi), v(gtsam.Pose2.Expmap(xi)), atol=exp_atol)
    twist = np.array([[0.0, -xi[2], xi[0]], [xi[2], 0.0, xi[1]], [0.0, 0.0, 0.0]])
    m = scipy.linalg.expm(twist)
    same_pose(se2.exp(xi), np.array([m[0, 2], m[1, 2], np.arctan2(m[1, 0], m[0, 0])]), atol=1e-9)
    # GTSAM's Logmap computes (w / det)·(Rᵀt − t) with det = (c − 1)² + s², which loses about eps·|t|/|w| near
    # w = 0 (p = (0, 20, 1e-9): GTSAM x = 0, exact 1e-8); compare within that, and check the round trip exactly
    atol = 1e-8 + 1e-15 * float(np.hypot(p[0], p[1])) / max(abs(float(p[2])), 1e-300)
    np.testing.assert_allclose(se2.log(p), gtsam.Pose2.Logmap(g(p)), atol=atol)
    same_pose(se2.exp(se2.log(p)), p, atol=1e-9)
    # log(exp(xi)) = xi inside the injectivity radius
    np.testing.assert_allclose(se2.log(se2.exp(xi)), xi, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(poses)
def test_matrix_round_trips(p):
    m4 = se2.to_matrix4(p)
    same_pose(se2.from_matrix4(m4), p)
    np.testing.assert_allclose(se2.to_matrix3(p), g(p).matrix(), atol=1e-12)
    np.testing.assert_allclose(m4[:2, :2], g(p).rotation().matrix(), atol=1e-12)


def test_vectorised_shapes_and_small_angle_limit():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(7, 3))
    b = rng.normal(size=(7, 3))
    out = se2.compose(a, b)
    assert out.shape == (7, 3)
    for k in range(7):
        same_pose(out[k], v(g(a[k]).compose(g(b[k]))))
    tiny = np.array([0.3, -0.2, 1e-12])
    np.testing.assert_allclose(se2.log(se2.exp(tiny)), tiny, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(angle)
def test_quaternion_round_trip(t):
    q = se2.yaw_to_quat_xyzw(t)
    assert abs(np.linalg.norm(q) - 1) < 1e-12
    assert abs(se2.wrap(se2.quat_xyzw_to_yaw(q) - t)) < 1e-12


def test_bad_shapes_raise_input_error():
    with pytest.raises(InputError, match="shape"):
        se2.as_poses(np.zeros((4, 2)))
    with pytest.raises(InputError, match="NaN"):
        se2.as_poses(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(InputError, match="4, 4"):
        se2.from_matrix4(np.eye(3))


@settings(max_examples=40, deadline=None)
@given(poses, small)
def test_adjoint_matches_gtsam_and_moves_a_right_perturbation_to_the_left(p, xi):
    np.testing.assert_allclose(se2.adjoint(p), g(p).AdjointMap(), atol=1e-9)
    # T exp(xi) = exp(Ad_T xi) T
    same_pose(se2.compose(p, se2.exp(xi)), se2.compose(se2.exp(se2.adjoint(p) @ xi), p), atol=1e-7)
    stacked = se2.adjoint(np.stack([p, se2.inverse(p)]))
    np.testing.assert_allclose(stacked[0] @ stacked[1], np.eye(3), atol=1e-9)
