"""Dense scan-to-map matching by 3-D cross-correlation (two translations, one rotation), coarse to fine.

Coarse level: the scan's Cartesian power image (block-averaged to ``coarse_resolution``) is rotated to every
candidate angle and cross-correlated with the map by FFT, one FFT product per rotation candidate, over the full
translation window. Fine level: around the coarse peak, the correlation is evaluated directly on the map's own
lattice (20 cm) for a small window of rotations and integer cell shifts (Olson's rotate-once-per-angle trick),
using the scan cells above the noise floor (cells at zero contribute nothing to a correlation), each compared with
the mean of the map cells under it, then a parabola through the peak and its neighbours gives the sub-cell
optimum.

Covariance (fgslam/docs/matcher.md): ``p_j ∝ exp((s_j - s_max) / T)`` over the evaluated fine poses, with the **T rule**
``T = temperature · s_max`` (a fraction of the peak score; ``temperature`` calibrated on simulated pairs so that the
mean NEES is ≈ 3, see ``benchmarks/bench_rslam.py --calibrate``). Quantisation adds ``step²/12`` per axis. When the
mass touches the fine window's border in some axis the coarse surface (wider window, same rule) supplies the
covariance; if it touches the coarse border too, that axis is flagged degenerate and inflated to
``degenerate_sigma``. The covariance is returned in the body frame of the matched pose (GTSAM Pose2 tangent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from fgslam.errors import InputError
from frontends.rslam._kernels import rotate_bilinear, shift_scores

__all__ = ["MatcherConfig", "MatchResult", "CorrelationMatcher", "surface_covariance"]


@dataclass(frozen=True)
class MatcherConfig:
    """Search windows (half-widths) and steps of both levels, and the covariance rule."""

    coarse_factor: int = 8  # coarse cell = coarse_factor map cells (1.6 m with a 0.2 m map)
    coarse_window: float = 6.4  # m, translation half-window around the prediction
    coarse_rotation_window_deg: float = 1.5
    coarse_rotation_step_deg: float = 0.5
    fine_window_cells: int = 5  # map cells, around the coarse peak
    fine_rotation_window_deg: float = 0.5
    fine_rotation_step_deg: float = 0.125
    max_points: int = 6000
    temperature: float = 0.0016  # calibrated: mean NEES 2.9 on 40 simulated pairs (seed 11), see calibration.py
    border_mass: float = 0.05
    degenerate_sigma_xy: float = 3.0
    degenerate_sigma_deg: float = 3.0

    def __post_init__(self) -> None:
        if self.coarse_factor < 1 or self.fine_window_cells < 1 or self.max_points < 10:
            raise InputError("matcher: coarse_factor >= 1, fine_window_cells >= 1 and max_points >= 10 required")
        for name in ("coarse_window", "coarse_rotation_step_deg", "fine_rotation_step_deg", "temperature",
                     "border_mass", "degenerate_sigma_xy", "degenerate_sigma_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"matcher.{name} must be positive, got {v!r}")
        if self.coarse_rotation_window_deg < 0 or self.fine_rotation_window_deg < 0:
            raise InputError("matcher rotation windows must be >= 0")


@dataclass(frozen=True)
class MatchResult:
    """``pose_xyt (3,)`` world pose of the robot, ``cov_xyt (3,3)`` in its body frame, ``degenerate (3,) bool``
    (x, y in the map's axes, θ), the peak ``score``, ``n_points`` used, and the fine surface (for calibration):
    ``surface_scores (R,S,S)`` over ``surface_offsets_xyt (R,S,S,3)`` (world offsets from ``pose_xyt``)."""

    pose_xyt: np.ndarray
    cov_xyt: np.ndarray
    degenerate: np.ndarray
    score: float
    n_points: int
    surface_scores: np.ndarray
    surface_offsets_xyt: np.ndarray
    coarse_cov_world: np.ndarray
    anchor: int = -1  # set by RSlamFrontend: the rotation whose frame the matched submap lives in
    anchor_xyt: np.ndarray | None = None  # the matched pose in that anchor's frame (the graph measurement)
    member_cov_xyt: np.ndarray | None = None  # the part of cov_xyt from the submap members' pose errors

    def covariance_for(self, temperature: float) -> np.ndarray:
        """Fine-surface covariance (world axes) for another temperature (used by the calibration)."""
        return surface_covariance(self.surface_scores, self.surface_offsets_xyt, temperature)[0]


def surface_covariance(scores: np.ndarray, offsets: np.ndarray, temperature: float) -> tuple[np.ndarray, np.ndarray]:
    """``(cov (3,3), border_mass (3,))`` of ``p ∝ exp((s - s_max)/(temperature · s_max))`` over a (R,S,S) grid.

    ``border_mass[d]`` is the probability on the first and last layer along axis d (θ, y, x → reported x, y, θ).
    """
    s = np.asarray(scores, dtype=float)
    smax = float(s.max())
    T = temperature * max(abs(smax), 1e-12)
    p = np.exp((s - smax) / T)
    p /= p.sum()
    x = offsets.reshape(-1, 3)
    pf = p.reshape(-1)
    mu = pf @ x
    d = x - mu
    cov = (d * pf[:, None]).T @ d
    marg_t = p.sum(axis=(1, 2))
    marg_y = p.sum(axis=(0, 2))
    marg_x = p.sum(axis=(0, 1))
    border = np.array([marg_x[0] + marg_x[-1], marg_y[0] + marg_y[-1], marg_t[0] + marg_t[-1]])
    if p.shape[0] == 1:
        border[2] = 0.0
    return cov, border


def _parabola(fm: float, f0: float, fp: float) -> float:
    den = fm - 2.0 * f0 + fp
    if den >= 0:
        return 0.0
    return float(np.clip(0.5 * (fm - fp) / den, -0.5, 0.5))


class CorrelationMatcher:
    """Matches a scan image (a ``render.Patch``, world-aligned, rendered at the predicted pose) to a ``PowerMap``."""

    def __init__(self, config: MatcherConfig | None = None):
        self.config = config or MatcherConfig()

    @staticmethod
    def _fine_surface(power_map, rel, wts, pred, t_c, th_f, sw, ratio) -> np.ndarray:
        """Correlation ``(R, 2sw+1, 2sw+1)`` of the weighted scan cells with the map for every angle in ``th_f``
        and every integer cell shift around ``pred + t_c``.

        A scan cell is ``ratio`` map cells wide, so it is compared with the mean of the ``ratio x ratio`` map cells
        under it (the map seen at the scan's resolution). For an even ratio the scan cell centres fall on map-cell
        corners: reading the one cell that contains the point (``floor``) would shift the comparison by half a map
        cell whenever a candidate angle is exactly 0 (a 0.1 m bias in x and y with the default 0.4 / 0.2 m).
        """
        res = power_map.resolution
        cos_f, sin_f = np.cos(th_f)[:, None], np.sin(th_f)[:, None]
        qx = cos_f * rel[:, 0] - sin_f * rel[:, 1] + pred[0] + t_c[0]
        qy = sin_f * rel[:, 0] + cos_f * rel[:, 1] + pred[1] + t_c[1]
        # window of ``ratio`` cells whose centre is nearest to the point: first cell = round(q/res - ratio/2)
        cx = np.floor(qx / res - 0.5 * ratio + 0.5).astype(np.int64)
        cy = np.floor(qy / res - 0.5 * ratio + 0.5).astype(np.int64)
        bx0, by0 = int(cx.min()) - sw, int(cy.min()) - sw
        bw, bh = int(cx.max()) + sw + 1 - bx0, int(cy.max()) + sw + 1 - by0
        crop = power_map.crop(bx0, by0, bw, bh, box=ratio).ravel()
        base = (cy - by0) * bw + (cx - bx0)  # (R, K)
        d = np.arange(-sw, sw + 1)
        offs = (d[:, None] * bw + d[None, :]).ravel().astype(np.int64)  # row-major (dy, dx)
        surf = np.empty((len(th_f), len(offs)))
        shift_scores(crop, base, offs, wts, surf)
        return surf.reshape(len(th_f), 2 * sw + 1, 2 * sw + 1)

    def match(self, scan_patch, power_map, predicted_xyt: np.ndarray) -> MatchResult:
        cfg = self.config
        res = power_map.resolution
        ratio = scan_patch.resolution / res
        factor_scan = cfg.coarse_factor / ratio
        if abs(ratio - round(ratio)) > 1e-6 or abs(factor_scan - round(factor_scan)) > 1e-6 or round(factor_scan) < 1:
            raise InputError(
                f"scan resolution {scan_patch.resolution} must be an integer multiple of the map's {res} and divide "
                f"the coarse cell {cfg.coarse_factor * res}")
        ratio, factor_scan = int(round(ratio)), int(round(factor_scan))
        pred = np.asarray(predicted_xyt, dtype=float)

        # ---------------- coarse: FFT correlation per rotation candidate
        img = scan_patch.values
        gx0, gy0 = scan_patch.gx0, scan_patch.gy0
        padx, pady = gx0 % factor_scan, gy0 % factor_scan
        H = -(-(img.shape[0] + pady) // factor_scan) * factor_scan
        W = -(-(img.shape[1] + padx) // factor_scan) * factor_scan
        big = np.zeros((H, W), np.float32)
        big[pady : pady + img.shape[0], padx : padx + img.shape[1]] = img
        Hc, Wc = H // factor_scan, W // factor_scan
        coarse = np.ascontiguousarray(big.reshape(Hc, factor_scan, Wc, factor_scan).mean(axis=(1, 3)), np.float32)
        gxc, gyc = (gx0 - padx) // factor_scan, (gy0 - pady) // factor_scan  # coarse-lattice origin
        cres = cfg.coarse_factor * res
        w = max(1, int(math.ceil(cfg.coarse_window / cres)))
        M = power_map.crop((gxc - w) * cfg.coarse_factor, (gyc - w) * cfg.coarse_factor, Wc + 2 * w, Hc + 2 * w,
                           factor=cfg.coarse_factor)
        # zero-padded to FFT-friendly sizes: the scan (support w .. w+H) shifted by |s| <= w stays inside M, so the
        # padded circular correlation equals the linear one at every shift read
        shape = (sfft.next_fast_len(M.shape[0], real=True), sfft.next_fast_len(M.shape[1], real=True))
        FM = sfft.rfft2(M, s=shape)
        centre = np.array([pred[1] / cres - gyc - 0.5, pred[0] / cres - gxc - 0.5])
        nrot = int(round(cfg.coarse_rotation_window_deg / cfg.coarse_rotation_step_deg))
        thetas = np.deg2rad(np.arange(-nrot, nrot + 1) * cfg.coarse_rotation_step_deg)
        shifts = np.arange(-w, w + 1)
        pad = np.zeros((len(thetas),) + shape, np.float32)
        rot = np.empty_like(coarse)
        for j, th in enumerate(thetas):
            rotate_bilinear(coarse, math.cos(th), math.sin(th), centre[0], centre[1], rot)
            pad[j, w : w + Hc, w : w + Wc] = rot
        corr = sfft.irfft2(np.conj(sfft.rfft2(pad)) * FM, s=shape)  # all rotation candidates in one batch
        surf_c = corr[:, shifts % shape[0]][:, :, shifts % shape[1]].astype(float)
        jc, iyc, ixc = np.unravel_index(int(np.argmax(surf_c)), surf_c.shape)
        th_c = thetas[jc]
        t_c = np.array([shifts[ixc], shifts[iyc]], float) * cres
        off_c = np.stack(np.meshgrid(thetas, shifts * cres, shifts * cres, indexing="ij"), axis=-1)[..., [2, 1, 0]]
        cov_c, border_c = surface_covariance(surf_c, off_c, cfg.temperature)
        cov_c += np.diag([cres**2 / 12, cres**2 / 12, np.deg2rad(cfg.coarse_rotation_step_deg) ** 2 / 12])

        # ---------------- fine: direct correlation on the map lattice around the coarse peak
        flat_vals = img.ravel()
        nz = np.flatnonzero(flat_vals > 0)
        if len(nz) < 10:
            raise InputError("scan image has fewer than 10 cells above the noise floor; nothing to match")
        if len(nz) > cfg.max_points:
            nz = nz[np.argpartition(flat_vals[nz], -cfg.max_points)[-cfg.max_points :]]
        wts = flat_vals[nz].astype(np.float64)
        iy, ix = np.divmod(nz, img.shape[1])
        pts = np.column_stack([(gx0 + ix + 0.5) * scan_patch.resolution, (gy0 + iy + 0.5) * scan_patch.resolution])
        rel = pts - pred[:2]
        nf = int(round(cfg.fine_rotation_window_deg / cfg.fine_rotation_step_deg))
        sw = cfg.fine_window_cells
        d = np.arange(-sw, sw + 1)
        t_centre, th_centre = t_c.copy(), th_c
        for _ in range(4):  # re-centre when the coarse guess put the peak on the fine window's border
            th_f = th_centre + np.deg2rad(np.arange(-nf, nf + 1) * cfg.fine_rotation_step_deg)
            t_used = t_centre
            surf = self._fine_surface(power_map, rel, wts, pred, t_used, th_f, sw, ratio)
            jf, a, b = np.unravel_index(int(np.argmax(surf)), surf.shape)
            on_border = jf in (0, 2 * nf) and nf > 0 or a in (0, 2 * sw) or b in (0, 2 * sw)
            if not on_border:
                break
            t_centre = t_centre + np.array([d[b], d[a]], float) * res
            th_centre = th_f[jf]
        t_c = t_used
        sub = np.zeros(3)
        if 0 < b < 2 * sw:
            sub[0] = _parabola(surf[jf, a, b - 1], surf[jf, a, b], surf[jf, a, b + 1])
        if 0 < a < 2 * sw:
            sub[1] = _parabola(surf[jf, a - 1, b], surf[jf, a, b], surf[jf, a + 1, b])
        if 0 < jf < len(th_f) - 1:
            sub[2] = _parabola(surf[jf - 1, a, b], surf[jf, a, b], surf[jf + 1, a, b])
        rstep = np.deg2rad(cfg.fine_rotation_step_deg)
        dxy = (np.array([d[b], d[a]]) + sub[:2]) * res
        theta = th_f[jf] + sub[2] * rstep
        pose = np.array([pred[0] + t_c[0] + dxy[0], pred[1] + t_c[1] + dxy[1], pred[2] + theta])
        pose[2] = (pose[2] + np.pi) % (2 * np.pi) - np.pi

        off_f = np.stack(np.meshgrid(th_f - theta, d * res - dxy[1], d * res - dxy[0], indexing="ij"), -1)[..., [2, 1, 0]]
        cov_w, border_f = surface_covariance(surf, off_f, cfg.temperature)
        cov_w += np.diag([res**2 / 12, res**2 / 12, rstep**2 / 12])
        degenerate = np.zeros(3, bool)
        infl = np.array([cfg.degenerate_sigma_xy, cfg.degenerate_sigma_xy, np.deg2rad(cfg.degenerate_sigma_deg)])
        for axis in np.flatnonzero(border_f > cfg.border_mass):
            # the fine window clipped this axis: the wider coarse surface gives its spread, unless clipped too
            cov_w[axis, :] = 0.0
            cov_w[:, axis] = 0.0
            if border_c[axis] > cfg.border_mass:
                degenerate[axis] = True
                cov_w[axis, axis] = infl[axis] ** 2
            else:
                cov_w[axis, axis] = max(cov_c[axis, axis], 1e-12)
        # world axes -> body frame of the matched pose (right perturbation: δt_world = R ξ_xy)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        J = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        cov_b = J @ cov_w @ J.T
        cov_b = 0.5 * (cov_b + cov_b.T)
        return MatchResult(pose, cov_b, degenerate, float(surf.max()), int(len(nz)), surf, off_f, cov_c)
