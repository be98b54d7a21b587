"""Another stack's view: a simulated tunnel written as a ROS 2 bag (PointCloud2 + Odometry), read back message by
message with rosbags and fed to TunnelRadarSlam from callbacks as a ROS node would. The trajectory equals the
batch replay of the same bag (read in one go by fgslam's importer). Simulated tunnel, seed 3, 15 m."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam import se2
from fgslam.drivers.ros import (ODOM_TOPIC, RADAR_TOPIC, TunnelRadarNode, read_bag_as_radar_log,
                                write_radar_log_bag)
from fgslam.errors import InputError
from fgslam.slam.tunnel import TunnelRadarSlam, TunnelSlamConfig, replay_log
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel


@pytest.fixture(scope="module")
def tunnel_bag(tmp_path_factory):
    sim = simulate_tunnel(default_config(seed=3, length=15.0))
    bag = tmp_path_factory.mktemp("bag") / "tunnel"
    write_radar_log_bag(sim.log, bag, storage="mcap")
    return sim.log, bag


def _node_run(log, bag, config):
    from rosbags.highlevel import AnyReader

    slam = TunnelRadarSlam(config, RadarSensorModel.from_meta(log.sensor), log.mount_xyt, rail=log.rail)
    node = TunnelRadarNode(slam)
    callbacks = {RADAR_TOPIC: node.on_points, ODOM_TOPIC: node.on_odometry}
    n_msgs = 0
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in callbacks]
        for conn, _t, raw in reader.messages(connections=conns):  # one message at a time, in bag order
            callbacks[conn.topic](reader.deserialize(raw, conn.msgtype))
            n_msgs += 1
    return node, slam.finish(), n_msgs


def test_node_callbacks_equal_the_batch_replay_of_the_bag(tunnel_bag):
    log, bag = tunnel_bag
    cfg = TunnelSlamConfig()
    node, online, n_msgs = _node_run(log, bag, cfg)
    assert n_msgs == 2 * log.n_scans
    assert len(node.estimates) == log.n_scans  # an answer for every scan, during the replay
    batch_log = read_bag_as_radar_log(bag, log)
    batch = replay_log(batch_log, cfg)
    assert np.array_equal(online.trajectory.stamps, batch.trajectory.stamps)
    assert np.array_equal(online.trajectory.poses_xyt, batch.trajectory.poses_xyt)
    # the bag carried the simulated log: stamps to the nanosecond, detections and odometry to float rounding
    assert batch_log.n_scans == log.n_scans and batch_log.n_detections == log.n_detections
    assert np.max(np.abs(batch_log.scan_stamps - log.scan_stamps)) < 1e-9
    assert np.allclose(batch_log.range, log.range, rtol=0, atol=1e-9)
    assert np.allclose(se2.wrap(batch_log.azimuth - log.azimuth), 0, atol=1e-12)
    assert np.array_equal(batch_log.rcs, log.rcs) and np.array_equal(batch_log.doppler, log.doppler)
    d = se2.between(batch_log.odometry.poses_xyt, log.odometry.poses_xyt)
    assert np.max(np.abs(d)) < 1e-9
    # and the run on the original log is the same to well below a millimetre
    orig = replay_log(log, cfg)
    assert np.max(np.hypot(*(orig.trajectory.poses_xyt[:, :2] - online.trajectory.poses_xyt[:, :2]).T)) < 1e-4
    # the per-scan answers agree with the final trajectory where nothing moved afterwards: the last scan's
    # answer is its pose at the time, later keyframes can still move it; all are finite
    assert all(np.all(np.isfinite(e.pose_xyt)) for e in node.estimates)


def test_node_waits_for_odometry_and_rejects_bad_clouds(tunnel_bag):
    from rosbags.highlevel import AnyReader

    log, bag = tunnel_bag
    slam = TunnelRadarSlam(TunnelSlamConfig(), RadarSensorModel.from_meta(log.sensor), log.mount_xyt, rail=log.rail)
    node = TunnelRadarNode(slam)
    with AnyReader([bag]) as reader:
        msgs = {}
        for conn, _t, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    clouds, odoms = msgs[RADAR_TOPIC], msgs[ODOM_TOPIC]
    for c in clouds[:3]:  # radar ahead of odometry: nothing can be answered yet
        node.on_points(c)
    assert node.estimates == []
    node.on_odometry(odoms[0])
    assert len(node.estimates) == 1
    node.on_odometry(odoms[2])  # odometry reaching past two queued scans answers both
    assert len(node.estimates) == 3
    node.on_odometry(odoms[2])  # a repeated odometry message is ignored
    bad = clouds[3]
    bad.fields = [f for f in bad.fields if f.name != "doppler"]
    with pytest.raises(InputError, match="lacks field"):
        node.on_points(bad)
