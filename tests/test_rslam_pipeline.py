"""R-SLAM end to end on a small simulated lake (CLI and library), and the GPS position factor's Jacobian."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fgslam import se2
from fgslam.cli import main
from fgslam.factors_gps import position_error_and_jacobian
from fgslam.io.polarlog import read_polar_log


@pytest.fixture(scope="module")
def lake_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("lake") / "log"
    assert main(["simulate", "lake", str(out), "--rotations", "30", "--seed", "5", "--quiet"]) == 0
    return out


def test_simulated_log_is_a_polar_log_with_speckle(lake_log):
    log = read_polar_log(lake_log)
    assert len(log) == 30 and log.groundtruth is not None and log.gps is not None and log.odometry is not None
    assert log.meta["simulated"]["seed"] == 5
    assert not log.gps.valid.all()  # dropouts exist
    scan = log.scan(10).power.astype(float)
    # speckle: along-range neighbours in the clutter band fluctuate strongly (fully developed speckle has a
    # power std equal to its mean; in dB counts that is several counts), unlike a smooth noise-free image
    strong = scan > np.median(scan) + 10
    assert strong.sum() > 200
    diffs = np.abs(np.diff(scan, axis=1))[strong[:, 1:] & strong[:, :-1]]
    assert np.median(diffs) > 3.0


def test_cli_run_writes_outputs_and_beats_odometry(lake_log, tmp_path):
    out = tmp_path / "res"
    assert main(["run", str(lake_log), "--out", str(out), "--quiet"]) == 0
    for name in ("trajectory.tum", "map.pgm", "map.yaml", "map.png", "graph.g2o", "report.json", "config.yaml"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "report.json").read_text())
    assert rep["timings"]["total_s"] > 0 and rep["counts"]["rotations"] == 30
    gt = rep["metrics"]["groundtruth"]
    assert gt["slam"]["ate_rmse_anchored_m"] < gt["odometry"]["ate_rmse_anchored_m"]
    assert gt["slam"]["ate_rmse_anchored_m"] < 1.0
    assert "gps" in rep["metrics"]
    # never overwrite without --force
    assert main(["run", str(lake_log), "--out", str(out), "--quiet"]) == 1


def test_gps_factor_jacobian_matches_numerical():
    rng = np.random.default_rng(4)
    for _ in range(5):
        x = np.array([*rng.normal(0, 10, 2), rng.uniform(-np.pi, np.pi)])
        z = rng.normal(0, 10, 2)
        r, J = position_error_and_jacobian(x, z)
        num = np.zeros((2, 3))
        for i in range(3):
            xi = np.zeros(3)
            xi[i] = 1e-6
            rp, _ = position_error_and_jacobian(se2.compose(x, se2.exp(xi)), z)
            rm, _ = position_error_and_jacobian(se2.compose(x, se2.exp(-xi)), z)
            num[:, i] = (rp - rm) / 2e-6
        assert np.allclose(J, num, atol=1e-6)


def test_gps_factor_in_backend_pulls_position():
    from fgslam.backend import Backend

    b = Backend()
    b.add_pose(0, np.zeros(3))
    b.add_prior(0, np.zeros(3), np.diag([100.0, 100.0, 1e-4]))
    b.add_position_prior(0, np.array([3.0, -2.0]), np.eye(2) * 0.01)
    b.update()
    assert np.allclose(b.pose(0)[:2], [3.0, -2.0], atol=0.01)
