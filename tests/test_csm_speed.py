"""The matcher's compiled kernels (frontends.csm._kernels) against the numpy expressions they replaced, bit for bit,
and the chi-square literals against scipy.stats (simulated scenes and random covariances)."""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
import pytest

from frontends import _csm_kernels as kernels
from frontends import csm
from frontends.csm import CorrelativeScanMatcher, LookupTable, LookupTableConfig, MatcherConfig, SearchWindow
from frontends.sensor import RadarSensorModel
from frontends.sim.csm_pairs import laser_observe, radar_pair, structured_scene


def _stamp_numpy(pts, cov, config):
    """The former vectorised rasterisation of ``LookupTable.from_points`` (buckets + ``np.maximum.at``)."""
    res = config.resolution
    det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0]
    tr = cov[:, 0, 0] + cov[:, 1, 1]
    lam_max = 0.5 * tr + np.sqrt(np.maximum(0.25 * tr**2 - det, 0.0))
    reach = config.floor_sigmas * np.sqrt(lam_max)
    lo = np.min(pts - reach[:, None], axis=0) - res
    hi = np.max(pts + reach[:, None], axis=0) + res
    width, height = (np.ceil((hi - lo) / res).astype(int) + 1).tolist()
    grid = np.full(width * height, config.floor, dtype=np.float64)
    inv = np.empty_like(cov)
    inv[:, 0, 0] = cov[:, 1, 1] / det
    inv[:, 1, 1] = cov[:, 0, 0] / det
    inv[:, 0, 1] = inv[:, 1, 0] = -cov[:, 0, 1] / det
    cx = np.floor((pts[:, 0] - lo[0]) / res).astype(np.int64)
    cy = np.floor((pts[:, 1] - lo[1]) / res).astype(np.int64)
    radius = np.ceil(reach / res).astype(np.int64) + 1
    bucket = 2 * np.ceil(np.maximum(radius, 1) / 2.0).astype(int)
    for b in np.unique(bucket):
        sel = np.flatnonzero(bucket == b)
        off = np.arange(-int(b), int(b) + 1)
        gx = cx[sel, None, None] + off[None, None, :]
        gy = cy[sel, None, None] + off[None, :, None]
        dx = lo[0] + (gx + 0.5) * res - pts[sel, 0, None, None]
        dy = lo[1] + (gy + 0.5) * res - pts[sel, 1, None, None]
        m2 = (inv[sel, 0, 0, None, None] * dx * dx + 2.0 * inv[sel, 0, 1, None, None] * dx * dy
              + inv[sel, 1, 1, None, None] * dy * dy)
        val = -0.5 * m2
        gxb, gyb = np.broadcast_arrays(gx, gy)
        keep = (val > config.floor) & (gxb >= 0) & (gxb < width) & (gyb >= 0) & (gyb < height)
        np.maximum.at(grid, gyb[keep] * width + gxb[keep], val[keep])
    return grid.reshape(height, width).astype(np.float32), lo


def _bilinear_numpy(prob, offsets):
    """The former numpy ``_bilinear_scores`` (scores ``s`` at poses ``prior + offsets``)."""
    grid = prob.levels[0]
    res = prob.resolution
    th = prob.prior[2] + offsets[:, 2]
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    px, py = prob.points_xy[:, 0][None, :], prob.points_xy[:, 1][None, :]
    gx = (prob.prior[0] + offsets[:, 0:1] + c * px - s * py - prob.origin[0]) / res - 0.5 + prob.pad
    gy = (prob.prior[1] + offsets[:, 1:2] + s * px + c * py - prob.origin[1]) / res - 0.5 + prob.pad
    gx = np.clip(gx, 0.0, prob.row - 2.0)
    gy = np.clip(gy, 0.0, prob.height - 2.0)
    ix, iy = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    tx, ty = gx - ix, gy - iy
    i00 = iy * prob.row + ix
    v = (grid[i00] * (1 - tx) * (1 - ty) + grid[i00 + 1] * tx * (1 - ty)
         + grid[i00 + prob.row] * (1 - tx) * ty + grid[i00 + prob.row + 1] * tx * ty)
    return v @ prob.weights


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rasterisation_equals_numpy_stamps(seed):
    """Random anisotropic point covariances (radar-like), several stamp radii, points at the grid border."""
    rng = np.random.default_rng(seed)
    n = 400
    pts = rng.uniform(-6, 6, (n, 2))
    a = rng.normal(size=(n, 2, 2)) * rng.uniform(0.005, 0.15, (n, 1, 1))
    cov_in = a @ np.swapaxes(a, 1, 2)
    config = LookupTableConfig(resolution=0.05, sigma=0.01)
    table = LookupTable.from_points(pts, config, cov_in)
    expected, lo = _stamp_numpy(pts, table.point_cov.copy(), config)
    assert (table.origin_x, table.origin_y) == (float(lo[0]), float(lo[1]))
    assert np.array_equal(table.values, expected)


def test_rasterisation_isotropic_laser_table():
    rng = np.random.default_rng(5)
    ref = laser_observe(structured_scene(0.005), np.zeros(3), rng, 0.02, n_points=1500)
    config = LookupTableConfig(resolution=0.05, sigma=math.sqrt(2) * 0.02)
    table = LookupTable.from_scan(ref, config)
    expected, _ = _stamp_numpy(ref.points_xy, table.point_cov.copy(), config)
    assert np.array_equal(table.values, expected)


def test_bilinear_scores_equal_numpy():
    """Sub-cell poses over a window, including poses whose points leave the padded grid (clipped)."""
    pair = radar_pair(np.random.default_rng(4), RadarSensorModel(), np.array([0.3, 0.1, 0.02]), 60)
    ref, scan = pair.reference, pair.query
    table = LookupTable.from_scan(ref, LookupTableConfig(resolution=0.1))
    matcher = CorrelativeScanMatcher(MatcherConfig(window=SearchWindow(0.5, 0.5, math.radians(4))))
    use = scan.weights > 0
    pts, w = scan.points_xy[use], scan.weights[use].astype(float)
    prob = matcher._prepare(pts, w, table, np.array([0.1, -0.2, 0.01]), 5, 5, 3, math.radians(0.5))
    rng = np.random.default_rng(9)
    offsets = rng.normal(0, 0.3, (729, 3)) * np.array([1.0, 1.0, 0.05])
    offsets[:5] = [[1e3, 0, 0], [-1e3, 0, 0], [0, 1e3, 0], [0, -1e3, 0], [0, 0, 3.0]]
    # the compiled per-point values, summed with the weights in the former (BLAS) way: bit for bit
    assert np.array_equal(csm._point_scores(prob, offsets) @ prob.weights, _bilinear_numpy(prob, offsets))


def _refine_level_numpy(prob, offsets, temp, free, border, spacing):
    """The former numpy body of one ``_refine`` level (scores, normalised ``p``, clipped axes, moments)."""
    sc = _bilinear_numpy(prob, offsets)
    p = np.exp((sc - sc.max()) / temp)
    p /= p.sum()
    cube = p.reshape(9, 9, 9)
    clipped = np.zeros(3, bool)
    for axis in np.flatnonzero(free):
        marg = cube.sum(axis=tuple(i for i in range(3) if i != axis))
        clipped[axis] = max(marg[0], marg[-1]) >= border * marg.max()
    m = p @ offsets
    d = offsets - m
    c = (d * p[:, None]).T @ d + np.diag(spacing**2 / 12.0)
    return int(np.argmax(p)), clipped, m, c


def _refine_reference(level_step, prob, best, mean, cov, scale, sharp, fixed, temp, border, levels=3):
    """The former numpy ``_refine``'s control flow (unchanged), each level computed by ``level_step``."""
    std = np.sqrt(np.diag(cov))
    centre = np.where(sharp, best, mean)
    half = np.where(sharp, scale, np.maximum(4.0 * std, scale))
    centre[fixed], half[fixed] = best[fixed], 0.0
    result, level, widen = None, 0, 0
    while level < levels:
        offsets = centre + csm._FINE * half
        spacing = half / 4.0
        ipeak, clipped, m, c = level_step(prob, offsets, temp, ~fixed, border, spacing)
        if clipped.any():
            if result is not None:
                return result
            if widen == 3:
                return None
            half = np.where(clipped, 2.0 * half, half)
            widen += 1
            continue
        level += 1
        result = m, c
        unresolved = (np.sqrt(np.diag(c)) < 0.5 * spacing) & ~fixed
        if not unresolved.any():
            break
        centre = np.where(unresolved, offsets[ipeak], m)
        half = np.where(unresolved, spacing, np.maximum(4.0 * np.sqrt(np.diag(c)), spacing))
        centre[fixed], half[fixed] = best[fixed], 0.0
    return result


def _refine_level(prob, offsets, temp, free, border, spacing):
    """One level in one compiled call, as the former ``csm._refine_level`` (the kernel's arguments from numpy)."""
    th = prob.prior[2] + offsets[:9, 2]  # _FINE's pose m = 81 ix + 9 iy + it: x set by ix, y by iy, angle by it
    p, clipped, mean, cov = np.empty(len(offsets)), np.empty(3, bool), np.empty(3), np.empty((3, 3))
    ipeak = csm._kernels().refine_level(
        prob.levels[0], prob.prior[0] + offsets[::81, 0], prob.prior[1] + offsets[:81:9, 1], np.cos(th), np.sin(th),
        np.ascontiguousarray(prob.points_xy[:, 0]), np.ascontiguousarray(prob.points_xy[:, 1]), prob.weights,
        float(prob.origin[0]), float(prob.origin[1]), float(prob.resolution), float(prob.pad), int(prob.row),
        int(prob.height), offsets, float(temp), free, float(border), spacing, p, clipped, mean, cov)
    return int(ipeak), clipped, mean, cov


# the former numpy _refine, and the former csm._refine (the same control flow over one compiled call per level)
_refine_numpy = functools.partial(_refine_reference, _refine_level_numpy)
_refine_loop = functools.partial(_refine_reference, _refine_level)


def _refine_problem(seed):
    pair = radar_pair(np.random.default_rng(seed), RadarSensorModel(), np.array([0.3, 0.1, 0.02]), 60)
    table = LookupTable.from_scan(pair.reference, LookupTableConfig(resolution=0.1))
    matcher = CorrelativeScanMatcher(MatcherConfig(window=SearchWindow(0.5, 0.5, math.radians(4))))
    use = pair.query.weights > 0
    pts, w = pair.query.points_xy[use], pair.query.weights[use].astype(float)
    return matcher._prepare(pts, w, table, np.array([0.1, -0.2, 0.01]), 5, 5, 3, math.radians(0.5))


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_refine_level_equals_numpy_up_to_summation_order(seed):
    """``_refine_level`` (one compiled call) against the former numpy level. NOT bit for bit: the kernel sums the
    weighted scores in four partial sums (numpy: BLAS gemv), the marginals and moments serially (numpy: its own
    reduction order / BLAS) and uses libm's exp (numpy: its SIMD exp), so values agree to ~1e-15 relative; 1e-9
    (relative to each quantity's scale) is far below anything the matcher's outputs resolve and far above
    rounding. The peak index and the clipped flags must be equal."""
    prob = _refine_problem(seed)
    rng = np.random.default_rng(seed + 10)
    for temp, half in [(1.0, [0.05, 0.05, 0.005]), (0.3, [0.4, 0.02, 0.01]), (5.0, [0.01, 0.3, 0.0])]:
        offsets = rng.normal(0, 0.02, 3) + csm._FINE * np.array(half)
        free = np.array(half) > 0
        spacing = np.array(half) / 4.0
        got = _refine_level(prob, offsets, temp, free, 0.5, spacing)
        want = _refine_level_numpy(prob, offsets, temp, free, 0.5, spacing)
        assert got[0] == want[0]
        assert np.array_equal(got[1], want[1])
        np.testing.assert_allclose(got[2], want[2], rtol=0, atol=1e-9 * np.abs(offsets).max())
        np.testing.assert_allclose(got[3], want[3], rtol=0, atol=1e-9 * np.abs(want[3]).max())


@pytest.mark.parametrize("seed", [4, 5, 6, 7])
def test_refine_equals_former_numpy(seed):
    """The whole ``_refine`` against the former numpy code at the same tolerance (see above) from a grid peak,
    with a sharp axis, a broad axis and a fixed (degenerate) axis in turn."""
    prob = _refine_problem(seed)
    best = np.array([0.01, -0.02, 0.001])
    scale = np.array([0.1, 0.1, math.radians(0.5)])
    cov = np.diag([0.02, 0.05, 0.002]) ** 2
    for sharp, fixed in [([True, True, True], [False] * 3), ([True, False, True], [False] * 3),
                         ([True, False, True], [False, True, False])]:
        args = (prob, best, best + 0.001, cov, scale, np.array(sharp), np.array(fixed), 1.0, 0.5)
        got, want = csm._refine(*args), _refine_numpy(*args)
        assert (got is None) == (want is None)
        if want is not None:
            np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-9)
            np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-9 * np.abs(want[1]).max())


def _same(got, want):
    assert (got is None) == (want is None)
    if want is not None:
        assert got[0].tobytes() == want[0].tobytes() and got[1].tobytes() == want[1].tobytes()


@pytest.mark.parametrize("seed", [4, 5, 6, 7, 8])
def test_compiled_refine_loop_equals_the_level_loop_bit_for_bit(seed):
    """``_refine`` (its loop compiled: ``_csm_kernels.refine``) against the former Python loop over one compiled
    call per level, bit for bit: sharp, broad and fixed axes, wide and narrow peaks (levels ending on a clip, the
    first grid widened, None after 3 widenings), a cold and a hot temperature, one and three levels, a broad
    axis whose 4 std equals the step exactly (np.maximum's tie), and NaN variances (np.maximum's NaN rule)."""
    prob = _refine_problem(seed)
    rng = np.random.default_rng(seed + 40)
    scale = np.array([0.1, 0.1, math.radians(0.5)])
    outcomes = set()
    cases = [([True] * 3, [False] * 3), ([True, False, True], [False] * 3), ([True, False, True], [False, True, False]),
             ([False] * 3, [False] * 3), ([True, True, False], [False, False, True])]
    for trial in range(40):
        sharp, fixed = (np.array(v) for v in cases[trial % len(cases)])
        best = rng.normal(0, 0.03, 3) * np.array([1.0, 1.0, 0.05])
        sd = np.exp(rng.uniform(np.log(0.003), np.log(0.6), 3)) * np.array([1.0, 1.0, 0.05])
        cov = np.diag(sd**2)
        if trial % 7 == 3:
            cov[1, 1] = (scale[1] / 4.0) ** 2  # 4 std == the step: np.maximum's tie
        if trial % 11 == 5:
            cov[0, 0] = np.nan  # a NaN variance
        temp = [0.2, 1.0, 6.0, 1e6][trial % 4]  # 1e6: a flat surface, clipped at every width (None)
        args = (prob, best, best + rng.normal(0, 0.01, 3) * np.array([1, 1, 0.05]), cov, scale, sharp, fixed, temp,
                0.5)
        for levels in (3, 1):
            got, want = csm._refine(*args, levels=levels), _refine_loop(*args, levels=levels)
            _same(got, want)
            outcomes.add(want is None)
    assert outcomes == {True, False}  # both the refined and the None outcome were compared



# ``_csm_kernels.refine_level`` before it scored each repeated x / y / angle value once (a fixed axis): every pose
# scored, the reference for the deduplicated kernel (compiled here, not cached)
@numba.njit(nogil=True)
def _refine_level_every_pose(grid, ox, oy, c, s, px, py, w, origin_x, origin_y, res, pad, row, height, offsets, temp, free,
                 border, spacing, p, clipped, mean, cov):
    # p = normalised exp((sc - max sc) / temp) of the bilinear scores sc at the 9^3 poses of csm._FINE's order
    # (pose m = 81 ix + 9 iy + it: x ox[ix], y oy[iy], angle c[it], s[it]); clipped[a] = free axis whose end
    # plane of the marginal reaches border x its largest plane; mean, cov = p-weighted moments of the offsets
    # plus spacing^2 / 12 on the diagonal. Returns argmax p (first). A point's grid column (gx) depends only on
    # (ix, it) and its row (gy) only on (iy, it), so both are computed once per pair (the bilinear kernel's
    # expressions, bit for bit) and shared by the 9 poses that use them.
    hi_x, hi_y = row - 2.0, height - 2.0
    n = len(px)
    n4 = n - n % 4
    n_pose = len(p)
    col, tx0, tx1 = np.empty((9, 9, n), np.int64), np.empty((9, 9, n)), np.empty((9, 9, n))
    rw, ty0, ty1 = np.empty((9, 9, n), np.int64), np.empty((9, 9, n)), np.empty((9, 9, n))
    for it in range(9):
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
            cx, ax, bx = col[it, ix], tx0[it, ix], tx1[it, ix]
            for iy in range(9):
                ry, ay, by = rw[it, iy], ty0[it, iy], ty1[it, iy]
                a0 = a1 = a2 = a3 = 0.0
                for i in range(0, n4, 4):
                    a0 += kernels._bilinear_at(grid, ry[i] + cx[i], row, ax[i], bx[i], ay[i], by[i]) * w[i]
                    a1 += kernels._bilinear_at(grid, ry[i + 1] + cx[i + 1], row, ax[i + 1], bx[i + 1], ay[i + 1],
                                       by[i + 1]) * w[i + 1]
                    a2 += kernels._bilinear_at(grid, ry[i + 2] + cx[i + 2], row, ax[i + 2], bx[i + 2], ay[i + 2],
                                       by[i + 2]) * w[i + 2]
                    a3 += kernels._bilinear_at(grid, ry[i + 3] + cx[i + 3], row, ax[i + 3], bx[i + 3], ay[i + 3],
                                       by[i + 3]) * w[i + 3]
                for i in range(n4, n):
                    a0 += kernels._bilinear_at(grid, ry[i] + cx[i], row, ax[i], bx[i], ay[i], by[i]) * w[i]
                p[81 * ix + 9 * iy + it] = (a0 + a1) + (a2 + a3)
    top = p[0]
    for m in range(1, n_pose):
        top = max(top, p[m])
    for m in range(n_pose):
        p[m] = math.exp((p[m] - top) / temp)
    total = kernels._pairwise_sum(p, n_pose)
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



def _level_args(prob, offsets):
    th = prob.prior[2] + offsets[:9, 2]
    return (prob.levels[0], prob.prior[0] + offsets[::81, 0], prob.prior[1] + offsets[:81:9, 1], np.cos(th),
            np.sin(th), np.ascontiguousarray(prob.points_xy[:, 0]), np.ascontiguousarray(prob.points_xy[:, 1]),
            prob.weights, float(prob.origin[0]), float(prob.origin[1]), float(prob.resolution), float(prob.pad),
            int(prob.row), int(prob.height), offsets)


@pytest.mark.parametrize("seed", [4, 5])
def test_refine_level_scores_repeated_axis_values_once_with_the_same_bits(seed):
    """A fixed axis (half-width 0, any of the three, one to three of them), values repeated without a fixed axis
    (a half-width below the values' resolution) and a centre of -0.0 on a fixed axis (+0.0 and -0.0 offsets are
    different values): ``refine_level`` equals the every-pose reference bit for bit (scores, peak, clipped axes,
    moments)."""
    prob = _refine_problem(seed)
    rng = np.random.default_rng(seed + 70)
    halves = [[0.05, 0.05, 0.005], [0.0, 0.05, 0.005], [0.05, 0.0, 0.005], [0.05, 0.05, 0.0], [0.0, 0.05, 0.0],
              [0.0, 0.0, 0.005], [0.0, 0.0, 0.0], [1e-18, 0.05, 0.005], [0.05, 0.05, 1e-20]]
    for k, half in enumerate(halves):
        for temp in (0.3, 2.0):
            centre = rng.normal(0, 0.02, 3) * np.array([1.0, 1.0, 0.05])
            if k % 3 == 1:
                centre[np.array(half) == 0] = -0.0
            half = np.array(half)
            offsets = centre + csm._FINE * half
            free, spacing = half > 0, half / 4.0
            outs = []
            for kernel in (csm._kernels().refine_level, _refine_level_every_pose):
                p, clipped, mean, cov = np.empty(729), np.empty(3, bool), np.empty(3), np.empty((3, 3))
                ipeak = kernel(*_level_args(prob, offsets), float(temp), free, 0.5, spacing, p, clipped, mean, cov)
                outs.append((ipeak, p, clipped, mean, cov))
            (i1, *a1), (i2, *a2) = outs
            assert i1 == i2, (k, temp)
            for x, y in zip(a1, a2):
                assert x.tobytes() == y.tobytes(), (k, temp)


def test_chi2_literals_match_scipy():
    chi2 = pytest.importorskip("scipy.stats").chi2
    for d in (1, 2):
        assert csm._GATE[d] == float(chi2.ppf(csm._GATE_PROB, d))
        assert csm._TRUNCATED_MEAN[d] == float(chi2.cdf(csm._GATE[d], d + 2) / csm._GATE_PROB)
        assert csm._MEDIAN[d] == float(chi2.median(d))


def test_node_scores_equal_numpy_gather():
    """Branch-and-bound node scores (every pyramid level) against ``grid[flat_base[a] + shift] @ weights``."""
    rng = np.random.default_rng(6)
    ref = laser_observe(structured_scene(0.005), np.zeros(3), rng, 0.02, n_points=1200)
    scan = laser_observe(structured_scene(0.005), np.array([0.1, 0.05, 0.02]), rng, 0.02, n_points=300)
    table = LookupTable.from_scan(ref, LookupTableConfig(resolution=0.05, sigma=math.sqrt(2) * 0.02))
    matcher = CorrelativeScanMatcher(MatcherConfig(window=SearchWindow(0.4, 0.4, math.radians(5))))
    prob = matcher._prepare(scan.points_xy, scan.weights.astype(float), table, np.zeros(3), 8, 8, 6, 0.01)
    m = 5000
    a = rng.integers(0, 13, m)
    kx, ky = rng.integers(-8, 9, m), rng.integers(-8, 9, m)
    for level in range(len(prob.levels)):
        idx = prob.flat_base[a] + (ky * prob.row + kx)[:, None]
        assert np.array_equal(csm._score_nodes(prob, level, a, kx, ky), prob.levels[level][idx] @ prob.weights)


def test_pyramid_levels_are_max_pools():
    """``P_d[y, x] = max values_pad[y:y+2^d, x:x+2^d]`` (clipped at the far border), checked cell by cell."""
    rng = np.random.default_rng(8)
    table = LookupTable.from_points(rng.uniform(-1, 1, (60, 2)), LookupTableConfig(resolution=0.05, sigma=0.03))
    levels = table.pyramid(pad=3, depth=3)
    base = levels[0]
    h, w = base.shape
    for d, lv in enumerate(levels):
        size = 2**d
        expected = np.array([[base[y : y + size, x : x + size].max() for x in range(w)] for y in range(h)])
        assert np.array_equal(lv, expected), d


def test_rasterisation_thin_rotated_gaussians():
    """Radar-like far returns: Gaussians 200x longer than wide at every orientation (the stamp's chord bound)."""
    rng = np.random.default_rng(12)
    n = 300
    pts = rng.uniform(-10, 10, (n, 2))
    ang = rng.uniform(0, np.pi, n)
    rot = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1), np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    lam = np.stack([rng.uniform(0.5, 1.5, n) ** 2, rng.uniform(0.002, 0.01, n) ** 2], -1)
    cov_in = rot @ (lam[:, :, None] * np.swapaxes(rot, 1, 2))
    config = LookupTableConfig(resolution=0.1)
    table = LookupTable.from_points(pts, config, cov_in)
    expected, _ = _stamp_numpy(pts, table.point_cov.copy(), config)
    assert np.array_equal(table.values, expected)


def test_patch_labels_equal_row_unique():
    """The calibration's 1-D patch key numbers patches like ``np.unique(cell, axis=0, return_inverse=True)``."""
    rng = np.random.default_rng(13)
    for lo, hi, n in ((-30, 30, 2000), (5, 7, 50), (0, 1, 4), (-10**6, 10**6, 300)):
        cell = rng.integers(lo, hi, (n, 2)).astype(np.int64)
        _, expected = np.unique(cell, axis=0, return_inverse=True)
        assert np.array_equal(csm._patch_labels(cell), expected.reshape(-1))


def _exhaustive_numpy(prob, cutoff):
    """The former window scores: a float32 gather of every pose, then ``np.einsum`` over the points."""
    kx = np.arange(-prob.nx, prob.nx + 1)
    ky = np.arange(-prob.ny, prob.ny + 1)
    shift = (ky[:, None] * prob.row + kx[None, :]).reshape(-1)
    vals = prob.levels[0][prob.flat_base[:, :, None] + shift[None, None, :]]
    scores = np.einsum("bnm,n->bm", vals, prob.weights)
    a_idx, m_idx = np.nonzero(scores >= scores.max() - cutoff)
    return a_idx - prob.na, kx[m_idx % len(kx)], ky[m_idx // len(kx)], scores[a_idx, m_idx], scores.size


@pytest.mark.parametrize("halves", [(5, 5, 3), (8, 2, 6), (1, 0, 0), (0, 0, 2), (0, 0, 0), (12, 12, 1)])
def test_exhaustive_scores_equal_numpy_einsum(halves):
    """Every window pose's score (the compiled gather-and-sum, or the einsum kept for one pose per angle) equals
    the former float32 gather + ``einsum`` bit for bit, with radar (weighted, few points) and laser scans."""
    rng = np.random.default_rng(sum(halves))
    pair = radar_pair(rng, RadarSensorModel(), np.array([0.3, 0.1, 0.02]), 60)
    radar = (LookupTable.from_scan(pair.reference, LookupTableConfig(resolution=0.1)), pair.query)
    ref = laser_observe(structured_scene(0.005), np.zeros(3), rng, 0.02, n_points=1200)
    laser = (LookupTable.from_scan(ref, LookupTableConfig(resolution=0.05, sigma=math.sqrt(2) * 0.02)),
             laser_observe(structured_scene(0.005), np.array([0.1, 0.05, 0.02]), rng, 0.02, n_points=300))
    matcher = CorrelativeScanMatcher(MatcherConfig(window=SearchWindow(0.5, 0.5, math.radians(4))))
    for table, scan in (radar, laser):
        use = scan.weights > 0
        w = scan.weights[use].astype(float) * rng.uniform(0.2, 1.0, int(use.sum()))
        prob = matcher._prepare(scan.points_xy[use], w, table, np.array([0.1, -0.2, 0.01]), *halves,
                                math.radians(0.5))
        for cutoff in (0.5, 5.0, 1e9):
            got, want = csm._exhaustive(prob, cutoff), _exhaustive_numpy(prob, cutoff)
            for g, x in zip(got, want):
                assert np.array_equal(g, x)


def test_exhaustive_problem_keeps_level_zero_and_indices():
    """``_prepare`` for the exhaustive search builds only the pyramid's level 0, with the padding (so the cell
    indices) of the full depth: the same problem as the branch-and-bound one for everything it reads."""
    rng = np.random.default_rng(11)
    pair = radar_pair(rng, RadarSensorModel(), np.array([0.3, 0.1, 0.02]), 60)
    table = LookupTable.from_scan(pair.reference, LookupTableConfig(resolution=0.1))
    matcher = CorrelativeScanMatcher(MatcherConfig(window=SearchWindow(0.5, 0.5, math.radians(4))))
    use = pair.query.weights > 0
    args = (pair.query.points_xy[use], pair.query.weights[use].astype(float), table, np.array([0.1, -0.2, 0.01]),
            5, 5, 3, math.radians(0.5))
    full = matcher._prepare(*args)
    exh = matcher._prepare(*args, csm.SearchMethod.EXHAUSTIVE)
    assert len(full.levels) > 1 and len(exh.levels) == 1
    assert np.array_equal(exh.levels[0], full.levels[0]) and np.array_equal(exh.flat_base, full.flat_base)
    assert (exh.pad, exh.row, exh.height) == (full.pad, full.row, full.height)


# -- self-calibration kernels: the former numpy functions of frontends/csm.py, kept here as the reference -------


def _residual_terms_numpy(table, st, resid, j):
    cov = table.point_cov[j]
    lin = st.linear[j]
    nrm = st.normals[j]
    cxx, cxy, cyy = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    var_n = nrm[:, 0] ** 2 * cxx + 2.0 * nrm[:, 0] * nrm[:, 1] * cxy + nrm[:, 1] ** 2 * cyy
    det = cxx * cyy - cxy**2
    inv = np.empty_like(cov)
    inv[:, 0, 0], inv[:, 1, 1] = cyy / det, cxx / det
    inv[:, 0, 1] = inv[:, 1, 0] = -cxy / det
    rx, ry = resid[:, 0], resid[:, 1]
    m2_iso = inv[:, 0, 0] * rx * rx + 2.0 * inv[:, 0, 1] * rx * ry + inv[:, 1, 1] * ry * ry
    m2 = np.where(lin, (nrm[:, 0] * rx + nrm[:, 1] * ry) ** 2 / var_n, m2_iso)
    return m2, lin, nrm, var_n, inv


def _weighted_median_numpy(x, w):
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


def _variance_factor_numpy(m2, lin, w):
    gate = np.where(lin, csm._GATE[1], csm._GATE[2])
    per_dof = np.where(lin, csm._TRUNCATED_MEAN[1], 2 * csm._TRUNCATED_MEAN[2])
    k = max(_weighted_median_numpy(m2 / np.where(lin, csm._MEDIAN[1], csm._MEDIAN[2]), w), 1e-6)
    for _ in range(20):
        inl = m2 < gate * k
        if not inl.any():
            break
        k_new = float(np.sum(w[inl] * m2[inl]) / np.sum(w[inl] * per_dof[inl]))
        done = abs(k_new - k) <= 1e-3 * k
        k = k_new
        if done:
            break
    return k, m2 < gate * k


def _point_information_numpy(q, pose, lin, nrm, var_n, inv, tilt_var):
    a, b = -(q[:, 1] - pose[1]), q[:, 0] - pose[0]
    p_, q_, r_ = inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]
    iso = np.empty((len(q), 3, 3))
    iso[:, 0, 0], iso[:, 0, 1], iso[:, 1, 1] = p_, q_, r_
    iso[:, 0, 2] = p_ * a + q_ * b
    iso[:, 1, 2] = q_ * a + r_ * b
    iso[:, 2, 2] = p_ * a * a + 2.0 * q_ * a * b + r_ * b * b
    jn = np.stack([nrm[:, 0], nrm[:, 1], nrm[:, 0] * a + nrm[:, 1] * b], axis=1)
    jt = np.stack([-nrm[:, 1], nrm[:, 0], -nrm[:, 1] * a + nrm[:, 0] * b], axis=1)
    line = (jn[:, :, None] * jn[:, None, :] - tilt_var[:, None, None] * jt[:, :, None] * jt[:, None, :])
    line /= var_n[:, None, None]
    out = np.where(lin[:, None, None], line, iso)
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = out[:, 0, 1], out[:, 0, 2], out[:, 1, 2]
    return out


def _point_gradient_numpy(q, pose, lin, nrm, var_n, inv, resid):
    a, b = -(q[:, 1] - pose[1]), q[:, 0] - pose[0]
    ux = inv[:, 0, 0] * resid[:, 0] + inv[:, 0, 1] * resid[:, 1]
    uy = inv[:, 0, 1] * resid[:, 0] + inv[:, 1, 1] * resid[:, 1]
    iso = np.stack([ux, uy, a * ux + b * uy], axis=1)
    rn = (nrm[:, 0] * resid[:, 0] + nrm[:, 1] * resid[:, 1]) / var_n
    line = np.stack([nrm[:, 0], nrm[:, 1], nrm[:, 0] * a + nrm[:, 1] * b], axis=1) * rn[:, None]
    return np.where(lin[:, None], line, iso)


def _submap_table(rng, members: int):
    """A laser-like submap of ``members`` scans (walls and posts) with anisotropic per-point covariances."""
    scans = [laser_observe(structured_scene(0.005), rng.normal(0, [0.05, 0.05, 0.01]), rng, 0.02, n_points=400)
             for _ in range(members)]
    pts = np.concatenate([s.points_xy for s in scans])
    a = rng.normal(size=(len(pts), 2, 2)) * rng.uniform(0.005, 0.05, (len(pts), 1, 1))
    ids = np.repeat(np.arange(members), [len(s.points_xy) for s in scans])
    return LookupTable.from_points(pts, LookupTableConfig(resolution=0.05, line_min_points=3),
                                   a @ np.swapaxes(a, 1, 2), ids if members > 1 else None)


@pytest.mark.parametrize("members", [1, 4])
def test_point_terms_and_variance_factor_equal_numpy(members):
    """``_point_terms`` and ``_variance_factor`` (compiled) against the former numpy functions, bit for bit, on
    line and isolated reference points, residuals to the lines and given residuals, weighted and unit weights."""
    rng = np.random.default_rng(20 + members)
    table = _submap_table(rng, members)
    st = table.structure()
    assert st.linear.any() and not st.linear.all()
    for trial in range(6):
        n = int(rng.integers(1, 700))
        pose = rng.normal(0, [0.2, 0.2, 0.05])
        q = table.points_xy[rng.integers(0, table.n_points, n)] + rng.normal(0, 0.03, (n, 2)) * (trial + 1)
        _, j = st.tree.query(q)
        w = rng.uniform(0.1, 2.0, n) if trial % 2 else np.ones(n)
        given = None if trial < 3 else rng.normal(0, 0.05, (n, 2))
        resid, m2, scaled, lin, info, grad = csm._point_terms(table, st, q, pose, j, given)
        want_resid = (q - np.where(st.linear[j][:, None], st.centres[j], table.points_xy[j])
                      if given is None else given)
        want = _residual_terms_numpy(table, st, want_resid, j)
        assert np.array_equal(resid, want_resid)
        assert np.array_equal(m2, want[0]) and np.array_equal(lin, want[1])
        assert np.array_equal(scaled, want[0] / np.where(want[1], csm._MEDIAN[1], csm._MEDIAN[2]))
        assert np.array_equal(info, _point_information_numpy(q, pose, *want[1:], st.normal_var[j]))
        assert np.array_equal(grad, _point_gradient_numpy(q, pose, *want[1:], want_resid))
        k, inl = csm._variance_factor(m2, lin, w, scaled)
        k_want, inl_want = _variance_factor_numpy(m2, lin, w)
        assert k == k_want and np.array_equal(inl, inl_want)


def test_variance_factor_edge_cases_equal_numpy():
    """One residual, every residual zero (the 1e-6 floor), ties, and heavy outliers."""
    rng = np.random.default_rng(31)
    cases = [np.array([0.7]), np.zeros(9), np.repeat([0.1, 3.0], 50), np.r_[rng.chisquare(1, 200), [1e6] * 40]]
    for m2 in cases:
        lin = rng.uniform(size=len(m2)) < 0.5
        scaled = m2 / np.where(lin, csm._MEDIAN[1], csm._MEDIAN[2])
        for w in (np.ones(len(m2)), rng.uniform(0.1, 3.0, len(m2))):
            k, inl = csm._variance_factor(m2, lin, w, scaled)
            k_want, inl_want = _variance_factor_numpy(m2, lin, w)
            assert k == k_want and np.array_equal(inl, inl_want)


def test_pairwise_sum_equals_numpy_sum():
    """numpy's pairwise summation order, reproduced: lengths across the 8-accumulator blocks and the splits."""
    rng = np.random.default_rng(32)
    kern = csm._kernels()
    for n in list(range(1, 300)) + [1023, 1024, 1025, 4096, 5000, 20000]:
        a = rng.normal(size=n) * 10.0 ** rng.uniform(-6, 6, n)
        assert kern._pairwise_sum(a, n) == np.sum(a)


def test_gauss_newton_sums_equal_numpy():
    """``g = grad * use``, ``h = einsum("n,nij->ij", use, info)``, ``g.sum(axis=0)`` with ``use = w * inl``."""
    rng = np.random.default_rng(33)
    kern = csm._kernels()
    for n in (1, 2, 7, 63, 300, 2000):
        w = rng.uniform(0.1, 2.0, n)
        inl = rng.uniform(size=n) < 0.8
        grad = rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-4, 4, (n, 1))
        info = rng.normal(size=(n, 3, 3)) * 10.0 ** rng.uniform(-4, 4, (n, 1, 1))
        g, h, g_sum = np.empty((n, 3)), np.empty((3, 3)), np.empty(3)
        kern.gauss_newton_sums(w, inl, grad, info, g, h, g_sum)
        use = w * inl
        assert np.array_equal(g, grad * use[:, None])
        assert np.array_equal(h, np.einsum("n,nij->ij", use, info))
        assert np.array_equal(g_sum, (grad * use[:, None]).sum(axis=0))


def test_nearest_equals_kdtree():
    """Brute-force nearest reference points equal the k-d tree's, also with duplicated reference points and
    queries on a lattice (exact ties go to the tree), and above the brute-force size."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(34)
    for trial in range(300):
        ref = rng.normal(0, 5, (int(rng.integers(1, 600)), 2))
        q = rng.normal(0, 5, (int(rng.integers(1, 120)), 2))
        if trial % 3 == 0:
            ref, q = np.round(ref), np.round(2 * q) / 2  # duplicates, equidistant queries
        tree = cKDTree(ref)
        want = tree.query(q)[1]
        assert np.array_equal(csm._nearest(ref, q, tree), want)
        assert np.array_equal(csm._nearest(ref, q), want)



def _local_structure_numpy(points_xy: np.ndarray, point_cov: np.ndarray, member_ids: np.ndarray | None,
                     min_points: int) :
    """The former ``csm._local_structure`` (joint fit over every point of a submap)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points_xy)
    local = tree
    if member_ids is not None and len(np.unique(member_ids)) > 1:
        spread = float(np.ptp(points_xy[:, 0])) + 10.0 * csm._NEIGHBOUR_RADIUS
        local = cKDTree(points_xy + np.stack([member_ids * spread, np.zeros(len(points_xy))], axis=1))
    k = min(csm._NEIGHBOURS, len(points_xy))
    # noisy points (far radar returns) need a wider neighbourhood for a wall to look thin against its length
    tr = point_cov[:, 0, 0] + point_cov[:, 1, 1]
    radius = np.maximum(csm._NEIGHBOUR_RADIUS, csm._NOISE_RADII * np.sqrt(tr))

    def neighbours(kdtree, data):
        dist, idx = kdtree.query(data, k=k, distance_upper_bound=float(radius.max()))
        dist, idx = np.reshape(dist, (len(points_xy), k)), np.reshape(idx, (len(points_xy), k))
        return dist, np.minimum(idx, len(points_xy) - 1)

    def line_fit(dist, idx):
        ok = dist <= radius[:, None]
        count = ok.sum(axis=1)
        wts = ok / np.maximum(count, 1)[:, None]
        nx, ny = points_xy[idx, 0], points_xy[idx, 1]  # (N, k); missing neighbours weigh 0
        cx, cy = np.sum(wts * nx, axis=1), np.sum(wts * ny, axis=1)
        dx, dy = nx - cx[:, None], ny - cy[:, None]
        sxx, syy, sxy = np.sum(wts * dx * dx, axis=1), np.sum(wts * dy * dy, axis=1), np.sum(wts * dx * dy, axis=1)
        half = np.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2)
        lam_min, lam_max = 0.5 * (sxx + syy) - half, 0.5 * (sxx + syy) + half
        phi = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # direction of the major axis
        normal = np.stack([-np.sin(phi), np.cos(phi)], axis=1)
        linear = (count >= min_points) & (lam_min < csm._LINE_RATIO * lam_max)
        return linear, normal, lam_min / np.maximum(count * lam_max, 1e-300), np.stack([cx, cy], axis=1)

    linear, normals, normal_var, centres = line_fit(*neighbours(local, local.data))
    supported = np.ones(len(points_xy), bool)
    if local is not tree:
        dist, idx = neighbours(tree, points_xy)
        # too few returns of its own scan nearby (near range): the members together may still show the line
        joint = line_fit(dist, idx)
        use = ~linear & joint[0]
        linear = linear | use
        normals = np.where(use[:, None], joint[1], normals)
        normal_var = np.where(use, joint[2], normal_var)
        centres = np.where(use[:, None], joint[3], centres)
        # In a submap an isolated return that no other member saw within 3 sigma is clutter or multipath: it
        # constrains no direction (it can only fake one along a corridor).
        near = (dist <= 3.0 * np.sqrt(tr)[:, None]) & (member_ids[idx] != member_ids[:, None])
        supported = linear | near.any(axis=1)
    for arr in (linear, normals, normal_var, supported, centres):
        arr.setflags(write=False)
    return csm._Structure(points_xy, linear, normals, normal_var, supported, centres)


@pytest.mark.parametrize("members", [1, 4])
def test_local_structure_equals_former_numpy(members):
    """The members' joint neighbourhood fitted only where a point is not on a line of its own scan: the same
    structure as fitting every point jointly (laser-like submaps; radar-like far, wide Gaussians)."""
    rng = np.random.default_rng(40 + members)
    for table in (_submap_table(rng, members), _radar_submap_table(rng, members)):
        got = csm._local_structure(table.points_xy, table.point_cov, table.member_ids, 3)
        want = _local_structure_numpy(table.points_xy, table.point_cov, table.member_ids, 3)
        for name in ("linear", "normals", "normal_var", "supported", "centres"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), name


def _radar_submap_table(rng, members: int):
    """Radar-like submap: wall returns whose covariance grows with range (wide noise radii), members offset."""
    pts, cov, ids = [], [], []
    for m in range(members):
        n = 150
        x = rng.uniform(-20, 20, n)
        wall = np.where(rng.uniform(size=n) < 0.8, np.sign(rng.normal(size=n)) * 2.5, rng.uniform(-2, 2, n))
        p = np.stack([x, wall], 1) + rng.normal(0, 0.05, (n, 2)) + rng.normal(0, 0.02, 2)
        s = (0.02 + 0.01 * np.abs(x))[:, None, None]
        a = rng.normal(size=(n, 2, 2)) * s
        pts.append(p), cov.append(a @ np.swapaxes(a, 1, 2)), ids.append(np.full(n, m))
    return LookupTable.from_points(np.concatenate(pts), LookupTableConfig(resolution=0.1, line_min_points=3),
                                   np.concatenate(cov), np.concatenate(ids) if members > 1 else None)


def test_transform_equals_se2():
    from fgslam import se2

    rng = np.random.default_rng(41)
    for n in (1, 5, 300):
        pose, pts = rng.normal(0, [5, 5, 2]), rng.normal(0, 10, (n, 2))
        out = np.empty_like(pts)
        csm._kernels().transform(pose, np.cos(pose[2]), np.sin(pose[2]), pts, out)
        assert np.array_equal(out, se2.transform_points(pose, pts))


def _cell_indices_numpy(pts, table, prior, nx, ny, na, step, pad, big):
    """The former index computation of ``CorrelativeScanMatcher._prepare``."""
    nmax = max(nx, ny) + 1
    h, wd = table.shape
    row = wd + 2 * pad
    angles = prior[2] + step * np.arange(-na, na + 1)
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    gx = prior[0] + c * pts[None, :, 0] - s * pts[None, :, 1]
    gy = prior[1] + s * pts[None, :, 0] + c * pts[None, :, 1]
    ix = np.floor((gx - table.origin_x) / table.resolution)
    iy = np.floor((gy - table.origin_y) / table.resolution)
    ix = np.clip(ix, -nmax - big, wd + nmax).astype(np.int64) + pad
    iy = np.clip(iy, -nmax - big, h + nmax).astype(np.int64) + pad
    return iy * row + ix


@pytest.mark.parametrize("halves", [(5, 5, 3), (8, 2, 6), (0, 0, 2), (12, 12, 0)])
def test_prepare_indices_equal_numpy(halves):
    """Flat cell indices of the rotated points, with points far outside the table (clamped) and on its edges."""
    rng = np.random.default_rng(sum(halves) + 50)
    table = LookupTable.from_points(rng.uniform(-3, 3, (200, 2)), LookupTableConfig(resolution=0.05, sigma=0.03))
    pts = np.concatenate([rng.uniform(-4, 4, (150, 2)), rng.uniform(-400, 400, (20, 2)),
                          [[table.origin_x, table.origin_y], [0.0, 0.0]]])
    matcher = CorrelativeScanMatcher(MatcherConfig(window=SearchWindow(0.5, 0.5, math.radians(4))))
    prior = np.array([0.1, -0.2, 0.3])
    prob = matcher._prepare(pts, np.ones(len(pts)), table, prior, *halves, math.radians(0.5))
    big = 2 ** min(matcher.config.max_depth, csm._depth_for(halves[0], halves[1]))
    want = _cell_indices_numpy(pts, table, prior, *halves, math.radians(0.5), prob.pad, big)
    assert np.array_equal(prob.flat_base, want)


_CACHE_SCRIPT = """
import math, numpy as np
from frontends import csm
from frontends.sensor import RadarSensorModel
from frontends.sim.csm_pairs import radar_pair
pair = radar_pair(np.random.default_rng(4), RadarSensorModel(), np.array([0.3, 0.1, 0.02]), 60)
ids = np.repeat([0, 1], [30, len(pair.reference.points_xy) - 30])
for method in ("exhaustive", "branch_and_bound"):
    m = csm.CorrelativeScanMatcher(csm.MatcherConfig(window=csm.SearchWindow(0.5, 0.5, math.radians(4)),
                                                     method=method))
    table = csm.LookupTable.from_points(pair.reference.points_xy, csm.LookupTableConfig(resolution=0.1),
                                        pair.reference.cov_xy, ids)
    m.match(pair.query, table, np.zeros(3))
k = csm._kernels()
used = [f for f in vars(k).values() if hasattr(f, "stats") and (f.stats.cache_hits or f.stats.cache_misses)]
print(len(used), sum(sum(f.stats.cache_hits.values()) for f in used),
      sum(sum(f.stats.cache_misses.values()) for f in used))
"""


def test_kernels_load_from_the_disk_cache(tmp_path):
    """Every matcher kernel a match dispatches is compiled once and then loaded from numba's disk cache by the next
    process (a jitted closure or a kernel calling one would be compiled again in every process)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path), "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    runs = [subprocess.run([sys.executable, "-c", _CACHE_SCRIPT], env=env, capture_output=True, text=True,
                           check=True).stdout.split() for _ in range(2)]
    (n1, hits1, miss1), (n2, hits2, miss2) = ([int(v) for v in r[-3:]] for r in runs)
    assert n1 >= 8 and miss1 >= n1 and hits1 == 0  # the first process compiles every kernel it uses
    # (the second one does not even dispatch the helpers compiled into its callers, e.g. _pairwise_sum)
    assert n2 >= 8 and miss2 == 0 and hits2 >= n2


def test_nearest_sorted_equals_brute_force():
    """The x-sorted nearest search gives the brute-force kernel's indices and its False on exact ties (duplicated
    reference points, lattice queries), also for queries outside the points' x range."""
    rng = np.random.default_rng(60)
    kern = csm._kernels()
    for trial in range(300):
        ref = rng.normal(0, 5, (int(rng.integers(1, 400)), 2))
        q = rng.normal(0, 7, (int(rng.integers(1, 80)), 2))
        if trial % 3 == 0:
            ref, q = np.round(ref), np.round(2 * q) / 2
        table = LookupTable.from_points(ref, LookupTableConfig(resolution=0.5))
        sx, sxy, order = table.x_sorted()
        want, got = np.empty(len(q), np.int64), np.empty(len(q), np.int64)
        ok_want = kern.nearest(table.points_xy, q, want)
        assert kern.nearest_sorted(sx, sxy, order, q, got) == ok_want
        if ok_want:
            assert np.array_equal(got, want)


def _calibration_separate(table, points_xy, w, pose, iterations=2):
    """``csm._calibration`` with every pass through the separate steps (the path of large problems and ties)."""
    pose = np.asarray(pose, dtype=float).copy()
    passes = csm._CalibrationPass(table, table.structure(), np.ascontiguousarray(points_xy, dtype=float), w)
    passes.fused = False
    orig = csm._CalibrationPass
    try:
        csm._CalibrationPass = lambda *a: passes
        return csm._calibration(table, points_xy, w, pose, iterations)
    finally:
        csm._CalibrationPass = orig


@pytest.mark.parametrize("members", [1, 4])
def test_calibration_pass_equals_separate_steps(members):
    """``_calibration`` through the one compiled pass equals the separate steps bit for bit (laser-like and
    radar-like submaps, weighted and unit weights, scans with exactly repeated points: the sort's tie fallback)."""
    rng = np.random.default_rng(61 + members)
    for table in (_submap_table(rng, members), _radar_submap_table(rng, members)):
        for trial in range(8):
            n = int(rng.integers(5, 40_000 // table.n_points))
            q = table.points_xy[rng.integers(0, table.n_points, n)] + rng.normal(0, 0.03, (n, 2))
            if trial == 3:
                q[1::2] = q[::2][: len(q[1::2])]  # every other point repeated: ties among the residuals
            w = rng.uniform(0.1, 2.0, n) if trial % 2 else np.ones(n)
            pose = rng.normal(0, [0.05, 0.05, 0.01])
            got = csm._calibration(table, q, w, pose)
            want = _calibration_separate(table, q, w, pose)
            assert got[0] == want[0]
            for a, b in zip(got[1:], want[1:]):
                assert np.array_equal(a, b)


def test_neighbours_equal_kdtree():
    """The compiled k nearest within the bound equal the k-d tree's (indices, distances, missing entries), and
    exact ties (duplicated points, a lattice) are left to the tree; the line moments equal numpy's row sums."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(62)
    kern = csm._kernels()
    ties = 0
    for trial in range(60):
        n = int(rng.integers(1, 500))
        pts = rng.normal(0, 3, (n, 2)) * [4.0, 1.0]
        if trial % 4 == 0:
            pts = np.round(pts * 2) / 2
        k = min(32, n)
        upper = float(rng.uniform(0.5, 6.0))
        rows = np.sort(rng.choice(n, int(rng.integers(1, n + 1)), replace=False))
        dist, idx = np.empty((len(rows), k)), np.empty((len(rows), k), np.int64)
        want_d, want_i = cKDTree(pts).query(pts[rows], k=k, distance_upper_bound=upper)
        want_d, want_i = want_d.reshape(len(rows), k), want_i.reshape(len(rows), k)
        if not kern.neighbours(pts, rows, k, upper, dist, idx):
            ties += 1
            continue
        assert np.array_equal(idx, want_i) and np.array_equal(dist, want_d)
        idx = np.minimum(idx, n - 1)
        radius = rng.uniform(0.3, upper, len(rows))
        out = [np.empty(len(rows), np.int64)] + [np.empty(len(rows)) for _ in range(5)]
        kern.line_moments(dist, idx, radius, pts, *out)
        ok = dist <= radius[:, None]
        count = ok.sum(axis=1)
        wts = ok / np.maximum(count, 1)[:, None]
        nx, ny = pts[idx, 0], pts[idx, 1]
        cx, cy = np.sum(wts * nx, axis=1), np.sum(wts * ny, axis=1)
        dx, dy = nx - cx[:, None], ny - cy[:, None]
        want = (count, cx, cy, np.sum(wts * dx * dx, axis=1), np.sum(wts * dy * dy, axis=1),
                np.sum(wts * dx * dy, axis=1))
        for a, b in zip(out, want):
            assert np.array_equal(a, b)
    assert 0 < ties < 60


def _surface_numpy(kx, ky, ka, s, temp, halves, res, step):
    """The former numpy bookkeeping of ``CorrelativeScanMatcher._result`` (before the surface covariance)."""
    p = np.exp((s - s.max()) / temp)
    p /= p.sum()
    off = np.stack([kx * res, ky * res, ka * step], axis=1)
    ratio, drop = np.zeros(3), np.zeros(3)
    for axis, (k, half) in enumerate(zip((kx, ky, ka), halves)):
        if half == 0:
            ratio[axis] = 1.0
            continue
        marg = np.bincount(k + half, weights=p, minlength=2 * half + 1)
        ratio[axis] = max(marg[0], marg[-1]) / marg.max()
        on_border = np.abs(k) == half
        drop[axis] = s.max() - s[on_border].max() if on_border.any() else np.inf
    return p, off, ratio, drop, int(np.sum(p > 1e-12))


def test_surface_statistics_equal_numpy():
    """The compiled bookkeeping of the returned poses (normalised weights, offsets, border ratios and drops,
    support) equals the former numpy expressions bit for bit, with axes not searched and borders never reached."""
    rng = np.random.default_rng(63)
    kern = csm._kernels()
    for trial in range(200):
        halves = tuple(int(h) for h in rng.integers(0, 9, 3))
        n = int(rng.integers(1, 3000))
        kx, ky, ka = (rng.integers(-h, h + 1, n) if trial % 5 else rng.integers(-max(h - 1, 0), max(h - 1, 0) + 1, n)
                      for h in halves)
        s = rng.normal(0, 10.0 ** rng.uniform(-1, 2), n)
        temp, res, step = float(rng.uniform(0.5, 2)), float(rng.uniform(0.01, 0.1)), float(rng.uniform(1e-3, 0.02))
        want = _surface_numpy(kx, ky, ka, s, temp, halves, res, step)
        p = np.exp((s - float(s.max())) / temp)
        off, ratio, drop = np.empty((n, 3)), np.empty(3), np.empty(3)
        support = kern.surface_statistics(p, kx, ky, ka, s, float(s.max()), np.array(halves), res, step, off, ratio,
                                          drop)
        for a, b in zip((p, off, ratio, drop, support), want):
            assert np.array_equal(a, b)


def test_eigh_equals_numpy():
    """``csm._eigh`` (the gufunc numpy's eigh calls) equals ``np.linalg.eigh`` bit for bit; NaN raises as there."""
    rng = np.random.default_rng(64)
    for trial in range(2000):
        n = int(rng.integers(1, 4))
        a = rng.normal(size=(n, n)) * 10.0 ** rng.uniform(-8, 4, (n, 1))
        a = 0.5 * (a @ a.T + (a @ a.T).T) if trial % 2 else 0.5 * (a + a.T)
        got, want = csm._eigh(a), np.linalg.eigh(a)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    with pytest.raises(np.linalg.LinAlgError), np.errstate(invalid="ignore"):
        csm._eigh(np.full((3, 3), np.nan))
