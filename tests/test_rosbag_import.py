"""ROS bag import: round trips through bags written here (ROS 1 .bag, ROS 2 .db3 and .mcap) and bad inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from fgslam.cli import main
from fgslam.errors import ConfigError, FgslamError, InputError, OutputExistsError
from fgslam.io.radarlog import read_radar_log
from fgslam.io.rosbag import BagImportConfig, MessageKind, TimeSource, import_bag

RETURN_MSG = """float32 range
float32 azimuth
float32 elevation
float32 doppler_velocity
float32 amplitude
"""
SCAN_MSG = {  # the current radar_msgs spelling and the older one
    "returns": "std_msgs/Header header\nradar_msgs/RadarReturn[] returns\n",
    "points": "std_msgs/Header header\nradar_msgs/RadarReturn[] points\n",
}
T0 = 1_700_000_000.0  # s, header stamps of the synthetic bags
RATE = 10.0  # Hz
N_SCANS = 12


def _typestore(ros1: bool, spelling: str = "returns"):
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = {}
    types.update(get_types_from_msg(RETURN_MSG, "radar_msgs/msg/RadarReturn"))
    types.update(get_types_from_msg(SCAN_MSG[spelling], "radar_msgs/msg/RadarScan"))
    ts.register(types)
    return ts


def _scene(seed: int) -> list[dict]:
    """Per scan: detections (range, azimuth, rcs, doppler) as float32 values, some scans empty."""
    rng = np.random.default_rng(seed)
    scans = []
    for k in range(N_SCANS):
        n = 0 if k in (3, 7) else int(rng.integers(1, 40))
        scans.append({
            "t": T0 + k / RATE,
            "range": rng.uniform(0.5, 60.0, n).astype(np.float32),
            "azimuth": rng.uniform(-1.0, 1.0, n).astype(np.float32),
            "rcs": rng.uniform(-20.0, 30.0, n).astype(np.float32),
            "doppler": rng.uniform(-5.0, 5.0, n).astype(np.float32),
        })
    return scans


def _time(ts, t: float):
    sec = int(np.floor(t))
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))


def _header(ts, t: float, frame: str, ros1: bool):
    kwargs = {"seq": 0} if ros1 else {}
    return ts.types["std_msgs/msg/Header"](stamp=_time(ts, t), frame_id=frame, **kwargs)


def _cloud(ts, scan: dict, ros1: bool, doppler_name: str):
    """PointCloud2 with x, y, z, rcs, <doppler_name> float32 fields and 4 padding bytes per point."""
    PointField = ts.types["sensor_msgs/msg/PointField"]
    names = ["x", "y", "z", "rcs", doppler_name]
    fields = [PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(names)]
    point_step = 24  # 5 floats + 4 bytes padding
    n = len(scan["range"])
    rec = np.zeros(n, dtype=np.dtype({"names": names, "formats": ["<f4"] * 5,
                                      "offsets": [0, 4, 8, 12, 16], "itemsize": point_step}))
    rec["x"] = scan["range"] * np.cos(scan["azimuth"])
    rec["y"] = scan["range"] * np.sin(scan["azimuth"])
    rec["rcs"], rec[doppler_name] = scan["rcs"], scan["doppler"]
    data = np.frombuffer(rec.tobytes(), dtype=np.uint8)
    return ts.types["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, scan["t"], "radar", ros1), height=1, width=n, fields=fields, is_bigendian=False,
        point_step=point_step, row_step=point_step * n, data=data, is_dense=True)


def _radar_scan(ts, scan: dict, ros1: bool, spelling: str):
    Ret = ts.types["radar_msgs/msg/RadarReturn"]
    returns = [Ret(range=float(r), azimuth=float(a), elevation=0.0, doppler_velocity=float(d), amplitude=float(c))
               for r, a, d, c in zip(scan["range"], scan["azimuth"], scan["doppler"], scan["rcs"])]
    return ts.types["radar_msgs/msg/RadarScan"](header=_header(ts, scan["t"], "radar", ros1), **{spelling: returns})


def _odometry(ts, t: float, ros1: bool):
    """Straight line with constant yaw rate: x = t', y = 0.5 t', yaw = 0.2 t' (t' = t - T0)."""
    tt = t - T0
    yaw = 0.2 * tt
    g = ts.types
    pose = g["geometry_msgs/msg/Pose"](
        position=g["geometry_msgs/msg/Point"](x=tt, y=0.5 * tt, z=0.0),
        orientation=g["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=np.sin(yaw / 2), w=np.cos(yaw / 2)))
    cov = np.zeros(36)
    twist = g["geometry_msgs/msg/Twist"](linear=g["geometry_msgs/msg/Vector3"](x=1.0, y=0.0, z=0.0),
                                         angular=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.2))
    return g["nav_msgs/msg/Odometry"](
        header=_header(ts, t, "odom", ros1), child_frame_id="base_link",
        pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=g["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov))


def write_bag(path: Path, storage: str, scans: list[dict], spelling: str = "returns",
              doppler_name: str = "v_r") -> Path:
    """A bag with /radar/cloud (PointCloud2), /radar/scan (RadarScan), /odom (Odometry at 50 Hz), /bad (String).

    ``storage``: ``ros1`` (.bag), ``sqlite3`` or ``mcap`` (ROS 2). The bag record time lags the header by 5 ms.
    """
    ros1 = storage == "ros1"
    ts = _typestore(ros1, spelling)
    odom_t = T0 - 0.1 + np.arange(int((N_SCANS / RATE + 0.2) * 50)) / 50.0
    msgs = [("/radar/cloud", "sensor_msgs/msg/PointCloud2", s["t"], _cloud(ts, s, ros1, doppler_name)) for s in scans]
    msgs += [("/radar/scan", "radar_msgs/msg/RadarScan", s["t"], _radar_scan(ts, s, ros1, spelling)) for s in scans]
    msgs += [("/odom", "nav_msgs/msg/Odometry", t, _odometry(ts, t, ros1)) for t in odom_t]
    msgs += [("/bad", "std_msgs/msg/String", T0, ts.types["std_msgs/msg/String"](data="hello"))]
    msgs.sort(key=lambda m: m[2])
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
    with writer:
        conns = {}
        for topic, msgtype, _, _ in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        for topic, msgtype, t, msg in msgs:
            raw = ts.serialize_ros1(msg, msgtype) if ros1 else ts.serialize_cdr(msg, msgtype)
            writer.write(conns[topic], int(round((t + 0.005) * 1e9)), raw)
    return path


def _bag_path(tmp_path: Path, storage: str, name: str = "test") -> Path:
    return tmp_path / (f"{name}.bag" if storage == "ros1" else name)


def _check_log(out: Path, scans: list[dict], with_odometry: bool) -> None:
    log = read_radar_log(out)
    sizes = np.array([len(s["range"]) for s in scans])
    stamps = np.array([s["t"] for s in scans])
    keep = np.ones(len(scans), bool) if with_odometry else sizes > 0  # empty scans need a per-scan pose
    assert log.n_scans == int(keep.sum())
    np.testing.assert_array_equal(log.scan_sizes(), sizes[keep])
    np.testing.assert_allclose(log.scan_stamps, stamps[keep], atol=2e-9 * T0)
    ref = {c: np.concatenate([s[c] for s in scans]).astype(float) for c in ("range", "azimuth", "rcs", "doppler")}
    # float32 inputs; ranges/azimuths of clouds pass through x, y
    np.testing.assert_allclose(log.range, ref["range"], rtol=1e-5)
    np.testing.assert_allclose(log.azimuth, ref["azimuth"], atol=1e-5)
    np.testing.assert_allclose(log.rcs, ref["rcs"], atol=1e-4)
    np.testing.assert_allclose(log.doppler, ref["doppler"], atol=1e-5)
    if with_odometry:
        tt = log.odometry.stamps - T0
        np.testing.assert_allclose(log.odometry.stamps, stamps, atol=2e-9 * T0)
        expect = np.column_stack([tt, 0.5 * tt, 0.2 * tt])
        np.testing.assert_allclose(log.odometry.poses_xyt, expect, atol=1e-6)
    else:
        assert log.odometry is None


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
@pytest.mark.parametrize("topic", ["/radar/cloud", "/radar/scan"])
def test_round_trip_with_odometry(tmp_path, storage, topic):
    scans = _scene(seed=11)
    bag = write_bag(_bag_path(tmp_path, storage), storage, scans)
    res = import_bag(bag, topic, tmp_path / "log", BagImportConfig(odom_topic="/odom"))
    assert res.kind is (MessageKind.POINTCLOUD2 if topic == "/radar/cloud" else MessageKind.RADAR_SCAN)
    assert res.n_messages == N_SCANS and res.n_scans == N_SCANS and res.n_scans_dropped == 0
    assert res.rate_hz == pytest.approx(RATE, rel=1e-6)
    _check_log(tmp_path / "log", scans, with_odometry=True)


@pytest.mark.parametrize("storage", ["ros1", "sqlite3"])
def test_round_trip_old_points_spelling_without_odometry(tmp_path, storage):
    scans = _scene(seed=12)
    bag = write_bag(_bag_path(tmp_path, storage), storage, scans, spelling="points")
    res = import_bag(bag, "/radar/scan", tmp_path / "log")
    assert res.fields_used["list"] == "points"
    assert res.n_scans_dropped == 2  # the two empty scans cannot be timed without odometry
    _check_log(tmp_path / "log", scans, with_odometry=False)


def test_time_source_bag_uses_record_time(tmp_path):
    scans = _scene(seed=13)
    bag = write_bag(_bag_path(tmp_path, "ros1"), "ros1", scans)
    import_bag(bag, "/radar/scan", tmp_path / "log", BagImportConfig(time_source=TimeSource.BAG))
    log = read_radar_log(tmp_path / "log")
    stamps = np.array([s["t"] for s in scans if len(s["range"])])
    np.testing.assert_allclose(log.scan_stamps - stamps, 0.005, atol=1e-6)


def test_range_gate_and_field_map(tmp_path):
    scans = _scene(seed=14)
    bag = write_bag(_bag_path(tmp_path, "sqlite3"), "sqlite3", scans, doppler_name="vel")
    with pytest.raises(InputError, match="doppler"):  # 'vel' is no default doppler name
        import_bag(bag, "/radar/cloud", tmp_path / "log0")
    cfg = BagImportConfig(field_map={"doppler": "vel"}, min_range=5.0, max_range=40.0)
    res = import_bag(bag, "/radar/cloud", tmp_path / "log", cfg)
    r = np.concatenate([s["range"] for s in scans]).astype(float)
    inside = (r >= 5.0) & (r <= 40.0)
    assert res.n_detections == int(inside.sum()) and res.n_dropped_range == int((~inside).sum())
    log = read_radar_log(tmp_path / "log")
    np.testing.assert_allclose(log.range, r[inside], rtol=1e-5)
    assert log.sensor["max_range"] == 40.0
    assert log.meta_extra["source"]["fields"]["doppler"] == "vel"


def test_allow_missing_writes_zero_and_records_it(tmp_path):
    scans = _scene(seed=15)
    bag = write_bag(_bag_path(tmp_path, "ros1"), "ros1", scans, doppler_name="vel")
    res = import_bag(bag, "/radar/cloud", tmp_path / "log", BagImportConfig(allow_missing=True))
    assert res.missing_columns == ("doppler",)
    log = read_radar_log(tmp_path / "log")
    assert np.all(log.doppler == 0.0) and log.meta_extra["source"]["missing_columns"] == ["doppler"]


def test_cli_import_bag(tmp_path, capsys):
    scans = _scene(seed=16)
    bag = write_bag(_bag_path(tmp_path, "mcap"), "mcap", scans, doppler_name="vel")
    out = tmp_path / "log"
    argv = ["import", "bag", str(bag), "--topic", "/radar/cloud", "--out", str(out), "--odom-topic", "/odom",
            "--field-map", "doppler=vel", "--mount", "0.5", "0.0", "1.5707963"]
    assert main(argv) == 0
    assert f"{N_SCANS} scans" in capsys.readouterr().out
    log = read_radar_log(out)
    np.testing.assert_allclose(log.mount_xyt, [0.5, 0.0, 1.5707963])
    assert (out / "import_config.yaml").is_file()
    _check_log(out, scans, with_odometry=True)
    assert main(argv) == 1  # refuses to overwrite
    assert "--force" in capsys.readouterr().err
    assert main(argv + ["--force"]) == 0


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("bags")
    return write_bag(d / "small.bag", "ros1", _scene(seed=17))


@pytest.mark.parametrize(
    "topic, cfg, exc, match",
    [
        ("/nope", {}, InputError, r"topic '/nope' not in bag; topics: .*/radar/scan"),
        ("/bad", {}, InputError, r"unsupported radar message type 'std_msgs/msg/String'"),
        ("/radar/cloud", {"field_map": {"rcs": "power"}}, InputError, r"field_map.rcs: no field 'power'"),
        ("/radar/scan", {"field_map": {"list": "hits"}}, InputError, r"field_map.list: no field 'hits'"),
        ("/radar/scan", {"field_map": {"x": "range"}}, ConfigError, r"field_map.x: not used for radar_scan"),
        ("/radar/scan", {"odom_topic": "/radar/cloud"}, InputError, r"expected nav_msgs/Odometry"),
    ],
)
def test_bad_inputs_are_one_line(small_bag, tmp_path, topic, cfg, exc, match):
    with pytest.raises(exc, match=match) as info:
        import_bag(small_bag, topic, tmp_path / "log", BagImportConfig(**cfg))
    assert "\n" not in str(info.value)
    assert not (tmp_path / "log").exists()  # nothing written on error


def test_bad_config_and_paths(small_bag, tmp_path):
    with pytest.raises(InputError, match="bag not found"):
        import_bag(tmp_path / "missing.bag", "/radar/scan", tmp_path / "log")
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all")
    with pytest.raises(InputError, match="cannot open bag"):
        import_bag(tmp_path / "junk.bag", "/radar/scan", tmp_path / "log")
    with pytest.raises(ConfigError, match="unknown column"):
        BagImportConfig(field_map={"speed": "v"})
    with pytest.raises(ConfigError, match="max_range"):
        BagImportConfig(max_range=-1.0)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(OutputExistsError):
        import_bag(small_bag, "/radar/scan", tmp_path / "full")
    assert main(["import", "bag", str(small_bag), "--topic", "/radar/scan", "--out", str(tmp_path / "o"),
                 "--field-map", "rcs"]) == 1
    assert issubclass(ConfigError, FgslamError)


def test_ros2_storage_file_inside_bag_directory(tmp_path):
    scans = _scene(seed=18)
    bag = write_bag(_bag_path(tmp_path, "sqlite3"), "sqlite3", scans)
    res = import_bag(bag / f"{bag.name}.db3", "/radar/scan", tmp_path / "log")
    assert res.n_scans == sum(1 for s in scans if len(s["range"]))
