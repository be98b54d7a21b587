"""Odometer + gyrometer as a continuous motion source: poses at arbitrary times, relative motion between times.

Samples can arrive in pieces (:meth:`OdometrySource.add_odometry`, :meth:`OdometrySource.add_gyro`, as an online
caller receives them) and old ones can be forgotten (:meth:`OdometrySource.forget_before`); the interpolated values
are the same, bit for bit, as with every sample given at once: the yaw is unwrapped and the gyro integrated
sequentially, continuing from the last sample kept.
"""

from __future__ import annotations

import numpy as np

from fgslam import se2
from fgslam.errors import InputError
from fgslam.types import Trajectory

__all__ = ["OdometrySource"]


def _samples(what: str, stamps, values, width: int, last: float | None) -> tuple[np.ndarray, np.ndarray]:
    """``stamps (M,)`` and ``values (M,width)`` (``(M,)`` for width 1) as float arrays, finite, stamps increasing
    after ``last``; otherwise an ``InputError`` naming the sample."""
    try:
        t = np.atleast_1d(np.asarray(stamps, dtype=float))
        v = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{what}: stamps and values must be numeric ({exc})") from None
    if width > 1 and v.shape == (width,) and t.shape == (1,):
        v = v[None, :]
    want = (len(t), width) if width > 1 else (len(t),)
    if t.ndim != 1 or v.shape != want:
        raise InputError(f"{what}: stamps (M,) and values {want} expected, got {t.shape} and {v.shape}")
    bad = ~(np.isfinite(t) & np.isfinite(v.reshape(len(t), -1)).all(axis=1))
    if bad.any():
        raise InputError(f"{what}: sample {int(np.argmax(bad))} is not finite")
    tt = t if last is None else np.r_[last, t]
    if len(tt) > 1 and np.any(np.diff(tt) <= 0):
        j = int(np.argmax(np.diff(tt) <= 0))
        raise InputError(f"{what}: stamps must increase ({tt[j + 1]:.6f} s after {tt[j]:.6f} s)")
    return t, v


class OdometrySource:
    """Dead-reckoning poses interpolated in time (linear in x, y and unwrapped yaw).

    With a gyro (``stamps (M,)``, ``yaw_rate (M,)`` rad/s) the heading comes from the integrated gyro instead of
    the odometry file's yaw (the seed's odometer measures translation, the gyrometer rotation). Times outside the
    span of the samples held raise an ``InputError`` naming the time.
    """

    def __init__(self, odometry: Trajectory | None = None, gyro: tuple[np.ndarray, np.ndarray] | None = None):
        self.stamps = np.zeros(0)
        self.x = np.zeros(0)
        self.y = np.zeros(0)
        self.yaw = np.zeros(0)  # unwrapped
        self._yaw_raw_last = 0.0
        self._yaw_fix_last = 0.0  # the cumulative unwrap correction at the last sample
        self.gyro_t: np.ndarray | None = None
        self.gyro_yaw = np.zeros(0)
        self._gyro_rate_last = 0.0
        if odometry is not None:
            self.add_odometry(odometry.stamps, odometry.poses_xyt)
        if gyro is not None:
            gt, rate = (np.asarray(a, dtype=float) for a in gyro)
            if len(gt) < 2:
                raise InputError("gyro.csv needs at least two samples")
            self.add_gyro(gt, rate)

    @property
    def has_gyro(self) -> bool:
        return self.gyro_t is not None

    @property
    def t_min(self) -> float:
        t = self.stamps[0] if len(self.stamps) else np.inf
        return t if self.gyro_t is None else max(t, self.gyro_t[0])

    @property
    def t_max(self) -> float:
        t = self.stamps[-1] if len(self.stamps) else -np.inf
        return t if self.gyro_t is None else min(t, self.gyro_t[-1])

    def add_odometry(self, stamps: np.ndarray, poses_xyt: np.ndarray) -> None:
        """Append odometer samples ``stamps (M,)`` s, ``poses_xyt (M,3)`` (later than every sample held)."""
        t, p = _samples("odometry", stamps, poses_xyt, 3, self.stamps[-1] if len(self.stamps) else None)
        if not len(t):
            return
        # np.unwrap continued from the last sample: the same corrections, accumulated in the same order
        first = not len(self.stamps)
        raw = p[:, 2] if first else np.r_[self._yaw_raw_last, p[:, 2]]
        dd = np.diff(raw)
        ddmod = np.mod(dd + np.pi, 2 * np.pi) - np.pi
        np.copyto(ddmod, np.pi, where=(ddmod == -np.pi) & (dd > 0))
        fix = ddmod - dd
        np.copyto(fix, 0, where=np.abs(dd) < np.pi)
        if first:
            correction = np.r_[0.0, np.cumsum(fix)]
        else:
            correction = np.cumsum(np.r_[self._yaw_fix_last, fix])[1:]
        yaw = p[:, 2] + correction
        if first:
            yaw[0] = p[0, 2]
        self._yaw_raw_last = float(p[-1, 2])
        self._yaw_fix_last = float(correction[-1])
        self.stamps = np.r_[self.stamps, t]
        self.x = np.r_[self.x, p[:, 0]]
        self.y = np.r_[self.y, p[:, 1]]
        self.yaw = np.r_[self.yaw, yaw]

    def add_gyro(self, stamps: np.ndarray, yaw_rate: np.ndarray) -> None:
        """Append gyro samples ``stamps (M,)`` s, ``yaw_rate (M,)`` rad/s (later than every sample held)."""
        t, r = _samples("gyro", stamps, yaw_rate, 1, self.gyro_t[-1] if self.gyro_t is not None else None)
        if not len(t):
            return
        if self.gyro_t is None:
            inc = 0.5 * (r[1:] + r[:-1]) * np.diff(t)
            yaw = np.concatenate([[0.0], np.cumsum(inc)])
            self.gyro_t = t
        else:
            te, re = np.r_[self.gyro_t[-1], t], np.r_[self._gyro_rate_last, r]
            inc = 0.5 * (re[1:] + re[:-1]) * np.diff(te)
            yaw = np.cumsum(np.r_[self.gyro_yaw[-1], inc])[1:]
            self.gyro_t = np.r_[self.gyro_t, t]
        self._gyro_rate_last = float(r[-1])
        self.gyro_yaw = np.r_[self.gyro_yaw, yaw]

    def forget_before(self, t: float) -> None:
        """Drop the samples no later query needs: those before the last sample at or before ``t``."""
        i = max(int(np.searchsorted(self.stamps, t, side="right")) - 1, 0)
        self.stamps, self.x, self.y, self.yaw = self.stamps[i:], self.x[i:], self.y[i:], self.yaw[i:]
        if self.gyro_t is not None:
            j = max(int(np.searchsorted(self.gyro_t, t, side="right")) - 1, 0)
            self.gyro_t, self.gyro_yaw = self.gyro_t[j:], self.gyro_yaw[j:]

    def _check_span(self, t: np.ndarray) -> None:
        tol = 1e-6
        lo, hi = self.t_min, self.t_max
        bad = (t < lo - tol) | (t > hi + tol)
        if np.any(bad):
            raise InputError(f"time {t[bad][0]:.6f} s is outside the odometry/gyro span [{lo:.6f}, {hi:.6f}]")

    def odometer_poses_at(self, t: np.ndarray) -> np.ndarray:
        """Poses ``(N,3)`` at times ``t (N,)`` with the odometer's own heading (the odometry file's frame)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        self._check_span(t)
        return np.stack([np.interp(t, self.stamps, self.x), np.interp(t, self.stamps, self.y),
                         se2.wrap(np.interp(t, self.stamps, self.yaw))], axis=-1)

    def poses_at(self, t: np.ndarray) -> np.ndarray:
        """Odometry-frame poses ``(N,3)`` at times ``t (N,)`` (heading from the gyro when there is one)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        self._check_span(t)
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
        self._check_span(np.r_[t_from, t_to])
        # odometer translation in its own frame, rotated into the gyro heading at t_from
        p_odo = np.stack([np.interp(np.r_[t_from, t_to], self.stamps, a) for a in (self.x, self.y, self.yaw)], -1)
        rel_odo = se2.between(p_odo[0], p_odo[1:])
        th_g = np.interp(np.r_[t_from, t_to], self.gyro_t, self.gyro_yaw)
        return np.column_stack([rel_odo[:, :2], se2.wrap(th_g[1:] - th_g[0])])
