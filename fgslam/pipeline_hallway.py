"""Pipeline wiring for the two-sensor rotating radar scanners (seed paper 002): lateration and ASR points,
occupancy-grid maps with known poses, scoring against the true scene, and CSM + iSAM2 SLAM with unknown poses.

``run_hallway_pipeline(log, config) -> HallwayResult``; the CLI (``fgslam run HALLWAY_LOG --out DIR``) writes it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from fgslam import se2
from fgslam.backend import Backend, BackendConfig
from fgslam.errors import ConfigError, InputError
from fgslam.grid import GridSpec, InverseSensorModel, LogOddsGrid
from fgslam.io.hallwaylog import RIG_ASR, RIG_LATERATION, HallwayLog
from frontends.csm import CorrelativeScanMatcher, LookupTableConfig, MatcherConfig, SearchWindow
from frontends.scan import Scan
from frontends.scanners.asr import AsrCalibration, AsrConfig, AsrMode, asr_points
from frontends.scanners.cycles import cycle_table
from frontends.scanners.evaluate import MapEvalConfig, map_quality, point_quality
from frontends.scanners.lateration import LaterationConfig, lateration_points
from frontends.scanners.radar import FmcwRadarModel
from frontends.submap import Submap, SubmapConfig, match_scan_to_scan

__all__ = [
    "HallwayMapConfig",
    "HallwaySlamConfig",
    "HallwayPipelineConfig",
    "TechniqueResult",
    "HallwayResult",
    "run_hallway_pipeline",
    "TECHNIQUES",
    "to_world",
]

TECHNIQUES = ("lateration", "lateration_raw", "asr", "asr_calibrated", "raw_beam")


@dataclass(frozen=True)
class HallwayMapConfig:
    """Occupancy grid settings. Each point is a beam from the platform centre with an angular half-width:
    lateration ``σ_PD / r`` clipped to ``[min_half_width_deg, max_half_width_deg]``; ASR-zero the angle at the
    ASR threshold; calibrated ASR ``asr_calibrated_half_width_deg``. ``raw_beam`` maps the nearest range of ASR
    sensor 0 with the full main beam (the sonar-style model), from ``raw_beam_scans`` revolutions per pose."""

    resolution: float = 0.1
    margin: float = 2.0
    ism: InverseSensorModel = field(default_factory=lambda: InverseSensorModel(l_occ=0.85, l_free=-0.4, thickness=0.2, max_range=12.0))
    raw_ism: InverseSensorModel = field(
        default_factory=lambda: InverseSensorModel(l_occ=0.85, l_free=-0.1, thickness=0.2, max_range=12.0, spread_occupied=True)
    )
    min_half_width_deg: float = 0.25
    max_half_width_deg: float = 10.0
    asr_calibrated_half_width_deg: float = 2.0
    raw_beam_scans: int = 1

    def __post_init__(self) -> None:
        if self.resolution <= 0 or self.margin < 0:
            raise ConfigError("map: resolution > 0 and margin >= 0 required")
        if not (0 <= self.min_half_width_deg <= self.max_half_width_deg):
            raise ConfigError("map: 0 <= min_half_width_deg <= max_half_width_deg required")


@dataclass(frozen=True)
class HallwaySlamConfig:
    """SLAM with unknown poses: ``technique`` points per pose (platform frame, voxel-thinned to ``voxel`` m) are
    matched scan-to-scan by CSM around the odometry prior; odometry between-factors use per-metre sigmas."""

    enabled: bool = True
    technique: str = "asr_calibrated"
    voxel: float = 0.05
    table_resolution: float = 0.05
    table_sigma: float = 0.05
    window_xy: float = 0.3
    window_theta_deg: float = 5.0
    temperature: float = 20.0
    odo_sigma_xy_per_m: float = 0.05
    odo_sigma_theta_per_m: float = 0.03
    odo_sigma_floor: float = 1e-3
    min_points: int = 20
    submap_scans: int = 1

    def __post_init__(self) -> None:
        if self.technique not in ("lateration", "asr", "asr_calibrated"):
            raise ConfigError(f"slam.technique must be lateration, asr or asr_calibrated, got {self.technique!r}")
        if min(self.voxel, self.table_resolution, self.window_xy, self.window_theta_deg) <= 0:
            raise ConfigError("slam: voxel, table_resolution and window sizes must be positive")


@dataclass(frozen=True)
class HallwayPipelineConfig:
    lateration: LaterationConfig = field(default_factory=LaterationConfig)
    asr: AsrConfig = field(default_factory=AsrConfig)
    map: HallwayMapConfig = field(default_factory=HallwayMapConfig)
    evaluation: MapEvalConfig = field(default_factory=MapEvalConfig)
    slam: HallwaySlamConfig = field(default_factory=HallwaySlamConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)


@dataclass(frozen=True)
class TechniqueResult:
    """Points of one technique (platform frame ``points_xy (N,2)``, ``pose (N,)``, angular ``half_width (N,)``)
    and its known-pose map."""

    points_xy: np.ndarray
    pose: np.ndarray
    half_width: np.ndarray
    ranges: np.ndarray
    grid: LogOddsGrid


@dataclass(frozen=True)
class HallwayResult:
    spec: GridSpec
    techniques: dict
    metrics: dict
    known_poses_xyt: np.ndarray
    slam_poses_xyt: np.ndarray | None
    slam_grid: LogOddsGrid | None
    timings: dict
    counts: dict


def to_world(poses_xyt: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
    """Move each platform-frame point ``points_xy[i]`` by its own pose ``poses_xyt[i]`` (``(N,3)``, ``(N,2)``)."""
    p = np.asarray(poses_xyt, dtype=float).reshape(-1, 3)
    q = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    return np.column_stack([p[:, 0] + c * q[:, 0] - s * q[:, 1], p[:, 1] + s * q[:, 0] + c * q[:, 1]])


def _build_map(spec: GridSpec, poses: np.ndarray, tech: dict, ism: InverseSensorModel) -> LogOddsGrid:
    grid = LogOddsGrid(spec)
    if len(tech["pose"]):
        pp = poses[tech["pose"]]
        pts = to_world(pp, tech["points_xy"])
        d = pts - pp[:, :2]
        grid.update_beams(pp[:, :2], np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1]), tech["half_width"], ism)
    return grid


def _grid_spec(log: HallwayLog, poses: np.ndarray, cfg: HallwayMapConfig) -> GridSpec:
    if log.scene is not None:
        seg = log.scene.segments_xy
        pts = np.vstack([seg[:, :2], seg[:, 2:], poses[:, :2]])
    else:
        pts = poses[:, :2]
    return GridSpec.around(pts, cfg.resolution, margin=cfg.margin)


def _techniques(log: HallwayLog, cfg: HallwayPipelineConfig, model: FmcwRadarModel) -> tuple[dict, dict]:
    """Platform-frame points of every technique plus the lateration candidates for the ghost statistics."""
    mc = cfg.map
    lat_tab = cycle_table(log, RIG_LATERATION)
    lat = lateration_points(lat_tab, model, cfg.lateration)
    r_lat = np.hypot(lat.points_xy[:, 0], lat.points_xy[:, 1])
    hw_lat = np.clip(lat.sigma_pd / np.maximum(r_lat, 1e-6), np.radians(mc.min_half_width_deg), np.radians(mc.max_half_width_deg))
    out = {
        "lateration_raw": {"points_xy": lat.points_xy, "pose": lat.pose, "half_width": hw_lat, "range": r_lat},
        "lateration": {
            "points_xy": lat.points_xy[lat.accepted],
            "pose": lat.pose[lat.accepted],
            "half_width": hw_lat[lat.accepted],
            "range": r_lat[lat.accepted],
        },
    }
    asr_tab = cycle_table(log, RIG_ASR)
    calib = AsrCalibration.from_beam(model.beam, log.scanner.asr_offset_deg, cfg.asr.max_angle_deg)
    zero_cfg = AsrConfig(AsrMode.ZERO, cfg.asr.zero_threshold, cfg.asr.max_angle_deg, cfg.asr.range_gate)
    cal_cfg = AsrConfig(AsrMode.CALIBRATED, cfg.asr.zero_threshold, cfg.asr.max_angle_deg, cfg.asr.range_gate)
    zero = asr_points(asr_tab, calib, zero_cfg)
    cal = asr_points(asr_tab, calib, cal_cfg)
    thr_angle = float(np.max(np.abs(calib.angle(np.array([-cfg.asr.zero_threshold, cfg.asr.zero_threshold]))[0])))
    out["asr"] = {"points_xy": zero.points_xy, "pose": zero.pose, "half_width": np.full(len(zero.pose), max(thr_angle, np.radians(mc.min_half_width_deg))), "range": zero.range}
    out["asr_calibrated"] = {"points_xy": cal.points_xy, "pose": cal.pose, "half_width": np.full(len(cal.pose), np.radians(mc.asr_calibrated_half_width_deg)), "range": cal.range}
    # raw range-only beams: nearest peak of ASR sensor 0, the full main beam
    r0 = asr_tab.ranges[:, 0, :]
    near = np.min(np.where(np.isfinite(r0), r0, np.inf), axis=1)
    sel = np.isfinite(near) & (asr_tab.scan < mc.raw_beam_scans)
    bore = asr_tab.beta[sel] + np.radians(log.scanner.asr_offset_deg) / 2
    rr = near[sel]
    out["raw_beam"] = {
        "points_xy": np.column_stack([rr * np.cos(bore), rr * np.sin(bore)]),
        "pose": asr_tab.pose[sel],
        "half_width": np.full(int(sel.sum()), np.radians(model.beam.beamwidth_deg) / 2),
        "range": rr,
    }
    return out, {"lateration": lat}


def _ghost_stats(log: HallwayLog, lat, poses: np.ndarray, tol: float) -> dict:
    world = to_world(poses[lat.pose], lat.points_xy)
    before = point_quality(world, log.scene, tol)
    after = point_quality(world[lat.accepted], log.scene, tol)
    out = {
        "candidates": before["n_points"],
        "accepted": after["n_points"],
        "ghost_rate_before": before["ghost_rate"],
        "ghost_rate_after": after["ghost_rate"],
        "mean_point_distance_before": before["mean_distance"],
        "mean_point_distance_after": after["mean_distance"],
    }
    if log.labels is not None and len(lat.rows):
        mixed = log.labels[lat.rows[:, 0]] != log.labels[lat.rows[:, 1]]
        out["mixed_object_rate_before"] = float(np.mean(mixed))
        out["mixed_object_rate_after"] = float(np.mean(mixed[lat.accepted])) if lat.accepted.any() else float("nan")
    return out


def _voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    if len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, idx = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(idx)]


def _slam(log: HallwayLog, tech: dict, cfg: HallwayPipelineConfig) -> tuple[np.ndarray, dict]:
    """CSM against the last ``submap_scans`` scans (in the frame of pose k-1, at their current estimates) plus
    odometry, on iSAM2; the first pose is fixed at the first odometry pose."""
    sc = cfg.slam
    odo = log.odometry.poses_xyt if log.odometry is not None else None
    if odo is None:
        raise InputError("SLAM with unknown poses needs odometry.tum", path=log.source)
    n = len(odo)
    scans = []
    for k in range(n):
        pts = _voxel_thin(tech["points_xy"][tech["pose"] == k], sc.voxel)
        scans.append(Scan(pts) if len(pts) >= sc.min_points else None)
    matcher = CorrelativeScanMatcher(
        MatcherConfig(window=SearchWindow(sc.window_xy, sc.window_xy, np.radians(sc.window_theta_deg)), temperature=sc.temperature)
    )
    table_cfg = LookupTableConfig(resolution=sc.table_resolution, sigma=sc.table_sigma)
    backend = Backend(cfg.backend)
    backend.add_pose(0, odo[0])
    backend.add_prior(0, odo[0], np.diag([1e-6, 1e-6, 1e-8]))
    backend.update()
    n_matches = n_degenerate = 0
    for k in range(1, n):
        delta = se2.between(odo[k - 1], odo[k])
        dist = float(np.hypot(delta[0], delta[1]))
        sxy = max(sc.odo_sigma_xy_per_m * dist, sc.odo_sigma_floor)
        sth = max(sc.odo_sigma_theta_per_m * dist, sc.odo_sigma_floor)
        backend.add_pose(k, se2.compose(backend.pose(k - 1), delta))
        backend.add_odometry(k - 1, k, delta, np.diag([sxy**2, sxy**2, sth**2]))
        refs = [j for j in range(max(0, k - sc.submap_scans), k) if scans[j] is not None]
        if scans[k] is not None and (k - 1) in refs:
            if len(refs) == 1:
                res = match_scan_to_scan(scans[k - 1], scans[k], delta, matcher, table_config=table_cfg)
            else:
                sub = Submap(backend.pose(k - 1), SubmapConfig(max_scans=len(refs), table=table_cfg), anchor_index=k - 1)
                for j in refs:
                    sub.insert(scans[j], backend.pose(j), index=j)
                res = matcher.match(scans[k], sub.table, delta)
            backend.add_between(k - 1, k, res.pose, res.covariance)
            n_matches += 1
            n_degenerate += int(np.any(res.degenerate))
        backend.update()
    return backend.estimate(), {"matches": n_matches, "degenerate_matches": n_degenerate}


def _ate(est: np.ndarray, gt: np.ndarray) -> dict:
    err = np.hypot(est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1])
    yaw = np.abs(se2.wrap(est[:, 2] - gt[:, 2]))
    return {
        "ate_rmse": float(np.sqrt(np.mean(err**2))),
        "ate_max": float(np.max(err)),
        "ate_final": float(err[-1]),
        "yaw_rmse_deg": float(np.degrees(np.sqrt(np.mean(yaw**2)))),
    }


def run_hallway_pipeline(log: HallwayLog, config: HallwayPipelineConfig | None = None) -> HallwayResult:
    """Both techniques (plus the raw-beam and calibrated-ASR variants), their known-pose maps, their scores against
    ``log.scene`` (when present) and, if enabled and odometry exists, SLAM with unknown poses."""
    cfg = config or HallwayPipelineConfig()
    model = FmcwRadarModel.from_mapping(log.sensor, source=log.source)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    known = log.groundtruth.poses_xyt if log.groundtruth is not None else None
    if known is None:
        raise InputError("mapping with known poses needs groundtruth.tum (the known scan poses)", path=log.source)
    techs, extra = _techniques(log, cfg, model)
    timings["frontends_s"] = time.perf_counter() - t0
    spec = _grid_spec(log, known, cfg.map)
    t0 = time.perf_counter()
    grids = {}
    for name in TECHNIQUES:
        ism = cfg.map.raw_ism if name == "raw_beam" else cfg.map.ism
        grids[name] = _build_map(spec, known, techs[name], ism)
    timings["mapping_s"] = time.perf_counter() - t0
    metrics: dict = {}
    ev = cfg.evaluation
    if log.scene is not None:
        t0 = time.perf_counter()
        for name in TECHNIQUES:
            m = map_quality(spec, grids[name].probability(), log.scene, known, ev)
            pts = to_world(known[techs[name]["pose"]], techs[name]["points_xy"])
            pq = point_quality(pts, log.scene, ev.tolerance)
            m.update({"n_points": pq["n_points"], "point_ghost_rate": pq["ghost_rate"], "mean_point_distance": pq["mean_distance"]})
            metrics[name] = m
        metrics["lateration"].update(_ghost_stats(log, extra["lateration"], known, ev.tolerance))
        f_l, f_a = metrics["lateration"]["f1"], metrics["asr"]["f1"]
        metrics["comparison"] = {
            "better_map_by_f1": "asr" if f_a > f_l else "lateration",
            "asr_minus_lateration_f1": float(f_a - f_l),
            "asr_minus_lateration_mean_wall_distance": float(
                metrics["asr"]["mean_wall_distance"] - metrics["lateration"]["mean_wall_distance"]
            ),
            "paper_claim_asr_better_confirmed": bool(
                f_a > f_l and metrics["asr"]["mean_wall_distance"] < metrics["lateration"]["mean_wall_distance"]
            ),
        }
        timings["evaluation_s"] = time.perf_counter() - t0
    slam_poses = slam_grid = None
    if cfg.slam.enabled and log.odometry is not None and log.n_poses >= 2:
        t0 = time.perf_counter()
        slam_poses, slam_counts = _slam(log, techs[cfg.slam.technique], cfg)
        slam_grid = _build_map(spec, slam_poses, techs[cfg.slam.technique], cfg.map.ism)
        timings["slam_s"] = time.perf_counter() - t0
        sm: dict = {"technique": cfg.slam.technique, **slam_counts}
        sm.update(_ate(slam_poses, known))
        sm["odometry"] = _ate(log.odometry.poses_xyt, known)
        if log.scene is not None:
            sm["map"] = map_quality(spec, slam_grid.probability(), log.scene, known, ev)
            sm["known_pose_map"] = {k: metrics[cfg.slam.technique][k] for k in ("precision", "recall", "f1", "mean_wall_distance")}
            odo_grid = _build_map(spec, log.odometry.poses_xyt, techs[cfg.slam.technique], cfg.map.ism)
            sm["odometry_map"] = map_quality(spec, odo_grid.probability(), log.scene, known, ev)
        sm["map_agreement_with_known_pose_map"] = _map_agreement(spec, slam_grid, grids[cfg.slam.technique], ev)
        metrics["slam"] = sm
    counts = {name: int(len(techs[name]["pose"])) for name in TECHNIQUES}
    counts["rows"] = log.n_rows
    counts["poses"] = log.n_poses
    results = {
        name: TechniqueResult(techs[name]["points_xy"], techs[name]["pose"], techs[name]["half_width"], techs[name]["range"], grids[name])
        for name in TECHNIQUES
    }
    return HallwayResult(spec, results, metrics, known, slam_poses, slam_grid, timings, counts)


def _map_agreement(spec: GridSpec, a: LogOddsGrid, b: LogOddsGrid, ev: MapEvalConfig) -> dict:
    """F1 of the occupied cells of map ``a`` against those of map ``b`` (within the evaluation tolerance)."""
    c = spec.centers_xy().reshape(-1, 2)
    ca = c[a.probability().reshape(-1) >= ev.occupied]
    cb = c[b.probability().reshape(-1) >= ev.occupied]
    if len(ca) == 0 or len(cb) == 0:
        return {"precision": 0.0, "recall": 0.0, "f1": 0.0}
    tol = ev.tolerance + 0.5 * spec.resolution
    p = float(np.mean(cKDTree(cb).query(ca)[0] <= tol))
    r = float(np.mean(cKDTree(ca).query(cb)[0] <= tol))
    return {"precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r > 0 else 0.0}
