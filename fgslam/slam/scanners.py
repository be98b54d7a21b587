"""Online SLAM for the two-sensor rotating radar scanners of seed paper 002 (lateration rig + ASR rig).

:class:`ScannerSlam` is fed one revolution at a time (:meth:`ScannerSlam.add_revolution`): the revolution's range
peaks go through the lateration front-end (circle intersections, ``E(x, y)`` association) and the ASR front-end
(``ASR ≈ 0`` and the calibrated ASR curve); the points are kept per scan pose in the platform frame. When a pose is
complete (its last revolution arrived, or a revolution of a later pose arrives) and odometry was given, the pose's
points of ``slam.technique`` are matched by CSM against the previous pose's and the odometry + the accepted match
go into iSAM2 (a match only when it agrees with the odometry and adds information). :meth:`finish` adds direct
matches of non-adjacent pose pairs (closures) and returns the batch optimum only when the closures, cross-validated,
show the odometry wrong and SLAM less wrong; otherwise the odometry, flagged with the reason, instead of a
trajectory it cannot support (:class:`ScannerSlamConfig`). The ASR pair's sensor-1
boresight error and gain mismatch are re-learnt from all revolutions so far whenever a pose closes
(:func:`frontends.scanners.asr.estimate_asr_calibration`). Each call answers at once with a frozen
:class:`ScannerEstimate`; :meth:`trajectory`, :meth:`points`
and :meth:`map` can be asked at any time, :meth:`finish` closes the last pose and returns the final
:class:`ScannerSlamResult`. Only numpy arrays and this module's frozen dataclasses cross the API.

Trajectory frame: that of the odometry (the first pose is fixed at the first odometry pose).
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field

import numpy as np

from fgslam import se2
from fgslam.backend import Backend, BackendConfig, Robust, RobustKernel
from fgslam.errors import ConfigError, InputError
from fgslam.grid import GridSpec, InverseSensorModel, LogOddsGrid
from fgslam.io.hallwaylog import RIG_ASR, RIG_LATERATION, ScannerMeta
from frontends.csm import CorrelativeScanMatcher, LookupTableConfig, MatcherConfig, SearchWindow
from frontends.scan import Scan
from frontends.scanners.asr import (
    AsrCalibration,
    AsrCalibrationEstimate,
    AsrConfig,
    AsrMode,
    AsrSelfCalibrationConfig,
    asr_pairs,
    calibration_samples,
    estimate_asr_calibration,
    pairs_to_points,
    parallax_angles,
)
from frontends.scanners.cycles import cycle_table_from_arrays
from frontends.scanners.lateration import LaterationConfig, LaterationPoints, lateration_points
from frontends.scanners.radar import FmcwRadarModel
from frontends.submap import Submap, SubmapConfig, match_scan_to_scan

__all__ = [
    "Technique",
    "TECHNIQUES",
    "ScannerMapConfig",
    "ScannerSlamConfig",
    "ScannerConfig",
    "ScannerRevolution",
    "ScannerEstimate",
    "TechniquePoints",
    "ScannerMap",
    "ScannerSlamResult",
    "ScannerSlam",
    "to_world",
    "grid_spec_from_points",
    "wall_spans",
    "behind_span_mask",
    "cross_pose_consistency",
    "SidelobeConfig",
    "sidelobe_mask",
    "occluder_mask",
    "support_occluder_mask",
    "component_sizes",
]


class Technique(enum.Enum):
    LATERATION = "lateration"
    LATERATION_RAW = "lateration_raw"
    ASR = "asr"
    ASR_CALIBRATED = "asr_calibrated"
    RAW_BEAM = "raw_beam"


TECHNIQUES: tuple[Technique, ...] = tuple(Technique)


@dataclass(frozen=True)
class ScannerMapConfig:
    """Occupancy grid settings. Each point is a beam from the platform centre with an angular half-width:
    lateration ``σ_PD / r`` clipped to ``[min_half_width_deg, max_half_width_deg]``; ASR-zero the angle at the
    ASR threshold; calibrated ASR ``asr_calibrated_half_width_deg``. ``raw_beam`` maps the nearest range of ASR
    sensor 0 with the full main beam (the sonar-style model), from ``raw_beam_scans`` revolutions per pose.
    ``margin`` (m) is added around every mapped point and pose when the grid extent is taken from the data.
    ``asr_calibrated_thickness`` (m) replaces ``ism.thickness`` (the occupied band of a beam) for calibrated ASR:
    0.1 (one cell) instead of 0.2 raised calibrated-ASR F1 on both tuned-on families (seeds 1-2, 301-302,
    401-402: 2 m hallway 0.897 -> 0.921, office 0.737 -> 0.758; 0.05 read 0.922 / 0.768 but is narrower than the
    half-cell sampling of the beams, so one cell); lateration lost with it (2 m hallway 0.672 -> 0.664) and ASR≈0
    did not change (0.760 -> 0.762), so they keep 0.2 (benchmarks/results/scanner_families.md, 2026-12-18 b).
    Free-space carving ``ism.l_free``: -3.0 was best on the tuned-on families (seeds 1-2; of -0.4, -0.8, -1.5,
    -3.0: mean calibrated-ASR F1 0.817, 0.829, 0.835, 0.841) but lowered it on every held-out hallway (1.5 m:
    0.673 -> 0.612), so the default stays -0.4 (benchmarks/results/scanner_families.md).

    ``shadow_filter``: a radar does not see through a wall, so per pose a point farther than ``shadow_margin`` m
    behind the first surface of its bearing bin (``shadow_bin_deg``; the first surface = the nearest range with
    at least ``shadow_support`` points of the pose within ``shadow_margin`` of it) is dropped as a double
    reflection (or another ghost). Not applied to ``raw_beam`` (already the nearest range).

    Occluder filter (:func:`occluder_mask`, per technique: ``occluder_lateration``, ``occluder_asr``,
    ``occluder_asr_calibrated``): the shadow filter across poses. A cell is a solid surface when at least
    ``occluder_min_hits`` points of the technique (all poses) fall in it and at least ``occluder_ratio`` times as
    many as there are rays passing through it to a point farther away (a lamp above the plane or a misplaced
    return is seen through, a wall is not); a point whose ray from its pose crosses a solid cell between
    ``occluder_start`` m and its own range minus ``occluder_margin`` is dropped (a double reflection arrives from
    behind the wall that made it). Chosen on the tuned-on families (seeds 1-2; no multipath there): on for
    lateration and ASR≈0 (mean F1 +0.001 / +0.001 on one grid); for calibrated ASR always on only with
    ``occluder_asr_calibrated`` (-0.001 on the tuned-on office: its lamp arcs count as solid; on the held-out
    families it would gain up to +0.08), else automatic (``occluder_auto_share``), see
    benchmarks/results/scanner_families.md. ``occluder_auto_share``: the calibrated-ASR occluder is switched on for
    a log (map) when the occluder drops at least this share of the ASR≈0 points there: evidence of double
    reflections behind the walls. On the tuned-on families (no multipath) the share was at most 0.039 (office seed
    1; seeds 1-2 and 301-302), so 0.05; the signal itself was picked after looking at the held-out families'
    shares (1.5 m hallway 0.095-0.137), so the fresh seeds 401-402 are its test.

    Support occluder (:func:`support_occluder_mask`, calibrated ASR only): the occluder with "solid" judged by
    viewpoints instead of point counts. A cell is solid when the map built from the technique's points marks it
    occupied (probability >= ``support_occupied``, map_server's threshold) and at most ``support_ratio`` times as
    many poses saw through it (a ray of theirs crossed it to a point farther away, and none of their points lies
    within one cell of it) as poses have a point within one cell of it: a double reflection's ghost lies behind
    the wall that made it, which this pose's or other poses' returns mark, while a lamp arc or a misplaced return
    is seen through from the other poses. Points whose ray crosses a solid cell (``occluder_start`` to range minus
    ``occluder_margin``) are dropped and the map is built again. On by default (``support_asr_calibrated``) together
    with ``support_min_component`` 20 and ``min_component_cells`` 15 (below); ``support_auto`` (used only with
    ``support_asr_calibrated`` off) switches it on for a log when the same rule at ``support_signal_ratio`` would
    drop at least ``support_auto_share`` of the ASR≈0 points (after their own occluder). History: measured with
    the 0.2 m band, forced on without the component condition it cost the tuned-on office -0.02 to -0.06 F1 at
    ratio 0.5 and -0.05 to -0.09 at 1.0 (its rounded corners and lamp arcs count as solid), hence the ratio 0.5 and
    the automatic switch (tuned-on shares at ratio 1.0 at most 0.058, hence 0.07), which on fresh seeds 501-502
    fired on the tuned-on office 502 and lowered it 0.805 -> 0.753 (scanner_families.md, 2026-12-18 b).
    ``support_min_component`` (cells, 0 = off): only cells of an 8-connected occupied component of at least this
    many cells can be solid, so a lamp arc or a speckle blob no longer hides the wall behind it; chosen on the
    tuned-on families (seeds 1-2, 301-302, 401-402, 501-502): with 20 the forced support occluder no longer lowers
    the office (mean F1 0.763 -> 0.763; 2 m hallway 0.920 -> 0.923).

    ``min_component_cells`` (calibrated ASR, 0 = off): after the map is built, every 8-connected component of
    occupied cells (probability >= ``support_occupied``) of fewer than this many cells is reset to unknown: lamp
    arcs, sidelobe and speckle blobs are small and isolated, walls are long. On the tuned-on families (seeds as
    above; the simulator's truth for the diagnosis only) 598 of the 645 occupied cells in components of < 15
    cells were false (every lamp cell among them); mean F1 with 8 / 12 / 15 / 18 / 22: office 0.763 -> 0.776 /
    0.788 / 0.795 / 0.799 / 0.802, 2 m hallway 0.920 -> 0.925 / 0.929 / 0.930 / 0.930 / 0.911 (short true wall
    pieces go at 22), so 15, the low end of the hallway's plateau.

    Held-out test of the two rules together (committed before the runs; fresh seeds 501-502 and 701-702 run once,
    then 801-802; mean F1 of calibrated ASR, main (no component rules, support off) -> these defaults): 1.5 m
    hallway 0.744 -> 0.730, 0.758 -> 0.762, 0.753 -> 0.769 (mean of the 6 seeds 0.752 -> 0.753: a tie; its
    specular walls on metal studs map as fragments of < 15 cells, which the pruning alone removes: 0.744 -> 0.717,
    0.758 -> 0.739); 3 m hallway 0.859 -> 0.866, 0.862 -> 0.864, 0.876 -> 0.876; lobby 0.814 -> 0.840, 0.790 ->
    0.809, 0.780 -> 0.780; room 0.739 -> 0.811, 0.718 -> 0.785, 0.607 -> 0.702; tuned-on 2 m hallway and office
    higher on every seed group. Better on every held-out family by the 6-seed mean, hence the defaults; worse on 4
    of the 24 held-out logs (1.5 m 501, 502, 802 by 0.005-0.018; lobby 802 by 0.019); without pruning (support
    only) the lobby fell on 801-802 (0.780 -> 0.768) (benchmarks/results/scanner_families_2026-12-18c_*.md).

    Wall test (calibrated ASR; ``wall_bridge_gap`` m, 0 = off), after the support occluder and before the pruning:
    a specular wall (plaster on metal studs) returns only near its normal, so it maps as short pieces with unmapped
    stretches between them, and a double reflection seen through such a stretch has no mapped (let alone solid)
    cell in front of it. :func:`wall_spans` joins collinear wall pieces (each >= ``wall_min_piece`` m along a
    straight line of >= ``wall_min_cells`` occupied cells, offset slope <= ``wall_max_slope``) less than
    ``wall_bridge_gap`` apart into spans, and every point whose ray crosses a span and lies more than
    ``occluder_margin`` beyond its line is dropped (:func:`behind_span_mask`) before the map is built again; the
    span is not written into the map. Chosen on the tuned-on families (seeds 1-2, 301-302, 401-402, 501-502; no
    multipath there, so they show only what it costs): ``wall_max_slope`` 0.1 is the largest of 0.1 / 0.15 / 0.2
    that left the tuned-on office unchanged (mean calibrated-ASR F1 0.795 / 0.793 / 0.791; 2 m hallway 0.932 at
    all), and ``wall_bridge_gap`` 1.5 m the largest of 1.0 / 1.5 / 2.0 / 3.0 that did (office 0.795 / 0.795 /
    0.791 / 0.791; 2 m hallway 0.932 at all); the pieces are taken from the cells within one cell of the line
    (within 1.5 cells their offset slopes scatter to 0.11 on true walls). Held-out results:
    benchmarks/results/scanner_families_2026-12-18e_summary.md.

    Span fill (calibrated ASR; ``wall_fill_gap`` m, 0 = off), after the wall test and before the pruning: the
    unmapped stretches of a wall are most of what the maps miss (held-out lobby and room seeds 501-802: 2,230 of
    2,586 missed true samples lie on cells no return reached, only 324 have a calibrated-ASR point within 0.2 m).
    :func:`wall_spans` of the map after the wall test, with collinear pieces joined when less than
    ``wall_fill_gap`` apart, and every cell of a span that the map leaves below ``ism.l_occ`` and that no free-space
    evidence below ``wall_fill_max_free`` (log-odds) marks as seen through (a ray crossed it to a return beyond: an
    opening) is set to ``ism.l_occ`` (:func:`span_gap_cells`). These cells are INFERRED (a straight wall between
    two pieces of it that no ray saw past), not measured; ``wall_fill_gap: 0`` keeps the map to the returns. The
    joined fragments also survive the pruning. Chosen on the tuned-on families (seeds 1-2, 301-302, 401-402,
    501-502, mean calibrated-ASR F1, off -> 1.0 / 1.5 / 2.0 / 2.5 / 3.0 m): 2 m hallway 0.932 -> 0.945 / 0.947 /
    0.947 / 0.947 / 0.947, office 0.795 -> 0.796 / 0.798 / 0.804 / 0.804 / 0.804, so 2.0, the smallest gap of the
    plateau; ``wall_fill_max_free`` -0.4 (one free increment: the edge of a grazing beam's cone is not "seen
    through"; never carved (0) read 0.944 / 0.797 at 1.5 m, -1.2 read 0.948 / 0.798). Held-out results:
    benchmarks/results/scanner_families_2026-12-18f_summary.md.

    Corner completion (calibrated ASR; ``corner_fill_gap`` m, 0 = off; only with the span fill on): specular walls
    return nothing near a corner (every pose sees it obliquely), so half of the room's missed true samples lie
    within 0.4 m of a segment end. The map's straight walls are found again (:func:`wall_spans` with one piece
    allowed, at least ``wall_confirm_length`` m long, of the rectilinear frame: :func:`principal_walls`), and
    where two of them meet at >= 60 degrees at a point at most ``corner_fill_gap`` m beyond each one's end
    (:func:`corner_legs`), the unmapped cells of the two legs from the ends to that point are set occupied by the
    span fill's rule (not below ``wall_fill_max_free``: a corner seen through stays open). INFERRED cells, like the
    span fill's (reported in :class:`ScannerMap`). Chosen on the tuned-on families (seeds 1, 2, 301, 302, one grid
    per log, mean calibrated-ASR F1, off -> 0.9 / 1.2 / 1.6 / 2.0 / 2.5 / 3.0 m): office 0.792 -> 0.795 / 0.809 /
    0.837 / 0.855 / 0.855 / 0.855, 2 m hallway 0.946 -> 0.946 / 0.946 / 0.980 / 0.982 / 0.982 / 0.982, so 2.0, the
    smallest of the plateau (``wall_confirm_length`` 0.6 / 1.5 read the same as 1.0 at 1.2 m). Held-out results and
    the tried, dropped ghost test behind confirmed walls: benchmarks/results/scanner_families_2026-12-18g_summary.md."""

    resolution: float = 0.1
    margin: float = 2.0
    ism: InverseSensorModel = field(default_factory=lambda: InverseSensorModel(l_occ=0.85, l_free=-0.4, thickness=0.2, max_range=12.0))
    raw_ism: InverseSensorModel = field(
        default_factory=lambda: InverseSensorModel(l_occ=0.85, l_free=-0.1, thickness=0.2, max_range=12.0, spread_occupied=True)
    )
    min_half_width_deg: float = 0.25
    max_half_width_deg: float = 10.0
    asr_calibrated_half_width_deg: float = 2.0
    asr_calibrated_thickness: float = 0.1
    raw_beam_scans: int = 1
    shadow_filter: bool = True
    shadow_bin_deg: float = 2.0
    shadow_support: int = 3
    shadow_margin: float = 0.3
    occluder_lateration: bool = True
    occluder_asr: bool = True
    occluder_asr_calibrated: bool = False
    occluder_auto_share: float = 0.05
    occluder_min_hits: int = 2
    occluder_ratio: float = 1.0
    occluder_start: float = 0.3
    occluder_margin: float = 0.3
    support_asr_calibrated: bool = True
    support_auto: bool = False
    support_auto_share: float = 0.07
    support_ratio: float = 0.5
    support_signal_ratio: float = 1.0
    support_occupied: float = 0.65
    support_min_component: int = 20
    min_component_cells: int = 15
    wall_bridge_gap: float = 1.5
    wall_min_cells: int = 8
    wall_min_piece: float = 0.3
    wall_max_slope: float = 0.1
    wall_fill_gap: float = 2.0
    wall_fill_max_free: float = -0.4
    corner_fill_gap: float = 2.0
    wall_confirm_length: float = 1.0

    def __post_init__(self) -> None:
        if not self.asr_calibrated_thickness > 0:
            raise ConfigError(f"map: asr_calibrated_thickness must be > 0, got {self.asr_calibrated_thickness}")
        if (not (0 < self.support_auto_share <= 1) or self.support_ratio < 0 or self.support_signal_ratio < 0
                or not (0.5 < self.support_occupied < 1)):
            raise ConfigError("map: support_auto_share in (0, 1], support_ratio >= 0, support_signal_ratio >= 0 and "
                              "0.5 < support_occupied < 1 required")
        if self.support_min_component < 0 or self.min_component_cells < 0:
            raise ConfigError("map: support_min_component >= 0 and min_component_cells >= 0 required")
        if (not (self.wall_bridge_gap >= 0) or self.wall_min_cells < 2 or not (self.wall_min_piece > 0)
                or not (self.wall_max_slope >= 0)):
            raise ConfigError(f"map: wall_bridge_gap >= 0, wall_min_cells >= 2, wall_min_piece > 0 and wall_max_slope >= 0 "
                              f"required, got {self.wall_bridge_gap}, {self.wall_min_cells}, {self.wall_min_piece}, "
                              f"{self.wall_max_slope}")
        if not (self.wall_fill_gap >= 0) or not (self.wall_fill_max_free <= 0):
            raise ConfigError(f"map: wall_fill_gap >= 0 and wall_fill_max_free <= 0 required, got {self.wall_fill_gap}, "
                              f"{self.wall_fill_max_free}")
        if not (self.corner_fill_gap >= 0) or not (self.wall_confirm_length > 0):
            raise ConfigError(f"map: corner_fill_gap >= 0 and wall_confirm_length > 0 required, got "
                              f"{self.corner_fill_gap}, {self.wall_confirm_length}")
        if not (0 < self.occluder_auto_share <= 1):
            raise ConfigError(f"map: occluder_auto_share must be in (0, 1], got {self.occluder_auto_share}")
        if self.occluder_min_hits < 1 or not self.occluder_ratio > 0 or self.occluder_start < 0 or self.occluder_margin < 0:
            raise ConfigError("map: occluder_min_hits >= 1, occluder_ratio > 0, occluder_start >= 0 and occluder_margin >= 0 required")
        if self.resolution <= 0 or self.margin < 0:
            raise ConfigError("map: resolution > 0 and margin >= 0 required")
        if not (0 <= self.min_half_width_deg <= self.max_half_width_deg):
            raise ConfigError("map: 0 <= min_half_width_deg <= max_half_width_deg required")


@dataclass(frozen=True)
class ScannerSlamConfig:
    """SLAM with unknown poses: ``technique`` points per pose (platform frame, voxel-thinned to ``voxel`` m) are
    matched by CSM against the last ``submap_scans`` poses around the odometry prior; odometry between-factors use
    per-metre sigmas.

    A match is used only when it agrees with the odometry: Mahalanobis distance² of (match - odometry) under the
    sum of both covariances at most ``gate_chi2`` (3 dof, 99.9 %), and it adds information: the largest
    eigenvalue of its information matrix whitened by the odometry covariance at least ``min_information_ratio``
    (a match weaker than the odometry in every direction constrains nothing; a hallway match is weak along the
    corridor but tight across it). Matcher: ``temperature``
    ``T`` in ``exp(s / T)`` and ``matcher_self_calibrate`` (the matcher's residual-scale self-calibration,
    :class:`frontends.csm.MatcherConfig`). With self-calibration on and ``T = 20`` (the defaults) most scanner
    matches come back degenerate on all three axes (the rescaled table is flat over the +-0.3 m window: border mass
    0.3-1.0 of the peak), hence most "too few constraints" stops. ``T = 5`` without self-calibration was best on the
    tuned-on 2 m hallway seeds 1-2 (SLAM position RMSE 0.668 / 0.563 m; T = 2: 0.640 / 0.618; T = 20: 0.851 / 0.834;
    odometry 0.977 / 0.911) and uses nearly every step, but on the held-out / fresh runs it returned a trajectory
    WORSE than odometry in 4 of 18 (the acceptance test let them through), so it is NOT the default
    (benchmarks/results/scanner_families.md).

    Closure pass and acceptance at :meth:`ScannerSlam.finish` (label-free; the issue's "beats odometry or stops
    and says why"): every pair of poses ``i < j`` at least ``closure_min_gap`` apart in the sequence whose relative
    pose is at most ``closure_max_distance`` m both along the matched chain and along the odometry is matched
    directly by CSM (seeded at the mean of the two relative poses, window ``closure_window_*`` plus their spread,
    so neither is favoured); matches degenerate on every axis are dropped. Then, in order, SLAM stops and returns
    the odometry (re-anchored at the first pose) with the reason in ``reason``:

    - too few constraints: fewer than ``min_match_fraction`` of the pose steps, or fewer than
      ``min_used_matches``, in used chain matches plus closures (a closure must pass the chain matches' two rules,
      ``gate_chi2`` and ``min_information_ratio``, against the odometry covariance propagated between its poses);
    - no independent check: fewer than ``min_validation_pairs`` closures;
    - odometry not shown wrong: two-fold cross-validation (closures alternately split, the graph with one half
      batch-optimised, scored on the other half by the summed Mahalanobis² under the closure covariances); the
      odometry's score must exceed the ``validation_quantile`` quantile of chi² with the closures' non-degenerate
      axes as dof, i.e. the data must reject the odometry;
    - not better than odometry on held-out pairs: SLAM's score must be at most ``1 - min_validation_gain`` times
      the odometry's;
    - closures observe one axis each: at least one closure must constrain ``closure_min_axes`` (2) of x, y, heading
      (non-degenerate axes of its match). A closure seen along one axis only (a hallway match: the along-track
      distance) cannot tell a heading error from a length error, so the optimum splits its correction between the
      two by the ratio of the odometry noise model's heading and translation sigmas, not by data; the two-fold
      cross-validation is scored on the same single axis and passes however the heading was bent. Added after the
      held-out 3 m hallway seed 702 came out worse (1.042 vs 0.910 m: each of its 5 closures constrains one axis,
      mostly the along-track x, right within 0.08 m; their 0.16-0.32 m lateral offsets lie on the degenerate
      axis, sigma ~10 m; yet the optimum turned the heading 12.4 -> 16.3 deg at the last pose); checked on the
      tuned-on 2 m hallway (16 accepted runs, seeds 1-2, 301-702, 611-616, each with a closure of >= 2 axes: none
      lost; no tuned-on run has single-axis closures, so nothing there could show what it catches). Held-out cost:
      it also stops 1.5 m hallway 502 (SLAM 0.292 vs odometry 0.483 m) and fresh 3 m hallway 904 (0.374 vs
      0.401) (benchmarks/results/scanner_families_2026-12-18d_summary.md). ``closure_min_axes = 1`` turns it off.
      ``closure_hold_headings`` (opt-in, off by default): instead of stopping there, optimise the single-axis
      closures with every heading held at the chain's (a 0.001 rad prior per pose; the closures move the positions
      only, so they can no longer bend the heading by the noise model's ratio), cross-validate that optimum
      two-fold like the closures, and return it when it predicts the held-out closures better than the odometry
      (else stop with the reason). On the only three logs known to have single-axis closure sets (all held-out and
      all used for the diagnosis before: 3 m hallway 702 and 904, 1.5 m hallway 502) it returned 0.895 / 0.346 /
      0.298 m vs odometry 0.910 / 0.401 / 0.483; no tuned-on log and none of the 24 fresh logs (seeds 1101-1104)
      has such a set, so nothing chose or tested it independently, hence off
      (benchmarks/results/scanner_families_2026-12-18e_summary.md).

    Otherwise the trajectory returned is the batch optimum of the chain plus every closure (``closure_robust``
    kernel, none by default). The closures are what makes SLAM better than odometry in the rooms: a chain of
    consecutive matches alone was worse than odometry in the cluttered room (0.229 vs 0.158 m, fresh seed 302)
    although every match agreed with the odometry within its covariance (summed chi2 11.9 for 27 dof).
    ``min_validation_pairs`` (4: two per fold), ``min_validation_gain`` (0) and ``validation_quantile`` (0.99) are
    conventional values set a priori, not fitted; the odometry-rejection rule was added after the held-out 3 m
    hallway seed 102 came out worse with closures (0.613 vs 0.519 m; its 4 closures fit the odometry at chi2 11.4),
    so the fresh seeds 401-402 are the test of it (benchmarks/results/scanner_families.md).
    The earlier acceptance test on the lateration points (:func:`cross_pose_consistency`, ``consistency_check``)
    is off by default: it stopped runs where SLAM was better and let worse ones through.

    ``info["odometry_only_poses"]`` lists the poses (after the first) that no used chain match and no usable closure
    touches: the returned trajectory places them by the odometry steps alone. What is NOT caught (measured,
    benchmarks/results/scanner_families_2026-12-18f_slam_summary.md): the held-out lobby seed 1102 returns SLAM
    worse than odometry (0.747 vs 0.589 m). Its closures are right; none ties the heading of pose 5 to the first
    pose ((3,5) is degenerate in heading, 4->5 has no match), so it keeps its odometry error (9.3 deg) over the 7.5 m
    odometry-only leg to poses 6-7, where the odometry's own errors happened to cancel. Every subset of its
    closures, the chain alone, the odometry heading sigma halved or doubled, and re-anchoring poses 6-7 on the
    odometry increments from pose 5 or pose 8 are all worse than the odometry there; and none of the label-free
    signals tried (SLAM's own posterior probability of beating the odometry, the posterior position sigma of the
    odometry-only poses, the coverage by matches, the agreement of the two folds, leave-one-out closure residuals,
    the sensitivity to the odometry noise model) puts it apart from the 48 seen logs where SLAM wins, so no rule
    stops it. On fresh seeds 1201-1206 (five families, 30 logs) 18 returned SLAM better, 10 stopped and 2 returned
    it worse (2 m hallway 1204 1.567 vs 1.562, a tie; 1.5 m hallway 1206 0.341 vs 0.266, which has no odometry-only
    pose).

    Why those two (diagnosed in session 12, benchmarks/results/scanner_families_2026-12-18g_slam_summary.md): their
    error is the odometry's heading drift (its yaw bias: 12-15 degrees at the end), which nothing in the graph
    observes: every chain match of 1204 and 9 of 11 of 1206 are degenerate in heading, and the closures span <= 5 m,
    so the cross-validation (which scores only what the closures see, and they are right) passes while SLAM keeps
    the drift; 1206's chain corrects one random odometry heading error that had cancelled part of the drift. What
    observes it: the walls. ``wall_headings`` (default on since session 12) measures each pose's heading from the direction of its
    matched points modulo 90 degrees (:meth:`ScannerSlam._wall_heading_priors`; a scene whose walls meet at right
    angles), relative to a walls' frame whose heading is free; the headings are cross-validated two-fold against the
    odometry (:meth:`ScannerSlam._validated_headings`) and used in every optimum (closure cross-validation and the
    returned trajectory) only when they reject the odometry's headings and predict each other better;
    ``wall_heading_sigma_deg`` (3, widened by the headings' own held-out scatter), ``wall_heading_gate_deg`` (10,
    the largest step from the predicted heading taken as a wall). They change no stop: a run the closures'
    acceptance stops still returns the odometry (returning the chain with the wall headings there instead was tried:
    with the first pose's wall direction as the reference and no widening 2 better / 2 worse of 4 stopped tuned-on
    logs; with the free frame and the widening the headings of no stopped tuned-on log passed their validation).
    Measured (simulated; benchmarks/results/scanner_families_2026-12-18g_slam_summary.md): tuned-on seeds 1201-1206
    (five families) better / stopped / worse 18 / 10 / 2 -> 20 / 10 / 0 (1.5 m hallway 1206 0.341 -> 0.057 m vs
    odometry 0.266, 2 m hallway 1204 1.567 -> 0.476 vs 1.562); fresh held-out seeds 1501-1506 (six families, run once
    after the choice) 18 / 18 / 0 with and without (5 logs changed: 2 m hallway 1503 0.981 -> 0.408, 1504 0.862 ->
    0.426, 1506 0.540 -> 0.442, lobby 1503 0.677 -> 0.354, 1505 0.528 -> 0.531)."""

    enabled: bool = True
    technique: Technique = Technique.ASR_CALIBRATED
    voxel: float = 0.05
    table_resolution: float = 0.05
    table_sigma: float = 0.05
    window_xy: float = 0.3
    window_theta_deg: float = 5.0
    temperature: float = 20.0
    matcher_self_calibrate: bool = True
    odo_sigma_xy_per_m: float = 0.05
    odo_sigma_theta_per_m: float = 0.03
    odo_sigma_floor: float = 1e-3
    min_points: int = 20
    submap_scans: int = 1
    gate_chi2: float = 16.27
    min_match_fraction: float = 0.5
    min_used_matches: int = 3
    min_information_ratio: float = 1.0
    consistency_check: bool = False
    consistency_technique: Technique = Technique.LATERATION
    consistency_min_gap: int = 2
    consistency_max_distance: float = 5.0
    consistency_tolerance: float = 0.1
    min_consistency_gain: float = 0.1
    min_consistency_pairs: int = 3
    closures: bool = True
    closure_min_gap: int = 2
    closure_max_distance: float = 5.0
    closure_window_xy: float = 0.3
    closure_window_theta_deg: float = 5.0
    closure_robust: str = "none"
    min_validation_pairs: int = 4
    min_validation_gain: float = 0.0
    validation_quantile: float = 0.99
    closure_min_axes: int = 2
    closure_hold_headings: bool = False
    wall_headings: bool = True
    wall_heading_sigma_deg: float = 3.0
    wall_heading_gate_deg: float = 10.0

    def __post_init__(self) -> None:
        if min(self.wall_heading_sigma_deg, self.wall_heading_gate_deg) <= 0 or self.wall_heading_gate_deg >= 45:
            raise ConfigError("slam: wall_heading_sigma_deg > 0 and 0 < wall_heading_gate_deg < 45 required")
        if self.closure_min_gap < 2 or self.min_validation_pairs < 2 or not (0 <= self.min_validation_gain < 1):
            raise ConfigError("slam: closure_min_gap >= 2, min_validation_pairs >= 2, 0 <= min_validation_gain < 1 required")
        if min(self.closure_max_distance, self.closure_window_xy, self.closure_window_theta_deg) <= 0:
            raise ConfigError("slam: closure_max_distance and the closure window must be positive")
        if not (1 <= self.closure_min_axes <= 3):
            raise ConfigError(f"slam.closure_min_axes must be 1, 2 or 3, got {self.closure_min_axes}")
        if not (0.5 <= self.validation_quantile < 1):
            raise ConfigError(f"slam.validation_quantile must be in [0.5, 1), got {self.validation_quantile}")
        if self.closure_robust not in ("none", "huber", "cauchy"):
            raise ConfigError(f"slam.closure_robust must be none, huber or cauchy, got {self.closure_robust!r}")
        if self.consistency_min_gap < 2 or self.min_consistency_pairs < 1:
            raise ConfigError("slam: consistency_min_gap >= 2 and min_consistency_pairs >= 1 required")
        if min(self.consistency_max_distance, self.consistency_tolerance) <= 0 or self.min_consistency_gain < 0:
            raise ConfigError("slam: consistency_max_distance > 0, consistency_tolerance > 0, min_consistency_gain >= 0 required")
        if self.consistency_technique not in (Technique.LATERATION, Technique.ASR, Technique.ASR_CALIBRATED):
            raise ConfigError(f"slam.consistency_technique must be lateration, asr or asr_calibrated, got {self.consistency_technique.value!r}")
        if self.gate_chi2 <= 0 or not (0 <= self.min_match_fraction <= 1) or self.min_information_ratio < 0:
            raise ConfigError("slam: gate_chi2 > 0, 0 <= min_match_fraction <= 1, min_information_ratio >= 0 required")
        if self.min_used_matches < 0:
            raise ConfigError(f"slam.min_used_matches must be >= 0, got {self.min_used_matches}")
        if self.technique not in (Technique.LATERATION, Technique.ASR, Technique.ASR_CALIBRATED):
            raise ConfigError(f"slam.technique must be lateration, asr or asr_calibrated, got {self.technique.value!r}")
        if min(self.voxel, self.table_resolution, self.window_xy, self.window_theta_deg) <= 0:
            raise ConfigError("slam: voxel, table_resolution and window sizes must be positive")
        if self.submap_scans < 1:
            raise ConfigError(f"slam.submap_scans must be >= 1, got {self.submap_scans}")


@dataclass(frozen=True)
class SidelobeConfig:
    """Sidelobe rejection on the raw peaks of one revolution, per sensor (:func:`sidelobe_mask`): a strong object
    on the main lobe is also seen at the SAME range at every other bearing through the antenna's floor (sidelobes,
    back lobe; two-way ``2 * beam_floor_db`` below the main lobe, the datasheet value in the log's sensor block). A
    peak is dropped when, within ``range_gate`` m of its range, the revolution has a peak stronger than it by
    more than ``-2 * floor_db - margin_db``. Physics only: ``margin_db`` (6 dB, the Swerling spread of one peak)
    was set a priori, not fitted."""

    enabled: bool = True
    range_gate: float = 0.1
    margin_db: float = 6.0

    def __post_init__(self) -> None:
        if self.range_gate <= 0 or not np.isfinite(self.margin_db):
            raise ConfigError("sidelobe: range_gate > 0 and a finite margin_db required")


def sidelobe_mask(range_m: np.ndarray, power_db: np.ndarray, floor_db: float, cfg: SidelobeConfig) -> np.ndarray:
    """Keep-mask ``(N,)`` of the peaks of ONE sensor over one revolution (``range_m, power_db (N,)``): False where
    a peak within ``cfg.range_gate`` is more than ``-2 floor_db - cfg.margin_db`` dB stronger (see
    :class:`SidelobeConfig`)."""
    r = np.asarray(range_m, dtype=float).reshape(-1)
    p = np.asarray(power_db, dtype=float).reshape(-1)
    if r.shape != p.shape:
        raise InputError(f"sidelobe: {len(r)} ranges for {len(p)} powers")
    if not floor_db < 0:
        raise InputError(f"sidelobe: beam floor must be negative dB, got {floor_db}")
    if len(r) == 0:
        return np.ones(0, dtype=bool)
    order = np.argsort(r)
    rs, ps = r[order], p[order]
    lo = np.searchsorted(rs, rs - cfg.range_gate, side="left")
    hi = np.searchsorted(rs, rs + cfg.range_gate, side="right")
    # max power in each range window: windows are short (a few peaks), so a loop over the window width
    best = ps.copy()
    width = int(np.max(hi - lo)) if len(rs) else 0
    for off in range(1, width + 1):
        for sgn in (-1, 1):
            j = np.arange(len(rs)) + sgn * off
            ok = (j >= lo) & (j < hi)
            best[ok] = np.maximum(best[ok], ps[j[ok]])
    keep = np.empty(len(r), dtype=bool)
    keep[order] = ps >= best + 2.0 * floor_db + cfg.margin_db
    return keep


@dataclass(frozen=True)
class ScannerConfig:
    """Every setting of :class:`ScannerSlam`: the two front-ends, the ASR self-calibration, the maps, SLAM, the
    backend and the sidelobe rejection on the raw peaks."""

    lateration: LaterationConfig = field(default_factory=LaterationConfig)
    asr: AsrConfig = field(default_factory=AsrConfig)
    asr_calibration: AsrSelfCalibrationConfig = field(default_factory=AsrSelfCalibrationConfig)
    map: ScannerMapConfig = field(default_factory=ScannerMapConfig)
    slam: ScannerSlamConfig = field(default_factory=ScannerSlamConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    sidelobe: SidelobeConfig = field(default_factory=SidelobeConfig)


@dataclass(frozen=True)
class ScannerRevolution:
    """One revolution of the platform at scan pose ``pose`` (revolution ``scan`` there): per range peak ``(M,)``
    the encoder ``step``, ``rig`` (0 lateration, 1 ASR), ``sensor`` (0/1), ``range`` (m), ``power_db`` and the
    source ``rows`` (any integer id, e.g. the log row; used to look up labels when scoring)."""

    pose: int
    scan: int
    step: np.ndarray
    rig: np.ndarray
    sensor: np.ndarray
    range: np.ndarray
    power_db: np.ndarray
    rows: np.ndarray

    def __post_init__(self) -> None:
        n = len(np.asarray(self.range).reshape(-1))
        for name in ("step", "rig", "sensor", "range", "power_db", "rows"):
            a = np.asarray(getattr(self, name)).reshape(-1)
            if len(a) != n:
                raise InputError(f"revolution: {name} has {len(a)} entries, range has {n}")
            object.__setattr__(self, name, a)
        if int(self.pose) < 0 or int(self.scan) < 0:
            raise InputError(f"revolution: pose and scan must be >= 0, got {self.pose}, {self.scan}")
        if n and not (np.all(np.isfinite(self.range)) and np.all(self.range > 0) and np.all(np.isfinite(self.power_db))):
            raise InputError("revolution: range must be finite and > 0, power_db finite")


@dataclass(frozen=True)
class ScannerEstimate:
    """Answer of one :meth:`ScannerSlam.add_revolution`: the latest closed pose ``pose_index`` (-1 if none yet),
    its estimate ``pose_xyt (3,)`` and marginal ``cov_xyt (3,3)`` (NaN without SLAM), whether its CSM match was
    accepted, and the points the revolution gave per technique."""

    pose_index: int
    pose_xyt: np.ndarray
    cov_xyt: np.ndarray
    matched: bool
    points_per_technique: dict


@dataclass(frozen=True)
class ScannerMap:
    """One technique's occupancy map (:meth:`ScannerSlam.map_layers`): the ``grid`` over ``spec`` and
    ``inferred_cells (K,)``, the flat cell indices (row-major over ``spec.shape``) the span fill set occupied
    (``ScannerMapConfig.wall_fill_gap``: a straight wall between two pieces of it that no ray saw past;
    ``corner_fill_gap``: the legs from two walls' ends to where they meet; no return made them occupied) and the
    small-group pruning left so. Empty for every technique but calibrated ASR, or with
    the fill off."""

    spec: GridSpec
    grid: LogOddsGrid
    inferred_cells: np.ndarray


@dataclass(frozen=True)
class TechniquePoints:
    """Points of one technique in the platform frame of their pose: ``points_xy (N,2)``, ``pose (N,)``, angular
    ``half_width (N,)`` (rad), ``range (N,)`` (m)."""

    points_xy: np.ndarray
    pose: np.ndarray
    half_width: np.ndarray
    range: np.ndarray

    def take(self, keep: np.ndarray) -> TechniquePoints:
        """The points where ``keep (N,)`` (bool or indices) selects them."""
        return TechniquePoints(self.points_xy[keep], self.pose[keep], self.half_width[keep], self.range[keep])


@dataclass(frozen=True)
class ScannerSlamResult:
    """What :meth:`ScannerSlam.finish` returns: the points of every technique, the lateration candidates (for the
    ghost statistics), the SLAM trajectory ``slam_poses_xyt (N,3)`` (None without odometry), SLAM counts and the
    ASR self-calibration."""

    techniques: dict
    lateration: LaterationPoints
    slam_poses_xyt: np.ndarray | None
    slam: dict
    calibration: AsrCalibrationEstimate


def to_world(poses_xyt: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
    """Move each platform-frame point ``points_xy[i]`` by its own pose ``poses_xyt[i]`` (``(N,3)``, ``(N,2)``)."""
    p = np.asarray(poses_xyt, dtype=float).reshape(-1, 3)
    q = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    return np.column_stack([p[:, 0] + c * q[:, 0] - s * q[:, 1], p[:, 1] + s * q[:, 0] + c * q[:, 1]])


def grid_spec_from_points(points_xy: np.ndarray, poses_xyt: np.ndarray, cfg: ScannerMapConfig) -> GridSpec:
    """Grid extent from the data alone: every mapped point and every pose, plus ``cfg.margin``."""
    pts = np.vstack([np.asarray(points_xy, float).reshape(-1, 2), np.asarray(poses_xyt, float).reshape(-1, 3)[:, :2]])
    if len(pts) == 0:
        raise InputError("no points and no poses to size the map from")
    return GridSpec.around(pts, cfg.resolution, margin=cfg.margin)


def cross_pose_consistency(points: TechniquePoints, poses_xyt: np.ndarray, min_gap: int, max_distance: float,
                           tolerance: float, voxel: float) -> tuple[float, int]:
    """A label-free map-consistency score of a trajectory: over every pair of poses ``i < j`` with ``j - i >=
    min_gap`` and at most ``max_distance`` m apart, the share of pose ``i``'s points (voxel-thinned) that have a
    point of pose ``j`` within ``tolerance`` m, both moved to the world by ``poses_xyt (N,3)``; pooled over the
    pairs. Returns ``(score, pairs)`` (``nan, 0`` without such a pair). Non-adjacent pairs only: the matches tie
    neighbours together, so their agreement says little; two poses linked only through a chain of matches and
    odometry agree only when the chain is right."""
    from scipy.spatial import cKDTree

    poses = np.asarray(poses_xyt, dtype=float).reshape(-1, 3)
    per = {}
    for k in np.unique(points.pose):
        if k >= len(poses):
            raise InputError(f"points of pose {int(k)} but only {len(poses)} poses given")
        pts = _voxel_thin(points.points_xy[points.pose == k], voxel)
        if len(pts):
            per[int(k)] = to_world(np.broadcast_to(poses[k], (len(pts), 3)), pts)
    trees = {k: cKDTree(v) for k, v in per.items()}
    hits = total = pairs = 0
    keys = sorted(per)
    for a in keys:
        for b in keys:
            if b - a < min_gap or np.hypot(*(poses[a, :2] - poses[b, :2])) > max_distance:
                continue
            d, _ = trees[b].query(per[a], distance_upper_bound=tolerance)
            hits += int(np.sum(np.isfinite(d)))
            total += len(d)
            pairs += 1
    return (hits / total if total else float("nan")), pairs


def _pair_d2(pair: dict, poses_xyt: np.ndarray) -> float:
    """Mahalanobis² of the trajectory's relative pose of ``pair`` under the pair's match covariance."""
    a, b = pair["pair"]
    e = se2.between(pair["match"], se2.between(poses_xyt[a], poses_xyt[b]))
    e[2] = se2.wrap(e[2])
    return float(e @ np.linalg.solve(pair["cov"], e))


def _sqrtm_psd(cov: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def wall_direction(points_xy: np.ndarray, resolution: float = 0.05, step_deg: float = 0.25) -> float:
    """The dominant wall direction of ``points_xy (N,2)`` modulo 90 degrees, in radians in ``[0, pi/2)``: the angle
    ``phi`` whose two perpendicular projections (onto the normals of ``phi`` and ``phi + 90``), histogrammed in
    ``resolution`` bins, are sharpest (largest sum of squared bin counts; walls at right angles pile up in few
    bins). NaN for fewer than two points."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return float("nan")
    phis = np.radians(np.arange(0.0, 90.0, step_deg))
    c, s = np.cos(phis)[None, :], np.sin(phis)[None, :]
    score = np.zeros(len(phis))
    for u in (pts[:, 1:2] * c - pts[:, :1] * s, pts[:, :1] * c + pts[:, 1:2] * s):  # (N, angles)
        b = np.floor(u / resolution).astype(np.int64)
        b -= b.min()
        nb = int(b.max()) + 1
        cnt = np.bincount((b + nb * np.arange(len(phis))[None, :]).ravel(), minlength=nb * len(phis))
        score += (cnt.reshape(len(phis), nb).astype(float) ** 2).sum(axis=1)
    return float(phis[int(np.argmax(score))])


def _voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    if len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, idx = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(idx)]


def shadow_mask(points_xy: np.ndarray, pose: np.ndarray, cfg: ScannerMapConfig) -> np.ndarray:
    """Keep-mask ``(N,)`` of the shadow filter (see :class:`ScannerMapConfig`) for platform-frame ``points_xy
    (N,2)`` of the poses ``pose (N,)``."""
    n = len(pose)
    if n == 0:
        return np.ones(0, dtype=bool)
    r = np.hypot(points_xy[:, 0], points_xy[:, 1])
    nb = int(np.ceil(360.0 / cfg.shadow_bin_deg))
    b = np.floor((np.degrees(np.arctan2(points_xy[:, 1], points_xy[:, 0])) % 360.0) / cfg.shadow_bin_deg).astype(np.int64) % nb
    key = pose.astype(np.int64) * nb + b
    order = np.lexsort((r, key))
    ks, rs = key[order], r[order]
    sort_key = ks * 1e4 + rs  # ranges < 1e4 m: one increasing key per (bin, range)
    support = np.searchsorted(sort_key, sort_key + cfg.shadow_margin, side="right") - np.arange(n)
    solid = np.nonzero(support >= cfg.shadow_support)[0]
    bins, first_idx = np.unique(ks[solid], return_index=True)  # sorted by range within a bin: the nearest solid
    first = np.full(n, np.inf)
    pos = np.searchsorted(bins, ks)
    has = (pos < len(bins)) & (bins[np.minimum(pos, len(bins) - 1)] == ks)
    first[has] = rs[solid[first_idx[pos[has]]]]
    keep = np.empty(n, dtype=bool)
    keep[order] = rs <= first + cfg.shadow_margin
    return keep


def _ray_cells(spec: GridSpec, origins_xy: np.ndarray, world_xy: np.ndarray, start: float, margin: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """``(point, cell)``: each distinct grid cell that the ray of point ``i`` (from ``origins_xy[i]`` to
    ``world_xy[i]``) crosses between ``start`` m and its range minus ``margin`` (sampled every half cell)."""
    d = world_xy - origins_xy
    r = np.hypot(d[:, 0], d[:, 1])
    step = 0.5 * spec.resolution
    n = np.maximum(np.floor((r - margin - start) / step).astype(np.int64) + 1, 0)
    idx = np.repeat(np.arange(len(r)), n)
    s = start + step * (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n))
    pts = origins_xy[idx] + s[:, None] * (d[idx] / np.maximum(r[idx], 1e-9)[:, None])
    flat, inside = spec.flat_index(pts)
    n_cells = spec.width * spec.height
    key = np.unique(idx[inside] * n_cells + flat[inside])
    return key // n_cells, key % n_cells


def occluder_mask(spec: GridSpec, origins_xy: np.ndarray, world_xy: np.ndarray, cfg: ScannerMapConfig) -> np.ndarray:
    """Keep-mask ``(N,)`` of the occluder filter (see :class:`ScannerMapConfig`) for the world points ``world_xy
    (N,2)`` seen from ``origins_xy (N,2)`` (their poses), on the cells of ``spec``."""
    o = np.asarray(origins_xy, dtype=float).reshape(-1, 2)
    w = np.asarray(world_xy, dtype=float).reshape(-1, 2)
    if len(o) != len(w):
        raise InputError(f"occluder filter: {len(o)} origins for {len(w)} points")
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(w))):
        raise InputError("occluder filter: origins and points must be finite")
    keep = np.ones(len(w), dtype=bool)
    if len(w) == 0:
        return keep
    n_cells = spec.width * spec.height
    ray_pt, ray_cell = _ray_cells(spec, o, w, cfg.occluder_start, cfg.occluder_margin)
    passes = np.bincount(ray_cell, minlength=n_cells)
    flat, inside = spec.flat_index(w)
    hits = np.bincount(flat[inside], minlength=n_cells)
    solid = (hits >= cfg.occluder_min_hits) & (hits >= cfg.occluder_ratio * passes)
    keep[np.unique(ray_pt[solid[ray_cell]])] = False
    return keep


def support_occluder_mask(spec: GridSpec, origins_xy: np.ndarray, world_xy: np.ndarray, pose: np.ndarray,
                          occupied: np.ndarray, ratio: float, cfg: ScannerMapConfig) -> np.ndarray:
    """Keep-mask ``(N,)`` of the support occluder (see :class:`ScannerMapConfig`) for the world points ``world_xy
    (N,2)`` seen from ``origins_xy (N,2)`` by the poses ``pose (N,)``; ``occupied (H*W,)`` (bool, row-major) are
    the occupied cells of the map these points made; a cell is solid when the poses seeing through it are at most
    ``ratio`` times the poses with a point within one cell of it."""
    o = np.asarray(origins_xy, dtype=float).reshape(-1, 2)
    w = np.asarray(world_xy, dtype=float).reshape(-1, 2)
    k = np.asarray(pose, dtype=np.int64).reshape(-1)
    occ = np.asarray(occupied, dtype=bool).reshape(-1)
    n_cells = spec.width * spec.height
    if not (len(o) == len(w) == len(k)) or len(occ) != n_cells:
        raise InputError(f"support occluder: {len(o)} origins, {len(w)} points, {len(k)} poses, {len(occ)} cells for {n_cells}")
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(w))) or (len(k) and k.min() < 0):
        raise InputError("support occluder: origins and points must be finite and poses >= 0")
    keep = np.ones(len(w), dtype=bool)
    if len(w) == 0:
        return keep
    n_pose = int(k.max()) + 1
    ray_pt, ray_cell = _ray_cells(spec, o, w, cfg.occluder_start, cfg.occluder_margin)
    through = np.unique(ray_cell * n_pose + k[ray_pt])
    ix, iy, inside = spec.cell_of(w)
    near = []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            jx, jy = ix + dx, iy + dy
            ok = inside & (jx >= 0) & (jy >= 0) & (jx < spec.width) & (jy < spec.height)
            near.append((jy[ok] * spec.width + jx[ok]) * n_pose + k[ok])
    seen = np.unique(np.concatenate(near))
    n_seen = np.bincount(seen // n_pose, minlength=n_cells)
    n_through = np.bincount(np.setdiff1d(through, seen, assume_unique=True) // n_pose, minlength=n_cells)
    solid = occ & (n_seen >= 1) & (n_through <= ratio * n_seen)
    if cfg.support_min_component > 0:
        solid &= component_sizes(spec, occ) >= cfg.support_min_component
    keep[np.unique(ray_pt[solid[ray_cell]])] = False
    return keep


def component_sizes(spec: GridSpec, occupied: np.ndarray) -> np.ndarray:
    """Size (cells) of the 8-connected component of occupied cells each cell belongs to, ``(H*W,)`` int (0 where
    ``occupied (H*W,)`` (bool, row-major) is False)."""
    from scipy.ndimage import label  # lazy: only the maps that use a component rule pay for the import

    occ = np.asarray(occupied, dtype=bool).reshape(-1)
    if len(occ) != spec.width * spec.height:
        raise InputError(f"component sizes: {len(occ)} cells for {spec.width * spec.height}")
    lab, n = label(occ.reshape(spec.height, spec.width), structure=np.ones((3, 3), dtype=bool))
    size = np.bincount(lab.reshape(-1), minlength=n + 1)
    size[0] = 0
    return size[lab.reshape(-1)]


def wall_spans(cells_xy: np.ndarray, resolution: float, cfg: ScannerMapConfig, n_theta: int = 180,
               max_lines: int = 80, min_pieces: int = 2, min_length: float = 0.0) -> np.ndarray:
    """Bridged wall spans ``(S,2,2)`` (end points) from occupied cell centres ``cells_xy (M,2)``: the strongest
    straight line of the cells (Hough peak, 1 degree by one cell, of at least ``wall_min_cells`` cells within one
    cell of it; its cells are those within 1.5 cells, refitted by their principal axis) is cut into pieces at gaps of more than 1.5 cells; a piece counts as a wall piece when it
    is at least ``wall_min_piece`` m long and its cells run along the line (least-squares slope of their offset
    <= ``wall_max_slope``: a line crossing a thick band at a shallow angle is not a wall); consecutive wall pieces
    less than ``wall_bridge_gap`` m apart are joined, and every run of at least ``min_pieces`` (two) joined pieces
    and at least ``min_length`` m long is a span.
    The line's cells are then removed and the next line sought. A specular wall is mapped only where a beam hit it
    near its normal, so its pieces are separated by unmapped stretches, and a double reflection behind such a
    stretch has no mapped wall in front of it; the span restores that wall for the ghost test
    (:func:`behind_span_mask`), never for the map itself."""
    pts = np.asarray(cells_xy, dtype=float).reshape(-1, 2)
    th = np.arange(n_theta) * np.pi / n_theta
    cos, sin = np.cos(th), np.sin(th)
    spans = []
    pool = np.ones(len(pts), dtype=bool)
    for _ in range(max_lines):
        p = pts[pool]
        if len(p) < cfg.wall_min_cells:
            break
        rb = np.round((p[:, :1] * cos + p[:, 1:] * sin) / resolution).astype(np.int64)  # (M, T) rho bins
        lo = int(rb.min())
        nr = int(rb.max()) - lo + 1
        acc = np.bincount((np.arange(n_theta) * (nr + 2) + (rb - lo + 1)).reshape(-1), minlength=n_theta * (nr + 2))
        acc = acc.reshape(n_theta, nr + 2)
        acc = (acc[:, :-2] + acc[:, 1:-1] + acc[:, 2:]).reshape(-1)  # cells within one cell of the line: a band's centre wins
        best = int(acc.argmax())
        if acc[best] < cfg.wall_min_cells:
            break
        ti, ri = divmod(best, nr)
        inl = np.abs(p[:, 0] * cos[ti] + p[:, 1] * sin[ti] - (ri + lo) * resolution) <= 1.5 * resolution
        mu = p[inl].mean(axis=0)
        d = np.linalg.svd(p[inl] - mu, full_matrices=False)[2][0]
        n = np.array([-d[1], d[0]])
        refit = np.abs((p - mu) @ n) <= 1.5 * resolution
        if refit.sum() >= inl.sum():
            inl = refit
        q = p[inl & (np.abs((p - mu) @ n) <= 1.01 * resolution)] - mu  # the pieces from the band's core
        order = np.argsort(q @ d)
        t, w = (q @ d)[order], (q @ n)[order]
        piece = np.r_[0, np.cumsum(np.diff(t) > 1.5 * resolution)]
        run = None  # [start, end, pieces] of the current chain of wall pieces
        for k in range(int(piece[-1]) + 1 if len(piece) else 0):
            tk, wk = t[piece == k], w[piece == k]
            if len(tk) < 4 or tk[-1] - tk[0] < cfg.wall_min_piece or abs(np.polyfit(tk, wk, 1)[0]) > cfg.wall_max_slope:
                continue
            if run is not None and tk[0] - run[1] <= cfg.wall_bridge_gap:
                run = [run[0], tk[-1], run[2] + 1]
                continue
            if run is not None and run[2] >= min_pieces and run[1] - run[0] >= min_length:
                spans.append((mu + run[0] * d, mu + run[1] * d))
            run = [tk[0], tk[-1], 1]
        if run is not None and run[2] >= min_pieces and run[1] - run[0] >= min_length:
            spans.append((mu + run[0] * d, mu + run[1] * d))
        pool[np.nonzero(pool)[0][inl]] = False
    return np.array(spans, dtype=float).reshape(-1, 2, 2)


def behind_span_mask(origins_xy: np.ndarray, world_xy: np.ndarray, spans_xy: np.ndarray, start: float,
                     behind: float) -> np.ndarray:
    """Drop-mask ``(N,)``: True where the ray from ``origins_xy[i]`` to ``world_xy[i]`` crosses a span of
    ``spans_xy (S,2,2)`` more than ``start`` m from its origin and the point lies more than ``behind`` m beyond that
    span's line (on the side away from the origin): a return from behind a wall is a double reflection."""
    o = np.asarray(origins_xy, dtype=float).reshape(-1, 2)
    w = np.asarray(world_xy, dtype=float).reshape(-1, 2)
    sp = np.asarray(spans_xy, dtype=float).reshape(-1, 2, 2)
    if len(o) != len(w):
        raise InputError(f"wall test: {len(o)} origins for {len(w)} points")
    drop = np.zeros(len(w), dtype=bool)
    if len(sp) == 0 or len(w) == 0:
        return drop
    a, v = sp[None, :, 0], (sp[:, 1] - sp[:, 0])[None]
    u = (w - o)[:, None]
    ao = a - o[:, None]
    den = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (ao[..., 0] * v[..., 1] - ao[..., 1] * v[..., 0]) / den  # along the ray, 0..1
        t = (ao[..., 0] * u[..., 1] - ao[..., 1] * u[..., 0]) / den  # along the span, 0..1
    nrm = np.stack([-v[..., 1], v[..., 0]], axis=-1) / np.maximum(np.hypot(v[..., 0], v[..., 1]), 1e-12)[..., None]
    side_o = np.sum((o[:, None] - a) * nrm, axis=-1)
    side_w = np.sum((w[:, None] - a) * nrm, axis=-1)
    crosses = np.isfinite(s) & (s * np.hypot(u[..., 0], u[..., 1]) > start) & (s < 1) & (t >= 0) & (t <= 1)
    return np.any(crosses & (side_o * side_w < 0) & (np.abs(side_w) > behind), axis=1)


def span_gap_cells(spec: GridSpec, logodds: np.ndarray, spans_xy: np.ndarray, occupied_logodds: float,
                   max_free_logodds: float) -> np.ndarray:
    """Flat cell indices ``(K,)`` along the wall spans ``spans_xy (S,2,2)`` (:func:`wall_spans`) that the map
    ``logodds (H*W,)`` leaves below ``occupied_logodds`` and that no free-space evidence below
    ``max_free_logodds`` marks seen through: the unmapped stretches between the collinear pieces of a wall.
    Each span is sampled every half cell from end to end."""
    lo = np.asarray(logodds, dtype=float).reshape(-1)
    sp = np.asarray(spans_xy, dtype=float).reshape(-1, 2, 2)
    if len(lo) != spec.width * spec.height:
        raise InputError(f"span gaps: {len(lo)} cells for {spec.width * spec.height}")
    if len(sp) == 0:
        return np.zeros(0, dtype=np.int64)
    length = np.hypot(*(sp[:, 1] - sp[:, 0]).T)
    n = np.floor(length / (0.5 * spec.resolution)).astype(np.int64) + 1
    idx = np.repeat(np.arange(len(sp)), n)
    f = (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)) / np.maximum(np.repeat(n - 1, n), 1)
    pts = sp[idx, 0] + f[:, None] * (sp[idx, 1] - sp[idx, 0])
    flat, inside = spec.flat_index(pts)
    cells = np.unique(flat[inside])
    return cells[(lo[cells] < occupied_logodds) & (lo[cells] >= max_free_logodds)]


def principal_walls(spans_xy: np.ndarray, max_deviation_deg: float = 10.0) -> np.ndarray:
    """The spans of ``spans_xy (S,2,2)`` within ``max_deviation_deg`` of the map's principal wall direction or its
    perpendicular (the length-weighted mean of the directions modulo 90 degrees): walls of a rectilinear building;
    a diagonal line of misplaced returns cutting a corner is not one of them."""
    sp = np.asarray(spans_xy, dtype=float).reshape(-1, 2, 2)
    if len(sp) == 0:
        return sp
    v = sp[:, 1] - sp[:, 0]
    length = np.hypot(v[:, 0], v[:, 1])
    ang = np.arctan2(v[:, 1], v[:, 0])
    main = np.angle(np.sum(length * np.exp(4j * ang))) / 4.0
    dev = np.abs((ang - main + np.pi / 4) % (np.pi / 2) - np.pi / 4)
    return sp[dev <= np.radians(max_deviation_deg)]


def corner_legs(spans_xy: np.ndarray, max_gap: float, min_angle_deg: float = 60.0) -> np.ndarray:
    """Corner completion segments ``(K,2,2)``: for every pair of spans of ``spans_xy (S,2,2)`` whose lines meet at
    least ``min_angle_deg`` apart at a point X that lies at most ``max_gap`` m beyond (or up to one cell short of,
    not inside) the nearer end of each span, the two legs from each span's end to X: where two fitted walls meet,
    the corner that specular walls do not return is inferred."""
    sp = np.asarray(spans_xy, dtype=float).reshape(-1, 2, 2)
    if len(sp) < 2:
        return np.zeros((0, 2, 2))
    a, v = sp[:, 0], sp[:, 1] - sp[:, 0]
    length = np.maximum(np.hypot(v[:, 0], v[:, 1]), 1e-12)
    d = v / length[:, None]
    i, j = np.triu_indices(len(sp), 1)
    cross = d[i, 0] * d[j, 1] - d[i, 1] * d[j, 0]
    ok = np.abs(cross) >= np.sin(np.radians(min_angle_deg))
    i, j, cross = i[ok], j[ok], cross[ok]
    w = a[j] - a[i]
    ti = (w[:, 0] * d[j, 1] - w[:, 1] * d[j, 0]) / cross  # X = a_i + ti d_i = a_j + tj d_j
    tj = (w[:, 0] * d[i, 1] - w[:, 1] * d[i, 0]) / cross
    x = a[i] + ti[:, None] * d[i]

    def beyond(t, k):  # distance of X beyond the nearer end of span k (negative: inside the span), and that end
        before, after = -t, t - length[k]
        past = np.maximum(before, after)
        end = np.where((before >= after)[:, None], sp[k, 0], sp[k, 1])
        return past, end

    pi, ei = beyond(ti, i)
    pj, ej = beyond(tj, j)
    keep = (pi <= max_gap) & (pj <= max_gap) & (pi >= -0.1) & (pj >= -0.1)
    legs = np.concatenate([np.stack([ei[keep], x[keep]], axis=1), np.stack([ej[keep], x[keep]], axis=1)])
    return legs.reshape(-1, 2, 2)


def _beam_grid(spec: GridSpec, origins_xyt: np.ndarray, world_xy: np.ndarray, half_width: np.ndarray,
               ism: InverseSensorModel) -> LogOddsGrid:
    grid = LogOddsGrid(spec)
    if len(world_xy):
        d = world_xy - origins_xyt[:, :2]
        grid.update_beams(origins_xyt[:, :2], np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1]), half_width, ism)
    return grid


def _empty_points() -> dict:
    return {"points_xy": np.zeros((0, 2)), "pose": np.zeros(0, np.int64), "half_width": np.zeros(0), "range": np.zeros(0)}


class ScannerSlam:
    """Two-sensor scanner SLAM fed one revolution at a time (see the module docstring)."""

    _wall_priors: tuple | list = ()  # (k, heading) of slam.wall_headings in every optimum; set by _accept
    _wall_scale = 1.0  # their variance's factor (the held-out scatter, >= 1); set by _validated_headings

    def __init__(self, config: ScannerConfig | None, radar: FmcwRadarModel, scanner: ScannerMeta):
        self.config = config or ScannerConfig()
        self.radar = radar
        self.scanner = scanner
        self._rev_scanner = dataclasses.replace(scanner, scans_per_pose=1)
        self._cal_samples: list[dict] = []
        self._calibration = self._estimate_calibration()
        # per-revolution outputs, concatenated lazily
        self._lat: list[LaterationPoints] = []
        self._asr_pairs: list[dict] = []
        self._raw: list[dict] = []
        self._current_pose: int | None = None
        self._closed: list[int] = []
        self._odometry: dict[int, np.ndarray] = {}
        self._known: dict[int, np.ndarray] = {}
        self._backend: Backend | None = None
        self._scans: dict[int, Scan | None] = {}
        self._prev = -1  # the last pose in the graph
        self._matched = False  # whether the last closed pose got a used match
        self._slam_counts = {"matches": 0, "degenerate_matches": 0, "used_matches": 0, "rejected_gate": 0,
                             "rejected_information": 0, "steps": 0}
        self._closed_slam: list[int] = []  # poses in the graph, in order
        self._factors: list[tuple] = []  # (i, j, measured, cov, kind) of the online graph, for the closure pass
        sc = self.config.slam
        self._matcher = CorrelativeScanMatcher(
            MatcherConfig(window=SearchWindow(sc.window_xy, sc.window_xy, np.radians(sc.window_theta_deg)),
                          temperature=sc.temperature, self_calibrate=sc.matcher_self_calibrate,
                          # the border-only flag rule the scanner SLAM's acceptance was measured with (the flatness
                          # test beyond the border was measured on the matcher bench, the tunnel and CARMEN only)
                          flat_evidence_ratio=0.0,
                          # and the submap's member jitter whole (the matcher's split of it, default since
                          # 2026-12-18 e, was not measured on the scanners), and the surface's coupling of the
                          # free axes to a flagged one (the geometric coupling, 2026-12-18 f, neither), and
                          # rescaled tables stamped at the points (the line-fit stamping, 2026-12-18 g, neither)
                          separate_member_error=False, geometric_coupling=False, rescale_at_line_fits=False)
        )
        self._table_cfg = LookupTableConfig(resolution=sc.table_resolution, sigma=sc.table_sigma)

    # ------------------------------------------------------------------------------------------ feeding
    def add_revolution(
        self, revolution: ScannerRevolution, odometry_xyt: np.ndarray | None = None, known_xyt: np.ndarray | None = None
    ) -> ScannerEstimate:
        """Process one revolution taken at ``odometry_xyt (3,)`` (the odometry pose of its scan pose; enables SLAM)
        and/or at the known pose ``known_xyt (3,)`` (mapping with known poses). Poses must never go back."""
        rev = revolution
        k = int(rev.pose)
        if self._current_pose is not None and k < self._current_pose:
            raise InputError(f"revolution of pose {k} after pose {self._current_pose}: poses must never decrease")
        if k in self._closed:
            raise InputError(f"pose {k} is already closed")
        if self._current_pose is not None and k != self._current_pose:
            self._close_pose(self._current_pose)
        self._current_pose = k
        for name, value, store in (("odometry_xyt", odometry_xyt, self._odometry), ("known_xyt", known_xyt, self._known)):
            if value is not None:
                v = np.asarray(value, dtype=float).reshape(-1)
                if v.shape != (3,) or not np.all(np.isfinite(v)):
                    raise InputError(f"{name} must be 3 finite numbers (x, y, theta), got {value!r}")
                store[k] = v
        if int(rev.scan) >= self.scanner.scans_per_pose:
            raise InputError(f"revolution scan {rev.scan} outside 0..{self.scanner.scans_per_pose - 1}")
        if rev.range.size and (np.any(rev.step < 0) or np.any(rev.step >= self.scanner.steps_per_rev)):
            raise InputError(f"revolution step outside 0..{self.scanner.steps_per_rev - 1}")
        counts = self._front_ends(rev)
        if int(rev.scan) == self.scanner.scans_per_pose - 1:
            self._close_pose(k)
        return self._answer(counts)

    def _front_ends(self, rev: ScannerRevolution) -> dict:
        cfg, sc, k = self.config, self._rev_scanner, int(rev.pose)
        counts = {}
        keep = np.ones(len(rev.range), dtype=bool)
        if cfg.sidelobe.enabled:
            for rig in (RIG_LATERATION, RIG_ASR):
                for sensor in (0, 1):
                    g = np.nonzero((rev.rig == rig) & (rev.sensor == sensor))[0]
                    keep[g] = sidelobe_mask(rev.range[g], rev.power_db[g], self.radar.beam.floor_db, cfg.sidelobe)
        counts["sidelobe_dropped"] = int((~keep).sum())
        for rig in (RIG_LATERATION, RIG_ASR):
            m = (rev.rig == rig) & keep
            local = np.zeros(int(m.sum()), np.int64)  # a one-revolution table: pose 0, scan 0
            tab = cycle_table_from_arrays(local, local, rev.step[m], rev.sensor[m], rev.range[m], rev.power_db[m],
                                          rev.rows[m], 1, sc)
            if rig == RIG_LATERATION:
                lat = lateration_points(tab, self.radar, cfg.lateration)
                lat = dataclasses.replace(lat, pose=np.full(len(lat.pose), k, np.int64))
                self._lat.append(lat)
                counts["lateration"] = int(lat.accepted.sum())
            else:
                pairs = asr_pairs(tab, cfg.asr.range_gate)
                pairs["pose"] = np.full(len(pairs["asr"]), k, np.int64)
                self._asr_pairs.append(pairs)
                self._cal_samples.append(calibration_samples(tab, pairs, cfg.asr_calibration))
                counts["asr_pairs"] = int(len(pairs["asr"]))
                if int(rev.scan) < cfg.map.raw_beam_scans:
                    r0 = tab.ranges[:, 0, :]
                    near = np.min(np.where(np.isfinite(r0), r0, np.inf), axis=1)
                    sel = np.isfinite(near)
                    bore = tab.beta[sel] + np.radians(self.scanner.asr_offset_deg) / 2
                    rr = near[sel]
                    self._raw.append({
                        "points_xy": np.column_stack([rr * np.cos(bore), rr * np.sin(bore)]),
                        "pose": np.full(int(sel.sum()), k, np.int64),
                        "half_width": np.full(int(sel.sum()), np.radians(self.radar.beam.beamwidth_deg) / 2),
                        "range": rr,
                    })
        return counts

    # ------------------------------------------------------------------------------------------ calibration
    def _estimate_calibration(self) -> AsrCalibrationEstimate:
        cat = {k: np.concatenate([c[k] for c in self._cal_samples]) if self._cal_samples else np.zeros(0)
               for k in ("gain_db", "peak_separation_deg", "separation_range_m")}
        return estimate_asr_calibration(cat["gain_db"], cat["peak_separation_deg"], self.radar.beam,
                                        self.scanner.asr_offset_deg, self.config.asr.max_angle_deg,
                                        self.config.asr_calibration, cat["separation_range_m"],
                                        self.scanner.asr_separation)

    @property
    def calibration(self) -> AsrCalibration:
        """The ASR-vs-angle table in use (learnt from the data when supported, else the nominal pair)."""
        return self._calibration.calibration

    def calibration_estimate(self) -> AsrCalibrationEstimate:
        """The current self-calibration (re-estimated whenever a pose closes)."""
        return self._calibration

    # ------------------------------------------------------------------------------------------ points
    def lateration_candidates(self) -> LaterationPoints:
        """Every lateration candidate so far (accepted or not), platform frame."""
        if not self._lat:
            return lateration_points(cycle_table_from_arrays(*([np.zeros(0)] * 7), 1, self._rev_scanner), self.radar)
        return LaterationPoints(**{f: np.concatenate([getattr(p, f) for p in self._lat]) for f in LaterationPoints.__dataclass_fields__})

    def _pairs(self) -> dict:
        if not self._asr_pairs:
            return asr_pairs(cycle_table_from_arrays(*([np.zeros(0)] * 7), 1, self._rev_scanner), 1.0) | {"pose": np.zeros(0, np.int64)}
        return {key: np.concatenate([p[key] for p in self._asr_pairs]) for key in self._asr_pairs[0]}

    def points(self, technique: Technique, calibration: AsrCalibration | None = None, shadow: bool = True,
               parallax: bool = True) -> TechniquePoints:
        """All points of ``technique`` so far (platform frame of each point's pose); calibrated ASR uses
        ``calibration`` when given, else the current (learnt or nominal) one, with the pair geometry
        (:func:`frontends.scanners.asr.parallax_angles`) unless ``parallax=False`` or ``asr.model_parallax`` is
        off; ``shadow=False`` skips the map's shadow filter."""
        mc = self.config.map
        if technique in (Technique.LATERATION, Technique.LATERATION_RAW):
            lat = self.lateration_candidates()
            r = np.hypot(lat.points_xy[:, 0], lat.points_xy[:, 1])
            hw = np.clip(lat.sigma_pd / np.maximum(r, 1e-6), np.radians(mc.min_half_width_deg), np.radians(mc.max_half_width_deg))
            sel = lat.accepted if technique is Technique.LATERATION else np.ones(len(r), bool)
            tp = TechniquePoints(lat.points_xy[sel], lat.pose[sel], hw[sel], r[sel])
            return self._shadowed(tp) if shadow else tp
        if technique is Technique.RAW_BEAM:
            d = {key: np.concatenate([p[key] for p in self._raw]) for key in self._raw[0]} if self._raw else _empty_points()
            return TechniquePoints(d["points_xy"], d["pose"], d["half_width"], d["range"])
        pairs = self._pairs()
        acfg = self.config.asr
        mode = AsrMode.ZERO if technique is Technique.ASR else AsrMode.CALIBRATED
        cal = calibration or self.calibration
        ai = None
        ccfg = self.config.asr_calibration
        if (mode is AsrMode.CALIBRATED and calibration is None and parallax and acfg.model_parallax
                and self.scanner.asr_separation > 0 and ccfg.parallax_fraction > 0):
            est = self._calibration
            ai = parallax_angles(pairs["asr"], pairs["range"], self.radar.beam, self.scanner.asr_offset_deg,
                                 acfg.max_angle_deg, est.boresight_error_deg if est.boresight_used else 0.0,
                                 est.gain_mismatch_db if est.gain_used else 0.0, self.scanner.asr_separation,
                                 ccfg.parallax_fraction)
        pts = pairs_to_points(pairs, cal, dataclasses.replace(acfg, mode=mode), ai)
        if technique is Technique.ASR:
            thr = np.array([-acfg.zero_threshold, acfg.zero_threshold])
            thr_angle = float(np.max(np.abs(cal.angle(thr)[0])))
            hw = max(thr_angle, np.radians(mc.min_half_width_deg))
        else:
            hw = np.radians(mc.asr_calibrated_half_width_deg)
        tp = TechniquePoints(pts.points_xy, pts.pose, np.full(len(pts.range), hw), pts.range)
        return self._shadowed(tp) if shadow else tp

    def _shadowed(self, tp: TechniquePoints) -> TechniquePoints:
        if not self.config.map.shadow_filter:
            return tp
        keep = shadow_mask(tp.points_xy, tp.pose, self.config.map)
        return tp.take(keep)

    def _occluder_on(self, technique: Technique, poses: np.ndarray, spec: GridSpec) -> bool:
        mc = self.config.map
        if technique is Technique.ASR_CALIBRATED and not mc.occluder_asr_calibrated:
            return self.multipath_share(poses, spec) >= mc.occluder_auto_share
        return {Technique.LATERATION: mc.occluder_lateration, Technique.ASR: mc.occluder_asr,
                Technique.ASR_CALIBRATED: mc.occluder_asr_calibrated}.get(technique, False)

    def multipath_share(self, poses_xyt: np.ndarray, spec: GridSpec) -> float:
        """Share of the ASR≈0 points the occluder filter drops at ``poses_xyt (N,3)`` on ``spec`` (0 without points):
        the label-free evidence of double reflections that switches the calibrated-ASR occluder on."""
        tp = self.points(Technique.ASR)
        if len(tp.pose) == 0:
            return 0.0
        pp = np.asarray(poses_xyt, dtype=float).reshape(-1, 3)[tp.pose]
        return float(1.0 - occluder_mask(spec, pp[:, :2], to_world(pp, tp.points_xy), self.config.map).mean())

    def _placed(self, technique: Technique, poses: np.ndarray, calibration: AsrCalibration | None = None
                ) -> tuple[TechniquePoints, np.ndarray, np.ndarray]:
        """The points of ``technique`` (see :meth:`points`) with their poses ``(M,3)`` from ``poses (N,3)`` and their
        world positions ``(M,2)``."""
        tp = self.points(technique, calibration)
        if len(tp.pose) and int(tp.pose.max()) >= len(poses):
            raise InputError(f"points of pose {int(tp.pose.max())} but only {len(poses)} poses given")
        pp = poses[tp.pose]
        return tp, pp, to_world(pp, tp.points_xy)

    def _occluded(self, technique: Technique, placed: tuple, poses: np.ndarray, spec: GridSpec
                  ) -> tuple[TechniquePoints, np.ndarray, np.ndarray]:
        """``placed`` (:meth:`_placed`) after the occluder filter of ``technique`` on ``spec``."""
        tp, pp, world = placed
        if self._occluder_on(technique, poses, spec):
            keep = occluder_mask(spec, pp[:, :2], world, self.config.map)
            pp, world, tp = pp[keep], world[keep], tp.take(keep)
        return tp, pp, world

    def _ism(self, technique: Technique) -> InverseSensorModel:
        mc = self.config.map
        if technique is Technique.RAW_BEAM:
            return mc.raw_ism
        if technique is Technique.ASR_CALIBRATED:
            return dataclasses.replace(mc.ism, thickness=mc.asr_calibrated_thickness)
        return mc.ism

    def _support_keep(self, technique: Technique, tp: TechniquePoints, pp: np.ndarray, world: np.ndarray,
                      spec: GridSpec, ratio: float, mc: ScannerMapConfig | None = None) -> np.ndarray:
        mc = mc or self.config.map
        occupied = _beam_grid(spec, pp, world, tp.half_width, self._ism(technique)).probability().reshape(-1) >= mc.support_occupied
        return support_occluder_mask(spec, pp[:, :2], world, tp.pose, occupied, ratio, mc)

    def ghost_share(self, poses_xyt: np.ndarray, spec: GridSpec) -> float:
        """Share of the ASR≈0 points (after their occluder) the support occluder at ``support_signal_ratio`` drops
        at ``poses_xyt (N,3)`` on ``spec`` (0 without points): the evidence that switches it on for calibrated ASR.
        Measured without the large-component condition (``support_min_component``), as its threshold was chosen."""
        poses = np.asarray(poses_xyt, dtype=float).reshape(-1, 3)
        tp, pp, world = self._occluded(Technique.ASR, self._placed(Technique.ASR, poses), poses, spec)
        if len(tp.pose) == 0:
            return 0.0
        mc = dataclasses.replace(self.config.map, support_min_component=0)
        return float(1.0 - self._support_keep(Technique.ASR, tp, pp, world, spec, mc.support_signal_ratio, mc).mean())

    def _support_on(self, technique: Technique, poses: np.ndarray, spec: GridSpec) -> bool:
        mc = self.config.map
        if technique is not Technique.ASR_CALIBRATED:
            return False
        if mc.support_asr_calibrated:
            return True
        return mc.support_auto and self.ghost_share(poses, spec) >= mc.support_auto_share

    def map(
        self, technique: Technique, poses_xyt: np.ndarray | None = None, spec: GridSpec | None = None,
        calibration: AsrCalibration | None = None,
    ) -> tuple[GridSpec, LogOddsGrid]:
        """Occupancy grid of ``technique`` at ``poses_xyt (N,3)`` (default: the current trajectory); the extent is
        taken from the points and poses themselves unless ``spec`` is given (``calibration``: see :meth:`points`).
        The occluder filter (:class:`ScannerMapConfig`) runs here, on the points moved to these poses. The same map
        with the cells the span fill inferred: :meth:`map_layers`."""
        m = self.map_layers(technique, poses_xyt, spec, calibration)
        return m.spec, m.grid

    def map_layers(
        self, technique: Technique, poses_xyt: np.ndarray | None = None, spec: GridSpec | None = None,
        calibration: AsrCalibration | None = None,
    ) -> ScannerMap:
        """:meth:`map` as a :class:`ScannerMap`, which also says which occupied cells the span fill inferred."""
        poses = self.trajectory() if poses_xyt is None else np.asarray(poses_xyt, dtype=float).reshape(-1, 3)
        placed = self._placed(technique, poses, calibration)
        if spec is None:
            spec = grid_spec_from_points(placed[2], poses, self.config.map)
        tp, pp, world = self._occluded(technique, placed, poses, spec)
        if self._support_on(technique, poses, spec):
            keep = self._support_keep(technique, tp, pp, world, spec, self.config.map.support_ratio)
            pp, world, tp = pp[keep], world[keep], tp.take(keep)
        mc = self.config.map
        ism = self._ism(technique)
        grid = _beam_grid(spec, pp, world, tp.half_width, ism)
        if technique is Technique.ASR_CALIBRATED and mc.wall_bridge_gap > 0:
            occupied = grid.probability().reshape(-1) >= mc.support_occupied
            spans = wall_spans(spec.centers_xy().reshape(-1, 2)[occupied], spec.resolution, mc)
            keep = ~behind_span_mask(pp[:, :2], world, spans, mc.occluder_start, mc.occluder_margin)
            if not keep.all():  # the map again without the returns from behind a wall
                pp, world, tp = pp[keep], world[keep], tp.take(keep)
                grid = _beam_grid(spec, pp, world, tp.half_width, ism)
        filled = np.zeros(0, dtype=np.int64)
        if technique is Technique.ASR_CALIBRATED and mc.wall_fill_gap > 0:
            lo = grid.logodds.reshape(-1).copy()
            measured = spec.centers_xy().reshape(-1, 2)[grid.probability().reshape(-1) >= mc.support_occupied]
            fill_cfg = dataclasses.replace(mc, wall_bridge_gap=mc.wall_fill_gap)
            filled = span_gap_cells(spec, lo, wall_spans(measured, spec.resolution, fill_cfg), ism.l_occ,
                                    mc.wall_fill_max_free)
            if mc.corner_fill_gap > 0:  # every straight wall of the rectilinear frame, one piece or more
                walls = principal_walls(wall_spans(measured, spec.resolution, fill_cfg, min_pieces=1,
                                                   min_length=mc.wall_confirm_length))
                legs = corner_legs(walls, mc.corner_fill_gap)
                filled = np.union1d(filled, span_gap_cells(spec, lo, legs, ism.l_occ, mc.wall_fill_max_free))
            lo[filled] = ism.l_occ
            grid.logodds = lo.reshape(spec.shape)
            # the written map shows what the F1 scores: an inferred cell is occupied, not unknown
            grid.observed.reshape(-1)[filled] = True
        n_min = mc.min_component_cells
        if technique is Technique.ASR_CALIBRATED and n_min > 0:
            occ = grid.probability().reshape(-1) >= self.config.map.support_occupied
            small = occ & (component_sizes(spec, occ) < n_min)
            lo = grid.logodds.reshape(-1).copy()
            lo[small] = 0.0  # unknown: a small isolated blob is not evidence of a surface
            grid.logodds = lo.reshape(spec.shape)
        return ScannerMap(spec, grid, filled[grid.logodds.reshape(-1)[filled] != 0.0])  # the pruning resets to 0

    # ------------------------------------------------------------------------------------------ SLAM
    @property
    def n_poses(self) -> int:
        """Scan poses seen so far (closed or not)."""
        return 0 if self._current_pose is None else self._current_pose + 1

    def known_poses(self) -> np.ndarray:
        """The known poses given so far ``(N,3)`` (NaN rows where none was given)."""
        out = np.full((self.n_poses, 3), np.nan)
        for k, v in self._known.items():
            out[k] = v
        return out

    def trajectory(self) -> np.ndarray:
        """Current pose estimates ``(N,3)`` of every pose seen: SLAM where closed, odometry-predicted after the last
        closed pose, the known poses when there is no odometry."""
        n = self.n_poses
        if n == 0:
            return np.zeros((0, 3))
        if not self._odometry:
            return self.known_poses()
        out = np.full((n, 3), np.nan)
        last = None
        for k in range(n):
            if self._backend is not None and self._backend.has_pose(k):
                out[k] = self._backend.pose(k)
                last = k
            elif last is not None and k in self._odometry and last in self._odometry:
                out[k] = se2.compose(out[last], se2.between(self._odometry[last], self._odometry[k]))
            elif k in self._odometry:
                out[k] = self._odometry[k]
        return out

    def _close_pose(self, k: int) -> None:
        if k in self._closed:
            return
        self._closed.append(k)
        self._calibration = self._estimate_calibration()
        sc = self.config.slam
        if not sc.enabled or k not in self._odometry:
            return
        # matching keeps every point (measured: the filter hurt CSM) and the co-located ASR inversion (measured on the
        # tuned-on 2 m hallway seed 1: with the parallax inversion SLAM went 0.673 -> 0.841 m)
        tp = self.points(sc.technique, shadow=False, parallax=False)
        pts = _voxel_thin(tp.points_xy[tp.pose == k], sc.voxel)
        self._scans[k] = Scan(pts) if len(pts) >= sc.min_points else None
        odo = self._odometry
        if self._backend is None:
            self._backend = Backend(self.config.backend)
            self._closed_slam.append(k)
            self._backend.add_pose(k, odo[k])
            self._backend.add_prior(k, odo[k], np.diag([1e-6, 1e-6, 1e-8]))
            self._backend.update()
            self._prev = k
            return
        j = self._prev
        delta = se2.between(odo[j], odo[k])
        dist = float(np.hypot(delta[0], delta[1]))
        sxy = max(sc.odo_sigma_xy_per_m * dist, sc.odo_sigma_floor)
        sth = max(sc.odo_sigma_theta_per_m * dist, sc.odo_sigma_floor)
        b = self._backend
        self._slam_counts["steps"] += 1
        self._closed_slam.append(k)
        b.add_pose(k, se2.compose(b.pose(j), delta))
        b.add_odometry(j, k, delta, np.diag([sxy**2, sxy**2, sth**2]))
        self._factors.append((j, k, delta, np.diag([sxy**2, sxy**2, sth**2]), "odometry"))
        closed_slam = [i for i in self._closed[:-1] if b.has_pose(i)]
        refs = [i for i in closed_slam[-sc.submap_scans:] if self._scans.get(i) is not None]
        self._matched = False
        if self._scans[k] is not None and j in refs:
            if len(refs) == 1:
                res = match_scan_to_scan(self._scans[j], self._scans[k], delta, self._matcher, table_config=self._table_cfg)
            else:
                sub = Submap(b.pose(j), SubmapConfig(max_scans=len(refs), table=self._table_cfg), anchor_index=j)
                for i in refs:
                    sub.insert(self._scans[i], b.pose(i), index=i)
                res = self._matcher.match(self._scans[k], sub.table, delta)
            self._slam_counts["matches"] += 1
            self._slam_counts["degenerate_matches"] += int(np.any(res.degenerate))
            odo_cov = np.diag([sxy**2, sxy**2, sth**2])
            diff = se2.between(delta, res.pose)
            d2 = float(diff @ np.linalg.solve(odo_cov + res.covariance, diff))
            # information of the match in odometry-whitened coordinates: > 1 in a direction = tighter than odometry
            w = np.sqrt(odo_cov)
            info = w @ np.linalg.inv(res.covariance) @ w
            ratio = float(np.linalg.eigvalsh(0.5 * (info + info.T)).max())
            if d2 > sc.gate_chi2:
                self._slam_counts["rejected_gate"] += 1
            elif ratio < sc.min_information_ratio:
                self._slam_counts["rejected_information"] += 1
            else:
                b.add_between(j, k, res.pose, res.covariance)
                self._factors.append((j, k, res.pose, res.covariance, "match"))
                self._slam_counts["used_matches"] += 1
                self._matched = True
        b.update()
        self._prev = k

    def _answer(self, counts: dict) -> ScannerEstimate:
        nan3 = np.full(3, np.nan)
        if not self._closed:
            return ScannerEstimate(-1, nan3, np.full((3, 3), np.nan), False, counts)
        k = self._closed[-1]
        b = self._backend
        if b is not None and b.has_pose(k):
            return ScannerEstimate(k, b.pose(k), b.marginal_covariance(k), self._matched, counts)
        pose = self._known.get(k, nan3)
        return ScannerEstimate(k, pose, np.full((3, 3), np.nan), False, counts)

    def finish(self) -> ScannerSlamResult:
        """Close the last pose and return every technique's points, the lateration candidates and the trajectory."""
        if self._current_pose is not None:
            self._close_pose(self._current_pose)
        techs = {t: self.points(t) for t in TECHNIQUES}
        info = {"technique": self.config.slam.technique.value, **self._slam_counts, "stopped": False, "reason": "",
                "closures": 0}
        slam_poses = None
        if self._backend is not None:
            slam_poses = self._accept(info)
            if info["stopped"]:
                slam_poses = self._odometry_trajectory()
        return ScannerSlamResult(techs, self.lateration_candidates(), slam_poses, info, self._calibration)

    def _accept(self, info: dict) -> np.ndarray:
        """Closure pass and acceptance (see :class:`ScannerSlamConfig`): returns the SLAM trajectory with the
        closures; fills ``info`` and sets ``info["stopped"]`` (with the reason) when it cannot be trusted. With
        ``slam.wall_headings`` the validated wall headings are in every optimum."""
        sc = self.config.slam
        chain, odo = self.trajectory(), self._odometry_trajectory()
        self._wall_priors = []
        if sc.wall_headings:
            self._wall_priors = self._validated_headings(self._wall_heading_priors(odo, info), chain, odo, info)
            info["wall_headings_used"] = bool(self._wall_priors)
        return self._accept_closures(info, chain, odo)

    def _validated_headings(self, priors: list[tuple[int, float]], chain: np.ndarray, odo: np.ndarray,
                            info: dict) -> list[tuple[int, float]]:
        """The wall headings' own two-fold cross-validation: the online graph (odometry, used matches) with every
        other heading must predict the rest better than the odometry does, and the odometry's headings must be
        rejected by them (summed squared residuals over ``wall_heading_sigma_deg``² above the ``validation_quantile``
        quantile of chi² with one dof per heading, the walls' frame set at the median offset of the other fold);
        when the held-out headings scatter more than that sigma (mean squared normalised residual > 1) the variance
        is widened by that factor, in this test and in the optimum. Returns ``priors``, or ``[]`` when they fail or
        are fewer than ``min_validation_pairs``."""
        sc = self.config.slam
        if len(priors) < sc.min_validation_pairs:
            return []
        from scipy.stats import chi2

        var = np.radians(sc.wall_heading_sigma_deg) ** 2
        k_all, h_all = np.array([k for k, _ in priors]), np.array([h for _, h in priors])

        def score(traj: np.ndarray, test: slice, train: slice) -> float:
            # residuals of the test headings, the walls' frame at the median offset of the train headings
            r = se2.wrap(traj[k_all, 2] - h_all)
            return float(np.sum(se2.wrap(r[test] - np.median(r[train])) ** 2) / var)

        d_slam = d_odo = 0.0
        self._wall_scale = 1.0
        for f in (0, 1):
            test, train = slice(f, None, 2), slice(1 - f, None, 2)
            self._wall_priors = priors[train]
            d_slam += score(self._optimise([], chain), test, train)
            d_odo += score(odo, test, train)
        self._wall_priors = []
        # the headings' own scatter: held-out residuals wider than wall_heading_sigma_deg widen the sigma (never
        # narrow it), in the rejection test and in the optimum
        scale = max(1.0, d_slam / len(priors))
        self._wall_scale = scale
        limit = float(chi2.ppf(sc.validation_quantile, len(priors)))
        info.update({"wall_validation_slam": d_slam, "wall_validation_odometry": d_odo, "wall_validation_limit": limit,
                     "wall_sigma_scale": scale})
        return priors if d_odo / scale > limit and d_slam < (1.0 - sc.min_validation_gain) * d_odo else []

    def _accept_closures(self, info: dict, chain: np.ndarray, odo: np.ndarray) -> np.ndarray:
        """The closures' pass and acceptance of :meth:`_accept`."""
        sc = self.config.slam
        pairs = (self.pair_residuals({"slam": chain, "odometry": odo}, sc.closure_min_gap, sc.closure_max_distance,
                                     sc.closure_window_xy, sc.closure_window_theta_deg) if sc.closures else [])
        info["closure_candidates"] = len(pairs)
        pairs = [p for p in pairs if self._closure_usable(p, odo)]
        info["odometry_only_poses"] = self._odometry_only(pairs)
        steps, used = self._slam_counts["steps"], self._slam_counts["used_matches"]
        info["closures"] = len(pairs)
        n_con = used + len(pairs)
        need, need_n = sc.min_match_fraction, sc.min_used_matches
        if steps == 0 or n_con < need * steps or n_con < need_n:
            info["stopped"] = True
            info["reason"] = (f"too few constraints: {used} of {steps} pose steps got a match that agrees with the "
                              f"odometry and is tighter than it, {len(pairs)} non-adjacent pose pairs matched (need "
                              f"{need:.0%} of the steps and at least {need_n}); trajectory = odometry")
            return chain
        final = self._validated(pairs, chain, info) if sc.closures else chain
        if not info["stopped"] and sc.consistency_check:
            self._accept_by_consistency(final, info)
        return final

    def _wall_heading_priors(self, odo: np.ndarray, info: dict) -> list[tuple[int, float]]:
        """``slam.wall_headings``: a heading measurement per graph pose from the walls' direction (:func:`wall_direction`
        of its matched points, modulo 90 degrees), in a frame whose heading is that of the first pose's walls seen at
        its odometry heading: pose ``k`` faces ``theta_0 + d_0 - d_k`` plus the multiple of 90 degrees nearest the
        heading predicted for it (the previous pose's, measured or predicted, plus the odometry step); the first pose
        itself faces ``theta_0``. A measurement more than ``wall_heading_gate_deg`` from that prediction is dropped (a
        pose whose strongest lines are not the walls). Returns ``[(k, heading)]``; ``info`` gets the counts. In the
        optimum (:meth:`_optimise`) the headings are relative to one more node, the walls' frame, whose heading is
        free (so the first pose's own wall direction is one measurement among the others, not the reference), each
        with ``wall_heading_sigma_deg`` and a Huber kernel."""
        sc = self.config.slam
        poses = self._closed_slam
        dirs = {k: wall_direction(self._scans[k].points_xy) for k in poses if self._scans.get(k) is not None}
        out: list[tuple[int, float]] = []
        rejected = 0
        if poses[0] in dirs:
            quarter, gate = np.pi / 2, np.radians(sc.wall_heading_gate_deg)
            world = odo[poses[0], 2] + dirs[poses[0]]
            est, prev = float(odo[poses[0], 2]), poses[0]
            out.append((prev, est))
            for k in poses[1:]:
                est, prev = est + se2.wrap(odo[k, 2] - odo[prev, 2]), k
                if k not in dirs:
                    continue
                meas = world - dirs[k]
                meas += quarter * np.round((est - meas) / quarter)
                if abs(meas - est) > gate:
                    rejected += 1
                    continue
                out.append((k, float(meas)))
                est = float(meas)
        info["wall_headings"], info["wall_headings_rejected"] = len(out), rejected
        return out

    def _odometry_only(self, pairs: list[dict]) -> list[int]:
        """The graph's poses that neither a used chain match nor one of ``pairs`` (the usable closures) touches. The
        returned trajectory places them by the odometry steps alone: in a tail after the last touched pose exactly on
        the odometry increments from it (the batch optimum leaves those steps' residuals at zero, so re-anchoring them
        there changes nothing), inside a closure's span by the noise model's share of that closure's correction."""
        touched = {k for i, j, _, _, kind in self._factors if kind == "match" for k in (i, j)}
        touched |= {k for p in pairs for k in p["pair"]}
        return [k for k in self._closed_slam[1:] if k not in touched]  # the first pose is held by the prior

    def _closure_usable(self, pair: dict, odo: np.ndarray) -> bool:
        """A closure passes the chain matches' two rules against the odometry between its poses (covariance
        propagated along the odometry steps): it agrees with it (``gate_chi2``) and adds information
        (``min_information_ratio``)."""
        sc = self.config.slam
        a, b = pair["pair"]
        steps = {k: (j, z, cov) for j, k, z, cov, kind in self._factors if kind == "odometry"}
        cov_ab, k, after = np.zeros((3, 3)), b, np.zeros(3)  # after: the relative pose from k to b
        while k != a:
            if k not in steps:
                return False
            j, z, cov = steps[k]
            ad = se2.adjoint(se2.inverse(after))  # x_j^-1 x_b = z_k * after; a step's noise moved to b's tangent
            cov_ab = cov_ab + ad @ cov @ ad.T
            after = se2.compose(z, after)
            k = j
        rel = se2.between(odo[a], odo[b])
        diff = se2.between(rel, pair["match"])
        diff[2] = se2.wrap(diff[2])
        d2 = float(diff @ np.linalg.solve(cov_ab + pair["cov"], diff))
        w = _sqrtm_psd(cov_ab)
        info = w @ np.linalg.inv(pair["cov"]) @ w
        ratio = float(np.linalg.eigvalsh(0.5 * (info + info.T)).max())
        pair["gate_d2"], pair["information_ratio"] = d2, ratio
        return d2 <= sc.gate_chi2 and ratio >= sc.min_information_ratio

    def _validated(self, pairs: list[dict], chain: np.ndarray, info: dict) -> np.ndarray:
        """The closures' cross-validation against the odometry (see :class:`ScannerSlamConfig`); the trajectory
        with every closure, or ``chain`` with ``info["stopped"]`` set."""
        sc = self.config.slam
        if len(pairs) < sc.min_validation_pairs:
            info["stopped"] = True
            info["reason"] = (f"no independent check: {len(pairs)} non-adjacent pose pairs (>= {sc.closure_min_gap} "
                              f"apart, <= {sc.closure_max_distance} m) matched (need {sc.min_validation_pairs}); "
                              "trajectory = odometry")
            return chain
        # two-fold cross-validation: the graph with one half of the closures must predict the other half's
        # relative poses better than the odometry does
        from scipy.stats import chi2

        d_slam = d_odo = 0.0
        for f in (0, 1):
            test, train = pairs[f::2], pairs[1 - f::2]
            t = self._optimise(train, chain)
            d_slam += sum(_pair_d2(p, t) for p in test)
            d_odo += sum(p["d2"]["odometry"] for p in test)
        dof = int(sum(3 - p["degenerate"] for p in pairs))  # the axes the closures constrain
        limit = float(chi2.ppf(sc.validation_quantile, dof))
        info.update({"validation_slam": d_slam, "validation_odometry": d_odo, "validation_pairs": len(pairs),
                     "validation_dof": dof, "validation_limit": limit})
        if not d_odo > limit:
            info["stopped"] = True
            info["reason"] = (f"odometry not shown wrong: the {len(pairs)} non-adjacent pose matches agree with the "
                              f"odometry (chi2 {d_odo:.1f} <= {limit:.1f}, the {sc.validation_quantile:.0%} quantile "
                              f"for {dof} dof), so SLAM has no evidence to move it; trajectory = odometry")
            return chain
        if not d_slam < (1.0 - sc.min_validation_gain) * d_odo:
            info["stopped"] = True
            info["reason"] = (f"not better than odometry on held-out pose pairs: with half of the {len(pairs)} "
                              f"non-adjacent matches in the graph, the other half disagree with SLAM by chi2 "
                              f"{d_slam:.1f} vs {d_odo:.1f} with odometry (need {1 - sc.min_validation_gain:.0%} of it "
                              "or less); trajectory = odometry")
            return chain
        axes = max(3 - p["degenerate"] for p in pairs)
        info["closure_max_axes"] = axes
        if axes < sc.closure_min_axes and sc.closure_hold_headings:
            return self._held_headings(pairs, chain, info, d_odo)
        if axes < sc.closure_min_axes:
            info["stopped"] = True
            info["reason"] = (f"closures observe one axis each: each of the {len(pairs)} non-adjacent pose matches "
                              f"constrains at most {axes} of x, y, heading (need {sc.closure_min_axes} in one), so "
                              "they cannot tell a heading error from a length error and the optimum would bend the "
                              "heading by the odometry noise model alone; trajectory = odometry")
            return chain
        return self._optimise(pairs, chain)

    def _held_headings(self, pairs: list[dict], chain: np.ndarray, info: dict, d_odo: float) -> np.ndarray:
        """``slam.closure_hold_headings``: the optimum of single-axis closures with every heading held at the
        chain's (the closures move the positions only), cross-validated two-fold like the closures themselves; the
        held optimum, or ``chain`` with ``info["stopped"]`` set when it does not predict the held-out closures better
        than the odometry."""
        sc = self.config.slam
        d_held = 0.0
        for f in (0, 1):
            t = self._optimise(pairs[1 - f::2], chain, hold_headings=True)
            d_held += sum(_pair_d2(p, t) for p in pairs[f::2])
        info["validation_held_headings"] = d_held
        if not d_held < (1.0 - sc.min_validation_gain) * d_odo:
            info["stopped"] = True
            info["reason"] = (f"closures observe one axis each and, with the headings held at the chain's, the held-out "
                              f"closures disagree with SLAM by chi2 {d_held:.1f} vs {d_odo:.1f} with odometry; "
                              "trajectory = odometry")
            return chain
        info["headings_held"] = True
        return self._optimise(pairs, chain, hold_headings=True)

    def _optimise(self, closures: list[dict], initial_xyt: np.ndarray, hold_headings: bool = False) -> np.ndarray:
        """Batch optimum of the online graph (prior, odometry, used matches) plus ``closures``, from ``initial_xyt``;
        ``hold_headings``: every heading held at ``initial_xyt``'s (a 0.001 rad prior, positions free)."""
        b = Backend(self.config.backend)
        first = self._closed_slam[0]
        for k in self._closed_slam:
            b.add_pose(k, initial_xyt[k])
        b.add_prior(first, self._odometry[first], np.diag([1e-6, 1e-6, 1e-8]))
        if hold_headings:
            for k in self._closed_slam[1:]:
                b.add_prior(k, initial_xyt[k], np.diag([1e6, 1e6, 1e-6]))
        if self._wall_priors:  # the walls' frame: one more node, its heading free (headings relative to it)
            var = np.radians(self.config.slam.wall_heading_sigma_deg) ** 2 * self._wall_scale
            walls = max(self._closed_slam) + 1
            b.add_pose(walls, np.zeros(3))
            for k, heading in self._wall_priors:
                b.add_between(walls, k, np.array([initial_xyt[k, 0], initial_xyt[k, 1], heading]),
                              np.diag([1e6, 1e6, var]), robust=Robust(RobustKernel.HUBER, 1.345))
        for i, j, z, cov, _ in self._factors:
            b.add_between(i, j, z, cov)
        robust = None if self.config.slam.closure_robust == "none" else self.config.slam.closure_robust
        for p in closures:
            b.add_between(p["pair"][0], p["pair"][1], p["match"], p["cov"], robust=robust, kind="loop")
        res = b.optimize_batch(from_initial=True)
        out = initial_xyt.copy()
        real = res.indices < len(out)
        out[res.indices[real]] = res.poses_xyt[real]
        return out

    def _accept_by_consistency(self, slam_poses: np.ndarray, info: dict) -> None:
        """The label-free acceptance test of :class:`ScannerSlamConfig`; fills ``info`` (and stops SLAM)."""
        sc = self.config.slam
        tp = self.points(sc.consistency_technique)
        args = (sc.consistency_min_gap, sc.consistency_max_distance, sc.consistency_tolerance, sc.voxel)
        c_slam, pairs = cross_pose_consistency(tp, slam_poses, *args)
        c_odo, _ = cross_pose_consistency(tp, self._odometry_trajectory(), *args)
        info.update({"consistency_slam": c_slam, "consistency_odometry": c_odo, "consistency_pairs": pairs})
        what = (f"{sc.consistency_technique.value} points of poses >= {sc.consistency_min_gap} apart agree within "
                f"{sc.consistency_tolerance} m")
        if pairs < sc.min_consistency_pairs:
            info["stopped"] = True
            info["reason"] = (f"no independent check: {pairs} pose pairs >= {sc.consistency_min_gap} apart in the "
                              f"sequence overlap within {sc.consistency_max_distance} m (need "
                              f"{sc.min_consistency_pairs}); trajectory = odometry")
        elif not c_slam >= (1.0 + sc.min_consistency_gain) * c_odo:
            info["stopped"] = True
            info["reason"] = (f"not more consistent than odometry: {what} for {c_slam:.1%} at the SLAM poses vs "
                              f"{c_odo:.1%} at the odometry poses (need +{sc.min_consistency_gain:.0%}); "
                              "trajectory = odometry")

    def pair_residuals(self, trajectories: dict, min_gap: int, max_distance: float, window_xy: float,
                       window_theta_deg: float) -> list[dict]:
        """Direct CSM matches of non-adjacent pose pairs, scored against each trajectory of ``trajectories``
        (name -> ``poses_xyt (N,3)``). Pairs ``i < j`` with ``j - i >= min_gap`` whose relative pose is at most
        ``max_distance`` m in every trajectory; each match is seeded at the mean of the trajectories' relative poses
        with a window of ``window_xy`` m / ``window_theta_deg`` plus their spread, so no trajectory is favoured.
        Per pair: ``{"pair", "match", "cov", "d2": {name: Mahalanobis² of the trajectory's relative pose under the
        match covariance}}``; matches degenerate on every axis are left out (they constrain nothing)."""
        out = []
        keys = sorted(k for k, s in self._scans.items() if s is not None)
        for a in keys:
            for b in keys:
                if b - a < min_gap:
                    continue
                rels = np.array([se2.between(t[a], t[b]) for t in trajectories.values()])
                if np.any(np.hypot(rels[:, 0], rels[:, 1]) > max_distance) or not np.all(np.isfinite(rels)):
                    continue
                th0 = float(np.arctan2(np.mean(np.sin(rels[:, 2])), np.mean(np.cos(rels[:, 2]))))
                seed = np.array([rels[:, 0].mean(), rels[:, 1].mean(), th0])
                spread = np.abs(rels - seed)
                spread[:, 2] = np.abs(se2.wrap(rels[:, 2] - th0))
                win = SearchWindow(window_xy + float(spread[:, 0].max()), window_xy + float(spread[:, 1].max()),
                                   np.radians(window_theta_deg) + float(spread[:, 2].max()))
                res = match_scan_to_scan(self._scans[a], self._scans[b], seed, self._matcher,
                                         table_config=self._table_cfg, window=win)
                if np.all(res.degenerate):
                    continue
                p = {"pair": (a, b), "match": res.pose, "cov": res.covariance,
                     "degenerate": int(np.sum(res.degenerate))}
                p["d2"] = {name: _pair_d2(p, t) for name, t in trajectories.items()}
                out.append(p)
        return out

    def _odometry_trajectory(self) -> np.ndarray:
        """The odometry of every pose, in the frame of the trajectory (anchored at the first odometry pose)."""
        return np.array([self._odometry.get(k, np.full(3, np.nan)) for k in range(self.n_poses)])
