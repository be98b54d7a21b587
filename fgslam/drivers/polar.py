"""Replay a polar scanning-radar log (``fgslam-polar-log/1``) through :class:`fgslam.slam.polar.PolarRadarSlam`
and write the outputs (``fgslam run`` on polar logs, the demo's lake section).

The driver knows the whole log; the SLAM object only what each rotation brings: before rotation k the driver
hands it the odometry and gyro samples up to the first one at or after the rotation's end (the rows are
interpolated between samples) and the valid GPS fixes up to that end. Metrics against ground truth and GPS are
computed after an SE(2) (rotation + translation) alignment, and also anchored at the first pose.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgslam import se2
from fgslam.backend import Backend, EdgeKind
from fgslam.errors import InputError
from fgslam.io.polarlog import PolarLog, read_polar_log
from fgslam.metrics import align_positions_se2
from fgslam.slam.polar import PolarRadarSlam, PolarSlamConfig, RotationMatch
from fgslam.types import Trajectory
from frontends.rslam import OdometrySource, PowerMap

__all__ = ["PolarRunResult", "gps_origin", "run_polar", "trajectory_metrics", "write_polar_outputs", "run_lake_demo"]


@dataclass
class PolarRunResult:
    """Estimated ``trajectory``, the dead-reckoning ``odometry_trajectory`` in the same (map) frame, the power
    ``map``, the ``backend`` (for the graph export), per-rotation ``matches``, timings (s) and metrics."""

    trajectory: Trajectory
    odometry_trajectory: Trajectory | None
    map: PowerMap
    backend: Backend
    matches: tuple[RotationMatch, ...]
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


def gps_origin(log: PolarLog, config: PolarSlamConfig, end_times: np.ndarray) -> np.ndarray:
    """The GPS frame for GPS factors: the first pose from aligning dead reckoning to the valid fixes of the first
    ``config.gps.align_seconds``."""
    if log.gps is None or log.odometry is None:
        raise InputError("GPS factors need gps.csv and odometry.tum", path=log.path)
    odo = OdometrySource(log.odometry, log.gyro)
    g = log.gps
    last = min(end_times[0] + config.gps.align_seconds, end_times[-1])
    sel = g.valid & (g.stamps >= end_times[0]) & (g.stamps <= last)
    if sel.sum() < 5:
        raise InputError("fewer than 5 valid GPS fixes to align the map frame", path=log.path)
    rel = odo.relative(end_times[0], g.stamps[sel])
    return align_positions_se2(rel[:, :2], g.positions_xy[sel])


def _upto(stamps: np.ndarray, t: float) -> int:
    """Number of samples up to and including the first one at or after ``t`` (all of them if none is)."""
    return min(int(np.searchsorted(stamps, t, side="left")) + 1, len(stamps))


def run_polar(log: PolarLog | str | Path, config: PolarSlamConfig | None = None, max_rotations: int = 0,
              origin_xyt: np.ndarray | None = None, progress: bool = False) -> PolarRunResult:
    """Replay ``log`` (its first ``max_rotations``, 0 = all) through :class:`PolarRadarSlam` and return the
    estimate, the map and metrics (when references exist).

    Frame: ``origin_xyt`` when given; else the GPS frame with GPS factors on; else the log's odometry frame (also
    with ``use_odometry`` off: the first pose is then the odometry's pose there); else the first pose."""
    t_start = time.perf_counter()
    c_start = time.process_time()
    cfg = config or PolarSlamConfig()
    if not isinstance(log, PolarLog):
        log = read_polar_log(log)
    if max_rotations < 0:
        raise InputError(f"max_rotations must be >= 0, got {max_rotations}")
    n = len(log) if max_rotations == 0 else min(len(log), max_rotations)
    if n < 2:
        raise InputError("a polar log needs at least 2 rotations", path=log.path)
    if cfg.use_odometry and log.odometry is None:
        raise InputError("log has no odometry.tum (run with --no-odometry for constant-velocity prediction)",
                         path=log.path)
    end_times = log.scan_stamps_us[:n].astype(float) * 1e-6
    if origin_xyt is None and cfg.gps.enabled:
        origin_xyt = gps_origin(log, cfg, end_times)
    odo_log = OdometrySource(log.odometry, log.gyro) if log.odometry is not None else None
    if origin_xyt is None and not cfg.use_odometry and odo_log is not None:
        origin_xyt = odo_log.odometer_poses_at([end_times[0]])[0]
    slam = PolarRadarSlam(log.sensor, cfg, origin_xyt=origin_xyt)

    feed_odo = cfg.use_odometry
    o_t = log.odometry.stamps if feed_odo else None
    g_t = log.gyro[0] if feed_odo and log.gyro is not None else None
    gps = log.gps if cfg.gps.enabled else None
    i_odo = i_gyro = i_gps = 0
    read_s = 0.0
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="R-SLAM", unit="img")
    for k in it:
        t0 = time.perf_counter()
        scan = log.scan(k)
        read_s += time.perf_counter() - t0
        times = scan.times_s()
        kw: dict = {}
        if feed_odo:
            j = _upto(o_t, times[-1])
            if j > i_odo:
                kw.update(odometry_stamps=o_t[i_odo:j], odometry_xyt=log.odometry.poses_xyt[i_odo:j])
            i_odo = j
            if g_t is not None:
                j = _upto(g_t, times[-1])
                if j > i_gyro:
                    kw.update(gyro_stamps=g_t[i_gyro:j], gyro_yaw_rate=log.gyro[1][i_gyro:j])
                i_gyro = j
        if gps is not None:
            j = int(np.searchsorted(gps.stamps, times[-1] + 1e-6, side="right"))
            v = gps.valid[i_gps:j]
            if v.any():
                kw.update(gps_stamps=gps.stamps[i_gps:j][v], gps_xy=gps.positions_xy[i_gps:j][v])
            i_gps = j
        slam.add_rotation(times, scan.azimuths_rad(log.sensor), scan.power, **kw)
    traj = slam.finish()
    odo_traj = None
    if odo_log is not None and cfg.use_odometry:
        odo_traj = Trajectory(traj.stamps, se2.compose(slam.origin_xyt, odo_log.relative(end_times[0], end_times)))
    timers = {"read_s": read_s, **slam.timings}
    timers["total_s"] = time.perf_counter() - t_start
    timers["cpu_s"] = time.process_time() - c_start
    timers["images"] = n
    timers["images_per_s"] = n / timers["total_s"]
    timers["cpu_s_per_image"] = timers["cpu_s"] / n
    metrics = _metrics(log, traj, odo_traj)
    return PolarRunResult(traj, odo_traj, slam.map(), slam.backend, slam.matches, timers, metrics)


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


def write_polar_outputs(result: PolarRunResult, out_dir: str | Path, config: PolarSlamConfig,
                        log: PolarLog) -> dict:
    """trajectory.tum (+ odometry.tum), map.pgm/yaml, map.png (with the trajectory), graph.g2o, report.json,
    config.yaml."""
    from PIL import Image, ImageDraw

    from fgslam.config import save_yaml
    from fgslam.grid import write_map_server
    from fgslam.io.tum import write_tum_trajectory_file
    from fgslam.outputs import write_json

    out = Path(out_dir)
    write_tum_trajectory_file(out / "trajectory.tum", result.trajectory)
    if result.odometry_trajectory is not None:
        write_tum_trajectory_file(out / "odometry.tum", result.odometry_trajectory)
    pmap = result.map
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
    deg = np.array([m.degenerate for m in result.matches], bool).reshape(-1, 3)
    report = {
        "pipeline": "rslam",
        "log": str(log.path),
        "simulated": log.meta.get("simulated"),
        "counts": {"rotations": len(result.trajectory.stamps), "matches": len(result.matches),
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
                  progress: bool = True, config: PolarSlamConfig | None = None) -> dict:
    """Simulate a lake log into ``out_dir/log`` and run R-SLAM into ``out_dir/rslam``; returns the report."""
    from fgslam.outputs import prepare_output_dir
    from frontends.sim.lake import LakeConfig, write_lake_log

    out = prepare_output_dir(out_dir, force=force)
    log_dir = prepare_output_dir(out / "log", force=force)
    write_lake_log(log_dir, LakeConfig(seed=seed, rotations=rotations), progress=progress)
    res_dir = prepare_output_dir(out / "rslam", force=force)
    cfg = config or PolarSlamConfig()
    log = read_polar_log(log_dir)
    result = run_polar(log, cfg, progress=progress)
    return write_polar_outputs(result, res_dir, cfg, log)
