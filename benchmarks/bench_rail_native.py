"""Benchmark: the straight rail prior as a Python ``CustomFactor`` (fgslam/factors.py) against its exact native
GTSAM form, two factors: ``PoseTranslationPrior2D(key, p0)`` with a rank-1 square-root information
``R = [[n^T / σ_lat], [0 0]]`` (``noiseModel.Gaussian.SqrtInformation(R, smart=False)``: error ``n·(t − p0)/σ_lat``
and a zero row) plus ``PoseRotationPrior2D(key, Rot2(φ), σ_θ)``.

    PYTHONPATH=$PWD python benchmarks/bench_rail_native.py

Prints the largest relative difference of the whitened errors and Jacobians on 2,000 random rails and poses, the
difference of a 40-pose iSAM2 chain (odometry + rail priors) and of its last marginal covariance between the two
forms, and the CPU time per ``linearize`` of each form (loaded machine: read the ratio). The backend keeps the
``CustomFactor`` (one GTSAM factor per record); results in benchmarks/results/speed.md.
"""

from __future__ import annotations

import sys
import time

import gtsam
import numpy as np

from fgslam.factors import rail_prior_factor
from fgslam.types import Rail


def native_rail_factors(key: int, rail: Rail) -> tuple[gtsam.NonlinearFactor, gtsam.NonlinearFactor]:
    """The exact native form of the straight rail prior on ``key`` (module docstring)."""
    n = rail.normal_xy
    R = np.array([[n[0] / rail.lateral_sigma, n[1] / rail.lateral_sigma], [0.0, 0.0]])
    lateral = gtsam.PoseTranslationPrior2D(key, gtsam.Point2(*rail.point_xy),
                                           gtsam.noiseModel.Gaussian.SqrtInformation(R, False))
    heading = gtsam.PoseRotationPrior2D(key, gtsam.Rot2(rail.direction),
                                        gtsam.noiseModel.Isotropic.Sigma(1, rail.heading_sigma))
    return lateral, heading


def compare_factors(n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Largest relative differences (whitened error, whitened Jacobian) over ``n`` random rails and poses."""
    rng = np.random.default_rng(seed)
    worst_e = worst_j = 0.0
    for _ in range(n):
        rail = Rail(rng.normal(0, 20, 2), rng.uniform(-3, 3), 0.02, 0.006)
        values = gtsam.Values()
        values.insert(0, gtsam.Pose2(*rng.normal(0, 50, 2), rng.uniform(-3.1, 3.1)))
        custom = rail_prior_factor(0, rail)
        lateral, heading = native_rail_factors(0, rail)
        e_c = custom.whitenedError(values)
        e_n = np.r_[lateral.whitenedError(values)[0], heading.whitenedError(values)]
        a_c = custom.linearize(values).jacobian()[0]
        a_n = np.vstack([lateral.linearize(values).jacobian()[0][:1], heading.linearize(values).jacobian()[0]])
        worst_e = max(worst_e, np.abs(e_c - e_n).max() / max(1.0, np.abs(e_c).max()))
        worst_j = max(worst_j, np.abs(a_c - a_n).max() / np.abs(a_c).max())
    return worst_e, worst_j


def chain(native: bool, n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """iSAM2 on a noisy chain along a rail (odometry + a rail prior per pose): poses ``(n,3)``, last marginal."""
    rail = Rail(np.array([1.0, 2.0]), 0.3, 0.02, 0.006)
    rng = np.random.default_rng(1)
    d = np.array([np.cos(0.3), np.sin(0.3)])
    isam = gtsam.ISAM2()
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(1, 2, 0.3),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.1, 0.01]))))
    odo_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.02, 0.02, 0.005]))
    for k in range(n):
        p = np.r_[np.array([1.0, 2.0]) + 0.5 * k * d + rng.normal(0, 0.05, 2), 0.3 + rng.normal(0, 0.01)]
        values.insert(k, gtsam.Pose2(*p))
        if k:
            graph.add(gtsam.BetweenFactorPose2(k - 1, k, gtsam.Pose2(0.51, 0.0, 0.0), odo_noise))
        for f in (native_rail_factors(k, rail) if native else (rail_prior_factor(k, rail),)):
            graph.add(f)
        isam.update(graph, values)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for _ in range(3):
        isam.update()
    est = isam.calculateEstimate()
    poses = np.array([[est.atPose2(k).x(), est.atPose2(k).y(), est.atPose2(k).theta()] for k in range(n)])
    return poses, isam.marginalCovariance(n - 1)


def linearize_us(factors, reps: int = 20000) -> float:
    """CPU microseconds to linearise all of ``factors`` once."""
    values = gtsam.Values()
    values.insert(0, gtsam.Pose2(1, 2, 0.3))
    t = time.process_time()
    for _ in range(reps):
        for f in factors:
            f.linearize(values)
    return (time.process_time() - t) / reps * 1e6


def main() -> int:
    e, j = compare_factors()
    print(f"max relative difference: whitened error {e:.2e}, whitened Jacobian {j:.2e}")
    (a, ca), (b, cb) = chain(False), chain(True)
    print(f"40-pose iSAM2 chain: poses differ by {np.abs(a - b).max():.2e}, last marginal (relative) by "
          f"{np.abs(ca - cb).max() / np.abs(ca).max():.2e}")
    rail = Rail(np.array([0.0, 0.1]), 0.02)
    custom, native = linearize_us([rail_prior_factor(0, rail)]), linearize_us(native_rail_factors(0, rail))
    print(f"linearize CPU per rail prior: CustomFactor {custom:.2f} us, native pair {native:.2f} us "
          f"({custom / native:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
