"""Lateration front-end of seed paper 002: circle intersection (eqs. 2-3), ghost rejection with the bottom-up
error grid E(x, y) (eq. 4), regression over the associated ranges, and the position error model (eq. 6).

Two sensors on a rotating bar give, per cycle, every pairing of a sensor-0 range with a sensor-1 range as a
candidate (wrong pairings are ghost targets). Two sensors alone cannot tell a ghost from a real object (both satisfy
both circles exactly), and Fölster & Rohling's association needs at least three. The rotation supplies them: the
sensors of the neighbouring encoder steps (±``window_steps``) form a virtual network, and ``E`` is evaluated at each
candidate over that network. A real point target stays put while the bar turns; a ghost (and the arc a wall smears
into) does not. Survivors are refined by Gauss-Newton regression on all associated ranges.

Note: eq. 3 as printed has ``- d_i1² - d_im²`` on the right-hand side; subtracting the equations gives
``- d_ij² + d_im²``, which is what :func:`linearised_lateration` uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgslam.errors import ConfigError
from fgslam.io.hallwaylog import RIG_LATERATION
from frontends.scanners.cycles import CycleTable
from frontends.scanners.radar import FmcwRadarModel
from frontends.scanners.rig import sensor_geometry

__all__ = [
    "LaterationConfig",
    "LaterationPoints",
    "linearised_lateration",
    "intersect_two_circles",
    "position_sigma",
    "gauss_newton_positions",
    "association_error",
    "error_grid",
    "lateration_points",
]


@dataclass(frozen=True)
class LaterationConfig:
    """``error_threshold`` is the rms range residual (m) below which E(x, y) accepts a candidate; ``window_steps``
    the half-width of the virtual network in encoder steps; ``residual_cap`` caps a missing or unmatched range in E;
    ``min_support`` the fraction of window cycles (with the candidate in the beam) needing a matching range."""

    window_steps: int = 20
    error_threshold: float = 0.08
    residual_cap: float = 0.5
    min_support: float = 0.5
    gauss_newton_iterations: int = 3

    def __post_init__(self) -> None:
        if self.window_steps < 1:
            raise ConfigError(f"lateration.window_steps must be >= 1, got {self.window_steps}")
        if not (0 < self.error_threshold < self.residual_cap):
            raise ConfigError("lateration: need 0 < error_threshold < residual_cap")
        if not (0 <= self.min_support <= 1):
            raise ConfigError(f"lateration.min_support must be in [0, 1], got {self.min_support}")


@dataclass(frozen=True)
class LaterationPoints:
    """Lateration output in the platform frame of each point's pose: ``points_xy (N,2)``, ``pose (N,)``,
    ``cycle (N,)``, ``rows (N,2)`` (log rows of the two ranges), ``sigma_pd (N,)`` (eq. 6), ``alpha (N,)`` (rad,
    intersection angle), ``error_rms (N,)`` (sqrt of the mean E residual), ``accepted (N,)`` (E-association) and
    ``raw_xy (N,2)`` (the two-circle solution before regression; ``points_xy`` is the regression result where
    accepted)."""

    points_xy: np.ndarray
    pose: np.ndarray
    cycle: np.ndarray
    rows: np.ndarray
    sigma_pd: np.ndarray
    alpha: np.ndarray
    error_rms: np.ndarray
    accepted: np.ndarray
    raw_xy: np.ndarray

    def subset(self, mask: np.ndarray) -> "LaterationPoints":
        return LaterationPoints(**{k: getattr(self, k)[mask] for k in self.__dataclass_fields__})


def linearised_lateration(sensors_xy: np.ndarray, ranges: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Eq. 3 by (weighted) linear least squares: ``sensors_xy (N,m,2)``, ``ranges (N,m)`` -> ``(N,2)``.

    The last sensor of each row is the reference subtracted from the others; ``weights (N,m)`` (0 drops a sensor,
    the reference must have weight > 0). Needs three non-collinear sensors; rows without them give NaN.
    """
    s = np.asarray(sensors_xy, dtype=float)
    d = np.asarray(ranges, dtype=float)
    w = np.ones(d.shape) if weights is None else np.asarray(weights, dtype=float)
    ref, dref = s[:, -1:, :], d[:, -1:]
    a = 2.0 * (s[:, :-1, :] - ref)
    b = np.sum(s[:, :-1, :] ** 2, axis=2) - np.sum(ref**2, axis=2) - d[:, :-1] ** 2 + dref**2
    ww = w[:, :-1]
    ata = np.einsum("nj,nja,njb->nab", ww, a, a)
    atb = np.einsum("nj,nja,nj->na", ww, a, b)
    det = ata[:, 0, 0] * ata[:, 1, 1] - ata[:, 0, 1] ** 2
    scale = np.maximum(ata[:, 0, 0] + ata[:, 1, 1], 1e-300)
    ok = det > 1e-10 * scale**2
    det = np.where(ok, det, 1.0)
    x = (ata[:, 1, 1] * atb[:, 0] - ata[:, 0, 1] * atb[:, 1]) / det
    y = (ata[:, 0, 0] * atb[:, 1] - ata[:, 0, 1] * atb[:, 0]) / det
    out = np.column_stack([x, y])
    out[~ok] = np.nan
    return out


def intersect_two_circles(
    s1: np.ndarray, r1: np.ndarray, s2: np.ndarray, r2: np.ndarray, facing: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The two-sensor case of eq. 3: the radical line ``2 (s1 - s2)·p = |s1|² - |s2|² - r1² + r2²`` cut with circle 1.
    Of the two solutions the one on the ``facing (N,)`` side (boresight angle) is returned with a validity mask
    (False when the circles do not meet)."""
    s1, s2 = np.asarray(s1, float).reshape(-1, 2), np.asarray(s2, float).reshape(-1, 2)
    r1, r2 = np.asarray(r1, float).reshape(-1), np.asarray(r2, float).reshape(-1)
    base = s2 - s1
    b = np.hypot(base[:, 0], base[:, 1])
    e = base / b[:, None]
    a = (r1**2 - r2**2 + b**2) / (2.0 * b)  # along the baseline from s1 (radical line)
    h2 = r1**2 - a**2
    valid = (h2 >= 0) & np.isfinite(h2)
    h = np.sqrt(np.maximum(h2, 0.0))
    n = np.column_stack([-e[:, 1], e[:, 0]])
    f = np.column_stack([np.cos(facing), np.sin(facing)])
    sign = np.where(np.sum(n * f, axis=1) >= 0, 1.0, -1.0)
    p = s1 + a[:, None] * e + (sign * h)[:, None] * n
    return p, valid


def position_sigma(point_xy: np.ndarray, s1: np.ndarray, s2: np.ndarray, sigma_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 6: ``σ_PD ≈ σ_R / sin α`` with ``α`` the angle at the point between the lines to the two sensors.
    Returns ``(sigma_pd, alpha)``."""
    u1 = s1 - point_xy
    u2 = s2 - point_xy
    cross = u1[:, 0] * u2[:, 1] - u1[:, 1] * u2[:, 0]
    dot = np.sum(u1 * u2, axis=1)
    alpha = np.abs(np.arctan2(cross, dot))
    return np.asarray(sigma_r) / np.maximum(np.sin(alpha), 1e-6), alpha


def gauss_newton_positions(
    x0: np.ndarray, sensors_xy: np.ndarray, ranges: np.ndarray, weights: np.ndarray, iterations: int = 3
) -> np.ndarray:
    """Regression of positions on many ranges: Gauss-Newton on ``Σ w (r - |x - s|)²`` from ``x0 (N,2)``;
    ``sensors_xy (N,m,2)``, ``ranges, weights (N,m)``. Rows whose normal matrix is singular keep ``x0``."""
    x = np.asarray(x0, dtype=float).copy()
    w = np.where(np.isfinite(ranges), weights, 0.0)
    r = np.where(np.isfinite(ranges), ranges, 0.0)
    for _ in range(iterations):
        d = x[:, None, :] - sensors_xy
        dist = np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-9)
        jac = d / dist[..., None]
        res = r - dist
        h = np.einsum("nm,nma,nmb->nab", w, jac, jac)
        g = np.einsum("nm,nma,nm->na", w, jac, res)
        det = h[:, 0, 0] * h[:, 1, 1] - h[:, 0, 1] ** 2
        ok = det > 1e-9 * np.maximum(h[:, 0, 0] + h[:, 1, 1], 1e-12) ** 2
        det = np.where(ok, det, 1.0)
        dx = np.column_stack([h[:, 1, 1] * g[:, 0] - h[:, 0, 1] * g[:, 1], h[:, 0, 0] * g[:, 1] - h[:, 0, 1] * g[:, 0]]) / det[:, None]
        x = np.where(ok[:, None], x + dx, x)
    return x


def association_error(
    points_xy: np.ndarray, cycle: np.ndarray, table: CycleTable, model: FmcwRadarModel, cfg: LaterationConfig
) -> dict[str, np.ndarray]:
    """Eq. 4 at each candidate over the virtual network of its neighbouring steps (same pose and revolution).

    For every window cycle in which the candidate lies inside the main beam (±beamwidth/2 of the boresight), each
    sensor contributes ``min_i (d_ij - |S_j - x|)²`` over its reported ranges (capped at ``residual_cap²``; a sensor
    with no range contributes the cap). Returns ``mse (N,)`` (mean over contributions), ``support (N,)`` (fraction of
    contributions within ``error_threshold``), ``n (N,)`` (contributions), and for the regression the matched
    ``ranges (N,m)``, ``sensors (N,m,2)`` and ``weights (N,m)`` with ``m = 2 (2W+1)``.
    """
    w = cfg.window_steps
    offs = np.arange(-w, w + 1)
    pose, scan, step = table.pose[cycle], table.scan[cycle], table.step[cycle]
    wc = table.cycle_index(pose[:, None], scan[:, None], step[:, None] + offs[None, :])  # (N, 2W+1)
    beta = table.beta[wc]
    n, nw = wc.shape
    cap2 = cfg.residual_cap**2
    bearing = np.arctan2(points_xy[:, 1], points_xy[:, 0])
    in_beam = np.abs((bearing[:, None] - beta + np.pi) % (2 * np.pi) - np.pi) <= np.radians(model.beam.beamwidth_deg) / 2
    res_all = np.empty((n, nw, 2))
    rng_all = np.full((n, nw, 2), np.nan)
    sens_all = np.empty((n, nw, 2, 2))
    zero = np.zeros((n * nw, 3))
    for s in (0, 1):
        sxy, _ = sensor_geometry(zero, beta.reshape(-1), RIG_LATERATION, s, table.scanner)
        sxy = sxy.reshape(n, nw, 2)
        dist = np.hypot(points_xy[:, None, 0] - sxy[..., 0], points_xy[:, None, 1] - sxy[..., 1])
        meas = table.ranges[wc, s, :]  # (N, 2W+1, K)
        diff = np.abs(meas - dist[..., None])
        diff = np.where(np.isfinite(diff), diff, np.inf)
        best = np.argmin(diff, axis=2)
        dmin = np.take_along_axis(diff, best[..., None], axis=2)[..., 0]
        res_all[..., s] = np.minimum(dmin**2, cap2)
        rng_all[..., s] = np.where(np.isfinite(dmin), np.take_along_axis(meas, best[..., None], axis=2)[..., 0], np.nan)
        sens_all[..., s, :] = sxy
    contrib = np.broadcast_to(in_beam[..., None], res_all.shape)
    cnt = contrib.sum(axis=(1, 2))
    mse = np.where(cnt > 0, np.sum(np.where(contrib, res_all, 0.0), axis=(1, 2)) / np.maximum(cnt, 1), cap2)
    good = contrib & (res_all <= cfg.error_threshold**2)
    support = np.where(cnt > 0, good.sum(axis=(1, 2)) / np.maximum(cnt, 1), 0.0)
    return {
        "mse": mse,
        "support": support,
        "n": cnt,
        "ranges": np.where(good, rng_all, np.nan).reshape(n, -1),
        "sensors": sens_all.reshape(n, -1, 2),
        "weights": good.reshape(n, -1).astype(float),
    }


def error_grid(
    centres_xy: np.ndarray, cycle: int, table: CycleTable, model: FmcwRadarModel, cfg: LaterationConfig | None = None
) -> np.ndarray:
    """The bottom-up error grid ``E(x, y)`` (eq. 4, as an rms range residual in metres) over the cell centres
    ``centres_xy (..., 2)`` for the virtual network around ``cycle``. :func:`lateration_points` evaluates the same
    function only at the candidate intersections, where its minima lie, instead of over a whole grid."""
    cfg = cfg or LaterationConfig()
    c = np.asarray(centres_xy, dtype=float)
    flat = c.reshape(-1, 2)
    e = association_error(flat, np.full(len(flat), int(cycle)), table, model, cfg)
    return np.sqrt(e["mse"]).reshape(c.shape[:-1])


def lateration_points(
    table: CycleTable, model: FmcwRadarModel, cfg: LaterationConfig | None = None, chunk: int = 20000
) -> LaterationPoints:
    """All two-sensor candidates of every cycle (platform frame), with E-association verdict and eq. 6 sigma."""
    cfg = cfg or LaterationConfig()
    sc = table.scanner
    ci, i0, i1 = np.nonzero(np.isfinite(table.ranges[:, 0, :, None]) & np.isfinite(table.ranges[:, 1, None, :]))
    r0, r1 = table.ranges[ci, 0, i0], table.ranges[ci, 1, i1]
    beta = table.beta[ci]
    zero = np.zeros((len(ci), 3))
    s0, _ = sensor_geometry(zero, beta, RIG_LATERATION, 0, sc)
    s1, _ = sensor_geometry(zero, beta, RIG_LATERATION, 1, sc)
    p, valid = intersect_two_circles(s0, r0, s1, r1, beta)
    # in front of the bar and inside the main beam of both sensors
    rel = (np.arctan2(p[:, 1], p[:, 0]) - beta + np.pi) % (2 * np.pi) - np.pi
    valid &= np.abs(rel) <= np.radians(model.beam.beamwidth_deg) / 2
    ci, i0, i1, p, s0, s1, r0, r1 = ci[valid], i0[valid], i1[valid], p[valid], s0[valid], s1[valid], r0[valid], r1[valid]
    snr = np.minimum(table.power_db[ci, 0, i0], table.power_db[ci, 1, i1])
    sigma_pd, alpha = position_sigma(p, s0, s1, model.range_sigma(snr))
    mse = np.empty(len(ci))
    support = np.empty(len(ci))
    refined = p.copy()
    for a in range(0, len(ci), chunk):  # chunks bound the (chunk, 2W+1, 2, K) temporaries
        sl = slice(a, a + chunk)
        e = association_error(p[sl], ci[sl], table, model, cfg)
        mse[sl], support[sl] = e["mse"], e["support"]
        refined[sl] = gauss_newton_positions(p[sl], e["sensors"], e["ranges"], e["weights"], cfg.gauss_newton_iterations)
    accepted = (mse <= cfg.error_threshold**2) & (support >= cfg.min_support)
    # regression only where it stayed near the two-circle solution (a diverged fit is no better evidence)
    moved = np.hypot(*(refined - p).T) > 3.0 * cfg.error_threshold + sigma_pd
    pts = np.where((accepted & ~moved)[:, None], refined, p)
    return LaterationPoints(
        points_xy=pts,
        pose=table.pose[ci],
        cycle=ci,
        rows=np.column_stack([table.rows[ci, 0, i0], table.rows[ci, 1, i1]]),
        sigma_pd=sigma_pd,
        alpha=alpha,
        error_rms=np.sqrt(mse),
        accepted=accepted,
        raw_xy=p,
    )
