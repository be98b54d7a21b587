"""Laser SLAM on CARMEN logs: scan-to-submap CSM + (synthetic) odometry + loop closure on the iSAM2 backend.

Wiring only (the one place in ``fgslam`` besides the CLI that imports ``frontends``). :class:`LaserSlamPipeline`
owns a run: it walks the scans in log order and, for scan ``k``,

1. predicts ``x_k = x_{k-1} ⊕ u_k`` from the odometry increment ``u_k`` (noisy increments of the log's corrected
   poses, :mod:`frontends.odometry_noise`; with ``use_odometry=False`` a constant-velocity prediction and no
   odometry factor);
2. matches the scan against the active submap (:class:`frontends.submap.Submap`, points of the last scans in the
   frame of its anchor) with CSM in a small window and adds ``between(anchor, k)`` with the surface covariance;
3. updates iSAM2 (only the new factors), inserts the scan into the submap at its new estimate; a full submap is
   finished, handed to the loop-closure detector, and a new one starts at ``k`` seeded with the last
   ``overlap_scans`` scans;
4. asks :class:`frontends.loop_closure.LoopClosureDetector` for closures of scan ``k`` against old submaps.

At the end an optional batch pass (Levenberg–Marquardt, or GNC to drop false closures) refines the estimate.
The reference for evaluation is the log's corrected pose sequence (SLAM output, not independent ground truth).
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgslam import se2
from fgslam.backend import Backend, BackendConfig, EdgeKind
from fgslam.errors import ConfigError
from fgslam.grid import GridSpec, LogOddsGrid, occupancy_to_trinary
from fgslam.io.carmen import CarmenLog, CarmenOptions
from frontends.csm import CorrelativeScanMatcher, LookupTableConfig, MatcherConfig, SearchWindow
from frontends.loop_closure import (
    CsmGlobalMatcher,
    CsmLoopMatcherConfig,
    LoopClosureConfig,
    LoopClosureDetector,
    SubmapRef,
)
from frontends.odometry_noise import OdometryNoiseConfig, noisy_increments, odometry_covariance
from frontends.scan import Scan
from frontends.submap import Submap, SubmapConfig

__all__ = [
    "FinalBatch",
    "LaserFrontendConfig",
    "LaserMapConfig",
    "LaserPipelineConfig",
    "LaserSlamResult",
    "LaserSlamPipeline",
    "scan_points",
    "occupancy_map",
    "ate_rmse",
    "write_laser_outputs",
]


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
    - ``covariance_scale``: variance multiplier on the surface covariance (correlated laser points; 1 = as
      computed with ``T = 1``).
    """

    max_range_m: float = 25.0
    voxel_m: float = 0.05
    submap_scans: int = 30
    submap_distance_m: float = 6.0
    overlap_scans: int = 5
    window_xy_m: float = 0.3
    window_theta_deg: float = 5.0
    covariance_scale: float = 4.0
    table_every: int = 3
    table: LookupTableConfig = field(default_factory=lambda: LookupTableConfig(resolution=0.05, sigma=0.07))

    def __post_init__(self) -> None:
        if self.max_range_m <= 0 or self.voxel_m < 0 or self.covariance_scale <= 0:
            raise ConfigError("frontend: max_range_m > 0, voxel_m >= 0 and covariance_scale > 0 required")
        if self.table_every < 1:
            raise ConfigError("frontend: table_every >= 1 required")
        if self.submap_scans < 2 or not (0 <= self.overlap_scans < self.submap_scans):
            raise ConfigError("frontend: submap_scans >= 2 and 0 <= overlap_scans < submap_scans required")
        if self.window_xy_m <= 0 or self.window_theta_deg <= 0:
            raise ConfigError("frontend: the local search window must be positive")


@dataclass(frozen=True)
class LaserMapConfig:
    """Occupancy map from the final poses: cell size, ray sampling step, log-odds increments, range cap."""

    resolution_m: float = 0.05
    max_range_m: float = 25.0
    hit: float = 0.9
    miss: float = -0.4

    def __post_init__(self) -> None:
        if self.resolution_m <= 0 or self.max_range_m <= 0 or not (self.hit > 0 > self.miss):
            raise ConfigError("map: resolution_m > 0, max_range_m > 0 and hit > 0 > miss required")


@dataclass(frozen=True)
class LaserPipelineConfig:
    """Every component's section, resolved once and saved as ``config.yaml`` next to the results."""

    carmen: CarmenOptions = field(default_factory=CarmenOptions)
    odometry: OdometryNoiseConfig = field(default_factory=OdometryNoiseConfig)
    use_odometry: bool = True
    odometry_cov_inflate: float = 1.5
    frontend: LaserFrontendConfig = field(default_factory=LaserFrontendConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    loop_closure: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    loop_matcher: CsmLoopMatcherConfig = field(default_factory=CsmLoopMatcherConfig)
    # QR: corridor logs (infinite-corridor) make CHOLESKY throw "indeterminate linear system" in iSAM2
    backend: BackendConfig = field(default_factory=lambda: BackendConfig(relinearize_threshold=0.01, factorization="QR"))
    final_batch: FinalBatch = FinalBatch.LM
    map: LaserMapConfig = field(default_factory=LaserMapConfig)
    max_scans: int = 0  # 0 = all scans of the log

    def __post_init__(self) -> None:
        if self.max_scans < 0 or self.odometry_cov_inflate <= 0:
            raise ConfigError("max_scans >= 0 and odometry_cov_inflate > 0 required")


@dataclass(frozen=True)
class LaserSlamResult:
    """A finished run: ``poses_xyt (N,3)`` (final estimate), ``incremental_xyt (N,3)`` (iSAM2 before the batch
    pass), ``odometry_xyt (N,3)`` (dead reckoning), ``reference_xyt (N,3)`` (the log's corrected poses),
    ``scan_indices (N,)`` into the log, per-phase ``timings`` (s) and the loop-closure ``closures`` record."""

    poses_xyt: np.ndarray
    incremental_xyt: np.ndarray
    odometry_xyt: np.ndarray
    reference_xyt: np.ndarray
    scan_indices: np.ndarray
    stamps: np.ndarray
    loop_stats: dict
    closures: list
    timings: dict
    n_submaps: int
    metrics: dict
    backend: Backend


def scan_points(points_xy: np.ndarray, max_range: float, voxel: float) -> np.ndarray:
    """Returns within ``max_range`` (robot frame), thinned to the first point per ``voxel`` cell (order kept)."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= max_range]
    if voxel > 0 and len(pts):
        cells = np.floor(pts / voxel).astype(np.int64)
        _, first = np.unique(cells, axis=0, return_index=True)
        pts = pts[np.sort(first)]
    return pts


class LaserSlamPipeline:
    """Runs laser SLAM over a :class:`CarmenLog` (see the module docstring)."""

    def __init__(self, config: LaserPipelineConfig | None = None):
        self.config = config or LaserPipelineConfig()

    def run(self, log: CarmenLog, progress: bool = False) -> LaserSlamResult:
        cfg = self.config
        fe = cfg.frontend
        scans = log.scans if cfg.max_scans == 0 else log.scans[: cfg.max_scans]
        n = len(scans)
        reference = np.array([s.pose_xyt for s in scans]).reshape(-1, 3)
        increments = noisy_increments(reference, cfg.odometry) if n > 1 else np.zeros((0, 3))
        t_start = time.perf_counter()
        timing = {"local_match": 0.0, "backend_update": 0.0, "loop_closure": 0.0, "batch": 0.0}

        backend = Backend(cfg.backend)
        matcher = CorrelativeScanMatcher(cfg.matcher)
        window = SearchWindow(fe.window_xy_m, fe.window_xy_m, np.deg2rad(fe.window_theta_deg))
        detector = LoopClosureDetector(cfg.loop_closure, CsmGlobalMatcher(matcher, cfg.loop_matcher))
        # fullness is decided here (new scans and travel since the anchor), not by Submap, whose counters would
        # include the overlap scans copied into a new submap
        submap_cfg = SubmapConfig(max_scans=10**9, max_distance=0.0, table=fe.table)

        points = [scan_points(s.points_xy, fe.max_range_m, fe.voxel_m) for s in scans]
        odometry = [reference[0].copy()]
        est = [reference[0].copy()]
        backend.add_pose(0, reference[0])
        backend.add_prior(0, reference[0], np.diag([1e-6, 1e-6, 1e-8]))
        backend.update()
        submap = Submap(reference[0], submap_cfg, anchor_index=0)
        if len(points[0]) >= 2:
            submap.insert(Scan(points[0]), reference[0], index=0)
        recent: list[int] = [0]
        n_submaps = 0
        new_scans, travelled = 1, 0.0
        table, table_age = None, 0
        n_repaired = 0

        iterator = range(1, n)
        if progress:
            from tqdm import tqdm

            iterator = tqdm(iterator, total=n - 1, unit="scan", desc="laser slam")
        for k in iterator:
            u = increments[k - 1]
            odometry.append(se2.compose(odometry[-1], u))
            if cfg.use_odometry:
                guess = se2.compose(est[-1], u)
            else:
                last = se2.between(est[-2], est[-1]) if len(est) > 1 else np.zeros(3)
                guess = se2.compose(est[-1], last)
            backend.add_pose(k, guess)
            if cfg.use_odometry:
                backend.add_odometry(k - 1, k, u, odometry_covariance(u, cfg.odometry, cfg.odometry_cov_inflate))
            anchor = int(submap.anchor_index)
            anchor_est = backend.pose(anchor) if anchor != k - 1 else est[-1]
            t0 = time.perf_counter()
            matched = len(points[k]) >= 2 and submap.n_scans > 0
            if matched:
                if table is None or table_age >= fe.table_every:
                    table, table_age = submap.table, 0
                r = matcher.match(Scan(points[k]), table, se2.between(anchor_est, guess), window=window)
                cov, repaired = _positive_definite(fe.covariance_scale * np.asarray(r.covariance))
                n_repaired += repaired
                backend.add_between(anchor, k, r.pose, cov)
            elif not cfg.use_odometry:
                # nothing else constrains this pose: a weak constant-velocity factor keeps the graph connected
                backend.add_between(k - 1, k, se2.between(est[-1], guess), np.diag([1.0, 1.0, 0.5]))
            t1 = time.perf_counter()
            backend.update()
            t2 = time.perf_counter()
            timing["local_match"] += t1 - t0
            timing["backend_update"] += t2 - t1
            est_k = backend.pose(k)
            est.append(est_k)
            # insert at the pose relative to the anchor's current estimate (the submap frame is the anchor's)
            rel = se2.between(backend.pose(anchor), est_k)
            if len(points[k]) >= 2:
                submap.insert(Scan(points[k]), se2.compose(submap.anchor_pose, rel), index=k)
                table_age += 1
            recent = (recent + [k])[-max(fe.overlap_scans, 1) :]
            new_scans += 1
            travelled += float(np.hypot(*(est_k[:2] - est[-2][:2])))
            if new_scans >= fe.submap_scans or (fe.submap_distance_m > 0 and travelled >= fe.submap_distance_m):
                new_scans, travelled = 0, 0.0
                detector.add_submap(
                    SubmapRef(n_submaps, anchor, k, submap.points_xy().copy()), backend.pose(anchor)[:2]
                )
                n_submaps += 1
                submap = Submap(est_k, submap_cfg, anchor_index=k)
                for j in recent[-fe.overlap_scans :] if fe.overlap_scans else []:
                    if j != k and len(points[j]) >= 2:
                        submap.insert(Scan(points[j]), backend.pose(j), index=j)
                if len(points[k]) >= 2:
                    submap.insert(Scan(points[k]), est_k, index=k)
                table = None
            t3 = time.perf_counter()
            if cfg.loop_closure.enabled and len(points[k]) >= 2:
                tried = detector.query(backend, k, points[k])
                if any(c.accepted for c in tried):
                    backend.update()
                    detector.refresh(backend.pose)
                    est = list(backend.estimate())
            timing["loop_closure"] += time.perf_counter() - t3

        incremental = backend.estimate()
        final = incremental
        t4 = time.perf_counter()
        if cfg.final_batch is not FinalBatch.NONE and n > 1:
            final = backend.optimize_batch(gnc=cfg.final_batch is FinalBatch.GNC).poses_xyt
        timing["batch"] = time.perf_counter() - t4
        timing["total"] = time.perf_counter() - t_start
        stats = detector.stats.as_dict()
        stats["n_submaps"] = n_submaps
        stats["local_covariances_repaired"] = n_repaired
        metrics = {
            "reference": "poses in the log (SLAM-corrected, not independent ground truth)",
            "ate_rmse_m": ate_rmse(final, reference),
            "incremental_ate_rmse_m": ate_rmse(incremental, reference),
            "odometry_ate_rmse_m": ate_rmse(np.array(odometry), reference),
        }
        return LaserSlamResult(
            poses_xyt=final,
            incremental_xyt=incremental,
            odometry_xyt=np.array(odometry),
            reference_xyt=reference,
            scan_indices=np.array([s.index for s in scans]),
            stamps=log.scan_times()[: n],
            loop_stats=stats,
            closures=detector.candidates,
            timings=timing,
            n_submaps=n_submaps,
            metrics=metrics,
            backend=backend,
        )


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


def ate_rmse(estimate_xyt: np.ndarray, reference_xyt: np.ndarray) -> float:
    """Absolute trajectory error (m, RMSE of positions) after the least-squares rigid 2D alignment of the estimate
    onto the reference (:func:`fgslam.metrics.ate` with ``align``, as ``evo_ape --align`` in 2D). Poses pair by
    index: CARMEN stamps do not always increase."""
    from fgslam.metrics import ate
    from fgslam.types import Trajectory

    a = np.asarray(estimate_xyt, float).reshape(-1, 3)
    b = np.asarray(reference_xyt, float).reshape(-1, 3)
    index = np.arange(len(a), dtype=float)
    return float(ate(Trajectory(index, a), Trajectory(index, b), align=True).translation.rmse)


def write_laser_outputs(out: Path | str, log: CarmenLog, result: LaserSlamResult, config: LaserPipelineConfig) -> dict:
    """Write ``trajectory.tum``, ``reference.tum``, ``odometry.tum``, ``map.pgm``/``map.yaml``, ``map.png``
    (trajectory drawn), ``graph.g2o`` and ``report.json`` into ``out`` (which the caller prepared). Returns the
    report."""
    from fgslam.io.g2o import write_g2o_file
    from fgslam.io.tum import write_tum_trajectory_file
    from fgslam.outputs import write_json
    from fgslam.posegraph import pose_graph_from_backend
    from fgslam.types import Trajectory

    out = Path(out)
    stamps = result.stamps
    write_tum_trajectory_file(out / "trajectory.tum", Trajectory(stamps, result.poses_xyt))
    write_tum_trajectory_file(out / "reference.tum", Trajectory(stamps, result.reference_xyt))
    write_tum_trajectory_file(out / "odometry.tum", Trajectory(stamps, result.odometry_xyt))
    pts = [log.scans[i].points_xy for i in result.scan_indices]
    spec, image, _ = occupancy_map(result.poses_xyt, pts, config.map)
    from fgslam.grid import write_map_server

    write_map_server(out / "map", spec, image)
    save_map_png(out / "map.png", spec, image, result.poses_xyt)
    write_g2o_file(out / "graph.g2o", pose_graph_from_backend(result.backend, result.poses_xyt))
    closures = [
        {
            "query": c.query,
            "anchor": c.anchor,
            "submap": c.submap,
            "score": c.score,
            "mahalanobis2": c.mahalanobis2,
            "accepted": c.accepted,
            "reason": c.reason,
            "measured_xyt": None if c.measured_xyt is None else c.measured_xyt,
        }
        for c in result.closures
    ]
    report = {
        "log": log.path,
        "n_scans": int(len(result.poses_xyt)),
        "stamps_from_log": bool(log.stamps_usable),
        "counts": {
            "poses": result.backend.n_poses,
            "factors": result.backend.n_factors,
            "loop_edges": sum(1 for e in result.backend.edges if e.kind is EdgeKind.LOOP),
            "loop_closure": result.loop_stats,
        },
        "timings_s": result.timings,
        "metrics": result.metrics,
        "closures": closures,
        "config": config,
    }
    write_json(out / "report.json", report)
    return report


def save_map_png(path: Path | str, spec: GridSpec, image: np.ndarray, poses_xyt: np.ndarray | None = None) -> Path:
    """The trinary map as a PNG (top = largest y), with the trajectory drawn in red when given."""
    from PIL import Image, ImageDraw

    rgb = Image.fromarray(np.flipud(image).astype(np.uint8), mode="L").convert("RGB")
    if poses_xyt is not None and len(poses_xyt) > 1:
        ix = (np.asarray(poses_xyt)[:, 0] - spec.origin_x) / spec.resolution
        iy = spec.height - 1 - (np.asarray(poses_xyt)[:, 1] - spec.origin_y) / spec.resolution
        ImageDraw.Draw(rgb).line(list(zip(ix.tolist(), iy.tolist())), fill=(220, 30, 30), width=2)
    rgb.save(path)
    return Path(path)


def _positive_definite(cov: np.ndarray, floor: float = 1e-6) -> tuple[np.ndarray, bool]:
    """``cov`` with eigenvalues clipped to ``floor`` (m², rad²) when it is not positive definite (the matcher can
    return a slightly indefinite matrix after inflating a degenerate direction), and whether it was repaired."""
    cov = 0.5 * (cov + cov.T)
    w, v = np.linalg.eigh(cov)
    if w.min() > floor:
        return cov, False
    return (v * np.maximum(w, floor)) @ v.T, True
