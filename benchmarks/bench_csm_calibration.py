"""Is the CSM covariance honest with default settings, on every kind of reference? (simulated, seeded)

Run:  PYTHONPATH=$PWD python benchmarks/bench_csm_calibration.py [--n 60] [--baseline 4dad50f] [--seeds 1,2]
      [--json csm_calibration.json]   (prints the markdown table; writes benchmarks/results/<json>)

For each reference kind of ``frontends.sim.csm_pairs.reference_case`` and each seed, ``n`` simulated matches with
DEFAULT settings (``LookupTableConfig(resolution=case.resolution)``, ``MatcherConfig(window=case.window)``; no
sigma, temperature or covariance-scale knob) by three matchers in the same run:

- ``new``: this worktree's ``CorrelativeScanMatcher`` (self-calibrating);
- ``old``: ``frontends/csm.py`` at the ``--baseline`` commit (loaded from git), same tables and windows;
- ``naive``: exhaustive chamfer matching on the same grid (score ``-sum min(d_i, c)^2`` with ``d_i`` the
  distance-transform distance of each query point to the reference occupancy grid, ``c`` = 3 cells or 3 median
  point sigmas; best grid pose; no covariance).

NEES = ``e^T Sigma^-1 e`` (3 dof, ``e = log(pose^-1 truth)``, ``Sigma = result.covariance``). Tuned on: seed 1 of
``radar_scan``, ``laser_room``, ``laser_submap``, ``corridor`` (the rule's constants were chosen looking at those)
and seed 1 of ``radar_submap`` (the window widening); the 5-point line test (``LookupTableConfig.line_min_points``,
2026-12-18) and the flat-beyond-the-border test (``MatcherConfig.flat_evidence_ratio``, 2026-12-18 d) were chosen
on seed 1 of every kind; the member-term split (``MatcherConfig.separate_member_error``, 2026-12-18 e) after
comparing variants on seed 1 and on radar_submap 2 and 7, laser_submap 3, radar_corridor 3, radar_posts 11; the
geometric coupling (``MatcherConfig.geometric_coupling``, 2026-12-18 f) after diagnosing seeds 1, 2, 3, 7, 12 and
21-25 of every kind; the line-fit rescaling (2026-12-18 g) on the same seeds, then 31-45 run; the member split's
maximum-likelihood weighting (``MatcherConfig.weigh_member_fits``, opt-in, 2026-12-18 session 12) on seeds 1-25 of
the member kinds, with 31-45 counted as looked at; fresh seeds 61-70 were never looked at while choosing. Time per match (table build + match) is on a loaded 2-core machine; only the ratio
new/old of the same run means anything.
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import distance_transform_edt

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fgslam import se2  # noqa: E402
from frontends import csm as new_csm  # noqa: E402
from frontends.sim.csm_pairs import REFERENCE_KINDS, reference_case  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
# seed 1 of these kinds was looked at while choosing the rule's constants (session 4) and the window widening
# (2026-12-18: radar_submap seed 1); every other (kind, seed) is held out
# (2026-12-18 b: the 5-point line test; 2026-12-18 d: the flat-beyond-the-border test, on seed 1 of every kind)
# (2026-12-18 e: the member-term split, after comparing variants on these and seed 1)
# (2026-12-18 f: the geometric coupling of free to degenerate axes, after diagnosing seeds 1, 2, 3, 7, 12, 21-25 of
# every kind; seeds 31-35 were run only afterwards)
# (2026-12-18 g: rescaled tables stamped at the walls' line fits, after looking at the same seeds 1, 2, 3, 7, 12,
# 21-25 of every kind; seeds 31-45 were run only afterwards)
# (2026-12-18 session 12: the member split's maximum-likelihood fit weighting, opt-in ``weigh_member_fits``, after
# looking at seeds 1-25 of the member kinds; seeds 31-45 count as looked at from here on; fresh seeds 61-70 were run
# once, afterwards)
TUNED = ({(kind, 1) for kind in REFERENCE_KINDS} | {("radar_submap", 2), ("radar_submap", 7), ("laser_submap", 3),
                                                    ("radar_corridor", 3), ("radar_posts", 11)}
         | {(kind, s) for kind in REFERENCE_KINDS for s in (1, 2, 3, 7, 12, 21, 22, 23, 24, 25, *range(31, 46))})
SEEDS = (1, 2)


def load_old(commit: str):
    """``frontends/csm.py`` at ``commit`` as a module (the matcher before self-calibration)."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:frontends/csm.py"], check=True,
                         capture_output=True, text=True).stdout
    path = Path("/tmp") / f"fgslam_csm_{commit}.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(f"csm_{commit}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def naive_match(case) -> np.ndarray:
    """Exhaustive chamfer matching on the window grid (Cartographer angular step): the best grid pose."""
    res = case.resolution
    pts = case.query.points_xy
    ref = case.points_xy
    lo = ref.min(axis=0) - 1.0
    shape = (np.ceil((ref.max(axis=0) + 1.0 - lo) / res).astype(int) + 1)[::-1]
    occ = np.ones(shape, bool)
    idx = np.floor((ref - lo) / res).astype(int)
    occ[idx[:, 1], idx[:, 0]] = False
    # truncation: 3 cells, or 3 point sigmas for noisy (radar) references
    sig = 0.0 if case.cov_xy is None else float(np.median(np.sqrt(0.5 * np.trace(case.cov_xy, axis1=1, axis2=2))))
    trunc = 3.0 * max(res, sig)
    dist = np.minimum(distance_transform_edt(occ) * res, trunc)
    cost = np.pad(dist**2, 1, constant_values=trunc**2)
    step = new_csm.cartographer_angular_step(float(np.max(np.hypot(*pts.T))), res)
    wx, wy, wt = case.window
    kx = np.arange(-math.ceil(wx / res), math.ceil(wx / res) + 1) * res
    ky = np.arange(-math.ceil(wy / res), math.ceil(wy / res) + 1) * res
    best, best_pose = np.inf, None
    for a in np.arange(-math.ceil(wt / step), math.ceil(wt / step) + 1) * step:
        th = case.prior[2] + a
        rot = pts @ se2.rotation(th).T + case.prior[:2]
        gx = rot[None, None, :, 0] + kx[None, :, None]
        gy = rot[None, None, :, 1] + ky[:, None, None]
        ix = np.clip(np.floor((gx - lo[0]) / res).astype(int) + 1, 0, cost.shape[1] - 1)
        iy = np.clip(np.floor((gy - lo[1]) / res).astype(int) + 1, 0, cost.shape[0] - 1)
        c = cost[iy, ix].sum(axis=2)
        i = np.unravel_index(np.argmin(c), c.shape)
        if c[i] < best:
            best = c[i]
            best_pose = np.array([case.prior[0] + kx[i[1]], case.prior[1] + ky[i[0]], th])
    return best_pose


OPT_IN: dict = {}  # --opt-in: MatcherConfig(max_window_doublings=2, average_members=True) for the new matcher
OLD_SET: dict = {}  # --old-set: the "old" matcher is this worktree's with these MatcherConfig fields
NEW_SET: dict = {}  # --new-set: the new matcher's MatcherConfig fields (an opt-in measured against the defaults)
NAIVE = [True]  # --no-naive: skip the exhaustive chamfer matcher (the slowest of the three)
OLD = [True]  # --no-old: the "old" rows are the new matcher's (for kinds a change cannot reach; halves the run)


def run_matcher(mod, case, old: bool = False):
    t0 = time.perf_counter()
    # a baseline from before member_ids existed (4dad50f) is built without them
    members = (case.member_ids,) if "member_ids" in inspect.signature(mod.LookupTable.from_points).parameters else ()
    table = mod.LookupTable.from_points(case.points_xy, mod.LookupTableConfig(resolution=case.resolution),
                                        case.cov_xy, *members)
    extra = OLD_SET if old else ({**OPT_IN, **NEW_SET} if mod is new_csm else {})
    r = mod.CorrelativeScanMatcher(mod.MatcherConfig(window=mod.SearchWindow(*case.window), **extra)).match(
        case.query, table, case.prior)
    return r, time.perf_counter() - t0


def evaluate(kind: str, seed: int, n: int, old) -> dict:
    rng = np.random.default_rng(seed)
    rows = {"new": [], "old": [], "naive": []}
    for _ in range(n):
        case = reference_case(kind, rng)
        for name, mod in (("new", new_csm), ("old", new_csm if OLD_SET else old)):
            if name == "old" and not OLD[0]:
                rows["old"].append(rows["new"][-1])
                continue
            r, dt = run_matcher(mod, case, name == "old")
            e = se2.log(se2.between(r.pose, case.truth))
            rows[name].append((float(e @ np.linalg.solve(r.covariance, e)), float(np.hypot(e[0], e[1])),
                               float(abs(e[1])), bool(r.degenerate.any()),
                               bool(case.degenerate_axis >= 0 and r.degenerate[case.degenerate_axis]), dt,
                               float(3 - int(np.count_nonzero(r.degenerate)))))
        t0 = time.perf_counter()
        pose = naive_match(case) if NAIVE[0] else np.full(3, np.nan)
        e = se2.log(se2.between(pose, case.truth))
        rows["naive"].append((math.nan, float(np.hypot(e[0], e[1])), float(abs(e[1])), False, False,
                              time.perf_counter() - t0, 3.0))
    out = {"kind": kind, "seed": seed, "n": n, "tuned": (kind, seed) in TUNED}
    for name, vals in rows.items():
        a = np.array(vals, dtype=float)
        # a flagged axis carries the 10 m / 1 rad "no information" sigma and adds ~0 to the NEES, so a calibrated
        # match's NEES is chi-square with as many dof as it has free axes: 3 / free times it is comparable with
        # the 3-dof target (reported next to the 3-dof NEES, which stays the goal's statistic)
        per_free = 3.0 * a[:, 0] / np.maximum(a[:, 6], 1.0)
        out[name] = {
            "nees": a[:, 0].tolist(), "free_axes": a[:, 6].tolist(),
            "nees3_per_free_mean": float(np.mean(per_free)), "nees3_per_free_p95": float(np.percentile(per_free, 95)),
            "nees_mean": float(np.mean(a[:, 0])), "nees_median": float(np.median(a[:, 0])),
            "nees_p95": float(np.percentile(a[:, 0], 95)), "err_median_m": float(np.median(a[:, 1])),
            "err_y_median_m": float(np.median(a[:, 2])), "flagged": float(np.mean(a[:, 3])),
            "flagged_true_axis": float(np.mean(a[:, 4])), "time_s": float(np.mean(a[:, 5])),
        }
    return out


def table_md(results: list[dict]) -> str:
    lines = [
        "| kind | seed | set | n | NEES mean new (old) | NEES median new (old) | NEES p95 new (old) | "
        "median trans. err new / old / naive (m) | flagged new (old) | time new/old |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        nw, od, nv = r["new"], r["old"], r["naive"]
        degenerate_kind = r["kind"] in ("corridor", "radar_corridor")
        flag = (f"{nw['flagged_true_axis']:.0%} ({od['flagged_true_axis']:.0%}) along-track" if degenerate_kind
                else f"{nw['flagged']:.0%} ({od['flagged']:.0%})")
        key = "err_y_median_m" if degenerate_kind else "err_median_m"
        err = ("across " if degenerate_kind else "") + " / ".join(f"{x[key]:.3f}" for x in (nw, od, nv))
        lines.append(
            f"| {r['kind']} | {r['seed']} | {'tuned-on' if r['tuned'] else 'held-out'} | {r['n']} | "
            f"{nw['nees_mean']:.2f} ({od['nees_mean']:.1f}) | {nw['nees_median']:.2f} ({od['nees_median']:.1f}) | "
            f"{nw['nees_p95']:.1f} ({od['nees_p95']:.0f}) | {err} | {flag} | {nw['time_s'] / od['time_s']:.2f} |")
    return "\n".join(lines)


def in_range(mean: float, p95: float) -> bool:
    """Issue 15's goal for one cell: NEES mean in [2, 4.5] and p95 below 12."""
    return 2.0 <= mean <= 4.5 and p95 < 12.0


def summary_md(results: list[dict]) -> str:
    """Per kind: cells in range, looked-at (``TUNED``) and held-out apart, new (old), on the issue's 3-dof NEES and
    on the NEES per free axis times 3; and the pooled means of both statistics."""
    lines = ["| kind | set | cells | in range, 3-dof NEES new (old) | in range, 3 x NEES per free axis new (old) | "
             "pooled NEES mean / p95 new (old) | pooled 3 x per free axis mean / p95 new (old) | free axes mean |",
             "|---|---|---|---|---|---|---|---|"]
    for kind in dict.fromkeys(r["kind"] for r in results):
        for tuned in (True, False):
            cells = [r for r in results if r["kind"] == kind and r["tuned"] == tuned]
            if not cells:
                continue
            cnt, pooled = {}, {}
            for name in ("new", "old"):
                raw = sum(in_range(c[name]["nees_mean"], c[name]["nees_p95"]) for c in cells)
                per = sum(in_range(c[name]["nees3_per_free_mean"], c[name]["nees3_per_free_p95"]) for c in cells)
                a = np.concatenate([c[name]["nees"] for c in cells])
                f = np.concatenate([c[name]["free_axes"] for c in cells])
                b = 3.0 * a / np.maximum(f, 1.0)
                cnt[name] = (raw, per)
                pooled[name] = (a.mean(), np.percentile(a, 95), b.mean(), np.percentile(b, 95), f.mean())
            nw, od = pooled["new"], pooled["old"]
            lines.append(
                f"| {kind} | {'looked-at' if tuned else 'held-out'} | {len(cells)} | {cnt['new'][0]} ({cnt['old'][0]}) | "
                f"{cnt['new'][1]} ({cnt['old'][1]}) | {nw[0]:.2f} / {nw[1]:.1f} ({od[0]:.2f} / {od[1]:.1f}) | "
                f"{nw[2]:.2f} / {nw[3]:.1f} ({od[2]:.2f} / {od[3]:.1f}) | {nw[4]:.2f} |")
    return "\n".join(lines)


def edge_nees(out_dir: str, log_dir: str) -> str:
    """NEES of a tunnel run's CSM match edges (``out_dir/graph.g2o``) against the simulator's truth
    (``log_dir/groundtruth.tum``, row = vertex id). Odometry edges are those with the most common (I22, I33) (their
    fixed lateral / heading sigmas); NEES = ``e^T I e``, ``e = log(z^-1 between(truth_i, truth_j))``, with the
    pipeline's covariance scale inside ``I``."""
    gt = np.loadtxt(Path(log_dir) / "groundtruth.tum")
    truth = np.stack([gt[:, 1], gt[:, 2], 2 * np.arctan2(gt[:, 6], gt[:, 7])], axis=1)
    groups: dict = {}
    for line in (Path(out_dir) / "graph.g2o").read_text().splitlines():
        if not line.startswith("EDGE_SE2"):
            continue
        v = line.split()
        i, j = int(v[1]), int(v[2])
        z, c = np.array(v[3:6], float), np.array(v[6:12], float)
        info = np.array([[c[0], c[1], c[2]], [c[1], c[3], c[4]], [c[2], c[4], c[5]]])
        e = se2.log(se2.between(z, se2.between(truth[i], truth[j])))
        groups.setdefault((round(c[3], 3), round(c[5], 3)), []).append(float(e @ info @ e))
    odometry = groups.pop(max(groups, key=lambda k: len(groups[k])))
    match = np.array([x for g in groups.values() for x in g])
    return (f"match edges n {len(match)} NEES mean {match.mean():.2f} median {np.median(match):.2f} "
            f"p95 {np.percentile(match, 95):.1f}; odometry edges n {len(odometry)} NEES mean {np.mean(odometry):.2f}")


def covariance_terms(kind: str, seed: int, n: int) -> str:
    """Which term of the new matcher's covariance dominates (default settings): median per-axis sigmas of the
    surface (incl. grid quantisation), the sandwich excess ``S`` and the member jitter ``J`` on the matches with no
    axis flagged, against the RMS of their actual error (table axes), the median variance factor ``k`` (measured
    at the best grid pose, also where the table was not rescaled) and the NEES without ``S`` and ``J``."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n):
        case = reference_case(kind, rng)
        r, _ = run_matcher(new_csm, case)
        table = new_csm.LookupTable.from_points(case.points_xy, new_csm.LookupTableConfig(resolution=case.resolution),
                                                case.cov_xy, case.member_ids)
        use = case.query.weights > 0
        k = new_csm._calibration(table, case.query.points_xy[use], case.query.weights[use], r.best_pose)[0]
        e = case.truth - r.pose
        e[2] = se2.wrap(e[2])
        jit = np.zeros((3, 3))
        if case.member_ids is not None:
            move = np.array([[1.0, 0.0, -r.pose[1]], [0.0, 1.0, r.pose[0]], [0.0, 0.0, 1.0]])
            member = table.member_pose_cov()
            split = table.member_split()  # the term the default matcher adds (separate_member_error)
            if split is not None:
                member = split[0] / new_csm._members_averaged(table, split[0], r.variance_factor) + split[1]
            jit = move @ member @ move.T
        rows.append((r, k, e, jit))
    free = [x for x in rows if not x[0].degenerate.any()]
    line = (f"{kind} seed {seed} n {n}: flagged {1 - len(free) / n:.0%}, k median "
            f"{np.median([x[1] for x in rows]):.2f}")
    if not free:
        return line
    sd = lambda m: np.sqrt(np.maximum(np.diag(m), 0.0))  # noqa: E731
    surf = [x[0].covariance_table - x[3] - x[0].spread_excess for x in free]
    med = lambda ms: " ".join(f"{v:.4f}" for v in np.median([sd(m) for m in ms], axis=0))  # noqa: E731
    rms = np.sqrt(np.mean([x[2] ** 2 for x in free], axis=0))
    full = [x[2] @ np.linalg.solve(x[0].covariance_table, x[2]) for x in free]
    bare = [x[2] @ np.linalg.solve(m, x[2]) for x, m in zip(free, surf)]
    return (line + f"; unflagged {len(free)}: surf sigma {med(surf)} | S {med([x[0].spread_excess for x in free])} | "
            f"J {med([x[3] for x in free])} | error RMS {' '.join(f'{v:.4f}' for v in rms)} | NEES full "
            f"{np.mean(full):.2f} surf-only {np.mean(bare):.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=60, help="matches per kind and seed")
    ap.add_argument("--baseline", default="4dad50f", help="git commit of the old matcher")
    ap.add_argument("--kinds", default=",".join(REFERENCE_KINDS))
    ap.add_argument("--seeds", default=",".join(map(str, SEEDS)), help="comma-separated generator seeds")
    ap.add_argument("--json", default="csm_calibration.json", help="output file name in benchmarks/results")
    ap.add_argument("--summary", metavar="JSON", nargs="+",
                    help="only print the per-kind summary of earlier runs' json files (benchmarks/results names)")
    ap.add_argument("--edges", nargs=2, metavar=("OUT_DIR", "LOG_DIR"),
                    help="only print the NEES of a tunnel run's match edges against the simulator's truth")
    ap.add_argument("--terms", action="store_true",
                    help="only print which covariance term dominates per kind and seed (new matcher)")
    ap.add_argument("--old-set", nargs="+", metavar="FIELD=VALUE",
                    help="the old matcher is this worktree's with these MatcherConfig fields (true/false/number), "
                         "instead of --baseline's")
    ap.add_argument("--new-set", nargs="+", metavar="FIELD=VALUE",
                    help="the new matcher with these MatcherConfig fields (true/false/number)")
    ap.add_argument("--no-naive", action="store_true", help="skip the naive exhaustive chamfer matcher")
    ap.add_argument("--no-old", action="store_true",
                    help="do not run the old matcher: its rows are the new one's (kinds the change cannot reach)")
    ap.add_argument("--opt-in", action="store_true",
                    help="new matcher with window widening (2 doublings) and member averaging (off by default)")
    args = ap.parse_args()
    if args.opt_in:
        OPT_IN.update(max_window_doublings=2, average_members=True)
    for target, items in ((OLD_SET, args.old_set), (NEW_SET, args.new_set)):
        for item in items or ():
            field, value = item.split("=", 1)
            target[field] = {"true": True, "false": False}.get(value.lower()) if value.lower() in ("true", "false") \
                else float(value)
    NAIVE[0] = not args.no_naive
    OLD[0] = not args.no_old
    if args.summary:
        print(summary_md([r for f in args.summary for r in json.loads((RESULTS / f).read_text())]))
        return 0
    if args.edges:
        print(edge_nees(*args.edges))
        return 0
    if args.terms:
        for kind in args.kinds.split(","):
            for seed in map(int, args.seeds.split(",")):
                print(covariance_terms(kind, seed, args.n), flush=True)
        return 0
    old = None if OLD_SET or args.no_old else load_old(args.baseline)
    results = []
    for kind in args.kinds.split(","):
        for seed in map(int, args.seeds.split(",")):
            r = evaluate(kind, seed, args.n, old)
            results.append(r)
            print(f"{kind:15s} seed {seed} NEES new {r['new']['nees_mean']:.2f}/{r['new']['nees_p95']:.1f} "
                  f"old {r['old']['nees_mean']:.1f}/{r['old']['nees_p95']:.0f} err new {r['new']['err_median_m']:.3f} "
                  f"naive {r['naive']['err_median_m']:.3f} time new/old {r['new']['time_s'] / r['old']['time_s']:.2f}",
                  flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / args.json).write_text(json.dumps(results, indent=1))
    print(table_md(results))
    print()
    print(summary_md(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
