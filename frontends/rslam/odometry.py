"""Odometer + gyrometer as a continuous motion source: poses at arbitrary times, relative motion between times."""

from __future__ import annotations

import numpy as np

from fgslam import se2
from fgslam.errors import InputError
from fgslam.types import Trajectory

__all__ = ["OdometrySource"]


class OdometrySource:
    """Dead-reckoning poses interpolated in time (linear in x, y and unwrapped yaw).

    With a gyro (``stamps (M,)``, ``yaw_rate (M,)`` rad/s) the heading comes from the integrated gyro instead of
    the odometry file's yaw (the seed's odometer measures translation, the gyrometer rotation). Times outside the
    recorded span raise an ``InputError`` naming the time.
    """

    def __init__(self, odometry: Trajectory, gyro: tuple[np.ndarray, np.ndarray] | None = None):
        self.stamps = np.asarray(odometry.stamps, dtype=float)
        p = np.asarray(odometry.poses_xyt, dtype=float)
        self.x, self.y = p[:, 0], p[:, 1]
        self.yaw = np.unwrap(p[:, 2])
        self.gyro_t = None
        if gyro is not None:
            gt, rate = (np.asarray(a, dtype=float) for a in gyro)
            if len(gt) < 2:
                raise InputError("gyro.csv needs at least two samples")
            self.gyro_t = gt
            self.gyro_yaw = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(gt))])
        self.t_min = self.stamps[0] if self.gyro_t is None else max(self.stamps[0], self.gyro_t[0])
        self.t_max = self.stamps[-1] if self.gyro_t is None else min(self.stamps[-1], self.gyro_t[-1])

    def poses_at(self, t: np.ndarray) -> np.ndarray:
        """Odometry-frame poses ``(N,3)`` at times ``t (N,)``."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        tol = 1e-6
        if np.any(t < self.t_min - tol) or np.any(t > self.t_max + tol):
            bad = t[(t < self.t_min - tol) | (t > self.t_max + tol)][0]
            raise InputError(f"time {bad:.6f} s is outside the odometry/gyro span [{self.t_min:.6f}, {self.t_max:.6f}]")
        x = np.interp(t, self.stamps, self.x)
        y = np.interp(t, self.stamps, self.y)
        if self.gyro_t is None:
            th = np.interp(t, self.stamps, self.yaw)
        else:
            th = np.interp(t, self.gyro_t, self.gyro_yaw)
        return np.stack([x, y, se2.wrap(th)], axis=-1)

    def relative(self, t_from: float, t_to: np.ndarray) -> np.ndarray:
        """Motion ``(N,3)`` from the pose at ``t_from`` to the poses at ``t_to``, in the frame of the first.

        With a gyro the translation is re-expressed with the gyro heading (the odometer's own yaw is ignored).
        """
        t_to = np.atleast_1d(np.asarray(t_to, dtype=float))
        if self.gyro_t is None:
            return se2.between(self.poses_at([t_from])[0], self.poses_at(t_to))
        # odometer translation in its own frame, rotated into the gyro heading at t_from
        p_odo = np.stack([np.interp(np.r_[t_from, t_to], self.stamps, a) for a in (self.x, self.y, self.yaw)], -1)
        rel_odo = se2.between(p_odo[0], p_odo[1:])
        th_g = np.interp(np.r_[t_from, t_to], self.gyro_t, self.gyro_yaw)
        return np.column_stack([rel_odo[:, :2], se2.wrap(th_g[1:] - th_g[0])])
