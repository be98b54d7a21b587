"""A 2D scan for the matchers: points in the sensor/robot frame with per-point weights and optional covariances."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgslam import se2
from fgslam.errors import InputError
from frontends.sensor import RadarSensorModel

__all__ = ["Scan"]


@dataclass(frozen=True)
class Scan:
    """Points of one scan in the robot frame (the frame whose pose the matcher estimates).

    - ``points_xy (N,2)``: metres, robot frame (for radar: detections already moved through the sensor mount).
    - ``weights (N,)``: per-point weight in ``[0, 1]`` (1 = plain CSM; STMR revision lowers it; 0 = ignored).
    - ``cov_xy (N,2,2)`` or ``None``: per-point Cartesian covariance in the same frame (radar: from
      ``RadarSensorModel.point_covariances`` rotated by the mount); used when the scan becomes a reference
      (lookup table / submap).
    - ``stamp``: optional time (s).

    At least two finite points are required; anything else raises ``InputError``.
    """

    points_xy: np.ndarray
    weights: np.ndarray | None = None
    cov_xy: np.ndarray | None = None
    stamp: float | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_xy, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise InputError(f"scan points_xy must have shape (N, 2), got {pts.shape}")
        n = len(pts)
        if n < 2:
            raise InputError(f"scan has {n} point(s); matching needs at least 2")
        bad = ~np.all(np.isfinite(pts), axis=1)
        if bad.any():
            raise InputError(f"scan points_xy row {int(np.flatnonzero(bad)[0])} is NaN or inf")
        if self.weights is None:
            w = np.ones(n)
        else:
            w = np.asarray(self.weights, dtype=float).reshape(-1)
            if w.shape != (n,):
                raise InputError(f"scan weights must have shape ({n},), got {w.shape}")
            badw = ~np.isfinite(w) | (w < 0) | (w > 1)
            if badw.any():
                i = int(np.flatnonzero(badw)[0])
                raise InputError(f"scan weights[{i}] = {w[i]} is not in [0, 1]")
        cov = None
        if self.cov_xy is not None:
            cov = np.asarray(self.cov_xy, dtype=float)
            if cov.shape != (n, 2, 2):
                raise InputError(f"scan cov_xy must have shape ({n}, 2, 2), got {cov.shape}")
            if not np.all(np.isfinite(cov)):
                raise InputError("scan cov_xy contains NaN or inf")
            cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
            det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2
            badc = (cov[:, 0, 0] <= 0) | (det <= 0)
            if badc.any():
                raise InputError(f"scan cov_xy[{int(np.flatnonzero(badc)[0])}] is not positive definite")
            cov.setflags(write=False)
        if self.stamp is not None and not np.isfinite(self.stamp):
            raise InputError(f"scan stamp must be finite, got {self.stamp}")
        pts = pts.copy()
        pts.setflags(write=False)
        w = w.copy()
        w.setflags(write=False)
        object.__setattr__(self, "points_xy", pts)
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "cov_xy", cov)

    def __len__(self) -> int:
        return len(self.points_xy)

    @classmethod
    def from_polar(
        cls,
        ranges: np.ndarray,
        azimuths: np.ndarray,
        sensor_model: RadarSensorModel,
        mount_xyt: np.ndarray | None = None,
        weights: np.ndarray | None = None,
        stamp: float | None = None,
    ) -> "Scan":
        """Radar detections ``(range m, azimuth rad, sensor frame)`` -> robot-frame scan with sensor covariances.

        ``mount_xyt`` is the sensor pose in the robot frame (default identity). Covariances come from
        ``sensor_model.point_covariances`` and are rotated by the mount yaw.
        """
        r = np.asarray(ranges, dtype=float).reshape(-1)
        a = np.asarray(azimuths, dtype=float).reshape(-1)
        if r.shape != a.shape:
            raise InputError(f"ranges and azimuths differ in length: {r.shape[0]} vs {a.shape[0]}")
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(a))):
            raise InputError("ranges or azimuths contain NaN or inf")
        pts = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        cov = sensor_model.point_covariances(r, a)
        if mount_xyt is not None:
            mount = se2.as_poses(mount_xyt, "mount_xyt").reshape(3)
            pts = se2.transform_points(mount, pts)
            rot = se2.rotation(mount[2])
            cov = rot @ cov @ rot.T
        return cls(pts, weights=weights, cov_xy=cov, stamp=stamp)

    def transformed(self, pose_xyt: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``(points_xy, cov_xy)`` of this scan moved into the parent frame of ``pose_xyt``."""
        pose = se2.as_poses(pose_xyt, "pose_xyt").reshape(3)
        pts = se2.transform_points(pose, self.points_xy)
        cov = None
        if self.cov_xy is not None:
            rot = se2.rotation(pose[2])
            cov = rot @ self.cov_xy @ rot.T
        return pts, cov
