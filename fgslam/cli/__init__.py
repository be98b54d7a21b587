"""The ``fgslam`` command line: parse -> config -> library call -> write outputs.

Each sub-command lives in its own module of this package exposing ``register(subparsers)``; the module
sets ``func`` on its parser to a function ``(args) -> int``. Errors derived from ``FgslamError`` become one
line on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from fgslam import __version__
from fgslam.errors import FgslamError

# sub-command modules, in --help order
COMMAND_MODULES: tuple[str, ...] = (
    "fgslam.cli.run",
    "fgslam.cli.simulate",
    "fgslam.cli.demo",
    "fgslam.cli.importbag",
    "fgslam.cli.sweep",
    "fgslam.cli.graph",
    "fgslam.cli.eval",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fgslam",
        description="Factor-graph SLAM for 2D radar (GTSAM iSAM2).",
    )
    parser.add_argument("--version", action="version", version=f"fgslam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except FgslamError as exc:
        print(f"fgslam {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("fgslam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
