"""Diagnosis (issue 14): which path feeds the estimated encoder scale back into the scan-to-submap matches?

Two paths carry the graph's estimate into a match: the *prediction* (the search window's centre, the last keyframe
composed with the scaled odometry, expressed in the anchor frame) and the *submap geometry* (its keyframes placed
at their current estimates). Ground-truth oracles, one per path (diagnosis only; labels and truth never reach the
pipeline otherwise):

- ``--oracle-prediction``: the search is centred on the true relative pose anchor -> scan;
- ``--oracle-submap``: the submap's keyframes are placed at the anchor's estimate composed with their true
  relative poses (exact geometry, no scale compression);
- ``--sensitivity D``: every reference match is repeated with the prediction moved by +-D m along the anchor
  frame's x and the slope d(match x)/d(prediction x) is averaged over the non-degenerate matches (0 = the match
  ignores the prediction; 1 = it returns the prediction).

  PYTHONPATH=$PWD python benchmarks/diag_scale_feedback.py --run default:0 --length 200 --oracle-submap

All results are simulated (frontends/sim/tunnel.py); each printed row names family and seed.
"""

from __future__ import annotations

import argparse
import json

from dataclasses import replace

import numpy as np

import fgslam.slam.tunnel as tunnel_mod
from fgslam import se2
from fgslam.slam.local_map import SubmapChain

import bench_tunnel_drift as bench


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="family:seed")
    ap.add_argument("--length", type=float, default=200.0)
    ap.add_argument("--variant", default="after")
    ap.add_argument("--oracle-prediction", action="store_true")
    ap.add_argument("--oracle-submap", action="store_true")
    ap.add_argument("--exact-encoder", choices=["", "pinned", "free"], default="",
                    help="the encoder without its scale error, its scale variable pinned at 1 or left free")
    ap.add_argument("--sensitivity", type=float, default=0.0)
    ap.add_argument("--oracle", default="", help="classes given weight 0 (bench_tunnel_drift --oracle)")
    ap.add_argument("--table-res", type=float, default=0.0, help="submap lookup-table resolution (m; 0: default)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    family, seed = a.run.split(":")
    seed = int(seed)
    sim_cfg = (bench.default_config(seed=seed, length=a.length) if family == "default"
               else bench.family_config(family, seed, length=a.length))
    gt = bench.simulate_tunnel(sim_cfg).log.groundtruth.poses_xyt
    stamps_holder = {}
    slopes = []
    orig_match = tunnel_mod.match_scan_to_submap
    orig_finish = SubmapChain.finish
    orig_init = tunnel_mod.TunnelRadarSlam.__init__

    def init(self, *args, **kw):
        orig_init(self, *args, **kw)
        stamps_holder["slam"] = self

    def scan_index(scan) -> int:
        st = np.asarray(stamps_holder["slam"]._stamps[:])
        return int(np.argmin(np.abs(st - scan.stamp)))

    def match(scan, sm, pred, matcher, window=None):
        k = scan_index(scan)
        if a.oracle_prediction:
            pred = se2.compose(sm.anchor_pose, se2.between(gt[sm.anchor_index], gt[k]))
        res = orig_match(scan, sm, pred, matcher, window)
        if a.sensitivity > 0 and not res.degenerate[0]:
            u = np.array([a.sensitivity, 0.0, 0.0])
            rel = se2.between(sm.anchor_pose, pred)
            hi = matcher.match(scan, sm.table, rel + u).pose[0]
            lo = matcher.match(scan, sm.table, rel - u).pose[0]
            slopes.append((hi - lo) / (2 * a.sensitivity))
        return res

    def finish(self, pose_of):
        if a.oracle_submap and self.building:
            anchor = self.building[0][0]
            base = pose_of(anchor)
            return orig_finish(self, lambda key: se2.compose(base, se2.between(gt[anchor], gt[key])))
        return orig_finish(self, pose_of)

    if a.table_res > 0:
        plain = bench.variant_config

        def with_res(name):
            cfg, dop = plain(name)
            sub = cfg.matching.submap
            sub = replace(sub, table=replace(sub.table, resolution=a.table_res))
            return replace(cfg, matching=replace(cfg.matching, submap=sub)), dop

        bench.variant_config = with_res
    tunnel_mod.match_scan_to_submap = match
    SubmapChain.finish = finish
    tunnel_mod.TunnelRadarSlam.__init__ = init
    r = bench.one_run(family, seed, a.length, a.variant, a.oracle, oracle_scale=bool(a.exact_encoder),
                      pin_scale=a.exact_encoder == "pinned")
    r.update(table_res=a.table_res, oracle_prediction=a.oracle_prediction, oracle_submap=a.oracle_submap, exact_encoder=a.exact_encoder)
    if slopes:
        s = np.array(slopes)
        r["prior_slope"] = {"n": int(len(s)), "mean": float(s.mean()), "median": float(np.median(s))}
    f = r["factors"]
    print(f"{family} {seed} {a.length:.0f} m {a.variant} pred-oracle {a.oracle_prediction} submap-oracle "
          f"{a.oracle_submap} exact-encoder {a.exact_encoder or '-'} oracle {a.oracle or '-'} res {a.table_res or '-'}: Error_X {r['error_x']:.3f} m ({r['error_x_pct']:.2f} %) factor bias "
          f"{f['slope_pct']:+.2f} % (n {f['n']}) scale {r['scale']:.4f} / true {r['true_scale']:.4f}"
          + (f" prior slope mean {r['prior_slope']['mean']:.3f} median {r['prior_slope']['median']:.3f} "
             f"(n {r['prior_slope']['n']})" if slopes else ""), flush=True)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(r, fh, indent=1)


if __name__ == "__main__":
    main()
