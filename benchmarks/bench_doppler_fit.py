"""Benchmark: CPU per call of the per-scan Doppler ego-velocity fit (``frontends.doppler.estimate_ego_velocity``)
and of the online wrapper the tunnel replay calls (``fgslam.slam.tunnel.OnlineDoppler.fit``), on the scans of a
simulated log (``fgslam simulate tunnel DIR``), with the ARS408 azimuth noise of ``RadarSensorModel``.

    PYTHONPATH=$PWD nice -n 10 python benchmarks/bench_doppler_fit.py --log /tmp/dop6/logs/default500 \
        --against /tmp/dop6/base --repeats 3

``--replay`` measures instead the CPU of a whole replay of the log (``fgslam.drivers.tunnel.run_log``, defaults) with
the encoder slip gate (``odometry.slip``, the only Doppler fit of a run without ``use_doppler``) off and on, in
the same process, alternating, best of ``--passes`` after one warm-up replay; the gate's cost is on / off.

``--against DIR`` (a checkout of an earlier commit, e.g. ``git archive 13ce847 | tar -x -C /tmp/dop6/base``) runs
the same measurement in both trees, alternating, each in its own process with its own ``PYTHONPATH``, and reports
the same-run ratio. CPU time (``time.process_time``) of ``--passes`` passes over all scans after one warm-up pass
(numba compiles or loads its cache there). Timings on a shared, loaded machine: compare ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _scans(log: Path):
    import csv

    rows: dict[int, list[tuple[float, float]]] = {}
    with open(log / "detections.csv") as f:
        for r in csv.DictReader(f):
            rows.setdefault(int(r["scan"]), []).append((float(r["azimuth"]), float(r["doppler"])))
    return [np.array(v).T.copy() for _, v in sorted(rows.items())]


def measure(log: Path, passes: int) -> dict:
    from fgslam.slam.tunnel import OnlineDoppler
    from frontends.doppler import DopplerConfig, estimate_ego_velocity
    from frontends.sensor import RadarSensorModel

    sens = RadarSensorModel()
    scans = [(a, d, sens.azimuth_sigma(a)) for a, d in _scans(log)]
    cfg, mount = DopplerConfig(), np.array([0.0, 0.0, np.pi / 2])
    out: dict = {"scans": len(scans), "detections_per_scan": float(np.mean([s[0].size for s in scans]))}
    for name in ("estimate_ego_velocity", "OnlineDoppler.fit"):
        best = np.inf
        for p in range(passes + 1):
            rng = np.random.default_rng(0)
            od = OnlineDoppler(cfg, mount)
            use = [np.ones(a.size, dtype=bool) for a, _, _ in scans]
            c0 = time.process_time()
            if name == "estimate_ego_velocity":
                for a, d, s in scans:
                    estimate_ego_velocity(a, d, cfg, mount, s, rng=rng)
            else:
                for (a, d, s), u in zip(scans, use):
                    od.fit(a, d, s, u)
            dt = time.process_time() - c0
            if p:  # pass 0 warms up (numba compile / cache load)
                best = min(best, dt)
        out[name + "_us"] = 1e6 * best / len(scans)
    return out


def measure_replay(log: Path, passes: int) -> dict:
    from dataclasses import replace

    from fgslam.drivers.tunnel import run_log
    from fgslam.io.radarlog import open_radar_log
    from fgslam.slam.tunnel import TunnelSlamConfig

    on = TunnelSlamConfig()
    off = replace(on, odometry=replace(on.odometry, slip=replace(on.odometry.slip, enabled=False)))
    best = {"gate_off_s": np.inf, "gate_on_s": np.inf}
    for p in range(passes + 1):
        for key, cfg in (("gate_off_s", off), ("gate_on_s", on)):
            with open_radar_log(log) as lg:
                c0 = time.process_time()
                run_log(lg, cfg, progress=False)
                dt = time.process_time() - c0
            if p:  # pass 0 warms up
                best[key] = min(best[key], dt)
    best["gate_on_over_off"] = best["gate_on_s"] / best["gate_off_s"]
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", type=Path, required=True)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--against", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--replay", action="store_true", help="CPU of a whole replay, slip gate off and on")
    ap.add_argument("--json-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.against is None:
        res = (measure_replay if args.replay else measure)(args.log, args.passes)
        print(json.dumps(res) if args.json_only else json.dumps(res, indent=1))
        return
    here = Path(__file__).resolve().parents[1]
    rows: dict[str, list[dict]] = {"base": [], "this": []}
    for _ in range(args.repeats):
        for tag, tree in (("base", args.against), ("this", here)):
            env = dict(os.environ, PYTHONPATH=str(tree))
            cmd = [sys.executable, str(Path(__file__).resolve()), "--log", str(args.log), "--passes",
                   str(args.passes), "--json-only"] + (["--replay"] if args.replay else [])
            rows[tag].append(json.loads(subprocess.run(cmd, env=env, check=True, capture_output=True,
                                                       text=True, cwd=tree).stdout))
    print(json.dumps(rows, indent=1))
    keys = ("gate_off_s", "gate_on_s", "gate_on_over_off") if args.replay else ("estimate_ego_velocity_us",
                                                                               "OnlineDoppler.fit_us")
    for key in keys:
        b = min(r[key] for r in rows["base"])
        t = min(r[key] for r in rows["this"])
        print(f"{key}: base {b:.3f}, this {t:.3f} (best of {args.repeats}); base / this {b / t:.2f}x")


if __name__ == "__main__":
    main()
