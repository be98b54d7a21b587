"""The log's own odometry vs synthetic odometry (issue 15): reader fields, NEFF detection, ODOM interpolation,
the source rule, and the harsher noise family (simulated, seeded)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fgslam import se2
from fgslam.errors import ConfigError
from fgslam.io.carmen import read_carmen_log, write_carmen_log
from frontends.odometry_noise import (
    OdometryNoiseConfig,
    OdometrySource,
    integrate_increments,
    noisy_increments,
    odometry_poses,
)

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "carmen_corrected_logs_radish"


def _line(pose, odom, stamp, n=5):
    r = " ".join(["1.0"] * n)
    return f"FLASER {n} {r} {' '.join(map(str, pose))} {' '.join(map(str, odom))} {stamp} host {stamp}\n"


def test_odometry_fields_round_trip_and_are_real(tmp_path):
    poses = [(0.0, 0.0, 0.0), (1.0, 0.1, 0.2), (2.0, 0.3, 0.5)]
    odoms = [(5.0, -1.0, 1.0), (6.02, -0.9, 1.21), (7.1, -0.7, 1.48)]
    path = tmp_path / "raw.log"
    path.write_text("".join(_line(p, o, 1.0 + k) for k, (p, o) in enumerate(zip(poses, odoms))))
    log = read_carmen_log(path)
    assert log.odometry_is_real
    np.testing.assert_allclose(log.odometry_xyt, odoms)
    np.testing.assert_allclose(log.poses_xyt, poses)
    back = read_carmen_log(write_carmen_log(tmp_path / "back.log.gz", log.scans))
    np.testing.assert_allclose(back.odometry_xyt, odoms, atol=1e-8)
    # LOG: the recorded odometry, untouched; SYNTHETIC: noisy increments of the poses, chained from the first
    np.testing.assert_array_equal(odometry_poses(log.odometry_xyt, log.poses_xyt, OdometrySource.LOG), log.odometry_xyt)
    cfg = OdometryNoiseConfig(seed=3)
    syn = odometry_poses(log.odometry_xyt, log.poses_xyt, OdometrySource.SYNTHETIC, cfg)
    np.testing.assert_allclose(syn, integrate_increments(log.poses_xyt[0], noisy_increments(log.poses_xyt, cfg)))


def test_neff_log_odometry_is_not_real_and_log_source_is_refused(tmp_path):
    path = tmp_path / "corrected.log"
    path.write_text(_line((0, 0, 0), (0, 0, 0), 1.0) + "NEFF 12.5\n" + _line((1, 0, 0), (1, 0, 0), 2.0) + "NEFF 3\n")
    log = read_carmen_log(path)
    assert not log.odometry_is_real and log.n_neff == 2
    with pytest.raises(ConfigError, match="synthetic"):
        odometry_poses(log.odometry_xyt, log.poses_xyt, OdometrySource.LOG, odometry_is_real=log.odometry_is_real)


def test_odom_lines_are_interpolated_when_flaser_fields_are_empty(tmp_path):
    # robot turning on the spot across +-pi and moving: ODOM at 1 Hz, scans in between
    odom = "".join(f"ODOM {0.5 * t} {0.1 * t} {np.pi - 0.5 + 0.4 * t} 0 0 0 {float(t)} host {float(t)}\n"
                   for t in range(5))
    scans = "".join(_line((9, 9, 0), (0, 0, 0), t) for t in (0.5, 1.25, 3.75))
    path = tmp_path / "odom.log"
    path.write_text(odom + scans)
    got = read_carmen_log(path).odometry_xyt
    t = np.array([0.5, 1.25, 3.75])
    want = np.stack([0.5 * t, 0.1 * t, se2.wrap(np.pi - 0.5 + 0.4 * t)], axis=1)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_radish_corrected_log_is_flagged_not_real():
    path = DATA / "aces-corrected.log.gz"
    if not path.is_file():
        pytest.skip(f"{path} not present (../shared/data is not mounted)")
    log = read_carmen_log(path)
    assert not log.odometry_is_real
    np.testing.assert_allclose(log.odometry_xyt, log.poses_xyt)


def test_harsh_family_scale_error_and_slips():
    """Simulated (seed 5): a 2 km straight drive in 0.1 m steps. The default family is unchanged by the slip
    fields (no slips, same draws); the harsh one shows its 3 % scale error and about one slip per 20 m."""
    n = 20001
    poses = np.stack([0.1 * np.arange(n), np.zeros(n), np.zeros(n)], axis=1)
    base = OdometryNoiseConfig(seed=5)
    no_slip_fields = noisy_increments(poses, base)
    again = noisy_increments(poses, dataclasses.replace(base, slip_sigma_xy=1.0, slip_sigma_theta=1.0))
    np.testing.assert_array_equal(no_slip_fields, again)
    harsh = OdometryNoiseConfig.harsh(seed=5)
    d = noisy_increments(poses, harsh)
    assert np.median(d[:, 0] / 0.1) == pytest.approx(1.03, abs=0.003)
    # slips: increments whose lateral component is far beyond the per-step noise (0.02 * 0.1 m)
    slips = int(np.sum(np.abs(d[:, 1]) > 0.01))
    expected = n * -np.expm1(-harsh.slip_rate_per_m * 0.1)  # ~100 slips, ~85 % of them beyond 1 cm laterally
    assert 0.6 * expected < slips < 1.1 * expected
    drift = integrate_increments(poses[0], d)[-1, 2] - integrate_increments(poses[0], no_slip_fields)[-1, 2]
    assert drift != 0.0
