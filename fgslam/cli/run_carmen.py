"""``fgslam run FILE.log[.gz] --frontend csm``: laser SLAM on a CARMEN log (fgslam/docs/formats.md, "Outputs of a run" outputs)."""

from __future__ import annotations

import argparse
import dataclasses

from fgslam.config import from_dict, load_yaml
from fgslam.drivers.laser import LaserRunConfig, run_laser, write_laser_outputs
from fgslam.errors import ConfigError
from fgslam.io.carmen import read_carmen_log
from fgslam.outputs import prepare_output_dir
from frontends.odometry_noise import OdometrySource

FRONTENDS = ("csm",)


def run(args: argparse.Namespace) -> int:
    frontend = args.frontend or "csm"
    if frontend not in FRONTENDS:
        raise ConfigError(f"--frontend {frontend!r} is not available for CARMEN logs (choose from {list(FRONTENDS)})")
    data = load_yaml(args.config) if args.config else None
    config = from_dict(LaserRunConfig, data, where=str(args.config or "config"))
    slam = config.slam
    if args.no_loop_closure:
        slam = dataclasses.replace(slam, loop_closure=dataclasses.replace(slam.loop_closure, enabled=False))
    if getattr(args, "odometry", None) is not None:
        config = dataclasses.replace(config, odometry_source=OdometrySource(args.odometry))
    if args.no_odometry:
        slam = dataclasses.replace(slam, use_odometry=False)
    config = dataclasses.replace(config, slam=slam)
    out = prepare_output_dir(args.out, force=args.force)
    log = read_carmen_log(args.log, config.carmen)
    result = run_laser(log, config, progress=not args.quiet)
    write_laser_outputs(out, log, result, config)
    if not args.quiet:
        m = result.metrics
        print(
            f"{len(result.poses_xyt)} scans, {result.loop_stats['accepted']} loop closures accepted, "
            f"ATE vs log poses {m['ate_rmse_m']:.3f} m (odometry {m['odometry_ate_rmse_m']:.3f} m); "
            f"results in {args.out_final}"
        )
    return 0
