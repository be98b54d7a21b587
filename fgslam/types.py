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
    with np.errstate(over="ignore"):
        arr = 0.5 * (arr + arr.T)
    if not np.isfinite(arr).all():
        raise InputError(f"{name} has entries too large to use (their sum overflows): {np.asarray(cov).tolist()}")
    try:
        np.linalg.cholesky(arr)
    except np.linalg.LinAlgError:
        try:
            detail = f"eigenvalues {np.linalg.eigvalsh(arr).tolist()}"
        except np.linalg.LinAlgError:  # very large entries: LAPACK cannot even report the eigenvalues
            detail = f"entries {arr.tolist()}"
        raise InputError(f"{name} is not positive definite ({detail})") from None
    return arr


@dataclass(frozen=True)
class Trajectory:
    """A 2D trajectory: ``stamps (N,)`` seconds, strictly increasing, and ``poses_xyt (N,3)``. Both are read-only
    copies: the caller's arrays stay writeable, and a view given in does not keep its base alive."""

    stamps: np.ndarray
    poses_xyt: np.ndarray

    def __post_init__(self) -> None:
        # a copy: 8 B per pose, 3 trajectories in a whole `fgslam run` (4 MB at 5 km); read-only in place it made a
        # caller's array read-only and kept a view's base (a reader's whole parsed table) alive
        stamps = np.array(np.asarray(self.stamps, dtype=float).reshape(-1))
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


def _segments_cross(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """Mask ``(S,)``: segments ``a0→a1`` and ``b0→b1`` (each ``(S,2)``) share a point (touching counts)."""

    def orient(p, q, r):
        return (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0])

    def on_segment(p, q, r):  # r collinear with p-q: inside its bounding box
        return (np.minimum(p[:, 0], q[:, 0]) <= r[:, 0]) & (r[:, 0] <= np.maximum(p[:, 0], q[:, 0])) & (
            np.minimum(p[:, 1], q[:, 1]) <= r[:, 1]) & (r[:, 1] <= np.maximum(p[:, 1], q[:, 1]))

    scale = np.maximum(np.abs(np.concatenate([a0, a1, b0, b1], axis=1)).max(axis=1), 1.0)
    eps = 1e-12 * scale**2
    d1, d2 = orient(b0, b1, a0), orient(b0, b1, a1)
    d3, d4 = orient(a0, a1, b0), orient(a0, a1, b1)
    proper = (((d1 > eps) & (d2 < -eps)) | ((d1 < -eps) & (d2 > eps))) & (
        ((d3 > eps) & (d4 < -eps)) | ((d3 < -eps) & (d4 > eps)))
    touch = ((np.abs(d1) <= eps) & on_segment(b0, b1, a0)) | ((np.abs(d2) <= eps) & on_segment(b0, b1, a1)) | (
        (np.abs(d3) <= eps) & on_segment(a0, a1, b0)) | ((np.abs(d4) <= eps) & on_segment(a0, a1, b1))
    return proper | touch


@dataclass(frozen=True)
class Rail:
    """The track the robot rides, world frame: straight or a polyline.

    Straight (fgslam/docs/factors.md): through ``point_xy (2,)`` with direction ``direction`` (rad). Curved: ``points_xy (N,2)``,
    N >= 2 distinct points in driving order without self-intersection (then ``point_xy`` is its first point and
    ``direction`` the direction of its first segment); a straight rail is its two-point case (``points_xy`` is
    filled with ``point_xy`` and the point 1 m along ``direction``). The first and last segments extend without end
    (the robot may start or stop a little beyond the surveyed points).

    The rail-prior residual of a pose is ``[n_j · (t − a_j), wrap(θ − φ(u))]`` on the nearest segment ``j``
    (``a_j`` its start, ``n_j`` its left normal, ``u ∈ [0, 1]`` the position along it): the lateral offset from that
    segment and the heading against the local tangent ``φ(u)``, interpolated linearly between the vertex tangents
    (the mean direction of the two segments meeting there), so the heading target has no jump at a vertex. Both are
    continuous along the track. ``lateral_sigma`` (m) is how far the robot may sway off the track, ``heading_sigma``
    (rad) how far its heading may deviate from the tangent. Derived, read-only: ``segment_unit_xy (S,2)``,
    ``segment_length (S,)``, ``vertex_tangent (N,)`` and ``tangent_step (S,)`` (tangent change along each segment).
    """

    point_xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    direction: float = 0.0
    lateral_sigma: float = 0.02
    heading_sigma: float = 0.006
    points_xy: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("direction", "lateral_sigma", "heading_sigma"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v):
                raise InputError(f"rail {name} must be a finite number, got {v!r}")
        if self.lateral_sigma <= 0 or self.heading_sigma <= 0:
            raise InputError(
                f"rail sigmas must be positive, got lateral_sigma={self.lateral_sigma}, "
                f"heading_sigma={self.heading_sigma}"
            )
        if self.points_xy is None:
            p = np.asarray(self.point_xy, dtype=float).reshape(-1)
            if p.shape != (2,) or not np.all(np.isfinite(p)):
                raise InputError(f"rail point must be two finite numbers, got {self.point_xy!r}")
            direction = float(self.direction)
            pts = np.vstack([p, p + np.array([np.cos(direction), np.sin(direction)])])
            seg_dir = np.array([direction])
        else:
            pts = self._check_points(self.points_xy)
            p = pts[0].copy()
            d = np.diff(pts, axis=0)
            seg_dir = np.arctan2(d[:, 1], d[:, 0])
            direction = float(seg_dir[0])
        d = np.diff(pts, axis=0)
        seg_len = np.hypot(d[:, 0], d[:, 1])
        # vertex tangents: the end segments' directions at the ends, the mean of the two segments in between
        tangent = np.concatenate([[seg_dir[0]], seg_dir[:-1] + se2.wrap(np.diff(seg_dir)) / 2.0, [seg_dir[-1]]])
        derived = {
            "point_xy": p, "direction": direction, "points_xy": pts, "_seg_dir": seg_dir,
            "segment_length": seg_len, "segment_unit_xy": d / seg_len[:, None],
            "_cum_s": np.concatenate([[0.0], np.cumsum(seg_len)]),
            "vertex_tangent": tangent, "tangent_step": se2.wrap(np.diff(tangent)),
            "lateral_sigma": float(self.lateral_sigma), "heading_sigma": float(self.heading_sigma),
        }
        for name, value in derived.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    @staticmethod
    def _check_points(points: object) -> np.ndarray:
        try:
            pts = np.asarray(points, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"rail.points must be a list of [x, y] pairs, got {points!r}") from None
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise InputError(f"rail.points must be a list of [x, y] pairs, got shape {pts.shape}")
        if len(pts) < 2:
            raise InputError(f"rail.points needs at least two points, got {len(pts)}")
        bad = ~np.all(np.isfinite(pts), axis=1)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise InputError(f"rail.points: point {i} is not finite ({pts[i].tolist()})")
        step = np.hypot(*np.diff(pts, axis=0).T)
        scale = max(float(np.abs(pts).max()), 1.0)
        rep = step <= 1e-9 * scale
        if np.any(rep):
            i = int(np.argmax(rep)) + 1
            raise InputError(f"rail.points: point {i} repeats point {i - 1} ({pts[i].tolist()})")
        n_seg = len(pts) - 1
        i, j = np.triu_indices(n_seg, k=1)
        a0, a1, b0, b1 = pts[i], pts[i + 1], pts[j], pts[j + 1]
        cross = _segments_cross(a0, a1, b0, b1)
        # neighbours share their vertex: a crossing only when they fold back onto each other (collinear overlap)
        adj = j == i + 1
        if np.any(adj):
            da, db = a1[adj] - a0[adj], b1[adj] - b0[adj]
            fold = (np.abs(da[:, 0] * db[:, 1] - da[:, 1] * db[:, 0]) <= 1e-12 * scale**2) & (
                np.sum(da * db, axis=1) < 0)
            cross[adj] = fold
        if np.any(cross):
            k = int(np.argmax(cross))
            raise InputError(f"rail.points: segments {int(i[k])} and {int(j[k])} intersect (the track crosses itself)")
        return pts

    @property
    def is_straight(self) -> bool:
        """One segment: the straight rail of fgslam/docs/factors.md."""
        return len(self._seg_dir) == 1

    @property
    def normal_xy(self) -> np.ndarray:
        """Unit normal ``n = (-sin phi, cos phi)`` of the first segment (left of the direction)."""
        return np.array([-np.sin(self.direction), np.cos(self.direction)])

    @property
    def length(self) -> float:
        """Arc length of the surveyed points (m); the end segments extend beyond it."""
        return float(self._cum_s[-1])

    def locate(self, positions_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nearest segment of each of ``positions_xy (...,2)``: ``(segment, u, arc_length, lateral)``, with ``u`` the
        unclamped position along the segment (0 at its start, 1 at its end; below 0 / above 1 only on the extended
        first / last segment), ``arc_length`` from the first point (negative before it) and the signed lateral
        offset (left positive)."""
        p = np.asarray(positions_xy, dtype=float)
        shape = p.shape[:-1]
        q = p.reshape(-1, 2)
        n_seg = len(self.segment_length)
        lo = np.zeros(n_seg)
        hi = self.segment_length.copy()
        lo[0], hi[-1] = -np.inf, np.inf  # the end segments extend
        seg = np.zeros(len(q), dtype=np.int64)
        a = np.zeros(len(q))
        lat = np.zeros(len(q))
        step = max(1, 1_000_000 // n_seg)  # (rows x segments) blocks: memory bounded on long curved tracks
        for r0 in range(0, len(q), step):
            rel = q[r0 : r0 + step, None, :] - self.points_xy[None, :-1, :]  # (m,S,2)
            along = np.einsum("msd,sd->ms", rel, self.segment_unit_xy)
            side = rel[..., 1] * self.segment_unit_xy[None, :, 0] - rel[..., 0] * self.segment_unit_xy[None, :, 1]
            over = along - np.clip(along, lo, hi)
            best = np.argmin(over**2 + side**2, axis=1)
            rows = np.arange(len(best))
            seg[r0 : r0 + step] = best
            a[r0 : r0 + step] = along[rows, best]
            lat[r0 : r0 + step] = side[rows, best]
        u = a / self.segment_length[seg]
        s = self._cum_s[seg] + a
        return seg.reshape(shape), u.reshape(shape), s.reshape(shape), lat.reshape(shape)

    def tangent(self, segment: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Track direction (rad) at position ``u`` of ``segment`` (vertex tangents interpolated, constant beyond the
        ends)."""
        seg = np.asarray(segment, dtype=np.int64)
        return self.vertex_tangent[seg] + np.clip(u, 0.0, 1.0) * self.tangent_step[seg]

    def residual(self, poses_xyt: np.ndarray) -> np.ndarray:
        """Unwhitened rail residuals ``(..., 2) = [lateral offset, wrap(theta - tangent)]`` (the class docstring);
        for a straight rail ``[n . (t - p0), wrap(theta - phi)]``."""
        p = np.asarray(poses_xyt, dtype=float)
        if self.is_straight:
            # elementwise, not ``@``: a BLAS dot may fuse the multiply-add (FMA on AVX-512 kernels), so the value
            # would depend on the CPU and differ in the last bit from the rail factor's scalar callback
            (p0, p1), (n0, n1) = self.point_xy, self.normal_xy
            lat = (p[..., 0] - p0) * n0 + (p[..., 1] - p1) * n1
            return np.stack([lat, se2.wrap(p[..., 2] - self.direction)], axis=-1)
        seg, u, _, lat = self.locate(p[..., :2])
        return np.stack([lat, se2.wrap(p[..., 2] - self.tangent(seg, u))], axis=-1)

    def pose_at(self, arc_length: np.ndarray) -> np.ndarray:
        """Poses ``(...,3)`` on the track at ``arc_length`` (m from the first point; beyond the ends along the
        extended end segments), heading = the local tangent."""
        s = np.asarray(arc_length, dtype=float)
        seg = np.clip(np.searchsorted(self._cum_s, s, side="right") - 1, 0, len(self.segment_length) - 1)
        a = s - self._cum_s[seg]
        xy = self.points_xy[seg] + a[..., None] * self.segment_unit_xy[seg]
        th = self.tangent(seg, a / self.segment_length[seg])
        return np.concatenate([xy, th[..., None]], axis=-1)

    @classmethod
    def from_mapping(cls, data: dict, source: object = "rail") -> "Rail":
        """Build from the ``rail:`` block of a radar log's meta.yaml: ``point`` + ``direction`` (straight) or
        ``points: [[x, y], ...]`` (a polyline), plus ``lateral_sigma`` and ``heading_sigma``."""
        check_mapping(data, {"point", "direction", "points", "lateral_sigma", "heading_sigma"}, "rail", source)
        if "points" in data and ("point" in data or "direction" in data):
            raise InputError("rail: give either points (a polyline) or point + direction (straight), not both",
                             path=source)
        try:
            return cls(
                point_xy=np.asarray(data.get("point", [0.0, 0.0]), dtype=float),
                direction=float(data.get("direction", 0.0)),
                lateral_sigma=float(data.get("lateral_sigma", 0.02)),
                heading_sigma=float(data.get("heading_sigma", 0.006)),
                points_xy=data["points"] if "points" in data else None,
            )
        except (TypeError, ValueError) as exc:
            raise InputError(f"rail: {exc}", path=source) from None
        except InputError as exc:
            raise InputError(str(exc), path=source) from None

    def to_mapping(self) -> dict:
        sig = {"lateral_sigma": self.lateral_sigma, "heading_sigma": self.heading_sigma}
        if self.is_straight:
            return {"point": [float(v) for v in self.point_xy], "direction": self.direction, **sig}
        return {"points": [[float(x), float(y)] for x, y in self.points_xy], **sig}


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
