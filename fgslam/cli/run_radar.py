"""``fgslam run LOG`` for ``fgslam-radar-log/1`` logs: parse -> config -> replay through the online tunnel SLAM
(``fgslam.drivers.tunnel``) -> outputs."""

from __future__ import annotations

import argparse
from dataclasses import replace

from fgslam.config import from_dict, load_yaml
from fgslam.errors import ConfigError
from fgslam.io.radarlog import open_radar_log
from fgslam.outputs import prepare_output_dir
from fgslam.drivers.tunnel import run_log, run_revised_cli, write_radar_outputs
from fgslam.slam.tunnel import FrontendKind, TunnelSlamConfig

# the ``--frontend`` values that run the multipath revision loop (``fgslam.slam.multipath.Frontend`` but ``csm``),
# spelled out so that any other run does not import the revision's modules (tests/test_cmd_imports.py checks them)
REVISION_FRONTENDS = frozenset({"htmr-csm", "stmr-csm", "stmr-csm-doppler"})


def config_from_args(args: argparse.Namespace) -> TunnelSlamConfig:
    """The resolved configuration: defaults, then ``--config`` YAML, then the flags."""
    cfg = from_dict(TunnelSlamConfig, load_yaml(args.config), "config") if args.config else TunnelSlamConfig()
    if args.frontend is not None:
        try:
            cfg = replace(cfg, frontend=FrontendKind(args.frontend))
        except ValueError:
            raise ConfigError(
                f"--frontend {args.frontend!r} is not one of {[f.value for f in FrontendKind]}"
            ) from None
    if args.no_rail:
        cfg = replace(cfg, use_rail=False)
    if args.no_odometry:
        cfg = replace(cfg, use_odometry=False)
    if args.no_loop_closure:
        cfg = replace(cfg, loop_closure=replace(cfg.loop_closure, enabled=False))
    return cfg


def run(args: argparse.Namespace) -> int:
    if args.frontend in REVISION_FRONTENDS:
        return run_revised_cli(args)
    cfg = config_from_args(args)
    # a bad log fails before anything is created; its detections stay on disk (memory bounded on long runs)
    with open_radar_log(args.log) as log:
        prepare_output_dir(args.out, args.force)  # refuse earlier results before computing anything
        result = run_log(log, cfg, progress=not args.quiet)
        report = write_radar_outputs(args.out, log, result, cfg, force=True)
    m = report.get("metrics")
    line = (
        f"{cfg.frontend.value}: {report['counts']['scans']} scans in {report['timings']['total_s']:.1f} s "
        f"({report['timings']['scans_per_s']:.0f} scans/s)"
    )
    if m:
        line += f"; Error_X {m['error_x']:.3f} m, RMSE_Y {m['rmse_y']:.4f} m, RMSE_θ {m['rmse_theta']:.4f} rad, ATE {m['ate']:.3f} m"
    print(line + f" -> {args.out_final}")
    return 0
