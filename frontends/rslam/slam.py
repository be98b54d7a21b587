"""The R-SLAM front-end: motion correction, multi-look anti-speckle, scan-to-submap matching and map merging.

Maps are **submaps with anchor poses**: rotations ``[jL, (j+1)L)`` are merged (with the paper's merging rule) into
submap ``j``, drawn in the frame of its anchor, the submap's first rotation, at their poses relative to it. A rotation
of submap ``j`` is matched against submap ``j-1`` (the current one while ``j = 0``), so the measurement is the pose
of rotation ``k`` in the frame of an anchor 1–2 submaps back: a long-baseline between-factor that keeps the
map's information instead of chaining matches like odometry. Submaps move rigidly with their anchor when the smoother
moves it. The global map (``map``) is composed from the submaps at their anchors' latest poses; submaps that are
``settle_submaps`` behind are merged into it for good (bounded memory; no loop closure moves them any more).
A match against a submap is only as good as the submap's own member poses: the covariance it returns adds their
uncertainty relative to the anchor (``_Submap.frame_covariance``, from the caller's joint covariances).

It knows nothing of the factor graph: :meth:`RSlamFrontend.match` returns a ``MatchResult`` (with ``anchor`` and
``anchor_xyt``) for the next rotation at a predicted pose, :meth:`RSlamFrontend.commit` accepts the pose the
caller settled on (the pipeline uses the iSAM2 estimate), and :meth:`RSlamFrontend.refresh` takes new estimates.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from fgslam import se2
from fgslam.errors import InputError
from fgslam.io.polarlog import PolarSensor
from frontends.rslam.matcher import CorrelationMatcher, MatcherConfig, MatchResult
from frontends.rslam.powermap import PowerMap, PowerMapConfig
from frontends.rslam.render import Patch, PolarRenderer, scan_intensity

__all__ = ["RSlamConfig", "PreparedScan", "RSlamFrontend", "multilook"]


@dataclass(frozen=True)
class RSlamConfig:
    """``motion_correction``: de-skew rows with odometry + gyro; ``looks``: the multi-look filter's n (1 = off);
    ``match_resolution``: cell of the scan image used for matching (a multiple of the map cell);
    ``submap_rotations``: L, rotations per submap (0 = one map for the whole run, anchored at the first rotation);
    ``settle_submaps``: submaps kept movable behind the current one before they are merged into the global map;
    ``upsample_merge``: render a rotation for the map at ``match_resolution`` and merge it bilinearly into the
    finer map (4x fewer polar lookups; the 1 m bins and 1° rows hold no 0.2 m detail beyond ~12 m) instead of
    rendering it at ``map.resolution``; ``beam_clip_db``: keep each return only within this many dB of its peak
    across the beam (0 = off; see ``render.scan_intensity``); ``member_uncertainty``: add the uncertainty of the
    submap's member poses relative to its anchor to the match covariance (needs a ``joint_covariance`` source, see
    :class:`RSlamFrontend`)."""

    motion_correction: bool = True
    looks: int = 3
    match_resolution: float = 0.4
    max_range: float = 0.0  # 0 = the sensor's
    submap_rotations: int = 30
    settle_submaps: int = 3
    member_uncertainty: bool = True
    beam_clip_db: float = 3.0
    upsample_merge: bool = True
    map: PowerMapConfig = field(default_factory=PowerMapConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)

    def __post_init__(self) -> None:
        if self.looks < 1:
            raise InputError(f"rslam.looks must be >= 1, got {self.looks}")
        r = self.match_resolution / self.map.resolution
        if abs(r - round(r)) > 1e-6 or round(r) < 1:
            raise InputError(f"rslam.match_resolution {self.match_resolution} must be a multiple of map.resolution "
                             f"{self.map.resolution}")
        if self.submap_rotations < 0 or self.settle_submaps < 1:
            raise InputError("rslam.submap_rotations must be >= 0 and rslam.settle_submaps >= 1")
        if self.max_range < 0:
            raise InputError("rslam.max_range must be >= 0")
        if not (math.isfinite(self.beam_clip_db) and self.beam_clip_db >= 0):
            raise InputError(f"rslam.beam_clip_db must be >= 0, got {self.beam_clip_db!r}")


@dataclass(frozen=True)
class PreparedScan:
    """A rotation ready to render: ``intensity (A,B)``, ``azimuths (A,)``, ``row_poses (A,3)`` or None."""

    intensity: np.ndarray
    azimuths: np.ndarray
    row_poses: np.ndarray | None
    end_time: float


def multilook(current: Patch, looks: list[Patch]) -> Patch:
    """Incoherent average of ``current`` and earlier looks on the same lattice, over the footprint of ``current``:
    each cell is the mean of the looks that observed it (the seed's multi-look anti-speckle filter)."""
    total = current.values.astype(np.float32).copy()
    count = current.observed.astype(np.float32)
    H, W = total.shape
    for p in looks:
        if abs(p.resolution - current.resolution) > 1e-9:
            raise InputError("multi-look patches must share the lattice resolution")
        x0, y0 = max(current.gx0, p.gx0), max(current.gy0, p.gy0)
        x1 = min(current.gx0 + W, p.gx0 + p.values.shape[1])
        y1 = min(current.gy0 + H, p.gy0 + p.values.shape[0])
        if x1 <= x0 or y1 <= y0:
            continue
        dst = (slice(y0 - current.gy0, y1 - current.gy0), slice(x0 - current.gx0, x1 - current.gx0))
        src = (slice(y0 - p.gy0, y1 - p.gy0), slice(x0 - p.gx0, x1 - p.gx0))
        total[dst] += p.values[src]
        count[dst] += p.observed[src]
    return Patch(current.gx0, current.gy0, current.resolution, total / np.maximum(count, 1.0), count > 0)


class _Submap:
    """A ``PowerMap`` in the frame of rotation ``anchor`` (its first member), with the members' indices and their
    poses in that frame when they were merged (``member_xyt``), and the members' joint covariance (with the
    anchor's first) for the map version it was computed at."""

    def __init__(self, anchor: int, config: PowerMapConfig):
        self.anchor = anchor
        self.map = PowerMap(config)
        self.member_index: list[int] = []
        self.member_xyt: list[np.ndarray] = []
        self.joint: np.ndarray | None = None  # (3M,3M) over the members ``joint_members`` (the anchor first)
        self.joint_members = np.zeros(0, int)
        self.joint_version = -1

    def update_joint(self, joint_covariance: Callable[[list[int]], np.ndarray], max_members: int = 32) -> None:
        """Read the joint covariance of (at most ``max_members``, evenly spaced) members when the map changed."""
        if self.joint_version == self.map.n_updates:
            return
        n = len(self.member_index)
        self.joint_members = np.unique(np.round(np.linspace(0, n - 1, min(n, max_members))).astype(int))
        self.joint = joint_covariance([self.member_index[i] for i in self.joint_members])
        self.joint_version = self.map.n_updates

    def frame_covariance(self, z_xyt: np.ndarray, max_range: float) -> np.ndarray:
        """Covariance (body frame of ``z_xyt``, a pose in the anchor's frame) that the members' pose errors add to a
        match at ``z_xyt``.

        Member ``i`` drawn at the estimate ``z_i exp(ε_i^rel)`` (relative to the anchor) instead of the truth moves
        its part of the map by ``exp(Ad(z_i) ε_i^rel)``; a scan matched to it moves by the same, i.e. by
        ``Ad(z^-1 z_i) ε_i^rel`` in its own body frame. The map is a blend of the members, weighted by how much of
        the scan's disc each member's disc overlaps (``w_i ∝ 1 - d_i / 2R``), so the scan moves by
        ``Σ w_i Ad(z^-1 z_i) ε_i^rel`` with ``ε_i^rel = ε_i - Ad(z_i^-1) ε_a`` (``ε`` the pose errors in the
        backend's joint marginal ``joint``): ``Σ = J joint Jᵀ``. The joint covariance holds the correlation of the
        members' errors (the anchor's error is common to all of them; neighbours share odometry)."""
        if self.joint is None or len(self.joint_members) < 2:
            return np.zeros((3, 3))
        zi = np.asarray(self.member_xyt)[self.joint_members]
        d = np.hypot(zi[:, 0] - z_xyt[0], zi[:, 1] - z_xyt[1])
        w = np.clip(1.0 - d / (2.0 * max_range), 0.0, None)
        if w.sum() <= 0:
            return np.zeros((3, 3))
        w /= w.sum()
        z = np.asarray(z_xyt, float)
        J = (w[:, None, None] * se2.adjoint(se2.between(z, zi))).transpose(1, 0, 2).reshape(3, -1)  # (3, 3M)
        J[:, :3] -= se2.adjoint(se2.inverse(z))  # the anchor's error, through every member (Σ w_i = 1)
        cov = J @ self.joint @ J.T
        return 0.5 * (cov + cov.T)


class RSlamFrontend:
    """State: the submaps, the latest known world pose of every committed rotation, and the last ``looks - 1``
    rotations not yet merged.

    The merge is delayed until a rotation leaves the multi-look window, so a map never contains a look that is
    being matched (a look already in the map would pull the match towards its own, predicted, pose).
    """

    def __init__(self, sensor: PolarSensor, config: RSlamConfig | None = None,
                 joint_covariance: Callable[[list[int]], np.ndarray] | None = None):
        """``joint_covariance(indices)``: joint covariance ``(3n,3n)`` of those rotations' poses (body frames; the
        pipeline passes the backend's joint marginals). It is read once per version of a submap, at its first
        match, for ``member_uncertainty``."""
        self.sensor = sensor
        self.config = config or RSlamConfig()
        self.joint_covariance = joint_covariance
        max_range = self.config.max_range or sensor.max_range
        self.fine = PolarRenderer(sensor, self.config.map.resolution, max_range)
        self.mid = PolarRenderer(sensor, self.config.match_resolution, max_range)
        self.matcher = CorrelationMatcher(self.config.matcher)
        self.poses: list[np.ndarray] = []  # latest world pose of every committed rotation
        self.submaps: dict[int, _Submap] = {}
        self._settled = PowerMap(self.config.map)  # submaps merged for good
        self._composed: PowerMap | None = None
        # (rotation index, prepared scan, {submap id: its matching-resolution look in that submap's frame})
        self.pending: deque[tuple[int, PreparedScan, dict]] = deque()

    def prepare(self, power: np.ndarray, azimuths_rad: np.ndarray, end_time_s: float,
                row_poses: np.ndarray | None) -> PreparedScan:
        """A rotation (``power (A,B)`` dB counts, ``azimuths_rad (A,)`` sensor frame, the stamp of its last row):
        intensity above the noise floor and (when motion correction is on) the rows' relative poses ``(A,3)``."""
        return PreparedScan(scan_intensity(power, self.sensor, self.config.beam_clip_db),
                            np.asarray(azimuths_rad, dtype=float),
                            row_poses if self.config.motion_correction else None, float(end_time_s))

    def _submap_id(self, k: int) -> int:
        return k // self.config.submap_rotations if self.config.submap_rotations else 0

    def starts_submap(self, k: int) -> bool:
        """Rotation ``k`` is the anchor (first rotation) of its submap."""
        return k == 0 or self._submap_id(k) != self._submap_id(k - 1)

    @property
    def has_map(self) -> bool:
        return bool(self.poses)

    @property
    def map(self) -> PowerMap:
        """The global map (world frame): settled submaps plus the live ones at their anchors' latest poses."""
        if self._composed is None:
            out = self._settled.copy()
            for sm in self.submaps.values():
                out.add_map(sm.map, self.poses[sm.anchor])
            self._composed = out
        return self._composed

    def reference(self, k: int) -> _Submap:
        """The submap rotation ``k`` is matched against: the previous one, or the current one while it has none."""
        j = self._submap_id(k)
        for cand in (j - 1, j):
            sm = self.submaps.get(cand)
            if sm is not None and sm.map.n_updates > 0:
                return sm
        live = [sm for sm in self.submaps.values() if sm.map.n_updates > 0]
        if not live:
            raise InputError("no submap to match against: commit() rotations first")
        return live[-1]

    def _local(self, sm: _Submap, pose_xyt: np.ndarray) -> np.ndarray:
        return se2.compose(se2.inverse(self.poses[sm.anchor]), np.asarray(pose_xyt, float))

    def scan_image(self, prepared: PreparedScan, pose_local: np.ndarray, sm: _Submap) -> Patch:
        """The multi-look matching image of ``prepared`` at ``pose_local`` (submap frame) with the pending looks."""
        cur = self.mid.render(prepared.intensity, prepared.azimuths, prepared.row_poses, pose_local)
        if self.config.looks > 1 and self.pending:
            looks = []
            for i, prep, cache in self.pending:
                if sm.anchor not in cache:
                    cache[sm.anchor] = self.mid.render(prep.intensity, prep.azimuths, prep.row_poses,
                                                       self._local(sm, self.poses[i]))
                looks.append(cache[sm.anchor])
            cur = multilook(cur, looks)
        return cur

    def match(self, prepared: PreparedScan, predicted_xyt: np.ndarray) -> MatchResult:
        """Match the multi-look image of the next rotation (placed at the world prediction) against its reference
        submap. ``pose_xyt`` of the result is in the world, ``anchor_xyt`` in the frame of rotation ``anchor``."""
        if not self.has_map:
            raise InputError("match() before the first commit(): the map is empty")
        while self.pending and not any(sm.map.n_updates for sm in self.submaps.values()):
            self._flush(1)
        sm = self.reference(len(self.poses))
        pred_local = self._local(sm, predicted_xyt)
        m = self.matcher.match(self.scan_image(prepared, pred_local, sm), sm.map, pred_local)
        world = se2.compose(self.poses[sm.anchor], m.pose_xyt)
        member = None
        if self.config.member_uncertainty and self.joint_covariance is not None:
            # members are frozen once merged; the covariance is read when the submap is complete (its first match
            # as the previous submap), and at every match while it is still growing (the run's first submap)
            sm.update_joint(self.joint_covariance)
            member = sm.frame_covariance(m.pose_xyt, self.fine.max_range)
        cov = m.cov_xyt if member is None else m.cov_xyt + member
        return replace(m, pose_xyt=world, cov_xyt=cov, anchor=sm.anchor, anchor_xyt=m.pose_xyt, member_cov_xyt=member)

    def commit(self, prepared: PreparedScan, pose_xyt: np.ndarray) -> None:
        """Accept ``pose_xyt`` (world) for the next rotation; the oldest look beyond the window is merged."""
        self.poses.append(np.asarray(pose_xyt, dtype=float).copy())
        self.pending.append((len(self.poses) - 1, prepared, {}))
        self._flush(len(self.pending) - (self.config.looks - 1))

    def refresh(self, pose_of: Callable[[int], np.ndarray]) -> None:
        """Take the latest estimates of the rotations that still matter (live anchors, pending rotations)."""
        for i in {sm.anchor for sm in self.submaps.values()} | {p[0] for p in self.pending}:
            self.poses[i] = np.asarray(pose_of(i), dtype=float)
        self._composed = None

    def finish(self, pose_of: Callable[[int], np.ndarray] | None = None) -> None:
        """Merge every pending rotation (end of the run), after taking the final estimates when given."""
        if pose_of is not None:
            self.refresh(pose_of)
        self._flush(len(self.pending))

    def _flush(self, n: int) -> None:
        for _ in range(max(n, 0)):
            i, prep, _ = self.pending.popleft()
            j = self._submap_id(i)
            sm = self.submaps.get(j)
            if sm is None:
                sm = self.submaps[j] = _Submap(i, self.config.map)
            local = self._local(sm, self.poses[i])
            renderer = self.mid if self.config.upsample_merge else self.fine
            sm.map.add(renderer.render(prep.intensity, prep.azimuths, prep.row_poses, local))
            sm.member_index.append(i)
            sm.member_xyt.append(local)
            for old in [o for o in self.submaps if o < j - self.config.settle_submaps]:
                gone = self.submaps.pop(old)
                self._settled.add_map(gone.map, self.poses[gone.anchor])
        self._composed = None
