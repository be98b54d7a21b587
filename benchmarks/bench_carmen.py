"""Laser SLAM on the 13 Radish/Freiburg corrected CARMEN logs: accuracy, closures, wall time, search scaling.

    python benchmarks/bench_carmen.py                      # all logs, results in benchmarks/results/carmen/
    python benchmarks/bench_carmen.py --logs intel aces    # a subset
    python benchmarks/bench_carmen.py --scaling-only       # only the loop-closure search scaling table
    python benchmarks/bench_carmen.py --table              # print the markdown table of the stored results
    python benchmarks/bench_carmen.py --table --seed 2 --out-dir DIR   # ... of another noise draw's rows
    python benchmarks/bench_carmen.py --noise harsh        # the harsher odometry-noise family (<log>_harsh.json)
    python benchmarks/bench_carmen.py --no-baseline        # only the full pipeline (no run without loop closure)
    python benchmarks/bench_carmen.py --logs freiburg-079 --max-scans 1500   # only the first 1500 scans of a log

``--noise default`` is ``OdometryNoiseConfig()`` (results in ``<log>.json``), ``--noise harsh`` is
``OdometryNoiseConfig.harsh()`` (3 % scale error, 0.5°/m heading bias, a slip about every 20 m; ``<log>_harsh.json``),
both seed 0 on the corrected poses. Every accepted closure (and every one taken back by the verification) is stored
with its error against the corrected poses.

For every log: the synthetic odometry alone, the pipeline without loop closure, the full pipeline. ATE is
against the poses in the log (GMapping-corrected, not independent ground truth), after a rigid 2D alignment.
For Intel the Kümmerle et al. (2009) relation metric uses the 56 relations whose both scans are among the 910
scans of intel-corrected (t_rel = t_clf − 976052857.3373 s, SOURCE.md); no other log aligns with its relations.
Map images (PGM+YAML+PNG) of Intel and FR079 are written from our final poses.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import subprocess
import time
from pathlib import Path

import numpy as np

from fgslam import metrics, se2
from fgslam.types import Trajectory
from fgslam.grid import write_map_server
from fgslam.io.carmen import read_carmen_log
from fgslam.drivers.laser import LaserRunConfig, run_laser, save_map_png
from fgslam.slam.laser import occupancy_map
from frontends.loop_closure import LoopClosureConfig, LoopClosureDetector, SubmapRef
from frontends.odometry_noise import OdometryNoiseConfig

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
LOGS = DATA / "carmen_corrected_logs_radish"
RELATIONS = DATA / "kuemmerle2009_relations"
OUT = ROOT / "benchmarks" / "results"
NAMES = [
    "intel", "aces", "csail", "freiburg-079", "freiburg-101", "freiburg-campus", "infinite-corridor",
    "seattle", "orebro", "belgioioso", "fhw", "edmonton", "acapulco",
]  # fmt: skip
INTEL_OFFSET = 976052857.3373
MAPS = {"intel": "intel", "freiburg-079": "fr079"}
NOISE = {"default": OdometryNoiseConfig, "harsh": OdometryNoiseConfig.harsh}
SUFFIX = {"default": "", "harsh": "_harsh"}
TUNED = {"intel", "orebro"}  # the logs the loop-closure settings were chosen on; the other 11 are held out


def intel_relations(stamps: np.ndarray, tol: float = 0.006) -> list[tuple[int, int, np.ndarray]]:
    """Intel relations whose both endpoints are scans of intel-corrected: ``(i, j, delta_xyt)``. ``tol`` (s)
    covers the %g printing of the log's stamps (1 ms below 1000 s, 10 ms above)."""
    rel = np.loadtxt(RELATIONS / "intel.relations")
    out = []
    for ti, tj, dx, dy, _, _, _, dth in rel:
        i = int(np.argmin(np.abs(stamps - (ti - INTEL_OFFSET))))
        j = int(np.argmin(np.abs(stamps - (tj - INTEL_OFFSET))))
        if abs(stamps[i] - (ti - INTEL_OFFSET)) < tol and abs(stamps[j] - (tj - INTEL_OFFSET)) < tol:
            out.append((i, j, np.array([dx, dy, dth])))
    return out


def relation_errors(poses_xyt: np.ndarray, relations) -> dict:
    """Kümmerle et al. 2009 (:func:`fgslam.metrics.relation_errors`) on relations already paired to scan indices
    (CARMEN stamps do not always increase, so the poses are indexed by scan number)."""
    if not relations:
        return {}
    index = np.arange(len(poses_xyt), dtype=float)
    ij = np.array([(i, j) for i, j, _ in relations], dtype=float)
    deltas = np.array([d for _, _, d in relations])
    r = metrics.relation_errors(Trajectory(index, poses_xyt), ij, deltas, max_diff=0.1)
    return {
        "n": r.count,
        "trans_m": list(r.abs_translation),
        "trans_sq_m2": list(r.sq_translation),
        "rot_deg": list(r.abs_rotation_deg),
        "rot_sq_deg2": list(r.sq_rotation_deg),
    }


def closure_error(result, c) -> np.ndarray:
    """``(dxy m, dθ deg)`` of a tried closure's measurement against the log's poses."""
    truth = se2.between(result.reference_xyt[c.anchor], result.reference_xyt[c.query])
    err = se2.between(truth, c.measured_xyt)
    return np.array([np.hypot(err[0], err[1]), np.rad2deg(abs(err[2]))])


def closure_precision(result, max_xy: float = 0.3, max_deg: float = 3.0) -> dict:
    """Accepted closures that agree with the log's poses (within ``max_xy`` m and ``max_deg``), and rejected
    candidates that would have agreed (a recall proxy); ``verification_true/false``: closures taken back by the
    verification that were right / wrong."""
    good = bad = missed = v_true = v_false = 0
    for c in result.closures:
        if c.measured_xyt is None:
            continue
        e = closure_error(result, c)
        ok = bool(e[0] < max_xy and e[1] < max_deg)
        if c.accepted:
            good += ok
            bad += not ok
        else:
            missed += ok
            if c.reason == "verification":
                v_true += ok
                v_false += not ok
    n = good + bad
    return {"accepted_true": good, "accepted_false": bad, "precision": good / n if n else None, "rejected_true": missed,
            "verification_true": v_true, "verification_false": v_false}


def closure_records(result) -> list[dict]:
    """Accepted closures, those the verification took back and those left unconfirmed (``confirm_sigma_m``), with
    their error against the log's poses and their ambiguity (``confirm_ambiguity``; None when not judged)."""
    out = []
    for c in result.closures:
        if c.accepted or c.reason in ("verification", "unconfirmed"):
            e = closure_error(result, c)
            out.append({"anchor": c.anchor, "query": c.query, "submap": c.submap, "score": round(c.score, 4),
                        "overlap": None if np.isnan(c.overlap) else round(c.overlap, 3),
                        "gate_mahalanobis2": round(c.mahalanobis2, 3), "reason": c.reason,
                        "residual2": None if np.isnan(c.residual2) else round(c.residual2, 2),
                        "err_xy_m": round(float(e[0]), 4), "err_deg": round(float(e[1]), 3),
                        "ambiguity": None if np.isnan(c.ambiguity) else round(c.ambiguity, 3)})
    return out


def _typed(old, text: str):
    """``text`` as a value of the type of ``old`` (numbers, ``true``/``false``, enum values, ``none``)."""
    if isinstance(old, enum.Enum):
        return type(old)(text)
    if isinstance(old, bool):
        return text == "true"
    if old is None or isinstance(old, float):
        return None if text == "none" else float(text)
    return type(old)(float(text))


def with_overrides(slam, pairs: list[str]):
    """``slam`` (a ``LaserSlamConfig``) with ``FIELD=VALUE`` strings applied: a field of the SLAM config itself
    (``odometry_cov_inflate``) or a dotted path into it (``frontend.degenerate_insert``,
    ``matcher.max_window_doublings``); any other bare ``FIELD`` is one of its loop-closure config."""

    def put(obj, path: list[str], text: str):
        old = getattr(obj, path[0])
        value = put(old, path[1:], text) if len(path) > 1 else _typed(old, text)
        return dataclasses.replace(obj, **{path[0]: value})

    for kv in pairs:
        name, _, text = kv.partition("=")
        own = "." in name or name in {f.name for f in dataclasses.fields(slam)}
        path = name.split(".") if own else ["loop_closure", name]
        slam = put(slam, path, text)
    return slam


def run_log(name: str, out_dir: Path, noise: str = "default", baseline: bool = True, max_scans: int = 0,
            overrides: tuple[str, ...] = (), seed: int = 0) -> dict:
    """One log under one noise family drawn with ``seed`` (the first ``max_scans`` scans; 0: all; ``overrides``:
    ``FIELD=VALUE`` of the SLAM config, see :func:`with_overrides`); the row is also written to
    ``out_dir/<log>[_harsh][_seed<seed>].json`` (no seed suffix for seed 0)."""
    log = read_carmen_log(LOGS / f"{name}-corrected.log.gz")
    scans_in_log = len(log)
    if max_scans and max_scans < len(log):
        log = dataclasses.replace(log, scans=log.scans[:max_scans])
    cfg = LaserRunConfig()
    slam = with_overrides(cfg.slam, list(overrides))
    cfg = dataclasses.replace(cfg, slam=dataclasses.replace(slam, odometry=NOISE[noise](seed=seed)))
    rels = intel_relations(log.stamps) if name == "intel" else []
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    row: dict = {"log": name, "noise": noise, "date": time.strftime("%Y-%m-%d"), "commit": commit.strip(), "scans": len(log),
                 "scans_in_log": scans_in_log, "path_m": float(log.trajectory().path_length()),
                 "loop_closure_overrides": list(overrides), "seed": seed}
    no_lc = dataclasses.replace(cfg, slam=dataclasses.replace(cfg.slam, loop_closure=dataclasses.replace(
        cfg.slam.loop_closure, enabled=False)))
    runs = (("no_loop_closure", no_lc), ("full", cfg)) if baseline else (("full", cfg),)
    for label, c in runs:
        t0, c0 = time.perf_counter(), time.process_time()
        r = run_laser(log, c, progress=True)  # tqdm on stderr: how far a long run got
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        row[label] = {
            "cpu_s": cpu,
            "ate_m": r.metrics["ate_rmse_m"],
            "ate_incremental_m": r.metrics["incremental_ate_rmse_m"],
            "wall_s": wall,
            "timings_s": r.timings,
            "loop": r.loop_stats,
            "closure_precision": closure_precision(r),
            "relations": relation_errors(r.poses_xyt, rels),
        }
        if label == "full":
            row[label]["closures"] = closure_records(r)
        row["odometry"] = {"ate_m": r.metrics["odometry_ate_rmse_m"], "relations": relation_errors(r.odometry_xyt, rels)}
        if label == "full" and name in MAPS and noise == "default" and not seed:  # one map per log: default family
            # the stored maps beside the results only from a run into the stored results; other runs keep theirs
            maps = OUT if out_dir.resolve() == (OUT / "carmen").resolve() else out_dir
            pts = [s.points_xy for s in log.scans]
            spec, img, _ = occupancy_map(r.poses_xyt, pts, c.map)
            write_map_server(maps / f"map_{MAPS[name]}", spec, img)
            save_map_png(maps / f"map_{MAPS[name]}.png", spec, img, r.poses_xyt)
            save_map_png(maps / f"map_{MAPS[name]}_plain.png", spec, img)
    row["reference_relations"] = relation_errors(log.poses_xyt, rels)
    (out_dir / f"{name}{SUFFIX[noise]}{f'_seed{seed}' if seed else ''}.json").write_text(json.dumps(row, indent=1, default=float) + "\n")
    return row


def scaling(sizes=(100, 1000, 10_000, 100_000), queries: int = 2000) -> list[dict]:
    """Candidate search time per query with the k-d tree vs a linear scan over all anchors (synthetic anchors
    on a 10 m-spaced random walk, one submap per 10 scans)."""
    rng = np.random.default_rng(1)
    rows = []
    for s in sizes:
        steps = rng.normal(0, 1, (s, 2))
        anchors = np.cumsum(steps / np.linalg.norm(steps, axis=1, keepdims=True) * 3.0, axis=0)
        det = LoopClosureDetector(LoopClosureConfig(), matcher=None)
        for i, a in enumerate(anchors):
            det.add_submap(SubmapRef(i, 10 * i, 10 * i + 9, np.zeros((2, 2))), a)
        q = anchors[rng.integers(0, s, queries)] + rng.normal(0, 1, (queries, 2))
        det.candidate_submaps(10 * s + 100, q[0], 5.0)  # build the tree once, as after a new submap
        t0 = time.perf_counter()
        for p in q:
            det.candidate_submaps(10 * s + 100, p, 5.0)
        tree = (time.perf_counter() - t0) / queries
        t0 = time.perf_counter()
        for p in q[:200]:
            d = np.linalg.norm(anchors - p, axis=1)
            np.argsort(d[d <= 5.0])
        linear = (time.perf_counter() - t0) / 200
        t0 = time.perf_counter()
        det._dirty = True
        det.candidate_submaps(10 * s + 100, q[0], 5.0)
        rebuild = time.perf_counter() - t0
        rows.append({"submaps": s, "tree_query_us": tree * 1e6, "linear_query_us": linear * 1e6, "rebuild_ms": rebuild * 1e3})
    return rows


def table(out_dir: Path, noise: str = "default", seed: int = 0) -> str:
    lines = [
        "| log | set | scans | path (m) | ATE odometry (m) | ATE no LC (m) | ATE full (m) | closures accepted (wrong) "
        "| taken back (wrong) | candidates | precision | CPU full (s) | commit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in NAMES:
        f = out_dir / f"{name}{SUFFIX[noise]}{f'_seed{seed}' if seed else ''}.json"
        if not f.is_file():
            continue
        r = json.loads(f.read_text())
        full = r["full"]
        cp = full["closure_precision"]
        p = cp["precision"]
        no_lc = "-" if "no_loop_closure" not in r else f"{r['no_loop_closure']['ate_m']:.3f}"
        prec = "-" if p is None else f"{100 * p:.1f} %"
        cpu = f"{full['cpu_s']:.0f}" if "cpu_s" in full else "-"
        n_all = r.get("scans_in_log", r["scans"])
        scans = f"{r['scans']}" if n_all == r["scans"] else f"first {r['scans']} of {n_all}"
        lines.append(
            f"| {name} | {'tuned on' if name in TUNED else 'held out'} | {scans} | {r['path_m']:.0f} | "
            f"{r['odometry']['ate_m']:.3f} | {no_lc} | {full['ate_m']:.3f} | "
            f"{full['loop']['accepted']} ({cp['accepted_false']}) | "
            f"{cp.get('verification_true', 0) + cp.get('verification_false', 0)} ({cp.get('verification_false', 0)}) | "
            f"{full['loop']['candidates']} | {prec} | {cpu} | {r.get('commit', 'stale')} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", nargs="*", default=NAMES, choices=NAMES)
    ap.add_argument("--scaling-only", action="store_true")
    ap.add_argument("--table", action="store_true")
    ap.add_argument("--noise", choices=sorted(NOISE), default="default", help="synthetic odometry-noise family")
    ap.add_argument("--no-baseline", action="store_true", help="skip the run without loop closure")
    ap.add_argument("--out-dir", type=Path, default=OUT / "carmen")
    ap.add_argument("--max-scans", type=int, default=0, help="run only the first N scans of each log (0: all)")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="config overrides: LoopClosureConfig fields (wide_sigma_m=1) or dotted LaserSlamConfig paths "
                         "(frontend.degenerate_insert=skip_theta); use with --out-dir: the rows say which")
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic odometry noise (0: the tables')")
    args = ap.parse_args()
    out_dir = args.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.table:
        print(table(out_dir, args.noise, args.seed))
        return
    if args.scaling_only:
        rows = scaling()
        (out_dir / "scaling.json").write_text(json.dumps(rows, indent=1) + "\n")
        for r in rows:
            print(f"submaps {r['submaps']:>6}: tree {r['tree_query_us']:.1f} us/query, linear {r['linear_query_us']:.1f} us/query, rebuild {r['rebuild_ms']:.2f} ms")
        return
    for name in args.logs:
        row = run_log(name, out_dir, args.noise, baseline=not args.no_baseline, max_scans=args.max_scans,
                      overrides=tuple(args.set), seed=args.seed)
        cp = row["full"]["closure_precision"]
        print(name, args.noise, json.dumps({k: round(row[k]["ate_m"], 4) for k in ("odometry", "no_loop_closure", "full")
                                            if k in row}), "accepted", row["full"]["loop"]["accepted"],
              "wrong", cp["accepted_false"], "taken back", cp["verification_true"], "+", cp["verification_false"],
              "unconfirmed", row["full"]["loop"].get("rejected_unconfirmed", 0), "confirmed",
              row["full"]["loop"].get("accepted_confirmed", 0),
              f"wall {row['full']['wall_s']:.0f} s cpu {row['full']['cpu_s']:.0f} s", flush=True)
    print(table(out_dir, args.noise, args.seed))


if __name__ == "__main__":
    main()
