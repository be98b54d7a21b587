"""fgslam-hallway-log/1 reader/writer: round trip and bad inputs (one-line InputError naming file and line)."""

import numpy as np
import pytest
import yaml

from fgslam.errors import InputError
from fgslam.io.formats import detect_log_format
from fgslam.io.hallwaylog import HALLWAY_LOG_FORMAT, ScannerMeta, read_hallway_log, write_hallway_log
from frontends.sim.hallway import HallwaySimConfig, simulate_hallway_log


@pytest.fixture(scope="module")
def small_log():
    cfg = HallwaySimConfig(scene="hallway", seed=2, max_poses=2, scanner=ScannerMeta(steps_per_rev=128, scans_per_pose=1))
    return simulate_hallway_log(cfg)


def test_round_trip(tmp_path, small_log):
    write_hallway_log(tmp_path / "log", small_log)
    assert detect_log_format(tmp_path / "log") == HALLWAY_LOG_FORMAT
    back = read_hallway_log(tmp_path / "log")
    assert back.n_rows == small_log.n_rows > 100
    # the writer keeps 6 decimals of t, 7 of beta, 5 of range (10 µm) and 3 of power (dB)
    atol = {"t": 5e-7, "beta": 5e-8, "range": 5e-6, "power_db": 5e-4}
    for name, col in small_log.columns.items():
        assert np.allclose(back.columns[name], col, rtol=0, atol=atol.get(name, 0)), name
    assert np.array_equal(back.labels, small_log.labels)
    assert np.allclose(back.groundtruth.poses_xyt, small_log.groundtruth.poses_xyt, atol=1e-9)
    assert np.allclose(back.odometry.poses_xyt, small_log.odometry.poses_xyt, atol=1e-9)
    assert back.scanner == small_log.scanner and back.sensor == small_log.sensor
    assert np.allclose(back.scene.segments_xy, small_log.scene.segments_xy)
    assert back.scene.point_objects == small_log.scene.point_objects
    assert back.meta_extra["simulated"]["seed"] == 2


def _write(tmp_path, small_log):
    d = tmp_path / "log"
    write_hallway_log(d, small_log)
    return d


def _edit_line(path, lineno, new):
    lines = path.read_text().splitlines()
    lines[lineno - 1] = new
    path.write_text("\n".join(lines) + "\n")


def test_bad_header(tmp_path, small_log):
    d = _write(tmp_path, small_log)
    _edit_line(d / "measurements.csv", 1, "pose,scan,step,t,beta,rig,sensor,range")
    with pytest.raises(InputError, match=r"measurements.csv:1: header"):
        read_hallway_log(d)


def test_non_numeric_field_names_the_line(tmp_path, small_log):
    d = _write(tmp_path, small_log)
    _edit_line(d / "measurements.csv", 5, "0,0,3,0.03,0.1,0,0,abc,20.0")
    with pytest.raises(InputError, match=r"measurements.csv:5: field 'range' is not a number"):
        read_hallway_log(d)


def test_non_integer_and_out_of_range_fields(tmp_path, small_log):
    d = _write(tmp_path, small_log)
    _edit_line(d / "measurements.csv", 3, "0.5,0,3,0.03,0.1,0,0,2.0,20.0")
    with pytest.raises(InputError, match=r":3: field 'pose' must be an integer"):
        read_hallway_log(d)
    d = _write(tmp_path, small_log)
    _edit_line(d / "measurements.csv", 4, "0,0,3,0.03,0.1,2,0,2.0,20.0")
    with pytest.raises(InputError, match=r":4: rig must be 0"):
        read_hallway_log(d)
    d = _write(tmp_path, small_log)
    _edit_line(d / "measurements.csv", 6, "0,0,999,0.03,0.1,0,0,2.0,20.0")
    with pytest.raises(InputError, match=r":6: step outside"):
        read_hallway_log(d)


def test_meta_and_companion_file_errors(tmp_path, small_log):
    d = _write(tmp_path, small_log)
    meta = yaml.safe_load((d / "meta.yaml").read_text())
    meta["format"] = "fgslam-radar-log/1"
    (d / "meta.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(InputError, match="format must be"):
        read_hallway_log(d)
    d = _write(tmp_path, small_log)
    meta = yaml.safe_load((d / "meta.yaml").read_text())
    meta["scanner"]["steps_per_rev"] = 2
    (d / "meta.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(InputError, match="meta.yaml: scanner steps_per_rev"):
        read_hallway_log(d)
    d = _write(tmp_path, small_log)
    (d / "labels.csv").write_text("object\nwall\n")
    with pytest.raises(InputError, match="labels has 1 rows"):
        read_hallway_log(d)
    d = _write(tmp_path, small_log)
    (d / "groundtruth.tum").write_text("0 0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="groundtruth has 1 poses but odometry has 2"):
        read_hallway_log(d)
    (d / "odometry.tum").unlink()
    with pytest.raises(InputError, match="pose index 1 has no trajectory pose"):
        read_hallway_log(d)
    d = _write(tmp_path, small_log)
    (d / "scene.yaml").write_text("segments: [{object: w}]\n")
    with pytest.raises(InputError, match="scene.yaml: scene: bad segment"):
        read_hallway_log(d)
