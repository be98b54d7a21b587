"""Returns that sit a fixed offset along their ray from a static point: a label-free estimate per world track
(:class:`RayOffsetFilter`).

A round scatterer of radius ``r`` (a pillar) returns from the surface point nearest the radar: on the ray to its
centre ``c``, at range ``|c − s| − r``. Its world position ``c − r·u`` (``u`` the unit ray) slides along the
circle as the robot passes, in the direction of travel (5 % of the motion for ``r`` 0.35 m at 6.8 m), and every
scan-to-map match that holds on to it under-states the motion. A car's double and triple bounces come back from
*behind* the car body along the same ray (``+e``): their world position slides against the travel and the match
over-states it. Both are ``p = c + e·u`` with an offset ``e`` along the ray (``e < 0`` round, ``e > 0`` behind
the target, ``e = 0`` a point scatterer), so one estimate removes both sides.

What separates ``e`` from the geometry without labels, and without trusting the along-track pose (which is what
the matches get wrong): seen from a straight track, a static point keeps its lateral distance ``h`` from the
sensor, while an offset return's lateral coordinate is ``y = h + e·u_y`` with ``u_y = cos β`` the lateral part of
its ray (1 abeam, 0.5 at 60°). Per world track (detections associated in the world frame of the dead-reckoning
poses) the filter fits ``(h, e)`` by weighted least squares on the robot-frame lateral coordinates; a detection of
a track whose ``e`` is known well enough (enough observations, spread of ``u_y``, ``|e| ≥ min_sigmas·σ_e``) is
left out of matching (``RayOffsetAction.IGNORE``, the default) or moved by ``−e`` along its ray (``CORRECT``). Off by
default in the tunnel pipeline: measured in benchmarks/results/tunnel_drift.md section 6 (simulated: 200 m
Error_X about halved; 50 m car-rich tuned-on logs worse, because the car push is then no longer cancelled). With
the default :attr:`RayOffsetFit.LATERAL` the along-track coordinate (where a pose-scale error lives) is never used
in the fit; only the lateral one, which the rail pins.

The lateral coordinate alone knows ``e`` poorly (``u_y`` spans 1 → 0.7 over ±45°: nearly collinear with ``h``),
so a pillar's fit reaches 3σ late in its pass. :attr:`RayOffsetFit.CIRCLE` fits ``p = c + e·u + δ·s·t`` on both
world coordinates (each detection with its range / cross-range information), where the along-track slide ``δ``
of a track's dead-reckoned positions per metre of the sensor's travel ``s`` (``t`` the heading) is the encoder's
scale error for a static point; near abeam it is collinear with ``e``, so each track's ``δ`` gets a prior at the
rate common to all tracks (robust pooled estimate), and the along-track coordinate then adds what the lateral one
cannot tell (simulated straight pass with a 1.5 % encoder error: 55-60 % of each pillar pass flagged against
0-50 % with the lateral fit, tests/test_tunnel_rayoffset.py). Measured in the pipeline (simulated, section 10):
200 m held-out without Doppler 0.02-0.16 % of the distance (1 km: 0.16 %) with action ``CENTRE_OR_IGNORE``, 50 m logs
worse than the defaults (the car push is then uncancelled); opt-in.

Limits: the model assumes the sensor moves on a straight line during a pass (a bend changes a static point's
lateral coordinate by ``x²/2R``: not for the ``curved`` family); the early detections of a track (before its fit
is good) are not corrected, and the submaps keep them as they were matched.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from fgslam import se2
from fgslam.errors import ConfigError, InputError

__all__ = ["RayOffsetAction", "RayOffsetConfig", "RayOffsetFilter", "RayOffsetFit"]


class RayOffsetAction(enum.Enum):
    """What matching does with a detection whose track has a significant ray offset."""

    IGNORE = "ignore"  # leave it out of matching (the submap keeps the copies matched before the fit was good)
    CORRECT = "correct"  # move it by -e along its ray (its earlier, uncorrected copies in the submap then disagree)
    # e < 0 (a round surface: the centre is a static point) moved to the centre, e > 0 (returns from behind a
    # target: the car bounces, whose extra range is drawn anew in every detection) left out
    CENTRE_OR_IGNORE = "centre-or-ignore"


class RayOffsetFit(enum.Enum):
    """Which coordinates of a track's detections estimate its ray offset ``e``."""

    # the robot-frame lateral coordinate only, ``y = h + e·u_y`` (u_y = cos β spans 1 → 0.7 over ±45°: the offset
    # is nearly collinear with the intercept, so a pillar's fit reaches 3σ late in its pass)
    LATERAL = "lateral"
    # both world coordinates, ``p = c + e·u + δ·s·t`` (a centre, an offset along each ray, the circle fit, and
    # the track's along-track slide per metre of travel), each detection weighted with its range / cross-range
    # information; ``δ`` gets a prior at the slide common to the tracks (the dead reckoning's scale error)
    CIRCLE = "circle"


@dataclass(frozen=True)
class RayOffsetConfig:
    """``gate_sigmas`` / ``gate_m``: a detection joins the nearest live track within ``gate_sigmas`` (Mahalanobis
    under its covariance plus ``gate_m²`` isotropic: the slide along a circle and the dead-reckoning drift during a
    pass); ``max_age``: scans a track lives without a detection; a track's offset is applied once it has
    ``min_observations`` detections, its ``u_y`` spread (standard deviation) is at least ``min_uy_spread``,
    ``min_offset_m ≤ |e|``, ``|e| ≥ min_sigmas·σ_e``, ``|e| ≤ max_offset_m`` and ``e ≤ max_behind_m`` (more is
    no ray offset of this kind: a positive offset larger than a target's multi-bounce extra range is a track that
    merged several scatterers of an extended target; such tracks are left as they are). ``fit``
    (:class:`RayOffsetFit`): lateral coordinate only (``u_y`` spread) or the circle fit (spread of the ray's
    along-track part ``u_x``); with ``CIRCLE`` each track's own slide rate is fitted with the prior
    ``N(common, rate_prior_sigma²)`` (fraction of the sensor's travel), the common rate coming from the tracks with
    at least ``min_observations`` detections whose own rate is known to ``rate_sigma`` (0 with fewer than 3)."""

    enabled: bool = False
    action: RayOffsetAction = RayOffsetAction.IGNORE
    fit: RayOffsetFit = RayOffsetFit.LATERAL
    rate_sigma: float = 0.01
    rate_prior_sigma: float = 0.01
    min_offset_m: float = 0.0
    max_behind_m: float = 0.8
    gate_sigmas: float = 3.0
    gate_m: float = 0.3
    max_age: int = 20
    min_observations: int = 20
    min_uy_spread: float = 0.05
    min_sigmas: float = 3.0
    max_offset_m: float = 0.8
    max_fit_azimuth_deg: float = 45.0

    def __post_init__(self) -> None:
        floats = (self.gate_sigmas, self.gate_m, self.min_uy_spread, self.min_sigmas, self.max_offset_m,
                  self.max_fit_azimuth_deg, self.rate_sigma, self.rate_prior_sigma, self.min_offset_m,
                  self.max_behind_m)
        ints = (self.max_age, self.min_observations)
        ok_f = all(isinstance(v, (int, float, np.floating)) and not isinstance(v, bool) and np.isfinite(v)
                   for v in floats)
        ok_i = all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in ints)
        if not (ok_f and ok_i and isinstance(self.action, RayOffsetAction) and isinstance(self.fit, RayOffsetFit)
                and self.rate_sigma > 0 and self.rate_prior_sigma > 0 and 0 <= self.min_offset_m < self.max_offset_m
                and 0 < self.max_behind_m <= self.max_offset_m and self.gate_sigmas > 0 and self.gate_m >= 0
                and self.min_uy_spread >= 0
                and self.min_sigmas >= 0 and self.max_offset_m > 0 and 0 < self.max_fit_azimuth_deg <= 90
                and self.max_age >= 1
                and self.min_observations >= 3):
            raise ConfigError(
                "ray offset filter needs an action of RayOffsetAction, a fit of RayOffsetFit, rate_sigma > 0, "
                "rate_prior_sigma > 0, 0 <= min_offset_m < max_offset_m, 0 < max_behind_m <= max_offset_m, "
                "gate_sigmas > 0, gate_m >= 0, min_uy_spread >= 0, min_sigmas >= 0, "
                f"max_offset_m > 0, 0 < max_fit_azimuth_deg <= 90 and integers max_age >= 1, min_observations >= 3, got {self}"
            )


class RayOffsetFilter:
    """Online: :meth:`offsets` once per scan, in order. ``mount_xy (2,)``: the sensor position in the robot frame
    (the rays start there). State per track: its world position (information-weighted mean of its detections) and
    the scan it was last seen in; per detection of a live track: the world sensor position and lateral axis it was
    seen with, its lateral coordinate ``y`` and weight. The regressor ``u_y`` of a detection is the lateral part of
    the ray from its sensor position to the *track's* position, not its own measured azimuth: ``y`` and the
    measured ``u_y`` share the azimuth noise (``y = ρ·u_y``), which gave every far lamp a slope ``e ≈ +0.3 m``."""

    def __init__(self, config: RayOffsetConfig | None = None, mount_xyt=(0.0, 0.0, 0.0), azimuth_sigma=None,
                 range_sigma: float = 0.1):
        self.config = cfg = config or RayOffsetConfig()
        if not isinstance(cfg, RayOffsetConfig):
            raise ConfigError(f"ray offset config must be a RayOffsetConfig, got {type(cfg).__name__}")
        self._mount = np.asarray(mount_xyt, dtype=float).reshape(3)
        self._az_sigma = azimuth_sigma if azimuth_sigma is not None else (lambda a: np.full(np.shape(a), 0.01))
        self._range_sigma = float(range_sigma)
        self._scan = 0
        self._info = np.zeros((0, 2, 2))  # per track: Σ W of the world positions
        self._info_vec = np.zeros((0, 2))  # Σ W·w
        self._seen = np.zeros(0, dtype=int)
        self._obs_track = np.zeros(0, dtype=int)  # per observation
        # world sensor x, y, robot heading, lateral coordinate, range, world detection x, y, along-track weight
        self._obs = np.zeros((0, 8))

    @property
    def n_tracks(self) -> int:
        return len(self._seen)

    def track_offsets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(e (T,), σ_e (T,), applicable (T,))`` of the live tracks (NaN where the fit is singular)."""
        cfg = self.config
        t = self.n_tracks
        if t == 0:
            return np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool)
        pos = np.linalg.solve(self._info, self._info_vec[..., None])[..., 0]
        o, tr = self._obs, self._obs_track
        d = pos[tr] - o[:, 0:2]
        # the ray to the track's position in the sensor frame: its lateral part (the regressor) and the weight,
        # both from the track, not from the detection's own noisy azimuth (a weight that uses the measured azimuth
        # is correlated with its noise, the same bias as in frontends.doppler's unbiased_fit)
        phi = np.arctan2(d[:, 1], d[:, 0]) - o[:, 2]  # robot frame
        x = np.sin(phi)
        az = se2.wrap(phi - self._mount[2])  # sensor frame
        rho = o[:, 4]
        sa = self._az_sigma(az)
        # beyond max_fit_azimuth_deg (ARS408: 1° -> 5° over 45-60°) the lateral coordinate of a static point is
        # biased low by the association (simulated lamps: -0.19 m at 60°, -0.01 m below 45°): left out of the fit
        inside = np.abs(az) <= np.radians(cfg.max_fit_azimuth_deg)
        if cfg.fit is RayOffsetFit.CIRCLE:
            e, sig, ok = self._circle_fit(pos, d, rho * sa, inside)
            x = np.cos(phi)  # the spread test below: the ray's along-track part
        else:
            v = np.where(inside, 1.0 / (self._range_sigma**2 * x**2 + (rho * sa) ** 2 * (1 - x**2)), 0.0)
            y = o[:, 3] * np.exp(0.5 * sa**2)  # E[cos(β + δ)] = cos β · exp(-σ²/2): unbiased at large azimuths
            s0, s1, s2 = (np.bincount(tr, w, t) for w in (v, v * x, v * x * x))
            t0, t1 = np.bincount(tr, v * y, t), np.bincount(tr, v * x * y, t)
            det = s0 * s2 - s1**2
            ok = det > 1e-12 * np.maximum(s0 * s2, 1e-300)
            with np.errstate(divide="ignore", invalid="ignore"):
                e = np.where(ok, (s0 * t1 - s1 * t0) / det, np.nan)
                sig = np.where(ok, np.sqrt(s0 / det), np.nan)
        used = inside.astype(float)
        cnt, m1, m2 = np.bincount(tr, used, t), np.bincount(tr, used * x, t), np.bincount(tr, used * x * x, t)
        with np.errstate(divide="ignore", invalid="ignore"):
            spread = np.sqrt(np.maximum(m2 / np.maximum(cnt, 1) - (m1 / np.maximum(cnt, 1)) ** 2, 0.0))
        applicable = (ok & (cnt >= cfg.min_observations) & (spread >= cfg.min_uy_spread)
                      & (np.abs(e) >= cfg.min_sigmas * sig) & (np.abs(e) >= cfg.min_offset_m)
                      & (np.abs(e) <= cfg.max_offset_m) & (e <= cfg.max_behind_m))
        return e, sig, applicable

    def _circle_fit(self, pos, d, cross_sigma, inside):
        """Per track ``(e, σ_e, ok)`` of ``p_k = c + e·u_k + δ·s_k·t_k`` (world detection ``p_k``, unit ray ``u_k``
        from the sensor towards the track's position ``pos``, ``d (n,2)`` those rays unnormalised; ``s_k`` the
        sensor's along-track travel from the track's mean, ``t_k`` the heading) by weighted least squares on both
        coordinates, information ``u uᵀ/σ_r² + u⊥ u⊥ᵀ/σ_c²`` (``cross_sigma`` = σ_c). ``δ``, the slide of the
        track's dead-reckoned positions per metre (the encoder's scale error), is nearly collinear with ``e``
        near abeam; it gets the prior ``N(common_rate, rate_prior_sigma²)`` shared by all tracks, so the
        along-track coordinate adds what the lateral one cannot tell (``rate_prior_sigma`` → ∞: the lateral fit
        with a free centre; → 0: the slide taken as known)."""
        cfg = self.config
        o, tr, t = self._obs, self._obs_track, self.n_tracks
        a_rel, s_rel, w_al = self._along(pos)
        rate = self._rate(a_rel, s_rel, w_al)
        u = d / np.linalg.norm(d, axis=1)[:, None]
        hx, hy = np.cos(o[:, 2]), np.sin(o[:, 2])
        q = o[:, 5:7] - pos[tr]  # centred on the track's position
        ir = np.where(inside, 1.0 / self._range_sigma**2, 0.0)
        ic = np.where(inside, 1.0 / cross_sigma**2, 0.0)
        ux, uy = u[:, 0], u[:, 1]
        Wxx, Wyy, Wxy = ir * ux * ux + ic * uy * uy, ir * uy * uy + ic * ux * ux, (ir - ic) * ux * uy
        # J_k = [I2, u_k, s_k·t_k] (2x4); JᵀW J and JᵀW q per observation, summed per track
        jd = np.column_stack([s_rel * hx, s_rel * hy])  # the slide column
        Wd = np.column_stack([Wxx * jd[:, 0] + Wxy * jd[:, 1], Wxy * jd[:, 0] + Wyy * jd[:, 1]])
        Wq = np.column_stack([Wxx * q[:, 0] + Wxy * q[:, 1], Wxy * q[:, 0] + Wyy * q[:, 1]])
        cols = {
            (0, 0): Wxx, (1, 1): Wyy, (0, 1): Wxy, (0, 2): ir * ux, (1, 2): ir * uy, (2, 2): ir,
            (0, 3): Wd[:, 0], (1, 3): Wd[:, 1], (2, 3): ux * Wd[:, 0] + uy * Wd[:, 1],
            (3, 3): jd[:, 0] * Wd[:, 0] + jd[:, 1] * Wd[:, 1],
        }
        N = np.empty((t, 4, 4))
        for (i, j), v in cols.items():
            N[:, i, j] = N[:, j, i] = np.bincount(tr, v, t)
        B = np.column_stack([np.bincount(tr, v, t) for v in (Wq[:, 0], Wq[:, 1], ux * Wq[:, 0] + uy * Wq[:, 1],
                                                             jd[:, 0] * Wq[:, 0] + jd[:, 1] * Wq[:, 1])])
        prior = 1.0 / cfg.rate_prior_sigma**2
        N[:, 3, 3] += prior
        B[:, 3] += prior * rate
        det = np.linalg.det(N[:, :3, :3])
        scale = np.prod(np.diagonal(N[:, :3, :3], axis1=1, axis2=2), axis=1)
        ok = det > 1e-9 * np.maximum(scale, 1e-300)
        e = np.full(t, np.nan)
        sig = np.full(t, np.nan)
        if ok.any():
            Ninv = np.linalg.inv(N[ok])
            e[ok] = np.einsum("nj,nj->n", Ninv[:, 2], B[ok])
            sig[ok] = np.sqrt(np.maximum(Ninv[:, 2, 2], 0.0))
        return e, sig, ok

    def _along(self, pos):
        """Per observation: the detection's along-track world coordinate relative to its track's mean, the
        sensor's along-track position relative to the track's mean (both along the robot heading), and the
        weight of the along-track coordinate (the inverse robot-frame x variance of the detection's own
        covariance; 0 beyond ``max_fit_azimuth_deg``)."""
        o, tr, t = self._obs, self._obs_track, self.n_tracks
        c, s = np.cos(o[:, 2]), np.sin(o[:, 2])
        a = o[:, 5] * c + o[:, 6] * s
        sx = o[:, 0] * c + o[:, 1] * s
        w = o[:, 7]
        sw = np.maximum(np.bincount(tr, w, t), 1e-300)
        a_rel = a - (np.bincount(tr, w * a, t) / sw)[tr]
        s_rel = sx - (np.bincount(tr, w * sx, t) / sw)[tr]
        return a_rel, s_rel, w

    def common_rate(self, pos=None) -> float:
        """The along-track slide of a track's world positions per metre of the sensor's along-track travel,
        common to the tracks: over the tracks with ``min_observations`` detections whose own rate has
        σ ≤ ``rate_sigma``, the information-weighted mean of those within 3σ of their median (a static point's rate
        is the dead reckoning's scale error; a pillar's near surface adds ``r·cos³β/h``); 0 with fewer than 3 such
        tracks."""
        if self.n_tracks == 0:
            return 0.0
        if pos is None:
            pos = np.linalg.solve(self._info, self._info_vec[..., None])[..., 0]
        return self._rate(*self._along(pos))

    def _rate(self, a: np.ndarray, s: np.ndarray, w: np.ndarray) -> float:
        """:meth:`common_rate` from :meth:`_along`'s per-observation arrays."""
        cfg = self.config
        t, tr = self.n_tracks, self._obs_track
        sxx = np.bincount(tr, w * s * s, t)
        sxy = np.bincount(tr, w * s * a, t)
        cnt = np.bincount(tr, (w > 0).astype(float), t)
        good = (cnt >= cfg.min_observations) & (sxx > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            good &= 1.0 / np.sqrt(np.where(good, sxx, 1.0)) <= cfg.rate_sigma
        if good.sum() < 3:
            return 0.0
        # the median is robust to the pillars' own slide but as noisy as one track; the tracks within 3σ of it
        # (most static points) pool their information
        slope = sxy[good] / sxx[good]
        median = float(np.median(slope))
        near = np.abs(slope - median) <= 3.0 / np.sqrt(sxx[good])
        return float(sxy[good][near].sum() / sxx[good][near].sum()) if near.any() else median

    def offsets(self, range_m, points_xy, cov_xy, pose_xyt, use=None) -> np.ndarray:
        """``(N,)`` offsets ``e`` (m along the ray; 0 = leave the detection) for this scan's detections:
        ``range_m (N,)``, robot-frame ``points_xy (N,2)`` / ``cov_xy (N,2,2)``, the dead-reckoning robot pose
        ``pose_xyt (3,)``; ``use (N,) bool`` (default all) selects the detections that update the tracks (e.g. the
        ones matching uses). The offsets come from the tracks *before* this scan's detections join them."""
        r = np.asarray(range_m, dtype=float).reshape(-1)
        pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        cov = np.asarray(cov_xy, dtype=float).reshape(-1, 2, 2)
        pose = np.asarray(pose_xyt, dtype=float).reshape(-1)
        use = np.ones(len(r), dtype=bool) if use is None else np.asarray(use, dtype=bool).reshape(-1)
        if not (len(pts) == len(cov) == len(r) == len(use)) or pose.shape != (3,):
            raise InputError(f"ray offset filter: {len(r)} ranges need as many points, 2x2 covariances and use "
                             f"flags (got {len(pts)}, {len(cov)}, {len(use)}) and one 3-number pose (got {pose.size})")
        if not (np.isfinite(r).all() and np.isfinite(pts).all() and np.isfinite(cov).all() and np.isfinite(pose).all()):
            raise InputError("ray offset filter: ranges, points, covariances and pose must be finite")
        cfg = self.config
        out = np.zeros(len(r))
        if not cfg.enabled:
            return out
        self._scan += 1
        live = self._scan - self._seen <= cfg.max_age
        if not live.all():
            new_id = np.cumsum(live) - 1
            keep = live[self._obs_track]
            self._obs, self._obs_track = self._obs[keep], new_id[self._obs_track[keep]]
            self._info, self._info_vec, self._seen = self._info[live], self._info_vec[live], self._seen[live]
        idx = np.flatnonzero(use & (r > 0))
        if not len(idx):
            return out
        R = se2.rotation(float(pose[2]))
        world = pts[idx] @ R.T + pose[:2]
        cov_w = R @ cov[idx] @ R.T
        track = np.full(len(idx), -1)
        if self.n_tracks:
            pos = np.linalg.solve(self._info, self._info_vec[..., None])[..., 0]  # (T,2)
            c = cov_w[:, None] + cfg.gate_m**2 * np.eye(2)  # (n,1,2,2)
            d = world[:, None, :] - pos[None, :, :]
            a, b, dd = c[..., 0, 0], c[..., 0, 1], c[..., 1, 1]
            m2 = (dd * d[..., 0] ** 2 - 2 * b * d[..., 0] * d[..., 1] + a * d[..., 1] ** 2) / (a * dd - b * b)
            best = np.argmin(m2, axis=1)
            hit = m2[np.arange(len(idx)), best] < cfg.gate_sigmas**2
            track[hit] = best[hit]
            e, _, applicable = self.track_offsets()
            corr = hit & applicable[np.maximum(track, 0)]
            out[idx[corr]] = e[track[corr]]
        # new tracks for the unassociated detections (one each), then every detection joins its track
        new = np.flatnonzero(track < 0)
        if len(new):
            track[new] = self.n_tracks + np.arange(len(new))
            self._info = np.concatenate([self._info, np.zeros((len(new), 2, 2))])
            self._info_vec = np.concatenate([self._info_vec, np.zeros((len(new), 2))])
            self._seen = np.concatenate([self._seen, np.zeros(len(new), dtype=int)])
        W = np.linalg.inv(cov_w + cfg.gate_m**2 * np.eye(2))
        np.add.at(self._info, track, W)
        np.add.at(self._info_vec, track, np.einsum("nij,nj->ni", W, world))
        sensor = R @ self._mount[:2] + pose[:2]
        y = pts[idx, 1] - self._mount[1]  # lateral coordinate from the sensor (robot frame)
        # the along-track weight (common slide rate): from the detection's own covariance, robot-frame x variance
        w_al = np.where(np.abs(se2.wrap(np.arctan2(y, pts[idx, 0] - self._mount[0]) - self._mount[2]))
                        <= np.radians(cfg.max_fit_azimuth_deg), 1.0 / cov[idx, 0, 0], 0.0)
        rows = np.column_stack([np.broadcast_to(sensor, (len(idx), 2)), np.full(len(idx), pose[2]), y, r[idx],
                                world, w_al])
        self._obs = np.concatenate([self._obs, rows])
        self._obs_track = np.concatenate([self._obs_track, track])
        self._seen[track] = self._scan
        return out
