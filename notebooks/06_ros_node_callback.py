# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # fgslam inside a ROS node: one callback per message
#
# A ROS 2 node that wants tunnel radar SLAM subscribes to the radar's `sensor_msgs/PointCloud2` and the wheel
# odometry's `nav_msgs/Odometry`, and calls `TunnelRadarSlam.add_scan` from its callbacks. This script does exactly
# that without a ROS installation: it writes a **simulated** tunnel (`frontends.sim.tunnel`, seed 3) as a ROS 2 bag
# with the `rosbags` library, reads the bag back message by message and hands each message to the callback a node
# would register (`fgslam.drivers.ros.TunnelRadarNode`). The answer to every scan (pose, covariance, keyframe flag)
# is what the node would publish. At the end the trajectory is compared with the batch replay of the same bag.
#
# Run it as a plain script (`python notebooks/06_ros_node_callback.py`) or as a notebook.
# `FGSLAM_NOTEBOOK_SMALL=1` (the test suite) simulates 15 m of track, the full configuration 50 m.
#
# In a real node the same two callbacks are registered with `rclpy`:
# ```python
# node = TunnelRadarNode(TunnelRadarSlam(TunnelSlamConfig(), sensor, mount_xyt, rail=rail))
# self.create_subscription(PointCloud2, "/radar/points", node.on_points, 10)
# self.create_subscription(Odometry, "/odom", node.on_odometry, 50)
# ```

# %%
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from fgslam.drivers.ros import (ODOM_TOPIC, RADAR_TOPIC, TunnelRadarNode, read_bag_as_radar_log,
                                write_radar_log_bag)
from fgslam.slam.tunnel import TunnelRadarSlam, TunnelSlamConfig, replay_log
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel

SMALL = os.environ.get("FGSLAM_NOTEBOOK_SMALL", "") not in ("", "0")
SEED, LENGTH = 3, (15.0 if SMALL else 50.0)
sim = simulate_tunnel(default_config(seed=SEED, length=LENGTH))
log = sim.log
bag = Path(tempfile.mkdtemp(prefix="fgslam_ros_")) / "tunnel"
write_radar_log_bag(log, bag, storage="mcap")
print(f"simulated tunnel (seed {SEED}, {LENGTH:g} m): {log.n_scans} scans, {log.n_detections} detections "
      f"-> ROS 2 bag {bag}")

# %% [markdown]
# ## The node: parameters from the launch file, one callback per topic
# The sensor model, its mount and the rail come from the node's parameters (here: the simulated log's meta).

# %%
slam = TunnelRadarSlam(TunnelSlamConfig(), RadarSensorModel.from_meta(log.sensor), log.mount_xyt, rail=log.rail)
node = TunnelRadarNode(slam)
callbacks = {RADAR_TOPIC: node.on_points, ODOM_TOPIC: node.on_odometry}
latency = []
with AnyReader([bag]) as reader:
    conns = [c for c in reader.connections if c.topic in callbacks]
    for conn, _t, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        t0 = time.perf_counter()
        callbacks[conn.topic](msg)  # what rclpy would call
        if conn.topic == RADAR_TOPIC:
            latency.append(time.perf_counter() - t0)
online = slam.finish()
keyframes = sum(e.keyframe for e in node.estimates)
last = node.estimates[-1]
print(f"{len(node.estimates)} answers ({keyframes} keyframes); last: pose {np.round(last.pose_xyt, 3)}, "
      f"sigma_x {np.sqrt(last.cov_xyt[0, 0]):.3f} m")
print(f"radar callback wall time (loaded machine, includes decoding): p50 {1e3 * np.median(latency):.2f} ms, "
      f"p99 {1e3 * np.percentile(latency, 99):.2f} ms")

# %% [markdown]
# ## The same bag in one go (fgslam's bag importer + the batch replay) gives the same trajectory

# %%
batch = replay_log(read_bag_as_radar_log(bag, log), TunnelSlamConfig())
same = np.array_equal(online.trajectory.poses_xyt, batch.trajectory.poses_xyt)
print("callback trajectory == batch trajectory:", same)
assert same
gt = log.groundtruth.poses_xyt
err = np.hypot(*(online.trajectory.poses_xyt[:, :2] - gt[:, :2]).T)
print(f"position error vs the simulator's truth: RMSE {np.sqrt(np.mean(err**2)):.3f} m, final {err[-1]:.3f} m "
      f"(simulated, seed {SEED})")

# %%
import matplotlib.pyplot as plt

fig, ax = plt.subplots(figsize=(9, 3))
ax.plot(gt[:, 0], gt[:, 1], "k-", label="truth (simulated)")
ax.plot(log.odometry.poses_xyt[:, 0], log.odometry.poses_xyt[:, 1], "r--", label="odometry")
ax.plot(online.trajectory.poses_xyt[:, 0], online.trajectory.poses_xyt[:, 1], "b-", label="fgslam, from callbacks")
ax.set(xlabel="x [m]", ylabel="y [m]", title=f"tunnel radar SLAM from ROS messages (simulated, seed {SEED})")
ax.legend(fontsize=8)
plt.show()
