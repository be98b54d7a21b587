"""Cost of the rail prior (a Python gtsam.CustomFactor) per iSAM2 update, against a native PriorFactorPose2.

    python benchmarks/bench_rail_factor.py --poses 1000

Same simulated chain (seed 0) twice: odometry + one unary factor per pose, iSAM2 updated after every pose.
Prints the mean time per update of each and their ratio (same run, same machine load), and the cost of one
linearisation of the factor alone (the Python callback of the CustomFactor against GTSAM's C++ prior).
"""

from __future__ import annotations

import argparse
import time

import gtsam
import numpy as np

from fgslam import se2
from fgslam.backend import Backend, pose_key
from fgslam.factors import rail_prior_factor
from fgslam.types import Rail


def run(n: int, use_rail: bool, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rail = Rail(np.zeros(2), 0.0, 0.02, 0.005)
    odo_cov = np.diag([0.02, 0.02, 0.01]) ** 2
    prior_cov = np.diag([1e6, rail.lateral_sigma**2, rail.heading_sigma**2])
    b = Backend()
    b.add_pose(0, np.zeros(3))
    b.add_prior(0, np.zeros(3), np.eye(3) * 1e-8)
    b.update()
    times = np.zeros(n - 1)
    pose = np.zeros(3)
    for k in range(1, n):
        delta = np.array([0.5, 0.0, 0.0]) + rng.normal(scale=[0.02, 0.02, 0.01])
        pose = se2.compose(pose, delta)
        b.add_pose(k, pose)
        b.add_odometry(k - 1, k, delta, odo_cov)
        if use_rail:
            b.add_rail_prior(k, rail)
        else:
            b.add_prior(k, np.array([pose[0], 0.0, 0.0]), prior_cov)
        t0 = time.perf_counter()
        b.update()
        times[k - 1] = time.perf_counter() - t0
    return times


def linearize_cost(n: int = 20000) -> tuple[float, float]:
    """Seconds per ``linearize`` of one rail CustomFactor and of one native PriorFactorPose2."""
    rail = Rail(np.zeros(2), 0.0, 0.02, 0.005)
    values = gtsam.Values()
    values.insert(pose_key(0), gtsam.Pose2(1.0, 0.01, 0.002))
    custom = rail_prior_factor(pose_key(0), rail)
    native = gtsam.PriorFactorPose2(
        pose_key(0), gtsam.Pose2(), gtsam.noiseModel.Diagonal.Sigmas(np.array([1e3, 0.02, 0.005]))
    )
    out = []
    for factor in (custom, native):
        t0 = time.perf_counter()
        for _ in range(n):
            factor.linearize(values)
        out.append((time.perf_counter() - t0) / n)
    return out[0], out[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    ratios = []
    for r in range(args.repeats):
        native = run(args.poses, False)
        custom = run(args.poses, True)
        ratios.append(custom.mean() / native.mean())
        print(
            f"repeat {r}: {args.poses} poses, mean update native PriorFactorPose2 {1e3 * native.mean():.3f} ms, "
            f"rail CustomFactor {1e3 * custom.mean():.3f} ms, ratio {ratios[-1]:.2f}"
        )
    print(f"median ratio rail/native over {args.repeats} repeats: {np.median(ratios):.2f}")
    c, nat = linearize_cost()
    print(f"one linearize: rail CustomFactor {1e6 * c:.2f} us, native PriorFactorPose2 {1e6 * nat:.2f} us, ratio {c / nat:.1f}")


if __name__ == "__main__":
    main()
