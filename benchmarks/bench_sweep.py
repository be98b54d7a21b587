"""Dask sweep vs the same sweep run serially, same run, same tasks (simulated tunnels, seeds 0..N-1).

    python benchmarks/bench_sweep.py [--seeds 4] [--length 4.0] [--workers 2] [--out benchmarks/results]

Writes ``sweep_bench.json`` with both wall times and their ratio. The local cluster's start-up is included in the
Dask time (it is what a user waits for).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from fgslam.sweep import SweepSpec, run_sweep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--length", type=float, default=4.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    spec = SweepSpec(
        name="bench", simulate={"scene": "tunnel", "seeds": list(range(args.seeds)), "length": args.length},
        grid={"use_rail": [True, False]}, metrics=("error_x", "ate"),
    )
    t0 = time.perf_counter()
    serial = run_sweep(spec, serial=True, progress=False)
    t_serial = time.perf_counter() - t0
    t0 = time.perf_counter()
    parallel = run_sweep(spec, n_workers=args.workers, progress=False)
    t_dask = time.perf_counter() - t0
    result = {
        "tasks": len(serial.rows), "workers": parallel.n_workers, "length_m": args.length,
        "serial_s": t_serial, "dask_s": t_dask, "speedup": t_serial / t_dask,
        "note": "simulated tunnels, seeds 0..%d; wall times include the local cluster start-up" % (args.seeds - 1),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep_bench.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
