"""Multipath false-detection revision (seed paper 000, §3–§4), with the extra evidence a real tunnel needs.

Given the detections of a log and pass-1 poses, every detection is classified as ``true``, ``reliable_false`` or
``false`` with a weight in [0, 1] for the next scan-matching pass:

* **Azimuth scattering angle signature** (eqs. 7–9): detections are mapped to a world grid; for every cell, the
  azimuth from the radar position of each scan that hit it; ``θ_range = max − min`` (angles taken relative to the
  cell's circular mean direction, so the spread never wraps). A real scatterer is seen from many positions; a
  multipath ghost (range stretched by ``0.5·(n−1)·R3``, eq. 4) lands in a different cell each scan.
* **Visibility-normalised hit ratio**: distinct scans that hit the cell (or its 8 neighbours, to absorb the
  azimuth noise of one sensor) divided by the scans in whose field of view the cell lay. Ghosts of the same car
  from hundreds of scans can overlap and so gain a wide ``θ_range``, but each cell is still hit in only a small share
  of the scans that could have seen it.
* **Line-of-sight range consistency + RCS**: in the same scan, a detection at (nearly) the same azimuth and a
  shorter range that is stronger is the eq.-4 parent; the farther, weaker one is its multipath image.
* **Faint echoes** (:func:`faint_echoes`): the images the shadow gate misses, farther (>= 3 σ_r) and much weaker
  (>= 5 dB) than a detection of the same scan within the *estimated* azimuth-noise gate (up to 3°); beyond the
  shadow gate's 2° only where the world cell votes for it (a persistent scatterer is mostly seen without a parent).
* **Doppler consistency**: detections whose radial velocity disagrees with the scan's robust ego-velocity fit
  (``frontends.doppler``) are moving objects or ghosts with an inconsistent path-length rate.
* **Tunnel-wall model**: straight walls are fitted by RANSAC to confirmed detections; detections beyond a wall, seen
  from the radar (wall-mirror images, the paper's points outside the red box), are rejected.
* **The sensor as the log shows it** (label-free): the azimuth-noise scale of the datasheet table and the range σ
  from the spread of repeated world-frame returns of persistent scatterers (:func:`estimate_sensor_noise`), and the
  detection probability of a scatterer from its RCS and range plus the floors of scans that hit the per-cycle
  detection cap (:func:`estimate_detection_model`), so the hit ratio counts the detections a cell could have
  produced, not every scan that had it in view.

HTMR (hard threshold): every flagged detection is ``false`` with weight 0. STMR (soft threshold): a detection
flagged only by the signature tests (θ_range / hit ratio) that lies at the same range as a confirmed scatterer and
within the radar's angular-accuracy Gaussian around it (σ from the sensor table at that azimuth) is
``reliable_false`` with weight ``exp(−½ (Δa/σ_a)²)`` (or that lies on a fitted wall, weighted by its distance to
it); the rest are ``false``. Physically inconsistent detections
(behind a wall, shadowed by a stronger return, wrong Doppler) are never rescued.

A density-based outlier filter (DBSCAN-style neighbourhood count over all scans) is provided as the baseline.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field

import numpy as np

from fgslam import se2
from fgslam._kdtree import cKDTree
from fgslam.errors import ConfigError, InputError
from fgslam.grid import GridSpec
from fgslam.types import Rail
from frontends.sensor import RadarSensorModel

__all__ = [
    "DetectionClass",
    "RevisionMode",
    "Evidence",
    "MultipathConfig",
    "Wall",
    "Signature",
    "Classification",
    "scattering_signature",
    "visible_scan_counts",
    "visibility_hit_ratio",
    "DetectionModel",
    "estimate_detection_model",
    "untruncated_mean",
    "NoiseEstimate",
    "estimate_sensor_noise",
    "shadowed_by_stronger",
    "faint_echoes",
    "fit_walls",
    "behind_walls",
    "wall_distance",
    "stmr_weights",
    "classify_detections",
    "density_baseline",
    "point_statistics",
]


class DetectionClass(enum.Enum):
    TRUE = "true"
    RELIABLE_FALSE = "reliable_false"
    FALSE = "false"


class RevisionMode(enum.Enum):
    HTMR = "htmr"  # hard threshold: every flagged detection is removed
    STMR = "stmr"  # soft threshold: flagged detections consistent with the angular-accuracy model are kept, weighted


class Evidence(enum.IntFlag):
    """Why a detection was flagged (a bit set per detection)."""

    NONE = 0
    NARROW_ANGLE = 1  # θ_range of its cell below the hard threshold (paper eq. 9)
    SPARSE = 2  # visibility-normalised hit ratio below threshold
    SHADOWED = 4  # behind a stronger detection at the same azimuth in the same scan (eq. 4 image)
    DOPPLER = 8  # radial velocity inconsistent with the scan's ego-velocity
    BEHIND_WALL = 16  # beyond a fitted tunnel wall as seen from the radar
    ECHO = 32  # a faint echo farther along the ray of a much stronger detection of the same scan (eq. 4, n >= 3)

    @classmethod
    def signature(cls) -> "Evidence":
        """The flags STMR may rescue: the statistical signature tests, not the physical contradictions."""
        return cls.NARROW_ANGLE | cls.SPARSE


@dataclass(frozen=True)
class MultipathConfig:
    """Thresholds of the multipath revision (all documented in the issue note with the reason for each value).

    ``cell_size`` (m) is the signature grid. ``theta_min_deg`` is the HTMR hard threshold on θ_range.
    ``min_hit_ratio`` is the visibility-normalised hit-ratio threshold (``use_hit_ratio``), counted over a
    ``(2·ratio_neighbourhood+1)²`` block of cells. ``shadow_*``: a detection is shadowed when a detection of the same
    scan lies within ``min(shadow_sigmas·σ_a, shadow_window_deg)`` in azimuth, at least ``shadow_margin`` m closer
    and not weaker by more than ``shadow_rcs_db`` dB (negative: at least that much stronger), and at most
    ``shadow_max_excess`` m closer (an eq.-4 image lies ``0.5·(n−1)·R3``, a few metres, behind its parent; a return
    9 m behind a cable tray is not its image); a shadowed detection that passes both signature tests is not
    flagged in a world cell where fewer than ``shadow_cell_share`` of the detections are shadowed (an image slides
    along its parent's ray and fills its cells with images; a scatterer persists and is hidden from a few positions
    only; 0: off, the default). ``echo_*`` (``use_echo``): the faint-echo test, a second gate
    of the same kind for the multipath images the shadow gate misses: within ``min(shadow_sigmas·√2·σ_a,
    echo_window_deg)`` (σ_a from the estimated table), at least ``echo_margin`` m farther and at least
    ``echo_rcs_db`` dB weaker than a detection of the same scan (every extra body-ground bounce loses energy); beyond
    the shadow gate's window it counts only in world cells where at least ``echo_cell_share`` of the detections have
    such a parent (a persistent scatterer is mostly seen without one). ``doppler_sigmas``: Doppler residual gate (needs the per-scan
    ego-velocity). Walls: up to ``max_walls`` RANSAC lines with ``wall_min_inliers`` inliers within
    ``wall_inlier_distance`` m, at least ``wall_min_length`` m long without gaps over ``wall_max_gap`` m, with at
    most ``wall_max_behind`` × its inliers of confirmed detections behind it, and within ``wall_max_angle_deg`` of the track
    direction; a detection more than ``max(wall_margin, wall_margin_sigmas·σ_n)`` m beyond a wall is rejected, σ_n
    its own position σ along the wall's normal, so a lamp on the wall seen at a wide azimuth is not taken for a
    mirror image (``wall_margin_sigmas`` 0: the fixed margin alone). STMR: a flagged detection is
    reliable when a confirmed cell lies within ``stmr_range_tolerance`` m in range and its Gaussian weight in
    azimuth is at least ``exp(-½ stmr_sigmas²)``. ``max_passes``: classify/match iterations in the pipeline.
    ``estimate_noise``: the azimuth table is scaled by the factor estimated from the log
    (:func:`estimate_sensor_noise` on the detections of cells seen over at least ``noise_min_theta_deg`` that no
    other test flagged; never below the datasheet). ``detection_model``: the hit ratio's denominator is the
    expected number of detections (:func:`estimate_detection_model`) instead of the in-view scan count;
    ``detection_truncation`` (opt-in): from each cell's mean RCS corrected for the looks the detection limit hid
    (:func:`untruncated_mean`); with ``truncation_in_front`` (opt-in) that correction only takes the SPARSE flag off
    detections in front of every fitted wall's whole line (a wall-mirror image beyond the stretch where the far
    wall was fitted keeps it). The opt-in settings and why they are off: ``benchmarks/results/multipath_kept.md``.
    """

    mode: RevisionMode = RevisionMode.STMR
    cell_size: float = 0.2
    theta_min_deg: float = 2.0
    use_hit_ratio: bool = True
    min_hit_ratio: float = 0.08
    ratio_neighbourhood: int = 1
    use_shadow: bool = True
    shadow_sigmas: float = 3.0
    shadow_window_deg: float = 2.0
    shadow_margin: float = 0.5
    # 0 dB: the closer detection shadows when it is not weaker. -4 dB (the closer one at least 4 dB stronger: every
    # extra bounce loses energy) keeps more true detections on the harsh family (fresh held-out kept 0.943 ->
    # 0.952, recall 0.901 -> 0.897; chosen on tuned-on scenes, tunnel_families.md 2026-12-18 "shadow RCS margin")
    # but raised stmr-csm's Error_X on all 6 logs measured (held-out harsh 4931 0.046 -> 0.085 m, better than csm
    # -> worse; multipath_heading.md 2026-12-18), so it is opt-in
    shadow_rcs_db: float = 0.0
    # 3 m with wall_margin_sigmas 3 (chosen on tuned-on layouts; the sensor estimates' references keep the unlimited
    # mask): about +0.01 true kept on every held-out family (fresh harsh 4670-4672: 0.955, worst 0.951), precision
    # +0.01, recall -0.003; through stmr-csm, paired over 3 pipeline seeds per held-out log, Error_X +0.005 m
    # [-0.029, +0.038] and RMSE_θ +0.02 % (inside 0; multipath_kept.md section 5), so on by default (inf: no limit)
    shadow_max_excess: float = 3.0
    # opt-in (0 = every shadowed detection counts). 0.35, the faint-echo vote's share, raised true kept on every log
    # measured (tuned-on material harsh 4660 / 4680 0.9495 / 0.9484 -> 0.9547 / 0.9523; fresh held-out harsh
    # 4970-4973 worst 0.952 -> 0.957, recall -0.001) but stmr-csm's Error_X on tuned-on parking 3670 got worse on
    # all 3 pipeline seeds (+0.072 to +0.141 m; multipath_kept.md section 7), so it is not the default
    shadow_cell_share: float = 0.0
    use_echo: bool = True
    echo_window_deg: float = 3.0
    echo_margin: float = 0.3
    echo_rcs_db: float = 5.0
    echo_cell_share: float = 0.35
    use_doppler: bool = True
    doppler_sigmas: float = 3.0
    use_walls: bool = True
    max_walls: int = 2
    wall_inlier_distance: float = 0.3
    wall_min_inliers: int = 50
    wall_min_length: float = 10.0
    wall_max_angle_deg: float = 10.0
    wall_max_gap: float = 8.0  # lamps up to 5 m apart, some hidden by cars (tuned on the wide family)
    wall_max_behind: float = 0.25
    wall_margin: float = 0.5
    wall_margin_sigmas: float = 3.0  # with shadow_max_excess 3 (above); 0 = the fixed margin alone (former)
    wall_ransac_iterations: int = 200
    stmr_sigmas: float = 2.0
    stmr_range_tolerance: float = 0.3
    max_passes: int = 4
    seed: int = 0
    estimate_noise: bool = True
    noise_min_theta_deg: float = 10.0
    detection_model: bool = True
    detection_truncation: bool = False
    truncation_in_front: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.mode, RevisionMode):
            try:
                object.__setattr__(self, "mode", RevisionMode(self.mode))
            except ValueError:
                raise ConfigError(f"multipath.mode must be one of {[m.value for m in RevisionMode]}, got {self.mode!r}") from None
        positive = ("cell_size", "shadow_sigmas", "shadow_window_deg", "echo_window_deg", "doppler_sigmas", "wall_inlier_distance",
                    "wall_min_length", "wall_max_gap", "wall_max_behind", "stmr_sigmas", "stmr_range_tolerance")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ConfigError(f"multipath.{name} must be a positive number, got {v!r}")
        for name in ("theta_min_deg", "min_hit_ratio", "shadow_margin", "wall_margin", "wall_max_angle_deg",
                     "noise_min_theta_deg", "echo_margin", "echo_rcs_db", "echo_cell_share", "wall_margin_sigmas",
                     "shadow_cell_share"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ConfigError(f"multipath.{name} must be a non-negative number, got {v!r}")
        v = self.shadow_max_excess
        if not (isinstance(v, (int, float)) and not np.isnan(v) and v > self.shadow_margin):
            raise ConfigError(f"multipath.shadow_max_excess must be a number above shadow_margin (inf = no limit), "
                              f"got {v!r}")
        if self.ratio_neighbourhood < 0 or self.max_walls < 0 or self.wall_min_inliers < 2:
            raise ConfigError("multipath.ratio_neighbourhood >= 0, max_walls >= 0 and wall_min_inliers >= 2 required")
        if self.max_passes < 1 or self.wall_ransac_iterations < 1:
            raise ConfigError("multipath.max_passes and wall_ransac_iterations must be >= 1")


@dataclass(frozen=True)
class Wall:
    """A straight wall ``n·p = offset`` (unit normal ``normal_xy (2,)``), spanning ``[s_min, s_max]`` along
    ``direction_xy = (-n_y, n_x)`` (positions ``s = direction·p``), fitted from ``n_inliers`` detections."""

    normal_xy: np.ndarray
    offset: float
    s_min: float
    s_max: float
    n_inliers: int

    @property
    def direction_xy(self) -> np.ndarray:
        return np.array([-self.normal_xy[1], self.normal_xy[0]])


@dataclass(frozen=True)
class Signature:
    """Per-detection signature values: ``cell (M,)`` compact cell id (-1 outside the grid), ``theta_range (M,)``
    (rad), ``cell_hits (M,)`` distinct scans hitting the cell; per-cell arrays ``cell_flat (K,)`` (row-major index in
    ``spec``) and ``cell_theta_range (K,)``."""

    spec: GridSpec
    cell: np.ndarray
    theta_range: np.ndarray
    cell_hits: np.ndarray
    cell_flat: np.ndarray
    cell_theta_range: np.ndarray


@dataclass(frozen=True)
class Classification:
    """Result of the revision for ``M`` detections: ``classes (M,)`` object array of :class:`DetectionClass`,
    ``weight (M,)`` in [0, 1], ``evidence (M,)`` int bit sets of :class:`Evidence`, ``theta_range (M,)`` rad,
    ``hit_ratio (M,)`` (the one the SPARSE test used: against the expected detections when the detection model is
    on; NaN when not computed), the fitted ``walls``, the ``mode`` used, ``timings`` (wall-clock seconds per stage:
    ``signature_s``, ``detection_model_s``, ``hit_ratio_s``, ``noise_s``, ``shadow_s``, ``walls_s``, ``stmr_s``,
    ``total_s``; for report.json) and the sensor ``noise`` / ``detection`` model estimated from the log (None
    when disabled or when the log had too few persistent scatterers: then the datasheet is used)."""

    classes: np.ndarray
    weight: np.ndarray
    evidence: np.ndarray
    theta_range: np.ndarray
    hit_ratio: np.ndarray
    walls: tuple[Wall, ...] = field(default_factory=tuple)
    mode: RevisionMode = RevisionMode.STMR
    timings: dict = field(default_factory=dict)
    noise: "NoiseEstimate | None" = None
    detection: "DetectionModel | None" = None

    def class_strings(self) -> np.ndarray:
        """``(M,)`` array of the class names (``true``, ``reliable_false``, ``false``) for output files."""
        return np.array([c.value for c in self.classes], dtype=object)

    def mask(self, cls: DetectionClass) -> np.ndarray:
        return self.classes == cls

    @property
    def flagged(self) -> np.ndarray:
        """Detections flagged false by any evidence (before STMR rescued some)."""
        return self.evidence != 0


# ---------------------------------------------------------------------------------------------- geometry helpers
def sensor_poses(robot_poses_xyt: np.ndarray, mount_xyt: np.ndarray) -> np.ndarray:
    """World poses of the sensor ``(N,3)`` from robot poses ``(N,3)`` and the mount ``(3,)``."""
    return se2.compose(np.asarray(robot_poses_xyt, dtype=float), np.asarray(mount_xyt, dtype=float).reshape(1, 3))


def world_points(scan: np.ndarray, range_: np.ndarray, azimuth: np.ndarray, sensor_xyt: np.ndarray) -> np.ndarray:
    """World positions ``(M,2)`` of detections given per-scan sensor poses ``sensor_xyt (n_scans,3)``."""
    s = np.asarray(sensor_xyt, dtype=float)[np.asarray(scan, dtype=np.int64)]
    ang = s[:, 2] + np.asarray(azimuth, dtype=float)
    r = np.asarray(range_, dtype=float)
    return np.stack([s[:, 0] + r * np.cos(ang), s[:, 1] + r * np.sin(ang)], axis=1)


def _group_min_max(group: np.ndarray, values: np.ndarray, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    mn = np.full(n_groups, np.inf)
    mx = np.full(n_groups, -np.inf)
    np.minimum.at(mn, group, values)
    np.maximum.at(mx, group, values)
    return mn, mx


# ---------------------------------------------------------------------------------------------- signature (eqs. 7-9)
def scattering_signature(
    scan: np.ndarray, points_xy: np.ndarray, sensor_xyt: np.ndarray, cell_size: float, spec: GridSpec | None = None
) -> Signature:
    """Azimuth scattering angle signature of every detection (vectorised over detections and cells).

    ``points_xy (M,2)`` are the detections in the world, ``sensor_xyt (n_scans,3)`` the sensor poses, ``scan (M,)``
    the scan of each detection. The azimuth of a hit is taken from the radar position to the *cell centre* (the
    paper's grid coordinate of the point), so all hits of one scan on one cell share one azimuth.
    """
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    scan = np.asarray(scan, dtype=np.int64).reshape(-1)
    if len(scan) != len(pts):
        raise InputError(f"{len(scan)} scan ids for {len(pts)} points")
    spec = spec or GridSpec.around(pts, cell_size, margin=cell_size)
    flat, inside = spec.flat_index(pts)
    m = len(pts)
    cell = np.full(m, -1, dtype=np.int64)
    theta = np.zeros(m)
    hits = np.zeros(m, dtype=np.int64)
    if not np.any(inside):
        empty = np.zeros(0, dtype=np.int64)
        return Signature(spec, cell, theta, hits, empty, np.zeros(0))
    cell_flat, cid = np.unique(flat[inside], return_inverse=True)
    k = len(cell_flat)
    centers = np.stack(
        [
            spec.origin_x + (cell_flat % spec.width + 0.5) * spec.resolution,
            spec.origin_y + (cell_flat // spec.width + 0.5) * spec.resolution,
        ],
        axis=1,
    )
    s = np.asarray(sensor_xyt, dtype=float)[scan[inside]]
    d = centers[cid] - s[:, :2]
    phi = np.arctan2(d[:, 1], d[:, 0])
    ref = np.arctan2(np.bincount(cid, np.sin(phi), k), np.bincount(cid, np.cos(phi), k))
    delta = se2.wrap(phi - ref[cid])
    mn, mx = _group_min_max(cid, delta, k)
    cell_theta = mx - mn
    pair = np.unique(cid * (scan.max() + 1) + scan[inside])
    cell_hits = np.bincount(pair // (scan.max() + 1), minlength=k)
    cell[inside] = cid
    theta[inside] = cell_theta[cid]
    hits[inside] = cell_hits[cid]
    return Signature(spec, cell, theta, hits, cell_flat, cell_theta)


def visible_scan_counts(
    points_xy: np.ndarray,
    sensor_xyt: np.ndarray,
    sensor: RadarSensorModel,
    block: float = 4.0,
    chunk: int = 2_000_000,
    detection: "DetectionModel | None" = None,
    rcs_db: np.ndarray | None = None,
) -> np.ndarray:
    """Number of scans ``(K,)`` that had each point of ``points_xy (K,2)`` in view (``RadarSensorModel.in_view``
    from the sensor poses ``sensor_xyt (n_scans,3)``); with a ``detection`` model and the points' mean RCS
    ``rcs_db (K,)``, the *expected number of detections* instead: every in-view scan counts with its detection
    probability :meth:`DetectionModel.probability` (float counts).

    Exact, but linear in the run: the points are grouped into squares of ``block`` m; a hash grid over the sensor
    positions gives each square the scans within ``max_range`` + its half-diagonal ``h``, of which only those whose
    boresight points within ``fov/2 + asin(h/d)`` of the square's centre (at distance ``d``) are tested pair by pair
    (the same arithmetic as a test against every scan, so the counts are identical). At most ``chunk`` pairs are
    evaluated at once.
    """
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    sen = np.asarray(sensor_xyt, dtype=float).reshape(-1, 3)
    weighted = detection is not None
    if weighted:
        q_all = np.asarray(rcs_db, dtype=float).reshape(-1)
        if len(q_all) != len(pts):
            raise InputError(f"{len(q_all)} RCS values for {len(pts)} points")
    counts, expected = _visible_counts(pts, sen, sensor, block, chunk, detection, q_all if weighted else None)
    return expected if weighted else counts


def _visible_counts(
    pts: np.ndarray, sen: np.ndarray, sensor: RadarSensorModel, block: float, chunk: int,
    detection: "DetectionModel | None", q_all: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`visible_scan_counts` in one sweep: the in-view counts and (with a model) the expected detections."""
    weighted = detection is not None
    out = np.zeros(len(pts), dtype=np.int64)
    exp_out = np.zeros(len(pts)) if weighted else None
    if len(pts) == 0 or len(sen) == 0:
        return out, exp_out
    bxy = np.floor(pts / block).astype(np.int64)
    _, binv = np.unique(bxy, axis=0, return_inverse=True)
    binv = binv.reshape(-1)
    order = np.argsort(binv, kind="stable")
    starts = np.flatnonzero(np.concatenate([[True], np.diff(binv[order]) != 0]))
    ends = np.concatenate([starts[1:], [len(order)]])
    half = block * np.sqrt(0.5)
    reach = sensor.max_range + half + 1e-6
    # hash grid over the sensor positions with cells of the reach: the scans near a square lie in the 3x3 cells
    # around it (plain numpy index ranges, no per-scan Python objects)
    gxy = np.floor(sen[:, :2] / reach).astype(np.int64)
    gkeys, ginv = np.unique(gxy, axis=0, return_inverse=True)
    ginv = ginv.reshape(-1)
    gorder = np.argsort(ginv, kind="stable")
    gstart = np.searchsorted(ginv[gorder], np.arange(len(gkeys)))
    gend = np.searchsorted(ginv[gorder], np.arange(len(gkeys)), side="right")
    cell_of = {(int(x), int(y)): i for i, (x, y) in enumerate(gkeys)}
    half_fov = np.radians(sensor.fov_deg) / 2.0
    for a, b in zip(starts, ends):  # one square at a time: memory bounded by the square, not by the run
        idx = order[a:b]
        centre = (bxy[idx[0]] + 0.5) * block
        gx, gy = (int(v) for v in np.floor(centre / reach))
        slices = [gorder[gstart[g]:gend[g]] for g in
                  (cell_of.get((gx + i, gy + j)) for i in (-1, 0, 1) for j in (-1, 0, 1)) if g is not None]
        if not slices:
            continue
        near = np.concatenate(slices)
        dn = centre - sen[near, :2]
        near = near[np.hypot(dn[:, 0], dn[:, 1]) <= reach]
        if len(near) == 0:
            continue
        sp = sen[near]
        dc = centre - sp[:, :2]
        d = np.hypot(dc[:, 0], dc[:, 1])
        spread = np.arcsin(np.minimum(half / np.maximum(d, 1e-12), 1.0))
        off = np.abs(se2.wrap(np.arctan2(dc[:, 1], dc[:, 0]) - sp[:, 2]))
        sel = (d <= half) | (off <= half_fov + spread + 1e-9)
        cand, cand_scan = sp[sel], near[sel]
        c = pts[idx]
        step = max(1, chunk // max(len(idx), 1))
        for s0 in range(0, len(cand), step):
            q = cand[s0 : s0 + step]
            dx = c[:, None, 0] - q[None, :, 0]
            dy = c[:, None, 1] - q[None, :, 1]
            rng = np.hypot(dx, dy)
            az = se2.wrap(np.arctan2(dy, dx) - q[None, :, 2])
            seen = sensor.in_view(rng, az)
            out[idx] += seen.sum(axis=1)
            if weighted:
                pd = detection.probability(q_all[idx][:, None], rng, cand_scan[s0 : s0 + step][None, :])
                exp_out[idx] += np.where(seen, pd, 0.0).sum(axis=1)
    return out, exp_out


def visibility_hit_ratio(
    sig: Signature,
    scan: np.ndarray,
    sensor_xyt: np.ndarray,
    sensor: RadarSensorModel,
    neighbourhood: int = 1,
    chunk: int = 2_000_000,
    detection: "DetectionModel | None" = None,
    rcs_db: np.ndarray | None = None,
) -> np.ndarray:
    """Per-detection hit ratio: distinct scans hitting the cell's ``(2n+1)²`` block / scans that had the cell in view.

    Visibility is the sensor's field of view and range limits (``RadarSensorModel.in_view``) from each scan's pose
    (:func:`visible_scan_counts`: each cell is tested only against the scans near enough to see it, so the cost grows
    linearly with the run). With a ``detection`` model and the detections' ``rcs_db (M,)``, the denominator is the
    number of detections expected from the cell's mean RCS (each in-view scan weighted by its detection
    probability at that range and under that scan's reporting floor), so a weak scatterer seen only at short
    range, or crowded out of capped scans, is not taken for a rare one. NaN outside the grid.
    """
    return hit_ratios(sig, scan, sensor_xyt, sensor, neighbourhood, chunk, detection, rcs_db)[1 if detection else 0]


def hit_ratios(
    sig: Signature,
    scan: np.ndarray,
    sensor_xyt: np.ndarray,
    sensor: RadarSensorModel,
    neighbourhood: int = 1,
    chunk: int = 2_000_000,
    detection: "DetectionModel | None" = None,
    rcs_db: np.ndarray | None = None,
    range_: np.ndarray | None = None,
    truncation: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Both hit ratios of :func:`visibility_hit_ratio` from one visibility sweep: ``(plain, expected)`` per
    detection (``expected`` None without a ``detection`` model). With ``truncation`` (needs the detections'
    ``range_ (M,)``) each cell's mean RCS is the mean of the fluctuation before the detection limit cut it
    (:func:`untruncated_mean`), not the mean of the looks that were reported."""
    scan = np.asarray(scan, dtype=np.int64).reshape(-1)
    sensor_xyt = np.asarray(sensor_xyt, dtype=float)
    n_scans = len(sensor_xyt)
    k = len(sig.cell_flat)
    out = np.full(len(scan), np.nan)
    out_e = np.full(len(scan), np.nan) if detection is not None else None
    if k == 0:
        return out, out_e
    spec = sig.spec
    w = spec.width
    cx = sig.cell_flat % w
    cy = sig.cell_flat // w
    # distinct (cell block, scan) hits: spread every (cell, scan) hit to its neighbours, then de-duplicate (only
    # neighbours that are themselves occupied cells: those are the ones we need a ratio for)
    valid = sig.cell >= 0
    pair = np.unique(sig.cell[valid] * n_scans + scan[valid])
    pc, ps = pair // n_scans, pair % n_scans
    offs = np.arange(-neighbourhood, neighbourhood + 1)
    ox, oy = np.meshgrid(offs, offs)
    nx = (cx[pc][:, None] + ox.reshape(1, -1)).reshape(-1)
    ny = (cy[pc][:, None] + oy.reshape(1, -1)).reshape(-1)
    nscan = np.repeat(ps, ox.size)
    ok = (nx >= 0) & (nx < w) & (ny >= 0) & (ny < spec.height)
    nflat = ny[ok] * w + nx[ok]
    pos = np.minimum(np.searchsorted(sig.cell_flat, nflat), k - 1)
    occ = sig.cell_flat[pos] == nflat
    block_hits = np.bincount(np.unique(pos[occ] * n_scans + nscan[ok][occ]) // n_scans, minlength=k)
    # visibility of each occupied cell centre from the scans that could see it (spatial index over the trajectory)
    centers = np.stack(
        [spec.origin_x + (cx + 0.5) * spec.resolution, spec.origin_y + (cy + 0.5) * spec.resolution], axis=1
    )
    if detection is None:
        visible, _ = _visible_counts(centers, sensor_xyt, sensor, 4.0, chunk, None, None)
        out[valid] = (block_hits / np.maximum(visible, 1))[sig.cell[valid]]
        return out, None
    else:
        q = np.asarray(rcs_db, dtype=float).reshape(-1)
        if len(q) != len(scan):
            raise InputError(f"{len(q)} RCS values for {len(scan)} detections")
        # mean RCS of each cell's detections; a cell without a finite RCS is taken as always detectable
        fin = valid & np.isfinite(q)
        n_fin = np.bincount(sig.cell[fin], minlength=k)
        cell_rcs = np.where(n_fin > 0, np.bincount(sig.cell[fin], q[fin], minlength=k) / np.maximum(n_fin, 1), np.inf)
        if truncation:
            if range_ is None or len(range_) != len(scan):
                raise InputError("hit_ratios: truncation needs the range of every detection")
            # the looks that were reported are the ones that fluctuated above the limit: their mean over-states
            # the cell's mean RCS (a weak scatterer near the threshold by several dB), and with it the detections
            # it could have produced
            lim = detection.limit(np.asarray(range_, dtype=float).reshape(-1), scan)
            cell_lim = np.bincount(sig.cell[fin], lim[fin], minlength=k) / np.maximum(n_fin, 1)
            cell_rcs = np.where(n_fin > 0, untruncated_mean(cell_rcs, cell_lim, detection.fluctuation_db), cell_rcs)
        visible, expected = _visible_counts(centers, sensor_xyt, sensor, 4.0, chunk, detection, cell_rcs)
        out[valid] = (block_hits / np.maximum(visible, 1))[sig.cell[valid]]
        # at least one expected detection: a cell hit once where nothing was expected is not made "frequent"
        out_e[valid] = (block_hits / np.maximum(expected, 1.0))[sig.cell[valid]]
        return out, out_e


# ---------------------------------------------------------------------------------------------- sensor from the data
@dataclass(frozen=True)
class DetectionModel:
    """Detection probability of a static scatterer of mean RCS ``μ`` (dBsm) at range ``r`` in scan ``j``, estimated
    from the log (:func:`estimate_detection_model`):

    ``P = Φ((μ − max(threshold_db + 40·log10(r/10), floor_db[j])) / fluctuation_db)``

    a look is reported when its fluctuating RCS (normal, ``fluctuation_db``) is above the radar-equation threshold
    (``threshold_db`` = the weakest RCS reported at 10 m; the 40·log10 r law of a point target) and, in a scan that
    reached the sensor's per-cycle detection cap, above the weakest detection that scan reported
    (``floor_db (n_scans,)``, −inf in scans below the cap). ``cap`` is the detected cap (0 = none)."""

    threshold_db: float
    fluctuation_db: float
    floor_db: np.ndarray
    cap: int = 0

    def limit(self, range_m: np.ndarray, scan: np.ndarray) -> np.ndarray:
        """Broadcast weakest reportable RCS (dBsm) at ``range_m`` in scans ``scan`` (integer ids)."""
        lim = self.threshold_db + 40.0 * np.log10(np.maximum(np.asarray(range_m, dtype=float), 0.2) / 10.0)
        return np.maximum(lim, self.floor_db[np.asarray(scan, dtype=np.int64)])

    def probability(self, rcs_db: np.ndarray, range_m: np.ndarray, scan: np.ndarray) -> np.ndarray:
        """Broadcast detection probability of ``rcs_db`` at ``range_m`` in scans ``scan`` (integer ids)."""
        from scipy.special import ndtr

        return ndtr((np.asarray(rcs_db, dtype=float) - self.limit(range_m, scan)) / self.fluctuation_db)


def untruncated_mean(observed_db: np.ndarray, limit_db: np.ndarray, sigma_db: float, iterations: int = 40) -> np.ndarray:
    """Mean ``μ (K,)`` of a normal fluctuation (σ ``sigma_db``) whose looks above ``limit_db (K,)`` average
    ``observed_db (K,)``: the root of ``μ + σ·λ((L − μ)/σ) = observed`` (λ the inverse Mills ratio; the left side
    increases with μ), by bisection on ``[observed − 10 σ, observed]``; ``observed`` itself where it is not finite."""
    from scipy.special import log_ndtr

    m = np.asarray(observed_db, dtype=float)
    lim = np.broadcast_to(np.asarray(limit_db, dtype=float), m.shape)
    ok = np.isfinite(m) & np.isfinite(lim)
    lo = np.where(ok, m - 10.0 * sigma_db, 0.0)
    hi = np.where(ok, m, 0.0)
    L = np.where(ok, lim, 0.0)
    for _ in range(iterations):
        mu = 0.5 * (lo + hi)
        a = (L - mu) / sigma_db
        mills = np.exp(-0.5 * a * a - 0.5 * np.log(2 * np.pi) - log_ndtr(-a))  # φ(a) / (1 − Φ(a)), stable for large a
        above = mu + sigma_db * mills > m
        hi = np.where(above, mu, hi)
        lo = np.where(above, lo, mu)
    return np.where(ok, 0.5 * (lo + hi), m)


def estimate_detection_model(
    scan: np.ndarray,
    range_: np.ndarray,
    rcs: np.ndarray,
    n_scans: int,
    reference: np.ndarray,
    cell: np.ndarray,
    threshold_quantile: float = 0.02,
    min_cell_hits: int = 5,
    cap_share: float = 0.05,
) -> DetectionModel:
    """Estimate the :class:`DetectionModel` of a log without labels.

    ``reference (M,) bool`` are the detections believed to be real static scatterers (not flagged by the signature
    or the physical tests), ``cell (M,)`` their signature cell (-1 none). The threshold is the
    ``threshold_quantile`` of the range-normalised RCS ``rcs − 40·log10(r/10)`` of reference detections in cells
    hit at least ``min_cell_hits`` times (persistent scatterers: clutter never reaches the edge of detectability
    the way a real target does); the fluctuation is the pooled within-cell standard deviation of the RCS of those
    cells. The per-cycle cap is detected when at least ``cap_share`` of the scans report exactly the largest
    per-scan count (an uncapped count distribution has a thin upper tail); each such scan's floor is its weakest
    reported RCS. ``InputError`` when there are too few persistent reference detections (fewer than 20).
    """
    scan = np.asarray(scan, dtype=np.int64).reshape(-1)
    r = np.asarray(range_, dtype=float).reshape(-1)
    q = np.asarray(rcs, dtype=float).reshape(-1)
    ref = np.asarray(reference, dtype=bool).reshape(-1) & np.isfinite(q) & (np.asarray(cell) >= 0)
    if not (len(r) == len(q) == len(scan) == len(ref) == len(cell)):
        raise InputError("estimate_detection_model: scan, range, rcs, reference and cell differ in length")
    if not 0 < threshold_quantile < 0.5:
        raise ConfigError(f"threshold_quantile must be in (0, 0.5), got {threshold_quantile}")
    c = np.asarray(cell, dtype=np.int64)[ref]
    k = int(c.max()) + 1 if len(c) else 0
    hits = np.bincount(c, minlength=k)
    persistent = hits[c] >= min_cell_hits
    if persistent.sum() < 20:
        raise InputError(f"too few persistent reference detections ({int(persistent.sum())}) to estimate the "
                         "detection model")
    qq, rr, cc = q[ref][persistent], r[ref][persistent], c[persistent]
    ss = scan[ref][persistent]
    norm = qq - 40.0 * np.log10(np.maximum(rr, 0.2) / 10.0)
    floor = np.full(int(n_scans), -np.inf)
    counts = np.bincount(scan, minlength=int(n_scans))
    cap = int(counts.max()) if len(counts) else 0
    if cap > 0 and np.sum(counts == cap) >= max(cap_share * n_scans, 3):
        lo = np.full(int(n_scans), np.inf)
        np.minimum.at(lo, scan, np.where(np.isfinite(q), q, np.inf))
        floor = np.where(counts == cap, lo, -np.inf)
    else:
        cap = 0
    threshold = float(np.quantile(norm, threshold_quantile))
    for _ in range(5):
        # a capped scan's floor, not the range, hid the weaker looks of detections where the floor is above the
        # radar-equation limit: the threshold is read only where the range limit was the binding one
        free = threshold + 40.0 * np.log10(np.maximum(rr, 0.2) / 10.0) >= floor[ss]
        if free.sum() < 20:
            break
        threshold = float(np.quantile(norm[free], threshold_quantile))
    n = np.bincount(cc, minlength=k)
    mean = np.bincount(cc, qq, minlength=k) / np.maximum(n, 1)
    dof = int(np.sum(np.maximum(n - 1, 0)))
    fluct = float(np.sqrt(np.sum((qq - mean[cc]) ** 2) / max(dof, 1)))
    return DetectionModel(threshold, max(fluct, 0.5), floor, cap)


@dataclass(frozen=True)
class NoiseEstimate:
    """Measurement noise estimated from a log: ``azimuth_scale`` (true azimuth σ / the sensor table's, one factor
    for the whole table), ``range_sigma`` (m), from ``n_azimuth`` / ``n_range`` standardised residuals of
    ``n_clusters`` persistent scatterers."""

    azimuth_scale: float
    range_sigma: float
    n_azimuth: int
    n_range: int
    n_clusters: int

    def scaled(self, sensor: RadarSensorModel, clip: tuple[float, float] = (1.0, 3.0)) -> RadarSensorModel:
        """``sensor`` with its azimuth table multiplied by ``azimuth_scale`` clipped to ``clip`` (never narrower
        than the datasheet by default: the table is the sensor's specified accuracy)."""
        from dataclasses import replace as _replace

        f = float(np.clip(self.azimuth_scale, *clip))
        return _replace(sensor, azimuth_sigma_deg=tuple((a, s_ * f) for a, s_ in sensor.azimuth_sigma_deg))


def estimate_sensor_noise(
    scan: np.ndarray,
    range_: np.ndarray,
    azimuth: np.ndarray,
    sensor_xyt: np.ndarray,
    sensor: RadarSensorModel,
    reference: np.ndarray,
    link: float = 0.5,
    min_cluster: int = 10,
    iterations: int = 2,
) -> NoiseEstimate:
    """Azimuth-noise scale and range σ of the sensor from the spread of repeated world-frame returns of
    persistent scatterers (after pose correction; ``sensor_xyt (n_scans,3)`` world sensor poses).

    The ``reference (M,) bool`` detections (not flagged as ghosts) are placed in the world and linked into clusters
    (connected components, neighbours within ``link`` m); a cluster of at least ``min_cluster`` detections from as
    many distinct scans is a persistent scatterer. Its position is the weighted least-squares point of its
    detections (covariances from the sensor model: σ_r along the ray, r·σ_a across), and every detection's
    residual is standardised by its *residual* variance (its covariance minus the position's, the leverage
    correction): cross-ray residual / (r·σ_table(a)) ~ N(0, scale²), along-ray residual ~ N(0, σ_r²). The scale and
    σ_r are robust (1.4826·MAD) over all clusters, so a minority of extended scatterers (a pillar's sliding
    surface point, a wall's specular foot) does not move them; the weights are recomputed with the estimate
    (``iterations``). Only detections whose cross-ray spread at three times the table is below the link distance
    enter the azimuth scale (a spread wider than the clusters would be cut off). ``InputError`` with fewer than
    ``min_cluster`` usable residuals.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    scan = np.asarray(scan, dtype=np.int64).reshape(-1)
    r = np.asarray(range_, dtype=float).reshape(-1)
    a = np.asarray(azimuth, dtype=float).reshape(-1)
    ref = np.asarray(reference, dtype=bool).reshape(-1)
    if not (len(r) == len(a) == len(scan) == len(ref)):
        raise InputError("estimate_sensor_noise: scan, range, azimuth and reference differ in length")
    if not (link > 0 and min_cluster >= 3 and iterations >= 1):
        raise ConfigError("estimate_sensor_noise needs link > 0, min_cluster >= 3 and iterations >= 1")
    # only precise detections: a cross-ray spread wider than the link would chain scatterers and be cut off
    idx = np.flatnonzero(ref & np.isfinite(r) & np.isfinite(a) & (3.0 * r * sensor.azimuth_sigma(a) <= link))
    sen = np.asarray(sensor_xyt, dtype=float)
    pts = world_points(scan[idx], r[idx], a[idx], sen)
    if len(idx) < min_cluster:
        raise InputError(f"only {len(idx)} reference detections: too few to estimate the sensor noise")
    pairs = cKDTree(pts).query_pairs(link, output_type="ndarray")
    n = len(idx)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        coo_matrix((n, n))
    _, lab = connected_components(graph, directed=False)
    size = np.bincount(lab)
    n_distinct = np.bincount(np.unique(lab.astype(np.int64) * (scan.max() + 1) + scan[idx]) // (scan.max() + 1),
                             minlength=len(size))
    good = (size[lab] >= min_cluster) & (n_distinct[lab] >= min_cluster)
    if good.sum() < min_cluster:
        raise InputError(f"no persistent scatterers (clusters of >= {min_cluster} detections) to estimate the "
                         "sensor noise")
    _, lab = np.unique(lab[good], return_inverse=True)
    lab = lab.reshape(-1)
    p, sel = pts[good], idx[good]
    s_ = sen[scan[sel]]
    ang = s_[:, 2] + a[sel]
    u = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # along the ray
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)  # across it
    rr = r[sel]
    sig_tab = sensor.azimuth_sigma(a[sel])
    k = int(lab.max()) + 1
    scale, sig_r = 1.0, sensor.range_sigma
    for _ in range(iterations):
        var_u = np.full(len(p), sig_r**2)
        var_v = (rr * sig_tab * scale) ** 2
        # information matrices Ω = u uᵀ/var_u + v vᵀ/var_v, summed per cluster
        om = (u[:, :, None] * u[:, None, :]) / var_u[:, None, None] \
            + (v[:, :, None] * v[:, None, :]) / var_v[:, None, None]
        om_sum = np.zeros((k, 2, 2))
        np.add.at(om_sum, lab, om)
        b = np.zeros((k, 2))
        np.add.at(b, lab, np.einsum("nij,nj->ni", om, p))
        cov_c = np.linalg.inv(om_sum + 1e-12 * np.eye(2))
        centre = np.einsum("kij,kj->ki", cov_c, b)
        res = p - centre[lab]
        cv = cov_c[lab]
        rv = np.maximum(var_v - np.einsum("ni,nij,nj->n", v, cv, v), 1e-18)
        ru = np.maximum(var_u - np.einsum("ni,nij,nj->n", u, cv, u), 1e-18)
        # standardised by the table (scale 1) so that their spread is the scale itself
        zv = np.sum(res * v, axis=1) / np.sqrt(rv) * scale
        zu = np.sum(res * u, axis=1) / np.sqrt(ru) * sig_r
        scale = max(_median_of_cluster_mads(zv, lab, k, min_cluster), 1e-3)
        sig_r = max(_median_of_cluster_mads(zu, lab, k, min_cluster), 1e-4)
    return NoiseEstimate(scale, sig_r, len(zv), len(zu), k)


def _median_of_cluster_mads(z: np.ndarray, lab: np.ndarray, k: int, min_size: int) -> float:
    """Median over clusters (one vote each) of the robust spread 1.4826·MAD(z) of every cluster: a few extended
    scatterers among the clusters do not move it."""
    order = np.lexsort((np.abs(z), lab))
    za, la = np.abs(z)[order], lab[order]
    start = np.searchsorted(la, np.arange(k))
    n = np.bincount(la, minlength=k)
    ok = n >= min_size
    med = za[start[ok] + (n[ok] - 1) // 2]  # lower median of |z| per cluster
    return float(1.4826 * np.median(med))


# ---------------------------------------------------------------------------------------------- line of sight + RCS
def shadowed_by_stronger(
    scan: np.ndarray,
    range_: np.ndarray,
    azimuth: np.ndarray,
    rcs: np.ndarray,
    azimuth_sigma: np.ndarray,
    sigmas: float,
    window_deg: float,
    margin: float,
    rcs_db: float,
    max_neighbours: int = 8,
    max_excess: float = np.inf,
) -> np.ndarray:
    """Mask of detections that have, in the same scan, a detection within the azimuth gate that is at least
    ``margin`` m (and at most ``max_excess`` m) closer and not weaker by more than ``rcs_db`` dB (the eq.-4 parent
    of a multipath image).

    The gate is ``min(sigmas·√2·σ_a, window)`` (two noisy azimuths). Detections are sorted by (scan, azimuth) and
    compared with their ``max_neighbours`` neighbours on each side (vectorised shifts, no loop over detections).
    """
    (mask,) = _shadow_masks(scan, range_, azimuth, rcs, azimuth_sigma, sigmas, window_deg, margin, rcs_db,
                            max_neighbours, (max_excess,))
    return mask


def _shadow_masks(scan, range_, azimuth, rcs, azimuth_sigma, sigmas, window_deg, margin, rcs_db, max_neighbours,
                  max_excesses: tuple[float, ...]) -> list[np.ndarray]:
    """:func:`shadowed_by_stronger` for several ``max_excess`` limits in one pass over the neighbours."""
    scan = np.asarray(scan, dtype=np.int64).reshape(-1)
    r = np.asarray(range_, dtype=float).reshape(-1)
    a = np.asarray(azimuth, dtype=float).reshape(-1)
    q = np.nan_to_num(np.asarray(rcs, dtype=float).reshape(-1), nan=-np.inf)
    gate = np.minimum(sigmas * np.sqrt(2.0) * np.asarray(azimuth_sigma, dtype=float).reshape(-1), np.radians(window_deg))
    order = np.lexsort((a, scan))
    s_o, r_o, a_o, q_o, g_o = scan[order], r[order], a[order], q[order], gate[order]
    m = len(order)
    hits = [np.zeros(m, dtype=bool) for _ in max_excesses]
    for shift in range(1, max_neighbours + 1):  # a fixed number of vectorised shifts
        for sgn in (1, -1):
            j = np.arange(m) + sgn * shift
            okj = (j >= 0) & (j < m)
            jj = np.clip(j, 0, m - 1)
            cond = (
                okj
                & (s_o[jj] == s_o)
                & (np.abs(a_o[jj] - a_o) < g_o)
                & (r_o[jj] < r_o - margin)
                & (q_o[jj] >= q_o - rcs_db)
            )
            for hit, max_excess in zip(hits, max_excesses):
                hit |= cond if max_excess == np.inf else cond & (r_o[jj] >= r_o - max_excess)
    out = []
    for hit in hits:
        mask = np.zeros(m, dtype=bool)
        mask[order] = hit
        out.append(mask)
    return out


def _persistent_unshadowed(cell: np.ndarray, flag: np.ndarray, clean: np.ndarray, min_share: float) -> np.ndarray:
    """Mask of detections in world cells (``cell (M,)`` ids, -1 outside the grid) where fewer than ``min_share`` of
    the detections carry ``flag (M,)``, restricted to ``clean (M,)`` ones (no signature flag: persistent in the world
    frame). A multipath image slides along its parent's ray as the robot moves, so its cells are filled by images;
    a real scatterer that a stronger return on the same ray hides from some positions is seen without it from most."""
    inside = cell >= 0
    if not inside.any():
        return np.zeros(len(cell), dtype=bool)
    n_cell = np.bincount(cell[inside])
    share = np.bincount(cell[inside & flag], minlength=len(n_cell)) / np.maximum(n_cell, 1)
    return inside & clean & (share[np.maximum(cell, 0)] < min_share)


def faint_echoes(
    scan: np.ndarray,
    range_: np.ndarray,
    azimuth: np.ndarray,
    rcs: np.ndarray,
    azimuth_sigma: np.ndarray,
    cell: np.ndarray,
    config: MultipathConfig,
) -> np.ndarray:
    """Mask of the multipath images the shadow gate misses (the faint-echo test, ``config.echo_*``).

    An eq.-4 image of ``n >= 3`` bounces lies ``0.5·(n−1)·R3`` farther along (nearly) the ray of its parent and is
    weaker by the extra bounces, while its azimuth scatters with the sensor's noise around the parent's (σ_a grows
    with |azimuth|, so a fixed window misses the images at the edge of the view). A detection is an echo when a
    detection of the same scan lies within ``min(shadow_sigmas·√2·σ_a, echo_window_deg)`` in azimuth, at least
    ``echo_margin`` m closer and at least ``echo_rcs_db`` dB stronger. Beyond the shadow gate's window
    (``shadow_window_deg``) a parent is also found by chance for real scatterers at the edge of the view; those
    persist in the world frame and are mostly seen without one, so there an echo counts only in world cells
    (``cell (M,)`` ids, -1 outside the grid) where at least ``echo_cell_share`` of the detections have a parent.
    """
    cell = np.asarray(cell, dtype=np.int64).reshape(-1)
    c = config
    near = shadowed_by_stronger(scan, range_, azimuth, rcs, azimuth_sigma, c.shadow_sigmas, c.shadow_window_deg,
                                c.echo_margin, -c.echo_rcs_db, max_neighbours=16)
    if c.echo_window_deg <= c.shadow_window_deg:
        return near
    wide = shadowed_by_stronger(scan, range_, azimuth, rcs, azimuth_sigma, c.shadow_sigmas, c.echo_window_deg,
                                c.echo_margin, -c.echo_rcs_db, max_neighbours=16)
    inside = cell >= 0
    n_cell = np.bincount(cell[inside], minlength=int(cell.max(initial=-1)) + 1)
    share = np.bincount(cell[inside & wide], minlength=len(n_cell)) / np.maximum(n_cell, 1)
    vote = ~inside | (share[np.maximum(cell, 0)] >= c.echo_cell_share) if len(n_cell) else ~inside
    return near | (wide & vote)


# ---------------------------------------------------------------------------------------------- tunnel walls
def fit_walls(
    points_xy: np.ndarray,
    track_direction: float | None,
    config: MultipathConfig,
    rng: np.random.Generator | None = None,
    sensor_xy: np.ndarray | None = None,
) -> tuple[Wall, ...]:
    """Sequential RANSAC of up to ``config.max_walls`` straight walls through ``points_xy (N,2)``.

    Hypotheses are lines through random point pairs (evaluated as one batch); a wall must be within
    ``wall_max_angle_deg`` of ``track_direction`` (rad; any direction when None), have ``wall_min_inliers`` inliers
    and span ``wall_min_length`` m without a gap longer than ``wall_max_gap`` m (a row of parked cars is not a
    wall). The accepted line is refined by total least squares on its inliers. With ``sensor_xy (N,2)`` (where each
    point was seen from), a candidate with more than ``wall_max_behind`` times its inlier count of the given points
    behind it is rejected: nothing confirmed lies behind a tunnel wall, while a row of cars has the far wall behind;
    and of two fitted walls over a common stretch, the one in front is dropped when the other lies behind it over the
    whole stretch (a dense row of parked cars and trucks has more inliers than the far wall, so only the line behind
    it tells it apart; a short line crossing the far wall does not drop it).
    """
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    finite = np.all(np.isfinite(pts), axis=1)
    pts = pts[finite]
    sen = None if sensor_xy is None else np.asarray(sensor_xy, dtype=float).reshape(-1, 2)[finite]
    rng = rng if rng is not None else np.random.default_rng(config.seed)
    walls: list[Wall] = []
    remaining = pts
    max_ang = np.radians(config.wall_max_angle_deg)
    for _ in range(2 * config.max_walls + 2):  # rejected lines (a row of cars) are removed and the search goes on
        n = len(remaining)
        if len(walls) >= config.max_walls or n < config.wall_min_inliers:
            break
        i1 = rng.integers(0, n, config.wall_ransac_iterations)
        i2 = rng.integers(0, n, config.wall_ransac_iterations)
        d = remaining[i2] - remaining[i1]
        length = np.hypot(d[:, 0], d[:, 1])
        good = length > 1.0
        if track_direction is not None:
            good &= np.abs(se2.wrap(2.0 * (np.arctan2(d[:, 1], d[:, 0]) - track_direction))) / 2.0 < max_ang
        if not np.any(good):
            break
        d, p0, length = d[good], remaining[i1[good]], length[good]
        normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / length[:, None]
        offset = np.sum(normal * p0, axis=1)
        # inlier count of every hypothesis, in blocks of points so memory stays bounded on long runs
        votes = np.zeros(len(offset), dtype=np.int64)
        step = max(1, 4_000_000 // len(offset))
        for p0_ in range(0, n, step):
            block = remaining[p0_ : p0_ + step]
            votes += (np.abs(block @ normal.T - offset[None, :]) < config.wall_inlier_distance).sum(axis=0)
        best = int(np.argmax(votes))
        inl = np.abs(remaining @ normal[best] - offset[best]) < config.wall_inlier_distance
        if inl.sum() < config.wall_min_inliers:
            break
        # total least squares refit on the inliers
        mu = remaining[inl].mean(axis=0)
        _, _, vt = np.linalg.svd(remaining[inl] - mu, full_matrices=False)
        direction = vt[0]
        nrm = np.array([direction[1], -direction[0]])  # so that Wall.direction_xy == direction
        inl = np.abs(remaining @ nrm - nrm @ mu) < config.wall_inlier_distance
        # a wall is continuous: keep the longest run of inliers without a gap above wall_max_gap
        s_all = remaining[inl] @ direction
        s_sorted = np.sort(s_all)
        breaks = np.flatnonzero(np.diff(s_sorted) > config.wall_max_gap)
        seg_starts = np.concatenate([[0], breaks + 1])
        seg_ends = np.concatenate([breaks, [len(s_sorted) - 1]])
        seg = int(np.argmax(s_sorted[seg_ends] - s_sorted[seg_starts]))
        s_lo, s_hi = float(s_sorted[seg_starts[seg]]), float(s_sorted[seg_ends[seg]])
        in_seg = np.zeros(len(remaining), dtype=bool)
        in_seg[np.flatnonzero(inl)[(s_all >= s_lo) & (s_all <= s_hi)]] = True
        aligned = track_direction is None or (
            abs(se2.wrap(2.0 * (np.arctan2(direction[1], direction[0]) - track_direction))) / 2.0 < max_ang
        )
        cand = Wall(nrm, float(nrm @ mu), s_lo, s_hi, int(in_seg.sum()))
        ok = aligned and s_hi - s_lo >= config.wall_min_length and in_seg.sum() >= config.wall_min_inliers
        if ok and sen is not None:
            n_behind = int(behind_walls(pts, sen, (cand,), config.wall_margin).sum())
            ok = n_behind <= config.wall_max_behind * cand.n_inliers
        if ok:
            walls.append(cand)
        remaining = remaining[~inl]
    if sen is not None and len(walls) > 1:
        walls = _drop_occluding(walls, sen.mean(axis=0), config.wall_margin)
    return tuple(walls)


def _endpoints(w: Wall) -> np.ndarray:
    base = w.normal_xy * w.offset
    return np.stack([base + w.s_min * w.direction_xy, base + w.s_max * w.direction_xy])


def _drop_occluding(walls: list[Wall], centre_xy: np.ndarray, margin: float) -> list[Wall]:
    """Drop every wall that has another fitted wall behind it (seen from ``centre_xy``, the mean sensor position)
    over a common stretch: a tunnel wall hides everything behind it, so the front one is a row of objects
    (parked cars and trucks) and the one behind is the wall. "Behind" holds over the whole common stretch (at both
    of its ends by more than ``margin``): a short line that crosses ``a`` (a few points beyond the far wall fitted
    at a slant) is not a wall hidden by it."""
    keep = []
    for a in walls:
        u = a.direction_xy
        lat_c = a.normal_xy @ centre_xy - a.offset
        hidden = False
        for b in walls:
            if b is a:
                continue
            eb = _endpoints(b)
            sa, sb = np.sort([a.s_min, a.s_max]), np.sort(eb @ u)
            lo, hi = max(sa[0], sb[0]), min(sa[1], sb[1])
            if hi <= lo:
                continue
            # b's lateral offset from a at both ends of the common stretch
            t = (np.array([lo, hi]) - eb[0] @ u) / max(float((eb[1] - eb[0]) @ u), 1e-9)
            ends = eb[0] + t[:, None] * (eb[1] - eb[0])
            lat_b = ends @ a.normal_xy - a.offset
            hidden |= bool(np.all(np.sign(lat_b) != np.sign(lat_c)) and np.all(np.abs(lat_b) > margin))
        if not hidden:
            keep.append(a)
    return keep


def behind_walls(points_xy: np.ndarray, sensor_xy: np.ndarray, walls: tuple[Wall, ...], margin: float,
                 sigma_r: float | None = None, sigma_a: np.ndarray | None = None, sigmas: float = 0.0,
                 whole_line: bool = False) -> np.ndarray:
    """Mask of detections ``points_xy (M,2)`` lying more than ``margin`` m beyond a wall as seen from their
    sensor positions ``sensor_xy (M,2)``, where the line of sight crosses the wall inside its extent (anywhere
    on the wall's line with ``whole_line``: a tunnel wall runs on past the stretch where it was fitted).

    With ``sigmas > 0``, the range σ ``sigma_r`` (m) and each detection's azimuth σ ``sigma_a (M,)`` (rad), the margin
    of a detection is at least ``sigmas`` times its position σ along the wall's normal (the range σ along the ray,
    ``r·σ_a`` across it): a return of a scatterer on the wall seen at a wide azimuth scatters that far beyond it."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    sen = np.asarray(sensor_xy, dtype=float).reshape(-1, 2)
    out = np.zeros(len(pts), dtype=bool)
    ray = pts - sen
    rng_ = np.hypot(ray[:, 0], ray[:, 1])
    u = ray / np.maximum(rng_, 1e-9)[:, None]
    for w in walls:  # at most a handful of walls
        dp = pts @ w.normal_xy - w.offset
        ds = sen @ w.normal_xy - w.offset
        m = margin
        if sigmas > 0 and sigma_r is not None and sigma_a is not None:
            un = u @ w.normal_xy  # cosine between the ray and the wall's normal
            sig_n = np.sqrt((sigma_r * un) ** 2 + (rng_ * np.asarray(sigma_a, dtype=float)) ** 2 * (1.0 - un**2))
            m = np.maximum(margin, sigmas * sig_n)
        crossing = (np.sign(dp) != np.sign(ds)) & (np.abs(dp) > m)
        t = ds / np.where(ds - dp == 0, 1.0, ds - dp)  # where the line of sight meets the wall
        cross_xy = sen + t[:, None] * (pts - sen)
        s = cross_xy @ w.direction_xy
        out |= crossing if whole_line else crossing & (s >= w.s_min - margin) & (s <= w.s_max + margin)
    return out


def wall_distance(points_xy: np.ndarray, walls: tuple[Wall, ...]) -> np.ndarray:
    """Distance ``(M,)`` of each point to the nearest wall segment's line (inf outside every wall's extent)."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    out = np.full(len(pts), np.inf)
    for w in walls:  # a handful of walls
        s = pts @ w.direction_xy
        d = np.abs(pts @ w.normal_xy - w.offset)
        out = np.where((s >= w.s_min) & (s <= w.s_max), np.minimum(out, d), out)
    return out


# ---------------------------------------------------------------------------------------------- STMR
def stmr_weights(
    candidates: np.ndarray,
    range_: np.ndarray,
    azimuth: np.ndarray,
    scan: np.ndarray,
    sensor_xyt: np.ndarray,
    confirmed_xy: np.ndarray,
    sensor: RadarSensorModel,
    range_tolerance: float,
    sigmas: float,
    max_candidates: int = 32,
) -> np.ndarray:
    """Gaussian angular-accuracy weight of each candidate detection around the confirmed scatterers.

    For candidate detection ``i`` (indices ``candidates``) seen from its scan's sensor pose, every confirmed
    scatterer (``confirmed_xy (K,2)``, world) within ``range_tolerance`` m in range is a possible true source; the
    weight is ``max exp(−½ (Δa/σ_a(a_i))²)`` over them (0 if none lies within ``sigmas`` standard deviations).
    Neighbours are found with a k-d tree (``max_candidates`` nearest inside the gate), fully vectorised.
    """
    cand = np.asarray(candidates, dtype=np.int64).reshape(-1)
    w = np.zeros(len(cand))
    conf = np.asarray(confirmed_xy, dtype=float).reshape(-1, 2)
    if len(cand) == 0 or len(conf) == 0:
        return w
    r = np.asarray(range_, dtype=float)[cand]
    a = np.asarray(azimuth, dtype=float)[cand]
    s = np.asarray(sensor_xyt, dtype=float)[np.asarray(scan, dtype=np.int64)[cand]]
    sig_a = sensor.azimuth_sigma(a)
    ang = s[:, 2] + a
    p = np.stack([s[:, 0] + r * np.cos(ang), s[:, 1] + r * np.sin(ang)], axis=1)
    gate = np.hypot(range_tolerance, r * sigmas * sig_a)  # chord of the gate arc, plus the range tolerance
    tree = cKDTree(conf)
    kq = min(max_candidates, len(conf))
    dist, idx = tree.query(p, k=kq, distance_upper_bound=float(gate.max()))
    dist = dist.reshape(len(p), kq)
    idx = idx.reshape(len(p), kq)
    found = np.isfinite(dist) & (dist <= gate[:, None])
    q = conf[np.minimum(idx, len(conf) - 1)]
    dq = q - s[:, None, :2]
    rq = np.hypot(dq[..., 0], dq[..., 1])
    aq = se2.wrap(np.arctan2(dq[..., 1], dq[..., 0]) - s[:, None, 2])
    da = se2.wrap(aq - a[:, None])
    ok = found & (np.abs(rq - r[:, None]) <= range_tolerance) & (np.abs(da) <= sigmas * sig_a[:, None])
    g = np.where(ok, np.exp(-0.5 * (da / sig_a[:, None]) ** 2), 0.0)
    return g.max(axis=1)


# ---------------------------------------------------------------------------------------------- classification
def classify_detections(
    scan: np.ndarray,
    range_: np.ndarray,
    azimuth: np.ndarray,
    rcs: np.ndarray,
    robot_poses_xyt: np.ndarray,
    mount_xyt: np.ndarray,
    sensor: RadarSensorModel,
    config: MultipathConfig | None = None,
    doppler_inlier: np.ndarray | None = None,
    track_direction: float | None = None,
    mode: RevisionMode | None = None,
    rail: Rail | None = None,
) -> Classification:
    """Classify every detection (``(M,)`` columns of the log) given per-scan ``robot_poses_xyt (n_scans,3)``.

    ``doppler_inlier (M,)`` is an optional float/bool array: 1 = consistent with the scan's ego-velocity,
    0 = inconsistent, NaN = unknown (no Doppler or no fit for that scan); it is used only when
    ``config.use_doppler``. ``track_direction`` (rad) orients the wall search (e.g. the rail direction).
    ``mode`` overrides ``config.mode``. With a curved ``rail`` (:class:`fgslam.types.Rail` polyline) the walls are
    fitted, and "behind a wall" / "on a wall" decided, in track coordinates (arc length, lateral offset), where a
    wall that follows the rail is a straight line along the track; the returned walls are then in that frame.
    """
    cfg = config or MultipathConfig()
    mode = mode or cfg.mode
    scan = np.asarray(scan, dtype=np.int64).reshape(-1)
    r = np.asarray(range_, dtype=float).reshape(-1)
    a = np.asarray(azimuth, dtype=float).reshape(-1)
    q = np.asarray(rcs, dtype=float).reshape(-1)
    m = len(scan)
    if not (len(r) == len(a) == len(q) == m):
        raise InputError(f"detection columns differ in length: scan {m}, range {len(r)}, azimuth {len(a)}, rcs {len(q)}")
    poses = se2.as_poses(robot_poses_xyt, name="robot poses")
    if m and (scan.min() < 0 or scan.max() >= len(poses)):
        raise InputError(f"detections refer to scan {int(scan.max())} but only {len(poses)} poses were given")
    clock = [time.perf_counter()]
    timings: dict[str, float] = {}

    def lap(name: str) -> None:
        now = time.perf_counter()
        timings[name] = now - clock[-1]
        clock.append(now)

    sen = sensor_poses(poses, mount_xyt)
    pts = world_points(scan, r, a, sen)
    sig = scattering_signature(scan, pts, sen, cfg.cell_size)
    ev = np.zeros(m, dtype=np.int64)
    ev[sig.theta_range < np.radians(cfg.theta_min_deg)] |= Evidence.NARROW_ANGLE
    if cfg.use_doppler and doppler_inlier is not None:
        di = np.asarray(doppler_inlier, dtype=float).reshape(-1)
        if len(di) != m:
            raise InputError(f"doppler_inlier has {len(di)} values for {m} detections")
        ev[np.isfinite(di) & (di < 0.5)] |= Evidence.DOPPLER
    lap("signature_s")

    def shadowed(model: RadarSensorModel, max_excesses: tuple[float, ...] = (cfg.shadow_max_excess,)) -> list[np.ndarray]:
        return _shadow_masks(scan, r, a, q, model.azimuth_sigma(a), cfg.shadow_sigmas, cfg.shadow_window_deg,
                             cfg.shadow_margin, cfg.shadow_rcs_db, 8, max_excesses)

    # the sensor as the log shows it, from the detections that no signature/physical test flags (persistent in the
    # world frame, not behind a stronger return on their ray at any range excess: an estimate wants only returns
    # that are surely real, so the shadow gate's range-excess limit is not applied to it): the detection model of
    # the hit ratio, then the azimuth noise
    noise, det_model, trunc_ratio = None, None, None
    if not cfg.use_shadow:
        sh = sh_ref = np.zeros(m, dtype=bool)
    elif np.isfinite(cfg.shadow_max_excess):
        sh, sh_ref = shadowed(sensor, (cfg.shadow_max_excess, np.inf))
    else:
        sh = sh_ref = shadowed(sensor)[0]
    if cfg.use_hit_ratio and cfg.detection_model:
        try:
            det_model = estimate_detection_model(scan, r, q, len(poses), (ev == 0) & ~sh_ref, sig.cell)
        except InputError:
            det_model = None  # too few persistent scatterers: the plain in-view count
    lap("detection_model_s")
    plain = np.full(m, np.nan)
    ratio = plain
    if cfg.use_hit_ratio:
        in_front = cfg.detection_truncation and cfg.truncation_in_front
        plain, expected = hit_ratios(sig, scan, sen, sensor, cfg.ratio_neighbourhood, detection=det_model,
                                     rcs_db=q if det_model is not None else None, range_=r,
                                     truncation=cfg.detection_truncation and not in_front)
        ratio = expected if expected is not None else plain
        ev[np.nan_to_num(ratio, nan=0.0) < cfg.min_hit_ratio] |= Evidence.SPARSE
        if in_front and det_model is not None and np.any(ev & Evidence.SPARSE):
            _, trunc_ratio = hit_ratios(sig, scan, sen, sensor, cfg.ratio_neighbourhood, detection=det_model,
                                        rcs_db=q, range_=r, truncation=True)
    # the strict persistence test (every in-view scan counts) decides what supports a wall and the noise estimate:
    # a wall-mirror image is as regular as its source, so only the plain ratio keeps it out of "confirmed"
    strict = np.nan_to_num(plain, nan=0.0) >= cfg.min_hit_ratio if cfg.use_hit_ratio else np.ones(m, dtype=bool)
    lap("hit_ratio_s")
    if cfg.estimate_noise:
        ref = (ev == 0) & strict & ~sh_ref & (sig.theta_range >= np.radians(cfg.noise_min_theta_deg))
        try:
            noise = estimate_sensor_noise(scan, r, a, sen, sensor, ref)
        except InputError:
            noise = None  # too few persistent scatterers: keep the datasheet
        if noise is not None:
            sensor = noise.scaled(sensor)
            if cfg.use_shadow:
                sh = shadowed(sensor)[0]
    lap("noise_s")
    if cfg.shadow_cell_share > 0:  # what persists in the world frame is not a ray's image (_persistent_unshadowed)
        sh = sh & ~_persistent_unshadowed(sig.cell, sh, (ev & int(Evidence.signature())) == 0, cfg.shadow_cell_share)
    ev[sh] |= Evidence.SHADOWED
    sig_a = sensor.azimuth_sigma(a)  # the estimated sensor's, per detection: the echo gate's and the walls' margins
    if cfg.use_echo:
        ev[faint_echoes(scan, r, a, q, sig_a, sig.cell, cfg)] |= Evidence.ECHO
    lap("shadow_s")
    walls: tuple[Wall, ...] = ()
    wall_pts, wall_sen = pts, sen[:, :2]
    if rail is not None and not rail.is_straight:
        wall_pts = np.stack(rail.locate(pts)[2:], axis=-1)
        wall_sen = np.stack(rail.locate(sen[:, :2])[2:], axis=-1)
        track_direction = 0.0
    sig_r = noise.range_sigma if noise is not None and np.isfinite(noise.range_sigma) else sensor.range_sigma
    if cfg.use_walls and cfg.max_walls > 0:
        confirmed = (ev == 0) & strict
        walls = fit_walls(wall_pts[confirmed], track_direction, cfg, np.random.default_rng(cfg.seed),
                          wall_sen[scan[confirmed]])
        ev[behind_walls(wall_pts, wall_sen[scan], walls, cfg.wall_margin, sig_r, sig_a,
                        cfg.wall_margin_sigmas)] |= Evidence.BEHIND_WALL
    if trunc_ratio is not None:
        # a weak scatterer's reported looks are the ones that fluctuated above the limit; a mirror image of a car
        # beyond the fitted stretch of the far wall is rare for another reason, and lies beyond the wall's line
        beyond = behind_walls(wall_pts, wall_sen[scan], walls, cfg.wall_margin, sig_r, sig_a, cfg.wall_margin_sigmas,
                              whole_line=True)
        back = ((ev & Evidence.SPARSE) != 0) & (np.nan_to_num(trunc_ratio, nan=0.0) >= cfg.min_hit_ratio) & ~beyond
        ev[back] &= ~int(Evidence.SPARSE)
        ratio = np.where(back, trunc_ratio, ratio)
    lap("walls_s")
    classes = np.full(m, DetectionClass.TRUE, dtype=object)
    weight = np.ones(m)
    flagged = ev != 0
    classes[flagged] = DetectionClass.FALSE
    weight[flagged] = 0.0
    if mode is RevisionMode.STMR:
        rescuable = flagged & ((ev & ~int(Evidence.signature())) == 0)
        cand = np.flatnonzero(rescuable)
        true_cells = np.unique(sig.cell[(ev == 0) & (sig.cell >= 0)])
        conf_xy = np.stack(
            [
                sig.spec.origin_x + (sig.cell_flat[true_cells] % sig.spec.width + 0.5) * sig.spec.resolution,
                sig.spec.origin_y + (sig.cell_flat[true_cells] // sig.spec.width + 0.5) * sig.spec.resolution,
            ],
            axis=1,
        )
        wts = stmr_weights(cand, r, a, scan, sen, conf_xy, sensor, cfg.stmr_range_tolerance, cfg.stmr_sigmas)
        if walls:
            # a fitted wall is a confirmed (extended) scatterer too: its specular return slides along it, so each
            # cell is hit from few positions (narrow θ_range) although the detection is real
            wd = wall_distance(wall_pts[cand], walls)
            sig_w = cfg.stmr_range_tolerance / cfg.stmr_sigmas
            ww = np.where(wd <= cfg.stmr_range_tolerance, np.exp(-0.5 * (wd / sig_w) ** 2), 0.0)
            wts = np.maximum(wts, ww)
        keep = wts > 0
        classes[cand[keep]] = DetectionClass.RELIABLE_FALSE
        weight[cand[keep]] = wts[keep]
    lap("stmr_s")
    timings["total_s"] = clock[-1] - clock[0]
    return Classification(classes, weight, ev, sig.theta_range, ratio, walls, mode, timings, noise, det_model)


# ---------------------------------------------------------------------------------------------- baseline + stats
def density_baseline(points_xy: np.ndarray, radius: float = 0.5, min_neighbours: int = 10) -> np.ndarray:
    """DBSCAN-style density filter: ``True`` (kept) for detections with at least ``min_neighbours`` other
    detections (from any scan) within ``radius`` m in the world frame, or within ``radius`` of such a core point."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    if not (radius > 0) or min_neighbours < 1:
        raise ConfigError(f"density baseline needs radius > 0 and min_neighbours >= 1, got {radius}, {min_neighbours}")
    tree = cKDTree(pts)
    counts = tree.query_ball_point(pts, radius, return_length=True) - 1
    core = counts >= min_neighbours
    if not np.any(core):
        return core
    # border points (DBSCAN): within radius of a core point
    dist, _ = cKDTree(pts[core]).query(pts, k=1, distance_upper_bound=radius)
    return core | np.isfinite(dist)


def point_statistics(classes: np.ndarray) -> dict[str, float]:
    """The paper's point-statistics table: shares of all detections flagged false, kept as reliable false, and
    finally removed (paper: 39.28 %, 30.25 %, 9.03 %)."""
    c = np.asarray(classes, dtype=object)
    n = max(len(c), 1)
    rel = float(np.sum(c == DetectionClass.RELIABLE_FALSE)) / n
    rem = float(np.sum(c == DetectionClass.FALSE)) / n
    return {"n_points": int(len(c)), "flagged_false": rel + rem, "reliable_false": rel, "removed": rem}
