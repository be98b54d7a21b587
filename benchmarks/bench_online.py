"""Benchmark: the online tunnel radar SLAM fed scan by scan (simulated tunnels, seed 0, straight).

    PYTHONPATH=$PWD python benchmarks/bench_online.py --lengths 50 500 --base /tmp/base \
        --out benchmarks/results/online_latency.json

Per length: per-call latency of ``TunnelRadarSlam.add_scan`` (p50 / p99 / max over all calls, and over the calls
that complete a keyframe), whole-log throughput as a multiple of real time (log duration / replay wall time), the
per-call time against the scan index (mean per tenth of the run; "flat" = last tenth within 20 % of the second),
all both as wall time and as this process's CPU time (``time.process_time``: on a shared machine the wall time
follows the other jobs' load, the CPU time much less),
the iSAM2 update share of it, and the peak number of finished submaps kept. ``--bias-model inflated-noise`` runs
without the shared odometry-scale variable and ``--scale-freeze-m M`` freezes it after M metres (the diagnosis of
the growth). ``--base DIR`` (a checkout of the
commit before the online core, e.g. ``git archive 4dad50f | tar -x -C /tmp/base``) also runs the old batch
pipeline on the same log in a subprocess, so the ratio old/new comes from the same run. Timings on a shared,
loaded machine: compare ratios, not absolute numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fgslam.drivers.tunnel import radar_metrics
from fgslam.slam.tunnel import OdometryBiasModel, TunnelRadarSlam, TunnelSlamConfig
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel

_OLD = """
import sys, time
from frontends.sim.tunnel import default_config, simulate_tunnel
from fgslam.pipeline import RadarPipelineConfig, run_radar_pipeline
log = simulate_tunnel(default_config(seed=0, length=float(sys.argv[1]))).log
t0, c0 = time.perf_counter(), time.process_time()
r = run_radar_pipeline(log, RadarPipelineConfig())
print(time.perf_counter() - t0, time.process_time() - c0)
"""


def replay(log, cfg: TunnelSlamConfig) -> dict:
    sensor = RadarSensorModel.from_meta(log.sensor)
    slam = TunnelRadarSlam(cfg, sensor, log.mount_xyt, rail=log.rail)
    upd = []
    orig = slam.backend.update

    def timed_update():
        t = time.perf_counter()
        orig()
        upd.append(time.perf_counter() - t)

    slam.backend.update = timed_update
    odo = log.odometry.poses_xyt
    lat = np.zeros(log.n_scans)
    cpu = np.zeros(log.n_scans)
    key = np.zeros(log.n_scans, dtype=bool)
    kept = 0
    t0 = time.perf_counter()
    for k in range(log.n_scans):
        rows = log.scan_rows(k)
        ts, tc = time.perf_counter(), time.process_time()
        est = slam.add_scan(log.scan_stamps[k], log.range[rows], log.azimuth[rows], log.rcs[rows], log.doppler[rows],
                            odo[k])
        lat[k] = time.perf_counter() - ts
        cpu[k] = time.process_time() - tc
        key[k] = est.keyframe
        kept = max(kept, len(slam.submaps.finished))
    ts = time.perf_counter()
    slam.finish()
    finish_s = time.perf_counter() - ts
    wall = time.perf_counter() - t0
    duration = float(log.scan_stamps[-1] - log.scan_stamps[0])
    tenths = [float(np.mean(c)) * 1e3 for c in np.array_split(lat, 10)]
    tenths_cpu = [float(np.mean(c)) * 1e3 for c in np.array_split(cpu, 10)]
    m = radar_metrics(slam.trajectory(), log.groundtruth)
    upd_t = [float(np.sum(c)) for c in np.array_split(np.asarray(upd), 10)]
    kf = lat[key]
    return {
        "scans": int(log.n_scans), "duration_s": duration, "wall_s": wall, "finish_s": finish_s,
        "x_real_time": duration / wall,
        "p50_ms": float(np.percentile(lat, 50) * 1e3), "p99_ms": float(np.percentile(lat, 99) * 1e3),
        "max_ms": float(lat.max() * 1e3),
        "keyframe_p50_ms": float(np.percentile(kf, 50) * 1e3), "keyframe_p99_ms": float(np.percentile(kf, 99) * 1e3),
        "per_tenth_ms": tenths, "flat_ratio": tenths[-1] / tenths[1],
        "cpu_p50_ms": float(np.percentile(cpu, 50) * 1e3), "cpu_p99_ms": float(np.percentile(cpu, 99) * 1e3),
        "cpu_keyframe_p99_ms": float(np.percentile(cpu[key], 99) * 1e3), "cpu_total_s": float(cpu.sum()),
        "cpu_x_real_time": duration / max(float(cpu.sum()), 1e-9),
        "cpu_per_tenth_ms": tenths_cpu, "cpu_flat_ratio": tenths_cpu[-1] / tenths_cpu[1],
        "update_s_per_tenth": upd_t, "max_finished_submaps_kept": int(kept),
        "error_x": m["error_x"], "rmse_y": m["rmse_y"], "ate": m["ate"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", type=float, nargs="+", default=[50.0])
    ap.add_argument("--bias-model", default=OdometryBiasModel.SCALE_FACTOR.value,
                    choices=[m.value for m in OdometryBiasModel])
    ap.add_argument("--scale-freeze-m", type=float, default=0.0, help="OdometryConfig.scale_freeze_m (0: never)")
    ap.add_argument("--base", default=None, help="checkout of the pre-online commit (runs the old batch pipeline)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = TunnelSlamConfig()
    cfg = replace(cfg, odometry=replace(cfg.odometry, bias_model=OdometryBiasModel(args.bias_model),
                                        scale_freeze_m=args.scale_freeze_m))
    results = {"simulated": {"seed": 0, "variant": "straight"}, "bias_model": args.bias_model,
               "scale_freeze_m": args.scale_freeze_m, "runs": {}}
    for length in args.lengths:
        log = simulate_tunnel(default_config(seed=0, length=length)).log
        r = replay(log, cfg)
        if args.base:
            out = subprocess.run([sys.executable, "-c", _OLD, str(length)], capture_output=True, text=True,
                                 env={**os.environ, "PYTHONPATH": args.base}, cwd=args.base, check=True)
            wall, cpu = (float(v) for v in out.stdout.strip().splitlines()[-1].split())
            r["old_pipeline_s"], r["old_pipeline_cpu_s"] = wall, cpu
            r["new_over_old"] = r["wall_s"] / wall
            r["new_over_old_cpu"] = r["cpu_total_s"] / cpu
        results["runs"][f"{length:g} m"] = r
        print(f"{length:g} m (simulated, seed 0): {r['scans']} scans, {r['x_real_time']:.1f}x real time, add_scan p50 "
              f"{r['p50_ms']:.2f} ms p99 {r['p99_ms']:.1f} ms (keyframes p99 {r['keyframe_p99_ms']:.1f} ms), "
              f"CPU p50 {r['cpu_p50_ms']:.2f} ms p99 {r['cpu_p99_ms']:.1f} ms, {r['cpu_x_real_time']:.1f}x real time in CPU, "
              f"CPU per-tenth ms {['%.2f' % v for v in r['cpu_per_tenth_ms']]}, flat ratio {r['cpu_flat_ratio']:.2f}, "
              f"Error_X {r['error_x']:.3f} m ATE {r['ate']:.3f} m"
              + (f", old pipeline CPU {r['old_pipeline_cpu_s']:.1f} s vs {r['cpu_total_s']:.1f} s" if args.base else ""),
              flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
