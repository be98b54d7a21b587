"""Using fgslam as the smoother of another SLAM stack: odometry, scan matches and rail priors in; poses, marginals,
a TUM trajectory and a g2o graph out. Run it: ``python notebooks/backend_api_example.py``. The data are simulated (seed 3).

This file is the README's API example verbatim; tests/test_notebooks_api_example.py runs it.
"""

import tempfile
from pathlib import Path

import numpy as np

from fgslam import Rail, Trajectory, se2
from fgslam.backend import Backend, BackendConfig
from fgslam.io.g2o import read_g2o_file, write_g2o_file
from fgslam.io.tum import read_tum_trajectory_file, write_tum_trajectory_file
from fgslam.metrics import ate, track_errors
from fgslam.posegraph import pose_graph_from_backend
from frontends.csm import CorrelativeScanMatcher, LookupTable, LookupTableConfig, MatcherConfig, SearchWindow
from frontends.scan import Scan

# ---- what your stack provides (simulated here): 40 poses along a rail, a biased encoder, a point sensor
rng = np.random.default_rng(3)
n = 40
stamps = 0.1 * np.arange(n)  # s
truth = np.column_stack([0.25 * np.arange(n), 0.01 * np.sin(np.arange(n) / 5.0), np.zeros(n)])  # x, y, theta
odo_cov = np.diag([0.01, 0.005, 0.002]) ** 2  # per step, body frame of the earlier pose
odometry = se2.between(truth[:-1], truth[1:]) * [1.03, 1.0, 1.0]  # 3 % scale error
odometry += rng.multivariate_normal(np.zeros(3), odo_cov, n - 1)
reflectors = rng.uniform([-5.0, 2.0], [20.0, 8.0], (60, 2))  # world points beside the track


def scan_at(pose_xyt):
    """Your sensor: the reflectors in the robot frame with 2 cm noise (no per-point covariance)."""
    local = se2.transform_points(se2.inverse(pose_xyt), reflectors)
    return Scan(local + rng.normal(0.0, 0.02, local.shape))


# ---- the fgslam side
backend = Backend(BackendConfig())
rail = Rail(point_xy=np.zeros(2), direction=0.0, lateral_sigma=0.02, heading_sigma=0.005)
matcher = CorrelativeScanMatcher(MatcherConfig(window=SearchWindow(x=0.2, y=0.2, theta=np.radians(2.0))))
table_config = LookupTableConfig(resolution=0.02, sigma=0.03)  # no point covariances: sigma = sqrt(2) x 2 cm

backend.add_pose(0, truth[0])
backend.add_prior(0, truth[0], np.diag([1e-4, 1e-4, 1e-5]) ** 2)  # anchors the gauge
scans = {0: scan_at(truth[0])}
guess = truth[0]
for k in range(1, n):
    guess = se2.compose(guess, odometry[k - 1])  # dead-reckoned initial guess
    backend.add_pose(k, guess)
    backend.add_odometry(k - 1, k, odometry[k - 1], odo_cov)
    backend.add_rail_prior(k, rail)  # lateral offset + heading only, nothing along the track
    if k % 5 == 0:  # every 5th pose: a scan match to the previous keyframe (yours, or fgslam's CSM as here)
        scans[k] = scan_at(truth[k])
        ref = k - 5
        table = LookupTable.from_scan(scans[ref], table_config)  # lives in the frame of pose `ref`
        match = matcher.match(scans[k], table, prior_pose=se2.between(backend.pose(ref), guess))
        # match.pose = between(x_ref, x_k); match.covariance = its noise model (Pose2 tangent, body frame)
        backend.add_between(ref, k, match.pose, match.covariance)
    backend.update()  # iSAM2 gets only the factors and values added since the last call

estimate = backend.estimate()  # (n, 3) in the order of backend.indices
sigma_last = np.sqrt(np.diag(backend.marginal_covariance(n - 1)))  # x, y, theta in the body frame

# ---- outputs other tools read: TUM (evo) and g2o (rail priors and robust kernels kept as #FGSLAM lines)
out = Path(tempfile.mkdtemp(prefix="fgslam_example_"))
write_tum_trajectory_file(out / "trajectory.tum", Trajectory(stamps, estimate))
write_g2o_file(out / "graph.g2o", pose_graph_from_backend(backend))
trajectory = read_tum_trajectory_file(out / "trajectory.tum")
graph = read_g2o_file(out / "graph.g2o")

reference = Trajectory(stamps, truth)
dr = [truth[0]]
for d in odometry:
    dr.append(se2.compose(dr[-1], d))
dead_reckoning = Trajectory(stamps, np.array(dr))
for name, traj in (("dead reckoning", dead_reckoning), ("fgslam", trajectory)):
    e = track_errors(traj, reference, track_direction=rail.direction)
    print(f"{name:14s} ATE {ate(traj, reference).translation.rmse:.3f} m, Error_X {e.error_x:.3f} m, "
          f"RMSE_Y {e.rmse_y:.4f} m")
print(f"last pose sigma (x, y, theta): {np.round(sigma_last, 4)}; g2o: {graph.n_poses} vertices, "
      f"{graph.n_edges} edges -> {out}")
