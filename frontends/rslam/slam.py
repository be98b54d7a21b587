"""The R-SLAM front-end: motion correction, multi-look anti-speckle, scan-to-map matching and map merging.

It knows nothing of the factor graph: :meth:`RSlamFrontend.match` returns a ``MatchResult`` for the current
rotation at a predicted pose, and :meth:`RSlamFrontend.commit` merges the rotation into the map at the pose the
caller finally settled on (the pipeline uses the iSAM2 estimate).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fgslam.errors import InputError
from fgslam.io.polarlog import PolarScan, PolarSensor
from frontends.rslam.matcher import CorrelationMatcher, MatcherConfig, MatchResult
from frontends.rslam.powermap import PowerMap, PowerMapConfig
from frontends.rslam.render import Patch, PolarRenderer, scan_intensity

__all__ = ["RSlamConfig", "PreparedScan", "RSlamFrontend", "multilook"]


@dataclass(frozen=True)
class RSlamConfig:
    """``motion_correction``: de-skew rows with odometry + gyro; ``looks``: the multi-look filter's n (1 = off);
    ``match_resolution``: cell of the scan image used for matching (a multiple of the map cell)."""

    motion_correction: bool = True
    looks: int = 3
    match_resolution: float = 0.4
    max_range: float = 0.0  # 0 = the sensor's
    map: PowerMapConfig = field(default_factory=PowerMapConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)

    def __post_init__(self) -> None:
        if self.looks < 1:
            raise InputError(f"rslam.looks must be >= 1, got {self.looks}")
        r = self.match_resolution / self.map.resolution
        if abs(r - round(r)) > 1e-6 or round(r) < 1:
            raise InputError(f"rslam.match_resolution {self.match_resolution} must be a multiple of map.resolution "
                             f"{self.map.resolution}")
        if self.max_range < 0:
            raise InputError("rslam.max_range must be >= 0")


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


class RSlamFrontend:
    """State: the global ``PowerMap`` and the last ``looks - 1`` rotations not yet merged into it.

    The merge is delayed until a rotation leaves the multi-look window, so the map never contains a look that is
    being matched (a look already in the map would pull the match towards its own, predicted, pose).
    """

    def __init__(self, sensor: PolarSensor, config: RSlamConfig | None = None):
        self.sensor = sensor
        self.config = config or RSlamConfig()
        max_range = self.config.max_range or sensor.max_range
        self.map = PowerMap(self.config.map)
        self.fine = PolarRenderer(sensor, self.config.map.resolution, max_range)
        self.mid = PolarRenderer(sensor, self.config.match_resolution, max_range)
        self.matcher = CorrelationMatcher(self.config.matcher)
        # (prepared scan, pose, its matching-resolution look) of rotations not yet in the map
        self.pending: deque[tuple[PreparedScan, np.ndarray, Patch]] = deque()

    def prepare(self, scan: PolarScan, row_poses: np.ndarray | None) -> PreparedScan:
        """Intensity above the noise floor and (when motion correction is on) the rows' relative poses."""
        return PreparedScan(scan_intensity(scan), scan.azimuths_rad(self.sensor),
                            row_poses if self.config.motion_correction else None, float(scan.times_s()[-1]))

    @property
    def has_map(self) -> bool:
        return self.map.n_updates > 0 or bool(self.pending)

    def scan_image(self, prepared: PreparedScan, pose_xyt: np.ndarray) -> Patch:
        """The multi-look matching image of ``prepared`` at ``pose_xyt`` with the pending looks at their poses."""
        cur = self.mid.render(prepared.intensity, prepared.azimuths, prepared.row_poses, pose_xyt)
        if self.config.looks > 1 and self.pending:
            cur = multilook(cur, [p[2] for p in self.pending])
        return cur

    def match(self, prepared: PreparedScan, predicted_xyt: np.ndarray) -> MatchResult:
        """Match the multi-look image of ``prepared`` (placed at the prediction) against the map."""
        if not self.has_map:
            raise InputError("match() before the first commit(): the map is empty")
        if self.map.n_updates == 0:
            self._flush(len(self.pending))
        return self.matcher.match(self.scan_image(prepared, predicted_xyt), self.map, predicted_xyt)

    def commit(self, prepared: PreparedScan, pose_xyt: np.ndarray) -> None:
        """Accept ``pose_xyt`` for the rotation: it becomes a look, and the oldest look beyond the window is merged."""
        pose = np.asarray(pose_xyt, dtype=float).copy()
        look = self.mid.render(prepared.intensity, prepared.azimuths, prepared.row_poses, pose) \
            if self.config.looks > 1 else None
        self.pending.append((prepared, pose, look))
        self._flush(len(self.pending) - (self.config.looks - 1))

    def update_poses(self, poses_xyt: list[np.ndarray]) -> None:
        """Replace the poses of the pending rotations (oldest first), e.g. after the smoother moved them."""
        for i, pose in enumerate(poses_xyt[-len(self.pending):] if self.pending else []):
            prep, _, look = self.pending[i]
            self.pending[i] = (prep, np.asarray(pose, float), look)

    def finish(self) -> None:
        """Merge every pending rotation into the map (end of the run)."""
        self._flush(len(self.pending))

    def _flush(self, n: int) -> None:
        for _ in range(max(n, 0)):
            prep, pose, _ = self.pending.popleft()
            self.map.add(self.fine.render(prep.intensity, prep.azimuths, prep.row_poses, pose))
