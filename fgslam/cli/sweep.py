"""``fgslam sweep SWEEP.yaml --out DIR``: a grid of configurations over logs/seeds, on Dask."""

from __future__ import annotations

import argparse
from pathlib import Path

from fgslam.config import save_yaml
from fgslam.outputs import output_dir, write_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="run a parameter sweep (Dask: local cluster by default)")
    p.add_argument("sweep", help="sweep YAML file")
    p.add_argument("--out", required=True, help="output directory for results.csv / results.png / sweep.json")
    p.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler (tcp://host:port)")
    p.add_argument("--workers", type=int, default=2, help="workers of the local cluster (default 2)")
    p.add_argument("--serial", action="store_true", help="run in this process, no Dask")
    p.add_argument("--force", action="store_true", help="overwrite results in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from fgslam.sweep import load_sweep, run_sweep, write_sweep_outputs

    spec = load_sweep(args.sweep)
    with output_dir(args.out, force=args.force, inputs=[args.sweep]) as out:  # moved into place at the end
        save_yaml(out / "sweep.yaml", spec)
        result = run_sweep(spec, scheduler=args.scheduler, n_workers=args.workers, serial=args.serial,
                           progress=not args.quiet)
        csv_path, png_path = write_sweep_outputs(result, out)
        write_json(out / "sweep.json", {"tasks": len(result.rows), "wall_s": result.wall_s,
                                        "workers": result.n_workers, "scheduler": result.scheduler})
    final = Path(args.out)
    print(f"{len(result.rows)} tasks in {result.wall_s:.1f} s on {result.n_workers} worker(s) -> "
          f"{final / csv_path.name}, {final / png_path.name}")
    return 0
