"""Compiled Doppler ego-velocity fit (``frontends.doppler.estimate_ego_velocity``; numba, cached on disk by
``fgslam._numba``).

One call does what the numpy fit did after drawing its RANSAC pairs: the hypotheses (Cramer's rule), every
hypothesis' residuals against the spread model and its inlier count, the best one (the first of the largest count,
``np.argmax``'s tie rule), the refit loop, the final weighted fit, the optional unbiased refit and the MAD scale.
The element-wise expressions are written in numpy's order (no fastmath), so the hypotheses, spreads and counts are
those of numpy; the hypothesis residuals are plain products where numpy's ``hyp @ A.T`` ran OpenBLAS with fused
multiply-adds, which can flip an inlier test only on a residual within one rounding of its threshold. The 2x2
solves are closed-form instead of ``np.linalg.pinv``/``inv``/``eigvalsh`` (LAPACK), so the velocity and covariance
agree with the numpy fit to a few units in the last place, not bit for bit (tests/test_doppler_kernel.py compares
both, benchmarks/results/tunnel_drift.md 13b what that does to a replay). ``pooled_bisection`` (the noise level
pooled over many scans) and ``scan_residuals`` (a fitted scan's per-detection inliers and residuals) are bit-identical
to the numpy code they replaced (checked in the same test file). ``usable`` + ``online_fit`` are the online tunnel's
per-scan fit and residuals in one call (``frontends.doppler.fit_with_residuals``: the same kernels inside, the same
bytes as the two calls; tests/test_doppler_online_speed.py). Imported on the first fit (``doppler._kernel()``),
so importing the module does not import numba; every kernel is a module-level ``cache=True`` function, cached in
``fgslam._numba.cache_dir()``.
"""

from __future__ import annotations

import math

import numpy as np

from fgslam._numba import numba

# status codes returned by ``fit`` (frontends.doppler maps them onto DopplerStatus)
OK, NO_CONSENSUS, DEGENERATE, TOO_FAST = 0, 1, 2, 3


@numba.njit(cache=True, nogil=True)
def _pinv_sym(a, b, d):
    # pseudo-inverse of the symmetric PSD [[a, b], [b, d]] with pinv's cutoff (singular values below 1e-15 x the
    # largest are dropped): the inverse, the rank-1 pseudo-inverse M / tr², or zero
    tr = a + d
    disc = math.sqrt((a - d) * (a - d) + 4.0 * b * b)
    lo = 0.5 * (tr - disc)
    hi = 0.5 * (tr + disc)
    if hi <= 0.0:
        return 0.0, 0.0, 0.0
    if lo <= 1e-15 * hi:
        t2 = tr * tr
        return a / t2, b / t2, d / t2
    det = a * d - b * b
    return d / det, -b / det, a / det


@numba.njit(cache=True, nogil=True)
def _weighted(ca, sa, du, w, mask):
    # min Σ w (A v - b)², A = -[cos, sin] over the masked detections: (v_x, v_y) and (AᵀWA)⁻¹ as (c00, c01, c11)
    i00 = 0.0
    i01 = 0.0
    i11 = 0.0
    r0 = 0.0
    r1 = 0.0
    for j in range(du.size):
        if mask[j]:
            x0, x1 = -ca[j], -sa[j]
            wx0, wx1 = x0 * w[j], x1 * w[j]
            i00 += wx0 * x0
            i01 += wx0 * x1
            i11 += wx1 * x1
            r0 += wx0 * du[j]
            r1 += wx1 * du[j]
    c00, c01, c11 = _pinv_sym(i00, i01, i11)
    return c00 * r0 + c01 * r1, c01 * r0 + c11 * r1, c00, c01, c11


@numba.njit(cache=True, nogil=True)
def _spread(vx, vy, ca, sa, sau, dsig2, out):
    # predicted std of each residual: sqrt(σ_d² + ((v_x sin a − v_y cos a) σ_a)²)
    for j in range(out.size):
        g = (vx * sa[j] - vy * ca[j]) * sau[j]
        out[j] = math.sqrt(dsig2 + g * g)


@numba.njit(cache=True, nogil=True)
def _median(x):
    y = np.sort(x)
    n = y.size
    h = n // 2
    if n % 2:
        return y[h]
    return (y[h - 1] + y[h]) / 2.0


@numba.njit(cache=True, nogil=True)
def fit(au, du, sau, i1, i2, dsig, k_sig, min_inliers, min_ratio, min_spread_deg, max_speed, unbiased, mask):
    """Fit one scan's usable detections ``au, du, sau (M,)`` from the RANSAC pairs ``i1, i2 (K,)``; fills ``mask
    (M,) bool`` (the inliers) and returns ``(status, v_x, v_y, c00, c01, c11, scale)`` (sensor frame, the unit
    covariance times ``scale²``; only ``status`` means anything unless it is ``OK``)."""
    m = au.size
    ca = np.cos(au)
    sa = np.sin(au)
    dsig2 = dsig * dsig
    nan = math.nan
    # hypotheses: the first of the largest inlier count wins
    best_n = -1
    bx = 0.0
    by = 0.0
    any_good = False
    for k in range(i1.size):
        p, q = i1[k], i2[k]
        a11, a12, a21, a22 = -ca[p], -sa[p], -ca[q], -sa[q]
        det = a11 * a22 - a12 * a21
        if not abs(det) > 1e-3:  # the two azimuths must differ by more than ~0.06°
            continue
        any_good = True
        vx = (du[p] * a22 - a12 * du[q]) / det
        vy = (a11 * du[q] - du[p] * a21) / det
        cnt = 0
        for j in range(m):
            g = (vx * sa[j] - vy * ca[j]) * sau[j]
            if abs(vx * -ca[j] + vy * -sa[j] - du[j]) < k_sig * math.sqrt(dsig2 + g * g):
                cnt += 1
        if cnt > best_n:
            best_n, bx, by = cnt, vx, vy
    if not any_good:
        return DEGENERATE, nan, nan, nan, nan, nan, nan
    sp = np.empty(m)
    w = np.empty(m)
    new = np.empty(m, dtype=np.bool_)
    _spread(bx, by, ca, sa, sau, dsig2, sp)
    n_in = 0
    for j in range(m):
        mask[j] = abs(bx * -ca[j] + by * -sa[j] - du[j]) < k_sig * sp[j]
        n_in += mask[j]
    vx, vy = bx, by
    for _ in range(3):  # refit on the consensus set, then re-select the inliers with the refined model
        if n_in < 2:
            break
        _spread(vx, vy, ca, sa, sau, dsig2, sp)
        for j in range(m):
            w[j] = 1.0 / (sp[j] * sp[j])
        vx, vy, _c00, _c01, _c11 = _weighted(ca, sa, du, w, mask)
        _spread(vx, vy, ca, sa, sau, dsig2, sp)
        same = True
        n_new = 0
        for j in range(m):
            new[j] = abs(-ca[j] * vx + -sa[j] * vy - du[j]) < k_sig * sp[j]
            n_new += new[j]
            same = same and new[j] == mask[j]
        if same:
            break
        mask[:] = new
        n_in = n_new
    if n_in < min_inliers or n_in < min_ratio * m:
        return NO_CONSENSUS, nan, nan, nan, nan, nan, nan
    lo = math.inf
    hi = -math.inf
    for j in range(m):
        if mask[j]:
            lo = min(lo, au[j])
            hi = max(hi, au[j])
    if (hi - lo) * (180.0 / math.pi) < min_spread_deg:
        return DEGENERATE, nan, nan, nan, nan, nan, nan
    _spread(vx, vy, ca, sa, sau, dsig2, sp)
    for j in range(m):
        w[j] = 1.0 / (sp[j] * sp[j])
    vx, vy, c00, c01, c11 = _weighted(ca, sa, du, w, mask)
    if unbiased:
        vx, vy, c00, c01, c11 = _unbiased(au, du, sp, sau, mask, vx, vy, c00, c01, c11)
    r = np.empty(n_in)
    i = 0
    for j in range(m):
        if mask[j]:
            r[i] = (-ca[j] * vx + -sa[j] * vy - du[j]) / sp[j]
            i += 1
    med = _median(r)
    scale = max(1.0, 1.4826 * _median(np.abs(r - med)) * math.sqrt(n_in / max(n_in - 2, 1)))
    s2 = scale * scale
    if math.hypot(vx, vy) > max_speed:
        return TOO_FAST, nan, nan, nan, nan, nan, nan
    return OK, vx, vy, c00 * s2, c01 * s2, c11 * s2, scale


@numba.njit(cache=True, nogil=True)
def _unbiased(au, du, sp, sau, mask, vx, vy, c00, c01, c11):
    """Least squares of ``b = -(v_x cos a + v_y sin a)`` on *measured* azimuths ``a + e``, ``e ~ N(0, σ_a²)`` (the
    masked detections), without the two biases of the weighted fit: (1) the weights ``1/spread²`` use ``σ_a`` at
    the measured azimuth, which is correlated with its noise (the ARS408 table rises from 1° to 5° over 45–60°: a
    detection pushed inwards gets a smaller σ, a larger weight and a regressor ``|sin a_m| < |sin a|``, so it
    over-states the speed; about +0.3 % on 45–60°), hence equal weights; (2) the errors-in-variables attenuation:
    with ``ρ = exp(-σ_a²/2)``, ``E[cos(a+e)] = ρ cos a`` and ``E[cos 2(a+e)] = ρ⁴ cos 2a`` (the same for sin), so the
    normal matrix is built from the unbiased estimates ``(1 ± cos 2a_m/ρ⁴)/2`` of ``cos² a``/``sin² a`` and
    ``sin 2a_m/(2ρ⁴)`` of ``sin a cos a``, and the right-hand side is divided by ``ρ``. Returns the velocity and the
    sandwich covariance ``N⁻¹ (Aᵀ diag(spread²) A) N⁻¹`` (as v_x, v_y, c00, c01, c11) for unit noise scale; the
    weighted fit ``vx, vy, c00, c01, c11`` when the corrected matrix is not positive definite."""
    n00 = 0.0
    n01 = 0.0
    n11 = 0.0
    for j in range(au.size):
        if mask[j]:
            rho = math.exp(-0.5 * sau[j] * sau[j])
            rho4 = rho**4.0
            c2, s2 = math.cos(2.0 * au[j]) / rho4, math.sin(2.0 * au[j]) / rho4
            n00 += 1.0 + c2
            n01 += s2
            n11 += 1.0 - c2
    n00, n01, n11 = 0.5 * n00, 0.5 * n01, 0.5 * n11
    tr = n00 + n11
    lo = 0.5 * (tr - math.sqrt((n00 - n11) * (n00 - n11) + 4.0 * n01 * n01))
    if lo <= 1e-6 * tr:
        return vx, vy, c00, c01, c11
    det = n00 * n11 - n01 * n01
    i00, i01, i11 = n11 / det, -n01 / det, n00 / det
    b0 = 0.0
    b1 = 0.0
    m00 = 0.0
    m01 = 0.0
    m11 = 0.0
    for j in range(au.size):
        if mask[j]:
            rho = math.exp(-0.5 * sau[j] * sau[j])
            x0, x1 = -math.cos(au[j]) / rho, -math.sin(au[j]) / rho
            b0 += x0 * du[j]
            b1 += x1 * du[j]
            s2 = sp[j] * sp[j]
            m00 += x0 * s2 * x0
            m01 += x0 * s2 * x1
            m11 += x1 * s2 * x1
    # N⁻¹ meat N⁻¹ (all symmetric)
    t00, t01 = i00 * m00 + i01 * m01, i00 * m01 + i01 * m11
    t10, t11 = i01 * m00 + i11 * m01, i01 * m01 + i11 * m11
    return (i00 * b0 + i01 * b1, i01 * b0 + i11 * b1,
            t00 * i00 + t01 * i01, t00 * i01 + t01 * i11, t10 * i01 + t11 * i11)


@numba.njit(cache=True, nogil=True)
def _median_above(r2, g2, e, c):
    # np.median(r2 / (e + g2)) > c without sorting: NaN (any NaN value) is not above; odd n: the middle value is
    # above iff more than half are; even n: decided by the count unless exactly half are above, then the two middle
    # values are the largest at or below c and the smallest above it, and their mean is np.median's. The counting
    # pass has no branch, so it vectorises (the division is IEEE either way).
    n = r2.size
    above = 0
    nans = 0
    for i in range(n):
        x = r2[i] / (e + g2[i])
        above += x > c
        nans += x != x
    if nans:
        return False
    h = n // 2
    if n % 2:
        return above >= h + 1
    if above != h:
        return above > h
    lo = -math.inf
    hi = math.inf
    for i in range(n):
        x = r2[i] / (e + g2[i])
        if x > c:
            hi = min(hi, x)
        else:
            lo = max(lo, x)
    return (lo + hi) / 2.0 > c


@numba.njit(cache=True, nogil=True)
def pooled_bisection(r2, g2, c, iterations):
    """``frontends.doppler.pooled_doppler_sigma``'s bisection of ``log σ_d`` on ``[-12, 4]``: the final midpoint
    (the same float operations as the numpy loop, each median test exact).

    Each test compares ``np.median`` of ``x_i = r2_i / (e + g2_i)`` at ``e = exp(2·mid)`` with ``c``. ``x_i`` never
    rises with ``e`` (IEEE addition and division are monotone; a negative or NaN ``x_i`` stays so at every ``e``),
    and every later midpoint lies above a midpoint that tested "above" and below one that did not (their
    exponentials are >= 100 units in the last place apart). So a value computed at a test bounds it at every later
    test, from above after an "above" (the interval moves up) and from below after a "not above": a value at or
    below ``c`` when the interval moves up (or above it when it moves down) keeps that side for good and is no
    longer computed for the count. With an even number of values a test whose count is exactly half (the rule
    once the interval is narrow) needs the two middle values, the largest at or below ``c`` and the smallest
    above it: it computes the undecided values and only those decided ones whose bound could beat the best value
    so far, and drops for good a decided value whose upper bound is at or below another's lower bound (or the
    mirror for the smallest). With a NaN value every test is "not above" (as the plain loop). Every ``r2_i`` must be
    >= 0 (a negative one rises with ``e``) and ``c`` > 0; otherwise every test is the plain one over all values
    (``_median_above``, the former loop; tests/test_doppler_online_speed.py compares the two)."""
    lo, hi = -12.0, 4.0
    negative = False
    for i in range(r2.size):
        negative |= r2[i] < 0
    if negative or not c > 0:
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            if _median_above(r2, g2, math.exp(2 * mid), c):
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)
    n = r2.size
    h = n // 2
    even = n % 2 == 0
    live = np.arange(n)  # the undecided values' indices (the first n_live)
    n_live = n
    fixed_above = 0  # decided values above c
    xs = np.empty(n)
    ub = np.full(n, math.inf)  # each value's bounds at every later test
    lb = np.full(n, -math.inf)
    below = np.empty(n, dtype=np.int64)  # decided values at or below c that can still be the largest of them
    n_below = 0
    above_set = np.empty(n, dtype=np.int64)  # decided values above c that can still be the smallest of them
    n_above = 0
    seen = np.empty(n, dtype=np.int64)  # decided values computed at this test, and their values
    x_seen = np.empty(n)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        e = math.exp(2 * mid)
        above = fixed_above
        nans = 0
        for j in range(n_live):
            i = live[j]
            x = r2[i] / (e + g2[i])
            xs[j] = x
            above += x > c
            nans += x != x
        if nans:  # NaN at one e is NaN at every e: np.median is NaN, never above
            hi = mid
            continue
        n_seen = 0
        if not even:
            up = above >= h + 1
        elif above != h:
            up = above > h
        else:  # np.median = the mean of the largest value at or below c and the smallest above it
            m_lo = -math.inf
            m_hi = math.inf
            for j in range(n_live):
                x = xs[j]
                if x > c:
                    m_hi = min(m_hi, x)
                else:
                    m_lo = max(m_lo, x)
            for j in range(n_below):
                i = below[j]
                if ub[i] > m_lo:
                    x = r2[i] / (e + g2[i])
                    seen[n_seen] = i
                    x_seen[n_seen] = x
                    n_seen += 1
                    m_lo = max(m_lo, x)
            for j in range(n_above):
                i = above_set[j]
                if lb[i] < m_hi:
                    x = r2[i] / (e + g2[i])
                    seen[n_seen] = i
                    x_seen[n_seen] = x
                    n_seen += 1
                    m_hi = min(m_hi, x)
            up = (m_lo + m_hi) / 2.0 > c
        if up:
            lo = mid
        else:
            hi = mid
        if not even:  # the count alone decides every test: only the undecided values matter
            k = 0
            for j in range(n_live):
                above_c = xs[j] > c
                if above_c == up:  # up: still above (may fall below at a larger e); down: still at or below
                    live[k] = live[j]
                    k += 1
                elif above_c:  # the interval moved down: above at every smaller e
                    fixed_above += 1
            n_live = k
            continue
        for j in range(n_seen):  # up: every later e is larger, so x can only fall; down: only rise
            if up:
                ub[seen[j]] = x_seen[j]
            else:
                lb[seen[j]] = x_seen[j]
        k = 0
        for j in range(n_live):
            i = live[j]
            x = xs[j]
            if up:
                ub[i] = x
            else:
                lb[i] = x
            above_c = x > c
            if above_c == up:
                live[k] = i
                k += 1
            elif above_c:
                fixed_above += 1
                above_set[n_above] = i
                n_above += 1
            else:
                below[n_below] = i
                n_below += 1
        n_live = k
        # a value whose upper bound is at or below the largest lower bound of another (kept) one is never more
        # than that one at a later test: only the largest is needed; the mirror for the smallest above c
        best = -math.inf
        arg = -1
        for j in range(n_below):
            if arg < 0 or lb[below[j]] > best:
                best, arg = lb[below[j]], j
        k = 0
        for j in range(n_below):
            if j == arg or not ub[below[j]] <= best:
                below[k] = below[j]
                k += 1
        n_below = k
        best = math.inf
        arg = -1
        for j in range(n_above):
            if arg < 0 or ub[above_set[j]] < best:
                best, arg = ub[above_set[j]], j
        k = 0
        for j in range(n_above):
            if j == arg or not lb[above_set[j]] >= best:
                above_set[k] = above_set[j]
                k += 1
        n_above = k
    return 0.5 * (lo + hi)


@numba.njit(cache=True, nogil=True)
def scan_residuals(azimuth, doppler, azimuth_sigma, fit_inliers, vx, vy, sigma2, k_sig, dof):
    """Per detection of a fitted scan: the inlier flag against ``(v_x, v_y)`` (1/0, 0 where a value is not
    finite), and over the fit's inliers the dof-scaled squared residual and the squared azimuth term
    (``frontends.doppler.scan_residuals``)."""
    n = azimuth.size
    inlier = np.zeros(n)
    r2 = np.empty(n)
    g2 = np.empty(n)
    k = 0
    for i in range(n):
        a, d, sa = azimuth[i], doppler[i], azimuth_sigma[i]
        c, s = math.cos(a), math.sin(a)
        pred = -(vx * c + vy * s)
        g = (vx * s - vy * c) * sa
        if math.isfinite(a) and math.isfinite(d) and math.isfinite(sa):
            inlier[i] = abs(d - pred) < k_sig * math.sqrt(sigma2 + g * g)
            if fit_inliers[i]:
                r = d - pred
                r2[k] = r * r * dof
                g2[k] = g * g
                k += 1
    return inlier, r2[:k], g2[:k]


@numba.njit(cache=True, nogil=True)
def usable(azimuth, doppler, azimuth_sigma, use, idx):
    """The detections a fit may use (``use`` and all three values finite): their indices into ``idx (N,)`` (the
    first ones returned) and their count."""
    m = 0
    for i in range(azimuth.size):
        if use[i] and math.isfinite(azimuth[i]) and math.isfinite(doppler[i]) and math.isfinite(azimuth_sigma[i]):
            idx[m] = i
            m += 1
    return m


@numba.njit(cache=True, nogil=True)
def online_fit(azimuth, doppler, azimuth_sigma, idx, m, draw1, draw2, dsig, dsig2, k_sig, min_inliers, min_ratio,
               min_spread_deg, max_speed, unbiased, cos_t, sin_t, mx, my, yaw_rate, inlier):
    """``frontends.doppler.fit_with_residuals`` (one scan of ``fgslam.slam.tunnel.OnlineDoppler``) in one call:
    ``estimate_ego_velocity`` on the ``m`` usable detections ``idx`` of ``azimuth, doppler, azimuth_sigma (N,)``
    with the RANSAC draws ``draw1, draw2 (K,)`` (numpy's ``integers(0, m)`` and ``integers(1, m)``), the
    robot-frame velocity and covariance through the mount (``cos_t, sin_t, mx, my``, ``yaw_rate``: the same
    expressions as ``estimate_ego_velocity``) and, when the fit is OK, ``scan_residuals`` against it (``dsig2`` is
    ``dsig ** 2`` as Python squares it): the inlier flags into ``inlier (N,)``, the returned ``r2, g2``. Returns
    ``(status, v_x, v_y, c00, c01, c11, r2, g2)`` (robot frame; only ``status`` means anything unless it is
    ``OK``)."""
    au = np.empty(m)
    du = np.empty(m)
    sau = np.empty(m)
    for j in range(m):
        i = idx[j]
        au[j] = azimuth[i]
        du[j] = doppler[i]
        sau[j] = azimuth_sigma[i]
    i2 = (draw1 + draw2) % m  # a different second detection
    mask = np.zeros(m, dtype=np.bool_)
    status, vx, vy, c00, c01, c11, _scale = fit(au, du, sau, draw1, i2, dsig, k_sig, min_inliers, min_ratio,
                                                min_spread_deg, max_speed, unbiased, mask)
    empty = np.empty(0)
    if status != OK:
        return status, math.nan, math.nan, math.nan, math.nan, math.nan, empty, empty
    c, sn, w = cos_t, sin_t, yaw_rate
    v0 = c * vx - sn * vy + w * my
    v1 = sn * vx + c * vy - w * mx
    r00 = c * (c * c00 - sn * c01) - sn * (c * c01 - sn * c11)
    r01 = sn * (c * c00 - sn * c01) + c * (c * c01 - sn * c11)
    r11 = sn * (sn * c00 + c * c01) + c * (sn * c01 + c * c11)
    fit_inliers = np.zeros(azimuth.size, dtype=np.bool_)
    n_in = 0
    for j in range(m):
        if mask[j]:
            fit_inliers[idx[j]] = True
            n_in += 1
    n_f = float(n_in)
    flags, r2, g2 = scan_residuals(azimuth, doppler, azimuth_sigma, fit_inliers, vx, vy, dsig2, k_sig,
                                   n_f / max(n_f - 2.0, 1.0))
    inlier[:] = flags
    return status, v0, v1, r00, r01, r11, r2, g2
