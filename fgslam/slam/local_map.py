"""Local mapping shared by the online SLAM objects: submap chains, scan-to-submap matches wired as
between-factors, the loop-closure search wiring and the prediction filter.

Everything here is fed one keyframe (or scan) at a time and keeps its state between calls; nothing takes a whole
log. The sensor-specific objects (:class:`fgslam.slam.tunnel.TunnelRadarSlam`, ``fgslam.slam.laser.LaserSlam``)
configure these pieces instead of copying them.

Public API
----------
- :class:`SubmapChain` (``SubmapChainConfig``): keyframes collected into submaps in the frame of their *anchor*
  (first keyframe). Two matching policies (:class:`MatchTarget`):

  * ``FINISHED`` (tunnel radar): a submap is rasterised once when full, from the *current* estimates of its
    poses (``finish(pose_of)``), and is the reference of every following keyframe until the next one is finished;
  * ``BUILDING`` (laser): the submap being built is the reference, its table rebuilt every ``table_every``
    insertions; a new submap starts at the keyframe that closed the old one, seeded with the last
    ``overlap_scans`` keyframes (overlapping submaps).

  ``add(k, scan, pose_world)`` inserts a keyframe (``insert_late`` adds the points of one added without them);
  ``ready`` says the building submap is full;
  ``finish(pose_of) -> Submap`` closes it; ``reference`` is the submap to match against (or None), ``prepare()``
  rasterises its table ahead of the next match;
  ``older_within(pose, distance, count)`` gives long-baseline partners. Finished submaps are kept only while
  their anchor is within ``keep_distance_m`` of the newest pose (bounded memory; 0 keeps the last
  ``keep_count``).
- :func:`accept_match` / :class:`MatchWiring`: a :class:`frontends.csm.MatchResult` is accepted when its mean score
  is above the floor and its covariance finite; ``MatchWiring.add(backend, i, j, result, robust)`` adds
  ``between(i, j)`` with ``covariance_scale ×`` the surface covariance and counts matches/rejections/degenerate
  matches (``backend=None`` only counts: the filter baselines).
- :class:`LoopSearch`: the wiring of :class:`frontends.loop_closure.LoopClosureDetector` (CSM global matcher):
  metres travelled along the path per key (``record_travel``), ``query(backend, k, points_xy) -> bool`` (True when
  a closure was accepted; the backend is then updated and the anchors refreshed),
  ``add_submap(submap, last_key, anchor_xy=None)``.
- :class:`TrackFilter` (``PredictionConfig``): the constant-velocity Kalman filter along a track (state
  ``[x, v, y, θ]`` in the track frame) that predicts the next keyframe, fused with encoder velocity, matches and
  a rail.
- :func:`tangent_to_world`: a Pose2 tangent (body-frame) covariance on world axes.

Covariances: every ``cov_xyt`` handed to the backend here is in the Pose2 tangent at the measurement, as the
matcher returns it (``frontends.csm``); :func:`tangent_to_world` rotates one onto world axes for the filter.
"""

from __future__ import annotations

import math
import enum
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from fgslam import se2
from fgslam._growing import Growing
from fgslam.backend import Backend
from fgslam.errors import ConfigError, InputError
from fgslam.types import Rail, Robust
from frontends.csm import CorrelativeScanMatcher, LookupTable, MatchResult
from frontends.loop_closure import (CsmGlobalMatcher, CsmLoopMatcherConfig, LoopClosureConfig, LoopClosureDetector,
                                    SubmapRef)
from frontends.scan import Scan
from frontends.submap import Submap, SubmapConfig

__all__ = [
    "MatchTarget",
    "checked_stamp",
    "SubmapChainConfig",
    "SubmapChain",
    "accept_match",
    "MatchWiring",
    "LoopSearch",
    "PredictionConfig",
    "TrackFilter",
    "tangent_to_world",
]


# ---------------------------------------------------------------------- submaps
class MatchTarget(enum.Enum):
    """Which submap a new keyframe is matched against."""

    FINISHED = "finished"  # the last finished submap (rasterised once from the current estimates)
    BUILDING = "building"  # the submap being built (table rebuilt every ``table_every`` insertions)


@dataclass(frozen=True)
class SubmapChainConfig:
    """A chain of submaps: ``submap`` (``max_scans`` keyframes or ``max_distance`` m of travel per submap, the
    lookup-table settings), the matching policy ``target``, ``overlap_scans`` (keyframes copied into a new submap,
    ``BUILDING`` only), ``table_every`` (insertions between table rebuilds, ``BUILDING`` only) and the finished
    submaps kept for long baselines: those whose anchor is within ``keep_distance_m`` of the newest keyframe
    (0: the last ``keep_count`` regardless of distance)."""

    submap: SubmapConfig = field(default_factory=SubmapConfig)
    target: MatchTarget = MatchTarget.FINISHED
    overlap_scans: int = 0
    table_every: int = 1
    keep_distance_m: float = 0.0
    keep_count: int = 2

    def __post_init__(self) -> None:
        if self.overlap_scans < 0 or self.table_every < 1 or self.keep_count < 1 or not self.keep_distance_m >= 0:
            raise ConfigError(
                "submap chain: overlap_scans >= 0, table_every >= 1, keep_count >= 1 and keep_distance_m >= 0 "
                f"required, got {self}"
            )
        if self.target is MatchTarget.BUILDING and self.overlap_scans >= self.submap.max_scans:
            raise ConfigError("submap chain: overlap_scans must be below submap.max_scans")


class SubmapChain:
    """Scan-to-submap bookkeeping (see the module docstring).

    ``FINISHED``: keyframes are collected; when ``max_scans`` of them (or ``max_distance`` m) are in, ``finish``
    rasterises the submap once from the current estimates of its poses and it becomes the reference every
    following keyframe is matched against until the next one is finished. The match is a between-factor from
    the reference's anchor (its first pose) to the keyframe: a baseline of one to two submaps, not a chain of
    neighbours.

    ``BUILDING``: the reference is the submap being built; ``add`` inserts a keyframe at its pose relative to the
    anchor's estimate; ``finish`` starts a new submap at the newest keyframe, seeded with the last
    ``overlap_scans`` keyframes.
    """

    def __init__(self, cfg: SubmapChainConfig):
        self.cfg = cfg
        self.building: list[tuple[int, Scan]] = []
        self.reference: Submap | None = None
        self.finished: list[Submap] = []
        self._travelled = 0.0
        self._last: np.ndarray | None = None
        self._active: Submap | None = None  # BUILDING: the submap being built
        self._table: LookupTable | None = None
        self._table_age = 0
        self._new = 0  # BUILDING: keyframes inserted since the anchor (not the overlap copies)

    # -- both policies
    def add(self, k: int, scan: Scan | None, pose_world: np.ndarray, anchor_world: np.ndarray | None = None,
            previous_world: np.ndarray | None = None) -> None:
        """Insert keyframe ``k`` (``scan`` None: no usable points, only the travel counts) at ``pose_world``.

        ``BUILDING``: ``anchor_world`` is the anchor's current estimate (the keyframe goes in at its pose
        relative to it); the first call starts the first submap at ``pose_world``. ``previous_world``: the
        previous keyframe's current estimate, the start of this step's travel (default: where it was added)."""
        pose_world = np.asarray(pose_world, dtype=float).reshape(3)
        if self._last is not None:
            prev = self._last if previous_world is None else np.asarray(previous_world, dtype=float)
            self._travelled += float(np.hypot(*(pose_world[:2] - prev[:2])))
        self._last = pose_world.copy()
        if self.cfg.target is MatchTarget.FINISHED:
            if scan is not None:
                self.building.append((k, scan))
            return
        if self._active is None:
            self._active = Submap(pose_world, self._unbounded(), anchor_index=k)
        if scan is not None:
            if k == self._active.anchor_index:
                at = pose_world
            else:
                rel = se2.between(anchor_world if anchor_world is not None else self._active.anchor_pose, pose_world)
                at = se2.compose(self._active.anchor_pose, rel)
            self._active.insert(scan, at, index=k)
            self._table_age += 1
        self.building = (self.building + [(k, scan)])[-max(self.cfg.overlap_scans, 1):]
        self._new += 1

    def insert_late(self, k: int, scan: Scan, pose_world: np.ndarray, anchor_world: np.ndarray) -> None:
        """``BUILDING``: the points of keyframe ``k``, added earlier without them (``add(k, None, ...)``), at
        ``pose_world`` relative to the anchor's current estimate ``anchor_world`` (the laser's deferred insertion)."""
        rel = se2.between(np.asarray(anchor_world, dtype=float), np.asarray(pose_world, dtype=float))
        self._active.insert(scan, se2.compose(self._active.anchor_pose, rel), index=k)
        self._table_age += 1
        self.building = [(j, scan if j == k else sc) for j, sc in self.building]

    @property
    def ready(self) -> bool:
        """The building submap is full."""
        c = self.cfg.submap
        if self.cfg.target is MatchTarget.FINISHED:
            return len(self.building) >= c.max_scans or (
                c.max_distance > 0 and self._travelled >= c.max_distance and len(self.building) >= 2
            )
        return self._new >= c.max_scans or (c.max_distance > 0 and self._travelled >= c.max_distance)

    def finish(self, pose_of: Callable[[int], np.ndarray]) -> Submap:
        """Close the building submap (``pose_of(key)``: current world estimate of a keyframe) and return it."""
        if self.cfg.target is MatchTarget.FINISHED:
            anchor = self.building[0][0]
            sm = Submap(pose_of(anchor), self.cfg.submap, anchor_index=anchor)
            for k, scan in self.building:
                sm.insert(scan, pose_of(k), index=k)
            self.reference = sm  # rasterised once, by prepare() or the first match
            self.building = []
        else:
            sm = self._active
            k_new, scan_new = self.building[-1]
            nxt = Submap(pose_of(k_new), self._unbounded(), anchor_index=k_new)
            for j, sc in self.building[-self.cfg.overlap_scans - 1 : -1] if self.cfg.overlap_scans else []:
                if sc is not None:
                    nxt.insert(sc, pose_of(j), index=j)
            if scan_new is not None:
                nxt.insert(scan_new, pose_of(k_new), index=k_new)
            self._active, self._table, self._new = nxt, None, 0
        self._travelled = 0.0
        self.finished.append(sm)
        self._prune()
        return sm

    def prepare(self) -> None:
        """Rasterise the reference's lookup table now if it is not built yet (a caller with idle time, e.g. a scan
        that completes no keyframe, moves that cost out of the next match; the table is the same either way)."""
        if self.reference is not None:
            _ = self.reference.table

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

    # -- BUILDING
    @property
    def active(self) -> Submap | None:
        """``BUILDING``: the submap being built (None before the first keyframe)."""
        return self._active

    def active_table(self) -> LookupTable | None:
        """``BUILDING``: the active submap's table, rebuilt when ``table_every`` insertions old (None if empty)."""
        if self._active is None or self._active.n_scans == 0:
            return None
        if self._table is None or self._table_age >= self.cfg.table_every:
            self._table, self._table_age = self._active.table, 0
        return self._table

    def _unbounded(self) -> SubmapConfig:
        # fullness is decided by the chain (new keyframes and travel since the anchor), not by Submap, whose
        # counters would include the overlap copies
        c = self.cfg.submap
        return SubmapConfig(max_scans=10**9, max_distance=0.0, min_weight=c.min_weight, table=c.table)

    def _prune(self) -> None:
        """Bound the finished submaps kept (their tables are the memory): by anchor distance, else by count."""
        c = self.cfg
        if c.keep_distance_m > 0 and self._last is not None:
            while len(self.finished) > 1 and np.hypot(*(self.finished[0].anchor_pose[:2] - self._last[:2])) > c.keep_distance_m:
                self.finished.pop(0)
        else:
            del self.finished[: max(len(self.finished) - c.keep_count, 0)]


# ---------------------------------------------------------------------- matches -> factors
def accept_match(m: MatchResult, min_mean_score: float) -> bool:
    """A match is used when its mean point score is above ``min_mean_score`` and its covariance is finite."""
    return bool(np.isfinite(m.mean_score) and m.mean_score >= min_mean_score and np.all(np.isfinite(m.covariance)))


@dataclass
class MatchWiring:
    """Accepted matches become ``between(i, j)`` factors with ``covariance_scale × Σ_surface`` (Pose2 tangent
    at the measurement, as :mod:`frontends.csm` returns it); counts every decision."""

    min_mean_score: float
    covariance_scale: float
    n_matches: int = 0
    n_rejected: int = 0
    n_degenerate: int = 0

    def add(self, backend: Backend | None, i: int, j: int, result: MatchResult, robust: Robust | None = None) -> bool:
        """Add the factor (``backend`` None: only judge and count); True when the match was accepted."""
        if not accept_match(result, self.min_mean_score):
            self.n_rejected += 1
            return False
        self.n_matches += 1
        self.n_degenerate += int(np.any(result.degenerate))
        if backend is not None:
            backend.add_between(i, j, result.pose, self.covariance_scale * result.covariance, robust=robust)
        return True


# ---------------------------------------------------------------------- loop closure
class LoopSearch:
    """Loop-closure wiring: a :class:`LoopClosureDetector` with the CSM global matcher, fed finished submaps and
    queried once per keyframe; ``record_travel(k, metres)`` keeps the path length at every key for the
    ``min_travel_m`` revisit filter (keys must be recorded in increasing order)."""

    def __init__(self, config: LoopClosureConfig, matcher_config: CsmLoopMatcherConfig, matcher: CorrelativeScanMatcher):
        self.detector = LoopClosureDetector(config, CsmGlobalMatcher(matcher, matcher_config))
        # (key, metres) of every key, packed (16 B per key, not two Python objects; issue 16)
        self._keys = Growing((), np.int64)
        self._metres = Growing(())

    def record_travel(self, k: int, metres: float) -> None:
        if len(self._keys) and self._keys[-1] == k:
            self._metres[-1] = metres
            return
        self._keys.append(k)
        self._metres.append(metres)

    def travelled(self, k: int) -> float:
        """Metres along the path at key ``k`` (the last recorded key at or before ``k``)."""
        if not len(self._keys):
            return 0.0
        i = int(np.searchsorted(self._keys[:], k, side="right")) - 1  # O(log n) on a view
        return float(self._metres[max(i, 0)])

    def query(self, backend: Backend, k: int, points_xy: np.ndarray) -> bool:
        """Search closures of key ``k``; on acceptance update the backend and refresh the anchors."""
        before = self.detector.stats.accepted  # a held candidate of an earlier query may be accepted now too
        self.detector.query(backend, k, points_xy, travelled=self.travelled)
        if self.detector.stats.accepted > before:
            backend.update()
            self.detector.refresh(backend.pose)
            return True
        return False

    def add_submap(self, submap: Submap, last_key: int, anchor_xy: np.ndarray | None = None) -> None:
        """Register a finished submap (its points in the anchor frame) whose last keyframe is ``last_key``;
        ``anchor_xy`` is the anchor's current position (default: the submap's own anchor pose). Its member scans'
        keys, poses in the anchor frame and which member every point came from go along (a closure can be attached
        to a member, ``LoopClosureConfig.attach``)."""
        keys = np.array([-1 if j is None else j for j in submap.scan_indices], dtype=int)
        poses = np.array(submap.scan_poses, dtype=float).reshape(-1, 3)
        valid = keys >= 0
        row = np.where(valid, np.cumsum(valid) - 1, -1)  # insertion order -> row among the keyed members
        self.detector.add_submap(
            SubmapRef(len(self.detector.submaps), submap.anchor_index, last_key, submap.points_xy(),
                      member_keys=keys[valid], members_xyt=poses[valid], point_members=row[submap.point_scans()]),
            submap.anchor_pose[:2] if anchor_xy is None else np.asarray(anchor_xy, dtype=float)[:2],
        )

    @property
    def stats(self) -> dict:
        return self.detector.stats.as_dict()


# ---------------------------------------------------------------------- prediction
@dataclass(frozen=True)
class PredictionConfig:
    """Kalman filter along the track, and the constant-velocity factor used without odometry."""

    accel_sigma: float = 0.5  # m/s^2, white acceleration
    encoder_velocity_sigma: float = 0.03  # m/s
    lateral_walk_sigma: float = 0.003  # m per step
    heading_walk_sigma: float = 0.001  # rad per step
    cv_sigma_xyt: tuple[float, float, float] = (0.03, 0.005, 0.003)  # per step, no-odometry chain factor


class TrackFilter:
    """Linear Kalman filter along a straight track: state ``[x, v, y, θ]`` in the track frame.

    The equations are filterpy's ``KalmanFilter`` (``x = F x``, ``P = F P Fᵀ + Q``; the Joseph-form update),
    written out with the same numpy calls in the same order so that the online objects do not import filterpy,
    whose package import pulls in ``scipy.stats`` (about a second per command); ``tests/test_track_filter.py``
    checks the two step by step.
    """

    def __init__(self, cfg: PredictionConfig, start_xyt: np.ndarray, start_sigma: tuple[float, float, float]):
        self.cfg = cfg
        self.x = np.array([start_xyt[0], 0.0, start_xyt[1], start_xyt[2]], dtype=float).reshape(4, 1)
        self.P = np.diag([start_sigma[0] ** 2, 0.5**2, start_sigma[1] ** 2, start_sigma[2] ** 2])

    def predict(self, dt: float) -> None:
        c = self.cfg
        F = np.eye(4)
        F[0, 1] = dt
        q = c.accel_sigma**2
        Q = np.zeros((4, 4))
        Q[:2, :2] = q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        Q[2, 2] = c.lateral_walk_sigma**2
        Q[3, 3] = c.heading_walk_sigma**2
        self.x = np.dot(F, self.x)
        self.P = np.dot(np.dot(F, self.P), F.T) + Q

    def _update(self, z: np.ndarray, R: np.ndarray, H: np.ndarray) -> None:
        y = z - np.dot(H, self.x)
        PHT = np.dot(self.P, H.T)
        S = np.dot(H, PHT) + R
        K = np.dot(PHT, np.linalg.inv(S))
        self.x = self.x + np.dot(K, y)
        I_KH = np.eye(4) - np.dot(K, H)
        self.P = np.dot(np.dot(I_KH, self.P), I_KH.T) + np.dot(np.dot(K, R), K.T)

    def update_velocity(self, v: float, sigma: float) -> None:
        self._update(np.array([[v]]), np.array([[sigma**2]]), np.array([[0.0, 1.0, 0.0, 0.0]]))

    def update_pose(self, xyt: np.ndarray, cov: np.ndarray) -> None:
        """Absolute pose ``[x, y, θ]`` (track frame) with a 3x3 covariance on those axes."""
        H = np.zeros((3, 4))
        H[0, 0] = H[1, 2] = H[2, 3] = 1.0
        z = np.asarray(xyt, dtype=float).reshape(3, 1).copy()
        z[2, 0] = self.x[3, 0] + se2.wrap(z[2, 0] - self.x[3, 0])
        self._update(z, np.asarray(cov, dtype=float), H)

    def update_rail(self, rail: Rail) -> None:
        H = np.zeros((2, 4))
        H[0, 2] = H[1, 3] = 1.0
        self._update(np.zeros((2, 1)), np.diag([rail.lateral_sigma**2, rail.heading_sigma**2]), H)

    @property
    def pose(self) -> np.ndarray:
        x = self.x[:, 0]
        return np.array([x[0], x[2], x[3]])

    @property
    def velocity(self) -> float:
        return float(self.x[1, 0])

    @property
    def pose_covariance(self) -> np.ndarray:
        """3x3 covariance of ``[x, y, θ]`` (track frame)."""
        idx = [0, 2, 3]
        return np.asarray(self.P)[np.ix_(idx, idx)].copy()


def tangent_to_world(cov_body: np.ndarray, theta: float) -> np.ndarray:
    """Pose2 tangent covariance (body frame at heading ``theta``) on world axes (x, y, θ)."""
    J = np.eye(3)
    J[:2, :2] = se2.rotation(theta)
    return J @ cov_body @ J.T


def checked_stamp(where: str, stamp, previous: float | None) -> float:
    """``stamp`` as a finite float that increases over ``previous`` (the online objects' per-call check); else an
    :class:`~fgslam.errors.InputError` naming ``where``."""
    try:
        t = float(stamp)
    except (TypeError, ValueError):
        raise InputError(f"{where}: stamp must be a number, got {stamp!r}") from None
    if not math.isfinite(t):
        raise InputError(f"{where}: stamp is not finite ({stamp!r})")
    if previous is not None and t <= previous:
        raise InputError(f"{where}: stamp {t!r} does not increase (previous {previous!r})")
    return t
