"""``fgslam run LOG --out DIR``: pick the pipeline by the log's format and run it."""

from __future__ import annotations

import argparse
import importlib

from fgslam.cli._lean import freeze_imports
from fgslam.errors import InputError
from fgslam.io.formats import detect_log_format
from fgslam.outputs import output_dir

# log format -> "module:function" taking the parsed args and returning an exit code
RUNNERS: dict[str, str] = {
    "fgslam-radar-log/1": "fgslam.cli.run_radar:run",
    "fgslam-hallway-log/1": "fgslam.cli.run_hallway:run",
    "carmen": "fgslam.cli.run_carmen:run",
    "fgslam-polar-log/1": "fgslam.cli.run_polar:run",
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run SLAM on a log (radar, polar radar, hallway scanner or CARMEN laser log)")
    p.add_argument("log", help="log directory (meta.yaml inside) or CARMEN .log/.log.gz file")
    p.add_argument("--out", required=True, help="output directory (refused if it holds results, unless --force)")
    p.add_argument("--frontend", default=None, help="front-end, e.g. csm, csm-s2s, htmr-csm, stmr-csm")
    p.add_argument("--config", default=None, help="YAML file with configuration overrides")
    p.add_argument("--force", action="store_true", help="overwrite results in --out")
    p.add_argument("--no-rail", action="store_true", help="do not use the rail prior from meta.yaml")
    p.add_argument("--no-odometry", action="store_true", help="do not use odometry (constant-velocity prediction)")
    p.add_argument("--no-loop-closure", action="store_true", help="disable loop-closure search")
    p.add_argument("--odometry", choices=("auto", "log", "synthetic"), default=None,
                   help="CARMEN logs: the log's own odometry, synthetic noise on its poses, or auto (the default: "
                        "the log's own unless its odometry fields are SLAM-corrected poses)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    fmt = detect_log_format(args.log)
    target = RUNNERS.get(fmt)
    if target is None:
        raise InputError(f"no pipeline for log format {fmt!r} (known: {sorted(RUNNERS)})", path=args.log)
    module, func = target.split(":")
    runner = getattr(importlib.import_module(module), func)
    freeze_imports()  # the command's own process only (fgslam.cli._lean)
    # the runner writes into a temporary sibling folder that replaces --out when it returns (fgslam.outputs)
    with output_dir(args.out, force=args.force, inputs=[args.log, args.config]) as tmp:
        return int(runner(argparse.Namespace(**{**vars(args), "out": str(tmp), "out_final": args.out})) or 0)
