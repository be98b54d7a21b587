"""``fgslam demo``: simulate the default tunnel, run every front-end, print the comparison table, write figures."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from fgslam.config import save_yaml
from fgslam.errors import ConfigError
from fgslam.outputs import output_dir, prepare_output_dir, write_json
from fgslam.drivers.tunnel import detections_world, radar_metrics, run_log, write_radar_outputs, write_revised_outputs
from fgslam.slam.multipath import Frontend, MultipathRunConfig, run_revised
from fgslam.slam.tunnel import FrontendKind, TunnelSlamConfig
from frontends.sim.tunnel import default_config, simulate_tunnel, write_tunnel_simulation

# (label, front-end, use odometry, use rail, Doppler velocity factors)
DEMO_RUNS: tuple[tuple[str, FrontendKind, bool, bool, bool], ...] = (
    ("odometry", FrontendKind.ODOMETRY, True, False, False),
    ("csm-s2s (no odo, no rail)", FrontendKind.CSM_S2S, False, False, False),
    ("csm-s2s", FrontendKind.CSM_S2S, True, True, False),
    ("csm (radar+rail)", FrontendKind.CSM, False, True, False),
    ("ekf", FrontendKind.EKF, True, True, False),
    ("csm", FrontendKind.CSM, True, True, False),
    ("csm + doppler", FrontendKind.CSM, True, True, True),
)
# the multipath revision loop (fgslam.slam.multipath), rail + odometry
DEMO_REVISED: tuple[str, ...] = ("htmr-csm", "stmr-csm", "stmr-csm-doppler")


def _dirname(label: str) -> str:
    return label.replace(" ", "_").replace("(", "").replace(")", "").replace(",", "").replace("+", "_")


def run_demo(out: str | Path, seed: int = 0, length: float = 50.0, quiet: bool = False, force: bool = False,
             lake_rotations: int = 200, lake_seed: int = 7) -> dict:
    """Simulate the tunnel (seed ``seed``), run every front-end into ``out/<name>``, write ``out/summary.json``,
    ``out/table.md`` and the figures; then (unless ``lake_rotations`` is 0) the R-SLAM lake section into
    ``out/lake``. Return the summary. Results are simulated and labelled with the seed."""
    out = prepare_output_dir(out, force)
    sim = simulate_tunnel(default_config(seed=seed, length=length))
    write_tunnel_simulation(out / "log", sim, force=True)
    log = sim.log
    rows, trajs = [], {}
    for label, fe, odo, rail, doppler in DEMO_RUNS:
        cfg = TunnelSlamConfig(frontend=fe, use_odometry=odo, use_rail=rail, use_doppler=doppler)
        res = run_log(log, cfg, progress=not quiet)
        rep = write_radar_outputs(out / _dirname(label), log, res, cfg, force=True)
        m = radar_metrics(res.trajectory, log.groundtruth)
        rows.append({"name": label, **m, "run_time_s": float(res.total_s), "scans_per_s": rep["timings"]["scans_per_s"]})
        trajs[label] = res.trajectory
    for name in DEMO_REVISED:
        t0 = time.perf_counter()
        mcfg = MultipathRunConfig()
        rres = run_revised(log, Frontend(name), mcfg, progress=not quiet)
        total = time.perf_counter() - t0  # every pass and classification
        write_revised_outputs(out / _dirname(name), log, rres, mcfg, Frontend(name), force=True)
        m = radar_metrics(rres.final.trajectory, log.groundtruth)
        rows.append({"name": f"{name} ({rres.passes} passes)", **m, "run_time_s": total,
                     "scans_per_s": log.n_scans / max(total, 1e-9)})
        trajs[name] = rres.final.trajectory
    table = _table(rows, seed, length, log)
    (out / "table.md").write_text(table + "\n", encoding="utf-8")
    _figures(out, sim, trajs)
    summary = {
        "simulated": {"seed": int(seed), "length_m": float(length), "scans": int(log.n_scans),
                      "detections": int(log.n_detections), "false_share": sim.labels.false_share()},
        "runs": rows,
    }
    if lake_rotations > 0:
        from fgslam.drivers.polar import run_lake_demo

        report = run_lake_demo(out / "lake", rotations=lake_rotations, seed=lake_seed, force=True, progress=not quiet)
        summary["lake"] = {"simulated": {"seed": int(lake_seed), "rotations": int(lake_rotations)},
                           "metrics": report["metrics"]}
        table += "\n\n" + _lake_table(report["metrics"], lake_seed, lake_rotations)
        (out / "table.md").write_text(table + "\n", encoding="utf-8")
    write_json(out / "summary.json", summary)
    save_yaml(out / "demo_config.yaml", {"seed": seed, "length": length, "lake_rotations": lake_rotations,
                                          "lake_seed": lake_seed,
                                          "runs": [r[0] for r in DEMO_RUNS] + list(DEMO_REVISED)})
    return {"summary": summary, "table": table}


def _lake_table(metrics: dict, seed: int, rotations: int) -> str:
    """R-SLAM vs odometry + gyro on the simulated lake, against ground truth (and GPS where valid)."""
    head = (f"R-SLAM on the simulated lake (seed {seed}, {rotations} rotations)\n\n"
            "| Name | ATE vs truth (m) | ATE anchored (m) | drift (%) | ATE vs GPS (m) |\n|---|---|---|---|---|\n")
    lines = []
    gt, gps = metrics.get("groundtruth", {}), metrics.get("gps", {})
    for name, label in (("odometry", "odometry + gyro"), ("slam", "R-SLAM")):
        if name not in gt:
            continue
        g = gt[name]
        v = gps.get(name, {}).get("ate_rmse_m", float("nan"))
        lines.append(f"| {label} | {g['ate_rmse_m']:.2f} | {g.get('ate_rmse_anchored_m', float('nan')):.2f} | "
                     f"{g.get('drift_pct', float('nan')):.1f} | {v:.2f} |")
    return head + "\n".join(lines)


def _table(rows: list[dict], seed: int, length: float, log) -> str:
    head = f"Simulated tunnel (seed {seed}, {length:g} m, {log.n_scans} scans, {log.n_detections} detections)\n\n"
    lines = ["| Name | Error_X (m) | RMSE_Y (m) | RMSE_θ (rad) | ATE (m) | run time (s) | scans/s |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        speed = f"{r['scans_per_s']:.0f}" if r["run_time_s"] > 1e-3 else "–"  # dead reckoning takes no time
        lines.append(f"| {r['name']} | {r['error_x']:.3f} | {r['rmse_y']:.4f} | {r['rmse_theta']:.4f} | {r['ate']:.3f} | "
                     f"{r['run_time_s']:.1f} | {speed} |")
    return head + "\n".join(lines)


def _figures(out: Path, sim, trajs: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log, gt = sim.log, sim.log.groundtruth
    world, _ = detections_world(log, gt)
    fig, ax = plt.subplots(figsize=(13, 5))
    colours = {"true": "k", "multipath": "r", "mirror": "b", "clutter": "g"}
    for c, col in colours.items():
        sel = sim.labels.klass == c
        ax.plot(world[sel, 0], world[sel, 1], ".", ms=1, color=col, label=f"{c} ({sel.mean():.0%})")
    ax.plot(gt.poses_xyt[:, 0], gt.poses_xyt[:, 1], "m-", lw=1, label="rail (truth)")
    ax.set_aspect("equal")
    ax.set_title(f"All detections on the true trajectory (simulated, seed {sim.config.seed})")
    ax.legend(markerscale=8, fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "detections_map.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    k = np.arange(len(gt))
    for label, tr in trajs.items():
        e = tr.poses_xyt - gt.poses_xyt
        axes[0].plot(k, e[:, 0], lw=1, label=label)
        axes[1].plot(k, e[:, 1], lw=1, label=label)
        axes[2].plot(k, np.arctan2(np.sin(e[:, 2]), np.cos(e[:, 2])), lw=1, label=label)
    axes[0].set_ylabel("x error (m)")
    axes[1].set_ylabel("Y error (m)")
    axes[2].set_ylabel("θ error (rad)")
    axes[2].set_xlabel("scan")
    axes[1].set_ylim(-0.2, 0.2)
    axes[2].set_ylim(-0.05, 0.05)
    axes[0].legend(fontsize=7, ncol=3)
    axes[0].set_title(f"Per-scan errors (simulated, seed {sim.config.seed})")
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(11, 4))
    ax.plot(gt.poses_xyt[:, 0], gt.poses_xyt[:, 1], "k-", lw=2, label="ground truth")
    for label, tr in trajs.items():
        ax.plot(tr.poses_xyt[:, 0], tr.poses_xyt[:, 1], lw=1, label=label)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_ylim(-0.3, 0.3)
    ax.legend(fontsize=7, ncol=3)
    ax.set_title("Trajectories vs truth (simulated)")
    fig.tight_layout()
    fig.savefig(out / "trajectories.png", dpi=110)
    plt.close(fig)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulate the default tunnel, run every front-end and compare them")
    p.add_argument("--out", default="fgslam-demo", help="output directory (default ./fgslam-demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--length", type=float, default=50.0, help="track length in m")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--force", action="store_true", help="overwrite an earlier demo in --out")
    p.add_argument("--lake-rotations", type=int, default=200,
                   help="rotations of the R-SLAM lake section (0 skips it; the benchmark uses 1000)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    if args.lake_rotations < 0:
        raise ConfigError(f"--lake-rotations must be >= 0, got {args.lake_rotations}")
    with output_dir(args.out, force=args.force) as tmp:  # moved into place when every run is written
        res = run_demo(tmp, seed=args.seed, length=args.length, quiet=args.quiet, force=True,
                       lake_rotations=args.lake_rotations)
    print(res["table"])
    print(f"figures and per-run outputs in {args.out}")
    return 0


