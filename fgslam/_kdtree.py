"""scipy's ``cKDTree`` without the rest of ``scipy.spatial``.

``from scipy.spatial import cKDTree`` runs ``scipy/spatial/__init__.py``, which also imports Qhull (and with it
``scipy.linalg``), ``scipy.spatial.distance`` (``scipy.special``) and ``scipy.spatial.transform``, for a run that
only builds and queries k-d trees (after numpy and gtsam, with the ``scipy.linalg`` numba imports anyway: 0.37 ->
0.29 s of CPU on a loaded machine; benchmarks/results/speed_cmd.md).
Here the compiled module ``scipy.spatial._ckdtree`` is loaded by itself, under its own name, so the class is the
very one ``scipy.spatial.cKDTree`` names: a later ``import scipy.spatial`` finds the module in ``sys.modules`` and
reuses it (tests/test_cmd_imports.py checks both orders); only the private attribute ``scipy.spatial._ckdtree`` is
then missing. When ``scipy.spatial`` is already imported, or the compiled module is not where scipy keeps it, the
plain import is used.
"""

from __future__ import annotations

import os
import sys

from fgslam._extension import load_extension_alone

__all__ = ["cKDTree"]

_NAME = "scipy.spatial._ckdtree"


def _load():
    if _NAME in sys.modules:
        return sys.modules[_NAME].cKDTree
    if "scipy.spatial" not in sys.modules:
        import scipy

        module = load_extension_alone([os.path.join(p, "spatial") for p in scipy.__path__], _NAME)
        if module is not None:
            return module.cKDTree
    from scipy.spatial import cKDTree

    return cKDTree


cKDTree = _load()
