"""fgslam-polar-log/1: byte layout, round trips and bad inputs."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import yaml
from PIL import Image

from fgslam.errors import InputError
from fgslam.io.formats import detect_log_format
from fgslam.io.polarlog import (GpsFixes, PolarScan, PolarSensor, decode_polar_image, encode_polar_image,
                                read_gps_csv, read_polar_log, read_polar_scan, write_gps_csv, write_polar_log,
                                write_polar_scan)
from fgslam.types import Trajectory

SENSOR = PolarSensor(azimuths=8, range_bins=5, encoder_counts=5600, min_range=0.0, range_resolution=0.0596)


def _scan(rng, t0=1_600_000_000_000_000):
    return PolarScan(t0 + np.arange(8, dtype=np.int64) * 31_250, (np.arange(8) * 700).astype(np.uint16),
                     rng.uniform(size=8) > 0.2, rng.integers(0, 256, (8, 5), dtype=np.uint8))


def test_byte_layout_matches_oxford_boreas_decoding():
    scan = _scan(np.random.default_rng(0))
    img = encode_polar_image(scan)
    assert img.shape == (8, 11 + 5) and img.dtype == np.uint8
    for a in range(8):
        t, enc, flag = struct.unpack("<qHB", img[a, :11].tobytes())
        assert t == scan.stamps_us[a] and enc == scan.encoder[a]
        assert (flag == 255) == scan.valid[a]
    # the SDKs' own expressions
    assert np.array_equal(img[:, :8].copy().view(np.int64).ravel(), scan.stamps_us)
    assert np.allclose(img[:, 8:10].copy().view(np.uint16).ravel() / 5600.0 * 2 * np.pi, scan.azimuths_rad(SENSOR))
    assert np.array_equal(img[:, 11:], scan.power)


def test_png_and_log_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    scans = [_scan(rng, 1_000_000_000 + i * 250_000) for i in range(3)]
    odo = Trajectory(np.linspace(999.0, 1001.0, 5), rng.normal(size=(5, 3)) * 0.1)
    gps = GpsFixes(np.array([999.5, 1000.5]), np.array([[1.0, 2.0], [np.nan, np.nan]]), np.array([True, False]))
    write_polar_log(tmp_path, SENSOR, scans, odometry=odo, gps=gps, groundtruth=odo,
                    gyro=(np.array([999.0, 1000.0]), np.array([0.1, -0.2])), extra_meta={"simulated": {"seed": 3}})
    assert detect_log_format(tmp_path) == "fgslam-polar-log/1"
    log = read_polar_log(tmp_path)
    assert log.sensor == SENSOR and len(log) == 3 and log.meta["simulated"]["seed"] == 3
    for k, s in enumerate(scans):
        r = log.scan(k)
        for name in ("stamps_us", "encoder", "valid", "power"):
            assert np.array_equal(getattr(r, name), getattr(s, name))
    assert np.allclose(log.odometry.poses_xyt, odo.poses_xyt, atol=1e-8)
    assert np.array_equal(log.gps.valid, gps.valid) and np.allclose(log.gps.positions_xy[0], [1.0, 2.0])
    assert np.allclose(log.gyro[1], [0.1, -0.2])


def test_bad_inputs(tmp_path):
    rng = np.random.default_rng(2)
    write_polar_log(tmp_path, SENSOR, [_scan(rng)])
    png = next((tmp_path / "radar").glob("*.png"))
    # RGB image
    Image.fromarray(np.zeros((8, 16, 3), np.uint8)).save(tmp_path / "rgb.png")
    with pytest.raises(InputError, match="mode L"):
        read_polar_scan(tmp_path / "rgb.png")
    # wrong size against meta
    with pytest.raises(InputError, match="azimuths x"):
        read_polar_scan(png, PolarSensor(azimuths=9, range_bins=5, encoder_counts=5600))
    # encoder beyond encoder_counts
    with pytest.raises(InputError, match="encoder count"):
        read_polar_scan(png, PolarSensor(azimuths=8, range_bins=5, encoder_counts=1000))
    # decreasing timestamps
    bad = _scan(rng)
    bad = PolarScan(bad.stamps_us[::-1].copy(), bad.encoder, bad.valid, bad.power)
    write_polar_scan(tmp_path / "dec.png", bad)
    with pytest.raises(InputError, match="decrease at row"):
        read_polar_scan(tmp_path / "dec.png", SENSOR)
    with pytest.raises(InputError, match="no range bins"):
        decode_polar_image(np.zeros((4, 11), np.uint8))
    # non-integer file name
    (tmp_path / "radar" / "abc.png").write_bytes(png.read_bytes())
    with pytest.raises(InputError, match="integer timestamp"):
        read_polar_log(tmp_path)
    (tmp_path / "radar" / "abc.png").unlink()
    # meta problems
    meta = yaml.safe_load((tmp_path / "meta.yaml").read_text())
    del meta["sensor"]["range_bins"]
    (tmp_path / "meta.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(InputError, match="range_bins"):
        read_polar_log(tmp_path)
    meta["sensor"]["range_bins"] = -3
    (tmp_path / "meta.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(InputError, match="positive integer"):
        read_polar_log(tmp_path)
    meta["format"] = "fgslam-radar-log/1"
    (tmp_path / "meta.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(InputError, match="format must be"):
        read_polar_log(tmp_path)


def test_gps_csv_errors_name_the_line(tmp_path):
    p = tmp_path / "gps.csv"
    write_gps_csv(p, GpsFixes(np.array([1.0, 2.0]), np.array([[0.0, 1.0], [2.0, 3.0]]), np.array([True, True])))
    assert np.allclose(read_gps_csv(p).positions_xy, [[0, 1], [2, 3]])
    p.write_text("t,x,y,valid\n1.0,0,0,1\n2.0,nan,0,1\n")
    with pytest.raises(InputError, match=r"gps.csv:3: valid GPS fix"):
        read_gps_csv(p)
    p.write_text("t,x,y,valid\n2.0,0,0,1\n1.0,0,0,1\n")
    with pytest.raises(InputError, match=r":3: time"):
        read_gps_csv(p)
    p.write_text("t,x,valid\n")
    with pytest.raises(InputError, match="header"):
        read_gps_csv(p)
