"""evo interop: every TUM trajectory fgslam writes is read by evo (``evo_traj tum``, ``evo_ape tum --plot_mode xy``)
with the poses we meant, checked against numbers computed here."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

evo_file_interface = pytest.importorskip("evo.tools.file_interface")

from fgslam import se2  # noqa: E402
from fgslam.io.radarlog import RadarLog, read_radar_log, write_radar_log  # noqa: E402
from fgslam.io.tum import read_tum_trajectory_file, write_tum_trajectory_file  # noqa: E402
from fgslam.types import Trajectory  # noqa: E402

EVO_ENV = {**os.environ, "MPLBACKEND": "Agg"}


def _evo(tool: str, *args: str, cwd: Path) -> str:
    """Run an evo command-line tool (next to this interpreter when it is there) and return stdout."""
    exe = Path(sys.executable).with_name(tool)
    cmd = [str(exe) if exe.is_file() else tool, *args, "--no_warnings"]
    proc = subprocess.run(cmd, cwd=cwd, env=EVO_ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def _trajectory(seed: int, n: int = 60) -> Trajectory:
    """A wandering 2D path whose heading crosses +-pi, stamped in epoch seconds."""
    rng = np.random.default_rng(seed)
    stamps = 1.7e9 + np.cumsum(rng.uniform(0.05, 0.15, n))
    yaw = np.pi - 0.5 + np.cumsum(rng.normal(0.0, 0.1, n))
    xy = np.cumsum(np.column_stack([np.cos(yaw), np.sin(yaw)]) * rng.uniform(0.1, 0.5, (n, 1)), axis=0)
    return Trajectory(stamps, np.column_stack([xy, yaw]))


def _evo_yaw(traj) -> np.ndarray:
    q = traj.orientations_quat_wxyz
    return np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))


def _assert_evo_reads(path: Path, expected: Trajectory) -> None:
    traj = evo_file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(traj.timestamps, expected.stamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.positions_xyz[:, :2], expected.positions_xy, atol=1e-8)
    np.testing.assert_allclose(traj.positions_xyz[:, 2], 0.0)
    np.testing.assert_allclose(se2.wrap(_evo_yaw(traj) - expected.poses_xyt[:, 2]), 0.0, atol=1e-8)


def test_tum_writer_passes_evo_traj_and_ape(tmp_path):
    gt = _trajectory(seed=1)
    rng = np.random.default_rng(2)
    d_xy = rng.normal(0.0, 0.2, (len(gt), 2))
    d_yaw = rng.normal(0.0, 0.05, len(gt))
    est = Trajectory(gt.stamps, gt.poses_xyt + np.column_stack([d_xy, d_yaw]))
    write_tum_trajectory_file(tmp_path / "groundtruth.tum", gt)
    write_tum_trajectory_file(tmp_path / "trajectory.tum", est)
    _assert_evo_reads(tmp_path / "groundtruth.tum", gt)
    _assert_evo_reads(tmp_path / "trajectory.tum", est)
    # our reader agrees with what we wrote (round trip)
    back = read_tum_trajectory_file(tmp_path / "trajectory.tum")
    np.testing.assert_allclose(back.poses_xyt, est.poses_xyt, atol=1e-8)

    out = _evo("evo_traj", "tum", "trajectory.tum", "--ref", "groundtruth.tum", "--plot_mode", "xy", cwd=tmp_path)
    assert f"{len(gt)} poses" in out
    # unaligned APE: translation RMSE and rotation-angle RMSE are the injected errors
    from evo.tools.file_interface import load_res_file

    _evo("evo_ape", "tum", "groundtruth.tum", "trajectory.tum", "--plot_mode", "xy", "--save_results", "t.zip",
         cwd=tmp_path)
    _evo("evo_ape", "tum", "groundtruth.tum", "trajectory.tum", "-r", "angle_deg", "--save_results", "r.zip",
         cwd=tmp_path)
    rmse_t = load_res_file(str(tmp_path / "t.zip")).stats["rmse"]
    rmse_r = load_res_file(str(tmp_path / "r.zip")).stats["rmse"]
    assert rmse_t == pytest.approx(np.sqrt(np.mean(np.sum(d_xy**2, axis=1))), rel=1e-6)
    assert rmse_r == pytest.approx(np.degrees(np.sqrt(np.mean(d_yaw**2))), rel=1e-5)


def test_evo_map_overlay_reads_our_map_server_files(tmp_path):
    """``--ros_map_yaml map.yaml`` (evo's ``plot.ros_map``) places our map where it is: extent and row order."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from evo.tools import plot

    from fgslam.grid import GridSpec, write_map_server

    spec = GridSpec(-3.0, 2.0, 0.1, 120, 80)
    image = np.full(spec.shape, 205, dtype=np.uint8)  # row 0 = lowest y in fgslam
    image[10:70, 10:110] = 254
    image[15, 10:110] = 0  # a wall near the bottom (y = 2 + 1.55 m)
    write_map_server(tmp_path / "map", spec, image)
    fig = plt.figure()
    try:
        ax = plot.prepare_axis(fig, plot.PlotMode.xy)
        plot.ros_map(ax, tmp_path / "map.yaml", plot.PlotMode.xy)
        (im,) = ax.images
        x0, x1, y0, y1 = im.get_extent()  # metric image extent, moved to the map origin by the image transform
        corners = (im.get_transform() - ax.transData).transform([[x0, y0], [x1, y1]])
        np.testing.assert_allclose(corners, [[-3.0, 2.0], [9.0, 10.0]], atol=1e-9)
        shown = np.asarray(im.get_array())
        shown = shown if shown.dtype == np.uint8 else np.round(shown * 255).astype(np.uint8)
        assert im.origin == "upper"  # evo draws row 0 at the top, so the file must be flipped
        np.testing.assert_array_equal(np.flipud(shown), image)
    finally:
        plt.close(fig)


def test_radar_log_trajectories_pass_evo(tmp_path):
    gt = _trajectory(seed=4, n=20)
    odo = Trajectory(gt.stamps, gt.poses_xyt + 0.01)
    scan = np.repeat(np.arange(20), 2)
    log = RadarLog(scan=scan, t=gt.stamps[scan], range=np.full(40, 5.0), azimuth=np.zeros(40), rcs=np.zeros(40),
                   doppler=np.zeros(40), odometry=odo, groundtruth=gt)
    write_radar_log(tmp_path / "log", log)
    _assert_evo_reads(tmp_path / "log" / "odometry.tum", odo)
    _assert_evo_reads(tmp_path / "log" / "groundtruth.tum", gt)
    assert read_radar_log(tmp_path / "log").odometry is not None
    out = _evo("evo_ape", "tum", "log/groundtruth.tum", "log/odometry.tum", "--plot_mode", "xy", cwd=tmp_path)
    assert "rmse" in out


def test_bag_import_odometry_passes_evo(tmp_path):
    from test_rosbag_import import N_SCANS, _scene, write_bag

    from fgslam.io.rosbag import BagImportConfig, import_bag

    bag = write_bag(tmp_path / "b.bag", "ros1", _scene(seed=5))
    import_bag(bag, "/radar/scan", tmp_path / "log", BagImportConfig(odom_topic="/odom"))
    log = read_radar_log(tmp_path / "log")
    _assert_evo_reads(tmp_path / "log" / "odometry.tum", log.odometry)
    out = _evo("evo_traj", "tum", "log/odometry.tum", cwd=tmp_path)
    assert f"{N_SCANS} poses" in out
