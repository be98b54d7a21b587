"""The backend as another stack uses it: cost of the safety added to ``update``, convergence after robust closures,
failure recovery, save/load and the import time of ``fgslam``.

    python benchmarks/bench_backend.py --poses 2000 --before /tmp/fg_before

``--before`` is a directory holding the previous ``fgslam`` package (e.g. ``git archive 4dad50f fgslam | tar -x -C
/tmp/fg_before``): its Backend runs the same simulated session in the same process, so the per-update ratio is
measured under the same machine load. Scenes are simulated (seeds printed). Prints markdown tables.
"""

from __future__ import annotations

import argparse
import importlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SIG = np.diag([0.05, 0.03, 0.01]) ** 2


def load_fgslam(root: Path):
    """Import the ``fgslam`` package found in ``root`` (dropping any other copy from ``sys.modules``)."""
    for name in [m for m in sys.modules if m == "fgslam" or m.startswith("fgslam.")]:
        del sys.modules[name]
    sys.path.insert(0, str(root))
    try:
        backend = importlib.import_module("fgslam.backend")
        se2 = importlib.import_module("fgslam.se2")
        types = importlib.import_module("fgslam.types")
    finally:
        sys.path.pop(0)
    return backend, se2, types


def walk(se2, n: int, seed: int):
    rng = np.random.default_rng(seed)
    per_side = max(n // 4, 1)
    step = np.array([1.0, 0.0, np.pi / 2 / per_side])
    truth = np.zeros((n, 3))
    for k in range(1, n):
        truth[k] = se2.compose(truth[k - 1], step)
    odo = se2.between(truth[:-1], truth[1:]) + rng.normal(scale=[0.05, 0.03, 0.01], size=(n - 1, 3))
    return truth, odo


def session(mod, se2, types, n: int, seed: int):
    """Odometry + a rail prior every 10th pose + a velocity factor every 4th + a Cauchy closure every 50th pose, one
    update per pose. Returns (backend, seconds of each ``update(); pose(k)``)."""
    truth, odo = walk(se2, n, seed)
    rng = np.random.default_rng(seed + 1)
    b = mod.Backend()
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], np.eye(3) * 1e-6)
    b.update()
    times = np.zeros(n - 1)
    for k in range(1, n):
        b.add_pose(k, se2.compose(b.pose(k - 1), odo[k - 1]))
        b.add_odometry(k - 1, k, odo[k - 1], SIG)
        if k % 10 == 0:
            b.add_rail_prior(k, types.Rail(truth[k, :2], float(truth[k, 2]), 0.5, 0.1))
        if k % 4 == 0:
            b.add_velocity(k - 1, k, se2.between(truth[k - 1], truth[k])[:2], np.eye(2) * 0.05**2, 1.0)
        if k >= 60 and k % 50 == 0:
            z = se2.between(truth[k - 60], truth[k]) + rng.normal(scale=0.02, size=3)
            b.add_loop_closure(k - 60, k, z, SIG)
        t0 = time.perf_counter()
        b.update()
        b.pose(k)  # what every online caller does next (the previous backend solved iSAM2's delta here)
        times[k - 1] = time.perf_counter() - t0
    return b, times


def overhead(before: Path | None, n: int, seed: int) -> list[str]:
    rows = ["| backend | updates | mean ms per update()+pose(k) | p50 ms | p99 ms | total s | ratio (mean) |", "|---|---|---|---|---|---|---|"]
    results = {}
    order = ([("previous (4dad50f)", before)] if before else []) + [("this branch", REPO)]
    for _ in range(2):  # alternate twice, keep the faster of each (load on the machine varies)
        for label, root in order:
            mod, se2, types = load_fgslam(root)
            _, times = session(mod, se2, types, n, seed)
            if label not in results or times.sum() < results[label].sum():
                results[label] = times
    base = results[order[0][0]].mean()
    for label, _ in order:
        t = results[label]
        rows.append(f"| {label} | {len(t)} | {1e3 * t.mean():.3f} | {1e3 * np.median(t):.3f} | "
                    f"{1e3 * np.percentile(t, 99):.3f} | {t.sum():.2f} | {t.mean() / base:.3f} |")
    return rows


def convergence(seeds: list[int]) -> list[str]:
    mod, se2, types = load_fgslam(REPO)
    rows = ["| seed | relinearize_threshold | error after update | batch LM optimum | iterations to converge "
            "| error per iteration | final gap | max pose diff to LM |", "|---|---|---|---|---|---|---|---|"]
    for seed in seeds:
        for thr in (0.01, 1e-3, 1e-4):
            b = robust_scene(mod, se2, seed, thr)
            batch = b.optimize_batch(relative_tolerance=1e-12, max_iterations=200)
            e0 = b.error()
            r = b.converge(max_iterations=100, tolerance=1e-10)
            seq = " → ".join(f"{e:.4f}" for e in r.errors)
            rows.append(f"| {seed} | {thr:g} | {e0:.4f} | {batch.error:.4f} | {r.iterations} "
                        f"{'(converged)' if r.converged else '(not converged)'} | {seq} | "
                        f"{b.error() - batch.error:.2e} | {np.abs(b.estimate() - batch.poses_xyt).max():.1e} |")
    return rows


def robust_scene(mod, se2, seed: int, threshold: float, n: int = 60):
    """tests/test_backend_api.py::robust_scene: odometry pose by pose, then 3 good Cauchy(1) closures and one
    outlier (4 m, -3 m, 0.5 rad off) in a single update."""
    truth, odo = walk(se2, n, seed)
    rng = np.random.default_rng(seed)
    b = mod.Backend(mod.BackendConfig(relinearize_threshold=threshold))
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], np.eye(3) * 1e-6)
    for k in range(1, n):
        b.add_pose(k, se2.compose(b.pose(k - 1), odo[k - 1]))
        b.add_odometry(k - 1, k, odo[k - 1], SIG)
        b.update()
    for a, c in ((0, n - 1), (10, n - 10), (5, n - 20)):
        b.add_loop_closure(a, c, se2.between(truth[a], truth[c]) + rng.normal(scale=0.02, size=3), SIG)
    b.add_loop_closure(20, n - 15, se2.compose(se2.between(truth[20], truth[n - 15]), [4.0, -3.0, 0.5]), SIG)
    b.update()
    return b


def recovery_and_resume(sizes: list[int], seed: int) -> list[str]:
    mod, se2, types = load_fgslam(REPO)
    rows = ["| poses | session update time s | failed update (replay) s | ratio | save s | file MB | load s | "
            "load / session | max diff after load |", "|---|---|---|---|---|---|---|---|---|"]
    for n in sizes:
        b, times = session(mod, se2, types, n, seed)
        before = b.estimate()
        b.add_pose(n, [0.0, 0.0, 0.0])
        b.add_rail_prior(n, types.Rail(np.zeros(2), 0.0, 0.05, 0.01))  # along-track free: indeterminate in iSAM2
        t0 = time.perf_counter()
        try:
            b.update()
        except mod.UpdateError:
            pass
        t_fail = time.perf_counter() - t0
        assert np.array_equal(b.estimate(), before)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "s.json"
            t0 = time.perf_counter()
            b.save(path)
            t_save = time.perf_counter() - t0
            size = path.stat().st_size / 1e6
            t0 = time.perf_counter()
            c = mod.Backend.load(path)
            t_load = time.perf_counter() - t0
        diff = np.abs(c.estimate() - before).max()
        rows.append(f"| {n} | {times.sum():.2f} | {t_fail:.2f} | {t_fail / times.sum():.2f} | {t_save:.3f} | "
                    f"{size:.2f} | {t_load:.2f} | {t_load / times.sum():.2f} | {diff:.1e} |")
    return rows


def import_time(before: Path | None, runs: int = 7) -> list[str]:
    rows = ["| package | `import fgslam` (ms, median of %d, -X importtime cumulative) | `import fgslam; fgslam.Backend` "
            "wall (ms) |" % runs, "|---|---|---|"]
    for label, root in ([("previous (4dad50f)", before)] if before else []) + [("this branch", REPO)]:
        cum, wall = [], []
        for _ in range(runs):
            out = subprocess.run([sys.executable, "-X", "importtime", "-c", "import fgslam"], capture_output=True,
                                 text=True, cwd=root, env={"PYTHONPATH": str(root), "PATH": ""}).stderr
            line = [x for x in out.splitlines() if x.rstrip().endswith("| fgslam")][-1]
            cum.append(int(line.split("|")[1]) / 1e3)
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", "import fgslam.backend"], check=True, cwd=root,
                           env={"PYTHONPATH": str(root), "PATH": ""})
            wall.append(1e3 * (time.perf_counter() - t0))
        rows.append(f"| {label} | {statistics.median(cum):.1f} | {statistics.median(wall):.0f} |")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--poses", type=int, default=2000)
    ap.add_argument("--before", type=Path, default=None, help="directory holding the previous fgslam package")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--sections", default="overhead,converge,recovery,import", help="comma-separated subset")
    args = ap.parse_args()
    jobs = [
        ("overhead", f"update overhead (simulated, seed {args.seed}, {args.poses} poses, loaded machine)",
         lambda: overhead(args.before, args.poses, args.seed)),
        ("converge", "converge() after robust closures (simulated; seeds 11-13 are the test scenes whose numbers set "
         "the test bounds, 14-16 held out)", lambda: convergence([11, 12, 13, 14, 15, 16])),
        ("recovery", f"failure recovery and save/load (simulated, seed {args.seed})",
         lambda: recovery_and_resume([500, args.poses], args.seed)),
        ("import", "import time", lambda: import_time(args.before)),
    ]
    sections = {}
    wanted = set(args.sections.split(","))
    for key, title, job in jobs:
        if key not in wanted:
            continue
        sections[title] = job()
        print(f"\n### {title}\n")
        print("\n".join(sections[title]), flush=True)
    if args.json:
        args.json.write_text(json.dumps(sections, indent=1))


if __name__ == "__main__":
    main()
