"""Scan construction and validation (frontends/scan.py)."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam import se2
from fgslam.errors import FgslamError
from frontends.scan import Scan
from frontends.sensor import RadarSensorModel


def test_from_polar_matches_sensor_model_and_mount():
    sensor = RadarSensorModel()
    r = np.array([5.0, 10.0, 20.0])
    a = np.radians([0.0, 30.0, -55.0])
    mount = np.array([0.5, -0.2, np.pi / 2])
    scan = Scan.from_polar(r, a, sensor, mount_xyt=mount)
    sensor_pts = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    np.testing.assert_allclose(scan.points_xy, se2.transform_points(mount, sensor_pts))
    rot = se2.rotation(mount[2])
    np.testing.assert_allclose(scan.cov_xy, rot @ sensor.point_covariances(r, a) @ rot.T)
    # Along the line of sight the variance is range_sigma^2; across it (r * azimuth sigma)^2.
    los = rot @ np.array([np.cos(a[2]), np.sin(a[2])])
    assert los @ scan.cov_xy[2] @ los == pytest.approx(sensor.range_sigma**2)
    np.testing.assert_allclose(scan.weights, 1.0)


def test_transformed_moves_points_and_rotates_covariances():
    sensor = RadarSensorModel()
    scan = Scan.from_polar([4.0, 8.0], [0.1, -0.4], sensor)
    pose = np.array([1.0, 2.0, 0.7])
    pts, cov = scan.transformed(pose)
    np.testing.assert_allclose(pts, se2.transform_points(pose, scan.points_xy))
    np.testing.assert_allclose(np.linalg.eigvalsh(cov), np.linalg.eigvalsh(scan.cov_xy))


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(points_xy=np.zeros((0, 2))),
        dict(points_xy=np.zeros((1, 2))),
        dict(points_xy=np.array([[0.0, 1.0], [np.nan, 2.0]])),
        dict(points_xy=np.array([[0.0, 1.0], [np.inf, 2.0]])),
        dict(points_xy=np.zeros((3, 3))),
        dict(points_xy=np.ones((3, 2)), weights=np.array([1.0, 2.0, 0.5])),
        dict(points_xy=np.ones((3, 2)), weights=np.array([1.0, 0.5])),
        dict(points_xy=np.ones((2, 2)), cov_xy=np.zeros((2, 2, 2))),
        dict(points_xy=np.ones((2, 2)), cov_xy=np.full((2, 2, 2), np.nan)),
    ],
)
def test_bad_scans_raise(kwargs):
    with pytest.raises(FgslamError):
        Scan(**kwargs)


def test_from_polar_rejects_nan_and_length_mismatch():
    sensor = RadarSensorModel()
    with pytest.raises(FgslamError):
        Scan.from_polar([1.0, np.nan], [0.0, 0.1], sensor)
    with pytest.raises(FgslamError):
        Scan.from_polar([1.0, 2.0, 3.0], [0.0, 0.1], sensor)
