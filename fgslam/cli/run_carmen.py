"""``fgslam run FILE.log[.gz] --frontend csm``: laser SLAM on a CARMEN log (DESIGN.md §7 outputs)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from fgslam.config import from_dict, load_yaml, save_yaml
from fgslam.errors import ConfigError
from fgslam.io.carmen import read_carmen_log
from fgslam.outputs import prepare_output_dir
from frontends.odometry_noise import OdometrySource
from fgslam.pipeline_laser import LaserPipelineConfig, LaserSlamPipeline, write_laser_outputs

FRONTENDS = ("csm",)


def run(args: argparse.Namespace) -> int:
    frontend = args.frontend or "csm"
    if frontend not in FRONTENDS:
        raise ConfigError(f"--frontend {frontend!r} is not available for CARMEN logs (choose from {list(FRONTENDS)})")
    data = load_yaml(args.config) if args.config else None
    config = from_dict(LaserPipelineConfig, data, where=str(args.config or "config"))
    if args.no_loop_closure:
        config = dataclasses.replace(config, loop_closure=dataclasses.replace(config.loop_closure, enabled=False))
    if getattr(args, "odometry", None) is not None:
        # the run config's odometry_source is wired by the laser driver (frontends.odometry_noise.odometry_poses)
        if "odometry_source" not in {f.name for f in dataclasses.fields(config)}:
            raise ConfigError("--odometry: this laser pipeline has no odometry_source setting yet")
        config = dataclasses.replace(config, odometry_source=OdometrySource(args.odometry))
    if args.no_odometry:
        config = dataclasses.replace(config, use_odometry=False)
    out = prepare_output_dir(args.out, force=args.force)
    log = read_carmen_log(args.log, config.carmen)
    result = LaserSlamPipeline(config).run(log, progress=not args.quiet)
    write_laser_outputs(out, log, result, config)
    save_yaml(Path(out) / "config.yaml", config)
    if not args.quiet:
        m = result.metrics
        print(
            f"{len(result.poses_xyt)} scans, {result.loop_stats['accepted']} loop closures accepted, "
            f"ATE vs log poses {m['ate_rmse_m']:.3f} m (odometry {m['odometry_ate_rmse_m']:.3f} m); "
            f"results in {args.out_final}"
        )
    return 0
