"""Replay a CARMEN laser log through :class:`fgslam.slam.laser.LaserSlam` and write the outputs
(``fgslam run FILE.log --frontend csm``).

The driver knows the whole log; the SLAM object only each scan: its stamp, its robot-frame returns and the
odometry increment since the previous scan. The odometry is synthetic (noisy increments of the log's corrected
poses, :mod:`frontends.odometry_noise`; ``odometry.tum`` chains them from the first pose, the map frame). The
reference for evaluation is the log's corrected pose sequence (SLAM output, not independent ground truth).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgslam import se2
from fgslam.backend import Backend, EdgeKind
from fgslam.errors import ConfigError
from fgslam.grid import GridSpec
from fgslam.io.carmen import CarmenLog, CarmenOptions
from fgslam.slam.laser import LaserMapConfig, LaserSlam, LaserSlamConfig, occupancy_map
from frontends.odometry_noise import OdometrySource, noisy_increments, odometry_poses

__all__ = ["LaserRunConfig", "LaserRunResult", "synthetic_odometry", "run_laser", "ate_rmse",
           "write_laser_outputs", "save_map_png"]


@dataclass(frozen=True)
class LaserRunConfig:
    """A run on a CARMEN log: how to read it (``carmen``), the SLAM (``slam``), the output map and how many scans
    (``max_scans``, 0 = all). Saved as ``config.yaml`` next to the results."""

    carmen: CarmenOptions = field(default_factory=CarmenOptions)
    slam: LaserSlamConfig = field(default_factory=LaserSlamConfig)
    map: LaserMapConfig = field(default_factory=LaserMapConfig)
    max_scans: int = 0
    # the log's own odometry when it is real; synthetic noise (``slam.odometry``) on the reference poses when the
    # log's odometry fields are SLAM-corrected poses (the Radish logs) or when asked
    odometry_source: OdometrySource = OdometrySource.AUTO

    def __post_init__(self) -> None:
        if self.max_scans < 0:
            raise ConfigError("max_scans >= 0 required")


@dataclass(frozen=True)
class LaserRunResult:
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
    closures: tuple
    timings: dict
    n_submaps: int
    metrics: dict
    backend: Backend


def synthetic_odometry(reference_xyt: np.ndarray, config: LaserSlamConfig) -> tuple[np.ndarray, np.ndarray]:
    """Noisy increments ``(N-1,3)`` of ``reference_xyt`` (seeded by ``config.odometry``) and the dead reckoning
    ``(N,3)`` they integrate to from the first reference pose."""
    ref = np.asarray(reference_xyt, float).reshape(-1, 3)
    inc = noisy_increments(ref, config.odometry) if len(ref) > 1 else np.zeros((0, 3))
    odo = [ref[0].copy()]
    for u in inc:
        odo.append(se2.compose(odo[-1], u))
    return inc, np.array(odo).reshape(-1, 3)


def run_laser(log: CarmenLog, config: LaserRunConfig | None = None, progress: bool = False) -> LaserRunResult:
    """Replay the scans of ``log`` (the first ``config.max_scans``) through :class:`LaserSlam`, one
    :meth:`LaserSlam.add_scan` per scan, then :meth:`LaserSlam.finish`."""
    import time

    cfg = config or LaserRunConfig()
    scans = log.scans if cfg.max_scans == 0 else log.scans[: cfg.max_scans]
    n = len(scans)
    reference = np.array([s.pose_xyt for s in scans]).reshape(-1, 3)
    source = cfg.odometry_source.resolve(log.odometry_is_real)
    if source is OdometrySource.SYNTHETIC:
        increments, odometry = synthetic_odometry(reference, cfg.slam)
    else:  # a user's raw log is never re-noised
        odometry = odometry_poses(log.odometry_xyt[:n], reference, source, None, log.odometry_is_real, log.path)
        increments = se2.between(odometry[:-1], odometry[1:])
    stamps = log.scan_times()[:n]
    t_start = time.perf_counter()
    # the map frame is the log's: the odometry starts at the first reference pose, and so does a run without it;
    # the increments go in as they were drawn (differencing the integrated poses would round them)
    slam = LaserSlam(cfg.slam, origin_xyt=reference[0])
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=n, unit="scan", desc="laser slam")
    for k in it:
        delta = increments[k - 1] if k > 0 and cfg.slam.use_odometry else None
        slam.add_scan(stamps[k], scans[k].points_xy, odometry_delta_xyt=delta)
    res = slam.finish()
    timings = dict(res.timings)
    timings["total"] = time.perf_counter() - t_start
    final, incremental = res.poses_xyt, res.incremental_xyt
    metrics = {
        "reference": "poses in the log (SLAM-corrected, not independent ground truth)",
        "ate_rmse_m": ate_rmse(final, reference),
        "incremental_ate_rmse_m": ate_rmse(incremental, reference),
        "odometry_ate_rmse_m": ate_rmse(odometry, reference),
        "odometry_source": source.value,
    }
    return LaserRunResult(
        poses_xyt=final,
        incremental_xyt=incremental,
        odometry_xyt=odometry,
        reference_xyt=reference,
        scan_indices=np.array([s.index for s in scans]),
        stamps=stamps,
        loop_stats=res.loop_stats,
        closures=res.closures,
        timings=timings,
        n_submaps=res.n_submaps,
        metrics=metrics,
        backend=res.backend,
    )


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


def write_laser_outputs(out: Path | str, log: CarmenLog, result: LaserRunResult, config: LaserRunConfig) -> dict:
    """Write ``trajectory.tum``, ``reference.tum``, ``odometry.tum``, ``map.pgm``/``map.yaml``, ``map.png``
    (trajectory drawn), ``graph.g2o``, ``report.json`` and ``config.yaml`` into ``out`` (which the caller
    prepared). Returns the report."""
    from fgslam.config import save_yaml
    from fgslam.grid import write_map_server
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
    save_yaml(out / "config.yaml", config)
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
