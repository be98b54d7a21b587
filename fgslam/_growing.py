"""A growable array for values that arrive one at a time (per scan, per keyframe, per submap)."""

from __future__ import annotations

import numpy as np

__all__ = ["Growing"]


class Growing:
    """Values appended one scan at a time into one array whose capacity doubles when full: a few bytes per
    value, instead of one numpy array (~100 bytes of overhead) per scan. Indexing reads the filled part."""

    def __init__(self, row_shape: tuple[int, ...], dtype=float):
        self._a = np.empty((256, *row_shape), dtype=dtype)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, index):
        return self._a[: self._n][index]

    def last(self) -> float:
        """The newest value of a scalar column as a Python float."""
        return float(self._a[self._n - 1])

    def __setitem__(self, index, value) -> None:
        self._a[: self._n][index] = value

    def _reserve(self, n: int) -> None:
        if n > len(self._a):
            grown = np.empty((max(n, 2 * len(self._a)), *self._a.shape[1:]), dtype=self._a.dtype)
            grown[: self._n] = self._a[: self._n]
            self._a = grown

    def append(self, row) -> None:
        if self._n == len(self._a):
            self._reserve(self._n + 1)
        self._a[self._n] = row
        self._n += 1

    def extend(self, rows: np.ndarray) -> None:
        self._reserve(self._n + len(rows))
        self._a[self._n : self._n + len(rows)] = rows
        self._n += len(rows)

    def array(self) -> np.ndarray:
        """A copy of the filled part (callers may keep it while more values arrive)."""
        return self._a[: self._n].copy()
