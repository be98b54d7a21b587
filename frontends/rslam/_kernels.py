"""Compiled inner loops of the matcher and the map merge (numba; each replaces a numpy expression that allocated
10^6–10^7-element temporaries)."""

from __future__ import annotations

from fgslam._numba import numba
import numpy as np

__all__ = ["rotate_bilinear", "shift_scores", "merge_patch", "add_map_nearest", "box_mean", "merge_patch_upsampled"]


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
def _add_evidence(sum_, n_obs, n_hit, value, y, x, power_sum, looks, hits, k):  # pragma: no cover - compiled
    """The data-merging rule at map cell ``(y, x)`` after adding ``looks`` observations of summed power
    ``power_sum``, ``hits`` of them above the hit level: the mean power, scaled by ``h / (h + k)`` with ``h`` the
    number of times the cell was seen above the hit level."""
    sum_[y, x] += power_sum
    n_obs[y, x] += looks
    n_hit[y, x] += hits
    h = np.float32(n_hit[y, x])
    value[y, x] = sum_[y, x] / np.float32(n_obs[y, x]) * (h / (h + k))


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
            _add_evidence(sum_, n_obs, n_hit, value, y, x, v, 1, 1 if v > hit_level else 0, k)


@numba.njit(cache=True, fastmath=True)
def add_map_nearest(sum_, n_obs, n_hit, value, oy, ox, gy0, gx0, gy1, gx1, res, c, s, tx, ty,
                    o_sum, o_nobs, o_nhit, o_oy, o_ox, k):  # pragma: no cover - compiled
    """Every cell ``(gx, gy)`` of ``[gx0, gx1) x [gy0, gy1)`` takes the counts of the cell of the other map its centre
    falls in, under the inverse of the pose ``(tx, ty, atan2(s, c))``; then the merging rule is re-evaluated."""
    h, w = o_nobs.shape
    for gy in range(gy0, gy1):
        py = (gy + 0.5) * res - ty
        for gx in range(gx0, gx1):
            px = (gx + 0.5) * res - tx
            sx = int(np.floor((c * px + s * py) / res)) - o_ox
            sy = int(np.floor((-s * px + c * py) / res)) - o_oy
            if sx < 0 or sy < 0 or sx >= w or sy >= h or o_nobs[sy, sx] == 0:
                continue
            _add_evidence(sum_, n_obs, n_hit, value, gy - oy, gx - ox, o_sum[sy, sx], o_nobs[sy, sx], o_nhit[sy, sx], k)


@numba.njit(cache=True, fastmath=True)
def box_mean(img, r, out):  # pragma: no cover - compiled
    """``out[y, x] = mean(img[y:y+r, x:x+r])`` (zeros beyond the image); ``out`` has the shape of ``img``."""
    H, W = img.shape
    inv = np.float32(1.0 / (r * r))
    row = np.zeros(W, np.float32)
    for y in range(H):
        for x in range(W):
            row[x] = 0.0
        for i in range(y, min(y + r, H)):
            for x in range(W):
                row[x] += img[i, x]
        for x in range(W):
            acc = np.float32(0.0)
            for j in range(x, min(x + r, W)):
                acc += row[j]
            out[y, x] = acc * inv


@numba.njit(cache=True)
def _bilinear_taps(m, n):  # pragma: no cover
    """For each of the ``m * n`` fine cells over ``m`` coarse cells: the two coarse taps (clamped to ``0..m-1``) and
    the weight of the second one, sampling at the fine cell's centre."""
    lo_tap = np.empty(m * n, np.int64)
    hi_tap = np.empty(m * n, np.int64)
    w = np.empty(m * n, np.float32)
    for j in range(m * n):
        f = (j + 0.5) / n - 0.5
        lo = int(np.floor(f))
        w[j] = f - lo
        lo_tap[j] = min(max(lo, 0), m - 1)
        hi_tap[j] = min(max(lo + 1, 0), m - 1)
    return lo_tap, hi_tap, w


@numba.njit(cache=True, fastmath=True)
def merge_patch_upsampled(values, observed, n, sum_, n_obs, n_hit, value, y0, x0, hit_level, k):  # pragma: no cover
    """:func:`merge_patch` of a patch ``n`` times coarser than the map, whose cell ``(0, 0)`` covers the map cells
    from array cell ``(y0, x0)``: every map cell under an observed patch cell takes the patch bilinearly at its
    centre (clamped at the patch border)."""
    H, W = values.shape
    # bilinear taps and weights of every fine column / row (the same for all rows / columns)
    xa, xb, wx = _bilinear_taps(W, n)
    ya, yb, wy = _bilinear_taps(H, n)
    one = np.float32(1.0)
    for i in range(H * n):
        ci = i // n
        ra, rb, fy = ya[i], yb[i], wy[i]
        y = y0 + i
        for j in range(W * n):
            if not observed[ci, j // n]:
                continue
            a, b, fx = xa[j], xb[j], wx[j]
            v = ((values[ra, a] * (one - fx) + values[ra, b] * fx) * (one - fy)
                 + (values[rb, a] * (one - fx) + values[rb, b] * fx) * fy)
            _add_evidence(sum_, n_obs, n_hit, value, y, x0 + j, v, 1, 1 if v > hit_level else 0, k)
