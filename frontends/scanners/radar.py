"""24 GHz FMCW range-only radar model of seed paper 002: resolution, beam pattern, SNR, range noise, RCS fluctuation.

The sensor reports ranges (and peak powers) but no angle. Physics kept (all vectorised):

* range resolution ``Δd = c0 / 2B`` (eq. 1), 0.6 m for B = 250 MHz; it is also the minimum range.
* range response of one point target: a Gaussian main lobe of full width at half maximum ``Δd`` (a windowed FFT
  without sidelobes). Two equal targets closer than about 0.85 Δd in range give one peak between them: they merge.
* radar equation in dB, ``SNR = K + 2 G(θ) + σ − 40 log10 R`` (two-way gain of a mono-static sensor).
* range rms error from SNR, ``σ_R = sqrt((Δd / sqrt(2 SNR))² + σ_0²)`` (Curry 2005, p. 167, plus a floor σ_0 for
  calibration and interpolation).
* RCS fluctuation by Swerling case (see :class:`Swerling`).
* measured peak power: the signal plus complex Gaussian receiver noise (Rician amplitude).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from fgslam.config import check_mapping
from fgslam.errors import InputError

__all__ = ["C0", "Swerling", "BeamPattern", "FmcwRadarModel", "swerling_factor"]

C0 = 299_792_458.0


class Swerling(enum.Enum):
    """RCS fluctuation models (Ludloff 1998, pp. 3-14; Swerling 1960).

    * ``S0``: non-fluctuating (Marcum), e.g. a trihedral corner reflector.
    * ``S1``: many equal, isotropic scatterers -> exponential RCS (χ², 2 dof), constant over one revolution and
      independent from revolution to revolution (slow aspect change).
    * ``S2``: as S1 but independent per measurement cycle (the rotating platform changes the aspect each step).
    * ``S3``: one dominant scatterer plus many small ones -> χ² with 4 dof, per revolution.
    * ``S4``: as S3, per measurement cycle.
    """

    S0 = "swerling0"
    S1 = "swerling1"
    S2 = "swerling2"
    S3 = "swerling3"
    S4 = "swerling4"

    @property
    def dof(self) -> int:
        return {Swerling.S0: 0, Swerling.S1: 2, Swerling.S2: 2, Swerling.S3: 4, Swerling.S4: 4}[self]

    @property
    def per_cycle(self) -> bool:
        """True when the RCS decorrelates every measurement cycle (S2, S4), False for per-revolution (S1, S3)."""
        return self in (Swerling.S2, Swerling.S4)


def swerling_factor(case: Swerling, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Multiplicative RCS factors with mean 1 for ``case`` (χ² with ``dof`` degrees of freedom / dof)."""
    if case.dof == 0:
        return np.ones(shape)
    return rng.chisquare(case.dof, size=shape) / case.dof


@dataclass(frozen=True)
class BeamPattern:
    """Two-way power pattern of a wide patch antenna: a Gaussian main lobe with ``beamwidth_deg`` (-3 dB full
    width, one-way) and a floor ``floor_db`` (sidelobes and back lobe) below which the gain does not fall."""

    beamwidth_deg: float = 40.0
    floor_db: float = -30.0

    def __post_init__(self) -> None:
        if not (0 < self.beamwidth_deg < 360):
            raise InputError(f"beamwidth_deg must be in (0, 360), got {self.beamwidth_deg}")
        if self.floor_db >= 0:
            raise InputError(f"floor_db must be negative, got {self.floor_db}")

    def gain_db(self, theta: np.ndarray) -> np.ndarray:
        """One-way gain (dB relative to boresight) at angle ``theta`` (rad) off boresight."""
        th = np.abs((np.asarray(theta, dtype=float) + np.pi) % (2 * np.pi) - np.pi)
        w = np.radians(self.beamwidth_deg)
        g = -10.0 * np.log10(2.0) * 4.0 * (th / w) ** 2  # -3.01 dB at th = w/2
        return np.maximum(g, self.floor_db)


@dataclass(frozen=True)
class FmcwRadarModel:
    """A 24 GHz FMCW sensor. ``snr_ref_db`` is the SNR of a 0 dBsm target on boresight at 1 m (the lumped
    radar-equation constant K). A peak is reported when its SNR exceeds ``detect_snr_db``; at most
    ``max_targets`` peaks (the strongest) per measurement; none below the minimum range ``Δd`` or beyond
    ``max_range``."""

    carrier_hz: float = 24.0e9
    bandwidth_hz: float = 250.0e6
    max_range: float = 12.0
    snr_ref_db: float = 48.0
    detect_snr_db: float = 13.0
    range_sigma_floor: float = 0.02
    max_targets: int = 4
    beam: BeamPattern = BeamPattern()

    def __post_init__(self) -> None:
        for name in ("carrier_hz", "bandwidth_hz", "max_range"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"radar {name} must be positive, got {v}")
        if self.max_range <= self.resolution:
            raise InputError(f"max_range {self.max_range} must exceed the resolution {self.resolution:.3f} m")
        if self.max_targets < 1:
            raise InputError(f"max_targets must be >= 1, got {self.max_targets}")
        if self.range_sigma_floor < 0:
            raise InputError(f"range_sigma_floor must be >= 0, got {self.range_sigma_floor}")

    @property
    def resolution(self) -> float:
        """Range resolution and minimum range ``Δd = c0 / 2B`` (seed eq. 1), metres."""
        return C0 / (2.0 * self.bandwidth_hz)

    @property
    def min_range(self) -> float:
        return self.resolution

    @property
    def wavelength(self) -> float:
        return C0 / self.carrier_hz

    def snr_db(self, rcs_dbsm: np.ndarray, ranges: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Radar equation in dB for a target of ``rcs_dbsm`` at ``ranges`` and ``theta`` off boresight."""
        r = np.maximum(np.asarray(ranges, dtype=float), 1e-3)
        return self.snr_ref_db + 2.0 * self.beam.gain_db(theta) + np.asarray(rcs_dbsm) - 40.0 * np.log10(r)

    def range_sigma(self, snr_db: np.ndarray) -> np.ndarray:
        """Range rms error ``σ_R`` (m) of a peak with ``snr_db`` (Curry's ``Δd / sqrt(2 SNR)`` plus a floor)."""
        snr = 10.0 ** (np.asarray(snr_db, dtype=float) / 10.0)
        return np.sqrt(self.resolution**2 / (2.0 * np.maximum(snr, 1e-3)) + self.range_sigma_floor**2)

    def to_mapping(self) -> dict:
        return {
            "carrier_hz": self.carrier_hz,
            "bandwidth_hz": self.bandwidth_hz,
            "max_range": self.max_range,
            "snr_ref_db": self.snr_ref_db,
            "detect_snr_db": self.detect_snr_db,
            "range_sigma_floor": self.range_sigma_floor,
            "max_targets": self.max_targets,
            "beamwidth_deg": self.beam.beamwidth_deg,
            "beam_floor_db": self.beam.floor_db,
        }

    @classmethod
    def from_mapping(cls, data: dict, source: object = "sensor") -> "FmcwRadarModel":
        """Inverse of :meth:`to_mapping` (the ``sensor:`` block of a hallway log's meta.yaml)."""
        check_mapping(data, set(cls().to_mapping()), "sensor", source)
        d = dict(data)
        try:
            beam = BeamPattern(float(d.pop("beamwidth_deg", 40.0)), float(d.pop("beam_floor_db", -30.0)))
            kwargs = {k: (int(v) if k == "max_targets" else float(v)) for k, v in d.items()}
            return cls(beam=beam, **kwargs)
        except (TypeError, ValueError) as exc:
            raise InputError(f"sensor: {exc}", path=source) from None

    # ------------------------------------------------------------------ range profile
    def detect(
        self,
        cycle: np.ndarray,
        ranges: np.ndarray,
        power_lin: np.ndarray,
        label: np.ndarray,
        n_cycles: int,
        rng: np.random.Generator,
        bin_size: float = 0.04,
    ) -> dict[str, np.ndarray]:
        """Peaks of the range profiles of ``n_cycles`` measurements from scatterer returns.

        Inputs are flat ``(M,)`` arrays: the measurement ``cycle`` index of each return, its true ``ranges`` (m),
        its received power as linear SNR ``power_lin`` (noise power = 1), and an integer ``label`` (object id).
        Returns flat arrays ``cycle, range, power_db, snr_db, sigma, label`` with one entry per reported peak,
        where ``label`` is the object contributing most power to the peak's resolution cell.
        """
        dd = self.resolution
        n_bins = int(np.ceil((self.max_range + 2 * dd) / bin_size))
        keep = (ranges < self.max_range + dd) & (power_lin > 0)
        cyc, rr, pw, lb = cycle[keep], ranges[keep], power_lin[keep], label[keep]
        b = np.clip((rr / bin_size).astype(np.int64), 0, n_bins - 1)
        flat = cyc * n_bins + b
        fine = np.bincount(flat, weights=pw, minlength=n_cycles * n_bins).reshape(n_cycles, n_bins)
        # Gaussian main lobe, FWHM = Δd (power), applied along range by direct convolution
        half = int(np.ceil(1.5 * dd / bin_size))
        offs = np.arange(-half, half + 1) * bin_size
        kern = np.exp(-4.0 * np.log(2.0) * (offs / dd) ** 2)
        prof = np.zeros_like(fine)
        padded = np.pad(fine, ((0, 0), (half, half)))
        for i, k in enumerate(kern):  # loop over kernel taps (≈ 45), not over points
            prof += k * padded[:, i : i + n_bins]
        thr = 10.0 ** (self.detect_snr_db / 10.0)
        left = np.concatenate([np.full((n_cycles, 1), -1.0), prof[:, :-1]], axis=1)
        right = np.concatenate([prof[:, 1:], np.full((n_cycles, 1), -1.0)], axis=1)
        centres = (np.arange(n_bins) + 0.5) * bin_size
        peak = (prof > left) & (prof >= right) & (prof > thr)
        peak &= (centres[None, :] >= self.min_range) & (centres[None, :] <= self.max_range)
        ci, bi = np.nonzero(peak)
        # parabolic interpolation of the peak position in log power
        y0 = np.log(np.maximum(left[ci, bi], 1e-12))
        y1 = np.log(prof[ci, bi])
        y2 = np.log(np.maximum(right[ci, bi], 1e-12))
        den = y0 - 2 * y1 + y2
        frac = np.where(np.abs(den) > 1e-12, 0.5 * (y0 - y2) / np.where(np.abs(den) > 1e-12, den, 1.0), 0.0)
        frac = np.clip(frac, -0.5, 0.5)
        r_true = centres[bi] + frac * bin_size
        snr = prof[ci, bi]
        # strongest max_targets peaks per cycle
        order = np.lexsort((-snr, ci))
        ci, bi, r_true, snr = ci[order], bi[order], r_true[order], snr[order]
        start = np.searchsorted(ci, ci, side="left")
        rank = np.arange(len(ci)) - start
        sel = rank < self.max_targets
        ci, bi, r_true, snr = ci[sel], bi[sel], r_true[sel], snr[sel]
        # dominant object of the peak's resolution cell (±Δd/2 around the peak)
        lab = _dominant_label(cyc, rr, pw, lb, ci, r_true, 0.5 * dd)
        snr_db = 10.0 * np.log10(snr)
        sigma = self.range_sigma(snr_db)
        meas_r = r_true + rng.normal(size=len(ci)) * sigma
        # receiver noise on the peak amplitude (noise power 1): Rician
        amp = np.sqrt(snr) + (rng.normal(size=len(ci)) + 1j * rng.normal(size=len(ci))) / np.sqrt(2.0)
        power_db = 10.0 * np.log10(np.abs(amp) ** 2)
        ok = meas_r >= self.min_range
        return {
            "cycle": ci[ok],
            "range": meas_r[ok],
            "power_db": power_db[ok],
            "snr_db": snr_db[ok],
            "sigma": sigma[ok],
            "label": lab[ok],
        }


def _dominant_label(
    cyc: np.ndarray, rr: np.ndarray, pw: np.ndarray, lb: np.ndarray, peak_cycle: np.ndarray, peak_r: np.ndarray, win: float
) -> np.ndarray:
    """Label with the most power within ``±win`` of each peak (sorted search per cycle, vectorised)."""
    if len(peak_cycle) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.lexsort((rr, cyc))
    cyc_s, rr_s, pw_s, lb_s = cyc[order], rr[order], pw[order], lb[order]
    key = cyc_s.astype(float) * 1e4 + rr_s
    lo = np.searchsorted(key, peak_cycle * 1e4 + peak_r - win)
    hi = np.searchsorted(key, peak_cycle * 1e4 + peak_r + win)
    # power per (peak, label) from prefix sums per label
    out = np.zeros(len(peak_cycle), dtype=np.int64)
    best = np.full(len(peak_cycle), -1.0)
    for lab in np.unique(lb_s):  # objects in a scene: a handful
        cs = np.concatenate([[0.0], np.cumsum(np.where(lb_s == lab, pw_s, 0.0))])
        p = cs[hi] - cs[lo]
        better = p > best
        best = np.where(better, p, best)
        out = np.where(better, lab, out)
    return out
