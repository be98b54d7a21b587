"""Simulated scan pairs with known relative pose for testing and benchmarking the correlative matcher.

Everything here is simulated (seeded ``numpy.random.Generator``): radar-like point scatterers observed with the
anisotropic polar noise of ``RadarSensorModel`` plus uniform clutter, and laser-like structured scenes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgslam import se2
from frontends.csm import CorrelativeScanMatcher, LookupTable, LookupTableConfig, MatcherConfig, SearchWindow
from frontends.scan import Scan
from frontends.sensor import RadarSensorModel

__all__ = ["ScanPair", "radar_observe", "random_scatterers", "radar_pair", "structured_scene", "corridor_scene",
           "laser_observe", "room_radar_scan", "REFERENCE_KINDS", "ReferenceCase", "reference_case"]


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


# ----------------------------------------------------------------------------------------------------------------
# Reference kinds for the calibration benchmark (simulated; every case draws from the caller's seeded generator)
# ----------------------------------------------------------------------------------------------------------------

REFERENCE_KINDS = ("radar_scan", "radar_submap", "laser_room", "laser_submap", "radar_posts", "corridor",
                   "radar_corridor")


@dataclass(frozen=True)
class ReferenceCase:
    """One match to calibrate: reference ``points_xy (N,2)`` / ``cov_xy (N,2,2)`` (or None) in the reference frame,
    a ``query`` scan, the true ``between(x_ref, x_query)`` (``truth``), the ``prior`` handed to the matcher, the
    search ``window`` half-widths ``(x, y, theta)``, the table ``resolution`` and whether the scene leaves a
    direction unconstrained (``degenerate_axis``: the table axis index, or -1)."""

    kind: str
    points_xy: np.ndarray
    cov_xy: np.ndarray | None
    query: Scan
    truth: np.ndarray
    prior: np.ndarray
    window: tuple[float, float, float]
    resolution: float
    degenerate_axis: int = -1
    member_ids: np.ndarray | None = None

    def match(self, **matcher):
        """``(result, nees)``: this case matched against a default table of the reference (``LookupTableConfig`` at
        ``resolution``, with ``cov_xy`` and ``member_ids``) by a ``CorrelativeScanMatcher`` with the case's window
        and the ``MatcherConfig`` fields ``matcher``; ``nees`` the 3-dof NEES of the result against ``truth``."""
        table = LookupTable.from_points(self.points_xy, LookupTableConfig(resolution=self.resolution), self.cov_xy,
                                        self.member_ids)
        result = CorrelativeScanMatcher(MatcherConfig(window=SearchWindow(*self.window), **matcher)).match(
            self.query, table, self.prior)
        e = se2.log(se2.between(result.pose, self.truth))
        return result, float(e @ np.linalg.solve(result.covariance, e))


_ROOM_WALLS = structured_scene(0.02)
_ROOM_BOX = (-6.0, 8.0, -4.0, 5.0)  # the outer walls of ``structured_scene``: x min, x max, y min, y max
_ROOM_MARGIN = 0.1  # m; a radar trajectory keeps this far inside the outer walls (see ``reference_case``)
_MAX_ROOM_DRAWS = 1000


def _room_scatterers(rng: np.random.Generator, n_wall: int) -> np.ndarray:
    """Radar returns of a room: ``n_wall`` random points on its walls plus its posts (a fresh draw per scan)."""
    return _ROOM_WALLS[rng.choice(len(_ROOM_WALLS), n_wall, replace=False)]


def _room_margin(poses_xyt: np.ndarray) -> float:
    """Smallest distance of the poses inside the room's outer walls (negative: a pose outside the room)."""
    x0, x1, y0, y1 = _ROOM_BOX
    x, y = poses_xyt[:, 0], poses_xyt[:, 1]
    return float(np.min(np.minimum.reduce([x - x0, x1 - x, y - y0, y1 - y])))


def room_radar_scan(rng: np.random.Generator, sensor: RadarSensorModel, pose_xyt: np.ndarray,
                    max_points: int | None = None, max_draws: int = _MAX_ROOM_DRAWS) -> Scan:
    """Radar scan from ``pose_xyt`` of 120 random wall returns of the room (``structured_scene``) with 10 % clutter;
    ``max_points`` None: 30-60 points. The wall returns are drawn afresh until at least 3 lie in the field of view
    (facing a corner, 120 random wall points can leave none in it); after ``max_draws`` draws a ``RuntimeError``
    names the pose (a pose outside the room, or facing a wall a few centimetres away, may never see 3)."""
    for _ in range(max_draws):
        lm = _room_scatterers(rng, 120)
        n = int(rng.integers(30, 61)) if max_points is None else max_points
        local = se2.transform_points(se2.inverse(pose_xyt), lm)
        if np.count_nonzero(sensor.in_view(np.hypot(*local.T), np.arctan2(local[:, 1], local[:, 0]))) >= 3:
            return radar_observe(lm, pose_xyt, sensor, rng, n, 0.1)[0]
    raise RuntimeError(f"room_radar_scan: no draw of {max_draws} put 3 wall returns in the radar's field of view "
                       f"from pose {np.round(pose_xyt, 3).tolist()} (outside the room or facing a wall)")


def _jittered_submap(rng, observe, member_poses, sigma_t, sigma_theta):
    """Member scans observed at the true poses, inserted at poses jittered by ``sigma_t`` m / ``sigma_theta`` rad
    (the pose error a submap's own estimates carry); points and covariances in the frame of the first estimate."""
    est = member_poses + rng.normal(0.0, 1.0, member_poses.shape) * np.array([sigma_t, sigma_t, sigma_theta])
    est[0] = member_poses[0]  # the anchor defines the frame
    pts, covs = [], []
    for true_pose, est_pose in zip(member_poses, est):
        scan = observe(true_pose)
        p, c = scan.transformed(se2.between(est[0], est_pose))
        pts.append(p)
        covs.append(c)
    cov = None if any(c is None for c in covs) else np.concatenate(covs)
    members = np.repeat(np.arange(len(pts)), [len(p) for p in pts])
    return np.concatenate(pts), cov, members


def reference_case(kind: str, rng: np.random.Generator) -> ReferenceCase:
    """One simulated case of reference ``kind`` (see ``REFERENCE_KINDS``):

    - ``radar_scan``: scan-to-scan, 80 random scatterers, ARS408-like noise, 10 % clutter, 20-60 query points.
    - ``radar_submap``: 8 radar scans of a room (random wall returns + posts per scan, 10 % clutter) inserted with
      5-15 cm / 1-2 deg pose jitter; query near the last member; the trajectory stays 0.1 m inside the room.
    - ``laser_room``: scan-to-scan laser (2 cm noise) in a room, no per-point covariances.
    - ``laser_submap``: 5 laser scans of the room with 5-15 cm / 1-2 deg member jitter, no covariances.
    - ``radar_posts``: notebook 02's tunnel (walls 5 m apart + 8 posts), submap of 5 scans 0.5 m apart.
    - ``corridor``: laser scan-to-scan in a 60 m corridor with a 5 m range cut (unconstrained along x).
    - ``radar_corridor``: notebook 02's degenerate stretch (walls only, submap of 5 radar scans).
    """
    sensor = RadarSensorModel()
    if kind == "radar_scan":
        truth = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), np.radians(rng.uniform(-2, 2))])
        pair = radar_pair(rng, sensor, truth, int(rng.integers(20, 61)), clutter_fraction=0.1)
        return ReferenceCase(kind, pair.reference.points_xy, pair.reference.cov_xy, pair.query, truth, np.zeros(3),
                             (0.5, 0.5, np.radians(4.0)), 0.05)
    if kind in ("radar_submap", "laser_submap"):
        n_members = 8 if kind == "radar_submap" else 5
        while True:
            # a radar trajectory must stay inside the room (a pose beyond a wall sees no wall return in its field
            # of view, and the scan's draws never end): redrawn only then, so every other case draws as before
            heading = rng.uniform(-np.pi, np.pi)
            start = np.array([rng.uniform(-3, 3), rng.uniform(-2, 2)])
            step = 0.3 * np.array([np.cos(heading), np.sin(heading)])
            members = np.array([[*(start + k * step), heading + 0.01 * k] for k in range(n_members + 1)])
            if kind == "laser_submap" or _room_margin(members) >= _ROOM_MARGIN:
                break
        sigma_t, sigma_theta = rng.uniform(0.05, 0.15), np.radians(rng.uniform(1.0, 2.0))
        if kind == "radar_submap":
            def observe(pose):
                return room_radar_scan(rng, sensor, pose, 60)
            res, window = 0.05, (0.5, 0.5, np.radians(4.0))
        else:
            world = structured_scene(0.005)

            def observe(pose):
                return laser_observe(world, pose, rng, 0.02, n_points=600)
            res, window = 0.05, (0.4, 0.4, np.radians(4.0))
        pts, cov, ids = _jittered_submap(rng, observe, members[:-1], sigma_t, sigma_theta)
        truth = se2.between(members[0], members[-1])
        prior = truth + np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), np.radians(rng.uniform(-2, 2))])
        query = observe(members[-1]) if kind == "laser_submap" else room_radar_scan(rng, sensor, members[-1])
        return ReferenceCase(kind, pts, cov, query, truth, prior, window, res, member_ids=ids)
    if kind == "laser_room":
        world = structured_scene(0.005)
        pose = np.array([rng.uniform(-3, 5), rng.uniform(-2, 3), rng.uniform(-np.pi, np.pi)])
        truth = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), np.radians(rng.uniform(-3, 3))])
        ref = laser_observe(world, pose, rng, 0.02, n_points=2000)
        query = laser_observe(world, se2.compose(pose, truth), rng, 0.02, n_points=300)
        return ReferenceCase(kind, ref.points_xy, None, query, truth, np.zeros(3), (0.4, 0.4, np.radians(5.0)), 0.05)
    if kind in ("radar_posts", "radar_corridor"):
        walls = corridor_scene(length=120.0, width=5.0, spacing=0.02)
        posts = np.array([[3.0, -2.0], [6.5, 2.1], [9.0, -1.2], [12.0, 1.8], [14.0, -2.3], [8.0, 0.9], [18.0, 2.2],
                          [20.0, -2.1]])
        with_posts = kind == "radar_posts"

        def observe(pose, n_wall):
            wall_scan, _, _ = radar_observe(walls, pose, sensor, rng, max_points=n_wall, clutter_fraction=0.1)
            if not with_posts:
                return wall_scan
            post_scan, _, _ = radar_observe(posts, pose, sensor, rng)
            return Scan(np.concatenate([wall_scan.points_xy, post_scan.points_xy]),
                        cov_xy=np.concatenate([wall_scan.cov_xy, post_scan.cov_xy]))
        pts, covs = [], []
        for k in range(5):
            pose = np.array([-0.5 * k, 0.0, 0.0])
            p, c = observe(pose, 200).transformed(pose)
            pts.append(p)
            covs.append(c)
        truth = np.array([rng.uniform(0.3, 0.9), rng.uniform(-0.1, 0.1), np.radians(rng.uniform(-1, 1))])
        prior = truth + np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.1, 0.1), np.radians(rng.uniform(-1, 1))])
        ids = np.repeat(np.arange(len(pts)), [len(p) for p in pts])
        return ReferenceCase(kind, np.concatenate(pts), np.concatenate(covs), observe(truth, 60), truth, prior,
                             (0.6, 0.4, np.radians(3.0)), 0.05, -1 if with_posts else 0, ids)
    if kind == "corridor":
        world = corridor_scene(length=60.0, width=4.0, spacing=float(rng.choice([0.02, 0.1, 0.3])))
        truth = np.array([rng.uniform(0.2, 0.4), rng.uniform(-0.05, 0.05), np.radians(rng.uniform(-1, 1))])
        prior = truth + np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), np.radians(rng.uniform(-1, 1))])
        ref = laser_observe(world, np.zeros(3), rng, 0.02, max_range=5.0)
        query = laser_observe(world, truth, rng, 0.02, max_range=5.0)
        return ReferenceCase(kind, ref.points_xy, None, query, truth, prior, (0.3, 0.3, np.radians(3.0)), 0.05, 0)
    raise ValueError(f"unknown reference kind {kind!r}; choose from {REFERENCE_KINDS}")
