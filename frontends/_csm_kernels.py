"""Compiled inner loops of the correlative matcher (``frontends.csm``; numba, cached on disk by ``fgslam._numba``).

Each writes out, element by element, the same float operations in the same order as the numpy expression it
replaced (no fastmath: no reassociation, no fused multiply-add), and every sum that numpy reduced pairwise
(``np.sum`` of a 1-D array) is summed by ``_pairwise_sum`` in numpy's own order, so the results are
bit-identical; tests/test_csm_speed.py checks each against those expressions. The one exception is
``refine_level`` (``_refine``'s local grid), whose sums differ in order (see its comment; checked at a
tolerance). The searches (``nearest``, ``nearest_sorted``, ``neighbours``) and ``calibration_pass``'s sort give the
answer of the code they replaced whenever it is unique and return False (or -1) on an exact tie, where the caller
runs that code (k-d tree, numpy's sort). Imported only when a match runs (``csm._kernels()``), so importing the
matcher does not import numba. Every kernel is a module-level ``cache=True`` function (a jitted closure is never
cached on disk).
"""

from __future__ import annotations

import math

import numpy as np

from fgslam._numba import numba


@numba.njit(cache=True, nogil=True)
def bilinear(grid, ox, oy, c, s, px, py, origin_x, origin_y, res, pad, row, height, out):
    # gx = (ox + c px - s py - origin_x) / res - 0.5 + pad, clipped to the padded grid; bilinear weights. Per pose
    # the coordinates of all points first, then the gathers (measured 1.8x faster than one loop doing both).
    hi_x, hi_y = row - 2.0, height - 2.0
    n = out.shape[1]
    gxs, gys = np.empty(n), np.empty(n)
    for m in range(out.shape[0]):
        cm, sm, oxm, oym = c[m], s[m], ox[m], oy[m]
        for i in range(n):
            gx = (oxm + cm * px[i] - sm * py[i] - origin_x) / res - 0.5 + pad
            gy = (oym + sm * px[i] + cm * py[i] - origin_y) / res - 0.5 + pad
            gxs[i] = min(max(gx, 0.0), hi_x)
            gys[i] = min(max(gy, 0.0), hi_y)
        for i in range(n):
            gx, gy = gxs[i], gys[i]
            fx, fy = math.floor(gx), math.floor(gy)
            tx, ty = gx - fx, gy - fy
            i00 = int(fy) * row + int(fx)
            out[m, i] = (np.float64(grid[i00]) * (1 - tx) * (1 - ty) + np.float64(grid[i00 + 1]) * tx * (1 - ty)
                         + np.float64(grid[i00 + row]) * (1 - tx) * ty
                         + np.float64(grid[i00 + row + 1]) * tx * ty)


@numba.njit(cache=True, nogil=True)
def stamp(grid, width, height, cx, cy, radius, px, py, a, b, d, lo_x, lo_y, res, floor):
    # grid[cell] = max(grid[cell], -0.5 * d^T C^-1 d) over each point's (2 r + 1)^2 stamp, above the floor.
    # Per row only the columns near the ellipse m2 < -2 floor are tried (its exact chord, widened by two
    # cells: rounding moves a chord end by far less); each is still tested with the full expression.
    lim = -2.0 * floor
    for j in range(len(cx)):
        r = radius[j]
        for oy in range(-r, r + 1):
            gy = cy[j] + oy
            if gy < 0 or gy >= height:
                continue
            dy = lo_y + (gy + 0.5) * res - py[j]
            disc = b[j] * b[j] * dy * dy - a[j] * (d[j] * dy * dy - lim)
            half = math.sqrt(disc) / a[j] if disc > 0.0 else 0.0
            mid = -b[j] * dy / a[j] + px[j] - lo_x
            x0 = max(cx[j] - r, 0, int(math.floor((mid - half) / res - 0.5)) - 2)
            x1 = min(cx[j] + r, width - 1, int(math.ceil((mid + half) / res - 0.5)) + 2)
            for gx in range(x0, x1 + 1):
                dx = lo_x + (gx + 0.5) * res - px[j]
                val = -0.5 * (a[j] * dx * dx + 2.0 * b[j] * dx * dy + d[j] * dy * dy)
                k = gy * width + gx
                if val > floor and val > grid[k]:
                    grid[k] = val


@numba.njit(cache=True, nogil=True)
def gather(grid, flat_base, a, shift, out):
    # out[j, i] = grid[flat_base[a[j], i] + shift[j]] (float32 -> float64)
    for j in range(out.shape[0]):
        sh = shift[j]
        for i in range(out.shape[1]):
            out[j, i] = grid[flat_base[a[j], i] + sh]


@numba.njit(cache=True, nogil=True)
def window(grid, base, shift, weights, out):
    # out[a, m] = sum_i float64(grid[base[a, i] + shift[m]]) * weights[i], summed over i in order: the
    # sums of np.einsum("bnm,n->bm", grid[base[:, :, None] + shift], weights) with more than one pose per
    # angle (one product, one addition per point, no fused multiply-add; tests/test_csm_speed.py)
    for a in range(out.shape[0]):
        for m in range(out.shape[1]):
            out[a, m] = 0.0
        for i in range(base.shape[1]):
            o, wi = base[a, i], weights[i]
            for m in range(out.shape[1]):
                out[a, m] += np.float64(grid[o + shift[m]]) * wi


# -- self-calibration (``csm._calibration``, ``csm._member_pose_cov``) -----------------------------------------


@numba.njit(cache=True, nogil=True)
def _pairwise_block(a, lo, n):
    # numpy's pairwise_sum for n <= 128: 8 accumulators, combined as a tree, then the remainder in order
    if n < 8:
        res = -0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - (n % 8):
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _pairwise_sum(a, n):
    """``np.sum(a[:n])`` of a contiguous float64 array in numpy's order: blocks of at most 128 elements, larger
    ranges split in two at half the length rounded down to a multiple of 8 (evaluated with an explicit stack)."""
    if n <= 128:
        return 0.0 + _pairwise_block(a, 0, n)
    seg_lo = np.empty(128, np.int64)
    seg_n = np.empty(128, np.int64)
    seg_done = np.zeros(128, np.bool_)
    vals = np.empty(128)
    top, nv = 0, 0
    seg_lo[0], seg_n[0], seg_done[0] = 0, n, False
    while top >= 0:
        lo, m, done = seg_lo[top], seg_n[top], seg_done[top]
        top -= 1
        if m <= 128:
            vals[nv] = _pairwise_block(a, lo, m)
            nv += 1
        elif done:
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
        else:
            half = m // 2
            half -= half % 8
            top += 1
            seg_lo[top], seg_n[top], seg_done[top] = lo, m, True
            top += 1  # the right half is popped second, so its value lands after the left one's
            seg_lo[top], seg_n[top], seg_done[top] = lo + half, m - half, False
            top += 1
            seg_lo[top], seg_n[top], seg_done[top] = lo, half, False
    return 0.0 + vals[0]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def point_terms(q, pose, resid, j, to_lines, ref_xy, centres, linear, normals, normal_var, cov, med1, med2,
                m2, scaled, lin, info, grad):
    """Per scan point ``i`` against reference point ``j[i]``, in one pass (``csm._point_terms``; it replaced the
    numpy functions ``_line_residuals``, ``_residual_terms``, ``_point_information``, ``_point_gradient``, kept as
    references in tests/test_csm_speed.py):

    - ``to_lines``: ``resid[i] = q[i] - (centres[j] if linear[j] else ref_xy[j])`` is written; else ``resid`` is
      read as given;
    - ``m2[i]``: squared Mahalanobis residual, 1 dof across a line, 2 dof elsewhere; ``scaled[i] = m2[i] /
      (med1 or med2)``; ``lin[i] = linear[j]``;
    - ``info (n,3,3)``: Gauss-Newton information ``J^T C^-1 J`` (or the line's, minus the normal's tilt part);
    - ``grad (n,3)``: ``J^T C^-1 r`` (or the line's), both with ``J = [I, dR/dtheta p]`` about ``pose``.
    """
    for i in range(len(j)):
        jj = j[i]
        is_line = linear[jj]
        lin[i] = is_line
        if to_lines:
            if is_line:
                resid[i, 0] = q[i, 0] - centres[jj, 0]
                resid[i, 1] = q[i, 1] - centres[jj, 1]
            else:
                resid[i, 0] = q[i, 0] - ref_xy[jj, 0]
                resid[i, 1] = q[i, 1] - ref_xy[jj, 1]
        rx, ry = resid[i, 0], resid[i, 1]
        cxx, cxy, cyy = cov[jj, 0, 0], cov[jj, 0, 1], cov[jj, 1, 1]
        a = -(q[i, 1] - pose[1])
        b = q[i, 0] - pose[0]
        if is_line:
            n0, n1 = normals[jj, 0], normals[jj, 1]
            var_n = n0 * n0 * cxx + 2.0 * n0 * n1 * cxy + n1 * n1 * cyy
            t = n0 * rx + n1 * ry
            m2[i] = t * t / var_n
            scaled[i] = m2[i] / med1
            jn0, jn1, jn2 = n0, n1, n0 * a + n1 * b
            jt0, jt1, jt2 = -n1, n0, -n1 * a + n0 * b
            tv = normal_var[jj]
            info[i, 0, 0] = (jn0 * jn0 - tv * jt0 * jt0) / var_n
            info[i, 0, 1] = (jn0 * jn1 - tv * jt0 * jt1) / var_n
            info[i, 0, 2] = (jn0 * jn2 - tv * jt0 * jt2) / var_n
            info[i, 1, 1] = (jn1 * jn1 - tv * jt1 * jt1) / var_n
            info[i, 1, 2] = (jn1 * jn2 - tv * jt1 * jt2) / var_n
            info[i, 2, 2] = (jn2 * jn2 - tv * jt2 * jt2) / var_n
            rn = t / var_n
            grad[i, 0] = n0 * rn
            grad[i, 1] = n1 * rn
            grad[i, 2] = jn2 * rn
        else:
            det = cxx * cyy - cxy * cxy
            p_, q_, r_ = cyy / det, -cxy / det, cxx / det
            m2[i] = p_ * rx * rx + 2.0 * q_ * rx * ry + r_ * ry * ry
            scaled[i] = m2[i] / med2
            info[i, 0, 0] = p_
            info[i, 0, 1] = q_
            info[i, 1, 1] = r_
            info[i, 0, 2] = p_ * a + q_ * b
            info[i, 1, 2] = q_ * a + r_ * b
            info[i, 2, 2] = p_ * a * a + 2.0 * q_ * a * b + r_ * b * b
            ux = p_ * rx + q_ * ry
            uy = q_ * rx + r_ * ry
            grad[i, 0] = ux
            grad[i, 1] = uy
            grad[i, 2] = a * ux + b * uy
        info[i, 1, 0] = info[i, 0, 1]
        info[i, 2, 0] = info[i, 0, 2]
        info[i, 2, 1] = info[i, 1, 2]


@numba.njit(cache=True, nogil=True)
def variance_factor(m2, lin, w, scaled, order, gate1, gate2, dof1, dof2, inl):
    """``csm._variance_factor`` after its ``np.argsort`` (``order`` of ``scaled``): the weighted median of
    ``scaled`` (a sequential cumulative sum, the first index reaching half of it), then the gated mean per dof
    iterated; writes the final inlier mask to ``inl`` and returns the factor."""
    n = len(m2)
    cw = np.empty(n)
    cw[0] = w[order[0]]
    for i in range(1, n):
        cw[i] = cw[i - 1] + w[order[i]]
    half = 0.5 * cw[n - 1]
    idx = 0
    while idx < n - 1 and not (cw[idx] >= half):
        idx += 1
    med = scaled[order[idx]]
    k = 1e-6 if 1e-6 > med else med  # Python's max(med, 1e-6)
    num = np.empty(n)
    den = np.empty(n)
    for _ in range(20):
        cnt = 0
        for i in range(n):
            if m2[i] < (gate1 if lin[i] else gate2) * k:
                num[cnt] = w[i] * m2[i]
                den[cnt] = w[i] * (dof1 if lin[i] else dof2)
                cnt += 1
        if cnt == 0:
            break
        k_new = _pairwise_sum(num, cnt) / _pairwise_sum(den, cnt)
        done = abs(k_new - k) <= 1e-3 * k
        k = k_new
        if done:
            break
    for i in range(n):
        inl[i] = m2[i] < (gate1 if lin[i] else gate2) * k
    return k


@numba.njit(cache=True, nogil=True)
def gauss_newton_sums(w, inl, grad, info, g, h, gsum):
    """With ``use = w * inl``: ``g = grad * use[:, None]``, ``h = np.einsum("n,nij->ij", use, info)`` and
    ``gsum = g.sum(axis=0)``, each summed over the points in order (as numpy does for these two: one product,
    one addition per point, from zero)."""
    for r in range(3):
        gsum[r] = 0.0
        for c in range(3):
            h[r, c] = 0.0
    for i in range(len(w)):
        u = w[i] * (1.0 if inl[i] else 0.0)
        for r in range(3):
            g[i, r] = grad[i, r] * u
            gsum[r] += g[i, r]
            for c in range(3):
                h[r, c] += u * info[i, r, c]


@numba.njit(cache=True, nogil=True)
def nearest(ref_xy, q, j):
    """``j[i]``: index of the reference point nearest to ``q[i]`` (squared distance ``dx * dx + dy * dy``, by
    brute force). Returns False when some query has two reference points at exactly the same distance (the k-d
    tree may then pick the other one: the caller asks the tree instead)."""
    for i in range(q.shape[0]):
        qx, qy = q[i, 0], q[i, 1]
        best, arg, tie = np.inf, 0, False
        for k in range(ref_xy.shape[0]):
            dx = qx - ref_xy[k, 0]
            dy = qy - ref_xy[k, 1]
            d = dx * dx + dy * dy
            if d < best:
                best, arg, tie = d, k, False
            elif d == best:
                tie = True
        if tie or not best < np.inf:
            return False
        j[i] = arg
    return True


@numba.njit(cache=True, nogil=True)
def transform(pose, c, s, pts, out):
    """``fgslam.se2.transform_points(pose, pts)`` with ``c, s = np.cos(pose[2]), np.sin(pose[2])`` given."""
    for i in range(pts.shape[0]):
        out[i, 0] = pose[0] + c * pts[i, 0] - s * pts[i, 1]
        out[i, 1] = pose[1] + s * pts[i, 0] + c * pts[i, 1]


@numba.njit(cache=True, nogil=True)
def cell_indices(prior, c, s, px, py, origin_x, origin_y, res, lo, hi_x, hi_y, pad, row, out):
    """``CorrelativeScanMatcher._prepare``'s flat cell indices ``out (A, n)``: per angle ``(c[a], s[a])`` the point
    ``prior[:2] + R p`` floored to its cell, clipped to ``[lo, hi]`` (as ``np.clip`` on the floats), then padded:
    ``(iy + pad) * row + ix + pad``."""
    for a in range(out.shape[0]):
        for i in range(out.shape[1]):
            gx = prior[0] + c[a] * px[i] - s[a] * py[i]
            gy = prior[1] + s[a] * px[i] + c[a] * py[i]
            ix = min(max(math.floor((gx - origin_x) / res), lo), hi_x)
            iy = min(max(math.floor((gy - origin_y) / res), lo), hi_y)
            out[a, i] = (int(iy) + pad) * row + int(ix) + pad


# --- _refine, one local grid in one call. Unlike the kernels above, NOT the numpy expressions' float order: the
# per-pose weighted sum uses four interleaved partial sums (numpy: a BLAS gemv), the marginals and moments are
# serial sums (numpy: its own reduction orders, a BLAS gemv/gemm), so the results differ from
# tests/test_csm_speed.py's numpy reference of ``_refine`` in the last bits (checked there at a stated tolerance).
# The scores' bilinear terms and ``p``'s normaliser (``_pairwise_sum``, as ``np.sum``) keep numpy's order.

@numba.njit(cache=True, nogil=True, inline="always")
def _bilinear_at(grid, i00, row, ax, bx, ay, by):
    # the bilinear kernel's value at cell i00 with weights (1 - tx, tx, 1 - ty, ty), same operations
    return (np.float64(grid[i00]) * ax * ay + np.float64(grid[i00 + 1]) * bx * ay
            + np.float64(grid[i00 + row]) * ax * by + np.float64(grid[i00 + row + 1]) * bx * by)


@numba.njit(cache=True, nogil=True, inline="always")
def _same_bits(a, b):
    # a == b with the sign of a zero (NaN never equals)
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


@numba.njit(cache=True, nogil=True)
def _first_equal(u, v):
    # per index k, the first index j <= k with (u[j], v[j]) the same bits as (u[k], v[k])
    out = np.empty(len(u), np.int64)
    for k in range(len(u)):
        out[k] = k
        for j in range(k):
            if _same_bits(u[j], u[k]) and _same_bits(v[j], v[k]):
                out[k] = j
                break
    return out


@numba.njit(cache=True, nogil=True)
def refine_level(grid, ox, oy, c, s, px, py, w, origin_x, origin_y, res, pad, row, height, offsets, temp, free,
                 border, spacing, p, clipped, mean, cov):
    # p = normalised exp((sc - max sc) / temp) of the bilinear scores sc at the 9^3 poses of csm._FINE's order
    # (pose m = 81 ix + 9 iy + it: x ox[ix], y oy[iy], angle c[it], s[it]); clipped[a] = free axis whose end
    # plane of the marginal reaches border x its largest plane; mean, cov = p-weighted moments of the offsets
    # plus spacing^2 / 12 on the diagonal. Returns argmax p (first). A point's grid column (gx) depends only on
    # (ix, it) and its row (gy) only on (iy, it), so both are computed once per pair (the bilinear kernel's
    # expressions, bit for bit) and shared by the 9 poses that use them.
    # A fixed axis (half-width 0) gives 9 equal values on it: each x / y / angle value is scored once, at its first
    # occurrence (rep_*: the first index holding the same bits), and the poses repeating it copy that score.
    hi_x, hi_y = row - 2.0, height - 2.0
    n = len(px)
    n4 = n - n % 4
    n_pose = len(p)
    rep_x, rep_y, rep_t = _first_equal(ox, ox), _first_equal(oy, oy), _first_equal(c, s)
    col, tx0, tx1 = np.empty((9, 9, n), np.int64), np.empty((9, 9, n)), np.empty((9, 9, n))
    rw, ty0, ty1 = np.empty((9, 9, n), np.int64), np.empty((9, 9, n)), np.empty((9, 9, n))
    for it in range(9):
        if rep_t[it] != it:
            continue
        ct, st = c[it], s[it]
        for k in range(9):
            oxk, oyk = ox[k], oy[k]
            for i in range(n):
                gx = min(max((oxk + ct * px[i] - st * py[i] - origin_x) / res - 0.5 + pad, 0.0), hi_x)
                gy = min(max((oyk + st * px[i] + ct * py[i] - origin_y) / res - 0.5 + pad, 0.0), hi_y)
                fx, fy = math.floor(gx), math.floor(gy)
                col[it, k, i], tx1[it, k, i] = int(fx), gx - fx
                tx0[it, k, i] = 1 - tx1[it, k, i]
                rw[it, k, i], ty1[it, k, i] = int(fy) * row, gy - fy
                ty0[it, k, i] = 1 - ty1[it, k, i]
    for it in range(9):
        for ix in range(9):
            if rep_t[it] != it or rep_x[ix] != ix:  # scored already (loop order: it, ix, iy)
                for iy in range(9):
                    p[81 * ix + 9 * iy + it] = p[81 * rep_x[ix] + 9 * rep_y[iy] + rep_t[it]]
                continue
            cx, ax, bx = col[it, ix], tx0[it, ix], tx1[it, ix]
            for iy in range(9):
                if rep_y[iy] != iy:
                    p[81 * ix + 9 * iy + it] = p[81 * ix + 9 * rep_y[iy] + it]
                    continue
                ry, ay, by = rw[it, iy], ty0[it, iy], ty1[it, iy]
                a0 = a1 = a2 = a3 = 0.0
                for i in range(0, n4, 4):
                    a0 += _bilinear_at(grid, ry[i] + cx[i], row, ax[i], bx[i], ay[i], by[i]) * w[i]
                    a1 += _bilinear_at(grid, ry[i + 1] + cx[i + 1], row, ax[i + 1], bx[i + 1], ay[i + 1],
                                       by[i + 1]) * w[i + 1]
                    a2 += _bilinear_at(grid, ry[i + 2] + cx[i + 2], row, ax[i + 2], bx[i + 2], ay[i + 2],
                                       by[i + 2]) * w[i + 2]
                    a3 += _bilinear_at(grid, ry[i + 3] + cx[i + 3], row, ax[i + 3], bx[i + 3], ay[i + 3],
                                       by[i + 3]) * w[i + 3]
                for i in range(n4, n):
                    a0 += _bilinear_at(grid, ry[i] + cx[i], row, ax[i], bx[i], ay[i], by[i]) * w[i]
                p[81 * ix + 9 * iy + it] = (a0 + a1) + (a2 + a3)
    top = p[0]
    for m in range(1, n_pose):
        top = max(top, p[m])
    for m in range(n_pose):
        p[m] = math.exp((p[m] - top) / temp)
    total = _pairwise_sum(p, n_pose)
    best, best_p = 0, -1.0
    marg = np.zeros((3, 9))
    for m in range(n_pose):
        p[m] = p[m] / total
        if p[m] > best_p:
            best, best_p = m, p[m]
        marg[0, m // 81] += p[m]
        marg[1, (m // 9) % 9] += p[m]
        marg[2, m % 9] += p[m]
    for a in range(3):
        clipped[a] = free[a] and max(marg[a, 0], marg[a, 8]) >= border * marg[a].max()
        mean[a] = 0.0
        for m in range(n_pose):
            mean[a] += p[m] * offsets[m, a]
    for a in range(3):
        for b in range(a, 3):
            t = 0.0
            for m in range(n_pose):
                t += (offsets[m, a] - mean[a]) * p[m] * (offsets[m, b] - mean[b])
            cov[a, b] = t
            cov[b, a] = t
        cov[a, a] += spacing[a] ** 2 / 12.0
    return best


@numba.njit(cache=True, nogil=True, inline="always")
def _maximum(a, b):
    # np.maximum of two floats: a NaN in either wins
    return a if (a >= b or a != a) else b


@numba.njit(cache=True, nogil=True)
def refine(grid, px, py, w, prior, origin_x, origin_y, res, pad, row, height, fine, best, mean, cov, scale, sharp,
           fixed, temp, border, levels, out_mean, out_cov):
    # csm._refine's loop over its local grids (its former numpy control flow and element-wise expressions, each
    # level a refine_level call with the arguments csm._refine_level passed): returns 1 with the last unclipped
    # level's moments in out_mean / out_cov, or 0 (None: the first grid still clips the mass after 3 widenings).
    # The cos / sin of the level's angles are libm's, as numpy's (tests/test_csm_speed.py checks _refine bit for
    # bit against that loop).
    n_pose = fine.shape[0]
    centre, half, spacing = np.empty(3), np.empty(3), np.empty(3)
    free = np.empty(3, np.bool_)
    for a in range(3):
        centre[a] = best[a] if sharp[a] else mean[a]
        half[a] = scale[a] if sharp[a] else _maximum(4.0 * np.sqrt(cov[a, a]), scale[a])
        if fixed[a]:
            centre[a], half[a] = best[a], 0.0
        free[a] = not fixed[a]
    offsets = np.empty((n_pose, 3))
    p, clipped, m, c = np.empty(n_pose), np.empty(3, np.bool_), np.empty(3), np.empty((3, 3))
    ox, oy, cs, sn = np.empty(9), np.empty(9), np.empty(9), np.empty(9)
    found = False
    level = 0
    widen = 0
    while level < levels:
        for k in range(n_pose):
            for a in range(3):
                offsets[k, a] = centre[a] + fine[k, a] * half[a]
        for a in range(3):
            spacing[a] = half[a] / 4.0
        for k in range(9):  # fine's pose 81 ix + 9 iy + it: x by ix, y by iy, angle by it
            ox[k] = prior[0] + offsets[81 * k, 0]
            oy[k] = prior[1] + offsets[9 * k, 1]
            th = prior[2] + offsets[k, 2]
            cs[k], sn[k] = np.cos(th), np.sin(th)
        ipeak = refine_level(grid, ox, oy, cs, sn, px, py, w, origin_x, origin_y, res, pad, row, height, offsets,
                             temp, free, border, spacing, p, clipped, m, c)
        if clipped[0] or clipped[1] or clipped[2]:
            if found:
                return 1  # a zoomed grid clips the peak: keep the previous (unclipped) one
            if widen == 3:
                return 0
            for a in range(3):  # a ridge longer than the first grid: widen the clipped axes
                if clipped[a]:
                    half[a] = 2.0 * half[a]
            widen += 1
            continue
        level += 1
        found = True
        out_mean[:] = m
        out_cov[:, :] = c
        unresolved = False
        for a in range(3):
            u = np.sqrt(c[a, a]) < 0.5 * spacing[a] and not fixed[a]
            unresolved |= u
            # the next level's centre and half-width (numpy's np.where of both branches, then the fixed axes)
            centre[a] = offsets[ipeak, a] if u else m[a]
            half[a] = spacing[a] if u else _maximum(4.0 * np.sqrt(c[a, a]), spacing[a])
            if fixed[a]:
                centre[a], half[a] = best[a], 0.0
        if not unresolved:
            break
    return 1 if found else 0


@numba.njit(cache=True, nogil=True, inline="always")
def _walk_sorted(qx, qy, sorted_xy, start, stop, step, best, arg, tie):
    """``nearest_sorted``'s walk over ``sorted_xy[start:stop:step]`` from the best so far: stops where the x distance
    alone exceeds the best squared distance."""
    for k in range(start, stop, step):
        dx = qx - sorted_xy[k, 0]
        if dx * dx > best:
            break
        dy = qy - sorted_xy[k, 1]
        d = dx * dx + dy * dy
        if d < best:
            best, arg, tie = d, k, False
        elif d == best:
            tie = True
    return best, arg, tie


@numba.njit(cache=True, nogil=True)
def nearest_sorted(sorted_x, sorted_xy, order, q, j):
    """``nearest``'s answer (the same squared distances, the same tie rule) from the reference points sorted by x
    (``sorted_xy``; ``order``: their indices in ``ref_xy``): each query walks out from its x position on both sides
    and stops where the x distance alone exceeds the best squared distance (such a point is neither nearer nor as
    near: adding ``dy * dy >= 0`` cannot round below ``dx * dx``). A tie is a tie whatever the visiting order, so the
    answer and the False return are ``nearest``'s."""
    n = sorted_x.shape[0]
    for i in range(q.shape[0]):
        qx, qy = q[i, 0], q[i, 1]
        best, arg, tie = np.inf, 0, False
        start = np.searchsorted(sorted_x, qx)
        best, arg, tie = _walk_sorted(qx, qy, sorted_xy, start, n, 1, best, arg, tie)
        best, arg, tie = _walk_sorted(qx, qy, sorted_xy, start - 1, -1, -1, best, arg, tie)
        if tie or not best < np.inf:
            return False
        j[i] = order[arg]
    return True


@numba.njit(cache=True, nogil=True, error_model="numpy")
def calibration_pass(pose, c, s, pts, w, sorted_x, sorted_xy, order, ref_xy, centres, linear, normals, normal_var,
                     cov, med1, med2, gate1, gate2, dof1, dof2, q, j, resid, m2, scaled, lin, info, grad, inl, g, h,
                     gsum):
    """One pass of ``csm._calibration`` in one call: ``transform`` of ``pts`` by ``pose``, ``nearest_sorted``,
    ``point_terms`` to the lines, the sort of ``scaled``, ``variance_factor`` and ``gauss_newton_sums``, the same
    kernels in the same order. Returns the variance factor, or -1.0 where the separate steps must decide: an exact
    tie of nearest reference points (the k-d tree's pick) or of two ``scaled`` values or a NaN among them (numpy's
    sort order, which this sort need not share)."""
    transform(pose, c, s, pts, q)
    if not nearest_sorted(sorted_x, sorted_xy, order, q, j):
        return -1.0
    point_terms(q, pose, resid, j, True, ref_xy, centres, linear, normals, normal_var, cov, med1, med2, m2, scaled,
                lin, info, grad)
    rank = np.argsort(scaled)
    for i in range(len(rank)):
        v = scaled[rank[i]]
        if v != v or (i > 0 and v == scaled[rank[i - 1]]):
            return -1.0
    k = variance_factor(m2, lin, w, scaled, rank, gate1, gate2, dof1, dof2, inl)
    gauss_newton_sums(w, inl, grad, info, g, h, gsum)
    return k


# -- the reference points' local geometry (``csm._local_structure``) -------------------------------------------


@numba.njit(cache=True, nogil=True)
def neighbours(data, rows, k, upper, dist, idx):
    """``cKDTree(data).query(data[rows], k=k, distance_upper_bound=upper)`` without the tree: per query the ``k``
    nearest points with squared distance ``(x_0 - q_0)^2 + (x_1 - q_1)^2`` below ``upper * upper`` (the tree's
    sum and strict bound), in increasing order, ``dist`` their square roots, ``idx`` their rows (``len(data)`` and
    inf where fewer were found). The points are swept in x order outwards from the query's x on both sides, each
    side stopped where the x distance alone reaches the bound or exceeds the ``k + 1``-th nearest so far (such a
    point can neither enter nor tie: adding ``dy * dy >= 0`` cannot round below ``dx * dx``). Returns False when
    two of the ``k + 1`` nearest are exactly as near (the tree's visiting order decides which it keeps and how it
    orders them: the caller asks the tree)."""
    n = data.shape[0]
    ub2 = upper * upper
    order = np.argsort(data[:, 0])
    xs = np.empty(n)
    for p in range(n):
        xs[p] = data[order[p], 0]
    best_d = np.empty(k + 1)
    best_i = np.empty(k + 1, np.int64)
    for r in range(len(rows)):
        qx, qy = data[rows[r], 0], data[rows[r], 1]
        cnt = 0
        start = np.searchsorted(xs, qx)
        for side in range(2):
            p = start if side == 0 else start - 1
            while 0 <= p < n:
                r0 = xs[p] - qx
                if r0 * r0 >= ub2 or (cnt == k + 1 and r0 * r0 > best_d[k]):
                    break
                r1 = data[order[p], 1] - qy
                d = r0 * r0 + r1 * r1
                if d < ub2 and (cnt < k + 1 or d < best_d[k]):
                    pos = cnt if cnt < k + 1 else k
                    while pos > 0 and best_d[pos - 1] > d:  # insertion into the k + 1 nearest so far
                        best_d[pos], best_i[pos] = best_d[pos - 1], best_i[pos - 1]
                        pos -= 1
                    best_d[pos], best_i[pos] = d, order[p]
                    if cnt < k + 1:
                        cnt += 1
                p = p + 1 if side == 0 else p - 1
        for c in range(1, cnt):
            if best_d[c] == best_d[c - 1]:
                return False
        for c in range(k):
            if c < cnt:
                dist[r, c] = math.sqrt(best_d[c])
                idx[r, c] = best_i[c]
            else:
                dist[r, c] = np.inf
                idx[r, c] = n
    return True


@numba.njit(cache=True, nogil=True)
def line_moments(dist, idx, radius, pts, count, cx, cy, sxx, syy, sxy):
    """Per query row ``r`` of ``neighbours``' answer (``idx`` already clipped to ``len(pts) - 1``): the neighbours
    within ``radius[r]`` (``count``), their centroid and second moments with weights ``ok / max(count, 1)``:
    ``np.sum(wts * nx, axis=1)``, ``np.sum(wts * dx * dx, axis=1)`` etc. of ``csm._local_structure``, each row
    summed in numpy's pairwise order."""
    k = dist.shape[1]
    wts, a, b, c = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    for r in range(dist.shape[0]):
        m = 0
        for i in range(k):
            if dist[r, i] <= radius[r]:
                m += 1
        count[r] = m
        div = float(max(m, 1))
        for i in range(k):
            wts[i] = (1.0 if dist[r, i] <= radius[r] else 0.0) / div
            a[i] = wts[i] * pts[idx[r, i], 0]
            b[i] = wts[i] * pts[idx[r, i], 1]
        mx, my = _pairwise_sum(a, k), _pairwise_sum(b, k)
        cx[r], cy[r] = mx, my
        for i in range(k):
            dx = pts[idx[r, i], 0] - mx
            dy = pts[idx[r, i], 1] - my
            a[i] = wts[i] * dx * dx
            b[i] = wts[i] * dy * dy
            c[i] = wts[i] * dx * dy
        sxx[r], syy[r], sxy[r] = _pairwise_sum(a, k), _pairwise_sum(b, k), _pairwise_sum(c, k)


@numba.njit(cache=True, nogil=True)
def surface_statistics(p, kx, ky, ka, s, s_max, halves, res, step, off, ratio, drop):
    """``CorrelativeScanMatcher._result``'s bookkeeping of the returned poses, in its float order: ``p /= p.sum()``
    (numpy's pairwise sum), ``off = np.stack([kx * res, ky * res, ka * step], axis=1)``, per axis with a positive
    half-width the border mass ratio ``max(marg[0], marg[-1]) / marg.max()`` of ``np.bincount(k + half,
    weights=p)`` (summed in pose order) and the drop ``s_max - max(s on a border plane)`` (inf if none there);
    ratio 1 and drop 0 on an axis not searched. Returns ``np.sum(p > 1e-12)``."""
    n = len(p)
    total = _pairwise_sum(p, n)
    support = 0
    for i in range(n):
        p[i] = p[i] / total
        if p[i] > 1e-12:
            support += 1
        off[i, 0] = kx[i] * res
        off[i, 1] = ky[i] * res
        off[i, 2] = ka[i] * step
    for axis in range(3):
        half = halves[axis]
        k = kx if axis == 0 else (ky if axis == 1 else ka)
        if half == 0:
            ratio[axis], drop[axis] = 1.0, 0.0
            continue
        marg = np.zeros(2 * half + 1)
        top, border = -np.inf, False
        for i in range(n):
            marg[k[i] + half] += p[i]
            if abs(k[i]) == half:
                if not border or s[i] > top:
                    top = s[i]
                border = True
        heaviest = marg[0]
        for m in range(1, len(marg)):
            if marg[m] > heaviest:
                heaviest = marg[m]
        end = marg[-1] if marg[-1] > marg[0] else marg[0]
        ratio[axis] = end / heaviest
        drop[axis] = s_max - top if border else np.inf
    return support
