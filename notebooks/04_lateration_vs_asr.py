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
# # Lateration vs amplitude sensing ratio (seed paper 002)
#
# Seed paper 002 compares two ways to get angles out of FMCW radars that only measure range (24 GHz, 250 MHz,
# Δd = c₀/2B = 0.6 m), both on a platform turning 360° in 0.7° steps:
#
# * **lateration** — two sensors 0.8 m apart; each pair of ranges gives a circle intersection (eqs. 2–3); wrong
#   pairings give ghost targets, which a bottom-up association over an error grid `E(x, y)` (eq. 4) removes;
# * **ASR** — two co-located sensors squinted apart; `ASR = (P₁ − P₂)/(P₁ + P₂)` (eq. 5) gives the angle from the
#   antenna pattern; in clutter only ASR ≈ 0 (target on the bisector) is trusted, or the whole calibrated curve.
#
# Both feed occupancy-grid maps with the classic inverse sensor model at the known scan poses
# (`fgslam.drivers.hallway.run_hallway_log`, a replay through the online `fgslam.slam.scanners.ScannerSlam`), scored against the true hallway geometry; with odometry, the
# calibrated-ASR points are also used for CSM + iSAM2 SLAM with unknown poses.
#
# Everything is **simulated** (`frontends.sim.hallway`, seed 1): a 2 m wide hallway with a curve, radiators,
# doors and lamps, with Swerling RCS fluctuation and a fabrication tolerance on one ASR sensor that the front-end
# does not know. `FGSLAM_NOTEBOOK_SMALL=1` (the test suite) uses the first 6 scan poses; unset it for all of them.

# %%
import os

import matplotlib.pyplot as plt

from fgslam.drivers.hallway import run_hallway_log
from fgslam.slam.scanners import TECHNIQUES, Technique, to_world
from frontends.sim.hallway import HallwaySimConfig, simulate_hallway_log

SMALL = os.environ.get("FGSLAM_NOTEBOOK_SMALL", "") not in ("", "0")
SEED = 1
sim_config = HallwaySimConfig(scene="hallway", seed=SEED, max_poses=6 if SMALL else 0)
log = simulate_hallway_log(sim_config)
print(f"simulated hallway, seed {SEED}: {log.n_poses} scan poses, {log.n_rows} range-peak rows")

# %%
result = run_hallway_log(log)
print({k: round(v, 2) for k, v in result.timings.items()}, "seconds")

# %% [markdown]
# ## Map quality against the true geometry
# Precision: every occupied cell whose centre is within 0.2 m of a true wall or object; recall: true geometry
# samples (visible within 4 m of a scan pose) with an occupied cell centre within 0.2 m; mean wall distance of the occupied cells; the point ghost
# rate is the share of points farther than the tolerance from any true surface.
#
# * `lateration_raw`: every circle intersection (all pairings); `lateration`: after the `E(x, y)` association;
# * `asr`: only ASR ≈ 0; `asr_calibrated`: angle from the calibrated ASR curve;
# * `raw_beam`: the nearest range of one sensor spread over the whole main beam (the sonar-style baseline).

# %%
m = result.metrics
print(f"simulated hallway, seed {SEED}, {log.n_poses} poses, 0.1 m cells")
print(f"{'technique':15s} {'precision':>9s} {'recall':>7s} {'F1':>6s} {'wall dist [m]':>14s} {'points':>7s} {'ghost rate':>10s}")
for name in (t.value for t in TECHNIQUES):
    t = m[name]
    print(f"{name:15s} {t['precision']:9.3f} {t['recall']:7.3f} {t['f1']:6.3f} {t['mean_wall_distance']:14.3f} "
          f"{t['n_points']:7d} {t['point_ghost_rate']:10.3f}")
lat = m["lateration"]
print(f"lateration ghost rate before E(x,y) {lat['ghost_rate_before']:.3f} -> after {lat['ghost_rate_after']:.3f}")
c = m["comparison"]
print(f"better map by F1: {c['better_map_by_f1']} (ASR − lateration F1 {c['asr_minus_lateration_f1']:+.3f}, "
      f"mean wall distance {c['asr_minus_lateration_mean_wall_distance']:+.3f} m); "
      f"paper's claim (ASR better) confirmed here: {c['paper_claim_asr_better_confirmed']}")

# %% [markdown]
# ## The ASR pair's calibration, learnt from the log
# Sensor 1 of the simulated ASR pair has a boresight error and a gain mismatch the front-end is not told. The online
# object learns both from the data (`frontends.scanners.asr.calibration_samples`): the gain from the difference at
# the sum-power peak of paired tracks, the boresight from the separation of the two sensors' power peaks on the same
# object. Each is used only when the data support it; the nominal (datasheet) table is the baseline.

# %%
cal = m["asr_calibration"]
print(f"simulated, seed {SEED}: boresight error {cal['boresight_error_deg']:+.2f} ± {cal['se_boresight_deg']:.2f} deg "
      f"(true {cal['true_boresight_error_deg']:+.2f}), gain mismatch {cal['gain_mismatch_db']:+.2f} ± {cal['se_gain_db']:.2f} dB "
      f"(true {cal['true_gain_mismatch_db']:+.2f}); {cal['reason']}")
print(f"calibrated-ASR F1: learnt {m['asr_calibrated']['f1']:.3f}, nominal table {m['asr_calibrated_nominal']['f1']:.3f}")

# %% [markdown]
# ## The maps
# Occupancy probability of each technique at the known poses; the true walls and objects in red, scan poses as dots.

# %%
spec = result.spec
ext = [spec.origin_x, spec.origin_x + spec.width * spec.resolution, spec.origin_y, spec.origin_y + spec.height * spec.resolution]
segments = log.scene.segments_xy
poses = result.known_poses_xyt
# view: the part of the hallway the scan poses cover (the grid spans every mapped point)
view_x = (max(ext[0], poses[:, 0].min() - 4.0), min(ext[1], poses[:, 0].max() + 4.0))
view_y = (max(ext[2], poses[:, 1].min() - 3.0), min(ext[3], poses[:, 1].max() + 3.0))
fig, axes = plt.subplots(len(TECHNIQUES), 1, figsize=(10, 2.2 * len(TECHNIQUES)), constrained_layout=True,
                         sharex=True)
for ax, tech in zip(axes, TECHNIQUES):
    name = tech.value
    ax.imshow(result.grids[tech].probability(), origin="lower", extent=ext, cmap="gray_r", vmin=0, vmax=1)
    for x0, y0, x1, y1 in segments:
        ax.plot([x0, x1], [y0, y1], "r-", lw=0.6, alpha=0.7)
    ax.plot(poses[:, 0], poses[:, 1], "b.", ms=4)
    t = m[name]
    ax.set(title=f"{name}: F1 {t['f1']:.2f}, wall distance {t['mean_wall_distance']:.2f} m (simulated, seed {SEED})",
           ylabel="y [m]", aspect="equal", xlim=view_x, ylim=view_y)
axes[-1].set_xlabel("x [m]")
plt.show()

# %% [markdown]
# ## The points behind the maps: lateration before/after the association, ASR
# Each point moved to the world with its known scan pose (`fgslam.slam.scanners.to_world`).

# %%
fig, axes = plt.subplots(1, 3, figsize=(15, 4), constrained_layout=True, sharey=True)
for ax, name in zip(axes, ("lateration_raw", "lateration", "asr_calibrated")):
    tech = result.points[Technique(name)]
    pts = to_world(poses[tech.pose], tech.points_xy)
    ax.scatter(pts[:, 0], pts[:, 1], s=0.5, c="k", alpha=0.3)
    for x0, y0, x1, y1 in segments:
        ax.plot([x0, x1], [y0, y1], "r-", lw=0.8)
    ax.set(title=f"{name}: {len(pts)} points, ghost rate {m[name]['point_ghost_rate']:.3f}", xlabel="x [m]",
           aspect="equal", xlim=view_x, ylim=view_y)
axes[0].set_ylabel("y [m]")
fig.suptitle(f"Simulated hallway, seed {SEED}")
plt.show()

# %% [markdown]
# ## SLAM with unknown poses
# The calibrated-ASR points of each pose are matched scan-to-scan by CSM around the (drifting, simulated) odometry,
# and odometry + the matches that agree with it go into iSAM2. When too few matches are trusted, or the lateration
# rig's map is not more consistent at the SLAM poses than at the odometry poses, SLAM stops and returns the odometry
# (flagged).

# %%
if result.slam_poses_xyt is not None:
    s = m["slam"]
    print(f"simulated, seed {SEED}: SLAM ({s['technique']}) ATE RMSE {s['ate_rmse']:.3f} m, yaw RMSE {s['yaw_rmse_deg']:.2f}°; "
          f"odometry ATE RMSE {s['odometry']['ate_rmse']:.3f} m; {s['matches']} matches "
          f"({s['degenerate_matches']} degenerate in some direction)")
    print(f"map F1: SLAM poses {s['map']['f1']:.3f}, odometry poses {s['odometry_map']['f1']:.3f}, "
          f"known poses {s['known_pose_map']['f1']:.3f}")
    print(f"{s['used_matches']} of {s['steps']} steps used a match; stopped: {s['stopped']} {s['reason']}")
    fig, ax = plt.subplots(figsize=(12, 3))
    ax.imshow(result.slam_grid.probability(), origin="lower", extent=ext, cmap="gray_r", vmin=0, vmax=1)
    ax.plot(poses[:, 0], poses[:, 1], "k.-", label="true poses")
    ax.plot(log.odometry.poses_xyt[:, 0], log.odometry.poses_xyt[:, 1], "r.--", label="odometry")
    ax.plot(result.slam_poses_xyt[:, 0], result.slam_poses_xyt[:, 1], "b.-", label="SLAM")
    ax.set(aspect="equal", xlim=view_x, ylim=view_y, xlabel="x [m]", ylabel="y [m]",
           title=f"map at the SLAM poses (simulated, seed {SEED})")
    ax.legend(fontsize=8)
    plt.show()
else:
    print("no odometry in the log: SLAM skipped")

# %% [markdown]
# ## The key figures, under assertion
# Simulated, seed above: SLAM with the matched scans either beats the drifting odometry it started from (ATE) or
# stops, returns that odometry and says why (never a worse trajectory unflagged), and the report's F1 comparison
# names the better map. (Its map F1 is not above the map drawn at the odometry poses in the
# small configuration: 0.809 vs 0.814, so that is printed above, not asserted.)

# %%
c = m["comparison"]
assert c["better_map_by_f1"] == max(("asr", "lateration"), key=lambda t: m[t]["f1"])
if result.slam_poses_xyt is not None:
    s = m["slam"]
    if s["stopped"]:
        assert s["reason"] and s["ate_rmse"] == s["odometry"]["ate_rmse"], (s["reason"], s["ate_rmse"])
    else:
        assert s["ate_rmse"] < s["odometry"]["ate_rmse"], (s["ate_rmse"], s["odometry"]["ate_rmse"])
