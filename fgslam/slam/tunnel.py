"""Online SLAM for a side-looking automotive radar on a (straight) track: :class:`TunnelRadarSlam`.

Fed one radar scan at a time (``add_scan``), it answers with the current pose of that scan at once; the graph
has one pose per **keyframe** of ``scans_per_frame`` consecutive scans (default 5, ~0.3 s at 17 Hz). A keyframe is
processed when its last scan arrives: the frame's detections are motion-compensated into the robot frame of its
first scan with the (scaled) encoder odometry, or constant velocity without odometry, and matched as one scan.
Per keyframe:

1. **predict** with a Kalman filter along the track (:class:`fgslam.slam.local_map.TrackFilter`; state
   ``[x, v, y, θ]`` in the track frame): constant velocity, fused with the encoder velocity when odometry is used.
   The predicted increment, applied to the smoother's last keyframe, centres the CSM search window and is the
   initial guess of the keyframe;
2. **odometry factor** from the previous keyframe: with the scale bias modelled by piecewise scale variables in
   the graph, a new one every ``odometry.scale_segment_m`` metres tied to the previous by a random walk
   (:class:`OdometryBiasModel.SCALE_FACTOR`, default) or by noise grown with the distance
   (``INFLATED_NOISE``); without odometry a weak constant-velocity factor keeps the chain connected; optionally a
   Doppler ego-velocity factor (``use_doppler``: fitted scan by scan, :class:`OnlineDoppler`); and (default) the
   encoder slip gate (:class:`SlipGateConfig`): a step whose scaled encoder increment disagrees with the Doppler
   displacement loses the encoder's along-track weight and gets a Doppler factor instead;
3. **rail prior** on the keyframe (when a rail is given and ``use_rail``);
4. **CSM**: scan-to-submap (``csm``; the match is a between-factor from the submap's *anchor* keyframe, with the
   correlation-surface covariance times ``covariance_scale``, degenerate directions inflated), plus long-baseline
   matches against up to ``long_baseline_count`` older submaps within ``long_baseline_distance`` (only without
   odometry, unless ``long_baseline_with_odometry``); or keyframe-to-keyframe (``csm-s2s``;
   ``scans_per_frame=1`` is the paper's scan to scan);
5. **iSAM2 update** (new factors only), the loop-closure search against finished submaps (shuttle runs) and the
   insertion of the keyframe into the submap being built;
6. **fixed lag** (``config.window``, :class:`WindowConfig`): every ``every_m`` metres of path, the keyframes more
   than ``length_m`` behind are marginalised out of the live graph (frozen at their estimate; a later match or
   closure against a submap anchored on one becomes a prior on the new keyframe), so the cost per keyframe and the
   graph's memory stay bounded on long runs; runs shorter than the window are the full graph exactly.

Matching (not the map) ignores detections shadowed by a closer, stronger one at the same azimuth
(:class:`ShadowGateConfig`): multipath ghosts, which slide along their ray as the robot moves and bias every match
towards over-stated motion; and returns that move with the robot (:mod:`frontends.follow`: the far wall's
specular echo, at the same robot-frame place in every scan), which pull every match towards under-stated motion.
Per-detection ``weights`` (0..1, e.g. from the HTMR/STMR multipath revision) feed the
matcher and the map.

Modes (``config.frontend``): ``csm``/``htmr-csm``/``stmr-csm`` (scan-to-submap + smoother; the two revised labels
differ only in where their weights come from, :mod:`fgslam.slam.multipath`), ``csm-s2s``, ``ekf`` (the same
filter run forward with the scan-to-submap matches, against submaps built from the filter's poses, and the rail as
measurements: the baseline that shows what the smoother adds) and ``odometry`` (dead reckoning).

**Frame convention.** Every pose (``ScanEstimate.pose_xyt``, ``trajectory()``) is the robot pose in the frame of
the odometry given to ``add_scan`` (the graph is anchored at the first odometry pose). Without odometry the
trajectory starts at the rail's point with the rail's heading when a rail is given (the rail lives in that same
world frame), else at the origin with heading 0 (the frame of the first pose).

``finish()`` ends the run: the last (partial) keyframe is processed and the per-scan trajectory is interpolated
from the final keyframe estimates (each scan is its keyframe composed with the odometry, or constant velocity, and
the mismatch at the next keyframe is spread linearly in time over the frame).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from fgslam import se2
from fgslam.se2 import wrap_scalar
from fgslam._growing import Growing
from fgslam.backend import Backend, BackendConfig
from fgslam.errors import ConfigError, InputError
from fgslam.factors import Robust, RobustKernel
from fgslam.types import Rail, Trajectory
from fgslam.slam.local_map import (MatchWiring, PredictionConfig, SubmapChain, SubmapChainConfig, LoopSearch,
                                   TrackFilter, accept_match, checked_stamp, tangent_to_world)
from frontends.csm import CorrelativeScanMatcher, LookupTableConfig, MatcherConfig, SearchMethod, SearchWindow
from frontends.doppler import DopplerConfig, fit_with_residuals, pooled_doppler_sigma
from frontends.follow import FollowerConfig, FollowerFilter, RobotFieldOfView
from frontends.rayoffset import RayOffsetAction, RayOffsetConfig, RayOffsetFilter
from frontends.loop_closure import ClosureAttach, CsmLoopMatcherConfig, LoopClosureConfig, ReachSearch
from frontends.scan import Scan
from frontends.sensor import RadarSensorModel
from frontends.submap import SubmapConfig, match_scan_to_scan, match_scan_to_submap

__all__ = [
    "FrontendKind",
    "OdometryBiasModel",
    "OdometryConfig",
    "SlipGateConfig",
    "PredictionConfig",
    "ShadowGateConfig",
    "MatchingConfig",
    "MapConfig",
    "WindowConfig",
    "TunnelSlamConfig",
    "ScanEstimate",
    "TunnelRunResult",
    "OnlineDoppler",
    "TunnelRadarSlam",
    "interpolate_scans",
    "detection_points_world",
    "detection_maps",
    "detection_map_images",
    "write_detection_map_pgms",
    "replay_log",
]


class FrontendKind(enum.Enum):
    """Front-ends of the tunnel radar SLAM (``--frontend`` values)."""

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

    SCALE_FACTOR = "scale-factor"  # estimate the scale in the graph (piecewise: one variable per segment)
    INFLATED_NOISE = "inflated-noise"  # white noise grown with the step so the accumulated drift is covered


@dataclass(frozen=True)
class SlipGateConfig:
    """Encoder slip gate (``odometry.slip``): per keyframe step ``i -> j`` the scaled encoder's along-track
    increment ``c·Δx`` is compared with the Doppler ego-velocity's displacement over the same scans (the trapezoid
    mean of the scans' fits times ``dt``, as the Doppler factor of ``use_doppler``). The step is a **slip** when

        |c·Δx − v_x·dt| > gate_sigmas · √(c²σ_x² + σ_v²·dt² + (relative_sigma·v_x·dt)²)

    (``σ_x`` the odometry factor's, ``σ_v`` the Doppler mean's; ``relative_sigma`` absorbs a Doppler speed bias
    and the radar/encoder clock offset). A slip step keeps its encoder factor for y and θ but its x sigma becomes
    at least ``slip_sigma_x`` (so neither the pose chain nor the scale segment follows the slipping wheel), a
    Doppler velocity factor is added for it (also without ``use_doppler``) and the prediction of the keyframe
    uses the Doppler displacement. Steps without a Doppler fit are never flagged (a log without a Doppler column
    runs as without the gate; so does the ``ekf`` mode). Label-free: the encoder, the Doppler column and the run's
    own fits only."""

    # on by default since 2026-12-18: on 20 held-out slip-free logs (default, harsh, narrow, curved; 16 at 50 m,
    # 4 at 200 m) it flagged no step (outputs identical), on 10 held-out stopgo logs Error_X mean / worst 0.588 /
    # 1.287 -> 0.072 / 0.159 m; it cost 1.20-1.28x the CPU of a replay (the compiled Doppler fit of every scan;
    # nothing more with use_doppler), benchmarks/results/tunnel_drift.md 13 and 13b, before OnlineDoppler.fit
    # became one compiled call per scan (2.0-2.2x cheaper, same bytes; speed_online.md speed10)
    enabled: bool = True
    # chosen on tuned-on logs only (simulated, 50 m; benchmarks/results/tunnel_drift.md 13): with relative_sigma
    # 0.02 (set beforehand: a Doppler speed bias up to 2 %) the statistic of every slip-free step of default 0, 1,
    # wide 1000 and parking 3000 (1,568 steps) stayed <= 3.37 sigmas, the slip-free steps of stopgo 5700-5703
    # <= 2.94, and 45 of their 47 slip steps (> 1 cm lost) were above 4: the smallest whole number above every
    # slip-free step
    gate_sigmas: float = 4.0
    relative_sigma: float = 0.02
    slip_sigma_x: float = 1.0  # m: the encoder's x carries nothing next to the Doppler's ~4 mm per step
    # without a Doppler fit (opt-in; 0 = off): the keyframe is matched once more against the submap with the
    # window's x half-width widened to ``match_window_x`` m around the encoder's prediction; the step is a slip when
    # that match (accepted, not degenerate in x) is ahead of the prediction (a slipping wheel reads less than the
    # motion) by more than ``match_gate_sigmas`` · √(σ_match,x² + c²σ_x²) (a one-degree-of-freedom chi-square gate,
    # one-sided; the match's own surface covariance). A slip step's encoder x is loosened as above and the keyframe
    # is predicted at the match
    match_window_x: float = 0.0
    match_gate_sigmas: float = 5.0

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"odometry.slip.enabled must be true or false, got {self.enabled!r}")
        for name in ("gate_sigmas", "relative_sigma", "slip_sigma_x", "match_window_x", "match_gate_sigmas"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"odometry.slip.{name} must be a finite number, got {v!r}")
        if not self.gate_sigmas > 0:
            raise ConfigError(f"odometry.slip.gate_sigmas must be > 0, got {self.gate_sigmas}")
        if self.relative_sigma < 0:
            raise ConfigError(f"odometry.slip.relative_sigma must be >= 0, got {self.relative_sigma}")
        if not self.slip_sigma_x > 0:
            raise ConfigError(f"odometry.slip.slip_sigma_x must be > 0, got {self.slip_sigma_x}")
        if self.match_window_x < 0:
            raise ConfigError(f"odometry.slip.match_window_x must be >= 0 (0: off), got {self.match_window_x}")
        if not self.match_gate_sigmas > 0:
            raise ConfigError(f"odometry.slip.match_gate_sigmas must be > 0, got {self.match_gate_sigmas}")


@dataclass(frozen=True)
class OdometryConfig:
    """Odometry factor noise per step ``d`` (m travelled): ``σ_x = max(sigma_x_min, sigma_x_per_sqrt_m·√|d|)``
    (+ ``inflate_per_m·|d|`` with ``INFLATED_NOISE``), ``σ_y = sigma_y``, ``σ_θ = sigma_theta`` (rail sway and yaw
    jitter the encoder cannot see). ``scale_prior_sigma``: prior of the first scale variable around 1.

    Piecewise scale (``SCALE_FACTOR``): a new scale variable every ``scale_segment_m`` metres of odometry (0: one
    scale for the whole run), tied to the previous one by a random walk of ``scale_walk_per_sqrt_m · √segment``
    (a scale drift per √m travelled: wheel wear, load, temperature, rail joints). Why segments: with one shared
    scale every odometry factor touches the same variable, each small scale update moves every old pose by
    ``Δscale × distance`` and iSAM2 relinearises and re-eliminates the whole chain, so the cost per keyframe grows
    with the run (10.6x over 200 m, benchmarks/results/online_latency.md); with segments an update reaches the
    old segments only through the random walks, damped at each one. The defaults (25 m, 2e-4/√m: 0.1 % per
    segment) are justified by the measurements in that file."""

    bias_model: OdometryBiasModel = OdometryBiasModel.SCALE_FACTOR
    sigma_x_per_sqrt_m: float = 0.005
    sigma_x_min: float = 0.0005
    sigma_y: float = 0.003
    sigma_theta: float = 0.0015
    inflate_per_m: float = 0.03
    scale_prior_sigma: float = 0.05
    scale_segment_m: float = 25.0
    scale_walk_per_sqrt_m: float = 2e-4
    slip: SlipGateConfig = field(default_factory=SlipGateConfig)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.scale_segment_m) and self.scale_segment_m >= 0):
            raise ConfigError(f"odometry.scale_segment_m must be >= 0, got {self.scale_segment_m}")
        if not (np.isfinite(self.scale_walk_per_sqrt_m) and self.scale_walk_per_sqrt_m > 0):
            raise ConfigError(f"odometry.scale_walk_per_sqrt_m must be > 0, got {self.scale_walk_per_sqrt_m}")

    @property
    def scale_walk_sigma(self) -> float:
        """Random-walk sigma between consecutive scale segments."""
        return self.scale_walk_per_sqrt_m * math.sqrt(self.scale_segment_m)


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

    def mask(self, range_m: np.ndarray, azimuth_rad: np.ndarray, rcs_dbsm: np.ndarray,
             sensor: RadarSensorModel) -> np.ndarray:
        """Mask ``(N,)`` of one scan's detections the matcher ignores (all False when disabled)."""
        if not self.enabled or len(range_m) == 0:
            return np.zeros(len(range_m), dtype=bool)
        return _shadowed_one_scan(range_m, azimuth_rad, rcs_dbsm, sensor.azimuth_sigma(azimuth_rad), self)


def _shadowed_one_scan(r: np.ndarray, a: np.ndarray, rcs: np.ndarray, azimuth_sigma: np.ndarray,
                       cfg: ShadowGateConfig, max_neighbours: int = 8) -> np.ndarray:
    """:func:`frontends.multipath.shadowed_by_stronger` for the detections of one scan, as one (N,N) comparison
    instead of its 16 shifted passes (the same pairs: neighbours up to ``max_neighbours`` apart in azimuth order;
    ``tests/test_slam_tunnel_online.py`` checks the masks are equal). Per call it is the hot path of ``add_scan``."""
    gate = np.minimum(cfg.sigmas * np.sqrt(2.0) * np.asarray(azimuth_sigma, dtype=float), np.radians(cfg.window_deg))
    out = np.zeros(len(r), dtype=bool)
    _shadow_kernel()(np.ascontiguousarray(r, dtype=float), np.ascontiguousarray(a, dtype=float),
                     np.ascontiguousarray(rcs, dtype=float), gate, float(cfg.margin), float(cfg.rcs_db),
                     int(max_neighbours), out)
    return out


_SHADOW = None


def _shadow_kernel():
    """The compiled pair test of :func:`_shadowed_one_scan` (numba, cached on disk by ``fgslam._numba``): in
    azimuth order (a stable sort, as numpy's ``kind="stable"``), detection ``i`` is shadowed when one of its
    neighbours ``j`` (``1 <= |i - j| <= max_neighbours``) has ``|a_j - a_i| < gate_i``, ``r_j < r_i - margin`` and
    ``q_j >= q_i - rcs_db`` (``q`` = RCS, NaN as −inf) -- the comparisons of the former (N,N) numpy expression,
    element by element (so the same mask), without its ~15 temporaries per scan; the sort, the gathers and the
    scatter back to scan order are in the kernel too (one call per scan)."""
    global _SHADOW
    if _SHADOW is None:
        from fgslam._numba import numba

        @numba.njit(cache=True, nogil=True)
        def shadowed(r, a, rcs, gate, margin, rcs_db, max_neighbours, out):
            n = len(r)
            order = np.argsort(a, kind="mergesort")
            r_o, a_o, q_o, g_o = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
            for i in range(n):
                k = order[i]
                r_o[i], a_o[i], g_o[i] = r[k], a[k], gate[k]
                q_o[i] = -np.inf if np.isnan(rcs[k]) else rcs[k]
            for i in range(n):
                for j in range(max(i - max_neighbours, 0), min(i + max_neighbours, n - 1) + 1):
                    if (j != i and abs(a_o[j] - a_o[i]) < g_o[i] and r_o[j] < r_o[i] - margin
                            and q_o[j] >= q_o[i] - rcs_db):
                        out[order[i]] = True
                        break

        _SHADOW = shadowed
    return _SHADOW


@dataclass(frozen=True)
class MatchingConfig:
    """CSM settings: the matcher (window around the prediction), the submaps (``max_scans`` keyframes with points
    each; the lookup table of a finished submap is built once), and match acceptance."""

    matcher: MatcherConfig = field(
        default_factory=lambda: MatcherConfig(
            window=SearchWindow(x=0.3, y=0.25, theta=math.radians(3.0)), method=SearchMethod.EXHAUSTIVE,
            # the prediction is good to a few cm: a peak past the window is an FoV-edge overlap lock (simulated seed
            # 0, 50 m, with two long baselines per keyframe: 27 of the 30 non-degenerate matches at 5–20 m had it,
            # 0.2–0.7 m off along the track; scan-to-submap alone: about one such outlier per run)
            beyond_window_degenerate=True,
            # the border-only flag rule: the flatness test beyond the border (MatcherConfig's default) left the
            # held-out 50 m logs where they were (9 logs, mean 0.082 -> 0.080 m, 4 worse) and made the 4 m demo
            # worse than odometry (ATE 0.021 -> 0.048 m vs 0.036), simulated, benchmarks/results/tunnel_drift.md 9
            flat_evidence_ratio=0.0,
            # the submap's member jitter whole (the rule before 2026-12-18 e): the matcher's default split of it
            # into blended jitter and whole matching error improved held-out default 500 / 501 (Error_X 0.054 /
            # 0.013 -> 0.012 / 0.010 m) but made harsh 4500 worse (0.121 -> 0.140 m), simulated, 50 m,
            # benchmarks/results/csm_calibration.md 2026-12-18 e
            separate_member_error=False,
            # the free axes' coupling to a flagged one from the surface's regression (the rule before 2026-12-18 f):
            # the matcher's geometric coupling moved held-out default 500 / 501 / 541 (50 m) Error_X 0.054 / 0.013 /
            # 0.140 -> 0.009 / 0.038 / 0.006 m, one of three worse: not switched on without more seeds,
            # benchmarks/results/csm_calibration.md 2026-12-18 f
            geometric_coupling=False,
            # rescaled tables stamped at the points, not at their walls' line fits (the rule before 2026-12-18 g;
            # not measured on the tunnel)
            rescale_at_line_fits=False,
        )
    )
    submap: SubmapConfig = field(
        default_factory=lambda: SubmapConfig(max_scans=6, table=LookupTableConfig(resolution=0.1, line_min_points=3))
    )
    min_points: int = 4
    min_mean_score: float = -4.0  # reject matches whose mean point score is at the floor
    # long baselines: every ``long_baseline_every`` keyframes, also match against the oldest finished submap whose
    # anchor is still within ``long_baseline_distance`` m (a side-looking radar sees ~±15 m along the track), so
    # the along-track error of the submap chain does not random-walk from one submap to the next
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
    # matching (not the map) also ignores returns that move with the robot (frontends.follow): the far wall's
    # specular echo sits at the same robot-frame place in every scan and pulls each match back towards zero motion
    follower: FollowerConfig = field(default_factory=FollowerConfig)
    # matching (not the map) leaves out (action ignore, the default) or moves back to the static point the ray
    # passes (action correct; centre-or-ignore: only e < 0, leaving out e > 0) returns with an offset along their
    # ray: pillars' near surface, car bounces (frontends.rayoffset, lateral or circle fit; off by default)
    ray_offset: RayOffsetConfig = field(default_factory=RayOffsetConfig)
    # the dead-reckoning pose the follower and ray-offset filters compare scans with: the raw encoder (False) or the
    # encoder with each increment times the current scale estimate (True). Their static hypothesis is "older pose
    # composed with the odometry since": a raw encoder whose scale is 1.5 % off misplaces it by 1.5 % of the lag
    scaled_dead_reckoning: bool = False
    # the matcher's member-error split (``MatcherConfig.separate_member_error``) in the scan-to-submap matches while
    # the run's mean detections per scan so far is below this number (0 = off: the matcher config alone decides).
    # Opt-in: chosen at 19.3 on tuned-on default 0-5, wide 1000-1001, parking 3000-3002 (the split helped every log
    # below 19.3, hurt every log above); not better on held-out logs (8 fresh seeds: mean 0.322 m with the
    # defaults, 0.333 m with it; the 9 older logs 0.082 -> 0.077 m), benchmarks/results/tunnel_drift.md 12
    member_split_below_detections: float = 0.0
    # coverage clip (opt-in): a scan-to-submap match scores only the scan's points that the member keyframes of the
    # submap had in their field of view (at the predicted pose, the azimuth limit narrowed by ``coverage_margin_deg``;
    # any member with ``coverage_any_member``, every member without). The scan's keyframe is ahead of the submap's,
    # so without the clip its points at the front edge of the field of view have no counterpart in the reference and
    # are drawn back to the nearest reference points behind them: a pull-back of the matches. Off: simulated
    # 50 m, rail + odometry, paired Error_X clip − none on the 16 logs it was tuned on +0.017 m [−0.007, +0.040];
    # on two fresh held-out ranges −0.043 / −0.028 m (narrow, harsh, stopgo better; the default family worse in
    # two of three ranges); the Doppler, EKF and revision front-ends not measured with it
    # (benchmarks/results/tunnel_drift.md 15)
    coverage_clip: bool = False
    # the matching's points at their mean-unbiased polar-to-Cartesian position (opt-in): a detection's azimuth noise
    # σ_a pulls the expected Cartesian point towards the sensor, E[r·u(a + e)] = exp(−σ_a²/2)·r·u(a); σ_a rises from
    # 1° at 45° to 5° at 60° (the ARS408 table), so a scatterer seen first ahead at a large azimuth and then nearer
    # abeam appears to move with the robot. The point is moved out along its ray by exp(σ_a²/2) (the map and the
    # outputs keep the measured points)
    polar_mean: bool = False
    coverage_margin_deg: float = 0.0
    # with ``coverage_clip``: keep the scan's points that *any* member keyframe had in its field of view (True, the
    # variant measured in tunnel_drift.md 15) instead of every member (False, section 14's clip): only the points
    # with no counterpart at all in the reference are left out (the front edge beyond the newest member's view)
    coverage_any_member: bool = True

    def __post_init__(self) -> None:
        m = self.coverage_margin_deg
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not (math.isfinite(m) and 0 <= m < 90):
            raise ConfigError(f"matching.coverage_margin_deg must be a number in [0, 90), got {m!r}")
        v = self.member_split_below_detections
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ConfigError(f"matching.member_split_below_detections must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class MapConfig:
    """Grids: the paper's normalised hit-count grid and a log-odds grid (hits +``hit``, rays −``miss``)."""

    resolution: float = 0.1
    margin: float = 2.0
    hit: float = 0.85
    miss: float = 0.2
    max_ray: float = 30.0


@dataclass(frozen=True)
class WindowConfig:
    """Fixed-lag smoothing of long runs (smoother modes): keyframes more than ``length_m`` metres of path behind
    the newest are marginalised out of the live graph (:meth:`fgslam.backend.Backend.marginalize`), checked every
    ``every_m`` metres (so the live graph spans ``length_m`` to ``length_m + every_m``). Frozen keyframes keep their
    estimate of that moment; a later match against a submap anchored on one becomes a prior on the new keyframe
    (fgslam/docs/factors.md, "Marginalisation"). ``length_m = 0``: the full graph (cost and memory grow with the
    run). Path metres are odometry metres with odometry, else the estimated path. The default 200 m is longer than
    every demo run (their outputs are those of the full graph) and bounds the per-keyframe cost and the memory of
    long tunnels (benchmarks/results/online_latency.md, memory.md). With the default ``BackendConfig.marginalization``
    ``RESTART`` every freeze restarts iSAM2 on the whole window (0.3-2 s), hence 50 m; the opt-in in-place ``LEAVES``
    costs a few ms per freeze, so ``every_m`` 1 m suits it."""

    length_m: float = 200.0
    every_m: float = 50.0

    def __post_init__(self) -> None:
        for name in ("length_m", "every_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"window.{name} must be a finite number, got {v!r}")
        if self.length_m < 0:
            raise ConfigError(f"window.length_m must be >= 0 (0: full graph), got {self.length_m}")
        if not self.every_m > 0:
            raise ConfigError(f"window.every_m must be > 0, got {self.every_m}")

    @property
    def enabled(self) -> bool:
        return self.length_m > 0


@dataclass(frozen=True)
class TunnelSlamConfig:
    """The resolved configuration of a tunnel radar run (saved as ``config.yaml``)."""

    frontend: FrontendKind = FrontendKind.CSM
    use_rail: bool = True
    use_odometry: bool = True
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    prediction: PredictionConfig = field(default_factory=PredictionConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    # 25 cm for the translation of poses and a 1 cm wildfire threshold: see BackendConfig (cost flat along the run;
    # measured in benchmarks/results/online_latency.md, simulated: 500 m last/2nd tenth 1.95 -> 1.08, Error_X within
    # 0.6 %; 50 m seeds 0-4 within 7 mm)
    # marginalisation: RESTART (BackendConfig's default). The in-place LEAVES (with window.every_m 1) removes the
    # freeze's own stall but not iSAM2's batch updates on held-out seed 500 (max call 1.5 s vs 2.1 s), is 1.2 % worse
    # there, keeps the frozen records (memory +2-3.6 MB per 1,000 scans) and changes the demo by up to 1.9 mm, so it
    # stays opt-in (benchmarks/results/online_latency.md, 2026-12-18 "stall")
    backend: BackendConfig = field(default_factory=lambda: BackendConfig(relinearize_threshold_xy=0.25,
                                                                         wildfire_threshold=0.01))
    map: MapConfig = field(default_factory=MapConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    start_sigma_xyt: tuple[float, float, float] = (0.01, 0.01, 0.002)
    # keyframes: one graph pose per ``scans_per_frame`` scans, their detections motion-compensated into the
    # keyframe's robot frame (``csm-s2s`` then matches keyframe to keyframe; 1 = the paper's scan to scan)
    scans_per_frame: int = 5
    # Doppler ego-velocity factors between keyframes (fitted scan by scan from the Doppler column); off for plain CSM
    use_doppler: bool = False
    velocity_inflation: float = 1.0  # multiplies each keyframe velocity covariance (1: measured calibrated)
    # loop closure against finished submaps met again after ``min_travel_m`` along the path (shuttle runs)
    loop_closure: LoopClosureConfig = field(
        default_factory=lambda: LoopClosureConfig(
            max_distance_m=10.0, min_scan_gap=0, min_score=0.35, min_travel_m=4.0, final_gnc=False,
            # the laser's member attachment and reach search were measured on the CARMEN logs only
            attach=ClosureAttach.ANCHOR, search_submap_reach=ReachSearch.OFF,
        )
    )
    # radar submap points carry no covariance here: sigma ~ range sigma plus azimuth error at ~10 m
    loop_matcher: CsmLoopMatcherConfig = field(
        default_factory=lambda: CsmLoopMatcherConfig(
            table=LookupTableConfig(resolution=0.05, sigma=0.2), refine_window_xy_m=0.3, refine_window_theta_deg=1.5,
            covariance_scale=5.0,
            # a cached submap table with its branch-and-bound pyramids is ~33 MB at 5 cm: 64 of them (the matcher's
            # default) held 2.1 GB on a simulated 100 m shuttle (seed 1); the cache changes no result, only rebuilds
            cache_size=8,
            # min_score here is 0.35, below the matcher's default skip of wide optima under 0.4 (made for the
            # laser's 0.65): every wide optimum is refined, as before that skip existed
            min_wide_score=0.0,
        )
    )

    def __post_init__(self) -> None:
        if isinstance(self.scans_per_frame, bool) or int(self.scans_per_frame) != self.scans_per_frame or self.scans_per_frame < 1:
            raise ConfigError(f"scans_per_frame must be an integer >= 1, got {self.scans_per_frame!r}")
        if not (np.isfinite(self.velocity_inflation) and self.velocity_inflation > 0):
            raise ConfigError(f"velocity_inflation must be positive, got {self.velocity_inflation}")

    @property
    def smoother(self) -> bool:
        """True for the factor-graph modes (not ``ekf``/``odometry``)."""
        return self.frontend not in (FrontendKind.EKF, FrontendKind.ODOMETRY)


@dataclass(frozen=True)
class ScanEstimate:
    """The answer to one :meth:`TunnelRadarSlam.add_scan`.

    ``pose_xyt (3,)``: the current estimate of this scan's robot pose (world = odometry frame, see the module
    docstring): its keyframe's estimate composed with the (scaled) odometry or constant velocity since it.
    ``cov_xyt (3,3)``: the marginal covariance of the newest keyframe in its **body frame** (Pose2 tangent:
    x forward, y left, θ), as of this call (not propagated to the scans after it; NaN before the first keyframe);
    the EKF mode gives the filter's covariance rotated into the same frame; dead reckoning has none (NaN). ``keyframe``: True when this call completed a keyframe (a graph pose was created
    and closed); ``key``: that keyframe's key (the index of its first scan), else None."""

    stamp: float
    pose_xyt: np.ndarray
    cov_xyt: np.ndarray
    keyframe: bool
    key: int | None


@dataclass(frozen=True)
class TunnelRunResult:
    """Outcome of :meth:`TunnelRadarSlam.finish`. ``trajectory`` has one pose per scan (robot frame, world);
    ``weights (M,)``/``classes (M,)`` per detection (in scan order); ``per_scan_s (n_scans,)`` wall time per scan
    (the ``add_scan`` call that processed the scan's keyframe, spread over its scans; zeros unless the caller
    timed the calls, see :mod:`fgslam.drivers.tunnel`). ``odometry_scale``: the estimate of the newest odometry-scale
    segment (all of them: ``backend.odometry_scales()``)."""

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
    # keys ``(n,)`` ending the keyframe steps the encoder slip gate flagged (OdometryConfig.slip; empty when off)
    slip_keys: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


# ---------------------------------------------------------------------- Doppler, scan by scan
class OnlineDoppler:
    """Robust Doppler ego-velocity of every scan as it arrives (``frontends.doppler.estimate_ego_velocity``), with
    the Doppler noise level pooled **online**: each scan is fitted with the level estimated from the inlier
    residuals of the scans before it (:func:`frontends.doppler.pooled_doppler_sigma` over the last
    ``pool_size`` residuals, re-estimated every ``refresh_every`` scans; the configured ``doppler_sigma`` until
    ``min_inliers`` residuals exist). The batch fit of a whole log pools all scans first and refits them all, so
    the two differ on the first scans and by the estimate's noise (see benchmarks/results/online_identity.md)."""

    def __init__(self, config: DopplerConfig, mount_xyt: np.ndarray, pool_size: int = 4000, refresh_every: int = 10):
        self.config = config
        self.mount = np.asarray(mount_xyt, dtype=float).reshape(3)
        mx, my, mt = self.mount.tolist()
        self._mount_cs = (math.cos(mt), math.sin(mt), mx, my)  # as estimate_ego_velocity takes the mount apart
        self.sigma = float(config.doppler_sigma)
        self._rng = np.random.default_rng(config.seed)
        # the pooled residuals r², g² of the last scans, oldest first, in one buffer: rows [_lo, _lo + _n) of
        # _pooled (2, capacity), one count per scan in _sizes (the pool's newest scans are a contiguous view, not
        # a concatenation of per-scan arrays)
        self._pooled = np.empty((2, 2 * pool_size + 256))
        self._sizes: deque[int] = deque()
        self._lo = 0
        self._n = 0
        self._pool = pool_size
        self._every = refresh_every
        self._since = 0

    def fit(self, azimuth: np.ndarray, doppler: np.ndarray, azimuth_sigma: np.ndarray, use: np.ndarray):
        """``(velocity_xy (2,), covariance (2,2))`` of one scan (robot frame; NaN when the fit failed) and the
        per-detection inlier flags ``(N,)`` (float: 1/0, NaN without a fit). ``use (N,)`` bool: the detections
        the fit may use. One compiled call (``frontends.doppler.fit_with_residuals``: the numbers of
        ``estimate_ego_velocity`` then ``scan_residuals`` at the current level)."""
        out = fit_with_residuals(azimuth, doppler, azimuth_sigma, use, self.config, self.sigma, self._mount_cs,
                                 self._rng)
        if out is None:
            return np.full(2, np.nan), np.full((2, 2), np.nan), np.full(len(azimuth), np.nan)
        v, cov, inlier, r2, g2 = out
        if r2.size:
            self._pool_add(r2, g2)
        self._since += 1
        if self.config.estimate_noise and self._since >= self._every and self._n >= self.config.min_inliers:
            self._since = 0
            pooled = self._pooled[:, self._lo: self._lo + self._n]
            est = pooled_doppler_sigma(np.sqrt(pooled[0]), np.sqrt(pooled[1]), np.ones(self._n))
            self.sigma = max(est, self.config.min_doppler_sigma)
        return v, cov, inlier

    def _pool_add(self, r2: np.ndarray, g2: np.ndarray) -> None:
        """Append one scan's residuals and drop the oldest scans while the rest still hold ``pool_size``."""
        m = r2.size
        if self._lo + self._n + m > self._pooled.shape[1]:  # full: move the pool to the front (or grow)
            buf = self._pooled
            if self._n + m > buf.shape[1]:
                buf = np.empty((2, 2 * (self._n + m)))
            buf[:, : self._n] = self._pooled[:, self._lo: self._lo + self._n]
            self._pooled, self._lo = buf, 0
        end = self._lo + self._n
        self._pooled[0, end: end + m] = r2
        self._pooled[1, end: end + m] = g2
        self._sizes.append(m)
        self._n += m
        while self._n - self._sizes[0] >= self._pool:
            first = self._sizes.popleft()
            self._lo += first
            self._n -= first


# ---------------------------------------------------------------------- the online object
def _between1(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a⁻¹ ⊕ b`` for two single poses."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_scalar(b[2] - a[2])])


def _compose1(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a ⊕ b`` for two single poses (the per-scan answer; ``se2.compose`` validates arrays, too slow per call)."""
    # on Python floats (the same IEEE operations as on numpy scalars, without their per-operation overhead)
    a0, a1, a2 = a.tolist() if isinstance(a, np.ndarray) else a
    b0, b1, b2 = b.tolist() if isinstance(b, np.ndarray) else b
    c, s = math.cos(a2), math.sin(a2)
    return np.array([a0 + c * b0 - s * b1, a1 + s * b0 + c * b1, wrap_scalar(a2 + b2)])


    def __array__(self, dtype=None, copy=None):
        a = self.array()
        return a if dtype is None else a.astype(dtype)


@dataclass
class _ScanIn:
    """One received scan: robot-frame points ``(N,2)``, their covariances ``(N,2,2)`` and matching weights."""

    points_xy: np.ndarray
    cov_xy: np.ndarray
    weights_match: np.ndarray


def _odometry_covariance(d: np.ndarray, cfg: OdometryConfig, steps: int = 1) -> np.ndarray:
    """Covariance of an odometry increment ``d`` spanning ``steps`` scans (σ_y, σ_θ are per scan step)."""
    step = float(np.hypot(d[0], d[1]))
    sx = max(cfg.sigma_x_min, cfg.sigma_x_per_sqrt_m * math.sqrt(step))
    if cfg.bias_model is OdometryBiasModel.INFLATED_NOISE:
        sx += cfg.inflate_per_m * step
    return np.diag([sx**2, steps * cfg.sigma_y**2, steps * cfg.sigma_theta**2])


_MIN, _MAX, _SUM = np.minimum.reduce, np.maximum.reduce, np.add.reduce  # ufunc reductions, no method wrappers


def _column(k: int, x, name: str, allow_nan: bool = False) -> np.ndarray:
    """One ``add_scan`` input as a flat float array (a float64 array is used as it is, not copied), else an
    :class:`InputError` naming scan ``k`` and the first bad detection."""
    try:
        v = np.asarray(x, dtype=float).ravel()
    except (TypeError, ValueError):
        raise InputError(f"scan {k}: {name} must be numbers") from None
    # a finite sum means every value is finite (a NaN or inf makes the sum NaN or inf); only a non-finite sum
    # (a bad value, or an overflow of finite ones) takes the element-wise test
    if not allow_nan and not math.isfinite(_SUM(v)) and not np.isfinite(v).all():
        raise InputError(f"scan {k}: {name} has NaN or inf at detection {int(np.argmin(np.isfinite(v)))}")
    return v


class TunnelRadarSlam:
    """Online tunnel radar SLAM (see the module docstring for the method, the modes and the frame convention).

    ``sensor``: the radar's noise model; ``mount_xyt (3,)``: sensor pose in the robot frame; ``rail``: the straight
    track in the world frame (its frame is the filter's frame; its prior factors are added when
    ``config.use_rail``); ``doppler``: the Doppler fit settings (``use_doppler`` only); ``keep_map``: keep every
    scan's points for :meth:`map` (False: 16 bytes per detection less, and :meth:`map` refuses).

    Contract: :meth:`add_scan` once per scan, stamps strictly increasing; odometry either on every scan or on
    none (decided by the first scan; ignored when ``config.use_odometry`` is False); :meth:`trajectory` and
    :meth:`map` at any time without side effects; :meth:`finish` once at the end. GTSAM types never leave the
    object except :attr:`TunnelRunResult.backend`, the documented door to the graph.
    """

    def __init__(self, config: TunnelSlamConfig, sensor: RadarSensorModel, mount_xyt=(0.0, 0.0, 0.0),
                 rail: Rail | None = None, doppler: DopplerConfig | None = None, keep_map: bool = True):
        if not isinstance(config, TunnelSlamConfig):
            raise ConfigError(f"config must be a TunnelSlamConfig, got {type(config).__name__}")
        mount = np.asarray(mount_xyt, dtype=float).reshape(-1)
        if mount.shape != (3,) or not np.all(np.isfinite(mount)):
            raise InputError(f"mount_xyt must be 3 finite numbers, got {mount_xyt!r}")
        self.config = cfg = config
        self.sensor = sensor
        self.mount_xyt = mount
        self.rail_given = rail
        self.rail = rail if cfg.use_rail else None
        self._mount_rot = se2.rotation(mount[2])
        self._mount_cs = (np.cos(mount[2]), np.sin(mount[2]))  # _robot_points' (cos, sin) of the yaw, once
        # Doppler fits for the velocity factors, or only for the encoder slip gate (OdometryConfig.slip)
        self._doppler = (OnlineDoppler(doppler or DopplerConfig(), mount)
                         if (cfg.use_doppler or cfg.odometry.slip.enabled) and cfg.smoother else None)
        self._slip_keys = Growing((), np.int64)  # keys ending a keyframe step the slip gate flagged
        self.matcher = CorrelativeScanMatcher(cfg.matching.matcher)
        self._split_matcher = (CorrelativeScanMatcher(replace(cfg.matching.matcher, separate_member_error=True))
                               if cfg.matching.member_split_below_detections > 0 else None)
        wide = cfg.odometry.slip.match_window_x
        self._slip_matcher = (CorrelativeScanMatcher(replace(cfg.matching.matcher, window=replace(
            cfg.matching.matcher.window, x=wide))) if wide > 0 and cfg.odometry.slip.enabled else None)
        # the field of view tested inside the follower's compiled kernel (the same mask as _robot_points_in_view)
        view = RobotFieldOfView.of(sensor, mount)
        self._follow = FollowerFilter(cfg.matching.follower,
                                      in_view=self._robot_points_in_view if view is None else view)
        self._rays = RayOffsetFilter(cfg.matching.ray_offset, mount, sensor.azimuth_sigma, sensor.range_sigma)
        # submaps kept for long baselines: a margin past the long-baseline reach, so pruning never drops a submap
        # a long baseline could still use (their anchors are compared against the predicted pose, not the last one)
        self.submaps = SubmapChain(SubmapChainConfig(
            submap=cfg.matching.submap, keep_distance_m=cfg.matching.long_baseline_distance + 5.0))
        self.wiring = MatchWiring(cfg.matching.min_mean_score, cfg.matching.covariance_scale)
        self.backend = Backend(cfg.backend) if cfg.smoother else None
        self._long_robust = (Robust(RobustKernel.CAUCHY, cfg.matching.long_baseline_cauchy)
                             if cfg.matching.long_baseline_cauchy > 0 else None)
        self.loops = (LoopSearch(cfg.loop_closure, cfg.loop_matcher, self.matcher)
                      if cfg.smoother and cfg.loop_closure.enabled and cfg.frontend is not FrontendKind.CSM_S2S
                      else None)
        # per-scan state (the output trajectory and map() need it), packed: a few bytes per value, not a numpy
        # object per scan (issue 16)
        self._stamps = Growing(())
        self._odo = Growing((3,))
        # every weight so far, kept only from the first that is not 1 (a replay of plain CSM: 8 B per detection saved)
        self._weights: Growing | None = None
        self._n_detections = 0
        # sensor-frame points of every scan, for map(); a replay of a log that has them (replay_log) does without
        # (16 B per detection, issue 16)
        self._points = Growing((2,)) if keep_map else None
        self._scan_sizes = Growing((), np.int32)
        self._vel: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # Doppler fits of the scans not yet used
        self._has_odo: bool | None = None
        # keyframes
        self._buffer: list[_ScanIn] = []
        self._keys = Growing((), np.int64)  # key (first scan index) of every processed keyframe
        self._keys_xyt = Growing((3,))  # latest estimate of each keyframe (world)
        # fixed lag: (key, path metres) of the live keyframes, oldest first, and the path metres at the last check
        self._live: list[tuple[int, float]] = []
        self._window_checked = 0.0
        self._key_cov = np.full((3, 3), np.nan)
        self._prev_scan: Scan | None = None
        self._dr: np.ndarray | None = None  # scaled dead reckoning of the last scan (matching.scaled_dead_reckoning)
        self._scale = 1.0  # the newest scale segment's estimate (prediction, scans after the last keyframe)
        self._segment = 0  # the newest scale segment
        self._segment_start = 0.0  # odometry metres where it began
        self._key_segment = Growing((), np.int64)  # per keyframe: the scale segment of the odometry factor ending at it
        self._travel = 0.0  # metres along the path at the last scan (odometry) / keyframe (estimates)
        self._frame: np.ndarray | None = None
        self._start: np.ndarray | None = None
        self._kf: TrackFilter | None = None
        self._finished: TunnelRunResult | None = None

    # ------------------------------------------------------------------ input
    @property
    def n_scans(self) -> int:
        return len(self._stamps)

    @property
    def uses_odometry(self) -> bool:
        return bool(self._has_odo) and self.config.use_odometry

    def add_scan(self, stamp: float, range_m, azimuth_rad, rcs_dbsm, doppler_mps=None, odometry_xyt=None,
                 weights=None) -> ScanEstimate:
        """Feed one scan (sensor-frame detections) and get its current pose estimate (:class:`ScanEstimate`).

        ``range_m``, ``azimuth_rad``, ``rcs_dbsm``, ``doppler_mps`` and ``weights`` are ``(N,)`` (N may be 0);
        ``odometry_xyt (3,)`` the robot's dead-reckoning pose at ``stamp``. Bad input raises :class:`InputError`
        and leaves the object unchanged."""
        if self._finished is not None:
            raise InputError("add_scan after finish(): the run is over")
        k = self.n_scans
        t, r, a, q, d, odo, w, unit = self._check(k, stamp, range_m, azimuth_rad, rcs_dbsm, doppler_mps,
                                                  odometry_xyt, weights)
        cfg = self.config
        if k == 0:
            if cfg.frontend is FrontendKind.ODOMETRY and odo is None:
                raise InputError("scan 0: front-end 'odometry' needs odometry_xyt on every scan")
            self._has_odo = odo is not None
            self._start_run(odo)
        self._stamps.append(t)
        if self._has_odo:
            if k > 0 and self.uses_odometry:
                prev = self._odo._a[k - 1]
                self._travel += float(np.hypot(float(odo[0]) - float(prev[0]), float(odo[1]) - float(prev[1])))
            self._odo.append(odo)
        if self._weights is None and not unit:  # (no weights given: w is all 1)
            self._weights = Growing(())
            self._weights.extend(np.ones(self._n_detections))
        if self._weights is not None:
            self._weights.extend(w)
        self._n_detections += len(w)
        cos_a, sin_a = np.cos(a), np.sin(a)
        sensor_xy = np.empty((len(r), 2))  # sensor-frame points, also the robot-frame points' start
        sensor_xy[:, 0] = r * cos_a
        sensor_xy[:, 1] = r * sin_a
        if self._points is not None:
            self._points.extend(sensor_xy)
        self._scan_sizes.append(len(r))
        if cfg.frontend is FrontendKind.ODOMETRY:
            return ScanEstimate(t, odo.copy(), np.full((3, 3), np.nan), False, None)
        sigma_a = self.sensor.azimuth_sigma(a)  # shared by the covariances and the shadow gate
        if cfg.matching.polar_mean:  # MatchingConfig.polar_mean: each point at r·exp(σ_a²/2) along its ray
            k_polar = np.exp(0.5 * sigma_a**2)
            pts, cov = self._robot_points(r * k_polar, a, sensor_xy * k_polar[:, None], (sigma_a, cos_a, sin_a))
        else:
            pts, cov = self._robot_points(r, a, sensor_xy, (sigma_a, cos_a, sin_a))
        shadow = cfg.matching.shadow
        if shadow.enabled and len(r):  # ShadowGateConfig.mask with the azimuth sigmas at hand
            ignored = _shadowed_one_scan(r, a, q, sigma_a, shadow)
        else:
            ignored = np.zeros(len(r), dtype=bool)
        if cfg.matching.follower.enabled or cfg.matching.ray_offset.enabled:
            dead_reckoning = self._dead_reckoning(k, odo)
        if cfg.matching.follower.enabled:
            ignored |= self._follow.mask(pts, cov, dead_reckoning)
        w_match = w * ~ignored
        if cfg.matching.ray_offset.enabled:
            off = self._rays.offsets(r, pts, cov, dead_reckoning, w_match > 0)
            action = cfg.matching.ray_offset.action
            if action is RayOffsetAction.IGNORE:
                w_match = w_match * (off == 0)
            elif action is RayOffsetAction.CENTRE_OR_IGNORE:
                w_match = w_match * (off <= 0)
                off = np.minimum(off, 0.0)
            if action is not RayOffsetAction.IGNORE and np.any(off != 0):
                r_moved = np.maximum(r - off, 0.0)
                pts, cov = self._robot_points(r_moved * k_polar if cfg.matching.polar_mean else r_moved, a)
        if self._doppler is not None and (cfg.use_doppler or self.uses_odometry):  # the slip gate needs an encoder
            if d is not None and np.any(np.isfinite(d)):
                v, c, _ = self._doppler.fit(a, d, sigma_a, w_match > 0)
                self._vel[k] = (v, c)
            else:
                self._vel[k] = (np.full(2, np.nan), np.full((2, 2), np.nan))
        self._buffer.append(_ScanIn(pts, cov, w_match))
        key = None
        if len(self._buffer) == cfg.scans_per_frame:
            key = self._process_frame()
        else:
            self.submaps.prepare()  # the submap finished by the last keyframe: rasterise it in this cheap call
        return ScanEstimate(t, self._scan_pose(k), self._key_cov.copy(), key is not None, key)

    def _dead_reckoning(self, k: int, odo: np.ndarray | None) -> np.ndarray:
        """The robot pose ``(3,)`` of scan ``k`` (already recorded) the matching gates compare scans with: the
        odometry (scaled increment by increment with ``matching.scaled_dead_reckoning``), else the prediction."""
        if not self._has_odo:
            return self._scan_pose(k)
        if not (self.config.matching.scaled_dead_reckoning and self.uses_odometry):
            return odo
        if k == 0:
            self._dr = odo.copy()
        else:
            d = _between1(self._odo[k - 1], odo)
            d[:2] *= self._scale
            self._dr = _compose1(self._dr, d)
        return self._dr

    def _check(self, k, stamp, range_m, azimuth_rad, rcs_dbsm, doppler_mps, odometry_xyt, weights):
        t = checked_stamp(f"scan {k}", stamp, self._stamps.last() if len(self._stamps) else None)
        r = _column(k, range_m, "range_m")
        a = _column(k, azimuth_rad, "azimuth_rad")
        q = _column(k, rcs_dbsm, "rcs_dbsm", allow_nan=True)
        d = None if doppler_mps is None else _column(k, doppler_mps, "doppler_mps", allow_nan=True)
        w = None if weights is None else _column(k, weights, "weights")
        n = len(r)
        if len(a) != n or len(q) != n or (d is not None and len(d) != n) or (w is not None and len(w) != n):
            lengths = {"azimuth_rad": a, "rcs_dbsm": q, "doppler_mps": d, "weights": w}
            raise InputError(f"scan {k}: range_m has {n} values but " + ", ".join(
                f"{name} has {len(v)}" for name, v in lengths.items() if v is not None and len(v) != n))
        if n and _MIN(r) < 0:
            raise InputError(f"scan {k}: range_m is negative at detection {int(np.argmax(r < 0))}")
        unit = True  # every weight is 1 (w has no NaN: min and max say it)
        if w is None:
            w = np.ones(n)
        elif n:
            lo, hi = _MIN(w), _MAX(w)
            if lo < 0 or hi > 1:
                raise InputError(f"scan {k}: weights must be in [0, 1] (detection {int(np.argmax((w < 0) | (w > 1)))})")
            unit = lo == 1 and hi == 1
        odo = None
        if odometry_xyt is not None:
            odo = _column(k, odometry_xyt, "odometry_xyt")
            if odo.shape != (3,):
                raise InputError(f"scan {k}: odometry_xyt must be 3 numbers, got {odo.size}")
        if self._has_odo and odo is None:
            raise InputError(f"scan {k}: odometry_xyt missing (the run started with odometry on every scan)")
        if self._has_odo is False:
            odo = None  # decided by the first scan
        return t, r, a, q, d, odo, w, unit

    def _robot_points(self, r: np.ndarray, a: np.ndarray, sensor_xy: np.ndarray | None = None,
                      polar: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Detections in the robot frame with their covariances (``frontends.scan.Scan.from_polar``'s maths,
        also for fewer than two detections); ``sensor_xy (N,2)``: ``r (cos a, sin a)`` and ``polar``: (azimuth
        sigma, cos a, sin a) when already computed."""
        m = self.mount_xyt
        c, s = self._mount_cs  # np.cos / np.sin as se2.transform_points: the same numbers as the batch code
        if sensor_xy is None:
            x, y = r * np.cos(a), r * np.sin(a)
        else:
            x, y = sensor_xy[:, 0], sensor_xy[:, 1]
        pts = np.empty((len(r), 2))
        pts[:, 0] = m[0] + c * x - s * y
        pts[:, 1] = m[1] + s * x + c * y
        sensor_cov = self.sensor.point_covariances(r, a) if polar is None else self.sensor._covariances(r, *polar)
        cov = self._mount_rot @ sensor_cov @ self._mount_rot.T
        return pts, cov

    def _robot_points_in_view(self, points_xy: np.ndarray, margin_rad: float = 0.0) -> np.ndarray:
        """Mask ``(K,)`` of robot-frame points inside the radar's field of view and range limits, each point's
        |azimuth| widened by ``margin_rad`` first (the coverage clip's margin)."""
        m = self.mount_xyt
        d = points_xy - m[:2]
        c, s = math.cos(m[2]), math.sin(m[2])
        x, y = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        az = np.arctan2(y, x)
        return self.sensor.in_view(np.hypot(x, y), az + np.sign(az) * margin_rad if margin_rad else az)

    def _start_run(self, odo: np.ndarray | None) -> None:
        cfg = self.config
        if self.rail_given is not None:
            frame = np.array([*self.rail_given.point_xy, self.rail_given.direction])
        elif odo is not None:
            frame = odo.copy()
        else:
            frame = np.zeros(3)
        self._frame = frame
        self._start = odo.copy() if (odo is not None and cfg.use_odometry) else frame.copy()
        self._kf = TrackFilter(cfg.prediction, se2.between(frame, self._start), cfg.start_sigma_xyt)

    # ------------------------------------------------------------------ one keyframe
    def _relatives(self, s0: int, s1: int) -> np.ndarray:
        """Robot poses ``(s1-s0, 3)`` of scans ``s0..s1-1`` in the frame of scan ``s0``: the (scaled) encoder
        odometry, or constant velocity along the robot's x without odometry."""
        if self.uses_odometry:
            odo = self._odo[s0:s1]
            rel = se2.between(np.broadcast_to(odo[0], (s1 - s0, 3)), odo)
            rel[:, :2] *= self._scale
            return rel
        rel = np.zeros((s1 - s0, 3))
        rel[:, 0] = self._kf.velocity * (self._stamps[s0:s1] - self._stamps[s0])
        return rel

    def _frame_scan(self, s0: int, rel: np.ndarray) -> Scan | None:
        """The buffered scans motion-compensated into the robot frame of scan ``s0`` as one scan; None with fewer
        than ``min_points`` weighted points. All scans at once: each point with the (cos, sin) of its own scan,
        the same element-wise operations (and per-point 2x2 products) as one scan at a time."""
        buf = self._buffer
        w_all = np.concatenate([sc.weights_match for sc in buf])
        keep = np.flatnonzero(w_all > 0)
        if len(keep) < max(self.config.matching.min_points, 2):
            return None
        scan_of = np.repeat(np.arange(len(buf)), [len(sc.weights_match) for sc in buf])[keep]
        q = np.concatenate([sc.points_xy for sc in buf])[keep]
        cov = np.concatenate([sc.cov_xy for sc in buf])[keep]
        cs = np.array([[math.cos(p[2]), math.sin(p[2])] for p in rel[: len(buf)].tolist()])
        c, s = cs[scan_of, 0], cs[scan_of, 1]
        x0, y0 = rel[scan_of, 0], rel[scan_of, 1]
        pts = np.empty((len(keep), 2))
        pts[:, 0] = x0 + c * q[:, 0] - s * q[:, 1]
        pts[:, 1] = y0 + s * q[:, 0] + c * q[:, 1]
        R = np.empty((len(keep), 2, 2))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = c, -s, s, c
        return Scan(pts, weights=w_all[keep], cov_xy=R @ cov @ R.transpose(0, 2, 1), stamp=float(self._stamps[s0]))

    def _process_frame(self) -> int:
        cfg = self.config
        smoother = cfg.smoother
        backend, kf = self.backend, self._kf
        f = len(self._keys)
        s0 = self.n_scans - len(self._buffer)
        k = s0
        use_odo = self.uses_odometry
        rel = self._relatives(s0, self.n_scans)
        scan = self._frame_scan(s0, rel)
        self._buffer = []
        stamps = self._stamps
        odo = self._odo
        # ---- predict
        slipped = False  # OdometryConfig.slip flagged the step ending at this keyframe
        step_v = None  # the step's mean Doppler velocity and covariance (_doppler_step), once computed
        if f == 0:
            pred = self._start.copy()
        else:
            p0 = self._keys[-1]
            dt = float(stamps[s0] - stamps[p0])
            kf.predict(dt)
            if use_odo:
                d_odo = se2.between(odo[p0], odo[s0])
                inc = np.array([self._scale * d_odo[0], self._scale * d_odo[1], d_odo[2]])
                if cfg.odometry.slip.enabled and smoother:
                    step_v = self._doppler_step(p0, s0)
                    slipped = step_v is not None and self._slips(d_odo, step_v[0], step_v[1], dt)
                    if slipped:  # the wheel slips: predict with the Doppler displacement
                        inc[0] = step_v[0][0] * dt
                        self._slip_keys.append(k)
                    elif step_v is None and self._slip_matcher is not None:  # no Doppler: the match decides
                        shift = self._match_slip(scan, se2.compose(self._keys_xyt[-1], inc), d_odo)
                        if shift is not None:
                            slipped = True
                            inc[0] += shift
                            self._slip_keys.append(k)
                kf.update_velocity(inc[0] / dt, cfg.prediction.encoder_velocity_sigma)
            else:
                inc = np.array([kf.velocity * dt, 0.0, 0.0])
            pred = se2.compose(self._keys_xyt[-1], inc) if smoother else se2.compose(self._frame, kf.pose)

        # ---- smoother: pose, odometry / constant-velocity factor, rail prior, velocity
        if smoother:
            backend.add_pose(k, pred)
            if f == 0:
                backend.add_prior(0, self._start, np.diag(np.square(cfg.start_sigma_xyt)))
                if use_odo and cfg.odometry.bias_model is OdometryBiasModel.SCALE_FACTOR:
                    backend.add_odometry_scale(1.0, cfg.odometry.scale_prior_sigma)
            else:
                steps = s0 - p0
                if use_odo:
                    cov = _odometry_covariance(d_odo, cfg.odometry, steps)
                    if slipped:  # OdometryConfig.slip: the encoder keeps y and θ only
                        cov[0, 0] = max(cov[0, 0], cfg.odometry.slip.slip_sigma_x ** 2)
                    if cfg.odometry.bias_model is OdometryBiasModel.SCALE_FACTOR:
                        seg_m = cfg.odometry.scale_segment_m
                        if seg_m > 0 and self._travel - self._segment_start >= seg_m:
                            self._segment += 1
                            self._segment_start = self._travel
                            backend.add_odometry_scale(self._scale, cfg.odometry.scale_walk_sigma, segment=self._segment)
                        backend.add_scaled_odometry(p0, k, d_odo, cov, segment=self._segment)
                    else:
                        backend.add_odometry(p0, k, d_odo, cov)
                else:
                    backend.add_between(p0, k, inc, steps * np.diag(np.square(cfg.prediction.cv_sigma_xyt)))
                if self._doppler is not None:
                    if cfg.use_doppler or slipped:
                        self._add_velocity(p0, k, step_v)
                    for scan_index in range(p0, k):  # fits a factor has used, or (slip gate only) never will
                        self._vel.pop(scan_index, None)
            if self.rail is not None:
                backend.add_rail_prior(k, self.rail)

        # ---- CSM
        match_world = match_cov_world = None
        prev = self._keys_xyt[-1] if f > 0 else None
        if scan is not None and f > 0:
            if cfg.frontend is FrontendKind.CSM_S2S:
                if self._prev_scan is not None:
                    result = match_scan_to_scan(self._prev_scan, scan, se2.between(prev, pred), self.matcher,
                                                cfg.matching.submap.table)
                    if self.wiring.add(backend, self._keys[-1], k, result):
                        match_world = se2.compose(prev, result.pose)
                        match_cov_world = tangent_to_world(result.covariance, float(match_world[2]))
            else:
                matcher = self.matcher
                if (self._split_matcher is not None
                        and self._n_detections < cfg.matching.member_split_below_detections * self.n_scans):
                    matcher = self._split_matcher  # a sparse scene so far (MatchingConfig)
                sm = self.submaps.reference
                if sm is not None:
                    scored = self._covered(scan, sm, pred) if cfg.matching.coverage_clip else scan
                    result = match_scan_to_submap(scored, sm, pred, matcher)
                    if self.wiring.add(backend, sm.anchor_index, k, result):
                        match_world = se2.compose(sm.anchor_pose, result.pose)
                        match_cov_world = tangent_to_world(result.covariance, float(match_world[2]))
                long_baselines = smoother and (not use_odo or cfg.matching.long_baseline_with_odometry)
                if long_baselines and cfg.matching.long_baseline_every > 0 and f % cfg.matching.long_baseline_every == 0:
                    for old in self.submaps.older_within(pred, cfg.matching.long_baseline_distance,
                                                         cfg.matching.long_baseline_count):
                        self.wiring.add(backend, old.anchor_index, k,
                                        match_scan_to_submap(scan, old, pred, matcher), self._long_robust)

        # ---- update
        frame = self._frame
        if smoother:
            backend.update()
            est = backend.pose(k)
            if use_odo and cfg.odometry.bias_model is OdometryBiasModel.SCALE_FACTOR:
                self._scale = backend.odometry_scale(self._segment)
            if f > 0:  # the filter tracks the smoother: it only supplies the velocity for the prediction
                kf.update_pose(se2.between(frame, est), np.diag([0.01**2, 0.01**2, 0.002**2]))
        else:
            if f > 0:
                if self.rail is not None:
                    kf.update_rail(self.rail)
                if match_world is not None:
                    J = np.eye(3)
                    J[:2, :2] = se2.rotation(-frame[2])
                    kf.update_pose(se2.between(frame, match_world), J @ match_cov_world @ J.T)
            est = se2.compose(frame, kf.pose)
        self._keys.append(k)
        self._keys_xyt.append(est)
        self._key_segment.append(self._segment)
        if not use_odo and f > 0:
            self._travel += float(np.hypot(*(est[:2] - prev[:2])))
        if self.loops is not None:
            self.loops.record_travel(k, self._travel)
            if scan is not None and self.loops.query(backend, k, scan.points_xy):
                est = backend.pose(k)
                self._keys_xyt[-1] = est
        self.submaps.add(k, scan, est)
        if self.submaps.ready:
            sm = self.submaps.finish(backend.pose if smoother else self._key_pose)
            if self.loops is not None:
                self.loops.add_submap(sm, k)
        self._prev_scan = scan
        self._key_cov = self._covariance(k, est)
        if smoother and cfg.window.enabled:
            self._retire(k)
        return k

    def _covered(self, scan: Scan, sm, pred: np.ndarray) -> Scan:
        """``scan`` with weight 0 on the points outside the field of view of any member keyframe of submap ``sm``
        (``MatchingConfig.coverage_clip``; with ``coverage_any_member``: outside the view of every member): each
        robot-frame point placed at the predicted world pose ``pred (3,)`` and tested against every member's view
        (``sm.scan_poses`` in the anchor frame; :meth:`_robot_points_in_view`), its |azimuth| widened by
        ``coverage_margin_deg`` first. The scan itself (what enters
        the next submap) is not changed; with fewer than ``matching.min_points`` points left the unclipped scan is
        matched."""
        in_anchor = se2.transform_points(se2.between(sm.anchor_pose, pred), scan.points_xy)
        any_member = self.config.matching.coverage_any_member
        keep = np.full(len(in_anchor), not any_member)
        margin = math.radians(self.config.matching.coverage_margin_deg)
        for member in sm.scan_poses:  # a handful of members; each test is vectorised over the points
            seen = self._robot_points_in_view(se2.transform_points(se2.inverse(member), in_anchor), margin)
            keep = keep | seen if any_member else keep & seen
        w = np.where(keep, scan.weights, 0.0)
        if np.count_nonzero(w > 0) < max(self.config.matching.min_points, 2):
            return scan
        return replace(scan, weights=w)

    def _retire(self, k: int) -> None:
        """Fixed lag (:class:`WindowConfig`): every ``every_m`` metres of path, marginalise the keyframes more than
        ``length_m`` behind keyframe ``k`` (just added and updated)."""
        win = self.config.window
        self._live.append((k, self._travel))
        if self._travel - self._window_checked < win.every_m:
            return
        self._window_checked = self._travel
        horizon = self._travel - win.length_m
        n = 0
        while n < len(self._live) - 1 and self._live[n][1] < horizon:
            n += 1
        if n:
            self.backend.marginalize([key for key, _ in self._live[:n]])
            del self._live[:n]

    def _key_pose(self, key: int) -> np.ndarray:
        return self._keys_xyt[key // self.config.scans_per_frame]  # keys are f · scans_per_frame

    def _covariance(self, k: int, est: np.ndarray) -> np.ndarray:
        if self.backend is not None:
            return self.backend.marginal_covariance(k)
        # the filter's [x, y, θ] covariance (track frame) -> world axes -> body frame of the estimate
        J = np.eye(3)
        J[:2, :2] = se2.rotation(float(est[2]) - float(self._frame[2])).T
        return J @ self._kf.pose_covariance @ J.T

    def _doppler_step(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Mean robot-frame velocity ``(2,)`` and its covariance ``(2,2)`` over the scans ``i..j`` from their
        Doppler fits (None when no scan has one): the frames are short and straight, so the displacement is the
        trapezoid integral of the velocities. The end scans weigh half, so a scan shared by two consecutive steps
        counts once in total; the covariance is that of the weighted mean of independent fits (times
        ``velocity_inflation``)."""
        fits = [self._vel[s] for s in range(i, j + 1)]
        v = np.array([f[0] for f in fits])
        c = np.array([f[1] for f in fits])
        ok = np.isfinite(v[:, 0])
        if not ok.any():
            return None
        w = np.ones(len(v))
        w[[0, -1]] = 0.5
        w = np.where(ok, w, 0.0)
        w /= w.sum()
        cov = np.einsum("k,kab->ab", w[ok] ** 2, c[ok]) * self.config.velocity_inflation + np.eye(2) * 1e-8
        return w[ok] @ v[ok], cov

    def _add_velocity(self, i: int, j: int, step: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """One velocity factor ``i -> j`` from the scans' Doppler fits in ``i..j``: ``step``, the slip gate's
        :meth:`_doppler_step` of the same scans, or computed here."""
        step = step if step is not None else self._doppler_step(i, j)
        if step is not None:
            self.backend.add_velocity(i, j, step[0], step[1], float(self._stamps[j] - self._stamps[i]))

    def _slips(self, d_odo: np.ndarray, v: np.ndarray, v_cov: np.ndarray, dt: float) -> bool:
        """:class:`SlipGateConfig`'s test of one keyframe step: the scaled encoder increment ``d_odo (3,)`` (raw)
        against the Doppler displacement ``v (2,) · dt`` (covariance ``v_cov (2,2) · dt²``)."""
        cfg = self.config.odometry
        gate = cfg.slip
        enc = self._scale * float(d_odo[0])
        dop = float(v[0]) * dt
        var = (self._scale**2 * _odometry_covariance(d_odo, cfg)[0, 0] + float(v_cov[0, 0]) * dt**2
               + (gate.relative_sigma * dop) ** 2)
        return (enc - dop) ** 2 > gate.gate_sigmas**2 * var

    def _match_slip(self, scan: Scan | None, pred: np.ndarray, d_odo: np.ndarray) -> float | None:
        """:class:`SlipGateConfig`'s test without Doppler: the keyframe's ``scan`` matched against the reference submap
        in the widened window around the encoder's prediction ``pred (3,)``; the match's along-track offset (m, robot
        frame of ``pred``, > 0) when the gate rejects the encoder step ``d_odo (3,)`` (raw), else None."""
        cfg = self.config
        sm = self.submaps.reference
        if scan is None or sm is None or cfg.frontend is FrontendKind.CSM_S2S:
            return None
        result = match_scan_to_submap(scan, sm, pred, self._slip_matcher)
        if not accept_match(result, cfg.matching.min_mean_score) or result.degenerate[0]:
            return None
        shift = float(se2.between(se2.between(sm.anchor_pose, pred), result.pose)[0])
        var = float(result.covariance[0, 0]) + self._scale**2 * _odometry_covariance(d_odo, cfg.odometry)[0, 0]
        return shift if shift > 0 and shift**2 > cfg.odometry.slip.match_gate_sigmas**2 * var else None

    # ------------------------------------------------------------------ answers
    def _scan_pose(self, s: int) -> np.ndarray:
        """Current estimate of scan ``s``: its keyframe (the last one at or before it, or the start) composed
        with the scaled odometry / constant velocity since that keyframe."""
        n_keys = len(self._keys)
        if n_keys and self._keys._a[n_keys - 1] <= s:
            base, b = self._keys_xyt._a[n_keys - 1], int(self._keys._a[n_keys - 1])
        else:
            base, b = self._start, 0
        if self.uses_odometry:
            if not 0 <= s < len(self._odo):
                raise IndexError(f"scan {s} has no odometry")
            # a⁻¹ ⊕ b of the two odometry poses (math.cos/sin, as _compose1), its translation times the scale, on
            # Python floats (one call per scan)
            (ax, ay, at), (bx, by, bt) = self._odo._a[b].tolist(), self._odo._a[s].tolist()
            c, sn = math.cos(at), math.sin(at)
            dx, dy = bx - ax, by - ay
            d = ((c * dx + sn * dy) * self._scale, (-sn * dx + c * dy) * self._scale, wrap_scalar(bt - at))
        else:
            d = np.array([self._kf.velocity * (self._stamps[s] - self._stamps[b]), 0.0, 0.0])
        return _compose1(base, d)

    def predict_pose(self, stamp: float, odometry_xyt=None) -> np.ndarray:
        """Predicted robot pose ``(3,)`` of a scan not yet added (at ``stamp``, with its odometry): the last
        keyframe's estimate composed with the scaled odometry / constant velocity since it. No side effects."""
        odo = None if odometry_xyt is None else np.asarray(odometry_xyt, dtype=float).reshape(3)
        if self.n_scans == 0:
            if self.rail_given is not None and not (odo is not None and self.config.use_odometry):
                return np.array([*self.rail_given.point_xy, self.rail_given.direction])
            return odo.copy() if odo is not None else np.zeros(3)
        base, b = (self._keys_xyt[-1], self._keys[-1]) if self._keys else (self._start, 0)
        if self.uses_odometry and odo is not None:
            d = se2.between(self._odo[b], odo)
            d[:2] *= self._scale
        else:
            d = np.array([self._kf.velocity * (float(stamp) - self._stamps[b]), 0.0, 0.0])
        return se2.compose(base, d)

    def trajectory(self) -> Trajectory:
        """The per-scan trajectory so far (world = odometry frame), from the current keyframe estimates; scans
        after the last keyframe are predicted from it. No side effects."""
        if self._finished is not None:
            return self._finished.trajectory
        stamps = self._stamps.array()
        if self.config.frontend is FrontendKind.ODOMETRY:
            return Trajectory(stamps, self._odo.array())
        poses = np.zeros((self.n_scans, 3))
        last = 0
        if self._keys:
            keys = np.asarray(self._keys, dtype=int)
            keys_xyt = self._current_keys()
            last = int(keys[-1])
            poses[: last + 1] = interpolate_scans(stamps[: last + 1], keys, keys_xyt, self._odo_array(last + 1),
                                                  self._frame_scales())
        for s in range(last, self.n_scans):
            poses[s] = self._scan_pose(s)
        return Trajectory(stamps, poses)

    def _current_keys(self) -> np.ndarray:
        """Keyframe estimates ``(n_keys,3)`` in key order: the smoother's current estimate, or the filter's."""
        if self.backend is not None:
            est = self.backend.estimate()
            return est[np.argsort(self.backend.indices)]
        return np.asarray(self._keys_xyt).reshape(-1, 3)

    def _frame_scales(self) -> np.ndarray | float:
        """Odometry scale of each keyframe's frame ``(n_keys,)``: the current estimate of the scale segment of the
        odometry factor from it to the next keyframe (the newest segment for the last frame); a float when the
        scale is not estimated."""
        if self.backend is None or self.backend.n_scale_segments == 0:
            return self._scale
        scales = self.backend.odometry_scales()
        return scales[np.append(np.asarray(self._key_segment[1:], dtype=int), self._segment)]

    def _odo_array(self, n: int) -> np.ndarray | None:
        return self._odo.array()[:n] if self.uses_odometry else None

    def map(self, config: MapConfig | None = None):
        """The current map: ``(GridSpec, normalised hits (H,W), LogOddsGrid)`` of the weighted detections along
        :meth:`trajectory` (:func:`detection_maps`; numpy/grid types only). No side effects."""
        if self._points is None:
            raise InputError("map(): this object was made with keep_map=False (build the map from the log)")
        traj = self.trajectory()
        if len(traj) == 0:
            raise InputError("map(): no scans yet")
        scan = np.repeat(np.arange(self.n_scans), self._scan_sizes.array())
        return detection_maps(traj.poses_xyt, scan, self._points.array(), self.mount_xyt, self._weights_array(),
                              config or self.config.map)

    def _weights_array(self) -> np.ndarray:
        """``(M,)`` the weight of every detection so far (a read-only view of ones while all are 1)."""
        if self._weights is None:
            return np.broadcast_to(1.0, (self._n_detections,))
        return self._weights.array()

    def finish(self) -> TunnelRunResult:
        """Process the last (partial) keyframe and return the run (the per-scan trajectory interpolated from the
        final keyframe estimates). Call once; afterwards :meth:`trajectory` returns the final trajectory."""
        if self._finished is not None:
            return self._finished
        cfg = self.config
        if self.n_scans < 2:
            raise InputError(f"the run has {self.n_scans} scan(s); it needs at least 2")
        weights = self._weights_array()
        classes = _all_true(len(weights))
        stamps = self._stamps.array()
        per_scan = np.zeros(self.n_scans)
        if cfg.frontend is FrontendKind.ODOMETRY:
            traj = Trajectory(stamps, self._odo.array())
            self._finished = TunnelRunResult(cfg.frontend, traj, weights, classes, 0, 0, 0, 1.0, 0.0, per_scan)
            return self._finished
        if self._buffer:
            self._process_frame()
        keys = np.asarray(self._keys, dtype=int)
        keys_xyt = self._current_keys()
        poses = interpolate_scans(stamps, keys, keys_xyt, self._odo_array(self.n_scans), self._frame_scales())
        w = self.wiring
        self._finished = TunnelRunResult(
            frontend=cfg.frontend, trajectory=Trajectory(stamps, poses), weights=weights, classes=classes,
            n_matches=w.n_matches, n_rejected=w.n_rejected, n_degenerate=w.n_degenerate,
            odometry_scale=float(self._scale), total_s=0.0, per_scan_s=per_scan, backend=self.backend,
            loop_closure=self.loops.stats if self.loops is not None else {},
            slip_keys=self._slip_keys.array(),
        )
        return self._finished


def _all_true(n: int) -> np.ndarray:
    """``(n,)`` read-only object array of the class ``"true"``: a view of one element (``np.full(n, "true",
    dtype=object)`` makes a str per element, 61 B per detection, 66 MB on a 2 km run; one shared str still 8 B)."""
    return np.broadcast_to(np.array(["true"], dtype=object), (n,))


def interpolate_scans(stamps: np.ndarray, starts: np.ndarray, keys_xyt: np.ndarray, odo: np.ndarray | None,
                      scale: float | np.ndarray) -> np.ndarray:
    """Per-scan poses ``(n_scans,3)`` from the keyframe estimates ``keys_xyt`` (keyframe ``f`` = scans
    ``starts[f]..starts[f+1]-1``): each scan is its keyframe composed with the odometry scaled by ``scale``
    (one number, or one per keyframe ``(n_keys,)``) (or, without
    odometry, a constant velocity), and the mismatch at the next keyframe is spread linearly in time over the
    frame."""
    n = len(stamps)
    out = np.zeros((n, 3))
    ends = np.append(starts[1:], n)
    scales = np.broadcast_to(np.asarray(scale, dtype=float), (len(starts),))
    for f, (s0, s1) in enumerate(zip(starts, ends)):
        nxt = f + 1 < len(starts)
        if odo is not None:
            m = s1 + int(nxt) - s0
            rel = se2.between(np.broadcast_to(odo[s0], (m, 3)), odo[s0 : s1 + int(nxt)])
            rel[:, :2] *= scales[f]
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


# ---------------------------------------------------------------------- maps
def detection_points_world(robot_poses_xyt: np.ndarray, scan: np.ndarray, points_sensor_xy: np.ndarray,
                     mount_xyt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points ``(M,2)`` of detections (``scan (M,)`` index into ``robot_poses_xyt (n_scans,3)``,
    ``points_sensor_xy (M,2)``) and the world sensor position ``(M,2)`` each was seen from."""
    return _points_world(_sensor_poses(robot_poses_xyt, mount_xyt), scan, points_sensor_xy)


def _sensor_poses(robot_poses_xyt: np.ndarray, mount_xyt: np.ndarray) -> np.ndarray:
    return se2.compose(robot_poses_xyt, np.broadcast_to(np.asarray(mount_xyt, float), (len(robot_poses_xyt), 3)))


def _points_world(sensor_xyt: np.ndarray, scan: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = sensor_xyt[scan]
    c, si = np.cos(s[:, 2]), np.sin(s[:, 2])
    world = np.column_stack([s[:, 0] + c * pts[:, 0] - si * pts[:, 1], s[:, 1] + si * pts[:, 0] + c * pts[:, 1]])
    return world, s[:, :2]


def detection_maps(robot_poses_xyt: np.ndarray, scan: np.ndarray, points_sensor_xy: np.ndarray,
                   mount_xyt: np.ndarray, weights: np.ndarray, cfg: MapConfig):
    """The normalised hit-count grid and the log-odds grid of the weighted detections along the poses:
    ``(GridSpec, hits (H,W), LogOddsGrid)``: free space along each ray (sampled every cell, stopping one cell
    before the hit, at most ``cfg.max_ray``), then the hits, each detection weighted (weight 0: left out)."""
    from fgslam.grid import normalised_hits

    rays = _ray_map(robot_poses_xyt, lambda: iter([(scan, points_sensor_xy, weights)]), mount_xyt, cfg)
    counts, grid = rays.logodds_grid()
    return rays.spec, normalised_hits(counts), grid


def detection_map_images(robot_poses_xyt: np.ndarray, chunks, mount_xyt: np.ndarray, cfg: MapConfig):
    """The map outputs (:class:`fgslam.grid.MapImages`) of :func:`detection_maps` on the detections given in
    chunks: ``chunks()`` returns a new iterator, in detection order, of ``(scan (m,), points_sensor_xy (m,2),
    weights (m,))`` (it is called twice: the grid's extent, then the rays). The same pixels as the images made
    from :func:`detection_maps` on every detection at once, in memory bounded by the map's cells (about 7 bytes
    per cell with unit weights, 28 otherwise) plus one chunk: no whole-run world points, no float grid of the
    whole map."""
    return _ray_map(robot_poses_xyt, chunks, mount_xyt, cfg).images()


def write_detection_map_pgms(robot_poses_xyt: np.ndarray, chunks, mount_xyt: np.ndarray, cfg: MapConfig,
                             map_pgm, hits_pgm):
    """:func:`detection_map_images` with its ``occupancy`` and ``hits`` written straight to ``map_pgm`` /
    ``hits_pgm`` block by block (:meth:`fgslam.grid.RayMap.write_images`: the bytes of
    :func:`fgslam.grid.write_map_server`), 2 bytes per cell less at the peak. Returns ``(spec, grey)``."""
    rays = _ray_map(robot_poses_xyt, chunks, mount_xyt, cfg)
    return rays.spec, rays.write_images(map_pgm, hits_pgm)


def _ray_map(robot_poses_xyt, chunks, mount_xyt, cfg: MapConfig):
    from fgslam.grid import GridSpec, RayMap, finite_bounds, merge_bounds

    poses = np.asarray(robot_poses_xyt, dtype=float).reshape(-1, 3)
    sensor = _sensor_poses(poses, mount_xyt)
    bounds = finite_bounds(poses[:, :2])
    for scan, pts, w in chunks():  # the extent: every kept detection and the robot's positions
        keep = np.asarray(w) > 0
        bounds = merge_bounds(bounds, finite_bounds(_points_world(sensor, scan[keep], pts[keep])[0]))
    spec = GridSpec.around_bounds(*bounds, cfg.resolution, cfg.margin)
    rays = RayMap(spec, cfg.miss, cfg.hit, cfg.max_ray)
    for scan, pts, w in chunks():
        keep = np.asarray(w) > 0
        world, origin = _points_world(sensor, scan[keep], pts[keep])
        rays.add(origin, world, np.asarray(w, dtype=float)[keep])
    return rays


# ---------------------------------------------------------------------- replay of a recorded log
def replay_log(log, config: TunnelSlamConfig, weights: np.ndarray | None = None, classes: np.ndarray | None = None,
               doppler: DopplerConfig | None = None, progress: bool = False) -> TunnelRunResult:
    """Feed every scan of a :class:`fgslam.io.radarlog.RadarLog` (or a :class:`~fgslam.io.radarlog.RadarLogFile`:
    its detections read from disk as the replay goes) to a new :class:`TunnelRadarSlam`, in order, and
    finish it: the offline runs (drivers, the multipath revision loop, tests) are exactly this replay.

    ``weights (M,)`` (0..1) and ``classes (M,)`` per detection of the log; ``per_scan_s`` of the result is the
    wall time of each ``add_scan`` call (the call that completes a keyframe carries its cost; ``finish`` is added
    to the last scan) and ``total_s`` the whole replay."""
    import time

    if log.n_scans < 2:
        raise InputError(f"the log has {log.n_scans} scan(s); the pipeline needs at least 2", path=log.source)
    if config.frontend is FrontendKind.ODOMETRY and log.odometry is None:
        raise InputError("front-end 'odometry' needs odometry.tum in the log", path=log.source)
    m = log.n_detections
    if weights is None:
        w_all = np.broadcast_to(1.0, (m,))  # a view: no 8 B per detection
    else:
        w_all = np.asarray(weights, dtype=float).reshape(-1)
        if w_all.shape != (m,) or np.any(~np.isfinite(w_all)) or np.any((w_all < 0) | (w_all > 1)):
            raise InputError(f"weights must be {m} numbers in [0, 1]", path=log.source)
    cls = _all_true(m) if classes is None else np.asarray(classes, dtype=object).reshape(-1)
    if cls.shape != (m,):
        raise InputError(f"classes must have {m} entries, got {cls.shape}", path=log.source)
    sensor = RadarSensorModel.from_meta(log.sensor, source=log.source)
    t0 = time.perf_counter()
    slam = TunnelRadarSlam(config, sensor, log.mount_xyt, rail=log.rail, doppler=doppler, keep_map=False)
    odo = log.odometry.poses_xyt if log.odometry is not None else None
    stamps = log.scan_stamps
    starts = log.scan_starts
    per_scan = np.zeros(log.n_scans)
    scans = range(log.n_scans)
    if progress:
        from tqdm import tqdm

        scans = tqdm(scans, total=log.n_scans, desc=config.frontend.value, unit="scan", leave=False)
    for k, (r, az, q, d) in zip(scans, log.scan_detections()):
        a, b = int(starts[k]), int(starts[k + 1])
        ts = time.perf_counter()
        slam.add_scan(stamps[k], r, az, q, d, odo[k] if odo is not None else None, w_all[a:b])
        per_scan[k] = time.perf_counter() - ts
    ts = time.perf_counter()
    res = slam.finish()
    per_scan[-1] += time.perf_counter() - ts
    return replace(res, classes=cls, per_scan_s=per_scan, total_s=time.perf_counter() - t0)
