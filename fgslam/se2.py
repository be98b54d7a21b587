"""SE(2) maths on plain arrays ``poses_xyt (..., 3) = [x, y, theta]``, vectorised and GTSAM-free.

Conventions match ``gtsam.Pose2``: ``compose(a, b) = a * b``; ``between(a, b) = a^-1 * b``
(expressed in the frame of ``a``); angles are wrapped to ``[-pi, pi)``. The tangent-space
``log``/``exp`` are those of GTSAM's Pose2 (``Pose2.Logmap`` / ``Pose2.Expmap``), so a covariance
in the tangent of ``a`` means the body frame of ``a``.
"""

from __future__ import annotations

import numpy as np

from fgslam.errors import InputError

__all__ = [
    "wrap",
    "wrap_scalar",
    "as_poses",
    "compose",
    "inverse",
    "between",
    "adjoint",
    "transform_points",
    "rotation",
    "to_matrix3",
    "to_matrix4",
    "from_matrix4",
    "exp",
    "log",
    "yaw_to_quat_xyzw",
    "quat_xyzw_to_yaw",
]


def wrap(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``."""
    return (np.asarray(angle, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def as_poses(poses_xyt: np.ndarray, name: str = "poses_xyt") -> np.ndarray:
    """Validate and return ``poses_xyt`` as a float array of shape ``(..., 3)``."""
    arr = np.asarray(poses_xyt, dtype=float)
    if arr.shape[-1:] != (3,):
        raise InputError(f"{name} must have shape (..., 3) = [x, y, theta], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains NaN or inf")
    return arr


def wrap_scalar(angle: float) -> float:
    """:func:`wrap` of one Python float (the same formula: Python's float ``%`` is numpy's remainder), for per-scan
    code where a numpy call per angle costs more than the arithmetic."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a * b`` for poses ``(..., 3)`` (broadcasting)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape == (3,) and b.shape == (3,):  # one pair (most calls): Python floats, the same operations
        a0, a1, a2 = a.tolist()
        b0, b1, b2 = b.tolist()
        c, s = float(np.cos(a2)), float(np.sin(a2))
        return np.array([a0 + c * b0 - s * b1, a1 + s * b0 + c * b1, wrap_scalar(a2 + b2)])
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    out = np.empty(np.broadcast_shapes(a.shape[:-1], b.shape[:-1]) + (3,))
    out[..., 0] = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    out[..., 1] = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    out[..., 2] = wrap(a[..., 2] + b[..., 2])
    return out


def inverse(a: np.ndarray) -> np.ndarray:
    """``a^-1`` for poses ``(..., 3)``."""
    a = np.asarray(a, dtype=float)
    if a.shape == (3,):
        a0, a1, a2 = a.tolist()
        c, s = float(np.cos(a2)), float(np.sin(a2))
        return np.array([-(c * a0 + s * a1), -(-s * a0 + c * a1), wrap_scalar(-a2)])
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    out = np.empty(a.shape)
    out[..., 0] = -(c * a[..., 0] + s * a[..., 1])
    out[..., 1] = -(-s * a[..., 0] + c * a[..., 1])
    out[..., 2] = wrap(-a[..., 2])
    return out


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^-1 * b``: pose of ``b`` in the frame of ``a`` (as ``gtsam.Pose2.between``)."""
    return compose(inverse(a), b)


def adjoint(pose_xyt: np.ndarray) -> np.ndarray:
    """Adjoint ``(3,3)`` (or ``(N,3,3)``) of SE(2) in the ``(x, y, θ)`` tangent: ``T exp(ξ) = exp(Ad_T ξ) T``
    (GTSAM's ``Pose2.AdjointMap``)."""
    p = np.asarray(pose_xyt, dtype=float)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    out = np.zeros(p.shape[:-1] + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = c, -s, p[..., 1]
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = s, c, -p[..., 0]
    out[..., 2, 2] = 1.0
    return out


def rotation(theta: np.ndarray | float) -> np.ndarray:
    """Rotation matrices ``(..., 2, 2)`` for angles ``theta (...)``."""
    theta = np.asarray(theta, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    out = np.empty(theta.shape + (2, 2))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    return out


def transform_points(pose_xyt: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
    """Map ``points_xy (N,2)`` from the frame of ``pose_xyt (3,)`` into its parent frame."""
    pose = np.asarray(pose_xyt, dtype=float)
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    out = np.empty_like(pts)
    out[:, 0] = pose[0] + c * pts[:, 0] - s * pts[:, 1]
    out[:, 1] = pose[1] + s * pts[:, 0] + c * pts[:, 1]
    return out


def to_matrix3(poses_xyt: np.ndarray) -> np.ndarray:
    """Homogeneous 3x3 matrices ``(..., 3, 3)``."""
    p = np.asarray(poses_xyt, dtype=float)
    m = np.zeros(p.shape[:-1] + (3, 3))
    m[..., :2, :2] = rotation(p[..., 2])
    m[..., 0, 2] = p[..., 0]
    m[..., 1, 2] = p[..., 1]
    m[..., 2, 2] = 1.0
    return m


def to_matrix4(poses_xyt: np.ndarray) -> np.ndarray:
    """SE(3) 4x4 matrices ``(..., 4, 4)`` with z = 0 and yaw-only rotation (the layout evo uses)."""
    p = np.asarray(poses_xyt, dtype=float)
    m = np.zeros(p.shape[:-1] + (4, 4))
    m[..., :2, :2] = rotation(p[..., 2])
    m[..., 2, 2] = 1.0
    m[..., 0, 3] = p[..., 0]
    m[..., 1, 3] = p[..., 1]
    m[..., 3, 3] = 1.0
    return m


def from_matrix4(matrices: np.ndarray) -> np.ndarray:
    """Project SE(3) 4x4 matrices ``(..., 4, 4)`` to ``poses_xyt (..., 3)`` (yaw from the rotation)."""
    m = np.asarray(matrices, dtype=float)
    if m.shape[-2:] != (4, 4):
        raise InputError(f"expected (..., 4, 4) matrices, got {m.shape}")
    theta = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([m[..., 0, 3], m[..., 1, 3], wrap(theta)], axis=-1)


def _v_matrix_coeffs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients ``(sin t / t, (1 - cos t) / t)`` with their small-angle limits."""
    small = np.abs(theta) < 1e-8
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
    # 1 - cos t cancels to 0 in floating point for |t| ~ 1e-8 (exp((0, 1, 1e-8)) lost its x = -5e-9):
    # 2 sin²(t/2) is the same number without the cancellation
    b = np.where(small, theta / 2.0 - theta**3 / 24.0, 2.0 * np.sin(t / 2.0) ** 2 / t)
    return a, b


def exp(xi: np.ndarray) -> np.ndarray:
    """Exponential map: tangent ``xi (..., 3) = [vx, vy, w]`` -> pose (GTSAM ``Pose2.Expmap``)."""
    xi = np.asarray(xi, dtype=float)
    a, b = _v_matrix_coeffs(xi[..., 2])
    x = a * xi[..., 0] - b * xi[..., 1]
    y = b * xi[..., 0] + a * xi[..., 1]
    return np.stack([x, y, wrap(xi[..., 2])], axis=-1)


def log(pose_xyt: np.ndarray) -> np.ndarray:
    """Logarithm map: pose -> tangent ``[vx, vy, w]`` (GTSAM ``Pose2.Logmap``)."""
    p = np.asarray(pose_xyt, dtype=float)
    w = wrap(p[..., 2])
    a, b = _v_matrix_coeffs(w)
    det = a * a + b * b
    vx = (a * p[..., 0] + b * p[..., 1]) / det
    vy = (-b * p[..., 0] + a * p[..., 1]) / det
    return np.stack([vx, vy, w], axis=-1)


def yaw_to_quat_xyzw(yaw: np.ndarray) -> np.ndarray:
    """Yaw-only unit quaternions ``(..., 4)`` in TUM order ``[qx, qy, qz, qw]``."""
    yaw = np.asarray(yaw, dtype=float)
    z = np.zeros_like(yaw)
    return np.stack([z, z, np.sin(yaw / 2.0), np.cos(yaw / 2.0)], axis=-1)


def quat_xyzw_to_yaw(quat_xyzw: np.ndarray) -> np.ndarray:
    """Yaw of quaternions ``(..., 4)`` in ``[qx, qy, qz, qw]`` order (roll/pitch are ignored)."""
    q = np.asarray(quat_xyzw, dtype=float)
    qx, qy, qz, qw = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
