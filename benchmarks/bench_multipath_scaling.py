"""Scaling of the multipath classification with the run length (simulated tunnel, straight, ground-truth poses).

    PYTHONPATH=$PWD python benchmarks/bench_multipath_scaling.py --lengths 50 200 1000 --seed 0 \
        --out benchmarks/results/multipath_scaling.md

For each length: simulate (seed given, default scene), then time ``classify_detections`` (full evidence, STMR,
Doppler left out) with the per-stage timings it reports, and record the peak traced memory (``tracemalloc``, numpy
buffers included) of a second, traced classification (tracing slows allocations, so that run is not timed). The baseline, measured in the same run on the same data, is the old
visibility count that tests every occupied cell against every scan (quadratic); it is run only up to
``--baseline-max-length`` metres (its 1 km cost would be about 400x the 50 m one) and its counts are compared with the
indexed ones (they must be identical). Timings are wall clock on a shared, loaded machine.
"""

from __future__ import annotations

import argparse
import gc
import time
import tracemalloc
from pathlib import Path

import numpy as np

from fgslam import se2
from frontends.multipath import (
    MultipathConfig,
    classify_detections,
    scattering_signature,
    sensor_poses,
    visible_scan_counts,
    world_points,
)
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel


def brute_force_counts(points_xy: np.ndarray, sensor_xyt: np.ndarray, sensor: RadarSensorModel,
                       chunk: int = 2_000_000) -> np.ndarray:
    """The pre-index visibility count: every point against every scan (the baseline)."""
    k = len(points_xy)
    visible = np.zeros(k, dtype=np.int64)
    step = max(1, chunk // max(k, 1))
    for s0 in range(0, len(sensor_xyt), step):
        sp = sensor_xyt[s0 : s0 + step]
        dx = points_xy[:, None, 0] - sp[None, :, 0]
        dy = points_xy[:, None, 1] - sp[None, :, 1]
        az = se2.wrap(np.arctan2(dy, dx) - sp[None, :, 2])
        visible += sensor.in_view(np.hypot(dx, dy), az).sum(axis=1)
    return visible


def measure(length: float, seed: int, baseline_max: float) -> dict:
    t0 = time.perf_counter()
    sim = simulate_tunnel(default_config(seed=seed, length=length))
    sim_s = time.perf_counter() - t0
    log = sim.log
    model = RadarSensorModel.from_meta(log.sensor)
    gt = log.groundtruth.poses_xyt
    cfg = MultipathConfig()
    args = (log.scan, log.range, log.azimuth, log.rcs, gt, log.mount_xyt, model, cfg)
    gc.collect()
    t0 = time.perf_counter()
    cls = classify_detections(*args, track_direction=0.0)
    wall = time.perf_counter() - t0
    # memory in a second, traced run (tracing slows the allocations down, so it is not the timed one)
    gc.collect()
    tracemalloc.start()
    again = classify_detections(*args, track_direction=0.0)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert np.array_equal(again.classes, cls.classes)
    row = {"length_m": length, "scans": int(log.n_scans), "detections": int(log.n_detections), "sim_s": sim_s,
           "classify_s": wall, "peak_mb": peak / 2**20, **{k: float(v) for k, v in cls.timings.items()}}
    sen = sensor_poses(gt, log.mount_xyt)
    sig = scattering_signature(log.scan, world_points(log.scan, log.range, log.azimuth, sen), sen, cfg.cell_size)
    spec = sig.spec
    centers = np.stack([spec.origin_x + (sig.cell_flat % spec.width + 0.5) * spec.resolution,
                        spec.origin_y + (sig.cell_flat // spec.width + 0.5) * spec.resolution], axis=1)
    row["cells"] = int(len(centers))
    t0 = time.perf_counter()
    indexed = visible_scan_counts(centers, sen, model)
    row["visibility_indexed_s"] = time.perf_counter() - t0
    if length <= baseline_max:
        t0 = time.perf_counter()
        brute = brute_force_counts(centers, sen, model)
        row["visibility_brute_s"] = time.perf_counter() - t0
        row["identical"] = bool(np.array_equal(brute, indexed))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lengths", type=float, nargs="+", default=[50.0, 200.0, 1000.0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline-max-length", type=float, default=200.0)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/multipath_scaling.md"))
    args = ap.parse_args()
    rows = []
    for length in args.lengths:
        rows.append(measure(length, args.seed, args.baseline_max_length))
        r = rows[-1]
        print(f"{length:g} m: {r['scans']} scans, {r['detections']} detections, classify {r['classify_s']:.2f} s, "
              f"peak {r['peak_mb']:.0f} MB", flush=True)
    base = rows[0]
    lines = [
        "# Multipath classification: time and memory against the run length",
        "",
        "Simulated tunnel (frontends.sim.tunnel, default scene, straight, seed "
        f"{args.seed}), ground-truth poses, `classify_detections` with the default `MultipathConfig` (STMR, no "
        "Doppler). Wall-clock seconds on a shared 2-core machine under load (8 parallel workers): ratios matter, "
        "not the absolute values. Peak = tracemalloc peak during a second, untimed classification (numpy buffers "
        "included).",
        "",
        "Command: `PYTHONPATH=$PWD python benchmarks/bench_multipath_scaling.py --lengths "
        + " ".join(f"{v:g}" for v in args.lengths) + f" --seed {args.seed} --baseline-max-length "
        f"{args.baseline_max_length:g}`",
        "",
        "| length | scans | detections | occupied cells | classify s | s per 1k detections | peak MB | "
        "hit-ratio s | shadow + echo s | walls s | visibility, indexed s | visibility, every scan s (baseline) | "
        "counts identical |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        brute = f"{r['visibility_brute_s']:.2f}" if "visibility_brute_s" in r else "not run"
        same = str(r["identical"]) if "identical" in r else "-"
        lines.append(
            f"| {r['length_m']:g} m | {r['scans']} | {r['detections']} | {r['cells']} | {r['classify_s']:.2f} | "
            f"{1000 * r['classify_s'] / r['detections']:.3f} | {r['peak_mb']:.0f} | {r['hit_ratio_s']:.2f} | "
            f"{r['shadow_s']:.2f} | {r['walls_s']:.2f} | {r['visibility_indexed_s']:.2f} | {brute} | {same} |"
        )
    lines += [
        "",
        "Growth against the first row (time ratio / detections ratio; 1.0 = linear):",
        "",
    ]
    for r in rows[1:]:
        dr = r["detections"] / base["detections"]
        tr = r["classify_s"] / base["classify_s"]
        lines.append(f"- {r['length_m']:g} m: detections x{dr:.1f}, classification time x{tr:.1f} "
                     f"(ratio {tr / dr:.2f}), peak memory x{r['peak_mb'] / base['peak_mb']:.1f}"
                     + (f"; baseline visibility x{r['visibility_brute_s'] / base['visibility_brute_s']:.1f}"
                        if "visibility_brute_s" in r and "visibility_brute_s" in base else ""))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
