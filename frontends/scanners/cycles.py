"""Range peaks of one rig laid out per measurement cycle (pose, revolution, encoder step) as dense arrays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgslam.errors import InputError
from fgslam.io.hallwaylog import HallwayLog, ScannerMeta

__all__ = ["CycleTable", "cycle_table"]


@dataclass(frozen=True)
class CycleTable:
    """Dense per-cycle peaks of one rig. Cycle ``c = (pose * scans_per_pose + scan) * steps_per_rev + step``.

    ``ranges (C,2,K)`` and ``power_db (C,2,K)`` are NaN where a sensor reported fewer than K peaks; ``rows (C,2,K)``
    gives the source row in the log (-1 for padding). ``pose, scan, step (C,)`` and ``beta (C,)`` (rad) per cycle.
    """

    ranges: np.ndarray
    power_db: np.ndarray
    rows: np.ndarray
    pose: np.ndarray
    scan: np.ndarray
    step: np.ndarray
    beta: np.ndarray
    scanner: ScannerMeta

    @property
    def n_cycles(self) -> int:
        return len(self.pose)

    @property
    def max_peaks(self) -> int:
        return self.ranges.shape[2]

    def cycle_index(self, pose: np.ndarray, scan: np.ndarray, step: np.ndarray) -> np.ndarray:
        """Cycle ids of ``(pose, scan, step)``; ``step`` is wrapped into one revolution."""
        sc = self.scanner
        st = np.mod(step, sc.steps_per_rev)
        return (np.asarray(pose) * sc.scans_per_pose + np.asarray(scan)) * sc.steps_per_rev + st


def cycle_table(log: HallwayLog, rig: int) -> CycleTable:
    """Arrange the rows of ``rig`` of ``log`` as a :class:`CycleTable` (all cycles of all poses, empty ones too)."""
    sc = log.scanner
    c = log.columns
    sel = np.nonzero(log.rows(rig=rig))[0]
    n_cyc = log.n_poses * sc.scans_per_pose * sc.steps_per_rev
    cyc = (c["pose"][sel] * sc.scans_per_pose + c["scan"][sel]) * sc.steps_per_rev + c["step"][sel]
    if len(sel) and cyc.max() >= n_cyc:
        raise InputError(f"pose index {int(c['pose'][sel].max())} has no trajectory pose", path=log.source)
    sensor = c["sensor"][sel]
    key = cyc * 2 + sensor
    order = np.lexsort((-c["power_db"][sel], key))  # strongest first within a (cycle, sensor)
    key_s = key[order]
    first = np.searchsorted(key_s, key_s, side="left")
    rank = np.arange(len(key_s)) - first
    k = int(rank.max()) + 1 if len(rank) else 1
    ranges = np.full((n_cyc, 2, k), np.nan)
    power = np.full((n_cyc, 2, k), np.nan)
    rows = np.full((n_cyc, 2, k), -1, dtype=np.int64)
    src = sel[order]
    ci, si = key_s // 2, key_s % 2
    ranges[ci, si, rank] = c["range"][src]
    power[ci, si, rank] = c["power_db"][src]
    rows[ci, si, rank] = src
    ids = np.arange(n_cyc)
    step = ids % sc.steps_per_rev
    return CycleTable(
        ranges=ranges,
        power_db=power,
        rows=rows,
        pose=ids // (sc.steps_per_rev * sc.scans_per_pose),
        scan=(ids // sc.steps_per_rev) % sc.scans_per_pose,
        step=step,
        beta=step * sc.step_angle,
        scanner=sc,
    )
