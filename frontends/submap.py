"""Submaps for scan-to-submap matching, plus scan-to-scan / scan-to-submap helpers.

A ``Submap`` holds points (weights, covariances) from several scans in the frame of its *anchor* (the robot pose of
its first scan). It is closed when it holds ``max_scans`` scans or the robot moved ``max_distance`` metres since the
anchor; its lookup table is rebuilt lazily, only when asked for after an insertion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fgslam import se2
from fgslam.errors import ConfigError, InputError
from frontends.csm import CorrelativeScanMatcher, LookupTable, LookupTableConfig, MatchResult, SearchWindow
from frontends.scan import Scan

__all__ = ["SubmapConfig", "Submap", "match_scan_to_scan", "match_scan_to_submap"]


@dataclass(frozen=True)
class SubmapConfig:
    """When a submap is full: ``max_scans`` scans, or ``max_distance`` m of travel from the anchor (0 = no limit).

    ``min_weight``: points with a weight below this are not inserted. ``table``: how the lookup table is built.
    """

    max_scans: int = 10
    max_distance: float = 0.0
    min_weight: float = 0.0
    table: LookupTableConfig = field(default_factory=LookupTableConfig)

    def __post_init__(self) -> None:
        if self.max_scans < 1:
            raise ConfigError(f"submap max_scans must be >= 1, got {self.max_scans}")
        if not (np.isfinite(self.max_distance) and self.max_distance >= 0):
            raise ConfigError(f"submap max_distance must be >= 0, got {self.max_distance}")
        if not (0 <= self.min_weight <= 1):
            raise ConfigError(f"submap min_weight must be in [0, 1], got {self.min_weight}")


class Submap:
    """Points of several scans in the anchor frame; ``table`` is the (lazily rebuilt) likelihood grid.

    ``anchor_pose`` is the anchor's pose in the world (or any common) frame; ``insert(scan, pose)`` takes the scan's
    robot pose in that same frame. A match against ``table`` yields the scan pose in the anchor frame, i.e. the
    between-measurement ``between(x_anchor, x_scan)``.
    """

    def __init__(self, anchor_pose: np.ndarray, config: SubmapConfig | None = None, anchor_index: int | None = None):
        self.config = config or SubmapConfig()
        self.anchor_pose = se2.as_poses(anchor_pose, "anchor_pose").reshape(3).copy()
        self.anchor_index = anchor_index
        self._points: list[np.ndarray] = []
        self._weights: list[np.ndarray] = []
        self._covs: list[np.ndarray | None] = []
        self.scan_indices: list[int | None] = []
        self.scan_poses: list[np.ndarray] = []  # each inserted scan's pose in the anchor frame, as inserted
        self._travelled = 0.0
        self._last_pose = self.anchor_pose.copy()
        self._table: LookupTable | None = None

    @property
    def n_scans(self) -> int:
        return len(self._points)

    @property
    def travelled(self) -> float:
        """Path length (m) of the inserted scan poses since the anchor."""
        return self._travelled

    @property
    def is_full(self) -> bool:
        """True once ``max_scans`` scans were inserted or ``max_distance`` m travelled."""
        cfg = self.config
        return self.n_scans >= cfg.max_scans or (cfg.max_distance > 0 and self._travelled >= cfg.max_distance)

    def insert(self, scan: Scan, pose: np.ndarray, index: int | None = None) -> None:
        """Add ``scan`` taken at robot ``pose`` (same frame as ``anchor_pose``)."""
        pose = se2.as_poses(pose, "pose").reshape(3)
        rel = se2.between(self.anchor_pose, pose)
        keep = scan.weights > self.config.min_weight if self.config.min_weight > 0 else scan.weights > 0
        pts, cov = scan.transformed(rel)
        self._points.append(pts[keep])
        self._weights.append(scan.weights[keep])
        self._covs.append(None if cov is None else cov[keep])
        self.scan_indices.append(index)
        self.scan_poses.append(rel)
        self._travelled += float(np.hypot(*(pose[:2] - self._last_pose[:2])))
        self._last_pose = pose.copy()
        self._table = None

    def points_xy(self) -> np.ndarray:
        """All inserted points ``(N,2)`` in the anchor frame."""
        return np.concatenate(self._points) if self._points else np.empty((0, 2))

    def point_scans(self) -> np.ndarray:
        """For every point of :meth:`points_xy`, the insertion order ``(N,)`` of the scan it came from."""
        return np.repeat(np.arange(self.n_scans), [len(p) for p in self._points])

    def weights(self) -> np.ndarray:
        return np.concatenate(self._weights) if self._weights else np.empty(0)

    def cov_xy(self) -> np.ndarray | None:
        """Per-point covariances ``(N,2,2)`` in the anchor frame, or None if any inserted scan had none."""
        if not self._covs or any(c is None for c in self._covs):
            return None
        return np.concatenate(self._covs)

    @property
    def table(self) -> LookupTable:
        """The lookup table of all points so far (rebuilt on first access after an insertion)."""
        if self._table is None:
            pts = self.points_xy()
            if len(pts) == 0:
                raise InputError("submap has no points to build a lookup table from")
            self._table = LookupTable.from_points(pts, self.config.table, self.cov_xy(), self.point_scans())
        return self._table


def match_scan_to_scan(
    reference: Scan,
    scan: Scan,
    prior_relative: np.ndarray,
    matcher: CorrelativeScanMatcher,
    table_config: LookupTableConfig | None = None,
    window: SearchWindow | None = None,
) -> MatchResult:
    """Match ``scan`` against ``reference``; ``prior_relative`` and the result are ``between(x_ref, x_scan)``."""
    table = LookupTable.from_scan(reference, table_config)
    return matcher.match(scan, table, prior_relative, window=window)


def match_scan_to_submap(
    scan: Scan,
    submap: Submap,
    prior_pose: np.ndarray,
    matcher: CorrelativeScanMatcher,
    window: SearchWindow | None = None,
) -> MatchResult:
    """Match ``scan`` against ``submap``; ``prior_pose`` is the scan pose in the *world* frame of the anchor.

    The result's ``pose`` is in the anchor frame (``between(x_anchor, x_scan)``); compose with
    ``submap.anchor_pose`` for the world pose.
    """
    prior_rel = se2.between(submap.anchor_pose, se2.as_poses(prior_pose, "prior_pose").reshape(3))
    return matcher.match(scan, submap.table, prior_rel, window=window)
