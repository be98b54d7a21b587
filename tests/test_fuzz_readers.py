"""Fuzzing every reader and the config loader (issue 16): any corruption of a valid file either reads or raises a
one-line ``FgslamError`` (``InputError``/``ConfigError``), never another exception; truncations are detected.

Each property mutates small valid files written by our own writers (byte flips, inserted bytes, cuts, deleted or
duplicated lines, a token replaced by a hostile value: non-UTF-8 bytes, NaN/inf, 10^30, YAML aliases and tags, ...).
"""

from __future__ import annotations

import dataclasses
import enum
import gzip
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fgslam.config import from_dict, load_yaml, save_yaml
from fgslam.errors import ConfigError, FgslamError, FgslamWarning, InputError
from fgslam.grid import GridSpec, read_map_server, write_map_server
from fgslam.io.carmen import read_carmen_log
from fgslam.io.formats import detect_log_format
from fgslam.io.g2o import read_g2o_file
from fgslam.io.hallwaylog import MEASUREMENT_COLUMNS, HallwayLog, read_hallway_log, write_hallway_log
from fgslam.io.polarlog import PolarScan, PolarSensor, read_polar_log, write_polar_log
from fgslam.io.radarlog import RadarLog, read_radar_log, write_radar_log
from fgslam.io.rosbag import BagImportConfig
from fgslam.io.toro import read_toro_file
from fgslam.io.tum import read_tum_trajectory_file, write_tum_trajectory_file
from fgslam.posegraph import OptimizeConfig
from fgslam.types import Trajectory

FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

HOSTILE = ["", "nan", "inf", "-inf", "1e309", "-1", "0", "1" + "0" * 30, str(2**63), "abc", "\xff", "*a", "&a [1]",
           "[1, 2]", "{}", "true", "'false'", "null", "!!python/object/apply:os.system [ls]", "\x00", "1,2", ":",
           "- x", "\t", "{a: *b}", "0x10", "1_000", "9" * 400]


# ------------------------------------------------------------------ valid seeds (written by our writers)
def _trajectory(n: int) -> Trajectory:
    k = np.arange(n, dtype=float)
    return Trajectory(100.0 + k / 17.0, np.column_stack([0.1 * k, 0.01 * np.sin(k), 0.001 * k]))


def _radar_log(path: Path) -> Path:
    rng = np.random.default_rng(0)
    scan = np.repeat(np.arange(6), 4)
    traj = _trajectory(6)
    log = RadarLog(scan=scan, t=traj.stamps[scan] + 0.001, range=rng.uniform(1, 20, len(scan)),
                   azimuth=rng.uniform(-0.9, 0.9, len(scan)), rcs=rng.normal(0, 5, len(scan)),
                   doppler=rng.normal(0, 1, len(scan)), odometry=traj, groundtruth=traj,
                   meta_extra={"simulated": {"seed": 0}})
    return write_radar_log(path, log)


def _polar_log(path: Path) -> Path:
    sensor = PolarSensor(azimuths=8, range_bins=6, encoder_counts=64)
    scans = []
    for k in range(3):
        stamps = 1_000_000 * (k + 1) + np.arange(8) * 1000
        scans.append(PolarScan(stamps_us=stamps, encoder=np.arange(8) * 8, valid=np.ones(8, bool),
                               power=np.full((8, 6), 40 + k, np.uint8)))
    write_polar_log(path, sensor, scans, odometry=_trajectory(3))
    return path


def _hallway_log(path: Path) -> Path:
    n = 12
    cols = {"pose": np.repeat(np.arange(3), 4), "scan": np.zeros(n), "step": np.arange(n) % 8,
            "t": np.arange(n) * 0.01, "beta": np.linspace(0, 3, n), "rig": np.arange(n) % 2,
            "sensor": (np.arange(n) // 2) % 2, "range": np.linspace(1, 4, n), "power_db": np.full(n, 30.0)}
    log = HallwayLog(columns=cols, sensor={"max_range": 12.0}, groundtruth=_trajectory(3))
    return write_hallway_log(path, log)


CARMEN_TEXT = "PARAM robot_front_laser_max 50.0 nohost 0\n" + "".join(
    f"FLASER 5 {' '.join(f'{2.0 + 0.1 * b + 0.01 * k:.2f}' for b in range(5))} {0.1 * k:.2f} 0 0 {0.1 * k:.2f} 0 0 "
    f"{1000.0 + k:.2f} nohost {1000.0 + k:.2f}\n" for k in range(8))
G2O_TEXT = ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 2 2 0 0.1\n"
            "EDGE_SE2 0 1 1 0 0 100 0 0 100 0 1000\nEDGE_SE2 1 2 1 0 0.1 100 0 0 100 0 1000\n"
            "EDGE_SE2 0 2 2 0 0.1 10 0 0 10 0 100\n")
TORO_TEXT = "VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 100 0 100 1000 0 0\n"


@dataclasses.dataclass(frozen=True)
class _Inner:
    sigma: float = 0.1
    enabled: bool = True


class _Kind(enum.Enum):
    A = "a"
    B = "b"


@dataclasses.dataclass(frozen=True)
class _Config:
    """A config with every kind of field the project's configs use."""

    kind: _Kind = _Kind.A
    use_rail: bool = True
    rate: float = 17.0
    count: int = 3
    name: str = "x"
    start_sigma_xyt: tuple[float, float, float] = (0.1, 0.1, 0.01)
    table: tuple[tuple[float, float], ...] = ((0.0, 1.0),)
    inner: _Inner = _Inner()
    optional: float | None = None


# ------------------------------------------------------------------ mutations
@st.composite
def mutations(draw):
    kind = draw(st.sampled_from(["flip", "insert", "cut", "drop_line", "dup_line", "token"]))
    return kind, draw(st.integers(0, 10**6)), draw(st.binary(min_size=1, max_size=6)), draw(st.sampled_from(HOSTILE))


def mutate(data: bytes, m) -> bytes:
    kind, pos, blob, token = m
    if not data:
        return blob
    i = pos % len(data)
    if kind == "flip":
        return data[:i] + bytes([data[i] ^ (1 + pos % 255)]) + data[i + 1:]
    if kind == "insert":
        return data[:i] + blob + data[i:]
    if kind == "cut":
        return data[:i]
    lines = data.split(b"\n")
    j = pos % len(lines)
    if kind == "drop_line":
        return b"\n".join(lines[:j] + lines[j + 1:])
    if kind == "dup_line":
        return b"\n".join(lines[:j + 1] + lines[j:])
    parts = [p for p in lines[j].replace(b",", b" ").split(b" ")]
    k = pos % max(len(parts), 1)
    parts[k] = token.encode("utf-8", "surrogatepass") if token != "\xff" else b"\xff"
    lines[j] = (b"," if b"," in lines[j] else b" ").join(parts)
    return b"\n".join(lines)


def only_fgslam_errors(read, *args):
    """Run a reader: success or an FgslamError whose message is one line are the only allowed outcomes."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FgslamWarning)
        try:
            read(*args)
        except FgslamError as exc:
            assert "\n" not in str(exc), f"multi-line error: {exc!r}"


def _fresh(tmp_path_factory, name: str, make) -> Path:
    d = tmp_path_factory.mktemp(name)
    return make(d / "log")


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    return {
        "radar": _fresh(tmp_path_factory, "radar", _radar_log),
        "polar": _fresh(tmp_path_factory, "polar", _polar_log),
        "hallway": _fresh(tmp_path_factory, "hallway", _hallway_log),
    }


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "case"
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    return dst


def _mutated_copy(src: Path, tmp_path: Path, file: str, m) -> Path:
    dst = _copy(src, tmp_path)
    (dst / file).write_bytes(mutate((dst / file).read_bytes(), m))
    return dst


# ------------------------------------------------------------------ properties
def test_seeds_read_back(seeds):
    with warnings.catch_warnings():
        warnings.simplefilter("error", FgslamWarning)  # our writers record counts: no warning
        assert read_radar_log(seeds["radar"]).n_detections == 24
        assert len(read_polar_log(seeds["polar"])) == 3
        assert read_hallway_log(seeds["hallway"]).n_rows == 12


@FUZZ
@given(file=st.sampled_from(["meta.yaml", "detections.csv", "odometry.tum", "groundtruth.tum"]), m=mutations())
def test_radar_log_reader(seeds, tmp_path, file, m):
    only_fgslam_errors(read_radar_log, _mutated_copy(seeds["radar"], tmp_path, file, m))


@FUZZ
@given(file=st.sampled_from(["meta.yaml", "odometry.tum"]), m=mutations())
def test_polar_log_reader(seeds, tmp_path, file, m):
    only_fgslam_errors(lambda p: [read_polar_log(p).scan(k) for k in range(3)],
                       _mutated_copy(seeds["polar"], tmp_path, file, m))


@FUZZ
@given(m=mutations())
def test_polar_scan_png(seeds, tmp_path, m):
    d = _copy(seeds["polar"], tmp_path)
    png = sorted((d / "radar").glob("*.png"))[1]
    png.write_bytes(mutate(png.read_bytes(), m))
    only_fgslam_errors(lambda p: [read_polar_log(p).scan(k) for k in range(3)], d)


@FUZZ
@given(file=st.sampled_from(["meta.yaml", "measurements.csv", "groundtruth.tum"]), m=mutations())
def test_hallway_log_reader(seeds, tmp_path, file, m):
    only_fgslam_errors(read_hallway_log, _mutated_copy(seeds["hallway"], tmp_path, file, m))


@FUZZ
@given(m=mutations(), gz=st.booleans())
def test_carmen_reader(tmp_path, m, gz):
    data = mutate(CARMEN_TEXT.encode(), m)
    path = tmp_path / "x.log"  # gzip or not, recognised by its bytes
    path.write_bytes(gzip.compress(data) if gz else data)
    only_fgslam_errors(read_carmen_log, path)
    only_fgslam_errors(detect_log_format, path)


@FUZZ
@given(m=mutations())
def test_pose_graph_readers(tmp_path, m):
    (tmp_path / "g.g2o").write_bytes(mutate(G2O_TEXT.encode(), m))
    (tmp_path / "t.graph").write_bytes(mutate(TORO_TEXT.encode(), m))
    only_fgslam_errors(read_g2o_file, tmp_path / "g.g2o")
    only_fgslam_errors(read_toro_file, tmp_path / "t.graph")


@FUZZ
@given(m=mutations())
def test_tum_reader(tmp_path, m):
    path = write_tum_trajectory_file(tmp_path / "a.tum", _trajectory(5))
    path.write_bytes(mutate(path.read_bytes(), m))
    only_fgslam_errors(read_tum_trajectory_file, path)


@FUZZ
@given(m=mutations())
def test_map_server_reader(tmp_path, m):
    spec = GridSpec(0.0, 0.0, 0.1, 6, 4)
    _, yaml_path = write_map_server(tmp_path / "map", spec, np.full((4, 6), 205, np.uint8))
    yaml_path.write_bytes(mutate(yaml_path.read_bytes(), m))
    only_fgslam_errors(read_map_server, yaml_path)


@FUZZ
@given(m=mutations(), cls=st.sampled_from([_Config, OptimizeConfig, BagImportConfig]))
def test_config_loader(tmp_path, m, cls):
    path = save_yaml(tmp_path / "c.yaml", cls())
    path.write_bytes(mutate(path.read_bytes(), m))
    only_fgslam_errors(lambda p: from_dict(cls, load_yaml(p), str(p)), path)


# ------------------------------------------------------------------ specific refusals
@pytest.mark.parametrize("text, match", [
    ("use_rail: 'false'\n", "true or false"),
    ("use_rail: 1\n", "true or false"),
    ("start_sigma_xyt: [0.1]\n", "expected 3 values"),
    ("start_sigma_xyt: [a, 0.1, 0.1]\n", "expected a number"),
    ("rate: abc\n", "expected a number"),
    ("name: 3\n", "expected a string"),
    ("table: [[1.0]]\n", "expected 2 values"),
    ("inner: {enabled: 'yes'}\n", "true or false"),
    ("x: &s [0.1, 0.1, 0.1]\nstart_sigma_xyt: *s\n", "aliases"),
    ("- 1\n", "mapping"),
])
def test_config_type_errors(tmp_path, text, match):
    path = tmp_path / "c.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match=match):
        from_dict(_Config, load_yaml(path), str(path))


def test_billion_laughs_is_refused_fast(tmp_path, seeds):
    laughs = "a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n" + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [" + ", ".join([f"*{chr(97 + i)}"] * 9) + "]\n" for i in range(8))
    (tmp_path / "c.yaml").write_text(laughs)
    with pytest.raises(ConfigError, match="aliases"):
        load_yaml(tmp_path / "c.yaml")
    d = _copy(seeds["radar"], tmp_path)
    (d / "meta.yaml").write_text((d / "meta.yaml").read_text() + laughs)
    with pytest.raises(InputError, match="aliases"):
        read_radar_log(d)


def test_non_utf8_names_line_and_byte(tmp_path, seeds):
    d = _copy(seeds["radar"], tmp_path)
    lines = (d / "detections.csv").read_bytes().split(b"\n")
    lines[3] += b"\xff"
    (d / "detections.csv").write_bytes(b"\n".join(lines))
    with pytest.raises(InputError, match=r"detections\.csv:4: column \d+: byte 0xff is not UTF-8"):
        read_radar_log(d)


@pytest.mark.parametrize("keep", [0, 5, 23])
def test_truncated_detections_are_detected(tmp_path, seeds, keep):
    d = _copy(seeds["radar"], tmp_path)
    lines = (d / "detections.csv").read_text().splitlines()
    (d / "detections.csv").write_text("\n".join(lines[: 1 + keep]) + "\n")
    with pytest.raises(InputError, match="meta.yaml counts 24"):
        read_radar_log(d)


def test_meta_cut_before_counts_warns_and_old_logs_still_read(tmp_path, seeds):
    d = _copy(seeds["radar"], tmp_path)
    text = (d / "meta.yaml").read_text()
    (d / "meta.yaml").write_text(text[: text.index("counts:")])
    with pytest.warns(FgslamWarning, match="no 'counts' block"):
        assert read_radar_log(d).n_detections == 24


@pytest.mark.parametrize("old, new, match", [
    ("rate_hz: 17.0", "rate_hz: abc", "must be a number"),
    ("max_range: 70.0", "max_range: 0", "must be > 0"),
    ("range_sigma: 0.1", "range_sigma: -0.1", "must be > 0"),
    ("fov_deg: 120.0", "fov_deg: 400", "at most 360"),
    ("fov_deg: 120.0", "fov_deg:", "sensor.fov_deg' is empty"),  # found by the fuzz test: was a TypeError
    ("rate_hz: 17.0", "rate_hz: null", "sensor.rate_hz' is empty"),
])
def test_sensor_fields_are_typed(tmp_path, seeds, old, new, match):
    d = _copy(seeds["radar"], tmp_path)
    text = (d / "meta.yaml").read_text()
    assert old in text
    (d / "meta.yaml").write_text(text.replace(old, new))
    with pytest.raises(InputError, match=match):
        read_radar_log(d)


def test_mount_must_be_a_mapping(tmp_path, seeds):
    d = _copy(seeds["radar"], tmp_path)
    text = (d / "meta.yaml").read_text()
    start = text.index("  mount:")
    end = text.index("  rate_hz:")
    (d / "meta.yaml").write_text(text[:start] + "  mount: [1, 2]\n" + text[end:])
    with pytest.raises(InputError, match="sensor.mount"):
        read_radar_log(d)


def test_azimuth_far_beyond_the_field_of_view(tmp_path, seeds):
    d = _copy(seeds["radar"], tmp_path)
    lines = (d / "detections.csv").read_text().splitlines()
    cells = lines[2].split(",")
    cells[3] = "1.5"  # 86 deg, the field of view ends at 60 deg
    lines[2] = ",".join(cells)
    (d / "detections.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"detections\.csv:3: field 'azimuth'"):
        read_radar_log(d)


def test_odometry_directory_is_an_error(tmp_path, seeds):
    d = _copy(seeds["radar"], tmp_path)
    (d / "odometry.tum").unlink()
    (d / "odometry.tum").mkdir()
    with pytest.raises(InputError, match="is a directory"):
        read_radar_log(d)


def test_huge_ids_are_refused(tmp_path):
    (tmp_path / "g.g2o").write_text(G2O_TEXT + f"EDGE_SE2 0 {10**30} 1 0 0 1 0 0 1 0 1\n")
    with pytest.raises(InputError, match="too large"):
        read_g2o_file(tmp_path / "g.g2o")


def test_png_decompression_bomb_is_refused(tmp_path, seeds):
    import struct
    import zlib

    d = _copy(seeds["polar"], tmp_path)
    ihdr = b"IHDR" + struct.pack(">IIBBBBB", 30000, 30000, 8, 0, 0, 0, 0)
    png = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + ihdr + struct.pack(">I", zlib.crc32(ihdr))
    sorted((d / "radar").glob("*.png"))[0].write_bytes(png)
    with pytest.raises(InputError, match="cannot read PNG|azimuths x"):
        read_polar_log(d).scan(0)


def test_missing_polar_scans_are_detected(tmp_path, seeds):
    d = _copy(seeds["polar"], tmp_path)
    sorted((d / "radar").glob("*.png"))[-1].unlink()
    with pytest.raises(InputError, match="meta.yaml counts 3"):
        read_polar_log(d)
