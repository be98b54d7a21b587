"""The radar SLAM pipeline: a ``fgslam-radar-log/1`` log in, an optimised trajectory, a map and a report out.

This is the one fgslam module (besides ``fgslam.cli``) that imports ``frontends``: it wires the CSM matcher and the
submaps to the iSAM2 backend. The graph has one pose per **keyframe** of ``scans_per_frame`` consecutive scans
(default 5, ~0.3 s at 17 Hz): the frame's detections are motion-compensated into the robot frame of its first scan
with the (scaled) encoder odometry, or constant velocity without odometry, and matched as one scan. Per keyframe:

1. **predict** with a Kalman filter along the track (filterpy; state ``[x, v, y, θ]`` in the rail frame): constant
   velocity, fused with the encoder velocity when odometry is used. The predicted increment, applied to the
   smoother's last keyframe, centres the CSM search window and is the initial guess of the keyframe;
2. **odometry factor** from the previous keyframe: with the scale bias modelled by a shared scale variable in the
   graph (:class:`OdometryBiasModel.SCALE_FACTOR`, default) or by noise grown with the distance
   (``INFLATED_NOISE``); without odometry a weak constant-velocity factor keeps the chain connected; optionally a
   Doppler ego-velocity factor (``use_doppler`` or ``velocities=``);
3. **rail prior** on the keyframe (from meta.yaml, unless disabled);
4. **CSM**: scan-to-submap (``csm``; the match is a between-factor from the submap's *anchor* keyframe, with the
   correlation-surface covariance times ``covariance_scale``, degenerate directions inflated), plus long-baseline
   matches against up to ``long_baseline_count`` older submaps within ``long_baseline_distance`` (only without
   odometry, unless ``long_baseline_with_odometry``); or
   keyframe-to-keyframe (``csm-s2s``; ``scans_per_frame=1`` is the paper's scan to scan);
5. **iSAM2 update** (new factors only) and insertion of the keyframe into the submap being built.

Matching (not the map) ignores detections shadowed by a closer, stronger one at the same azimuth
(:class:`ShadowGateConfig`): multipath ghosts, which slide along their ray as the robot moves and bias every
match towards over-stated motion.

The output trajectory has one pose per scan: each scan is its keyframe composed with the odometry (or constant
velocity), with the mismatch at the next keyframe spread linearly in time over the frame.
``ekf`` runs the same filter forward with the CSM matches (against submaps built from the filter's poses) and the
rail as measurements: the baseline that shows what the smoother adds. ``odometry`` is dead reckoning.
Hooks for other front-ends: per-detection ``weights`` (0..1, e.g. from the HTMR/STMR multipath revision) feed the
matcher and the map, ``classes`` label the detections in the output, and ``extra_factors(backend, k, scan_view)``
is called once per keyframe (``k`` = its pose key = the index of its first scan) to add further factors.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
from filterpy.kalman import KalmanFilter

from fgslam import se2
from fgslam.backend import Backend, BackendConfig, EdgeKind
from fgslam.config import save_yaml, to_dict
from fgslam.errors import ConfigError, InputError
from fgslam.factors import Robust, RobustKernel
from fgslam.grid import GridSpec, LogOddsGrid, hit_counts, normalised_hits, occupancy_to_trinary, write_map_server
from fgslam.io.radarlog import RadarLog, ScanView, write_detections_csv
from fgslam.io.tum import write_tum_trajectory_file
from fgslam.outputs import prepare_output_dir, write_json
from fgslam.types import Rail, Trajectory
from frontends.csm import (
    CorrelativeScanMatcher,
    LookupTableConfig,
    MatcherConfig,
    MatchResult,
    SearchMethod,
    SearchWindow,
)
from frontends.multipath import shadowed_by_stronger
from frontends.loop_closure import CsmGlobalMatcher, CsmLoopMatcherConfig, LoopClosureConfig, LoopClosureDetector, SubmapRef
from frontends.scan import Scan
from frontends.sensor import RadarSensorModel
from frontends.submap import Submap, SubmapConfig, match_scan_to_scan, match_scan_to_submap

__all__ = [
    "FrontendKind",
    "OdometryBiasModel",
    "OdometryConfig",
    "PredictionConfig",
    "ShadowGateConfig",
    "shadow_gate_mask",
    "MatchingConfig",
    "MapConfig",
    "RadarPipelineConfig",
    "RadarRunResult",
    "TrackFilter",
    "ScanVelocities",
    "doppler_velocities",
    "add_keyframe_velocity",
    "run_radar_pipeline",
    "radar_metrics",
    "build_maps",
    "write_radar_outputs",
]


class FrontendKind(enum.Enum):
    """Front-ends of the radar pipeline (``--frontend`` values)."""

    CSM = "csm"  # scan-to-submap CSM + smoother
    CSM_S2S = "csm-s2s"  # scan-to-scan CSM + smoother
    EKF = "ekf"  # Kalman filter with the scan-to-submap matches as measurements
    ODOMETRY = "odometry"  # dead reckoning
    HTMR_CSM = "htmr-csm"  # multipath revision (hard threshold): weights from frontends.multipath
    STMR_CSM = "stmr-csm"  # multipath revision (soft threshold)

    @property
    def uses_submap(self) -> bool:
        return self is not FrontendKind.CSM_S2S


class OdometryBiasModel(enum.Enum):
    """How the encoder's scale error is handled."""

    SCALE_FACTOR = "scale-factor"  # estimate one scale variable in the graph
    INFLATED_NOISE = "inflated-noise"  # white noise grown with the step so the accumulated drift is covered


@dataclass(frozen=True)
class OdometryConfig:
    """Odometry factor noise per step ``d`` (m travelled): ``σ_x = max(sigma_x_min, sigma_x_per_sqrt_m·√|d|)``
    (+ ``inflate_per_m·|d|`` with ``INFLATED_NOISE``), ``σ_y = sigma_y``, ``σ_θ = sigma_theta`` (rail sway and yaw
    jitter the encoder cannot see). ``scale_prior_sigma``: prior of the scale variable around 1."""

    bias_model: OdometryBiasModel = OdometryBiasModel.SCALE_FACTOR
    sigma_x_per_sqrt_m: float = 0.005
    sigma_x_min: float = 0.0005
    sigma_y: float = 0.003
    sigma_theta: float = 0.0015
    inflate_per_m: float = 0.03
    scale_prior_sigma: float = 0.05


@dataclass(frozen=True)
class PredictionConfig:
    """Kalman filter along the track, and the constant-velocity factor used without odometry."""

    accel_sigma: float = 0.5  # m/s^2, white acceleration
    encoder_velocity_sigma: float = 0.03  # m/s
    lateral_walk_sigma: float = 0.003  # m per step
    heading_walk_sigma: float = 0.001  # rad per step
    cv_sigma_xyt: tuple[float, float, float] = (0.03, 0.005, 0.003)  # per step, no-odometry chain factor


@dataclass(frozen=True)
class ShadowGateConfig:
    """Matching ignores a detection when a detection of the same scan lies within
    ``min(sigmas·√2·σ_a, window_deg)`` in azimuth, at least ``margin`` m closer and not weaker by more than
    ``rcs_db`` dB (``frontends.multipath.shadowed_by_stronger``, the eq.-4 parent of a multipath ghost).

    Why: a body–ground multipath ghost sits a fixed extra range behind its target *along the ray*, so it is not a
    static point: as the robot moves by ``d`` it slides backwards by about ``Δr·h²/r³·d`` (target at range ``r``,
    ``h`` across the track). Matched like a scatterer it makes every match over-state the motion (simulated seed
    0, 50 m: +2.6 % of the baseline per scan-to-submap match without the gate, +0.3 % with it). The gate uses
    only the scan itself (no labels, no poses); the ignored detections stay in the map and the outputs."""

    enabled: bool = True
    sigmas: float = 3.0
    window_deg: float = 4.0  # = 3·√2·σ_a at 45° (1°), the edge of the long-range zone
    margin: float = 0.3  # 3·σ_r: beyond the range noise; the shortest eq.-4 ghost is R3 ≥ 0.3 m behind
    rcs_db: float = 0.0

    def __post_init__(self) -> None:
        if not (self.sigmas > 0 and self.window_deg > 0 and self.margin >= 0 and np.isfinite(self.rcs_db)):
            raise ConfigError(
                f"shadow gate needs sigmas > 0, window_deg > 0, margin >= 0 and a finite rcs_db, got {self}"
            )


@dataclass(frozen=True)
class MatchingConfig:
    """CSM settings: the matcher (window around the prediction), the submaps (``max_scans`` scans with points
    each; the lookup table of a finished submap is built once), and match acceptance."""

    matcher: MatcherConfig = field(
        default_factory=lambda: MatcherConfig(
            window=SearchWindow(x=0.3, y=0.25, theta=math.radians(3.0)), method=SearchMethod.EXHAUSTIVE,
            # the prediction is good to a few cm: a peak past the window is an FoV-edge overlap lock (simulated seed
            # 0, 50 m, with two long baselines per keyframe: 27 of the 30 non-degenerate matches at 5–20 m had it,
            # 0.2–0.7 m off along the track; scan-to-submap alone: about one such outlier per run)
            beyond_window_degenerate=True,
        )
    )
    submap: SubmapConfig = field(
        default_factory=lambda: SubmapConfig(max_scans=6, table=LookupTableConfig(resolution=0.1))
    )
    min_points: int = 4
    min_mean_score: float = -4.0  # reject matches whose mean point score is at the floor
    # long baselines: every ``long_baseline_every`` scans, also match against the oldest finished submap whose anchor
    # is still within ``long_baseline_distance`` m (a side-looking radar sees ~±15 m along the track), so the
    # along-track error of the submap chain does not random-walk from one submap to the next
    long_baseline_distance: float = 12.0
    long_baseline_every: int = 1  # in keyframes
    # multiplies every match covariance: the correlation surface of a keyframe (several scans of the same
    # scatterers, whose errors are correlated) is sharper than its real information
    covariance_scale: float = 5.0
    long_baseline_count: int = 2  # older submaps matched per keyframe (the oldest and one between)
    # Long baselines are used only without odometry, unless this is set. Seen from 10 m on, an old submap overlaps
    # the scan only at the edge of the field of view (±45–60°, 20 m range limit, 1–5° azimuth noise), where the
    # score keeps rising as the scan slides onto the overlap: these matches lock on the window border or carry a
    # biased along-track offset. Against the scaled encoder they do harm (simulated seeds 0–7, 50 m, csm: Error_X
    # mean 0.087 m, max 0.186 m without them; mean 0.130 m, max 0.228 m with them); with radar and rail only they
    # are the one thing that stops the submap chain's random walk (seeds 0–3: mean 0.60 m without, 0.17 m with).
    long_baseline_with_odometry: bool = False
    # Cauchy kernel width (whitened units) on the long-baseline factors, whose matches can lock onto the wrong
    # fixture; 0 = Gaussian
    long_baseline_cauchy: float = 0.0
    shadow: ShadowGateConfig = field(default_factory=ShadowGateConfig)


@dataclass(frozen=True)
class MapConfig:
    """Grids: the paper's normalised hit-count grid and a log-odds grid (hits +``hit``, rays −``miss``)."""

    resolution: float = 0.1
    margin: float = 2.0
    hit: float = 0.85
    miss: float = 0.2
    max_ray: float = 30.0


@dataclass(frozen=True)
class RadarPipelineConfig:
    """The resolved configuration of a radar run (saved as ``config.yaml``)."""

    frontend: FrontendKind = FrontendKind.CSM
    use_rail: bool = True
    use_odometry: bool = True
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    prediction: PredictionConfig = field(default_factory=PredictionConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    map: MapConfig = field(default_factory=MapConfig)
    start_sigma_xyt: tuple[float, float, float] = (0.01, 0.01, 0.002)
    # keyframes: one graph pose per ``scans_per_frame`` scans, their detections motion-compensated into the
    # keyframe's robot frame (``csm-s2s`` then matches keyframe to keyframe; 1 = the paper's scan to scan)
    scans_per_frame: int = 5
    # Doppler ego-velocity factors between keyframes (fitted from the log's Doppler column); off for plain CSM
    use_doppler: bool = False
    velocity_inflation: float = 1.0  # multiplies each keyframe velocity covariance (1: measured calibrated)
    # loop closure against finished submaps met again after ``min_travel_m`` along the path (shuttle runs)
    loop_closure: LoopClosureConfig = field(
        default_factory=lambda: LoopClosureConfig(
            max_distance_m=10.0, min_scan_gap=0, min_score=0.35, min_travel_m=4.0, final_gnc=False
        )
    )
    # radar submap points carry no covariance here: sigma ~ range sigma plus azimuth error at ~10 m
    loop_matcher: CsmLoopMatcherConfig = field(
        default_factory=lambda: CsmLoopMatcherConfig(
            table=LookupTableConfig(resolution=0.05, sigma=0.2), refine_window_xy_m=0.3, refine_window_theta_deg=1.5,
            covariance_scale=5.0,
        )
    )

    def __post_init__(self) -> None:
        if isinstance(self.scans_per_frame, bool) or int(self.scans_per_frame) != self.scans_per_frame or self.scans_per_frame < 1:
            raise ConfigError(f"scans_per_frame must be an integer >= 1, got {self.scans_per_frame!r}")
        if not (np.isfinite(self.velocity_inflation) and self.velocity_inflation > 0):
            raise ConfigError(f"velocity_inflation must be positive, got {self.velocity_inflation}")


@dataclass(frozen=True)
class RadarRunResult:
    """Outcome of :func:`run_radar_pipeline`. ``trajectory`` has one pose per scan (robot frame, world);
    ``weights (M,)``/``classes (M,)`` per detection; ``per_scan_s (n_scans,)`` wall time per scan."""

    frontend: FrontendKind
    trajectory: Trajectory
    weights: np.ndarray
    classes: np.ndarray
    n_matches: int
    n_rejected: int
    n_degenerate: int
    odometry_scale: float
    total_s: float
    per_scan_s: np.ndarray
    backend: Backend | None = None
    loop_closure: dict = field(default_factory=dict)  # LoopClosureStats.as_dict() of the run


# ---------------------------------------------------------------------- filter
class TrackFilter:
    """Linear Kalman filter (filterpy) along a straight track: state ``[x, v, y, θ]`` in the rail frame."""

    def __init__(self, cfg: PredictionConfig, start_xyt: np.ndarray, start_sigma: tuple[float, float, float]):
        self.cfg = cfg
        kf = KalmanFilter(dim_x=4, dim_z=1)
        kf.x = np.array([start_xyt[0], 0.0, start_xyt[1], start_xyt[2]], dtype=float).reshape(4, 1)
        kf.P = np.diag([start_sigma[0] ** 2, 0.5**2, start_sigma[1] ** 2, start_sigma[2] ** 2])
        self.kf = kf

    def predict(self, dt: float) -> None:
        c = self.cfg
        F = np.eye(4)
        F[0, 1] = dt
        q = c.accel_sigma**2
        Q = np.zeros((4, 4))
        Q[:2, :2] = q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        Q[2, 2] = c.lateral_walk_sigma**2
        Q[3, 3] = c.heading_walk_sigma**2
        self.kf.predict(F=F, Q=Q)

    def update_velocity(self, v: float, sigma: float) -> None:
        self.kf.update(np.array([[v]]), R=np.array([[sigma**2]]), H=np.array([[0.0, 1.0, 0.0, 0.0]]))

    def update_pose(self, xyt: np.ndarray, cov: np.ndarray) -> None:
        """Absolute pose ``[x, y, θ]`` (rail frame) with a 3x3 covariance on those axes."""
        H = np.zeros((3, 4))
        H[0, 0] = H[1, 2] = H[2, 3] = 1.0
        z = np.asarray(xyt, dtype=float).reshape(3, 1).copy()
        z[2, 0] = self.kf.x[3, 0] + se2.wrap(z[2, 0] - self.kf.x[3, 0])
        self.kf.update(z, R=np.asarray(cov, dtype=float), H=H)

    def update_rail(self, rail: Rail) -> None:
        H = np.zeros((2, 4))
        H[0, 2] = H[1, 3] = 1.0
        self.kf.update(np.zeros((2, 1)), R=np.diag([rail.lateral_sigma**2, rail.heading_sigma**2]), H=H)

    @property
    def pose(self) -> np.ndarray:
        x = self.kf.x[:, 0]
        return np.array([x[0], x[2], x[3]])

    @property
    def velocity(self) -> float:
        return float(self.kf.x[1, 0])


# ---------------------------------------------------------------------- helpers
def _rail_frame(log: RadarLog) -> np.ndarray:
    """World pose of the track frame (x along the rail): the rail when known, else the first odometry/identity."""
    if log.rail is not None:
        return np.array([*log.rail.point_xy, log.rail.direction])
    if log.odometry is not None:
        return log.odometry.poses_xyt[0].copy()
    return np.zeros(3)


def _odometry_covariance(d: np.ndarray, cfg: OdometryConfig, steps: int = 1) -> np.ndarray:
    """Covariance of an odometry increment ``d`` spanning ``steps`` scans (σ_y, σ_θ are per scan step)."""
    step = float(np.hypot(d[0], d[1]))
    sx = max(cfg.sigma_x_min, cfg.sigma_x_per_sqrt_m * math.sqrt(step))
    if cfg.bias_model is OdometryBiasModel.INFLATED_NOISE:
        sx += cfg.inflate_per_m * step
    return np.diag([sx**2, steps * cfg.sigma_y**2, steps * cfg.sigma_theta**2])


@dataclass(frozen=True)
class ScanVelocities:
    """Per-scan robot ego-velocity ``velocity_xy (n_scans,2)`` (m/s, robot frame) and ``covariance (n_scans,2,2)``;
    NaN rows where it is unknown (e.g. a failed Doppler fit). ``fgslam.pipeline_multipath.DopplerTrack`` has the
    same two fields and can be passed as is."""

    velocity_xy: np.ndarray
    covariance: np.ndarray


def doppler_velocities(log: RadarLog, model: RadarSensorModel, shadow: ShadowGateConfig | None = None
                       ) -> ScanVelocities | None:
    """Robust Doppler ego-velocity of every scan (``frontends.doppler``, default settings) without the detections
    the ``shadow`` gate marks as multipath ghosts (their Doppler is the parent's but their azimuth is not, so
    many pass the fit's gate and bias it: simulated seed 0, 50 m, +1.5 mm/s = +0.18 m over the run with them,
    −0.4 mm/s without); None when the log has no finite Doppler value."""
    from fgslam.pipeline_multipath import doppler_available, doppler_track  # the driver owns the Doppler fit
    from frontends.doppler import DopplerConfig

    if not doppler_available(log):
        return None
    use = None if shadow is None else ~shadow_gate_mask(log, model, shadow)
    track = doppler_track(log, DopplerConfig(), model, use=use)
    return ScanVelocities(track.velocity_xy, track.covariance)


def add_keyframe_velocity(backend: Backend, vel, stamps: np.ndarray, i: int, j: int, inflation: float) -> None:
    """One velocity factor ``i -> j`` (keyframe keys = scan indices) from the scans' fits in ``i..j``: the frames
    are short and straight, so the displacement is the trapezoid integral of the robot-frame velocities. The end
    scans weigh half, so a scan shared by two consecutive factors counts once in total; the covariance is that
    of the weighted mean of independent fits (times ``inflation``)."""
    v = vel.velocity_xy[i : j + 1]
    ok = np.isfinite(v[:, 0])
    if not ok.any():
        return
    w = np.ones(len(v))
    w[[0, -1]] = 0.5
    w = np.where(ok, w, 0.0)
    w /= w.sum()
    cov = np.einsum("k,kab->ab", w[ok] ** 2, vel.covariance[i : j + 1][ok]) * inflation + np.eye(2) * 1e-8
    backend.add_velocity(i, j, w[ok] @ v[ok], cov, float(stamps[j] - stamps[i]))


def _tangent_to_world(cov_body: np.ndarray, theta: float) -> np.ndarray:
    """Pose2 tangent covariance (body frame at heading ``theta``) on world axes (x, y, θ)."""
    J = np.eye(3)
    J[:2, :2] = se2.rotation(theta)
    return J @ cov_body @ J.T


class _SubmapChain:
    """Scan-to-submap bookkeeping: scans are collected into the submap being built; when it holds
    ``max_scans`` scans (or ``max_distance`` m) it is rasterised once, from the *current* estimates of its poses,
    and becomes the reference every following scan is matched against, until the next one is finished. The match
    is a between-factor from the reference's anchor (its first pose) to the scan: a baseline of one to two
    submaps, not a chain of neighbours."""

    def __init__(self, cfg: SubmapConfig):
        self.cfg = cfg
        self.building: list[tuple[int, Scan]] = []
        self.reference: Submap | None = None
        self.finished: list[Submap] = []
        self._travelled = 0.0
        self._last: np.ndarray | None = None

    def add(self, k: int, scan: Scan | None, pose_world: np.ndarray) -> None:
        if self._last is not None:
            self._travelled += float(np.hypot(*(pose_world[:2] - self._last[:2])))
        self._last = np.asarray(pose_world, dtype=float).copy()
        if scan is not None:
            self.building.append((k, scan))

    @property
    def ready(self) -> bool:
        c = self.cfg
        return len(self.building) >= c.max_scans or (
            c.max_distance > 0 and self._travelled >= c.max_distance and len(self.building) >= 2
        )

    def older_within(self, pose_world: np.ndarray, distance: float, count: int) -> list[Submap]:
        """Up to ``count`` finished submaps (not the current reference) whose anchors are within ``distance`` m,
        the oldest first and the rest spread evenly over the older ones; submaps further away are dropped."""
        while self.finished and np.hypot(*(self.finished[0].anchor_pose[:2] - pose_world[:2])) > distance:
            self.finished.pop(0)
        older = self.finished[:-1]
        if not older or count < 1:
            return []
        pick = np.unique(np.round(np.linspace(0, len(older) - 1, min(count, len(older)))).astype(int))
        return [older[i] for i in pick]

    def finish(self, pose_of: Callable[[int], np.ndarray]) -> None:
        anchor = self.building[0][0]
        sm = Submap(pose_of(anchor), self.cfg, anchor_index=anchor)
        for k, scan in self.building:
            sm.insert(scan, pose_of(k), index=k)
        _ = sm.table  # rasterise now, once
        self.reference = sm
        self.finished.append(sm)
        self.building = []
        self._travelled = 0.0


def _scan_of(log: RadarLog, view: ScanView, model: RadarSensorModel, weights: np.ndarray, min_points: int) -> Scan | None:
    rows = view.rows
    w = weights[rows]
    keep = w > 0
    if int(np.count_nonzero(keep)) < max(min_points, 2):
        return None
    return Scan.from_polar(
        log.range[rows][keep], log.azimuth[rows][keep], model, mount_xyt=log.mount_xyt, weights=w[keep], stamp=view.stamp
    )


def shadow_gate_mask(log: RadarLog, model: RadarSensorModel, cfg: ShadowGateConfig) -> np.ndarray:
    """Mask ``(N,)`` of the detection rows the matcher ignores as multipath ghosts (:class:`ShadowGateConfig`); all
    False when the gate is disabled."""
    if not cfg.enabled or log.n_detections == 0:
        return np.zeros(log.n_detections, dtype=bool)
    return shadowed_by_stronger(
        log.scan, log.range, log.azimuth, log.rcs, model.azimuth_sigma(log.azimuth),
        cfg.sigmas, cfg.window_deg, cfg.margin, cfg.rcs_db,
    )


def _accept(m: MatchResult, cfg: MatchingConfig) -> bool:
    return bool(np.isfinite(m.mean_score) and m.mean_score >= cfg.min_mean_score and np.all(np.isfinite(m.covariance)))


def _frame_relatives(
    log: RadarLog, s0: int, s1: int, odo: np.ndarray | None, scale: float, velocity: float
) -> np.ndarray:
    """Robot poses ``(s1-s0, 3)`` of scans ``s0..s1-1`` in the frame of scan ``s0``: the (scaled) encoder
    odometry, or constant velocity ``velocity`` along the robot's x without odometry."""
    if odo is not None:
        rel = se2.between(np.broadcast_to(odo[s0], (s1 - s0, 3)), odo[s0:s1])
        rel[:, :2] *= scale
        return rel
    rel = np.zeros((s1 - s0, 3))
    rel[:, 0] = velocity * (log.scan_stamps[s0:s1] - log.scan_stamps[s0])
    return rel


def _frame_scan(
    all_scan: Scan | None, log: RadarLog, s0: int, s1: int, rel: np.ndarray, weights: np.ndarray, min_points: int
) -> Scan | None:
    """Detections of scans ``s0..s1-1`` motion-compensated into the robot frame of scan ``s0`` (``rel``: each
    scan's pose in that frame), as one scan; None with fewer than ``min_points`` weighted points."""
    if all_scan is None:
        return None
    a, b = int(log.scan_starts[s0]), int(log.scan_starts[s1])
    w = weights[a:b]
    keep = np.flatnonzero(w > 0)
    if len(keep) < max(min_points, 2):
        return None
    rows = a + keep
    p = rel[log.scan[rows] - s0]
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    q = all_scan.points_xy[rows]
    pts = np.column_stack([p[:, 0] + c * q[:, 0] - s * q[:, 1], p[:, 1] + s * q[:, 0] + c * q[:, 1]])
    R = np.stack([np.column_stack([c, -s]), np.column_stack([s, c])], axis=1)  # (n,2,2)
    cov = R @ all_scan.cov_xy[rows] @ np.swapaxes(R, 1, 2)
    return Scan(pts, weights=w[keep], cov_xy=cov, stamp=float(log.scan_stamps[s0]))


def _interpolate(
    log: RadarLog, starts: np.ndarray, keys_xyt: np.ndarray, odo: np.ndarray | None, scale: float
) -> np.ndarray:
    """Per-scan poses ``(n_scans,3)`` from the keyframe estimates: each scan is its keyframe composed with the
    scaled odometry (or, without odometry, a constant velocity), and the mismatch at the next keyframe is spread
    linearly in time over the frame."""
    n = log.n_scans
    stamps = log.scan_stamps
    out = np.zeros((n, 3))
    ends = np.append(starts[1:], n)
    for f, (s0, s1) in enumerate(zip(starts, ends)):
        nxt = f + 1 < len(starts)
        if odo is not None:
            rel = _frame_relatives(log, s0, s1 + int(nxt), odo, scale, 0.0)
        else:
            # constant velocity between this keyframe and the next (the previous pair for the last frame)
            g = f if nxt else f - 1
            if g < 0:
                out[s0:s1] = keys_xyt[f]
                continue
            d = se2.between(keys_xyt[g], keys_xyt[g + 1])
            span = float(stamps[starts[g + 1]] - stamps[starts[g]])
            tau = (stamps[s0 : s1 + int(nxt)] - stamps[s0]) / span
            rel = tau[:, None] * d[None, :]
        poses = se2.compose(np.broadcast_to(keys_xyt[f], (len(rel), 3)), rel)
        if nxt:
            err = np.append(keys_xyt[f + 1][:2] - poses[-1][:2], se2.wrap(keys_xyt[f + 1][2] - poses[-1][2]))
            alpha = (stamps[s0 : s1 + 1] - stamps[s0]) / max(float(stamps[s1] - stamps[s0]), 1e-12)
            poses = poses + alpha[:, None] * err[None, :]
        out[s0:s1] = poses[: s1 - s0]
    out[:, 2] = se2.wrap(out[:, 2])
    return out


# ---------------------------------------------------------------------- the run
def run_radar_pipeline(
    log: RadarLog,
    config: RadarPipelineConfig | None = None,
    weights: np.ndarray | None = None,
    classes: np.ndarray | None = None,
    extra_factors: Callable[[Backend, int, ScanView], None] | None = None,
    progress: bool = False,
    velocities: ScanVelocities | None = None,
) -> RadarRunResult:
    """Run one front-end on ``log`` and return the per-scan trajectory (see the module docstring).

    The graph has one pose per keyframe (``config.scans_per_frame`` scans); its pose key is the index of the
    frame's first scan. ``extra_factors(backend, key, view)`` is called once per keyframe (after its odometry/rail
    factors, before its CSM factors) with that key and the keyframe scan's view. ``velocities`` (per-scan robot
    ego-velocity, e.g. Doppler) add one velocity factor between consecutive keyframes; with
    ``config.use_doppler`` the pipeline fits them from the log's Doppler column itself.
    """
    cfg = config or RadarPipelineConfig()
    if log.n_scans < 2:
        raise InputError(f"the log has {log.n_scans} scan(s); the pipeline needs at least 2", path=log.source)
    use_odo = cfg.use_odometry and log.odometry is not None
    if cfg.frontend is FrontendKind.ODOMETRY and log.odometry is None:
        raise InputError("front-end 'odometry' needs odometry.tum in the log", path=log.source)
    rail = log.rail if cfg.use_rail else None
    m = log.n_detections
    w_all = np.ones(m) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
    if w_all.shape != (m,) or np.any(~np.isfinite(w_all)) or np.any((w_all < 0) | (w_all > 1)):
        raise InputError(f"weights must be {m} numbers in [0, 1]")
    cls = np.full(m, "true", dtype=object) if classes is None else np.asarray(classes, dtype=object).reshape(-1)
    if cls.shape != (m,):
        raise InputError(f"classes must have {m} entries, got {cls.shape}")

    model = RadarSensorModel.from_meta(log.sensor, source=log.source)
    frame = _rail_frame(log)
    stamps = log.scan_stamps
    odo = log.odometry.poses_xyt if use_odo else None
    start = odo[0] if odo is not None else frame
    # the filter works in the rail frame
    start_rail = se2.between(frame, start)
    kf = TrackFilter(cfg.prediction, start_rail, cfg.start_sigma_xyt)

    t0 = time.perf_counter()
    per_scan = np.zeros(log.n_scans)
    if cfg.frontend is FrontendKind.ODOMETRY:
        traj = Trajectory(stamps, log.odometry.poses_xyt.copy())
        per_scan[:] = (time.perf_counter() - t0) / log.n_scans
        return RadarRunResult(cfg.frontend, traj, w_all, cls, 0, 0, 0, 1.0, time.perf_counter() - t0, per_scan)

    if velocities is None and cfg.use_doppler and cfg.frontend is not FrontendKind.EKF:
        velocities = doppler_velocities(log, model, cfg.matching.shadow)
    spf = cfg.scans_per_frame
    starts = np.arange(0, log.n_scans, spf)
    ends = np.append(starts[1:], log.n_scans)
    all_scan = (
        Scan.from_polar(log.range, log.azimuth, model, mount_xyt=log.mount_xyt) if m >= 2 else None
    )  # every detection in the robot frame, once
    w_match = w_all * ~shadow_gate_mask(log, model, cfg.matching.shadow)
    frames = range(len(starts))
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, total=len(starts), desc=cfg.frontend.value, unit="frame", leave=False)

    smoother = cfg.frontend is not FrontendKind.EKF
    backend = Backend(cfg.backend) if smoother else None
    matcher = CorrelativeScanMatcher(cfg.matching.matcher)
    submaps = _SubmapChain(cfg.matching.submap)
    keys_xyt = np.zeros((len(starts), 3))  # latest estimate of each keyframe pose (world)
    prev_scan: Scan | None = None
    n_match = n_rej = n_deg = 0
    scale = 1.0
    start_cov = np.diag(np.square(cfg.start_sigma_xyt))
    views = list(log.scans()) if extra_factors is not None else None

    long_robust = (
        Robust(RobustKernel.CAUCHY, cfg.matching.long_baseline_cauchy) if cfg.matching.long_baseline_cauchy > 0 else None
    )
    loops = (
        LoopClosureDetector(cfg.loop_closure, CsmGlobalMatcher(matcher, cfg.loop_matcher))
        if smoother and cfg.loop_closure.enabled and cfg.frontend is not FrontendKind.CSM_S2S
        else None
    )
    # metres along the path at every scan (odometry, or the estimates so far), for the loop-closure revisit filter
    travel = np.zeros(log.n_scans)
    if odo is not None:
        travel[1:] = np.cumsum(np.hypot(*np.diff(odo[:, :2], axis=0).T))

    def add_match(ref_index: int, k: int, result: MatchResult, robust: Robust | None = None) -> bool:
        nonlocal n_match, n_rej, n_deg
        if not _accept(result, cfg.matching):
            n_rej += 1
            return False
        n_match += 1
        n_deg += int(np.any(result.degenerate))
        if smoother:
            backend.add_between(ref_index, k, result.pose, cfg.matching.covariance_scale * result.covariance, robust=robust)
        return True

    for f in frames:
        ts = time.perf_counter()
        s0, s1 = int(starts[f]), int(ends[f])
        k = s0  # pose key
        rel = _frame_relatives(log, s0, s1, odo, scale, kf.velocity)
        scan = _frame_scan(all_scan, log, s0, s1, rel, w_match, cfg.matching.min_points)
        # ---- predict
        if f == 0:
            pred = start.copy()
        else:
            p0 = int(starts[f - 1])
            dt = float(stamps[s0] - stamps[p0])
            kf.predict(dt)
            if use_odo:
                d_odo = se2.between(odo[p0], odo[s0])
                kf.update_velocity(scale * float(d_odo[0]) / dt, cfg.prediction.encoder_velocity_sigma)
                inc = np.array([scale * d_odo[0], scale * d_odo[1], d_odo[2]])
            else:
                inc = np.array([kf.velocity * dt, 0.0, 0.0])
            pred = se2.compose(keys_xyt[f - 1], inc) if smoother else se2.compose(frame, kf.pose)

        # ---- smoother: pose, odometry / constant-velocity factor, rail prior, velocity
        if smoother:
            backend.add_pose(k, pred)
            if f == 0:
                backend.add_prior(0, start, start_cov)
                if use_odo and cfg.odometry.bias_model is OdometryBiasModel.SCALE_FACTOR:
                    backend.add_odometry_scale(1.0, cfg.odometry.scale_prior_sigma)
            else:
                steps = s0 - p0
                if use_odo:
                    cov = _odometry_covariance(d_odo, cfg.odometry, steps)
                    if cfg.odometry.bias_model is OdometryBiasModel.SCALE_FACTOR:
                        backend.add_scaled_odometry(p0, k, d_odo, cov)
                    else:
                        backend.add_odometry(p0, k, d_odo, cov)
                else:
                    backend.add_between(p0, k, inc, steps * np.diag(np.square(cfg.prediction.cv_sigma_xyt)))
                if velocities is not None:
                    add_keyframe_velocity(backend, velocities, stamps, p0, k, cfg.velocity_inflation)
            if rail is not None:
                backend.add_rail_prior(k, rail)
            if extra_factors is not None:
                extra_factors(backend, k, views[k])

        # ---- CSM
        match_world: np.ndarray | None = None
        match_cov_world: np.ndarray | None = None
        if scan is not None and f > 0:
            if cfg.frontend is FrontendKind.CSM_S2S:
                if prev_scan is not None:
                    p0 = int(starts[f - 1])
                    result = match_scan_to_scan(
                        prev_scan, scan, se2.between(keys_xyt[f - 1], pred), matcher, cfg.matching.submap.table
                    )
                    if add_match(p0, k, result):
                        match_world = se2.compose(keys_xyt[f - 1], result.pose)
                        match_cov_world = _tangent_to_world(result.covariance, float(match_world[2]))
            else:
                sm = submaps.reference
                if sm is not None:
                    result = match_scan_to_submap(scan, sm, pred, matcher)
                    if add_match(sm.anchor_index, k, result):
                        match_world = se2.compose(sm.anchor_pose, result.pose)
                        match_cov_world = _tangent_to_world(result.covariance, float(match_world[2]))
                long_baselines = smoother and (not use_odo or cfg.matching.long_baseline_with_odometry)
                if long_baselines and cfg.matching.long_baseline_every > 0 and f % cfg.matching.long_baseline_every == 0:
                    for old in submaps.older_within(pred, cfg.matching.long_baseline_distance,
                                                    cfg.matching.long_baseline_count):
                        add_match(old.anchor_index, k, match_scan_to_submap(scan, old, pred, matcher), long_robust)

        # ---- update
        if smoother:
            backend.update()
            est = backend.pose(k)
            if use_odo and cfg.odometry.bias_model is OdometryBiasModel.SCALE_FACTOR:
                scale = backend.odometry_scale()
            if f > 0:  # the filter tracks the smoother: it only supplies the velocity for the prediction
                kf.update_pose(se2.between(frame, est), np.diag([0.01**2, 0.01**2, 0.002**2]))
        else:
            if f > 0:
                if rail is not None:
                    kf.update_rail(rail)
                if match_world is not None:
                    J = np.eye(3)
                    J[:2, :2] = se2.rotation(-frame[2])
                    kf.update_pose(se2.between(frame, match_world), J @ match_cov_world @ J.T)
            est = se2.compose(frame, kf.pose)
        keys_xyt[f] = est
        if odo is None and f > 0:
            travel[s0:] = travel[int(starts[f - 1])] + float(np.hypot(*(est[:2] - keys_xyt[f - 1][:2])))
        if loops is not None and scan is not None:
            tried = loops.query(backend, k, scan.points_xy, travelled=lambda j: float(travel[j]))
            if any(c.accepted for c in tried):
                backend.update()
                loops.refresh(backend.pose)
                est = keys_xyt[f] = backend.pose(k)
        submaps.add(k, scan, est)
        if submaps.ready:
            submaps.finish(backend.pose if smoother else (lambda j: keys_xyt[int(np.searchsorted(starts, j))]))
            if loops is not None:
                sm = submaps.reference
                loops.add_submap(
                    SubmapRef(len(loops.submaps), sm.anchor_index, k, sm.points_xy()), sm.anchor_pose[:2]
                )
        prev_scan = scan
        per_scan[s0:s1] = (time.perf_counter() - ts) / (s1 - s0)

    if smoother:
        final = backend.estimate()
        order = np.argsort(backend.indices)
        keys_xyt = final[order]
    poses = _interpolate(log, starts, keys_xyt, odo, scale)
    total = time.perf_counter() - t0
    return RadarRunResult(
        frontend=cfg.frontend,
        trajectory=Trajectory(stamps, poses),
        weights=w_all,
        classes=cls,
        n_matches=n_match,
        n_rejected=n_rej,
        n_degenerate=n_deg,
        odometry_scale=float(scale),
        total_s=total,
        per_scan_s=per_scan,
        backend=backend,
        loop_closure=loops.stats.as_dict() if loops is not None else {},
    )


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
    """World points ``(M,2)`` of every detection and the world sensor position ``(M,2)`` it was seen from."""
    sensor = se2.compose(trajectory.poses_xyt, np.broadcast_to(log.mount_xyt, (len(trajectory), 3)))
    s = sensor[log.scan]
    pts = log.points_sensor_xy()
    c, si = np.cos(s[:, 2]), np.sin(s[:, 2])
    world = np.column_stack([s[:, 0] + c * pts[:, 0] - si * pts[:, 1], s[:, 1] + si * pts[:, 0] + c * pts[:, 1]])
    return world, s[:, :2]


def build_maps(
    log: RadarLog, trajectory: Trajectory, weights: np.ndarray, cfg: MapConfig
) -> tuple[GridSpec, np.ndarray, LogOddsGrid]:
    """The normalised hit-count grid and the log-odds grid of the weighted detections along ``trajectory``."""
    world, origin = detections_world(log, trajectory)
    keep = weights > 0
    pts = np.vstack([world[keep], trajectory.positions_xy]) if np.any(keep) else trajectory.positions_xy
    spec = GridSpec.around(pts, cfg.resolution, cfg.margin)
    hits = normalised_hits(hit_counts(spec, world[keep], weights[keep]))
    grid = LogOddsGrid(spec)
    # free space along each ray (sampled every cell, stopping one cell before the hit), then the hits
    o, p, w = origin[keep], world[keep], weights[keep]
    length = np.minimum(np.linalg.norm(p - o, axis=1), cfg.max_ray)
    n_steps = np.maximum((length / cfg.resolution).astype(int) - 1, 0)
    if n_steps.sum() > 0:
        ray = np.repeat(np.arange(len(o)), n_steps)
        offs = np.arange(n_steps.sum()) - np.repeat(np.cumsum(n_steps) - n_steps, n_steps)
        frac = (offs + 0.5) * cfg.resolution / np.maximum(np.linalg.norm(p - o, axis=1), 1e-9)[ray]
        samples = o[ray] + frac[:, None] * (p - o)[ray]
        flat, inside = spec.flat_index(samples)
        grid.update_cells(flat[inside], -cfg.miss * w[ray][inside])
    flat, inside = spec.flat_index(p)
    grid.update_cells(flat[inside], cfg.hit * w[inside])
    return spec, hits, grid


def write_radar_outputs(
    out: str | Path,
    log: RadarLog,
    result: RadarRunResult,
    config: RadarPipelineConfig,
    force: bool = False,
    extra_report: dict | None = None,
) -> dict:
    """Write every output of DESIGN.md §7 into ``out`` (refused if it holds results, unless ``force``).

    Returns the report dict (also written as report.json).
    """
    out = prepare_output_dir(out, force)
    traj = result.trajectory
    write_tum_trajectory_file(out / "trajectory.tum", traj)
    spec, hits, grid = build_maps(log, traj, result.weights, config.map)
    write_map_server(out / "map", spec, occupancy_to_trinary(grid.probability(), grid.observed))
    hits_img = np.round(254.0 * (1.0 - hits)).astype(np.uint8)
    _, hits_yaml = write_map_server(out / "hits", spec, hits_img)
    import yaml

    meta = yaml.safe_load(hits_yaml.read_text(encoding="utf-8"))
    meta["mode"] = "scale"  # continuous normalised hit count, 0 = most hits
    hits_yaml.write_text(yaml.safe_dump(meta, sort_keys=False), encoding="utf-8")
    _map_png(out / "map.png", spec, grid, traj, log.groundtruth, result.frontend.value)
    cols = log.columns()
    cols["class"] = result.classes.astype(str)
    cols["weight"] = result.weights
    write_detections_csv(out / "detections.csv", cols)
    if result.backend is not None:
        _write_graph(out / "graph.g2o", result.backend, result.odometry_scale)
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
        },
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


def _write_graph(path: Path, backend: Backend, scale: float) -> None:
    """graph.g2o: scaled odometry edges are exported with their translation times the final scale estimate."""
    from fgslam.io.g2o import write_g2o_file
    from fgslam.posegraph import pose_graph_from_backend

    pg = pose_graph_from_backend(backend)
    # velocity (Doppler) edges are not exported by pose_graph_from_backend
    kinds = [e.kind for e in backend.edges if e.kind not in (EdgeKind.RAIL, EdgeKind.PRIOR, EdgeKind.VELOCITY)]
    meas = pg.measured_xyt.copy()
    odo = np.array([k is EdgeKind.ODOMETRY for k in kinds], dtype=bool)
    if len(odo) == len(meas):
        meas[odo, :2] *= scale
    write_g2o_file(path, replace(pg, measured_xyt=meas))


def _map_png(path: Path, spec: GridSpec, grid: LogOddsGrid, traj: Trajectory, gt: Trajectory | None, label: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    extent = [spec.origin_x, spec.origin_x + spec.width * spec.resolution, spec.origin_y, spec.origin_y + spec.height * spec.resolution]
    fig, ax = plt.subplots(figsize=(12, 4.5))
    ax.imshow(1.0 - grid.probability(), origin="lower", extent=extent, cmap="gray", vmin=0, vmax=1)
    if gt is not None:
        ax.plot(gt.poses_xyt[:, 0], gt.poses_xyt[:, 1], "g--", lw=1, label="ground truth")
    ax.plot(traj.poses_xyt[:, 0], traj.poses_xyt[:, 1], "r-", lw=1, label=label)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
