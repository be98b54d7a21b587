"""``fgslam run HALLWAY_LOG --out DIR`` for ``fgslam-hallway-log/1`` logs: both scanner techniques, their maps with
known poses, SLAM with unknown poses, and report.json with the map-quality figures."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from fgslam.config import from_dict, load_yaml, save_yaml
from fgslam.grid import GridSpec, LogOddsGrid, occupancy_to_trinary, write_map_server
from fgslam.io.hallwaylog import HALLWAY_LOG_FORMAT, HallwayScene, read_hallway_log
from fgslam.io.tum import write_tum_trajectory_file
from fgslam.outputs import prepare_output_dir, write_json
from fgslam.pipeline_hallway import TECHNIQUES, HallwayPipelineConfig, HallwayResult, run_hallway_pipeline
from fgslam.types import Trajectory

__all__ = ["run", "write_outputs", "map_png"]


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
    fig, ax = plt.subplots(figsize=(12, max(3.0, 12 * aspect)))
    ax.imshow(1.0 - prob, origin="lower", extent=extent, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    if scene is not None:
        for s in scene.segments_xy:
            ax.plot([s[0], s[2]], [s[1], s[3]], color="tab:red", lw=0.6, alpha=0.7)
    ax.plot(poses_xyt[:, 0], poses_xyt[:, 1], "o-", color="tab:blue", ms=3, lw=0.8)
    ax.set_title(title)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_outputs(out: Path, log_path: str, log, result: HallwayResult, cfg: HallwayPipelineConfig) -> None:
    spec = result.spec
    sim = log.meta_extra.get("simulated")
    label = f" (simulated, seed {sim.get('seed')})" if isinstance(sim, dict) else ""
    for name in TECHNIQUES:
        grid = result.techniques[name].grid
        img = occupancy_to_trinary(grid.probability(), grid.observed, occupied=cfg.evaluation.occupied)
        write_map_server(out / f"map_{name}", spec, img, occupied_thresh=cfg.evaluation.occupied)
        f1 = result.metrics.get(name, {}).get("f1")
        title = f"{name}: known poses{label}" + (f", F1 {f1:.3f}" if f1 is not None else "")
        map_png(out / f"map_{name}.png", spec, grid, result.known_poses_xyt, title, log.scene)
    if result.slam_poses_xyt is not None:
        stamps = log.odometry.stamps
        write_tum_trajectory_file(out / "trajectory.tum", Trajectory(stamps, result.slam_poses_xyt))
        img = occupancy_to_trinary(result.slam_grid.probability(), result.slam_grid.observed, occupied=cfg.evaluation.occupied)
        write_map_server(out / "map_slam", spec, img, occupied_thresh=cfg.evaluation.occupied)
        sm = result.metrics.get("slam", {})
        title = f"SLAM ({cfg.slam.technique}, unknown poses){label}, ATE {sm.get('ate_rmse', float('nan')):.3f} m"
        map_png(out / "map_slam.png", spec, result.slam_grid, result.slam_poses_xyt, title, log.scene)
    report = {
        "format": HALLWAY_LOG_FORMAT,
        "log": str(log_path),
        "simulated": {k: v for k, v in sim.items() if k != "config"} if isinstance(sim, dict) else None,
        "counts": result.counts,
        "timings": result.timings,
        "grid": {"resolution": spec.resolution, "width": spec.width, "height": spec.height, "origin": [spec.origin_x, spec.origin_y]},
        "metrics": result.metrics,
        "config": cfg,
    }
    write_json(out / "report.json", report)
    save_yaml(out / "config.yaml", cfg)


def run(args: argparse.Namespace) -> int:
    data = load_yaml(args.config) if args.config else {}
    cfg = from_dict(HallwayPipelineConfig, data, where="hallway pipeline config")
    if args.no_odometry and cfg.slam.enabled:
        data = {**data, "slam": {**data.get("slam", {}), "enabled": False}}
        cfg = from_dict(HallwayPipelineConfig, data, where="hallway pipeline config")
    out = prepare_output_dir(args.out, force=args.force)
    log = read_hallway_log(args.log)
    result = run_hallway_pipeline(log, cfg)
    write_outputs(out, args.log, log, result, cfg)
    if not args.quiet:
        m = result.metrics
        for name in ("lateration", "asr"):
            if name in m:
                print(f"{name:>10}: F1 {m[name]['f1']:.3f}  precision {m[name]['precision']:.3f}  recall {m[name]['recall']:.3f}  "
                      f"mean wall distance {m[name]['mean_wall_distance']:.3f} m")
        if "slam" in m:
            print(f"      slam: ATE {m['slam']['ate_rmse']:.3f} m (odometry {m['slam']['odometry']['ate_rmse']:.3f} m)")
        print(f"results in {args.out_final}")
    return 0
