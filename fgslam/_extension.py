"""Load one compiled module of a package by itself, without running the package's ``__init__`` (what
:mod:`fgslam._kdtree` and :mod:`fgslam.cli._lean` use to keep a run's imports to what it needs;
benchmarks/results/speed_cmd.md)."""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys

__all__ = ["load_extension_alone"]


def load_extension_alone(package_dirs: list[str], full_name: str):
    """Load the compiled module ``full_name`` (e.g. ``scipy.spatial._ckdtree``) from ``package_dirs`` by itself,
    without running its package's ``__init__``, and register it under its own name; None if it is not a compiled
    module found there (the caller then imports it the usual way)."""
    found = importlib.machinery.PathFinder.find_spec(full_name.rpartition(".")[2], package_dirs)
    if found is None or not isinstance(found.loader, importlib.machinery.ExtensionFileLoader):
        return None
    spec = importlib.util.spec_from_file_location(full_name, found.origin)
    module = importlib.util.module_from_spec(spec)
    sys.modules[full_name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[full_name]
        raise
    return module
