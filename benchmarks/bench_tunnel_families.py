"""Multipath classification across the simulated tunnel families: tuned-on vs held-out (simulated data only).

    PYTHONPATH=$PWD python benchmarks/bench_tunnel_families.py --seeds 3 --length 50 --pipeline-seeds 2 \
        --out benchmarks/results/tunnel_families_table.md --json benchmarks/results/tunnel_families.json

Families and seeds (``frontends.sim.tunnel.FAMILIES``): every threshold of ``MultipathConfig`` was chosen on the
``TUNED_ON`` families with seeds ``first_seed .. first_seed + 99``; this benchmark reports on seeds
``first_seed + 500 ..`` of every family, so even the tuned-on rows use seeds never looked at while tuning, and the
``HELD_OUT`` families were never used to choose anything.

Per log: the full classification (STMR, Doppler evidence as the revision's first pass has it) against labels.csv,
(a) on the ground-truth poses and (b) on the pipeline's own pass-1 poses (scan-to-submap CSM with rail + odometry,
``fgslam.slam.tunnel.replay_log``; also its Error_X along the rail) for the first ``--pipeline-seeds`` seeds.
Metrics: precision of the false class (detections classified ``false`` that are not real static scatterers: ghosts,
clutter, mirror images and moving objects), recall of ghosts + clutter + mirrors, share of true detections kept
(not classified ``false``), share of moving-object detections classified ``false``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fgslam.drivers.tunnel import radar_metrics
from fgslam.slam.multipath import MultipathRunConfig, doppler_track, shadow_mask_of_log
from fgslam.slam.tunnel import TunnelSlamConfig, replay_log
from frontends.multipath import DetectionClass, Evidence, MultipathConfig, classify_detections
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import FAMILIES, ScattererKind, family_config, simulate_tunnel

TUNED_ON = ("default", "wide", "parking")
HELD_OUT = ("narrow", "harsh", "stopgo", "curved")
REPORT_SEED_OFFSET = 500
GHOSTS = ("multipath", "clutter", "mirror")


def rates(classes: np.ndarray, klass: np.ndarray) -> dict:
    flag = classes == DetectionClass.FALSE
    real = klass == "true"
    ghosts = np.isin(klass, GHOSTS)
    moving = klass == "moving"
    return {
        "precision": float(np.sum(flag & ~real) / max(int(flag.sum()), 1)),
        "recall": float(np.sum(flag & ghosts) / max(int(ghosts.sum()), 1)),
        "true_kept": float(np.mean(~flag[real])) if real.any() else float("nan"),
        "moving_flagged": float(np.mean(flag[moving])) if moving.any() else float("nan"),
    }


# the rule that dropped a true detection, in this order of precedence (a detection with several bits counts once)
LOSS_RULES = (("Doppler", Evidence.DOPPLER), ("behind a wall", Evidence.BEHIND_WALL),
              ("shadowed", Evidence.SHADOWED), ("faint echo", Evidence.ECHO))


def losses(cls, lab, scene) -> dict:
    """Which rule classified the true static detections ``false``: share of all true detections per rule (first
    match of :data:`LOSS_RULES`, then "signature only" = NARROW_ANGLE / SPARSE and nothing else: STMR could have
    rescued them), and per rule the count per scatterer kind (from the simulator's scene; labels score only)."""
    real = lab.klass == "true"
    lost = real & (cls.classes == DetectionClass.FALSE)
    kinds = np.array([k.value for k in ScattererKind])
    kind = np.where(lab.scatterer >= 0, kinds[scene.kind[np.maximum(lab.scatterer, 0)]], "none")
    left = lost.copy()
    out = {}
    for name, bit in LOSS_RULES + (("signature only", Evidence.signature()),):
        hit = left & ((cls.evidence & int(bit)) != 0)
        left &= ~hit
        names, counts = np.unique(kind[hit], return_counts=True)
        out[name] = {"share": float(hit.sum() / max(int(real.sum()), 1)),
                     "kinds": {str(n): int(c) for n, c in sorted(zip(names, counts), key=lambda t: -t[1])}}
    return out


def classify(log, poses: np.ndarray, model: RadarSensorModel, config: MultipathConfig, rail_walls: bool = True):
    run = MultipathRunConfig()
    track = doppler_track(log, run.doppler, model, use=~shadow_mask_of_log(log, model, run.pipeline))
    return classify_detections(log.scan, log.range, log.azimuth, log.rcs, poses, log.mount_xyt, model, config,
                               doppler_inlier=track.inlier, track_direction=log.rail.direction,
                               rail=log.rail if rail_walls else None)


def run_log(family: str, seed: int, length: float, with_pipeline: bool, config: MultipathConfig,
            variant: str = "straight", rail_walls: bool = True, before: MultipathConfig | None = None,
            diagnose: bool = False) -> dict:
    sim = simulate_tunnel(family_config(family, seed, variant, length=length))
    log, lab = sim.log, sim.labels
    model = RadarSensorModel.from_meta(log.sensor)
    row = {"family": family, "seed": seed, "false_share": float(np.mean(lab.klass != "true")),
           "detections": int(log.n_detections)}
    c = classify(log, log.groundtruth.poses_xyt, model, config, rail_walls)
    row["gt"] = rates(c.classes, lab.klass)
    if diagnose:
        row["gt_losses"] = losses(c, lab, sim.scene)
    if before is not None:  # the same log classified by the "before" configuration, in the same run
        cb = classify(log, log.groundtruth.poses_xyt, model, before, rail_walls)
        row["gt_before"] = rates(cb.classes, lab.klass)
        if diagnose:
            row["gt_before_losses"] = losses(cb, lab, sim.scene)
    row["classify_s"] = c.timings["total_s"]
    cfg = sim.config
    row["true_azimuth_scale"] = float(cfg.detection.azimuth_sigma_scale)
    row["true_cap"] = int(cfg.detection.max_detections)
    row["azimuth_scale"] = c.noise.azimuth_scale if c.noise is not None else None
    row["range_sigma"] = c.noise.range_sigma if c.noise is not None else None
    row["detection_cap"] = c.detection.cap if c.detection is not None else None
    if with_pipeline:
        t0 = time.perf_counter()
        res = replay_log(log, TunnelSlamConfig())
        row["csm_s"] = time.perf_counter() - t0
        row["csm"] = radar_metrics(res.trajectory, log.groundtruth, log.rail.direction, rail=log.rail)
        cp = classify(log, res.trajectory.poses_xyt, model, config, rail_walls)
        row["pipeline"] = rates(cp.classes, lab.klass)
        if before is not None:
            row["pipeline_before"] = rates(classify(log, res.trajectory.poses_xyt, model, before, rail_walls).classes,
                                           lab.klass)
    return row


def _fmt(values: list[float], worst) -> str:
    v = np.asarray([x for x in values if np.isfinite(x)])
    if len(v) == 0:
        return "-"
    return f"{v.mean():.3f} / {worst(v):.3f}"


def table(rows: list[dict], poses: str) -> list[str]:
    out = [
        f"| family | split | seeds | false share | precision (mean / worst) | recall ghosts+clutter+mirrors "
        f"(mean / worst) | true kept (mean / worst) | moving flagged (mean / worst) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for fam in TUNED_ON + HELD_OUT:
        rs = [r for r in rows if r["family"] == fam and poses in r]
        if not rs:
            continue
        split = "tuned-on" if fam in TUNED_ON else "held-out"
        seeds = ",".join(str(r["seed"]) for r in rs)
        m = [r[poses] for r in rs]
        out.append(
            f"| {fam} | {split} | {seeds} | {np.mean([r['false_share'] for r in rs]):.2f} | "
            f"{_fmt([x['precision'] for x in m], np.min)} | {_fmt([x['recall'] for x in m], np.min)} | "
            f"{_fmt([x['true_kept'] for x in m], np.min)} | {_fmt([x['moving_flagged'] for x in m], np.min)} |"
        )
    for split, fams in (("tuned-on", TUNED_ON), ("held-out", HELD_OUT)):
        m = [r[poses] for r in rows if r["family"] in fams and poses in r]
        if m:
            out.append(
                f"| **all {split}** | | {len(m)} logs | | {_fmt([x['precision'] for x in m], np.min)} | "
                f"{_fmt([x['recall'] for x in m], np.min)} | {_fmt([x['true_kept'] for x in m], np.min)} | |"
            )
    return out


def before_after_table(rows: list[dict], poses: str) -> list[str]:
    """Per family: precision / recall / true kept of the ``before`` configuration → the current one (mean / worst
    over the seeds), both measured on the same logs in the same run."""
    out = ["| family | split | seeds | precision before → after (mean / worst) | recall before → after | "
           "true kept before → after |", "|---|---|---|---|---|---|"]
    groups = [(f, [f]) for f in TUNED_ON + HELD_OUT] + [("**all tuned-on**", list(TUNED_ON)),
                                                       ("**all held-out**", list(HELD_OUT))]
    for name, fams in groups:
        rs = [r for r in rows if r["family"] in fams and poses in r and poses + "_before" in r]
        if not rs:
            continue
        split = "" if name.startswith("**") else ("tuned-on" if name in TUNED_ON else "held-out")
        seeds = f"{len(rs)} logs" if name.startswith("**") else ",".join(str(r["seed"]) for r in rs)
        cells = [f"{_fmt([r[poses + '_before'][k] for r in rs], np.min)} → {_fmt([r[poses][k] for r in rs], np.min)}"
                 for k in ("precision", "recall", "true_kept")]
        out.append(f"| {name} | {split} | {seeds} | " + " | ".join(cells) + " |")
    return out


def frontend_table(runs: Path, seeds: dict[str, list[int]], a: str = "stmr-csm", b: str = "csm") -> list[str]:
    """Markdown table of ``a`` against ``b`` per family from the ``report.json`` of ``fgslam run`` outputs named
    ``RUNS/<frontend>_<family>_<seed>`` (Error_X m, RMSE_Y mm, RMSE_θ mrad; mean / worst over the seeds present for
    both; how many seeds ``a`` is lower on each)."""
    out = [f"| family | split | seeds | Error_X {b} (mean / worst) | Error_X {a} | RMSE_Y {b} (mm) | RMSE_Y {a} (mm) | "
           f"RMSE_θ {b} (mrad) | RMSE_θ {a} (mrad) | {a} lower (X / Y / θ) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    keys = (("error_x", 1.0), ("rmse_y", 1e3), ("rmse_theta", 1e3))
    for fam in TUNED_ON + HELD_OUT:
        got = []
        for seed in seeds.get(fam, []):
            pa, pb = runs / f"{a}_{fam}_{seed}" / "report.json", runs / f"{b}_{fam}_{seed}" / "report.json"
            if pa.exists() and pb.exists():
                got.append((seed, json.loads(pa.read_text())["metrics"], json.loads(pb.read_text())["metrics"]))
        if not got:
            continue
        cells = []
        for k, f in keys:
            for i in (2, 1):
                v = np.array([g[i][k] for g in got]) * f
                cells.append(f"{v.mean():.3f} / {v.max():.3f}")
        wins = "/".join(str(sum(g[1][k] < g[2][k] for g in got)) for k, _ in keys)
        split = "tuned-on" if fam in TUNED_ON else "held-out"
        out.append(f"| {fam} | {split} | {','.join(str(g[0]) for g in got)} | " + " | ".join(cells)
                   + f" | {wins} of {len(got)} |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--families", nargs="+", default=list(TUNED_ON + HELD_OUT))
    ap.add_argument("--seeds", type=int, default=3, help="seeds per family (from first_seed + 500)")
    ap.add_argument("--pipeline-seeds", type=int, default=1, help="of those, how many also run the pipeline")
    ap.add_argument("--length", type=float, default=50.0)
    ap.add_argument("--variant", choices=["straight", "shuttle"], default="straight")
    ap.add_argument("--seed-offset", type=int, default=REPORT_SEED_OFFSET, help="first seed = first_seed + this")
    ap.add_argument("--family-offset", nargs="*", default=[], metavar="FAMILY=OFFSET",
                    help="per-family seed offsets overriding --seed-offset (e.g. harsh=600: fresh seeds of a family "
                         "whose report seeds were looked at)")
    ap.add_argument("--datasheet", action="store_true",
                    help="the classifier before the sensor estimates: datasheet azimuth table, plain in-view hit ratio")
    ap.add_argument("--before-no-echo", action="store_true",
                    help="also classify every log without the faint-echo test (the classifier before it) and print a "
                         "before → after table measured in the same run")
    ap.add_argument("--multipath", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="MultipathConfig fields of the classifier measured (YAML values, e.g. shadow_max_excess=3)")
    ap.add_argument("--before-defaults", action="store_true",
                    help="also classify every log with MultipathConfig() defaults and print a before → after table "
                         "measured in the same run (with --multipath: the defaults against the overrides)")
    ap.add_argument("--world-walls", action="store_true",
                    help="fit walls in the world frame even on a curved rail (the behaviour before track-frame walls)")
    ap.add_argument("--diagnose", action="store_true",
                    help="per log, which rule classified the true detections false (share, scatterer kinds; "
                         "ground-truth poses)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/tunnel_families_table.md"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--reuse", type=Path, default=None,
                    help="results JSON of an earlier run: its rows of the families not run now go into the table")
    ap.add_argument("--frontend-table", type=Path, default=None, metavar="RUNS",
                    help="only print the stmr-csm vs csm table from RUNS/<frontend>_<family>_<seed>/report.json "
                         "(the report seeds of --seeds/--seed-offset/--family-offset)")
    args = ap.parse_args()
    offsets = {k: int(v) for k, v in (x.split("=", 1) for x in args.family_offset)}
    if args.frontend_table is not None:
        seeds = {f: list(range(FAMILIES[f].first_seed + offsets.get(f, args.seed_offset),
                               FAMILIES[f].first_seed + offsets.get(f, args.seed_offset) + args.seeds))
                 for f in args.families}
        print("\n".join(frontend_table(args.frontend_table, seeds)))
        return
    import yaml

    from fgslam.config import from_dict

    overrides = {k: yaml.safe_load(v) for k, v in (x.split("=", 1) for x in args.multipath)}
    config = MultipathConfig(estimate_noise=False, detection_model=False) if args.datasheet else MultipathConfig()
    if overrides:
        config = from_dict(MultipathConfig, overrides, "multipath", base=config)
    before = replace(config, use_echo=False) if args.before_no_echo else (MultipathConfig() if args.before_defaults
                                                                          else None)
    rows = []
    if args.reuse is not None:
        rows = [r for r in json.loads(args.reuse.read_text(encoding="utf-8")) if r["family"] not in args.families]
    for fam in args.families:
        first = FAMILIES[fam].first_seed + offsets.get(fam, args.seed_offset)
        for i, seed in enumerate(range(first, first + args.seeds)):
            r = run_log(fam, seed, args.length, i < args.pipeline_seeds, config, args.variant, not args.world_walls,
                        before, args.diagnose)
            rows.append(r)
            msg = (f"{fam} {seed}: gt prec {r['gt']['precision']:.3f} rec {r['gt']['recall']:.3f} "
                   f"kept {r['gt']['true_kept']:.3f} | azimuth scale {r['azimuth_scale']} (true "
                   f"{r['true_azimuth_scale']:g}), cap {r['detection_cap']} (true {r['true_cap']})")
            if "gt_before" in r:
                msg += (f" | before: prec {r['gt_before']['precision']:.3f} rec {r['gt_before']['recall']:.3f} "
                        f"kept {r['gt_before']['true_kept']:.3f}")
            if "pipeline" in r:
                msg += (f" | pipeline prec {r['pipeline']['precision']:.3f} rec {r['pipeline']['recall']:.3f} "
                        f"kept {r['pipeline']['true_kept']:.3f} | csm Error_X {r['csm']['error_x']:.3f} m")
            print(msg, flush=True)
            for key in ("gt_before_losses", "gt_losses") if args.diagnose else ():
                if key in r:
                    print(f"  lost true ({'before' if 'before' in key else 'measured'}): " + "; ".join(
                        f"{k} {v['share']:.4f} ({', '.join(f'{n} {c}' for n, c in list(v['kinds'].items())[:4])})"
                        for k, v in r[key].items()), flush=True)
    lines = [
        "# Multipath classification per tunnel family (simulated)",
        "",
        f"Simulated tunnels (frontends.sim.tunnel families), {args.length:g} m {args.variant} drive (the curved "
        f"family bends), seeds from first_seed + {args.seed_offset}. Tuned-on families: {', '.join(TUNED_ON)}; "
        "held-out "
        f"(never used to choose a threshold): {', '.join(HELD_OUT)}. Classifier: "
        + ("datasheet noise, plain hit ratio" if args.datasheet else "`MultipathConfig()` defaults (STMR)")
        + (f" with {', '.join(args.multipath)}" if args.multipath else "")
        + ". Goals on held-out families: precision >= 0.85, recall >= 0.80, true kept >= 0.95.",
        "",
        "Command: `PYTHONPATH=$PWD python benchmarks/bench_tunnel_families.py --families "
        + " ".join(args.families) + f" --seeds {args.seeds} --pipeline-seeds {args.pipeline_seeds} "
        f"--length {args.length:g} --variant {args.variant} --seed-offset {args.seed_offset}"
        + (f" --family-offset {' '.join(args.family_offset)}" if args.family_offset else "")
        + (" --datasheet" if args.datasheet else "") + (" --world-walls" if args.world_walls else "")
        + (" --before-no-echo" if args.before_no_echo else "") + (" --before-defaults" if args.before_defaults else "")
        + (f" --multipath {' '.join(args.multipath)}" if args.multipath else "") + "`"
        + (f" (other families' rows from `{args.reuse}`)" if args.reuse else ""),
        "",
        "## On ground-truth poses",
        "",
        *table(rows, "gt"),
        "",
        "## On the pipeline's own pass-1 poses (csm, rail + odometry)",
        "",
        *table(rows, "pipeline"),
        "",
        "csm Error_X (along the rail) of those pass-1 runs: "
        + ", ".join(f"{r['family']} {r['seed']} {r['csm']['error_x']:.3f} m" for r in rows if "csm" in r),
    ]
    if before is not None:
        what = "no faint-echo test" if args.before_no_echo else "`MultipathConfig()` defaults"
        lines += ["", f"## Before ({what}) → after, same logs, same run: ground-truth poses", "",
                  *before_after_table(rows, "gt"), "", "## Before → after on the pass-1 poses", "",
                  *before_after_table(rows, "pipeline")]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1), encoding="utf-8")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
