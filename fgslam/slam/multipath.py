"""The multipath false-detection revision (HTMR-CSM, STMR-CSM, STMR-CSM + Doppler) on the tunnel radar SLAM.

**Offline** (:func:`run_revised`, the paper's method and the best-quality mode): every pass is a replay of the log
through :class:`fgslam.slam.tunnel.TunnelRadarSlam` (:func:`fgslam.slam.tunnel.replay_log`):

1. pass 1: plain scan-to-submap CSM (all weights 1);
2. classify every detection on the pass-1 poses (``frontends.multipath.classify_detections``: azimuth scattering
   angle signature, visibility-normalised hit ratio against the detections expected from each cell's RCS and range,
   line-of-sight/RCS shadowing, faint echoes of a much stronger return, Doppler consistency, tunnel walls; HTMR
   or STMR), with the azimuth noise and the
   detection model estimated from the log on those poses (each pass's estimates are in ``history``);
3. pass 2 with the per-detection weights: they change the matcher's likelihood surface and therefore the covariance
   of every match, i.e. the noise model of its between-factor ("STMR weighting enters as the measurement noise
   model");
4. repeat 2–3 until at most ``class_change_tolerance`` of the detections change class (or ``max_passes``).

**Online** (:class:`OnlineMultipathSlam`): one pass, scan by scan. The scans of a keyframe are held until the frame
is complete; then its detections, placed at the predicted poses, are classified together with the detections of
the last ``window_scans`` scans at their current estimates (the map built so far, a bounded window) and the
keyframe's scans are handed to the SLAM object with the STMR/HTMR weights of that classification, so they enter
the keyframe's match; the Doppler-consistency evidence comes from a per-scan fit
(:class:`fgslam.slam.tunnel.OnlineDoppler`). Causal: a scatterer seen for the first time has little azimuth spread yet, which is the
price of not looking ahead (measured in ``benchmarks/results/multipath_online.md``).

Doppler (``stmr-csm-doppler``, or ``use_doppler``): the SLAM object fits a robust ego-velocity per scan
(:class:`fgslam.slam.tunnel.OnlineDoppler`, without the shadow-gated and the zero-weight detections, i.e. after a
classification without the ``false`` ones) and adds a 2-dof velocity factor between consecutive keyframes. The
offline classifier's Doppler-consistency evidence comes from a fit of the whole log (:func:`doppler_track`).
Logs without Doppler run with Doppler disabled and a warning. A scan whose detections are all removed gets no
match; the odometry / constant-velocity chain (and Doppler) keep it connected.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field, replace

import numpy as np

from fgslam.errors import ConfigError, InputError
from fgslam.io.radarlog import RadarLog
from fgslam.slam.tunnel import (FrontendKind, OnlineDoppler, ScanEstimate, TunnelRadarSlam, TunnelRunResult,
                                TunnelSlamConfig, replay_log)
from fgslam.types import Rail, Trajectory
from frontends.doppler import DopplerConfig, estimate_scans
from frontends.multipath import (Classification, DetectionClass, Evidence, MultipathConfig, RevisionMode,
                                 classify_detections)
from frontends.sensor import RadarSensorModel

__all__ = [
    "Frontend",
    "MultipathRunConfig",
    "RevisedResult",
    "DopplerTrack",
    "doppler_available",
    "doppler_track",
    "matching_weights",
    "run_revised",
    "shadow_mask_of_log",
    "OnlineMultipathConfig",
    "OnlineMultipathSlam",
    "run_online",
]

_log = logging.getLogger(__name__)


class Frontend(enum.Enum):
    """``--frontend`` values of the revision."""

    CSM = "csm"
    HTMR_CSM = "htmr-csm"
    STMR_CSM = "stmr-csm"
    STMR_CSM_DOPPLER = "stmr-csm-doppler"

    @property
    def mode(self) -> RevisionMode | None:
        return {Frontend.CSM: None, Frontend.HTMR_CSM: RevisionMode.HTMR}.get(self, RevisionMode.STMR)

    @property
    def kind(self) -> FrontendKind:
        return {Frontend.CSM: FrontendKind.CSM, Frontend.HTMR_CSM: FrontendKind.HTMR_CSM}.get(self, FrontendKind.STMR_CSM)


@dataclass(frozen=True)
class MultipathRunConfig:
    """Everything a revised run needs (saved as ``config.yaml``): the radar ``pipeline`` section, the ``multipath``
    classifier, the ``doppler`` fit, whether Doppler factors are added (``use_doppler``; always for
    ``stmr-csm-doppler``), ``doppler_inflation`` (multiplies each keyframe velocity covariance; 1 = the fits'
    own covariance), ``doppler_refit`` (after each classification, refit the classifier's Doppler evidence
    without the detections classified ``false``: multipath ghosts that survive the Doppler gate bias the fit) and
    ``class_change_tolerance`` (share of detections allowed to flip class when the loop is declared converged:
    the signature is recomputed on slightly different poses, so a few borderline detections always flip).
    ``weight_floor`` (0..1, 0 = off): in the matching passes a detection classified ``false`` only by the
    signature tests (θ_range / hit ratio, not a physical contradiction) keeps this weight instead of 0 (its class
    is unchanged); below STMR's smallest rescue weight ``exp(−½·stmr_sigmas²)`` so every rescued detection still
    weighs more. ``weight_floor_physical``: the floor also applies to the physically inconsistent ones (shadowed,
    faint echo, behind a wall, wrong Doppler)."""

    pipeline: TunnelSlamConfig = field(default_factory=TunnelSlamConfig)
    multipath: MultipathConfig = field(default_factory=MultipathConfig)
    doppler: DopplerConfig = field(default_factory=DopplerConfig)
    use_doppler: bool = False
    doppler_inflation: float = 1.0
    doppler_refit: bool = True
    class_change_tolerance: float = 0.01
    weight_floor: float = 0.0
    weight_floor_physical: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.weight_floor, (int, float)) and 0 <= self.weight_floor <= 1):
            raise ConfigError(f"weight_floor must be a number in [0, 1], got {self.weight_floor!r}")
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

    final: TunnelRunResult
    classification: Classification | None
    passes: int
    history: tuple[dict, ...]
    doppler_used: bool


def doppler_available(log: RadarLog) -> bool:
    """True when the log has at least one finite Doppler value."""
    return bool(log.n_detections) and bool(np.any(np.isfinite(log.doppler)))


def doppler_track(log: RadarLog, config: DopplerConfig, sensor: RadarSensorModel,
                  use: np.ndarray | None = None) -> DopplerTrack:
    """Robust ego-velocity of every scan of ``log`` (robot frame, through the mount), noise pooled over the whole
    log (offline); ``use (M,) bool`` limits the fits to those detections (e.g. not the ones classified
    ``false``)."""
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


def shadow_mask_of_log(log: RadarLog, sensor: RadarSensorModel, cfg: TunnelSlamConfig) -> np.ndarray:
    """The matcher's shadow gate over the whole log (scan by scan, as the SLAM object applies it)."""
    from frontends.multipath import shadowed_by_stronger

    sh = cfg.matching.shadow
    if not sh.enabled or log.n_detections == 0:
        return np.zeros(log.n_detections, dtype=bool)
    return shadowed_by_stronger(log.scan, log.range, log.azimuth, log.rcs, sensor.azimuth_sigma(log.azimuth),
                                sh.sigmas, sh.window_deg, sh.margin, sh.rcs_db)


def matching_weights(cls: Classification, floor: float = 0.0, physical: bool = False) -> np.ndarray:
    """The per-detection weights ``(M,)`` a matching pass uses: the classification's, with the detections classified
    ``false`` raised to ``floor`` (only those flagged by the signature tests alone unless ``physical``)."""
    w = cls.weight
    if floor <= 0:
        return w
    low = cls.classes == DetectionClass.FALSE
    if not physical:
        low &= (cls.evidence & ~int(Evidence.signature())) == 0
    return np.where(low, np.maximum(w, floor), w)


def run_revised(log: RadarLog, frontend: Frontend, config: MultipathRunConfig | None = None,
                progress: bool = False, first_pass: TunnelRunResult | None = None) -> RevisedResult:
    """Run ``frontend`` with the offline revision loop (see the module docstring): each pass replays ``log``.

    ``first_pass``: the pass-1 replay (plain CSM) of this ``log`` with this ``config.pipeline``, when already run
    (it depends on nothing else: comparisons of classifier settings on one log share it); not checked."""
    cfg = config or MultipathRunConfig()
    sensor = RadarSensorModel.from_meta(log.sensor, source=log.source or "meta.yaml")
    use_doppler = cfg.use_doppler or frontend is Frontend.STMR_CSM_DOPPLER
    if use_doppler and not doppler_available(log):
        _log.warning("%s: no Doppler values (column missing or all NaN); Doppler disabled", log.source or "log")
        use_doppler = False
    track = None
    # multipath ghosts bias the Doppler fit; the matcher's shadow gate finds them before any classification exists
    not_ghost = ~shadow_mask_of_log(log, sensor, cfg.pipeline)
    if cfg.multipath.use_doppler and frontend is not Frontend.CSM and doppler_available(log):
        track = doppler_track(log, cfg.doppler, sensor, use=not_ghost)
    pipe = replace(cfg.pipeline, use_doppler=use_doppler,
                   velocity_inflation=cfg.doppler_inflation if use_doppler else cfg.pipeline.velocity_inflation)

    def run_pass(kind: FrontendKind, weights, classes) -> TunnelRunResult:
        return replay_log(log, replace(pipe, frontend=kind), weights=weights, classes=classes, doppler=cfg.doppler,
                          progress=progress)

    res = first_pass if first_pass is not None else run_pass(FrontendKind.CSM, None, None)
    history = [{"pass": 1, "matches": res.n_matches, "points_used": float(log.n_detections), "changed": None,
                "seconds": res.total_s}]
    if frontend is Frontend.CSM:
        return RevisedResult(res, None, 1, tuple(history), use_doppler)
    direction = log.rail.direction if log.rail is not None else None

    def classify(poses: np.ndarray) -> Classification:
        return classify_detections(log.scan, log.range, log.azimuth, log.rcs, poses, log.mount_xyt, sensor,
                                   cfg.multipath, doppler_inlier=track.inlier if track is not None else None,
                                   track_direction=direction, mode=frontend.mode, rail=log.rail)

    def estimates(c: Classification) -> dict:
        """What the classifier read from the log about the sensor (None: too few persistent scatterers)."""
        return {"azimuth_scale": c.noise.azimuth_scale if c.noise is not None else None,
                "range_sigma": c.noise.range_sigma if c.noise is not None else None,
                "detection_threshold_db": c.detection.threshold_db if c.detection is not None else None,
                "detection_cap": c.detection.cap if c.detection is not None else None}

    cls = classify(res.trajectory.poses_xyt)
    history[0]["classify_s"] = cls.timings["total_s"]
    history[0].update(estimates(cls))
    passes = 1
    while True:
        if track is not None and cfg.doppler_refit:
            track = doppler_track(log, cfg.doppler, sensor, use=not_ghost & (cls.classes != DetectionClass.FALSE))
        weights = matching_weights(cls, cfg.weight_floor, cfg.weight_floor_physical)
        res = run_pass(frontend.kind, weights, cls.class_strings())
        passes += 1
        new = classify(res.trajectory.poses_xyt)
        changed = float(np.mean(new.classes != cls.classes)) if len(cls.classes) else 0.0
        history.append({"pass": passes, "matches": res.n_matches, "points_used": float(weights.sum()),
                        "changed": changed, "seconds": res.total_s, "classify_s": new.timings["total_s"],
                        "doppler_sigma": track.doppler_sigma if track is not None else None, **estimates(new)})
        cls = new
        if changed <= cfg.class_change_tolerance or passes >= cfg.multipath.max_passes:
            break
    return RevisedResult(res, cls, passes, tuple(history), use_doppler)


# ---------------------------------------------------------------------- online mode
@dataclass(frozen=True)
class OnlineMultipathConfig:
    """The online revision: the ``slam`` configuration, the ``multipath`` classifier, the ``doppler`` fit of its
    Doppler-consistency evidence (scan by scan, :class:`fgslam.slam.tunnel.OnlineDoppler`; used when
    ``multipath.use_doppler`` and the scans carry Doppler), the revision ``mode`` (HTMR/STMR) and the map the
    classifier sees: the detections of the last ``window_scans`` scans (at their
    current estimates) besides the new keyframe's."""

    slam: TunnelSlamConfig = field(default_factory=TunnelSlamConfig)
    multipath: MultipathConfig = field(default_factory=MultipathConfig)
    doppler: DopplerConfig = field(default_factory=DopplerConfig)
    mode: RevisionMode = RevisionMode.STMR
    window_scans: int = 250

    def __post_init__(self) -> None:
        if self.window_scans < 1:
            raise ConfigError(f"window_scans must be >= 1, got {self.window_scans}")


class OnlineMultipathSlam:
    """:class:`TunnelRadarSlam` with the online multipath revision (see the module docstring). Same ``add_scan``
    contract (``weights`` are computed here, not passed); the scans of an incomplete keyframe are answered with
    their predicted pose (``keyframe`` False) and handed on when the frame is complete. :attr:`classes` /
    :attr:`weights` hold every detection's online class and weight so far (scan order)."""

    def __init__(self, config: OnlineMultipathConfig, sensor: RadarSensorModel, mount_xyt=(0.0, 0.0, 0.0),
                 rail: Rail | None = None):
        self.config = config
        self.sensor = sensor
        self.mount_xyt = np.asarray(mount_xyt, dtype=float).reshape(3)
        self.rail = rail
        self.slam = TunnelRadarSlam(config.slam, sensor, self.mount_xyt, rail=rail)
        # the classifier's Doppler-consistency evidence, fitted scan by scan (without the shadow-gated ghosts)
        self._doppler = OnlineDoppler(config.doppler, self.mount_xyt)
        self._pending: list[tuple] = []  # (stamp, r, a, q, d, odo, doppler inlier) of the frame being collected
        self._hist: list[tuple[np.ndarray, ...]] = []  # (r, a, q, doppler inlier) of the window's scans
        self._classes: list[np.ndarray] = []
        self._weights: list[np.ndarray] = []

    @property
    def classes(self) -> np.ndarray:
        return np.concatenate(self._classes) if self._classes else np.zeros(0, dtype=object)

    @property
    def weights(self) -> np.ndarray:
        return np.concatenate(self._weights) if self._weights else np.zeros(0)

    def add_scan(self, stamp, range_m, azimuth_rad, rcs_dbsm, doppler_mps=None, odometry_xyt=None) -> ScanEstimate:
        r = np.asarray(range_m, dtype=float).reshape(-1)
        a = np.asarray(azimuth_rad, dtype=float).reshape(-1)
        q = np.asarray(rcs_dbsm, dtype=float).reshape(-1)
        if not (len(r) == len(a) == len(q)) or not (np.all(np.isfinite(r)) and np.all(np.isfinite(a))):
            raise InputError(f"scan {self.slam.n_scans + len(self._pending)}: range/azimuth/rcs must be finite "
                             f"columns of one length, got {len(r)}, {len(a)}, {len(q)}")
        d = None if doppler_mps is None else np.asarray(doppler_mps, dtype=float).reshape(-1)
        odo = None if odometry_xyt is None else np.asarray(odometry_xyt, dtype=float).reshape(3)
        inl = np.full(len(r), np.nan)
        if d is not None and len(d) == len(r) and np.any(np.isfinite(d)):
            ghost = self.config.slam.matching.shadow.mask(r, a, q, self.sensor)
            _, _, inl = self._doppler.fit(a, d, self.sensor.azimuth_sigma(a), ~ghost)
        self._pending.append((float(stamp), r, a, q, d, odo, inl))
        if len(self._pending) < self.config.slam.scans_per_frame:
            return self._predicted(self._pending[-1])
        return self._flush()

    def _predicted(self, item) -> ScanEstimate:
        stamp, odo = item[0], item[5]
        est = self.slam.predict_pose(stamp, odo)
        return ScanEstimate(stamp, est, np.full((3, 3), np.nan), False, None)

    def _flush(self) -> ScanEstimate:
        """Classify the collected frame against the window and feed its scans with the weights."""
        frame = self._pending
        self._pending = []
        preds = np.array([self.slam.predict_pose(it[0], it[5]) for it in frame])
        traj = self.slam.trajectory()
        n_hist = len(self._hist)
        past = traj.poses_xyt[len(traj) - n_hist:] if n_hist else np.zeros((0, 3))
        poses = np.vstack([past, preds])
        items = self._hist + [(it[1], it[2], it[3], it[6]) for it in frame]
        sizes = [len(x[0]) for x in items]
        scan = np.repeat(np.arange(len(items)), sizes)
        r = np.concatenate([x[0] for x in items])
        a = np.concatenate([x[1] for x in items])
        q = np.concatenate([x[2] for x in items])
        if len(r):
            direction = self.rail.direction if self.rail is not None else None
            inl = np.concatenate([x[3] for x in items])
            c = classify_detections(scan, r, a, q, poses, self.mount_xyt, self.sensor, self.config.multipath,
                                    doppler_inlier=inl if np.any(np.isfinite(inl)) else None,
                                    track_direction=direction, mode=self.config.mode, rail=self.rail)
            cls, w = c.class_strings(), c.weight
        else:
            cls, w = np.zeros(0, dtype=object), np.zeros(0)
        off = int(np.sum(sizes[:n_hist]))
        est = None
        for it, n in zip(frame, sizes[n_hist:]):
            stamp, rr, aa, qq, dd, odo, ii = it
            self._classes.append(np.asarray(cls[off : off + n], dtype=object))
            self._weights.append(np.asarray(w[off : off + n], dtype=float))
            est = self.slam.add_scan(stamp, rr, aa, qq, dd, odo, self._weights[-1])
            off += n
            self._hist.append((rr, aa, qq, ii))
        del self._hist[: max(len(self._hist) - self.config.window_scans, 0)]
        return est

    def trajectory(self) -> Trajectory:
        return self.slam.trajectory()

    def finish(self) -> TunnelRunResult:
        """Classify and feed the last partial frame, finish the SLAM object; the result carries the online
        classes and weights."""
        if self._pending:
            self._flush()
        res = self.slam.finish()
        return replace(res, classes=self.classes, weights=self.weights)


def run_online(log: RadarLog, config: OnlineMultipathConfig | None = None) -> TunnelRunResult:
    """Replay ``log`` through :class:`OnlineMultipathSlam` (one pass); ``per_scan_s``/``total_s`` timed here."""
    import time

    cfg = config or OnlineMultipathConfig()
    sensor = RadarSensorModel.from_meta(log.sensor, source=log.source)
    t0 = time.perf_counter()
    slam = OnlineMultipathSlam(cfg, sensor, log.mount_xyt, rail=log.rail)
    odo = log.odometry.poses_xyt if log.odometry is not None else None
    per_scan = np.zeros(log.n_scans)
    starts = log.scan_starts
    for k in range(log.n_scans):
        a, b = int(starts[k]), int(starts[k + 1])
        ts = time.perf_counter()
        slam.add_scan(log.scan_stamps[k], log.range[a:b], log.azimuth[a:b], log.rcs[a:b], log.doppler[a:b],
                      odo[k] if odo is not None else None)
        per_scan[k] = time.perf_counter() - ts
    ts = time.perf_counter()
    res = slam.finish()
    per_scan[-1] += time.perf_counter() - ts
    return replace(res, per_scan_s=per_scan, total_s=time.perf_counter() - t0)
