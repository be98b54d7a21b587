"""Replays of a ``fgslam-radar-log/1`` log through the tunnel radar SLAM and the outputs of fgslam/docs/formats.md, "Outputs of a run".

The thin app layer over :mod:`fgslam.slam.tunnel` (one pass: :func:`run_log`) and :mod:`fgslam.slam.multipath`
(the revision loop): it reads nothing itself and writes ``trajectory.tum``, ``map.pgm``/``map.yaml``,
``hits.pgm``/``hits.yaml``, ``map.png``, ``detections.csv`` (input rows + ``class``, ``weight``; the revision adds
``theta_range`` and ``evidence``), ``graph.g2o``, ``report.json`` and ``config.yaml``.
"""

from __future__ import annotations

import gc
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fgslam.backend import Backend, EdgeKind
from fgslam.config import save_yaml, to_dict
from fgslam.drivers.memory import release_free_memory
from fgslam.errors import ConfigError
from fgslam.grid import (GridSpec, LogOddsGrid, MapImages, write_map_png, write_map_server,
                         write_map_server_yaml)
from fgslam.io.radarlog import RadarLog, RadarLogFile, write_detection_blocks, write_detections_csv
from fgslam.io.tum import write_tum_trajectory_file
from fgslam.outputs import prepare_output_dir, write_json
from fgslam.slam.tunnel import (MapConfig, TunnelRunResult, TunnelSlamConfig, _all_true, detection_map_images,
                                detection_maps, detection_points_world, replay_log,
                                write_detection_map_pgms)
from fgslam.types import Rail, Trajectory

if TYPE_CHECKING:  # the revision's modules load only when a revision runs (not for --frontend csm)
    from fgslam.slam.multipath import Frontend, MultipathRunConfig, RevisedResult

__all__ = [
    "run_log",
    "radar_metrics",
    "detections_world",
    "build_maps",
    "map_images",
    "write_map_images",
    "write_maps",
    "write_radar_outputs",
    "detection_table",
    "write_revised_outputs",
    "run_revised_cli",
]


def run_log(log: RadarLog, config: TunnelSlamConfig, weights: np.ndarray | None = None,
            classes: np.ndarray | None = None, progress: bool = False) -> TunnelRunResult:
    """One pass of ``log`` through :class:`fgslam.slam.tunnel.TunnelRadarSlam` (:func:`replay_log`)."""
    release_free_memory()  # what reading the log freed, before the replay's own allocations
    result = replay_log(log, config, weights=weights, classes=classes, progress=progress)
    # the replay's TunnelRadarSlam is garbage now but a reference cycle (its follower holds one of its bound
    # methods), so only a collection frees it: its loop store, submaps and per-scan arrays go now, before the
    # outputs' grids, not at some later collection (or never before the map build)
    gc.collect()
    return result


# ---------------------------------------------------------------------- evaluation
def radar_metrics(est: Trajectory, gt: Trajectory, track_direction: float = 0.0, rail: Rail | None = None) -> dict:
    """Seed paper 000 metrics (eqs. 10–12, :func:`fgslam.metrics.track_errors`; along a curved ``rail`` by arc
    length) plus ATE (RMSE of the position error, no alignment: the start is known on the rail) and RPE (delta 1
    scan), on per-scan trajectories."""
    from fgslam import metrics

    te = metrics.track_errors(est, gt, track_direction=track_direction, rail=rail)
    a = metrics.ate(est, gt, align=False)
    r = metrics.rpe(est, gt, delta=1)
    return {
        "error_x": te.error_x,
        "rmse_y": te.rmse_y,
        "rmse_theta": te.rmse_theta,
        "ate": a.translation.rmse,
        "rpe_translation": r.translation.rmse,
        "rpe_rotation": r.rotation.rmse,
    }


# ---------------------------------------------------------------------- maps and outputs
def detections_world(log: RadarLog, trajectory: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """World points ``(M,2)`` of every detection of ``log`` and the world sensor position ``(M,2)`` it was seen
    from, along the per-scan ``trajectory``."""
    return detection_points_world(trajectory.poses_xyt, log.scan, log.points_sensor_xy(), log.mount_xyt)


def build_maps(
    log: RadarLog, trajectory: Trajectory, weights: np.ndarray, cfg: MapConfig
) -> tuple[GridSpec, np.ndarray, LogOddsGrid]:
    """The normalised hit-count grid and the log-odds grid of the weighted detections along ``trajectory``."""
    return detection_maps(trajectory.poses_xyt, log.scan, log.points_sensor_xy(), log.mount_xyt, weights, cfg)


def map_images(log: RadarLog | RadarLogFile, trajectory: Trajectory, weights: np.ndarray | None,
               cfg: MapConfig) -> MapImages:
    """The images of :func:`build_maps` (map.pgm, hits.pgm, map.png's grey), built from the log in chunks of scans
    (:func:`fgslam.slam.tunnel.detection_map_images`): memory bounded by the map's cells, not the detections.

    Chunks of :data:`MAP_CHUNK_SCANS` scans, the freed heap given back before each (:func:`release_free_memory`):
    a chunk's temporaries (world points, ray origins and steps, ~50 B per detection) land in the heap the replay
    left fragmented, and without the trim the pages they touched stay resident under the grids (benchmarks/results/
    memory.md, 2026-12-18 d). The grids are sums of integers (or float sums in ray order), so the chunking does
    not change a pixel."""
    return detection_map_images(trajectory.poses_xyt, _trimmed_chunks(log, weights), log.mount_xyt, cfg)


def _trimmed_chunks(log: RadarLog | RadarLogFile, weights: np.ndarray | None):
    chunks = log.detection_chunks(weights, scans_per_chunk=MAP_CHUNK_SCANS)

    def trimmed_chunks():
        for chunk in chunks():
            release_free_memory()  # the previous chunk's temporaries
            yield chunk
        release_free_memory()  # the last chunk's, before the next pass (or the images)

    return trimmed_chunks


MAP_CHUNK_SCANS = 1024  # 16k detections of the simulated tunnel per chunk (~3 MB of temporaries); 4096 before


def write_maps(out: Path, log: RadarLog | RadarLogFile, traj: Trajectory, weights: np.ndarray | None, cfg: MapConfig,
               label: str) -> None:
    """The files of :func:`write_map_images` of :func:`map_images`, byte for byte, with map.pgm and hits.pgm
    written block by block as the grids are read (no whole occupancy / hits image: 5 bytes per cell at the peak
    instead of 7 with unit weights; benchmarks/results/memory.md, 2026-12-18 e)."""
    spec, grey = write_detection_map_pgms(traj.poses_xyt, _trimmed_chunks(log, weights), log.mount_xyt, cfg,
                                          out / "map.pgm", out / "hits.pgm")
    _write_map_files(out, spec, None, None, grey, traj, log.groundtruth, label)


def write_map_images(out: Path, images: MapImages, traj: Trajectory, gt: Trajectory | None, label: str) -> None:
    """map.pgm/yaml (trinary), hits.pgm/yaml (``mode: scale``, 0 = most hits) and map.png (the occupancy
    probability, white free, black occupied; the ground truth in green, when the log has it, under the estimate
    in red)."""
    _write_map_files(out, images.spec, images.occupancy, images.hits, images.grey, traj, gt, label)


def _write_map_files(out: Path, spec: GridSpec, occupancy: np.ndarray | None, hits: np.ndarray | None,
                     grey: np.ndarray, traj: Trajectory, gt: Trajectory | None, label: str) -> None:
    """map/hits .pgm + .yaml and map.png; ``occupancy`` / ``hits`` None: their PGMs are written already."""
    import yaml

    for stem, image in (("map", occupancy), ("hits", hits)):
        if image is None:
            write_map_server_yaml(out / stem, spec)
        else:
            write_map_server(out / stem, spec, image)
    hits_yaml = out / "hits.yaml"
    meta = yaml.safe_load(hits_yaml.read_text(encoding="utf-8"))
    meta["mode"] = "scale"  # continuous normalised hit count, 0 = most hits
    hits_yaml.write_text(yaml.safe_dump(meta, sort_keys=False), encoding="utf-8")
    tracks = [] if gt is None else [(gt.poses_xyt[:, :2], (40, 170, 40), "ground truth")]
    tracks.append((traj.poses_xyt[:, :2], (220, 30, 30), label))
    write_map_png(out / "map.png", spec, grey, tuple(tracks))


def write_radar_outputs(
    out: str | Path,
    log: RadarLog | RadarLogFile,
    result: TunnelRunResult,
    config: TunnelSlamConfig,
    force: bool = False,
    extra_report: dict | None = None,
) -> dict:
    """Write every output of fgslam/docs/formats.md, "Outputs of a run" into ``out`` (refused if it holds results, unless ``force``).

    Returns the report dict (also written as report.json). ``log`` may be a :class:`RadarLogFile` (the replay of
    ``fgslam run``: the detections are read from disk again for the map and detections.csv).
    """
    out = prepare_output_dir(out, force)
    traj = result.trajectory
    write_tum_trajectory_file(out / "trajectory.tum", traj)
    release_free_memory()  # the replay's freed heap (28 MB at 2 km), so the map's grids do not come on top of it
    write_maps(out, log, traj, result.weights, config.map, result.frontend.value)
    # the input rows, then class and weight, block by block (a RadarLogFile reads them from disk)
    added = {"class": result.classes, "weight": result.weights}
    write_detection_blocks(out / "detections.csv", (*log.names, *added), log.column_blocks(added))
    if result.backend is not None:
        _write_graph(out / "graph.g2o", result.backend)
    save_yaml(out / "config.yaml", config)
    report = {
        "format": "fgslam-radar-run/1",
        "log": log.source,
        "simulated": log.meta_extra.get("simulated"),
        "frontend": result.frontend.value,
        "config": to_dict(config),
        "counts": {
            "scans": int(log.n_scans),
            "detections": int(log.n_detections),
            "matches": int(result.n_matches),
            "rejected_matches": int(result.n_rejected),
            "degenerate_matches": int(result.n_degenerate),
            "slip_steps": int(len(result.slip_keys)),  # keyframe steps the encoder slip gate flagged
        },
        "slip_keys": [int(k) for k in result.slip_keys],  # the scan index ending each flagged step
        "loop_closure": result.loop_closure,
        "odometry_scale": result.odometry_scale,
        "timings": {
            "total_s": float(result.total_s),
            "per_scan_ms": float(1000.0 * np.mean(result.per_scan_s)),
            "scans_per_s": float(log.n_scans / max(result.total_s, 1e-9)),
        },
    }
    if log.groundtruth is not None:
        direction = log.rail.direction if log.rail is not None else 0.0
        report["metrics"] = radar_metrics(traj, log.groundtruth, direction, rail=log.rail)
    if extra_report:
        report.update(extra_report)
    write_json(out / "report.json", report)
    return report


def _write_graph(path: Path, backend: Backend) -> None:
    """graph.g2o: each scaled odometry edge is exported with its translation times the final estimate of its own
    scale segment (the other edges as they are)."""
    from fgslam.io.g2o import write_g2o_file
    from fgslam.posegraph import pose_graph_from_backend

    pg = pose_graph_from_backend(backend)
    scales = backend.odometry_scales()
    # the SE2 edges of pose_graph_from_backend, in its order (Doppler, GPS, priors and rails are not SE2 edges)
    se2_edges = [e for e in backend.edges if e.kind not in (EdgeKind.RAIL, EdgeKind.PRIOR, EdgeKind.VELOCITY)
                 and e.measured_xyt is not None and e.j >= 0]
    factor = np.array([scales[e.scale_segment] if e.scaled else 1.0 for e in se2_edges]).reshape(-1)
    meas = pg.measured_xyt.copy()
    meas[:, :2] *= factor[:, None]
    write_g2o_file(path, replace(pg, measured_xyt=meas))


def detection_table(log: RadarLog, result: RevisedResult) -> dict[str, np.ndarray]:
    """Input columns plus ``class``, ``weight``, ``theta_range`` (rad, NaN for plain CSM) and ``evidence`` (bit set
    of :class:`frontends.multipath.Evidence`)."""
    cols = dict(log.columns())
    c = result.classification
    m = log.n_detections
    if c is None:
        cols.update({"class": _all_true(m), "weight": np.ones(m), "theta_range": np.full(m, np.nan),
                     "evidence": np.zeros(m, dtype=np.int64)})
    else:
        cols.update({"class": c.class_strings(), "weight": c.weight, "theta_range": c.theta_range,
                     "evidence": c.evidence.astype(np.int64)})
    return cols


def write_revised_outputs(out, log: RadarLog, result: RevisedResult, config: MultipathRunConfig, frontend: Frontend,
                          force: bool = False) -> dict:
    """The pipeline's outputs (fgslam/docs/formats.md, "Outputs of a run") with the revision's columns in detections.csv and its statistics in
    report.json; config.yaml holds the whole :class:`MultipathRunConfig`."""
    from frontends.multipath import point_statistics

    extra = {
        "revision": {
            "frontend": frontend.value,
            "passes": result.passes,
            "history": list(result.history),
            "doppler_used": result.doppler_used,
            "multipath_config": to_dict(config.multipath),
        }
    }
    if result.classification is not None:
        extra["revision"]["point_statistics"] = point_statistics(result.classification.classes)
        extra["revision"]["walls"] = [
            {"normal": w.normal_xy.tolist(), "offset": w.offset, "extent": [w.s_min, w.s_max], "n_inliers": w.n_inliers}
            for w in result.classification.walls
        ]
    report = write_radar_outputs(out, log, result.final, replace(config.pipeline, frontend=result.final.frontend),
                                 force=force, extra_report=extra)
    report["frontend"] = frontend.value
    out = Path(out)
    write_detections_csv(out / "detections.csv", detection_table(log, result))  # adds theta_range, evidence
    save_yaml(out / "config.yaml", config)
    write_json(out / "report.json", report)
    return report


def run_revised_cli(args) -> int:
    """``fgslam run LOG --frontend htmr-csm|stmr-csm|stmr-csm-doppler`` (called by ``fgslam.cli.run_radar``)."""
    from fgslam.config import from_dict, load_yaml
    from fgslam.io.radarlog import read_radar_log
    from fgslam.slam.multipath import Frontend, MultipathRunConfig, doppler_available, run_revised

    name = args.frontend or Frontend.STMR_CSM.value
    try:
        frontend = Frontend(name)
    except ValueError:
        raise ConfigError(f"--frontend {name!r} is not one of {[f.value for f in Frontend]}") from None
    cfg = from_dict(MultipathRunConfig, load_yaml(args.config), "config") if args.config else MultipathRunConfig()
    cfg = replace(cfg, pipeline=replace(cfg.pipeline, use_rail=cfg.pipeline.use_rail and not args.no_rail,
                                        use_odometry=cfg.pipeline.use_odometry and not args.no_odometry))
    prepare_output_dir(args.out, args.force)  # refuse before spending minutes
    log = read_radar_log(args.log)
    if (cfg.use_doppler or frontend is Frontend.STMR_CSM_DOPPLER) and not doppler_available(log):
        print(f"fgslam run: warning: {args.log}: no Doppler values in detections.csv; running with Doppler disabled")
    res = run_revised(log, frontend, cfg, progress=not getattr(args, "quiet", False))
    report = write_revised_outputs(args.out, log, res, cfg, frontend, force=True)
    if not getattr(args, "quiet", False):
        msg = f"{frontend.value}: {log.n_scans} scans, {res.passes} pass(es)"
        if "metrics" in report:
            mt = report["metrics"]
            msg += f", Error_X {mt['error_x']:.3f} m, RMSE_Y {mt['rmse_y']:.4f} m, ATE {mt['ate']:.3f} m"
        print(msg + f" -> {args.out}")
    return 0
