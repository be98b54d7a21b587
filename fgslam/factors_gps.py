"""Position-only prior on a Pose2 (a GPS fix): residual ``r = t(x) - z`` in world axes, 2 dof, heading free.

Jacobian w.r.t. the Pose2 body-frame tangent ``ξ = (ξx, ξy, ξθ)`` (``x ⊕ ξ = x · Exp(ξ)``):
``∂r/∂ξ = [R(θ), 0]`` — a body-frame translation ξ moves the world position by ``R(θ) ξ``.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from fgslam.factors import Robust, gaussian_noise
from fgslam.types import validate_covariance

__all__ = ["position_error_and_jacobian", "position_prior_factor"]


def position_error_and_jacobian(pose_xyt: np.ndarray, measured_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(r (2,), J (2,3))`` of the position prior at ``pose_xyt``."""
    p = np.asarray(pose_xyt, dtype=float)
    c, s = np.cos(p[2]), np.sin(p[2])
    r = p[:2] - np.asarray(measured_xy, dtype=float)
    J = np.array([[c, -s, 0.0], [s, c, 0.0]])
    return r, J


def _error(measured: np.ndarray, this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
    pose = values.atPose2(this.keys()[0])
    r, J = position_error_and_jacobian(np.array([pose.x(), pose.y(), pose.theta()]), measured)
    if jacobians is not None:
        jacobians[0] = J
    return r


def position_prior_factor(key: int, measured_xy: np.ndarray, covariance_xy: np.ndarray,
                          robust: Robust | None = None) -> gtsam.CustomFactor:
    """A GTSAM factor pulling the position of pose ``key`` to ``measured_xy`` with a 2x2 world covariance."""
    cov = validate_covariance(covariance_xy, dim=2, name="GPS covariance")
    meas = np.asarray(measured_xy, dtype=float).reshape(2)
    return gtsam.CustomFactor(gaussian_noise(cov, robust, name="GPS covariance"), [key], partial(_error, meas))
