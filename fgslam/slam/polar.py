"""``PolarRadarSlam``: R-SLAM (seed paper 001) for a 360° scanning radar, fed one rotation at a time.

Per rotation k (its pose is the robot pose at the rotation's last azimuth):
  1. predict ``x_k = x_{k-1} · odo(k-1 -> k)`` (odometry + gyro; constant velocity without odometry),
  2. de-skew the rows with odometry + gyro, build the multi-look image and correlate it against the map
     (``frontends.rslam``), giving a pose and a covariance,
  3. add to the graph: an odometry between-factor and the match as a between-factor from the matched submap's
     anchor pose ``x_a`` (``z`` = the matched pose in the anchor's frame, Huber-robust; a long baseline of
     L..2L rotations; covariance = the correlation surface's plus the submap members' pose uncertainty relative
     to the anchor, from the backend's joint marginals), optionally a robust GPS position prior,
  4. update iSAM2, hand the new estimates of the anchors and pending rotations to the front-end, and commit the
     rotation at the new estimate (it is merged into its submap once it leaves the multi-look window).

Frame: the trajectory is in the frame of the odometry (the first rotation's pose is the odometer's pose at its
end, so ``trajectory()`` overlays the odometry it was fed); without odometry it starts at ``origin_xyt`` (default
the identity: "the first scan is directed at 0°"). ``origin_xyt`` also overrides the odometry's frame (e.g. a GPS
frame, see :func:`fgslam.drivers.polar.gps_origin`).

Threading: one writer; ``trajectory()``, ``map()`` and ``estimate`` fields are reads that never change the state,
but they must not run concurrently with ``add_rotation``.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field

import numpy as np

from fgslam import se2
from fgslam.backend import Backend, BackendConfig
from fgslam.errors import ConfigError, InputError
from fgslam.io.polarlog import PolarSensor
from fgslam.types import Robust, RobustKernel, Trajectory
from frontends.rslam import OdometrySource, PowerMap, RSlamConfig, RSlamFrontend, row_poses_from_odometry

__all__ = ["OdometryNoise", "GpsFactors", "PolarSlamConfig", "RotationMatch", "RotationEstimate", "PolarRadarSlam"]

_FIRST_COV = np.diag([1e-4, 1e-4, 1e-6])  # prior on the first pose (it fixes the frame)


@dataclass(frozen=True)
class OdometryNoise:
    """Odometry between-factor sigmas: per metre travelled (longitudinal, lateral: the odometer does not see
    side-slip or current) plus floors; heading from the gyro per second of integration."""

    longitudinal_per_m: float = 0.03
    lateral_per_m: float = 0.08
    min_xy: float = 0.02
    yaw_deg_per_s: float = 0.06
    min_yaw_deg: float = 0.02

    def covariance(self, delta_xyt: np.ndarray, dt: float) -> np.ndarray:
        d = float(np.hypot(delta_xyt[0], delta_xyt[1]))
        sl = self.min_xy + self.longitudinal_per_m * d
        st = self.min_xy + self.lateral_per_m * d
        sy = math.radians(self.min_yaw_deg + self.yaw_deg_per_s * dt)
        return np.diag([sl**2, st**2, sy**2])


@dataclass(frozen=True)
class GpsFactors:
    """Optional GPS position priors (off by default: GPS is the reference). Huber-robust, ``sigma`` m; a fix
    within ``max_dt_s`` of a rotation's end constrains that rotation. ``align_seconds``: the span of fixes the
    replay driver aligns dead reckoning to when it sets the map frame (the GPS frame)."""

    enabled: bool = False
    sigma: float = 1.0
    huber_k: float = 1.345
    align_seconds: float = 120.0
    max_dt_s: float = 0.5


@dataclass(frozen=True)
class PolarSlamConfig:
    """R-SLAM front-end (``rslam``), the odometry factor's noise, optional GPS factors, the backend; whether the
    odometry (prediction, de-skew, factors) and the matcher are used; the matches' Huber threshold."""

    rslam: RSlamConfig = field(default_factory=RSlamConfig)
    odometry: OdometryNoise = field(default_factory=OdometryNoise)
    gps: GpsFactors = field(default_factory=GpsFactors)
    backend: BackendConfig = field(default_factory=BackendConfig)
    use_odometry: bool = True
    use_matching: bool = True
    match_huber_k: float = 2.0

    def __post_init__(self) -> None:
        if not self.use_odometry and not self.use_matching:
            raise ConfigError("at least one of use_odometry / use_matching must be on")


@dataclass(frozen=True)
class RotationMatch:
    """What the matcher did for rotation ``key``: the measurement ``z_xyt`` (pose of ``key`` in the frame of
    rotation ``anchor``) with the covariance handed to the graph ``cov_xyt`` (surface + ``member_cov_xyt``, the
    submap members' part, None when off), the ``degenerate`` directions (3,), the correlation ``score``, the
    number of scan cells, and ``correction_xyt``: the matched pose relative to the prediction."""

    key: int
    anchor: int
    z_xyt: np.ndarray
    cov_xyt: np.ndarray
    member_cov_xyt: np.ndarray | None
    degenerate: np.ndarray
    score: float
    n_points: int
    correction_xyt: np.ndarray


@dataclass(frozen=True)
class RotationEstimate:
    """The answer to one :meth:`PolarRadarSlam.add_rotation`: rotation ``key`` (0, 1, ...) ending at ``stamp``
    (s), its pose ``pose_xyt (3,)`` and marginal covariance ``cov_xyt (3,3)`` (body frame, GTSAM's Pose2
    tangent) right after the update, whether it was ``matched``, and ``new_submap``: it is the anchor (first
    rotation) of a new submap."""

    stamp: float
    key: int
    pose_xyt: np.ndarray
    cov_xyt: np.ndarray
    matched: bool
    new_submap: bool


def _array(name: str, value, ndim: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be numeric ({exc})") from None
    if arr.ndim != ndim:
        raise InputError(f"{name} must be {ndim}-D, got shape {arr.shape}")
    return arr


class PolarRadarSlam:
    """R-SLAM over rotations handed in one by one (see the module docstring).

    ``sensor``: range bins, resolution, mount, beam width of the radar; ``origin_xyt``: the first pose (default:
    the odometer's pose at the first rotation's end, the identity without odometry).
    """

    def __init__(self, sensor: PolarSensor, config: PolarSlamConfig | None = None,
                 origin_xyt: np.ndarray | None = None):
        self.sensor = sensor
        self.config = config or PolarSlamConfig()
        if origin_xyt is not None:
            origin_xyt = _array("origin_xyt", origin_xyt, 1)
            if origin_xyt.shape != (3,) or not np.all(np.isfinite(origin_xyt)):
                raise InputError(f"origin_xyt must be a finite (3,) pose, got {origin_xyt.tolist()}")
        self._origin = origin_xyt
        self._backend = Backend(self.config.backend)
        self._frontend = RSlamFrontend(sensor, self.config.rslam, joint_covariance=self._backend.joint_covariance)
        self._motion = OdometrySource()
        self._gps: list[tuple[float, np.ndarray]] = []
        self._gps_cov = np.eye(2) * self.config.gps.sigma**2
        self._gps_robust = Robust(RobustKernel.HUBER, self.config.gps.huber_k)
        self._match_robust = Robust(RobustKernel.HUBER, self.config.match_huber_k)
        self._ends: list[float] = []
        self._poses: list[np.ndarray] = []  # the estimate of every rotation when it was committed
        self._matches: list[RotationMatch] = []
        self._finished = False
        self.timings = {"prepare_s": 0.0, "match_s": 0.0, "graph_s": 0.0, "map_s": 0.0}

    # ------------------------------------------------------------------ feeding
    def add_rotation(self, stamps_s, azimuths_rad, power, *, odometry_stamps=None, odometry_xyt=None,
                     gyro_stamps=None, gyro_yaw_rate=None, gps_stamps=None, gps_xy=None) -> RotationEstimate:
        """Add one rotation and return its estimate.

        ``stamps_s (A,)`` acquisition time of every azimuth row (non-decreasing; the last one is the rotation's
        time and must be later than the previous rotation's), ``azimuths_rad (A,)`` row angles in the sensor
        frame covering one turn evenly, ``power (A,B)`` dB counts per range bin (``B = sensor.range_bins``).

        The samples received since the previous call: ``odometry_stamps (M,)`` with odometer poses
        ``odometry_xyt (M,3)`` (any frame; it becomes the map frame) and ``gyro_stamps (G,)`` with
        ``gyro_yaw_rate (G,)`` rad/s; together they must reach past ``stamps_s[-1]`` (the first call's also back to
        ``stamps_s[0]``), since the rows are de-skewed by interpolating them. A gyro, when used, must be fed from
        the first call on. ``gps_stamps (F,)``, ``gps_xy (F,2)``: valid GPS fixes (map frame), used when
        ``config.gps.enabled``.
        """
        if self._finished:
            raise InputError("add_rotation after finish(): the session is closed")
        cfg = self.config
        k = len(self._ends)
        t, az, p = self._check_rotation(stamps_s, azimuths_rad, power)
        end = float(t[-1])
        fixes = self._check_gps(gps_stamps, gps_xy) if cfg.gps.enabled else []
        t1 = time.perf_counter()
        odo, rows, delta = None, None, None
        if cfg.use_odometry:
            # all or nothing: samples that do not cover this rotation are not kept
            before = copy.copy(self._motion)  # its arrays are replaced, never written in place
            try:
                self._feed_motion(k, odometry_stamps, odometry_xyt, gyro_stamps, gyro_yaw_rate)
                odo = self._motion
                rows = row_poses_from_odometry(t, self.sensor, odo.relative)
                if k > 0:
                    delta = odo.relative(self._ends[-1], np.array([end]))[0]
            except InputError:
                self._motion = before
                raise
        self._gps.extend(fixes)
        prep = self._frontend.prepare(p, az, end, rows)
        t2 = time.perf_counter()
        self.timings["prepare_s"] += t2 - t1
        matched = False
        if k == 0:
            if self._origin is not None:
                origin = self._origin
            elif odo is not None:
                origin = odo.odometer_poses_at([end])[0]
            else:
                origin = np.zeros(3)
            self._backend.add_pose(0, origin)
            self._backend.add_prior(0, origin, _FIRST_COV)
            # committed now: the next rotation's match asks the backend for the joint covariance of submap members
            # (this one among them), and backend reads never flush staged changes
            self._backend.update()
            pose, cov = origin, _FIRST_COV.copy()
        else:
            prev = self._poses[-1]
            if delta is None:  # no odometry: constant velocity
                delta = se2.between(self._poses[-2], self._poses[-1]) if k >= 2 else np.zeros(3)
            pred = se2.compose(prev, delta)
            self._backend.add_pose(k, pred)
            if odo is not None:
                self._backend.add_odometry(k - 1, k, delta, cfg.odometry.covariance(delta, end - self._ends[-1]))
            t3 = time.perf_counter()
            if cfg.use_matching:
                m = self._frontend.match(prep, pred)
                self._backend.add_between(m.anchor, k, m.anchor_xyt, m.cov_xyt,
                                          robust=self._match_robust if odo is not None else None)
                self._matches.append(RotationMatch(
                    k, int(m.anchor), np.asarray(m.anchor_xyt, float), np.asarray(m.cov_xyt, float),
                    None if m.member_cov_xyt is None else np.asarray(m.member_cov_xyt, float),
                    np.asarray(m.degenerate, bool), float(m.score), int(m.n_points), se2.between(pred, m.pose_xyt)))
                matched = True
            t4 = time.perf_counter()
            self.timings["match_s"] += t4 - t3
            if cfg.gps.enabled:
                self._add_gps_priors(k, end)
            self._backend.update()
            pose = self._backend.pose(k)
            self._frontend.refresh(self._backend.pose)
            cov = self._backend.marginal_covariance(k)
            self.timings["graph_s"] += time.perf_counter() - t4
        t5 = time.perf_counter()
        self._ends.append(end)
        self._poses.append(np.asarray(pose, float))
        self._frontend.commit(prep, pose)
        if odo is not None:
            odo.forget_before(float(t[0]))  # the next rotation's rows come after this one's first
        self.timings["map_s"] += time.perf_counter() - t5
        return RotationEstimate(end, k, self._poses[-1].copy(), np.asarray(cov, float), matched,
                                self._frontend.starts_submap(k))

    def _check_rotation(self, stamps_s, azimuths_rad, power) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = _array("stamps_s", stamps_s, 1)
        az = _array("azimuths_rad", azimuths_rad, 1)
        p = np.asarray(power)
        if p.dtype.kind not in "uif" or p.ndim != 2:
            raise InputError(f"power must be a 2-D numeric array (azimuths, range bins), got {p.dtype} {p.shape}")
        A = len(t)
        if A < 2 or az.shape != (A,) or p.shape != (A, self.sensor.range_bins):
            raise InputError(f"a rotation needs stamps_s (A,), azimuths_rad (A,) and power (A, "
                             f"{self.sensor.range_bins}) with A >= 2; got {t.shape}, {az.shape}, {p.shape}")
        for name, arr in (("stamps_s", t), ("azimuths_rad", az), ("power", p)):
            bad = ~np.isfinite(arr.reshape(A, -1)).all(axis=1)
            if bad.any():
                raise InputError(f"{name}: row {int(np.argmax(bad))} is not finite")
        if np.any(np.diff(t) < 0):
            i = int(np.argmax(np.diff(t) < 0)) + 1
            raise InputError(f"stamps_s must not decrease within a rotation (row {i}: {t[i]:.6f} s after "
                             f"{t[i - 1]:.6f} s)")
        u = np.unwrap(az)
        step = (u[-1] - u[0]) / (A - 1)
        if abs(abs(step) * A - 2 * np.pi) > 0.05 * 2 * np.pi:
            raise InputError(f"azimuths_rad must cover one turn evenly ({A} rows, step {np.degrees(step):.3f} deg)")
        if self._ends and t[-1] <= self._ends[-1]:
            raise InputError(f"rotation {len(self._ends)} ends at {t[-1]:.6f} s, not after the previous one "
                             f"({self._ends[-1]:.6f} s)")
        return t, az, p

    def _feed_motion(self, k: int, odometry_stamps, odometry_xyt, gyro_stamps, gyro_yaw_rate) -> None:
        if (odometry_stamps is None) != (odometry_xyt is None) or (gyro_stamps is None) != (gyro_yaw_rate is None):
            raise InputError("odometry_stamps/odometry_xyt and gyro_stamps/gyro_yaw_rate come in pairs")
        if k == 0 and odometry_stamps is None:
            raise InputError("use_odometry is on but the first rotation has no odometry samples "
                             "(configure use_odometry=False for a constant-velocity prediction)")
        if gyro_stamps is not None and k > 0 and not self._motion.has_gyro:
            raise InputError("gyro samples must be fed from the first rotation on (the heading source cannot change)")
        if odometry_stamps is not None:
            self._motion.add_odometry(odometry_stamps, odometry_xyt)
        if gyro_stamps is not None:
            self._motion.add_gyro(gyro_stamps, gyro_yaw_rate)

    def _check_gps(self, gps_stamps, gps_xy) -> list[tuple[float, np.ndarray]]:
        if gps_stamps is None and gps_xy is None:
            return []
        if gps_stamps is None or gps_xy is None:
            raise InputError("gps_stamps and gps_xy come in pairs")
        t = _array("gps_stamps", np.atleast_1d(gps_stamps), 1)
        xy = _array("gps_xy", gps_xy, np.ndim(gps_xy))
        if xy.shape == (2,) and t.shape == (1,):
            xy = xy[None, :]
        if xy.shape != (len(t), 2):
            raise InputError(f"gps_stamps (F,) and gps_xy (F,2) expected, got {t.shape} and {xy.shape}")
        bad = ~(np.isfinite(t) & np.isfinite(xy).all(axis=1))
        if bad.any():
            raise InputError(f"GPS fix {int(np.argmax(bad))} is not finite (pass valid fixes only)")
        if np.any(np.diff(np.r_[self._gps[-1][0] if self._gps else -np.inf, t]) <= 0):
            raise InputError("gps_stamps must increase")
        return [(float(a), b) for a, b in zip(t, xy)]

    def _add_gps_priors(self, k: int, end: float) -> None:
        """Consume the fixes up to this rotation's end; those within ``max_dt_s`` of it become priors."""
        n = 0
        for stamp, xy in self._gps:
            if stamp > end + 1e-6:
                break
            if abs(stamp - end) < self.config.gps.max_dt_s:
                self._backend.add_position_prior(k, xy, self._gps_cov, robust=self._gps_robust)
            n += 1
        del self._gps[:n]

    # ------------------------------------------------------------------ reading
    @property
    def origin_xyt(self) -> np.ndarray:
        """The first rotation's pose as it entered the graph (the map frame's anchor; raises before it)."""
        if not self._poses:
            raise InputError("origin_xyt before the first rotation")
        return self._poses[0].copy()

    @property
    def n_rotations(self) -> int:
        return len(self._ends)

    @property
    def matches(self) -> tuple[RotationMatch, ...]:
        """Every match so far, in order."""
        return tuple(self._matches)

    @property
    def backend(self) -> Backend:
        """The factor graph (read it to export; adding factors between calls is the caller's responsibility)."""
        return self._backend

    def trajectory(self) -> Trajectory:
        """The current estimate of every rotation (stamps = rotation ends). Changes no state."""
        if not self._ends:
            raise InputError("trajectory() before the first rotation")
        if len(self._ends) == 1:
            return Trajectory(np.array(self._ends), np.array(self._poses))
        return Trajectory(np.array(self._ends), self._backend.estimate())

    def map(self) -> PowerMap:
        """A copy of the power map (world frame) of the rotations merged so far (the last ``looks - 1`` join it
        when they leave the multi-look window, or at :meth:`finish`)."""
        return self._frontend.map.copy()

    def finish(self) -> Trajectory:
        """End the session: merge the rotations still in the multi-look window at the final estimates and return
        the trajectory. Idempotent; no rotation can be added afterwards."""
        if not self._finished and len(self._ends) > 1:
            t0 = time.perf_counter()
            final = self._backend.estimate()
            self._frontend.finish(lambda i: final[i])
            self.timings["map_s"] += time.perf_counter() - t0
        elif not self._finished and self._ends:
            self._frontend.finish()
        self._finished = True
        return self.trajectory()
