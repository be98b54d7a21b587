"""``fgslam run HALLWAY_LOG --out DIR`` for ``fgslam-hallway-log/1`` logs: both scanner techniques, their maps with
known poses, SLAM with unknown poses, and report.json with the map-quality figures (replay through
:class:`fgslam.slam.scanners.ScannerSlam` by :mod:`fgslam.drivers.hallway`)."""

from __future__ import annotations

import argparse

from fgslam.config import from_dict, load_yaml
from fgslam.drivers.hallway import HallwayRunConfig, run_hallway_log, write_hallway_outputs
from fgslam.io.hallwaylog import read_hallway_log
from fgslam.outputs import prepare_output_dir

__all__ = ["run"]


def run(args: argparse.Namespace) -> int:
    data = load_yaml(args.config) if args.config else {}
    if args.no_odometry:
        data = {**data, "slam": {**(data.get("slam") or {}), "enabled": False}}
    cfg = from_dict(HallwayRunConfig, data, where="hallway run config")
    out = prepare_output_dir(args.out, force=args.force)
    log = read_hallway_log(args.log)
    result = run_hallway_log(log, cfg)
    write_hallway_outputs(out, args.log, log, result, cfg)
    if not args.quiet:
        m = result.metrics
        for name in ("lateration", "asr", "asr_calibrated"):
            if name in m:
                print(f"{name:>14}: F1 {m[name]['f1']:.3f}  precision {m[name]['precision']:.3f}  recall {m[name]['recall']:.3f}  "
                      f"mean wall distance {m[name]['mean_wall_distance']:.3f} m")
        if "slam" in m:
            s = m["slam"]
            val = (f"; {s['closures']} closures, held-out chi2 SLAM {s['validation_slam']:.1f} vs odometry "
                   f"{s['validation_odometry']:.1f}" if "validation_slam" in s and not s.get("stopped") else "")
            if s.get("wall_headings_used") and not s.get("stopped"):
                val += f"; headings of {s['wall_headings']} poses from the walls"
            print(f"          slam: ATE {s['ate_rmse']:.3f} m (odometry {s['odometry']['ate_rmse']:.3f} m){val}")
            if s.get("stopped"):
                print(f"  SLAM STOPPED, odometry returned (report.json metrics.slam.reason): {s['reason']}")
        print(f"results in {args.out_final}")
    return 0
