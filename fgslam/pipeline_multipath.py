"""The multipath revision loop (HTMR-CSM, STMR-CSM, STMR-CSM + Doppler): a thin driver over ``fgslam.pipeline``.

``fgslam.pipeline.run_radar_pipeline`` is the radar pipeline; this module only calls it repeatedly:

1. pass 1: plain scan-to-submap CSM (all weights 1);
2. classify every detection on the pass-1 poses (``frontends.multipath.classify_detections``: azimuth scattering
   angle signature, visibility-normalised hit ratio, line-of-sight/RCS shadowing, Doppler consistency, tunnel walls;
   HTMR or STMR);
3. pass 2 with the per-detection weights: they change the matcher's likelihood surface and therefore the covariance
   of every match, i.e. the noise model of its between-factor ("STMR weighting enters as the measurement noise
   model");
4. repeat 2–3 until at most ``class_change_tolerance`` of the detections change class (or ``max_passes``).

Doppler (``stmr-csm-doppler``, or ``use_doppler``): a robust ego-velocity per scan (``frontends.doppler``) enters
through the pipeline's ``extra_factors`` hook as a 2-dof velocity factor between consecutive poses
(``Backend.add_velocity``). Logs without Doppler run with Doppler disabled and a warning. A scan whose detections are
all removed gets no match; the pipeline's odometry / constant-velocity chain (and Doppler) keep it connected.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from fgslam.backend import Backend
from fgslam.errors import ConfigError
from fgslam.io.radarlog import RadarLog, ScanView, write_detections_csv
from fgslam.pipeline import (FrontendKind, RadarPipelineConfig, RadarRunResult, add_keyframe_velocity,
                             run_radar_pipeline, shadow_gate_mask, write_radar_outputs)
from frontends.doppler import DopplerConfig, estimate_scans
from frontends.multipath import (Classification, DetectionClass, MultipathConfig, RevisionMode, classify_detections,
                                 point_statistics)
from frontends.sensor import RadarSensorModel

__all__ = [
    "Frontend",
    "MultipathRunConfig",
    "RevisedResult",
    "DopplerTrack",
    "doppler_available",
    "doppler_track",
    "run_revised",
    "detection_table",
    "write_revised_outputs",
    "run_cli",
]

_log = logging.getLogger(__name__)


class Frontend(enum.Enum):
    """``--frontend`` values handled by this driver."""

    CSM = "csm"
    HTMR_CSM = "htmr-csm"
    STMR_CSM = "stmr-csm"
    STMR_CSM_DOPPLER = "stmr-csm-doppler"


@dataclass(frozen=True)
class MultipathRunConfig:
    """Everything a revised run needs (saved as ``config.yaml``): the radar ``pipeline`` section, the ``multipath``
    classifier, the ``doppler`` fit, whether Doppler factors are added (``use_doppler``; always for
    ``stmr-csm-doppler``), ``doppler_inflation`` (multiplies each keyframe velocity covariance; 1 = the fits'
    own covariance, which the simulated tunnel measures as calibrated, see README.md), ``doppler_refit`` (after
    each classification, refit the Doppler velocities without the detections classified ``false``: multipath
    ghosts that survive the Doppler gate bias the fit) and ``class_change_tolerance`` (share of detections allowed
    to flip class when the loop is declared converged: the signature is recomputed on slightly different poses,
    so a few borderline detections always flip)."""

    pipeline: RadarPipelineConfig = field(default_factory=RadarPipelineConfig)
    multipath: MultipathConfig = field(default_factory=MultipathConfig)
    doppler: DopplerConfig = field(default_factory=DopplerConfig)
    use_doppler: bool = False
    doppler_inflation: float = 1.0
    doppler_refit: bool = True
    class_change_tolerance: float = 0.01

    def __post_init__(self) -> None:
        if not (np.isfinite(self.doppler_inflation) and self.doppler_inflation > 0):
            raise ConfigError(f"doppler_inflation must be positive, got {self.doppler_inflation}")
        if not 0 <= self.class_change_tolerance <= 1:
            raise ConfigError(f"class_change_tolerance must be in [0, 1], got {self.class_change_tolerance}")


@dataclass(frozen=True)
class DopplerTrack:
    """Per-scan robot velocity ``velocity_xy (n_scans,2)`` and ``covariance (n_scans,2,2)`` (NaN where the fit
    failed), per-detection ``inlier (M,)`` (1 consistent, 0 outlier, NaN unknown) and the per-detection Doppler
    noise ``doppler_sigma`` (m/s) the fits used (estimated from the log unless configured otherwise)."""

    velocity_xy: np.ndarray
    covariance: np.ndarray
    inlier: np.ndarray
    doppler_sigma: float = float("nan")

    @property
    def ok(self) -> np.ndarray:
        return np.isfinite(self.velocity_xy[:, 0])


@dataclass(frozen=True)
class RevisedResult:
    """A revised run: the last pass, the classification on the final poses (None for plain CSM), the number of
    passes and per-pass history (``changed`` = share of detections whose class changed)."""

    final: RadarRunResult
    classification: Classification | None
    passes: int
    history: tuple[dict, ...]
    doppler_used: bool


def doppler_available(log: RadarLog) -> bool:
    """True when the log has at least one finite Doppler value."""
    return bool(log.n_detections) and bool(np.any(np.isfinite(log.doppler)))


def doppler_track(log: RadarLog, config: DopplerConfig, sensor: RadarSensorModel,
                  use: np.ndarray | None = None) -> DopplerTrack:
    """Robust ego-velocity of every scan of ``log`` (robot frame, through the mount); ``use (M,) bool`` limits
    the fits to those detections (e.g. not the ones classified ``false``)."""
    inl, fits, sigma = estimate_scans(log.scan, log.azimuth, log.doppler, config, log.mount_xyt,
                                      sensor.azimuth_sigma(log.azimuth), use=use)
    v = np.full((log.n_scans, 2), np.nan)
    c = np.full((log.n_scans, 2, 2), np.nan)
    for k, ev in fits.items():  # one entry per scan
        if ev.ok:
            v[k] = ev.velocity_xy
            c[k] = ev.covariance_xy
    ok = np.isfinite(v[:, 0])
    inlier = np.where(ok[log.scan], inl.astype(float), np.nan) if log.n_detections else np.zeros(0)
    return DopplerTrack(v, c, inlier, sigma)


def _velocity_hook(track: DopplerTrack, stamps: np.ndarray, inflation: float):
    """``extra_factors`` hook: a velocity factor from the previous keyframe to keyframe ``k`` from the mean of the
    fits of the scans in between (the pipeline calls the hook once per keyframe, in order)."""
    previous: list[int] = []

    def hook(backend: Backend, k: int, view: ScanView) -> None:
        if previous and previous[-1] < k:
            add_keyframe_velocity(backend, track, stamps, previous[-1], k, inflation)
        previous[:] = [k]

    return hook


def _pass(log, cfg: MultipathRunConfig, kind: FrontendKind, weights, classes, hook, progress) -> RadarRunResult:
    return run_radar_pipeline(log, replace(cfg.pipeline, frontend=kind), weights=weights, classes=classes,
                              extra_factors=hook, progress=progress)


def run_revised(log: RadarLog, frontend: Frontend, config: MultipathRunConfig | None = None,
                progress: bool = False) -> RevisedResult:
    """Run ``frontend`` with the revision loop (see the module docstring)."""
    cfg = config or MultipathRunConfig()
    sensor = RadarSensorModel.from_meta(log.sensor, source=log.source or "meta.yaml")
    use_doppler = cfg.use_doppler or frontend is Frontend.STMR_CSM_DOPPLER
    track = None
    # multipath ghosts bias the Doppler fit (fgslam.pipeline.doppler_velocities); the matcher's shadow gate finds
    # them before any classification exists
    not_ghost = ~shadow_gate_mask(log, sensor, cfg.pipeline.matching.shadow)
    if use_doppler or (cfg.multipath.use_doppler and frontend is not Frontend.CSM):
        if doppler_available(log):
            track = doppler_track(log, cfg.doppler, sensor, use=not_ghost)
        elif use_doppler:
            _log.warning("%s: no Doppler values (column missing or all NaN); Doppler disabled", log.source or "log")
    if track is None:
        use_doppler = False
    hook = _velocity_hook(track, log.scan_stamps, cfg.doppler_inflation) if use_doppler else None
    kind = {Frontend.CSM: FrontendKind.CSM, Frontend.HTMR_CSM: FrontendKind.HTMR_CSM}.get(frontend, FrontendKind.STMR_CSM)
    res = _pass(log, cfg, FrontendKind.CSM, None, None, hook, progress)
    history = [{"pass": 1, "matches": res.n_matches, "points_used": float(log.n_detections), "changed": None,
                "seconds": res.total_s}]
    if frontend is Frontend.CSM:
        return RevisedResult(res, None, 1, tuple(history), use_doppler)
    mode = RevisionMode.HTMR if frontend is Frontend.HTMR_CSM else RevisionMode.STMR
    direction = log.rail.direction if log.rail is not None else None

    def classify(poses: np.ndarray) -> Classification:
        return classify_detections(log.scan, log.range, log.azimuth, log.rcs, poses, log.mount_xyt, sensor,
                                   cfg.multipath, doppler_inlier=track.inlier if track is not None else None,
                                   track_direction=direction, mode=mode, rail=log.rail)

    cls = classify(res.trajectory.poses_xyt)
    history[0]["classify_s"] = cls.timings["total_s"]
    passes = 1
    while True:
        if track is not None and cfg.doppler_refit:
            track = doppler_track(log, cfg.doppler, sensor, use=not_ghost & (cls.classes != DetectionClass.FALSE))
            if use_doppler:
                hook = _velocity_hook(track, log.scan_stamps, cfg.doppler_inflation)
        res = _pass(log, cfg, kind, cls.weight, cls.class_strings(), hook, progress)
        passes += 1
        new = classify(res.trajectory.poses_xyt)
        changed = float(np.mean(new.classes != cls.classes)) if len(cls.classes) else 0.0
        history.append({"pass": passes, "matches": res.n_matches, "points_used": float(cls.weight.sum()),
                        "changed": changed, "seconds": res.total_s, "classify_s": new.timings["total_s"],
                        "doppler_sigma": track.doppler_sigma if track is not None else None})
        cls = new
        if changed <= cfg.class_change_tolerance or passes >= cfg.multipath.max_passes:
            break
    return RevisedResult(res, cls, passes, tuple(history), use_doppler)


def detection_table(log: RadarLog, result: RevisedResult) -> dict[str, np.ndarray]:
    """Input columns plus ``class``, ``weight``, ``theta_range`` (rad, NaN for plain CSM) and ``evidence`` (bit set
    of :class:`frontends.multipath.Evidence`)."""
    cols = dict(log.columns())
    c = result.classification
    m = log.n_detections
    if c is None:
        cols.update({"class": np.full(m, "true", dtype=object), "weight": np.ones(m), "theta_range": np.full(m, np.nan),
                     "evidence": np.zeros(m, dtype=np.int64)})
    else:
        cols.update({"class": c.class_strings(), "weight": c.weight, "theta_range": c.theta_range,
                     "evidence": c.evidence.astype(np.int64)})
    return cols


def write_revised_outputs(out, log: RadarLog, result: RevisedResult, config: MultipathRunConfig, frontend: Frontend,
                          force: bool = False) -> dict:
    """The pipeline's outputs (DESIGN.md §7) with the revision's columns in detections.csv and its statistics in
    report.json; config.yaml holds the whole :class:`MultipathRunConfig`."""
    from fgslam.config import save_yaml, to_dict
    from fgslam.outputs import write_json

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


def run_cli(args) -> int:
    """``fgslam run LOG --frontend htmr-csm|stmr-csm|stmr-csm-doppler`` (called by the radar runner)."""
    from fgslam.config import from_dict, load_yaml
    from fgslam.io.radarlog import read_radar_log
    from fgslam.outputs import prepare_output_dir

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
