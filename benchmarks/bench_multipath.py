"""Multipath revision benchmark on the simulated tunnel (seed paper 000, Table 2 style). Simulated data only.

    python benchmarks/bench_multipath.py --seeds 0 1 2 3 4 --length 50 --variant straight --out benchmarks/results/multipath

For every seed: (1) classification against labels.csv with ground-truth poses (full evidence vs the paper's plain
signature vs the density baseline, and the paper's point-statistics table); (2) CSM, HTMR-CSM, STMR-CSM and
STMR-CSM + Doppler, plus two baselines without the revision loop (Doppler factors with no scan matching at all, and
plain CSM + Doppler), each with and without rail prior + odometry: Error_X, RMSE_Y, RMSE_θ, ATE, points used, passes;
(3) map quality: the share of occupied map cells (hit-count map, 0.1 m) within 0.3 m of a real scatterer of the
scene; (4) figures like the paper's Figs. 11–13 for the first seed. Writes ``results.json`` and ``table.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fgslam.grid import GridSpec, hit_counts
from fgslam.drivers.tunnel import radar_metrics, run_log
from fgslam.slam.multipath import Frontend, MultipathRunConfig, shadow_mask_of_log, doppler_track, run_revised
from frontends.multipath import (
    DetectionClass,
    MultipathConfig,
    classify_detections,
    density_baseline,
    point_statistics,
    sensor_poses,
    world_points,
)
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel


def _rates(flag: np.ndarray, is_false: np.ndarray) -> dict:
    tp = int(np.sum(flag & is_false))
    return {"precision": tp / max(int(flag.sum()), 1), "recall": tp / max(int(is_false.sum()), 1),
            "true_kept": float(np.mean(~flag[~is_false]))}


def classification_table(sim) -> dict:
    log, lab = sim.log, sim.labels
    model = RadarSensorModel.from_meta(log.sensor)
    is_false = lab.klass != "true"
    cfg = MultipathRunConfig()
    # the Doppler evidence as the revision's first pass has it: fitted without the shadow gate's ghosts
    track = doppler_track(log, cfg.doppler, model, use=~shadow_mask_of_log(log, model, cfg.pipeline))
    gt = log.groundtruth.poses_xyt
    args = (log.scan, log.range, log.azimuth, log.rcs, gt, log.mount_xyt, model)
    full = classify_detections(*args, MultipathConfig(), doppler_inlier=track.inlier, track_direction=0.0)
    paper = classify_detections(*args, MultipathConfig(use_hit_ratio=False, use_shadow=False, use_doppler=False,
                                                       use_walls=False), track_direction=0.0)
    pts = world_points(log.scan, log.range, log.azimuth, sensor_poses(gt, log.mount_xyt))
    out = {
        "false_share": float(is_false.mean()),
        "full_stmr_final": _rates(full.classes == DetectionClass.FALSE, is_false),
        "full_flagged": _rates(full.flagged, is_false),
        "paper_signature_flagged": _rates(paper.flagged, is_false),
        "paper_signature_stmr_final": _rates(paper.classes == DetectionClass.FALSE, is_false),
        "density_r0.5_k10": _rates(~density_baseline(pts, 0.5, 10), is_false),
        "point_statistics": point_statistics(full.classes),
        "per_label_final_false": {c: float(np.mean(full.classes[lab.klass == c] == DetectionClass.FALSE))
                                  for c in np.unique(lab.klass)},
    }
    return out


def map_quality(sim, poses: np.ndarray, weights: np.ndarray, tol: float = 0.3) -> float:
    """Share of occupied cells (>= 2 weighted hits, 0.1 m) within ``tol`` of a real scatterer or the far wall."""
    log, sc = sim.log, sim.scene
    pts = world_points(log.scan, log.range, log.azimuth, sensor_poses(poses, log.mount_xyt))
    keep = weights > 0
    spec = GridSpec.around(pts[keep], 0.1, 1.0)
    h = hit_counts(spec, pts[keep], weights[keep])
    occ = spec.centers_xy()[h >= 2.0]
    if len(occ) == 0:
        return float("nan")
    real = sc.points_xy[1:]
    from scipy.spatial import cKDTree

    d, _ = cKDTree(real).query(occ)
    on_wall = np.abs(occ[:, 1] - sc.far_wall_y) < tol
    return float(np.mean((d < tol + 0.1) | on_wall))


def run_seed(seed: int, length: float, variant: str, frontends: list[Frontend]) -> dict:
    sim = simulate_tunnel(default_config(seed=seed, variant=variant, length=length))
    log = sim.log
    res = {"seed": seed, "n_scans": int(log.n_scans), "n_detections": int(log.n_detections),
           "classification": classification_table(sim), "runs": {}}

    def record(name: str, ro: bool, trajectory, weights: np.ndarray, map_weights: np.ndarray, passes: int,
               t0: float) -> None:
        m = radar_metrics(trajectory, log.groundtruth)
        m.update({"points_used": float(np.sum(weights)), "passes": passes, "seconds": time.perf_counter() - t0,
                  "map_on_scatterers": map_quality(sim, trajectory.poses_xyt, map_weights)})
        res["runs"][f"{name}|{'rail+odo' if ro else 'none'}"] = m
        print(f"seed {seed} {name:18s} rail+odo={ro!s:5s} passes {passes} "
              f"ErrX {m['error_x']:.3f} RMSE_Y {m['rmse_y']:.4f} RMSE_th {m['rmse_theta']:.4f} ATE {m['ate']:.3f} "
              f"pts {m['points_used']:.0f} map {m['map_on_scatterers']:.3f} ({m['seconds']:.0f} s)", flush=True)

    every = np.ones(log.n_detections)
    for ro in (True, False):
        # baselines without the revision loop: Doppler factors and no scan matching at all (every weight 0), and
        # plain CSM with Doppler factors; their map is drawn from all detections
        # (no scan matching: no match reaches the mean-score floor; zero weights would also empty the Doppler fits)
        for name, weights in (("doppler only (no csm)", np.zeros(log.n_detections)), ("csm + doppler", None)):
            pcfg = replace(MultipathRunConfig().pipeline, use_rail=ro, use_odometry=ro, use_doppler=True)
            if weights is not None:
                pcfg = replace(pcfg, matching=replace(pcfg.matching, min_mean_score=1e9))
            t0 = time.perf_counter()
            rr = run_log(log, pcfg)
            record(name, ro, rr.trajectory, every if weights is None else weights, every, 1, t0)
        for fe in frontends:
            cfg = MultipathRunConfig()
            cfg = replace(cfg, pipeline=replace(cfg.pipeline, use_rail=ro, use_odometry=ro))
            t0 = time.perf_counter()
            r = run_revised(log, fe, cfg)
            w = r.classification.weight if r.classification is not None else every
            record(fe.value, ro, r.final.trajectory, w, w, r.passes, t0)
            res.setdefault("trajectories", {})[f"{fe.value}|{ro}"] = (r.final.trajectory.poses_xyt, w)
    res["sim"] = sim
    return res


def figures(res: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sim = res["sim"]
    log = sim.log
    gt = log.groundtruth.poses_xyt
    trajs = res["trajectories"]
    fig, axes = plt.subplots(2, 1, figsize=(12, 6), sharex=True)
    for ax, key, title in ((axes[0], "csm|True", "CSM: all detections (Fig. 11)"),
                           (axes[1], "stmr-csm-doppler|True", "STMR-CSM + Doppler: weighted detections (Fig. 12a)")):
        if key not in trajs:
            continue
        poses, w = trajs[key]
        pts = world_points(log.scan, log.range, log.azimuth, sensor_poses(poses, log.mount_xyt))
        keep = w > 0
        ax.scatter(pts[keep, 0], pts[keep, 1], s=0.3, c=w[keep], cmap="viridis", vmin=0, vmax=1)
        ax.plot(gt[:, 0], gt[:, 1], "k-", lw=0.8)
        ax.set_title(title + " (simulated)")
        ax.set_ylim(-2, 20)
        ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(out / "fig11_12_maps.png", dpi=130)
    plt.close(fig)
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for key, poses_w in trajs.items():
        if not key.endswith("|True"):
            continue
        poses = poses_w[0]
        axes[0].plot(gt[:, 0], poses[:, 1] - gt[:, 1], lw=0.8, label=key.split("|")[0])
        axes[1].plot(gt[:, 0], poses[:, 2] - gt[:, 2], lw=0.8)
    axes[0].set_ylabel("Y error (m)")
    axes[1].set_ylabel("θ error (rad)")
    axes[1].set_xlabel("x along the rail (m)")
    axes[0].legend(fontsize=7)
    axes[0].set_title(f"per-scan errors with rail + odometry (Fig. 13), simulated seed {res['seed']}")
    fig.tight_layout()
    fig.savefig(out / "fig13_errors.png", dpi=130)
    plt.close(fig)


def summarise(results: list[dict]) -> str:
    keys = list(results[0]["runs"].keys())
    lines = ["| method | rail+odo | Error_X (m) | RMSE_Y (m) | RMSE_θ (rad) | ATE (m) | points used | map on scatterers | passes |",
             "|---|---|---|---|---|---|---|---|---|"]
    for k in keys:
        fe, ro = k.split("|")
        vals = {m: np.array([r["runs"][k][m] for r in results]) for m in results[0]["runs"][k]}

        def f(m, d=3):
            return f"{vals[m].mean():.{d}f} ± {vals[m].std():.{d}f}"

        lines.append(f"| {fe} | {ro} | {f('error_x')} | {f('rmse_y', 4)} | {f('rmse_theta', 4)} | {f('ate')} | "
                     f"{vals['points_used'].mean():.0f} | {f('map_on_scatterers')} | {vals['passes'].mean():.1f} |")
    lines += ["", "| classification (GT poses) | precision | recall | true kept |", "|---|---|---|---|"]
    for name in ("full_stmr_final", "full_flagged", "paper_signature_flagged", "paper_signature_stmr_final",
                 "density_r0.5_k10"):
        v = {m: np.array([r["classification"][name][m] for r in results]) for m in ("precision", "recall", "true_kept")}
        lines.append(f"| {name} | " + " | ".join(f"{v[m].mean():.3f} ± {v[m].std():.3f}" for m in v) + " |")
    ps = {m: np.mean([r["classification"]["point_statistics"][m] for r in results])
          for m in ("flagged_false", "reliable_false", "removed")}
    lines += ["", f"point statistics (share of all detections): flagged false {ps['flagged_false']:.1%}, "
              f"reliable false {ps['reliable_false']:.1%}, removed {ps['removed']:.1%}"]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--length", type=float, default=50.0)
    ap.add_argument("--variant", choices=["straight", "shuttle"], default="straight")
    ap.add_argument("--frontends", nargs="+", default=[f.value for f in Frontend])
    ap.add_argument("--out", default="benchmarks/results/multipath")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for s in a.seeds:
        r = run_seed(s, a.length, a.variant, [Frontend(f) for f in a.frontends])
        if not results:
            figures(r, out)
        results.append(r)
    table = summarise(results)
    header = (f"Simulated tunnel ({a.variant}, {a.length:g} m, seeds {a.seeds}); "
              f"`python benchmarks/bench_multipath.py --seeds {' '.join(map(str, a.seeds))} --length {a.length:g} "
              f"--variant {a.variant}`\n\n")
    (out / "table.md").write_text(header + table + "\n", encoding="utf-8")
    clean = [{k: v for k, v in r.items() if k not in ("sim", "trajectories")} for r in results]
    (out / "results.json").write_text(json.dumps({"args": vars(a), "results": clean}, indent=1), encoding="utf-8")
    print(header + table)


if __name__ == "__main__":
    main()
