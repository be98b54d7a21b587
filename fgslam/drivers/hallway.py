"""Replay a ``fgslam-hallway-log/1`` log revolution by revolution through :class:`fgslam.slam.scanners.ScannerSlam`,
score the maps against the log's true scene (when it has one) and write the outputs of ``fgslam run``.

Map extent: from the measurements only (every mapped point of every technique at the known poses and at the SLAM
poses, plus ``map.margin``), never from ``scene.yaml``. Scoring (:mod:`frontends.scanners.evaluate`): plain
tolerance, precision over every occupied cell, recall over the true geometry visible within
``evaluation.recall_range`` of a pose; both limits are written into report.json.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from fgslam import se2
from fgslam.config import save_yaml
from fgslam.errors import InputError
from fgslam.grid import GridSpec, LogOddsGrid, occupancy_to_trinary, write_map_server
from fgslam.io.hallwaylog import HALLWAY_LOG_FORMAT, HallwayLog, HallwayScene
from fgslam.io.tum import write_tum_trajectory_file
from fgslam.outputs import write_json
from fgslam.slam.scanners import (
    TECHNIQUES,
    ScannerConfig,
    ScannerRevolution,
    ScannerSlam,
    Technique,
    grid_spec_from_points,
    to_world,
)
from fgslam.types import Trajectory
from frontends.scanners.asr import AsrCalibration
from frontends.scanners.evaluate import MapEvalConfig, map_agreement, map_quality, point_quality
from frontends.scanners.radar import FmcwRadarModel

__all__ = ["HallwayRunConfig", "HallwayRunResult", "revolutions", "run_hallway_log", "write_hallway_outputs", "map_png"]


@dataclass(frozen=True)
class HallwayRunConfig(ScannerConfig):
    """``fgslam run`` settings for scanner logs: every :class:`ScannerConfig` setting (same keys in ``--config``)
    plus the scoring."""

    evaluation: MapEvalConfig = field(default_factory=MapEvalConfig)


@dataclass(frozen=True)
class HallwayRunResult:
    """Everything ``fgslam run`` writes: the grid ``spec``, one known-pose grid per technique (``grids``), the
    points (``points``), the SLAM trajectory and grid (None without odometry), ``metrics``, timings and counts."""

    spec: GridSpec
    grids: dict
    points: dict
    known_poses_xyt: np.ndarray
    slam_poses_xyt: np.ndarray | None
    slam_grid: LogOddsGrid | None
    metrics: dict
    timings: dict
    counts: dict


def revolutions(log: HallwayLog):
    """Yield ``(ScannerRevolution, odometry_xyt | None, known_xyt | None)`` in (pose, scan) order."""
    c = log.columns
    order = np.lexsort((c["scan"], c["pose"]))
    key = c["pose"][order] * log.scanner.scans_per_pose + c["scan"][order]
    bounds = np.flatnonzero(np.diff(key)) + 1
    groups = dict(zip(key[np.concatenate([[0], bounds])].tolist(), np.split(order, bounds))) if len(order) else {}
    odo = log.odometry.poses_xyt if log.odometry is not None else None
    gt = log.groundtruth.poses_xyt if log.groundtruth is not None else None
    empty = np.zeros(0, np.int64)
    for k in range(log.n_poses):
        for s in range(log.scanner.scans_per_pose):
            idx = groups.get(k * log.scanner.scans_per_pose + s, empty)
            rev = ScannerRevolution(k, s, c["step"][idx], c["rig"][idx], c["sensor"][idx], c["range"][idx],
                                    c["power_db"][idx], idx)
            yield rev, (odo[k] if odo is not None else None), (gt[k] if gt is not None else None)


def _ate(est: np.ndarray, gt: np.ndarray) -> dict:
    err = np.hypot(est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1])
    yaw = np.abs(se2.wrap(est[:, 2] - gt[:, 2]))
    return {
        "ate_rmse": float(np.sqrt(np.mean(err**2))),
        "ate_max": float(np.max(err)),
        "ate_final": float(err[-1]),
        "yaw_rmse_deg": float(np.degrees(np.sqrt(np.mean(yaw**2)))),
    }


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


def run_hallway_log(log: HallwayLog, config: HallwayRunConfig | None = None) -> HallwayRunResult:
    """Replay ``log`` through :class:`ScannerSlam`, build the known-pose map of every technique (and the SLAM map),
    score them against ``log.scene`` when present, and compare SLAM with the log's odometry."""
    cfg = config or HallwayRunConfig()
    model = FmcwRadarModel.from_mapping(log.sensor, source=log.source)
    known = log.groundtruth.poses_xyt if log.groundtruth is not None else None
    if known is None:
        raise InputError("mapping with known poses needs groundtruth.tum (the known scan poses)", path=log.source)
    slam_cfg = cfg.slam
    if log.odometry is None or log.n_poses < 2:
        slam_cfg = replace(slam_cfg, enabled=False)
    slam = ScannerSlam(replace(cfg, slam=slam_cfg), model, log.scanner)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    for rev, odo, gt in revolutions(log):
        slam.add_revolution(rev, odometry_xyt=odo if slam_cfg.enabled else None, known_xyt=gt)
    res = slam.finish()
    timings["replay_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    slam_poses = res.slam_poses_xyt
    world = [to_world(known[p.pose], p.points_xy) for p in res.techniques.values()]
    if slam_poses is not None:
        st = res.techniques[slam_cfg.technique]
        world.append(to_world(slam_poses[st.pose], st.points_xy))
    all_poses = known if slam_poses is None else np.vstack([known, slam_poses])
    spec = grid_spec_from_points(np.vstack(world), all_poses, cfg.map)
    layers = {t: slam.map_layers(t, known, spec) for t in TECHNIQUES}
    grids = {t: m.grid for t, m in layers.items()}
    timings["mapping_s"] = time.perf_counter() - t0
    metrics: dict = {"asr_calibration": res.calibration.to_mapping()}
    sim = log.meta_extra.get("simulated")
    sim_cfg = sim.get("config") if isinstance(sim, dict) else None
    if isinstance(sim_cfg, dict) and "asr_boresight_error_deg" in sim_cfg:
        metrics["asr_calibration"]["true_boresight_error_deg"] = float(sim_cfg["asr_boresight_error_deg"])
        metrics["asr_calibration"]["true_gain_mismatch_db"] = float(sim_cfg["asr_gain_mismatch_db"])
    ev = cfg.evaluation
    if log.scene is not None:
        t0 = time.perf_counter()
        for t in TECHNIQUES:
            m = map_quality(spec, grids[t].probability(), log.scene, known, ev)
            pts = to_world(known[res.techniques[t].pose], res.techniques[t].points_xy)
            pq = point_quality(pts, log.scene, ev.tolerance)
            m.update({"n_points": pq["n_points"], "point_ghost_rate": pq["ghost_rate"], "mean_point_distance": pq["mean_distance"]})
            metrics[t.value] = m
        metrics["lateration"].update(_ghost_stats(log, res.lateration, known, ev.tolerance))
        # the baseline the learnt calibration must not fall below: the nominal (datasheet) table
        nominal = AsrCalibration.from_beam(model.beam, log.scanner.asr_offset_deg, cfg.asr.max_angle_deg)
        g_nom = slam.map(Technique.ASR_CALIBRATED, known, spec, calibration=nominal)[1]
        metrics["asr_calibrated_nominal"] = map_quality(spec, g_nom.probability(), log.scene, known, ev)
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
        metrics["evaluation"] = ev.describe()
        timings["evaluation_s"] = time.perf_counter() - t0
    slam_grid = None
    if slam_poses is not None:
        t0 = time.perf_counter()
        tech = slam_cfg.technique
        slam_grid = slam.map(tech, slam_poses, spec)[1]
        sm: dict = dict(res.slam)
        sm.update(_ate(slam_poses, known))
        sm["odometry"] = _ate(log.odometry.poses_xyt, known)
        if log.scene is not None:
            sm["map"] = map_quality(spec, slam_grid.probability(), log.scene, known, ev)
            sm["known_pose_map"] = {k: metrics[tech.value][k] for k in ("precision", "recall", "f1", "mean_wall_distance")}
            odo_grid = slam.map(tech, log.odometry.poses_xyt, spec)[1]
            sm["odometry_map"] = map_quality(spec, odo_grid.probability(), log.scene, known, ev)
        sm["map_agreement_with_known_pose_map"] = map_agreement(spec, slam_grid.probability(), grids[tech].probability(), ev)
        metrics["slam"] = sm
        timings["slam_eval_s"] = time.perf_counter() - t0
    counts = {t.value: int(len(res.techniques[t].pose)) for t in TECHNIQUES}
    counts["rows"] = log.n_rows
    counts["poses"] = log.n_poses
    # occupied cells of map_asr_calibrated.pgm (at the written threshold) and of them those no return made occupied
    # (the span fill, ScannerMapConfig.wall_fill_gap)
    p_cal = grids[Technique.ASR_CALIBRATED].probability().reshape(-1)
    counts["asr_calibrated_occupied_cells"] = int(np.count_nonzero(p_cal >= ev.occupied))
    counts["asr_calibrated_inferred_cells"] = int(np.count_nonzero(
        p_cal[layers[Technique.ASR_CALIBRATED].inferred_cells] >= ev.occupied))
    return HallwayRunResult(spec, grids, res.techniques, known, slam_poses, slam_grid, metrics, timings, counts)


def map_png(
    path: Path, spec: GridSpec, grid: LogOddsGrid, poses_xyt: np.ndarray, title: str, scene: HallwayScene | None = None
) -> Path:
    """Occupancy probability (black = occupied) with the true walls (thin red) and the scan poses (blue)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prob = np.where(grid.observed, grid.probability(), 0.5)
    extent = (spec.origin_x, spec.origin_x + spec.width * spec.resolution, spec.origin_y, spec.origin_y + spec.height * spec.resolution)
    aspect = spec.height / spec.width
    # constrained layout: tight_layout on an equal-aspect axis warns that it changed the layout (matplotlib 3.11)
    fig, ax = plt.subplots(figsize=(12, max(3.0, 12 * aspect)), layout="constrained")
    ax.imshow(1.0 - prob, origin="lower", extent=extent, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    if scene is not None:
        for s in scene.segments_xy:
            ax.plot([s[0], s[2]], [s[1], s[3]], color="tab:red", lw=0.6, alpha=0.7)
    ax.plot(poses_xyt[:, 0], poses_xyt[:, 1], "o-", color="tab:blue", ms=3, lw=0.8)
    ax.set_title(title)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_hallway_outputs(out: Path, log_path: str, log: HallwayLog, result: HallwayRunResult, cfg: HallwayRunConfig) -> None:
    """Write the maps (map_server + PNG per technique, SLAM map), trajectory.tum, report.json and config.yaml."""
    spec = result.spec
    sim = log.meta_extra.get("simulated")
    label = f" (simulated, seed {sim.get('seed')})" if isinstance(sim, dict) else ""
    for t in TECHNIQUES:
        grid = result.grids[t]
        img = occupancy_to_trinary(grid.probability(), grid.observed, occupied=cfg.evaluation.occupied)
        write_map_server(out / f"map_{t.value}", spec, img, occupied_thresh=cfg.evaluation.occupied)
        f1 = result.metrics.get(t.value, {}).get("f1")
        title = f"{t.value}: known poses{label}" + (f", F1 {f1:.3f}" if f1 is not None else "")
        map_png(out / f"map_{t.value}.png", spec, grid, result.known_poses_xyt, title, log.scene)
    if result.slam_poses_xyt is not None:
        write_tum_trajectory_file(out / "trajectory.tum", Trajectory(log.odometry.stamps, result.slam_poses_xyt))
        img = occupancy_to_trinary(result.slam_grid.probability(), result.slam_grid.observed, occupied=cfg.evaluation.occupied)
        write_map_server(out / "map_slam", spec, img, occupied_thresh=cfg.evaluation.occupied)
        sm = result.metrics.get("slam", {})
        title = f"SLAM ({cfg.slam.technique.value}, unknown poses){label}, ATE {sm.get('ate_rmse', float('nan')):.3f} m"
        map_png(out / "map_slam.png", spec, result.slam_grid, result.slam_poses_xyt, title, log.scene)
    report = {
        "format": HALLWAY_LOG_FORMAT,
        "log": str(log_path),
        "simulated": {k: v for k, v in sim.items() if k != "config"} if isinstance(sim, dict) else None,
        "counts": result.counts,
        "timings": result.timings,
        "grid": {"resolution": spec.resolution, "width": spec.width, "height": spec.height,
                 "origin": [spec.origin_x, spec.origin_y], "extent_from": "measurements (mapped points and poses + margin)"},
        "metrics": result.metrics,
        "config": cfg,
    }
    write_json(out / "report.json", report)
    save_yaml(out / "config.yaml", cfg)
