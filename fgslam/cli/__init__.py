"""The ``fgslam`` command line: parse -> config -> library call -> write outputs.

Each sub-command lives in its own module of this package exposing ``register(subparsers)``; the module
sets ``func`` on its parser to a function ``(args) -> int``. Only the module of the command being run is imported
(the others are listed in ``--help`` from :data:`COMMANDS`), so ``fgslam --help`` does not pay for GTSAM, scipy and
numba. Errors derived from ``FgslamError`` become one line on stderr and exit code 1; any other exception too
(with a hint to re-run with ``--debug`` or ``FGSLAM_DEBUG=1``, which show the traceback).
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
import warnings

from fgslam.cli._lean import lean_process
from fgslam.errors import FgslamError, FgslamWarning

# sub-command -> (module, one-line help), in --help order; the help is repeated here so that listing the commands
# imports none of them (test_cli_help_matches_modules checks it against each module's own)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("fgslam.cli.run", "run SLAM on a log (radar, polar radar, hallway scanner or CARMEN laser log)"),
    "simulate": ("fgslam.cli.simulate", "write a simulated log (always labelled as simulated, with its seed)"),
    "demo": ("fgslam.cli.demo", "simulate the default tunnel, run every front-end and compare them"),
    "import": ("fgslam.cli.importbag", "convert external data (ROS bags) into fgslam logs"),
    "sweep": ("fgslam.cli.sweep", "run a parameter sweep (Dask: local cluster by default)"),
    "graph": ("fgslam.cli.graph", "2D pose-graph tools (g2o / TORO files)"),
    "eval": ("fgslam.cli.eval", "accuracy of a TUM trajectory against a reference (Error_X, RMSE_Y/theta, ATE, RPE)"),
}
COMMAND_MODULES: tuple[str, ...] = tuple(module for module, _ in COMMANDS.values())


def _debug_requested(argv: list[str]) -> bool:
    return "--debug" in argv or os.environ.get("FGSLAM_DEBUG", "") not in ("", "0")


def _command_of(argv: list[str]) -> str | None:
    """The sub-command named in ``argv`` (the first word that is one), or None."""
    for word in argv:
        if word in COMMANDS:
            return word
        if not word.startswith("-"):
            return None
    return None


class _Version(argparse.Action):
    """``--version``: the installed version, looked up only when asked (``importlib.metadata`` costs every other
    command ~30 ms of CPU)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from fgslam import __version__

        print(f"fgslam {__version__}")  # on stdout, as argparse's own version action
        parser.exit()


def build_parser(command: str | None = None, *, full: bool = False) -> argparse.ArgumentParser:
    """The parser; the arguments of ``command`` (of every command with ``full``) are registered, the other
    commands are placeholders that carry their help line only."""
    parser = argparse.ArgumentParser(
        prog="fgslam",
        description="Factor-graph SLAM for 2D radar (GTSAM iSAM2).",
    )
    parser.add_argument("--version", action=_Version, help="show the version and exit")
    parser.add_argument("--debug", action="store_true", help="show the Python traceback of an unexpected error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        if full or name == command:
            importlib.import_module(module).register(sub)
        else:
            sub.add_parser(name, help=help_text)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None):
    if issubclass(category, FgslamWarning):  # ours: one line, no source location
        print(f"fgslam: warning: {message}", file=sys.stderr)
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


_python_showwarning = warnings.showwarning


def _terminate(signum, frame):
    # SIGTERM as an exception, so that an unfinished output folder is removed on the way out (fgslam.outputs)
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    own_process = argv is None  # the command line of this process (fgslam ... / python -m fgslam ...)
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = _debug_requested(argv)
    argv = [a for a in argv if a != "--debug"]  # accepted anywhere on the line
    command = _command_of(argv)
    if own_process:
        lean_process(command)
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    in_main_thread = threading.current_thread() is threading.main_thread()  # handlers only install there
    previous = signal.signal(signal.SIGTERM, _terminate) if in_main_thread else None
    warnings.showwarning = _show_warning
    try:
        return int(args.func(args) or 0)
    except FgslamError as exc:
        print(f"fgslam {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("fgslam: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # last resort: one line, never a bare traceback
        if debug:
            raise
        text = " ".join(str(exc).split()) or "(no message)"
        if len(text) > 300:
            text = text[:297] + "..."
        print(
            f"fgslam {args.command}: internal error: {type(exc).__name__}: {text} "
            "(please report it; re-run with --debug or FGSLAM_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return 1
    finally:
        warnings.showwarning = _python_showwarning
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
