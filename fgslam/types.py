"""Frozen value types shared by the backend, the front-ends and I/O (numpy arrays inside, layout in the name)."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from fgslam import se2
from fgslam.config import check_mapping
from fgslam.errors import InputError

__all__ = ["Trajectory", "Rail", "RobustKernel", "Robust", "validate_covariance"]


def validate_covariance(cov: np.ndarray, dim: int = 3, name: str = "covariance") -> np.ndarray:
    """Return ``cov`` as a float ``(dim, dim)`` array after checking it is finite, symmetric and positive definite.

    Raises ``InputError`` with one line naming the problem otherwise.
    """
    arr = np.asarray(cov, dtype=float)
    if arr.shape != (dim, dim):
        raise InputError(f"{name} must be {dim}x{dim}, got shape {arr.shape}")
    # hot path (one call per factor): plain reductions instead of np.allclose
    if not np.isfinite(arr).all():
        raise InputError(f"{name} is not finite: {arr.tolist()}")
    asym = float(np.abs(arr - arr.T).max())
    if asym > 1e-9 * float(np.abs(arr).max()) + 1e-300:
        raise InputError(f"{name} is not symmetric: {arr.tolist()}")
    arr = 0.5 * (arr + arr.T)
    try:
        np.linalg.cholesky(arr)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(arr)
        raise InputError(f"{name} is not positive definite (eigenvalues {eig.tolist()})") from None
    return arr


@dataclass(frozen=True)
class Trajectory:
    """A 2D trajectory: ``stamps (N,)`` seconds, strictly increasing, and ``poses_xyt (N,3)``."""

    stamps: np.ndarray
    poses_xyt: np.ndarray

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps, dtype=float).reshape(-1)
        poses = np.asarray(self.poses_xyt, dtype=float)
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise InputError(f"poses_xyt must be (N,3), got {poses.shape}")
        if len(stamps) != len(poses):
            raise InputError(f"{len(stamps)} stamps but {len(poses)} poses")
        if not (np.all(np.isfinite(stamps)) and np.all(np.isfinite(poses))):
            raise InputError("trajectory contains NaN or inf")
        if len(stamps) > 1 and np.any(np.diff(stamps) <= 0):
            k = int(np.argmax(np.diff(stamps) <= 0)) + 1
            raise InputError(f"trajectory stamps must be strictly increasing (pose {k}: {stamps[k]!r})")
        stamps.setflags(write=False)
        poses = poses.copy()
        poses[:, 2] = se2.wrap(poses[:, 2])
        poses.setflags(write=False)
        object.__setattr__(self, "stamps", stamps)
        object.__setattr__(self, "poses_xyt", poses)

    def __len__(self) -> int:
        return len(self.stamps)

    @property
    def positions_xy(self) -> np.ndarray:
        """``(N,2)`` positions."""
        return self.poses_xyt[:, :2]

    def path_length(self) -> float:
        """Travelled distance in metres."""
        if len(self) < 2:
            return 0.0
        return float(np.sum(np.linalg.norm(np.diff(self.positions_xy, axis=0), axis=1)))


@dataclass(frozen=True)
class Rail:
    """A straight track through ``point_xy (2,)`` with direction ``direction`` (rad), world frame.

    ``lateral_sigma`` (m) is how far the robot may sway off the line, ``heading_sigma`` (rad) how far its
    heading may deviate from ``direction``. Used by the rail-prior factor (DESIGN.md §4).
    """

    point_xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    direction: float = 0.0
    lateral_sigma: float = 0.02
    heading_sigma: float = 0.006

    def __post_init__(self) -> None:
        p = np.asarray(self.point_xy, dtype=float).reshape(-1)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise InputError(f"rail point must be two finite numbers, got {self.point_xy!r}")
        for name in ("direction", "lateral_sigma", "heading_sigma"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v):
                raise InputError(f"rail {name} must be a finite number, got {v!r}")
        if self.lateral_sigma <= 0 or self.heading_sigma <= 0:
            raise InputError(
                f"rail sigmas must be positive, got lateral_sigma={self.lateral_sigma}, "
                f"heading_sigma={self.heading_sigma}"
            )
        p.setflags(write=False)
        object.__setattr__(self, "point_xy", p)
        object.__setattr__(self, "direction", float(self.direction))
        object.__setattr__(self, "lateral_sigma", float(self.lateral_sigma))
        object.__setattr__(self, "heading_sigma", float(self.heading_sigma))

    @property
    def normal_xy(self) -> np.ndarray:
        """Unit normal ``n = (-sin phi, cos phi)`` (left of the direction)."""
        return np.array([-np.sin(self.direction), np.cos(self.direction)])

    def residual(self, poses_xyt: np.ndarray) -> np.ndarray:
        """Unwhitened rail residuals ``(..., 2) = [n . (t - p0), wrap(theta - phi)]``."""
        p = np.asarray(poses_xyt, dtype=float)
        lat = (p[..., :2] - self.point_xy) @ self.normal_xy
        return np.stack([lat, se2.wrap(p[..., 2] - self.direction)], axis=-1)

    @classmethod
    def from_mapping(cls, data: dict, source: object = "rail") -> "Rail":
        """Build from the ``rail:`` block of a radar log's meta.yaml."""
        check_mapping(data, {"point", "direction", "lateral_sigma", "heading_sigma"}, "rail", source)
        try:
            return cls(
                point_xy=np.asarray(data.get("point", [0.0, 0.0]), dtype=float),
                direction=float(data.get("direction", 0.0)),
                lateral_sigma=float(data.get("lateral_sigma", 0.02)),
                heading_sigma=float(data.get("heading_sigma", 0.006)),
            )
        except (TypeError, ValueError) as exc:
            raise InputError(f"rail: {exc}", path=source) from None

    def to_mapping(self) -> dict:
        return {
            "point": [float(v) for v in self.point_xy],
            "direction": self.direction,
            "lateral_sigma": self.lateral_sigma,
            "heading_sigma": self.heading_sigma,
        }


class RobustKernel(enum.Enum):
    """M-estimator wrapped around a Gaussian noise model (loop closures)."""

    NONE = "none"
    HUBER = "huber"
    CAUCHY = "cauchy"


@dataclass(frozen=True)
class Robust:
    """A robust kernel and its threshold ``k`` in whitened units (sigmas)."""

    kernel: RobustKernel = RobustKernel.NONE
    k: float = 1.345

    def __post_init__(self) -> None:
        if not isinstance(self.kernel, RobustKernel):
            try:
                object.__setattr__(self, "kernel", RobustKernel(self.kernel))
            except ValueError:
                allowed = [e.value for e in RobustKernel]
                raise InputError(f"unknown robust kernel {self.kernel!r} (allowed: {allowed})") from None
        if not (np.isfinite(self.k) and self.k > 0):
            raise InputError(f"robust kernel threshold must be positive and finite, got {self.k}")
