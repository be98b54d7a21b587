"""Amplitude Sensing Ratio front-end of seed paper 002 (eq. 5): two co-located sensors facing ``β ± offset/2``.

Per cycle, each sensor-0 peak is paired with the sensor-1 peak nearest in range (mutually nearest, within
``range_gate``); ``ASR = (P1 - P2) / (P1 + P2)`` from the linear peak powers. Two ways to turn it into an angle:

* ``AsrMode.ZERO`` (the paper's robust fallback): keep only ``|ASR| <= zero_threshold`` and place the object on the
  bisector (angle 0).
* ``AsrMode.CALIBRATED``: invert the ASR-vs-angle curve of the calibrated (nominal) gain patterns inside
  ``±max_angle_deg``, where the curve is monotonic and both sensors are in their main lobes. With several objects in
  one range cell the ratio mixes them, which is why the paper could not use this indoors.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from fgslam.errors import ConfigError, InputError
from frontends.scanners.cycles import CycleTable
from frontends.scanners.radar import BeamPattern

__all__ = ["AsrMode", "AsrConfig", "AsrCalibration", "AsrPoints", "asr_value", "asr_pairs", "pairs_to_points", "asr_points"]


class AsrMode(enum.Enum):
    ZERO = "zero"
    CALIBRATED = "calibrated"


@dataclass(frozen=True)
class AsrConfig:
    mode: AsrMode = AsrMode.ZERO
    zero_threshold: float = 0.1
    max_angle_deg: float = 15.0
    range_gate: float = 0.15

    def __post_init__(self) -> None:
        if not (0 < self.zero_threshold < 1):
            raise ConfigError(f"asr.zero_threshold must be in (0, 1), got {self.zero_threshold}")
        if not (0 < self.max_angle_deg < 90):
            raise ConfigError(f"asr.max_angle_deg must be in (0, 90), got {self.max_angle_deg}")
        if self.range_gate <= 0:
            raise ConfigError(f"asr.range_gate must be positive, got {self.range_gate}")


def asr_value(p1_db: np.ndarray, p2_db: np.ndarray) -> np.ndarray:
    """Eq. 5, ``(P1 - P2) / (P1 + P2)`` from powers in dB (computed as ``tanh`` of half the log ratio)."""
    return np.tanh(0.5 * np.log(10.0) / 10.0 * (np.asarray(p1_db) - np.asarray(p2_db)))


@dataclass(frozen=True)
class AsrCalibration:
    """A monotonic ASR-vs-angle table ``angles (n,)`` rad (increasing), ``asr (n,)`` (increasing)."""

    angles: np.ndarray
    asr: np.ndarray

    def __post_init__(self) -> None:
        a, s = np.asarray(self.angles, float), np.asarray(self.asr, float)
        if a.shape != s.shape or a.ndim != 1 or len(a) < 2:
            raise InputError("ASR calibration needs two equal-length 1-D tables with at least 2 entries")
        if np.any(np.diff(a) <= 0) or np.any(np.diff(s) <= 0):
            raise InputError("ASR calibration must be strictly increasing in angle and in ASR")

    @classmethod
    def from_beam(cls, beam: BeamPattern, offset_deg: float, max_angle_deg: float, n: int = 401) -> "AsrCalibration":
        """Nominal calibration from the datasheet gain pattern (two-way); sensor 0 points at ``+offset/2``."""
        half = np.radians(offset_deg) / 2
        lim = np.radians(max_angle_deg)
        th = np.linspace(-lim, lim, n)
        s = asr_value(2 * beam.gain_db(th - half), 2 * beam.gain_db(th + half))
        keep = np.concatenate([[True], np.diff(s) > 0])
        return cls(th[keep], s[keep])

    def angle(self, asr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(angle, inside)``: interpolated angle (rad) of each ASR and a mask of values inside the table."""
        a = np.asarray(asr, dtype=float)
        inside = (a >= self.asr[0]) & (a <= self.asr[-1])
        return np.interp(a, self.asr, self.angles), inside


@dataclass(frozen=True)
class AsrPoints:
    """ASR output in the platform frame: ``points_xy (N,2)``, ``pose, cycle (N,)``, ``rows (N,2)``, ``asr (N,)``,
    ``angle (N,)`` (rad, relative to the bisector), ``range (N,)``."""

    points_xy: np.ndarray
    pose: np.ndarray
    cycle: np.ndarray
    rows: np.ndarray
    asr: np.ndarray
    angle: np.ndarray
    range: np.ndarray


def asr_pairs(table: CycleTable, range_gate: float) -> dict[str, np.ndarray]:
    """Pair, per cycle, each sensor-0 peak with the mutually nearest sensor-1 peak within ``range_gate`` (m).
    Returns ``asr, range, beta, power0_db, power1_db, cycle, pose (N,)`` and ``rows (N,2)``."""
    r0, r1 = table.ranges[:, 0, :], table.ranges[:, 1, :]
    diff = np.abs(r0[:, :, None] - r1[:, None, :])  # (C, K, K)
    diff = np.where(np.isfinite(diff), diff, np.inf)
    j_best = np.argmin(diff, axis=2)  # sensor-1 peak nearest to each sensor-0 peak
    i_best = np.argmin(diff, axis=1)  # sensor-0 peak nearest to each sensor-1 peak
    c_idx, i0 = np.nonzero(np.isfinite(r0))
    i1 = j_best[c_idx, i0]
    ok = (diff[c_idx, i0, i1] <= range_gate) & (i_best[c_idx, i1] == i0)
    c_idx, i0, i1 = c_idx[ok], i0[ok], i1[ok]
    p0, p1 = table.power_db[c_idx, 0, i0], table.power_db[c_idx, 1, i1]
    return {
        "asr": asr_value(p0, p1),
        "range": 0.5 * (table.ranges[c_idx, 0, i0] + table.ranges[c_idx, 1, i1]),
        "beta": table.beta[c_idx],
        "power0_db": p0,
        "power1_db": p1,
        "cycle": c_idx,
        "pose": table.pose[c_idx],
        "rows": np.column_stack([table.rows[c_idx, 0, i0], table.rows[c_idx, 1, i1]]).reshape(-1, 2),
    }


def pairs_to_points(pairs: dict[str, np.ndarray], calibration: AsrCalibration | None, cfg: AsrConfig) -> AsrPoints:
    """Object positions (platform frame) from :func:`asr_pairs` output, by ``cfg.mode`` (see module docstring)."""
    asr = pairs["asr"]
    if cfg.mode is AsrMode.ZERO:
        keep = np.abs(asr) <= cfg.zero_threshold
        angle = np.zeros(len(asr))
    else:
        if calibration is None:
            raise InputError("calibrated ASR needs a calibration table")
        angle, keep = calibration.angle(asr)
    rng = pairs["range"][keep]
    phi = pairs["beta"][keep] + angle[keep]
    return AsrPoints(
        points_xy=np.column_stack([rng * np.cos(phi), rng * np.sin(phi)]),
        pose=pairs["pose"][keep],
        cycle=pairs["cycle"][keep],
        rows=pairs["rows"][keep],
        asr=asr[keep],
        angle=angle[keep],
        range=rng,
    )


def asr_points(table: CycleTable, calibration: AsrCalibration | None, cfg: AsrConfig | None = None) -> AsrPoints:
    """Object positions from the ASR rig's cycle table (see module docstring)."""
    cfg = cfg or AsrConfig()
    if cfg.mode is AsrMode.CALIBRATED and calibration is None:
        raise InputError("calibrated ASR needs a calibration table")
    return pairs_to_points(asr_pairs(table, cfg.range_gate), calibration, cfg)
