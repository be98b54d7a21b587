"""CLI: fgslam graph optimize (example, g2o, TORO, bad input) and fgslam eval."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from fgslam.cli import main
from fgslam.io.g2o import read_g2o_file
from fgslam.io.tum import read_tum_trajectory_file, write_tum_trajectory_file
from fgslam.posegraph import chi2
from fgslam.types import Trajectory


def test_graph_optimize_example_writes_all_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["graph", "optimize", "--example", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    for key in ("chi2", "iterations", "seconds", "n_poses", "n_edges", "update_seconds"):
        assert key in report
    graph = read_g2o_file(out / "graph.g2o")
    traj = read_tum_trajectory_file(out / "trajectory.tum")
    assert len(traj) == graph.n_poses == report["n_poses"]
    np.testing.assert_allclose(traj.poses_xyt[:, :2], graph.poses_xyt[:, :2], atol=1e-8)
    assert chi2(graph) == pytest.approx(report["chi2"], rel=1e-9)
    assert report["chi2"] < report["initial_chi2"]
    assert yaml.safe_load((out / "config.yaml").read_text())["mode"] == "batch"
    # refuses to overwrite without --force; incremental with --force works
    assert main(["graph", "optimize", "--example", "--out", str(out)]) == 1
    assert "--force" in capsys.readouterr().err
    assert main(["graph", "optimize", "--example", "--incremental", "--out", str(out), "--force"]) == 0
    inc = json.loads((out / "report.json").read_text())
    assert inc["mode"] == "incremental" and inc["update_seconds"]["n_updates"] == inc["iterations"]
    assert inc["chi2"] == pytest.approx(report["chi2"], rel=0.01)


@pytest.mark.parametrize(
    "name, text, problem",
    [
        ("bad.g2o", "VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 3 1 0 0 1 0 0 1 0 1\n", "bad.g2o:2: edge refers to vertex 3"),
        ("bad.graph", "VERTEX2 0 0 0 0\nFOO 1\n", "bad.graph:2: unknown tag 'FOO'"),
        ("empty.g2o", "", "empty.g2o: file holds no vertices"),
    ],
)
def test_graph_optimize_bad_input_is_one_line_exit_1(tmp_path, capsys, name, text, problem):
    path = tmp_path / name
    path.write_text(text)
    assert main(["graph", "optimize", str(path), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip()
    assert problem in err and "\n" not in err and "Traceback" not in err


def test_eval_prints_metrics_and_json(tmp_path, capsys):
    rng = np.random.default_rng(0)
    t = np.arange(50, dtype=float)
    gt = np.column_stack([t, np.zeros(50), np.zeros(50)])
    est = gt + rng.normal(scale=[0.1, 0.05, 0.01], size=gt.shape)
    write_tum_trajectory_file(tmp_path / "gt.tum", Trajectory(t, gt))
    write_tum_trajectory_file(tmp_path / "est.tum", Trajectory(t, est))
    assert main(["eval", str(tmp_path / "est.tum"), str(tmp_path / "gt.tum"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["rmse_y_m"] == pytest.approx(np.sqrt(np.mean((est[:, 1]) ** 2)), rel=1e-6)
    assert res["error_x_m"] == pytest.approx(abs(est[-1, 0] - gt[-1, 0]), abs=1e-6)
    assert main(["eval", str(tmp_path / "est.tum"), str(tmp_path / "gt.tum")]) == 0
    assert "RMSE_theta" in capsys.readouterr().out
    write_tum_trajectory_file(tmp_path / "late.tum", Trajectory(t + 1000, est))
    assert main(["eval", str(tmp_path / "late.tum"), str(tmp_path / "gt.tum")]) == 1
    assert "no estimate pose lies within" in capsys.readouterr().err


def test_version_is_printed_on_stdout_and_exits_0(capsys):
    """``--version`` (looked up only when asked) prints the installed version on stdout, as argparse's action."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        expected = version("fgslam")
    except PackageNotFoundError:
        expected = "0.0.0+unknown"
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr()
    assert out.out == f"fgslam {expected}\n" and out.err == ""
