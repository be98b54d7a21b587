"""R-SLAM benchmark on the simulated lake (seed paper 001): ablation table and throughput.

    python benchmarks/bench_rslam.py --out /tmp/bench_rslam            # 1000-rotation ablation + 3176-rotation run
    python benchmarks/bench_rslam.py --out /tmp/bench_rslam --skip-long --rotations 300   # quick check
    python benchmarks/bench_rslam.py --out /tmp/bench_rslam --calibrate  # matcher temperature (NEES) table

Writes ``ablation.md``, ``results.json`` (and ``calibration.json``) into ``--out``. All numbers are simulated
(seed printed). Images/s are wall-clock on whatever machine runs this; ``cpu_s_per_image`` is the process CPU time.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fgslam import se2
from fgslam.io.polarlog import read_polar_log
from fgslam.drivers.polar import run_polar, write_polar_outputs
from fgslam.slam.polar import PolarSlamConfig
from frontends.rslam import RSlamConfig
from frontends.sim.lake import LakeConfig, simulate_lake, write_lake_log


def _simulate(path: Path, rotations: int, seed: int) -> dict:
    if path.exists():
        shutil.rmtree(path)
    t = time.perf_counter()
    c = time.process_time()
    write_lake_log(path, LakeConfig(seed=seed, rotations=rotations), progress=False)
    return {"rotations": rotations, "wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c}


def _row(name: str, m: dict, key: str = "slam") -> dict:
    g = m["groundtruth"][key]
    row = {"variant": name, "ate_m": g["ate_rmse_m"], "ate_anchored_m": g["ate_rmse_anchored_m"],
           "drift_pct": g["drift_pct"], "length_m": g["length_m"]}
    if "gps" in m:
        row["ate_vs_gps_m"] = m["gps"][key]["ate_rmse_m"]
    return row


def match_nees(res, log) -> dict:
    """NEES of the graph's match measurements (pose of k in the anchor's frame) against the ground-truth relative
    pose, over non-degenerate matches: mean 3 means the submap matcher's covariance is honest. Also the NEES with
    the correlation-surface part alone (without the submap members' pose uncertainty) and the mean signed error."""
    gt = log.groundtruth
    st = res.trajectory.stamps
    gp = np.column_stack([np.interp(st, gt.stamps, gt.poses_xyt[:, i]) for i in range(2)]
                         + [np.interp(st, gt.stamps, np.unwrap(gt.poses_xyt[:, 2]))])
    nees, nees_surface, errs = [], [], []
    for m in res.matches:
        if m.degenerate.any():
            continue
        e = se2.between(se2.between(gp[m.anchor], gp[m.key]), m.z_xyt)
        e[2] = se2.wrap(e[2])
        nees.append(float(e @ np.linalg.solve(m.cov_xyt, e)))
        if m.member_cov_xyt is not None:
            nees_surface.append(float(e @ np.linalg.solve(m.cov_xyt - m.member_cov_xyt, e)))
        errs.append(e)
    n, err = np.asarray(nees), np.asarray(errs)
    out = {"nees_mean": float(n.mean()), "nees_median": float(np.median(n)), "n": int(len(n)),
           "heading_err_rms_deg": float(np.degrees(np.sqrt(np.mean(err[:, 2] ** 2)))),
           "mean_err_body_xy_m": err[:, :2].mean(axis=0).tolist(),
           "mean_err_heading_deg": float(np.degrees(err[:, 2].mean()))}
    if nees_surface:
        out["nees_surface_only_mean"] = float(np.mean(nees_surface))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/tmp/bench_rslam")
    ap.add_argument("--rotations", type=int, default=1000)
    ap.add_argument("--long", type=int, default=3176)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--skip-long", action="store_true")
    ap.add_argument("--calibrate", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"seed": args.seed, "simulated": True}

    if args.calibrate:
        from frontends.rslam.calibration import calibrate_temperature, collect_pairs, nees_for_temperature

        run = simulate_lake(LakeConfig(seed=11, rotations=400))
        pairs = collect_pairs(run, RSlamConfig(), 40)
        best, table = calibrate_temperature(pairs)
        n = nees_for_temperature(pairs, best)
        cal = {"seed": 11, "pairs": len(pairs), "best_temperature": best, "mean_nees_by_temperature": table,
               "nees_quartiles_at_best": np.percentile(n, [25, 50, 75]).tolist()}
        (out / "calibration.json").write_text(json.dumps(cal, indent=2))
        print(f"calibrated temperature {best:.5f} (mean NEES {table[best]:.2f} over {len(n)} pairs)")
        return

    log_dir = out / f"lake_{args.rotations}"
    results["simulate_default"] = _simulate(log_dir, args.rotations, args.seed)
    log = read_polar_log(log_dir)
    base = PolarSlamConfig()
    rs = base.rslam
    run_polar(log, base, max_rotations=20)  # numba compile / cache load outside the timings
    variants = {
        "R-SLAM (motion correction + anti-speckle n=3, submaps L=30)": base,
        "submaps L=15": replace(base, rslam=replace(rs, submap_rotations=15)),
        "submaps L=60": replace(base, rslam=replace(rs, submap_rotations=60)),
        "without the submap member uncertainty": replace(base, rslam=replace(rs, member_uncertainty=False)),
        "without the beam-tail clip": replace(base, rslam=replace(rs, beam_clip_db=0.0)),
        "no motion correction": replace(base, rslam=replace(rs, motion_correction=False)),
        "no anti-speckle (n=1)": replace(base, rslam=replace(rs, looks=1)),
        "neither": replace(base, rslam=replace(rs, motion_correction=False, looks=1)),
    }
    rows = []
    for name, cfg in variants.items():
        res = run_polar(log, cfg)
        rows.append(_row(name, res.metrics) | {"images_per_s": res.timings["images_per_s"],
                                                "cpu_s_per_image": res.timings["cpu_s_per_image"],
                                                "load_average_1min": os.getloadavg()[0]}
                    | match_nees(res, log))
        print(rows[-1], flush=True)
        if cfg is base:
            rows.append(_row("odometry + gyro alone", res.metrics, "odometry"))
            d = out / "run_default"
            d.mkdir(exist_ok=True)
            write_polar_outputs(res, d, cfg, log)
    results["ablation"] = rows
    lines = ["| variant | ATE vs GT (m, SE2-aligned) | ATE anchored (m) | end drift (%) | ATE vs GPS (m) | "
             "match NEES mean (median) | NEES, surface part alone | mean heading error (°) | CPU ms/image | "
             "images/s (wall) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        nees = f"{r['nees_mean']:.2f} ({r['nees_median']:.2f})" if "nees_mean" in r else "—"
        surf = f"{r['nees_surface_only_mean']:.2f}" if "nees_surface_only_mean" in r else "—"
        head = f"{r['mean_err_heading_deg']:+.3f}" if "mean_err_heading_deg" in r else "—"
        cpu = f"{r['cpu_s_per_image'] * 1e3:.0f}" if "cpu_s_per_image" in r else "—"
        ips = f"{r['images_per_s']:.1f}" if "images_per_s" in r else "—"
        lines.append(f"| {r['variant']} | {r['ate_m']:.2f} | {r['ate_anchored_m']:.2f} | {r['drift_pct']:.2f} | "
                     f"{r.get('ate_vs_gps_m', float('nan')):.2f} | {nees} | {surf} | {head} | {cpu} | {ips} |")
    lines.append(f"\nSimulated lake, seed {args.seed}, {args.rotations} rotations, "
                 f"{rows[0]['length_m']:.0f} m of ground-truth path.")
    (out / "ablation.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    if not args.skip_long:
        long_dir = out / f"lake_{args.long}"
        results["simulate_long"] = _simulate(long_dir, args.long, args.seed)
        llog = read_polar_log(long_dir)
        res = run_polar(llog, base)
        d = out / "run_long"
        d.mkdir(exist_ok=True)
        write_polar_outputs(res, d, base, llog)
        results["long"] = {"timings": res.timings, "metrics": res.metrics}
        t = res.timings
        print(f"long run: {t['images']} images, {t['total_s']:.0f} s wall = {t['images_per_s']:.1f} images/s, "
              f"{t['cpu_s_per_image'] * 1e3:.0f} ms CPU/image; "
              f"ATE {res.metrics['groundtruth']['slam']['ate_rmse_m']:.2f} m, "
              f"drift {res.metrics['groundtruth']['slam']['drift_pct']:.2f} %")
    (out / "results.json").write_text(json.dumps(results, indent=2, default=float))


if __name__ == "__main__":
    main()
