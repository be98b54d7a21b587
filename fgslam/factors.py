"""GTSAM factor constructors used by the backend: noise models, robust kernels and the rail prior.

This module and ``fgslam.backend`` are the only places that import GTSAM.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from fgslam import se2
from fgslam.types import Rail, Robust, RobustKernel, validate_covariance

__all__ = [
    "RobustKernel",
    "Robust",
    "gaussian_noise",
    "rail_prior_factor",
    "rail_error_and_jacobian",
    "pose2",
    "pose2_to_xyt",
]


def pose2(xyt: np.ndarray) -> gtsam.Pose2:
    x, y, t = np.asarray(xyt, dtype=float).reshape(3).tolist()
    return gtsam.Pose2(x, y, t)


def pose2_to_xyt(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def gaussian_noise(
    cov: np.ndarray, robust: Robust | None = None, name: str = "covariance", validated: bool = False
) -> gtsam.noiseModel.Base:
    """Full-covariance Gaussian noise model (validated, unless ``validated`` says the caller already ran
    :func:`fgslam.types.validate_covariance` on it), optionally wrapped in a robust kernel."""
    if not validated:
        cov = validate_covariance(cov, dim=np.asarray(cov).shape[0] if np.ndim(cov) == 2 else 3, name=name)
    base = gtsam.noiseModel.Gaussian.Covariance(cov)
    if robust is None or robust.kernel is RobustKernel.NONE:
        return base
    if robust.kernel is RobustKernel.HUBER:
        m = gtsam.noiseModel.mEstimator.Huber.Create(robust.k)
    else:
        m = gtsam.noiseModel.mEstimator.Cauchy.Create(robust.k)
    return gtsam.noiseModel.Robust.Create(m, base)


def rail_error_and_jacobian(rail: Rail, pose_xyt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rail residual ``r (2,)`` and its Jacobian ``(2,3)`` w.r.t. the Pose2 body-frame tangent (fgslam/docs/factors.md).

    Straight rail: ``r = [n . (t - p0), wrap(theta - phi)]``, ``dr0/dxi = [n^T R(theta), 0]``,
    ``dr1/dxi = [0, 0, 1]``. Polyline (:class:`fgslam.types.Rail`): the same on the nearest segment ``j`` (start
    ``a_j``, unit direction ``d_j``, length ``L_j``, normal ``n_j``), with the heading measured against the tangent
    ``phi(u) = phi_j + u·Δ_j``, ``u = d_j·(t − a_j)/L_j``, so inside the segment ``dr1/dxi = [−(Δ_j/L_j) d_j^T R(theta), 1]``
    (beyond the ends of the track, where ``u`` is clamped, the tangent is constant). The derivative of the choice
    of segment is zero almost everywhere.
    """
    p = np.asarray(pose_xyt, dtype=float)
    c, s = np.cos(p[2]), np.sin(p[2])
    if rail.is_straight:
        n0, n1 = (float(v) for v in rail.normal_xy)
        return rail.residual(p), _straight_rail_jacobian(n0, n1, float(p[2]))
    seg, u, _, lat = rail.locate(p[:2])
    seg = int(seg)
    d = rail.segment_unit_xy[seg]
    n = np.array([-d[1], d[0]])
    r = np.array([float(lat), float(se2.wrap(p[2] - rail.tangent(seg, u)))])
    k = rail.tangent_step[seg] / rail.segment_length[seg] if 0.0 < u < 1.0 else 0.0
    jac = np.array([
        [n[0] * c + n[1] * s, -n[0] * s + n[1] * c, 0.0],
        [-k * (d[0] * c + d[1] * s), -k * (-d[0] * s + d[1] * c), 1.0],
    ])
    return r, jac


def _straight_rail_jacobian(n0: float, n1: float, theta: float) -> np.ndarray:
    """``(2,3)`` Jacobian of the straight rail residual: ``[[nᵀR(θ), 0], [0, 0, 1]]``, ``nᵀR(θ) = [n0 c + n1 s,
    −n0 s + n1 c]`` (Python floats: the rail callback runs in every relinearisation)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[n0 * c + n1 * s, -n0 * s + n1 * c, 0.0], [0.0, 0.0, 1.0]])


_RAIL_NOISE: dict[tuple[float, float], gtsam.noiseModel.Diagonal] = {}


def _rail_noise(lateral_sigma: float, heading_sigma: float) -> gtsam.noiseModel.Diagonal:
    """The rail prior's diagonal noise model, one per pair of sigmas (a noise model is immutable: the priors of
    every keyframe share it instead of building it per call)."""
    noise = _RAIL_NOISE.get((lateral_sigma, heading_sigma))
    if noise is None:
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([lateral_sigma, heading_sigma]))
        if len(_RAIL_NOISE) < 64:
            _RAIL_NOISE[(lateral_sigma, heading_sigma)] = noise
    return noise


def rail_prior_factor(key: int, rail: Rail) -> gtsam.CustomFactor:
    """A 2-dof rail-prior factor on the Pose2 at ``key``: zero information along the track."""
    noise = _rail_noise(float(rail.lateral_sigma), float(rail.heading_sigma))
    if not rail.is_straight:
        def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
            pose = values.atPose2(this.keys()[0])
            r, jac = rail_error_and_jacobian(rail, np.array([pose.x(), pose.y(), pose.theta()]))
            if jacobians is not None:
                jacobians[0] = jac
            return r

        return gtsam.CustomFactor(noise, [key], error)
    # straight: rail_error_and_jacobian's formulas on Python floats (the callback runs in every relinearisation)
    (p0, p1), (n0, n1), phi = (float(v) for v in rail.point_xy), (float(v) for v in rail.normal_xy), rail.direction

    def straight(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose2(this.keys()[0])
        t = pose.theta()
        if jacobians is not None:
            jacobians[0] = _straight_rail_jacobian(n0, n1, t)
        return np.array([(pose.x() - p0) * n0 + (pose.y() - p1) * n1, (t - phi + math.pi) % (2.0 * math.pi) - math.pi])

    return gtsam.CustomFactor(noise, [key], straight)
