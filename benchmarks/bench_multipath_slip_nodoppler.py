"""The encoder slip gate on a radar without Doppler (simulated tunnels only): the stop-and-go family's logs with the
Doppler column removed (NaN), csm with rail + odometry, ``odometry.slip.match_window_x`` off / on.

    PYTHONPATH=$PWD python benchmarks/bench_multipath_slip_nodoppler.py --runs stopgo:5700,5701 default:0 \
        --window 1.0 --gate 5 --json /tmp/slip.json

Without a Doppler fit the default slip gate (encoder against the Doppler displacement) never flags a step, so such
a run is the gate-off run. With ``match_window_x`` the keyframe is matched once more against its submap in a
widened x window; a match ahead of the encoder's prediction by more than ``match_gate_sigmas`` σ (its own surface
covariance plus the encoder's) flags the step (``fgslam.slam.tunnel.SlipGateConfig``). Per log: Error_X (m),
RMSE_Y, RMSE_θ, and the flagged steps scored against the simulated slips (ground truth, scoring only: a step is a
slip when the encoder lost more than 1 cm in it; ``bench_tunnel_drift.slip_truth`` / ``slip_scores``).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.bench_tunnel_drift import slip_scores, slip_truth
from fgslam.drivers.tunnel import radar_metrics
from fgslam.slam.tunnel import TunnelSlamConfig, replay_log
from frontends.sim.tunnel import family_config, simulate_tunnel


def run_log(family: str, seed: int, length: float, window: float, gate: float) -> list[dict]:
    sim = simulate_tunnel(family_config(family, seed, length=length))
    log = sim.log
    no_doppler = replace(log, doppler=np.full(log.n_detections, np.nan))
    rows = []
    for name, w in (("off", 0.0), ("match", window)):
        cfg = TunnelSlamConfig()
        cfg = replace(cfg, odometry=replace(cfg.odometry, slip=replace(cfg.odometry.slip, match_window_x=w,
                                                                       match_gate_sigmas=gate)))
        t0 = time.process_time()
        res = replay_log(no_doppler, cfg)
        cpu = time.process_time() - t0
        m = radar_metrics(res.trajectory, log.groundtruth, rail=log.rail)
        rows.append({"family": family, "seed": seed, "length": length, "variant": name, "window": w, "gate": gate,
                     "error_x": m["error_x"], "rmse_y": m["rmse_y"], "rmse_theta": m["rmse_theta"], "cpu_s": cpu,
                     "slip": slip_scores(slip_truth(sim, log, cfg.scans_per_frame), res.slip_keys,
                                         cfg.scans_per_frame)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", required=True, help="family:seed,seed,... (e.g. stopgo:5700,5701)")
    ap.add_argument("--length", type=float, default=50.0)
    ap.add_argument("--window", type=float, default=1.0, help="odometry.slip.match_window_x of the 'match' run (m)")
    ap.add_argument("--gate", type=float, default=5.0, help="odometry.slip.match_gate_sigmas")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rows = []
    print("| log | Error_X off → match (m) | flagged | true slip steps | hits | lost m (share in flagged) |")
    print("|---|---|---|---|---|---|")
    for item in args.runs:
        family, seeds = item.split(":")
        for seed in (int(s) for s in seeds.split(",")):
            off, on = run_log(family, seed, args.length, args.window, args.gate)
            rows += [off, on]
            s = on["slip"]
            print(f"| {family} {seed} | {off['error_x']:.3f} → {on['error_x']:.3f} | {s['flagged_steps']} | "
                  f"{s['true_steps']} | {s['hits']} | {s['lost_m']:.3f} ({s['lost_share_flagged']:.2f}) |", flush=True)
            if args.json:
                args.json.write_text(json.dumps(rows, indent=1), encoding="utf-8")


if __name__ == "__main__":
    main()
