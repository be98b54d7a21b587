"""TrackFilter (fgslam.slam.local_map) runs filterpy's KalmanFilter equations without importing filterpy: the two
must agree bit for bit over a random sequence of predictions and velocity, pose and rail updates."""

import numpy as np
import pytest

from fgslam import se2
from fgslam.slam.local_map import PredictionConfig, TrackFilter
from fgslam.types import Rail

filterpy_kalman = pytest.importorskip("filterpy.kalman")


def _reference(cfg, start, sigma):
    kf = filterpy_kalman.KalmanFilter(dim_x=4, dim_z=1)
    kf.x = np.array([start[0], 0.0, start[1], start[2]], dtype=float).reshape(4, 1)
    kf.P = np.diag([sigma[0] ** 2, 0.5**2, sigma[1] ** 2, sigma[2] ** 2])
    return kf


def test_track_filter_equals_filterpy_bit_for_bit():
    rng = np.random.default_rng(3)
    cfg = PredictionConfig()
    start, sigma = np.array([1.0, -0.2, 0.05]), (0.1, 0.05, 0.01)
    ours, ref = TrackFilter(cfg, start, sigma), _reference(cfg, start, sigma)
    rail = Rail(direction=0.0, lateral_sigma=0.02, heading_sigma=0.004)
    for step in range(300):
        dt = float(rng.uniform(0.01, 0.5))
        ours.predict(dt)
        F = np.eye(4)
        F[0, 1] = dt
        Q = np.zeros((4, 4))
        Q[:2, :2] = cfg.accel_sigma**2 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        Q[2, 2], Q[3, 3] = cfg.lateral_walk_sigma**2, cfg.heading_walk_sigma**2
        ref.predict(F=F, Q=Q)
        kind = step % 3
        if kind == 0:
            v, s = float(rng.normal(1.0, 0.1)), float(rng.uniform(0.01, 0.1))
            ours.update_velocity(v, s)
            ref.update(np.array([[v]]), R=np.array([[s**2]]), H=np.array([[0.0, 1.0, 0.0, 0.0]]))
        elif kind == 1:
            z = ours.pose + rng.normal(0, 0.05, 3)
            a = rng.normal(size=(3, 3)) * 0.01
            cov = a @ a.T + 1e-4 * np.eye(3)
            zz = z.reshape(3, 1).copy()
            zz[2, 0] = ref.x[3, 0] + se2.wrap(zz[2, 0] - ref.x[3, 0])
            ours.update_pose(z, cov)
            H = np.zeros((3, 4))
            H[0, 0] = H[1, 2] = H[2, 3] = 1.0
            ref.update(zz, R=cov, H=H)
        else:
            ours.update_rail(rail)
            H = np.zeros((2, 4))
            H[0, 2] = H[1, 3] = 1.0
            ref.update(np.zeros((2, 1)), R=np.diag([rail.lateral_sigma**2, rail.heading_sigma**2]), H=H)
        assert np.array_equal(ours.x, ref.x), step
        assert np.array_equal(ours.P, ref.P), step
    assert np.array_equal(ours.pose, np.array([ref.x[0, 0], ref.x[2, 0], ref.x[3, 0]]))
    assert ours.velocity == float(ref.x[1, 0])
