"""One CARMEN log under one loop-closure setting (attach x reach search, optionally the matcher's line_min_points),
default noise family, seed 0, as bench_carmen.py runs it; every tried closure with its error against the corrected
poses and its residual chi-square at the final estimate, and the poses, go to a pickle for offline diagnosis.

    PYTHONPATH=$PWD nice -n 10 python benchmarks/diag_closure_settings.py belgioioso overlap fallback /tmp/belg
    PYTHONPATH=$PWD nice -n 10 python benchmarks/diag_closure_settings.py belgioioso overlap fallback /tmp/belg --line-min-points 3

Used for benchmarks/results/loop_closure_carmen.md, section "2026-12-18 c: belgioioso".
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_carmen import LOGS, NOISE, closure_error, closure_precision
from fgslam import se2
from fgslam.drivers.laser import LaserRunConfig, run_laser
from fgslam.io.carmen import read_carmen_log
from frontends.loop_closure import ClosureAttach, ReachSearch


def residual2(poses_xyt: np.ndarray, c) -> float:
    """``rᵀ Σ⁻¹ r``, ``r = Log(z⁻¹ · x_anchor⁻¹ x_query)`` of a tried closure at ``poses_xyt (N,3)``."""
    r = se2.log(se2.between(c.measured_xyt, se2.between(poses_xyt[c.anchor], poses_xyt[c.query])))
    return float(r @ np.linalg.solve(c.cov_xyt, r))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("attach", choices=[a.value for a in ClosureAttach])
    ap.add_argument("reach", choices=[r.value for r in ReachSearch])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--line-min-points", type=int, default=0, help="LookupTableConfig.line_min_points (0: default)")
    args = ap.parse_args()
    cfg = LaserRunConfig()
    slam = cfg.slam
    lc = dataclasses.replace(slam.loop_closure, attach=ClosureAttach(args.attach),
                             search_submap_reach=ReachSearch(args.reach))
    front = slam.frontend
    if args.line_min_points:
        front = dataclasses.replace(front, table=dataclasses.replace(front.table, line_min_points=args.line_min_points))
    cfg = dataclasses.replace(cfg, slam=dataclasses.replace(slam, odometry=NOISE["default"](), loop_closure=lc,
                                                            frontend=front))
    log = read_carmen_log(LOGS / f"{args.log}-corrected.log.gz")
    c0 = time.process_time()
    r = run_laser(log, cfg)
    cpu = time.process_time() - c0
    closures = []
    for c in r.closures:
        if c.measured_xyt is None:
            continue
        e = closure_error(r, c)
        closures.append(dict(q=c.query, a=c.anchor, sub=c.submap, acc=c.accepted, reason=c.reason, score=c.score,
                             ov=c.overlap, gate=c.mahalanobis2, err_xy=e[0], err_deg=e[1],
                             r2_final=residual2(r.poses_xyt, c), r2_ref=residual2(r.reference_xyt, c)))
    cp = closure_precision(r)
    tag = f"{args.log}_{args.attach}_{args.reach}" + (f"_lmp{args.line_min_points}" if args.line_min_points else "")
    out = dict(tag=tag, ate=r.metrics["ate_rmse_m"], ate_inc=r.metrics["incremental_ate_rmse_m"], cpu=cpu,
               loop=r.loop_stats, cp=cp, closures=closures)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    with open(args.out_dir / f"{tag}.pkl", "wb") as f:
        pickle.dump(dict(out=out, poses=r.poses_xyt, inc=r.incremental_xyt, ref=r.reference_xyt, odo=r.odometry_xyt), f)
    print(tag, f"ATE {out['ate']:.3f} incremental {out['ate_inc']:.3f} accepted {r.loop_stats['accepted']} wrong "
          f"{cp['accepted_false']} taken back {cp['verification_true']} + {cp['verification_false']} cpu {cpu:.0f} s")


if __name__ == "__main__":
    main()
