"""Per-call cost of the online laser and polar-radar SLAM objects: ``LaserSlam.add_scan`` on the Intel CARMEN log
and ``PolarRadarSlam.add_rotation`` on the simulated lake.

    python benchmarks/bench_online_laser_polar.py                       # Intel 910 scans, lake 200 rotations
    python benchmarks/bench_online_laser_polar.py --scans 300 --rotations 60   # quick check

Each object is fed exactly as the replay drivers feed it (``fgslam.drivers.laser`` / ``fgslam.drivers.polar``),
with a wall clock around every call (reading the log is outside it). Reported: p50 / p90 / p99 / max ms per
call, calls per second over the whole log (sum of the calls, ``finish`` included) and the real-time factor
(data duration / SLAM time). The baseline of the same run is the same object with its most expensive stage off
(laser: no loop-closure search; lake: no correlation matching, an odometry-only graph), so the ratio says what
that stage costs per call. The machine is shared: every figure is labelled "loaded" with the 1-minute load
average at the start of each run. The lake is simulated (seed printed); Intel is real data.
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

from fgslam.drivers.laser import LaserRunConfig, synthetic_odometry
from fgslam.io.carmen import read_carmen_log
from fgslam.io.polarlog import read_polar_log
from fgslam.slam.laser import LaserSlam
from fgslam.slam.polar import PolarRadarSlam, PolarSlamConfig
from frontends.sim.lake import LakeConfig, write_lake_log

ROOT = Path(__file__).resolve().parents[1]
INTEL = ROOT.parent / "shared" / "data" / "carmen_corrected_logs_radish" / "intel-corrected.log.gz"


def _stats(per_call: np.ndarray, finish_s: float, duration_s: float) -> dict:
    total = float(per_call.sum() + finish_s)
    return {"calls": int(len(per_call)), "p50_ms": 1e3 * float(np.percentile(per_call, 50)),
            "p90_ms": 1e3 * float(np.percentile(per_call, 90)), "p99_ms": 1e3 * float(np.percentile(per_call, 99)),
            "max_ms": 1e3 * float(per_call.max()), "finish_s": finish_s, "total_s": total,
            "calls_per_s": len(per_call) / total, "real_time_factor": duration_s / total,
            "load_1min": os.getloadavg()[0]}


def bench_laser(path: Path, n_scans: int, loop_closure: bool) -> dict:
    log = read_carmen_log(path)
    cfg = LaserRunConfig(max_scans=n_scans)
    slam_cfg = cfg.slam
    if not loop_closure:
        slam_cfg = replace(slam_cfg, loop_closure=replace(slam_cfg.loop_closure, enabled=False))
    scans = log.scans[:n_scans]
    inc, odo = synthetic_odometry(np.array([s.pose_xyt for s in scans]), slam_cfg)
    stamps = log.scan_times()[:n_scans]
    load = os.getloadavg()[0]
    slam = LaserSlam(slam_cfg, origin_xyt=odo[0])
    per_call = np.zeros(len(scans))
    for k, s in enumerate(scans):
        t0 = time.perf_counter()
        slam.add_scan(stamps[k], s.points_xy, odometry_delta_xyt=inc[k - 1] if k else None)
        per_call[k] = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = slam.finish()
    # the printed stamps (Intel: 0..2691 s) even where repeats make the driver number the scans instead
    out = _stats(per_call, time.perf_counter() - t0, float(np.ptp(log.stamps[:n_scans])))
    out.update(load_1min=load, closures=res.loop_stats["accepted"], queries=res.loop_stats["queries"])
    return out


def bench_lake(log_dir: Path, config: PolarSlamConfig) -> dict:
    log = read_polar_log(log_dir)
    n = len(log)
    scans = [log.scan(k) for k in range(n)]  # read outside the timed calls
    o_t, (g_t, g_r) = log.odometry.stamps, log.gyro
    load = os.getloadavg()[0]
    slam = PolarRadarSlam(log.sensor, config)
    per_call = np.zeros(n)
    io = ig = 0
    for k, s in enumerate(scans):
        t = s.times_s()
        jo = min(int(np.searchsorted(o_t, t[-1])) + 1, len(o_t))
        jg = min(int(np.searchsorted(g_t, t[-1])) + 1, len(g_t))
        kw = dict(odometry_stamps=o_t[io:jo], odometry_xyt=log.odometry.poses_xyt[io:jo],
                  gyro_stamps=g_t[ig:jg], gyro_yaw_rate=g_r[ig:jg]) if config.use_odometry else {}
        io, ig = jo, jg
        az = s.azimuths_rad(log.sensor)
        t0 = time.perf_counter()
        slam.add_rotation(t, az, s.power, **kw)
        per_call[k] = time.perf_counter() - t0
    t0 = time.perf_counter()
    slam.finish()
    ends = log.scan_stamps_us.astype(float) * 1e-6
    out = _stats(per_call, time.perf_counter() - t0, float(ends[-1] - ends[0]) + 1.0 / log.sensor.rotation_hz)
    out["load_1min"] = load
    return out


def _row(name: str, r: dict, base: dict) -> str:
    return (f"| {name} | {r['calls']} | {r['p50_ms']:.1f} | {r['p90_ms']:.1f} | {r['p99_ms']:.1f} | "
            f"{r['max_ms']:.0f} | "
            f"{r['calls_per_s']:.2f} | {r['real_time_factor']:.1f}x | {r['total_s'] / base['total_s']:.2f} | "
            f"{r['load_1min']:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=910, help="Intel scans (910 = the whole log)")
    ap.add_argument("--rotations", type=int, default=200)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--intel", type=Path, default=INTEL, help="intel-corrected.log.gz")
    ap.add_argument("--only", choices=("lake", "laser"), default=None, help="run one part (results.json in --out "
                    "keeps the other part's last figures)")
    ap.add_argument("--out", default="/tmp/bench_online_laser_polar")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    prev = out / "results.json"
    results: dict = json.loads(prev.read_text()) if prev.is_file() and args.only else {}
    if args.only != "laser":
        results["lake_setup"] = {"seed": args.seed, "rotations": args.rotations, "simulated": True}
        log_dir = out / f"lake_{args.rotations}"
        if log_dir.exists():
            shutil.rmtree(log_dir)
        write_lake_log(log_dir, LakeConfig(seed=args.seed, rotations=args.rotations))
        warm = out / "lake_warmup"
        if warm.exists():
            shutil.rmtree(warm)
        write_lake_log(warm, LakeConfig(seed=args.seed, rotations=8))
        bench_lake(warm, PolarSlamConfig())  # numba compile / cache load outside the figures
        results["lake_odometry_only"] = bench_lake(log_dir, PolarSlamConfig(use_matching=False))
        results["lake"] = bench_lake(log_dir, PolarSlamConfig())
        print("lake", results["lake"], flush=True)
    if args.only != "lake":
        if not args.intel.is_file():
            raise SystemExit(f"{args.intel} not found (pass --intel)")
        results["intel_scans"] = args.scans
        results["laser_no_loop_closure"] = bench_laser(args.intel, args.scans, loop_closure=False)
        results["laser"] = bench_laser(args.intel, args.scans, loop_closure=True)
        print("laser", results["laser"], flush=True)
    prev.write_text(json.dumps(results, indent=1) + "\n")
    seed = results.get("lake_setup", {}).get("seed", args.seed)
    head = ("| run | calls | p50 ms | p90 ms | p99 ms | max ms | calls/s | real time | time / baseline | load 1 min |\n"
            "|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    if "lake" in results:
        lines += [_row(f"lake `add_rotation`, odometry-only graph (baseline), simulated seed {seed}",
                       results["lake_odometry_only"], results["lake_odometry_only"]),
                  _row(f"lake `add_rotation`, R-SLAM (default), simulated seed {seed}", results["lake"],
                       results["lake_odometry_only"])]
    if "laser" in results:
        lines += [_row("Intel `add_scan`, no loop closure (baseline)", results["laser_no_loop_closure"],
                       results["laser_no_loop_closure"]),
                  _row("Intel `add_scan`, default (loop closure on)", results["laser"],
                       results["laser_no_loop_closure"])]
    table = "\n".join(lines)
    (out / "table.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
