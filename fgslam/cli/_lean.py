"""What ``fgslam run`` keeps out of its own process: optional modules that numba and numpy import eagerly and a run
never uses (about 0.1-0.2 s of CPU per command; benchmarks/results/speed_cmd.md).

Applied only when the process is the command itself (``fgslam ...`` / ``python -m fgslam ...``: ``main()`` called
without ``argv``), never when ``fgslam.cli.main([...])`` is called from another program or a test, and never to a
module that is already imported:

- ``cffi``: numba's typing of cffi functions (``numba.core.typing.cffi_utils``) builds a pycparser C parser at the
  first compiled call; fgslam's kernels call no cffi function. Hidden, numba runs without cffi support.
- ``charset_normalizer``: imported by ``numpy.f2py.crackfortran`` (which scipy's array-API shim pulls in by listing
  numpy's submodules) to guess the encoding of Fortran files; importing it imports every codec. Hidden, f2py falls
  back to UTF detection.
- ``scipy.linalg``'s package: numba's registries import ``scipy.linalg.cython_blas`` / ``cython_lapack`` (BLAS and
  LAPACK for ``np.linalg`` inside kernels, which fgslam's kernels do not use) and with them all of ``scipy.linalg``.
  The two compiled modules are loaded by themselves under their own names (as :mod:`fgslam._kdtree` loads the
  k-d tree), so numba finds them; a later ``import scipy.linalg`` still runs the package normally (only the
  attribute ``scipy.linalg.cython_blas`` is then missing: ``from scipy.linalg import cython_blas`` finds it).

Once the runner's modules are imported (:func:`freeze_imports`, called by ``fgslam run`` just before the run), the
objects the imports made are moved to the collector's permanent generation (``gc.freeze``): every automatic full
collection during the run would otherwise walk those ~65,000 objects again (simulated 50 m tunnel: gen-2 collections
~0.18 -> ~0.07 s of CPU). They live until the process exits anyway; the run's own objects are collected as before,
the youngest generation every 10,000 net allocations instead of 700 (most of a scan's temporaries are freed by
reference counting before a collection sees them: ~0.09 -> ~0.06 s; peak RSS unchanged, 246 MB).

The outputs are the same bytes with and without this (tests/test_cmd_imports.py).
"""

from __future__ import annotations

import gc
import os
import sys

from fgslam._extension import load_extension_alone

__all__ = ["lean_process", "freeze_imports", "COMMANDS"]

COMMANDS = frozenset({"run"})
_HIDDEN = ("cffi", "charset_normalizer")
_LINALG = ("cython_blas", "cython_lapack")
_applied: list[str] = []  # the command lean_process applied to in this process (at most one)


def lean_process(command: str | None) -> None:
    """Keep the modules above out of this process if it runs ``command`` (one of :data:`COMMANDS`)."""
    if command not in COMMANDS:
        return
    _applied.append(command)
    for name in _HIDDEN:
        if name not in sys.modules:
            sys.modules[name] = None  # `import name` raises ImportError, which both importers expect
    if "scipy.linalg" in sys.modules or any(f"scipy.linalg.{n}" in sys.modules for n in _LINALG):
        return
    try:
        import scipy
    except ImportError:
        return
    dirs = [os.path.join(p, "linalg") for p in scipy.__path__]
    for name in _LINALG:
        load_extension_alone(dirs, f"scipy.linalg.{name}")  # None: numba imports it the usual way


def freeze_imports() -> None:
    """``gc.freeze()`` and the larger youngest-generation threshold when :func:`lean_process` applied to this
    process (never in a program calling ``fgslam.cli.main([...])``: freezing its objects would keep its garbage
    cycles for good)."""
    if _applied:
        gc.freeze()
        gc.set_threshold(10_000, *gc.get_threshold()[1:])
