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
# # R-SLAM on the simulated lake (seed paper 001)
#
# Seed paper 001 maps a riverbank from a boat with the K2Pi 24 GHz FMCW scanning radar: every rotation becomes a
# power image, de-skewed with odometer + gyrometer, smoothed by a multi-look filter, matched by 3-D correlation
# against the global power map, and merged into it. fgslam runs the same front-end (`frontends.rslam`) and puts the
# matches and the odometry into an iSAM2 graph (`fgslam.slam.polar.PolarRadarSlam`, fed one rotation at a time;
# `fgslam.drivers.polar.run_polar` replays a log through it).
#
# Everything here is **simulated** (`frontends.sim.lake`, seed 7): a signal-level FMCW simulation of a lake shore
# with vegetation, rocks, jetties and moored boats; an odometer with a 1.5 % scale error that does not see the water
# current, a biased gyro, and GPS with a long dropout. The simulator writes a real `fgslam-polar-log/1` directory
# (Oxford/Boreas PNG layout), which the pipeline reads like any recorded log.
#
# `FGSLAM_NOTEBOOK_SMALL=1` (the test suite) runs 80 rotations (~100 m of shore); the full configuration runs 1000
# (~1.2 km) and adds an ablation (no motion correction, single look, odometry only).

# %%
import os
import tempfile
from dataclasses import replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from fgslam import se2
from fgslam.io.polarlog import read_polar_log
from fgslam.drivers.polar import run_polar
from fgslam.slam.polar import PolarSlamConfig
from frontends.rslam import RSlamConfig
from frontends.sim.lake import LakeConfig, write_lake_log

SMALL = os.environ.get("FGSLAM_NOTEBOOK_SMALL", "") not in ("", "0")
SEED = 7
ROTATIONS = 80 if SMALL else 1000

workdir = Path(tempfile.mkdtemp(prefix="fgslam_lake_"))
sim = write_lake_log(workdir / "log", LakeConfig(seed=SEED, rotations=ROTATIONS))
log = read_polar_log(workdir / "log")
print(f"simulated lake, seed {SEED}: {len(log)} rotations of {log.sensor.azimuths} azimuths x "
      f"{log.sensor.range_bins} range bins -> {workdir / 'log'}")

# %% [markdown]
# ## One rotation as the radar delivers it
# Rows are azimuths, columns range bins (1 m each, 3–100 m); the byte is the power in dB counts. Several echoes per
# beam (shore, vegetation behind it) — unlike a laser.

# %%
scan = log.scan(ROTATIONS // 2)
fig, axes = plt.subplots(1, 2, figsize=(12, 4), constrained_layout=True)
axes[0].imshow(scan.power, aspect="auto", cmap="viridis", origin="lower",
               extent=[log.sensor.min_range, log.sensor.min_range + log.sensor.range_bins * log.sensor.range_resolution,
                       0, 360])
axes[0].set(title=f"rotation {ROTATIONS // 2}: power (simulated, seed {SEED})", xlabel="range [m]",
            ylabel="azimuth [deg]")
az = scan.azimuths_rad(log.sensor)
r = log.sensor.min_range + (np.arange(log.sensor.range_bins) + 0.5) * log.sensor.range_resolution
A, R = np.meshgrid(az, r, indexing="ij")
strong = scan.power > np.percentile(scan.power, 97)
axes[1].scatter(R[strong] * np.cos(A[strong]), R[strong] * np.sin(A[strong]), s=1, c=scan.power[strong], cmap="viridis")
axes[1].set(title="strongest 3 % of the cells, sensor frame", xlabel="x [m]", ylabel="y [m]", aspect="equal")
plt.show()

# %% [markdown]
# ## Run R-SLAM (and, in the full configuration, the ablation)

# %%
variants = {"R-SLAM (de-skew + 3 looks + iSAM2)": PolarSlamConfig()}
if not SMALL:
    base = PolarSlamConfig()
    variants["no motion correction"] = replace(base, rslam=replace(base.rslam, motion_correction=False))
    variants["single look"] = replace(base, rslam=RSlamConfig(looks=1))
results = {name: run_polar(log, cfg) for name, cfg in variants.items()}
main = results["R-SLAM (de-skew + 3 looks + iSAM2)"]

# %% [markdown]
# ## Accuracy against the simulator's ground truth and against GPS
# `ate_rmse_m` is after an SE(2) alignment; `anchored` starts both trajectories at the first pose (the map frame is
# the first pose); drift is the final anchored error in % of the distance travelled. The
# dead-reckoning row is the odometer + gyro alone.

# %%
print(f"simulated lake, seed {SEED}, {ROTATIONS} rotations")
print(f"{'variant':38s} {'ATE [m]':>8s} {'anchored [m]':>13s} {'drift [%]':>10s} {'vs GPS [m]':>11s} {'s/image':>8s}")
rows = [(name, res.metrics, "slam", res.timings["total_s"] / res.timings["images"]) for name, res in results.items()]
rows.append(("dead reckoning (odometer + gyro)", main.metrics, "odometry", float("nan")))
for name, m, key, spi in rows:
    g = m["groundtruth"][key]
    gps = m.get("gps", {}).get(key, {}).get("ate_rmse_m", float("nan"))
    print(f"{name:38s} {g['ate_rmse_m']:8.3f} {g['ate_rmse_anchored_m']:13.3f} {g['drift_pct']:10.2f} {gps:11.3f} {spi:8.3f}")
# the key figures under assertion (the test suite runs this notebook): R-SLAM beats dead reckoning on every measure
slam_gt, odo_gt = main.metrics["groundtruth"]["slam"], main.metrics["groundtruth"]["odometry"]
for key in ("ate_rmse_m", "ate_rmse_anchored_m", "drift_pct"):
    assert slam_gt[key] < odo_gt[key], (key, slam_gt[key], odo_gt[key])
print(f"path length {main.metrics['groundtruth']['slam']['length_m']:.0f} m; "
      f"GPS valid {main.metrics['gps']['valid_fraction']:.0%} of the fixes")

# %% [markdown]
# ## The merged power map with the trajectories
# The map lives in the frame of the odometry (the first pose is the odometer's pose at the first rotation's end); the
# ground truth and the GPS fixes are moved into that frame with the true first pose (not fitted), so the picture shows
# the real accumulated error.

# %%
spec, grey = main.map.grey()
gt = log.groundtruth
first_gt = np.array([np.interp(main.trajectory.stamps[0], gt.stamps, gt.poses_xyt[:, i]) for i in range(2)]
                    + [np.interp(main.trajectory.stamps[0], gt.stamps, np.unwrap(gt.poses_xyt[:, 2]))])
to_map = se2.compose(main.odometry_trajectory.poses_xyt[0], se2.inverse(first_gt))
gt_map = se2.compose(to_map, gt.poses_xyt)
gps = log.gps
gps_map = se2.transform_points(to_map, gps.positions_xy[gps.valid])

fig, ax = plt.subplots(figsize=(10, 8))
ax.imshow(grey, origin="lower", cmap="gray_r",
          extent=[spec.origin_x, spec.origin_x + spec.width * spec.resolution,
                  spec.origin_y, spec.origin_y + spec.height * spec.resolution])
ax.plot(*gt_map[:, :2].T, "k-", lw=2, label="ground truth")
ax.plot(*main.odometry_trajectory.positions_xy.T, "r--", lw=1, label="dead reckoning")
ax.plot(*main.trajectory.positions_xy.T, "b-", lw=1, label="R-SLAM")
ax.plot(*gps_map.T, "g.", ms=2, label="GPS fixes")
pad = 60.0
lo, hi = gt_map[:, :2].min(axis=0) - pad, gt_map[:, :2].max(axis=0) + pad
ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal", xlabel="x [m] (map frame)", ylabel="y [m]",
       title=f"R-SLAM power map, simulated lake (seed {SEED}, {ROTATIONS} rotations)")
ax.legend(loc="best", fontsize=8)
plt.show()

# %% [markdown]
# ## Per-rotation error and what the matcher did

# %%
t = main.trajectory.stamps
gt_at = np.column_stack([np.interp(t, gt.stamps, gt_map[:, i]) for i in range(2)])
err_slam = np.linalg.norm(main.trajectory.positions_xy - gt_at, axis=1)
err_odo = np.linalg.norm(main.odometry_trajectory.positions_xy - gt_at, axis=1)
matched = main.matches
k = np.array([m.key for m in matched])
corr = np.array([np.hypot(*m.correction_xyt[:2]) for m in matched])
sig = np.array([np.sqrt(m.cov_xyt[0, 0] + m.cov_xyt[1, 1]) for m in matched])

fig, axes = plt.subplots(2, 1, figsize=(10, 6), constrained_layout=True, sharex=True)
axes[0].plot(err_odo, "r--", label="dead reckoning")
axes[0].plot(err_slam, "b-", label="R-SLAM")
axes[0].set(ylabel="position error [m]", title=f"anchored error per rotation (simulated, seed {SEED})")
axes[0].legend(fontsize=8)
axes[1].plot(k, corr, "k.", ms=3, label="|match − prediction| (xy)")
axes[1].plot(k, sig, "c-", lw=1, label="match σ_xy (surface + submap members)")
axes[1].set(xlabel="rotation", ylabel="m")
axes[1].legend(fontsize=8)
plt.show()
print(f"{len(matched)} matches, {sum(m.degenerate.any() for m in matched)} flagged degenerate in some direction")

# %% [markdown]
# ## Is the match covariance honest?
# Each match is the pose of rotation k in the frame of its submap's anchor. Against the simulator's truth, the
# NEES `eᵀ Σ⁻¹ e` should average 3 (χ²(3)). The covariance has two parts: the correlation surface's, and the
# uncertainty of the submap's member poses relative to the anchor (from the backend's joint marginals, moved to the
# scan with their lever arms). Without the second part the surface alone is over-confident once submaps are long.
# %%
gp = np.column_stack([np.interp(t, gt.stamps, gt.poses_xyt[:, i]) for i in range(2)]
                     + [np.interp(t, gt.stamps, np.unwrap(gt.poses_xyt[:, 2]))])
nees_all, nees_surface = [], []
for m in matched:
    if m.degenerate.any():
        continue
    e = se2.between(se2.between(gp[m.anchor], gp[m.key]), m.z_xyt)
    e[2] = se2.wrap(e[2])
    nees_all.append(e @ np.linalg.solve(m.cov_xyt, e))
    if m.member_cov_xyt is not None:
        nees_surface.append(e @ np.linalg.solve(m.cov_xyt - m.member_cov_xyt, e))
print(f"match NEES vs truth (simulated, seed {SEED}): mean {np.mean(nees_all):.2f} with the member uncertainty, "
      f"{np.mean(nees_surface):.2f} with the surface covariance alone (χ²(3) mean 3, median 2.37)")
# issue 15's calibration band for the NEES mean, checked on the small configuration the test suite runs (seed 7)
if SMALL:
    assert 2.0 <= np.mean(nees_all) <= 4.5, np.mean(nees_all)
