"""Backend: covariance validation, incremental updates, estimate/marginals, batch LM, robust kernels."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import Backend, EdgeKind
from fgslam.errors import InputError
from fgslam.types import Robust, RobustKernel

SIG = np.diag([0.05, 0.05, 0.01]) ** 2


def square_loop(n: int = 12, seed: int = 0):
    """Truth and noisy odometry of a closed square path (simulated, seed given)."""
    rng = np.random.default_rng(seed)
    step = np.array([1.0, 0.0, np.pi / 2 / 3])  # 3 steps per quarter turn
    truth = np.zeros((n, 3))
    for k in range(1, n):
        truth[k] = se2.compose(truth[k - 1], step)
    odo = se2.between(truth[:-1], truth[1:]) + rng.normal(scale=[0.05, 0.05, 0.01], size=(n - 1, 3))
    return truth, odo


def build(truth, odo, loop=True):
    b = Backend()
    init = np.zeros((len(truth), 3))
    for k in range(1, len(truth)):
        init[k] = se2.compose(init[k - 1], odo[k - 1])
    for k in range(len(truth)):
        b.add_pose(k, init[k])
    b.add_prior(0, truth[0], np.eye(3) * 1e-8)
    for k in range(len(truth) - 1):
        b.add_odometry(k, k + 1, odo[k], SIG)
    if loop:
        b.add_between(len(truth) - 1, 0, se2.between(truth[-1], truth[0]), SIG)
    return b, init


@pytest.mark.parametrize(
    "cov, match",
    [
        (np.array([[1.0, 0.5, 0], [0.0, 1, 0], [0, 0, 1]]), "not symmetric"),
        (np.diag([1.0, -1.0, 1.0]), "not positive definite"),
        (np.diag([1.0, np.nan, 1.0]), "not finite"),
        (np.eye(2), "3x3"),
    ],
)
def test_covariance_validation(cov, match):
    b = Backend()
    b.add_pose(0, [0, 0, 0])
    b.add_pose(1, [1, 0, 0])
    with pytest.raises(InputError, match=match):
        b.add_between(0, 1, [1, 0, 0], cov)
    with pytest.raises(InputError, match=match):
        b.add_prior(0, [0, 0, 0], cov)


def test_bad_indices():
    b = Backend()
    b.add_pose(0, [0, 0, 0])
    with pytest.raises(InputError, match="already exists"):
        b.add_pose(0, [0, 0, 0])
    with pytest.raises(InputError, match="does not exist"):
        b.add_between(0, 5, [1, 0, 0], SIG)
    with pytest.raises(InputError, match="non-negative"):
        b.add_pose(-1, [0, 0, 0])
    with pytest.raises(InputError, match="itself"):
        b.add_between(0, 0, [1, 0, 0], SIG)
    with pytest.raises(InputError, match="NaN"):
        b.add_pose(3, [0, np.nan, 0])
    with pytest.raises(InputError, match="unknown robust kernel"):
        Robust("tukey", 1.0)


def test_update_hands_only_new_factors_to_isam2():
    truth, odo = square_loop()
    b = Backend()
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], np.eye(3) * 1e-8)
    b.update()
    for k in range(1, len(truth)):
        b.add_pose(k, se2.compose(b.pose(k - 1), odo[k - 1]))
        b.add_odometry(k - 1, k, odo[k - 1], SIG)
        b.update()
        # iSAM2 holds exactly the factors added so far: nothing was handed to it twice
        assert b.isam.getFactorsUnsafe().size() == b.n_factors == k + 1
    assert b.n_updates == len(truth)
    assert b.estimate().shape == (len(truth), 3)


def test_estimate_marginals_and_batch_agree():
    truth, odo = square_loop()
    b, init = build(truth, odo)
    b.update()
    b.update()
    est = b.estimate()
    batch = b.optimize_batch(from_initial=True)
    assert batch.error <= batch.initial_error
    assert batch.iterations >= 1
    np.testing.assert_allclose(est[:, :2], batch.poses_xyt[:, :2], atol=1e-3)
    # loop closure pulls the estimate towards the truth compared with dead reckoning
    err_est = np.linalg.norm(est[:, :2] - truth[:, :2], axis=1).max()
    err_init = np.linalg.norm(init[:, :2] - truth[:, :2], axis=1).max()
    assert err_est < err_init
    cov0 = b.marginal_covariance(0)
    covn = b.marginal_covariance(len(truth) // 2)
    assert np.all(np.linalg.eigvalsh(covn) > 0)
    assert np.trace(cov0) < 1e-6 < np.trace(covn)
    # the joint marginal's diagonal blocks are the single marginals; it is symmetric; bad indices are refused
    joint = b.joint_covariance([0, len(truth) // 2])
    np.testing.assert_allclose(joint[3:, 3:], covn, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(joint, joint.T, atol=1e-15)
    with pytest.raises(InputError, match="repeated"):
        b.joint_covariance([1, 1])
    with pytest.raises(InputError):
        b.joint_covariance([0, 10 * len(truth)])
    # error at the batch optimum is no larger than at dead reckoning
    assert b.error(batch.poses_xyt) <= b.error(init)


def test_robust_kernels_reduce_pull_of_an_outlier():
    truth, odo = square_loop()
    wrong = se2.compose(se2.between(truth[-1], truth[0]), np.array([3.0, -2.0, 0.8]))
    results = {}
    for kernel in (RobustKernel.NONE, RobustKernel.HUBER, RobustKernel.CAUCHY):
        b, _ = build(truth, odo, loop=False)
        b.add_between(len(truth) - 1, 0, wrong, SIG, robust=Robust(kernel, 1.0), kind=EdgeKind.LOOP)
        res = b.optimize_batch(from_initial=True)
        results[kernel] = np.linalg.norm(res.poses_xyt[:, :2] - truth[:, :2], axis=1).max()
    assert results[RobustKernel.HUBER] < results[RobustKernel.NONE]
    assert results[RobustKernel.CAUCHY] < results[RobustKernel.HUBER]
    assert results[RobustKernel.CAUCHY] < 0.5


def test_lago_initial_guess_is_close_to_the_optimum():
    truth, odo = square_loop(seed=3)
    b, init = build(truth, odo)
    lago = b.lago_initial_guess()
    opt = b.optimize_batch(from_initial=True).poses_xyt
    assert np.abs(lago[:, :2] - opt[:, :2]).max() < np.abs(init[:, :2] - opt[:, :2]).max()
    res = b.optimize_batch(initial_xyt=lago)
    np.testing.assert_allclose(res.poses_xyt, opt, atol=1e-5)
