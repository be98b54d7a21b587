"""CARMEN log reader/writer: conventions, round trip, bad input, and the real Radish logs."""

from __future__ import annotations

import dataclasses
import gzip

import numpy as np
import pytest

from fgslam import se2
from fgslam.errors import InputError
from fgslam.io.carmen import CarmenOptions, beam_angles, read_carmen_log, write_carmen_log
from fgslam.io.formats import detect_log_format
from frontends.odometry_noise import (
    OdometryNoiseConfig,
    integrate_increments,
    noisy_increments,
    odometry_covariance,
)

RADISH = "carmen_corrected_logs_radish"


def _flaser(ranges, pose=(1.0, 2.0, 0.5), stamp=3.25):
    r = " ".join(str(v) for v in ranges)
    p = " ".join(str(v) for v in pose)
    return f"FLASER {len(ranges)} {r} {p} {p} {stamp} host {stamp}\n"


def test_beam_angle_conventions():
    a180 = np.rad2deg(beam_angles(180))
    assert a180[0] == pytest.approx(-90.0) and a180[-1] == pytest.approx(89.0)
    a181 = np.rad2deg(beam_angles(181))
    assert a181[0] == pytest.approx(-90.0) and a181[-1] == pytest.approx(90.0)
    a361 = np.rad2deg(beam_angles(361))
    assert np.allclose(np.diff(a361), 0.5) and a361[-1] == pytest.approx(90.0)
    a360 = np.rad2deg(beam_angles(360))
    assert np.allclose(np.diff(a360), 0.5) and a360[-1] == pytest.approx(89.5)
    a = np.rad2deg(beam_angles(240, fov_deg=240.0))
    assert a[0] == pytest.approx(-120.0) and np.allclose(np.diff(a), 1.0)


def test_hand_written_log_points_offset_and_no_returns(tmp_path):
    ranges = [1.0] * 90 + [2.0] + [81.83] + [1.5] * 88  # 180 beams; beam 91 is a max-range "no return"
    text = (
        "# header\n"
        "PARAM robot_frontlaser_offset 0.25 nohost 0\n"
        "ODOM 0 0 0 0 0 0 0.1 pippo 0.1\n" + _flaser(ranges) + "NEFF 30.0\n" + _flaser([1.0] * 180, stamp=4.0)
    )
    path = tmp_path / "a.log.gz"
    with gzip.open(path, "wt") as fh:
        fh.write(text)
    assert detect_log_format(path) == "carmen"
    log = read_carmen_log(path)
    assert len(log) == 2 and log.params["robot_frontlaser_offset"] == "0.25"
    s = log.scans[0]
    assert s.line == 4 and s.stamp == 3.25 and s.n_beams == 180
    assert np.allclose(s.pose_xyt, [1.0, 2.0, 0.5])
    assert not s.valid[91] and s.valid.sum() == 179
    # beam 90 is straight ahead (angle 0): 2 m from the laser, which sits 0.25 m ahead of the robot centre
    assert np.allclose(s.points_xy[90], [2.25, 0.0])
    # beam 0 points right (-90 deg)
    assert np.allclose(s.points_xy[0], [0.25, -1.0], atol=1e-12)
    assert log.odom_poses_xyt.shape == (1, 3) and log.stamps_usable
    assert log.trajectory().stamps.tolist() == [3.25, 4.0]


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    src = tmp_path / "src.log"
    lines = ["PARAM robot_frontlaser_offset -0.04 nohost 0\n"]
    for k in range(5):
        r = np.round(rng.uniform(0.5, 20.0, 361), 6).tolist()
        lines.append(_flaser(r, pose=tuple(np.round(rng.normal(size=3), 6)), stamp=float(k) + 0.5))
    src.write_text("".join(lines))
    log = read_carmen_log(src)
    out = write_carmen_log(tmp_path / "out.log.gz", log.scans, log.params)
    back = read_carmen_log(out)
    assert back.params == log.params and len(back) == len(log)
    for a, b in zip(log.scans, back.scans):
        assert np.allclose(a.ranges, b.ranges, atol=1e-6)
        assert np.allclose(a.pose_xyt, b.pose_xyt, atol=1e-8)
        assert np.allclose(a.points_xy, b.points_xy, atol=1e-6)
        assert a.stamp == pytest.approx(b.stamp)


@pytest.mark.parametrize(
    "line, message",
    [
        ("FLASER 3 1 2\n", "needs 10 numbers"),
        ("FLASER x 1 2 3\n", "not an integer"),
        ("FLASER 2 1 abc 0 0 0 0 0 0 1.0 h 1.0\n", "'abc' is not a number"),
        ("FLASER 2 1 -2 0 0 0 0 0 0 1.0 h 1.0\n", "negative range"),
        ("FLASER 2 1 nan 0 0 0 0 0 0 1.0 h 1.0\n", "non-finite"),
        ("ODOM 1 2\n", "ODOM needs"),
        ("PARAM lonely\n", "PARAM needs"),
    ],
)
def test_bad_lines_name_file_and_line(tmp_path, line, message):
    path = tmp_path / "bad.log"
    path.write_text("# ok\n" + _flaser([1.0, 2.0]) + line)
    with pytest.raises(InputError, match=message) as info:
        read_carmen_log(path)
    text = str(info.value)
    assert f"{path}:3:" in text and "\n" not in text


def test_no_scans_and_missing_file(tmp_path):
    path = tmp_path / "empty.log"
    path.write_text("PARAM a 1 nohost 0\nODOM 0 0 0 0 0 0 0 h 0\n")
    with pytest.raises(InputError, match="no FLASER"):
        read_carmen_log(path)
    with pytest.raises(InputError, match="not found"):
        read_carmen_log(tmp_path / "nope.log")
    with pytest.raises(InputError):
        CarmenOptions(no_return_fraction=1.5)


def test_unusable_stamps_fall_back_to_order(tmp_path):
    path = tmp_path / "zero.log"
    path.write_text(_flaser([1.0, 2.0], stamp=0) + _flaser([1.0, 2.0], stamp=0) + _flaser([1.0, 2.0], stamp=0))
    log = read_carmen_log(path)
    assert not log.stamps_usable
    assert log.trajectory().stamps.tolist() == [0.0, 1.0, 2.0]


def test_real_intel_log(shared_data):
    log = read_carmen_log(shared_data / RADISH / "intel-corrected.log.gz")
    assert len(log) == 910 and all(s.n_beams == 180 for s in log.scans)
    assert log.laser_offset_x == 0.0
    assert 81.0 < log.no_return_range < 81.83  # the 81.83 m sentinel is a no-return
    frac_valid = np.mean([s.valid.mean() for s in log.scans])
    assert 0.9 < frac_valid < 1.0
    # the corrected poses make consecutive scans overlap: the map of the first 100 scans is sharp under the
    # -90 deg convention and blurs when the beams are shifted by one degree
    def n_cells(opts):
        lg = read_carmen_log(shared_data / RADISH / "intel-corrected.log.gz", opts) if opts else log
        pts = np.concatenate(
            [se2.transform_points(s.pose_xyt, s.points_xy[np.linalg.norm(s.points_xy, axis=1) < 15]) for s in lg.scans[:100]]
        )
        c = np.floor(pts / 0.05).astype(np.int64)
        return len(np.unique(c[:, 0] * 1_000_003 + c[:, 1]))

    assert n_cells(None) < 0.95 * n_cells(CarmenOptions(start_deg=-89.0))
    assert n_cells(None) < 0.95 * n_cells(CarmenOptions(start_deg=-91.0))


def test_noisy_odometry_is_seeded_and_drifts_as_documented():
    # a 100 m straight line in 0.5 m steps
    n = 201
    poses = np.zeros((n, 3))
    poses[:, 0] = np.arange(n) * 0.5
    cfg = OdometryNoiseConfig(seed=3)
    inc1 = noisy_increments(poses, cfg)
    assert np.array_equal(inc1, noisy_increments(poses, cfg))
    assert not np.array_equal(inc1, noisy_increments(poses, OdometryNoiseConfig(seed=4)))
    # the scale error is visible in the travelled distance (2 % of 100 m +- noise)
    assert np.sum(inc1[:, 0]) == pytest.approx(100.0 * 1.02, abs=0.5)
    # heading: bias 0.2 deg/m over 100 m = 20 deg, random walk sigma 1 deg/m * 0.5 m * sqrt(200) ~ 7 deg
    heading = np.rad2deg(np.sum(inc1[:, 2]))
    assert 20.0 - 4 * 7.1 < heading < 20.0 + 4 * 7.1
    # that window alone also holds 0 deg: the bias itself is checked against the same draws without it
    unbiased = noisy_increments(poses, dataclasses.replace(cfg, heading_bias_per_m=0.0))
    np.testing.assert_allclose(inc1[:, 2] - unbiased[:, 2], np.deg2rad(0.2) * 0.5, atol=1e-12)
    np.testing.assert_array_equal(inc1[:, :2], unbiased[:, :2])
    # per-step rotational noise has the documented sigma (1 deg per metre of the 0.5 m step)
    resid = inc1[:, 2] - np.deg2rad(0.2) * 0.5
    assert np.rad2deg(np.std(resid)) == pytest.approx(0.5, rel=0.2)
    dead = integrate_increments(poses[0], inc1)
    assert dead.shape == poses.shape and np.allclose(dead[0], poses[0])
    cov = odometry_covariance(inc1[0], cfg)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
