"""Issue 16 refusals that only benchmarks/bench_bad_inputs.py exercised before: each is one line on stderr naming
the file, exit code 1, and nothing is written (a sweep's grid is counted before it is expanded; a ROS 2 bag folder
without metadata.yaml; a .db3 file away from its bag folder's metadata.yaml)."""

from __future__ import annotations

import pytest

from fgslam.cli import main


def _one_line_error(capsys, argv: list[str], match: str) -> str:
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error:" in err and "Traceback" not in err, err
    assert match in err, err
    return err


def test_sweep_grid_of_10_to_the_30_points_is_refused_before_expansion(tmp_path, capsys) -> None:
    sweep = tmp_path / "sweep.yaml"
    values = ", ".join(str(v) for v in range(1000))
    sweep.write_text("simulate: {scene: tunnel, seeds: [0], length: 2.0}\ngrid:\n"
                     + "".join(f"  p{i}: [{values}]\n" for i in range(10)), encoding="utf-8")
    err = _one_line_error(capsys, ["sweep", str(sweep), "--out", str(tmp_path / "out"), "--serial", "--quiet"],
                          "at most 10000 allowed")
    assert str(sweep) in err and "more than 10^9" in err
    assert not (tmp_path / "out").exists()


def test_sweep_grid_just_over_the_cap_is_counted_exactly(tmp_path, capsys) -> None:
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text("simulate: {scene: tunnel, seeds: [0, 1], length: 2.0}\ngrid:\n"
                     f"  a: [{', '.join(str(v) for v in range(101))}]\n"
                     f"  b: [{', '.join(str(v) for v in range(50))}]\n", encoding="utf-8")
    _one_line_error(capsys, ["sweep", str(sweep), "--out", str(tmp_path / "out"), "--serial", "--quiet"],
                    "10100 tasks")


@pytest.mark.parametrize("target", ["folder", "db3"])
def test_ros2_bag_without_metadata_yaml(tmp_path, capsys, target) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "bag_0.db3").write_bytes(b"SQLite format 3\x00" + b"\x00" * 200)
    path = bag if target == "folder" else bag / "bag_0.db3"
    err = _one_line_error(capsys, ["import", "bag", str(path), "--topic", "/radar", "--out", str(tmp_path / "out"),
                                   "--quiet"], "metadata.yaml")
    assert str(path) in err
    assert not (tmp_path / "out").exists()
