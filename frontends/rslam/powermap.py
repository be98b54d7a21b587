"""The R-SLAM global map: a power-weighted grid on the global lattice, with the seed paper's data-merging rule.

Per cell the map keeps the summed power ``Σ P`` over the rotations that observed it (``n_obs``) and the number of
those in which it held a target (``n_hit``: power above ``hit_level``). The merged value is

    m = (Σ P / n_obs) · n_hit / (n_hit + κ)

the mean power (new evidence is averaged into preserved evidence, so the map is also an ``n_obs``-look image) times a
confidence that grows with the number of times a target was observed at the same place (seed §III-B): a speckle
spike seen once is damped by ``1 / (1 + κ)``, a shore seen a hundred times keeps its full power.

The grid grows on demand in blocks; its lattice is anchored at world (0, 0) so every rendered ``Patch`` adds
with a plain slice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fgslam import se2
from fgslam.errors import InputError
from fgslam.grid import MAP_FREE, MAP_OCCUPIED, MAP_UNKNOWN, GridSpec
from frontends.rslam._kernels import add_map_nearest, box_mean, merge_patch, merge_patch_upsampled

__all__ = ["PowerMapConfig", "PowerMap"]

_BLOCK = 256  # growth quantum in cells (a multiple of every pyramid factor used by the matcher)


@dataclass(frozen=True)
class PowerMapConfig:
    """``resolution`` m/cell (the paper's 20 cm); ``hit_level`` dB above the floor that counts as a target;
    ``confidence_k`` the κ of the merging rule; ``occupied_level`` merged value (same unit) exported as occupied."""

    resolution: float = 0.2
    hit_level: float = 12.0
    confidence_k: float = 2.0
    occupied_level: float = 10.0

    def __post_init__(self) -> None:
        for name in ("resolution", "hit_level", "confidence_k", "occupied_level"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"map.{name} must be a positive number, got {v!r}")


class PowerMap:
    """Growing power grid. Arrays are indexed ``[iy - oy, ix - ox]`` with ``(ix, iy)`` global cell indices."""

    def __init__(self, config: PowerMapConfig | None = None):
        self.config = config or PowerMapConfig()
        self.resolution = self.config.resolution
        self.ox = 0
        self.oy = 0
        self.sum = np.zeros((0, 0), np.float32)
        self.n_obs = np.zeros((0, 0), np.uint16)
        self.n_hit = np.zeros((0, 0), np.uint16)
        self.value = np.zeros((0, 0), np.float32)
        self.n_updates = 0
        self._cache: dict = {}  # derived images of ``value`` (pyramid levels, box means), valid for one version

    @property
    def shape(self) -> tuple[int, int]:
        return self.sum.shape

    def _ensure(self, gx0: int, gy0: int, gx1: int, gy1: int) -> None:
        """Grow so that global cells ``[gx0, gx1) x [gy0, gy1)`` are inside."""
        h, w = self.sum.shape
        if h and gx0 >= self.ox and gy0 >= self.oy and gx1 <= self.ox + w and gy1 <= self.oy + h:
            return
        if h == 0:
            nx0, ny0, nx1, ny1 = gx0, gy0, gx1, gy1
        else:
            nx0, ny0 = min(gx0, self.ox), min(gy0, self.oy)
            nx1, ny1 = max(gx1, self.ox + w), max(gy1, self.oy + h)
        nx0 = (nx0 // _BLOCK - 1) * _BLOCK
        ny0 = (ny0 // _BLOCK - 1) * _BLOCK
        nx1 = (-(-nx1 // _BLOCK) + 1) * _BLOCK
        ny1 = (-(-ny1 // _BLOCK) + 1) * _BLOCK
        if (nx1 - nx0) * (ny1 - ny0) > 400_000_000:
            raise InputError("power map would exceed 4e8 cells; use a coarser map.resolution")
        arrays = []
        for old in (self.sum, self.n_obs, self.n_hit, self.value):
            new = np.zeros((ny1 - ny0, nx1 - nx0), old.dtype)
            if h:
                new[self.oy - ny0 : self.oy - ny0 + h, self.ox - nx0 : self.ox - nx0 + w] = old
            arrays.append(new)
        self.sum, self.n_obs, self.n_hit, self.value = arrays
        self._cache = {}
        self.ox, self.oy = nx0, ny0

    def add(self, patch) -> None:
        """Merge one rendered rotation (a ``render.Patch`` on this map's lattice, or on a lattice an integer
        ``n`` times coarser, which is then read bilinearly at every map cell: the rotation's 1 m range bins and 1°
        rows hold no 0.2 m detail beyond ~12 m, and rendering at 0.4 m costs a quarter)."""
        ratio = patch.resolution / self.resolution
        n = int(round(ratio))
        if n < 1 or abs(ratio - n) > 1e-6:
            raise InputError(f"patch resolution {patch.resolution} is not a multiple of the map resolution "
                             f"{self.resolution}")
        S0, S1 = patch.values.shape
        gx0, gy0 = patch.gx0 * n, patch.gy0 * n
        self._ensure(gx0, gy0, gx0 + S1 * n, gy0 + S0 * n)
        if n == 1:
            merge_patch(patch.values, patch.observed, self.sum, self.n_obs, self.n_hit, self.value,
                        gy0 - self.oy, gx0 - self.ox, np.float32(self.config.hit_level),
                        np.float32(self.config.confidence_k))
        else:
            merge_patch_upsampled(patch.values, patch.observed, n, self.sum, self.n_obs, self.n_hit, self.value,
                                  gy0 - self.oy, gx0 - self.ox, np.float32(self.config.hit_level),
                                  np.float32(self.config.confidence_k))
        self.n_updates += 1
        self._cache = {}

    def add_map(self, other: "PowerMap", pose_xyt: np.ndarray) -> None:
        """Merge the evidence of ``other`` (a map in the frame of ``pose_xyt``, e.g. a submap in its anchor's frame)
        into this map: every cell of this lattice under the moved footprint takes the counts of the ``other`` cell
        its centre falls in (nearest neighbour, ≤ half a cell of blur), then the merging rule is re-evaluated."""
        if abs(other.resolution - self.resolution) > 1e-9:
            raise InputError(f"map resolution {other.resolution} != {self.resolution}")
        if other.n_updates == 0:
            return
        spec, sl = other.extent()
        res = self.resolution
        x0, y0 = spec.origin_x, spec.origin_y
        x1, y1 = x0 + spec.width * res, y0 + spec.height * res
        pose = np.asarray(pose_xyt, dtype=float)
        corners = se2.transform_points(pose, np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]]))
        gx0, gy0 = np.floor(corners.min(axis=0) / res).astype(int) - 1
        gx1, gy1 = np.ceil(corners.max(axis=0) / res).astype(int) + 1
        self._ensure(int(gx0), int(gy0), int(gx1), int(gy1))
        add_map_nearest(self.sum, self.n_obs, self.n_hit, self.value, self.oy, self.ox, int(gy0), int(gx0), int(gy1),
                        int(gx1), res, math.cos(pose[2]), math.sin(pose[2]), float(pose[0]), float(pose[1]),
                        other.sum, other.n_obs, other.n_hit, other.oy, other.ox, np.float32(self.config.confidence_k))
        self.n_updates += other.n_updates
        self._cache = {}

    def copy(self) -> "PowerMap":
        out = PowerMap(self.config)
        out.ox, out.oy, out.n_updates = self.ox, self.oy, self.n_updates
        out.sum, out.n_obs, out.n_hit, out.value = (a.copy() for a in (self.sum, self.n_obs, self.n_hit, self.value))
        return out

    def values_at(self, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """Merged values at integer global cells (0 outside the grid)."""
        h, w = self.value.shape
        ix = np.asarray(gx) - self.ox
        iy = np.asarray(gy) - self.oy
        inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        out = np.zeros(np.shape(ix), np.float32)
        out[inside] = self.value[iy[inside], ix[inside]]
        return out

    def _derived(self, kind: str, n: int) -> np.ndarray:
        """``value`` block-averaged by ``n`` (``"pyramid"``, lattice origin ``(ox/n, oy/n)``) or box-averaged over
        ``n x n`` cells starting at each cell (``"box"``), computed once per version of the map: a submap is the
        reference of ~L matches after its last merge."""
        key = (kind, n)
        if key not in self._cache:
            h, w = self.value.shape
            if kind == "pyramid":
                self._cache[key] = self.value.reshape(h // n, n, w // n, n).mean(axis=(1, 3))
            else:
                out = np.empty_like(self.value)
                box_mean(self.value, n, out)
                self._cache[key] = out
        return self._cache[key]

    def crop(self, gx0: int, gy0: int, width: int, height: int, factor: int = 1, box: int = 1) -> np.ndarray:
        """Merged values of global cells ``[gx0, gx0 + width·factor) x [gy0, ...)`` block-averaged by ``factor``
        (``(height, width) float32``, zeros outside the grid). With ``box > 1`` (and ``factor == 1``) each value is
        the mean of the ``box x box`` cells starting at that cell."""
        W, H = width * factor, height * factor
        h, w = self.value.shape
        src, ox, oy, f = self.value, self.ox, self.oy, 1
        if box > 1:
            if factor != 1:
                raise InputError("crop: box and factor cannot be combined")
            src = self._derived("box", box)
        elif factor > 1 and gx0 % factor == 0 and gy0 % factor == 0 and _BLOCK % factor == 0:
            # the growth blocks keep the origin on the coarse lattice: read the cached pyramid level
            src, ox, oy, f = self._derived("pyramid", factor), self.ox // factor, self.oy // factor, factor
            gx0, gy0, W, H, h, w = gx0 // f, gy0 // f, width, height, h // f, w // f
        out = np.zeros((H, W), np.float32)
        x0, y0 = max(gx0, ox), max(gy0, oy)
        x1, y1 = min(gx0 + W, ox + w), min(gy0 + H, oy + h)
        if x1 > x0 and y1 > y0:
            out[y0 - gy0 : y1 - gy0, x0 - gx0 : x1 - gx0] = src[y0 - oy : y1 - oy, x0 - ox : x1 - ox]
        if factor > 1 and f == 1:
            out = out.reshape(height, factor, width, factor).mean(axis=(1, 3))
        return out

    # ------------------------------------------------------------------ export
    def extent(self) -> tuple[GridSpec, tuple[slice, slice]]:
        """Grid spec of the observed part of the map and the array slices that hold it."""
        rows = np.flatnonzero(self.n_obs.any(axis=1))
        cols = np.flatnonzero(self.n_obs.any(axis=0))
        if len(rows) == 0:
            raise InputError("the map is empty (no rotation was merged)")
        sl = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        spec = GridSpec((self.ox + cols[0]) * self.resolution, (self.oy + rows[0]) * self.resolution,
                        self.resolution, int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1))
        return spec, sl

    def trinary(self) -> tuple[GridSpec, np.ndarray]:
        """map_server image (row 0 = lowest y): occupied where the merged value reaches ``occupied_level``,
        free where observed and lower, unknown where never observed."""
        spec, sl = self.extent()
        val = self.value[sl]
        img = np.full(val.shape, MAP_UNKNOWN, np.uint8)
        obs = self.n_obs[sl] > 0
        img[obs] = MAP_FREE
        img[obs & (val >= self.config.occupied_level)] = MAP_OCCUPIED
        return spec, img

    def grey(self) -> tuple[GridSpec, np.ndarray]:
        """Grey image of the merged power (row 0 = lowest y, 0 = no echo, 255 = the 99.9th percentile)."""
        spec, sl = self.extent()
        val = self.value[sl]
        top = float(np.percentile(val[val > 0], 99.9)) if np.any(val > 0) else 1.0
        return spec, np.clip(val / max(top, 1e-6) * 255.0, 0, 255).astype(np.uint8)
