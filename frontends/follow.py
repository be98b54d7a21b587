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

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from fgslam import se2
from fgslam.errors import ConfigError, InputError

__all__ = ["FollowerConfig", "FollowerFilter", "RobotFieldOfView", "follow_votes"]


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


# The compiled vote counter (numba, cached on disk by fgslam._numba). It writes out, element by element, the float
# operations of the closed-form 2×2 Mahalanobis distance ``dᵀ C⁻¹ d`` (inf for a singular C) in the
# same order as the former numpy code (no fastmath: no reassociation, no fused multiply-add) and takes the
# minimum over the older detections as np.min does (a NaN wins). The new pose in each older frame (se2.compose of
# the stored inverse and the pose: the same operations, libm's cos / sin as numpy's, Python's float remainder as
# np.remainder), the rotated detections ``R p + t`` and covariances R C Rᵀ are plain products and sums here, where
# numpy's stacked matmul went through BLAS (which fuses a product and a sum, so their last bits may differ; a flag
# changes only when a distance lands exactly on a gate); tests/test_follow_speed.py checks the flags against the
# numpy code.
_VOTES = None


def _votes_kernel():
    global _VOTES
    if _VOTES is None:
        from fgslam._numba import numba

        @numba.njit(cache=True, nogil=True)
        def votes(pts, cov, inv, pose, compose, in_view, view, edges, band_range, old_pts, old_cov, starts, g2,
                  informative, follow, static):
            # lag l: the new pose in the older robot frame is inv[l] ⊕ pose (``compose``; else inv[l] is that pose)
            # the field of view: a mask ``in_view (L, N)`` computed beforehand, or (when ``view[0] > 0``) the
            # radar's own test evaluated here, only where the lag is informative: ``view`` = (1, mount x, y,
            # cos, sin of its yaw, half field of view deg), ``edges`` / ``band_range`` =
            # RadarSensorModel.range_bands (the same operations as RobotFieldOfView.__call__)
            own_view = view[0] > 0
            # per lag l (its older detections old_*[starts[l]:starts[l+1]]) and new detection i; the Mahalanobis
            # distance of d under C = [[a, b], [b, dd]] is (dd d0² − 2 b d0 d1 + a d1²) / det, inf when det <= 0
            # (written out three times: a compiled callee would defeat numba's on-disk cache)
            for l in range(inv.shape[0]):
                j0, j1 = starts[l], starts[l + 1]
                if j1 == j0:
                    continue
                if compose:  # se2.compose(inv[l], pose)
                    ci, si = np.cos(inv[l, 2]), np.sin(inv[l, 2])
                    t0 = inv[l, 0] + ci * pose[0] - si * pose[1]
                    t1 = inv[l, 1] + si * pose[0] + ci * pose[1]
                    th = (inv[l, 2] + pose[2] + np.pi) % (2.0 * np.pi) - np.pi
                else:
                    t0, t1, th = inv[l, 0], inv[l, 1], inv[l, 2]
                c, s = np.cos(th), np.sin(th)
                for i in range(pts.shape[0]):
                    p0, p1 = pts[i, 0], pts[i, 1]
                    w0, w1 = t0 + (c * p0 - s * p1), t1 + (s * p0 + c * p1)  # R p + t
                    a, b, dd = cov[i, 0, 0], cov[i, 0, 1], cov[i, 1, 1]
                    # cov_w = R C Rᵀ with R = [[c, −s], [s, c]], as (R C) Rᵀ in plain products and sums
                    r00, r01 = c * cov[i, 0, 0] - s * cov[i, 1, 0], c * cov[i, 0, 1] - s * cov[i, 1, 1]
                    r10, r11 = s * cov[i, 0, 0] + c * cov[i, 1, 0], s * cov[i, 0, 1] + c * cov[i, 1, 1]
                    wa, wb, wd = r00 * c - r01 * s, r00 * s + r01 * c, r10 * s + r11 * c
                    d0, d1, ca, cb, cd = w0 - p0, w1 - p1, a + wa, b + wb, dd + wd
                    det = ca * cd - cb * cb
                    q = (cd * (d0 * d0) - 2 * cb * d0 * d1 + ca * (d1 * d1)) / det if det > 0 else np.inf
                    if not q >= 4.0 * g2:
                        continue
                    if own_view:
                        e0, e1 = w0 - view[1], w1 - view[2]
                        x, y = view[3] * e0 + view[4] * e1, -view[4] * e0 + view[3] * e1
                        rng, deg = np.hypot(x, y), np.abs(np.degrees(np.arctan2(y, x)))
                        band = 0  # np.searchsorted(edges, deg) (side 'left'; deg is finite)
                        while band < edges.shape[0] and edges[band] < deg:
                            band += 1
                        reach = band_range[band] if deg <= view[5] else 0.0
                        if not (rng > 0 and rng <= reach):
                            continue
                    elif not in_view[l, i]:
                        continue
                    informative[l, i] = True
                    # min over the older detections < g2, as np.min: a NaN makes the minimum NaN (not below)
                    best_f, best_s, nan_f, nan_s = np.inf, np.inf, False, False
                    for j in range(j0, j1):
                        o0, o1 = old_pts[j, 0], old_pts[j, 1]
                        oa, ob, od = old_cov[j, 0, 0], old_cov[j, 0, 1], old_cov[j, 1, 1]
                        d0, d1, ca, cb, cd = p0 - o0, p1 - o1, a + oa, b + ob, dd + od
                        det = ca * cd - cb * cb
                        q = (cd * (d0 * d0) - 2 * cb * d0 * d1 + ca * (d1 * d1)) / det if det > 0 else np.inf
                        nan_f |= q != q
                        best_f = min(best_f, q)
                        d0, d1, ca, cb, cd = w0 - o0, w1 - o1, wa + oa, wb + ob, wd + od
                        det = ca * cd - cb * cb
                        q = (cd * (d0 * d0) - 2 * cb * d0 * d1 + ca * (d1 * d1)) / det if det > 0 else np.inf
                        nan_s |= q != q
                        best_s = min(best_s, q)
                    follow[l, i] = (not nan_f) and best_f < g2
                    static[l, i] = (not nan_s) and best_s < g2

        _VOTES = votes
    return _VOTES


@dataclass(frozen=True, eq=False)
class RobotFieldOfView:
    """A radar's field of view and range limits as a mask of robot-frame points ``(K,2) -> (K,)`` (the sensor at
    ``mount_xyt`` in the robot frame; :meth:`RadarSensorModel.in_view` of the points' sensor-frame range and
    azimuth). :class:`FollowerFilter` evaluates it inside its compiled vote counter, only for the detections whose
    lag is informative; calling it gives the same mask in numpy. Build it with :meth:`of`."""

    params: np.ndarray  # (1, mount x, mount y, cos yaw, sin yaw, half field of view deg), the kernel's ``view``
    edges: np.ndarray  # band edges [0, upper_1, ...] deg
    band_range: np.ndarray  # range of each interval of np.searchsorted(edges, deg)
    sensor: object  # the RadarSensorModel

    @classmethod
    def of(cls, sensor, mount_xyt) -> "RobotFieldOfView | None":
        """The view of ``sensor`` (a :class:`~frontends.sensor.RadarSensorModel`) mounted at ``mount_xyt (3,)``;
        None when its range bands are not a lookup table (uppers not increasing: the caller keeps a callable)."""
        bands = sensor.range_bands
        if bands is None:
            return None
        m = np.asarray(mount_xyt, dtype=float).reshape(3)
        # math.cos / math.sin of the yaw as the former per-call code; the sensor's fov_deg / 2.0 as max_range_at
        params = np.array([1.0, m[0], m[1], math.cos(m[2]), math.sin(m[2]), sensor.fov_deg / 2.0])
        return cls(params, np.ascontiguousarray(bands[0], dtype=float), np.ascontiguousarray(bands[1], dtype=float),
                   sensor)

    def __call__(self, points_xy: np.ndarray) -> np.ndarray:
        _, mx, my, c, s, _ = self.params.tolist()
        d0, d1 = points_xy[:, 0] - mx, points_xy[:, 1] - my
        x, y = c * d0 + s * d1, -s * d0 + c * d1
        return self.sensor.in_view(np.hypot(x, y), np.arctan2(y, x))


_NO_VIEW = (np.zeros((0, 0), dtype=bool), np.zeros(6), np.zeros(1), np.zeros(1))  # in_view, view, edges, range
_ORIGIN = np.zeros(3)
_SUM = np.add.reduce


def _lag_votes(points_xy, cov_xy, old, inv_xyt, pose_xyt, gate_sigmas, in_view):
    """``(informative, follow, static)``, each ``(L, N)``, of the new detections against ``old`` = L older scans'
    ``(points (M_l,2), cov (M_l,2,2), M_l)``; the new pose in each older robot frame is ``inv_xyt[l] ⊕ pose_xyt``
    (``inv_xyt (L,3)``: the older poses' inverses), or ``inv_xyt`` itself when ``pose_xyt`` is None."""
    n, n_lag = len(points_xy), len(old)
    out = np.zeros((3, n_lag, n), dtype=bool)
    if n == 0 or n_lag == 0:
        return out[0], out[1], out[2]
    if isinstance(in_view, RobotFieldOfView):  # evaluated in the kernel, where needed
        view = (_NO_VIEW[0], in_view.params, in_view.edges, in_view.band_range)
    elif in_view is None:
        view = (np.ones((n_lag, n), dtype=bool),) + _NO_VIEW[1:]
    else:  # elementwise, so one call for all lags gives the same mask
        rel = inv_xyt if pose_xyt is None else se2.compose(inv_xyt, pose_xyt)
        c, s = np.cos(rel[:, 2])[:, None], np.sin(rel[:, 2])[:, None]
        x, y = points_xy[:, 0], points_xy[:, 1]
        world = np.stack([rel[:, None, 0] + (c * x - s * y), rel[:, None, 1] + (s * x + c * y)], axis=-1)
        view = (np.asarray(in_view(world.reshape(-1, 2)), dtype=bool).reshape(n_lag, n),) + _NO_VIEW[1:]
    starts = [0]
    for _, _, m in old:
        starts.append(starts[-1] + m)
    if starts[-1]:
        old_pts = np.concatenate([p for p, _, _ in old])
        old_cov = np.concatenate([cv for _, cv, _ in old])
    else:
        old_pts, old_cov = np.zeros((0, 2)), np.zeros((0, 2, 2))
    _votes_kernel()(points_xy, cov_xy, inv_xyt, _ORIGIN if pose_xyt is None else pose_xyt, pose_xyt is not None,
                    *view, old_pts, old_cov, np.array(starts, dtype=np.int64), float(gate_sigmas) ** 2,
                    out[0], out[1], out[2])
    return out[0], out[1], out[2]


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
    pts = np.ascontiguousarray(points_xy, dtype=float).reshape(-1, 2)
    cov = np.ascontiguousarray(cov_xy, dtype=float).reshape(-1, 2, 2)
    old_pts = np.ascontiguousarray(old_points_xy, dtype=float).reshape(-1, 2)
    old = [(old_pts, np.ascontiguousarray(old_cov_xy, dtype=float).reshape(-1, 2, 2), len(old_pts))]
    rel = np.asarray(rel_xyt, dtype=float).reshape(1, 3)
    informative, follow, static = _lag_votes(pts, cov, old, rel, None, gate_sigmas, in_view)
    return informative[0], follow[0], static[0]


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
        self._past: deque[tuple[np.ndarray, np.ndarray, int]] = deque(maxlen=cfg.history)  # points, covariances, N
        # the poses of self._past (oldest first, rows 0..len-1) and their inverses (between = inverse ⊕ pose, the
        # inverse computed once per scan instead of once per lag)
        self._poses = np.empty((cfg.history, 3))
        self._inverses = np.empty((cfg.history, 3))
        self._picks: dict[int, np.ndarray] = {}

    def mask(self, points_xy, cov_xy, pose_xyt) -> np.ndarray:
        """``(N,)`` True for the detections of this scan flagged as following the robot (all False when the
        filter is disabled or no older scan moved the robot far enough). ``points_xy (N,2)``, ``cov_xy (N,2,2)``
        robot frame; ``pose_xyt (3,)`` the robot's dead-reckoning pose at this scan."""
        pts = np.ascontiguousarray(points_xy, dtype=float).reshape(-1, 2)
        cov = np.ascontiguousarray(cov_xy, dtype=float).reshape(-1, 2, 2)
        pose = np.array(pose_xyt, dtype=float).reshape(-1)  # a copy: kept in the history
        if len(cov) != len(pts) or pose.shape != (3,):
            raise InputError(f"follower filter: {len(pts)} points need as many 2x2 covariances (got {len(cov)}) "
                             f"and one 3-number pose (got {pose.size})")
        # a finite total means every value is finite (a NaN or inf makes it NaN or inf); only a non-finite total
        # (a bad value, or an overflow of finite ones) takes the element-wise test
        total = float(_SUM(pts, axis=None)) + float(_SUM(cov, axis=None)) + float(_SUM(pose))
        if not abs(total) < np.inf and not (np.isfinite(pts).all() and np.isfinite(cov).all()
                                            and np.isfinite(pose).all()):
            raise InputError("follower filter: points, covariances and pose must be finite")
        cfg = self.config
        if not cfg.enabled:
            return np.zeros(len(pts), dtype=bool)
        out = None
        n_past = len(self._past)
        if n_past and len(pts):
            poses = self._poses[:n_past]
            usable = np.flatnonzero(np.hypot(pose[0] - poses[:, 0], pose[1] - poses[:, 1]) >= cfg.min_shift_m)
            if len(usable):
                pick = self._picks.get(len(usable))
                if pick is None:  # the lags spread over the usable ones depend only on how many there are
                    pick = np.unique(np.linspace(0, len(usable) - 1, min(cfg.max_lags, len(usable))).round().astype(int))
                    self._picks[len(usable)] = pick
                lags = usable[pick]
                past = self._past
                old = [past[i] for i in lags]
                # the new pose in each older frame (se2.between = stored inverse ⊕ pose) inside the kernel
                _, f, s = _lag_votes(pts, cov, old, self._inverses[lags], pose, cfg.gate_sigmas, self._in_view)
                n_follow = f.sum(axis=0)
                out = (n_follow >= cfg.min_votes) & (n_follow > s.sum(axis=0))
        inv = se2.inverse(pose)
        if n_past == cfg.history:
            self._poses[:-1] = self._poses[1:]
            self._poses[-1] = pose
            self._inverses[:-1] = self._inverses[1:]
            self._inverses[-1] = inv
        else:
            self._poses[n_past] = pose
            self._inverses[n_past] = inv
        self._past.append((pts, cov, len(pts)))
        return np.zeros(len(pts), dtype=bool) if out is None else out
