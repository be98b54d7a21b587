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
# # Reproducing the tunnel paper (seed 000) on the simulated tunnel
#
# Seed paper 000 maps a road tunnel with an ARS408-21 radar on a rail robot. Multipath returns from burning cars and
# pillars (eq. 4: range stretched by `0.5·(n−1)·R3`) make up ~39 % of the detections; the paper removes them with the
# azimuth scattering angle signature (HTMR-CSM: hard threshold) or keeps the ones that fit the radar's angular
# accuracy model with a weight (STMR-CSM: soft threshold).
#
# Everything below is **simulated** (`frontends.sim.tunnel`, seed 0): the real tunnel data of the paper are not
# public. The simulator writes the same `fgslam-radar-log/1` a real run has, plus the true class of every
# detection, so we can score the revision itself. The paper's numbers (real tunnel) are quoted for orientation; they
# are not expected to match a different (simulated) scene.
#
# * CSM: `fgslam.slam.tunnel.TunnelRadarSlam`, replayed scan by scan (scan-to-submap CSM + odometry + rail prior on iSAM2);
# * HTMR-CSM / STMR-CSM: `fgslam.slam.multipath.run_revised` (pass 1 CSM → classify every detection with
#   `frontends.multipath.classify_detections` → pass 2 with the weights, repeated until the classes settle).
#
# `FGSLAM_NOTEBOOK_SMALL=1` (the test suite) runs an 8 m stretch of the tunnel; unset it for the full 50 m run
# (a few minutes).

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

from fgslam.metrics import ate, track_errors
from fgslam.drivers.tunnel import build_maps, detections_world
from fgslam.slam.multipath import Frontend, MultipathRunConfig, run_revised
from frontends.multipath import point_statistics
from frontends.sim.tunnel import default_config, simulate_tunnel

SMALL = os.environ.get("FGSLAM_NOTEBOOK_SMALL", "") not in ("", "0")
SEED = 0
LENGTH = 8.0 if SMALL else None  # m of track; None = the simulator's default (50 m)

sim = simulate_tunnel(default_config(seed=SEED, length=LENGTH))
log, labels = sim.log, sim.labels
print(f"simulated tunnel, seed {SEED}: {log.n_scans} scans, {log.n_detections} detections, "
      f"{sim.config.scene.length:g} m of rail, true false-detection share {labels.false_share():.1%}")

# %% [markdown]
# ## Run the three front-ends
# Same log, same configuration (`MultipathRunConfig()` defaults; the full configuration is printed in each run's
# `config.yaml` when run from the CLI: `fgslam run LOG --frontend stmr-csm --out OUT`).

# %%
config = MultipathRunConfig()
runs = {}
for frontend in (Frontend.CSM, Frontend.HTMR_CSM, Frontend.STMR_CSM):
    runs[frontend] = run_revised(log, frontend, config)
    r = runs[frontend]
    print(f"{frontend.value:9s}: {r.passes} pass(es), {r.final.n_matches} matches "
          f"({r.final.n_degenerate} degenerate), {r.final.total_s:.1f} s in the last pass")

# %% [markdown]
# ## Table 2 analogue
# `Error_X = |x_est,N − x_gt,N|` along the rail, `RMSE_Y` across it and `RMSE_θ` over all scans (eqs. 10–12,
# `fgslam.metrics.track_errors`), plus the ATE; "points" are the detections that enter the last matching pass with a
# non-zero weight. The dead-reckoning encoder (1.5 % scale error, simulated) is the reference floor.

# %%
gt = log.groundtruth
direction = log.rail.direction
rows = []
for frontend, r in runs.items():
    e = track_errors(r.final.trajectory, gt, track_direction=direction)
    a = ate(r.final.trajectory, gt)
    points = int(np.count_nonzero(r.final.weights > 0))
    rows.append((frontend.value.upper(), e.error_x, e.rmse_y, e.rmse_theta, a.translation.rmse, points))
e = track_errors(log.odometry, gt, track_direction=direction)
rows.append(("encoder only", e.error_x, e.rmse_y, e.rmse_theta, ate(log.odometry, gt).translation.rmse, 0))

print(f"Table 2 analogue — simulated tunnel, seed {SEED}, {log.n_scans} scans")
print(f"{'method':13s} {'Error_X [m]':>11s} {'RMSE_Y [m]':>11s} {'RMSE_θ [rad]':>13s} {'ATE [m]':>8s} {'points':>8s}")
for name, ex, ey, et, at, n in rows:
    print(f"{name:13s} {ex:11.4f} {ey:11.4f} {et:13.4f} {at:8.4f} {n:8d}")
# the key figures under assertion (the test suite runs this notebook): every front-end beats dead reckoning
ate_by_method = {name: at for name, _, _, _, at, _ in rows}
assert all(ate_by_method[f.value.upper()] < ate_by_method["encoder only"] for f in runs), ate_by_method
print("paper (real tunnel): CSM 0.89 / 0.9270 / 0.0260, 40,825 pts; HTMR-CSM 1.02 / 1.0050 / 0.0211, 24,789 pts; "
      "STMR-CSM 0.82 / 0.7622 / 0.0204, 37,138 pts")

# %% [markdown]
# ## Point statistics
# The paper: 39.28 % of all points flagged false, 30.25 % kept as reliable false, 9.03 % finally removed. Here the same
# shares from the STMR classification, and — because the simulator knows the truth — how well the flags match it.

# %%
stmr = runs[Frontend.STMR_CSM].classification
htmr = runs[Frontend.HTMR_CSM].classification
stats = point_statistics(stmr.classes)
print(f"simulated, seed {SEED}: {stats['n_points']} detections")
print(f"  flagged false   {stats['flagged_false']:.2%}   (paper 39.28 %)")
print(f"  reliable false  {stats['reliable_false']:.2%}   (paper 30.25 %)")
print(f"  finally removed {stats['removed']:.2%}   (paper  9.03 %)")
truly_false = labels.is_false
for name, c in (("HTMR", htmr), ("STMR", stmr)):
    removed = c.weight == 0
    precision = np.mean(truly_false[removed]) if removed.any() else float("nan")
    recall = np.mean(removed[truly_false]) if truly_false.any() else float("nan")
    kept_false = np.mean(truly_false[~removed]) if (~removed).any() else float("nan")
    print(f"  {name}: removed {removed.mean():.1%}; of those truly false {precision:.1%}; "
          f"false detections removed {recall:.1%}; false share among the kept {kept_false:.1%}")
# the paper's qualitative claim and issue 14's classification goals (precision >= 0.85, recall >= 0.80), scored
# against the simulator's labels: STMR keeps more points than HTMR, and what it removes is mostly truly false
stmr_removed = stmr.weight == 0
assert np.count_nonzero(~stmr_removed) > np.count_nonzero(htmr.weight > 0)
assert np.mean(truly_false[stmr_removed]) >= 0.85 and np.mean(stmr_removed[truly_false]) >= 0.80
assert np.mean(truly_false[~stmr_removed]) < 0.5 * np.mean(truly_false)  # the kept points are cleaner than the log
for klass in np.unique(labels.klass):
    sel = labels.klass == klass
    print(f"  simulator class {klass:10s} {sel.mean():6.1%} of detections, STMR weight 0 for {np.mean(stmr.weight[sel] == 0):.1%}")

# %% [markdown]
# ## Figs. 11 and 12 analogues: the grid map with every false detection, and after filtering
# Detections projected with the CSM trajectory onto the paper's normalised hit-count grid (`fgslam.grid` via
# `fgslam.drivers.tunnel.build_maps`, 10 cm cells). Left: all detections, the simulator's false ones in red. Right: the map
# built from the STMR weights on the STMR trajectory.

# %%
csm_traj = runs[Frontend.CSM].final.trajectory
stmr_traj = runs[Frontend.STMR_CSM].final.trajectory
world_csm, _ = detections_world(log, csm_traj)
spec_all, hits_all, _ = build_maps(log, csm_traj, np.ones(log.n_detections), config.pipeline.map)
spec_f, hits_f, _ = build_maps(log, stmr_traj, runs[Frontend.STMR_CSM].final.weights, config.pipeline.map)


def extent(spec):
    return [spec.origin_x, spec.origin_x + spec.width * spec.resolution,
            spec.origin_y, spec.origin_y + spec.height * spec.resolution]


fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), constrained_layout=True, sharex=True, sharey=True)
ax = axes[0]
ax.imshow(np.sqrt(hits_all), origin="lower", extent=extent(spec_all), cmap="Greys", vmax=0.25)
ax.scatter(*world_csm[truly_false].T, s=1, c="r", alpha=0.25, label="false (simulator label)")
ax.plot(*gt.positions_xy.T, "b-", lw=1, label="rail (truth)")
ax.set(title=f"Fig. 11 analogue: all detections, false in red (simulated, seed {SEED})", xlabel="x [m]", ylabel="y [m]")
ax.legend(loc="upper right", fontsize=8, markerscale=8)
ax = axes[1]
ax.imshow(np.sqrt(hits_f), origin="lower", extent=extent(spec_f), cmap="Greys", vmax=0.25)
ax.plot(*gt.positions_xy.T, "b-", lw=1)
ax.set(title="Fig. 12 analogue: after STMR filtering (weighted hits)", xlabel="x [m]")
plt.show()

# %% [markdown]
# ## Fig. 13 analogue: trajectories and per-scan Y and θ errors
# The rail runs along x, so the lateral (Y) and heading (θ) errors are the interesting ones; the along-track error is
# plotted against the scan index as well (it is what Error_X sums up at the end).

# %%
styles = {Frontend.CSM: "C0-", Frontend.HTMR_CSM: "C1-", Frontend.STMR_CSM: "C2-"}
scan_index = np.arange(log.n_scans)
fig, axes = plt.subplots(4, 1, figsize=(11, 10), constrained_layout=True, sharex=False)
axes[0].plot(*gt.positions_xy.T, "k-", lw=2, label="ground truth")
axes[0].plot(*log.odometry.positions_xy.T, "0.6", ls="--", label="encoder only")
for frontend, r in runs.items():
    traj = r.final.trajectory
    axes[0].plot(*traj.positions_xy.T, styles[frontend], lw=1, label=frontend.value.upper())
    d = traj.poses_xyt - gt.poses_xyt
    axes[1].plot(scan_index, d[:, 0], styles[frontend], lw=1, label=frontend.value.upper())
    axes[2].plot(scan_index, d[:, 1], styles[frontend], lw=1)
    axes[3].plot(scan_index, np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2])), styles[frontend], lw=1)
axes[0].set(title=f"Fig. 13 analogue: trajectories (simulated, seed {SEED})", xlabel="x [m]", ylabel="y [m]")
axes[0].legend(fontsize=8, ncol=5)
axes[1].set(ylabel="X error [m]")
axes[1].legend(fontsize=8, ncol=3)
axes[2].set(ylabel="Y error [m]")
axes[3].set(ylabel="θ error [rad]", xlabel="scan")
plt.show()

# %% [markdown]
# ## What to take from it
# * Whether HTMR or STMR improves the pose on this scene is read off the table above, not assumed: the rail prior and
#   the encoder already hold Y and θ tightly in the simulated tunnel, so the differences between front-ends show
#   mostly in the along-track error (Error_X, ATE).
# * The point statistics are computed by the classifier on estimated poses and scored against the simulator's labels.
# * The paper's qualitative claim — HTMR removes real points together with the false ones, STMR keeps most real
#   points while removing the worst ghosts — can be checked in the "points" column and the HTMR/STMR removal lines.
