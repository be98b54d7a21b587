"""Output folders (issue 16): atomic replacement, a killed run leaves the old results or a marked folder, --force
leaves no stale file and never follows symlinks, outputs never overlap inputs, report.json is strict JSON."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from fgslam.cli import main
from fgslam.errors import InputError, OutputExistsError
from fgslam.io.tum import write_tum_trajectory_file
from fgslam.outputs import INCOMPLETE_MARKER, check_complete, output_dir, prepare_output_dir, write_json
from fgslam.types import Trajectory

REPO = Path(__file__).resolve().parents[1]


def _results(folder: Path, tag: str, extra: str | None = None) -> None:
    with output_dir(folder, force=True) as tmp:
        (tmp / "config.yaml").write_text(f"tag: {tag}\n")
        if extra:
            (tmp / extra).write_text("x")
        write_json(tmp / "report.json", {"tag": tag})


def test_results_appear_only_when_complete(tmp_path):
    out = tmp_path / "out"
    with output_dir(out) as tmp:
        assert tmp != out and tmp.parent == out.parent and (tmp / INCOMPLETE_MARKER).is_file()
        (tmp / "report.json").write_text("{}")
        assert not out.exists()
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary folder left


def test_failed_run_keeps_previous_results(tmp_path):
    out = tmp_path / "out"
    _results(out, "first")
    with pytest.raises(RuntimeError):
        with output_dir(out, force=True) as tmp:
            (tmp / "report.json").write_text('{"tag": "second"}')
            raise RuntimeError("run failed")
    assert json.loads((out / "report.json").read_text()) == {"tag": "first"}
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_force_leaves_no_stale_file(tmp_path):
    out = tmp_path / "out"
    _results(out, "first", extra="graph.g2o")
    _results(out, "second")
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "report.json"]


def test_refuses_without_force_and_foreign_folders(tmp_path):
    out = tmp_path / "out"
    _results(out, "first")
    with pytest.raises(OutputExistsError, match="--force"):
        with output_dir(out):
            pass
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_text("x")
    with pytest.raises(OutputExistsError, match="not fgslam outputs"):
        with output_dir(foreign, force=True):
            pass
    assert (foreign / "holiday.jpg").is_file()


def test_never_writes_through_symlinks(tmp_path):
    target = tmp_path / "elsewhere"
    _results(target, "first")
    link = tmp_path / "link"
    link.symlink_to(target, target_is_directory=True)
    with pytest.raises(OutputExistsError, match="symlink"):
        with output_dir(link, force=True):
            pass
    with pytest.raises(OutputExistsError, match="symlink"):
        prepare_output_dir(link, force=True)
    assert json.loads((target / "report.json").read_text()) == {"tag": "first"}


def test_symlink_inside_old_results_is_removed_not_followed(tmp_path):
    keep = tmp_path / "keep.txt"
    keep.write_text("precious")
    out = tmp_path / "out"
    _results(out, "first")
    (out / "trajectory.tum").symlink_to(keep)
    _results(out, "second")
    assert keep.read_text() == "precious" and not (out / "trajectory.tum").exists()


@pytest.mark.parametrize("where", ["equal", "inside", "containing"])
def test_output_overlapping_input_is_refused(tmp_path, where):
    log = tmp_path / "log"
    log.mkdir()
    (log / "meta.yaml").write_text("format: x\n")
    out = {"equal": log, "inside": log / "out", "containing": tmp_path}[where]
    with pytest.raises(OutputExistsError, match="overlaps the input"):
        with output_dir(out, force=True, inputs=[log]):
            pass
    assert (log / "meta.yaml").read_text() == "format: x\n"


def test_prepare_output_dir_inside_a_temporary_folder_is_a_no_op(tmp_path):
    with output_dir(tmp_path / "out") as tmp:
        (tmp / "a.txt").write_text("x")
        assert prepare_output_dir(tmp) == tmp  # a writer preparing the folder it was handed
        assert prepare_output_dir(tmp / "sub", force=False).is_dir()
    assert (tmp_path / "out" / "a.txt").is_file() and (tmp_path / "out" / "sub").is_dir()


def test_write_json_has_no_nan_or_infinity(tmp_path):
    path = write_json(tmp_path / "r.json", {"a": float("nan"), "b": [np.inf, 1.5], "c": np.float64(-np.inf)})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [None, 1.5], "c": None}


_KILLED_RUN = textwrap.dedent(
    """
    import os, signal, sys
    from pathlib import Path
    from fgslam.outputs import output_dir
    with output_dir(sys.argv[1], force=True) as tmp:
        (Path(tmp) / "trajectory.tum").write_text("0 0 0 0 0 0 0 1\\n")  # half-written new results
        (Path(tmp) / "config.yaml").write_text("tag: second\\n")
        os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_killed_run_leaves_old_results_and_a_marked_folder(tmp_path):
    out = tmp_path / "out"
    _results(out, "first")
    proc = subprocess.run([sys.executable, "-c", _KILLED_RUN, str(out)], cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == -signal.SIGKILL
    assert json.loads((out / "report.json").read_text()) == {"tag": "first"}
    assert not (out / "trajectory.tum").exists()
    (left,) = [p for p in tmp_path.iterdir() if p.name != "out"]
    assert ".incomplete-" in left.name and (left / INCOMPLETE_MARKER).is_file()
    with pytest.raises(InputError, match="unfinished"):
        check_complete(left)


def test_eval_refuses_incomplete_results(tmp_path, capsys):
    traj = Trajectory(np.arange(5.0), np.column_stack([np.arange(5.0), np.zeros(5), np.zeros(5)]))
    ref = write_tum_trajectory_file(tmp_path / "gt.tum", traj)
    run = tmp_path / "run"
    run.mkdir()
    write_tum_trajectory_file(run / "trajectory.tum", traj)
    (run / "config.yaml").write_text("a: 1\n")
    assert main(["eval", str(run / "trajectory.tum"), str(ref)]) == 1  # no report.json: the run did not finish
    assert "report.json" in capsys.readouterr().err
    (run / "report.json").write_text("{}")
    assert main(["eval", str(run), str(ref)]) == 0  # a complete results folder (its trajectory.tum)
    (run / INCOMPLETE_MARKER).write_text("")
    assert main(["eval", str(run / "trajectory.tum"), str(ref)]) == 1
    assert "unfinished" in capsys.readouterr().err


def test_graph_cli_replaces_a_stale_folder(tmp_path):
    out = tmp_path / "out"
    assert main(["graph", "optimize", "--example", "--out", str(out), "--quiet"]) == 0
    (out / "stale.png").write_text("from an earlier run")
    assert main(["graph", "optimize", "--example", "--out", str(out), "--quiet", "--force"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "graph.g2o", "report.json", "trajectory.tum"]
