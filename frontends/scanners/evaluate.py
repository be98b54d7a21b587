"""Scoring against the simulator's true geometry: occupancy-map precision/recall/F1 within a tolerance, mean
distance of occupied cells to the true walls, and point-level ghost rates."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from fgslam.errors import ConfigError
from fgslam.grid import GridSpec
from fgslam.io.hallwaylog import HallwayScene
from frontends.scanners.scene import distance_to_segments, segment_points, visible_from

__all__ = ["MapEvalConfig", "truth_distance", "truth_samples", "map_quality", "map_agreement", "point_quality"]


@dataclass(frozen=True)
class MapEvalConfig:
    """Plain map scoring. ``tolerance`` (m): an occupied cell is correct when its centre lies within ``tolerance``
    of the true geometry (no extra half-cell slack), and a true geometry sample is recalled when an occupied cell
    centre lies within ``tolerance`` of it. Precision counts EVERY occupied cell of the map (no distance limit);
    recall counts the true geometry on a line of sight within ``recall_range`` m of a scan pose (what a scan could
    have seen). ``occupied`` is the probability threshold of an occupied cell (map_server's default)."""

    tolerance: float = 0.2
    recall_range: float = 4.0
    occupied: float = 0.65
    sample_spacing: float = 0.05

    def __post_init__(self) -> None:
        if self.tolerance <= 0 or self.recall_range <= 0 or not (0.5 < self.occupied < 1) or self.sample_spacing <= 0:
            raise ConfigError("evaluation: tolerance > 0, recall_range > 0, sample_spacing > 0 and 0.5 < occupied < 1 required")

    def describe(self) -> dict:
        """The scoring rule in words and numbers (written into report.json next to the scores)."""
        return {
            "tolerance_m": self.tolerance,
            "precision_over": "every occupied cell of the map (cell centre within tolerance of the true geometry)",
            "recall_over": f"true geometry visible from a scan pose within {self.recall_range} m "
                           "(sample within tolerance of an occupied cell centre)",
            "recall_range_m": self.recall_range,
            "occupied_threshold": self.occupied,
        }


def _in_plane_points(scene: HallwayScene) -> np.ndarray:
    """Point targets in the scan plane (|z| < 5 cm); lamps above the plane are not part of a 2D map."""
    return scene.points_xyz[np.abs(scene.points_xyz[:, 2]) < 0.05, :2]


def truth_distance(points_xy: np.ndarray, scene: HallwayScene) -> np.ndarray:
    """Distance of ``points_xy (N,2)`` to the nearest true in-plane geometry (segments and point targets)."""
    d = distance_to_segments(points_xy, scene.segments_xy)
    pts = _in_plane_points(scene)
    if len(pts) and len(points_xy):
        d = np.minimum(d, cKDTree(pts).query(points_xy)[0])
    return d


def truth_samples(scene: HallwayScene, poses_xyt: np.ndarray, cfg: MapEvalConfig) -> np.ndarray:
    """True geometry samples ``(M,2)`` that a map should contain: on a line of sight within ``recall_range`` of a pose."""
    samples, _ = segment_points(scene.segments_xy, cfg.sample_spacing)
    samples = np.vstack([samples, _in_plane_points(scene)])
    keep = np.zeros(len(samples), dtype=bool)
    for p in np.asarray(poses_xyt).reshape(-1, 3):
        near = np.hypot(samples[:, 0] - p[0], samples[:, 1] - p[1]) <= cfg.recall_range
        idx = np.nonzero(near & ~keep)[0]
        keep[idx[visible_from(p[:2], samples[idx], scene.occluding_segments_xy)]] = True
    return samples[keep]


def map_quality(
    spec: GridSpec, probability: np.ndarray, scene: HallwayScene, poses_xyt: np.ndarray, cfg: MapEvalConfig
) -> dict[str, float]:
    """Precision, recall, F1 (see :class:`MapEvalConfig`), mean/median distance of occupied cells to the true
    geometry, and counts."""
    centres = spec.centers_xy().reshape(-1, 2)
    cells = centres[np.asarray(probability).reshape(-1) >= cfg.occupied]
    poses = np.asarray(poses_xyt).reshape(-1, 3)
    truth = truth_samples(scene, poses, cfg)
    if len(cells) == 0:
        return {"precision": 0.0, "recall": 0.0, "f1": 0.0, "mean_wall_distance": float("nan"),
                "median_wall_distance": float("nan"), "occupied_cells": 0, "truth_samples": int(len(truth))}
    d = truth_distance(cells, scene)
    precision = float(np.mean(d <= cfg.tolerance))
    recall = float(np.mean(cKDTree(cells).query(truth)[0] <= cfg.tolerance)) if len(truth) else float("nan")
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "precision": precision,
        "recall": recall,
        "f1": float(f1),
        "mean_wall_distance": float(np.mean(d)),
        "median_wall_distance": float(np.median(d)),
        "occupied_cells": int(len(cells)),
        "truth_samples": int(len(truth)),
    }


def map_agreement(spec: GridSpec, prob_a: np.ndarray, prob_b: np.ndarray, cfg: MapEvalConfig) -> dict[str, float]:
    """F1 of the occupied cells of map ``a`` against those of map ``b`` (cell centres within ``cfg.tolerance``)."""
    c = spec.centers_xy().reshape(-1, 2)
    ca = c[np.asarray(prob_a).reshape(-1) >= cfg.occupied]
    cb = c[np.asarray(prob_b).reshape(-1) >= cfg.occupied]
    if len(ca) == 0 or len(cb) == 0:
        return {"precision": 0.0, "recall": 0.0, "f1": 0.0}
    p = float(np.mean(cKDTree(cb).query(ca)[0] <= cfg.tolerance))
    r = float(np.mean(cKDTree(ca).query(cb)[0] <= cfg.tolerance))
    return {"precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r > 0 else 0.0}


def point_quality(points_world_xy: np.ndarray, scene: HallwayScene, tolerance: float) -> dict[str, float]:
    """Point-level scores: ``ghost_rate`` = fraction farther than ``tolerance`` from any true in-plane object (a
    target where there is none), mean and rms distance to the truth, and the count."""
    n = len(points_world_xy)
    if n == 0:
        return {"n_points": 0, "ghost_rate": float("nan"), "mean_distance": float("nan"), "rms_distance": float("nan")}
    d = truth_distance(points_world_xy, scene)
    return {
        "n_points": int(n),
        "ghost_rate": float(np.mean(d > tolerance)),
        "mean_distance": float(np.mean(d)),
        "rms_distance": float(np.sqrt(np.mean(d**2))),
    }
