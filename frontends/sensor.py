"""Radar sensor noise model: range sigma and an azimuth sigma that grows with |azimuth| (ARS408-21 table).

A detection at range r and azimuth a has polar noise (sigma_r, sigma_a(a)); in the sensor's Cartesian frame its
covariance is anisotropic: sigma_r along the line of sight and r * sigma_a across it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from fgslam.errors import InputError

__all__ = ["RadarSensorModel", "ARS408_AZIMUTH_SIGMA_DEG"]

# |azimuth| deg -> 1-sigma deg, linear interpolation (ARS408-21 short range datasheet, seed paper 000)
ARS408_AZIMUTH_SIGMA_DEG: tuple[tuple[float, float], ...] = ((0.0, 0.1), (45.0, 1.0), (60.0, 5.0))


@dataclass(frozen=True)
class RadarSensorModel:
    """Range/azimuth accuracy and field of view of a 2D radar.

    ``azimuth_sigma_deg`` is a table of ``(|azimuth| deg, sigma deg)`` pairs, linearly interpolated and held
    constant beyond its ends. ``range_limits_deg`` gives the maximum range per |azimuth| band: pairs
    ``(|azimuth| deg upper bound, max range m)``; a detection beyond ``fov_deg / 2`` is outside the view.
    """

    range_sigma: float = 0.10
    azimuth_sigma_deg: tuple[tuple[float, float], ...] = ARS408_AZIMUTH_SIGMA_DEG
    fov_deg: float = 120.0
    max_range: float = 70.0
    range_limits_deg: tuple[tuple[float, float], ...] = field(default=((45.0, 70.0), (60.0, 20.0)))

    def __post_init__(self) -> None:
        table = np.asarray(self.azimuth_sigma_deg, dtype=float)
        if table.ndim != 2 or table.shape[1] != 2 or len(table) < 1:
            raise InputError(f"azimuth_sigma_deg must be a list of [deg, sigma_deg] pairs, got {self.azimuth_sigma_deg!r}")
        if np.any(np.diff(table[:, 0]) <= 0) or np.any(table[:, 1] <= 0) or not np.all(np.isfinite(table)):
            raise InputError("azimuth_sigma_deg angles must increase and sigmas must be positive and finite")
        if not (self.range_sigma > 0 and np.isfinite(self.range_sigma)):
            raise InputError(f"range_sigma must be positive, got {self.range_sigma}")
        object.__setattr__(self, "azimuth_sigma_deg", tuple(tuple(map(float, r)) for r in table))
        object.__setattr__(
            self, "range_limits_deg", tuple(tuple(map(float, r)) for r in self.range_limits_deg)
        )

    @cached_property
    def _sigma_table(self) -> tuple[np.ndarray, np.ndarray]:
        """``azimuth_sigma_deg`` as two arrays (|azimuth| deg, sigma deg), converted once (per-scan hot path)."""
        table = np.asarray(self.azimuth_sigma_deg)
        return np.ascontiguousarray(table[:, 0]), np.ascontiguousarray(table[:, 1])

    def azimuth_sigma(self, azimuth: np.ndarray) -> np.ndarray:
        """1-sigma azimuth error (rad) at ``azimuth`` (rad, sensor frame)."""
        deg = np.abs(np.degrees(np.asarray(azimuth, dtype=float)))
        return np.radians(np.interp(deg, *self._sigma_table))

    @cached_property
    def range_bands(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``range_limits_deg`` as band edges ``[0, upper_1, ...]`` and the range of each interval of
        ``np.searchsorted(edges, deg)`` (``deg <= 0`` and beyond the last band: ``max_range``); None when the
        uppers do not increase from > 0 (then :meth:`max_range_at` applies the bands one by one)."""
        uppers = [upper for upper, _ in self.range_limits_deg]
        if not uppers or not all(b > a for a, b in zip([0.0] + uppers, uppers)):
            return None
        ranges = [self.max_range] + [min(rng, self.max_range) for _, rng in self.range_limits_deg] + [self.max_range]
        return np.array([0.0] + uppers), np.array(ranges)

    def max_range_at(self, azimuth: np.ndarray) -> np.ndarray:
        """Maximum detection range (m) at ``azimuth`` (rad); 0 outside the field of view. The range of the band
        ``(previous upper, upper]`` of ``range_limits_deg`` holding ``|azimuth|``, else ``max_range``."""
        deg = np.abs(np.degrees(np.asarray(azimuth, dtype=float)))
        bands = self.range_bands
        if bands is not None:  # one lookup per detection (NaN sorts last: max_range, then 0 below)
            out = bands[1][np.searchsorted(bands[0], deg)]
        else:
            out = np.full(deg.shape, self.max_range)
            lower = 0.0
            for upper, rng in self.range_limits_deg:
                out = np.where((deg > lower) & (deg <= upper), min(rng, self.max_range), out)
                lower = upper
        return np.where(deg <= self.fov_deg / 2.0, out, 0.0)

    def in_view(self, ranges: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
        """Mask of detections inside the field of view and range limits."""
        return (np.asarray(ranges) > 0) & (np.asarray(ranges) <= self.max_range_at(azimuth))

    def point_covariances(self, ranges: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
        """Cartesian covariances ``(N,2,2)`` of detections in the sensor frame (first-order polar propagation)."""
        r = np.asarray(ranges, dtype=float).reshape(-1)
        a = np.asarray(azimuth, dtype=float).reshape(-1)
        return self._covariances(r, self.azimuth_sigma(a), np.cos(a), np.sin(a))

    def _covariances(self, r: np.ndarray, sa: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
        """:meth:`point_covariances` from the ranges, azimuth sigmas and cos / sin of the azimuths (callers that
        already have them, e.g. the tunnel's per-scan path)."""
        var_r = self.range_sigma**2
        var_t = (r * sa) ** 2
        cov = np.empty((len(r), 2, 2))
        cov[:, 0, 0] = var_r * c * c + var_t * s * s
        cov[:, 1, 1] = var_r * s * s + var_t * c * c
        cov[:, 0, 1] = cov[:, 1, 0] = (var_r - var_t) * c * s
        return cov

    @classmethod
    def from_meta(cls, sensor: dict, source: object = "meta.yaml") -> "RadarSensorModel":
        """Build from the ``sensor:`` block of a ``fgslam-radar-log/1`` meta.yaml."""
        try:
            kwargs = {}
            if "range_sigma" in sensor:
                kwargs["range_sigma"] = float(sensor["range_sigma"])
            if "azimuth_sigma_deg" in sensor:
                kwargs["azimuth_sigma_deg"] = tuple(tuple(map(float, r)) for r in sensor["azimuth_sigma_deg"])
            if "fov_deg" in sensor:
                kwargs["fov_deg"] = float(sensor["fov_deg"])
            if "max_range" in sensor:
                kwargs["max_range"] = float(sensor["max_range"])
            if "range_limits_deg" in sensor:
                kwargs["range_limits_deg"] = tuple(tuple(map(float, r)) for r in sensor["range_limits_deg"])
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise InputError(f"sensor: {exc}", path=source) from None
