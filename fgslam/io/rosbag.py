"""ROS bags (ROS 1 ``.bag``, ROS 2 ``.db3``/``.mcap``) -> ``fgslam-radar-log/1`` directories, via ``rosbags``.

Message definitions are read from the bag itself (ROS 1 connection headers, ROS 2 metadata), so custom driver
types such as ``ars430_ros_publisher/RadarPacket`` decode without a ROS installation. Three kinds of radar
topic are understood (:class:`MessageKind`): ``sensor_msgs/PointCloud2`` clouds, ``radar_msgs/RadarScan``
(``returns`` and the older ``points`` spelling) and Continental ARS detection lists (one radar cycle split into
several packets that share a ``MeasurementCounter``). ``nav_msgs/Odometry`` becomes ``odometry.tum``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from operator import attrgetter
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from fgslam.errors import ConfigError, InputError
from fgslam.types import Trajectory

__all__ = [
    "MessageKind",
    "TimeSource",
    "BagImportConfig",
    "ImportResult",
    "RadarScans",
    "read_radar_topic",
    "read_odometry_topic",
    "import_bag",
    "MODEL_MAX_RANGE",
]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"


class MessageKind(enum.Enum):
    """How a radar topic's messages carry detections."""

    POINTCLOUD2 = "pointcloud2"  # sensor_msgs/PointCloud2 with x, y (+ rcs, doppler) fields
    RADAR_SCAN = "radar_scan"  # radar_msgs/RadarScan: range, azimuth, doppler_velocity, amplitude per return
    DETECTION_LIST = "detection_list"  # Continental ARS packets: Detections[] with posX, posY, RCS, VrelRad


class TimeSource(enum.Enum):
    """Where a message's time comes from.

    ``AUTO`` takes ``header.stamp`` unless it is zero (the ARS430 driver never fills it), then the bag's
    record time. ``HEADER`` and ``BAG`` force one of the two.
    """

    AUTO = "auto"
    HEADER = "header"
    BAG = "bag"


# Column -> candidate message field names, tried in order, per message kind. A user field map replaces the list.
_DEFAULT_FIELDS: dict[MessageKind, dict[str, tuple[str, ...]]] = {
    MessageKind.POINTCLOUD2: {
        "x": ("x",),
        "y": ("y",),
        "rcs": ("rcs", "RCS", "rcs_dbsm"),
        "doppler": ("doppler", "v_r", "vr", "v_rad", "radial_velocity", "velocity", "vrel_rad", "VrelRad"),
    },
    MessageKind.RADAR_SCAN: {
        "list": ("returns", "points"),
        "range": ("range",),
        "azimuth": ("azimuth",),
        "rcs": ("amplitude", "rcs"),
        "doppler": ("doppler_velocity", "doppler"),
    },
    MessageKind.DETECTION_LIST: {
        "list": ("Detections", "detections"),
        "x": ("posX", "pos_x", "x"),
        "y": ("posY", "pos_y", "y"),
        "rcs": ("RCS", "rcs"),
        "doppler": ("VrelRad", "vrel_rad", "doppler"),
        "snr": ("SNR", "snr"),
        "cycle": ("MeasurementCounter", "measurement_counter"),
    },
}
# datasheet maximum range (m) of the sensor models the importer recognises from the message package name
MODEL_MAX_RANGE: dict[str, float] = {"ARS430": 250.0}

_REQUIRED = {"x", "y", "range", "azimuth", "list"}
FIELD_MAP_KEYS: tuple[str, ...] = ("list", "x", "y", "range", "azimuth", "rcs", "doppler", "snr", "cycle")


@dataclass(frozen=True)
class BagImportConfig:
    """How to turn a bag's radar topic into a radar log.

    ``field_map`` maps a log column (``x``, ``y``, ``range``, ``azimuth``, ``rcs``, ``doppler``, ``snr``) or
    ``list`` (the detection array of a RadarScan/detection list) or ``cycle`` (the packet -> cycle counter of a
    detection list) to the message's field name; columns not mapped use the defaults of the message kind.
    Detections outside ``[min_range, max_range]`` or with non-finite values are dropped and counted;
    ``max_range`` None takes the datasheet range of a known model (:data:`MODEL_MAX_RANGE`, ARS430: 250 m,
    which removes its outliers out to 724 m) and no upper gate otherwise; ``inf`` never gates. ``sensor_model``/``mount_xyt``/``range_sigma``/``azimuth_sigma_deg``/``fov_deg``
    fill meta.yaml's ``sensor`` block; without them ``max_range`` and ``fov_deg`` are taken from the data (the
    largest kept range, twice the largest |azimuth|) and ``range_sigma``/``azimuth_sigma_deg`` are left to the
    reader's defaults. A message without an ``rcs`` or ``doppler`` field is an error unless ``allow_missing``,
    which writes 0 in that column and lists it under ``source.missing_columns`` in meta.yaml.
    """

    odom_topic: str | None = None
    field_map: dict[str, str] = field(default_factory=dict)
    time_source: TimeSource = TimeSource.AUTO
    min_range: float = 0.0
    max_range: float | None = None
    sensor_model: str | None = None
    mount_xyt: tuple[float, float, float] = (0.0, 0.0, 0.0)
    range_sigma: float | None = None
    azimuth_sigma_deg: tuple[tuple[float, float], ...] | None = None
    fov_deg: float | None = None
    allow_missing: bool = False

    def __post_init__(self) -> None:
        unknown = set(self.field_map) - set(FIELD_MAP_KEYS)
        if unknown:
            raise ConfigError(f"field_map: unknown column(s) {sorted(unknown)}; allowed: {list(FIELD_MAP_KEYS)}")
        for key, value in self.field_map.items():
            if not isinstance(value, str) or not value:
                raise ConfigError(f"field_map.{key}: expected a field name, got {value!r}")
        if not (math.isfinite(self.min_range) and self.min_range >= 0):
            raise ConfigError(f"min_range must be >= 0, got {self.min_range}")
        if self.max_range is not None and not (self.max_range > self.min_range):
            raise ConfigError(f"max_range must be > min_range ({self.min_range}), got {self.max_range}")
        if len(self.mount_xyt) != 3 or not all(math.isfinite(float(v)) for v in self.mount_xyt):
            raise ConfigError(f"mount_xyt must be three finite numbers, got {self.mount_xyt!r}")
        object.__setattr__(self, "mount_xyt", tuple(float(v) for v in self.mount_xyt))


@dataclass(frozen=True)
class RadarScans:
    """Detections of one radar topic, one row per detection, scans numbered from 0 in bag order.

    ``scan (N,)`` int, ``t (N,)`` s, ``range``/``azimuth`` (sensor frame, counter-clockwise positive),
    ``rcs``, ``doppler`` and ``extra`` columns (name -> ``(N,)``). ``scan_stamps (S,)`` holds every scan's time,
    empty scans included. Counts of dropped detections are kept for the import report.
    """

    kind: MessageKind
    msgtype: str
    scan: np.ndarray
    t: np.ndarray
    range: np.ndarray
    azimuth: np.ndarray
    rcs: np.ndarray
    doppler: np.ndarray
    extra: dict[str, np.ndarray]
    scan_stamps: np.ndarray
    n_messages: int
    n_dropped_range: int
    n_dropped_invalid: int
    fields_used: dict[str, str]
    missing_columns: tuple[str, ...]


@dataclass(frozen=True)
class ImportResult:
    """What :func:`import_bag` wrote (``n_odometry`` counts the odometry messages read)."""

    out_dir: Path
    topic: str
    kind: MessageKind
    msgtype: str
    n_messages: int
    n_scans: int
    n_scans_dropped: int
    n_detections: int
    n_dropped_range: int
    n_dropped_invalid: int
    n_odometry: int
    rate_hz: float | None
    fields_used: dict[str, str]
    missing_columns: tuple[str, ...]


# --------------------------------------------------------------------------------------------------- bag access


def _bag_paths(bag_path: Path) -> list[Path]:
    """The path rosbags' AnyReader wants: a ROS 1 file or a ROS 2 bag directory (a .db3/.mcap inside one is OK)."""
    if not bag_path.exists():
        raise InputError("bag not found", path=bag_path)
    if bag_path.is_file() and bag_path.suffix in (".db3", ".mcap"):
        if not (bag_path.parent / "metadata.yaml").is_file():
            raise InputError("a ROS 2 .db3/.mcap file needs the metadata.yaml of its bag folder next to it",
                             path=bag_path)
        return [bag_path.parent]
    if bag_path.is_dir() and not (bag_path / "metadata.yaml").is_file():
        raise InputError("ROS 2 bag folder has no metadata.yaml", path=bag_path)
    return [bag_path]


def _open_reader(bag_path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    paths = _bag_paths(bag_path)
    try:
        reader = AnyReader(paths, default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except Exception as exc:  # rosbags raises several unrelated types (AnyReaderError, KeyError, struct.error, ...)
        raise InputError(f"cannot open bag: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}",
                         path=bag_path) from None
    return reader


def _connections(reader, topic: str, bag_path: Path) -> list:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        topics = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
        raise InputError(f"topic {topic!r} not in bag; topics: {', '.join(topics) or 'none'}", path=bag_path)
    types = {c.msgtype for c in conns}
    if len(types) > 1:
        raise InputError(f"topic {topic!r} carries several message types {sorted(types)}", path=bag_path)
    return conns


def _messages(reader, conns, bag_path: Path) -> Iterator[tuple[int, Any]]:
    for conn, bag_t, raw in reader.messages(connections=conns):
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except Exception as exc:  # rosbags raises several unrelated types for corrupt payloads
            raise InputError(f"cannot decode a {conn.msgtype} message at bag time {bag_t} ns: {exc}",
                             path=bag_path) from None
        yield bag_t, msg


def _stamp(msg: Any, bag_t: int, source: TimeSource) -> float:
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    header_t = None
    if stamp is not None:
        header_t = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    if source is TimeSource.BAG or header_t is None or (source is TimeSource.AUTO and header_t == 0):
        return bag_t * 1e-9
    return header_t * 1e-9


# -------------------------------------------------------------------------------------------- message decoding


def _field_names(obj: Any) -> list[str]:
    return [n for n in getattr(obj, "__dataclass_fields__", {}) if n != "__msgtype__"]


def _kind_of(msgtype: str, msg: Any) -> MessageKind:
    if msgtype == POINTCLOUD2:
        return MessageKind.POINTCLOUD2
    names = set(_field_names(msg))
    if msgtype.endswith("/RadarScan") and names & {"returns", "points"}:
        return MessageKind.RADAR_SCAN
    if names & {"Detections", "detections"}:
        return MessageKind.DETECTION_LIST
    raise InputError(
        f"unsupported radar message type {msgtype!r} (supported: sensor_msgs/PointCloud2, radar_msgs/RadarScan, "
        "Continental ARS detection lists with a Detections[] array)"
    )


def _resolve(kind: MessageKind, available: list[str], field_map: dict[str, str], where: str) -> tuple[dict, list]:
    """Pick the message field for each column: the user's name (must exist) or the first default present."""
    defaults = _DEFAULT_FIELDS[kind]
    for key in field_map:
        if key not in defaults:
            raise ConfigError(f"field_map.{key}: not used for {kind.value} messages (columns: {sorted(defaults)})")
    used: dict[str, str] = {}
    missing: list[str] = []
    for col, candidates in defaults.items():
        if col in field_map:
            if field_map[col] not in available:
                raise InputError(f"field_map.{col}: no field {field_map[col]!r} in {where}; fields: {available}")
            used[col] = field_map[col]
            continue
        hit = next((c for c in candidates if c in available), None)
        if hit is None:
            if col in _REQUIRED:
                raise InputError(f"no {col!r} field in {where} (tried {list(candidates)}); fields: {available}; "
                                 f"map one with --field-map {col}=NAME")
            missing.append(col)
        else:
            used[col] = hit
    return used, missing


# sensor_msgs/PointField datatypes -> numpy type characters
_POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def _pointcloud2_dtype(msg: Any) -> np.dtype:
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _POINTFIELD_DTYPES:
            raise InputError(f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
        base = order + _POINTFIELD_DTYPES[f.datatype]
        names.append(f.name)
        formats.append((base, (f.count,)) if f.count > 1 else base)
        offsets.append(f.offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step})


def _decode_pointcloud2(msg: Any, used: dict[str, str]) -> dict[str, np.ndarray]:
    n = int(msg.width) * int(msg.height)
    if n == 0:
        return {col: np.empty(0) for col in used}
    dtype = _pointcloud2_dtype(msg)
    absent = sorted(set(used.values()) - set(dtype.names))
    if absent:
        raise InputError(f"PointCloud2 message lacks field(s) {absent} (fields: {list(dtype.names)})")
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size < int(msg.row_step) * int(msg.height):
        raise InputError(f"PointCloud2 data holds {data.size} bytes, expected row_step*height = "
                         f"{int(msg.row_step) * int(msg.height)}")
    # rows may be padded: row_step >= width * point_step
    rows = data[: int(msg.row_step) * int(msg.height)].reshape(int(msg.height), int(msg.row_step))
    rows = rows[:, : int(msg.width) * int(msg.point_step)]
    pts = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    return {col: pts[name].astype(float).reshape(n, -1)[:, 0] for col, name in used.items()}


def _decode_list(items: list, used: dict[str, str]) -> dict[str, np.ndarray]:
    cols = [c for c in used if c not in ("list", "cycle")]
    if not items:
        return {c: np.empty(0) for c in cols}
    getter = attrgetter(*(used[c] for c in cols))
    table = np.array([getter(d) for d in items], dtype=float).reshape(len(items), len(cols))
    return {c: table[:, i] for i, c in enumerate(cols)}


def read_radar_topic(bag_path: str | Path, topic: str, config: BagImportConfig | None = None) -> RadarScans:
    """Decode every detection of ``topic`` in the bag at ``bag_path`` (see the module docstring for the kinds).

    Ranges and azimuths come from the Cartesian position when the message has one (PointCloud2, detection
    lists): ``azimuth = atan2(y, x)``, counter-clockwise positive. The ARS430's own ``AzAng`` is clockwise
    positive (``atan2(posY, posX) == -AzAng``) and is therefore not used. A detection list's packets are
    grouped into one scan per run of equal ``cycle`` counter (``MeasurementCounter``), timed by the cycle's
    first packet.
    """
    config = config or BagImportConfig()
    bag_path = Path(bag_path)
    try:
        return _read_radar_topic(bag_path, topic, config)
    except InputError as exc:
        if exc.path is None:  # decoding errors know the field, not the file
            raise InputError(str(exc), path=bag_path) from None
        raise


def _read_radar_topic(bag_path: Path, topic: str, config: BagImportConfig) -> RadarScans:
    reader = _open_reader(bag_path)
    try:
        conns = _connections(reader, topic, bag_path)
        msgtype = conns[0].msgtype
        where = f"{msgtype} on {topic}"
        kind = None
        used: dict[str, str] = {}
        missing: list[str] = []
        parts: list[dict[str, np.ndarray]] = []
        scan_stamps: list[float] = []
        scan_of_part: list[int] = []
        last_cycle = None
        n_messages = 0
        for bag_t, msg in _messages(reader, conns, bag_path):
            n_messages += 1
            if kind is None:
                kind = _kind_of(msgtype, msg)
                if kind is MessageKind.POINTCLOUD2:
                    available = [f.name for f in msg.fields]
                else:
                    available = _field_names(msg)
                    list_name = config.field_map.get("list") or next(
                        (c for c in _DEFAULT_FIELDS[kind]["list"] if c in available), None)
                    if list_name not in available:
                        raise InputError(f"field_map.list: no field {list_name!r} in {where}; fields: {available}")
                    top_level = available
                    # element fields and packet fields (the cycle counter) share one namespace in the map
                    available = top_level + [n for n in _item_fields(reader, msgtype, list_name)
                                             if n not in top_level]
                used, missing = _resolve(kind, available, config.field_map, where)
                if kind is not MessageKind.POINTCLOUD2:
                    _check_levels(used, top_level, where)
            t = _stamp(msg, bag_t, config.time_source)
            new_scan = True
            if kind is MessageKind.POINTCLOUD2:
                cols = _decode_pointcloud2(msg, used)
            else:
                cols = _decode_list(list(getattr(msg, used["list"])), used)
                if kind is MessageKind.DETECTION_LIST and "cycle" in used:
                    cycle = getattr(msg, used["cycle"])
                    new_scan = cycle != last_cycle
                    last_cycle = cycle
            if new_scan:
                scan_stamps.append(t)
            parts.append(cols)
            scan_of_part.append(len(scan_stamps) - 1)
        if n_messages == 0:
            raise InputError(f"topic {topic!r} holds no messages", path=bag_path)
    finally:
        reader.close()
    return _assemble(kind, msgtype, parts, scan_of_part, scan_stamps, n_messages, used, missing, config)


def _check_levels(used: dict[str, str], top_level: list[str], where: str) -> None:
    """``list`` and ``cycle`` name fields of the message; every other column a field of its elements."""
    for col, name in used.items():
        on_top = col in ("list", "cycle")
        if on_top and name not in top_level:
            raise InputError(f"field_map.{col}: {name!r} is not a field of {where} itself; fields: {top_level}")
        if not on_top and name in top_level:
            raise InputError(f"field_map.{col}: {name!r} is a field of {where}, not of its detections")


def _item_fields(reader, msgtype: str, list_name: str) -> list[str]:
    """Field names of the element type of the array ``list_name`` of ``msgtype``, from the bag's typestore."""
    fielddefs = reader.typestore.fielddefs
    for name, desc in fielddefs[msgtype][1]:
        if name != list_name:
            continue
        # desc is (Nodetype.SEQUENCE/ARRAY, ((Nodetype.NAME, 'pkg/msg/Type'), count))
        sub = desc[1][0]
        if isinstance(sub, tuple) and len(sub) == 2 and isinstance(sub[1], str) and sub[1] in fielddefs:
            return [n for n, _ in fielddefs[sub[1]][1]]
    raise InputError(f"field {list_name!r} of {msgtype} is not an array of messages")


def _assemble(kind, msgtype, parts, scan_of_part, scan_stamps, n_messages, used, missing, config) -> RadarScans:
    value_cols = [c for c in used if c not in ("list", "cycle")]
    sizes = np.array([len(p[value_cols[0]]) for p in parts], dtype=int)
    cols = {c: np.concatenate([p[c] for p in parts]) for c in value_cols}
    scan = np.repeat(np.asarray(scan_of_part, dtype=int), sizes)
    stamps = np.asarray(scan_stamps, dtype=float)
    # number scans by time (header stamps may arrive slightly out of bag order)
    order = np.argsort(stamps, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    stamps = stamps[order]
    scan = rank[scan]
    rows = np.argsort(scan, kind="stable")
    scan = scan[rows]
    cols = {c: v[rows] for c, v in cols.items()}
    if "x" in cols:
        x, y = cols.pop("x"), cols.pop("y")
        rng, az = np.hypot(x, y), np.arctan2(y, x)
    else:
        rng, az = cols.pop("range"), cols.pop("azimuth")
    n = len(rng)
    absent = [c for c in ("rcs", "doppler") if c in missing]
    if absent and not config.allow_missing:
        raise InputError(f"{msgtype} has no field for column(s) {absent} (tried "
                         f"{[list(_DEFAULT_FIELDS[kind][c]) for c in absent]}); map them with --field-map "
                         f"COLUMN=NAME or pass --allow-missing to write 0")
    missing = [c for c in missing if c in ("rcs", "doppler")]
    rcs = cols.pop("rcs", np.zeros(n))
    doppler = cols.pop("doppler", np.zeros(n))
    # NaN is allowed only in a column the message does not have
    finite = np.isfinite(rng) & np.isfinite(az) & np.isfinite(rcs) & np.isfinite(doppler)
    for col in cols.values():
        finite &= np.isfinite(col)
    in_gate = (rng > 0) & (rng >= config.min_range)
    max_range = _gate(config, msgtype)
    if max_range is not None:
        in_gate &= rng <= max_range
    keep = finite & in_gate
    return RadarScans(
        kind=kind,
        msgtype=msgtype,
        scan=scan[keep],
        t=stamps[scan[keep]] if len(stamps) else np.empty(0),
        range=rng[keep],
        azimuth=az[keep],
        rcs=rcs[keep],
        doppler=doppler[keep],
        extra={k: v[keep] for k, v in cols.items()},
        scan_stamps=stamps,
        n_messages=n_messages,
        n_dropped_range=int(np.count_nonzero(finite & ~in_gate)),
        n_dropped_invalid=int(np.count_nonzero(~finite)),
        fields_used={k: v for k, v in used.items()},
        missing_columns=tuple(missing),
    )


# ----------------------------------------------------------------------------------------------------- odometry


def read_odometry_topic(bag_path: str | Path, topic: str, time_source: TimeSource = TimeSource.AUTO
                        ) -> tuple[Trajectory, int]:
    """2D trajectory (x, y, yaw) of the ``nav_msgs/Odometry`` messages on ``topic``, sorted by time.

    Returns the trajectory and the number of messages dropped because their time repeats an earlier one.
    The yaw is the heading of the full 3D orientation quaternion.
    """
    bag_path = Path(bag_path)
    reader = _open_reader(bag_path)
    try:
        conns = _connections(reader, topic, bag_path)
        if conns[0].msgtype != ODOMETRY:
            raise InputError(f"odometry topic {topic!r} carries {conns[0].msgtype}, expected nav_msgs/Odometry",
                             path=bag_path)
        rows = []
        for bag_t, msg in _messages(reader, conns, bag_path):
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            yaw = math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))
            rows.append((_stamp(msg, bag_t, time_source), p.x, p.y, yaw))
    finally:
        reader.close()
    if not rows:
        raise InputError(f"odometry topic {topic!r} holds no messages", path=bag_path)
    arr = np.asarray(rows, dtype=float)
    arr = arr[np.argsort(arr[:, 0], kind="stable")]
    unique = np.concatenate([[True], np.diff(arr[:, 0]) > 0])
    if not np.all(np.isfinite(arr)):
        raise InputError(f"odometry topic {topic!r} holds NaN or inf poses", path=bag_path)
    return Trajectory(arr[unique, 0], arr[unique, 1:]), int(np.count_nonzero(~unique))


# ------------------------------------------------------------------------------------------------------ import


def _poses_at(odom: Trajectory, stamps: np.ndarray) -> np.ndarray:
    """Odometry poses ``(S,3)`` linearly interpolated at ``stamps`` (inside the odometry's time span)."""
    p = odom.poses_xyt
    yaw = np.unwrap(p[:, 2])
    return np.column_stack([np.interp(stamps, odom.stamps, p[:, 0]), np.interp(stamps, odom.stamps, p[:, 1]),
                            np.interp(stamps, odom.stamps, yaw)])


def import_bag(bag_path: str | Path, topic: str, out_dir: str | Path, config: BagImportConfig | None = None,
               force: bool = False) -> ImportResult:
    """Write the radar topic ``topic`` (and ``config.odom_topic``) of a ROS bag as a ``fgslam-radar-log/1``.

    The output directory is refused if it already holds files, unless ``force``. meta.yaml records the source
    bag, topic, message type, the field map used and the import counts; ``sensor.rate_hz`` is the median scan
    rate. The radar log holds one odometry pose per scan, so with ``odom_topic`` the odometry is linearly
    interpolated at every scan time and scans outside the odometry's time span are dropped (counted). Without
    odometry, scans left with no detections are dropped and the rest renumbered (the log format cannot time
    an empty scan without a per-scan trajectory).
    """
    from fgslam.io.radarlog import RadarLog, write_radar_log
    from fgslam.outputs import prepare_output_dir

    config = config or BagImportConfig()
    bag_path = Path(bag_path)
    scans = read_radar_topic(bag_path, topic, config)
    stamps = scans.scan_stamps
    if len(stamps) > 1 and np.any(np.diff(stamps) <= 0):
        k = int(np.argmax(np.diff(stamps) <= 0)) + 1
        raise InputError(f"scans {k - 1} and {k} of {topic!r} share the time {stamps[k]!r}; try --time-source bag",
                         path=bag_path)
    odom_per_scan = None
    n_odom = 0
    if config.odom_topic:
        odom, _ = read_odometry_topic(bag_path, config.odom_topic, config.time_source)
        n_odom = len(odom)
        keep_scan = (stamps >= odom.stamps[0]) & (stamps <= odom.stamps[-1])
        if not np.any(keep_scan):
            raise InputError(f"no scan of {topic!r} falls inside the time span of odometry topic "
                             f"{config.odom_topic!r} ({odom.stamps[0]:.3f} .. {odom.stamps[-1]:.3f} s)",
                             path=bag_path)
        odom_per_scan = Trajectory(stamps[keep_scan], _poses_at(odom, stamps[keep_scan]))
    else:
        keep_scan = np.zeros(len(stamps), dtype=bool)
        keep_scan[np.unique(scans.scan)] = True
    new_index = np.cumsum(keep_scan) - 1
    rows = keep_scan[scans.scan]
    scan = new_index[scans.scan[rows]]
    n_scans = int(np.count_nonzero(keep_scan))

    kept_stamps = stamps[keep_scan]
    rate = None
    if len(kept_stamps) > 1:
        rate = 1.0 / float(np.median(np.diff(kept_stamps)))
    sensor: dict[str, Any] = {
        "model": config.sensor_model or _default_model(scans.msgtype),
        "mount": {"x": config.mount_xyt[0], "y": config.mount_xyt[1], "yaw": config.mount_xyt[2]},
        # without a measured rate (one scan) any period holds: the rows of a scan share its time
        "rate_hz": round(rate, 6) if rate is not None else 1.0,
    }
    rng, az = scans.range[rows], scans.azimuth[rows]
    gate = _gate(config, scans.msgtype)
    max_range = gate if gate is not None else (float(np.ceil(rng.max())) if len(rng) else None)
    fov = config.fov_deg if config.fov_deg is not None else (
        float(np.ceil(2.0 * np.degrees(np.abs(az).max()))) if len(az) else None)
    if config.range_sigma is not None:
        sensor["range_sigma"] = float(config.range_sigma)
    if config.azimuth_sigma_deg is not None:
        sensor["azimuth_sigma_deg"] = [[float(a), float(b)] for a, b in config.azimuth_sigma_deg]
    if fov is not None:
        sensor["fov_deg"] = fov
    if max_range is not None:
        sensor["max_range"] = float(max_range)
        # one band over the whole field of view: the reader's ARS408 defaults must not cut this sensor's data
        sensor["range_limits_deg"] = [[float(fov if fov is not None else 360.0) / 2.0, float(max_range)]]
    source = {
        "bag": str(bag_path),
        "topic": topic,
        "msgtype": scans.msgtype,
        "kind": scans.kind.value,
        "fields": dict(scans.fields_used),
        "missing_columns": list(scans.missing_columns),
        "time_source": config.time_source.value,
        "odom_topic": config.odom_topic,
        "messages": scans.n_messages,
        "scans_in_bag": int(len(stamps)),
        "scans_dropped": int(len(stamps) - n_scans),
        "detections_dropped_range": scans.n_dropped_range,
        "detections_dropped_invalid": scans.n_dropped_invalid,
        "gate_m": [config.min_range, gate],
    }
    log = RadarLog(
        scan=scan,
        t=kept_stamps[scan],
        range=rng,
        azimuth=az,
        rcs=scans.rcs[rows],
        doppler=scans.doppler[rows],
        sensor=sensor,
        odometry=odom_per_scan,
        extra={k: v[rows] for k, v in scans.extra.items()},
        meta_extra={"source": source},
        source=f"{bag_path}:{topic}",
    )
    out = prepare_output_dir(out_dir, force)
    write_radar_log(out, log)
    return ImportResult(
        out_dir=out,
        topic=topic,
        kind=scans.kind,
        msgtype=scans.msgtype,
        n_messages=scans.n_messages,
        n_scans=n_scans,
        n_scans_dropped=int(len(stamps) - n_scans),
        n_detections=len(rng),
        n_dropped_range=scans.n_dropped_range,
        n_dropped_invalid=scans.n_dropped_invalid,
        n_odometry=n_odom,
        rate_hz=rate,
        fields_used=dict(scans.fields_used),
        missing_columns=scans.missing_columns,
    )


def _gate(config: BagImportConfig, msgtype: str) -> float | None:
    """The upper range gate in use: the configured one, else the model's datasheet range, else none."""
    if config.max_range is not None:
        return config.max_range if math.isfinite(config.max_range) else None
    return MODEL_MAX_RANGE.get(config.sensor_model or _default_model(msgtype))


def _default_model(msgtype: str) -> str:
    pkg = msgtype.split("/")[0]
    if "ars430" in pkg.lower():
        return "ARS430"
    if "ars408" in pkg.lower():
        return "ARS408-21"
    return pkg
