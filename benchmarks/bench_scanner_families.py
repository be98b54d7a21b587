"""Two-sensor scanners on named scene families (issue 17): map F1 per technique (lateration, ASR ≈ 0, calibrated ASR
with the learnt and with the nominal calibration), the learnt vs true sensor errors, and SLAM vs odometry.

Run:  python benchmarks/bench_scanner_families.py [--families NAME ...] [--max-poses N] [--scans-per-pose K]
Writes benchmarks/results/scanner_families.md and scanner_families.json. Everything is simulated
(frontends.sim.hallway.simulate_family_log); the seed of every run is in the table. Defaults may only be chosen on
the tuned-on families; the held-out families are reported, never tuned on (frontends.scanners.families).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fgslam.drivers.hallway import run_hallway_log  # noqa: E402
from fgslam.io.hallwaylog import read_hallway_log, write_hallway_log  # noqa: E402
from frontends.scanners.families import FAMILIES, Role, family  # noqa: E402
from frontends.sim.hallway import simulate_family_log  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
TECHS = ("lateration", "asr", "asr_calibrated", "asr_calibrated_nominal")
GOAL = {"hallway": 0.80, "room": 0.85}


def run_one(name: str, seed: int, max_poses: int, scans: int, cache: Path | None = None) -> dict:
    t0 = time.perf_counter()
    where = cache / f"{name}_{seed}" if cache is not None else None
    if where is not None and (where / "meta.yaml").is_file() and max_poses == 0 and scans == 2:
        log = read_hallway_log(where)  # the same simulation, written earlier by this script
    else:
        log = simulate_family_log(name, seed, max_poses=max_poses, scans_per_pose=scans)
        if where is not None and max_poses == 0 and scans == 2:
            write_hallway_log(where, log)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = run_hallway_log(log)
    t_run = time.perf_counter() - t0
    m = res.metrics
    fam = family(name)
    row = {"family": name, "kind": fam.kind, "role": fam.role.value, "seed": seed, "poses": log.n_poses,
           "rows": log.n_rows, "sim_s": round(t_sim, 1), "run_s": round(t_run, 1)}
    for t in TECHS:
        row[f"f1_{t}"] = m[t]["f1"]
        row[f"precision_{t}"] = m[t]["precision"]
        row[f"recall_{t}"] = m[t]["recall"]
    row["mean_wall_distance_lateration"] = m["lateration"]["mean_wall_distance"]
    row["mean_wall_distance_asr"] = m["asr"]["mean_wall_distance"]
    c = m["asr_calibration"]
    row.update({f"cal_{k}": v for k, v in c.items()})
    s = m["slam"]
    row.update({"slam_ate": s["ate_rmse"], "odometry_ate": s["odometry"]["ate_rmse"], "slam_stopped": s["stopped"],
                "slam_reason": s["reason"], "slam_used_matches": s["used_matches"], "slam_steps": s["steps"],
                "slam_rejected_gate": s["rejected_gate"], "slam_rejected_information": s["rejected_information"],
                "consistency_slam": s.get("consistency_slam", float("nan")),
                "consistency_odometry": s.get("consistency_odometry", float("nan")),
                "consistency_pairs": s.get("consistency_pairs", 0)})
    print(f"{name} seed {seed}: {log.n_poses} poses, sim {t_sim:.0f} s, run {t_run:.0f} s; F1 lat {row['f1_lateration']:.3f} "
          f"asr {row['f1_asr']:.3f} cal {row['f1_asr_calibrated']:.3f} (nominal {row['f1_asr_calibrated_nominal']:.3f}); "
          f"boresight {c['boresight_error_deg']:+.2f} (true {c['true_boresight_error_deg']:+.2f}) gain "
          f"{c['gain_mismatch_db']:+.2f} (true {c['true_gain_mismatch_db']:+.2f}); SLAM {s['ate_rmse']:.3f} vs odometry "
          f"{s['odometry']['ate_rmse']:.3f} m{' (stopped)' if s['stopped'] else ''}", flush=True)
    return row


def _fmt(v: float) -> str:
    return f"{v:.3f}"


def table(rows: list[dict], cmd: str) -> str:
    lines = [
        "# Two-sensor scanners on scene families (simulated)", "",
        f"Command: `{cmd}`", "",
        "All numbers simulated (`frontends.sim.hallway.simulate_family_log`, seeds in the table). F1: plain 0.2 m "
        "tolerance on cell centres, precision over every occupied cell of the map, recall over the true geometry "
        "visible within 4 m of a scan pose; grid extent from the measurements. `ASR-cal` uses the calibration "
        "learnt from the log (sensor 1's boresight and gain, each only when the data support it), `nominal` the "
        "datasheet pair. SLAM: position RMSE against the true poses (m); `stopped` = too few constraints or not "
        "more consistent than odometry (label-free: lateration points of non-adjacent poses within 0.1 m, "
        "`consistency` column = SLAM / odometry), the odometry is returned and flagged.", "",
        "| family | role | seed | poses | F1 lateration | F1 ASR≈0 | F1 ASR-cal (learnt) | F1 ASR-cal (nominal) | "
        "better | ASR > lateration? | boresight est / true (deg) | gain est / true (dB) | calibration used | "
        "SLAM / odometry RMSE (m) | consistency SLAM / odometry | SLAM |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f = {t: r[f"f1_{t}"] for t in ("lateration", "asr", "asr_calibrated")}
        best = max(f, key=f.get)
        used = "+".join([k for k, u in (("boresight", r["cal_boresight_used"]), ("gain", r["cal_gain_used"])) if u]) or "none"
        slam = "stopped" if r["slam_stopped"] else ("better" if r["slam_ate"] < r["odometry_ate"] else "WORSE")
        lines.append(
            f"| {r['family']} | {r['role']} | {r['seed']} | {r['poses']} | {_fmt(r['f1_lateration'])} | {_fmt(r['f1_asr'])} | "
            f"{_fmt(r['f1_asr_calibrated'])} | {_fmt(r['f1_asr_calibrated_nominal'])} | {best} | "
            f"{'yes' if r['f1_asr'] > r['f1_lateration'] else 'no'} ({r['f1_asr'] - r['f1_lateration']:+.3f}) | "
            f"{r['cal_boresight_error_deg']:+.2f} / {r['cal_true_boresight_error_deg']:+.2f} | "
            f"{r['cal_gain_mismatch_db']:+.2f} / {r['cal_true_gain_mismatch_db']:+.2f} | {used} | "
            f"{r['slam_ate']:.3f} / {r['odometry_ate']:.3f} | {r['consistency_slam']:.3f} / "
            f"{r['consistency_odometry']:.3f} | {slam} |")
    lines += ["", "Per family (mean over its seeds):", "",
              "| family | role | F1 lateration | F1 ASR≈0 | F1 ASR-cal | F1 ASR-cal nominal | best technique F1 | goal | "
              "paper's claim ASR > lateration | SLAM / odometry RMSE (m) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for fam in FAMILIES:
        rs = [r for r in rows if r["family"] == fam.name]
        if not rs:
            continue
        mean = {t: float(np.mean([r[f"f1_{t}"] for r in rs])) for t in TECHS}
        best_t = max(("lateration", "asr", "asr_calibrated"), key=lambda t: mean[t])
        goal = GOAL[fam.kind]
        claim = "reproduced" if mean["asr"] > mean["lateration"] else "refuted"
        goal_txt = f">= {goal:.2f}: {'met' if mean[best_t] >= goal else 'NOT met'}" if fam.role is Role.HELD_OUT else "(tuned-on)"
        lines.append(
            f"| {fam.name} | {fam.role.value} | {mean['lateration']:.3f} | {mean['asr']:.3f} | {mean['asr_calibrated']:.3f} | "
            f"{mean['asr_calibrated_nominal']:.3f} | {mean[best_t]:.3f} ({best_t}) | {goal_txt} | {claim} "
            f"({mean['asr'] - mean['lateration']:+.3f}) | {np.mean([r['slam_ate'] for r in rs]):.3f} / "
            f"{np.mean([r['odometry_ate'] for r in rs]):.3f} |")
    stopped = [r for r in rows if r["slam_stopped"]]
    if stopped:
        lines += ["", "SLAM stopped (odometry returned and flagged in report.json):", ""]
        lines += [f"- {r['family']} seed {r['seed']}: {r['slam_reason']}" for r in stopped]
    lines += ["", "Calibration reasons:", ""]
    lines += [f"- {r['family']} seed {r['seed']}: {r['cal_reason']}" for r in rows]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", nargs="+", default=[f.name for f in FAMILIES])
    ap.add_argument("--max-poses", type=int, default=0, help="0 = every pose of the family")
    ap.add_argument("--scans-per-pose", type=int, default=2)
    ap.add_argument("--out", default=str(RESULTS / "scanner_families"))
    ap.add_argument("--cache", default=None, help="directory to keep/reuse the simulated logs (default: none)")
    ap.add_argument("--seeds", nargs="+", type=int, default=None,
                    help="seeds for every family instead of the family's own (e.g. fresh seeds 201 202)")
    ap.add_argument("--simulate-only", action="store_true", help="only write the logs into --cache")
    args = ap.parse_args()
    cache = Path(args.cache) if args.cache else None
    if args.simulate_only:
        if cache is None:
            ap.error("--simulate-only needs --cache")
        for name in args.families:
            for seed in family(name).seeds:
                if not (cache / f"{name}_{seed}" / "meta.yaml").is_file():
                    write_hallway_log(cache / f"{name}_{seed}", simulate_family_log(name, seed))
                    print(f"simulated {name} seed {seed}", flush=True)
        return 0
    rows = []
    for name in args.families:
        for seed in args.seeds or family(name).seeds:
            rows.append(run_one(name, seed, args.max_poses, args.scans_per_pose, cache))
    cmd = "python benchmarks/bench_scanner_families.py " + " ".join(sys.argv[1:])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1, default=float))
    md = table(rows, cmd.strip())
    out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
