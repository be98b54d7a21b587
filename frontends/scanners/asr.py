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

__all__ = ["AsrMode", "AsrConfig", "AsrCalibration", "AsrPoints", "asr_value", "asr_pairs", "pairs_to_points", "asr_points",
           "AsrSelfCalibrationConfig", "AsrCalibrationEstimate", "calibration_samples", "estimate_asr_calibration",
           "parallax_deg", "parallax_angles"]


class AsrMode(enum.Enum):
    ZERO = "zero"
    CALIBRATED = "calibrated"


@dataclass(frozen=True)
class AsrConfig:
    mode: AsrMode = AsrMode.ZERO
    zero_threshold: float = 0.1
    max_angle_deg: float = 15.0
    range_gate: float = 0.15
    model_parallax: bool = True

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
    def from_beam(
        cls, beam: BeamPattern, offset_deg: float, max_angle_deg: float, n: int = 401,
        boresight_error_deg: float = 0.0, gain_mismatch_db: float = 0.0,
    ) -> "AsrCalibration":
        """Calibration from the datasheet gain pattern (two-way); sensor 0 points at ``+offset/2``, sensor 1 at
        ``-offset/2 + boresight_error`` with ``gain_mismatch_db`` more gain (0, 0 = the nominal pair)."""
        half = np.radians(offset_deg) / 2
        lim = np.radians(max_angle_deg)
        th = np.linspace(-lim, lim, n)
        err = np.radians(boresight_error_deg)
        s = asr_value(2 * beam.gain_db(th - half), 2 * beam.gain_db(th + half - err) + gain_mismatch_db)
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


def pairs_to_points(pairs: dict[str, np.ndarray], calibration: AsrCalibration | None, cfg: AsrConfig,
                    angle_inside: tuple[np.ndarray, np.ndarray] | None = None) -> AsrPoints:
    """Object positions (platform frame) from :func:`asr_pairs` output, by ``cfg.mode`` (see module docstring);
    in calibrated mode ``angle_inside`` (e.g. :func:`parallax_angles`) replaces the single table's inversion."""
    asr = pairs["asr"]
    if cfg.mode is AsrMode.ZERO:
        keep = np.abs(asr) <= cfg.zero_threshold
        angle = np.zeros(len(asr))
    elif angle_inside is not None:
        angle, keep = angle_inside
        if len(angle) != len(asr) or len(keep) != len(asr):
            raise InputError(f"{len(angle)} angles for {len(asr)} ASR pairs")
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


# ---------------------------------------------------------------------------------------------------- self-calibration
@dataclass(frozen=True)
class AsrSelfCalibrationConfig:
    """Learning sensor 1's boresight error and gain mismatch from the data (:func:`calibration_samples`,
    :func:`estimate_asr_calibration`). A track is one object followed over the encoder steps of one revolution
    (range within ``track_gate`` m of the track's mean range, at most ``max_gap_steps`` steps apart, at most
    ``max_range_spread`` m overall) for at least ``min_track_steps`` steps. The estimate is used only with at least
    ``min_samples`` samples of each kind, standard errors below ``max_se_boresight_deg`` / ``max_se_gain_db`` and
    ``|boresight| <= max_abs_boresight_deg``; otherwise the nominal value is kept for that quantity (and the report
    says why).

    ``parallax_fraction`` models the pair geometry (sensors ``asr_separation`` apart, see
    :func:`parallax_deg`): each boresight sample is corrected by this fraction of the parallax a point target at
    the sample's range would show. 1 would be right for point targets only; walls show less (their return comes
    from a patch that moves with each sensor); 0.5 was chosen on the tuned-on families (seeds 1-2: mean error of
    the learnt boresight -0.96 deg uncorrected, -0.05 deg with 0.5).

    ``gain_needs_boresight``: the gain mismatch is used only together with a learnt boresight (else the nominal
    pair is kept whole). With the nominal pointing the gain correction moves the ASR zero by ``gain / slope``
    while the pointing error it should be read against stays uncorrected; the only learnt tables below the nominal
    one by more than 0.005 F1 on the tuned-on families were the two gain-only office runs (seeds 2 and 402: -0.007
    and -0.023); no held-out run learnt the gain alone."""

    enabled: bool = True
    track_gate: float = 0.15
    max_gap_steps: int = 4
    max_range_spread: float = 0.25
    min_track_steps: int = 15
    min_samples: int = 15
    max_se_boresight_deg: float = 0.6
    max_se_gain_db: float = 0.5
    max_abs_boresight_deg: float = 8.0
    parallax_fraction: float = 0.5
    gain_needs_boresight: bool = True

    def __post_init__(self) -> None:
        if not (np.isfinite(self.parallax_fraction) and 0.0 <= self.parallax_fraction <= 2.0):
            raise ConfigError(f"asr self-calibration: parallax_fraction must be in [0, 2], got {self.parallax_fraction}")
        if min(self.track_gate, self.max_range_spread, self.max_se_boresight_deg, self.max_se_gain_db,
               self.max_abs_boresight_deg) <= 0:
            raise ConfigError("asr self-calibration: gates, spreads and limits must be positive")
        if self.min_track_steps < 5 or self.min_samples < 3 or self.max_gap_steps < 1:
            raise ConfigError("asr self-calibration: min_track_steps >= 5, min_samples >= 3, max_gap_steps >= 1 required")


@dataclass(frozen=True)
class AsrCalibrationEstimate:
    """What :func:`estimate_asr_calibration` learnt: sensor 1's ``boresight_error_deg`` and ``gain_mismatch_db``
    relative to the nominal pair, their robust standard errors, the sample counts, which of the two is used
    (``boresight_used``, ``gain_used``; the nominal value for the other, why in ``reason``) and the
    ``calibration`` table in use."""

    boresight_error_deg: float
    gain_mismatch_db: float
    se_boresight_deg: float
    se_gain_db: float
    n_boresight_samples: int
    n_gain_samples: int
    boresight_used: bool
    gain_used: bool
    reason: str
    calibration: AsrCalibration

    def to_mapping(self) -> dict:
        return {
            "boresight_error_deg": self.boresight_error_deg,
            "gain_mismatch_db": self.gain_mismatch_db,
            "se_boresight_deg": float(self.se_boresight_deg),
            "se_gain_db": float(self.se_gain_db),
            "n_boresight_samples": self.n_boresight_samples,
            "n_gain_samples": self.n_gain_samples,
            "boresight_used": self.boresight_used,
            "gain_used": self.gain_used,
            "reason": self.reason,
        }


def _link_tracks(step: np.ndarray, rng: np.ndarray, cfg: AsrSelfCalibrationConfig, steps_per_rev: int) -> list[np.ndarray]:
    """Greedy tracks over one revolution: each peak (in step order) continues the open track whose mean range is
    nearest, within ``track_gate``, and whose last step is at most ``max_gap_steps`` before it; tracks shorter
    than ``min_track_steps`` or with a 10-90 % range spread above ``max_range_spread`` are dropped. The revolution is cut at its
    emptiest step so that no object is split by the wrap-around. Returns index arrays into the inputs and the
    unwrapped steps ``(M,)``."""
    if len(step) == 0:
        return [], step
    cut = int(np.argmin(np.bincount(step, minlength=steps_per_rev)))
    step = (step - cut) % steps_per_rev + cut  # unwrapped: increasing over the revolution from the cut
    order = np.lexsort((rng, step))
    tracks: list[list[int]] = []
    open_tracks: list[list] = []  # [range sum, count, last step, track id]: gated on the track's mean range
    for i in order:
        open_tracks = [t for t in open_tracks if t[2] >= step[i] - cfg.max_gap_steps]
        best, best_d = None, cfg.track_gate
        for t in open_tracks:
            d = abs(rng[i] - t[0] / t[1])
            if t[2] < step[i] and d <= best_d:
                best, best_d = t, d
        if best is not None:
            tracks[best[3]].append(int(i))
            best[0] += rng[i]
            best[1] += 1
            best[2] = step[i]
        else:
            tracks.append([int(i)])
            open_tracks.append([rng[i], 1, step[i], len(tracks) - 1])
    out = []
    for t in tracks:
        t = np.asarray(t)
        if len(t) >= cfg.min_track_steps and np.diff(np.percentile(rng[t], [10, 90]))[0] <= cfg.max_range_spread:
            out.append(t)
    return out, step


def _vertex(beta: np.ndarray, power_db: np.ndarray) -> float | None:
    """Angle of the peak of a parabola fitted to ``power_db`` vs ``beta``; None when it has no maximum well inside
    the track (an extrapolated peak is no measurement)."""
    b0 = beta.mean()
    x = beta - b0
    q = np.polyfit(x, power_db, 2)
    if q[0] >= 0:
        return None
    v = -q[1] / (2 * q[0])
    margin = 0.15 * np.ptp(x)
    return float(b0 + v) if x.min() + margin <= v <= x.max() - margin else None


def calibration_samples(table: CycleTable, pairs: dict[str, np.ndarray], cfg: AsrSelfCalibrationConfig) -> dict:
    """Self-calibration samples of ONE revolution (a one-revolution ASR :class:`CycleTable` and its
    :func:`asr_pairs`).

    * gain mismatch: for each track of paired returns, the sum ``P0 + P1`` (dB) peaks when the object lies on the
      TRUE bisector of the two boresights, whatever their gains; there both patterns give the same gain, so the
      difference ``P0 - P1`` left is minus the gain mismatch (sample = ``-(P0 - P1)`` at the sum peak, from a line
      fitted to the difference).
    * boresight: each sensor alone sees an object over a zone symmetric about its own boresight, so its power
      peaks when its boresight points at the object; for a sensor-0 and a sensor-1 track of the same object the
      peak angles differ by ``offset - boresight_error`` (sample = ``offset + (peak0 - peak1)``), with no
      assumption on the beam's shape. Sensor 0 is the reference: its boresight defines the platform's ``+offset/2``.
      On a point target at range ``r`` the pair's separation ``s`` widens the peak separation by the parallax
      :func:`parallax_deg` (about 1.1° at 2 m for 4 cm); walls show a part of it (measured in the simulator: the
      bias vanishes with ``s = 0``). :func:`estimate_asr_calibration` corrects it, so each sample carries its
      range (``separation_range_m``, the mean of the two tracks' ranges).
    """
    sc = table.scanner
    step_angle = 2 * np.pi / sc.steps_per_rev
    gains: list[float] = []
    if len(pairs["asr"]):
        st = np.round(pairs["beta"] / step_angle).astype(np.int64)
        d = pairs["power0_db"] - pairs["power1_db"]
        sm = pairs["power0_db"] + pairs["power1_db"]
        tracks, st = _link_tracks(st, pairs["range"], cfg, sc.steps_per_rev)
        for t in tracks:
            b = st[t] * step_angle
            v = _vertex(b, sm[t])
            if v is not None:
                lin = np.polyfit(b - b.mean(), d[t], 1)
                gains.append(-float(np.polyval(lin, v - b.mean())))
    per_sensor = []
    for s in (0, 1):
        c_idx, k_idx = np.nonzero(np.isfinite(table.ranges[:, s, :]))
        st, rr, pw = table.step[c_idx], table.ranges[c_idx, s, k_idx], table.power_db[c_idx, s, k_idx]
        tr = []
        tracks, st = _link_tracks(st, rr, cfg, sc.steps_per_rev)
        for t in tracks:
            v = _vertex(st[t] * step_angle, pw[t])
            if v is not None:
                tr.append((float(np.mean(rr[t])), set((st[t] % sc.steps_per_rev).tolist()), v))
        per_sensor.append(tr)
    bores: list[float] = []
    bore_ranges: list[float] = []
    for r0, s0, v0 in per_sensor[0]:
        best = None
        for r1, s1, v1 in per_sensor[1]:
            overlap = len(s0 & s1) / min(len(s0), len(s1))
            if abs(r0 - r1) <= cfg.track_gate and overlap >= 0.5 and (best is None or abs(r0 - r1) < best[0]):
                best = (abs(r0 - r1), v1, r1)
        if best is not None:
            sep = (v0 - best[1] + np.pi) % (2 * np.pi) - np.pi
            bores.append(float(np.degrees(sep)))
            bore_ranges.append(0.5 * (r0 + best[2]))
    return {"gain_db": np.asarray(gains), "peak_separation_deg": np.asarray(bores),
            "separation_range_m": np.asarray(bore_ranges)}


def parallax_deg(range_m: np.ndarray, pair_separation_m: float, offset_deg: float) -> np.ndarray:
    """Parallax of the ASR pair on a point target at ``range_m (N,)`` from the rotation axis: the two sensors sit
    ``pair_separation_m`` apart across the boresight, each facing ``±offset/2``, so sensor 0 points at the target
    ``asin(s cos(offset/2) / 2r)`` farther round than from the axis and sensor 1 as much the other way: their power
    peaks are ``2 asin(s cos(offset/2) / 2r)`` (deg) farther apart than ``offset - boresight_error``, so a
    boresight sample ``offset + (peak0 - peak1)`` reads that much low."""
    r = np.asarray(range_m, dtype=float)
    if np.any(~np.isfinite(r)) or np.any(r <= 0):
        raise InputError("parallax: ranges must be finite and > 0")
    if not (np.isfinite(pair_separation_m) and pair_separation_m >= 0):
        raise InputError(f"parallax: pair separation must be >= 0, got {pair_separation_m!r}")
    x = np.clip(pair_separation_m * np.cos(np.radians(offset_deg) / 2) / (2 * r), -1.0, 1.0)
    return np.degrees(2 * np.arcsin(x))


def parallax_angles(
    asr: np.ndarray, range_m: np.ndarray, beam: BeamPattern, offset_deg: float, max_angle_deg: float,
    boresight_error_deg: float, gain_mismatch_db: float, pair_separation_m: float, fraction: float,
    step_deg: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """``(angle, inside)`` of each ASR pair with the pair geometry: seen from sensors ``s`` apart, an object at
    range ``r`` lies ``asin(s cos(offset/2) / 2r)`` farther off each boresight than from the axis, so the pair acts
    as a co-located one with ``offset + fraction * parallax_deg(r)``; one table per ``step_deg`` of that offset."""
    a = np.asarray(asr, dtype=float).reshape(-1)
    eff = fraction * parallax_deg(range_m, pair_separation_m, offset_deg).reshape(-1)
    if eff.shape != a.shape:
        raise InputError(f"{len(eff)} ranges for {len(a)} ASR values")
    key = np.round(eff / step_deg).astype(np.int64)
    angle, inside = np.zeros(len(a)), np.zeros(len(a), dtype=bool)
    for k in np.unique(key):
        m = key == k
        cal = AsrCalibration.from_beam(beam, offset_deg + k * step_deg, max_angle_deg,
                                       boresight_error_deg=boresight_error_deg, gain_mismatch_db=gain_mismatch_db)
        angle[m], inside[m] = cal.angle(a[m])
    return angle, inside


def _robust_mean(v: np.ndarray) -> tuple[float, float]:
    """Median and its robust standard error (1.2533 · 1.4826 MAD / sqrt(n))."""
    med = float(np.median(v))
    mad = 1.4826 * float(np.median(np.abs(v - med)))
    return med, 1.2533 * mad / np.sqrt(len(v))


def estimate_asr_calibration(
    gain_samples_db: np.ndarray, separation_samples_deg: np.ndarray, beam: BeamPattern, offset_deg: float,
    max_angle_deg: float, cfg: AsrSelfCalibrationConfig, separation_ranges_m: np.ndarray | None = None,
    pair_separation_m: float = 0.0,
) -> AsrCalibrationEstimate:
    """Sensor 1's boresight error (``offset + median peak separation``, each sample corrected by
    ``cfg.parallax_fraction`` of :func:`parallax_deg` at its range ``separation_ranges_m`` for a pair
    ``pair_separation_m`` apart) and gain mismatch (median) from the :func:`calibration_samples` of all revolutions
    so far, and the calibration table built from them (datasheet beam shape, learnt pointing and gain). Falls back
    to the nominal pair when the data do not support the estimate, separately for the boresight and the gain (see
    :class:`AsrSelfCalibrationConfig`)."""
    g = np.asarray(gain_samples_db, dtype=float).reshape(-1)
    sep = np.asarray(separation_samples_deg, dtype=float).reshape(-1)
    if pair_separation_m and cfg.parallax_fraction:
        if separation_ranges_m is None:
            raise InputError("boresight parallax correction needs the range of every separation sample")
        rr = np.asarray(separation_ranges_m, dtype=float).reshape(-1)
        if rr.shape != sep.shape:
            raise InputError(f"{len(rr)} separation ranges for {len(sep)} separation samples")
        sep = sep + cfg.parallax_fraction * parallax_deg(rr, pair_separation_m, offset_deg)
    nominal = AsrCalibration.from_beam(beam, offset_deg, max_angle_deg)
    nan = float("nan")
    bore, se_b = _robust_mean(offset_deg + sep) if len(sep) else (nan, nan)
    gain, se_g = _robust_mean(g) if len(g) else (nan, nan)

    reasons = []
    use_b = use_g = cfg.enabled
    if not cfg.enabled:
        reasons.append("self-calibration disabled")
    if cfg.enabled and len(sep) < cfg.min_samples:
        use_b = False
        reasons.append(f"boresight: {len(sep)} track pairs < {cfg.min_samples}")
    elif cfg.enabled and se_b > cfg.max_se_boresight_deg:
        use_b = False
        reasons.append(f"boresight: se {se_b:.2f} deg > {cfg.max_se_boresight_deg}")
    elif cfg.enabled and abs(bore) > cfg.max_abs_boresight_deg:
        use_b = False
        reasons.append(f"boresight: {bore:.1f} deg beyond ±{cfg.max_abs_boresight_deg}")
    if cfg.enabled and len(g) < cfg.min_samples:
        use_g = False
        reasons.append(f"gain: {len(g)} tracks < {cfg.min_samples}")
    elif cfg.enabled and se_g > cfg.max_se_gain_db:
        use_g = False
        reasons.append(f"gain: se {se_g:.2f} dB > {cfg.max_se_gain_db}")
    if use_g and not use_b and cfg.gain_needs_boresight:
        use_g = False
        reasons.append("gain: not used without the boresight (gain_needs_boresight)")
    used = [n for n, u in (("boresight", use_b), ("gain", use_g)) if u]
    reason = (f"learnt {' and '.join(used)} from {len(sep)} track pairs / {len(g)} paired tracks" if used else "nominal pair")
    if reasons:
        reason += "; nominal for the rest (" + "; ".join(reasons) + ")" if used else " (" + "; ".join(reasons) + ")"
    cal = (AsrCalibration.from_beam(beam, offset_deg, max_angle_deg, boresight_error_deg=bore if use_b else 0.0,
                                    gain_mismatch_db=gain if use_g else 0.0) if used else nominal)
    return AsrCalibrationEstimate(bore, gain, se_b, se_g, len(sep), len(g), use_b, use_g, reason, cal)
