"""Calibration of the matcher's covariance temperature on simulated pairs with known truth (fgslam/docs/matcher.md).

Pairs: the map is merged from ``map_rotations`` consecutive rotations at their true poses, the next rotation is
matched from a prediction perturbed by Gaussian noise, and the error ``e = x_true^-1 x_match`` (body frame) is
compared with the returned covariance: ``NEES = eᵀ Σ⁻¹ e`` should average 3. Because the covariance is a function
of the stored correlation surface, one set of matches evaluates every candidate temperature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from fgslam import se2
from frontends.rslam.odometry import OdometrySource
from frontends.rslam.render import row_poses_from_odometry
from frontends.rslam.slam import RSlamConfig, RSlamFrontend

__all__ = ["CalibrationPair", "collect_pairs", "nees_for_temperature", "calibrate_temperature"]


@dataclass(frozen=True)
class CalibrationPair:
    error_body: np.ndarray  # (3,)
    match: object  # MatchResult


def collect_pairs(run, config: RSlamConfig, n_pairs: int, map_rotations: int = 8, sigma_xy: float = 0.4,
                  sigma_deg: float = 0.5, seed: int = 0) -> list[CalibrationPair]:
    """Match ``n_pairs`` rotations of a simulated ``LakeRun`` (``frontends.sim.lake``) against true-pose maps."""
    rng = np.random.default_rng(seed)
    scans = list(run.scans())
    gt = run.groundtruth.poses_xyt
    odo = OdometrySource(run.odometry, run.gyro)
    cfg = replace(config, looks=1)
    pairs = []
    stride = max(1, (len(scans) - map_rotations - 1) // max(n_pairs, 1))
    for start in range(0, len(scans) - map_rotations - 1, stride)[:n_pairs]:
        fe = RSlamFrontend(run.sensor, cfg)
        for k in range(start, start + map_rotations):
            fe.commit(_prepare(fe, scans[k], odo), gt[k])
        fe.finish()
        k = start + map_rotations
        prep = _prepare(fe, scans[k], odo)
        pred = gt[k] + np.array([*rng.normal(0, sigma_xy, 2), math.radians(rng.normal(0, sigma_deg))])
        m = fe.match(prep, pred)
        pairs.append(CalibrationPair(se2.between(gt[k], m.pose_xyt), m))
    return pairs


def _prepare(fe: RSlamFrontend, scan, odo: OdometrySource):
    t = scan.times_s()
    rows = row_poses_from_odometry(t, fe.sensor, odo.relative)
    return fe.prepare(scan.power, scan.azimuths_rad(fe.sensor), t[-1], rows)


def nees_for_temperature(pairs: list[CalibrationPair], temperature: float) -> np.ndarray:
    """NEES of every non-degenerate pair with the fine-surface covariance at ``temperature``."""
    out = []
    for p in pairs:
        if p.match.degenerate.any():
            continue
        m = p.match
        cov_w = m.covariance_for(temperature)
        res = abs(m.surface_offsets_xyt[0, 0, 1, 0] - m.surface_offsets_xyt[0, 0, 0, 0])
        rstep = abs(m.surface_offsets_xyt[1, 0, 0, 2] - m.surface_offsets_xyt[0, 0, 0, 2])
        cov_w = cov_w + np.diag([res**2 / 12, res**2 / 12, rstep**2 / 12])
        c, s = math.cos(m.pose_xyt[2]), math.sin(m.pose_xyt[2])
        J = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        cov_b = J @ cov_w @ J.T
        e = p.error_body
        out.append(float(e @ np.linalg.solve(cov_b, e)))
    return np.asarray(out)


def calibrate_temperature(pairs: list[CalibrationPair], grid: np.ndarray | None = None) -> tuple[float, dict]:
    """The temperature whose mean NEES is closest to 3 (log-spaced search), and the table it came from."""
    grid = np.geomspace(1e-5, 2e-2, 40) if grid is None else np.asarray(grid)
    table = {float(t): float(np.mean(nees_for_temperature(pairs, t))) for t in grid}
    best = min(table, key=lambda t: abs(math.log(max(table[t], 1e-12) / 3.0)))
    return best, table
