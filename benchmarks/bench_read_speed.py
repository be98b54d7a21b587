"""Benchmark: reading a radar log (``read_radar_log``, and one TUM file) with this checkout against a baseline
checkout, both modules in one process, alternating, minimum CPU (``time.process_time``) over the repeats; checks
that both trees read the same arrays.

    PYTHONPATH=$PWD python benchmarks/bench_read_speed.py --base /tmp/base LOG [LOG ...]
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _load(root: str):
    sys.path.insert(0, root)
    for k in [k for k in sys.modules if k.startswith("fgslam")]:
        del sys.modules[k]
    radarlog, tum = importlib.import_module("fgslam.io.radarlog"), importlib.import_module("fgslam.io.tum")
    sys.path.pop(0)
    assert radarlog.__file__.startswith(root), radarlog.__file__
    return radarlog, tum


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="checkout of the baseline")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("logs", nargs="+")
    args = ap.parse_args()
    trees = {"base": _load(str(Path(args.base).resolve())), "new": _load(str(ROOT))}
    for log in args.logs:
        best: dict[tuple[str, str], float] = {}
        logs = {}
        for _ in range(args.repeats):
            for name, (radarlog, tum) in trees.items():
                t = time.process_time()
                logs[name] = radarlog.read_radar_log(log)
                best["log", name] = min(best.get(("log", name), 9e9), time.process_time() - t)
                t = time.process_time()
                tum.read_tum_trajectory_file(Path(log) / "odometry.tum")
                best["tum", name] = min(best.get(("tum", name), 9e9), time.process_time() - t)
        a, b = logs["base"].columns(), logs["new"].columns()
        same = a.keys() == b.keys() and all(np.asarray(a[k]).tobytes() == np.asarray(b[k]).tobytes() for k in a)
        print(f"{log}: read_radar_log base {best['log', 'base']:.3f} s, new {best['log', 'new']:.3f} s "
              f"({best['log', 'base'] / best['log', 'new']:.2f}x); odometry.tum base {1e3 * best['tum', 'base']:.1f} ms, "
              f"new {1e3 * best['tum', 'new']:.1f} ms ({best['tum', 'base'] / best['tum', 'new']:.2f}x); "
              f"columns {'identical' if same else 'DIFFERENT'}")


if __name__ == "__main__":
    main()
