"""2D grids shared by every map: geometry (``GridSpec``), hit counts, log-odds occupancy, and ROS map_server export.

Array layout: ``cells[iy, ix]`` (row = y index, column = x index) with row 0 at the *lowest* y. The map_server
writer flips rows so that row 0 of the PGM is the top (largest y), as map_server expects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from fgslam.errors import InputError

__all__ = [
    "GridSpec",
    "finite_bounds",
    "merge_bounds",
    "hit_counts",
    "normalised_hits",
    "LogOddsGrid",
    "RayMap",
    "MapImages",
    "occupancy_to_trinary",
    "write_map_server",
    "write_map_server_yaml",
    "read_map_server",
    "write_map_png",
    "MAP_FREE",
    "MAP_OCCUPIED",
    "MAP_UNKNOWN",
    "InverseSensorModel",
    "beam_cells",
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
        return cls.around_bounds(*finite_bounds(points_xy), resolution, margin)

    @classmethod
    def around_bounds(cls, lo_xy: np.ndarray | None, hi_xy: np.ndarray | None, resolution: float,
                      margin: float = 1.0) -> "GridSpec":
        """:meth:`around` from the points' per-axis minimum ``lo_xy (2,)`` and maximum ``hi_xy (2,)`` (None: no
        finite point), so a grid can be sized from points seen in chunks (:func:`finite_bounds` of each chunk,
        merged with :func:`merge_bounds`): the same numbers as :meth:`around` on all of them."""
        if lo_xy is None:
            raise InputError("cannot size a grid around zero finite points")
        lo = np.asarray(lo_xy, dtype=float) - margin
        hi = np.asarray(hi_xy, dtype=float) + margin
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


def finite_bounds(points_xy: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Per-axis ``(min (2,), max (2,))`` of the finite rows of ``points_xy (N,2)``; ``(None, None)`` if there are none."""
    pts = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        return None, None
    return pts.min(axis=0), pts.max(axis=0)


def merge_bounds(a: tuple, b: tuple) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The bounds of the union of two point sets given their :func:`finite_bounds`."""
    if a[0] is None:
        return b
    if b[0] is None:
        return a
    return np.minimum(a[0], b[0]), np.maximum(a[1], b[1])


def hit_counts(spec: GridSpec, points_xy: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(Weighted) number of points per cell, ``(height, width)`` float; points outside are ignored."""
    flat, inside = spec.flat_index(points_xy)
    w = None if weights is None else np.asarray(weights, dtype=float).reshape(-1)[inside]
    counts = np.bincount(flat[inside], weights=w, minlength=spec.width * spec.height)
    return counts.reshape(spec.shape).astype(float, copy=False)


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
        # in place on one grid-sized buffer (a 2 km tunnel map has ~7 M cells: each temporary is ~56 MB)
        delta = np.bincount(flat, weights=inc, minlength=n).astype(float, copy=False).reshape(self.spec.shape)
        delta += self.logodds
        self.logodds = np.clip(delta, self.l_min, self.l_max, out=delta)
        self.observed.reshape(-1)[flat] = True

    def update_rays(self, origins_xy: np.ndarray, points_xy: np.ndarray, weights: np.ndarray, miss: float, hit: float,
                    max_ray: float) -> None:
        """Rays from ``origins_xy (N,2)`` to the detections ``points_xy (N,2)`` with ``weights (N,)``: ``-miss * w``
        on the free cells along each ray (sampled every cell from half a cell out, stopping one cell before the
        hit, at most ``max_ray`` m), then ``+hit * w`` on each hit cell (two clamped updates, as two
        :meth:`update_cells` calls on every sample at once would do).

        The samples are never built (issue 16: a tunnel run's rays hold millions of samples, ~0.23 MB per scan): a
        compiled loop adds each sample to one grid-sized buffer in sample order, the order in which one
        ``bincount`` over all samples sums them, so the result is the all-at-once update bit for bit (no fastmath)
        in O(cells) memory."""
        o = np.ascontiguousarray(origins_xy, dtype=float).reshape(-1, 2)
        p = np.ascontiguousarray(points_xy, dtype=float).reshape(-1, 2)
        w = np.broadcast_to(np.asarray(weights, dtype=float), (len(p),))
        if len(o) != len(p):
            raise InputError(f"update_rays: {len(o)} origins but {len(p)} points")
        res = self.spec.resolution
        dist = np.linalg.norm(p - o, axis=1)
        n_steps = np.maximum((np.minimum(dist, max_ray) / res).astype(np.int64) - 1, 0)
        if n_steps.sum() > 0:
            n = self.spec.width * self.spec.height
            delta = np.zeros(n)
            seen = np.zeros(n, dtype=bool)
            _numba_ray_kernel()(o, np.ascontiguousarray(p - o), np.maximum(dist, 1e-9), n_steps,
                                np.ascontiguousarray(-miss * w), float(res), self.spec.origin_x, self.spec.origin_y,
                                res, self.spec.width, self.spec.height, delta, seen)
            delta += self.logodds.reshape(-1)
            self.logodds = np.clip(delta, self.l_min, self.l_max, out=delta).reshape(self.spec.shape)
            self.observed |= seen.reshape(self.spec.shape)
        flat, inside = self.spec.flat_index(p)
        self.update_cells(flat[inside], hit * w[inside])

    def update_points(self, points_xy: np.ndarray, increment: float) -> None:
        """Add ``increment`` to the cells that contain ``points_xy (N,2)``."""
        flat, inside = self.spec.flat_index(points_xy)
        self.update_cells(flat[inside], increment)

    def update_beams(
        self,
        origins_xy: np.ndarray,
        bearings: np.ndarray,
        ranges: np.ndarray,
        half_widths: np.ndarray | float,
        model: "InverseSensorModel",
    ) -> None:
        """Classic inverse sensor model (Elfes 1989; Thrun et al. 2005, Table 9.2) for wide range-only beams.

        Beam ``i`` starts at ``origins_xy[i]`` with direction ``bearings[i]`` (rad), angular half-width
        ``half_widths[i]`` (rad; 0 = a ray) and measured range ``ranges[i]``. See :func:`beam_cells`.
        """
        flat, inc = beam_cells(self.spec, origins_xy, bearings, ranges, half_widths, model)
        self.update_cells(flat, inc)

    def probability(self) -> np.ndarray:
        """Occupancy probability per cell, 0.5 where never observed."""
        return self.probability_of(self.logodds)

    @staticmethod
    def probability_of(logodds: np.ndarray) -> np.ndarray:
        """``1 / (1 + exp(-l))`` of an array of log-odds."""
        p = np.negative(logodds)  # in place after this copy: one array of the input's size
        np.exp(p, out=p)
        p += 1.0
        return np.divide(1.0, p, out=p)


@dataclass(frozen=True)
class MapImages:
    """The map outputs of a run, ``uint8 (height, width)`` in this module's row order: ``occupancy`` (map_server
    trinary of the log-odds map, :func:`occupancy_to_trinary`), ``hits`` (``round(254 (1 - normalised hits))``:
    0 = most hits) and ``grey`` (``round(255 (1 - p))``, drawn in map.png)."""

    spec: GridSpec
    occupancy: np.ndarray
    hits: np.ndarray
    grey: np.ndarray


class RayMap:
    """The sums behind :meth:`LogOddsGrid.update_rays` (one call on every ray of a run) and :func:`hit_counts` (of
    the same hits), added to chunk by chunk, with the clamps applied once at the end (issue 16).

    The all-at-once map is ``clip(clip(M) + H)`` with ``M`` the sum of every free-space increment of a cell and
    ``H`` that of its hits, each summed in ray order (the compiled loop and ``bincount`` add in order), so summing
    chunks of rays, in order, into the same buffers and clamping at the end gives the same grid bit for bit. While
    every weight is exactly 1 (the csm run: no revision) the buffers are sample / hit counts: a cell's sum of ``n``
    equal increments is then the ``n``-th prefix sum of that increment, which :func:`numpy.cumsum` (a sequential
    sum) gives exactly. The counts are ``uint16`` (4 bytes per cell for both, instead of 25) while no count can
    pass 65,535, and become ``int32`` (the same integers) once one could; the first weight other than 1 (or a
    run whose samples could overflow ``int32``) turns them into the float64 sums from that point on, exactly."""

    def __init__(self, spec: GridSpec, miss: float, hit: float, max_ray: float):
        self.spec = spec
        self.miss, self.hit, self.max_ray = float(miss), float(hit), float(max_ray)
        n = spec.width * spec.height
        self._miss_n = np.zeros(n, dtype=np.uint16)  # count mode: samples / hits per cell (int32 once needed)
        self._hit_n = np.zeros(n, dtype=np.uint16)
        self._miss_top = 0  # an upper bound of the largest sample count while they are uint16
        self._n_added = 0  # samples + hits so far: below 2^31, no cell count can overflow int32
        self._miss_sum = self._hit_sum = self._weight_sum = self._seen = None  # float mode

    @property
    def counting(self) -> bool:
        """True while the buffers are unit-weight counts."""
        return self._miss_sum is None

    def add(self, origins_xy: np.ndarray, points_xy: np.ndarray, weights: np.ndarray) -> None:
        """Rays from ``origins_xy (N,2)`` to ``points_xy (N,2)`` with ``weights (N,)`` (> 0), after every earlier
        call's rays (the order matters to the float sums only)."""
        o = np.ascontiguousarray(origins_xy, dtype=float).reshape(-1, 2)
        p = np.ascontiguousarray(points_xy, dtype=float).reshape(-1, 2)
        w = np.broadcast_to(np.asarray(weights, dtype=float), (len(p),))
        if len(o) != len(p):
            raise InputError(f"RayMap.add: {len(o)} origins but {len(p)} points")
        if np.any(~(w > 0)):
            raise InputError("RayMap.add: weights must be > 0 (leave the others out)")
        res = self.spec.resolution
        dist = np.linalg.norm(p - o, axis=1)
        n_steps = np.maximum((np.minimum(dist, self.max_ray) / res).astype(np.int64) - 1, 0)
        self._n_added += int(n_steps.sum()) + len(p)
        if self.counting and (np.any(w != 1.0) or self._n_added >= 2**31 - 1):
            self._to_sums()
        flat, inside = self.spec.flat_index(p)
        flat = flat[inside]
        if n_steps.sum() > 0:
            args = (o, np.ascontiguousarray(p - o), np.maximum(dist, 1e-9), n_steps)
            grid = (float(res), self.spec.origin_x, self.spec.origin_y, res, self.spec.width, self.spec.height)
            if self.counting:
                self._count_samples(args, grid)
            else:
                _numba_ray_kernel()(*args, np.ascontiguousarray(-self.miss * w), *grid, self._miss_sum, self._seen)
        if self.counting:
            cells, n_hits = np.unique(flat, return_counts=True)  # the counts np.add.at(_hit_n, flat, 1) would add
            total = self._hit_n[cells] + n_hits  # int64
            if len(total) and total.max() > _U16_MAX:
                self._hit_n = self._hit_n.astype(np.int32)
            self._hit_n[cells] = total
        else:
            wi = w[inside]
            np.add.at(self._hit_sum, flat, self.hit * wi)  # in order, as bincount sums
            np.add.at(self._weight_sum, flat, wi)

    def _count_samples(self, args: tuple, grid: tuple) -> None:
        """The free-space samples of rays ``args = (o, d, lengths, n_steps)`` counted into ``_miss_n``. While it is
        ``uint16``, in batches that cannot overflow it: a ray's samples are one cell apart along it and a cell's
        chord is at most √2 cells, so a ray adds at most 2 to a cell and a batch of ``m`` rays at most ``2 m`` to
        the largest count; when not even a batch of 1,024 rays fits, the counts become ``int32``."""
        kernel = _numba_ray_count_kernel()
        n = len(args[0])
        i = 0
        while i < n:
            j = n
            if self._miss_n.dtype == np.uint16:
                room = (_U16_MAX - self._miss_top) // 2
                if room < min(n - i, 1024):
                    self._miss_top = int(self._miss_n.max())  # the bound was loose: the largest count itself
                    room = (_U16_MAX - self._miss_top) // 2
                if room < min(n - i, 1024):
                    self._miss_n = self._miss_n.astype(np.int32)
                else:
                    j = min(n, i + room)
                    self._miss_top += 2 * (j - i)
            kernel(*(a[i:j] for a in args), *grid, self._miss_n)
            i = j

    def _to_sums(self) -> None:
        """Count mode -> float sums: each count becomes the exact sum of that many unit-weight increments."""
        self._miss_sum = _prefix_sums(-self.miss, int(self._miss_n.max()))[self._miss_n]
        self._hit_sum = _prefix_sums(self.hit, int(self._hit_n.max()))[self._hit_n]
        self._weight_sum = self._hit_n.astype(float)
        self._seen = self._miss_n > 0
        self._miss_n = self._hit_n = None

    def _rows(self, r0: int, r1: int):
        """``(M, H, hit weights, observed)`` of grid rows ``r0:r1``, flat."""
        a, b = r0 * self.spec.width, r1 * self.spec.width
        if self.counting:
            m, h = self._miss_n[a:b], self._hit_n[a:b]
            return (self._miss_table[m], self._hit_table[h], h.astype(float), (m > 0) | (h > 0))
        return (self._miss_sum[a:b], self._hit_sum[a:b], self._weight_sum[a:b],
                self._seen[a:b] | (self._weight_sum[a:b] > 0))

    def _prepare(self) -> None:
        if self.counting:
            self._miss_table = _prefix_sums(-self.miss, int(self._miss_n.max()))
            self._hit_table = _prefix_sums(self.hit, int(self._hit_n.max()))

    def _logodds_rows(self, r0: int, r1: int, l_min: float, l_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m, h, wsum, observed = self._rows(r0, r1)
        # LogOddsGrid: the free-space update clamps (m + 0), then the hits add onto it and clamp again
        lo = np.clip(m + 0.0, l_min, l_max)
        lo = np.clip(h + lo, l_min, l_max)
        return lo, wsum, observed

    def logodds_grid(self, l_min: float = -4.0, l_max: float = 4.0) -> tuple[np.ndarray, LogOddsGrid]:
        """``(hit counts (H,W) float, LogOddsGrid)``: :func:`hit_counts` of the hits and the log-odds grid after
        one :meth:`LogOddsGrid.update_rays` call on every ray added."""
        self._prepare()
        grid = LogOddsGrid(self.spec, l_min, l_max)
        lo, wsum, observed = self._logodds_rows(0, self.spec.height, l_min, l_max)
        grid.logodds = lo.reshape(self.spec.shape)
        grid.observed = observed.reshape(self.spec.shape)
        return wsum.reshape(self.spec.shape), grid

    def images(self, l_min: float = -4.0, l_max: float = 4.0, block_cells: int = 1 << 16) -> MapImages:
        """The :class:`MapImages` of :meth:`logodds_grid` (same numbers), computed ``block_cells`` cells at a time
        so no float grid of the whole map is ever built."""
        spec = self.spec
        occ, hits, grey = (np.empty(spec.shape, dtype=np.uint8) for _ in range(3))
        for r0, r1, o, h, g in self._image_blocks(l_min, l_max, block_cells):
            occ[r0:r1], hits[r0:r1], grey[r0:r1] = o, h, g
        return MapImages(spec, occ, hits, grey)

    def write_images(self, map_pgm: str | Path, hits_pgm: str | Path, l_min: float = -4.0, l_max: float = 4.0,
                     block_cells: int = 1 << 16) -> np.ndarray:
        """``map_pgm`` and ``hits_pgm``: the binary PGMs :func:`write_map_server` writes of :meth:`images`'
        ``occupancy`` and ``hits`` (the same bytes: PIL's ``P5`` header, rows from the top of the map), written block
        by block from the top row down, so neither whole image exists (2 bytes per cell less at the map's peak).
        Returns ``grey (height, width) uint8`` (for map.png)."""
        spec = self.spec
        grey = np.empty(spec.shape, dtype=np.uint8)
        header = b"P5\n%d %d\n255\n" % (spec.width, spec.height)
        with open(map_pgm, "wb") as fo, open(hits_pgm, "wb") as fh:
            fo.write(header)
            fh.write(header)
            for r0, r1, o, h, g in self._image_blocks(l_min, l_max, block_cells, top_down=True):
                fo.write(np.ascontiguousarray(o[::-1]).tobytes())
                fh.write(np.ascontiguousarray(h[::-1]).tobytes())
                grey[r0:r1] = g
        return grey

    def _image_blocks(self, l_min: float, l_max: float, block_cells: int, top_down: bool = False):
        """``(r0, r1, occupancy, hits, grey)`` of grid rows ``r0:r1`` (``uint8 (r1 - r0, width)`` each, this module's
        row order), ``block_cells`` cells at a time, from row 0 up (``top_down``: from the last block down)."""
        self._prepare()
        spec = self.spec
        top = float(self._hit_n.max()) if self.counting else float(self._weight_sum.max(initial=0.0))
        rows = max(1, block_cells // spec.width)
        starts = range(0, spec.height, rows)
        for r0 in (reversed(starts) if top_down else starts):
            r1 = min(r0 + rows, spec.height)
            lo, wsum, observed = self._logodds_rows(r0, r1, l_min, l_max)
            p = LogOddsGrid.probability_of(lo)
            occ = occupancy_to_trinary(p, observed).reshape(r1 - r0, spec.width)
            grey = np.round(255.0 * (1.0 - p)).astype(np.uint8).reshape(r1 - r0, spec.width)
            norm = wsum / top if top > 0 else np.zeros_like(wsum)
            hits = np.round(254.0 * (1.0 - norm)).astype(np.uint8).reshape(r1 - r0, spec.width)
            yield r0, r1, occ, hits, grey


_U16_MAX = int(np.iinfo(np.uint16).max)


def _prefix_sums(increment: float, n: int = 0) -> np.ndarray:
    """``[0, x, x + x, ...]`` up to ``n`` terms, each summed in order (``numpy.cumsum`` is sequential)."""
    out = np.zeros(n + 1)
    out[1:] = np.cumsum(np.full(n, float(increment)))
    return out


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
    Image.fromarray(np.flipud(img).astype(np.uint8), mode="L").save(stem.with_suffix(".pgm"))
    return write_map_server_yaml(stem, spec, occupied_thresh, free_thresh)


def write_map_server_yaml(stem: str | Path, spec: GridSpec, occupied_thresh: float = 0.65,
                          free_thresh: float = 0.196) -> tuple[Path, Path]:
    """``stem.yaml`` of :func:`write_map_server` alone (``stem.pgm`` written elsewhere, e.g. by
    :meth:`RayMap.write_images`); returns ``(stem.pgm, stem.yaml)``."""
    stem = Path(stem)
    pgm = stem.with_suffix(".pgm")
    yml = stem.with_suffix(".yaml")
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


def write_map_png(
    path: str | Path,
    spec: GridSpec,
    grey: np.ndarray,
    tracks: tuple = (),
    min_width: int = 1600,
    max_side: int = 6000,
) -> Path:
    """``grey (height, width) uint8`` (this module's row order, row 0 = lowest y) as an RGB PNG with the top at the
    largest y, magnified by an integer factor to at least ``min_width`` pixels (shrunk to at most ``max_side``),
    each track ``(poses_xy (N,2) world, (r, g, b), label)`` drawn over it in order (the first one wider, so a
    later one on top of it stays visible), a legend and a scale bar.

    Drawn with PIL, not matplotlib: importing and laying out a matplotlib figure cost about a second per run."""
    from PIL import ImageDraw

    img = Image.fromarray(np.flipud(np.asarray(grey, dtype=np.uint8)), mode="L")
    w, h = img.size
    scale = float(max(1, math.ceil(min_width / max(w, 1))))
    if max(w, h) * scale > max_side:
        scale = max_side / max(w, h)
    if scale != 1.0:
        img = img.resize((max(1, int(round(w * scale))), max(1, int(round(h * scale)))), Image.NEAREST)
    # RGB after the resize: nearest-neighbour picks whole pixels, so the pixels are those of resizing the RGB image,
    # without an RGB copy of the whole map (4 bytes per cell in PIL; a shrunk 2 km map is 3 % of its cells)
    img = img.convert("RGB")
    draw = ImageDraw.Draw(img)
    thin = max(1, int(round(scale)))
    for i, (xy, rgb, _) in enumerate(tracks):
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        px = (xy[:, 0] - spec.origin_x) / spec.resolution * scale
        py = img.size[1] - (xy[:, 1] - spec.origin_y) / spec.resolution * scale
        if len(xy) > 1:
            wide = i == 0 and len(tracks) > 1
            draw.line(list(zip(px.tolist(), py.tolist())), fill=tuple(rgb), width=3 * thin if wide else thin)
    if tracks:
        draw.rectangle((2, 2, 12 + 7 * max(len(str(t[2])) for t in tracks), 6 + 12 * len(tracks)), fill=(255, 255, 255))
    for i, (_, rgb, label) in enumerate(tracks):
        draw.text((6, 4 + 12 * i), str(label), fill=tuple(rgb))
    # scale bar: the largest 1-2-5 length up to an eighth of the width
    px_per_m = scale / spec.resolution
    target = img.size[0] / 8.0 / px_per_m
    bar = max(v * 10.0**e for e in range(-3, 6) for v in (1, 2, 5) if v * 10.0**e <= max(target, 1e-3))
    y0, x0 = img.size[1] - 8, 8
    draw.rectangle((x0 - 4, y0 - 16, x0 + bar * px_per_m + 4, y0 + 4), fill=(255, 255, 255))
    draw.line((x0, y0, x0 + bar * px_per_m, y0), fill=(0, 0, 0), width=2)
    draw.text((x0, y0 - 14), f"{bar:g} m", fill=(0, 0, 0))
    img.save(path)
    return Path(path)


def read_map_server(yaml_path: str | Path) -> tuple[GridSpec, np.ndarray]:
    """Read a map_server YAML + image back into ``(spec, image)`` with row 0 = lowest y."""
    yaml_path = Path(yaml_path)
    if not yaml_path.exists():
        raise InputError("map YAML not found", path=yaml_path)
    from fgslam.io.safe import get_number, get_numbers, load_yaml_file

    meta = load_yaml_file(yaml_path)
    for key in ("image", "resolution", "origin"):
        if not isinstance(meta, dict) or key not in meta:
            raise InputError(f"missing key {key!r}", path=yaml_path)
    if not isinstance(meta["image"], str) or not meta["image"]:
        raise InputError(f"field 'image' must be a file name, got {meta['image']!r}", path=yaml_path)
    resolution = get_number(meta, "resolution", "map", yaml_path, positive=True)
    origin = meta["origin"]
    if not isinstance(origin, list) or len(origin) not in (2, 3):
        raise InputError(f"field 'origin' must be [x, y] or [x, y, yaw], got {origin!r}", path=yaml_path)
    origin = get_numbers(origin, "origin", yaml_path)
    img_path = yaml_path.parent / meta["image"]
    if not img_path.is_file():
        raise InputError(f"map image {meta['image']!r} not found", path=yaml_path)
    try:
        with Image.open(img_path) as im:
            if im.size[0] * im.size[1] > 400_000_000:  # GridSpec's limit, checked before decoding
                raise InputError(f"map image of {im.size[0]}x{im.size[1]} pixels is too large", path=img_path)
            img = np.flipud(np.asarray(im.convert("L")))
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise InputError(f"cannot read map image: {' '.join(str(exc).split())}", path=img_path) from None
    spec = GridSpec(origin[0], origin[1], resolution, img.shape[1], img.shape[0])
    return spec, img


@dataclass(frozen=True)
class InverseSensorModel:
    """Log-odds increments of the classic inverse range-sensor model: cells of the beam's sector nearer than
    ``range - thickness/2`` get ``l_free``; cells within ``±thickness/2`` of the measured range get ``l_occ``
    (spread over the arc: ``l_occ`` is divided by the number of arc cells when ``spread_occupied``, so a wide beam
    asserts "something on this arc", not "everything on this arc"); cells beyond get nothing. Beams longer than
    ``max_range`` only clear space up to ``max_range``."""

    l_occ: float = 0.85
    l_free: float = -0.4
    thickness: float = 0.2
    max_range: float = 50.0
    spread_occupied: bool = False

    def __post_init__(self) -> None:
        if not (self.l_occ > 0 and self.l_free < 0):
            raise InputError(f"inverse sensor model needs l_occ > 0 > l_free, got {self.l_occ}, {self.l_free}")
        if not (self.thickness > 0 and self.max_range > 0):
            raise InputError("inverse sensor model thickness and max_range must be positive")


def beam_cells(
    spec: GridSpec,
    origins_xy: np.ndarray,
    bearings: np.ndarray,
    ranges: np.ndarray,
    half_widths: np.ndarray | float,
    model: InverseSensorModel,
    max_samples: int = 4_000_000,
    use_numba: bool | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``(flat_index, increment)`` of the cells the inverse sensor model touches (a cell may repeat across beams).

    Each beam's sector is sampled at half-cell spacing in range and in arc length; a cell is occupied for a beam if
    any of its samples lies within ``±thickness/2`` of the range, else free if any lies nearer. Each (beam, cell)
    pair counts once. ``use_numba`` (default: when numba is importable) selects the compiled kernel, which returns
    one accumulated increment per cell; the numpy path (ragged vectorised sampling, chunks of ``max_samples``)
    returns per-(beam, cell) entries. Both give the same grid update (tested); ``benchmarks/bench_scanners.py``
    measures the gain.
    """
    o = np.asarray(origins_xy, dtype=float).reshape(-1, 2)
    th = np.asarray(bearings, dtype=float).reshape(-1)
    z = np.asarray(ranges, dtype=float).reshape(-1)
    hw = np.broadcast_to(np.asarray(half_widths, dtype=float), z.shape).astype(float)
    if not (len(o) == len(th) == len(z)):
        raise InputError(f"beams: {len(o)} origins, {len(th)} bearings, {len(z)} ranges")
    ok = np.all(np.isfinite(o), axis=1) & np.isfinite(th) & np.isfinite(z) & (z > 0) & np.isfinite(hw) & (hw >= 0)
    o, th, z, hw = o[ok], th[ok], z[ok], hw[ok]
    step = 0.5 * spec.resolution
    reach = np.minimum(z + 0.5 * model.thickness, model.max_range)
    n_r = np.ceil(reach / step).astype(np.int64) + 1
    n_a = np.ceil(2.0 * hw * reach / step).astype(np.int64) + 1
    if use_numba is None:
        use_numba = _numba_beam_kernel() is not None
    if use_numba:
        kernel = _numba_beam_kernel()
        if kernel is None:
            raise InputError("use_numba=True but numba is not installed")
        delta = np.zeros(spec.width * spec.height)
        kernel(
            delta, o, th, z, hw, reach, n_r, n_a, step, spec.origin_x, spec.origin_y, spec.resolution,
            spec.width, spec.height, 0.5 * model.thickness, model.max_range, model.l_occ, model.l_free,
            bool(model.spread_occupied),
        )
        flat = np.nonzero(delta)[0]
        return flat, delta[flat]
    per = n_r * n_a
    flats, incs = [], []
    start = 0
    n_cells = spec.width * spec.height
    while start < len(z):
        csum = np.cumsum(per[start:])
        stop = start + max(1, int(np.searchsorted(csum, max_samples, side="right")))
        b = np.arange(start, stop)
        cnt = per[b]
        beam = np.repeat(b, cnt)
        j = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        ir, ia = j // n_a[beam], j % n_a[beam]
        r = np.minimum(ir * step, reach[beam])
        ang = th[beam] + np.where(n_a[beam] > 1, (ia / np.maximum(n_a[beam] - 1, 1) * 2.0 - 1.0) * hw[beam], 0.0)
        pts = o[beam] + r[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
        flat, inside = spec.flat_index(pts)
        occ = (np.abs(r - z[beam]) <= 0.5 * model.thickness + 1e-9) & (z[beam] <= model.max_range)
        key = beam[inside] * n_cells + flat[inside]
        cls = np.where(occ[inside], 2, 1)
        order = np.lexsort((-cls, key))  # occupied first per (beam, cell)
        key, cls = key[order], cls[order]
        first = np.concatenate([[True], key[1:] != key[:-1]]) if len(key) else np.zeros(0, bool)
        key, cls = key[first], cls[first]
        kb = key // n_cells
        inc = np.where(cls == 2, model.l_occ, model.l_free)
        if model.spread_occupied and len(kb):
            n_occ = np.bincount(kb[cls == 2] - start, minlength=stop - start)
            inc = np.where(cls == 2, model.l_occ / np.maximum(n_occ[kb - start], 1), inc)
        flats.append(key % n_cells)
        incs.append(inc)
        start = stop
    if not flats:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    return np.concatenate(flats), np.concatenate(incs)


_KERNEL: list = []


def _numba_beam_kernel():
    """The compiled inverse-sensor-model kernel, or None without numba (compiled once, cached on disk)."""
    if _KERNEL:
        return _KERNEL[0]
    try:
        from fgslam._numba import numba
    except ImportError:
        _KERNEL.append(None)
        return None

    # the cell lookup is written inline: a nested jitted helper is a closure variable, and numba does not cache
    # closures over jitted functions (every process compiled this kernel again)
    @numba.njit(cache=True)
    def kernel(delta, o, th, z, hw, reach, n_r, n_a, step, ox, oy, res, width, height, half_t, zmax, l_occ, l_free, spread):
        n_cells = width * height
        stamp_occ = np.full(n_cells, -1, np.int64)
        stamp_any = np.full(n_cells, -1, np.int64)
        occ_cells = np.empty(n_cells, np.int64)
        for b in range(len(z)):
            n_occ = 0
            # pass 0: the occupied band; pass 1: free space in front of it, skipping this beam's occupied cells
            for p in range(2):
                for ir in range(n_r[b]):
                    r = min(ir * step, reach[b])
                    band = abs(r - z[b]) <= half_t + 1e-9 and z[b] <= zmax
                    if band != (p == 0):
                        continue
                    for ia in range(n_a[b]):
                        a = th[b]
                        if n_a[b] > 1:
                            a += (ia / (n_a[b] - 1) * 2.0 - 1.0) * hw[b]
                        ix = int(np.floor((o[b, 0] + r * np.cos(a) - ox) / res))
                        iy = int(np.floor((o[b, 1] + r * np.sin(a) - oy) / res))
                        if ix < 0 or iy < 0 or ix >= width or iy >= height:
                            continue
                        c = iy * width + ix
                        if p == 0:
                            if stamp_occ[c] != b:
                                stamp_occ[c] = b
                                stamp_any[c] = b
                                occ_cells[n_occ] = c
                                n_occ += 1
                        elif stamp_any[c] != b:
                            stamp_any[c] = b
                            delta[c] += l_free
                if p == 0:
                    inc = l_occ / max(n_occ, 1) if spread else l_occ
                    for k in range(n_occ):
                        delta[occ_cells[k]] += inc
        return delta

    _KERNEL.append(kernel)
    return kernel


_RAY_KERNEL = None
_RAY_COUNT_KERNEL = None


def _numba_ray_count_kernel():
    """:func:`_numba_ray_kernel`'s sample loop counting the samples per cell (``RayMap``'s unit-weight mode). The
    sample placement is written in both kernels on purpose: a shared jitted helper would be a closure variable, and
    numba does not cache closures over jitted functions (every process would compile both kernels again)."""
    global _RAY_COUNT_KERNEL
    if _RAY_COUNT_KERNEL is None:
        from fgslam._numba import numba

        @numba.njit(cache=True, nogil=True)
        def kernel(o, d, lengths, n_steps, step, ox, oy, res, width, height, count):
            for i in range(len(o)):
                for k in range(n_steps[i]):
                    frac = (k + 0.5) * step / lengths[i]
                    fx = math.floor((o[i, 0] + frac * d[i, 0] - ox) / res)
                    fy = math.floor((o[i, 1] + frac * d[i, 1] - oy) / res)
                    if fx >= 0 and fx < width and fy >= 0 and fy < height:
                        count[fy * width + fx] += 1

        _RAY_COUNT_KERNEL = kernel
    return _RAY_COUNT_KERNEL


def _numba_ray_kernel():
    """The compiled sample loop of ``LogOddsGrid.update_rays`` (no fastmath: bit-identical to numpy)."""
    global _RAY_KERNEL
    if _RAY_KERNEL is None:
        from fgslam._numba import numba

        @numba.njit(cache=True, nogil=True)
        def kernel(o, d, lengths, n_steps, inc, step, ox, oy, res, width, height, delta, seen):
            for i in range(len(o)):
                for k in range(n_steps[i]):
                    frac = (k + 0.5) * step / lengths[i]
                    fx = math.floor((o[i, 0] + frac * d[i, 0] - ox) / res)
                    fy = math.floor((o[i, 1] + frac * d[i, 1] - oy) / res)
                    if fx >= 0 and fx < width and fy >= 0 and fy < height:
                        c = fy * width + fx
                        delta[c] += inc[i]
                        seen[c] = True

        _RAY_KERNEL = kernel
    return _RAY_KERNEL
