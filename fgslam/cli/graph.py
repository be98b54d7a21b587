"""``fgslam graph optimize FILE --out DIR``: optimise a 2D pose graph (g2o or TORO), batch or incremental."""

from __future__ import annotations

import argparse
from importlib import resources
from pathlib import Path

import numpy as np

from fgslam.config import from_dict, load_yaml, save_yaml, to_dict
from fgslam.errors import InputError
from fgslam.io.g2o import read_g2o_file, write_g2o_file
from fgslam.io.toro import read_toro_file
from fgslam.io.tum import write_tum_trajectory_file
from fgslam.outputs import output_dir, write_json
from fgslam.posegraph import OptimizeConfig, PoseGraph, optimize_pose_graph
from fgslam.types import Trajectory

EXAMPLE = "example_posegraph.g2o"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("graph", help="2D pose-graph tools (g2o / TORO files)")
    gsub = p.add_subparsers(dest="graph_command", metavar="GRAPH_COMMAND")
    o = gsub.add_parser("optimize", help="optimise a pose graph and write graph.g2o, trajectory.tum, report.json")
    o.add_argument("file", nargs="?", help=".g2o or TORO .graph file")
    o.add_argument("--example", action="store_true", help="use the bundled simulated example graph (seed 0)")
    mode = o.add_mutually_exclusive_group()
    mode.add_argument("--batch", dest="mode", action="store_const", const="batch", help="Levenberg-Marquardt (default)")
    mode.add_argument("--incremental", dest="mode", action="store_const", const="incremental",
                      help="iSAM2, fed pose by pose in vertex order")
    o.add_argument("--config", default=None, help="YAML with OptimizeConfig overrides (see config.yaml of a run)")
    o.add_argument("--out", required=True, help="output directory (refused if it holds results, unless --force)")
    o.add_argument("--force", action="store_true", help="overwrite results in --out")
    o.add_argument("--quiet", action="store_true", help="no progress bar (incremental mode)")
    o.set_defaults(func=_optimize, mode=None)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def read_pose_graph_file(path: str | Path) -> PoseGraph:
    """Read a ``.g2o`` or TORO ``.graph`` file (chosen by extension; anything else is read as g2o)."""
    path = Path(path)
    return read_toro_file(path) if path.suffix.lower() == ".graph" else read_g2o_file(path)


def _optimize(args: argparse.Namespace) -> int:
    if args.example == bool(args.file):
        raise InputError("give exactly one of FILE or --example")
    if args.example:
        with resources.as_file(resources.files("fgslam") / "data" / EXAMPLE) as p:
            graph = read_g2o_file(p)
            source = f"bundled example {EXAMPLE} (simulated, seed 0)"
    else:
        graph = read_pose_graph_file(args.file)
        source = str(args.file)
    overrides = load_yaml(args.config) if args.config else {}
    if args.mode:
        overrides = {**overrides, "mode": args.mode}
    config = from_dict(OptimizeConfig, overrides, where=args.config or "config")
    inputs = [] if args.example else [args.file]
    with output_dir(args.out, force=args.force, inputs=inputs + [args.config]) as out:
        result = optimize_pose_graph(graph, config, progress=not args.quiet)
        write_g2o_file(out / "graph.g2o", result.graph)
        write_tum_trajectory_file(
            out / "trajectory.tum", Trajectory(np.arange(graph.n_poses, dtype=float), result.poses_xyt)
        )
        save_yaml(out / "config.yaml", config)
        report = {
            "input": source,
            "mode": result.mode.value,
            "n_poses": graph.n_poses,
            "n_edges": graph.n_edges,
            "chi2": result.chi2,
            "initial_chi2": result.initial_chi2,
            "objective": result.objective,
            "iterations": result.iterations,
            "seconds": result.seconds,
            "update_seconds": result.timing_summary(),
            "trajectory_stamps": "vertex index (row of trajectory.tum = position in ascending vertex ids)",
            "config": to_dict(config),
        }
        write_json(out / "report.json", report)  # last: the completion marker
    out = args.out
    print(
        f"{graph.n_poses} poses, {graph.n_edges} edges, {result.mode.value}: chi2 {result.initial_chi2:.6g} -> "
        f"{result.chi2:.6g} in {result.iterations} iterations, {result.seconds:.3f} s; results in {out}"
    )
    return 0
