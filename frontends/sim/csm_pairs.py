"""Simulated scan pairs with known relative pose for testing and benchmarking the correlative matcher.

Everything here is simulated (seeded ``numpy.random.Generator``): radar-like point scatterers observed with the
anisotropic polar noise of ``RadarSensorModel`` plus uniform clutter, and laser-like structured scenes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgslam import se2
from frontends.scan import Scan
from frontends.sensor import RadarSensorModel

__all__ = ["ScanPair", "radar_observe", "random_scatterers", "radar_pair", "structured_scene", "corridor_scene",
           "laser_observe"]


@dataclass(frozen=True)
class ScanPair:
    """A reference scan, a query scan and the true ``between(x_ref, x_query)``; ``clutter`` marks query clutter."""

    reference: Scan
    query: Scan
    truth: np.ndarray
    clutter: np.ndarray


def random_scatterers(rng: np.random.Generator, n: int, extent: float = 30.0) -> np.ndarray:
    """``n`` point scatterers (posts, reflectors) in front of the origin: x in [2, extent], |y| <= extent / 1.5."""
    x = rng.uniform(2.0, extent, n)
    y = rng.uniform(-extent / 1.5, extent / 1.5, n)
    return np.stack([x, y], axis=1)


def radar_observe(
    landmarks_xy: np.ndarray,
    pose_xyt: np.ndarray,
    sensor: RadarSensorModel,
    rng: np.random.Generator,
    max_points: int | None = None,
    clutter_fraction: float = 0.0,
    clutter_max_range: float = 30.0,
) -> tuple[Scan, np.ndarray, np.ndarray]:
    """Radar scan of world ``landmarks_xy`` from robot ``pose_xyt`` (sensor at the robot origin, boresight = x).

    Returns ``(scan, landmark_index, is_clutter)``; landmark index is -1 for clutter. Polar noise: range sigma and the
    azimuth-dependent sigma of ``sensor``; clutter is uniform in range (up to ``clutter_max_range``) and azimuth inside the field of view.
    """
    local = se2.transform_points(se2.inverse(pose_xyt), landmarks_xy)
    r = np.hypot(local[:, 0], local[:, 1])
    a = np.arctan2(local[:, 1], local[:, 0])
    idx = np.flatnonzero(sensor.in_view(r, a))
    if max_points is not None and len(idx) > max_points:
        idx = rng.choice(idx, max_points, replace=False)
    r, a = r[idx], a[idx]
    r = r + rng.normal(0.0, sensor.range_sigma, len(r))
    a = a + rng.normal(0.0, 1.0, len(a)) * sensor.azimuth_sigma(a)
    n_clutter = int(round(clutter_fraction * len(r) / max(1e-9, 1.0 - clutter_fraction)))
    half_fov = np.radians(sensor.fov_deg / 2.0)
    ca = rng.uniform(-half_fov, half_fov, n_clutter)
    cr = rng.uniform(1.0, np.minimum(sensor.max_range_at(ca), clutter_max_range))
    ranges = np.concatenate([r, cr])
    azimuths = np.concatenate([a, ca])
    is_clutter = np.concatenate([np.zeros(len(r), bool), np.ones(n_clutter, bool)])
    lm = np.concatenate([idx, -np.ones(n_clutter, int)])
    return Scan.from_polar(ranges, azimuths, sensor), lm, is_clutter


def radar_pair(
    rng: np.random.Generator,
    sensor: RadarSensorModel,
    truth: np.ndarray,
    n_points: int,
    clutter_fraction: float = 0.1,
    n_landmarks: int = 80,
    extent: float = 25.0,
) -> ScanPair:
    """Two radar scans of the same random scatterers: reference at the origin, query at ``truth``."""
    lm = random_scatterers(rng, n_landmarks, extent)
    ref, _, _ = radar_observe(lm, np.zeros(3), sensor, rng, None, clutter_fraction)
    qry, _, clutter = radar_observe(lm, truth, sensor, rng, n_points, clutter_fraction)
    return ScanPair(ref, qry, np.asarray(truth, float), clutter)


def _segment_points(a: np.ndarray, b: np.ndarray, spacing: float) -> np.ndarray:
    n = max(2, int(np.ceil(np.hypot(*(b - a)) / spacing)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return a[None, :] * (1 - t) + b[None, :] * t


def structured_scene(spacing: float = 0.1) -> np.ndarray:
    """A room with walls, a corner and posts (world frame, metres), sampled every ``spacing`` m."""
    segs = [
        ((-6.0, -4.0), (8.0, -4.0)),
        ((8.0, -4.0), (8.0, 5.0)),
        ((8.0, 5.0), (-6.0, 5.0)),
        ((-6.0, 5.0), (-6.0, -4.0)),
        ((2.0, 1.0), (4.0, 1.0)),
        ((4.0, 1.0), (4.0, 3.0)),
    ]
    pts = [_segment_points(np.array(a), np.array(b), spacing) for a, b in segs]
    posts = np.array([[-3.0, -2.0], [5.5, -1.5], [-2.0, 3.0], [6.0, 3.5], [0.5, -3.0]])
    return np.concatenate(pts + [posts])


def corridor_scene(length: float = 60.0, width: float = 4.0, spacing: float = 0.1) -> np.ndarray:
    """Two long parallel walls along x (a featureless corridor / tunnel), centred on the origin."""
    a = _segment_points(np.array([-length / 2, -width / 2]), np.array([length / 2, -width / 2]), spacing)
    b = _segment_points(np.array([-length / 2, width / 2]), np.array([length / 2, width / 2]), spacing)
    return np.concatenate([a, b])


def laser_observe(
    world_xy: np.ndarray, pose_xyt: np.ndarray, rng: np.random.Generator, sigma: float, max_range: float = 20.0,
    n_points: int | None = None,
) -> Scan:
    """Points of ``world_xy`` within ``max_range`` of the robot, in its frame, with isotropic noise ``sigma``."""
    local = se2.transform_points(se2.inverse(pose_xyt), world_xy)
    keep = np.hypot(local[:, 0], local[:, 1]) <= max_range
    local = local[keep]
    if n_points is not None and len(local) > n_points:
        local = local[rng.choice(len(local), n_points, replace=False)]
    return Scan(local + rng.normal(0.0, sigma, local.shape))
