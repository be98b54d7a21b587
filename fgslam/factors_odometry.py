"""Odometry with an unknown scale: a between-factor whose measured translation is multiplied by a scale variable.

A rail encoder (or a wheel of unknown radius) measures increments with a scale *bias*: the error grows with the
distance instead of averaging out, so white noise cannot model it. The factor on ``(x_i, x_j, c)`` is

    r = [ R_iᵀ (t_j − t_i) − c · m_xy ,  wrap(θ_j − θ_i − m_θ) ]          (3-dof, body frame of x_i)

with ``c`` a 1-vector variable (true increment = c × measured): one per *segment* of the run (key
:func:`scale_key`, ``c0, c1, ...``; a single-scale graph is the one-segment case), consecutive segments tied by
a random walk ``c_s − c_{s−1} ~ N(0, σ²)`` (native ``BetweenFactorVector``, :func:`scale_walk_factor`) and the
first by a prior (native ``PriorFactorVector``, :func:`scale_prior_factor`). With GTSAM's right
perturbation ``x ⊕ ξ = x · Exp(ξ)`` and ``d = R_iᵀ (t_j − t_i)``:
``∂r_xy/∂ξ_i = [−I, (d_y, −d_x)ᵀ]``, ``∂r_xy/∂ξ_j = [R_iᵀ R_j, 0]``, ``∂r_θ/∂ξ_i = [0, 0, −1]``,
``∂r_θ/∂ξ_j = [0, 0, 1]`` and ``∂r/∂c = [−m_x, −m_y, 0]ᵀ`` (checked numerically in the tests).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from fgslam.factors import gaussian_noise

__all__ = ["SCALE_KEY", "scale_key", "scale_segment", "scaled_odometry_error_and_jacobians", "scaled_odometry_factor",
           "scale_prior_factor", "scale_walk_factor"]

_SCALE_CHR = ord("c")


def scale_key(segment: int) -> int:
    """GTSAM key of the odometry scale of ``segment`` (``c<segment>``)."""
    return int(gtsam.symbol("c", int(segment)))


def scale_segment(key: int) -> int:
    """Segment of a scale key, or ``-1`` when ``key`` is not one."""
    sym = gtsam.Symbol(int(key))
    return int(sym.index()) if sym.chr() == _SCALE_CHR else -1


SCALE_KEY: int = scale_key(0)  # the one-segment case


def _residual_and_pose_jacobians(xi: float, yi: float, ti: float, xj: float, yj: float, tj: float, scale: float,
                                 m0: float, m1: float, m2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The residual and the two pose Jacobians on Python floats (``math``: the callback runs in every iSAM2
    relinearisation, where numpy's per-call overhead on 3-vectors dominated)."""
    ci, si = math.cos(ti), math.sin(ti)
    dx, dy = xj - xi, yj - yi
    d0, d1 = ci * dx + si * dy, -si * dx + ci * dy
    dth = tj - ti
    r = np.array([d0 - scale * m0, d1 - scale * m1, (dth - m2 + math.pi) % (2.0 * math.pi) - math.pi])
    c, s = math.cos(dth), math.sin(dth)
    jac_i = np.array([[-1.0, 0.0, d1], [0.0, -1.0, -d0], [0.0, 0.0, -1.0]])
    jac_j = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return r, jac_i, jac_j


def scaled_odometry_error_and_jacobians(
    pose_i_xyt: np.ndarray, pose_j_xyt: np.ndarray, scale: float, measured_xyt: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residual ``(3,)`` and Jacobians ``(3,3)``, ``(3,3)``, ``(3,1)`` w.r.t. ``ξ_i``, ``ξ_j`` and ``c``."""
    pi = np.asarray(pose_i_xyt, dtype=float).reshape(3)
    pj = np.asarray(pose_j_xyt, dtype=float).reshape(3)
    m = np.asarray(measured_xyt, dtype=float).reshape(3)
    r, jac_i, jac_j = _residual_and_pose_jacobians(*map(float, pi), *map(float, pj), float(scale), *map(float, m))
    return r, jac_i, jac_j, np.array([[-m[0]], [-m[1]], [0.0]])


def scaled_odometry_factor(key_i: int, key_j: int, measured_xyt: np.ndarray, covariance: np.ndarray,
                           key_c: int = SCALE_KEY, validated: bool = False) -> gtsam.CustomFactor:
    """Factor on ``(x_i, x_j, key_c)`` for the odometry increment ``measured_xyt (3,)`` with covariance ``(3,3)``
    (``key_c``: the scale of the increment's segment, :func:`scale_key`; ``validated``: the covariance was
    already checked, see :func:`fgslam.factors.gaussian_noise`)."""
    meas = np.asarray(measured_xyt, dtype=float).reshape(3).copy()
    noise = gaussian_noise(np.asarray(covariance, dtype=float), name="odometry covariance", validated=validated)
    m0, m1, m2 = meas.tolist()
    jac_c = np.array([[-m0], [-m1], [0.0]])  # constant (GTSAM copies what the callback hands it)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        keys = this.keys()  # not the closure's keys: a rekeyed copy shares this callback
        a = values.atPose2(keys[0])
        b = values.atPose2(keys[1])
        r, ji, jj = _residual_and_pose_jacobians(a.x(), a.y(), a.theta(), b.x(), b.y(), b.theta(),
                                                 float(values.atVector(keys[2])[0]), m0, m1, m2)
        if jacobians is not None:
            jacobians[0] = ji
            jacobians[1] = jj
            jacobians[2] = jac_c
        return r

    return gtsam.CustomFactor(noise, [key_i, key_j, key_c], error)


def scale_prior_factor(initial: float, sigma: float, key_c: int = SCALE_KEY) -> gtsam.PriorFactorVector:
    """Prior ``c ~ N(initial, sigma²)`` on the odometry scale ``key_c`` (segment 0 by default)."""
    return gtsam.PriorFactorVector(key_c, np.array([float(initial)]), gtsam.noiseModel.Isotropic.Sigma(1, float(sigma)))


def scale_walk_factor(segment: int, sigma: float) -> gtsam.BetweenFactorVector:
    """Random walk ``c_segment − c_{segment−1} ~ N(0, sigma²)`` between consecutive segments' scales."""
    return gtsam.BetweenFactorVector(scale_key(segment - 1), scale_key(segment), np.zeros(1),
                                     gtsam.noiseModel.Isotropic.Sigma(1, float(sigma)))
