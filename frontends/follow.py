"""Returns that move with the robot: a label-free test against the scans just before (:class:`FollowerFilter`).

A static scatterer seen from a robot that moved by ``T`` (robot frame of the older scan to the newer one) appears
at ``T⁻¹·p`` in the newer scan's robot frame; a return that *follows* the robot appears at the same robot-frame
place ``p`` in both. The far wall's specular echo (the foot of the perpendicular from the radar) is such a return,
and so is anything at a constant robot-relative geometry. Matched like a scatterer it pulls every scan-to-map
match back towards zero motion: the match under-states the motion along the track, where a tunnel gives little
else to hold on to (benchmarks/results/tunnel_drift.md: about half of the -1.5 % along-track bias of the
scan-to-submap factors on a simulated 200 m tunnel).

For each detection of a new scan and each of up to ``max_lags`` recent scans that moved the robot far enough for
the two hypotheses to be told apart for that detection (Mahalanobis distance between ``p`` and ``T·p`` at least
``2·gate_sigmas`` under the sum of the two detections' covariances), the filter asks: is there an older detection
within ``gate_sigmas`` of the *same robot-frame place* (a follow vote), or of the *world-consistent place* (a
static vote)? A detection with at least ``min_votes`` follow votes and more follow than static votes is flagged.
Only the detections and robot poses of the scans themselves are used (no labels, no map, no ground truth).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from fgslam import se2
from fgslam.errors import ConfigError, InputError

__all__ = ["FollowerConfig", "FollowerFilter", "follow_votes"]


@dataclass(frozen=True)
class FollowerConfig:
    """``gate_sigmas``: Mahalanobis radius of "the same detection" (2-D, under the sum of both covariances);
    ``max_lags``: older scans compared per new scan (spread evenly over the usable ones); ``history``: scans kept;
    ``min_shift_m``: lags whose robot displacement is below this are never used (a stop says nothing);
    ``min_votes``: follow votes needed to flag a detection."""

    enabled: bool = True
    gate_sigmas: float = 2.5
    max_lags: int = 8
    history: int = 60
    min_shift_m: float = 0.05
    min_votes: int = 2

    def __post_init__(self) -> None:
        ok = (np.isfinite(self.gate_sigmas) and self.gate_sigmas > 0 and np.isfinite(self.min_shift_m)
              and self.min_shift_m >= 0)
        ints = all(isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                   for v in (self.max_lags, self.history, self.min_votes))
        if not (ok and ints and self.max_lags >= 1 and self.history >= 1 and self.min_votes >= 1):
            raise ConfigError(
                "follower filter needs gate_sigmas > 0, min_shift_m >= 0 and integers max_lags, history, "
                f"min_votes >= 1, got {self}"
            )


def _mahalanobis2(d: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``dᵀ C⁻¹ d`` for ``d (...,2)``, ``C (...,2,2)`` (closed-form 2×2 inverse; singular C gives inf)."""
    a, b, dd = c[..., 0, 0], c[..., 0, 1], c[..., 1, 1]
    det = a * dd - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (dd * d[..., 0] ** 2 - 2 * b * d[..., 0] * d[..., 1] + a * d[..., 1] ** 2) / det
    return np.where(det > 0, q, np.inf)


def follow_votes(points_xy: np.ndarray, cov_xy: np.ndarray, old_points_xy: np.ndarray, old_cov_xy: np.ndarray,
                 rel_xyt: np.ndarray, gate_sigmas: float, in_view=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One lag: ``(informative (N,), follow (N,), static (N,))`` booleans for the new scan's robot-frame
    detections ``points_xy (N,2)`` / ``cov_xy (N,2,2)`` against an older scan's ``old_points_xy (M,2)`` /
    ``old_cov_xy (M,2,2)``; ``rel_xyt (3,)`` is the new robot pose in the older robot frame.

    ``informative``: the same-place and world-consistent hypotheses are at least ``2·gate_sigmas`` apart and, when
    ``in_view`` (a mask of robot-frame points ``(K,2) -> (K,)``) is given, a static scatterer at ``rel ⊕ p`` would
    have been in the older scan's field of view (else a point just entering the view has no static vote to give);
    ``follow`` / ``static``: an older detection lies within ``gate_sigmas`` of the same place / of ``rel ⊕ p``
    (both only where informative)."""
    n = len(points_xy)
    if n == 0 or len(old_points_xy) == 0:
        return np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
    R = se2.rotation(float(rel_xyt[2]))
    world = points_xy @ R.T + rel_xyt[:2]
    cov_w = R @ cov_xy @ R.T
    g2 = gate_sigmas**2
    informative = _mahalanobis2(world - points_xy, cov_xy + cov_w) >= 4.0 * g2
    if in_view is not None:
        informative &= np.asarray(in_view(world), dtype=bool)
    same = _mahalanobis2(points_xy[:, None, :] - old_points_xy[None, :, :], cov_xy[:, None] + old_cov_xy[None, :])
    stat = _mahalanobis2(world[:, None, :] - old_points_xy[None, :, :], cov_w[:, None] + old_cov_xy[None, :])
    follow = informative & (same.min(axis=1) < g2)
    static = informative & (stat.min(axis=1) < g2)
    return informative, follow, static


class FollowerFilter:
    """Online: :meth:`mask` once per scan, in order, with the scan's robot-frame detections and the robot's
    odometry (or any dead-reckoning) pose; returns the detections that move with the robot. Keeps the last
    ``history`` scans (points, covariances, pose). ``in_view``: the sensor's field of view as a mask of
    robot-frame points (see :func:`follow_votes`); None = everything is in view."""

    def __init__(self, config: FollowerConfig | None = None, in_view=None):
        self.config = cfg = config or FollowerConfig()
        if not isinstance(cfg, FollowerConfig):
            raise ConfigError(f"follower config must be a FollowerConfig, got {type(cfg).__name__}")
        self._in_view = in_view
        self._past: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=cfg.history)

    def mask(self, points_xy, cov_xy, pose_xyt) -> np.ndarray:
        """``(N,)`` True for the detections of this scan flagged as following the robot (all False when the
        filter is disabled or no older scan moved the robot far enough). ``points_xy (N,2)``, ``cov_xy (N,2,2)``
        robot frame; ``pose_xyt (3,)`` the robot's dead-reckoning pose at this scan."""
        pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        cov = np.asarray(cov_xy, dtype=float).reshape(-1, 2, 2)
        pose = np.asarray(pose_xyt, dtype=float).reshape(-1)
        if len(cov) != len(pts) or pose.shape != (3,):
            raise InputError(f"follower filter: {len(pts)} points need as many 2x2 covariances (got {len(cov)}) "
                             f"and one 3-number pose (got {pose.size})")
        if not (np.isfinite(pts).all() and np.isfinite(cov).all() and np.isfinite(pose).all()):
            raise InputError("follower filter: points, covariances and pose must be finite")
        cfg = self.config
        out = np.zeros(len(pts), dtype=bool)
        if not cfg.enabled:
            return out
        usable = [p for p in self._past if np.hypot(*(pose[:2] - p[2][:2])) >= cfg.min_shift_m]
        if usable and len(pts):
            pick = np.unique(np.linspace(0, len(usable) - 1, min(cfg.max_lags, len(usable))).round().astype(int))
            n_follow = np.zeros(len(pts), dtype=int)
            n_static = np.zeros(len(pts), dtype=int)
            for i in pick:
                old_pts, old_cov, old_pose = usable[i]
                _, f, s = follow_votes(pts, cov, old_pts, old_cov, se2.between(old_pose, pose), cfg.gate_sigmas,
                                       self._in_view)
                n_follow += f
                n_static += s
            out = (n_follow >= cfg.min_votes) & (n_follow > n_static)
        self._past.append((pts, cov, pose))
        return out
