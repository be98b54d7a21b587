"""Doppler ego-velocity: a robust per-scan fit of the radar's velocity from the detections' radial velocities.

A stationary scatterer at sensor-frame azimuth ``a`` seen from a sensor moving with velocity ``(v_x, v_y)``
(sensor frame) has radial velocity ``v_r = -(v_x cos a + v_y sin a)`` (negative = approaching, the
``fgslam-radar-log/1`` convention). Moving objects and multipath ghosts whose path length changes at a different
rate break that model, so the fit is RANSAC (minimal samples of two detections) followed by a weighted
least-squares refit on the inliers. The result is converted to the robot frame through the sensor mount. The pairs
are drawn here with numpy's Generator; everything after the draws runs in one compiled kernel
(``frontends/_doppler_kernels.py``, numba; it replaced a numpy fit that cost ~0.6 ms per scan, the same decisions,
the velocity to a few units in the last place: benchmarks/results/tunnel_drift.md 13b).

For a side-looking radar in a tunnel (mount yaw = 90°), the along-track velocity is the sensor's ``v_y``; it is
observed through ``sin a`` over the whole field of view, so Doppler constrains exactly the direction in which
scan matching against featureless walls is degenerate.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace

import numpy as np

from fgslam.errors import ConfigError, InputError

__all__ = [
    "DopplerConfig",
    "DopplerStatus",
    "EgoVelocity",
    "estimate_ego_velocity",
    "estimate_scans",
    "fit_with_residuals",
    "pooled_doppler_sigma",
    "scan_residuals",
]


@dataclass(frozen=True)
class DopplerConfig:
    """Settings of the robust ego-velocity fit.

    ``doppler_sigma`` (m/s) is the radial-velocity noise of one detection (ARS408-21: velocity resolution
    0.37 km/h ≈ 0.1 m/s). With ``estimate_noise`` (:func:`estimate_scans` only) it is just the starting value:
    the noise actually present is estimated from the inlier residuals of all scans of the log together (one
    sensor, one noise level; a single scan has too few detections to measure it) and every scan is refitted with
    it, never below ``min_doppler_sigma``. A configured value that is too large makes every velocity factor
    over-cautious, which hands the along-track direction to the scan matcher (the diagnosis in README.md).
    A detection is an inlier when its residual is below ``inlier_sigmas`` times its
    predicted standard deviation (Doppler noise plus the azimuth noise propagated through the model).
    A fit is accepted only with at least ``min_inliers`` inliers that are also ``min_inlier_ratio`` of the
    usable detections, and a speed below ``max_speed``. ``min_azimuth_spread_deg`` rejects scans whose
    inliers span too little azimuth to separate the two velocity components.
    """

    doppler_sigma: float = 0.10
    inlier_sigmas: float = 3.0
    ransac_iterations: int = 100
    min_inliers: int = 5
    min_inlier_ratio: float = 0.3
    max_speed: float = 40.0
    min_azimuth_spread_deg: float = 10.0
    estimate_noise: bool = True
    min_doppler_sigma: float = 0.005
    seed: int = 0
    # final refit without the azimuth-noise bias of the speed (see frontends._doppler_kernels._unbiased)
    unbiased_fit: bool = False

    def __post_init__(self) -> None:
        if not (self.doppler_sigma > 0 and np.isfinite(self.doppler_sigma)):
            raise ConfigError(f"doppler.doppler_sigma must be positive, got {self.doppler_sigma}")
        if not self.inlier_sigmas > 0:
            raise ConfigError(f"doppler.inlier_sigmas must be positive, got {self.inlier_sigmas}")
        if self.ransac_iterations < 1:
            raise ConfigError(f"doppler.ransac_iterations must be >= 1, got {self.ransac_iterations}")
        if self.min_inliers < 3:
            raise ConfigError(f"doppler.min_inliers must be >= 3 (two unknowns plus one check), got {self.min_inliers}")
        if not 0.0 <= self.min_inlier_ratio <= 1.0:
            raise ConfigError(f"doppler.min_inlier_ratio must be in [0, 1], got {self.min_inlier_ratio}")
        if not self.max_speed > 0:
            raise ConfigError(f"doppler.max_speed must be positive, got {self.max_speed}")
        if not (self.min_doppler_sigma > 0 and np.isfinite(self.min_doppler_sigma)):
            raise ConfigError(f"doppler.min_doppler_sigma must be positive, got {self.min_doppler_sigma}")
        if self.min_azimuth_spread_deg < 0:
            raise ConfigError(f"doppler.min_azimuth_spread_deg must be >= 0, got {self.min_azimuth_spread_deg}")


class DopplerStatus(enum.Enum):
    OK = "ok"
    TOO_FEW_DETECTIONS = "too_few_detections"  # fewer usable (finite) detections than min_inliers
    NO_CONSENSUS = "no_consensus"  # RANSAC found no model with enough inliers
    DEGENERATE = "degenerate"  # inliers span too little azimuth
    TOO_FAST = "too_fast"  # the fit exceeds max_speed


@dataclass(frozen=True)
class EgoVelocity:
    """Result of one scan's fit.

    ``velocity_xy (2,)`` and ``covariance_xy (2,2)`` are the robot's velocity in the robot frame (NaN when
    ``status`` is not OK). ``sensor_velocity_xy (2,)`` is the raw sensor-frame fit. ``inliers (N,)`` marks the
    detections consistent with a static world (all False when the fit failed). ``residual_sigma`` is the
    robust spread of the inlier residuals (m/s).
    """

    status: DopplerStatus
    velocity_xy: np.ndarray
    covariance_xy: np.ndarray
    sensor_velocity_xy: np.ndarray
    inliers: np.ndarray
    residual_sigma: float = float("nan")

    @property
    def ok(self) -> bool:
        return self.status is DopplerStatus.OK


_KERNEL = None


def _kernel():
    """The compiled fit (``frontends._doppler_kernels``: compiled or loaded from numba's cache on first use)."""
    global _KERNEL
    if _KERNEL is None:
        from frontends import _doppler_kernels

        _KERNEL = _doppler_kernels
    return _KERNEL


# the kernel's status codes (frontends._doppler_kernels.OK ...)
_STATUS = {1: DopplerStatus.NO_CONSENSUS, 2: DopplerStatus.DEGENERATE, 3: DopplerStatus.TOO_FAST}


def _failed(status: DopplerStatus, n: int) -> EgoVelocity:
    nan2 = np.full(2, np.nan)
    return EgoVelocity(status, nan2, np.full((2, 2), np.nan), nan2.copy(), np.zeros(n, dtype=bool))


def estimate_ego_velocity(
    azimuth: np.ndarray,
    doppler: np.ndarray,
    config: DopplerConfig | None = None,
    mount_xyt: np.ndarray | None = None,
    azimuth_sigma: np.ndarray | float = 0.0,
    yaw_rate: float = 0.0,
    rng: np.random.Generator | None = None,
) -> EgoVelocity:
    """Robust ego-velocity of one scan from ``azimuth (N,)`` (rad, sensor frame) and ``doppler (N,)`` (m/s).

    Detections with a non-finite azimuth or Doppler are ignored (they are never inliers). ``mount_xyt (3,)`` is
    the sensor pose in the robot frame (default identity); ``azimuth_sigma`` (rad, scalar or ``(N,)``) adds the
    azimuth noise to each detection's predicted spread; ``yaw_rate`` (rad/s, e.g. from odometry) removes the
    lever-arm velocity ``ω × t_mount`` of an off-centre sensor. The covariance is ``σ² (AᵀWA)⁻¹`` with σ the
    larger of the configured and the measured residual spread, so a noisier-than-modelled scan is not
    over-trusted.
    """
    cfg = config or DopplerConfig()
    a = np.asarray(azimuth, dtype=float).reshape(-1)
    d = np.asarray(doppler, dtype=float).reshape(-1)
    if a.shape != d.shape:
        raise InputError(f"azimuth has {a.size} values but doppler has {d.size}")
    n = a.size
    sig_a = np.asarray(azimuth_sigma, dtype=float)
    if sig_a.shape != a.shape:
        sig_a = np.broadcast_to(sig_a, a.shape)
    idx = np.flatnonzero(np.isfinite(a) & np.isfinite(d) & np.isfinite(sig_a))
    m = idx.size
    if m < cfg.min_inliers:
        return _failed(DopplerStatus.TOO_FEW_DETECTIONS, n)
    if m == n:  # every detection usable (the common case): no copies
        au, du, sau = np.ascontiguousarray(a), np.ascontiguousarray(d), np.ascontiguousarray(sig_a)
    else:
        au, du, sau = a[idx], d[idx], sig_a[idx]
    rng = rng if rng is not None else np.random.default_rng(cfg.seed)
    # RANSAC pairs (drawn here, so the random stream is numpy's); hypotheses, consensus and refits in the kernel
    k = cfg.ransac_iterations
    i1 = rng.integers(0, m, size=k)
    i2 = (i1 + rng.integers(1, m, size=k)) % m  # a different second detection
    mask = np.zeros(m, dtype=bool)
    status, vx, vy, c00, c01, c11, scale = _kernel().fit(
        au, du, sau, i1, i2, float(cfg.doppler_sigma), float(cfg.inlier_sigmas),
        int(cfg.min_inliers), float(cfg.min_inlier_ratio), float(cfg.min_azimuth_spread_deg), float(cfg.max_speed),
        bool(cfg.unbiased_fit), mask)
    if status != 0:
        return _failed(_STATUS[status], n)
    if mount_xyt is None:
        c, sn, mx, my = 1.0, 0.0, 0.0, 0.0
    else:
        mx, my, mt = np.asarray(mount_xyt, dtype=float).reshape(3).tolist()
        c, sn = math.cos(mt), math.sin(mt)
    w = float(yaw_rate)
    # robot frame: R v − ω × t_mount, R C Rᵀ (symmetric by construction)
    v_robot = np.array([c * vx - sn * vy + w * my, sn * vx + c * vy - w * mx])
    r00 = c * (c * c00 - sn * c01) - sn * (c * c01 - sn * c11)
    r01 = sn * (c * c00 - sn * c01) + c * (c * c01 - sn * c11)
    r11 = sn * (sn * c00 + c * c01) + c * (sn * c01 + c * c11)
    inliers = np.zeros(n, dtype=bool)
    inliers[idx[mask]] = True
    return EgoVelocity(
        DopplerStatus.OK,
        v_robot,
        np.array([[r00, r01], [r01, r11]]),
        np.array([vx, vy]),
        inliers,
        residual_sigma=scale * cfg.doppler_sigma,
    )


def fit_with_residuals(azimuth: np.ndarray, doppler: np.ndarray, azimuth_sigma: np.ndarray, use: np.ndarray,
                       config: DopplerConfig, doppler_sigma: float,
                       mount_cos_sin_xy: tuple[float, float, float, float], rng: np.random.Generator
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """One scan's fit and its residuals in one compiled call, for a caller that fits every scan as it arrives
    (``fgslam.slam.tunnel.OnlineDoppler``): the same numbers, random draws and inlier decisions as
    ``ev = estimate_ego_velocity(np.where(use, azimuth, nan), doppler, cfg, mount_xyt, azimuth_sigma, rng=rng)``
    with ``cfg = replace(config, doppler_sigma=doppler_sigma)`` followed, when ``ev.ok``, by
    ``scan_residuals(azimuth, doppler, azimuth_sigma, ev, doppler_sigma, config.inlier_sigmas)``, without the
    arrays and checks between them (``doppler_sigma`` is not validated: it must be > 0 and finite). ``azimuth, doppler,
    azimuth_sigma (N,)`` float and ``use (N,)`` bool of one length; ``mount_cos_sin_xy`` = ``(cos θ, sin θ, x, y)``
    of the mount pose. Returns ``(velocity_xy (2,), covariance_xy (2,2), inlier (N,), r2, g2)`` (robot frame;
    ``inlier``, ``r2``, ``g2`` as :func:`scan_residuals`), or None when the fit failed."""
    kern = _kernel()
    a = np.ascontiguousarray(azimuth, dtype=float)
    d = np.ascontiguousarray(doppler, dtype=float)
    sig = np.ascontiguousarray(azimuth_sigma, dtype=float)
    n = a.size
    idx = np.empty(n, dtype=np.int64)
    m = kern.usable(a, d, sig, np.ascontiguousarray(use, dtype=bool), idx)
    if m < config.min_inliers:
        return None
    k = config.ransac_iterations
    draw1 = rng.integers(0, m, size=k)  # estimate_ego_velocity's pairs: (draw1, (draw1 + draw2) % m)
    draw2 = rng.integers(1, m, size=k)
    inlier = np.empty(n)
    c, sn, mx, my = mount_cos_sin_xy
    status, vx, vy, c00, c01, c11, r2, g2 = kern.online_fit(
        a, d, sig, idx, m, draw1, draw2, float(doppler_sigma), float(doppler_sigma) ** 2,
        float(config.inlier_sigmas), int(config.min_inliers), float(config.min_inlier_ratio),
        float(config.min_azimuth_spread_deg), float(config.max_speed), bool(config.unbiased_fit), c, sn, mx, my, 0.0,
        inlier)
    if status != 0:
        return None
    return np.array([vx, vy]), np.array([[c00, c01], [c01, c11]]), inlier, r2, g2


def _radial_spread(v_x, v_y, azimuth, azimuth_sigma, doppler_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Model radial velocity of detections at ``azimuth`` for the sensor velocity ``(v_x, v_y)`` (arrays that
    broadcast against each other) and its predicted standard deviation: Doppler noise plus the azimuth noise
    through ``d(v_r)/da = v_x sin a − v_y cos a``."""
    c, s = np.cos(azimuth), np.sin(azimuth)
    pred = -(v_x * c + v_y * s)
    dvda = v_x * s - v_y * c
    return pred, np.sqrt(doppler_sigma**2 + (dvda * azimuth_sigma) ** 2)


def scan_residuals(azimuth: np.ndarray, doppler: np.ndarray, azimuth_sigma: np.ndarray, fit: EgoVelocity,
                   doppler_sigma: float, inlier_sigmas: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The detections ``azimuth, doppler, azimuth_sigma (N,)`` of a scan against its OK ``fit``: the inlier flags
    ``(N,)`` as floats (1/0; 0 where a value is not finite) for the spread with ``doppler_sigma``, and over the
    fit's inliers ``fit.inliers`` the squared residuals times ``n/(n−2)`` (``n`` inliers) and the squared azimuth
    terms ``(K,)``: the inputs of :func:`pooled_doppler_sigma` (``residual**2 * dof_factor``, ``azimuth_term**2``)."""
    a = np.ascontiguousarray(azimuth, dtype=float)
    sig = np.asarray(azimuth_sigma, dtype=float)
    if sig.shape != a.shape:
        sig = np.broadcast_to(sig, a.shape)
    n_in = float(np.count_nonzero(fit.inliers))
    vx, vy = fit.sensor_velocity_xy.tolist()
    return _kernel().scan_residuals(a, np.ascontiguousarray(doppler, dtype=float), np.ascontiguousarray(sig),
                                    fit.inliers, vx, vy, float(doppler_sigma) ** 2, float(inlier_sigmas),
                                    n_in / max(n_in - 2, 1))


def pooled_doppler_sigma(residual: np.ndarray, azimuth_term: np.ndarray, dof_factor: np.ndarray) -> float:
    """Doppler noise ``σ_d`` (m/s) of a set of inlier residuals ``(K,)`` whose predicted variance is
    ``σ_d² + azimuth_term²``: the value at which the median of ``dof_factor · r² / (σ_d² + g²)`` is the χ²(1)
    median 0.4549 (robust to the few outliers that pass the gate; ``dof_factor = n/(n−2)`` undoes the fit's
    leverage on an ``n``-inlier scan). NaN when there are no residuals."""
    r2 = np.asarray(residual, dtype=float) ** 2 * np.asarray(dof_factor, dtype=float)
    g2 = np.asarray(azimuth_term, dtype=float) ** 2
    if r2.size == 0:
        return float("nan")
    # bisection of log σ_d on [-12, 4] (6e-6 .. 55 m/s; the median is monotone in σ_d), 50 steps, compiled
    r2, g2 = np.broadcast_arrays(r2, g2)
    mid = _kernel().pooled_bisection(np.ascontiguousarray(r2).reshape(-1), np.ascontiguousarray(g2).reshape(-1),
                                     0.4549, 50)
    return float(np.exp(mid))


def estimate_scans(
    scan: np.ndarray,
    azimuth: np.ndarray,
    doppler: np.ndarray,
    config: DopplerConfig | None = None,
    mount_xyt: np.ndarray | None = None,
    azimuth_sigma: np.ndarray | float = 0.0,
    use: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[int, EgoVelocity], float]:
    """Fit every scan of a detection table (``scan (N,)`` ids, non-decreasing or not).

    ``use (N,) bool`` (default all) selects the detections the fits may use, e.g. without the ones a multipath
    classification removed; the inlier flags are still computed for every detection against its scan's fit, so
    an excluded detection can be (in)consistent too. With ``config.estimate_noise`` the scans are fitted twice:
    first with ``config.doppler_sigma``, then with the noise level pooled from all their inlier residuals
    (:func:`pooled_doppler_sigma`). Returns ``(inliers (N,) bool, {scan id: EgoVelocity}, doppler_sigma used)``.
    One RNG seeded from ``config.seed`` drives all scans of a round so the result is reproducible.
    """
    cfg = config or DopplerConfig()
    scan = np.asarray(scan).reshape(-1)
    a = np.asarray(azimuth, dtype=float).reshape(-1)
    d = np.asarray(doppler, dtype=float).reshape(-1)
    if not (scan.shape == a.shape == d.shape):
        raise InputError(f"scan, azimuth and doppler must have the same length ({scan.size}, {a.size}, {d.size})")
    sig = np.broadcast_to(np.asarray(azimuth_sigma, dtype=float), a.shape)
    sel = np.ones(a.shape, dtype=bool) if use is None else np.asarray(use, dtype=bool).reshape(-1)
    if sel.shape != a.shape:
        raise InputError(f"use has {sel.size} values for {a.size} detections")
    a_fit = np.where(sel, a, np.nan)
    order = np.argsort(scan, kind="stable")
    ids, starts = np.unique(scan[order], return_index=True)
    ends = np.append(starts[1:], scan.size)

    def fit_all(c: DopplerConfig) -> tuple[dict[int, EgoVelocity], np.ndarray]:
        rng = np.random.default_rng(c.seed)
        out: dict[int, EgoVelocity] = {}
        v_rows = np.full((scan.size, 2), np.nan)  # each detection's scan's sensor-frame fit
        for sid, s0, s1 in zip(ids, starts, ends):  # one robust fit per scan (the fit itself is compiled)
            rows = order[s0:s1]
            ev = estimate_ego_velocity(a_fit[rows], d[rows], c, mount_xyt, sig[rows], rng=rng)
            out[int(sid)] = ev
            v_rows[rows] = ev.sensor_velocity_xy
        return out, v_rows

    fits, v_rows = fit_all(cfg)
    sigma = cfg.doppler_sigma
    if cfg.estimate_noise:
        fitted = np.isfinite(v_rows[:, 0]) & np.isfinite(a_fit) & np.isfinite(d)
        used = np.zeros(scan.size, dtype=bool)
        n_in = np.zeros(scan.size)
        for sid, s0, s1 in zip(ids, starts, ends):
            rows = order[s0:s1]
            used[rows] = fits[int(sid)].inliers
            n_in[rows] = fits[int(sid)].inliers.sum()
        used &= fitted
        if used.sum() >= cfg.min_inliers:
            # σ_d = 0: g is the azimuth term alone
            pred, g = _radial_spread(v_rows[used, 0], v_rows[used, 1], a[used], sig[used], 0.0)
            est = pooled_doppler_sigma(d[used] - pred, g, n_in[used] / np.maximum(n_in[used] - 2, 1))
            sigma = max(est, cfg.min_doppler_sigma)
            fits, v_rows = fit_all(replace(cfg, doppler_sigma=sigma))
    # inlier flags of every detection (also the excluded ones) against its scan's final fit
    ok = np.isfinite(v_rows[:, 0]) & np.isfinite(a) & np.isfinite(d) & np.isfinite(sig)
    inliers = np.zeros(scan.size, dtype=bool)
    pred, spread = _radial_spread(v_rows[ok, 0], v_rows[ok, 1], a[ok], sig[ok], sigma)
    inliers[ok] = np.abs(d[ok] - pred) < cfg.inlier_sigmas * spread
    return inliers, fits, float(sigma)
