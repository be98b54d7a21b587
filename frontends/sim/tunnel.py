"""Simulated MMW radar in a road tunnel (seed paper 000): a side-looking ARS408-21 on a robot riding a straight rail.

World frame: the rail runs along +x through the origin; the radar looks to the left (+y) across the tunnel; the near
wall is just behind the robot (not visible), the far wall is the line ``y = scene.width``. Every part of the model
is a documented, configurable piece of :class:`TunnelSimConfig`:

* **Sensor** (:class:`frontends.sensor.RadarSensorModel`, ARS408-21 short range): FoV ±60°, 70 m within ±45° and
  20 m beyond, range σ 0.10 m, azimuth σ 0.1°/1°/5° at 0°/45°/60°; detection probability a logistic function of the
  SNR ``rcs_dB − 40·log10(r / 10 m) + snr_at_10m_db`` with a Swerling-like RCS fluctuation per look; Doppler per
  detection from the sensor velocity (``v_r = −(v_x cos a + v_y sin a)``, negative = approaching); 17 Hz; every row of
  a scan carries the scan time.
* **Scene**: far-wall fixtures (lamps, brackets) seen over ±``fixture_half_angle_deg``; the far wall's own specular
  return at the foot of the perpendicular, only near normal incidence; pillars (cylinders: the return comes from the
  surface point nearest the radar, isotropic); cars as dihedral groups (body–ground corners along the side facing the
  rail, seen over ±``car_half_angle_deg`` ≥ 100° in total; single/double/triple bounces add a small stable range
  offset, eqs. 1–3); small isotropic debris (oil pans, low RCS). Cars and pillars occlude what is behind them.
* **False detections** (labelled, never used by the pipeline): their number is ``false_share / (1 − false_share)``
  times the realised true detections, split into
  multipath ghosts of cars/pillars (``n = 3, 5, 7`` body–ground bounces, eq. 4: range ``+ 0.5·(n−1)·R3`` along the
  same azimuth, with ``R3`` drawn per scan and object), wall-mirror images (scatterers mirrored in the far wall, with
  wall roughness in range) and clutter (uniform in azimuth and range up to ``clutter_max_range``).
* **Motion**: trapezoidal speed profile with stops; ``straight`` drives 0 → L, ``shuttle`` 0 → 0.6 L → 0.3 L → L
  (revisits, driving backwards on the rail with the same heading); lateral sway that is a function of the position
  on the rail (rail bends repeat on revisits) plus vibration; yaw jitter at the tenth-of-a-degree level.
* **Odometry**: a rail encoder measuring the along-track increments with a scale error (a bias: it accumulates)
  and noise ∝ √step; its dead-reckoned poses lie on the rail line (it knows nothing about sway or yaw).

Deterministic for a seed (independent ``SeedSequence`` streams per part). Fully vectorised over scans × scatterers.
"""

from __future__ import annotations

import argparse
import enum
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

from fgslam import se2
from fgslam.config import save_yaml
from fgslam.errors import ConfigError
from fgslam.io.radarlog import RadarLog, default_sensor_meta, write_radar_log
from fgslam.outputs import prepare_output_dir
from fgslam.types import Rail, Trajectory
from frontends.sensor import RadarSensorModel

__all__ = [
    "Variant",
    "DetectionClass",
    "ScattererKind",
    "TunnelSceneConfig",
    "TunnelMotionConfig",
    "EncoderConfig",
    "RadarDetectionConfig",
    "FalseDetectionConfig",
    "TunnelSimConfig",
    "TunnelScene",
    "TunnelLabels",
    "TunnelSimulation",
    "build_scene",
    "simulate_motion",
    "simulate_tunnel",
    "write_tunnel_simulation",
    "read_labels",
    "default_config",
    "add_arguments",
    "run",
]


class Variant(enum.Enum):
    STRAIGHT = "straight"
    SHUTTLE = "shuttle"


class DetectionClass(enum.Enum):
    """True class of a simulated detection (``labels.csv``)."""

    TRUE = "true"
    MULTIPATH = "multipath"
    MIRROR = "mirror"
    CLUTTER = "clutter"


class ScattererKind(enum.Enum):
    WALL = "wall"  # the far wall's specular return (a line feature, id 0)
    FIXTURE = "fixture"
    PILLAR = "pillar"
    CAR = "car"
    DEBRIS = "debris"


_KIND_CODE = {k: i for i, k in enumerate(ScattererKind)}


@dataclass(frozen=True)
class TunnelSceneConfig:
    """Tunnel geometry. Lengths in metres along x (the rail), ``width`` = distance rail → far wall."""

    length: float = 50.0
    width: float = 9.0
    margin: float = 25.0
    fixture_spacing: float = 2.5
    fixture_jitter: float = 0.5
    fixture_half_angle_deg: float = 50.0
    fixture_rcs_db: float = 3.0
    pillar_spacing: float = 14.0
    pillar_y: float = 6.8
    pillar_radius: float = 0.35
    pillar_rcs_db: float = 10.0
    n_cars: int = 3
    car_y: float = 4.5
    car_length: float = 4.5
    car_width: float = 1.8
    car_scatterers: int = 6
    car_half_angle_deg: float = 60.0
    car_rcs_db: float = 8.0
    car_bounce_extent: float = 0.15  # max extra range of double/triple bounces (eqs. 2-3), m
    n_debris: int = 10
    debris_rcs_db: float = -6.0
    wall_rcs_db: float = 12.0
    wall_specular_half_angle_deg: float = 4.0

    def __post_init__(self) -> None:
        if not (self.length > 0 and self.width > 1 and self.margin >= 0):
            raise ConfigError(f"scene: length > 0, width > 1 and margin >= 0 required (got {self.length}, {self.width})")
        if not 0 < self.car_y - self.car_width / 2 and self.car_y + self.car_width / 2 < self.width:
            raise ConfigError("scene: cars must lie between the rail and the far wall")
        if self.n_cars < 0 or self.n_debris < 0 or self.car_scatterers < 1:
            raise ConfigError("scene: n_cars, n_debris >= 0 and car_scatterers >= 1 required")


@dataclass(frozen=True)
class TunnelMotionConfig:
    """Robot motion on the rail."""

    variant: Variant = Variant.STRAIGHT
    cruise_speed: float = 0.5  # m/s
    acceleration: float = 0.4  # m/s^2
    n_stops: int = 3
    stop_duration_s: float = 3.0
    sway_amplitude: float = 0.03  # m, rail bends (function of position)
    sway_wavelength: float = 9.0  # m
    vibration_sigma: float = 0.004  # m, AR(1) in time
    yaw_amplitude: float = 0.004  # rad, function of position
    yaw_vibration_sigma: float = 0.001  # rad, AR(1) in time

    def __post_init__(self) -> None:
        if not isinstance(self.variant, Variant):
            object.__setattr__(self, "variant", Variant(self.variant))
        if not (self.cruise_speed > 0 and self.acceleration > 0 and self.stop_duration_s >= 0 and self.n_stops >= 0):
            raise ConfigError("motion: cruise_speed, acceleration > 0 and stop_duration_s, n_stops >= 0 required")


@dataclass(frozen=True)
class EncoderConfig:
    """Rail encoder: ``ds_meas = (1 + scale_error)·ds + N(0, sigma_per_sqrt_m²·|ds|)``."""

    scale_error: float = 0.015
    sigma_per_sqrt_m: float = 0.003


@dataclass(frozen=True)
class RadarDetectionConfig:
    """Detection probability, fluctuation and Doppler noise."""

    snr_at_10m_db: float = 16.0  # SNR of a 0 dBsm target at 10 m
    threshold_db: float = 10.0  # logistic detection threshold (Pd = 0.5)
    threshold_width_db: float = 1.5
    rcs_fluctuation_db: float = 3.0
    doppler_sigma: float = 0.05  # m/s
    max_pd: float = 0.95
    noise_scale: float = 1.0  # multiplies the range/azimuth noise of the sensor model (0 = exact geometry)


@dataclass(frozen=True)
class FalseDetectionConfig:
    """False detections: total share of all detections and its split (clutter takes the rest)."""

    false_share: float = 0.39
    multipath_fraction: float = 0.6
    mirror_fraction: float = 0.15
    r3_min: float = 0.3  # m, body-ground bounce length R3 (drawn per scan and object)
    r3_max: float = 1.5
    bounce_probs: tuple[float, float, float] = (0.6, 0.3, 0.1)  # n = 3, 5, 7
    mirror_roughness: float = 0.25  # m, range jitter of wall-mirror images
    clutter_max_range: float = 30.0

    def __post_init__(self) -> None:
        if not 0 <= self.false_share < 0.95:
            raise ConfigError(f"false_share must be in [0, 0.95), got {self.false_share}")
        if self.multipath_fraction < 0 or self.mirror_fraction < 0 or self.multipath_fraction + self.mirror_fraction > 1:
            raise ConfigError("multipath_fraction + mirror_fraction must be within [0, 1]")
        if not 0 < self.r3_min <= self.r3_max:
            raise ConfigError("0 < r3_min <= r3_max required")
        p = np.asarray(self.bounce_probs, dtype=float)
        if p.shape != (3,) or np.any(p < 0) or p.sum() <= 0:
            raise ConfigError("bounce_probs must be three non-negative numbers (n = 3, 5, 7)")
        object.__setattr__(self, "bounce_probs", tuple(float(v) for v in p / p.sum()))


@dataclass(frozen=True)
class TunnelSimConfig:
    """Everything the tunnel simulator needs; saved as ``sim_config.yaml`` next to the log."""

    seed: int = 0
    rate_hz: float = 17.0
    scene: TunnelSceneConfig = field(default_factory=TunnelSceneConfig)
    motion: TunnelMotionConfig = field(default_factory=TunnelMotionConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    detection: RadarDetectionConfig = field(default_factory=RadarDetectionConfig)
    false: FalseDetectionConfig = field(default_factory=FalseDetectionConfig)
    rail_lateral_sigma: float = 0.04  # written to meta.yaml's rail block
    rail_heading_sigma: float = 0.006

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ConfigError(f"rate_hz must be positive, got {self.rate_hz}")


# ---------------------------------------------------------------------- scene
@dataclass(frozen=True)
class TunnelScene:
    """True scatterers (id = row index): ``points_xy (J,2)``, ``kind (J,)`` codes of :class:`ScattererKind`
    (order of the enum), ``normal (J,)`` facing direction (rad, world), ``half_angle (J,)`` visibility half-angle
    (π = isotropic), ``rcs_db (J,)``, ``radius (J,)`` (pillars), ``object_id (J,)`` (car/pillar the point belongs to,
    −1 otherwise); ``cars_xyxy (C,4)`` car rectangles ``[x0, y0, x1, y1]``; the far wall is ``y = far_wall_y``.
    Row 0 is the far wall itself (its point is a placeholder: the specular return slides along the wall)."""

    points_xy: np.ndarray
    kind: np.ndarray
    normal: np.ndarray
    half_angle: np.ndarray
    rcs_db: np.ndarray
    radius: np.ndarray
    object_id: np.ndarray
    cars_xyxy: np.ndarray
    far_wall_y: float
    x_min: float
    x_max: float

    def kind_of(self, ids: np.ndarray) -> list[str]:
        kinds = list(ScattererKind)
        return [kinds[int(c)].value for c in np.asarray(self.kind)[np.asarray(ids)]]


def build_scene(cfg: TunnelSceneConfig, rng: np.random.Generator) -> TunnelScene:
    """Place the scatterers of one tunnel (deterministic for ``rng``)."""
    x0, x1 = -cfg.margin, cfg.length + cfg.margin
    W = cfg.width
    pts, kind, normal, half, rcs, radius, obj = [], [], [], [], [], [], []

    def add(p, k, n, h, r, rad=0.0, o=-1):
        p = np.atleast_2d(p)
        m = len(p)
        pts.append(p)
        kind.append(np.full(m, _KIND_CODE[k]))
        normal.append(np.broadcast_to(np.asarray(n, dtype=float), (m,)))
        half.append(np.broadcast_to(np.asarray(h, dtype=float), (m,)))
        rcs.append(np.broadcast_to(np.asarray(r, dtype=float), (m,)))
        radius.append(np.full(m, rad))
        obj.append(np.broadcast_to(np.asarray(o), (m,)))

    add([0.0, W], ScattererKind.WALL, -np.pi / 2, np.radians(cfg.wall_specular_half_angle_deg), cfg.wall_rcs_db)
    fx = np.arange(x0, x1, cfg.fixture_spacing)
    fx = fx + rng.uniform(-cfg.fixture_jitter, cfg.fixture_jitter, len(fx))
    fy = W - rng.uniform(0.05, 0.3, len(fx))
    add(np.column_stack([fx, fy]), ScattererKind.FIXTURE, -np.pi / 2, np.radians(cfg.fixture_half_angle_deg),
        cfg.fixture_rcs_db + rng.normal(0, 2.0, len(fx)))
    n_obj = 0
    px = np.arange(x0 + cfg.pillar_spacing / 2, x1, cfg.pillar_spacing) + rng.uniform(-1, 1)
    for x in px:
        add([x, cfg.pillar_y], ScattererKind.PILLAR, 0.0, np.pi, cfg.pillar_rcs_db, cfg.pillar_radius, n_obj)
        n_obj += 1
    cars = []
    if cfg.n_cars:
        # cars spread over the driven stretch, with random gaps, not overlapping pillars
        slots = np.linspace(0.1 * cfg.length, 0.9 * cfg.length, cfg.n_cars) + rng.uniform(-2, 2, cfg.n_cars)
        for cx in slots:
            cy = cfg.car_y + rng.uniform(-0.3, 0.3)
            xa, xb = cx - cfg.car_length / 2, cx + cfg.car_length / 2
            ya = cy - cfg.car_width / 2
            cars.append([xa, ya, xb, cy + cfg.car_width / 2])
            sx = np.linspace(xa + 0.2, xb - 0.2, cfg.car_scatterers) + rng.uniform(-0.1, 0.1, cfg.car_scatterers)
            add(np.column_stack([sx, np.full_like(sx, ya)]), ScattererKind.CAR, -np.pi / 2,
                np.radians(cfg.car_half_angle_deg), cfg.car_rcs_db + rng.normal(0, 2.0, len(sx)), 0.0, n_obj)
            n_obj += 1
    if cfg.n_debris:
        dx = rng.uniform(x0 + 2, x1 - 2, cfg.n_debris)
        dy = rng.uniform(1.5, W - 1.0, cfg.n_debris)
        add(np.column_stack([dx, dy]), ScattererKind.DEBRIS, 0.0, np.pi, cfg.debris_rcs_db)
    return TunnelScene(
        points_xy=np.vstack(pts).astype(float),
        kind=np.concatenate(kind).astype(np.int64),
        normal=np.concatenate(normal).astype(float),
        half_angle=np.concatenate(half).astype(float),
        rcs_db=np.concatenate(rcs).astype(float),
        radius=np.concatenate(radius).astype(float),
        object_id=np.concatenate(obj).astype(np.int64),
        cars_xyxy=np.asarray(cars, dtype=float).reshape(-1, 4),
        far_wall_y=float(W),
        x_min=float(x0),
        x_max=float(x1),
    )


# ---------------------------------------------------------------------- motion
def _along_track_profile(cfg: TunnelMotionConfig, length: float, dt: float, rng: np.random.Generator) -> np.ndarray:
    """Along-track position per scan: trapezoidal moves between waypoints, with stops at random places."""
    if cfg.variant is Variant.STRAIGHT:
        waypoints = [length]
    else:
        waypoints = [0.6 * length, 0.3 * length, length]
    legs = np.diff(np.concatenate([[0.0], waypoints]))
    total = float(np.sum(np.abs(legs)))
    # stops at random travelled distances (never at the very start or end)
    stop_at = np.sort(rng.uniform(0.1 * total, 0.9 * total, cfg.n_stops))
    v_max, a = cfg.cruise_speed, cfg.acceleration
    s, v, travelled = 0.0, 0.0, 0.0
    out = [0.0]
    hold = int(round(1.0 / dt))  # one second at rest before starting
    out += [0.0] * hold
    pending_stops = list(stop_at)
    for target in waypoints:
        while True:
            remaining = target - s
            direction = np.sign(remaining)
            dist = abs(remaining)
            next_stop = pending_stops[0] - travelled if pending_stops else np.inf
            brake_to = min(dist, next_stop)
            v_brake = np.sqrt(max(2 * a * max(brake_to, 0.0), 0.0))
            v = min(v + a * dt, v_max, v_brake)
            step = min(v * dt, dist)
            if step < 1e-4 and brake_to < 1e-3:
                v = 0.0
                if pending_stops and next_stop <= 1e-3:
                    pending_stops.pop(0)
                    out += [s] * int(round(cfg.stop_duration_s / dt))
                    continue
                break
            s += direction * step
            travelled += step
            out.append(s)
            if pending_stops and pending_stops[0] - travelled <= 1e-3 and v * dt < 0.02:
                continue
        out += [s] * int(round(1.0 / dt))  # pause at every waypoint (turning point)
    return np.asarray(out, dtype=float)


def _ar1(n: int, sigma: float, rho: float, rng: np.random.Generator) -> np.ndarray:
    """Stationary AR(1) noise with std ``sigma`` (vectorised with lfilter-free cumulative form)."""
    if n == 0 or sigma == 0:
        return np.zeros(n)
    from scipy.signal import lfilter

    e = rng.normal(0.0, sigma * np.sqrt(1 - rho**2), n)
    e[0] = rng.normal(0.0, sigma)
    return lfilter([1.0], [1.0, -rho], e)


def simulate_motion(cfg: TunnelSimConfig, rng: np.random.Generator) -> Trajectory:
    """Ground-truth robot poses, one per scan (``stamps`` = scan times from t = 0)."""
    m = cfg.motion
    dt = 1.0 / cfg.rate_hz
    s = _along_track_profile(m, cfg.scene.length, dt, rng)
    n = len(s)
    ph = rng.uniform(0, 2 * np.pi, 4)
    lam = m.sway_wavelength
    y = m.sway_amplitude * (0.7 * np.sin(2 * np.pi * s / lam + ph[0]) + 0.3 * np.sin(2 * np.pi * s / (0.37 * lam) + ph[1]))
    y = y + _ar1(n, m.vibration_sigma, 0.9, rng)
    th = m.yaw_amplitude * (0.7 * np.sin(2 * np.pi * s / (0.8 * lam) + ph[2]) + 0.3 * np.sin(2 * np.pi * s / (0.23 * lam) + ph[3]))
    th = th + _ar1(n, m.yaw_vibration_sigma, 0.9, rng)
    return Trajectory(np.arange(n) * dt, np.column_stack([s, y, th]))


def simulate_encoder(gt: Trajectory, cfg: EncoderConfig, rng: np.random.Generator) -> Trajectory:
    """Dead-reckoned rail-encoder poses ``(s_meas, 0, 0)``: scale bias plus noise ∝ √step."""
    ds = np.diff(gt.poses_xyt[:, 0])
    noise = rng.normal(0.0, 1.0, len(ds)) * cfg.sigma_per_sqrt_m * np.sqrt(np.abs(ds))
    meas = (1.0 + cfg.scale_error) * ds + noise
    s = np.concatenate([[gt.poses_xyt[0, 0]], gt.poses_xyt[0, 0] + np.cumsum(meas)])
    return Trajectory(gt.stamps, np.column_stack([s, np.zeros_like(s), np.zeros_like(s)]))


# ---------------------------------------------------------------------- detections
@dataclass(frozen=True)
class TunnelLabels:
    """Per detection row (same order as detections.csv): ``klass (M,)`` :class:`DetectionClass` values (str),
    ``scatterer (M,)`` true scatterer id (−1 for clutter), ``bounces (M,)`` (1–3 for true returns, n for multipath,
    2 for mirror images, 0 for clutter)."""

    klass: np.ndarray
    scatterer: np.ndarray
    bounces: np.ndarray

    @property
    def is_false(self) -> np.ndarray:
        return self.klass != DetectionClass.TRUE.value

    def false_share(self) -> float:
        return float(np.mean(self.is_false)) if len(self.klass) else 0.0


@dataclass(frozen=True)
class TunnelSimulation:
    log: RadarLog
    labels: TunnelLabels
    scene: TunnelScene
    config: TunnelSimConfig


def _occluded(sensor_xy: np.ndarray, target_xy: np.ndarray, target_obj: np.ndarray, scene: TunnelScene) -> np.ndarray:
    """``(K,J)`` mask: the segment sensor→target crosses a pillar disc or a car rectangle of another object."""
    K, J = target_xy.shape[:2]
    occ = np.zeros((K, J), dtype=bool)
    S = sensor_xy[:, None, :]
    D = target_xy - S  # (K,J,2)
    pillars = np.flatnonzero(scene.kind == _KIND_CODE[ScattererKind.PILLAR])
    for p in pillars:
        c = scene.points_xy[p]
        rad = scene.radius[p]
        # closest point of the segment to the disc centre
        dd = np.einsum("kjd,kjd->kj", D, D)
        u = np.clip(np.einsum("kjd,kjd->kj", c - S, D) / np.maximum(dd, 1e-12), 0.0, 0.98)
        close = S + u[..., None] * D
        hit = np.sum((close - c) ** 2, axis=-1) < rad**2
        occ |= hit & (target_obj != scene.object_id[p])[None, :]
    car_ids = np.unique(scene.object_id[scene.kind == _KIND_CODE[ScattererKind.CAR]])
    for rect, oid in zip(scene.cars_xyxy, car_ids):
        # slab test on the parameter interval (0, 0.98) of the segment
        with np.errstate(divide="ignore", invalid="ignore"):
            tx0 = (rect[0] - S[..., 0]) / D[..., 0]
            tx1 = (rect[2] - S[..., 0]) / D[..., 0]
            ty0 = (rect[1] - S[..., 1]) / D[..., 1]
            ty1 = (rect[3] - S[..., 1]) / D[..., 1]
        tmin = np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1))
        tmax = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
        hit = (tmax >= tmin) & (tmax > 0) & (tmin < 0.98)
        hit = np.nan_to_num(hit, nan=False).astype(bool)
        occ |= hit & (target_obj != oid)[None, :]
    return occ


def _pd(rcs_db: np.ndarray, r: np.ndarray, cfg: RadarDetectionConfig) -> np.ndarray:
    snr = rcs_db - 40.0 * np.log10(np.maximum(r, 0.2) / 10.0) + cfg.snr_at_10m_db
    return cfg.max_pd / (1.0 + np.exp(-(snr - cfg.threshold_db) / cfg.threshold_width_db))


def _radial_velocity(vel_sensor_xy: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    return -(vel_sensor_xy[..., 0] * np.cos(azimuth) + vel_sensor_xy[..., 1] * np.sin(azimuth))


def simulate_tunnel(config: TunnelSimConfig | None = None) -> TunnelSimulation:
    """Simulate one tunnel run: the radar log (with ground truth, encoder odometry and the rail), labels and scene."""
    cfg = config or TunnelSimConfig()
    seeds = np.random.SeedSequence(int(cfg.seed)).spawn(5)
    rng_scene, rng_motion, rng_enc, rng_det, rng_false = (np.random.default_rng(s) for s in seeds)
    model = RadarSensorModel()
    sensor_meta = default_sensor_meta()
    sensor_meta["rate_hz"] = float(cfg.rate_hz)
    mount = np.array([sensor_meta["mount"]["x"], sensor_meta["mount"]["y"], sensor_meta["mount"]["yaw"]])

    scene = build_scene(cfg.scene, rng_scene)
    gt = simulate_motion(cfg, rng_motion)
    odom = simulate_encoder(gt, cfg.encoder, rng_enc)
    K = len(gt)
    sensor = se2.compose(gt.poses_xyt, np.broadcast_to(mount, (K, 3)))  # (K,3) world sensor poses
    # sensor velocity in the sensor frame (finite differences of the sensor positions)
    vel_w = np.gradient(sensor[:, :2], axis=0) * cfg.rate_hz
    c, s = np.cos(sensor[:, 2]), np.sin(sensor[:, 2])
    vel_s = np.column_stack([c * vel_w[:, 0] + s * vel_w[:, 1], -s * vel_w[:, 0] + c * vel_w[:, 1]])

    det = cfg.detection
    # --- point scatterers (everything but the wall) -------------------------------------------------
    J = len(scene.kind)
    P = np.broadcast_to(scene.points_xy, (K, J, 2)).copy()
    D = P - sensor[:, None, :2]
    dist = np.linalg.norm(D, axis=-1)
    pillar = scene.radius > 0
    # a cylinder returns from the surface point nearest the radar
    P[:, pillar] -= scene.radius[pillar][None, :, None] * D[:, pillar] / dist[:, pillar, None]
    # the far wall's specular return: the foot of the perpendicular from the sensor
    P[:, 0, 0] = sensor[:, 0]
    P[:, 0, 1] = scene.far_wall_y
    D = P - sensor[:, None, :2]
    r = np.linalg.norm(D, axis=-1)
    bearing = np.arctan2(D[..., 1], D[..., 0])
    az = se2.wrap(bearing - sensor[:, None, 2])
    aspect = np.abs(se2.wrap(bearing + np.pi - scene.normal[None, :]))
    # the wall is specular: its return exists only near normal incidence, i.e. when the boresight is near the normal
    aspect[:, 0] = np.abs(se2.wrap(sensor[:, 2] + np.pi - scene.normal[0]))
    visible = (aspect <= scene.half_angle[None, :]) & model.in_view(r, az)
    visible &= ~_occluded(sensor[:, :2], P, scene.object_id, scene)
    rcs_look = scene.rcs_db[None, :] + rng_det.normal(0.0, det.rcs_fluctuation_db, (K, J))
    detected = visible & (rng_det.uniform(size=(K, J)) < _pd(rcs_look, r, det))
    kk, jj = np.nonzero(detected)
    r_true, az_true = r[kk, jj], az[kk, jj]
    is_car = scene.kind[jj] == _KIND_CODE[ScattererKind.CAR]
    bounce = np.where(is_car, rng_det.integers(1, 4, len(kk)), 1)
    extra = np.where(bounce > 1, rng_det.uniform(0, cfg.scene.car_bounce_extent, len(kk)) * (bounce - 1) / 2, 0.0)
    r_meas = r_true + extra + rng_det.normal(0.0, model.range_sigma, len(kk)) * det.noise_scale
    az_meas = az_true + rng_det.normal(0.0, 1.0, len(kk)) * model.azimuth_sigma(az_true) * det.noise_scale
    dop = _radial_velocity(vel_s[kk], az_true) + rng_det.normal(0.0, det.doppler_sigma, len(kk))
    true_rows = dict(
        scan=kk, range=r_meas, azimuth=az_meas, rcs=rcs_look[kk, jj], doppler=dop,
        klass=np.full(len(kk), DetectionClass.TRUE.value, dtype=object), scatterer=jj, bounces=bounce,
    )

    # --- false detections ----------------------------------------------------------------------------
    fc = cfg.false
    n_true = len(kk)
    n_false = int(round(n_true * fc.false_share / (1.0 - fc.false_share))) if fc.false_share > 0 else 0
    n_mp = int(round(n_false * fc.multipath_fraction))
    n_mir = int(round(n_false * fc.mirror_fraction))
    parts = [true_rows]
    # multipath ghosts of cars and pillars (eq. 4), R3 drawn per (scan, object)
    mp_src = np.flatnonzero(scene.object_id[jj] >= 0)
    if len(mp_src) == 0:
        n_mir += n_mp
        n_mp = 0
    if n_mp:
        n_obj = int(scene.object_id.max()) + 1
        r3 = rng_false.uniform(fc.r3_min, fc.r3_max, (K, n_obj))
        pick = mp_src[rng_false.integers(0, len(mp_src), 2 * n_mp)]
        n_b = np.array([3, 5, 7])[rng_false.choice(3, len(pick), p=fc.bounce_probs)]
        r_g = r_meas[pick] + 0.5 * (n_b - 1) * r3[kk[pick], scene.object_id[jj[pick]]]
        a_g = az_meas[pick] + rng_false.normal(0.0, 1.0, len(pick)) * model.azimuth_sigma(az_meas[pick])
        ok = np.flatnonzero(model.in_view(r_g, a_g))[:n_mp]
        parts.append(dict(
            scan=kk[pick][ok], range=r_g[ok], azimuth=a_g[ok],
            rcs=rcs_look[kk[pick], jj[pick]][ok] - 3.0 * (n_b[ok] - 1),
            doppler=dop[pick][ok] + rng_false.normal(0.0, det.doppler_sigma, len(ok)),
            klass=np.full(len(ok), DetectionClass.MULTIPATH.value, dtype=object),
            scatterer=jj[pick][ok], bounces=n_b[ok],
        ))
    if n_mir:
        src = np.flatnonzero(scene.kind[jj] != _KIND_CODE[ScattererKind.WALL])
        pick = src[rng_false.integers(0, len(src), 2 * n_mir)] if len(src) else np.zeros(0, dtype=int)
        img = scene.points_xy[jj[pick]].copy()
        img[:, 1] = 2 * scene.far_wall_y - img[:, 1]
        sp = sensor[kk[pick]]
        d = img - sp[:, :2]
        r_i = np.linalg.norm(d, axis=1) + rng_false.normal(0.0, fc.mirror_roughness, len(pick))
        a_true = se2.wrap(np.arctan2(d[:, 1], d[:, 0]) - sp[:, 2])
        a_i = a_true + rng_false.normal(0.0, 1.0, len(pick)) * model.azimuth_sigma(a_true)
        ok = np.flatnonzero(model.in_view(r_i, a_i))[:n_mir]
        parts.append(dict(
            scan=kk[pick][ok], range=r_i[ok], azimuth=a_i[ok], rcs=rcs_look[kk[pick], jj[pick]][ok] - 8.0,
            doppler=_radial_velocity(vel_s[kk[pick][ok]], a_true[ok]) + rng_false.normal(0, det.doppler_sigma, len(ok)),
            klass=np.full(len(ok), DetectionClass.MIRROR.value, dtype=object), scatterer=jj[pick][ok],
            bounces=np.full(len(ok), 2),
        ))
    n_cl = n_false - sum(len(p["scan"]) for p in parts[1:])
    if n_cl > 0:
        ks = rng_false.integers(0, K, n_cl)
        half = np.radians(model.fov_deg / 2)
        a_c = rng_false.uniform(-half, half, n_cl)
        r_max = np.minimum(model.max_range_at(a_c), fc.clutter_max_range)
        r_c = rng_false.uniform(0.5, 1.0, n_cl) * r_max
        parts.append(dict(
            scan=ks, range=r_c, azimuth=a_c, rcs=rng_false.normal(-10.0, 4.0, n_cl),
            doppler=rng_false.normal(0.0, 1.0, n_cl),
            klass=np.full(n_cl, DetectionClass.CLUTTER.value, dtype=object), scatterer=np.full(n_cl, -1),
            bounces=np.zeros(n_cl, dtype=int),
        ))
    cols = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    order = np.lexsort((cols["azimuth"], cols["scan"]))
    cols = {name: v[order] for name, v in cols.items()}
    scan = cols["scan"].astype(np.int64)

    rail = Rail(np.zeros(2), 0.0, cfg.rail_lateral_sigma, cfg.rail_heading_sigma)
    labels = TunnelLabels(
        klass=cols["klass"].astype(str), scatterer=cols["scatterer"].astype(np.int64), bounces=cols["bounces"].astype(np.int64)
    )
    log = RadarLog(
        scan=scan,
        t=gt.stamps[scan],
        range=cols["range"],
        azimuth=cols["azimuth"],
        rcs=cols["rcs"],
        doppler=cols["doppler"],
        sensor=sensor_meta,
        rail=rail,
        odometry=odom,
        groundtruth=gt,
        meta_extra={
            "simulated": {
                "simulator": "frontends.sim.tunnel",
                "seed": int(cfg.seed),
                "variant": cfg.motion.variant.value,
                "length": float(cfg.scene.length),
                "false_share_target": float(fc.false_share),
                "false_share": labels.false_share(),
            }
        },
    )
    return TunnelSimulation(log=log, labels=labels, scene=scene, config=cfg)


# ---------------------------------------------------------------------- files
def write_tunnel_simulation(out: str | Path, sim: TunnelSimulation, force: bool = False) -> Path:
    """Write the radar log plus ``labels.csv``, ``scene.csv``, ``scene.yaml`` and ``sim_config.yaml`` into ``out``."""
    out = prepare_output_dir(out, force)
    write_radar_log(out, sim.log)
    lab = sim.labels
    with (out / "labels.csv").open("w", encoding="utf-8") as fh:
        fh.write("class,scatterer,bounces\n")
        if len(lab.klass):
            lines = np.char.add(np.char.add(np.char.add(np.char.add(lab.klass.astype(str), ","), lab.scatterer.astype(str)), ","),
                                lab.bounces.astype(str))
            fh.write("\n".join(lines.tolist()) + "\n")
    sc = sim.scene
    kinds = sc.kind_of(np.arange(len(sc.kind)))
    with (out / "scene.csv").open("w", encoding="utf-8") as fh:
        fh.write("id,kind,x,y,normal,half_angle,rcs_db,radius,object\n")
        for i in range(len(kinds)):  # a few hundred scatterers at most
            x, y = sc.points_xy[i]
            fh.write(f"{i},{kinds[i]},{x:.4f},{y:.4f},{sc.normal[i]:.6f},{sc.half_angle[i]:.6f},"
                     f"{sc.rcs_db[i]:.3f},{sc.radius[i]:.3f},{sc.object_id[i]}\n")
    scene_yaml = {
        "simulated": True,
        "seed": int(sim.config.seed),
        "far_wall": {"y": sc.far_wall_y, "x": [sc.x_min, sc.x_max]},
        "rail": {"point": [0.0, 0.0], "direction": 0.0},
        "cars_xyxy": sc.cars_xyxy.tolist(),
        "note": "scene.csv row 0 is the far wall (line y = far_wall.y); other rows are point scatterers; "
                "pillars are discs of the given radius around (x, y).",
    }
    (out / "scene.yaml").write_text(yaml.safe_dump(scene_yaml, sort_keys=False), encoding="utf-8")
    save_yaml(out / "sim_config.yaml", sim.config)
    return out


def read_labels(path: str | Path) -> TunnelLabels:
    """Read ``labels.csv`` written by :func:`write_tunnel_simulation`."""
    raw = np.loadtxt(path, delimiter=",", skiprows=1, dtype=str, ndmin=2)
    if raw.size == 0:
        return TunnelLabels(np.zeros(0, dtype=str), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    return TunnelLabels(raw[:, 0], raw[:, 1].astype(np.int64), raw[:, 2].astype(np.int64))


def default_config(seed: int = 0, variant: Variant | str = Variant.STRAIGHT, length: float | None = None) -> TunnelSimConfig:
    """The default tunnel with a seed, variant and (optionally) a track length."""
    cfg = TunnelSimConfig(seed=int(seed))
    cfg = replace(cfg, motion=replace(cfg.motion, variant=Variant(variant) if not isinstance(variant, Variant) else variant))
    if length is not None:
        cfg = replace(cfg, scene=replace(cfg.scene, length=float(length)))
    return cfg


# ---------------------------------------------------------------------- CLI (fgslam simulate tunnel)
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", help="output log directory (refused if it holds files, unless --force)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--variant", choices=[v.value for v in Variant], default=Variant.STRAIGHT.value)
    parser.add_argument("--length", type=float, default=None, help="track length in m (default 50)")
    parser.add_argument("--false-share", type=float, default=None, help="share of false detections (default 0.39)")
    parser.add_argument("--config", default=None, help="YAML with TunnelSimConfig overrides")
    parser.add_argument("--force", action="store_true")


def run(args: argparse.Namespace) -> int:
    from fgslam.config import from_dict, load_yaml

    cfg = from_dict(TunnelSimConfig, load_yaml(args.config), "tunnel") if args.config else TunnelSimConfig()
    cfg = replace(cfg, seed=int(args.seed), motion=replace(cfg.motion, variant=Variant(args.variant)))
    if args.length is not None:
        cfg = replace(cfg, scene=replace(cfg.scene, length=float(args.length)))
    if args.false_share is not None:
        cfg = replace(cfg, false=replace(cfg.false, false_share=float(args.false_share)))
    prepare_output_dir(args.out, args.force)  # refuse before spending time
    sim = simulate_tunnel(cfg)
    write_tunnel_simulation(args.out, sim, force=args.force)
    print(
        f"simulated tunnel (seed {cfg.seed}, {cfg.motion.variant.value}, {cfg.scene.length:g} m): "
        f"{sim.log.n_scans} scans, {sim.log.n_detections} detections, false share {sim.labels.false_share():.1%} "
        f"-> {getattr(args, 'out_final', args.out)}"
    )
    return 0

