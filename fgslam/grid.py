"""2D grids shared by every map: geometry (``GridSpec``), hit counts, log-odds occupancy, and ROS map_server export.

Array layout: ``cells[iy, ix]`` (row = y index, column = x index) with row 0 at the *lowest* y. The map_server
writer flips rows so that row 0 of the PGM is the top (largest y), as map_server expects.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from fgslam.errors import InputError

__all__ = [
    "GridSpec",
    "hit_counts",
    "normalised_hits",
    "LogOddsGrid",
    "occupancy_to_trinary",
    "write_map_server",
    "read_map_server",
    "MAP_FREE",
    "MAP_OCCUPIED",
    "MAP_UNKNOWN",
]

MAP_FREE = 254
MAP_OCCUPIED = 0
MAP_UNKNOWN = 205


@dataclass(frozen=True)
class GridSpec:
    """A regular grid: ``origin_xy`` is the world position of the lower-left corner of cell (0, 0)."""

    origin_x: float
    origin_y: float
    resolution: float
    width: int  # cells along x
    height: int  # cells along y

    def __post_init__(self) -> None:
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise InputError(f"grid resolution must be positive, got {self.resolution}")
        if self.width < 1 or self.height < 1:
            raise InputError(f"grid must have at least one cell, got {self.width}x{self.height}")
        if self.width * self.height > 400_000_000:
            raise InputError(f"grid of {self.width}x{self.height} cells is too large; increase the resolution")

    @classmethod
    def around(cls, points_xy: np.ndarray, resolution: float, margin: float = 1.0) -> "GridSpec":
        """The smallest grid holding ``points_xy (N,2)`` plus ``margin`` metres on every side."""
        pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) == 0:
            raise InputError("cannot size a grid around zero finite points")
        lo = pts.min(axis=0) - margin
        hi = pts.max(axis=0) + margin
        size = np.maximum(np.ceil((hi - lo) / resolution).astype(int), 1)
        return cls(float(lo[0]), float(lo[1]), float(resolution), int(size[0]), int(size[1]))

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``: the numpy shape of arrays over this grid."""
        return (self.height, self.width)

    def cell_of(self, points_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ix, iy, inside)`` integer cell indices of ``points_xy (N,2)`` and a mask of those in the grid."""
        pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
        ix = np.floor((pts[:, 0] - self.origin_x) / self.resolution)
        iy = np.floor((pts[:, 1] - self.origin_y) / self.resolution)
        inside = (ix >= 0) & (ix < self.width) & (iy >= 0) & (iy < self.height)
        ix = np.where(inside, ix, 0).astype(np.int64)
        iy = np.where(inside, iy, 0).astype(np.int64)
        return ix, iy, inside

    def flat_index(self, points_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(flat, inside)``: row-major index ``iy * width + ix`` of each point and the inside mask."""
        ix, iy, inside = self.cell_of(points_xy)
        return iy * self.width + ix, inside

    def centers_xy(self) -> np.ndarray:
        """World coordinates of every cell centre, ``(height, width, 2)``."""
        xs = self.origin_x + (np.arange(self.width) + 0.5) * self.resolution
        ys = self.origin_y + (np.arange(self.height) + 0.5) * self.resolution
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx, gy], axis=-1)


def hit_counts(spec: GridSpec, points_xy: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(Weighted) number of points per cell, ``(height, width)`` float; points outside are ignored."""
    flat, inside = spec.flat_index(points_xy)
    w = None if weights is None else np.asarray(weights, dtype=float).reshape(-1)[inside]
    counts = np.bincount(flat[inside], weights=w, minlength=spec.width * spec.height)
    return counts.reshape(spec.shape).astype(float)


def normalised_hits(counts: np.ndarray) -> np.ndarray:
    """The seed paper's normalised hit-count grid: counts / max count, in [0, 1]."""
    counts = np.asarray(counts, dtype=float)
    top = counts.max() if counts.size else 0.0
    return counts / top if top > 0 else np.zeros_like(counts)


class LogOddsGrid:
    """Occupancy in log-odds, ``l = log(p / (1 - p))``, clamped to ``[l_min, l_max]``.

    ``update_cells`` adds an inverse-sensor-model increment per cell (vectorised, repeated cells accumulate).
    """

    def __init__(self, spec: GridSpec, l_min: float = -4.0, l_max: float = 4.0):
        if not l_min < 0 < l_max:
            raise InputError(f"log-odds clamp must satisfy l_min < 0 < l_max, got {l_min}, {l_max}")
        self.spec = spec
        self.l_min = float(l_min)
        self.l_max = float(l_max)
        self.logodds = np.zeros(spec.shape)
        self.observed = np.zeros(spec.shape, dtype=bool)

    def update_cells(self, flat_index: np.ndarray, increments: np.ndarray | float) -> None:
        """Add ``increments`` (scalar or per index) to the cells ``flat_index`` (row-major)."""
        flat = np.asarray(flat_index, dtype=np.int64).reshape(-1)
        inc = np.broadcast_to(np.asarray(increments, dtype=float), flat.shape)
        n = self.spec.width * self.spec.height
        delta = np.bincount(flat, weights=inc, minlength=n).reshape(self.spec.shape)
        seen = np.bincount(flat, minlength=n).reshape(self.spec.shape) > 0
        self.logodds = np.clip(self.logodds + delta, self.l_min, self.l_max)
        self.observed |= seen

    def update_points(self, points_xy: np.ndarray, increment: float) -> None:
        """Add ``increment`` to the cells that contain ``points_xy (N,2)``."""
        flat, inside = self.spec.flat_index(points_xy)
        self.update_cells(flat[inside], increment)

    def probability(self) -> np.ndarray:
        """Occupancy probability per cell, 0.5 where never observed."""
        return 1.0 / (1.0 + np.exp(-self.logodds))


def occupancy_to_trinary(
    probability: np.ndarray, observed: np.ndarray | None = None, occupied: float = 0.65, free: float = 0.196
) -> np.ndarray:
    """map_server trinary image values (row 0 = lowest y): occupied 0, free 254, unknown 205."""
    p = np.asarray(probability, dtype=float)
    img = np.full(p.shape, MAP_UNKNOWN, dtype=np.uint8)
    img[p >= occupied] = MAP_OCCUPIED
    img[p <= free] = MAP_FREE
    if observed is not None:
        img[~np.asarray(observed, dtype=bool)] = MAP_UNKNOWN
    return img


def write_map_server(
    stem: str | Path,
    spec: GridSpec,
    image: np.ndarray,
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
) -> tuple[Path, Path]:
    """Write ``stem.pgm`` + ``stem.yaml`` in the ROS map_server layout.

    ``image (height, width) uint8`` uses this module's row order (row 0 = lowest y); it is flipped on write so
    the PGM's first row is the top of the map. Values follow map_server's trinary convention (free 254,
    occupied 0, unknown 205) with ``negate: 0``.
    """
    img = np.asarray(image)
    if img.shape != spec.shape:
        raise InputError(f"image shape {img.shape} does not match grid {spec.shape}")
    stem = Path(stem)
    pgm = stem.with_suffix(".pgm")
    yml = stem.with_suffix(".yaml")
    Image.fromarray(np.flipud(img).astype(np.uint8), mode="L").save(pgm)
    meta = {
        "image": pgm.name,
        "mode": "trinary",
        "resolution": float(spec.resolution),
        "origin": [float(spec.origin_x), float(spec.origin_y), 0.0],
        "negate": 0,
        "occupied_thresh": float(occupied_thresh),
        "free_thresh": float(free_thresh),
    }
    yml.write_text(yaml.safe_dump(meta, sort_keys=False), encoding="utf-8")
    return pgm, yml


def read_map_server(yaml_path: str | Path) -> tuple[GridSpec, np.ndarray]:
    """Read a map_server YAML + image back into ``(spec, image)`` with row 0 = lowest y."""
    yaml_path = Path(yaml_path)
    if not yaml_path.is_file():
        raise InputError("map YAML not found", path=yaml_path)
    try:
        meta = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise InputError(f"invalid YAML: {str(exc).splitlines()[0]}", path=yaml_path) from None
    for key in ("image", "resolution", "origin"):
        if not isinstance(meta, dict) or key not in meta:
            raise InputError(f"missing key {key!r}", path=yaml_path)
    img_path = yaml_path.parent / meta["image"]
    if not img_path.is_file():
        raise InputError(f"map image {meta['image']!r} not found", path=yaml_path)
    img = np.flipud(np.asarray(Image.open(img_path).convert("L")))
    spec = GridSpec(float(meta["origin"][0]), float(meta["origin"][1]), float(meta["resolution"]), img.shape[1], img.shape[0])
    return spec, img
