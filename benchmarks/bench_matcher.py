"""Benchmark: every correlative match of a tunnel replay (``frontends/csm.py``: table builds, searches,
self-calibration, covariance), this checkout against a baseline checkout, on the same recorded inputs in one
process.

    PYTHONPATH=$PWD python benchmarks/bench_matcher.py --base /tmp/speed3/base --log /tmp/fast2/t50

``--base DIR``: a checkout of the baseline (``git archive main | tar -x -C DIR``). The log (a simulated tunnel
log directory) is replayed once by this checkout's ``TunnelRadarSlam`` while recording the arguments of every
``CorrelativeScanMatcher.match`` (matcher config, scan, prior, window, method) and of the tables they use
(reference points, covariances, members, table config) with their results. Then each tree's own ``csm`` module
(the baseline's loaded from its file under another name) rebuilds the tables (``LookupTable.from_points``) and
runs every match again, alternating, ``--repeats`` times (minimum CPU time, ``time.process_time``); every result
field must equal the recorded one (bit for bit). Lazily cached per-table work (the local structure, the members'
pose covariance, rescaled tables) is paid inside the matches, as in a replay. Timings on a shared machine: read
the ratios.

``--functions``: also the inclusive CPU of the matcher's inner functions over all matches (``time.process_time``
wrappers installed on both modules; functions one tree lacks show as "-"), minimum over the same repeats.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import functools
import importlib.util
import pstats
import sys
import time
from pathlib import Path

import numpy as np

import frontends.csm as csm
from fgslam.io.radarlog import read_radar_log
from fgslam.slam import tunnel


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _record(log) -> tuple[dict, list]:
    """Replay the log; return the tables ``{id: (points, config, cov, members)}`` and the matches."""
    tables, matches = {}, []
    match0 = csm.CorrelativeScanMatcher.match

    def rec(self, scan, table, prior_pose, window=None, method=None):
        out = match0(self, scan, table, prior_pose, window, method)
        key = id(table)
        if key not in tables:
            tables[key] = (table, (table.points_xy, table.config, table.source_cov_xy, table.member_ids))
        matches.append((self.config, scan, key, np.array(prior_pose, dtype=float), window, method, out))
        return out

    csm.CorrelativeScanMatcher.match = rec
    try:
        tunnel.replay_log(log, tunnel.TunnelSlamConfig())
    finally:
        csm.CorrelativeScanMatcher.match = match0
    return {k: v[1] for k, v in tables.items()}, matches


def _convert(mod, obj):
    """A config/window/method of this checkout as ``mod``'s own class (the baseline compares enums by identity)."""
    if obj is None:
        return None
    if isinstance(obj, csm.SearchMethod):
        return mod.SearchMethod(obj.value)
    cls = getattr(mod, type(obj).__name__)
    return cls(**{f.name: _convert(mod, getattr(obj, f.name)) if isinstance(getattr(obj, f.name), (
        csm.SearchWindow, csm.SearchMethod)) else getattr(obj, f.name) for f in dataclasses.fields(obj)})


RTOL = 0.0  # --rtol: float fields may differ by this relative amount (0: bit for bit)


def _same(a, b) -> bool:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "method":
            if x.value != y.value:
                return False
        elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (np.array_equal(x, y) or (RTOL > 0 and np.shape(x) == np.shape(y) and np.asarray(x).dtype.kind == "f"
                                             and np.allclose(x, y, rtol=RTOL, atol=RTOL * np.abs(y).max(),
                                                             equal_nan=True))):
                return False
        elif not (x == y or (isinstance(x, float) and np.isnan(x) and np.isnan(y))
                  or (RTOL > 0 and isinstance(x, float) and abs(x - y) <= RTOL * abs(y))):
            return False
    return True


def _runner(mod, tables, matches):
    configs = {}
    prepared = []
    for cfg, scan, key, prior, window, method, out in matches:
        if id(cfg) not in configs:
            configs[id(cfg)] = mod.CorrelativeScanMatcher(_convert(mod, cfg))
        prepared.append((configs[id(cfg)], scan, key, prior, _convert(mod, window), _convert(mod, method), out))
    table_args = {k: (p, _convert(mod, c), cov, ids) for k, (p, c, cov, ids) in tables.items()}

    def run():
        t0 = time.process_time()
        built = {k: mod.LookupTable.from_points(*a) for k, a in table_args.items()}
        t1 = time.process_time()
        results = [m.match(scan, built[key], prior, window=win, method=meth)
                   for m, scan, key, prior, win, meth, _ in prepared]
        t2 = time.process_time()
        if not all(_same(r, p[-1]) for r, p in zip(results, prepared)):
            raise AssertionError(f"{mod.__name__}: match results differ from the recorded ones")
        return t1 - t0, t2 - t1
    return run


_FUNCTIONS = ["_calibration", "_refine", "_bilinear_scores", "_search", "_exhaustive", "_local_structure",
              "_member_pose_cov", "_variance_factor", "_point_terms", "_residual_terms", "_point_information",
              "_point_gradient", "_line_residuals", "_patch_labels", "_geometric_degeneracy", "_nearest",
              "_clip_eigenvalues", "_assemble"]


def _wrap_functions(mod, acc: dict) -> None:
    """Accumulate the inclusive CPU seconds of ``mod``'s inner functions in ``acc[name]``."""
    def wrap(owner, name):
        if not hasattr(owner, name):
            return
        f = getattr(owner, name)

        @functools.wraps(f)
        def timed(*a, **k):
            t = time.process_time()
            try:
                return f(*a, **k)
            finally:
                acc[name] = acc.get(name, 0.0) + time.process_time() - t
        setattr(owner, name, timed)

    for name in _FUNCTIONS:
        wrap(mod, name)
    for name in ("match", "_prepare", "_result"):
        wrap(mod.CorrelativeScanMatcher, name)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True)
    ap.add_argument("--log", required=True)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--profile", default=None, help="also write a cProfile (CPU clock) of one run of this tree")
    ap.add_argument("--functions", action="store_true", help="also time the matcher's inner functions")
    ap.add_argument("--rtol", type=float, default=0.0,
                    help="accept float fields within this relative difference (a re-summed kernel); 0: bit for bit")
    args = ap.parse_args()
    global RTOL
    RTOL = args.rtol
    log = read_radar_log(args.log)
    tables, matches = _record(log)
    old = _load(Path(args.base) / "frontends" / "csm.py", "_base_csm")
    runs = {"base": _runner(old, tables, matches), "new": _runner(csm, tables, matches)}
    acc = {"base": {}, "new": {}}
    if args.functions:
        _wrap_functions(old, acc["base"])
        _wrap_functions(csm, acc["new"])
    for run in runs.values():  # warm-up: numba loads (or compiles) each tree's kernels
        run()
    best = {name: [np.inf, np.inf] for name in runs}
    fn_best = {"base": {}, "new": {}}
    for _ in range(args.repeats):
        for name, run in runs.items():
            acc[name].clear()
            build, match = run()
            best[name] = [min(best[name][0], build), min(best[name][1], match)]
            for fn, sec in acc[name].items():
                fn_best[name][fn] = min(fn_best[name].get(fn, np.inf), sec)
    if args.profile:
        prof = cProfile.Profile(time.process_time)
        prof.runcall(runs["new"])
        prof.dump_stats(args.profile)
        pstats.Stats(args.profile).sort_stats("cumulative").print_stats("csm", 25)
    n_tab, n_match = len(tables), len(matches)
    print(f"{n_match} matches on {n_tab} tables (t = {args.log}); min CPU of {args.repeats} alternating repeats")
    print("| part | base (ms per call) | this tree (ms per call) | base / this | outputs |")
    print("|---|---|---|---|---|")
    for i, (label, n) in enumerate(((f"table builds `LookupTable.from_points` ({n_tab})", n_tab),
                                    (f"matches `CorrelativeScanMatcher.match` ({n_match})", n_match))):
        b, t = best["base"][i], best["new"][i]
        print(f"| {label} | {b * 1e3 / n:.3f} | {t * 1e3 / n:.3f} | {b / t:.2f}x | {'identical' if RTOL == 0 else f'within rtol {RTOL:g}'} |")
    b, t = sum(best["base"]), sum(best["new"])
    print(f"| total (s) | {b:.3f} | {t:.3f} | {b / t:.2f}x | |")
    if args.functions:
        print("\n| function (inclusive CPU over all matches, s) | base | this tree | base / this |")
        print("|---|---|---|---|")
        names = sorted(set(fn_best["base"]) | set(fn_best["new"]),
                       key=lambda f: -max(fn_best["base"].get(f, 0.0), fn_best["new"].get(f, 0.0)))
        for fn in names:
            b, t = fn_best["base"].get(fn), fn_best["new"].get(fn)
            ratio = f"{b / t:.2f}x" if b and t else "-"
            print(f"| `{fn}` | {'-' if b is None else f'{b:.3f}'} | {'-' if t is None else f'{t:.3f}'} | {ratio} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
