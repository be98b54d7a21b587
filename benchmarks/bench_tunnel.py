"""Benchmark: scans per second of the tunnel radar SLAM (replayed scan by scan) on the default simulated tunnel, and where the time goes.

    python benchmarks/bench_tunnel.py [--length 50] [--seed 0] [--frontend csm] [--scans-per-frame 5] [--doppler]
                                      [--profile]

Measured (simulated seed 0, 50 m, 1965 scans, 2-core machine shared with other jobs), see the tunnel note:
csm (keyframes of 5 scans, shadow gate) 0.064 m Error_X at 273 scans/s wall, 405 per CPU second (loaded); before
keyframes 0.605 m at 15 scans/s.

Goal (issue 4): >= 170 scans/s (10x the ARS408's 17 Hz) on the 2-core reference machine. The run is single-threaded.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time

from fgslam.drivers.tunnel import radar_metrics, run_log
from fgslam.slam.tunnel import FrontendKind, TunnelSlamConfig
from frontends.sim.tunnel import default_config, simulate_tunnel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--length", type=float, default=50.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frontend", default="csm", choices=[f.value for f in FrontendKind if "mr" not in f.value])
    ap.add_argument("--scans-per-frame", type=int, default=TunnelSlamConfig().scans_per_frame)
    ap.add_argument("--doppler", action="store_true", help="add Doppler ego-velocity factors between keyframes")
    ap.add_argument("--profile", action="store_true", help="print the top cProfile entries")
    args = ap.parse_args()
    t0 = time.perf_counter()
    sim = simulate_tunnel(default_config(seed=args.seed, length=args.length))
    t_sim = time.perf_counter() - t0
    log = sim.log
    cfg = TunnelSlamConfig(frontend=FrontendKind(args.frontend), scans_per_frame=args.scans_per_frame,
                              use_doppler=args.doppler)
    prof = cProfile.Profile() if args.profile else None
    if prof:
        prof.enable()
    t1, c1 = time.perf_counter(), time.process_time()
    res = run_log(log, cfg)
    t_run, c_run = time.perf_counter() - t1, time.process_time() - c1
    if prof:
        prof.disable()
    m = radar_metrics(res.trajectory, log.groundtruth)
    print(f"simulated tunnel seed {args.seed}, {args.length:g} m: {log.n_scans} scans, {log.n_detections} detections "
          f"(simulation {t_sim:.2f} s)")
    print(f"{args.frontend}: {t_run:.2f} s wall ({c_run:.2f} s CPU) = {log.n_scans / t_run:.1f} scans/s "
          f"({log.n_scans / c_run:.1f} per CPU second) = {log.n_scans / t_run / log.rate_hz:.2f}x real time; "
          f"per scan mean {1000 * res.per_scan_s.mean():.1f} ms, first/last 10% "
          f"{1000 * res.per_scan_s[: log.n_scans // 10].mean():.1f} / {1000 * res.per_scan_s[-log.n_scans // 10 :].mean():.1f} ms")
    print("metrics:", {k: round(v, 4) for k, v in m.items()})
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(15)
        print(s.getvalue())


if __name__ == "__main__":
    main()
