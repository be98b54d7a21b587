"""R-SLAM pipeline for polar scanning-radar logs (``fgslam-polar-log/1``): log -> front-end -> iSAM2 -> outputs.

Per rotation k (pose = robot pose at the rotation's last azimuth):
  1. predict ``x_k = x_{k-1} · odo(k-1 -> k)`` (odometry + gyro; constant velocity without odometry),
  2. de-skew the rows with odometry + gyro, build the multi-look image and correlate it against the map
     (``frontends.rslam``), giving a pose and a covariance,
  3. add to the graph: an odometry between-factor and the match as a between-factor from the matched submap's
     anchor pose ``x_a`` (``z`` = the matched pose in the anchor's frame, Huber-robust; a long baseline of
     L..2L rotations; covariance = the correlation surface's plus the submap members' pose uncertainty relative
     to the anchor, from the backend's joint marginals), optionally a robust GPS position prior,
  4. update iSAM2, hand the new estimates of the anchors and pending rotations to the front-end, and commit the
     rotation at the new estimate (it is merged into its submap once it leaves the multi-look window).
The map frame is the first pose (seed: "the first scan is directed at 0°"); with GPS factors on, it is the GPS
frame, initialised by aligning dead reckoning to the first GPS fixes. Metrics against ground truth and GPS are
computed after an SE(2) (rotation + translation) alignment, and also anchored at the first pose.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgslam import se2
from fgslam.backend import Backend, BackendConfig, EdgeKind
from fgslam.errors import ConfigError, InputError
from fgslam.factors import Robust, RobustKernel
from fgslam.io.polarlog import PolarLog, read_polar_log
from fgslam.metrics import align_positions_se2
from fgslam.types import Trajectory
from frontends.rslam import OdometrySource, RSlamConfig, RSlamFrontend, row_poses_from_odometry

__all__ = ["OdometryNoise", "GpsFactors", "PolarPipelineConfig", "PolarRunResult", "run_polar_pipeline",
           "write_polar_outputs", "trajectory_metrics", "run_lake_demo"]


@dataclass(frozen=True)
class OdometryNoise:
    """Odometry between-factor sigmas: per metre travelled (longitudinal, lateral: the odometer does not see
    side-slip or current) plus floors; heading from the gyro per second of integration."""

    longitudinal_per_m: float = 0.03
    lateral_per_m: float = 0.08
    min_xy: float = 0.02
    yaw_deg_per_s: float = 0.06
    min_yaw_deg: float = 0.02

    def covariance(self, delta_xyt: np.ndarray, dt: float) -> np.ndarray:
        d = float(np.hypot(delta_xyt[0], delta_xyt[1]))
        sl = self.min_xy + self.longitudinal_per_m * d
        st = self.min_xy + self.lateral_per_m * d
        sy = math.radians(self.min_yaw_deg + self.yaw_deg_per_s * dt)
        return np.diag([sl**2, st**2, sy**2])


@dataclass(frozen=True)
class GpsFactors:
    """Optional GPS position priors (off by default: GPS is the reference). Huber-robust, ``sigma`` m."""

    enabled: bool = False
    sigma: float = 1.0
    huber_k: float = 1.345
    align_seconds: float = 120.0


@dataclass(frozen=True)
class PolarPipelineConfig:
    rslam: RSlamConfig = field(default_factory=RSlamConfig)
    odometry: OdometryNoise = field(default_factory=OdometryNoise)
    gps: GpsFactors = field(default_factory=GpsFactors)
    backend: BackendConfig = field(default_factory=BackendConfig)
    use_odometry: bool = True
    use_matching: bool = True
    match_huber_k: float = 2.0
    max_rotations: int = 0  # 0 = all

    def __post_init__(self) -> None:
        if self.max_rotations < 0:
            raise ConfigError("max_rotations must be >= 0")
        if not self.use_odometry and not self.use_matching:
            raise ConfigError("at least one of use_odometry / use_matching must be on")


@dataclass
class PolarRunResult:
    """Estimated ``trajectory``, the dead-reckoning ``odometry_trajectory`` in the same (map) frame, the front-end
    (holding the map), the backend, per-rotation match records and timings (seconds)."""

    trajectory: Trajectory
    odometry_trajectory: Trajectory | None
    frontend: RSlamFrontend
    backend: Backend
    matches: list[dict]
    timings: dict
    metrics: dict


def trajectory_metrics(est: Trajectory, ref_stamps: np.ndarray, ref_xy: np.ndarray,
                       ref_first_pose: np.ndarray | None = None) -> dict:
    """ATE (RMSE, m) after SE(2) alignment, and — when ``ref_first_pose`` is given — anchored at the first pose
    with the end-point drift in % of the distance travelled. The estimate is interpolated at ``ref_stamps``."""
    t = np.asarray(ref_stamps, float)
    ok = (t >= est.stamps[0] - 1e-6) & (t <= est.stamps[-1] + 1e-6) & np.all(np.isfinite(ref_xy), axis=1)
    t, ref = t[ok], np.asarray(ref_xy, float)[ok]
    if len(t) < 3:
        raise InputError("fewer than 3 reference positions overlap the trajectory")
    p = est.poses_xyt
    exy = np.column_stack([np.interp(t, est.stamps, p[:, 0]), np.interp(t, est.stamps, p[:, 1])])
    T = align_positions_se2(exy, ref)
    aligned = se2.transform_points(T, exy)
    err = np.linalg.norm(aligned - ref, axis=1)
    length = float(np.sum(np.linalg.norm(np.diff(ref, axis=0), axis=1)))
    out = {"n": int(len(t)), "ate_rmse_m": float(np.sqrt(np.mean(err**2))), "ate_max_m": float(err.max()),
           "length_m": length}
    if ref_first_pose is not None:
        anchor = se2.compose(np.asarray(ref_first_pose, float), se2.inverse(p[0]))
        anch = se2.transform_points(anchor, exy)
        ea = np.linalg.norm(anch - ref, axis=1)
        out["ate_rmse_anchored_m"] = float(np.sqrt(np.mean(ea**2)))
        out["final_error_m"] = float(ea[-1])
        out["drift_pct"] = float(100.0 * ea[-1] / max(length, 1e-9))
    return out


def _constant_velocity(poses: list[np.ndarray]) -> np.ndarray:
    if len(poses) < 2:
        return np.zeros(3)
    return se2.between(poses[-2], poses[-1])


def run_polar_pipeline(log: PolarLog | str | Path, config: PolarPipelineConfig | None = None,
                       progress: bool = False) -> PolarRunResult:
    """Run R-SLAM over a polar log and return the estimate, the map and metrics (when references exist)."""
    t_start = time.perf_counter()
    c_start = time.process_time()
    cfg = config or PolarPipelineConfig()
    if not isinstance(log, PolarLog):
        log = read_polar_log(log)
    n = len(log) if cfg.max_rotations == 0 else min(len(log), cfg.max_rotations)
    if n < 2:
        raise InputError("a polar log needs at least 2 rotations", path=log.path)
    odo = None
    if log.odometry is not None and cfg.use_odometry:
        odo = OdometrySource(log.odometry, log.gyro)
    elif cfg.use_odometry and log.odometry is None:
        raise InputError("log has no odometry.tum (run with --no-odometry for constant-velocity prediction)",
                         path=log.path)
    end_times = log.scan_stamps_us[:n].astype(float) * 1e-6

    backend = Backend(cfg.backend)
    def joint_covariance(indices):
        # the frontend asks while this rotation's pose and odometry are staged: commit them first (Backend reads
        # never flush; this keeps the update sequence of the runs before that rule)
        if backend.pending:
            backend.update()
        return backend.joint_covariance(indices)

    frontend = RSlamFrontend(log.sensor, cfg.rslam, joint_covariance=joint_covariance)
    gps_robust = Robust(RobustKernel.HUBER, cfg.gps.huber_k)
    match_robust = Robust(RobustKernel.HUBER, cfg.match_huber_k)

    # map frame: first pose at the identity, or the GPS frame when GPS factors are used
    origin = np.zeros(3)
    gps_cov = np.eye(2) * cfg.gps.sigma**2
    if cfg.gps.enabled:
        if log.gps is None or odo is None:
            raise InputError("GPS factors need gps.csv and odometry.tum", path=log.path)
        g = log.gps
        sel = g.valid & (g.stamps >= end_times[0]) & (g.stamps <= min(end_times[0] + cfg.gps.align_seconds, end_times[n - 1]))
        if sel.sum() < 5:
            raise InputError("fewer than 5 valid GPS fixes to align the map frame", path=log.path)
        rel = odo.relative(end_times[0], g.stamps[sel])
        origin = align_positions_se2(rel[:, :2], g.positions_xy[sel])

    timers = {"read_s": 0.0, "prepare_s": 0.0, "match_s": 0.0, "graph_s": 0.0, "map_s": 0.0}
    matches: list[dict] = []
    est_poses: list[np.ndarray] = []
    gps_idx = 0
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="R-SLAM", unit="img")
    for k in it:
        t0 = time.perf_counter()
        scan = log.scan(k)
        t1 = time.perf_counter()
        rows = row_poses_from_odometry(scan, log.sensor, odo.relative) if odo is not None else None
        prep = frontend.prepare(scan, rows)
        t2 = time.perf_counter()
        timers["read_s"] += t1 - t0
        timers["prepare_s"] += t2 - t1
        if k == 0:
            backend.add_pose(0, origin)
            backend.add_prior(0, origin, np.diag([1e-4, 1e-4, 1e-6]))
            pose = origin
        else:
            prev = est_poses[-1]
            if odo is not None:
                delta = odo.relative(end_times[k - 1], np.array([end_times[k]]))[0]
            else:
                delta = _constant_velocity(est_poses)
            pred = se2.compose(prev, delta)
            backend.add_pose(k, pred)
            if odo is not None:
                backend.add_odometry(k - 1, k, delta, cfg.odometry.covariance(delta, end_times[k] - end_times[k - 1]))
            t3 = time.perf_counter()
            rec = {"k": k, "matched": False}
            if cfg.use_matching:
                m = frontend.match(prep, pred)
                robust = match_robust if odo is not None else None
                backend.add_between(m.anchor, k, m.anchor_xyt, m.cov_xyt, robust=robust)
                rec = {"k": k, "matched": True, "anchor": m.anchor, "z_xyt": m.anchor_xyt.tolist(),
                       "cov_xyt": m.cov_xyt.tolist(), "degenerate": m.degenerate.tolist(), "score": m.score,
                       "sigma_xyt": np.sqrt(np.diag(m.cov_xyt)).tolist(), "n_points": m.n_points,
                       "correction_xyt": se2.between(pred, m.pose_xyt).tolist(),
                       "member_cov_xyt": None if m.member_cov_xyt is None else m.member_cov_xyt.tolist()}
            elif odo is None:
                raise ConfigError("without odometry the matcher must be on")
            t4 = time.perf_counter()
            timers["match_s"] += t4 - t3
            if cfg.gps.enabled and log.gps is not None:
                g = log.gps
                while gps_idx < len(g.stamps) and g.stamps[gps_idx] <= end_times[k] + 1e-6:
                    if g.valid[gps_idx] and abs(g.stamps[gps_idx] - end_times[k]) < 0.5:
                        backend.add_position_prior(k, g.positions_xy[gps_idx], gps_cov, robust=gps_robust)
                    gps_idx += 1
            backend.update()
            pose = backend.pose(k)
            frontend.refresh(backend.pose)
            timers["graph_s"] += time.perf_counter() - t4
            matches.append(rec)
        t5 = time.perf_counter()
        est_poses.append(np.asarray(pose, float))
        frontend.commit(prep, pose)
        timers["map_s"] += time.perf_counter() - t5
    t6 = time.perf_counter()
    final = backend.estimate()
    frontend.finish(lambda i: final[i])
    timers["map_s"] += time.perf_counter() - t6
    traj = Trajectory(end_times, final)
    odo_traj = None
    if odo is not None:
        rel = odo.relative(end_times[0], end_times)
        odo_traj = Trajectory(end_times, se2.compose(origin, rel))
    timers["total_s"] = time.perf_counter() - t_start
    timers["cpu_s"] = time.process_time() - c_start
    timers["images"] = n
    timers["images_per_s"] = n / timers["total_s"]
    timers["cpu_s_per_image"] = timers["cpu_s"] / n
    metrics = _metrics(log, traj, odo_traj)
    return PolarRunResult(traj, odo_traj, frontend, backend, matches, timers, metrics)


def _metrics(log: PolarLog, traj: Trajectory, odo_traj: Trajectory | None) -> dict:
    out: dict = {}
    candidates = {"slam": traj}
    if odo_traj is not None:
        candidates["odometry"] = odo_traj
    if log.groundtruth is not None:
        gt = log.groundtruth
        first = np.array([np.interp(traj.stamps[0], gt.stamps, gt.poses_xyt[:, i]) for i in range(2)] +
                         [np.interp(traj.stamps[0], gt.stamps, np.unwrap(gt.poses_xyt[:, 2]))])
        out["groundtruth"] = {name: trajectory_metrics(t, gt.stamps, gt.poses_xyt[:, :2], first)
                              for name, t in candidates.items()}
    if log.gps is not None and int(log.gps.valid.sum()) >= 3:
        g = log.gps
        out["gps"] = {name: trajectory_metrics(t, g.stamps[g.valid], g.positions_xy[g.valid])
                      for name, t in candidates.items()}
        out["gps"]["valid_fraction"] = float(g.valid.mean())
    return out


def write_polar_outputs(result: PolarRunResult, out_dir: str | Path, config: PolarPipelineConfig,
                        log: PolarLog) -> dict:
    """trajectory.tum, map.pgm/yaml, map.png (with the trajectory), graph.g2o, report.json, config.yaml."""
    from PIL import Image, ImageDraw

    from fgslam.config import save_yaml
    from fgslam.grid import write_map_server
    from fgslam.io.tum import write_tum_trajectory_file
    from fgslam.outputs import write_json

    out = Path(out_dir)
    write_tum_trajectory_file(out / "trajectory.tum", result.trajectory)
    if result.odometry_trajectory is not None:
        write_tum_trajectory_file(out / "odometry.tum", result.odometry_trajectory)
    pmap = result.frontend.map
    spec, tri = pmap.trinary()
    write_map_server(out / "map", spec, tri)
    spec_g, grey = pmap.grey()
    img = Image.fromarray(np.flipud(grey), mode="L").convert("RGB")
    scale = 1
    if max(img.size) > 6000:
        scale = int(math.ceil(max(img.size) / 6000))
        img = img.resize((img.size[0] // scale, img.size[1] // scale), Image.BILINEAR)
    draw = ImageDraw.Draw(img)
    p = result.trajectory.poses_xyt
    px = (p[:, 0] - spec_g.origin_x) / spec_g.resolution / scale
    py = img.size[1] - (p[:, 1] - spec_g.origin_y) / spec_g.resolution / scale
    draw.line(list(zip(px.tolist(), py.tolist())), fill=(230, 30, 30), width=2)
    img.save(out / "map.png")
    files = ["trajectory.tum", "map.pgm", "map.yaml", "map.png", "report.json", "config.yaml",
             _write_g2o(result, out / "graph.g2o")]
    deg = np.array([m.get("degenerate", [False] * 3) for m in result.matches], bool).reshape(-1, 3)
    report = {
        "pipeline": "rslam",
        "log": str(log.path),
        "simulated": log.meta.get("simulated"),
        "counts": {"rotations": len(result.trajectory.stamps), "matches": int(sum(m["matched"] for m in result.matches)),
                   "degenerate_matches": int(deg.any(axis=1).sum()), "factors": result.backend.n_factors,
                   "map_cells_observed": int((pmap.n_obs > 0).sum())},
        "timings": result.timings,
        "metrics": result.metrics,
        "config": config,
        "files": files,
    }
    write_json(out / "report.json", report)
    save_yaml(out / "config.yaml", config)
    return report


def _write_g2o(result: PolarRunResult, path: Path) -> str:
    """Poses and relative-pose edges in g2o text (VERTEX_SE2 / EDGE_SE2, upper-triangular information)."""
    lines = []
    for k, p in zip(result.backend.indices, result.trajectory.poses_xyt):
        lines.append(f"VERTEX_SE2 {k} {p[0]:.6f} {p[1]:.6f} {p[2]:.9f}")
    for e in result.backend.edges:
        if e.kind in (EdgeKind.BETWEEN, EdgeKind.ODOMETRY, EdgeKind.LOOP) and e.measured_xyt is not None:
            info = np.linalg.inv(e.covariance)
            up = info[np.triu_indices(3)]
            m = e.measured_xyt
            lines.append(f"EDGE_SE2 {e.i} {e.j} {m[0]:.6f} {m[1]:.6f} {m[2]:.9f} " + " ".join(f"{v:.6g}" for v in up))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path.name


def run_lake_demo(out_dir: str | Path, rotations: int = 300, seed: int = 7, force: bool = False,
                  progress: bool = True, config: PolarPipelineConfig | None = None) -> dict:
    """Simulate a lake log into ``out_dir/log`` and run R-SLAM into ``out_dir/rslam``; returns the report."""
    from fgslam.outputs import prepare_output_dir
    from frontends.sim.lake import LakeConfig, write_lake_log

    out = prepare_output_dir(out_dir, force=force)
    log_dir = prepare_output_dir(out / "log", force=force)
    write_lake_log(log_dir, LakeConfig(seed=seed, rotations=rotations), progress=progress)
    res_dir = prepare_output_dir(out / "rslam", force=force)
    cfg = config or PolarPipelineConfig()
    log = read_polar_log(log_dir)
    result = run_polar_pipeline(log, cfg, progress=progress)
    return write_polar_outputs(result, res_dir, cfg, log)
