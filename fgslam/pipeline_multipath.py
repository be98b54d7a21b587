"""The multipath-revised radar pipeline: CSM / HTMR-CSM / STMR-CSM (+ Doppler) on a ``fgslam-radar-log/1`` log.

One *pass* is scan-to-submap correlative matching over the whole log followed by iSAM2 on the pose graph:

* Consecutive scans are grouped into frames of ``scans_per_frame`` scans (17 Hz scans hold ~20 detections each;
  a frame is motion-compensated with the odometry, or the Doppler velocity, or constant velocity). Every frame has
  one pose node, at the time of its first scan.
* Factors: a prior on the first pose; scan-to-submap CSM between-factors (the matcher's covariance is the noise
  model, so per-point weights change it: "STMR weighting enters as the measurement noise model"); optionally rail
  priors, odometry between-factors and Doppler ego-velocity factors (``fgslam.factors_doppler``). A frame whose
  detections were all removed gets no match factor; it stays connected by odometry/Doppler, or by a weak
  constant-velocity factor when neither exists.

The revision loop (:func:`run_revised`): pass 1 plain CSM, classify every detection (``frontends.multipath``), pass
2 with the weights, and repeat classification and matching until the classes stop changing (at most
``MultipathConfig.max_passes`` passes). The number of passes is reported.
"""

from __future__ import annotations

import enum
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from fgslam import se2
from fgslam.backend import Backend, BackendConfig
from fgslam.errors import ConfigError
from fgslam.io.radarlog import RadarLog
from fgslam.types import validate_covariance
from frontends.csm import CorrelativeScanMatcher, LookupTableConfig, MatcherConfig, SearchWindow
from frontends.doppler import DopplerConfig, estimate_scans
from frontends.multipath import Classification, MultipathConfig, RevisionMode, classify_detections
from frontends.scan import Scan
from frontends.sensor import RadarSensorModel
from frontends.submap import Submap, SubmapConfig, match_scan_to_submap

__all__ = ["Frontend", "RevisedPipelineConfig", "PassResult", "RevisedResult", "run_pass", "run_revised", "doppler_available"]

log_ = logging.getLogger(__name__)


class Frontend(enum.Enum):
    CSM = "csm"
    HTMR_CSM = "htmr-csm"
    STMR_CSM = "stmr-csm"
    STMR_CSM_DOPPLER = "stmr-csm-doppler"


@dataclass(frozen=True)
class RevisedPipelineConfig:
    """Settings of one revised-pipeline run (saved as config.yaml next to the results).

    ``scans_per_frame`` scans are matched together; ``submap_frames`` frames form the local submap;
    ``window_*`` is the CSM search window; ``table_resolution`` (m) the lookup-table cell. Odometry noise:
    ``odometry_sigma_per_m`` along track (m per m travelled), ``odometry_lateral_sigma`` (m) and
    ``odometry_heading_sigma`` (rad) per step. ``min_points`` weighted points are needed for a match.
    The revision loop stops when at most ``class_change_tolerance`` of the detections change class between two
    classifications (the signature is recomputed on slightly different poses, so a few borderline detections
    always flip). ``use_doppler`` adds Doppler velocity factors; ``doppler_inflation`` multiplies their covariance
    (frame-averaged velocity vs. the true mean velocity over the frame).
    """

    scans_per_frame: int = 8
    submap_frames: int = 6
    window_x: float = 0.3
    window_y: float = 0.3
    window_theta_deg: float = 2.0
    table_resolution: float = 0.05
    odometry_sigma_per_m: float = 0.03
    odometry_lateral_sigma: float = 0.02
    odometry_heading_sigma: float = 0.004
    constant_velocity_sigma: float = 1.0
    min_points: int = 4
    class_change_tolerance: float = 0.01
    use_doppler: bool = False
    doppler_inflation: float = 2.0
    doppler: DopplerConfig = field(default_factory=DopplerConfig)
    multipath: MultipathConfig = field(default_factory=MultipathConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)

    def __post_init__(self) -> None:
        if self.scans_per_frame < 1 or self.submap_frames < 1 or self.min_points < 2:
            raise ConfigError("pipeline: scans_per_frame >= 1, submap_frames >= 1, min_points >= 2 required")
        if not 0 <= self.class_change_tolerance <= 1:
            raise ConfigError(f"pipeline.class_change_tolerance must be in [0, 1], got {self.class_change_tolerance}")
        for name in ("window_x", "window_y", "window_theta_deg", "table_resolution", "odometry_sigma_per_m",
                     "odometry_lateral_sigma", "odometry_heading_sigma", "constant_velocity_sigma", "doppler_inflation"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"pipeline.{name} must be positive, got {v!r}")


@dataclass(frozen=True)
class PassResult:
    """One pass: ``frame_scans (F,)`` first scan of every frame, ``poses_xyt (F,3)`` their robot poses, ``scan_poses_xyt
    (n_scans,3)`` every scan's pose (frame pose ⊕ the intra-frame motion model), counts and timing."""

    frame_scans: np.ndarray
    poses_xyt: np.ndarray
    scan_poses_xyt: np.ndarray
    n_matches: int
    n_points_used: float
    n_velocity_factors: int
    n_unmatched_frames: int
    seconds: float
    backend: Backend


@dataclass(frozen=True)
class RevisedResult:
    """A full run: the last pass, the final classification (None for plain CSM) and the per-pass history
    (``changed`` = share of detections whose class changed from the previous classification)."""

    final: PassResult
    classification: Classification | None
    passes: int
    history: tuple[dict, ...]
    doppler_used: bool


def doppler_available(log: RadarLog) -> bool:
    """True when the log has at least one finite Doppler value."""
    return bool(log.n_detections) and bool(np.any(np.isfinite(log.doppler)))


def _robot_points(log: RadarLog) -> np.ndarray:
    r, a = log.range, log.azimuth
    pts = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
    return se2.transform_points(log.mount_xyt, pts)


def _intra_motion(log: RadarLog, use_odometry: bool, velocity: np.ndarray | None) -> np.ndarray:
    """Per-scan increments ``(n_scans-1, 3)`` in the body frame of the earlier scan, from the motion model."""
    n = log.n_scans
    if use_odometry and log.odometry is not None:
        p = log.odometry.poses_xyt
        return se2.between(p[:-1], p[1:])
    dt = np.diff(log.scan_stamps)
    if velocity is not None:
        v = np.nan_to_num(velocity[:-1], nan=0.0)
        return np.column_stack([v[:, 0] * dt, v[:, 1] * dt, np.zeros(n - 1)])
    return np.zeros((max(n - 1, 0), 3))


def _doppler_velocities(log: RadarLog, config: DopplerConfig, sensor: RadarSensorModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-scan robot velocity ``(n,2)``, covariance ``(n,2,2)`` (NaN where no fit) and per-detection inliers."""
    inl, fits = estimate_scans(log.scan, log.azimuth, log.doppler, config, log.mount_xyt, sensor.azimuth_sigma(log.azimuth))
    v = np.full((log.n_scans, 2), np.nan)
    c = np.full((log.n_scans, 2, 2), np.nan)
    for k, ev in fits.items():  # one entry per scan
        if ev.ok:
            v[k] = ev.velocity_xy
            c[k] = ev.covariance_xy
    ok_scan = np.isfinite(v[:, 0])
    inlier = np.where(ok_scan[log.scan], inl.astype(float), np.nan)
    return v, c, inlier


def run_pass(
    log: RadarLog,
    weights: np.ndarray | None,
    config: RevisedPipelineConfig,
    use_rail: bool = True,
    use_odometry: bool = True,
    doppler: tuple[np.ndarray, np.ndarray] | None = None,
) -> PassResult:
    """One scan-to-submap CSM pass over ``log`` with per-detection ``weights (M,)`` (None = all 1).

    ``doppler = (velocity (n_scans,2), covariance (n_scans,2,2))`` adds velocity factors between frames.
    """
    t0 = time.perf_counter()
    cfg = config
    sensor = RadarSensorModel.from_meta(log.sensor, source=log.source or "meta.yaml")
    m = log.n_detections
    w = np.ones(m) if weights is None else np.clip(np.asarray(weights, dtype=float).reshape(-1), 0.0, 1.0)
    pts_robot = _robot_points(log)
    cov_robot = sensor.point_covariances(log.range, log.azimuth)
    rot = se2.rotation(log.mount_xyt[2])
    cov_robot = rot @ cov_robot @ rot.T
    vel = doppler[0] if doppler is not None else None
    inc = _intra_motion(log, use_odometry, vel)
    n = log.n_scans
    # poses of every scan relative to its frame's first scan, from the motion model
    spf = cfg.scans_per_frame
    frame_of = np.arange(n) // spf
    frame_scans = np.arange(0, n, spf)
    rel = np.zeros((n, 3))
    for k in range(1, n):  # cumulative composition of a few increments per frame
        if frame_of[k] == frame_of[k - 1]:
            rel[k] = se2.compose(rel[k - 1], inc[k - 1])
    matcher = CorrelativeScanMatcher(
        MatcherConfig(window=SearchWindow(cfg.window_x, cfg.window_y, np.radians(cfg.window_theta_deg)))
    )
    sub_cfg = SubmapConfig(max_scans=cfg.submap_frames, table=LookupTableConfig(resolution=cfg.table_resolution))
    be = Backend(cfg.backend)
    rail = log.rail if use_rail else None
    start = log.odometry.poses_xyt[0] if log.odometry is not None else np.zeros(3)
    if rail is not None:
        start = start.copy()
        start[2] = rail.direction
    stamps = log.scan_stamps
    frame_pts = []
    det_scan = log.scan
    order_frames = frame_of[det_scan]
    starts = np.searchsorted(order_frames, np.arange(len(frame_scans) + 1))
    submaps: list[Submap] = []
    n_match = 0
    n_vel = 0
    n_unmatched = 0
    used = 0.0
    est_prev = start
    vel_prev = np.zeros(3)
    for f, k0 in enumerate(frame_scans):
        rows = slice(starts[f], starts[f + 1])
        # points of the frame in the robot frame of its first scan
        r_scan = rel[det_scan[rows]]
        p = se2.compose(r_scan, np.column_stack([pts_robot[rows], np.zeros(rows.stop - rows.start)]))[:, :2]
        rr = se2.rotation(r_scan[:, 2])
        c = rr @ cov_robot[rows] @ np.swapaxes(rr, 1, 2)
        wf = w[rows]
        keep = wf > 0
        # prediction
        if f == 0:
            pred = start
        elif use_odometry and log.odometry is not None:
            op = log.odometry.poses_xyt
            pred = se2.compose(est_prev, se2.between(op[frame_scans[f - 1]], op[k0]))
        elif vel is not None and np.isfinite(vel[frame_scans[f - 1], 0]):
            dt = stamps[k0] - stamps[frame_scans[f - 1]]
            pred = se2.compose(est_prev, np.array([vel[frame_scans[f - 1], 0] * dt, vel[frame_scans[f - 1], 1] * dt, 0.0]))
        else:
            pred = se2.compose(est_prev, vel_prev)
        be.add_pose(f, pred)
        if f == 0:
            be.add_prior(0, start, np.diag([1e-4, 1e-4, 1e-6]))
        if rail is not None:
            be.add_rail_prior(f, rail)
        constrained = f == 0  # all three dof of this pose tied to the previous ones (velocity leaves heading free)
        if f > 0:
            fp = frame_scans[f - 1]
            if use_odometry and log.odometry is not None:
                op = log.odometry.poses_xyt
                d = se2.between(op[fp], op[k0])
                dist = float(np.hypot(d[0], d[1]))
                cov = np.diag([
                    (cfg.odometry_sigma_per_m * max(dist, 0.01)) ** 2,
                    cfg.odometry_lateral_sigma**2,
                    cfg.odometry_heading_sigma**2,
                ])
                be.add_odometry(f - 1, f, d, cov)
                constrained = True
            if vel is not None:
                vv = vel[fp:k0]
                cc = doppler[1][fp:k0]
                ok = np.isfinite(vv[:, 0])
                if ok.sum() >= 1:
                    v_mean = vv[ok].mean(axis=0)
                    # averaging nearly independent fits; inflation covers unmodelled acceleration within a frame
                    c_mean = cc[ok].sum(axis=0) / ok.sum() ** 2 * cfg.doppler_inflation
                    c_mean = c_mean + np.eye(2) * 1e-6
                    be.add_velocity(f - 1, f, v_mean, validate_covariance(c_mean, 2), float(stamps[k0] - stamps[fp]))
                    n_vel += 1
        if keep.sum() >= cfg.min_points and submaps:
            scan = Scan(p[keep], weights=wf[keep], cov_xy=c[keep])
            sm = submaps[0]
            res = match_scan_to_submap(scan, sm, pred, matcher)
            be.add_between(sm.anchor_index, f, res.pose, res.covariance)
            n_match += 1
            used += float(wf[keep].sum())
            constrained = True
        elif f > 0:
            n_unmatched += 1
        if not constrained:
            # nothing measured this frame: keep the graph connected with a weak constant-velocity factor
            be.add_between(f - 1, f, vel_prev, np.eye(3) * cfg.constant_velocity_sigma**2)
        be.update()
        est = be.pose(f)
        if f > 0:
            vel_prev = se2.between(est_prev, est)
        est_prev = est
        if keep.sum() >= 2:
            scan_ins = Scan(p[keep], weights=wf[keep], cov_xy=c[keep])
            # submaps: the oldest one (full) is matched against; a new one starts every submap_frames frames
            if not submaps or f % cfg.submap_frames == 0:
                submaps.append(Submap(est, sub_cfg, anchor_index=f))
            for smp in submaps:
                if not smp.is_full:
                    smp.insert(scan_ins, est, index=f)
            while len(submaps) > 1 and submaps[1].is_full:
                submaps.pop(0)
    poses = be.estimate()
    scan_poses = se2.compose(poses[frame_of], rel)
    return PassResult(frame_scans, poses, scan_poses, n_match, used, n_vel, n_unmatched, time.perf_counter() - t0, be)


def run_revised(
    log: RadarLog,
    frontend: Frontend,
    config: RevisedPipelineConfig | None = None,
    use_rail: bool = True,
    use_odometry: bool = True,
    progress: bool = False,
) -> RevisedResult:
    """Run ``frontend`` (CSM, HTMR-CSM, STMR-CSM, STMR-CSM + Doppler) with the revision loop."""
    cfg = config or RevisedPipelineConfig()
    use_doppler = cfg.use_doppler or frontend is Frontend.STMR_CSM_DOPPLER
    sensor = RadarSensorModel.from_meta(log.sensor, source=log.source or "meta.yaml")
    dop = None
    inlier = None
    if use_doppler or cfg.multipath.use_doppler:
        if doppler_available(log):
            v, c, inlier = _doppler_velocities(log, cfg.doppler, sensor)
            dop = (v, c) if use_doppler else None
        elif use_doppler:
            log_.warning("%s: the log has no Doppler values (column missing or NaN); Doppler disabled",
                         log.source or "radar log")
            use_doppler = False
    history = []
    res = run_pass(log, None, cfg, use_rail, use_odometry, dop)
    history.append({"pass": 1, "n_matches": res.n_matches, "points_used": res.n_points_used, "changed": None,
                    "seconds": res.seconds})
    if progress:
        log_.info("pass 1: %d matches, %.1f s", res.n_matches, res.seconds)
    if frontend is Frontend.CSM:
        return RevisedResult(res, None, 1, tuple(history), use_doppler)
    mode = RevisionMode.HTMR if frontend is Frontend.HTMR_CSM else RevisionMode.STMR
    track = log.rail.direction if log.rail is not None else None
    prev = None
    cls = None
    passes = 1
    for _ in range(cfg.multipath.max_passes - 1):
        cls = classify_detections(
            log.scan, log.range, log.azimuth, log.rcs, res.scan_poses_xyt, log.mount_xyt, sensor, cfg.multipath,
            doppler_inlier=inlier, track_direction=track, mode=mode,
        )
        changed = None if prev is None else float(np.mean(cls.classes != prev.classes))
        if changed is not None and changed <= cfg.class_change_tolerance:
            history[-1]["changed_next"] = changed
            break
        res = run_pass(log, cls.weight, cfg, use_rail, use_odometry, dop)
        passes += 1
        history.append({"pass": passes, "n_matches": res.n_matches, "points_used": res.n_points_used,
                        "changed": changed, "seconds": res.seconds})
        prev = cls
    # the classification reported is the one computed on the final poses
    final_cls = classify_detections(
        log.scan, log.range, log.azimuth, log.rcs, res.scan_poses_xyt, log.mount_xyt, sensor, cfg.multipath,
        doppler_inlier=inlier, track_direction=track, mode=mode,
    )
    return RevisedResult(res, final_cls, passes, tuple(history), use_doppler)


# ---------------------------------------------------------------------------------------------- metrics and outputs
def tunnel_metrics(poses_xyt: np.ndarray, groundtruth_xyt: np.ndarray) -> dict[str, float]:
    """Seed paper 000's eqs. 10–12 over all scans (world frame, track along x) plus the ATE (RMSE of position,
    no alignment: both start from the same anchored pose)."""
    p = np.asarray(poses_xyt, dtype=float)
    g = np.asarray(groundtruth_xyt, dtype=float)
    e = p - g
    eth = se2.wrap(e[:, 2])
    return {
        "error_x": float(abs(e[-1, 0])),
        "rmse_y": float(np.sqrt(np.mean(e[:, 1] ** 2))),
        "rmse_theta": float(np.sqrt(np.mean(eth**2))),
        "ate": float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))),
    }


def detection_table(log: RadarLog, result: RevisedResult) -> dict[str, np.ndarray]:
    """The input detection columns plus ``class``, ``weight``, ``theta_range`` (rad) and ``evidence`` (bit set of
    :class:`frontends.multipath.Evidence`); plain CSM marks every detection ``true`` with weight 1."""
    cols = dict(log.columns())
    c = result.classification
    if c is None:
        m = log.n_detections
        cols.update({"class": np.full(m, "true", dtype=object), "weight": np.ones(m),
                     "theta_range": np.full(m, np.nan), "evidence": np.zeros(m, dtype=np.int64)})
    else:
        cols.update({"class": c.class_strings(), "weight": c.weight, "theta_range": c.theta_range,
                     "evidence": c.evidence.astype(np.int64)})
    return cols


def write_outputs(out, log: RadarLog, result: RevisedResult, config: RevisedPipelineConfig, frontend: Frontend,
                  extra_report: dict | None = None) -> dict:
    """Write DESIGN.md §7 outputs into the (prepared) directory ``out``; returns the report dictionary."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fgslam.config import save_yaml, to_dict
    from fgslam.grid import GridSpec, LogOddsGrid, occupancy_to_trinary, write_map_server
    from fgslam.io.g2o import write_g2o_file
    from fgslam.io.radarlog import write_detections_csv
    from fgslam.io.tum import write_tum_trajectory_file
    from fgslam.outputs import write_json
    from fgslam.posegraph import pose_graph_from_backend
    from fgslam.types import Trajectory
    from frontends.multipath import point_statistics, sensor_poses, world_points

    out = Path(out)
    poses = result.final.scan_poses_xyt
    write_tum_trajectory_file(out / "trajectory.tum", Trajectory(log.scan_stamps, poses))
    cols = detection_table(log, result)
    write_detections_csv(out / "detections.csv", cols)
    w = cols["weight"]
    pts = world_points(log.scan, log.range, log.azimuth, sensor_poses(poses, log.mount_xyt))
    spec = GridSpec.around(np.vstack([pts, poses[:, :2]]), 0.1, margin=1.0)
    grid = LogOddsGrid(spec)
    flat, inside = spec.flat_index(pts)
    use = inside & (w > 0)
    grid.update_cells(flat[use], 0.85 * w[use])  # hit evidence only (no ray casting): unhit cells stay unknown
    img = occupancy_to_trinary(grid.probability(), grid.observed)
    write_map_server(out / "map", spec, img)
    fig, ax = plt.subplots(figsize=(12, 3.5))
    ax.imshow(img, origin="lower", cmap="gray", extent=(spec.origin_x, spec.origin_x + spec.width * spec.resolution,
                                                        spec.origin_y, spec.origin_y + spec.height * spec.resolution))
    ax.plot(poses[:, 0], poses[:, 1], "r-", lw=1, label=f"{frontend.value} trajectory")
    if log.groundtruth is not None:
        ax.plot(log.groundtruth.poses_xyt[:, 0], log.groundtruth.poses_xyt[:, 1], "g--", lw=0.8, label="ground truth")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "map.png", dpi=120)
    plt.close(fig)
    write_g2o_file(out / "graph.g2o", pose_graph_from_backend(result.final.backend))
    save_yaml(out / "config.yaml", config)
    report = {
        "frontend": frontend.value,
        "source": log.source,
        "simulated": log.meta_extra.get("simulated"),
        "n_scans": int(log.n_scans),
        "n_detections": int(log.n_detections),
        "n_frames": int(len(result.final.frame_scans)),
        "passes": int(result.passes),
        "history": list(result.history),
        "doppler_used": bool(result.doppler_used),
        "n_matches": int(result.final.n_matches),
        "n_velocity_factors": int(result.final.n_velocity_factors),
        "n_unmatched_frames": int(result.final.n_unmatched_frames),
        "points_used": float(result.final.n_points_used),
        "config": to_dict(config),
    }
    if result.classification is not None:
        report["point_statistics"] = point_statistics(result.classification.classes)
        report["walls"] = [{"normal": w_.normal_xy.tolist(), "offset": w_.offset, "s": [w_.s_min, w_.s_max],
                            "n_inliers": w_.n_inliers} for w_ in result.classification.walls]
    if log.groundtruth is not None:
        report["metrics"] = tunnel_metrics(poses, log.groundtruth.poses_xyt)
    report.update(extra_report or {})
    write_json(out / "report.json", report)
    return report


def run_cli(args) -> int:
    """``fgslam run LOG --frontend csm|htmr-csm|stmr-csm|stmr-csm-doppler`` on a radar log (thin CLI entry)."""
    from fgslam.config import from_dict, load_yaml
    from fgslam.io.radarlog import read_radar_log
    from fgslam.outputs import prepare_output_dir

    name = args.frontend or Frontend.STMR_CSM.value
    try:
        frontend = Frontend(name)
    except ValueError:
        raise ConfigError(f"--frontend {name!r} is not one of {[f.value for f in Frontend]}") from None
    cfg = from_dict(RevisedPipelineConfig, load_yaml(args.config), "config") if args.config else RevisedPipelineConfig()
    out = prepare_output_dir(args.out, args.force)
    log = read_radar_log(args.log)
    if (cfg.use_doppler or frontend is Frontend.STMR_CSM_DOPPLER) and not doppler_available(log):
        print(f"fgslam run: warning: {args.log}: no Doppler values in detections.csv; Doppler disabled")
    res = run_revised(log, frontend, cfg, use_rail=not args.no_rail, use_odometry=not args.no_odometry)
    report = write_outputs(out, log, res, cfg, frontend)
    if not getattr(args, "quiet", False):
        msg = f"{frontend.value}: {log.n_scans} scans, {res.passes} pass(es)"
        if "metrics" in report:
            mt = report["metrics"]
            msg += f", Error_X {mt['error_x']:.3f} m, RMSE_Y {mt['rmse_y']:.4f} m, ATE {mt['ate']:.3f} m"
        print(msg + f" -> {out}")
    return 0
