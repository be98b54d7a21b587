"""Pose-graph benchmark on the real 2D graphs of ../shared/data/pose_graphs_2d_g2o_sesync.

    python benchmarks/bench_posegraph.py --out benchmarks/results

For every graph: batch LM (time, iterations, χ²) and iSAM2 fed pose by pose (total time, time per update,
χ²), χ² against SOURCE.md's reference; for ais2klinik also Cauchy on loop closures, GNC and LAGO starts.
Writes posegraph.json and posegraph.md (a markdown table) into --out. Timings depend on the machine's load:
the numbers are wall-clock seconds of this one run.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

from fgslam.errors import FgslamError
from fgslam.io.g2o import read_g2o_file
from fgslam.posegraph import Initialisation, OptimizeConfig, OptimizeMode, optimize_pose_graph
from fgslam.types import RobustKernel

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "pose_graphs_2d_g2o_sesync"
REFERENCE = {"intel": 44.4178, "CSAIL": 61.1430, "MIT": 769.707, "manhattan": 3533.459, "city10000": 511.985}
GRAPHS = ["intel", "CSAIL", "MIT", "manhattan", "city10000", "ais2klinik"]


def row(name, variant, graph, result):
    t = result.timing_summary()
    ref = REFERENCE.get(name)
    return {
        "graph": name,
        "variant": variant,
        "n_poses": graph.n_poses,
        "n_edges": graph.n_edges,
        "initial_chi2": result.initial_chi2,
        "chi2": result.chi2,
        "reference_chi2": ref,
        "chi2_vs_reference": None if ref is None else result.chi2 / ref - 1.0,
        "iterations": result.iterations,
        "seconds": result.seconds,
        "update_mean_ms": 1e3 * t["mean"],
        "update_median_ms": 1e3 * t["median"],
        "update_p95_ms": 1e3 * t["p95"],
        "update_max_ms": 1e3 * t["max"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--graphs", nargs="+", default=GRAPHS)
    ap.add_argument("--incremental", nargs="*", default=["intel", "CSAIL", "MIT", "manhattan"],
                    help="graphs also run incrementally (city10000/ais2klinik take minutes)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.graphs:
        graph = read_g2o_file(DATA / f"{name}.g2o")
        variants = [("batch", OptimizeConfig())]
        if name in args.incremental:
            variants.append(("incremental", OptimizeConfig(mode=OptimizeMode.INCREMENTAL)))
        if name == "ais2klinik":
            variants += [
                ("batch, Cauchy(1) on loops", OptimizeConfig(loop_kernel=RobustKernel.CAUCHY, loop_kernel_k=1.0)),
                ("batch, LAGO start", OptimizeConfig(initialisation=Initialisation.LAGO)),
                ("GNC (TLS)", OptimizeConfig(gnc=True)),
            ]
        for variant, config in variants:
            try:
                r = optimize_pose_graph(graph, config)
            except FgslamError as exc:
                print(f"{name} {variant}: FAILED: {exc}", flush=True)
                continue
            rows.append(row(name, variant, graph, r))
            print(json.dumps(rows[-1]), flush=True)
    (out / "posegraph.json").write_text(json.dumps({"machine": platform.platform(), "rows": rows}, indent=2))
    lines = [
        "| graph | poses / edges | mode | χ² | reference χ² | Δ vs ref | iterations | total s | update mean / p95 / max ms |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ref = "–" if r["reference_chi2"] is None else f"{r['reference_chi2']:g}"
        delta = "–" if r["chi2_vs_reference"] is None else f"{100 * r['chi2_vs_reference']:+.2f} %"
        upd = "–" if r["update_mean_ms"] == 0 else f"{r['update_mean_ms']:.2f} / {r['update_p95_ms']:.2f} / {r['update_max_ms']:.1f}"
        lines.append(
            f"| {r['graph']} | {r['n_poses']} / {r['n_edges']} | {r['variant']} | {r['chi2']:.4f} | {ref} | {delta} | "
            f"{r['iterations']} | {r['seconds']:.2f} | {upd} |"
        )
    (out / "posegraph.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
