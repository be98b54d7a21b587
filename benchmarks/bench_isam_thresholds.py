"""Benchmark: iSAM2 relinearisation / wildfire thresholds of the tunnel SLAM against the cost per scan and accuracy.

    PYTHONPATH=$PWD python benchmarks/bench_isam_thresholds.py --length 500 --seed 0 \
        --variants 0.25/0.01 0.05/0.001 0.25/0.001 0.05/0.01 [--json OUT.json]

Each variant ``XY/WILDFIRE`` replays the same simulated straight tunnel (``simulate_tunnel(default_config(seed,
length))``, csm with rail + odometry, every other setting the default) through ``TunnelRadarSlam`` with
``BackendConfig(relinearize_threshold_xy=XY, wildfire_threshold=WILDFIRE)`` (the tunnel default is 0.25/0.01; the
earlier one 0.05/0.001) and prints the CPU cost per ``add_scan`` per tenth of the run, its last / 2nd tenth ratio
("flat" = within 20 %), the iSAM2 update CPU seconds per tenth, CPU throughput (x real time) and Error_X / RMSE_Y /
RMSE_θ against the simulated ground truth. Same process, same log: compare the ratios, not absolute times.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_online import replay  # noqa: E402

from fgslam.slam.tunnel import TunnelSlamConfig  # noqa: E402
from frontends.sim.tunnel import default_config, simulate_tunnel  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--length", type=float, default=200.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", nargs="+", default=["0.25/0.01", "0.05/0.001"])
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    try:
        variants = {v: tuple(float(x) for x in v.split("/", 1)) for v in args.variants}
    except ValueError:
        ap.error(f"--variants take XY/WILDFIRE numbers, e.g. 0.25/0.01, got {args.variants}")
    if any(len(t) != 2 for t in variants.values()):
        ap.error(f"--variants take XY/WILDFIRE numbers, e.g. 0.25/0.01, got {args.variants}")
    log = simulate_tunnel(default_config(seed=args.seed, length=args.length)).log
    out = {"simulated": {"seed": args.seed, "length_m": args.length}, "runs": {}}
    for v, (xy, wildfire) in variants.items():
        cfg = TunnelSlamConfig()
        cfg = replace(cfg, backend=replace(cfg.backend, relinearize_threshold_xy=xy, wildfire_threshold=wildfire))
        r = replay(log, cfg)
        out["runs"][v] = r
        print(f"{v}: CPU {r['cpu_x_real_time']:.1f}x real time, last/2nd tenth {r['cpu_flat_ratio']:.2f}, "
              f"ms per tenth {' '.join(f'{t:.2f}' for t in r['cpu_per_tenth_ms'])}, iSAM2 s per tenth "
              f"{' '.join(f'{t:.1f}' for t in r['update_cpu_s_per_tenth'])}, Error_X {r['error_x']:.3f} m, "
              f"RMSE_Y {r['rmse_y']:.4f} m, RMSE_θ {r['rmse_theta']:.4f} rad", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
