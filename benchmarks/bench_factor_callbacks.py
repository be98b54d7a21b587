"""Benchmark: CPU per ``linearize`` of the Python factors (straight rail prior, scaled odometry), this checkout
against a baseline checkout, each in its own subprocess in the same run.

    PYTHONPATH=$PWD python benchmarks/bench_factor_callbacks.py --base /tmp/fast/base

``--base DIR``: a checkout of the baseline (``git archive main | tar -x -C DIR``). On a shared machine read the
ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

_MEASURE = r"""
import json, sys, time
import gtsam, numpy as np
from fgslam.factors import rail_prior_factor
from fgslam.factors_odometry import scale_key, scaled_odometry_factor
from fgslam.types import Rail
v = gtsam.Values()
v.insert(1, gtsam.Pose2(0.1, 0.2, 0.3)); v.insert(2, gtsam.Pose2(0.5, 0.1, 0.35)); v.insert(scale_key(0), np.array([1.01]))
factors = {"scaled odometry": scaled_odometry_factor(1, 2, np.array([0.4, -0.1, 0.05]), np.diag([1e-4, 1e-4, 1e-5])),
           "straight rail prior": rail_prior_factor(1, Rail(np.array([0.0, 0.1]), 0.02))}
out = {}
for name, f in factors.items():
    t = time.process_time()
    for _ in range(int(sys.argv[1])):
        f.linearize(v)
    out[name] = (time.process_time() - t) / int(sys.argv[1]) * 1e6
print(json.dumps(out))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="checkout of the baseline")
    ap.add_argument("--reps", type=int, default=20000)
    args = ap.parse_args()
    res = {}
    for name, tree in (("base", str(Path(args.base).resolve())), ("new", str(Path(__file__).resolve().parents[1]))):
        out = subprocess.run([sys.executable, "-c", _MEASURE, str(args.reps)], cwd=tree, capture_output=True,
                             text=True, env={**os.environ, "PYTHONPATH": tree}, check=True)
        res[name] = json.loads(out.stdout.strip().splitlines()[-1])
    for factor in res["base"]:
        b, n = res["base"][factor], res["new"][factor]
        print(f"{factor}: linearize {b:.1f} -> {n:.1f} us CPU ({b / n:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
