"""numba, with compiled kernels cached in a per-user folder instead of ``__pycache__`` next to the sources.

numba's default cache sits beside the module; for an installed (non-editable) package that is site-packages, and
the ``__pycache__`` folders it leaves there survive ``pip uninstall`` and later shadow an editable install as
namespace packages (issue 16). Every numba user imports numba from here so the cache folder is set before the
first ``@njit(cache=True)`` is decorated. ``NUMBA_CACHE_DIR`` set by the user wins.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["numba", "cache_dir"]


def cache_dir() -> Path:
    """``$NUMBA_CACHE_DIR``, else ``$XDG_CACHE_HOME/fgslam/numba`` (``~/.cache/fgslam/numba``)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fgslam" / "numba"


os.environ.setdefault("NUMBA_CACHE_DIR", str(cache_dir()))

import numba  # noqa: E402  (the environment variable must be set first)

# numba reads the variable when it is first imported; if something imported it earlier, set the config directly
# (the cache locator reads it when a cached function is decorated)
if not numba.config.CACHE_DIR:
    numba.config.CACHE_DIR = str(cache_dir())
