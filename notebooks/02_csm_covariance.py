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
# # Inside the CSM covariance: correlation surfaces and their ellipses
#
# The correlative scan matcher (`frontends.csm`, Olson 2009) scores every pose of a 3-D search window,
# `s(x) = Σ_i w_i L(T_x p_i)`, and turns the surface into a covariance with `p_j ∝ exp((s_j − s_max)/T)`
# (fgslam/docs/matcher.md). This notebook looks at that surface in two places of a **simulated** tunnel (seed 11):
#
# * a **feature-rich spot** — the two walls plus a few strong point reflectors (posts, a cabinet, a niche);
# * a **degenerate stretch** — only the two smooth walls, so nothing fixes the position along the tunnel.
#
# The radar is ARS408-like (`RadarSensorModel`: 0.1 m range sigma, 0.1°–5° azimuth sigma, 10 % clutter).
# Each query scan is matched against a submap of the five previous scans (`frontends.submap`).
#
# Set `FGSLAM_NOTEBOOK_SMALL=1` for the quick configuration the test suite runs (fewer Monte-Carlo trials,
# coarser surface slices); unset it for the full one.

# %%
import math
import os

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Ellipse

from fgslam import se2
from frontends.csm import CorrelativeScanMatcher, LookupTableConfig, MatcherConfig, SearchWindow
from frontends.scan import Scan
from frontends.sensor import RadarSensorModel
from frontends.sim.csm_pairs import corridor_scene, radar_observe
from frontends.submap import Submap, SubmapConfig, match_scan_to_submap

SMALL = os.environ.get("FGSLAM_NOTEBOOK_SMALL", "") not in ("", "0")
SEED = 11
N_TRIALS = 12 if SMALL else 200  # Monte-Carlo matches per scene for the calibration check
SLICE_STEP = 0.02 if SMALL else 0.01  # m, resolution of the plotted surface slices
print("small configuration" if SMALL else "full configuration", "| seed", SEED)

# %% [markdown]
# ## The simulated tunnel and the matcher
# Walls 5 m apart, sampled every 2 cm so that every scan sees *different* wall scatterers (a smooth wall
# returns from wherever the beam hits it). The posts are point reflectors that every scan sees.

# %%
rng = np.random.default_rng(SEED)
sensor = RadarSensorModel()
walls = corridor_scene(length=120.0, width=5.0, spacing=0.02)
posts = np.array([[3.0, -2.0], [6.5, 2.1], [9.0, -1.2], [12.0, 1.8], [14.0, -2.3], [8.0, 0.9], [18.0, 2.2], [20.0, -2.1]])

RESOLUTION = 0.05
table_config = LookupTableConfig(resolution=RESOLUTION)
window = SearchWindow(x=0.6, y=0.4, theta=math.radians(3.0))
matcher = CorrelativeScanMatcher(MatcherConfig(window=window))


def observe(pose_xyt, with_posts, n_wall_points):
    """One simulated radar scan (robot frame) of the walls, plus every post in view when ``with_posts``."""
    wall_scan, _, _ = radar_observe(walls, pose_xyt, sensor, rng, max_points=n_wall_points, clutter_fraction=0.1)
    if not with_posts:
        return wall_scan
    post_scan, _, _ = radar_observe(posts, pose_xyt, sensor, rng)
    return Scan(
        np.concatenate([wall_scan.points_xy, post_scan.points_xy]),
        cov_xy=np.concatenate([wall_scan.cov_xy, post_scan.cov_xy]),
    )


def build_submap(with_posts):
    """Five scans taken 0.5 m apart behind the origin, in the frame of the scan at the origin (the anchor)."""
    submap = Submap(np.zeros(3), SubmapConfig(max_scans=5, table=table_config))
    for k in range(5):
        pose = np.array([-0.5 * k, 0.0, 0.0])
        submap.insert(observe(pose, with_posts, 200), pose)
    return submap


TRUTH = np.array([0.6, 0.05, math.radians(0.5)])  # the query scan's true pose in the anchor frame
PRIOR = TRUTH + np.array([0.2, -0.1, math.radians(-1.0)])  # a deliberately wrong odometry guess

scenes = {}
for name, with_posts in (("feature-rich spot", True), ("degenerate stretch", False)):
    submap = build_submap(with_posts)
    scan = observe(TRUTH, with_posts, 60)
    result = match_scan_to_submap(scan, submap, PRIOR, matcher)
    scenes[name] = (submap, scan, result)
    err = se2.between(result.pose, TRUTH)
    print(f"{name:19s} points {result.n_points:3d}  error dx {err[0]:+.3f} m dy {err[1]:+.3f} m "
          f"dθ {math.degrees(err[2]):+.3f}°  σ_table {np.round(np.sqrt(np.diag(result.covariance_table)), 4)}"
          f"  degenerate (x, y, θ) {result.degenerate.tolist()}  variance factor {result.variance_factor:.2f}"
          f"  geometry/surface information {result.information_ratio:.3g}")

# %% [markdown]
# **Self-calibration.** Nothing above sets a noise level by hand: the matcher measures its own residual scale at
# the optimum (the a-posteriori variance factor of the scan points against the reference points' Gaussians, 1 dof
# across a wall, 2 elsewhere) and re-searches on a rescaled table when the residuals are wider than the table
# assumed (`variance_factor`); the submap's members are checked against its anchor scan, and their disagreement
# becomes a pose term of the reference; a direction in which the surface claims far more information than the
# points' geometry (their normals) can give is flagged degenerate (`information_ratio` below 0.2).
#
# ## The correlation surface, sliced through the optimum
# The matcher does not hand out its surface, but it is easy to re-evaluate with the public lookup table:
# rotate the scan by θ, shift it by (x, y), sum the weighted log-likelihoods of its points. Below, the
# slices through the matched pose of `log p = (s − s_max)/T` (so `p ∝ exp((s − s_max)/T)`; shown in log scale,
# because with T = 1 and 60+ points the probability itself is a spike), the window as a dashed box, and the
# matcher's 1σ (solid), 2σ and 3σ (dotted) ellipses from `covariance_table` (the table-frame axes of the search).

# %%
def surface_xy(scan, table, theta, xs, ys):
    """Score s(x, y) of the scan at heading ``theta`` for every (x, y) of the grid ``xs × ys``."""
    rotated = scan.points_xy @ se2.rotation(theta).T
    gx, gy = np.meshgrid(xs, ys)
    shifts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    pts = shifts[:, None, :] + rotated[None, :, :]
    return (table.lookup(pts.reshape(-1, 2)).reshape(len(shifts), -1) @ scan.weights).reshape(gx.shape)


def surface_xtheta(scan, table, y, xs, thetas):
    """Score s(x, θ) at lateral offset ``y``."""
    return np.stack([surface_xy(scan, table, t, xs, np.array([y]))[0] for t in thetas])


def draw_ellipses(ax, mean, cov2, color="w"):
    vals, vecs = np.linalg.eigh(cov2)
    angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
    for n_sigma in (1, 2, 3):
        w, h = 2 * n_sigma * np.sqrt(vals[::-1])
        ax.add_patch(Ellipse(mean, w, h, angle=angle, fill=False, color=color, lw=1.2, ls="-" if n_sigma == 1 else ":"))


LOG_FLOOR = -30.0
fig, axes = plt.subplots(2, 2, figsize=(12, 7), constrained_layout=True)
for row, (name, (submap, scan, r)) in enumerate(scenes.items()):
    table = submap.table
    T = r.temperature
    xs = np.arange(PRIOR[0] - window.x, PRIOR[0] + window.x + 1e-9, SLICE_STEP)
    ys = np.arange(PRIOR[1] - window.y, PRIOR[1] + window.y + 1e-9, SLICE_STEP)
    ths = PRIOR[2] + np.radians(np.arange(-3.0, 3.0 + 1e-9, 0.1 if SMALL else 0.05))
    s_xy = surface_xy(scan, table, r.pose[2], xs, ys)
    s_xt = surface_xtheta(scan, table, r.pose[1], xs, ths)
    s_max = max(s_xy.max(), s_xt.max())
    ax = axes[row, 0]
    im = ax.imshow(np.maximum((s_xy - s_max) / T, LOG_FLOOR), origin="lower", extent=[xs[0], xs[-1], ys[0], ys[-1]],
                   cmap="magma", vmin=LOG_FLOOR, vmax=0)
    ax.add_patch(plt.Rectangle(PRIOR[:2] - [window.x, window.y], 2 * window.x, 2 * window.y, fill=False, ls="--", color="c"))
    draw_ellipses(ax, r.pose[:2], r.covariance_table[:2, :2])
    ax.plot(*TRUTH[:2], "g+", ms=12, mew=2, label="truth")
    ax.set(title=f"{name}: p(x, y | θ̂)", xlabel="x along tunnel [m]", ylabel="y across [m]",
           xlim=(xs[0] - 0.05, xs[-1] + 0.05), ylim=(ys[0] - 0.05, ys[-1] + 0.05))
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[row, 1]
    ax.imshow(np.maximum((s_xt - s_max) / T, LOG_FLOOR), origin="lower", aspect="auto", vmin=LOG_FLOOR, vmax=0,
              extent=[xs[0], xs[-1], math.degrees(ths[0]), math.degrees(ths[-1])], cmap="magma")
    cov_xt = r.covariance_table[np.ix_([0, 2], [0, 2])] * np.array([[1, 180 / math.pi], [180 / math.pi, (180 / math.pi) ** 2]])
    draw_ellipses(ax, [r.pose[0], math.degrees(r.pose[2])], cov_xt)
    ax.plot(TRUTH[0], math.degrees(TRUTH[2]), "g+", ms=12, mew=2)
    ax.set(title=f"{name}: p(x, θ | ŷ)", xlabel="x along tunnel [m]", ylabel="θ [deg]",
           xlim=(xs[0], xs[-1]), ylim=(math.degrees(ths[0]), math.degrees(ths[-1])))
fig.colorbar(im, ax=axes, label="log p = (s − s_max) / T", shrink=0.6)
fig.suptitle(f"Simulated tunnel (seed {SEED}): CSM correlation surfaces and covariance ellipses")
plt.show()

# %% [markdown]
# **Reading the plots.** In the feature-rich spot the posts pin the scan down: the surface is a compact blob,
# and its ellipse is a few centimetres across. In the degenerate stretch the surface is a ridge along the tunnel
# that runs into the window border (its peak sits wherever the random wall returns happen to line up best): the
# matcher flags the x axis as degenerate and gives it `degenerate_sigma_xy` (10 m, so the ellipse leaves the plot)
# instead of the window-clipped spread below. Across the tunnel and in heading the walls still constrain the scan:
# the matcher keeps the conditional spread of (y, θ) given x and the regression slope on x, which is why the
# band is slightly tilted (the tunnel axis as this scan sees it).

# %%
submap, scan, r = scenes["degenerate stretch"]
xs = np.arange(PRIOR[0] - window.x, PRIOR[0] + window.x + 1e-9, SLICE_STEP)
profile = surface_xy(scan, submap.table, r.pose[2], xs, np.array([r.pose[1]]))[0]
p = np.exp((profile - profile.max()) / r.temperature)
p /= p.sum()
clipped_sigma = math.sqrt(p @ (xs - p @ xs) ** 2)
print(f"window-clipped σ_x of the ridge: {clipped_sigma:.3f} m (what a naive matcher would report)")
print(f"matcher σ_x: {math.sqrt(r.covariance_table[0, 0]):.1f} m (degenerate: {bool(r.degenerate[0])}), "
      f"border mass ratio {r.border_ratio[0]:.3f}")
fig, ax = plt.subplots(figsize=(7, 2.6))
ax.plot(xs, p, "k-")
ax.axvspan(PRIOR[0] - window.x, PRIOR[0] + window.x, color="c", alpha=0.1, label="search window")
ax.axvline(TRUTH[0], color="g", label="truth")
ax.set(xlabel="x along tunnel [m]", ylabel="p(x | ŷ, θ̂)", title=f"Degenerate stretch, simulated (seed {SEED})")
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# ## Is the ellipse honest? A Monte-Carlo check
# Repeat the match with fresh noise (same seed stream): in the feature-rich spot the normalised error
# `NEES = eᵀ Σ⁻¹ e` (3 dof, `e = log(pose⁻¹ · truth)`, `Σ = result.covariance`, the Pose2-tangent noise model
# the backend uses) should average about 3. In the degenerate stretch we check how often the along-track axis is
# flagged and the 2-dof NEES of the constrained directions (y, θ) given the along-track error; when a ridge is
# *not* flagged, the along-track error in units of the reported σ_x shows whether that miss is harmful.

# %%
nees_rich, nees_degen, flagged, missed_z = [], [], 0, []
for _ in range(N_TRIALS):
    for with_posts in (True, False):
        submap = build_submap(with_posts)
        r = match_scan_to_submap(observe(TRUTH, with_posts, 60), submap, PRIOR, matcher)
        e = se2.log(se2.between(r.pose, TRUTH))
        if with_posts:
            nees_rich.append(float(e @ np.linalg.solve(r.covariance, e)))
        else:
            flagged += bool(r.degenerate[0])
            if not r.degenerate[0]:  # an unflagged ridge: how wrong is the along-track sigma?
                missed_z.append(abs(r.pose[0] - TRUTH[0]) / math.sqrt(r.covariance_table[0, 0]))
            # (y, θ) given x on the table axes: remove the part explained by the along-track error, use the
            # conditional covariance Σ_ff − Σ_fx Σ_xx⁻¹ Σ_xf (the band width of the plot above)
            c = r.covariance_table
            e_tab = np.array([r.pose[0] - TRUTH[0], r.pose[1] - TRUTH[1], se2.wrap(r.pose[2] - TRUTH[2])])
            slope = c[1:, 0] / c[0, 0]
            d = e_tab[1:] - slope * e_tab[0]
            cond = c[1:, 1:] - np.outer(c[1:, 0], c[0, 1:]) / c[0, 0]
            nees_degen.append(float(d @ np.linalg.solve(cond, d)))
nees_rich, nees_degen = np.array(nees_rich), np.array(nees_degen)
print(f"simulated, seed {SEED}, {N_TRIALS} matches per scene")
print(f"feature-rich: mean NEES {nees_rich.mean():.2f} (ideal 3), median {np.median(nees_rich):.2f} (χ²(3): 2.37), "
      f"{np.mean(nees_rich > 7.81):.1%} above the χ²(3) 95 % point (ideal 5 %)")
print(f"degenerate:   x flagged degenerate in {flagged}/{N_TRIALS}; mean 2-dof NEES (y, θ) {nees_degen.mean():.2f} (ideal 2)")
if missed_z:
    print(f"              not flagged: {len(missed_z)}; their along-track |error| / σ_x: median {np.median(missed_z):.1f}, "
          f"max {np.max(missed_z):.1f} (over-confident when ≫ 1)")

fig, axes = plt.subplots(1, 2, figsize=(10, 3), constrained_layout=True)
for ax, values, dof, title in ((axes[0], nees_rich, 3, "feature-rich, 3 dof"), (axes[1], nees_degen, 2, "degenerate, (y, θ)")):
    ax.hist(values, bins=np.linspace(0, 15, 31), density=True, color="0.6", label="simulated")
    grid = np.linspace(0.01, 15, 200)
    pdf = grid ** (dof / 2 - 1) * np.exp(-grid / 2) / (2 ** (dof / 2) * math.gamma(dof / 2))
    ax.plot(grid, pdf, "k-", label=f"χ²({dof})")
    ax.set(title=f"NEES, {title} (seed {SEED})", xlabel="NEES")
    ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# **Reading the numbers.** The printout above is the measurement, not a claim made in advance. A mean NEES well
# above 3 or many values beyond the χ²(3) 95 % point means the ellipses are too small in this scene (the posts are
# few, so one mis-associated post shifts the peak); an unflagged degenerate ridge with an along-track error of many
# σ_x is the dangerous case (a confident factor along a direction the scan cannot see). The full configuration (200
# matches per scene) gives the statistics worth quoting; the test suite's 12 only prove the notebook runs.

# %% [markdown]
# ## What goes into the graph
# `result.covariance` is expressed in the GTSAM Pose2 tangent at `result.pose` (body frame of the matched scan), so
# it is exactly the noise model of `Backend.add_between(anchor, k, result.pose, result.covariance)`. In the
# degenerate stretch the inflated along-track sigma means the factor says nothing about x; the odometry and the
# rail prior (notebook 05, and the tunnel pipeline in notebook 01) carry the graph through.

# %%
for name, (_, _, r) in scenes.items():
    with np.printoptions(precision=6, suppress=True):
        print(name, "\n", r.covariance)

# %% [markdown]
# ## The key figures, under assertion
# Simulated, seed 11 (the scenes do not depend on the small/full configuration): the feature-rich match beats the
# deliberately wrong prior and is not flagged; the degenerate stretch is flagged along x, with an x sigma far above
# the feature-rich one; both covariances are symmetric positive definite (they go into the graph as noise models).

# %%
rich, degen = scenes["feature-rich spot"][2], scenes["degenerate stretch"][2]
assert not rich.degenerate.any() and bool(degen.degenerate[0])
assert np.hypot(*se2.between(rich.pose, TRUTH)[:2]) < np.hypot(*(PRIOR - TRUTH)[:2])
assert math.sqrt(degen.covariance_table[0, 0]) > 10 * math.sqrt(rich.covariance_table[0, 0])
for res_ in (rich, degen):
    assert np.allclose(res_.covariance, res_.covariance.T) and np.all(np.linalg.eigvalsh(res_.covariance) > 0)
