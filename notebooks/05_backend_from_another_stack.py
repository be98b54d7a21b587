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
# # Calling the fgslam backend from another SLAM stack
#
# Two ways in:
# 1. your stack has its own front-end (a ROS node, a lidar odometry, a radar matcher) and wants a smoother: feed
#    externally computed relative-pose measurements, odometry and rail priors into `fgslam.backend.Backend`
#    through its public numpy API, then read back poses and marginal covariances;
# 2. your stack has the sensor data and wants the whole SLAM: hand each scan to an online SLAM object
#    (`fgslam.slam.tunnel.TunnelRadarSlam`, `fgslam.slam.laser.LaserSlam`, `fgslam.slam.polar.PolarRadarSlam`)
#    as it arrives and get the pose, its covariance and the keyframe flag back from every call.
#
# Everything here is **simulated**: part 1 a robot on a straight rail (seed 7) with a biased encoder and a scan
# matcher that only sees across the track every few metres, part 2 a radar tunnel (`frontends.sim.tunnel`, seed 0).
# `FGSLAM_NOTEBOOK_SMALL=1` (the test suite) uses 60 poses and 15 m of tunnel; the full configuration 600 and 50 m.
#
# ## Part 1: the backend

# %%
import os

import numpy as np

from fgslam import Rail, Trajectory, se2
from fgslam.backend import Backend, BackendConfig
from fgslam.metrics import track_errors

SMALL = os.environ.get("FGSLAM_NOTEBOOK_SMALL", "") not in ("", "0")
rng = np.random.default_rng(7)
n = 60 if SMALL else 600
truth = np.zeros((n, 3))
truth[:, 0] = np.linspace(0.0, 0.5 * (n - 1), n)  # 0.5 m steps
truth[:, 1] = 0.01 * np.sin(truth[:, 0] / 3.0)  # sway off the rail, centimetre level
truth[:, 2] = rng.normal(0.0, 0.002, n)

# %% [markdown]
# ## Odometry from "your" encoder: 3 % scale error plus noise

# %%
odo_cov = np.diag([0.02**2, 0.01**2, 0.002**2])
deltas = se2.between(truth[:-1], truth[1:])
measured = deltas.copy()
measured[:, 0] *= 1.03
measured += rng.multivariate_normal(np.zeros(3), odo_cov, n - 1)

# %% [markdown]
# ## Build the graph incrementally, as a robot would
# Each step: add the pose with a dead-reckoned guess, the odometry factor, the rail prior, and every few
# steps a long-baseline match (from "your" matcher) back to an anchor pose, then `update()` — which hands
# iSAM2 only the new factors.

# %%
rail = Rail(point_xy=np.zeros(2), direction=0.0, lateral_sigma=0.02, heading_sigma=0.006)
backend = Backend(BackendConfig())
backend.add_pose(0, truth[0])
backend.add_prior(0, truth[0], np.diag([1e-6, 1e-6, 1e-8]))
guess = truth[0]
match_cov = np.array([[0.05**2, 0.0, 0.0], [0.0, 0.01**2, 0.0], [0.0, 0.0, 0.003**2]])
for k in range(1, n):
    guess = se2.compose(guess, measured[k - 1])
    backend.add_pose(k, guess)
    backend.add_odometry(k - 1, k, measured[k - 1], odo_cov)
    backend.add_rail_prior(k, rail)
    if k % 10 == 0:
        anchor = k - 10
        z = se2.between(truth[anchor], truth[k]) + rng.multivariate_normal(np.zeros(3), match_cov)
        backend.add_between(anchor, k, z, match_cov)
    backend.update()

estimate = backend.estimate()
print("poses:", estimate.shape, "factors:", backend.n_factors)

# %% [markdown]
# ## Read back poses and marginals; compare with the truth and with dead reckoning

# %%
dr = [truth[0]]
for d in measured:
    dr.append(se2.compose(dr[-1], d))
dr = np.array(dr)
stamps = np.arange(n, dtype=float)  # one pose per second; the metrics pair poses by time
reference = Trajectory(stamps, truth)
part1 = {}
for name, poses in (("dead reckoning", dr), ("fgslam iSAM2", estimate)):
    m = part1[name] = track_errors(Trajectory(stamps, poses), reference, track_direction=rail.direction)
    print(f"{name:15s} Error_X {m.error_x:.3f} m  RMSE_Y {m.rmse_y:.4f} m  RMSE_theta {m.rmse_theta:.4f} rad")

cov_last = backend.marginal_covariance(n - 1)
print("marginal sigma of the last pose (x, y, theta):", np.sqrt(np.diag(cov_last)))

# %%
import matplotlib.pyplot as plt

fig, ax = plt.subplots(figsize=(8, 3))
ax.plot(truth[:, 0], truth[:, 1], "k-", label="truth (simulated, seed 7)")
ax.plot(dr[:, 0], dr[:, 1], "r--", label="dead reckoning")
ax.plot(estimate[:, 0], estimate[:, 1], "b.-", label="fgslam")
ax.set_xlabel("x [m]")
ax.set_ylabel("y [m]")
ax.legend()
plt.show()

# %% [markdown]
# ## Part 2: the online SLAM object, fed scan by scan
# Your loop owns the data: for every radar scan it calls `add_scan` with the detections (range, azimuth, RCS,
# Doppler in the sensor frame) and the odometry pose, and gets a `ScanEstimate` back at once. No whole-log
# argument, no GTSAM types: numpy in, numpy and frozen dataclasses out. `trajectory()` and `map()` can be read
# at any time without changing anything; `finish()` closes the run. (`fgslam.drivers.ros` wraps the same calls
# in ROS message callbacks; see notebook 06.)

# %%
import time

from fgslam.slam.tunnel import TunnelRadarSlam, TunnelSlamConfig
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel

sim = simulate_tunnel(default_config(seed=0, length=15.0 if SMALL else 50.0))
log = sim.log  # stands in for "your" radar driver and wheel odometry
slam = TunnelRadarSlam(TunnelSlamConfig(), RadarSensorModel.from_meta(log.sensor), log.mount_xyt, rail=log.rail)
answers, call_s = [], []
for k in range(log.n_scans):
    a, b = log.scan_starts[k], log.scan_starts[k + 1]
    t0 = time.perf_counter()
    est = slam.add_scan(log.scan_stamps[k], log.range[a:b], log.azimuth[a:b], log.rcs[a:b], log.doppler[a:b],
                        odometry_xyt=log.odometry.poses_xyt[k])
    call_s.append(time.perf_counter() - t0)
    answers.append(est)
    if k == log.n_scans // 2:
        halfway = slam.trajectory()  # a read in the middle of the run: no side effects
run = slam.finish()
print(f"{log.n_scans} scans, {sum(e.keyframe for e in answers)} keyframes; add_scan p50 "
      f"{1e3 * np.median(call_s):.2f} ms, p99 {1e3 * np.percentile(call_s, 99):.2f} ms (this machine, loaded)")
gt = log.groundtruth.poses_xyt
err = np.hypot(*(run.trajectory.poses_xyt[:, :2] - gt[:, :2]).T)
print(f"position error vs truth (simulated, seed 0): RMSE {np.sqrt(np.mean(err**2)):.3f} m; "
      f"halfway read had {len(halfway)} poses")
spec, hits, _ = slam.map()
print("map:", hits.shape, "cells of", spec.resolution, "m")
err_odo = np.hypot(*(log.odometry.poses_xyt[:, :2] - gt[:, :2]).T)
print(f"the encoder alone: RMSE {np.sqrt(np.mean(err_odo**2)):.3f} m")

# %% [markdown]
# ## The key figures, under assertion
# Part 1: the smoother beats the dead reckoning it starts from along and across the track (small configuration,
# measured: Error_X 0.179 vs 0.602 m, RMSE_Y 0.0083 vs 0.1163 m). Part 2: one pose per scan, the halfway read saw
# the scans up to then, and the online run beats the biased encoder it is fed (measured: RMSE 0.043 vs 0.141 m).
# (The full configuration, 600 poses and 50 m, is not run by the tests.)

# %%
fg, dead = part1["fgslam iSAM2"], part1["dead reckoning"]
assert fg.error_x < dead.error_x and fg.rmse_y < dead.rmse_y, (fg, dead)
assert len(run.trajectory) == log.n_scans and len(halfway) == log.n_scans // 2 + 1
assert np.sqrt(np.mean(err**2)) < np.sqrt(np.mean(err_odo**2))
