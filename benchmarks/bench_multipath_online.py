"""Benchmark: the multipath revision online (one pass, each keyframe classified against the map so far) against
the offline revision loop (the paper's method), on the same simulated logs.

    PYTHONPATH=$PWD python benchmarks/bench_multipath_online.py --seeds 0 1 2 --shuttle-seed 0 \
        --out benchmarks/results/multipath_online.json

Logs: simulated straight tunnels (50 m, seeds ``--seeds``) and the simulated shuttle (50 m, ``--shuttle-seed``).
Rows: plain CSM (no revision), offline STMR-CSM (``fgslam.slam.multipath.run_revised``), online STMR-CSM
(``run_online``, default window). Metrics: Error_X / RMSE_Y / RMSE_θ against the simulator's ground truth, and the
classification against labels.csv: a detection is *flagged* when its class is not ``true`` (precision = share of
flagged that are labelled false, recall = share of labelled-false that are flagged), and *w_false* = the share of
the matcher's total weight that sits on labelled-false detections (no revision: the false share itself). No
threshold was tuned here: the classifier runs with its defaults (tuned upstream on other seeds, see
frontends/multipath.py). Timings: shared, loaded machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from fgslam.drivers.tunnel import radar_metrics, run_log
from fgslam.slam.multipath import Frontend, MultipathRunConfig, OnlineMultipathConfig, run_online, run_revised
from fgslam.slam.tunnel import TunnelSlamConfig
from frontends.sim.tunnel import default_config, simulate_tunnel


def _classification(labels: np.ndarray, classes: np.ndarray, weights: np.ndarray) -> dict:
    false = labels != "true"
    flagged = classes != "true"
    tp = int(np.sum(flagged & false))
    return {"precision": tp / max(int(flagged.sum()), 1), "recall": tp / max(int(false.sum()), 1),
            "w_false": float(weights[false].sum() / max(weights.sum(), 1e-12))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    ap.add_argument("--shuttle-seed", type=int, nargs="*", default=[0])
    ap.add_argument("--length", type=float, default=50.0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    logs = [("straight", s) for s in args.seeds] + [("shuttle", s) for s in args.shuttle_seed]
    rows = []
    for variant, seed in logs:
        sim = simulate_tunnel(default_config(seed=seed, variant=variant, length=args.length))
        log, labels = sim.log, np.asarray(sim.labels.klass)
        direction = log.rail.direction if log.rail is not None else 0.0

        def record(name, traj, classes, weights, seconds, passes):
            m = radar_metrics(traj, log.groundtruth, direction)
            row = {"log": f"{variant} seed {seed}", "name": name, "passes": passes, "seconds": seconds,
                   **{k: m[k] for k in ("error_x", "rmse_y", "rmse_theta", "ate")},
                   **_classification(labels, np.asarray(classes, dtype=object), np.asarray(weights, float))}
            rows.append(row)
            print(f"{row['log']:18s} {name:14s} ErrX {row['error_x']:.3f} RMSE_Y {row['rmse_y']:.4f} "
                  f"RMSE_th {row['rmse_theta']:.4f} prec {row['precision']:.3f} rec {row['recall']:.3f} "
                  f"w_false {row['w_false']:.3f} ({seconds:.0f} s, {passes} pass(es))", flush=True)

        t0 = time.perf_counter()
        base = run_log(log, TunnelSlamConfig())
        record("csm", base.trajectory, base.classes, base.weights, time.perf_counter() - t0, 1)
        t0 = time.perf_counter()
        off = run_revised(log, Frontend.STMR_CSM, MultipathRunConfig())
        record("stmr offline", off.final.trajectory, off.classification.class_strings(), off.classification.weight,
               time.perf_counter() - t0, off.passes)
        t0 = time.perf_counter()
        on = run_online(log, OnlineMultipathConfig())
        record("stmr online", on.trajectory, on.classes, on.weights, time.perf_counter() - t0, 1)
    if args.out:
        Path(args.out).write_text(json.dumps({"simulated": True, "length_m": args.length, "rows": rows}, indent=1)
                                  + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
