"""Cholesky (the default, with its QR fallback) against QR for the whole session, on the same simulated tunnel logs
in the same process (issue 16, benchmarks/results/memory.md 2026-12-18 g).

    PYTHONPATH=$PWD python benchmarks/bench_factorization.py --seeds 0 500 501 541 --length 50 [--repeats 2]
        [--family default] [--json OUT.json]

Per log (``simulate_tunnel(family_config(family, seed, length=length))``; simulated, straight) the
default ``TunnelSlamConfig`` is replayed with ``backend.factorization`` CHOLESKY and QR, alternately ``--repeats``
times (CPU time: ``time.process_time`` of the replay; the ratio QR / CHOLESKY is of the medians, measured in the
same run), then Error_X / RMSE_Y of each against the ground truth, and the QR fallbacks of the CHOLESKY runs. Also
the CPU time of the QR determinacy check (``Backend._qr_refusal``, run on every QR update that adds variables).
Times are on a shared machine: label them "loaded".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

from fgslam import backend as backend_module
from fgslam.drivers.tunnel import radar_metrics
from fgslam.slam.tunnel import TunnelSlamConfig, replay_log
from frontends.sim.tunnel import family_config, simulate_tunnel

_check_s = [0.0]


def _timed_check(original):
    def check(self, isam, keys, staged):
        t = time.process_time()
        try:
            return original(self, isam, keys, staged)
        finally:
            _check_s[0] += time.process_time() - t

    return check


def one_log(seed: int, length: float, family: str, repeats: int) -> dict:
    log = simulate_tunnel(family_config(family, seed, length=length)).log
    base = TunnelSlamConfig()
    row: dict = {"seed": seed, "family": family, "length_m": length, "scans": int(log.n_scans)}
    cpu: dict[str, list[float]] = {"CHOLESKY": [], "QR": []}
    for _ in range(repeats):
        for fac in ("CHOLESKY", "QR"):
            run_cfg = dataclasses.replace(base, backend=dataclasses.replace(base.backend, factorization=fac))
            _check_s[0] = 0.0
            t = time.process_time()
            result = replay_log(log, run_cfg)
            cpu[fac].append(time.process_time() - t)
            m = radar_metrics(result.trajectory, log.groundtruth, log.rail.direction, rail=log.rail)
            row[fac] = {"error_x": m["error_x"], "rmse_y": m["rmse_y"], "fallbacks": result.backend.n_qr_fallbacks,
                        "check_cpu_s": _check_s[0]}
    for fac in cpu:
        row[fac]["cpu_s"] = statistics.median(cpu[fac])
    row["qr_over_cholesky_cpu"] = row["QR"]["cpu_s"] / row["CHOLESKY"]["cpu_s"]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 500, 501, 541])
    ap.add_argument("--length", type=float, default=50.0)
    ap.add_argument("--family", default="default")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json")
    args = ap.parse_args()
    backend_module.Backend._qr_refusal = _timed_check(backend_module.Backend._qr_refusal)
    replay_log(simulate_tunnel(family_config("default", 0, length=5.0)).log, TunnelSlamConfig())  # warm-up (numba)
    rows = []
    print("| family | seed | length | scans | CPU Cholesky (s) | CPU QR (s) | QR / Cholesky | QR check (s) | "
          "Error_X Chol / QR (m) | RMSE_Y Chol / QR (m) | fallbacks |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        r = one_log(seed, args.length, args.family, args.repeats)
        rows.append(r)
        c, q = r["CHOLESKY"], r["QR"]
        print(f"| {r['family']} | {seed} | {r['length_m']:g} m | {r['scans']} | {c['cpu_s']:.2f} | {q['cpu_s']:.2f} | "
              f"{r['qr_over_cholesky_cpu']:.3f} | {q['check_cpu_s']:.3f} | {c['error_x']:.4f} / {q['error_x']:.4f} | "
              f"{c['rmse_y']:.4f} / {q['rmse_y']:.4f} | {c['fallbacks']} |", flush=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
