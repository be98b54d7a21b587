"""``fgslam run LOG`` for ``fgslam-polar-log/1`` logs: R-SLAM (seed paper 001)."""

from __future__ import annotations

import argparse
from dataclasses import replace

from fgslam.config import from_dict, load_yaml
from fgslam.drivers.polar import run_polar, write_polar_outputs
from fgslam.errors import ConfigError
from fgslam.io.polarlog import read_polar_log
from fgslam.outputs import prepare_output_dir
from fgslam.slam.polar import PolarSlamConfig


def run(args: argparse.Namespace) -> int:
    cfg = from_dict(PolarSlamConfig, load_yaml(args.config) if args.config else None, "config")
    if args.frontend not in (None, "rslam"):
        raise ConfigError(f"--frontend {args.frontend!r}: polar logs support only 'rslam'")
    if args.no_odometry:
        cfg = replace(cfg, use_odometry=False)
    out = prepare_output_dir(args.out, force=args.force)
    log = read_polar_log(args.log)
    result = run_polar(log, cfg, progress=not args.quiet)
    report = write_polar_outputs(result, out, cfg, log)
    t = report["timings"]
    msg = f"R-SLAM: {t['images']} images in {t['total_s']:.1f} s ({t['images_per_s']:.1f} images/s)"
    gt = report["metrics"].get("groundtruth", {}).get("slam")
    if gt:
        msg += f"; ATE {gt['ate_rmse_m']:.2f} m, drift {gt['drift_pct']:.2f} % vs ground truth"
    print(msg + f" -> {args.out_final}")
    return 0
