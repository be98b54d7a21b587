"""Benchmark: CPU per ``Backend.add_*`` call (``add_pose``, ``add_between``, ``add_scaled_odometry``,
``add_rail_prior``), the per-keyframe bookkeeping of the online SLAM objects outside iSAM2 itself.

    for i in 1 2 3; do for t in /tmp/base /work/wt/speed8; do
        PYTHONPATH=$t python benchmarks/bench_backend_add.py; done; done

Run it with each tree's ``PYTHONPATH`` alternating (the same script, the tree's own backend) and compare the
minimum per tree. Prints one JSON line: microseconds of CPU (``time.process_time``) per call over ``--calls`` calls.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from fgslam.backend import Backend
from fgslam.types import Rail


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=2000)
    n = ap.parse_args().calls
    clock = time.process_time
    cov = np.array([[1e-4, 1e-6, 0.0], [1e-6, 2e-4, 1e-7], [0.0, 1e-7, 1e-5]])
    step = np.array([0.1, 0.0, 0.0])
    rail = Rail(point_xy=np.zeros(2), direction=0.0, lateral_sigma=0.02, heading_sigma=0.002)
    b = Backend()
    cpu = {}
    t = clock()
    for k in range(n + 1):
        b.add_pose(k, np.array([0.1 * k, 0.0, 0.0]))
    cpu["add_pose"] = clock() - t
    b.add_odometry_scale(1.0, 0.05)
    t = clock()
    for k in range(n):
        b.add_between(k, k + 1, step, cov)
    cpu["add_between"] = clock() - t
    t = clock()
    for k in range(n):
        b.add_scaled_odometry(k, k + 1, step, cov)
    cpu["add_scaled_odometry"] = clock() - t
    t = clock()
    for k in range(n):
        b.add_rail_prior(k, rail)
    cpu["add_rail_prior"] = clock() - t
    print(json.dumps({name: round(s / n * 1e6, 1) for name, s in cpu.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
