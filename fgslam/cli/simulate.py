"""``fgslam simulate SCENE OUT``: write a simulated log (plus ground truth and labels)."""

from __future__ import annotations

import argparse
import importlib

from fgslam.outputs import output_dir

# scene name -> module exposing ``add_arguments(parser)`` and ``run(args) -> int``
SCENES: dict[str, str] = {
    "tunnel": "frontends.sim.tunnel",
    "hallway": "frontends.sim.hallway",
    "lake": "frontends.sim.lake",
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="write a simulated log (always labelled as simulated, with its seed)")
    scenes = p.add_subparsers(dest="scene", metavar="SCENE", required=True)
    for name, module in SCENES.items():
        mod = importlib.import_module(module)
        sp = scenes.add_parser(name, help=(mod.__doc__ or "").strip().splitlines()[0] if mod.__doc__ else None)
        mod.add_arguments(sp)
        sp.set_defaults(func=_in_output_dir(mod.run))


def _in_output_dir(run):
    """``run(args)`` writing into a temporary folder that replaces ``args.out`` at the end (fgslam.outputs)."""

    def wrapped(args: argparse.Namespace) -> int:
        with output_dir(args.out, force=args.force, inputs=[getattr(args, "config", None)]) as tmp:
            return int(run(argparse.Namespace(**{**vars(args), "out": str(tmp), "out_final": args.out})) or 0)

    return wrapped
