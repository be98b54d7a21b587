"""Giving freed heap memory back to the operating system between the phases of a long run (issue 16)."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["release_free_memory"]


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to call
        return None


def release_free_memory() -> bool:
    """glibc's ``malloc_trim(0)``: return the free pages of every malloc arena to the system. The replay's many
    small allocations (GTSAM, numpy temporaries) leave freed memory inside the arenas, which glibc keeps; the map
    build that follows would otherwise add its grids on top of it. False where the C library has no such call."""
    trim = _malloc_trim()
    return bool(trim(0)) if trim is not None else False
