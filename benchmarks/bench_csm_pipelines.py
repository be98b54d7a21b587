"""Does the laser pipeline still need its covariance-scale factors with the self-calibrating matcher?

Run:  PYTHONPATH=$PWD python benchmarks/bench_csm_pipelines.py [--logs intel aces] [--families default harsh]
      [--scales 4 1] [--data DIR] [--out FILE]   (appends rows to FILE, default
      benchmarks/results/csm_pipelines.json; prints a markdown table)

For each log, odometry-noise family (``default`` = ``OdometryNoiseConfig()``, ``harsh`` =
``OdometryNoiseConfig.harsh()``: 3 % scale error, 0.5 deg/m heading bias, slips; both seed 0, synthetic noise on
the corrected poses) and covariance scale ``s`` (``LaserFrontendConfig.covariance_scale`` and
``CsmLoopMatcherConfig.covariance_scale`` both set to ``s``; 4 is today's default): ATE against the log's corrected
poses (GMapping output, not independent ground truth) and closure precision (an accepted closure is right when it
agrees with the corrected poses within 0.3 m / 3 deg, ``bench_carmen.closure_precision``). Wall times are on a
loaded 2-core machine.

``--time-laser 80 [--code-root DIR]``: wall time of the laser pipeline (defaults) on the first 80 scans of Intel,
with this checkout's code or with DIR's (``git worktree add /tmp/old 4dad50f``; run both in the same session).

``--tunnel-seeds 0 1``: the radar tunnel pipeline (``run_radar_pipeline`` on ``simulate_tunnel(default_config(seed,
length=50))``, simulated) with ``MatchingConfig.covariance_scale`` in ``--tunnel-scales`` (5 is today's default):
the seed paper's Error_X / Error_Y and ATE against the simulated ground truth.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
if "--code-root" in sys.argv:  # time another checkout's fgslam/frontends (e.g. the matcher before issue 15)
    sys.path.insert(0, sys.argv[sys.argv.index("--code-root") + 1])

from bench_carmen import LOGS, closure_precision  # noqa: E402
from fgslam.io.carmen import read_carmen_log  # noqa: E402
from fgslam.pipeline_laser import LaserPipelineConfig, LaserSlamPipeline  # noqa: E402
from frontends.odometry_noise import OdometryNoiseConfig  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "csm_pipelines.json"
FAMILIES = ("default", "harsh")


def family(name: str) -> OdometryNoiseConfig:
    return OdometryNoiseConfig.harsh() if name == "harsh" else OdometryNoiseConfig()


def run(name: str, family_name: str, scale: float, logs: Path = LOGS) -> dict:
    log = read_carmen_log(logs / f"{name}-corrected.log.gz")
    cfg = LaserPipelineConfig()
    cfg = dataclasses.replace(
        cfg, odometry=family(family_name),
        frontend=dataclasses.replace(cfg.frontend, covariance_scale=scale),
        loop_matcher=dataclasses.replace(cfg.loop_matcher, covariance_scale=scale))
    t0 = time.perf_counter()
    r = LaserSlamPipeline(cfg).run(log)
    return {"log": name, "family": family_name, "covariance_scale": scale, "ate_m": r.metrics["ate_rmse_m"],
            "odometry_ate_m": r.metrics["odometry_ate_rmse_m"], "accepted": r.loop_stats["accepted"],
            "closure_precision": closure_precision(r), "wall_s": time.perf_counter() - t0}


def run_tunnel(seed: int, scale: float) -> dict:
    from fgslam.pipeline import RadarPipelineConfig, radar_metrics, run_radar_pipeline
    from frontends.sim.tunnel import default_config, simulate_tunnel

    log = simulate_tunnel(default_config(seed=seed, length=50.0)).log
    cfg = RadarPipelineConfig()
    cfg = dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, covariance_scale=scale))
    t0 = time.perf_counter()
    res = run_radar_pipeline(log, cfg)
    m = radar_metrics(res.trajectory, log.groundtruth)
    return {"tunnel_seed": seed, "covariance_scale": scale, "wall_s": time.perf_counter() - t0,
            **{k: float(v) for k, v in m.items()}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", nargs="*", default=["intel", "aces"])
    ap.add_argument("--families", nargs="+", default=list(FAMILIES))
    ap.add_argument("--scales", nargs="+", type=float, default=[4.0, 1.0])
    ap.add_argument("--tunnel-seeds", nargs="*", type=int, default=[])
    ap.add_argument("--tunnel-scales", nargs="+", type=float, default=[5.0, 1.0])
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--time-laser", type=int, default=0, help="only time the first N scans of Intel")
    ap.add_argument("--code-root", default=None, help="checkout whose fgslam/frontends are imported")
    ap.add_argument("--data", type=Path, default=LOGS, help="folder of the corrected logs (a worktree: "
                    "/work/shared/data/carmen_corrected_logs_radish)")
    args = ap.parse_args()
    out = args.out
    if args.time_laser:
        log = read_carmen_log(args.data / "intel-corrected.log.gz")
        cfg = dataclasses.replace(LaserPipelineConfig(), max_scans=args.time_laser)
        t0 = time.perf_counter()
        LaserSlamPipeline(cfg).run(log)
        import frontends.csm

        print(f"{args.time_laser} Intel scans: {time.perf_counter() - t0:.1f} s wall ({frontends.csm.__file__})")
        return 0
    rows = json.loads(out.read_text()) if out.is_file() else []
    for seed in args.tunnel_seeds:
        for scale in args.tunnel_scales:
            row = run_tunnel(seed, scale)
            rows.append(row)
            out.write_text(json.dumps(rows, indent=1, default=float) + "\n")
            print({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
    for name in args.logs:
        for fam in args.families:
            for scale in args.scales:
                row = run(name, fam, scale, args.data)
                rows.append(row)
                out.write_text(json.dumps(rows, indent=1, default=float) + "\n")
                p = row["closure_precision"]
                print(f"| {name} | {fam} | {scale:g} | {row['odometry_ate_m']:.3f} | {row['ate_m']:.3f} | "
                      f"{row['accepted']} | {p['accepted_false']} | {p['precision']} | {row['wall_s']:.0f} |",
                      flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
