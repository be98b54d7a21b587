"""End to end on a small simulated hallway: ``fgslam simulate hallway`` -> ``fgslam run`` -> maps and report."""

import json

import numpy as np
import pytest
import yaml

from fgslam.cli import main
from fgslam.grid import read_map_server
from fgslam.io.hallwaylog import read_hallway_log
from fgslam.drivers.hallway import HallwayRunConfig, run_hallway_log
from frontends.scanners.lateration import LaterationConfig

pytestmark = pytest.mark.slow  # about 5 s of CPU, longer on a loaded machine

SIM = {"max_poses": 5, "scanner": {"steps_per_rev": 257, "scans_per_pose": 2}}
RUN = {"lateration": {"window_steps": 10}}


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("hallway")
    (root / "sim.yaml").write_text(yaml.safe_dump(SIM))
    (root / "run.yaml").write_text(yaml.safe_dump(RUN))
    assert main(["simulate", "hallway", str(root / "log"), "--seed", "4", "--config", str(root / "sim.yaml")]) == 0
    assert main(["run", str(root / "log"), "--out", str(root / "out"), "--config", str(root / "run.yaml"), "--quiet"]) == 0
    return root


def test_outputs_and_report(small_run):
    out = small_run / "out"
    for name in ("lateration", "asr", "asr_calibrated", "lateration_raw", "raw_beam", "slam"):
        spec, img = read_map_server(out / f"map_{name}.yaml")
        assert img.shape == spec.shape and (out / f"map_{name}.png").is_file()
        assert set(np.unique(img)) <= {0, 205, 254}
    assert (out / "trajectory.tum").is_file() and (out / "config.yaml").is_file()
    rep = json.loads((out / "report.json").read_text())
    m = rep["metrics"]
    assert rep["simulated"]["seed"] == 4
    for tech in ("lateration", "asr"):
        pr, rc = m[tech]["precision"], m[tech]["recall"]
        assert m[tech]["f1"] == pytest.approx(2 * pr * rc / (pr + rc))  # F1 is the harmonic mean of the two
        # accuracy against the true hallway: most occupied cells lie on a true wall
        assert m[tech]["precision"] > 0.6, (tech, m[tech])
        assert m[tech]["mean_wall_distance"] < 0.35
    lat = m["lateration"]
    assert lat["ghost_rate_after"] < lat["ghost_rate_before"]
    assert lat["accepted"] < lat["candidates"]
    assert m["comparison"]["better_map_by_f1"] == max(("asr", "lateration"), key=lambda t: m[t]["f1"])
    assert m["comparison"]["asr_minus_lateration_f1"] == pytest.approx(m["asr"]["f1"] - m["lateration"]["f1"])
    assert np.isfinite(m["slam"]["ate_rmse"]) and np.isfinite(m["slam"]["odometry"]["ate_rmse"])
    # the written calibrated-ASR map's occupied cells, and how many of them the span fill inferred
    spec, img = read_map_server(out / "map_asr_calibrated.yaml")
    assert rep["counts"]["asr_calibrated_occupied_cells"] == np.count_nonzero(img == 0)
    assert 0 <= rep["counts"]["asr_calibrated_inferred_cells"] <= rep["counts"]["asr_calibrated_occupied_cells"]


def test_run_refuses_to_overwrite_without_force(small_run, capsys):
    assert main(["run", str(small_run / "log"), "--out", str(small_run / "out"), "--quiet"]) == 1
    assert "--force" in capsys.readouterr().err


def test_bad_config_key_is_one_line_error(small_run, capsys, tmp_path):
    (tmp_path / "bad.yaml").write_text("lateration: {windw_steps: 3}\n")
    assert main(["run", str(small_run / "log"), "--out", str(tmp_path / "o"), "--config", str(tmp_path / "bad.yaml")]) == 1
    err = capsys.readouterr().err.strip()
    assert "windw_steps" in err and len(err.splitlines()) == 1


def test_library_call_matches_cli_numbers(small_run):
    log = read_hallway_log(small_run / "log")
    cfg = HallwayRunConfig(lateration=LaterationConfig(window_steps=10))
    res = run_hallway_log(log, cfg)
    rep = json.loads((small_run / "out" / "report.json").read_text())
    assert res.metrics["asr"]["f1"] == pytest.approx(rep["metrics"]["asr"]["f1"])
    assert res.metrics["lateration"]["ghost_rate_after"] == pytest.approx(rep["metrics"]["lateration"]["ghost_rate_after"])


def test_cli_says_in_one_line_why_slam_stopped(small_run, capsys, tmp_path):
    """Without --quiet the SLAM line is printed, and when SLAM fell back exactly one line gives the report's reason."""
    assert main(["run", str(small_run / "log"), "--out", str(tmp_path / "o"), "--config", str(small_run / "run.yaml")]) == 0
    out = capsys.readouterr().out
    s = json.loads((tmp_path / "o" / "report.json").read_text())["metrics"]["slam"]
    assert "slam: ATE" in out
    stopped = [line for line in out.splitlines() if "SLAM STOPPED" in line]
    if s["stopped"]:
        assert len(stopped) == 1 and s["reason"] in stopped[0]
    else:
        assert not stopped and "closures" in out
