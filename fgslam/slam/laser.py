"""``LaserSlam``: 2D laser SLAM fed one scan at a time: scan-to-submap CSM + odometry + loop closure on iSAM2.

Per scan k:

1. predict ``x_k = x_{k-1} ⊕ u_k`` from the odometry increment ``u_k = odo_{k-1}⁻¹ odo_k`` (the odometry poses
   handed in with the scans; without odometry a constant-velocity prediction and no odometry factor);
2. match the scan against the submap being built (:class:`fgslam.slam.local_map.SubmapChain`, policy
   ``BUILDING``: points of the last scans in the frame of its anchor, table rebuilt every ``table_every``
   insertions) with CSM in a small window around the prediction and add ``between(anchor, k)`` with the surface
   covariance as the self-calibrated matcher returns it (no scale factor: the measured NEES is right, see
   ``benchmarks/results/loop_closure_carmen.md``; made positive definite when the matcher's inflation left it
   indefinite);
3. update iSAM2 (only the new factors) and insert the scan into the submap at its new estimate; a full submap
   (``submap_scans`` scans or ``submap_distance_m`` of travel) is handed to the loop search
   (:class:`fgslam.slam.local_map.LoopSearch`) and a new one starts at ``k``, seeded with the last
   ``overlap_scans`` scans;
4. search loop closures of scan ``k`` against the finished submaps.

:meth:`LaserSlam.finish` runs an optional batch pass (Levenberg–Marquardt, or GNC to drop false closures).

Frame: the first pose is the first scan's odometry pose (the trajectory overlays the odometry), or
``origin_xyt`` (default the identity) without odometry.

Threading: one writer; :meth:`LaserSlam.trajectory` and :meth:`LaserSlam.map` are reads that change no state but
must not run concurrently with :meth:`LaserSlam.add_scan`.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field

import numpy as np

from fgslam import se2
from fgslam.backend import Backend, BackendConfig
from fgslam.errors import ConfigError, InputError
from fgslam.grid import GridSpec, LogOddsGrid, occupancy_to_trinary
from fgslam.slam.local_map import LoopSearch, MatchTarget, SubmapChain, SubmapChainConfig, checked_stamp
from fgslam.types import Trajectory
from frontends.csm import CorrelativeScanMatcher, LookupTable, LookupTableConfig, MatcherConfig, SearchWindow
from frontends.loop_closure import CsmLoopMatcherConfig, LoopCandidate, LoopClosureConfig
from frontends.odometry_noise import OdometryNoiseConfig, odometry_covariance
from frontends.scan import Scan
from frontends.submap import SubmapConfig

__all__ = [
    "FinalBatch",
    "LaserFrontendConfig",
    "LaserMapConfig",
    "LaserSlamConfig",
    "LaserScanEstimate",
    "LaserSlamResult",
    "LaserSlam",
    "scan_points",
    "occupancy_map",
]


class _Odometry(enum.Enum):
    """How a run's odometry comes in (decided by its first scans)."""

    POSE = "pose"
    DELTA = "delta"
    NONE = "none"


class FinalBatch(enum.Enum):
    """Batch pass after the incremental run."""

    NONE = "none"
    LM = "lm"
    GNC = "gnc"


@dataclass(frozen=True)
class LaserFrontendConfig:
    """Scan-to-submap matching.

    - ``max_range_m``: returns farther than this are not used (long beams through doors are noisy and blow up the
      tables); ``voxel_m``: points are thinned to one per voxel of this size.
    - ``submap_scans`` / ``submap_distance_m``: a submap is finished after that many scans or metres of travel;
      ``overlap_scans``: the last scans copied into a new submap so it is never empty.
    - ``window_xy_m`` / ``window_theta_deg``: local search half-widths around the odometry prediction.
    - ``table_every``: the active submap's lookup table is rebuilt after this many insertions (building it costs
      more than a local match).
    - ``scan_to_scan`` (default off): each scan is also matched against the previous scan alone and added as a
      ``between(k-1, k)``, a heading no misplaced submap member can bend (ACES: consecutive 3-sigma heading errors
      of the submap match after one poorly placed member). Measured (``benchmarks/results/loop_closure_carmen.md``,
      2026-12-18 g): Örebro 0.710 -> 0.246 m (harsh 0.807 -> 0.349 m) but the held-out ACES 0.082 -> 0.140 m
      (harsh 0.112 -> 0.218 m), so off; CPU about 1.3x.
    - ``defer_degenerate`` (default off): a scan whose submap match is degenerate in heading (its heading is the
      odometry's) goes into the submap one update later, at its estimate once the next scan's match has pulled on
      it, so the next scan is not matched against a member placed by odometry alone (ACES scan 217 -> 218-230).
      Measured (``loop_closure_carmen.md`` 2026-12-18 h, against main's defaults in the same session): tuned-on
      Intel 0.115 -> 0.047 m (harsh 0.061 -> 0.059), Örebro 0.710 -> 0.445 m, but Örebro/harsh 1.48 -> 2.09 m,
      Örebro seed 2 0.524 -> 0.554 m and the held-out ACES 0.087 -> 0.090 m (harsh 0.126 -> 0.106 m), so off.
    The between-factor takes the matcher's self-calibrated covariance unscaled (``MatcherConfig.self_calibrate``;
    a variance factor of 4 measured worse on Intel and ACES than 1, so the knob was removed).
    """

    max_range_m: float = 25.0
    voxel_m: float = 0.05
    submap_scans: int = 30
    submap_distance_m: float = 6.0
    overlap_scans: int = 5
    window_xy_m: float = 0.3
    window_theta_deg: float = 5.0
    table_every: int = 3
    scan_to_scan: bool = False
    defer_degenerate: bool = False
    # laser walls are lines at 3 neighbours already; the radar-made 5-point line test (LookupTableConfig's default)
    # with the overlap-attached closures put Intel at 0.213 m ATE against 0.048 m with 3 (bench_carmen, 2026-12-18)
    table: LookupTableConfig = field(default_factory=lambda: LookupTableConfig(resolution=0.05, sigma=0.07,
                                                                               line_min_points=3))

    def __post_init__(self) -> None:
        if self.max_range_m <= 0 or self.voxel_m < 0:
            raise ConfigError("frontend: max_range_m > 0 and voxel_m >= 0 required")
        if self.table_every < 1:
            raise ConfigError("frontend: table_every >= 1 required")
        if self.submap_scans < 2 or not (0 <= self.overlap_scans < self.submap_scans):
            raise ConfigError("frontend: submap_scans >= 2 and 0 <= overlap_scans < submap_scans required")
        if self.window_xy_m <= 0 or self.window_theta_deg <= 0:
            raise ConfigError("frontend: the local search window must be positive")


@dataclass(frozen=True)
class LaserMapConfig:
    """Occupancy map from the poses: cell size, log-odds increments, range cap."""

    resolution_m: float = 0.05
    max_range_m: float = 25.0
    hit: float = 0.9
    miss: float = -0.4

    def __post_init__(self) -> None:
        if self.resolution_m <= 0 or self.max_range_m <= 0 or not (self.hit > 0 > self.miss):
            raise ConfigError("map: resolution_m > 0, max_range_m > 0 and hit > 0 > miss required")


@dataclass(frozen=True)
class LaserSlamConfig:
    """The odometry factor's noise model (``odometry``, ``odometry_cov_inflate``; the replay driver also draws
    synthetic odometry from it), scan-to-submap matching, loop closure, the backend and the final batch pass."""

    odometry: OdometryNoiseConfig = field(default_factory=OdometryNoiseConfig)
    use_odometry: bool = True
    odometry_cov_inflate: float = 1.5
    frontend: LaserFrontendConfig = field(default_factory=LaserFrontendConfig)
    # the border-only flag rule (flat_evidence_ratio 0): the flatness test beyond the border improves the tunnel and
    # Intel (0.048 -> 0.047 m) but worsens the held-out ACES log (0.081 -> 0.098 m; first 300 scans 0.177 -> 0.361 m),
    # benchmarks/results/csm_calibration.md 2026-12-18 d
    # and the submap's member jitter whole (separate_member_error off): the matcher's split of it (default since
    # 2026-12-18 e) made Intel worse (ATE 0.048 -> 0.053 m, default noise, seed 0), csm_calibration.md 2026-12-18 e
    # and the surface's coupling of the free axes to a flagged one (the rule before 2026-12-18 f): the matcher's
    # geometric coupling moved Intel (default noise) ATE 0.1146 -> 0.0945 m (seed 0) and 0.0605 -> 0.0581 m (seed 1)
    # but accepted 1 wrong closure on seed 1 (0 before), csm_calibration.md 2026-12-18 f; and rescaled tables
    # stamped at the points, not at their walls' line fits (2026-12-18 g, not measured on CARMEN)
    matcher: MatcherConfig = field(default_factory=lambda: MatcherConfig(flat_evidence_ratio=0.0,
                                                                         separate_member_error=False,
                                                                         geometric_coupling=False,
                                                                         rescale_at_line_fits=False))
    # the pairwise recheck of strong closures the consistency gate refused (recheck_sigma_scale 3): on all 11 CARMEN
    # logs run, both noise families, never worse and 0 wrong (Intel/harsh 0.070 -> 0.058 m, ACES/harsh 0.660 ->
    # 0.112 m, fhw 0.217 -> 0.208 m); the widened search (wide_sigma_m) stays off: CSAIL/harsh 0.161 -> 0.275 m
    # (benchmarks/results/loop_closure_carmen.md, 2026-12-18 f)
    # and the confirmation of closures found at a loose marginal (confirm_sigma_m 0.5 m): ACES accepted corridor
    # aliases 2.6-3.7 m off at σ_xy 1.8-2.9 m, gate d² 0.8-6.4 (default draws 1-3, harsh draw 1: ~1 m ATE -> 0.08-0.12
    # m, 0 wrong on every row run); it costs recall where revisits are matched by fewer than three queries (Intel
    # harsh draw 0 0.061 -> 0.192 m, Örebro, Belgioioso, Edmonton, acapulco worse: loop_closure_carmen.md 2026-12-18 j;
    # confirm_sigma_m: 0 is main's behaviour); only ambiguous matches wait (confirm_ambiguity 0.9: a rival along the
    # match's weakest direction scoring >= 0.9 of it; ACES's aliases 0.93-1.01, right matches 0.51-0.83 there;
    # held out: Örebro/harsh's four aliases 0.93-0.98, all held; Intel/harsh, Belgioioso, acapulco back to the rule
    # before confirm_sigma_m, Intel default draw 0 too (0.049 -> 0.115 m; the same code gives 0.052 in another
    # process: that row's course depends on rounding, 2026-12-18 l); loop_closure_carmen.md 2026-12-18 k; held out
    # since, ACES harsh draw 2's alias scored 0.883 and got in (1 wrong, 1.08 m; 2026-12-18 l);
    # confirm_ambiguity: 0 makes every candidate at a loose marginal wait)
    loop_closure: LoopClosureConfig = field(default_factory=lambda: LoopClosureConfig(recheck_sigma_scale=3.0,
                                                                                      confirm_sigma_m=0.5,
                                                                                      confirm_ambiguity=0.9))
    loop_matcher: CsmLoopMatcherConfig = field(default_factory=CsmLoopMatcherConfig)
    # QR: corridor logs (infinite-corridor) make CHOLESKY throw "indeterminate linear system" in iSAM2
    backend: BackendConfig = field(default_factory=lambda: BackendConfig(relinearize_threshold=0.01, factorization="QR"))
    final_batch: FinalBatch = FinalBatch.LM

    def __post_init__(self) -> None:
        if self.odometry_cov_inflate <= 0:
            raise ConfigError("odometry_cov_inflate > 0 required")


@dataclass(frozen=True)
class LaserScanEstimate:
    """The answer to one :meth:`LaserSlam.add_scan`: scan ``key`` (0, 1, ...) at ``stamp``, its pose
    ``pose_xyt (3,)`` and marginal covariance ``cov_xyt (3,3)`` (body frame, GTSAM's Pose2 tangent) after this
    call's update, whether it was ``matched`` against the submap, whether it started a ``new_submap``, and the
    number of loop closures accepted in this call (``closures``)."""

    stamp: float
    key: int
    pose_xyt: np.ndarray
    cov_xyt: np.ndarray
    matched: bool
    new_submap: bool
    closures: int


@dataclass(frozen=True)
class LaserSlamResult:
    """:meth:`LaserSlam.finish`: the scans' ``stamps (N,)``, the final ``poses_xyt (N,3)`` (after the batch pass)
    and the ``incremental_xyt (N,3)`` ones (iSAM2 before it), as the optimiser returned them (also as
    :attr:`trajectory` / :attr:`incremental`), the loop-closure statistics and every tried closure, timings (s),
    the number of finished submaps and the ``backend`` (the documented door to the graph)."""

    stamps: np.ndarray
    poses_xyt: np.ndarray
    incremental_xyt: np.ndarray
    loop_stats: dict
    closures: tuple[LoopCandidate, ...]
    timings: dict
    n_submaps: int
    backend: Backend

    @property
    def trajectory(self) -> Trajectory:
        return Trajectory(self.stamps, self.poses_xyt)

    @property
    def incremental(self) -> Trajectory:
        return Trajectory(self.stamps, self.incremental_xyt)


def scan_points(points_xy: np.ndarray, max_range: float, voxel: float) -> np.ndarray:
    """Returns within ``max_range`` (robot frame), thinned to the first point per ``voxel`` cell (order kept)."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= max_range]
    if voxel > 0 and len(pts):
        cells = np.floor(pts / voxel).astype(np.int64)
        _, first = np.unique(cells, axis=0, return_index=True)
        pts = pts[np.sort(first)]
    return pts


def occupancy_map(
    poses_xyt: np.ndarray, scans_points_xy: list[np.ndarray], config: LaserMapConfig | None = None
) -> tuple[GridSpec, np.ndarray, LogOddsGrid]:
    """Log-odds occupancy from robot ``poses_xyt (N,3)`` and per-scan robot-frame points; returns the grid spec,
    the map_server trinary image (row 0 = lowest y) and the grid. Free space is sampled along every beam at half
    the cell size (vectorised over blocks of beams); a hit cell gets ``hit``, a crossed cell about ``miss``."""
    config = config or LaserMapConfig()
    world, origins = [], []
    for pose, pts in zip(np.asarray(poses_xyt, float), scans_points_xy):
        p = np.asarray(pts, float).reshape(-1, 2)
        p = p[np.hypot(p[:, 0], p[:, 1]) <= config.max_range_m]
        world.append(se2.transform_points(pose, p))
        origins.append(np.broadcast_to(pose[:2], p.shape))
    ends = np.concatenate(world) if world else np.zeros((0, 2))
    starts = np.concatenate(origins) if origins else np.zeros((0, 2))
    spec = GridSpec.around(np.concatenate([ends, np.asarray(poses_xyt, float)[:, :2]]), config.resolution_m)
    grid = LogOddsGrid(spec)
    step = 0.5 * config.resolution_m
    chunk = 20_000  # beams per block keeps the sampled free points in memory bounds
    for a in range(0, len(ends), chunk):
        e, s = ends[a : a + chunk], starts[a : a + chunk]
        length = np.linalg.norm(e - s, axis=1)
        n_samples = np.maximum((length / step).astype(int) - 1, 0)
        beam = np.repeat(np.arange(len(e)), n_samples)
        offs = 1 + np.arange(len(beam)) - np.repeat(np.cumsum(n_samples) - n_samples, n_samples)
        free = s[beam] + ((offs * step) / np.maximum(length[beam], 1e-9))[:, None] * (e[beam] - s[beam])
        flat, inside = spec.flat_index(free)
        # about two samples fall in every crossed cell, so each carries half the miss increment
        grid.update_cells(flat[inside], 0.5 * config.miss)
        hit_flat, hit_in = spec.flat_index(e)
        grid.update_cells(hit_flat[hit_in], config.hit)
    image = occupancy_to_trinary(grid.probability(), grid.observed)
    return spec, image, grid


def _positive_definite(cov: np.ndarray, floor: float = 1e-6) -> tuple[np.ndarray, bool]:
    """``cov`` with eigenvalues clipped to ``floor`` (m², rad²) when it is not positive definite (the matcher can
    return a slightly indefinite matrix after inflating a degenerate direction), and whether it was repaired."""
    cov = 0.5 * (cov + cov.T)
    w, v = np.linalg.eigh(cov)
    if w.min() > floor:
        return cov, False
    return (v * np.maximum(w, floor)) @ v.T, True


def _float_array(where: str, name: str, value) -> np.ndarray:
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {name} must be numbers") from None


class LaserSlam:
    """Online laser SLAM (see the module docstring).

    Contract: :meth:`add_scan` once per scan, stamps strictly increasing; odometry poses on every scan,
    increments on every scan but the first, or none (decided by the first two scans; ignored when
    ``config.use_odometry`` is False); :meth:`trajectory` and
    :meth:`map` at any time without side effects; :meth:`finish` once at the end. Bad input raises
    :class:`InputError` and leaves the object unchanged. GTSAM types never leave the object.
    """

    def __init__(self, config: LaserSlamConfig | None = None, origin_xyt=None):
        cfg = self.config = config or LaserSlamConfig()
        if not isinstance(cfg, LaserSlamConfig):
            raise ConfigError(f"config must be a LaserSlamConfig, got {type(cfg).__name__}")
        self._origin = None
        if origin_xyt is not None:
            o = _float_array("LaserSlam", "origin_xyt", origin_xyt).reshape(-1)
            if o.shape != (3,) or not np.all(np.isfinite(o)):
                raise InputError(f"origin_xyt must be 3 finite numbers, got {origin_xyt!r}")
            self._origin = o
        fe = cfg.frontend
        self._backend = Backend(cfg.backend)
        self._matcher = CorrelativeScanMatcher(cfg.matcher)
        self._window = SearchWindow(fe.window_xy_m, fe.window_xy_m, np.deg2rad(fe.window_theta_deg))
        self._chain = SubmapChain(SubmapChainConfig(
            submap=SubmapConfig(max_scans=fe.submap_scans, max_distance=fe.submap_distance_m, table=fe.table),
            target=MatchTarget.BUILDING, overlap_scans=fe.overlap_scans, table_every=fe.table_every))
        self._loops = LoopSearch(cfg.loop_closure, cfg.loop_matcher, self._matcher)
        self._stamps: list[float] = []
        self._odo: list[np.ndarray] = []  # the odometry poses (pose mode)
        self._mode: _Odometry | None = None  # decided by the first scan (a pose) or the second (an increment)
        self._est: list[np.ndarray] = []  # the estimates the next prediction starts from
        self._raw_points: list[np.ndarray] = []  # robot-frame points of every scan, for map()
        self._prev_scan: Scan | None = None  # scan_to_scan: the previous scan
        self._pending: tuple[int, Scan] | None = None  # defer_degenerate: the scan held out of the submap
        self._n_submaps = 0
        self._n_repaired = 0
        self._result: LaserSlamResult | None = None
        self.timings = {"local_match": 0.0, "backend_update": 0.0, "loop_closure": 0.0, "batch": 0.0}

    # ------------------------------------------------------------------ input
    @property
    def n_scans(self) -> int:
        return len(self._stamps)

    @property
    def uses_odometry(self) -> bool:
        return self._mode in (_Odometry.POSE, _Odometry.DELTA) and self.config.use_odometry

    def add_scan(self, stamp: float, points_xy=None, *, ranges=None, angles=None, odometry_xyt=None,
                 odometry_delta_xyt=None) -> LaserScanEstimate:
        """Feed one scan and get its estimate (:class:`LaserScanEstimate`).

        The returns either as ``points_xy (N,2)`` in the robot frame or as ``ranges (N,)`` m with beam
        ``angles (N,)`` rad (laser at the robot origin; ``inf`` = no return). Odometry either as
        ``odometry_xyt (3,)``, the robot's dead-reckoning pose at ``stamp`` (any frame: the first one fixes the
        map frame), on every scan; or as ``odometry_delta_xyt (3,)``, the motion since the previous scan in its
        robot frame, on every scan but the first (the map frame is then ``origin_xyt``); or not at all."""
        if self._result is not None:
            raise InputError("add_scan after finish(): the run is over")
        k = self.n_scans
        t, raw, odo, delta = self._check(k, stamp, points_xy, ranges, angles, odometry_xyt, odometry_delta_xyt)
        cfg, fe = self.config, self.config.frontend
        pts = scan_points(raw, fe.max_range_m, fe.voxel_m)
        scan = Scan(pts) if len(pts) >= 2 else None
        if k == 0 and odo is not None:
            self._mode = _Odometry.POSE
        elif k == 1 and self._mode is None:
            self._mode = _Odometry.DELTA if delta is not None else _Odometry.NONE
        use_odo = self.uses_odometry
        self._stamps.append(t)
        self._raw_points.append(raw)
        if self._mode is _Odometry.POSE:
            self._odo.append(odo)
        if k == 0:
            return self._start(t, scan, odo if use_odo and self._origin is None else self._origin)

        b = self._backend
        if use_odo:
            u = se2.between(self._odo[-2], self._odo[-1]) if self._mode is _Odometry.POSE else delta
            guess = se2.compose(self._est[-1], u)
        else:
            last = se2.between(self._est[-2], self._est[-1]) if len(self._est) > 1 else np.zeros(3)
            guess = se2.compose(self._est[-1], last)
        b.add_pose(k, guess)
        if use_odo:
            b.add_odometry(k - 1, k, u, odometry_covariance(u, cfg.odometry, cfg.odometry_cov_inflate))
        active = self._chain.active
        anchor = int(active.anchor_index)
        anchor_est = b.pose(anchor) if anchor != k - 1 else self._est[-1]
        t0 = time.perf_counter()
        table = self._chain.active_table() if scan is not None else None
        matched = table is not None
        if matched:
            r = self._matcher.match(scan, table, se2.between(anchor_est, guess), window=self._window)
            cov, repaired = _positive_definite(np.asarray(r.covariance))
            self._n_repaired += repaired
            b.add_between(anchor, k, r.pose, cov)
        elif not use_odo:
            # nothing else constrains this pose: a weak constant-velocity factor keeps the graph connected
            b.add_between(k - 1, k, se2.between(self._est[-1], guess), np.diag([1.0, 1.0, 0.5]))
        if fe.scan_to_scan and scan is not None and self._prev_scan is not None:
            # the previous scan alone: a between(k-1, k) that no misplaced submap member can bend
            r2 = self._matcher.match(scan, LookupTable.from_scan(self._prev_scan, fe.table),
                                     se2.between(self._est[-1], guess), window=self._window)
            cov2, repaired = _positive_definite(np.asarray(r2.covariance))
            self._n_repaired += repaired
            b.add_between(k - 1, k, r2.pose, cov2)
        self._prev_scan = scan
        t1 = time.perf_counter()
        b.update()
        t2 = time.perf_counter()
        self.timings["local_match"] += t1 - t0
        self.timings["backend_update"] += t2 - t1
        est_k = b.pose(k)
        self._est.append(est_k)
        if self._pending is not None:
            j, held = self._pending
            self._chain.insert_late(j, held, b.pose(j), b.pose(anchor))
            self._pending = None
        defer = fe.defer_degenerate and matched and bool(r.degenerate[2])
        # inserted at its pose relative to the anchor's current estimate (the submap frame is the anchor's)
        self._chain.add(k, None if defer else scan, est_k, anchor_world=b.pose(anchor), previous_world=self._est[-2])
        new_submap = self._chain.ready
        if defer:
            if new_submap:  # the submap closes at k: no later update to wait for
                self._chain.insert_late(k, scan, est_k, b.pose(anchor))
            else:
                self._pending = (k, scan)
        if new_submap:
            # the finished submap goes to the loop search at its anchor's current estimate
            done = self._chain.finish(b.pose)
            self._loops.add_submap(done, k, anchor_xy=b.pose(anchor)[:2])
            self._n_submaps += 1
        t3 = time.perf_counter()
        n_closed = 0
        if cfg.loop_closure.enabled and scan is not None:
            before = self._loops.stats["accepted"]
            if self._loops.query(b, k, pts):
                self._est = list(b.estimate())
                n_closed = self._loops.stats["accepted"] - before
        self.timings["loop_closure"] += time.perf_counter() - t3
        return LaserScanEstimate(t, k, self._est[-1].copy(), b.marginal_covariance(k), matched, new_submap, n_closed)

    def _start(self, t: float, scan: Scan | None, first: np.ndarray | None) -> LaserScanEstimate:
        pose = np.zeros(3) if first is None else np.asarray(first, float).copy()
        cov = np.diag([1e-6, 1e-6, 1e-8])
        self._backend.add_pose(0, pose)
        self._backend.add_prior(0, pose, cov)
        self._backend.update()
        self._est.append(pose)
        self._chain.add(0, scan, pose)
        self._prev_scan = scan
        return LaserScanEstimate(t, 0, pose.copy(), cov.copy(), False, True, 0)

    def _check(self, k, stamp, points_xy, ranges, angles, odometry_xyt, odometry_delta_xyt):
        where = f"scan {k}"
        t = checked_stamp(where, stamp, self._stamps[-1] if self._stamps else None)
        if (points_xy is None) == (ranges is None and angles is None):
            raise InputError(f"{where}: give either points_xy or ranges + angles")
        if points_xy is not None:
            p = _float_array(where, "points_xy", points_xy)
            if p.size == 0:
                p = p.reshape(0, 2)
            if p.ndim != 2 or p.shape[1] != 2:
                raise InputError(f"{where}: points_xy must be (N,2), got shape {p.shape}")
            bad = ~np.isfinite(p).all(axis=1)
            if bad.any():
                raise InputError(f"{where}: points_xy has NaN or inf at point {int(np.argmax(bad))}")
        else:
            if ranges is None or angles is None:
                raise InputError(f"{where}: ranges and angles come together")
            r = _float_array(where, "ranges", ranges).reshape(-1)
            a = _float_array(where, "angles", angles).reshape(-1)
            if r.shape != a.shape:
                raise InputError(f"{where}: ranges has {r.size} values but angles has {a.size}")
            bad = np.isnan(r) | (r < 0) | ~np.isfinite(a)
            if bad.any():
                raise InputError(f"{where}: beam {int(np.argmax(bad))} has a NaN/negative range or a non-finite angle")
            keep = np.isfinite(r)  # inf = no return
            p = np.stack([r[keep] * np.cos(a[keep]), r[keep] * np.sin(a[keep])], axis=1)
        odo = self._pose3(where, "odometry_xyt", odometry_xyt)
        delta = self._pose3(where, "odometry_delta_xyt", odometry_delta_xyt)
        if odo is not None and delta is not None:
            raise InputError(f"{where}: give odometry_xyt or odometry_delta_xyt, not both")
        mode = self._mode
        if k == 0 and delta is not None:
            raise InputError(f"{where}: the first scan has no previous scan to move from (odometry_delta_xyt)")
        if mode is _Odometry.POSE and odo is None:
            raise InputError(f"{where}: odometry_xyt missing (the run started with an odometry pose on every scan)")
        if mode is _Odometry.DELTA and delta is None:
            raise InputError(f"{where}: odometry_delta_xyt missing (the run gives odometry increments on every scan)")
        if k >= 1 and mode is None and odo is not None:
            raise InputError(f"{where}: odometry_xyt, but the first scan had none (give odometry_delta_xyt)")
        if mode is _Odometry.NONE:
            odo = delta = None  # decided by the first scans
        return t, p, odo, delta

    @staticmethod
    def _pose3(where: str, name: str, value) -> np.ndarray | None:
        if value is None:
            return None
        v = _float_array(where, name, value).reshape(-1)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise InputError(f"{where}: {name} must be 3 finite numbers, got {value!r}")
        return v

    # ------------------------------------------------------------------ reading
    @property
    def backend(self) -> Backend:
        """The factor graph (the documented door: read it; factors added between calls are the caller's)."""
        return self._backend

    @property
    def loop_stats(self) -> dict:
        stats = self._loops.stats
        stats["n_submaps"] = self._n_submaps
        stats["local_covariances_repaired"] = self._n_repaired
        return stats

    def trajectory(self) -> Trajectory:
        """Every scan's pose: the current iSAM2 estimate, after :meth:`finish` the final one. Changes no state."""
        if not self._stamps:
            raise InputError("trajectory() before the first scan")
        if self._result is not None:
            return self._result.trajectory
        return Trajectory(np.array(self._stamps), self._backend.estimate())

    def map(self, config: LaserMapConfig | None = None) -> tuple[GridSpec, np.ndarray]:
        """Occupancy map ``(spec, map_server trinary image)`` of every scan at the current estimates."""
        spec, image, _ = occupancy_map(self.trajectory().poses_xyt, self._raw_points, config)
        return spec, image

    def finish(self) -> LaserSlamResult:
        """End the run: the batch pass (``config.final_batch``) and the result. Idempotent."""
        if self._result is None:
            if not self._stamps:
                raise InputError("finish() before the first scan")
            incremental = self._backend.estimate()
            final = incremental
            t0 = time.perf_counter()
            if self.config.final_batch is not FinalBatch.NONE and self.n_scans > 1:
                gnc = self.config.final_batch is FinalBatch.GNC
                final = self._backend.optimize_batch(gnc=gnc).poses_xyt
                # closures the converged graph contradicts are taken back one at a time, re-optimising after each
                # (not online: one iSAM2 step after a closure leaves right closures far from their optimum, and
                # removing them there cost 173 right closures and 0.38 m of ATE on Intel, harsh noise)
                while self._loops.detector.verify(self._backend, final) is not None:
                    self._backend.update()
                    final = self._backend.optimize_batch(gnc=gnc, initial_xyt=final).poses_xyt
            self.timings["batch"] = time.perf_counter() - t0
            stamps = np.array(self._stamps)
            self._result = LaserSlamResult(stamps, final, incremental, self.loop_stats,
                                           tuple(self._loops.detector.candidates), dict(self.timings),
                                           self._n_submaps, self._backend)
        return self._result
