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
import copy
import enum
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import yaml

from fgslam import se2
from fgslam.config import save_yaml
from fgslam.errors import ConfigError
from fgslam.io.radarlog import (RadarLog, azimuth_limit_deg, default_sensor_meta, write_detections_csv,
                                write_radar_log)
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
    "TunnelFamily",
    "FAMILIES",
    "family_config",
    "centreline",
    "track_to_world",
    "MoverConfig",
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
    MOVING = "moving"  # a real but moving object (person, vehicle): not part of the static map


class ScattererKind(enum.Enum):
    WALL = "wall"  # the far wall's specular return (a line feature, id 0)
    FIXTURE = "fixture"
    PILLAR = "pillar"
    CAR = "car"
    DEBRIS = "debris"
    ROAD = "road"  # weak static returns of the road surface (joints, drains)
    NEAR_WALL = "near_wall"  # weak returns of the wall behind the rail (in view only with a yawed mount)


_KIND_CODE = {k: i for i, k in enumerate(ScattererKind)}
_CLASS_CODE = {c: i for i, c in enumerate(DetectionClass)}  # detections carry a code until the labels are made
_CLASS_NAMES = np.array([c.value for c in DetectionClass])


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
    rcs_sigma_db: float = 2.0  # spread of the fixture and car-scatterer RCS around their means
    bracket_fraction: float = 0.0  # share of the fixtures that are brackets (wider, weaker) instead of lamps
    bracket_half_angle_deg: float = 80.0
    bracket_rcs_db: float = -2.0
    car_yaw_deg: float = 0.0  # cars parked at up to ± this angle to the track
    n_trucks: int = 0
    truck_length: float = 10.0
    truck_width: float = 2.5
    truck_scatterers: int = 14
    truck_rcs_db: float = 12.0
    road_density: float = 0.0  # weak static road scatterers per m² (between the rail and the far wall)
    road_rcs_db: float = -14.0
    near_wall_spacing: float = 0.0  # m between weak near-wall scatterers (0 = none); facing the rail
    near_wall_y: float = -0.6
    near_wall_rcs_db: float = -8.0
    curve_radius: float = 0.0  # m; 0 = straight, > 0 bends left, < 0 bends right
    curve_start: float = 0.0  # m along the track where the bend begins
    curve_length: float = 0.0  # m of arc (0 = to the end of the tunnel)

    def __post_init__(self) -> None:
        if self.curve_radius != 0 and (abs(self.curve_radius) < 2 * self.width or self.curve_start < 0):
            raise ConfigError(f"scene: |curve_radius| >= 2 width and curve_start >= 0 required, got "
                              f"{self.curve_radius}, {self.curve_start}")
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
    """Rail encoder: ``ds_meas = (1 + scale_error)·ds + N(0, sigma_per_sqrt_m²·|ds|)``; during ``slip_episodes``
    episodes of ``slip_duration_s`` the wheel slips and reads only a factor in ``[slip_min, slip_max]`` of the
    motion; ``time_offset_s``: the encoder pose stamped at t is the one of t − offset (unsynchronised clocks)."""

    scale_error: float = 0.015
    sigma_per_sqrt_m: float = 0.003
    slip_episodes: int = 0
    slip_duration_s: float = 2.0
    slip_min: float = 0.3
    slip_max: float = 0.8
    time_offset_s: float = 0.0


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
    azimuth_sigma_scale: float = 1.0  # true azimuth noise / the datasheet table written to meta.yaml
    max_detections: int = 0  # per cycle, strongest first (the sensor's cluster-list limit); 0 = no limit
    mount_yaw_offset_deg: float = 0.0  # added to the mount yaw in meta.yaml (a yawed installation)
    mount_yaw_error_deg: float = 0.0  # true mount yaw minus the one in meta.yaml (calibration error)


@dataclass(frozen=True)
class MoverConfig:
    """Moving objects (real returns that are not part of the static map, labelled ``moving``): people walking
    along the tunnel at ``people_speed`` and vehicles driving at ``vehicle_speed`` in the lane ``vehicle_y``."""

    n_people: int = 0
    people_speed: float = 1.2
    people_rcs_db: float = -4.0
    n_vehicles: int = 0
    vehicle_speed: float = 8.0
    vehicle_y: float = 4.5
    vehicle_rcs_db: float = 12.0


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
    movers: MoverConfig = field(default_factory=MoverConfig)
    rail_lateral_sigma: float = 0.04  # written to meta.yaml's rail block
    rail_heading_sigma: float = 0.006
    family: str = ""  # the scene family this configuration was drawn from ("" = built by hand)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ConfigError(f"rate_hz must be positive, got {self.rate_hz}")


# ---------------------------------------------------------------------- scene
@dataclass(frozen=True)
class TunnelScene:
    """True scatterers (id = row index): ``points_xy (J,2)``, ``kind (J,)`` codes of :class:`ScattererKind`
    (order of the enum), ``normal (J,)`` facing direction (rad, world), ``half_angle (J,)`` visibility half-angle
    (π = isotropic), ``rcs_db (J,)``, ``radius (J,)`` (pillars), ``object_id (J,)`` (car/pillar the point belongs to,
    −1 otherwise); ``cars_xyxy (C,4)`` car rectangles ``[x0, y0, x1, y1]`` before their rotation ``cars_yaw (C,)``
    (rad) about their centres; the far wall is ``y = far_wall_y``. Row 0 is the far wall itself (its point is a
    placeholder: the specular return slides along the wall). A curved tunnel is built in track coordinates
    ``track_xy (J,2)`` (arc length along the ``rail`` centreline, offset to its left) and mapped onto the world;
    for a straight one ``rail`` is None and ``track_xy`` equals ``points_xy``."""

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
    cars_yaw: np.ndarray | None = None
    track_xy: np.ndarray | None = None
    rail: Rail | None = None

    def __post_init__(self) -> None:
        if self.cars_yaw is None:
            object.__setattr__(self, "cars_yaw", np.zeros(len(self.cars_xyxy)))
        if self.track_xy is None:
            object.__setattr__(self, "track_xy", self.points_xy)

    def kind_of(self, ids: np.ndarray) -> list[str]:
        kinds = list(ScattererKind)
        return [kinds[int(c)].value for c in np.asarray(self.kind)[np.asarray(ids)]]


def centreline(cfg: TunnelSceneConfig) -> Rail | None:
    """The rail of a curved tunnel as a 1 m polyline from the start of the track (straight, then an arc of
    ``curve_radius`` from ``curve_start`` over ``curve_length``, then straight again; its arc length is the track
    coordinate), or None for a straight tunnel."""
    if cfg.curve_radius == 0:
        return None
    # from the start of the track (arc length 0 = track coordinate 0); before it the first segment extends
    x1 = cfg.length + cfg.margin + 5.0
    s = np.arange(0.0, x1 + 0.5, 1.0)
    arc = cfg.curve_length if cfg.curve_length > 0 else x1 - cfg.curve_start
    u = np.clip(s - cfg.curve_start, 0.0, arc)  # arc length inside the bend
    k = 1.0 / cfg.curve_radius
    # closed form: straight before, circle inside, straight after (continuous position and heading)
    x = np.where(s < cfg.curve_start, s, cfg.curve_start + np.sin(k * u) / k)
    y = np.where(s < cfg.curve_start, 0.0, (1.0 - np.cos(k * u)) / k)
    rest = np.maximum(s - cfg.curve_start - arc, 0.0)
    x = x + rest * np.cos(k * arc)
    y = y + rest * np.sin(k * arc)
    return Rail(points_xy=np.column_stack([x, y]))


def track_to_world(rail: Rail | None, track_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World positions ``(...,2)`` and track directions ``(...)`` of track coordinates ``(s, offset)``."""
    t = np.asarray(track_xy, dtype=float)
    if rail is None:
        return t.copy(), np.zeros(t.shape[:-1])
    pose = rail.pose_at(t[..., 0])
    n = np.stack([-np.sin(pose[..., 2]), np.cos(pose[..., 2])], axis=-1)
    return pose[..., :2] + t[..., 1:2] * n, pose[..., 2]


def build_scene(cfg: TunnelSceneConfig, rng: np.random.Generator, rng_extra: np.random.Generator | None = None
                ) -> TunnelScene:
    """Place the scatterers of one tunnel (deterministic for ``rng``; the optional scene parts — brackets, car yaw,
    trucks, road and near-wall scatterers — draw from ``rng_extra`` so the default scene does not change)."""
    rng_extra = rng_extra if rng_extra is not None else np.random.default_rng(0)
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
    f_half = np.full(len(fx), np.radians(cfg.fixture_half_angle_deg))
    f_rcs = cfg.fixture_rcs_db + rng.normal(0, cfg.rcs_sigma_db, len(fx))
    if cfg.bracket_fraction > 0:
        bracket = rng_extra.uniform(size=len(fx)) < cfg.bracket_fraction
        f_half = np.where(bracket, np.radians(cfg.bracket_half_angle_deg), f_half)
        f_rcs = np.where(bracket, f_rcs - cfg.fixture_rcs_db + cfg.bracket_rcs_db, f_rcs)
    add(np.column_stack([fx, fy]), ScattererKind.FIXTURE, -np.pi / 2, f_half, f_rcs)
    n_obj = 0
    px = np.arange(x0 + cfg.pillar_spacing / 2, x1, cfg.pillar_spacing) + rng.uniform(-1, 1)
    for x in px:
        add([x, cfg.pillar_y], ScattererKind.PILLAR, 0.0, np.pi, cfg.pillar_rcs_db, cfg.pillar_radius, n_obj)
        n_obj += 1
    cars, yaws = [], []

    def add_body(cx, cy, length, width, n_sc, rcs_db, yaw):
        """A car or truck: dihedral scatterers along the side facing the rail, rotated by ``yaw``."""
        nonlocal n_obj
        xa, xb = cx - length / 2, cx + length / 2
        ya = cy - width / 2
        cars.append([xa, ya, xb, cy + width / 2])
        yaws.append(yaw)
        sx = np.linspace(xa + 0.2, xb - 0.2, n_sc) + rng_sx(n_sc)
        sy = np.full_like(sx, ya)
        if yaw != 0.0:
            c, s_ = np.cos(yaw), np.sin(yaw)
            sx, sy = cx + c * (sx - cx) - s_ * (sy - cy), cy + s_ * (sx - cx) + c * (sy - cy)
        add(np.column_stack([sx, sy]), ScattererKind.CAR, -np.pi / 2 + yaw, np.radians(cfg.car_half_angle_deg),
            rcs_db + rng_rcs(len(sx)), 0.0, n_obj)
        n_obj += 1

    if cfg.n_cars:
        # cars spread over the driven stretch, with random gaps, not overlapping pillars
        slots = np.linspace(0.1 * cfg.length, 0.9 * cfg.length, cfg.n_cars) + rng.uniform(-2, 2, cfg.n_cars)
        rng_sx = lambda n: rng.uniform(-0.1, 0.1, n)  # noqa: E731 - the draws of the default scene, in order
        rng_rcs = lambda n: rng.normal(0, cfg.rcs_sigma_db, n)  # noqa: E731
        for cx in slots:
            cy = cfg.car_y + rng.uniform(-0.3, 0.3)
            yaw = float(rng_extra.uniform(-1, 1) * np.radians(cfg.car_yaw_deg)) if cfg.car_yaw_deg > 0 else 0.0
            add_body(cx, cy, cfg.car_length, cfg.car_width, cfg.car_scatterers, cfg.car_rcs_db, yaw)
    if cfg.n_debris:
        dx = rng.uniform(x0 + 2, x1 - 2, cfg.n_debris)
        dy = rng.uniform(1.5, W - 1.0, cfg.n_debris)
        add(np.column_stack([dx, dy]), ScattererKind.DEBRIS, 0.0, np.pi, cfg.debris_rcs_db)
    if cfg.n_trucks:
        rng_sx = lambda n: rng_extra.uniform(-0.1, 0.1, n)  # noqa: E731
        rng_rcs = lambda n: rng_extra.normal(0, cfg.rcs_sigma_db, n)  # noqa: E731
        for cx in rng_extra.uniform(0.05 * cfg.length, 0.95 * cfg.length, cfg.n_trucks):
            cy = min(cfg.car_y + 0.3, W - cfg.truck_width / 2 - 0.5)
            yaw = float(rng_extra.uniform(-1, 1) * np.radians(cfg.car_yaw_deg)) if cfg.car_yaw_deg > 0 else 0.0
            add_body(cx, cy, cfg.truck_length, cfg.truck_width, cfg.truck_scatterers, cfg.truck_rcs_db, yaw)
    if cfg.road_density > 0:
        n_road = int(round(cfg.road_density * (x1 - x0) * (W - 1.3)))
        rx = rng_extra.uniform(x0, x1, n_road)
        ry = rng_extra.uniform(0.8, W - 0.5, n_road)
        add(np.column_stack([rx, ry]), ScattererKind.ROAD, 0.0, np.pi,
            cfg.road_rcs_db + rng_extra.normal(0, cfg.rcs_sigma_db, n_road))
    if cfg.near_wall_spacing > 0:
        nx = np.arange(x0, x1, cfg.near_wall_spacing)
        nx = nx + rng_extra.uniform(-0.3, 0.3, len(nx)) * cfg.near_wall_spacing
        facing = -np.pi / 2 if cfg.near_wall_y > 0 else np.pi / 2  # towards the rail
        add(np.column_stack([nx, np.full(len(nx), cfg.near_wall_y)]), ScattererKind.NEAR_WALL, facing,
            np.radians(80.0), cfg.near_wall_rcs_db + rng_extra.normal(0, cfg.rcs_sigma_db, len(nx)))
    track = np.vstack(pts).astype(float)
    normals = np.concatenate(normal).astype(float)
    cars_xyxy = np.asarray(cars, dtype=float).reshape(-1, 4)
    cars_yaw = np.asarray(yaws, dtype=float)
    rail = centreline(cfg)
    world = track
    if rail is not None:
        world, tangent = track_to_world(rail, track)
        normals = se2.wrap(normals + tangent)
        centre_t = np.column_stack([(cars_xyxy[:, 0] + cars_xyxy[:, 2]) / 2, (cars_xyxy[:, 1] + cars_xyxy[:, 3]) / 2])
        centre_w, car_tan = track_to_world(rail, centre_t)
        cars_xyxy = cars_xyxy + np.tile(centre_w - centre_t, 2)
        cars_yaw = cars_yaw + car_tan
    return TunnelScene(
        points_xy=world,
        kind=np.concatenate(kind).astype(np.int64),
        normal=normals,
        half_angle=np.concatenate(half).astype(float),
        rcs_db=np.concatenate(rcs).astype(float),
        radius=np.concatenate(radius).astype(float),
        object_id=np.concatenate(obj).astype(np.int64),
        cars_xyxy=cars_xyxy,
        far_wall_y=float(W),
        x_min=float(x0),
        x_max=float(x1),
        cars_yaw=cars_yaw,
        track_xy=track,
        rail=rail,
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


def simulate_encoder(gt: Trajectory, cfg: EncoderConfig, rng: np.random.Generator,
                     rng_extra: np.random.Generator | None = None, rail: Rail | None = None) -> Trajectory:
    """Dead-reckoned rail-encoder poses from the along-track positions ``gt.poses_xyt[:, 0]`` (track
    coordinates): scale bias plus noise ∝ √step, slip episodes and a clock offset (drawn from ``rng_extra``);
    ``(s_meas, 0, 0)`` on a straight rail, the rail pose at ``s_meas`` on a curved one (the encoder knows the track
    but nothing about sway or yaw)."""
    x = gt.poses_xyt[:, 0]
    if cfg.time_offset_s != 0:
        x = np.interp(gt.stamps - cfg.time_offset_s, gt.stamps, x)
    ds = np.diff(x)
    noise = rng.normal(0.0, 1.0, len(ds)) * cfg.sigma_per_sqrt_m * np.sqrt(np.abs(ds))
    meas = (1.0 + cfg.scale_error) * ds + noise
    if cfg.slip_episodes > 0 and len(ds):
        rng_extra = rng_extra if rng_extra is not None else np.random.default_rng(0)
        t = gt.stamps[1:]
        for t0, f in zip(rng_extra.uniform(t[0], t[-1], cfg.slip_episodes),
                         rng_extra.uniform(cfg.slip_min, cfg.slip_max, cfg.slip_episodes)):
            meas = np.where((t >= t0) & (t < t0 + cfg.slip_duration_s), f * meas, meas)
    s = np.concatenate([[x[0]], x[0] + np.cumsum(meas)])
    if rail is not None:
        return Trajectory(gt.stamps, rail.pose_at(s))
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


def _obstacles_near(scene: TunnelScene, sensor_xy: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Pillar rows and car indices (into ``cars_xyxy``) that can cut a ray of at most ``reach`` m from any of the
    sensor positions ``(N,2)``: within ``reach`` of their bounding box, plus the obstacle's own size."""
    lo, hi = sensor_xy.min(axis=0), sensor_xy.max(axis=0)
    pillars = np.flatnonzero(scene.kind == _KIND_CODE[ScattererKind.PILLAR])
    d = _box_distance(scene.points_xy[pillars], lo, hi)
    pillars = pillars[d <= reach + scene.radius[pillars] + 1.0]
    rect = scene.cars_xyxy
    centre = np.column_stack([(rect[:, 0] + rect[:, 2]) / 2, (rect[:, 1] + rect[:, 3]) / 2])
    half_diag = 0.5 * np.hypot(rect[:, 2] - rect[:, 0], rect[:, 3] - rect[:, 1])
    cars = np.flatnonzero(_box_distance(centre, lo, hi) <= reach + half_diag + 1.0)
    return pillars, cars


def _box_distance(points_xy: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance ``(N,)`` of points to the axis-aligned box ``[lo, hi]`` (0 inside)."""
    gap = np.maximum(np.maximum(lo - points_xy, points_xy - hi), 0.0)
    return np.hypot(gap[:, 0], gap[:, 1])


def _occluded(sensor_xy: np.ndarray, target_xy: np.ndarray, target_obj: np.ndarray, scene: TunnelScene,
              reach: float) -> np.ndarray:
    """``(N,)`` mask of sensor→target pairs (``sensor_xy (N,2)``, ``target_xy (N,2)``, the target's object id
    ``(N,)``) whose segment crosses a pillar disc or a car rectangle of another object. Only pairs at most
    ``reach`` m apart are tested correctly (obstacles further from every sensor are skipped: they cannot cut them)."""
    occ = np.zeros(len(sensor_xy), dtype=bool)
    if len(sensor_xy) == 0:
        return occ
    pillars, cars = _obstacles_near(scene, sensor_xy, reach)
    S = sensor_xy
    D = target_xy - S  # (N,2)
    dd = np.einsum("nd,nd->n", D, D)
    for p in pillars:
        c = scene.points_xy[p]
        rad = scene.radius[p]
        # closest point of the segment to the disc centre
        u = np.clip(np.einsum("nd,nd->n", c - S, D) / np.maximum(dd, 1e-12), 0.0, 0.98)
        close = S + u[..., None] * D
        hit = np.sum((close - c) ** 2, axis=-1) < rad**2
        occ |= hit & (target_obj != scene.object_id[p])
    car_ids = np.unique(scene.object_id[scene.kind == _KIND_CODE[ScattererKind.CAR]])
    for i in cars:
        rect, oid, yaw = scene.cars_xyxy[i], car_ids[i], scene.cars_yaw[i]
        S, D = sensor_xy, target_xy - sensor_xy
        if yaw != 0.0:  # test in the car's own frame (rotated about its centre)
            centre = np.array([(rect[0] + rect[2]) / 2, (rect[1] + rect[3]) / 2])
            rot = se2.rotation(-float(yaw))
            S = (S - centre) @ rot.T + centre
            D = D @ rot.T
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
        occ |= hit & (target_obj != oid)
    return occ


# (scans x scatterers) entries per block of the per-look draws: bounds the simulator's memory on long tunnels
_BLOCK_ENTRIES = 1 << 18


def _block_rows(n_cols: int) -> int:
    return max(1, _BLOCK_ENTRIES // max(n_cols, 1))


def _draw_blocks(rng: np.random.Generator, method: str, args: tuple, n_rows: int, n_cols: int):
    """Yield ``(row0, block)``: ``getattr(rng, method)(*args, (n_rows, n_cols))`` drawn in row blocks (the same
    numbers: a Generator's stream does not depend on how a draw is split)."""
    draw = getattr(rng, method)
    step = _block_rows(n_cols)
    for k0 in range(0, n_rows, step):
        yield k0, draw(*args, (min(step, n_rows - k0), n_cols))


def _skip_draw(rng: np.random.Generator, method: str, args: tuple, n_rows: int, n_cols: int) -> None:
    """Move ``rng`` past a ``(n_rows, n_cols)`` draw without holding it."""
    for _ in _draw_blocks(rng, method, args, n_rows, n_cols):
        pass


def _uniform_entries(rng: np.random.Generator, lo: float, hi: float, n_rows: int, n_cols: int, rows: np.ndarray,
                     cols: np.ndarray) -> np.ndarray:
    """Entries ``[rows, cols]`` of ``rng.uniform(lo, hi, (n_rows, n_cols))`` without holding the whole array."""
    out = np.empty(len(rows))
    step = _block_rows(n_cols)
    for k0, block in _draw_blocks(rng, "uniform", (lo, hi), n_rows, n_cols):
        sel = np.flatnonzero((rows >= k0) & (rows < k0 + step))
        out[sel] = block[rows[sel] - k0, cols[sel]]
    return out


def _point_returns(scene: TunnelScene, sensor: np.ndarray, model: RadarSensorModel, det: RadarDetectionConfig,
                   rng_det: np.random.Generator):
    """Detections of the scene's scatterers (row 0: the far wall's specular return) from the world sensor poses
    ``(K,3)``: ``(scan (n,), scatterer (n,), true range (n,), true azimuth (n,), looked RCS (n,), rng)`` in
    (scan, scatterer) order, and the generator positioned after the per-look draws (the RCS fluctuation and the
    detection draw, each a ``(K, J)`` array in the stream).

    Computed in blocks of scans, each against the scatterers within the sensor's maximum range of the block (the
    others are out of view), so memory and time grow with the run, not with run x scene; the draws are made for
    every (scan, scatterer) in the order of the ``(K, J)`` arrays, so the log is the same as when all pairs are
    evaluated at once (``tests/test_sim_tunnel_memory.py``)."""
    K, J = len(sensor), len(scene.kind)
    reach = float(model.max_range)
    rng_u = copy.deepcopy(rng_det)  # the detection draws follow the fluctuation draws in the stream
    _skip_draw(rng_u, "normal", (0.0, det.rcs_fluctuation_db), K, J)
    pillar = scene.radius > 0
    out: list[tuple] = []
    uniform = _draw_blocks(rng_u, "uniform", (0.0, 1.0), K, J)
    for k0, fluct in _draw_blocks(rng_det, "normal", (0.0, det.rcs_fluctuation_db), K, J):
        _, u = next(uniform)
        sens = sensor[k0 : k0 + len(fluct)]
        m = len(sens)
        dist_box = _box_distance(scene.points_xy, sens[:, :2].min(axis=0), sens[:, :2].max(axis=0))
        near = np.flatnonzero(dist_box <= reach + scene.radius + 1.0)
        near = np.union1d([0], near)  # the wall's return slides along the wall: always a candidate
        P = np.broadcast_to(scene.points_xy[near], (m, len(near), 2)).copy()
        D = P - sens[:, None, :2]
        dist = np.linalg.norm(D, axis=-1)
        pl = pillar[near]
        # a cylinder returns from the surface point nearest the radar
        P[:, pl] -= scene.radius[near][pl][None, :, None] * D[:, pl] / dist[:, pl, None]
        # the far wall's specular return: the foot of the perpendicular from the sensor
        wall_normal = scene.normal[0]
        if scene.rail is None:
            P[:, 0, 0] = sens[:, 0]
            P[:, 0, 1] = scene.far_wall_y
        else:
            s_sensor = scene.rail.locate(sens[:, :2])[2]
            P[:, 0], tangent = track_to_world(scene.rail, np.column_stack([s_sensor, np.full(m, scene.far_wall_y)]))
            wall_normal = tangent - np.pi / 2
        D = P - sens[:, None, :2]
        r = np.linalg.norm(D, axis=-1)
        bearing = np.arctan2(D[..., 1], D[..., 0])
        az = se2.wrap(bearing - sens[:, None, 2])
        aspect = np.abs(se2.wrap(bearing + np.pi - scene.normal[near][None, :]))
        # the wall is specular: its return exists only near normal incidence, i.e. when the boresight is near the normal
        aspect[:, 0] = np.abs(se2.wrap(sens[:, 2] + np.pi - wall_normal))
        ki, ji = np.nonzero((aspect <= scene.half_angle[near][None, :]) & model.in_view(r, az))
        j = near[ji]
        seen = ~_occluded(sens[ki, :2], P[ki, ji], scene.object_id[j], scene, reach)
        ki, ji, j = ki[seen], ji[seen], j[seen]
        rcs_look = scene.rcs_db[j] + fluct[ki, j]
        r_k = r[ki, ji]
        hit = u[ki, j] < _pd(rcs_look, r_k, det)
        out.append((k0 + ki[hit], j[hit], r_k[hit], az[ki, ji][hit], rcs_look[hit]))
    if not out:
        return (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), np.zeros(0),
                rng_u)
    return (*(np.concatenate(c) for c in zip(*out)), rng_u)


def _pd(rcs_db: np.ndarray, r: np.ndarray, cfg: RadarDetectionConfig) -> np.ndarray:
    snr = rcs_db - 40.0 * np.log10(np.maximum(r, 0.2) / 10.0) + cfg.snr_at_10m_db
    return cfg.max_pd / (1.0 + np.exp(-(snr - cfg.threshold_db) / cfg.threshold_width_db))


def _radial_velocity(vel_sensor_xy: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    return -(vel_sensor_xy[..., 0] * np.cos(azimuth) + vel_sensor_xy[..., 1] * np.sin(azimuth))


def _movers(cfg: TunnelSimConfig, scene: TunnelScene, stamps: np.ndarray, sensor: np.ndarray, vel_s: np.ndarray,
            model: RadarSensorModel, az_sigma, rng: np.random.Generator) -> dict | None:
    """Detections of the moving objects (:class:`MoverConfig`), labelled ``moving``, or None without any."""
    mc = cfg.movers
    n = mc.n_people + mc.n_vehicles
    if n == 0:
        return None
    K = len(stamps)
    span = scene.x_max - scene.x_min
    speed = np.concatenate([rng.choice([-1.0, 1.0], mc.n_people) * mc.people_speed,
                            rng.choice([-1.0, 1.0], mc.n_vehicles) * mc.vehicle_speed])
    s0 = rng.uniform(scene.x_min, scene.x_max, n)
    lane = np.concatenate([rng.uniform(1.0, scene.far_wall_y - 1.0, mc.n_people), np.full(mc.n_vehicles, mc.vehicle_y)])
    rcs = np.concatenate([np.full(mc.n_people, mc.people_rcs_db), np.full(mc.n_vehicles, mc.vehicle_rcs_db)])
    # people turn round at the tunnel ends; vehicles leave at one end and the next one enters at the other
    u = s0[None, :] - scene.x_min + speed[None, :] * stamps[:, None]
    walk = np.abs((u + span) % (2 * span) - span)
    drive = u % span
    along = scene.x_min + np.where(np.arange(n)[None, :] < mc.n_people, walk, drive)
    track = np.stack([along, np.broadcast_to(lane, (K, n))], axis=-1)
    P = track_to_world(scene.rail, track)[0]
    vel_w = np.gradient(P, axis=0) * cfg.rate_hz
    D = P - sensor[:, None, :2]
    r = np.linalg.norm(D, axis=-1)
    az = se2.wrap(np.arctan2(D[..., 1], D[..., 0]) - sensor[:, None, 2])
    visible = model.in_view(r, az)
    kv, jv = np.nonzero(visible)
    visible[kv, jv] = ~_occluded(sensor[kv, :2], P[kv, jv], np.full(len(kv), -1), scene, model.max_range)
    det = cfg.detection
    rcs_look = rcs[None, :] + rng.normal(0.0, det.rcs_fluctuation_db, (K, n))
    kk, jj = np.nonzero(visible & (rng.uniform(size=(K, n)) < _pd(rcs_look, r, det)))
    c, s_ = np.cos(sensor[kk, 2]), np.sin(sensor[kk, 2])
    vo = vel_w[kk, jj]
    rel = vel_s[kk] - np.column_stack([c * vo[:, 0] + s_ * vo[:, 1], -s_ * vo[:, 0] + c * vo[:, 1]])
    m = len(kk)
    return dict(
        scan=kk, range=r[kk, jj] + rng.normal(0.0, model.range_sigma, m),
        azimuth=az[kk, jj] + rng.normal(0.0, 1.0, m) * az_sigma(az[kk, jj]), rcs=rcs_look[kk, jj],
        doppler=_radial_velocity(rel, az[kk, jj]) + rng.normal(0.0, det.doppler_sigma, m),
        klass=np.full(m, _CLASS_CODE[DetectionClass.MOVING], dtype=np.int8), scatterer=-2 - jj, bounces=np.ones(m, dtype=int),
    )


def simulate_tunnel(config: TunnelSimConfig | None = None) -> TunnelSimulation:
    """Simulate one tunnel run: the radar log (with ground truth, encoder odometry and the rail), labels and scene."""
    cfg = config or TunnelSimConfig()
    # the first five streams are those of the default scene; the optional parts draw from the last three
    seeds = np.random.SeedSequence(int(cfg.seed)).spawn(8)
    rng_scene, rng_motion, rng_enc, rng_det, rng_false, rng_scene_x, rng_enc_x, rng_move = (
        np.random.default_rng(s) for s in seeds)
    model = RadarSensorModel()
    det = cfg.detection
    sensor_meta = default_sensor_meta()
    sensor_meta["rate_hz"] = float(cfg.rate_hz)
    if det.mount_yaw_offset_deg != 0:
        sensor_meta["mount"]["yaw"] = float(sensor_meta["mount"]["yaw"] + np.radians(det.mount_yaw_offset_deg))
    mount = np.array([sensor_meta["mount"]["x"], sensor_meta["mount"]["y"], sensor_meta["mount"]["yaw"]])
    if det.mount_yaw_error_deg != 0:
        mount[2] += np.radians(det.mount_yaw_error_deg)  # the truth; meta.yaml keeps the calibrated value

    def az_sigma(a: np.ndarray) -> np.ndarray:
        return model.azimuth_sigma(a) * det.azimuth_sigma_scale

    scene = build_scene(cfg.scene, rng_scene, rng_scene_x)
    gt = simulate_motion(cfg, rng_motion)  # track coordinates (along, across, heading relative to the track)
    odom = simulate_encoder(gt, cfg.encoder, rng_enc, rng_enc_x, scene.rail)
    if scene.rail is not None:
        xy, tangent = track_to_world(scene.rail, gt.poses_xyt[:, :2])
        gt = Trajectory(gt.stamps, np.column_stack([xy, gt.poses_xyt[:, 2] + tangent]))
    K = len(gt)
    sensor = se2.compose(gt.poses_xyt, np.broadcast_to(mount, (K, 3)))  # (K,3) world sensor poses
    # sensor velocity in the sensor frame (finite differences of the sensor positions)
    vel_w = np.gradient(sensor[:, :2], axis=0) * cfg.rate_hz
    c, s = np.cos(sensor[:, 2]), np.sin(sensor[:, 2])
    vel_s = np.column_stack([c * vel_w[:, 0] + s * vel_w[:, 1], -s * vel_w[:, 0] + c * vel_w[:, 1]])

    # --- point scatterers (and the wall's specular return) ------------------------------------------
    kk, jj, r_true, az_true, rcs_det, rng_det = _point_returns(scene, sensor, model, det, rng_det)
    is_car = scene.kind[jj] == _KIND_CODE[ScattererKind.CAR]
    bounce = np.where(is_car, rng_det.integers(1, 4, len(kk)), 1)
    extra = np.where(bounce > 1, rng_det.uniform(0, cfg.scene.car_bounce_extent, len(kk)) * (bounce - 1) / 2, 0.0)
    r_meas = r_true + extra + rng_det.normal(0.0, model.range_sigma, len(kk)) * det.noise_scale
    az_meas = az_true + rng_det.normal(0.0, 1.0, len(kk)) * az_sigma(az_true) * det.noise_scale
    dop = _radial_velocity(vel_s[kk], az_true) + rng_det.normal(0.0, det.doppler_sigma, len(kk))
    true_rows = dict(
        scan=kk, range=r_meas, azimuth=az_meas, rcs=rcs_det, doppler=dop,
        klass=np.full(len(kk), _CLASS_CODE[DetectionClass.TRUE], dtype=np.int8), scatterer=jj, bounces=bounce,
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
        # R3 is a (K, n_obj) draw; only the entries of the picked detections are kept (drawn in row blocks)
        rng_r3 = copy.deepcopy(rng_false)
        _skip_draw(rng_false, "uniform", (fc.r3_min, fc.r3_max), K, n_obj)  # the stream continues after it
        pick = mp_src[rng_false.integers(0, len(mp_src), 2 * n_mp)]
        n_b = np.array([3, 5, 7])[rng_false.choice(3, len(pick), p=fc.bounce_probs)]
        r3 = _uniform_entries(rng_r3, fc.r3_min, fc.r3_max, K, n_obj, kk[pick], scene.object_id[jj[pick]])
        r_g = r_meas[pick] + 0.5 * (n_b - 1) * r3
        a_g = az_meas[pick] + rng_false.normal(0.0, 1.0, len(pick)) * az_sigma(az_meas[pick])
        ok = np.flatnonzero(model.in_view(r_g, a_g))[:n_mp]
        parts.append(dict(
            scan=kk[pick][ok], range=r_g[ok], azimuth=a_g[ok],
            rcs=rcs_det[pick][ok] - 3.0 * (n_b[ok] - 1),
            doppler=dop[pick][ok] + rng_false.normal(0.0, det.doppler_sigma, len(ok)),
            klass=np.full(len(ok), _CLASS_CODE[DetectionClass.MULTIPATH], dtype=np.int8),
            scatterer=jj[pick][ok], bounces=n_b[ok],
        ))
    if n_mir:
        src = np.flatnonzero(scene.kind[jj] != _KIND_CODE[ScattererKind.WALL])
        pick = src[rng_false.integers(0, len(src), 2 * n_mir)] if len(src) else np.zeros(0, dtype=int)
        if scene.rail is None:
            img = scene.points_xy[jj[pick]].copy()
            img[:, 1] = 2 * scene.far_wall_y - img[:, 1]
        else:  # mirrored in the wall's local tangent: in track coordinates
            img_t = scene.track_xy[jj[pick]].copy()
            img_t[:, 1] = 2 * scene.far_wall_y - img_t[:, 1]
            img = track_to_world(scene.rail, img_t)[0]
        sp = sensor[kk[pick]]
        d = img - sp[:, :2]
        r_i = np.linalg.norm(d, axis=1) + rng_false.normal(0.0, fc.mirror_roughness, len(pick))
        a_true = se2.wrap(np.arctan2(d[:, 1], d[:, 0]) - sp[:, 2])
        a_i = a_true + rng_false.normal(0.0, 1.0, len(pick)) * az_sigma(a_true)
        ok = np.flatnonzero(model.in_view(r_i, a_i))[:n_mir]
        parts.append(dict(
            scan=kk[pick][ok], range=r_i[ok], azimuth=a_i[ok], rcs=rcs_det[pick][ok] - 8.0,
            doppler=_radial_velocity(vel_s[kk[pick][ok]], a_true[ok]) + rng_false.normal(0, det.doppler_sigma, len(ok)),
            klass=np.full(len(ok), _CLASS_CODE[DetectionClass.MIRROR], dtype=np.int8), scatterer=jj[pick][ok],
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
            klass=np.full(n_cl, _CLASS_CODE[DetectionClass.CLUTTER], dtype=np.int8), scatterer=np.full(n_cl, -1),
            bounces=np.zeros(n_cl, dtype=int),
        ))
    movers = _movers(cfg, scene, gt.stamps, sensor, vel_s, model, az_sigma, rng_move)
    if movers is not None:
        parts.append(movers)
    names = list(parts[0])
    cols = {name: np.concatenate([p.pop(name) for p in parts]) for name in names}  # each part freed as it goes
    del parts
    # the sensor reports no azimuth far beyond its field of view (the reader refuses those as impossible values);
    # only families with inflated azimuth noise reach that far
    rows = np.flatnonzero(np.abs(cols["azimuth"]) <= np.radians(azimuth_limit_deg(sensor_meta)))
    if det.max_detections > 0:  # the sensor reports only the strongest clusters of a cycle
        by_rcs = np.lexsort((-cols["rcs"][rows], cols["scan"][rows]))
        sc = cols["scan"][rows][by_rcs]
        first = np.searchsorted(sc, sc, side="left")
        rows = rows[by_rcs[np.arange(len(sc)) - first < det.max_detections]]
    rows = rows[np.lexsort((cols["azimuth"][rows], cols["scan"][rows]))]
    for name in names:  # one column at a time: the log is never held twice
        cols[name] = cols[name][rows]
    scan = cols["scan"].astype(np.int64)

    if scene.rail is None:
        rail = Rail(np.zeros(2), 0.0, cfg.rail_lateral_sigma, cfg.rail_heading_sigma)
    else:
        rail = Rail(lateral_sigma=cfg.rail_lateral_sigma, heading_sigma=cfg.rail_heading_sigma,
                    points_xy=scene.rail.points_xy)
    simulated = {
        "simulator": "frontends.sim.tunnel",
        "seed": int(cfg.seed),
        "variant": cfg.motion.variant.value,
        "length": float(cfg.scene.length),
        "false_share_target": float(cfg.false.false_share),
    }
    if cfg.family:
        simulated["family"] = cfg.family
    labels = TunnelLabels(
        klass=_CLASS_NAMES[cols["klass"]], scatterer=cols["scatterer"].astype(np.int64), bounces=cols["bounces"].astype(np.int64)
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
        meta_extra={"simulated": {**simulated, "false_share": labels.false_share()}},
    )
    return TunnelSimulation(log=log, labels=labels, scene=scene, config=cfg)


# ---------------------------------------------------------------------- files
def write_tunnel_simulation(out: str | Path, sim: TunnelSimulation, force: bool = False) -> Path:
    """Write the radar log plus ``labels.csv``, ``scene.csv``, ``scene.yaml`` and ``sim_config.yaml`` into ``out``."""
    out = prepare_output_dir(out, force)
    write_radar_log(out, sim.log)
    lab = sim.labels
    write_detections_csv(out / "labels.csv", {"class": lab.klass.astype(str), "scatterer": lab.scatterer,
                                              "bounces": lab.bounces})  # written in blocks of rows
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
        "rail": {"point": [0.0, 0.0], "direction": 0.0} if sc.rail is None else {"points": sc.rail.points_xy.tolist()},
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


# ---------------------------------------------------------------------- scene families
@dataclass(frozen=True)
class TunnelFamily:
    """A named family of tunnels: seeds ``first_seed..last_seed`` (inclusive); ``draw(rng, base)`` turns the
    default configuration of a seed into the family's scene (``rng`` is seeded by the seed alone, so a seed always
    gives the same scene)."""

    name: str
    first_seed: int
    last_seed: int
    description: str
    draw: Callable[[np.random.Generator, TunnelSimConfig], TunnelSimConfig]


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _i(rng: np.random.Generator, lo: int, hi: int) -> int:
    return int(rng.integers(lo, hi + 1))


def _draw_default(rng, c):
    return c


def _draw_wide(rng, c):
    w = _u(rng, 11.0, 14.0)
    return replace(c, scene=replace(
        c.scene, width=w, pillar_y=0.75 * w, pillar_radius=_u(rng, 0.45, 0.6), pillar_spacing=_u(rng, 10.0, 18.0),
        fixture_spacing=_u(rng, 3.0, 5.0), fixture_rcs_db=_u(rng, 0.0, 6.0), rcs_sigma_db=3.0,
        n_cars=_i(rng, 4, 6), car_y=_u(rng, 4.5, 6.0)),
        false=replace(c.false, false_share=_u(rng, 0.25, 0.35)))


def _draw_narrow(rng, c):
    w = _u(rng, 6.0, 7.5)
    return replace(c, scene=replace(
        c.scene, width=w, pillar_y=w - 1.5, pillar_radius=_u(rng, 0.2, 0.3), fixture_spacing=_u(rng, 1.5, 2.0),
        bracket_fraction=_u(rng, 0.3, 0.6), n_cars=_i(rng, 1, 3), car_y=w / 2, car_length=_u(rng, 3.6, 4.2),
        car_width=1.6, n_debris=_i(rng, 15, 25)),
        false=replace(c.false, false_share=_u(rng, 0.40, 0.50)))


def _draw_parking(rng, c):
    return replace(c, scene=replace(
        c.scene, n_cars=_i(rng, 6, 10), car_yaw_deg=_u(rng, 10.0, 25.0), n_trucks=_i(rng, 1, 2),
        car_half_angle_deg=_u(rng, 50.0, 70.0), n_debris=_i(rng, 20, 40), car_rcs_db=_u(rng, 6.0, 11.0)),
        false=replace(c.false, false_share=_u(rng, 0.30, 0.45)))


def _draw_harsh(rng, c):
    return replace(c, scene=replace(
        c.scene, road_density=_u(rng, 0.1, 0.3), near_wall_spacing=_u(rng, 1.0, 2.0), near_wall_y=_u(rng, 0.4, 0.8),
        n_debris=_i(rng, 15, 30)),
        detection=replace(c.detection, azimuth_sigma_scale=_u(rng, 1.3, 1.8), max_detections=_i(rng, 14, 20),
                          mount_yaw_offset_deg=float(rng.choice([-1, 1])) * _u(rng, 3.0, 8.0),
                          mount_yaw_error_deg=_u(rng, -0.3, 0.3), rcs_fluctuation_db=_u(rng, 4.0, 5.0)),
        movers=replace(c.movers, n_people=_i(rng, 2, 4), n_vehicles=1),
        false=replace(c.false, false_share=_u(rng, 0.42, 0.50)))


def _draw_stopgo(rng, c):
    return replace(c, motion=replace(
        c.motion, cruise_speed=_u(rng, 0.3, 0.9), n_stops=_i(rng, 5, 10), stop_duration_s=_u(rng, 2.0, 6.0)),
        encoder=replace(c.encoder, scale_error=_u(rng, -0.02, 0.02), slip_episodes=_i(rng, 2, 4),
                        time_offset_s=_u(rng, 0.01, 0.04)),
        false=replace(c.false, false_share=_u(rng, 0.20, 0.40)))


def _draw_curved(rng, c):
    length = c.scene.length
    return replace(c, scene=replace(
        c.scene, curve_radius=float(rng.choice([-1, 1])) * _u(rng, 60.0, 200.0), curve_start=_u(rng, 0.0, 0.3) * length,
        curve_length=_u(rng, 0.4, 0.7) * length, width=_u(rng, 8.0, 10.0)),
        false=replace(c.false, false_share=_u(rng, 0.30, 0.45)))


FAMILIES: dict[str, TunnelFamily] = {f.name: f for f in (
    TunnelFamily("default", 0, 999, "the README tunnel: 9 m to the far wall, lamps every 2.5 m, pillars r 0.35 m "
                 "every 14 m, 3 cars, 10 oil pans, 39 % false detections, datasheet sensor", _draw_default),
    TunnelFamily("wide", 1000, 1999, "11-14 m to the far wall, lamps every 3-5 m (0-6 dBsm, spread 3 dB), thick "
                 "pillars (r 0.45-0.6 m every 10-18 m), 4-6 cars at 4.5-6 m, 25-35 % false", _draw_wide),
    TunnelFamily("narrow", 2000, 2999, "6-7.5 m to the far wall, fixtures every 1.5-2 m of which 30-60 % wide weak "
                 "brackets, thin pillars (r 0.2-0.3 m), 1-3 small cars, 15-25 pans, 40-50 % false", _draw_narrow),
    TunnelFamily("parking", 3000, 3999, "6-10 cars parked at up to 10-25 deg to the track plus 1-2 parked trucks "
                 "(10 m), 20-40 pans, car RCS 6-11 dBsm, 30-45 % false", _draw_parking),
    TunnelFamily("harsh", 4000, 4999, "weak road-surface scatterers (0.1-0.3 per m^2) and a near-wall cable tray "
                 "0.4-0.8 m in front of the rail, 2-4 walking people and a vehicle at 8 m/s, true azimuth noise "
                 "1.3-1.8x the datasheet, mount yawed 3-8 deg (calibration error up to 0.3 deg), at most 14-20 "
                 "detections per cycle, RCS fluctuation 4-5 dB, 42-50 % false", _draw_harsh),
    TunnelFamily("stopgo", 5000, 5999, "cruise 0.3-0.9 m/s with 5-10 stops of 2-6 s, encoder scale error "
                 "-2..+2 %, 2-4 slip episodes (2 s at 30-80 % of the motion), radar/encoder clock offset 10-40 ms, "
                 "20-40 % false", _draw_stopgo),
    TunnelFamily("curved", 6000, 6999, "a bend of radius 60-200 m (left or right) starting in the first 30 % of the "
                 "track over 40-70 % of it, 8-10 m to the far wall, rail given as a 1 m polyline, 30-45 % false",
                 _draw_curved),
)}


def family_config(name: str, seed: int, variant: Variant | str = Variant.STRAIGHT,
                  length: float | None = None) -> TunnelSimConfig:
    """The configuration of ``seed`` in the scene family ``name`` (:data:`FAMILIES`); ``ConfigError`` for an
    unknown family or a seed outside its range."""
    fam = FAMILIES.get(name)
    if fam is None:
        raise ConfigError(f"unknown tunnel family {name!r} (known: {', '.join(FAMILIES)})")
    if not fam.first_seed <= int(seed) <= fam.last_seed:
        raise ConfigError(f"family {name!r} has seeds {fam.first_seed}..{fam.last_seed}, got {seed}")
    base = default_config(seed, variant, length)
    cfg = fam.draw(np.random.default_rng([int(seed), 7919]), base)
    return replace(cfg, family=name)



# ---------------------------------------------------------------------- CLI (fgslam simulate tunnel)
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", help="output log directory (refused if it holds files, unless --force)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--family", choices=list(FAMILIES), default=None,
                        help="scene family (each has its own seed range; see benchmarks/results/tunnel_families.md)")
    parser.add_argument("--variant", choices=[v.value for v in Variant], default=Variant.STRAIGHT.value)
    parser.add_argument("--length", type=float, default=None, help="track length in m (default 50)")
    parser.add_argument("--false-share", type=float, default=None, help="share of false detections (default 0.39)")
    parser.add_argument("--config", default=None, help="YAML with TunnelSimConfig overrides")
    parser.add_argument("--force", action="store_true")


def run(args: argparse.Namespace) -> int:
    from fgslam.config import from_dict, load_yaml

    if args.family is not None:
        if args.config:
            raise ConfigError("--family and --config cannot be combined (a family draws its own configuration)")
        cfg = family_config(args.family, args.seed, args.variant, args.length)
    else:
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
        f"simulated tunnel ({'family ' + cfg.family + ', ' if cfg.family else ''}seed {cfg.seed}, "
        f"{cfg.motion.variant.value}, {cfg.scene.length:g} m): "
        f"{sim.log.n_scans} scans, {sim.log.n_detections} detections, false share {sim.labels.false_share():.1%} "
        f"-> {getattr(args, 'out_final', args.out)}"
    )
    return 0

