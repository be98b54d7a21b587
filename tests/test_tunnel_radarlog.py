"""fgslam-radar-log/1 reader/writer: round trips and one-line errors on bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from fgslam.errors import InputError
from fgslam.io.radarlog import RADAR_LOG_FORMAT, RadarLog, read_radar_log, write_radar_log
from fgslam.types import Rail, Trajectory


def _log(n_scans: int = 30, seed: int = 0, with_odometry: bool = True, empty: tuple[int, ...] = (3, 4)) -> RadarLog:
    rng = np.random.default_rng(seed)
    sizes = rng.integers(1, 6, n_scans)
    sizes[list(empty)] = 0
    scan = np.repeat(np.arange(n_scans), sizes)
    stamps = 10.0 + np.arange(n_scans) / 17.0
    m = len(scan)
    poses = np.column_stack([np.arange(n_scans) * 0.05, rng.normal(0, 0.01, n_scans), rng.normal(0, 0.002, n_scans)])
    traj = Trajectory(stamps, poses) if with_odometry else None
    return RadarLog(
        scan=scan,
        t=stamps[scan],
        range=rng.uniform(0.5, 30, m),
        azimuth=rng.uniform(-1, 1, m),
        rcs=rng.normal(0, 8, m),
        doppler=rng.normal(0, 0.3, m),
        rail=Rail(np.array([0.0, 0.1]), 0.0, 0.02, 0.006),
        odometry=traj,
        groundtruth=traj,
        extra={"snr": rng.uniform(0, 30, m)},
        meta_extra={"simulated": {"seed": seed}},
    )


def test_round_trip(tmp_path: Path) -> None:
    log = _log()
    write_radar_log(tmp_path, log)
    back = read_radar_log(tmp_path)
    assert back.n_scans == log.n_scans == 30
    assert back.n_detections == log.n_detections
    np.testing.assert_array_equal(back.scan, log.scan)
    for name in ("t", "range", "azimuth", "rcs", "doppler"):
        np.testing.assert_allclose(getattr(back, name), getattr(log, name), atol=1e-4)
    np.testing.assert_allclose(back.extra["snr"], log.extra["snr"], rtol=1e-9)
    np.testing.assert_allclose(back.odometry.poses_xyt, log.odometry.poses_xyt, atol=1e-8)
    assert back.rail.to_mapping() == log.rail.to_mapping()
    assert back.meta_extra["simulated"]["seed"] == 0
    assert back.sensor["model"] == "ARS408-21"
    np.testing.assert_allclose(back.mount_xyt, [0, 0, np.pi / 2])


def test_empty_scans_are_iterated_with_their_time(tmp_path: Path) -> None:
    log = _log()
    views = list(log.scans())
    assert len(views) == 30
    assert len(views[3]) == 0 and len(views[4]) == 0
    np.testing.assert_allclose(views[4].stamp, log.odometry.stamps[4])
    assert np.sum(log.scan_sizes()) == log.n_detections
    for v in views:
        assert np.all(log.scan[v.rows] == v.index)


def test_no_trajectory_contiguous_scans_ok_gap_fails(tmp_path: Path) -> None:
    log = _log(with_odometry=False, empty=())
    assert log.n_scans == 30
    np.testing.assert_allclose(log.scan_stamps, 10.0 + np.arange(30) / 17.0)
    with pytest.raises(InputError, match="scan index gap"):
        _log(with_odometry=False, empty=(5,))


def _write_good(tmp_path: Path) -> Path:
    write_radar_log(tmp_path, _log())
    return tmp_path


def _edit_csv(path: Path, line: int, col: str, value: str) -> None:
    lines = (path / "detections.csv").read_text().splitlines()
    header = lines[0].split(",")
    fields = lines[line - 1].split(",")
    fields[header.index(col)] = value
    lines[line - 1] = ",".join(fields)
    (path / "detections.csv").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (lambda p: (p / "meta.yaml").unlink(), "no meta.yaml"),
        (lambda p: (p / "meta.yaml").write_text(yaml.safe_dump({"format": "fgslam-polar-log/1"})), "format"),
        (lambda p: _edit_csv(p, 5, "range", "abc"), r"detections.csv:5: field 'range' is not numeric"),
        (lambda p: _edit_csv(p, 6, "range", "nan"), r"detections.csv:6: field 'range' must be finite"),
        (lambda p: _edit_csv(p, 7, "azimuth", "x1"), r"detections.csv:7: field 'azimuth' is not numeric"),
        (lambda p: _edit_csv(p, 9, "scan", "0"), r"detections.csv:9: field 'scan' decreases"),
        (lambda p: _edit_csv(p, 9, "t", "9.0"), r"field 't'"),
        (lambda p: _edit_csv(p, 3, "scan", "1.5"), r"detections.csv:3: field 'scan' is not an integer"),
    ],
)
def test_bad_inputs_name_file_row_and_field(tmp_path: Path, edit, pattern: str) -> None:
    path = _write_good(tmp_path)
    edit(path)
    with pytest.raises(InputError, match=pattern) as info:
        read_radar_log(path)
    assert "\n" not in str(info.value)


def _drop_column(path: Path, name: str) -> None:
    text = (path / "detections.csv").read_text().splitlines()
    idx = text[0].split(",").index(name)
    text = [",".join(f for j, f in enumerate(line.split(",")) if j != idx) for line in text]
    (path / "detections.csv").write_text("\n".join(text) + "\n")


def test_missing_column(tmp_path: Path) -> None:
    path = _write_good(tmp_path)
    _drop_column(path, "rcs")
    with pytest.raises(InputError, match=r"detections.csv:1: missing column\(s\) \['rcs'\]"):
        read_radar_log(path)


def test_missing_doppler_column_reads_as_not_measured(tmp_path: Path) -> None:
    """Issue 5: a log without Doppler (column missing or NaN) runs with Doppler disabled, so it must read."""
    path = _write_good(tmp_path)
    _drop_column(path, "doppler")
    log = read_radar_log(path)
    assert log.n_detections > 0 and np.all(np.isnan(log.doppler))


def test_timestamps_out_of_order(tmp_path: Path) -> None:
    path = _write_good(tmp_path)
    lines = (path / "detections.csv").read_text().splitlines()
    # swap the t of two rows in different scans: t decreases
    h = lines[0].split(",").index("t")
    a, b = lines[2].split(","), lines[-1].split(",")
    a[h], b[h] = b[h], a[h]
    lines[2], lines[-1] = ",".join(a), ",".join(b)
    (path / "detections.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"detections.csv:4: field 't' is out of order"):
        read_radar_log(path)


def test_trajectory_length_mismatch_and_scan_beyond_trajectory(tmp_path: Path) -> None:
    path = _write_good(tmp_path)
    lines = (path / "odometry.tum").read_text().splitlines()
    (path / "odometry.tum").write_text("\n".join(lines[:10]) + "\n")
    with pytest.raises(InputError, match="one pose per scan"):
        read_radar_log(path)
    (path / "groundtruth.tum").unlink()
    with pytest.raises(InputError, match="has no pose in the per-scan trajectory"):
        read_radar_log(path)


def test_format_constant_matches_detector(tmp_path: Path) -> None:
    from fgslam.io.formats import detect_log_format

    write_radar_log(tmp_path, _log())
    assert detect_log_format(tmp_path) == RADAR_LOG_FORMAT
