"""Lake-shore scene for a K2Pi-like 24 GHz FMCW scanning radar on a boat (seed paper 001), at signal level.

Per azimuth the beat signal of every scatterer in the beam is synthesised (seed eq. 1: a sum of cosines at
``F_b = 2 ΔF F_m R / c`` (eq. 2) with the two-way antenna gain, ``sqrt(σ)/R²`` amplitude and the carrier phase
``4π R/λ`` plus a random phase per scatterer), thermal noise is added, and a Hann-windowed FFT gives the power
spectrum, written as dB counts. Speckle arises by itself from the many vegetation scatterers per resolution cell
(their phases change with every sub-wavelength move and with wind). All azimuths of a rotation are computed at
once (one sparse product and one batched FFT).

Scene: an irregular shore line, vegetation as diffuse clutter behind it, rocks, two jetties and moored boats.
The boat follows the shore at ~1.2 m/s with yaw oscillations, so every rotation is distorted by motion.
Proprioception: an odometer (longitudinal speed, scale error and noise; side-slip is not seen) and a gyrometer
(bias and noise), dead-reckoned into ``odometry.tum``; GPS at 1 Hz with noise, one long dropout (the paper's
mark A) and random short ones. Everything written is labelled simulated with the seed.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft
import scipy.sparse as sp
from scipy.spatial import cKDTree

from fgslam import se2
from fgslam.errors import InputError
from fgslam.io.polarlog import GpsFixes, PolarScan, PolarSensor, write_polar_log
from fgslam.types import Trajectory

__all__ = ["LakeConfig", "LakeScene", "LakeRun", "build_scene", "simulate_lake", "write_lake_log",
           "add_arguments", "run", "KIND_NAMES"]

C_LIGHT = 299_792_458.0
KIND_NAMES = ("shore", "vegetation", "rock", "jetty", "boat")


@dataclass(frozen=True)
class LakeConfig:
    """Scene, trajectory, radar and sensor-noise parameters (defaults: K2Pi Table I and a 1.2 km run)."""

    seed: int = 7
    rotations: int = 1000
    # lake and path
    lake_a: float = 800.0  # semi-axes of the lake (m)
    lake_b: float = 460.0
    shore_offset: float = 42.0  # mean distance boat -> shore (m)
    speed: float = 1.2  # m/s
    yaw_amplitude_deg: float = 7.0
    yaw_period_s: float = 23.0
    current_xy: tuple[float, float] = (0.02, -0.015)  # water current (m/s, world), unseen by the odometer
    # radar (K2Pi Table I)
    carrier_hz: float = 24.0e9
    sweep_hz: float = 1000.0  # F_m, sawtooth repetition
    samples: int = 256  # beat samples per sweep
    azimuths: int = 360
    min_range: float = 3.0
    max_range: float = 100.0
    range_resolution: float = 1.0  # c / (2 ΔF)
    beam_width_deg: float = 4.0
    rotation_hz: float = 1.0
    noise_sigma: float = 1.0
    gain_constant: float = 4800.0  # amplitude of a 1 m² target at 1 m, noise sigma 1 (SNR 10 dB at 100 m)
    # proprioception
    odo_rate_hz: float = 10.0
    odo_scale_error: float = 0.015
    odo_speed_sigma: float = 0.02  # m/s per sample
    gyro_bias_deg_s: float = 0.03
    gyro_sigma_deg_s: float = 0.05
    # GPS
    gps_sigma: float = 0.5
    gps_dropout: tuple[float, float] = (0.55, 0.65)  # fraction of the run without GPS (mark A)
    gps_random_dropout: float = 0.03

    def __post_init__(self) -> None:
        if self.rotations < 2:
            raise InputError(f"rotations must be >= 2, got {self.rotations}")
        if not (0 < self.min_range < self.max_range):
            raise InputError(f"need 0 < min_range < max_range, got {self.min_range}, {self.max_range}")
        bins_needed = (self.max_range + 8.0) / self.range_resolution
        if bins_needed >= self.samples // 2:
            raise InputError(f"{self.samples} samples cannot hold {self.max_range} m at {self.range_resolution} m")

    @property
    def sweep_bandwidth_hz(self) -> float:
        return C_LIGHT / (2.0 * self.range_resolution)

    @property
    def range_bins(self) -> int:
        return int(round((self.max_range - self.min_range) / self.range_resolution))

    def sensor(self) -> PolarSensor:
        return PolarSensor(
            model="K2Pi-like FMCW (simulated)",
            azimuths=self.azimuths,
            range_bins=self.range_bins,
            range_resolution=self.range_resolution,
            min_range=self.min_range,
            rotation_hz=self.rotation_hz,
            beam_width_deg=self.beam_width_deg,
            encoder_counts=self.azimuths * 16,
            mount_xyt=(0.0, 0.0, 0.0),
            azimuth_sign=1,
            power_db_per_count=0.5,
        )


@dataclass(frozen=True)
class LakeScene:
    """Point scatterers ``points_xy (N,2)`` with ``rcs (N,)`` m², ``phase0 (N,)``, ``kind (N,)`` (index into
    ``KIND_NAMES``), the true ``shoreline_xy (M,2)`` (closed polyline) and the boat path ``path_xy (K,2)``."""

    points_xy: np.ndarray
    rcs: np.ndarray
    phase0: np.ndarray
    kind: np.ndarray
    shoreline_xy: np.ndarray
    path_xy: np.ndarray


def _shore_radius(phi: np.ndarray, cfg: LakeConfig, harm: np.ndarray, rough: np.ndarray) -> np.ndarray:
    base = cfg.lake_a * cfg.lake_b / np.sqrt((cfg.lake_b * np.cos(phi)) ** 2 + (cfg.lake_a * np.sin(phi)) ** 2)
    k = np.arange(2, 2 + len(harm))
    smooth = 1.0 + np.sum(harm[:, 0, None] * np.cos(k[:, None] * phi + harm[:, 1, None]), axis=0)
    kr = np.arange(12, 12 + len(rough))
    fine = np.sum(rough[:, 0, None] * np.cos(kr[:, None] * phi + rough[:, 1, None]), axis=0)
    return base * smooth + fine


def build_scene(cfg: LakeConfig) -> LakeScene:
    """The lake (deterministic for ``cfg.seed``)."""
    rng = np.random.default_rng(cfg.seed)
    harm = np.column_stack([rng.uniform(0.01, 0.05, 5) / np.arange(1, 6), rng.uniform(0, 2 * np.pi, 5)])
    rough = np.column_stack([rng.uniform(1.0, 4.0, 30) * 12.0 / np.arange(12, 42), rng.uniform(0, 2 * np.pi, 30)])
    phi = np.linspace(0.0, 2 * np.pi, 40000, endpoint=False)
    r = _shore_radius(phi, cfg, harm, rough)
    shore = np.column_stack([r * np.cos(phi), r * np.sin(phi)])
    # boat path: the low-frequency shore pulled inwards (no fine roughness, so the path stays smooth)
    r_smooth = _shore_radius(phi, cfg, harm, np.zeros((0, 2)))
    offset = cfg.shore_offset * (1.0 + 0.25 * np.sin(3 * phi + harm[0, 1]))
    rp = r_smooth - offset
    path = np.column_stack([rp * np.cos(phi), rp * np.sin(phi)])

    seg = np.diff(np.vstack([shore, shore[:1]]), axis=0)
    seglen = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(seglen)])
    outward = np.column_stack([seg[:, 1], -seg[:, 0]]) / seglen[:, None]  # counter-clockwise curve: right = out

    def along(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.mod(s, cum[-1])
        i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(shore) - 1)
        f = (s - cum[i]) / seglen[i]
        return shore[i] + f[:, None] * seg[i], outward[i]

    pts, rcs, kind = [], [], []
    # shore bank: a scatterer every 0.5 m, log-normal RCS
    s = np.arange(0.0, cum[-1], 0.5)
    s = s + rng.uniform(-0.2, 0.2, len(s))
    p, n = along(s)
    pts.append(p + n * rng.normal(0.0, 0.3, (len(s), 1)))
    rcs.append(rng.lognormal(np.log(0.8), 0.8, len(s)))
    kind.append(np.zeros(len(s), int))
    # vegetation: diffuse clutter in a 25 m band behind the bank, patchy (some stretches are bare)
    nveg = int(cum[-1] * 25.0 * 0.3)
    sv = rng.uniform(0.0, cum[-1], nveg)
    patch = 0.5 + 0.5 * np.sin(sv / 90.0 + rng.uniform(0, 6.28)) * np.sin(sv / 37.0)
    keep = rng.uniform(size=nveg) < np.clip(patch + 0.3, 0.0, 1.0)
    sv = sv[keep]
    p, n = along(sv)
    depth = rng.exponential(9.0, len(sv)).clip(0.5, 25.0)
    pts.append(p + n * depth[:, None])
    rcs.append(rng.exponential(0.25, len(sv)))
    kind.append(np.ones(len(sv), int))
    # rocks in the water, 6-30 m off the bank: small clusters of strong scatterers
    nrocks = max(8, int(cum[-1] / 120.0))
    sr = rng.uniform(0.0, cum[-1], nrocks)
    p, n = along(sr)
    centre = p - n * rng.uniform(6.0, 30.0, (nrocks, 1))
    for c in centre:
        k = rng.integers(2, 6)
        pts.append(c + rng.normal(0.0, 0.6, (k, 2)))
        rcs.append(rng.uniform(3.0, 15.0, k))
        kind.append(np.full(k, 2))
    # two jetties: piles every 2 m, 35 m into the water, with boats moored alongside
    for sj in rng.uniform(0.0, cum[-1], 2):
        p, n = along(np.array([sj]))
        tang = np.array([-n[0, 1], n[0, 0]])
        d = np.arange(0.0, 35.0, 2.0)
        for side in (-1.0, 1.0):
            pts.append(p[0] - np.outer(d, n[0]) + side * 1.0 * tang)
            rcs.append(np.full(len(d), 8.0))
            kind.append(np.full(len(d), 3))
        for db in (12.0, 24.0):
            hull_centre = p[0] - db * n[0] + 4.0 * tang
            u = np.linspace(-3.0, 3.0, 7)
            hull = hull_centre + np.outer(u, n[0]) + rng.normal(0.0, 0.2, (7, 2))
            pts.append(hull)
            rcs.append(rng.uniform(10.0, 40.0, 7))
            kind.append(np.full(7, 4))
    points = np.vstack(pts)
    rcs_all = np.concatenate(rcs)
    kinds = np.concatenate(kind)
    return LakeScene(points, rcs_all, rng.uniform(0, 2 * np.pi, len(points)), kinds, shore, path)


@dataclass(frozen=True)
class _Motion:
    stamps: np.ndarray  # fine time grid (s)
    poses_xyt: np.ndarray  # true poses on it

    def at(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        x = np.interp(t, self.stamps, self.poses_xyt[:, 0])
        y = np.interp(t, self.stamps, self.poses_xyt[:, 1])
        th = np.interp(t, self.stamps, np.unwrap(self.poses_xyt[:, 2]))
        return np.stack([x, y, se2.wrap(th)], axis=-1)


def _true_motion(cfg: LakeConfig, scene: LakeScene, duration: float, rng: np.random.Generator) -> _Motion:
    dt = 0.02
    t = np.arange(0.0, duration + 2.0, dt)
    path = scene.path_xy
    seg = np.diff(np.vstack([path, path[:1]]), axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    speed = cfg.speed * (1.0 + 0.12 * np.sin(2 * np.pi * t / 97.0 + rng.uniform(0, 6.28)))
    s = np.cumsum(speed) * dt + rng.uniform(0, 0.1) * cum[-1]
    s = np.mod(s, cum[-1])
    px = np.interp(s, cum, np.append(path[:, 0], path[0, 0]))
    py = np.interp(s, cum, np.append(path[:, 1], path[0, 1]))
    # lateral wander and the current (neither seen by the odometer)
    tangent = np.gradient(np.column_stack([px, py]), axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    wander = 3.0 * np.sin(2 * np.pi * t / 71.0 + rng.uniform(0, 6.28))
    drift = np.cumsum(np.broadcast_to(np.asarray(cfg.current_xy), (len(t), 2)), axis=0) * dt
    drift -= drift[0]
    # keep the drift bounded (the helmsman corrects it): slow mean reversion every ~200 s
    drift *= (1.0 / (1.0 + t / 200.0))[:, None]
    pos = np.column_stack([px, py]) + normal * wander[:, None] + drift
    course = np.unwrap(np.arctan2(np.gradient(pos[:, 1]), np.gradient(pos[:, 0])))
    yaw = course + np.deg2rad(cfg.yaw_amplitude_deg) * np.sin(2 * np.pi * t / cfg.yaw_period_s + rng.uniform(0, 6.28))
    return _Motion(t, np.column_stack([pos, se2.wrap(yaw)]))


@dataclass(frozen=True)
class LakeRun:
    """Everything a simulated run produced (scans are yielded lazily by :meth:`scans`)."""

    config: LakeConfig
    scene: LakeScene
    sensor: PolarSensor
    scan_end_stamps: np.ndarray  # (K,) s
    groundtruth: Trajectory  # poses at scan end times
    odometry: Trajectory
    gyro: tuple[np.ndarray, np.ndarray]
    gps: GpsFixes
    motion: _Motion

    def scans(self):
        """Yield ``PolarScan`` for every rotation (signal-level synthesis, deterministic for the seed)."""
        synth = _RadarSynth(self.config, self.scene)
        rng = np.random.default_rng(self.config.seed + 1)
        for k, t_end in enumerate(self.scan_end_stamps):
            yield synth.rotation(self.motion, t_end, rng)


class _RadarSynth:
    """Signal-level radar: beat signals of all azimuths of one rotation, then a batched FFT."""

    def __init__(self, cfg: LakeConfig, scene: LakeScene):
        self.cfg = cfg
        self.scene = scene
        self.tree = cKDTree(scene.points_xy)
        self.amp = np.sqrt(scene.rcs)
        self.jitter = scene.kind == 1  # vegetation moves in the wind: random phase every look
        self.lam = C_LIGHT / cfg.carrier_hz
        self.n = np.arange(cfg.samples, dtype=np.float32) / cfg.samples
        self.window = np.hanning(cfg.samples).astype(np.float32)
        # FFT bin m holds the beat range (R - r_off); r_off puts bin centres at min_range + (i + 0.5) res
        self.first_bin = int(math.ceil(cfg.min_range / cfg.range_resolution)) + 1
        self.r_off = cfg.min_range + 0.5 * cfg.range_resolution - self.first_bin * cfg.range_resolution
        self.bw = np.deg2rad(cfg.beam_width_deg)
        self.cutoff = 1.25 * self.bw
        noise_db = 10 * np.log10(cfg.noise_sigma**2 * np.sum(self.window**2))
        self.db_ref = noise_db - 15.0  # the noise floor sits near count 30

    def rotation(self, motion: _Motion, t_end: float, rng: np.random.Generator) -> PolarScan:
        cfg = self.cfg
        A = cfg.azimuths
        period = 1.0 / cfg.rotation_hz
        t_rows = t_end - (A - 1 - np.arange(A)) * period / A
        poses = se2.compose(motion.at(t_rows), np.asarray(cfg.sensor().mount_xyt))
        az = 2 * np.pi * np.arange(A) / A
        beam_dir = poses[:, 2] + az  # world direction of every row's antenna
        mid = poses[A // 2, :2]
        cand = np.asarray(self.tree.query_ball_point(mid, cfg.max_range + 4.0), dtype=np.int64)
        signal = rng.normal(0.0, cfg.noise_sigma, (A, cfg.samples)).astype(np.float32)
        if len(cand):
            d = self.scene.points_xy[cand] - mid
            bearing = np.arctan2(d[:, 1], d[:, 0])
            # rows whose antenna may see each candidate (exact test below)
            centre_row = np.round((bearing - poses[A // 2, 2]) / (2 * np.pi / A)).astype(np.int64)
            m = int(math.ceil(self.cutoff / (2 * np.pi / A))) + 3
            rows = np.mod(centre_row[:, None] + np.arange(-m, m + 1)[None, :], A).ravel()
            sc = np.repeat(cand, 2 * m + 1)
            rel = self.scene.points_xy[sc] - poses[rows, :2]
            rng_m = np.hypot(rel[:, 0], rel[:, 1])
            off = se2.wrap(np.arctan2(rel[:, 1], rel[:, 0]) - beam_dir[rows])
            ok = (np.abs(off) <= self.cutoff) & (rng_m > cfg.min_range + 0.5) & (rng_m < cfg.max_range + 4.0)
            rows, sc, rng_m, off = rows[ok], sc[ok], rng_m[ok], off[ok]
            gain = np.exp(-4.0 * np.log(2.0) * (off / self.bw) ** 2)  # one-way power pattern, Gaussian main lobe
            amp = cfg.gain_constant * self.amp[sc] * gain / rng_m**2
            phase = 4 * np.pi * rng_m / self.lam + self.scene.phase0[sc]
            phase = np.where(self.jitter[sc], phase + rng.uniform(0, 2 * np.pi, len(sc)), phase)
            omega = (2 * np.pi * (rng_m - self.r_off) / cfg.range_resolution).astype(np.float32)
            beat = np.cos(omega[:, None] * self.n[None, :] + np.mod(phase, 2 * np.pi).astype(np.float32)[:, None])
            mix = sp.csr_matrix((amp.astype(np.float32), (rows, np.arange(len(rows)))), shape=(A, len(rows)))
            signal += mix @ beat
        spec = sfft.rfft(signal * self.window[None, :], axis=1)
        spec = spec[:, self.first_bin : self.first_bin + cfg.range_bins]
        power_db = 10.0 * np.log10(spec.real**2 + spec.imag**2 + 1e-12)
        counts = np.clip(np.round((power_db - self.db_ref) / 0.5), 0, 255).astype(np.uint8)
        stamps_us = np.round(t_rows * 1e6).astype(np.int64)
        encoder = (np.arange(A) * 16).astype(np.uint16)
        return PolarScan(stamps_us, encoder, np.ones(A, bool), counts)


def simulate_lake(cfg: LakeConfig | None = None) -> LakeRun:
    """Scene, trajectory and proprioceptive/GPS measurements of a run (radar scans via ``LakeRun.scans()``)."""
    cfg = cfg or LakeConfig()
    rng = np.random.default_rng(cfg.seed + 2)
    scene = build_scene(cfg)
    period = 1.0 / cfg.rotation_hz
    t0 = 1000.0  # seconds; keeps every timestamp positive
    ends = t0 + period * (np.arange(cfg.rotations) + 1)
    duration = ends[-1] - t0 + 1.0
    motion = _true_motion(cfg, scene, duration, rng)
    motion = _Motion(motion.stamps + t0 - 0.5, motion.poses_xyt)
    gt = Trajectory(ends, motion.at(ends))

    # odometer + gyro, dead-reckoned from the start pose (the odometry frame starts at the identity)
    dt = 1.0 / cfg.odo_rate_hz
    t_odo = np.arange(ends[0] - period - 0.5, ends[-1] + 0.5 + dt, dt)
    true = motion.at(t_odo)
    vel_world = np.gradient(true[:, :2], t_odo, axis=0)
    c, s = np.cos(true[:, 2]), np.sin(true[:, 2])
    v_body_x = c * vel_world[:, 0] + s * vel_world[:, 1]
    yaw_rate = np.gradient(np.unwrap(true[:, 2]), t_odo)
    v_meas = (1.0 + cfg.odo_scale_error) * v_body_x + rng.normal(0.0, cfg.odo_speed_sigma, len(t_odo))
    bias = np.deg2rad(cfg.gyro_bias_deg_s) * rng.choice([-1.0, 1.0])
    w_meas = yaw_rate + bias + rng.normal(0.0, np.deg2rad(cfg.gyro_sigma_deg_s), len(t_odo))
    th = np.concatenate([[0.0], np.cumsum(0.5 * (w_meas[1:] + w_meas[:-1]) * np.diff(t_odo))])
    thm = 0.5 * (th[1:] + th[:-1])
    vm = 0.5 * (v_meas[1:] + v_meas[:-1])
    step = np.diff(t_odo)
    x = np.concatenate([[0.0], np.cumsum(vm * np.cos(thm) * step)])
    y = np.concatenate([[0.0], np.cumsum(vm * np.sin(thm) * step)])
    odom = Trajectory(t_odo, np.column_stack([x, y, se2.wrap(th)]))

    # GPS at 1 Hz: noise, one long dropout (mark A), random short dropouts
    t_gps = np.arange(np.ceil(ends[0] - period), ends[-1] + 1e-9, 1.0)
    pos = motion.at(t_gps)[:, :2] + rng.normal(0.0, cfg.gps_sigma, (len(t_gps), 2))
    frac = (t_gps - t_gps[0]) / max(t_gps[-1] - t_gps[0], 1e-9)
    valid = ~((frac >= cfg.gps_dropout[0]) & (frac < cfg.gps_dropout[1]))
    valid &= rng.uniform(size=len(t_gps)) >= cfg.gps_random_dropout
    pos[~valid] = np.nan
    gps = GpsFixes(t_gps, pos, valid)
    return LakeRun(cfg, scene, cfg.sensor(), ends, gt, odom, (t_odo, w_meas), gps, motion)


def write_lake_log(out_dir, cfg: LakeConfig | None = None, progress: bool = False):
    """Simulate and write a ``fgslam-polar-log/1`` directory (plus ``scene.csv`` and ``shoreline.csv`` labels).

    Returns the :class:`LakeRun`.
    """
    from pathlib import Path

    from tqdm import tqdm

    cfg = cfg or LakeConfig()
    run_ = simulate_lake(cfg)
    out = Path(out_dir)
    scans = run_.scans()
    if progress:
        scans = tqdm(scans, total=cfg.rotations, desc="simulate lake", unit="rot")
    extra = {"simulated": {"scene": "lake", "seed": int(cfg.seed), "rotations": int(cfg.rotations),
                           "note": "signal-level K2Pi-like FMCW simulation (fgslam frontends.sim.lake)"}}
    write_polar_log(out, run_.sensor, scans, odometry=run_.odometry, gyro=run_.gyro, gps=run_.gps,
                    groundtruth=run_.groundtruth, extra_meta=extra)
    sc = run_.scene
    with (out / "scene.csv").open("w", encoding="utf-8") as fh:
        fh.write("x,y,kind,rcs\n")
        for (px, py), k, r in zip(sc.points_xy, sc.kind, sc.rcs):
            fh.write(f"{px:.3f},{py:.3f},{KIND_NAMES[k]},{r:.4f}\n")
    np.savetxt(out / "shoreline.csv", sc.shoreline_xy[::4], fmt="%.3f", delimiter=",", header="x,y", comments="")
    return run_


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="output log directory")
    p.add_argument("--seed", type=int, default=LakeConfig.seed)
    p.add_argument("--rotations", type=int, default=LakeConfig.rotations, help="radar rotations (1 per second)")
    p.add_argument("--force", action="store_true", help="overwrite an existing log directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from fgslam.outputs import prepare_output_dir

    out = prepare_output_dir(args.out, force=args.force)
    cfg = LakeConfig(seed=args.seed, rotations=args.rotations)
    r = write_lake_log(out, cfg, progress=not args.quiet)
    gt = r.groundtruth.poses_xyt
    length = float(np.sum(np.hypot(*np.diff(gt[:, :2], axis=0).T)))
    print(f"simulated lake (seed {cfg.seed}): {cfg.rotations} rotations, {length:.0f} m -> {getattr(args, 'out_final', out)}")
    return 0
