"""A 2-dof between-translation factor for Doppler ego-velocity: ``R_iᵀ (t_j − t_i) = v dt``.

GTSAM has no exact native equivalent: ``BetweenFactorPose2`` with a huge heading sigma measures the translation
through ``Logmap``, which couples the rotation error into the translation residual. The factor is therefore a
``CustomFactor`` with analytic Jacobians (checked against numerical derivatives in the tests).
"""

from __future__ import annotations

import gtsam
import numpy as np

from fgslam.factors import gaussian_noise

__all__ = ["translation_error_and_jacobians", "velocity_translation_factor"]


def translation_error_and_jacobians(
    pose_i_xyt: np.ndarray, pose_j_xyt: np.ndarray, measured_xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual ``r = R_iᵀ (t_j − t_i) − m`` ``(2,)`` and its Jacobians ``(2,3)`` w.r.t. both Pose2 tangents.

    With GTSAM's right-perturbation ``x ⊕ ξ = x · Exp(ξ)`` and ``d = R_iᵀ (t_j − t_i)``:
    ``∂r/∂ξ_i = [−I, (d_y, −d_x)ᵀ]`` and ``∂r/∂ξ_j = [R_iᵀ R_j, 0]``.
    """
    pi = np.asarray(pose_i_xyt, dtype=float)
    pj = np.asarray(pose_j_xyt, dtype=float)
    ci, si = np.cos(pi[2]), np.sin(pi[2])
    dt = pj[:2] - pi[:2]
    d = np.array([ci * dt[0] + si * dt[1], -si * dt[0] + ci * dt[1]])
    r = d - np.asarray(measured_xy, dtype=float).reshape(2)
    jac_i = np.array([[-1.0, 0.0, d[1]], [0.0, -1.0, -d[0]]])
    dth = pj[2] - pi[2]
    c, s = np.cos(dth), np.sin(dth)
    jac_j = np.array([[c, -s, 0.0], [s, c, 0.0]])
    return r, jac_i, jac_j


def velocity_translation_factor(
    key_i: int, key_j: int, measured_xy: np.ndarray, covariance_xy: np.ndarray
) -> gtsam.CustomFactor:
    """Factor on poses ``key_i``, ``key_j``: the translation of ``x_j`` in the frame of ``x_i`` equals
    ``measured_xy (2,)`` (e.g. the Doppler velocity times the time step) with covariance ``(2,2)``."""
    meas = np.asarray(measured_xy, dtype=float).reshape(2).copy()
    noise = gaussian_noise(np.asarray(covariance_xy, dtype=float), name="velocity translation covariance")

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        a = values.atPose2(this.keys()[0])
        b = values.atPose2(this.keys()[1])
        r, ji, jj = translation_error_and_jacobians(
            np.array([a.x(), a.y(), a.theta()]), np.array([b.x(), b.y(), b.theta()]), meas
        )
        if jacobians is not None:
            jacobians[0] = ji
            jacobians[1] = jj
        return r

    return gtsam.CustomFactor(noise, [key_i, key_j], error)
