"""Correlative scan matching (Olson 2009) with an exact branch-and-bound search and a surface covariance.

Frames: a ``LookupTable`` lives in a *reference frame* (a submap's anchor frame, or the previous scan's robot
frame). A ``Scan`` holds points in its own robot frame. ``match`` estimates the pose of the scan's robot frame in the
reference frame, i.e. the relative pose ``between(x_ref, x_scan)`` that a ``BetweenFactorPose2(ref, scan)`` measures.

Score of a candidate pose ``x``: ``s(x) = sum_i w_i L(T_x p_i)`` with ``L`` the table's log-likelihood.
The search grid is ``x = prior + (kx * res, ky * res, ka * dtheta)`` (offsets along the reference-frame axes, integer
cell shifts in translation); the covariance comes from ``p_j ∝ exp((s_j - s_max) / T)`` over the evaluated poses
(fgslam/docs/matcher.md, Olson §III-F).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.linalg import LinAlgError

from fgslam import se2
from fgslam._kdtree import cKDTree
from fgslam.errors import ConfigError, InputError
from frontends.scan import Scan

__all__ = [
    "LookupTableConfig",
    "LookupTable",
    "SearchWindow",
    "SearchMethod",
    "MatcherConfig",
    "MatchResult",
    "CorrelativeScanMatcher",
    "cartographer_angular_step",
]

_CHUNK = 4_000_000  # gathered elements per vectorised block (bounds memory at ~50 MB)


# ----------------------------------------------------------------------------------------------------------------
# Lookup table
# ----------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LookupTableConfig:
    """How reference points become a log-likelihood grid.

    Each reference point j spreads a Gaussian with covariance
    ``C_j = cov_scale * cov_j + (sigma**2 + resolution**2 / 12) * I``: ``cov_j`` is the point's own sensor covariance
    (when given) and ``cov_scale = 2`` because the residual between a query point and its reference point carries one
    sensor covariance from each scan (the same scatterer is seen from nearly the same place); ``sigma`` is extra
    isotropic noise (the whole residual sigma when no per-point covariance is given, e.g. ``sqrt(2) * laser sigma``);
    ``resolution**2 / 12`` is the rounding of a query point to its cell. A cell holds
    ``L = max_j -0.5 * d_j^T C_j^-1 d_j`` (max over points, not sum), clipped from below at
    ``floor = -0.5 * floor_sigmas**2`` (empty cells and clutter contribute the floor).

    ``line_min_points``: the matcher's self-calibration treats a reference point whose neighbourhood is thin as a
    point on a line (residual measured across it, 1 dof, information only along its normal) only when that
    neighbourhood holds at least this many points: 3 or 4 random radar scatterers often look thin (simulated: 7-24 %
    of them with 3), which inflated the variance factor of radar scan-to-scan matches.

    ``stamp_line_fits`` (default off; opt-in): a reference point on a line (the same neighbourhoods and line test the
    self-calibration uses, ``LookupTable.structure``) is stamped at its projection onto the fitted line instead of
    at its noisy position; other points (posts, corners, clutter) where they are; ``points_xy`` keep their
    positions (the calibration's residuals, the member fits). The max over the noisy points of one wall is a
    plateau about as wide as the reference's own noise, which the variance factor (measured across the fitted
    line) does not see. Measured (simulated, ``benchmarks/results/csm_calibration.md`` 2026-12-18 f): laser rooms
    without per-point covariances NEES mean 2.07 -> 2.40 over 10 seeds (5 -> 7 in range), but radar posts seed 1
    3.31 / 11.6 -> 4.21 / 14.6 and laser submaps 8 -> 7 in range, so not the default. The matcher stamps the
    tables it rebuilds at a measured variance factor this way (``MatcherConfig.rescale_at_line_fits``).
    """

    resolution: float = 0.02
    sigma: float = 0.0
    cov_scale: float = 2.0
    floor_sigmas: float = 3.0
    max_cells: int = 40_000_000
    line_min_points: int = 5
    stamp_line_fits: bool = False

    def __post_init__(self) -> None:
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise ConfigError(f"lookup table resolution must be positive, got {self.resolution}")
        if not (np.isfinite(self.sigma) and self.sigma >= 0):
            raise ConfigError(f"lookup table sigma must be >= 0, got {self.sigma}")
        if not (np.isfinite(self.cov_scale) and self.cov_scale >= 0):
            raise ConfigError(f"lookup table cov_scale must be >= 0, got {self.cov_scale}")
        if not (np.isfinite(self.floor_sigmas) and self.floor_sigmas > 0):
            raise ConfigError(f"lookup table floor_sigmas must be positive, got {self.floor_sigmas}")
        if not (isinstance(self.line_min_points, int) and 3 <= self.line_min_points <= _NEIGHBOURS):
            raise ConfigError(f"lookup table line_min_points must be an integer in [3, {_NEIGHBOURS}], "
                              f"got {self.line_min_points!r}")

    @property
    def floor(self) -> float:
        """Log-likelihood of a cell far from every reference point."""
        return -0.5 * self.floor_sigmas**2


@dataclass(frozen=True, eq=False)
class LookupTable:
    """A log-likelihood grid ``values (H, W)`` (float32, ``values[iy, ix]``) in the reference frame.

    Cell ``(ix, iy)`` covers ``[origin_x + ix * res, origin_x + (ix + 1) * res)`` (same layout as
    ``fgslam.grid.GridSpec``); points outside the grid score ``config.floor``. Build with ``from_points``, which
    also keeps the reference ``points_xy (N,2)``, their input ``source_cov_xy (N,2,2)`` (or None) and the
    per-point Gaussian ``point_cov (N,2,2)`` the grid was stamped with: the matcher's self-calibration reads them
    (residuals at the optimum, local geometry) and asks for ``rescaled`` copies.
    """

    values: np.ndarray
    origin_x: float
    origin_y: float
    config: LookupTableConfig
    n_points: int
    points_xy: np.ndarray | None = field(default=None, repr=False)
    source_cov_xy: np.ndarray | None = field(default=None, repr=False)
    point_cov: np.ndarray | None = field(default=None, repr=False)
    member_ids: np.ndarray | None = field(default=None, repr=False)
    _pyramids: dict = field(default_factory=dict, repr=False, compare=False)
    _derived: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def resolution(self) -> float:
        return self.config.resolution

    @property
    def floor(self) -> float:
        return self.config.floor

    @property
    def shape(self) -> tuple[int, int]:
        return self.values.shape

    @classmethod
    def from_points(
        cls, points_xy: np.ndarray, config: LookupTableConfig | None = None, cov_xy: np.ndarray | None = None,
        member_ids: np.ndarray | None = None, *, _structure: "_Structure | None" = None,
    ) -> "LookupTable":
        """Rasterise reference ``points_xy (N,2)`` (with optional ``cov_xy (N,2,2)``) into a likelihood grid.

        ``member_ids (N,)``: which scan of a submap each point came from (None: one scan). Their mutual
        consistency gives the reference's own pose uncertainty (``member_pose_cov``). ``_structure``: the points'
        geometry when already known (``rescaled``: the same points keep the neighbourhoods of the table as built).
        """
        config = config or LookupTableConfig()
        pts = np.asarray(points_xy, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise InputError(f"lookup table points_xy must have shape (N, 2), got {pts.shape}")
        if len(pts) == 0:
            raise InputError("lookup table needs at least one reference point, got none")
        bad = ~np.all(np.isfinite(pts), axis=1)
        if bad.any():
            raise InputError(f"lookup table points_xy row {int(np.flatnonzero(bad)[0])} is NaN or inf")
        res = config.resolution
        iso = config.sigma**2 + res**2 / 12.0
        cov = np.zeros((len(pts), 2, 2))
        if cov_xy is not None:
            c = np.asarray(cov_xy, dtype=float)
            if c.shape != (len(pts), 2, 2) or not np.all(np.isfinite(c)):
                raise InputError(f"lookup table cov_xy must be finite with shape ({len(pts)}, 2, 2), got {c.shape}")
            cov = config.cov_scale * 0.5 * (c + np.swapaxes(c, 1, 2))
        cov[:, 0, 0] += iso
        cov[:, 1, 1] += iso
        det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0]
        if np.any(det <= 0) or np.any(cov[:, 0, 0] <= 0):
            raise InputError("lookup table point covariances must be positive definite")
        members = None
        if member_ids is not None:
            members = np.asarray(member_ids).reshape(-1).astype(np.int64)
            if members.shape != (len(pts),):
                raise InputError(f"lookup table member_ids must have shape ({len(pts)},), got {members.shape}")
        pts = pts.copy()  # the table's own points (the structure keeps them too)
        structure, stamped = _structure, pts
        if config.stamp_line_fits:
            # a wall point at its line fit (its noisy position would thicken the wall by the reference's own noise)
            if structure is None:
                structure = _local_structure(pts, cov, members, config.line_min_points)
            lin = structure.linear
            off = np.einsum("ij,ij->i", pts[lin] - structure.centres[lin], structure.normals[lin])
            stamped = pts.copy()
            stamped[lin] -= off[:, None] * structure.normals[lin]
        # Extent of each point's Gaussian down to the floor: floor_sigmas times the largest std.
        tr = cov[:, 0, 0] + cov[:, 1, 1]
        lam_max = 0.5 * tr + np.sqrt(np.maximum(0.25 * tr**2 - det, 0.0))
        reach = config.floor_sigmas * np.sqrt(lam_max)
        lo = np.min(stamped - reach[:, None], axis=0) - res
        hi = np.max(stamped + reach[:, None], axis=0) + res
        width, height = (np.ceil((hi - lo) / res).astype(int) + 1).tolist()
        if width * height > config.max_cells:
            raise InputError(
                f"lookup table of {width}x{height} cells exceeds max_cells={config.max_cells}; "
                "coarsen the resolution or split the reference points"
            )
        grid = np.full(width * height, config.floor, dtype=np.float64)
        inv = np.empty_like(cov)
        inv[:, 0, 0] = cov[:, 1, 1] / det
        inv[:, 1, 1] = cov[:, 0, 0] / det
        inv[:, 0, 1] = inv[:, 1, 0] = -cov[:, 0, 1] / det
        cx = np.floor((stamped[:, 0] - lo[0]) / res).astype(np.int64)
        cy = np.floor((stamped[:, 1] - lo[1]) / res).astype(np.int64)
        radius = np.ceil(reach / res).astype(np.int64) + 1
        # Stamp radius rounded up to a multiple of 2 cells (the former vectorised buckets; the max is the same).
        bucket = 2 * np.ceil(np.maximum(radius, 1) / 2.0).astype(np.int64)
        _kernels().stamp(grid, width, height, cx, cy, bucket, np.ascontiguousarray(stamped[:, 0]),
                         np.ascontiguousarray(stamped[:, 1]), np.ascontiguousarray(inv[:, 0, 0]),
                         np.ascontiguousarray(inv[:, 0, 1]), np.ascontiguousarray(inv[:, 1, 1]), float(lo[0]),
                         float(lo[1]), float(res), float(config.floor))
        values = grid.reshape(height, width).astype(np.float32)
        source_cov = None if cov_xy is None else np.asarray(cov_xy, dtype=float).copy()
        for arr in (values, pts, cov) + tuple(a for a in (source_cov, members) if a is not None):
            arr.setflags(write=False)
        table = cls(values, float(lo[0]), float(lo[1]), config, int(len(pts)), pts, source_cov, cov, members)
        if structure is not None:
            table._derived["structure"] = structure
        return table

    def rescaled(self, factor: float, stamp_line_fits: bool = False) -> "LookupTable":
        """The table rebuilt with every point Gaussian ``C_j`` multiplied by ``factor`` (cached per factor).

        Both terms scale: ``cov_scale -> factor * cov_scale`` and ``sigma**2 + res**2/12 -> factor * (...)``.
        ``stamp_line_fits``: the rebuilt table stamps wall points at their line fits (``LookupTableConfig``), whatever
        the table as built did.
        """
        if self.points_xy is None:
            raise InputError("this lookup table keeps no reference points, so it cannot be rescaled")
        stamp = bool(stamp_line_fits or self.config.stamp_line_fits)
        key = ("rescaled", float(factor), stamp)
        if key not in self._derived:
            cfg = self.config
            res2 = cfg.resolution**2 / 12.0
            sigma = math.sqrt(max(factor * (cfg.sigma**2 + res2) - res2, 0.0))
            new_cfg = dataclasses.replace(cfg, sigma=sigma, cov_scale=cfg.cov_scale * factor, stamp_line_fits=stamp)
            rescaled_keys = [k for k in self._derived if k[0] == "rescaled"]
            if len(rescaled_keys) >= 2:  # keep the two most recent factors (tables are large)
                self._derived.pop(rescaled_keys[0])
            # (stamped at the line fits of this table's neighbourhoods, the ones its calibration measures against)
            table = LookupTable.from_points(self.points_xy, new_cfg, self.source_cov_xy, self.member_ids,
                                            _structure=self.structure() if stamp else self._derived.get("structure"))
            # the same points: the same neighbourhoods and member terms
            for name in ("structure", "x_sorted", "member_pose_cov", "member_split", "member_split_weighted"):
                if name in self._derived:
                    table._derived[name] = self._derived[name]
            self._derived[key] = table
        return self._derived[key]

    def narrow_gaussians(self, factor: float = 1.0) -> bool:
        """True when the median point Gaussian (times ``factor``) is narrower than a cell along its narrow axis."""
        if "narrow_sigma2" not in self._derived:
            c = self.point_cov
            tr = c[:, 0, 0] + c[:, 1, 1]
            det = c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] ** 2
            self._derived["narrow_sigma2"] = float(np.median(0.5 * tr - np.sqrt(np.maximum(0.25 * tr**2 - det, 0))))
        return factor * self._derived["narrow_sigma2"] < self.resolution**2

    def member_pose_cov(self) -> np.ndarray:
        """Covariance ``(3,3)`` of the reference frame as the members realise it (about the table origin; zero
        for one scan), from the submap's own consistency (cached).

        Each member's rigid misalignment ``delta_m`` against the other members is fitted from its points'
        residuals to their nearest other-member point (the same line/point residual model and gate as the
        matcher's calibration); ``E[delta delta^T]`` minus each fit's own noise is the members' pose jitter
        ``J``, and a scan matched against all members sees their average: ``J / M``.
        """
        if "member_pose_cov" not in self._derived:
            self._derived["member_pose_cov"] = _member_pose_cov(self)
        return self._derived["member_pose_cov"]

    def member_split(self, weighted: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
        """The member term split into the members' pose jitter and their own matching error (``_member_split``;
        ``weighted``: each member fit weighted by its own claimed noise; cached; None with fewer than 3 members)."""
        key = "member_split_weighted" if weighted else "member_split"
        if key not in self._derived:
            self._derived[key] = _member_split(self, weighted)
        return self._derived[key]

    def structure(self) -> "_Structure":
        """Local geometry of the reference points (cached): a k-d tree, and per point whether its neighbourhood
        is a line (then its unit normal) -- what the points' geometry can constrain, whatever the grid shows."""
        if "structure" not in self._derived:
            if self.points_xy is None:
                raise InputError("this lookup table keeps no reference points")
            self._derived["structure"] = _local_structure(self.points_xy, self.point_cov, self.member_ids,
                                                          self.config.line_min_points)
        return self._derived["structure"]

    def x_sorted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The reference points sorted by x (cached): ``x (N,)``, ``points (N,2)`` and their indices ``(N,)`` in
        ``points_xy`` (the compiled nearest-point search walks out from a query's x)."""
        if "x_sorted" not in self._derived:
            order = np.argsort(self.points_xy[:, 0], kind="stable")
            pts = np.ascontiguousarray(self.points_xy[order])
            self._derived["x_sorted"] = (np.ascontiguousarray(pts[:, 0]), pts, order)
        return self._derived["x_sorted"]

    @classmethod
    def from_scan(cls, scan: Scan, config: LookupTableConfig | None = None) -> "LookupTable":
        """Table from a scan's points and covariances in its own robot frame (scan-to-scan matching)."""
        return cls.from_points(scan.points_xy, config, scan.cov_xy)

    def lookup(self, points_xy: np.ndarray) -> np.ndarray:
        """Log-likelihood of each point ``(N,2)`` (reference frame): its cell's value, the floor outside."""
        pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        ix = np.floor((pts[:, 0] - self.origin_x) / self.resolution)
        iy = np.floor((pts[:, 1] - self.origin_y) / self.resolution)
        h, w = self.values.shape
        inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        out = np.full(len(pts), self.floor)
        out[inside] = self.values[iy[inside].astype(np.int64), ix[inside].astype(np.int64)]
        return out

    def pyramid(self, pad: int, depth: int) -> list[np.ndarray]:
        """Padded max-pooled grids ``P_0..P_depth`` (cached): ``P_d[y, x] = max values_pad[y:y+2^d, x:x+2^d]``.

        ``values_pad`` is the table with ``pad`` floor cells on every side (float32, C-contiguous).
        """
        key = (pad, depth)
        if key not in self._pyramids:
            h, w = self.values.shape
            base = np.full((h + 2 * pad, w + 2 * pad), self.floor, dtype=np.float32)
            base[pad : pad + h, pad : pad + w] = self.values
            levels = [base]
            for d in range(1, depth + 1):
                prev = levels[-1]
                half = 2 ** (d - 1)
                # max over [x, x + half] then over [y, y + half]; the last half columns / rows keep their values
                row_max = np.empty_like(prev)
                np.maximum(prev[:, :-half], prev[:, half:], out=row_max[:, :-half])
                row_max[:, -half:] = prev[:, -half:]
                cur = np.empty_like(prev)
                np.maximum(row_max[:-half, :], row_max[half:, :], out=cur[:-half, :])
                cur[-half:, :] = row_max[-half:, :]
                levels.append(cur)
            for lv in levels:
                lv.setflags(write=False)
            while len(self._pyramids) >= 2:  # these grids are large: keep the two most recent window sizes
                self._pyramids.pop(next(iter(self._pyramids)))
            self._pyramids[key] = levels
        return self._pyramids[key]


@dataclass(frozen=True)
class _Structure:
    """Reference-point geometry of ``points_xy (N,2)``: ``linear (N,)`` (neighbourhood is a line) and ``normals
    (N,2)`` (unit normal of that line; unused where not linear) and ``normal_var (N,)``; ``tree``: a k-d tree of
    the points (built on first use: only large nearest-point problems and exact ties ask it)."""

    points_xy: np.ndarray
    linear: np.ndarray
    normals: np.ndarray
    normal_var: np.ndarray  # (N,) variance of the normal's tilt (rad^2): a line fit's slope variance
    supported: np.ndarray  # (N,) bool: a line point, or an isolated point another member also saw
    centres: np.ndarray  # (N,2) centroid of the line neighbourhood (a point on the fitted line)

    @functools.cached_property
    def tree(self) -> cKDTree:
        return cKDTree(self.points_xy)


_NEIGHBOURS = 32  # neighbourhood of a reference point for its local geometry
_NEIGHBOUR_RADIUS = 1.5  # m; neighbours farther away are not part of the local surface
_NOISE_RADII = 8.0  # ... or this many sigmas of the point's own Gaussian, if wider
_LINE_RATIO = 0.1  # a neighbourhood is a line when its scatter's eigenvalue ratio (min / max) is below this


def _local_structure(points_xy: np.ndarray, point_cov: np.ndarray, member_ids: np.ndarray | None,
                     min_points: int) -> _Structure:
    """Per reference point: is its neighbourhood (``_NEIGHBOURS`` nearest within ``_NEIGHBOUR_RADIUS`` or
    ``_NOISE_RADII`` point sigmas, from the same member scan, so that misaligned members do not thicken a wall) a
    line (at least ``min_points`` of them, thin: eigenvalue ratio below ``_LINE_RATIO``)?

    A point on a wall constrains only the direction across the wall, however the max-over-points grid ripples
    along it; an isolated point (a post, a corner, a cluster of returns) constrains both.
    """
    local = points_xy  # the coordinates neighbourhoods are sought in: per member scan, shifted apart along x
    if member_ids is not None and len(np.unique(member_ids)) > 1:
        spread = float(np.ptp(points_xy[:, 0])) + 10.0 * _NEIGHBOUR_RADIUS
        local = points_xy + np.stack([member_ids * spread, np.zeros(len(points_xy))], axis=1)
    k = min(_NEIGHBOURS, len(points_xy))
    # noisy points (far radar returns) need a wider neighbourhood for a wall to look thin against its length
    tr = point_cov[:, 0, 0] + point_cov[:, 1, 1]
    radius = np.maximum(_NEIGHBOUR_RADIUS, _NOISE_RADII * np.sqrt(tr))

    def neighbours(data, rows):
        # the k-d tree's k nearest within the largest radius (compiled, an x-ordered sweep; the tree itself where two
        # candidates are exactly as near)
        dist, idx = np.empty((len(rows), k)), np.empty((len(rows), k), np.int64)
        if not _kernels().neighbours(data, rows, k, float(radius.max()), dist, idx):
            dist, idx = cKDTree(data).query(data[rows], k=k, distance_upper_bound=float(radius.max()))
            dist, idx = np.reshape(dist, (len(rows), k)), np.reshape(idx, (len(rows), k))
        return dist, np.minimum(idx, len(points_xy) - 1)

    def line_fit(dist, idx, radius):
        # count, centroid and scatter of the neighbours within the radius, weights ok / count (compiled sums)
        n = len(dist)
        count, cx, cy, sxx, syy, sxy = np.empty(n, np.int64), *(np.empty(n) for _ in range(5))
        _kernels().line_moments(dist, idx, np.ascontiguousarray(radius), points_xy, count, cx, cy, sxx, syy, sxy)
        half = np.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2)
        lam_min, lam_max = 0.5 * (sxx + syy) - half, 0.5 * (sxx + syy) + half
        phi = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # direction of the major axis
        normal = np.stack([-np.sin(phi), np.cos(phi)], axis=1)
        linear = (count >= min_points) & (lam_min < _LINE_RATIO * lam_max)
        return linear, normal, lam_min / np.maximum(count * lam_max, 1e-300), np.stack([cx, cy], axis=1)

    all_rows = np.arange(len(points_xy))
    linear, normals, normal_var, centres = line_fit(*neighbours(local, all_rows), radius)
    supported = np.ones(len(points_xy), bool)
    if local is not points_xy:
        # Only the points that are not on a line of their own scan need the members' joint neighbourhood (each
        # point's neighbours and fit do not depend on which other points are queried with it).
        rows = np.flatnonzero(~linear)
        dist, idx = neighbours(points_xy, rows)
        # too few returns of its own scan nearby (near range): the members together may still show the line
        use, joint_normals, joint_var, joint_centres = line_fit(dist, idx, radius[rows])
        linear[rows[use]] = True
        normals[rows[use]] = joint_normals[use]
        normal_var[rows[use]] = joint_var[use]
        centres[rows[use]] = joint_centres[use]
        # In a submap an isolated return that no other member saw within 3 sigma is clutter or multipath: it
        # constrains no direction (it can only fake one along a corridor).
        near = (dist <= 3.0 * np.sqrt(tr[rows])[:, None]) & (member_ids[idx] != member_ids[rows][:, None])
        supported = linear.copy()
        supported[rows] |= near.any(axis=1)
    for arr in (linear, normals, normal_var, supported, centres):
        arr.setflags(write=False)
    return _Structure(points_xy, linear, normals, normal_var, supported, centres)


def cartographer_angular_step(max_range: float, resolution: float) -> float:
    """Angle (rad) at which a point at ``max_range`` moves one ``resolution`` (Cartographer's rule)."""
    if max_range <= resolution:
        return math.pi / 4
    return math.acos(1.0 - resolution**2 / (2.0 * max_range**2))


# ----------------------------------------------------------------------------------------------------------------
# Matcher
# ----------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SearchWindow:
    """Half-widths of the search window around the prior: ``±x`` (m), ``±y`` (m), ``±theta`` (rad, < pi)."""

    x: float = 0.3
    y: float = 0.3
    theta: float = math.radians(3.0)

    def __post_init__(self) -> None:
        vals = (self.x, self.y, self.theta)
        if not all(np.isfinite(v) and v >= 0 for v in vals):
            raise ConfigError(f"search window half-widths must be finite and >= 0, got {vals}")
        if self.x == 0 and self.y == 0 and self.theta == 0:
            raise ConfigError("search window has zero size in x, y and theta")
        if self.theta >= math.pi:
            raise ConfigError(f"search window theta half-width must be < pi, got {self.theta}")


class SearchMethod(enum.Enum):
    """How the window is searched; both return the same optimum and the same covariance."""

    EXHAUSTIVE = "exhaustive"
    BRANCH_AND_BOUND = "branch_and_bound"


@dataclass(frozen=True)
class MatcherConfig:
    """Correlative matcher settings.

    - ``window``: default search window (overridable per call).
    - ``angular_step``: rad; ``None`` = Cartographer's rule (the farthest scan point moves one cell per step).
    - ``temperature``: ``T`` in ``exp(s / T)``. Rule (documented in the README): the table stores the log-likelihood
      of a point residual under the sensor model (``LookupTableConfig``), so for independent points ``exp(s)`` is
      the likelihood and ``T = 1``. Correlated points (many points on one extended surface) would need ``T > 1``.
    - ``mass_epsilon``: poses whose weight is below ``mass_epsilon / n_window`` of the peak are ignored, so the
      ignored mass is below ``mass_epsilon`` of the peak pose's weight (the same set for both methods).
    - ``border_ratio``: an axis is degenerate when the surface mass on a window-border plane is at least this fraction
      of the mass on the heaviest plane along that axis.
    - ``border_drop``: an axis is also degenerate when the best pose on a border plane scores within
      ``border_drop * sum(w)`` of the optimum (capped at the mass cutoff): flat directions over a rippled surface.
    - ``flat_evidence_ratio`` / ``flat_min_evidence``: a border flag (the two tests above) stands only where the
      surface is flat beyond the border too (``_flat_beyond``): the evidence of a peak along the axis, a window
      half-width from the peak, is below ``flat_min_evidence`` (1: one standard error) or below
      ``flat_evidence_ratio`` (0.2) times the strongest axis' evidence. A peak merely near the border, or wide,
      keeps its surface covariance. Both chosen on seed 1 of every kind of ``bench_csm_calibration.py``
      (corridor tracks: at most 0.15 of the strongest axis; radar-room peaks 0.1-1). 0 = every border flag stands.
    - ``degenerate_sigma_xy`` (m) / ``degenerate_sigma_theta`` (rad): sigma given to degenerate directions.
    - ``max_depth``: branch-and-bound levels (coarsest node = ``2**max_depth`` cells square).
    - ``beyond_window_degenerate``: a sub-cell refined peak outside the window makes that axis degenerate
      (default False: a sharp peak just past the border is located, e.g. a laser scan in a room).
    - ``self_calibrate`` (default True; needs a table built by ``LookupTable.from_points``): the matcher measures
      its own residual scale at the optimum and re-searches on a rescaled table when the residuals are wider than
      the table assumed; adds the sandwich excess (residuals that err together) and a submap's member-consistency
      pose term to the covariance; flags directions the points' geometry cannot constrain (see ``_calibration``).
      No noise level is set by hand. Off: the surface of the table as built, as in Olson's matcher.
    - ``min_information_ratio``: a direction is degenerate when the surface claims more than ``1 / ratio`` times
      the information the points' geometry (their normals) gives along it. 0.2 was chosen on the tuned-on kinds of
      ``benchmarks/bench_csm_calibration.py`` (constrained matches: 5th percentile 0.3-10; range-cut corridors:
      at most 0.08).
    - ``max_window_doublings`` (with ``self_calibrate``; default 0 = off): when the surface mass reaches a window
      border, that axis' half-width is doubled and the window searched again, up to this many times, so a wide but
      constrained peak gets its own spread instead of a degenerate flag; the widened search is kept only when it
      contains the peak (``_widen``).
    - ``average_members`` (with ``self_calibrate``; default off): a submap's member jitter ``J`` enters divided by
      the number of members the match averages over (``_members_averaged``); off: ``J`` whole.
    - ``separate_member_error`` (with ``self_calibrate``; default on since 2026-12-18 e; takes precedence over
      ``average_members`` when the submap has 3 or more members): the member term is split from the submap's own
      data (``_member_split``, members fitted against the anchor and against each other) into the members' pose
      jitter, divided by ``_members_averaged``' count, and the members' matching error beyond the noise their fits
      claim, whole. Measured in ``benchmarks/results/csm_calibration.md`` 2026-12-18 e.
    - ``weigh_member_fits`` (with ``separate_member_error``; default off, opt-in): the split's jitter and matching
      error are the maximum-likelihood covariances of the member fits given each fit's own claimed noise
      (``_member_split(..., weighted=True)``) instead of their plain second moments. Measured (simulated,
      ``csm_calibration.md`` 2026-12-18 session 12): radar submaps 3 -> 8 of 10 looked-at cells in range and 4 -> 5
      of 10 fresh, but laser submaps 8 -> 7 looked-at and 7 -> 5 fresh (their fits are well conditioned; the
      weighting gives the pairs of tight fits, which err least, the say), so not the default.
    - Both are off by default. Measured (simulated, ``benchmarks/results/csm_calibration.md``, 2026-12-18): with
      both, radar submaps lose most window-clipped flags (80 -> 25 %) and their NEES mean goes 1.1-1.2 -> 1.8-2.4,
      but held-out radar corridors lose along-track flags (90 -> 65-80 %: the widened search takes the submap's
      overlap edge for a peak) and become over-confident (seed 3 p95 14.4 with averaging alone), radar posts too.
    - ``geometric_coupling`` (with ``self_calibrate``; default on since 2026-12-18 f): how the free axes follow a
      degenerate one through its large sigma (the regression in ``_assemble``) comes from the points' geometry
      (``_geometric_coupling``) instead of the surface's regression inside the window. Off: the surface's. Measured
      in ``benchmarks/results/csm_calibration.md`` 2026-12-18 f (range-cut corridors: the surface's spurious
      along-track slope made NEES p95 up to 58). The tunnel, laser and scanner pipelines pin it off.
    - ``rescale_at_line_fits`` (with ``self_calibrate``; default on since 2026-12-18 g): the table rebuilt at the
      measured variance factor (``k > 1.25``) stamps each wall point at its projection onto its neighbourhood's
      line fit (``LookupTable.rescaled(..., stamp_line_fits=True)``): ``k`` is measured across those line fits, so
      the rescaled Gaussians belong around the walls; around each noisy wall point their max is a plateau as wide
      as the reference's own noise on top of the measured scale (dense laser references came out conservative).
      Off: the rescaled table stamps the points where they are. Measured in
      ``benchmarks/results/csm_calibration.md`` 2026-12-18 g. The tunnel, laser and scanner pipelines pin it off.
    """

    window: SearchWindow = field(default_factory=SearchWindow)
    angular_step: float | None = None
    method: SearchMethod = SearchMethod.BRANCH_AND_BOUND
    temperature: float = 1.0
    mass_epsilon: float = 1e-4
    border_ratio: float = 0.05
    border_drop: float = 0.1
    degenerate_sigma_xy: float = 10.0
    degenerate_sigma_theta: float = 1.0
    max_depth: int = 6
    beyond_window_degenerate: bool = False
    self_calibrate: bool = True
    min_information_ratio: float = 0.2
    max_window_doublings: int = 0
    average_members: bool = False
    separate_member_error: bool = True
    flat_evidence_ratio: float = 0.2
    flat_min_evidence: float = 1.0
    geometric_coupling: bool = True
    rescale_at_line_fits: bool = True
    weigh_member_fits: bool = False

    def __post_init__(self) -> None:
        if self.angular_step is not None and not (np.isfinite(self.angular_step) and self.angular_step > 0):
            raise ConfigError(f"matcher angular_step must be positive, got {self.angular_step}")
        if not (np.isfinite(self.temperature) and self.temperature > 0):
            raise ConfigError(f"matcher temperature must be positive, got {self.temperature}")
        if not (0 < self.mass_epsilon < 1):
            raise ConfigError(f"matcher mass_epsilon must be in (0, 1), got {self.mass_epsilon}")
        if not (np.isfinite(self.border_drop) and self.border_drop >= 0):
            raise ConfigError(f"matcher border_drop must be >= 0, got {self.border_drop}")
        if not (0 < self.border_ratio <= 1):
            raise ConfigError(f"matcher border_ratio must be in (0, 1], got {self.border_ratio}")
        if not (self.degenerate_sigma_xy > 0 and self.degenerate_sigma_theta > 0):
            raise ConfigError("matcher degenerate sigmas must be positive")
        if not (np.isfinite(self.min_information_ratio) and self.min_information_ratio >= 0):
            raise ConfigError(f"matcher min_information_ratio must be >= 0, got {self.min_information_ratio}")
        if not (np.isfinite(self.flat_evidence_ratio) and 0 <= self.flat_evidence_ratio <= 1):
            raise ConfigError(f"matcher flat_evidence_ratio must be in [0, 1], got {self.flat_evidence_ratio}")
        if not np.isfinite(self.flat_min_evidence):
            raise ConfigError(f"matcher flat_min_evidence must be finite, got {self.flat_min_evidence}")
        if not (0 <= self.max_window_doublings <= 4):
            raise ConfigError(f"matcher max_window_doublings must be in [0, 4], got {self.max_window_doublings}")
        if not (0 <= self.max_depth <= 10):
            raise ConfigError(f"matcher max_depth must be in [0, 10], got {self.max_depth}")
        if isinstance(self.method, str):
            object.__setattr__(self, "method", SearchMethod(self.method))


@dataclass(frozen=True)
class MatchResult:
    """Outcome of one match.

    - ``pose (3,)``: sub-cell estimate (weighted mean of the surface) of the scan's robot pose in the table frame:
      the relative pose ``between(x_ref, x_scan)``.
    - ``covariance (3,3)``: in the GTSAM Pose2 tangent at ``pose`` (``true = pose * Exp(xi)``, body frame of the
      matched scan pose): the noise model of ``BetweenFactorPose2(ref, scan, pose)``. Full 3x3 with cross terms;
      degenerate directions carry the inflated sigma.
    - ``covariance_table (3,3)``: the same uncertainty on the table-frame axes ``(dx, dy, dtheta)`` of the search.
    - ``degenerate (3,) bool``: along the table-frame axes x, y, theta: the surface mass reached the window border
      and the surface stays flat beyond it, or the points' geometry leaves the direction unconstrained (or, with
      ``beyond_window_degenerate``, the refined peak lies beyond the window).
    - ``border_ratio (3,)``: border-plane mass / heaviest-plane mass per axis (the degeneracy statistic).
    - ``best_pose (3,)``, ``score``: the grid pose with the highest score and that score ``s_max``.
    - ``mean_score``: ``score / sum(w)`` (per-point log-likelihood; 0 = every point on a reference point).
    - ``n_points``: points with positive weight; ``evaluated``: poses/nodes scored; ``n_window``: grid poses in
      the window; ``n_support``: poses carrying the covariance mass; ``angular_step`` (rad); ``temperature``.
    - ``variance_factor``: the factor the table's point Gaussians were rescaled by (1 = the table as built;
      ``score`` / ``mean_score`` are always those of the table as built, so they stay comparable across matches;
      ``best_pose`` and the surface are the rescaled table's); ``information_ratio``: smallest ratio of geometric
      to surface information over directions (below ``min_information_ratio``: degenerate); ``spread_excess
      (3,3)``: the covariance added for residuals that err together (table axes); ``window_doublings``: how many
      times the window was widened because the surface mass reached its border (``n_window`` and the border
      statistics are then those of the widened window).
    """

    pose: np.ndarray
    covariance: np.ndarray
    covariance_table: np.ndarray
    score: float
    mean_score: float
    best_pose: np.ndarray
    n_points: int
    degenerate: np.ndarray
    border_ratio: np.ndarray
    evaluated: int
    n_window: int
    n_support: int
    angular_step: float
    temperature: float
    method: SearchMethod
    variance_factor: float = 1.0
    information_ratio: float = math.inf
    spread_excess: np.ndarray | None = None
    window_doublings: int = 0


@dataclass(frozen=True)
class _Problem:
    """One match, prepared: rotated base cell indices per angle and the padded pyramid."""

    flat_base: np.ndarray  # (A, n) int64 flat index into padded grids at offset (0, 0), window angles
    weights: np.ndarray  # (n,)
    levels: list  # padded pyramid grids (flattened views)
    row: int  # padded grid width
    nx: int
    ny: int
    na: int
    step: float
    points_xy: np.ndarray  # (n, 2) scan points used (robot frame)
    prior: np.ndarray  # (3,)
    origin: tuple  # table origin (x, y)
    resolution: float
    pad: int
    height: int  # padded grid rows


class CorrelativeScanMatcher:
    """Olson-style correlative matcher; see the module docstring for frames and the score."""

    def __init__(self, config: MatcherConfig | None = None):
        self.config = config or MatcherConfig()

    def match(
        self,
        scan: Scan,
        table: LookupTable,
        prior_pose: np.ndarray,
        window: SearchWindow | None = None,
        method: SearchMethod | None = None,
    ) -> MatchResult:
        """Match ``scan`` (robot frame) against ``table`` (reference frame) around ``prior_pose`` (reference frame)."""
        cfg = self.config
        window = window or cfg.window
        method = method or cfg.method
        if not isinstance(scan, Scan):
            raise InputError(f"match expects a Scan, got {type(scan).__name__}")
        if not isinstance(table, LookupTable):
            raise InputError(f"match expects a LookupTable, got {type(table).__name__}")
        prior = se2.as_poses(prior_pose, "prior_pose").reshape(3)
        use = scan.weights > 0
        n = int(use.sum())
        if n == 0:
            raise InputError("scan has no point with positive weight")
        pts = scan.points_xy[use]
        w = scan.weights[use].astype(float)
        res = table.resolution
        max_range = float(np.max(np.hypot(pts[:, 0], pts[:, 1])))
        step = cfg.angular_step or cartographer_angular_step(max_range, res)
        nx = int(math.ceil(window.x / res - 1e-9))
        ny = int(math.ceil(window.y / res - 1e-9))
        na = int(math.ceil(window.theta / step - 1e-9))
        prob = self._prepare(pts, w, table, prior, nx, ny, na, step, method)
        n_window = (2 * na + 1) * (2 * nx + 1) * (2 * ny + 1)
        cutoff = cfg.temperature * (math.log(n_window) + math.log(1.0 / cfg.mass_epsilon))
        depth = min(cfg.max_depth, _depth_for(nx, ny))
        ka, kx, ky, s, evaluated = _search(prob, method, cutoff, depth)
        score = float(s.max())
        factor, info, spread, polished, doublings = 1.0, None, np.zeros((3, 3)), None, 0
        if cfg.self_calibrate and table.points_xy is not None:
            best = _grid_pose(prob, ka, kx, ky, s)
            k_hat, info, spread, polished = _calibration(table, pts, w, best)
            if k_hat > _RESCALE_TOLERANCE:
                # The residuals at the optimum are wider than the table assumed (no or too small per-point
                # covariances, a submap whose members disagree): search again with the surface at that scale,
                # around the first optimum over 4 of its grid sigmas (the whole window if the mass gets near that
                # smaller window's border, so the degeneracy test sees the same window). The table is rebuilt at
                # that scale: a temperature on the table as built would keep its floor, which then cuts into the
                # residuals' own spread (measured: laser rooms without covariances NEES 1.2 instead of 2.2).
                factor = float(2.0 ** (math.ceil(4.0 * math.log2(k_hat)) / 4.0))
                # The factor was measured across the walls' line fits (``_calibration``), so the rescaled Gaussians
                # belong around those lines: around each noisy wall point, their max would be a plateau as wide as
                # the reference's own noise on top of the measured scale (a surface too wide: dense laser walls)
                search_table = table.rescaled(factor, stamp_line_fits=cfg.rescale_at_line_fits)
                halves = np.array([nx, ny, na])
                sd = _grid_sd(ka, kx, ky, s, cfg.temperature)
                local = np.minimum(halves, np.ceil(4.0 * math.sqrt(factor) * sd).astype(int) + 3)
                centre = prior + np.array([kx[np.argmax(s)] * res, ky[np.argmax(s)] * res, ka[np.argmax(s)] * step])
                for centre_, (lx, ly, la) in ((centre, local), (prior, halves)):
                    prob = self._prepare(pts, w, search_table, centre_, lx, ly, la, step, method)
                    n_local = (2 * la + 1) * (2 * lx + 1) * (2 * ly + 1)
                    cutoff = cfg.temperature * (math.log(n_local) + math.log(1.0 / cfg.mass_epsilon))
                    ka, kx, ky, s, more = _search(prob, method, cutoff, min(cfg.max_depth, _depth_for(lx, ly)))
                    evaluated += more
                    near = _near_border(ka, kx, ky, s, (lx, ly, la), cfg.temperature, cfg.border_ratio)
                    if not np.any(near & (np.array([lx, ly, la]) < halves)):
                        break
                prior = centre_
                # the Gauss-Newton optimum, its excess covariance and the geometry do not depend on the scale
                info = info / factor
            else:
                search_table = table
            if cfg.max_window_doublings > 0:
                prob, prior, (ka, kx, ky, s), cutoff, n_window, more, doublings = self._widen(
                    pts, w, search_table, prob, prior, (ka, kx, ky, s), cutoff, n_window, method, step,
                    se2.as_poses(prior_pose, "prior_pose").reshape(3), np.array([nx, ny, na]))
                evaluated += more
        return self._result(prob, prior, table, ka, kx, ky, s, evaluated, n_window, w, method, cutoff, score,
                            factor, info, spread, polished, doublings)

    def _widen(self, pts, w, table, prob, prior, surface, cutoff, n_window, method, step, prior0, halves0):
        """Double the half-width of every axis whose surface mass reaches the window border (``_near_border``)
        and search again around the same centre, up to ``max_window_doublings`` times. A wide peak is thereby
        measured, not clipped. The widened search is kept only when it contains the peak: no axis' mass at its
        border after the last doubling, no border pose scoring within the drop limit of ``_result`` (a second
        peak or a ridge, e.g. an oblique corridor that widening x only extends into y), and its optimum the
        first search's (within 1.5 grid steps) and inside the caller's window (``prior0 ± halves0`` steps): a
        better pose elsewhere is another peak, not this one's spread. Otherwise the caller's window stands, with its border flags. (A border pose scoring
        nearly as well as the optimum with little mass between -- the drop test alone -- is a second peak, not a
        clipped one: it does not widen.)"""
        cfg = self.config
        evaluated = doublings = 0
        res = table.resolution
        limit0 = halves0 * np.array([res, res, step])
        original = (prob, surface, cutoff, n_window)
        drop_limit = cfg.border_drop * float(w.sum())
        while True:
            ka, kx, ky, s = surface
            halves = np.array([prob.nx, prob.ny, prob.na])
            grow = _near_border(ka, kx, ky, s, halves, cfg.temperature, cfg.border_ratio) & (halves > 0)
            if doublings:  # a widened window must also be free of near-optimal border poses
                grow |= _border_drop(kx, ky, ka, s, halves, min(drop_limit, cutoff))
            if not grow.any():
                break
            if doublings == cfg.max_window_doublings:
                if doublings:
                    # the widened surface still reaches (or nearly scores at) a border: a flat direction, or a
                    # ridge that widening only extends into the other axes (an oblique corridor); the caller's
                    # window and its flags stand
                    prob, surface, cutoff, n_window = original
                    doublings = 0
                break
            wide = np.where(grow, 2 * halves, halves)
            wide[2] = min(wide[2], max(halves[2], int((math.pi - 1e-6) / step)))  # never past +-pi
            if np.array_equal(wide, halves):
                break
            nxt = self._prepare(pts, w, table, prior, int(wide[0]), int(wide[1]), int(wide[2]), step, method)
            n_wide = int(np.prod(2 * wide + 1))
            cut = cfg.temperature * (math.log(n_wide) + math.log(1.0 / cfg.mass_epsilon))
            found = _search(nxt, method, cut, min(cfg.max_depth, _depth_for(int(wide[0]), int(wide[1]))))
            evaluated += found[4]
            best = _grid_pose(nxt, *found[:4])
            moved = best - _grid_pose(original[0], *original[1])
            outside = best - prior0
            moved[2], outside[2] = se2.wrap(moved[2]), se2.wrap(outside[2])
            if np.any(np.abs(moved) > 1.5 * np.array([res, res, step])) or np.any(np.abs(outside) > limit0 + 1e-9):
                # the optimum moved, or left the caller's window: a better pose elsewhere in the widened window is
                # another peak (a corridor's overlap edge, a repeated structure), not the spread of this one
                prob, surface, cutoff, n_window = original
                doublings = 0
                break
            prob, surface, cutoff, n_window = nxt, found[:4], cut, n_wide
            doublings += 1
        return prob, prior, surface, cutoff, n_window, evaluated, doublings

    # -- preparation ---------------------------------------------------------------------------------------------

    def _prepare(self, pts, w, table, prior, nx, ny, na, step, method: SearchMethod | None = None) -> _Problem:
        """The rotated cell indices and the padded table; ``method`` ``EXHAUSTIVE``: only the pyramid's level 0
        (the only one it and the refinement read; the padding stays that of the full depth, so the indices are
        the same), else every level."""
        depth = min(self.config.max_depth, _depth_for(nx, ny))
        big = 2**depth
        nmax = max(nx, ny) + 1  # +1: the sharp-peak refinement looks one step beyond the window
        pad = _round_pad(2 * nmax + big)
        levels = table.pyramid(pad, 0 if method is SearchMethod.EXHAUSTIVE else depth)
        h, wd = table.shape
        row = wd + 2 * pad
        angles = prior[2] + step * np.arange(-na, na + 1)
        res = table.resolution
        # Cell of each rotated point, flat in the padded grid (compiled). Points that never reach the table within
        # the window are clamped to where they still only see the floor.
        flat = np.empty((len(angles), len(pts)), np.int64)
        _kernels().cell_indices(prior, np.cos(angles), np.sin(angles), np.ascontiguousarray(pts[:, 0]),
                                np.ascontiguousarray(pts[:, 1]), float(table.origin_x), float(table.origin_y),
                                float(res), float(-nmax - big), float(wd + nmax), float(h + nmax), pad, row, flat)
        return _Problem(flat, w, [lv.reshape(-1) for lv in levels], row, nx, ny, na, step,
                        pts, prior, (table.origin_x, table.origin_y), res, pad, h + 2 * pad)

    # -- covariance ----------------------------------------------------------------------------------------------

    def _result(self, prob, prior, table, ka, kx, ky, s, evaluated, n_window, w, method, cutoff, score, factor,
                info, spread, polished, doublings=0) -> MatchResult:
        cfg = self.config
        res = table.resolution
        temp = cfg.temperature
        ibest = int(np.argmax(s))
        s_max = float(s[ibest])
        p = np.exp((s - s_max) / temp)
        scale = np.array([res, res, prob.step])
        halves = (prob.nx, prob.ny, prob.na)
        # p normalised, the offsets of the poses, and per axis the border plane's share of the heaviest plane's
        # mass (ratio) and how close the best border pose scores to the optimum (drop), compiled
        off, ratio, drop = np.empty((len(s), 3)), np.empty(3), np.empty(3)
        n_support = _kernels().surface_statistics(p, kx, ky, ka, s, s_max, np.array(halves), float(res),
                                                  float(prob.step), off, ratio, drop)
        drop_limit = min(cfg.border_drop * float(w.sum()), cutoff)
        # Mass at the border, or a border plane scoring nearly as well as the optimum (a flat direction whose
        # surface is rippled by the max-over-points table, so exp(s/T) lands on random interior bumps).
        degenerate = (ratio >= cfg.border_ratio) | (drop < drop_limit)
        mean = p @ off
        d = off - mean
        cov = (d * p[:, None]).T @ d
        if cfg.flat_evidence_ratio > 0 and degenerate.any():
            # ... but only where the surface is flat beyond the border too: a peak merely near the border (or
            # wide) keeps its surface covariance
            degenerate &= _flat_beyond(prob, off[ibest], cov + np.diag(scale**2 / 12.0), scale, halves, w,
                                       cfg.flat_min_evidence, cfg.flat_evidence_ratio)
        sharp = np.sqrt(np.diag(cov)) < 0.5 * scale
        # Grid quantisation: the true pose lies anywhere in its grid cell (variance step^2/12 per axis).
        cov += np.diag(scale**2 / 12.0)
        # A direction in which the surface claims far more information than the points' geometry can give (a
        # corridor's walls, rippled along the track by the max-over-points grid and the range cut) is degenerate
        # whatever the surface's shape: those axes are never refined.
        geometric, info_ratio = _geometric_degeneracy(cov, info, scale, cfg.min_information_ratio, halves)
        degenerate = degenerate | geometric
        fixed = (degenerate & ~sharp) | geometric
        refined = None
        if (sharp & ~fixed).any():
            # Part of the peak is narrower than half a grid step: the grid moments cannot resolve it (nor a
            # 3-point fit: sharp peaks are ridged across x-theta). Re-sample exp(s/T) on finer local grids with a
            # bilinear table (they may reach beyond the window, so a sharp peak by the border is located).
            refined = _refine(prob, off[ibest], mean, cov, scale, sharp, fixed, temp, cfg.border_ratio)
            # Optionally, a refined peak beyond the window is not trusted: the window was never searched past
            # the border, and the surface may only rise towards it (e.g. a reference seen at the edge of the field
            # of view, whose overlap -- and score -- grows as the scan slides onto it). That axis is then
            # degenerate; the others are refined without it.
            beyond = np.zeros(3, bool)
            if cfg.beyond_window_degenerate and refined is not None:
                beyond = ~fixed & (np.abs(refined[0]) > np.array(halves) * scale)
            if beyond.any():
                fixed = fixed | beyond
                degenerate = degenerate | beyond
                refined = (
                    _refine(prob, off[ibest], mean, cov, scale, sharp, fixed, temp, cfg.border_ratio)
                    if (sharp & ~fixed).any() else None
                )
        if refined is None:
            fixed = degenerate.copy()
        fixed = fixed | geometric
        degenerate = fixed
        free = ~fixed
        # Regression of the free axes on the degenerate ones (the corridor direction) and the free axes'
        # conditional covariance given them.
        slope = (cov[free][:, fixed] @ np.linalg.inv(cov[fixed][:, fixed]) if fixed.any()
                 else np.zeros((int(free.sum()), 0)))  # (the same empty product, without inverting 0x0)
        cond = cov[free][:, free] - slope @ cov[fixed][:, free]
        # How the free axes follow the degenerate ones beyond the window (the coupling the large degenerate sigma is
        # spread with) comes from the points' geometry, not from the surface's regression inside the window: a
        # corridor's rippled ridge gives a spurious x-theta / x-y slope that the 10 m sigma turns into metres
        coupling = _geometric_coupling(info, free, fixed) if cfg.geometric_coupling else None
        mean = mean.copy()
        if refined is not None:
            cond = refined[1][free][:, free]
            # refined at the best grid value of the fixed axes: follow the regression to their mean
            mean[free] = refined[0][free] + slope @ (mean[fixed] - off[ibest][fixed])
        # The finest refinement level resolves 1/16 of a grid step: no variance below that level's quantisation
        # is meaningful, and clipping there keeps a nearly flat refined surface from giving an indefinite matrix.
        cond = _clip_eigenvalues(cond, float(np.min((scale[free] / 16.0) ** 2 / 12.0)) if free.any() else 0.0)
        # residuals that err together (``_calibration``'s sandwich excess) carry less information than the
        # surface, built as if every point were independent, says
        cond = cond + spread[free][:, free]
        cov = _assemble(cond, slope if coupling is None else coupling, free, fixed, cfg.degenerate_sigma_xy,
                        cfg.degenerate_sigma_theta)
        pose = prior + mean
        if polished is not None and not fixed.any() and table.narrow_gaussians(factor):
            # With point Gaussians narrower than a cell the surface mean carries the grid's own error (cell-centred
            # Gaussians, a max-over-points envelope: millimetres that are not in its spread); the Gauss-Newton
            # optimum of the point/line residuals does not. Take it when the surface supports it (within 3 sigma),
            # i.e. on the same peak. (Wide Gaussians, e.g. radar: the surface is the better likelihood.)
            d = polished - pose
            d[2] = se2.wrap(d[2])
            if d @ np.linalg.solve(cov, d) < 9.0:
                pose = polished.copy()
        if cfg.self_calibrate and table.member_ids is not None:
            # the reference frame itself is only as good as its members agree (a submap's pose jitter), averaged
            # over as many members as the point Gaussians blend (``_members_averaged``)
            move = np.array([[1.0, 0.0, -pose[1]], [0.0, 1.0, pose[0]], [0.0, 0.0, 1.0]])
            split = table.member_split(cfg.weigh_member_fits) if cfg.separate_member_error else None
            if split is not None:
                # the members' pose jitter is blended, their matching error is the scan's own (``_member_split``)
                jitter = split[0] / _members_averaged(table, split[0], factor) + split[1]
            else:  # fewer than 3 members, no overlap, or the split off: the member term of ``_member_pose_cov``
                jitter = table.member_pose_cov()
                if cfg.average_members:
                    jitter = jitter / _members_averaged(table, jitter, factor)
            cov = cov + move @ jitter @ move.T
        pose[2] = float(se2.wrap(pose[2]))
        best = prior + off[ibest]
        best[2] = float(se2.wrap(best[2]))
        jac = np.eye(3)
        jac[:2, :2] = se2.rotation(pose[2]).T
        cov_body = jac @ cov @ jac.T
        cov_body = 0.5 * (cov_body + cov_body.T)
        spread = np.array(spread, dtype=float)
        for arr in (pose, best, cov, cov_body, degenerate, ratio, spread):
            arr.setflags(write=False)
        return MatchResult(
            pose=pose,
            covariance=cov_body,
            covariance_table=cov,
            score=score,
            mean_score=score / float(w.sum()),
            best_pose=best,
            n_points=len(w),
            degenerate=degenerate,
            border_ratio=ratio,
            evaluated=int(evaluated),
            n_window=int(n_window),
            n_support=int(n_support),
            angular_step=float(prob.step),
            temperature=float(temp),
            method=method,
            variance_factor=float(factor),
            information_ratio=float(info_ratio),
            spread_excess=spread,
            window_doublings=int(doublings),
        )


_FINE = np.stack(np.meshgrid(*(np.arange(-4, 5) / 4.0,) * 3, indexing="ij"), -1).reshape(-1, 3)  # x, y, theta


def _refine(prob: _Problem, best: np.ndarray, mean: np.ndarray, cov: np.ndarray, scale: np.ndarray,
            sharp: np.ndarray, fixed: np.ndarray, temp: float, border: float, levels: int = 3):
    """Moments of ``exp(s/T)`` on finer local grids (9 samples per axis) with a bilinearly interpolated table.

    Sharp axes (grid std below half a step) are re-sampled over ``best ± 1 step`` and zoomed by 4 per level while
    still unresolved; other free axes span ``mean ± 4 std``; ``fixed`` axes (degenerate) stay at ``best``.
    Returns ``(mean (3,), covariance (3,3))`` of the free axes (fixed rows/columns are zero) or None when the
    first local grid already clips the mass. A level clipping the mass widens its clipped axes (by 2, up to 3
    times) while no level is kept, else ends the refinement with the previous level. The whole loop is one
    compiled call (``_csm_kernels.refine``; each level ``_csm_kernels.refine_level``: ``p = exp((s - s_max) / T)``
    normalised over the bilinear scores ``s``, a free axis clipped when its marginal's end plane holds >= border x
    its largest plane, the moments of the offsets under ``p`` plus spacing^2 / 12 on the diagonal). Equal to the
    numpy expressions up to float summation order, and bit for bit to the former Python loop over one compiled
    call per level (tests/test_csm_speed.py).
    """
    out_mean, out_cov = np.empty(3), np.empty((3, 3))
    found = _kernels().refine(
        prob.levels[0], np.ascontiguousarray(prob.points_xy[:, 0]), np.ascontiguousarray(prob.points_xy[:, 1]),
        prob.weights, np.ascontiguousarray(prob.prior, dtype=float), float(prob.origin[0]), float(prob.origin[1]),
        float(prob.resolution), float(prob.pad), int(prob.row), int(prob.height), _FINE,
        *(np.ascontiguousarray(v, dtype=float) for v in (best, mean, cov, scale)),
        *(np.ascontiguousarray(v, dtype=bool) for v in (sharp, fixed)), float(temp), float(border), int(levels),
        out_mean, out_cov)
    return (out_mean, out_cov) if found else None


_CLUSTER = 1.0  # m; scan patches whose residuals may err together (the sandwich covariance's clusters)
_RESCALE_TOLERANCE = 1.25  # variance factors up to this are left to the table as built (one search, not two)
_GATE_PROB = 0.99  # residuals beyond this chi-square quantile (at the current scale) are outliers or clutter
# chi-square constants for 1 and 2 dof, as literals so that importing the matcher does not import scipy.stats
# (about a second); tests/test_csm_speed.py checks them against scipy.stats.chi2:
_GATE = {1: 6.6348966010212145, 2: 9.21034037197618}  # chi2.ppf(_GATE_PROB, d)
_TRUNCATED_MEAN = {1: 0.9247558993726854, 2: 0.9534831294344637}  # chi2.cdf(_GATE[d], d + 2) / _GATE_PROB
_MEDIAN = {1: 0.454936423119572, 2: 1.386294361119891}  # chi2.median(d)


def _member_pose_cov(table: LookupTable) -> np.ndarray:
    ids = table.member_ids
    out = np.zeros((3, 3))
    if ids is None:
        return out
    labels, inverse = np.unique(ids, return_inverse=True)
    n_members = len(labels)
    if n_members < 2:
        return out
    st = table.structure()
    pts = table.points_xy
    anchor = np.flatnonzero(inverse == 0)  # the lowest id: the submap's first scan, which defines its frame
    sel = np.flatnonzero(inverse != 0)
    j = anchor[_nearest(pts[anchor], pts[sel])]
    resid = pts[sel] - pts[j]
    _, m2, scaled, lin, per_point, g = _point_terms(table, st, pts[sel], np.zeros(3), j, resid)
    kf, inl = _variance_factor(m2, lin, np.ones(len(sel)), scaled)
    # weighted least squares per member against the anchor: residual = J delta_m
    g = g * inl[:, None]
    per_point = per_point * inl[:, None, None]
    member = inverse[sel]
    h = np.zeros((n_members, 3, 3))
    np.add.at(h, member, per_point)
    gm = np.zeros((n_members, 3))
    np.add.at(gm, member, g)
    acc = np.zeros((3, 3))
    for m in range(1, n_members):
        if np.trace(h[m]) <= 0:
            continue  # no overlap with the anchor: nothing measured
        # a ridge keeps directions the overlap does not constrain (a corridor's track) at zero misalignment
        hm = h[m] + 1e-6 * np.trace(h[m]) * np.eye(3)
        delta = np.linalg.solve(hm, gm[m])
        acc += np.outer(delta, delta) - kf * np.linalg.inv(hm)
    # members' misalignment second moment (the anchor's is zero); a scan matched against all of them sees about
    # their average
    moment = _clip_eigenvalues(acc / n_members, 0.0)
    return moment


def _member_split(table: LookupTable, weighted: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
    """``(jitter, error)``, both ``(3,3)`` about the table origin, or None (fewer than 3 members, no overlap).

    A member fitted against the anchor (``delta_m``, the same residual model, gate and ridge as
    ``_member_pose_cov``) is off by its pose jitter plus a matching error: ``E[delta delta^T] = J + E``. Fitted
    against another non-anchor member instead, ``delta_mk ~ delta_m - delta_k``; the inconsistency
    ``r = delta_mk - (delta_m - delta_k)`` holds three matching errors and no jitter, so ``E = E[r r^T] / 3`` over all
    such pairs. Returns the jitter ``J = mean(delta delta^T) - E`` in ``member_pose_cov``'s convention (averaged over
    all ``M`` members, the anchor's zero) and ``E`` minus the noise the fits claim (``A = kf H^-1``): the error a scan
    matched against these points makes beyond the noise the residual model admits (e.g. a wall's ripple read as
    along-track information), which the matched scan has too, whole, while it blends the members' jitter.

    ``weighted`` (``MatcherConfig.weigh_member_fits``): ``E`` and then ``J`` are instead the maximum-likelihood
    covariances of ``r ~ N(0, 3 E + A_mk + A_m + A_k)`` and ``delta_m ~ N(0, J + E + A_m)`` given each fit's own
    claimed noise (``_excess_covariance``), and a fit keeps zero misalignment along directions its overlap does not
    constrain (eigen-truncated instead of the ridge on an information the tilt correction can leave indefinite): a
    radar pair sharing one wall (metres of ``r`` at a claimed sigma of metres) then weighs nothing along it, where
    the plain moments take its metres for error. A direction no fit constrains gets no jitter.
    Members at exact poses (simulated radar posts / corridors) get ``J ~ 0``; a submap of jittered members, ``J``."""
    labels, inverse = np.unique(table.member_ids, return_inverse=True)
    n_members = len(labels)
    if n_members < 3:
        return None
    st = table.structure()
    pts = table.points_xy

    def fit(a, b):  # rigid misalignment of points ``a`` against points ``b`` and the noise the fit claims
        j = b[_nearest(pts[b], pts[a])]
        _, m2, scaled, lin, per_point, g = _point_terms(table, st, pts[a], np.zeros(3), j, pts[a] - pts[j])
        kf, inl = _variance_factor(m2, lin, np.ones(len(a)), scaled)
        h = np.einsum("n,nij->ij", inl.astype(float), per_point)
        g_sum = (g * inl[:, None]).sum(axis=0)
        if not weighted:
            if np.trace(h) <= 0:
                return None
            h = h + 1e-6 * np.trace(h) * np.eye(3)  # the ridge of ``_member_pose_cov``
            return np.linalg.solve(h, g_sum), kf * np.linalg.inv(h)
        vals, vecs = _eigh(0.5 * (h + h.T))
        if vals[-1] <= 0:
            return None
        # directions the overlap does not constrain (the tilt correction of ``_point_terms`` can leave them at or
        # below zero) keep zero misalignment and an "unmeasured" noise
        good = vals > _MEMBER_FIT_MIN * vals[-1]
        delta = (vecs[:, good] / vals[good]) @ (vecs[:, good].T @ g_sum)
        return delta, (vecs * (kf / np.where(good, vals, _MEMBER_FIT_MIN * vals[-1]))) @ vecs.T

    members = [np.flatnonzero(inverse == m) for m in range(n_members)]  # 0: the anchor
    to_anchor = {m: fit(members[m], members[0]) for m in range(1, n_members)}
    fitted = [m for m, f in to_anchor.items() if f is not None]
    r, noise_r = [], []
    for m in fitted:
        for k in fitted:
            if k < m and (pair := fit(members[m], members[k])) is not None:
                r.append(pair[0] - (to_anchor[m][0] - to_anchor[k][0]))
                noise_r.append(pair[1] + to_anchor[m][1] + to_anchor[k][1])
    if not r:
        return None
    delta = np.array([to_anchor[m][0] for m in fitted])
    noise = np.array([to_anchor[m][1] for m in fitted])
    if weighted:
        error = _excess_covariance(np.array(r), np.array(noise_r)) / 3.0
        return _excess_covariance(delta, noise + error) * len(fitted) / n_members, error
    error = np.mean([np.outer(x, x) for x in r], axis=0) / 3.0
    moment = np.mean([np.outer(d, d) for d in delta], axis=0)
    jitter = _clip_eigenvalues(moment - error, 0.0) * len(fitted) / n_members
    return jitter, _clip_eigenvalues(error - noise.mean(axis=0), 0.0)


_MEMBER_FIT_MIN = 1e-6  # a member fit's direction with less than this share of its largest information is unmeasured
_SYM = np.zeros((6, 3, 3))  # a basis of the symmetric 3x3 matrices: the diagonal, then the pairs (0,1) (0,2) (1,2)
for _a, (_i, _j) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
    _SYM[_a, _i, _j] = _SYM[_a, _j, _i] = 1.0
del _a, _i, _j


def _excess_covariance(y: np.ndarray, noise: np.ndarray, iterations: int = 30) -> np.ndarray:
    """Maximum-likelihood ``S (3,3)`` (positive semi-definite) of ``y_p ~ N(0, noise_p + S)``, ``y (P,3)``,
    ``noise (P,3,3)`` known, by Fisher scoring from ``S = 0`` (the first step is the information-weighted moment
    ``y y^T - noise``). Each ``y_p`` informs ``S`` only in the directions its own noise leaves room for; a direction
    no ``y_p`` measures stays at zero."""
    s = np.zeros((3, 3))
    basis = _SYM.reshape(6, 9)
    for _ in range(iterations):
        vi = np.linalg.inv(noise + s)
        viy = np.einsum("pij,pj->pi", vi, y)
        # score and Fisher information of the six free entries of S: sum_p tr(V^-1 D_a V^-1 D_b) is
        # vec(D_a)^T (sum_p V^-1 (x) V^-1) vec(D_b) (V^-1 symmetric)
        score = basis @ (np.einsum("pi,pj->ij", viy, viy) - vi.sum(axis=0)).reshape(9)
        fisher = basis @ np.einsum("pik,pjl->ijkl", vi, vi).reshape(9, 9) @ basis.T
        step = np.linalg.lstsq(fisher, score, rcond=1e-9)[0]
        new = _clip_eigenvalues(s + np.einsum("a,aij->ij", step, _SYM), 0.0)
        done = np.allclose(new, s, rtol=1e-4, atol=1e-12)
        s = new
        if done:
            break
    return s


def _members_averaged(table: LookupTable, jitter: np.ndarray, factor: float) -> float:
    """How many of a submap's ``M`` members a match averages over, in ``[1, M]``.

    A scan matched against ``M`` members that each sit off by an independent ``delta_m`` (covariance ``J``, the
    anchor exact) lands on a blend of them. Where the table's point Gaussians (variance ``s2``: the median of
    ``tr(C_j) / 2`` times the variance factor the match used) are wide against the members' disagreement
    (``d2 = J_xx + J_yy + J_tt * r2``, ``r2`` the points' mean squared distance from the anchor), every point's
    likelihood blends all members and the pose error is their average, covariance ``J / M`` (radar); where they
    are narrow, each point locks onto one member's copy of the wall and the pose error is one member's, ``J``
    (laser). In between: ``1 + (M - 1) * s2 / (s2 + d2)``. (Measured, simulated: radar submaps of 8 members take
    ``J / M``-like values, laser submaps of 5 ``J``-like: ``benchmarks/results/csm_calibration.md``.)
    """
    labels = np.unique(table.member_ids)
    if len(labels) < 2:
        return 1.0
    if "point_var" not in table._derived:
        c = table.point_cov
        table._derived["point_var"] = float(np.median(0.5 * (c[:, 0, 0] + c[:, 1, 1])))
        table._derived["radius2"] = float(np.mean(np.sum(table.points_xy**2, axis=1)))
    s2 = factor * table._derived["point_var"]
    d2 = float(jitter[0, 0] + jitter[1, 1] + jitter[2, 2] * table._derived["radius2"])
    if d2 <= 0:
        return 1.0
    return 1.0 + (len(labels) - 1) * s2 / (s2 + d2)


def _point_terms(table: LookupTable, st: "_Structure", q: np.ndarray, pose: np.ndarray, j: np.ndarray,
                 resid: np.ndarray | None = None):
    """Per scan point ``q (n,2)`` (reference frame, about ``pose (3,)``) against reference point ``j (n,)``, in one
    compiled pass (``_csm_kernels.point_terms``). Returns ``(resid (n,2), m2 (n,), scaled (n,), lin (n,), info
    (n,3,3), grad (n,3))``:

    - ``resid``: as given, else to the reference point, or, where ``j`` lies on a line, to the line (its
      neighbourhood's centroid): the nearest of many noisy wall points is closer than the wall, which would make
      the residual scale look smaller than it is;
    - ``m2``: squared Mahalanobis residual against ``C_j`` (1 dof across a line: ``(n . r)^2 / var_n``,
      ``var_n = n^T C_j n``; 2 dof elsewhere: ``r^T C_j^-1 r``); ``scaled``: ``m2`` over its chi-square median
      (``_MEDIAN``); ``lin``: whether ``j`` is a line point;
    - ``info``: Gauss-Newton information ``J^T C^-1 J`` (2 dof) or ``J^T n n^T J / var_n`` (line), with
      ``J = [I, dR/dtheta p]`` (``dR/dtheta p = (-(q_y - t_y), q_x - t_x)``). A fitted normal is tilted by noise
      (variance ``st.normal_var[j]``), which alone would lend a wall information along itself
      (``E[n n^T] = n n^T + tilt_var t t^T``): that expected part is subtracted, so a straight corridor's
      along-track information sums to about zero instead of to the normals' noise;
    - ``grad``: ``J^T C^-1 r`` (2 dof) or ``J^T n (n . r) / var_n`` (line).
    """
    n = len(q)
    to_lines = resid is None
    resid = np.empty((n, 2)) if to_lines else resid
    m2, scaled, lin = np.empty(n), np.empty(n), np.empty(n, bool)
    info, grad = np.empty((n, 3, 3)), np.empty((n, 3))
    _kernels().point_terms(q, np.asarray(pose, dtype=float), resid, j, to_lines, table.points_xy, st.centres,
                           st.linear, st.normals, st.normal_var, table.point_cov, _MEDIAN[1], _MEDIAN[2], m2, scaled,
                           lin, info, grad)
    return resid, m2, scaled, lin, info, grad


def _variance_factor(m2: np.ndarray, lin: np.ndarray, w: np.ndarray, scaled: np.ndarray) -> tuple[float, np.ndarray]:
    """Robust a-posteriori variance factor of squared residuals ``m2`` (1 dof where ``lin``, else 2; ``scaled``:
    over their chi-square medians, from ``_point_terms``) and the inlier mask: mean per dof over the residuals
    inside the ``_GATE_PROB`` gate at the current factor, corrected for that truncation, iterated from the
    ``w``-weighted median of ``scaled`` (compiled after the sort: ``_csm_kernels.variance_factor``)."""
    inl = np.empty(len(m2), bool)
    k = _kernels().variance_factor(m2, lin, w, scaled, np.argsort(scaled), _GATE[1], _GATE[2], _TRUNCATED_MEAN[1],
                                   2 * _TRUNCATED_MEAN[2], inl)
    return float(k), inl


def _grid_sd(ka, kx, ky, s, temp) -> np.ndarray:
    """Per-axis standard deviation (in grid steps) of ``exp((s - s_max) / T)`` over the returned poses."""
    p = np.exp((s - s.max()) / temp)
    p /= p.sum()
    k = np.stack([kx, ky, ka], axis=1).astype(float)
    return np.sqrt(np.maximum(p @ k**2 - (p @ k) ** 2, 0.0))


def _near_border(ka, kx, ky, s, halves, temp, border_ratio) -> np.ndarray:
    """Per axis: does the surface mass on a window-border plane reach ``border_ratio`` of the heaviest plane's?"""
    p = np.exp((s - s.max()) / temp)
    out = np.zeros(3, bool)
    for axis, (k, half) in enumerate(zip((kx, ky, ka), halves)):
        if half > 0:
            marg = np.bincount(k + half, weights=p, minlength=2 * half + 1)
            out[axis] = max(marg[0], marg[-1]) >= border_ratio * marg.max()
    return out


_PROBE = np.stack(np.meshgrid(*(np.arange(-1, 2),) * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)


def _point_scores(prob: _Problem, offsets: np.ndarray) -> np.ndarray:
    """Per-point bilinear log-likelihoods ``(M, n)`` at poses ``prior + offsets (M,3)`` (their ``weights``-weighted
    sum is the pose's score)."""
    th = prob.prior[2] + offsets[:, 2]
    v = np.empty((len(offsets), len(prob.points_xy)))
    _kernels().bilinear(prob.levels[0], prob.prior[0] + offsets[:, 0], prob.prior[1] + offsets[:, 1], np.cos(th),
                        np.sin(th), np.ascontiguousarray(prob.points_xy[:, 0]),
                        np.ascontiguousarray(prob.points_xy[:, 1]), float(prob.origin[0]), float(prob.origin[1]),
                        float(prob.resolution), float(prob.pad), int(prob.row), int(prob.height), v)
    return v


def _flat_beyond(prob: _Problem, best: np.ndarray, cov: np.ndarray, scale: np.ndarray, halves, w: np.ndarray,
                 min_evidence: float, evidence_ratio: float) -> np.ndarray:
    """Per axis: is the surface flat along it, judged a whole window half-width away from the peak?

    From the best grid pose, the pose is moved by the axis' window half-width along the axis' ridge (the other
    axes follow their regression on it, ``cov[:, a] / cov[a, a]``), to either side, and the best of the 27 poses
    one grid step around each end is taken (a rippled ridge, a ridge direction slightly off). The evidence of a
    peak along the axis is the t-statistic of the points' log-likelihood drops ``L_i(peak) - L_i(end)``
    (weighted mean over its standard error), the smaller of the two sides: along a flat direction (a corridor's
    track) the points land on other reference points as often as they leave theirs, and the drops average ~0
    even where their sum is several log-likelihood units (radar clutter, a rippled grid). An axis is flat when
    its evidence is below ``min_evidence`` or below ``evidence_ratio`` times the strongest axis' evidence. A
    handful of score evaluations (7 x 27 poses), not a second search. An axis the window does not search (zero
    half-width) stays flat: the match says nothing about it."""
    searched = np.asarray(halves) > 0
    w_sum = float(w.sum())
    n_eff = w_sum**2 / float(w @ w)
    at_peak = _point_scores(prob, best + _PROBE * scale)
    peak = at_peak[int(np.argmax(at_peak @ w))]
    evidence = np.full(3, np.inf)
    for axis in np.flatnonzero(searched):
        ridge = cov[:, axis] / cov[axis, axis]
        reach = halves[axis] * scale[axis]
        for side in (-1.0, 1.0):
            ends = _point_scores(prob, best + side * reach * ridge + _PROBE * scale)
            fall = peak - ends[int(np.argmax(ends @ w))]
            mu = float(w @ fall) / w_sum
            sd = math.sqrt(max(float(w @ (fall - mu) ** 2) / w_sum, 1e-300))
            evidence[axis] = min(evidence[axis], mu / sd * math.sqrt(n_eff))
    finite = searched & np.isfinite(evidence)
    strongest = float(evidence[finite].max()) if finite.any() else 0.0
    return ~searched | (evidence < min_evidence) | (evidence < evidence_ratio * strongest)


def _border_drop(kx, ky, ka, s, halves, limit: float) -> np.ndarray:
    """Per axis: does the best pose on a window-border plane score within ``limit`` of the optimum?"""
    out = np.zeros(3, bool)
    s_max = float(s.max())
    for axis, k in enumerate((kx, ky, ka)):
        on = np.abs(k) == halves[axis]
        out[axis] = bool(halves[axis] > 0 and on.any() and s_max - float(s[on].max()) < limit)
    return out


def _search(prob: _Problem, method: SearchMethod, cutoff: float, depth: int):
    if method is SearchMethod.EXHAUSTIVE:
        return _exhaustive(prob, cutoff)
    return _branch_and_bound(prob, cutoff, depth)


def _grid_pose(prob: _Problem, ka, kx, ky, s) -> np.ndarray:
    """The best grid pose (reference frame)."""
    i = int(np.argmax(s))
    return prob.prior + np.array([kx[i] * prob.resolution, ky[i] * prob.resolution, ka[i] * prob.step])


def _calibration(table: LookupTable, points_xy: np.ndarray, w: np.ndarray, pose: np.ndarray, iterations: int = 2):
    """A-posteriori variance factor, geometric information and correlated-residual factor near ``pose``.

    Each scan point's residual to its nearest reference point ``j`` is measured against the Gaussian ``C_j`` the
    table assumed: across the line (to the neighbourhood's centroid) for a reference point whose neighbourhood is
    a line (1 dof: along a wall the nearest point is arbitrary), in full otherwise (2 dof). A few Gauss-Newton
    steps on those residuals move the grid pose to the sub-cell optimum first (a grid pose up to half a cell off
    would inflate them). Returns:

    - ``k``: the robust weighted mean of the squared Mahalanobis residuals per dof (``_variance_factor``);
    - ``info (3,3)``: the Gauss-Newton information of the inlier residuals at the table's scale (table axes),
      ``sum_i w_i J_i^T C^-1 J_i`` with ``J = n^T [I, dR/dtheta p]`` on a line, ``[I, dR/dtheta p]`` elsewhere;
    - ``pose``: the Gauss-Newton pose (reference frame);
    - ``excess (3,3)``: the covariance the residuals' scores show beyond independent residuals of scale ``k``: the
      cluster-robust "sandwich" ``H^-1 M H^-1`` (``M``: scatter of the scores summed over ``_CLUSTER`` m patches of
      the scan) minus the model ``k H^-1``, kept where positive. Neighbouring points that err together (one
      mis-associated post, a reference wall realised by a few noisy points) carry less than their count says.
    """
    st = table.structure()
    pose = np.asarray(pose, dtype=float).copy()
    points_xy = np.ascontiguousarray(points_xy, dtype=float).reshape(-1, 2)
    passes = _CalibrationPass(table, st, points_xy, w)
    for it in range(iterations + 1):
        q, j, k, inl, per_point, g, h, g_sum = passes.run(pose)
        if it == iterations or not inl.any():
            info = np.einsum("n,nij->ij", w * inl * st.supported[j], per_point)
            break
        vals, vecs = _eigh(0.5 * (h + h.T))
        good = vals > 1e-6 * max(vals[-1], 1e-300)  # unconstrained directions (a corridor's track) stay put
        step = -(vecs[:, good] / vals[good]) @ (vecs[:, good].T @ g_sum)
        step = np.clip(step, -table.resolution, table.resolution)  # a linearisation, not a search
        pose = pose + step
    excess = np.zeros((3, 3))
    if inl.sum() > 3:
        cell = np.floor(q[inl] / _CLUSTER).astype(np.int64)
        cluster = _patch_labels(cell)
        n_c = int(cluster.max()) + 1
        if n_c > 3:
            gc = np.zeros((n_c, 3))
            np.add.at(gc, cluster.reshape(-1), g[inl])
            gc -= gc.mean(axis=0)
            meat = gc.T @ gc * n_c / (n_c - 1)
            vals, vecs = _eigh(0.5 * (h + h.T))
            good = vals > 1e-6 * max(vals[-1], 1e-300)
            white = vecs[:, good] / np.sqrt(vals[good])  # h^-1/2 on the constrained directions
            m_vals, m_vecs = _eigh(white.T @ meat @ white / k)
            # sandwich minus model, in the directions where the patches scatter more than independent residuals
            extra = (m_vecs * np.maximum(m_vals - 1.0, 0.0)) @ m_vecs.T
            excess = k * white @ extra @ white.T
    return float(k), info, excess, pose


class _CalibrationPass:
    """One pass of ``_calibration`` at a pose: the scan points moved by it (``q``), their nearest reference points
    (``j``), the variance factor ``k`` and inlier mask, the per-point information and the Gauss-Newton sums
    ``g = grad * (w * inl)[:, None]``, ``h = sum of (w * inl) * info``, ``g_sum = g.sum(axis=0)``.

    Up to ``_BRUTE_PAIRS`` (query, reference) pairs in one compiled call (``_csm_kernels.calibration_pass``) into
    buffers shared by the passes of one calibration (only the last pass' values are read after it); otherwise, or
    where that call leaves the decision to them (exact ties), the separate steps (k-d tree, numpy's sort): the same
    kernels in the same order, so both give the same bits."""

    def __init__(self, table: LookupTable, st: "_Structure", points_xy: np.ndarray, w: np.ndarray):
        self.table, self.st, self.points_xy, self.w = table, st, points_xy, w
        n = len(points_xy)
        self.fused = n * table.n_points <= _BRUTE_PAIRS
        if self.fused:
            self.buffers = (np.empty((n, 2)), np.empty(n, np.int64), np.empty((n, 2)), np.empty(n), np.empty(n),
                            np.empty(n, bool), np.empty((n, 3, 3)), np.empty((n, 3)), np.empty(n, bool),
                            np.empty((n, 3)), np.empty((3, 3)), np.empty(3))

    def run(self, pose: np.ndarray):
        table, st, points_xy, w = self.table, self.st, self.points_xy, self.w
        c, s = np.cos(pose[2]), np.sin(pose[2])
        if self.fused:
            q, j, resid, m2, scaled, lin, info, grad, inl, g, h, g_sum = self.buffers
            sorted_x, sorted_xy, order = table.x_sorted()
            k = _kernels().calibration_pass(pose, c, s, points_xy, w, sorted_x, sorted_xy, order, table.points_xy,
                                            st.centres, st.linear, st.normals, st.normal_var, table.point_cov,
                                            _MEDIAN[1], _MEDIAN[2], _GATE[1], _GATE[2], _TRUNCATED_MEAN[1],
                                            2 * _TRUNCATED_MEAN[2], q, j, resid, m2, scaled, lin, info, grad, inl, g,
                                            h, g_sum)
            if k >= 0:
                return q, j, float(k), inl, info, g, h, g_sum
        q = np.empty_like(points_xy)  # se2.transform_points(pose, points_xy), compiled
        _kernels().transform(pose, c, s, points_xy, q)
        j = _nearest(table.points_xy, q, st.tree)
        _, m2, scaled, lin, per_point, grad = _point_terms(table, st, q, pose, j)
        k, inl = _variance_factor(m2, lin, w, scaled)
        g, h, g_sum = np.empty((len(q), 3)), np.empty((3, 3)), np.empty(3)
        _kernels().gauss_newton_sums(w, inl, grad, per_point, g, h, g_sum)
        return q, j, k, inl, per_point, g, h, g_sum


_BRUTE_PAIRS = 40_000  # up to this many (query, reference) pairs a compiled brute-force search beats the tree's
# call overhead (measured: 63 x 377 points, 27 us against 57 us per query)


def _nearest(ref_xy: np.ndarray, q: np.ndarray, tree: cKDTree | None = None) -> np.ndarray:
    """Index ``(n,)`` of the point of ``ref_xy (N,2)`` nearest to each of ``q (n,2)``: the k-d tree's answer
    (``tree``, built from ``ref_xy`` when needed), by brute force for small problems unless two reference points
    are exactly as near (then the tree decides, as before)."""
    if len(q) * len(ref_xy) <= _BRUTE_PAIRS:
        j = np.empty(len(q), np.int64)
        if _kernels().nearest(ref_xy, q, j):
            return j
    return (tree if tree is not None else cKDTree(ref_xy)).query(q)[1]


def _patch_labels(cell: np.ndarray) -> np.ndarray:
    """Labels ``(n,)`` of integer cells ``(n,2)``, numbered in lexicographic (x, y) order as
    ``np.unique(cell, axis=0, return_inverse=True)`` numbers them, through a 1-D key (5x cheaper)."""
    c = cell - cell.min(axis=0)
    _, labels = np.unique(c[:, 0] * (int(c[:, 1].max()) + 1) + c[:, 1], return_inverse=True)
    return labels.reshape(-1)


def _geometric_degeneracy(cov: np.ndarray, info: np.ndarray | None, scale: np.ndarray, min_ratio: float,
                          halves) -> tuple[np.ndarray, float]:
    """Axes along which the surface's covariance ``cov`` claims more than ``1 / min_ratio`` times the information
    the points' geometry gives (``info``): eigen-directions of ``cov^1/2 info cov^1/2`` with an eigenvalue below
    ``min_ratio``, each assigned to the table axis it moves most (in grid steps). Also returns the smallest ratio."""
    out = np.zeros(3, bool)
    if info is None:
        return out, math.inf
    vals, vecs = _eigh(0.5 * (cov + cov.T))
    half = (vecs * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T
    ratios, dirs = _eigh(half @ info @ half)
    for mu, u in zip(ratios, dirs.T):
        if mu >= min_ratio:
            break
        v = np.abs(half @ u) / scale
        v[out | (np.array(halves) == 0)] = -1.0
        out[int(np.argmax(v))] = True
    return out, float(ratios[0])


try:  # numpy's private gufunc behind np.linalg.eigh; a numpy without it falls back to the public call (same result)
    from numpy.linalg._umath_linalg import eigh_lo as _EIGH_LO
except ImportError:
    _EIGH_LO = None


def _eigh(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.linalg.eigh(a)`` of one real symmetric matrix through the gufunc it calls (the same LAPACK routine on
    the same lower triangle, so the same bits) without its per-call argument handling (about 3/4 of its time for
    a 3x3; the matcher makes ~7 such calls per match). Like it, a non-finite result raises ``LinAlgError``."""
    if _EIGH_LO is None:
        return np.linalg.eigh(a)
    vals, vecs = _EIGH_LO(a, signature="d->dd")
    if not math.isfinite(float(vals.sum())):
        raise LinAlgError("Eigenvalues did not converge")
    return vals, vecs


def _clip_eigenvalues(cov: np.ndarray, floor: float) -> np.ndarray:
    """Symmetric ``cov`` with its eigenvalues raised to at least ``floor``."""
    if cov.size == 0:
        return cov
    vals, vecs = _eigh(0.5 * (cov + cov.T))
    return (vecs * np.maximum(vals, floor)) @ vecs.T


def _geometric_coupling(info: np.ndarray | None, free: np.ndarray, fixed: np.ndarray) -> np.ndarray | None:
    """Regression ``(n_free, n_fixed)`` of the free axes on the degenerate (``fixed``) ones that the points' geometry
    implies: for a Gaussian with information ``info`` (``_calibration``'s Gauss-Newton information, table axes),
    ``E[x_f | x_d] = -info_ff^-1 info_fd x_d``. A straight corridor along x gives 0, one oblique at angle phi gives
    ``dy/dx = tan(phi)``, whatever ripples the search surface shows inside its window. None (the caller keeps the
    surface's regression) without self-calibration, without a degenerate or a free axis, or when the free axes are
    themselves not constrained by the geometry (``info_ff`` not positive definite to 1e-9 of its largest
    eigenvalue)."""
    if info is None or not fixed.any() or not free.any():
        return None
    i_ff = 0.5 * (info[free][:, free] + info[free][:, free].T)
    vals = _eigh(i_ff)[0]
    if not (vals[-1] > 0 and vals[0] > 1e-9 * vals[-1]):
        return None
    return -np.linalg.solve(i_ff, info[free][:, fixed])


def _assemble(cond, slope, free, fixed, sigma_xy, sigma_theta) -> np.ndarray:
    """Joint covariance from the free axes' conditional covariance and a large sigma on the degenerate axes.

    Degenerate (``fixed``) axes get ``sigma_xy**2`` (x, y) or ``sigma_theta**2`` (theta), never the window-clipped
    value; the free axes follow them through the regression ``slope`` (free on fixed), so a corridor oblique to the
    table axes keeps its across-corridor constraint: ``Sigma_ff = cond + B S Bᵀ``, ``Sigma_fd = B S``.
    """
    if not fixed.any():  # the same matrix as the general path (cond in every entry), without np.ix_
        return 0.5 * (cond + cond.T)
    cov = np.zeros((3, 3))
    big = np.diag(np.array([sigma_xy**2, sigma_xy**2, sigma_theta**2])[fixed])
    cov[np.ix_(fixed, fixed)] = big
    cov[np.ix_(free, fixed)] = slope @ big
    cov[np.ix_(fixed, free)] = (slope @ big).T
    cov[np.ix_(free, free)] = cond + slope @ big @ slope.T
    return 0.5 * (cov + cov.T)


def _round_pad(pad: int) -> int:
    """Round a padding up to a multiple of 32 cells so nearby window sizes share one cached pyramid."""
    return int(32 * math.ceil(pad / 32))


def _depth_for(nx: int, ny: int) -> int:
    """Smallest depth whose coarsest node spans the whole translation window."""
    return int(math.ceil(math.log2(2 * max(nx, ny) + 1)))


# ----------------------------------------------------------------------------------------------------------------
# Searches. Both return the poses with s >= s_max - cutoff as (ka, kx, ky, s) plus the number of scored nodes.
# ----------------------------------------------------------------------------------------------------------------


def _score_nodes(prob: _Problem, level: int, a: np.ndarray, kx: np.ndarray, ky: np.ndarray) -> np.ndarray:
    """Scores (level 0) or upper bounds (level > 0) of nodes ``(angle index a, start offsets kx, ky)``."""
    grid = prob.levels[level]
    n = prob.flat_base.shape[1]
    out = np.empty(len(a))
    step = max(1, _CHUNK // n)
    gather = _kernels().gather
    for start in range(0, len(a), step):
        sl = slice(start, start + step)
        vals = np.empty((len(a[sl]), n))  # grid[flat_base[a] + shift] as float64, then the same BLAS product
        gather(grid, prob.flat_base, np.ascontiguousarray(a[sl]), np.ascontiguousarray(ky[sl] * prob.row + kx[sl]),
               vals)
        out[sl] = vals @ prob.weights
    return out


def _exhaustive(prob: _Problem, cutoff: float):
    """Score every pose of the window (compiled: gathered and summed per angle without an (angles, points, poses)
    temporary)."""
    kx = np.arange(-prob.nx, prob.nx + 1)
    ky = np.arange(-prob.ny, prob.ny + 1)
    shift = (ky[:, None] * prob.row + kx[None, :]).reshape(-1)  # (M,)
    grid = prob.levels[0]
    n_a = 2 * prob.na + 1
    m = len(shift)
    scores = np.empty((n_a, m))
    if m == 1:  # einsum reduces a single pose with another summation order: keep it
        block = max(1, _CHUNK // prob.flat_base.shape[1])
        for start in range(0, n_a, block):
            base = prob.flat_base[start : start + block]  # (b, n)
            scores[start : start + block] = np.einsum("bnm,n->bm", grid[base[:, :, None] + shift[None, None, :]],
                                                      prob.weights)
    else:
        _kernels().window(grid, np.ascontiguousarray(prob.flat_base), shift, np.ascontiguousarray(prob.weights),
                          scores)
    s_max = scores.max()
    a_idx, m_idx = np.nonzero(scores >= s_max - cutoff)
    ka = a_idx - prob.na
    kxs = kx[m_idx % len(kx)]
    kys = ky[m_idx // len(kx)]
    return ka, kxs, kys, scores[a_idx, m_idx], n_a * m


def _branch_and_bound(prob: _Problem, cutoff: float, depth: int):
    """Level-synchronous branch and bound over the max-pooled pyramid (exact).

    A node at level d with start offsets (kx, ky) covers offsets [kx, kx + 2^d) x [ky, ky + 2^d) at one angle; its
    bound (sum of per-point maxima over the node) is >= every leaf score inside. Nodes whose bound is below
    ``best_leaf - cutoff`` are pruned, so every leaf with ``s >= s_max - cutoff`` survives to level 0.
    """
    size = 2**depth
    n_a = 2 * prob.na + 1
    bx = np.arange(-prob.nx, prob.nx + 1, size)
    by = np.arange(-prob.ny, prob.ny + 1, size)
    a, kx, ky = (g.reshape(-1) for g in np.meshgrid(np.arange(n_a), bx, by, indexing="ij"))
    evaluated = 0
    bound = _score_nodes(prob, depth, a, kx, ky)
    evaluated += len(a)
    best = _greedy_lower_bound(prob, depth, a, kx, ky, bound)
    evaluated += best[1]
    lower = best[0]
    for level in range(depth, 0, -1):
        keep = bound >= lower - cutoff
        a, kx, ky = a[keep], kx[keep], ky[keep]
        half = 2 ** (level - 1)
        a = np.repeat(a, 4)
        kx = np.repeat(kx, 4) + np.tile([0, half, 0, half], len(kx))
        ky = np.repeat(ky, 4) + np.tile([0, 0, half, half], len(ky))
        inside = (kx <= prob.nx) & (ky <= prob.ny)
        a, kx, ky = a[inside], kx[inside], ky[inside]
        bound = _score_nodes(prob, level - 1, a, kx, ky)
        evaluated += len(a)
        if level - 1 == 0 and len(bound):
            lower = max(lower, float(bound.max()))
    keep = bound >= lower - cutoff
    return a[keep] - prob.na, kx[keep], ky[keep], bound[keep], evaluated


def _greedy_lower_bound(prob, depth, a, kx, ky, bound, n_start: int = 4) -> tuple[float, int]:
    """Exact score of a leaf reached by descending from the best roots along the best child (a lower bound on s_max)."""
    order = np.argsort(bound)[::-1][:n_start]
    ca, cx, cy = a[order], kx[order], ky[order]
    evaluated = 0
    for level in range(depth, 0, -1):
        half = 2 ** (level - 1)
        m = len(ca)
        sa = np.repeat(ca, 4)
        sx = np.repeat(cx, 4) + np.tile([0, half, 0, half], m)
        sy = np.repeat(cy, 4) + np.tile([0, 0, half, half], m)
        valid = (sx <= prob.nx) & (sy <= prob.ny)
        sc = np.full(len(sa), -np.inf)
        sc[valid] = _score_nodes(prob, level - 1, sa[valid], sx[valid], sy[valid])
        evaluated += int(valid.sum())
        pick = np.argmax(sc.reshape(m, 4), axis=1) + 4 * np.arange(m)
        ca, cx, cy = sa[pick], sx[pick], sy[pick]
    if depth == 0:
        return float(bound.max()), 0
    return float(_score_nodes(prob, 0, ca, cx, cy).max()), evaluated


# Compiled kernels: frontends/_csm_kernels.py (numba, bit-identical to the numpy expressions they replaced).


_KERNELS = None


def _kernels():
    """The compiled kernels (``frontends._csm_kernels``: compiled or loaded from the cache on first use)."""
    global _KERNELS
    if _KERNELS is None:
        from frontends import _csm_kernels

        _KERNELS = _csm_kernels
    return _KERNELS
