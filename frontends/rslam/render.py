"""Vehicle motion correction (de-skew) and polar -> Cartesian rendering of one rotation onto the world lattice.

Every azimuth row was acquired from a different pose while the boat moved and turned. ``row_poses`` gives the
sensor pose of every row relative to the robot pose at the end of the rotation (from odometry + gyro); the renderer
then samples, for each world-aligned Cartesian cell, the row that looked at it from where the sensor really was:
the cell is mapped into that row's sensor frame and read by bilinear interpolation in (azimuth, range).

The mapping is vectorised over all cells. The per-cell polar coordinates of the lattice are precomputed once; the
row's displacement ``d`` (at most one rotation of motion, ~1.2 m) enters to first order:
``r' = r - d·u``, ``φ' = φ - d·u⊥ / r`` (``u`` the unit vector to the cell). The neglected term is
``|d|²/(2r)`` in range and ``(|d|/r)²`` rad in azimuth: 7 cm and 0.8° at 10 m for a full 1.2 m — below the 1 m bin and
the 4° beam — and it vanishes with ``1/r``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fgslam._numba import numba
import numpy as np
from scipy.ndimage import maximum_filter1d

from fgslam import se2
from fgslam.errors import InputError
from fgslam.io.polarlog import PolarSensor

__all__ = ["Patch", "PolarRenderer", "scan_intensity", "row_poses_from_odometry"]


@dataclass(frozen=True)
class Patch:
    """A world-aligned image on the global lattice: ``values (S,S) float32`` whose cell ``[0, 0]`` is global cell
    ``(gx0, gy0)`` of the lattice with spacing ``resolution`` and origin (0, 0); ``observed (S,S) bool`` marks the
    cells inside the sensor's range annulus."""

    gx0: int
    gy0: int
    resolution: float
    values: np.ndarray
    observed: np.ndarray


def scan_intensity(power: np.ndarray, sensor: PolarSensor | None = None, beam_clip_db: float = 0.0) -> np.ndarray:
    """Power ``(A,B)`` (dB counts, one row per azimuth) above the rotation's noise floor: ``max(count - median, 0)``
    as ``(A,B) float32``.

    Subtracting the median (the noise/empty-water level of a rotation) makes images of different rotations and
    gains comparable, so the correlation is not dominated by the floor.

    With ``beam_clip_db > 0`` (needs ``sensor``) a cell is kept only within ``beam_clip_db`` dB of the strongest
    return at its range within ±1.25 beam widths of azimuth. In dB a strong target smears over ±5° of a 4° beam
    (the pattern's tails); those arcs are drawn around the sensor's position, so an image seen from elsewhere (the
    map, built from earlier rotations) has them elsewhere, and the correlation is pulled towards the map's
    viewpoints. Clipping the tails keeps each return to the part of the beam near its peak.
    """
    p = np.asarray(power).astype(np.float32)
    out = np.maximum(p - np.float32(np.median(p)), 0.0)
    if beam_clip_db > 0:
        if sensor is None:
            raise InputError("scan_intensity: beam_clip_db needs the sensor (beam width, dB per count)")
        A = p.shape[0]
        half = int(math.ceil(1.25 * sensor.beam_width_deg / (360.0 / A)))
        peak = maximum_filter1d(p, size=2 * half + 1, axis=0, mode="wrap")
        out[p < peak - np.float32(beam_clip_db / sensor.power_db_per_count)] = 0.0
    return out


def row_poses_from_odometry(times_s: np.ndarray, sensor: PolarSensor, relative_motion) -> np.ndarray:
    """Sensor pose of every row relative to the robot's end-of-rotation pose, ``(A,3)``, from the rows' stamps
    ``times_s (A,)`` (the last one is the end of the rotation).

    ``relative_motion(t_from, t_to (A,)) -> (A,3)`` is the robot motion from ``t_from`` (the end time) to each row
    time in the frame of the end pose (e.g. ``OdometrySource.relative``).
    """
    t = np.asarray(times_s, dtype=float)
    rel_robot = relative_motion(float(t[-1]), t)
    return se2.compose(rel_robot, np.asarray(sensor.mount_xyt))


class PolarRenderer:
    """Renders rotations of one sensor on the global lattice of spacing ``resolution`` (origin (0, 0))."""

    def __init__(self, sensor: PolarSensor, resolution: float, max_range: float | None = None):
        if not (math.isfinite(resolution) and resolution > 0):
            raise InputError(f"render resolution must be positive, got {resolution}")
        self.sensor = sensor
        self.resolution = float(resolution)
        self.max_range = float(max_range or sensor.max_range)
        h = int(math.ceil(self.max_range / self.resolution)) + 1
        self.half = h
        self.size = 2 * h + 1
        iy, ix = np.mgrid[-h : h + 1, -h : h + 1]
        dx = (ix * self.resolution).ravel()
        dy = (iy * self.resolution).ravel()
        r = np.hypot(dx, dy)
        keep = (r <= self.max_range + self.resolution) & (r > 0.5 * self.resolution)
        self.flat = np.flatnonzero(keep)
        self.r = r[keep].astype(np.float32)
        phi = np.arctan2(dy[keep], dx[keep])
        self.phi = phi.astype(np.float32)
        self.cos = np.cos(phi).astype(np.float32)
        self.sin = np.sin(phi).astype(np.float32)
        self.inv_r = (1.0 / self.r).astype(np.float32)

    def render(self, intensity: np.ndarray, azimuths: np.ndarray, row_poses: np.ndarray | None,
               pose_xyt: np.ndarray) -> Patch:
        """Cartesian image of one rotation around robot pose ``pose_xyt`` (world) on the lattice.

        ``intensity (A,B)``; ``azimuths (A,)`` row angles in the sensor frame (rad, evenly spaced, increasing or
        decreasing); ``row_poses (A,3)`` sensor poses of the rows relative to the end robot pose, or ``None`` for
        no motion correction (every row taken at the end pose + mount).
        """
        s = self.sensor
        A, B = intensity.shape
        res = self.resolution
        pose = np.asarray(pose_xyt, dtype=float)
        if row_poses is None:
            row_poses = np.broadcast_to(np.asarray(s.mount_xyt), (A, 3))
        sensor_w = se2.compose(pose, row_poses)  # (A,3) world sensor pose of every row
        cx = int(math.floor(pose[0] / res))
        cy = int(math.floor(pose[1] / res))
        c0 = np.array([(cx + 0.5) * res, (cy + 0.5) * res])
        d = (sensor_w[:, :2] - c0).astype(np.float32)
        th = sensor_w[:, 2]
        az = np.unwrap(np.asarray(azimuths, dtype=float))
        step = (az[-1] - az[0]) / max(A - 1, 1)
        if abs(abs(step) * A - 2 * np.pi) > 0.05 * 2 * np.pi:
            raise InputError(f"rows do not cover one turn evenly ({A} rows, step {np.degrees(step):.3f} deg)")
        # the per-cell loop is fused in numba (numpy took ~95 ms for the 0.2 m lattice, this ~5 ms)
        inv_step = 1.0 / step
        base = th[-1] + az[0]
        dx_rows = np.append(d[:, 0], d[0, 0]).astype(np.float32)
        dy_rows = np.append(d[:, 1], d[0, 1]).astype(np.float32)
        th_rows = np.append(th - th[-1], th[0] - th[-1]).astype(np.float32)
        img = np.zeros((A + 1, B + 1), np.float32)  # row A repeats row 0, column B pads the last bin
        img[:A, :B] = intensity
        img[A, :B] = intensity[0]
        out = np.zeros(self.size * self.size, np.float32)
        obs = np.zeros(self.size * self.size, np.bool_)
        _render_kernel(self.flat, self.phi, self.r, self.cos, self.sin, self.inv_r, np.float32(base * inv_step),
                       np.float32(inv_step), A, B, dx_rows, dy_rows, th_rows, img, np.float32(s.min_range),
                       np.float32(s.max_range), np.float32(1.0 / s.range_resolution), out, obs)
        S = self.size
        return Patch(cx - self.half, cy - self.half, res, out.reshape(S, S), obs.reshape(S, S))



@numba.njit(cache=True, fastmath=True)
def _render_kernel(flat, phi, r, cos, sin, inv_r, x_off, inv_step, A, B, dx_rows, dy_rows, th_rows, img,
                   min_range, max_range, inv_res, out, obs):  # pragma: no cover - compiled
    fa = np.float32(A)
    inv_a = np.float32(1.0) / fa
    big = np.float32(64.0) * fa  # shifts every row coordinate positive, so int() truncation is floor()
    vmax = np.float32(B - 1)
    for k in range(flat.shape[0]):
        x = phi[k] * inv_step - x_off + big
        xm = x - np.float32(int(x * inv_a)) * fa
        u0 = int(xm + np.float32(0.5))
        if u0 > A:
            u0 = A
        dax = dx_rows[u0]
        day = dy_rows[u0]
        r2 = r[k] - (dax * cos[k] + day * sin[k])
        if r2 < min_range or r2 > max_range:
            continue
        across = day * cos[k] - dax * sin[k]
        u = x - (across * inv_r[k] + th_rows[u0]) * inv_step
        u = u - np.float32(int(u * inv_a)) * fa
        a0 = int(u)
        if a0 > A - 1:
            a0 = A - 1
        fu = u - np.float32(a0)
        v = (r2 - min_range) * inv_res - np.float32(0.5)
        if v < 0:
            v = np.float32(0.0)
        if v > vmax:
            v = vmax
        v0 = int(v)
        if v0 > B - 1:
            v0 = B - 1
        fv = v - np.float32(v0)
        one = np.float32(1.0)
        top = img[a0, v0] * (one - fv) + img[a0, v0 + 1] * fv
        bot = img[a0 + 1, v0] * (one - fv) + img[a0 + 1, v0 + 1] * fv
        out[flat[k]] = top * (one - fu) + bot * fu
        obs[flat[k]] = True
