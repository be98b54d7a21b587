"""Two-sensor rotating radar scanners (seed paper 002): corner-reflector error vs eq. 6, map quality per technique
over seeds, SLAM with unknown poses, and the inverse-sensor-model kernel (numba vs numpy).

Run:  python benchmarks/bench_scanners.py [--quick] [--seeds 1 2 3]
Writes benchmarks/results/scanners_reflector.csv/.png, scanners_maps.csv, scanners_bench.json and scanners_tables.md.
Everything is simulated (seeded); the seed of every run is in the tables.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fgslam.grid import GridSpec, InverseSensorModel, LogOddsGrid, beam_cells  # noqa: E402
from fgslam.io.hallwaylog import RIG_LATERATION, HallwayScene, ScannerMeta  # noqa: E402
from fgslam.drivers.hallway import run_hallway_log  # noqa: E402
from fgslam.slam.scanners import TECHNIQUES  # noqa: E402
from frontends.scanners.cycles import cycle_table  # noqa: E402
from frontends.scanners.lateration import lateration_points  # noqa: E402
from frontends.scanners.radar import FmcwRadarModel  # noqa: E402
from frontends.scanners.scene import corner_reflector_rcs_dbsm, office_scene  # noqa: E402
from frontends.sim.hallway import HallwaySimConfig, simulate_hallway_log, simulate_scene_log  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def reflector_experiment(distances: list[float], seed: int) -> list[dict]:
    """Corner reflector at several distances (bearing 15° off the platform x axis), in the office (clutter) and in
    an empty scene; error of the two-circle fixes and of the regression vs the eq. 6 prediction."""
    rows = []
    pose = np.array([-0.5, 0.0, 0.0])
    model = FmcwRadarModel()
    for where in ("office", "empty"):
        for i, dist in enumerate(distances):
            xy = pose[:2] + dist * np.array([np.cos(np.radians(15)), np.sin(np.radians(15))])
            if where == "office":
                if not (-3.3 < xy[0] < 3.3 and -2.3 < xy[1] < 2.3):
                    continue
                scene = office_scene(tuple(xy), model.wavelength)
            else:
                scene = HallwayScene("empty", np.zeros((0, 4)), (), (), np.array([[xy[0], xy[1], 0.0]]), ("corner_reflector",),
                                     np.array([corner_reflector_rcs_dbsm(0.1, model.wavelength)]), ("swerling0",), {})
            cfg = HallwaySimConfig(scene="office", seed=seed + i, radar=model)
            log = simulate_scene_log(scene, pose[None], cfg)
            lp = lateration_points(cycle_table(log, RIG_LATERATION), model)
            both = (log.labels[lp.rows[:, 0]] == "corner_reflector") & (log.labels[lp.rows[:, 1]] == "corner_reflector")
            local = xy - pose[:2]
            e_raw = lp.raw_xy[both] - local
            sel = both & lp.accepted
            e_reg = lp.points_xy[sel] - local
            # σ_R per fix (the larger of the two sensors' SNR-based sigmas) for the exact first-order prediction
            alpha = lp.alpha[both]
            sigma_r = lp.sigma_pd[both] * np.sin(alpha)
            exact = sigma_r / (np.sqrt(2.0) * np.sin(alpha / 2.0))
            major = lambda e: float(np.sqrt(np.linalg.eigvalsh(e.T @ e / len(e)).max())) if len(e) > 2 else float("nan")
            rows.append({
                "scene": where,
                "seed": seed + i,
                "distance_m": round(float(dist), 3),
                "n_fixes": int(both.sum()),
                "n_accepted": int(sel.sum()),
                "alpha_deg_mean": float(np.degrees(alpha.mean())) if both.any() else float("nan"),
                "sigma_r_mean_m": float(sigma_r.mean()) if both.any() else float("nan"),
                "eq6_sigma_pd_m": float(lp.sigma_pd[both].mean()) if both.any() else float("nan"),
                "first_order_major_m": float(exact.mean()) if both.any() else float("nan"),
                "measured_major_raw_m": major(e_raw),
                "measured_rms_raw_m": float(np.sqrt(np.mean(np.sum(e_raw**2, 1)))) if len(e_raw) else float("nan"),
                "measured_major_regression_m": major(e_reg),
                "measured_bias_regression_m": float(np.hypot(*e_reg.mean(axis=0))) if len(e_reg) else float("nan"),
            })
    return rows


def plot_reflector(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for where, mk in (("empty", "o"), ("office", "s")):
        r = [x for x in rows if x["scene"] == where]
        d = [x["distance_m"] for x in r]
        ax.plot(d, [x["measured_major_raw_m"] for x in r], mk + "-", label=f"measured, two-circle fixes ({where})")
        ax.plot(d, [x["measured_major_regression_m"] for x in r], mk + ":", label=f"measured, E-assoc. + regression ({where})")
    r = [x for x in rows if x["scene"] == "empty"]
    d = [x["distance_m"] for x in r]
    ax.plot(d, [x["eq6_sigma_pd_m"] for x in r], "k--", lw=2, label="eq. 6: σ_R / sin α")
    ax.plot(d, [x["first_order_major_m"] for x in r], "k-.", label="first order: σ_R / (√2 sin(α/2))")
    ax.set_xlabel("corner reflector distance [m]")
    ax.set_ylabel("position error, major axis (1σ) [m]")
    ax.set_yscale("log")
    ax.set_title("Lateration error vs eq. 6 (simulated, 0.8 m baseline)")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def map_runs(seeds: list[int], max_poses: int) -> list[dict]:
    rows = []
    for seed in seeds:
        t0 = time.perf_counter()
        log = simulate_hallway_log(HallwaySimConfig(scene="hallway", seed=seed, max_poses=max_poses))
        t_sim = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = run_hallway_log(log)
        t_run = time.perf_counter() - t0
        m = res.metrics
        for tech in (t.value for t in TECHNIQUES):
            row = {"seed": seed, "technique": tech, "sim_s": round(t_sim, 1), "run_s": round(t_run, 1)}
            row.update({k: m[tech][k] for k in ("precision", "recall", "f1", "mean_wall_distance", "n_points", "point_ghost_rate")})
            if tech == "lateration":
                row.update({k: m[tech][k] for k in ("ghost_rate_before", "ghost_rate_after", "candidates", "accepted")})
            rows.append(row)
        s = m["slam"]
        rows.append({
            "seed": seed, "technique": f"slam({s['technique']})", "sim_s": round(t_sim, 1), "run_s": round(t_run, 1),
            "precision": s["map"]["precision"], "recall": s["map"]["recall"], "f1": s["map"]["f1"],
            "mean_wall_distance": s["map"]["mean_wall_distance"], "ate_rmse": s["ate_rmse"],
            "odometry_ate_rmse": s["odometry"]["ate_rmse"], "odometry_map_f1": s["odometry_map"]["f1"],
            "agreement_f1_with_known_pose_map": s["map_agreement_with_known_pose_map"]["f1"],
            "slam_stopped": float(s["stopped"]),
        })
        c = m["asr_calibration"]
        print(f"seed {seed}: learnt boresight {c['boresight_error_deg']:+.2f} deg (true {c['true_boresight_error_deg']:+.2f}), "
              f"gain {c['gain_mismatch_db']:+.2f} dB (true {c['true_gain_mismatch_db']:+.2f}); {c['reason']}")
        print(f"seed {seed}: sim {t_sim:.1f} s, pipeline {t_run:.1f} s, lateration F1 {m['lateration']['f1']:.3f}, "
              f"asr F1 {m['asr']['f1']:.3f}, SLAM ATE {s['ate_rmse']:.3f} m (odometry {s['odometry']['ate_rmse']:.3f} m)")
    return rows


def ism_benchmark(n_beams: int) -> dict:
    rng = np.random.default_rng(0)
    spec = GridSpec(-12.0, -12.0, 0.1, 240, 240)
    args = (rng.normal(size=(n_beams, 2)), rng.uniform(-np.pi, np.pi, n_beams), rng.uniform(1, 8, n_beams),
            rng.uniform(0, np.radians(5), n_beams))
    m = InverseSensorModel(max_range=12.0)
    out = {"n_beams": n_beams, "grid": "240x240 @ 0.1 m", "half_width": "uniform 0-5 deg", "range": "uniform 1-8 m"}
    beam_cells(spec, args[0][:10], args[1][:10], args[2][:10], args[3][:10], m, use_numba=True)  # compile
    for nb in (False, True):
        g = LogOddsGrid(spec)
        t0 = time.perf_counter()
        g.update_cells(*beam_cells(spec, *args, m, use_numba=nb))
        out["numba_s" if nb else "numpy_s"] = time.perf_counter() - t0
    out["speedup"] = out["numpy_s"] / out["numba_s"]
    return out


def _agg(rows: list[dict], tech: str, key: str) -> str:
    v = np.array([r[key] for r in rows if r["technique"] == tech and key in r], dtype=float)
    if len(v) == 0:
        return "-"
    return f"{v.mean():.3f} ± {v.std():.3f}" if len(v) > 1 else f"{v[0]:.3f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer distances, one seed, 6 hallway poses")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    args = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    distances = [1.0, 2.0, 3.0] if args.quick else [1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 5.0, 7.0, 9.0]
    seeds = args.seeds[:1] if args.quick else args.seeds
    max_poses = 6 if args.quick else 0

    refl = reflector_experiment(distances, seed=100)
    with (RESULTS / "scanners_reflector.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(refl[0]))
        w.writeheader()
        w.writerows(refl)
    plot_reflector(refl, RESULTS / "scanners_reflector.png")

    maps = map_runs(seeds, max_poses)
    keys = sorted({k for r in maps for k in r}, key=lambda k: (k not in ("seed", "technique"), k))
    with (RESULTS / "scanners_maps.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(maps)
    ism = ism_benchmark(2000 if args.quick else 20000)
    (RESULTS / "scanners_bench.json").write_text(json.dumps({"ism": ism, "seeds": seeds, "quick": args.quick}, indent=2))

    lines = [f"Simulated hallway, seeds {seeds} (mean ± std over seeds), plain tolerance 0.2 m (precision over every occupied cell, recall over the geometry visible within 4 m of a pose), 0.1 m cells, grid extent from the measurements.", "",
             "| technique | precision | recall | F1 | mean wall distance (m) | points | point ghost rate |",
             "|---|---|---|---|---|---|---|"]
    for tech in (t.value for t in TECHNIQUES):
        lines.append(f"| {tech} | " + " | ".join(_agg(maps, tech, k) for k in
                     ("precision", "recall", "f1", "mean_wall_distance", "n_points", "point_ghost_rate")) + " |")
    lines += ["", "| lateration ghost rate before E(x,y) | after |", "|---|---|",
              f"| {_agg(maps, 'lateration', 'ghost_rate_before')} | {_agg(maps, 'lateration', 'ghost_rate_after')} |", ""]
    slam_tech = [r["technique"] for r in maps if r["technique"].startswith("slam")][0]
    lines += ["| SLAM (unknown poses) | ATE RMSE (m) | odometry ATE RMSE (m) | map F1 | odometry-pose map F1 | agreement F1 with known-pose map | share stopped |",
              "|---|---|---|---|---|---|---|",
              f"| {slam_tech} | {_agg(maps, slam_tech, 'ate_rmse')} | {_agg(maps, slam_tech, 'odometry_ate_rmse')} | "
              f"{_agg(maps, slam_tech, 'f1')} | {_agg(maps, slam_tech, 'odometry_map_f1')} | "
              f"{_agg(maps, slam_tech, 'agreement_f1_with_known_pose_map')} | {_agg(maps, slam_tech, 'slam_stopped')} |", ""]
    lines += ["Corner reflector (bearing 15°, platform at (-0.5, 0)), 1σ major axis of the error:", "",
              "| scene | distance (m) | fixes | α (deg) | σ_R (m) | eq. 6 σ_PD (m) | first-order (m) | measured two-circle (m) | measured after E + regression (m) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in refl:
        lines.append(f"| {r['scene']} | {r['distance_m']} | {r['n_fixes']} | {r['alpha_deg_mean']:.1f} | {r['sigma_r_mean_m']:.3f} | "
                     f"{r['eq6_sigma_pd_m']:.3f} | {r['first_order_major_m']:.3f} | {r['measured_major_raw_m']:.3f} | "
                     f"{r['measured_major_regression_m']:.3f} |")
    lines += ["", f"Inverse sensor model, {ism['n_beams']} beams ({ism['grid']}), loaded machine, same run: numpy {ism['numpy_s']:.2f} s, "
              f"numba {ism['numba_s']:.2f} s, speed-up {ism['speedup']:.1f}x"]
    (RESULTS / "scanners_tables.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
