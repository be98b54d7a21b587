"""The online tunnel radar SLAM as another stack sees it: ROS 2 messages in, one ``add_scan`` per radar message.

- :func:`write_radar_log_bag`: a ``fgslam-radar-log/1`` log (e.g. a simulated tunnel) as a ROS 2 bag: one
  ``sensor_msgs/PointCloud2`` per scan on ``/radar/points`` (float64 fields ``x, y, z, rcs, doppler``, sensor
  frame) and one ``nav_msgs/Odometry`` per scan on ``/odom`` (the log's dead reckoning at the scan time).
- :class:`TunnelRadarNode`: what a ROS node holds: a :class:`fgslam.slam.tunnel.TunnelRadarSlam` and two
  callbacks, ``on_points(msg)`` and ``on_odometry(msg)``, that take the messages as ``rclpy`` or ``rosbags``
  deliver them (duck-typed: ``header.stamp.sec/nanosec``, ``fields``, ``data``, ``pose.pose``). A scan is
  processed once odometry at or after its stamp has arrived (the pose is interpolated at the stamp, as a tf
  lookup would), so the answer per scan comes as soon as the data allow.
- :func:`read_bag_as_radar_log`: the same bag read in one go with fgslam's bag importer
  (:mod:`fgslam.io.rosbag`), as the batch reference: replaying it gives the trajectory the node computes.

The message conventions are the importer's: a point's range is ``hypot(x, y)`` and azimuth ``atan2(y, x)``;
points with a non-finite value or a non-positive range are dropped; a message's time is its header stamp (ns).
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import numpy as np

from fgslam import se2
from fgslam.errors import InputError
from fgslam.io.radarlog import RadarLog
from fgslam.types import Trajectory
from frontends.rslam.odometry import OdometrySource

__all__ = ["RADAR_TOPIC", "ODOM_TOPIC", "write_radar_log_bag", "stamp_s", "decode_points", "decode_odometry",
           "TunnelRadarNode", "read_bag_as_radar_log"]

RADAR_TOPIC = "/radar/points"
ODOM_TOPIC = "/odom"
_FIELDS = ("x", "y", "z", "rcs", "doppler")
_POINT_DTYPE = np.dtype({"names": list(_FIELDS), "formats": ["<f8"] * 5, "offsets": [0, 8, 16, 24, 32],
                         "itemsize": 40})
_NUMPY_OF = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}  # sensor_msgs/PointField


def _time(ts, t_ns: int):
    return ts.types["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))


def write_radar_log_bag(log: RadarLog, path: str | Path, storage: str = "sqlite3") -> Path:
    """Write ``log`` (with odometry) as a ROS 2 bag directory ``path`` (``storage``: ``sqlite3`` or ``mcap``);
    message times are the scan stamps rounded to the nanosecond."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    if log.odometry is None:
        raise InputError("the bag carries odometry: the log needs odometry.tum", path=log.source)
    if storage not in ("sqlite3", "mcap"):
        raise InputError(f"storage must be 'sqlite3' or 'mcap', got {storage!r}")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    g = ts.types
    fields = [g["sensor_msgs/msg/PointField"](name=n, offset=8 * i, datatype=8, count=1) for i, n in enumerate(_FIELDS)]
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    path = Path(path)
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        c_pts = writer.add_connection(RADAR_TOPIC, "sensor_msgs/msg/PointCloud2", typestore=ts)
        c_odo = writer.add_connection(ODOM_TOPIC, "nav_msgs/msg/Odometry", typestore=ts)
        zero36 = np.zeros(36)
        for k in range(log.n_scans):
            t_ns = int(round(float(log.scan_stamps[k]) * 1e9))
            x, y, yaw = (float(v) for v in log.odometry.poses_xyt[k])
            quat = g["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
            odo = g["nav_msgs/msg/Odometry"](
                header=g["std_msgs/msg/Header"](stamp=_time(ts, t_ns), frame_id="odom"), child_frame_id="base_link",
                pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=g["geometry_msgs/msg/Pose"](
                    position=g["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                    orientation=quat),
                    covariance=zero36),
                twist=g["geometry_msgs/msg/TwistWithCovariance"](twist=g["geometry_msgs/msg/Twist"](
                    linear=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    angular=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)), covariance=zero36))
            a, b = int(log.scan_starts[k]), int(log.scan_starts[k + 1])
            rec = np.zeros(b - a, dtype=_POINT_DTYPE)
            rec["x"] = log.range[a:b] * np.cos(log.azimuth[a:b])
            rec["y"] = log.range[a:b] * np.sin(log.azimuth[a:b])
            rec["rcs"], rec["doppler"] = log.rcs[a:b], log.doppler[a:b]
            cloud = g["sensor_msgs/msg/PointCloud2"](
                header=g["std_msgs/msg/Header"](stamp=_time(ts, t_ns), frame_id="radar"), height=1, width=b - a,
                fields=fields, is_bigendian=False, point_step=_POINT_DTYPE.itemsize,
                row_step=_POINT_DTYPE.itemsize * (b - a), data=np.frombuffer(rec.tobytes(), dtype=np.uint8),
                is_dense=True)
            # odometry first: a node can process the scan as soon as it arrives
            writer.write(c_odo, t_ns, ts.serialize_cdr(odo, "nav_msgs/msg/Odometry"))
            writer.write(c_pts, t_ns, ts.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2"))
    return path


def stamp_s(msg) -> float:
    """A message's header stamp in seconds (the importer's convention: integer nanoseconds × 1e-9)."""
    return (int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)) * 1e-9


def decode_points(msg) -> dict[str, np.ndarray]:
    """``range``, ``azimuth``, ``rcs``, ``doppler`` ``(N,)`` of a PointCloud2 with ``x, y, rcs, doppler`` fields
    (any numeric types, little or big endian), dropping non-finite points and non-positive ranges."""
    names = [f.name for f in msg.fields]
    missing = [n for n in ("x", "y", "rcs", "doppler") if n not in names]
    if missing:
        raise InputError(f"PointCloud2 lacks field(s) {missing} (fields: {names})")
    order = ">" if msg.is_bigendian else "<"
    try:
        dtype = np.dtype({"names": names, "formats": [order + _NUMPY_OF[f.datatype] for f in msg.fields],
                          "offsets": [f.offset for f in msg.fields], "itemsize": int(msg.point_step)})
    except KeyError as exc:
        raise InputError(f"PointCloud2 field with unknown datatype {exc}") from None
    n = int(msg.width) * int(msg.height)
    raw = np.asarray(msg.data, dtype=np.uint8)
    if raw.size < int(msg.row_step) * int(msg.height):
        raise InputError(f"PointCloud2 data holds {raw.size} bytes, expected {int(msg.row_step) * int(msg.height)}")
    rows = raw[: int(msg.row_step) * int(msg.height)].reshape(int(msg.height), int(msg.row_step))
    pts = np.ascontiguousarray(rows[:, : int(msg.width) * int(msg.point_step)]).reshape(-1).view(dtype)[:n]
    x, y = pts["x"].astype(float), pts["y"].astype(float)
    rcs, dop = pts["rcs"].astype(float), pts["doppler"].astype(float)
    r, a = np.hypot(x, y), np.arctan2(y, x)
    keep = np.isfinite(r) & np.isfinite(a) & np.isfinite(rcs) & np.isfinite(dop) & (r > 0)
    return {"range": r[keep], "azimuth": a[keep], "rcs": rcs[keep], "doppler": dop[keep]}


def decode_odometry(msg) -> tuple[float, np.ndarray]:
    """``(stamp, pose_xyt (3,))`` of a nav_msgs/Odometry: position x, y and the heading of the orientation."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    yaw = math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))
    return stamp_s(msg), np.array([p.x, p.y, float(se2.wrap(yaw))])


class TunnelRadarNode:
    """Callbacks around one :class:`~fgslam.slam.tunnel.TunnelRadarSlam` (see the module docstring).

    ``estimates`` collects the answer of every processed scan (a ROS node would publish it). Scans wait in a
    queue until odometry reaches their stamp; odometry stamps must increase (a repeated stamp is skipped)."""

    def __init__(self, slam):
        self.slam = slam
        self._odometry = OdometrySource()
        self._queue: deque[tuple[float, dict]] = deque()
        self.estimates: list = []

    def on_odometry(self, msg) -> None:
        t, pose = decode_odometry(msg)
        held = self._odometry.stamps
        if len(held) and t <= held[-1]:
            return  # a repeated (or late) odometry message carries nothing new
        self._odometry.add_odometry([t], pose[None, :])
        self._drain()

    def on_points(self, msg) -> None:
        self._queue.append((stamp_s(msg), decode_points(msg)))
        self._drain()

    def _drain(self) -> None:
        held = self._odometry.stamps
        while self._queue and len(held) and self._queue[0][0] <= held[-1]:
            t, c = self._queue.popleft()
            if t < held[0]:
                continue  # before the first odometry: no pose to give it (the importer drops it too)
            odo = self._odometry.odometer_poses_at([t])[0]
            self.estimates.append(self.slam.add_scan(t, c["range"], c["azimuth"], c["rcs"], c["doppler"],
                                                     odometry_xyt=odo))
            self._odometry.forget_before(t)


def read_bag_as_radar_log(bag: str | Path, log_like: RadarLog) -> RadarLog:
    """The radar and odometry topics of ``bag`` read in one go by fgslam's importer (:mod:`fgslam.io.rosbag`),
    the odometry interpolated at the scan stamps, with the sensor block and rail of ``log_like``."""
    from fgslam.io.rosbag import read_odometry_topic, read_radar_topic

    scans = read_radar_topic(bag, RADAR_TOPIC)
    odom, _ = read_odometry_topic(bag, ODOM_TOPIC)
    stamps = scans.scan_stamps
    keep = (stamps >= odom.stamps[0]) & (stamps <= odom.stamps[-1])
    p = odom.poses_xyt
    yaw = np.unwrap(p[:, 2])
    t = stamps[keep]
    poses = np.column_stack([np.interp(t, odom.stamps, p[:, 0]), np.interp(t, odom.stamps, p[:, 1]),
                             np.interp(t, odom.stamps, yaw)])
    new_index = np.cumsum(keep) - 1
    rows = keep[scans.scan]
    scan = new_index[scans.scan[rows]]
    return RadarLog(scan=scan, t=stamps[keep][scan], range=scans.range[rows], azimuth=scans.azimuth[rows],
                    rcs=scans.rcs[rows], doppler=scans.doppler[rows], sensor=log_like.sensor, rail=log_like.rail,
                    odometry=Trajectory(stamps[keep], poses), source=str(bag))
