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


# The compiled vote counter (numba, cached on disk by fgslam._numba), one call per scan. It writes out, element by
# element, the float operations of the closed-form 2×2 Mahalanobis distance ``dᵀ C⁻¹ d`` (inf for a singular C) in
# the same order as the former numpy code (no fastmath: no reassociation, no fused multiply-add) and takes the
# minimum over the older detections as np.min does (a NaN wins). The new pose in each older frame (se2.compose of
# the stored inverse and the pose: the same operations, libm's cos / sin as numpy's, Python's float remainder as
# np.remainder), the rotated detections ``R p + t`` and covariances R C Rᵀ are plain products and sums here, where
# numpy's stacked matmul went through BLAS (which fuses a product and a sum, so their last bits may differ; a flag
# changes only when a distance lands exactly on a gate); tests/test_follow_speed.py checks the flags against the
# numpy code. With ``store`` (FollowerFilter.mask) the same call also does the filter's bookkeeping that was numpy
# calls around it: the finiteness test of the inputs, the usable lags (np.hypot of the shifts, libm's hypot as
# numpy's) and their spread (a table made by numpy at construction), the vote counts and the flags, and the
# history update (se2.inverse of the pose with the same operations; the detections copied into a flat buffer).
_VOTES = None


def _votes_kernel():
    global _VOTES
    if _VOTES is None:
        from fgslam._numba import numba

        @numba.njit(cache=True, nogil=True)
        def votes(pts, cov, pose, compose, poses, inv, lo, hi, n_past, lags, n_lags, min_shift, picks, n_picks,
                  in_view, view, edges, band_range, old_pts, old_cov, g2, informative, follow, static,
                  store, end, min_votes, out):
            # lag l is history row lags[l] (its older detections old_*[lo[row]:hi[row]]); the new pose in that
            # older robot frame is inv[row] ⊕ pose (``compose``; else inv[row] is that pose). n_lags < 0: the
            # rows are chosen here (the usable ones, at least min_shift away, spread as picks[u, :n_picks[u]]).
            # the field of view: a mask ``in_view (L, N)`` computed beforehand, or (when ``view[0] > 0``) the
            # radar's own test evaluated here, only where the lag is informative: ``view`` = (1, mount x, y,
            # cos, sin of its yaw, half field of view deg), ``edges`` / ``band_range`` =
            # RadarSensorModel.range_bands (the same operations as RobotFieldOfView.__call__).
            # ``store``: return -1 (and change nothing) for a non-finite input, else flag ``out`` and append the
            # scan to the history (rows of poses / inv / lo / hi, its detections at old_*[end:end+N]); returns
            # the number of lags used.
            n = pts.shape[0]
            if store:
                for i in range(n):
                    if not (np.isfinite(pts[i, 0]) and np.isfinite(pts[i, 1]) and np.isfinite(cov[i, 0, 0])
                            and np.isfinite(cov[i, 0, 1]) and np.isfinite(cov[i, 1, 0])
                            and np.isfinite(cov[i, 1, 1])):
                        return -1
                if not (np.isfinite(pose[0]) and np.isfinite(pose[1]) and np.isfinite(pose[2])):
                    return -1
            if n_lags < 0:
                n_lags = 0
                if n_past > 0 and n > 0:
                    u = 0
                    usable = np.empty(n_past, np.int64)
                    for row in range(n_past):
                        if np.hypot(pose[0] - poses[row, 0], pose[1] - poses[row, 1]) >= min_shift:
                            usable[u] = row
                            u += 1
                    if u > 0:
                        n_lags = n_picks[u]
                        for l in range(n_lags):
                            lags[l] = usable[picks[u, l]]
            own_view = view[0] > 0
            # per lag l and new detection i; the Mahalanobis distance of d under C = [[a, b], [b, dd]] is
            # (dd d0² − 2 b d0 d1 + a d1²) / det, inf when det <= 0 (written out three times: a compiled callee
            # would defeat numba's on-disk cache)
            for l in range(n_lags):
                row = lags[l]
                j0, j1 = lo[row], hi[row]
                if j1 == j0:
                    continue
                if compose:  # se2.compose(inv[row], pose)
                    ci, si = np.cos(inv[row, 2]), np.sin(inv[row, 2])
                    t0 = inv[row, 0] + ci * pose[0] - si * pose[1]
                    t1 = inv[row, 1] + si * pose[0] + ci * pose[1]
                    th = (inv[row, 2] + pose[2] + np.pi) % (2.0 * np.pi) - np.pi
                else:
                    t0, t1, th = inv[row, 0], inv[row, 1], inv[row, 2]
                c, s = np.cos(th), np.sin(th)
                for i in range(n):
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
            if not store:
                return n_lags
            for i in range(n):  # at least min_votes follow votes and more follow than static votes
                n_f = n_s = 0
                for l in range(n_lags):
                    n_f += follow[l, i]
                    n_s += static[l, i]
                out[i] = n_f >= min_votes and n_f > n_s
            # the history: se2.inverse(pose) (its operations on floats), the oldest row dropped when full
            a0, a1, a2 = pose[0], pose[1], pose[2]
            c, s = np.cos(a2), np.sin(a2)
            i0, i1, i2 = -(c * a0 + s * a1), -(-s * a0 + c * a1), (-a2 + np.pi) % (2.0 * np.pi) - np.pi
            row = n_past
            if n_past == poses.shape[0]:
                row = n_past - 1
                for r in range(row):
                    for k in range(3):
                        poses[r, k], inv[r, k] = poses[r + 1, k], inv[r + 1, k]
                    lo[r], hi[r] = lo[r + 1], hi[r + 1]
            poses[row, 0], poses[row, 1], poses[row, 2] = a0, a1, a2
            inv[row, 0], inv[row, 1], inv[row, 2] = i0, i1, i2
            lo[row], hi[row] = end, end + n
            for i in range(n):
                old_pts[end + i, 0], old_pts[end + i, 1] = pts[i, 0], pts[i, 1]
                for k in range(2):
                    old_cov[end + i, k, 0], old_cov[end + i, k, 1] = cov[i, k, 0], cov[i, k, 1]
            return n_lags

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
_NO_INT = np.zeros(0, dtype=np.int64)
_NO_INT2 = np.zeros((0, 0), dtype=np.int64)
_NO_OUT = np.zeros(0, dtype=bool)
_ORIGIN = np.zeros(3)
_SUM = np.add.reduce


def _view_args(in_view, rel_xyt, points_xy):
    """The kernel's field-of-view arguments ``(in_view mask (L,N), view, edges, band_range)`` for lags whose new
    pose in the older frame is ``rel_xyt (L,3)`` (the mask is only computed for a callable view)."""
    if isinstance(in_view, RobotFieldOfView):  # evaluated in the kernel, where needed
        return (_NO_VIEW[0], in_view.params, in_view.edges, in_view.band_range)
    n_lag, n = len(rel_xyt), len(points_xy)
    if in_view is None:
        return (np.ones((n_lag, n), dtype=bool),) + _NO_VIEW[1:]
    # elementwise, so one call for all lags gives the same mask
    c, s = np.cos(rel_xyt[:, 2])[:, None], np.sin(rel_xyt[:, 2])[:, None]
    x, y = points_xy[:, 0], points_xy[:, 1]
    world = np.stack([rel_xyt[:, None, 0] + (c * x - s * y), rel_xyt[:, None, 1] + (s * x + c * y)], axis=-1)
    return (np.asarray(in_view(world.reshape(-1, 2)), dtype=bool).reshape(n_lag, n),) + _NO_VIEW[1:]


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
    old_cov = np.ascontiguousarray(old_cov_xy, dtype=float).reshape(-1, 2, 2)
    rel = np.array(rel_xyt, dtype=float).reshape(1, 3)
    out = np.zeros((3, 1, len(pts)), dtype=bool)
    if len(pts) and len(old_pts):
        _votes_kernel()(pts, cov, _ORIGIN, False, _ORIGIN.reshape(1, 3), rel, np.zeros(1, np.int64),
                        np.array([len(old_pts)], np.int64), 1, np.zeros(1, np.int64), 1, 0.0, _NO_INT2, _NO_INT,
                        *_view_args(in_view, rel, pts), old_pts, old_cov, float(gate_sigmas) ** 2,
                        out[0], out[1], out[2], False, 0, 0, _NO_OUT)
    return out[0, 0], out[1, 0], out[2, 0]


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
        # the last ``history`` scans, oldest first (rows 0..n_past-1): poses, their inverses (between = inverse ⊕
        # pose, the inverse computed once per scan instead of once per lag) and the range of their detections in
        # the flat buffers (appended in scan order; the live part is moved to the front when the end is reached)
        h = cfg.history
        self._n_past = 0
        self._poses = np.empty((h, 3))
        self._inverses = np.empty((h, 3))
        self._lo = np.zeros(h, dtype=np.int64)
        self._hi = np.zeros(h, dtype=np.int64)
        self._end = 0
        self._buf_pts = np.empty((1024, 2))
        self._buf_cov = np.empty((1024, 2, 2))
        # the lags spread over u usable ones: picks[u, :n_picks[u]] (they depend only on how many there are)
        self._n_picks = np.zeros(h + 1, dtype=np.int64)
        self._pick_rows = np.zeros((h + 1, min(cfg.max_lags, h)), dtype=np.int64)
        for u in range(1, h + 1):
            pick = np.unique(np.linspace(0, u - 1, min(cfg.max_lags, u)).round().astype(int))
            self._n_picks[u] = len(pick)
            self._pick_rows[u, : len(pick)] = pick
        self._lags = np.zeros(self._pick_rows.shape[1], dtype=np.int64)

    def _room(self, n: int) -> None:
        """Space for ``n`` more detections at the end of the flat buffers (the live ones moved to the front, the
        buffers doubled when that is not enough)."""
        first = int(self._lo[0]) if self._n_past else self._end
        live = self._end - first
        cap = len(self._buf_pts)
        if live + n > cap // 2:
            cap = max(2 * cap, 2 * (live + n))
        pts, cov = np.empty((cap, 2)), np.empty((cap, 2, 2))
        pts[:live], cov[:live] = self._buf_pts[first:self._end], self._buf_cov[first:self._end]
        self._buf_pts, self._buf_cov = pts, cov
        self._lo -= first
        self._hi -= first
        self._end = live

    def mask(self, points_xy, cov_xy, pose_xyt) -> np.ndarray:
        """``(N,)`` True for the detections of this scan flagged as following the robot (all False when the
        filter is disabled or no older scan moved the robot far enough). ``points_xy (N,2)``, ``cov_xy (N,2,2)``
        robot frame; ``pose_xyt (3,)`` the robot's dead-reckoning pose at this scan."""
        pts = np.ascontiguousarray(points_xy, dtype=float).reshape(-1, 2)
        cov = np.ascontiguousarray(cov_xy, dtype=float).reshape(-1, 2, 2)
        pose = np.ascontiguousarray(pose_xyt, dtype=float).reshape(-1)
        n = len(pts)
        if len(cov) != n or pose.shape != (3,):
            raise InputError(f"follower filter: {n} points need as many 2x2 covariances (got {len(cov)}) "
                             f"and one 3-number pose (got {pose.size})")
        cfg = self.config
        if not cfg.enabled:
            # a finite total means every value is finite (a NaN or inf makes it NaN or inf); only a non-finite
            # total (a bad value, or an overflow of finite ones) takes the element-wise test
            total = float(_SUM(pts, axis=None)) + float(_SUM(cov, axis=None)) + float(_SUM(pose))
            if not abs(total) < np.inf and not (np.isfinite(pts).all() and np.isfinite(cov).all()
                                                and np.isfinite(pose).all()):
                raise InputError("follower filter: points, covariances and pose must be finite")
            return np.zeros(n, dtype=bool)
        if self._end + n > len(self._buf_pts):
            self._room(n)
        lags, n_lags = self._lags, -1  # -1: the kernel chooses the lags
        n_past = self._n_past
        if isinstance(self._in_view, RobotFieldOfView):
            view = (_NO_VIEW[0], self._in_view.params, self._in_view.edges, self._in_view.band_range)
        else:  # the mask of a callable view needs the lags first (numpy, as the kernel chooses them)
            if not (np.isfinite(pts).all() and np.isfinite(cov).all() and np.isfinite(pose).all()):
                raise InputError("follower filter: points, covariances and pose must be finite")
            n_lags = 0
            if n_past and n:
                poses = self._poses[:n_past]
                usable = np.flatnonzero(np.hypot(pose[0] - poses[:, 0], pose[1] - poses[:, 1]) >= cfg.min_shift_m)
                if len(usable):
                    n_lags = int(self._n_picks[len(usable)])
                    lags = usable[self._pick_rows[len(usable), :n_lags]]
            view = (_view_args(self._in_view, se2.compose(self._inverses[lags], pose), pts) if n_lags
                    else (np.zeros((0, n), dtype=bool),) + _NO_VIEW[1:])
        flags = np.zeros((3, len(lags), n), dtype=bool)
        out = np.empty(n, dtype=bool)
        used = _votes_kernel()(pts, cov, pose, True, self._poses, self._inverses, self._lo, self._hi, n_past, lags,
                               n_lags, float(cfg.min_shift_m), self._pick_rows, self._n_picks, *view, self._buf_pts,
                               self._buf_cov, float(cfg.gate_sigmas) ** 2, flags[0], flags[1], flags[2], True,
                               self._end, int(cfg.min_votes), out)
        if used < 0:
            raise InputError("follower filter: points, covariances and pose must be finite")
        self._end += n
        self._n_past = min(n_past + 1, cfg.history)
        return out
