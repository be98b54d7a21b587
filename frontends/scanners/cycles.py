"""Range peaks of one rig laid out per measurement cycle (pose, revolution, encoder step) as dense arrays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgslam.errors import InputError
from fgslam.io.hallwaylog import HallwayLog, ScannerMeta

__all__ = ["CycleTable", "cycle_table", "cycle_table_from_arrays"]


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
    c = log.columns
    sel = np.nonzero(log.rows(rig=rig))[0]
    return cycle_table_from_arrays(
        c["pose"][sel], c["scan"][sel], c["step"][sel], c["sensor"][sel], c["range"][sel], c["power_db"][sel], sel,
        log.n_poses, log.scanner, source=log.source,
    )


def cycle_table_from_arrays(
    pose: np.ndarray,
    scan: np.ndarray,
    step: np.ndarray,
    sensor: np.ndarray,
    ranges: np.ndarray,
    power_db: np.ndarray,
    rows: np.ndarray,
    n_poses: int,
    scanner: ScannerMeta,
    source: object = None,
) -> CycleTable:
    """A :class:`CycleTable` of one rig from per-peak arrays ``(M,)`` (``rows`` = the source row ids recorded in the
    table); ``n_poses`` poses of ``scanner.scans_per_pose`` revolutions each, empty cycles included."""
    sc = scanner
    pose, scan, step, sensor = (np.asarray(a, dtype=np.int64).reshape(-1) for a in (pose, scan, step, sensor))
    ranges, power_db = np.asarray(ranges, float).reshape(-1), np.asarray(power_db, float).reshape(-1)
    rows = np.asarray(rows, dtype=np.int64).reshape(-1)
    n_cyc = n_poses * sc.scans_per_pose * sc.steps_per_rev
    cyc = (pose * sc.scans_per_pose + scan) * sc.steps_per_rev + step
    if len(cyc) and (cyc.max() >= n_cyc or cyc.min() < 0):
        raise InputError(f"pose index {int(pose.max())} has no trajectory pose", path=source)
    key = cyc * 2 + sensor
    order = np.lexsort((-power_db, key))  # strongest first within a (cycle, sensor)
    key_s = key[order]
    first = np.searchsorted(key_s, key_s, side="left")
    rank = np.arange(len(key_s)) - first
    k = int(rank.max()) + 1 if len(rank) else 1
    r_out = np.full((n_cyc, 2, k), np.nan)
    p_out = np.full((n_cyc, 2, k), np.nan)
    rows_out = np.full((n_cyc, 2, k), -1, dtype=np.int64)
    ci, si = key_s // 2, key_s % 2
    r_out[ci, si, rank] = ranges[order]
    p_out[ci, si, rank] = power_db[order]
    rows_out[ci, si, rank] = rows[order]
    ids = np.arange(n_cyc)
    st = ids % sc.steps_per_rev
    return CycleTable(
        ranges=r_out,
        power_db=p_out,
        rows=rows_out,
        pose=ids // (sc.steps_per_rev * sc.scans_per_pose),
        scan=(ids // sc.steps_per_rev) % sc.scans_per_pose,
        step=st,
        beta=st * sc.step_angle,
        scanner=sc,
    )
