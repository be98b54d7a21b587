"""Compiled inner loops of the matcher and the map merge (numba; each replaces a numpy expression that allocated
10^6–10^7-element temporaries)."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["rotate_bilinear", "shift_scores", "merge_patch"]


@numba.njit(cache=True, fastmath=True)
def rotate_bilinear(img, c, s, cy, cx, out):  # pragma: no cover - compiled
    """``out[o] = img[R(-θ)(o - centre) + centre]`` (bilinear, zero outside), rows = y, columns = x."""
    H, W = img.shape
    for oy in range(H):
        for ox in range(W):
            dy = oy - cy
            dx = ox - cx
            iy = cy + c * dy - s * dx
            ix = cx + s * dy + c * dx
            if iy < 0 or ix < 0 or iy > H - 1 or ix > W - 1:
                out[oy, ox] = 0.0
                continue
            y0 = int(iy)
            x0 = int(ix)
            if y0 > H - 2:
                y0 = H - 2
            if x0 > W - 2:
                x0 = W - 2
            fy = iy - y0
            fx = ix - x0
            out[oy, ox] = ((img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx) * (1 - fy)
                           + (img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx) * fy)


@numba.njit(cache=True, fastmath=True)
def shift_scores(crop, base, offs, wts, out):  # pragma: no cover - compiled
    """``out[r, j] = Σ_k wts[k] · crop[base[r, k] + offs[j]]`` (rotate once per angle, integer cell shifts)."""
    R, K = base.shape
    J = offs.shape[0]
    for r in range(R):
        for j in range(J):
            acc = 0.0
            o = offs[j]
            for k in range(K):
                acc += wts[k] * crop[base[r, k] + o]
            out[r, j] = acc


@numba.njit(cache=True, fastmath=True)
def merge_patch(values, observed, sum_, n_obs, n_hit, value, y0, x0, hit_level, k):  # pragma: no cover - compiled
    """The data-merging rule on the observed cells of a patch placed at array cell ``(y0, x0)``."""
    H, W = values.shape
    for i in range(H):
        for j in range(W):
            if not observed[i, j]:
                continue
            y = y0 + i
            x = x0 + j
            v = values[i, j]
            sum_[y, x] += v
            n_obs[y, x] += 1
            if v > hit_level:
                n_hit[y, x] += 1
            h = np.float32(n_hit[y, x])
            value[y, x] = sum_[y, x] / np.float32(n_obs[y, x]) * (h / (h + k))
