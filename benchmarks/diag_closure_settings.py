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

from benchmarks.bench_carmen import LOGS, NOISE, closure_error, closure_precision, loop_overrides
from fgslam import se2
from fgslam.drivers.laser import LaserRunConfig, run_laser
from fgslam.io.carmen import read_carmen_log
from frontends.loop_closure import ClosureAttach, LoopClosureDetector, ReachSearch


def record_queries(reference_xyt: np.ndarray, near_m: float = 6.0) -> list[dict]:
    """Wrap :meth:`LoopClosureDetector.query` so that every query records its scan, the marginal sigmas, the search
    radius, the submaps tried, and for every finished submap whose anchor lies within ``near_m`` of the query in the
    corrected poses the error of the online relative pose anchor -> query against them (``need``: how far the search
    would have to reach). Returns the list the records go to."""
    rec: list[dict] = []
    inner = LoopClosureDetector.query

    def query(self, backend, k, points_xy, travelled=None):
        n_before = self.stats.queries
        tried = inner(self, backend, k, points_xy, travelled)
        if self.stats.queries == n_before:
            return tried
        cov = backend.marginal_covariance(k)
        pose_k = backend.pose(k)
        near = []
        for s in self.submaps:
            if k - s.last < self.config.min_scan_gap:
                continue
            if np.hypot(*(reference_xyt[s.anchor, :2] - reference_xyt[k, :2])) > near_m:
                continue
            err = se2.between(se2.between(reference_xyt[s.anchor], reference_xyt[k]),
                              se2.between(backend.pose(s.anchor), pose_k))
            near.append((s.id, s.anchor, float(np.hypot(err[0], err[1])), float(np.rad2deg(abs(err[2])))))
        rec.append(dict(k=int(k), sigma_xy=float(np.sqrt(np.linalg.eigvalsh(cov[:2, :2]).max())),
                        sigma_deg=float(np.rad2deg(np.sqrt(cov[2, 2]))), tried=[(c.submap, c.reason) for c in tried],
                        near=near, extra=dict(getattr(self, "last_query", {}) or {})))
        return tried

    LoopClosureDetector.query = query
    return rec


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
    ap.add_argument("--noise", choices=sorted(NOISE), default="default", help="odometry-noise family (seed 0)")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="LoopClosureConfig overrides (numbers or enum values), e.g. long_loop_sigma_m=1.5")
    args = ap.parse_args()
    cfg = LaserRunConfig()
    slam = cfg.slam
    lc = dataclasses.replace(slam.loop_closure, attach=ClosureAttach(args.attach),
                             search_submap_reach=ReachSearch(args.reach), **loop_overrides(slam.loop_closure, args.set))
    front = slam.frontend
    if args.line_min_points:
        front = dataclasses.replace(front, table=dataclasses.replace(front.table, line_min_points=args.line_min_points))
    cfg = dataclasses.replace(cfg, slam=dataclasses.replace(slam, odometry=NOISE[args.noise](), loop_closure=lc,
                                                            frontend=front))
    log = read_carmen_log(LOGS / f"{args.log}-corrected.log.gz")
    queries = record_queries(log.poses_xyt)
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
    tag = (f"{args.log}_{args.attach}_{args.reach}" + (f"_lmp{args.line_min_points}" if args.line_min_points else "")
           + ("" if args.noise == "default" else f"_{args.noise}") + "".join(f"_{kv}" for kv in args.set))
    out = dict(tag=tag, ate=r.metrics["ate_rmse_m"], ate_inc=r.metrics["incremental_ate_rmse_m"], cpu=cpu,
               loop=r.loop_stats, cp=cp, closures=closures, queries=queries)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    with open(args.out_dir / f"{tag}.pkl", "wb") as f:
        pickle.dump(dict(out=out, poses=r.poses_xyt, inc=r.incremental_xyt, ref=r.reference_xyt, odo=r.odometry_xyt), f)
    print(tag, f"ATE {out['ate']:.3f} incremental {out['ate_inc']:.3f} accepted {r.loop_stats['accepted']} wrong "
          f"{cp['accepted_false']} taken back {cp['verification_true']} + {cp['verification_false']} cpu {cpu:.0f} s")


if __name__ == "__main__":
    main()
