"""Correlative scan matcher benchmark: matches/s, exhaustive vs branch and bound, profile and NEES histogram.

Run:  python benchmarks/bench_csm.py [--quick]   (writes benchmarks/results/csm_bench.json, csm_nees.png/.json)

Scene (simulated, seed 7): a 400-point radar submap (10 ARS408-like scans of 40 points with 10% clutter, their
sensor covariances) at 2 cm cells and a 40-point radar scan. Small window +-0.3 m x +-0.3 m x +-3 deg at 0.1 deg;
wide loop-closure window +-3 m x +-3 m x +-20 deg at 0.1 deg, where exhaustive search is timed on a subset of
angles and scaled to the full window (stated in the output).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import pstats
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fgslam import se2  # noqa: E402
from frontends.csm import (  # noqa: E402
    CorrelativeScanMatcher,
    LookupTableConfig,
    MatcherConfig,
    SearchMethod,
    SearchWindow,
)
from frontends.sensor import RadarSensorModel  # noqa: E402
from frontends.sim.csm_pairs import radar_observe, random_scatterers  # noqa: E402
from frontends.submap import Submap, SubmapConfig  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
STEP = math.radians(0.1)


def build_scene(seed: int = 7):
    rng = np.random.default_rng(seed)
    sensor = RadarSensorModel()
    landmarks = random_scatterers(rng, 150, 25.0)
    poses = np.array([[0.25 * k, 0.0, 0.002 * k] for k in range(11)])
    sub = Submap(poses[0], SubmapConfig(max_scans=10, table=LookupTableConfig(resolution=0.02)))
    for k in range(10):
        sub.insert(radar_observe(landmarks, poses[k], sensor, rng, 36, 0.1)[0], poses[k])
    query = radar_observe(landmarks, poses[10], sensor, rng, 36, 0.1)[0]
    truth = se2.between(poses[0], poses[10])
    return sub, query, truth


def time_match(matcher, scan, table, prior, window, method, repeat):
    matcher.match(scan, table, prior, window=window, method=method)  # warm the pyramid cache
    t0 = time.perf_counter()
    for _ in range(repeat):
        r = matcher.match(scan, table, prior, window=window, method=method)
    return (time.perf_counter() - t0) / repeat, r


def profile(matcher, scan, table, prior, window, repeat=5) -> str:
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(repeat):
        matcher.match(scan, table, prior, window=window, method=SearchMethod.BRANCH_AND_BOUND)
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(8)
    return out.getvalue()


def nees_histogram(n: int) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_csm_calibration import simulate_nees

    nees, n_deg = simulate_nees(n, seed=99)
    edges = np.array([0, 0.5, 1, 2, 3, 4, 6, 8, 12, 16, 25, np.inf])
    counts, _ = np.histogram(nees, edges)
    from scipy.stats import chi2

    expected = np.diff(chi2.cdf(edges, 3)) * n
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.hist(np.minimum(nees, 30), bins=60, density=True, alpha=0.6, label=f"NEES, {n} simulated matches")
        x = np.linspace(0.01, 30, 300)
        ax.plot(x, chi2.pdf(x, 3), "k-", label="chi2(3)")
        ax.set_xlabel("NEES (3 dof), clipped at 30")
        ax.legend()
        fig.tight_layout()
        fig.savefig(RESULTS / "csm_nees.png", dpi=120)
        plt.close(fig)
    except ImportError:
        pass
    return {
        "simulated": True,
        "seed": 99,
        "n": n,
        "mean": float(nees.mean()),
        "median": float(np.median(nees)),
        "p95": float(np.percentile(nees, 95)),
        "p99": float(np.percentile(nees, 99)),
        "frac_above_chi2_95": float(np.mean(nees > chi2.ppf(0.95, 3))),
        "n_degenerate": int(n_deg),
        "bins": edges.tolist()[:-1] + ["inf"],
        "counts": counts.tolist(),
        "expected_chi2_3": np.round(expected, 1).tolist(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and NEES samples")
    args = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    sub, query, truth = build_scene()
    t0 = time.perf_counter()
    table = sub.table
    t_table = time.perf_counter() - t0
    prior = truth + np.array([0.08, -0.06, math.radians(1.0)])
    matcher = CorrelativeScanMatcher(MatcherConfig(angular_step=STEP))
    out: dict = {"simulated": True, "seed": 7, "n_submap_points": int(table.n_points), "n_scan_points": len(query),
                 "resolution": table.resolution, "table_cells": list(table.shape), "table_build_s": t_table,
                 "angular_step_deg": 0.1}
    rep = 3 if args.quick else 10
    small = SearchWindow(0.3, 0.3, math.radians(3.0))
    t0 = time.perf_counter()
    matcher.match(query, table, prior, window=small)
    out["first_match_with_pyramid_build_s"] = time.perf_counter() - t0
    te, re_ = time_match(matcher, query, table, prior, small, SearchMethod.EXHAUSTIVE, rep)
    tb, rb = time_match(matcher, query, table, prior, small, SearchMethod.BRANCH_AND_BOUND, rep * 5)
    out["small"] = {"window": "+-0.3 m, +-0.3 m, +-3 deg", "n_window": rb.n_window,
                    "exhaustive_s": te, "bnb_s": tb, "exhaustive_per_s": 1 / te, "bnb_per_s": 1 / tb,
                    "ratio": te / tb, "bnb_evaluated": rb.evaluated, "same_best": bool(np.allclose(re_.best_pose,
                                                                                                   rb.best_pose)),
                    "error_m": float(np.hypot(*se2.between(rb.pose, truth)[:2]))}
    wide = SearchWindow(3.0, 3.0, math.radians(20.0))
    wide_prior = truth + np.array([1.7, -1.1, math.radians(12.0)])
    tb_w, rb_w = time_match(matcher, query, table, wide_prior, wide, SearchMethod.BRANCH_AND_BOUND, rep)
    # Exhaustive over the full wide window: 401 angles x 301^2 offsets; time 21 angles (+-1 deg) and scale.
    sub_win = SearchWindow(3.0, 3.0, math.radians(1.0))
    te_sub, _ = time_match(matcher, query, table, wide_prior, sub_win, SearchMethod.EXHAUSTIVE, 1)
    n_ang_full, n_ang_sub = 2 * round(20 / 0.1) + 1, 2 * round(1 / 0.1) + 1
    te_w = te_sub * n_ang_full / n_ang_sub
    out["wide"] = {"window": "+-3 m, +-3 m, +-20 deg", "n_window": rb_w.n_window, "bnb_s": tb_w,
                   "bnb_per_s": 1 / tb_w, "exhaustive_s_estimated": te_w,
                   "exhaustive_note": f"timed on {n_ang_sub} of {n_ang_full} angles and scaled linearly",
                   "ratio": te_w / tb_w, "bnb_evaluated": rb_w.evaluated,
                   "error_m": float(np.hypot(*se2.between(rb_w.pose, truth)[:2]))}
    out["profile_small"] = profile(matcher, query, table, prior, small)
    out["profile_wide"] = profile(matcher, query, table, wide_prior, wide, repeat=2)
    out["nees"] = nees_histogram(300 if args.quick else 1000)
    (RESULTS / "csm_bench.json").write_text(json.dumps(out, indent=2))
    for key in ("small", "wide"):
        print(key, json.dumps(out[key], indent=1))
    print("table build s", t_table, "first match (pyramid) s", out["first_match_with_pyramid_build_s"])
    print(out["profile_small"])
    print(out["profile_wide"])
    print("NEES", {k: v for k, v in out["nees"].items() if k not in ("bins", "counts", "expected_chi2_3")})
    print("NEES histogram", list(zip(out["nees"]["bins"], out["nees"]["counts"], out["nees"]["expected_chi2_3"])))


if __name__ == "__main__":
    main()
