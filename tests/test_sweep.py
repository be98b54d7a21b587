"""fgslam sweep: task expansion, config overrides, bad sweep files, and a real 2-worker local Dask run."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from fgslam.cli import main
from fgslam.errors import ConfigError
from fgslam.sweep import SweepSpec, expand_tasks, load_sweep, run_sweep, run_task


def _write(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def test_expand_is_the_cartesian_product_over_sources(tmp_path: Path) -> None:
    spec = load_sweep(
        _write(tmp_path, {"simulate": {"scene": "tunnel", "seeds": [1, 2, 3]}, "grid": {"frontend": ["csm", "csm-s2s"], "use_rail": [True, False]}})
    )
    tasks = expand_tasks(spec)
    assert len(tasks) == 3 * 2 * 2
    assert {t["source"]["simulate"]["seed"] for t in tasks} == {1, 2, 3}
    assert {(t["params"]["frontend"], t["params"]["use_rail"]) for t in tasks} == {
        ("csm", True), ("csm", False), ("csm-s2s", True), ("csm-s2s", False)
    }


@pytest.mark.parametrize(
    "data, message",
    [
        ({"grid": {"frontend": ["csm"]}}, "needs 'simulate' or 'logs'"),
        ({"simulate": {"scene": "moon"}}, "simulate.scene"),
        ({"simulate": {"seeds": "1"}}, "seeds"),
        ({"simulate": {}, "grid": {"frontend": []}}, "non-empty list"),
        ({"simulate": {}, "colour": 3}, "unknown key"),
    ],
)
def test_bad_sweep_files_are_one_line_errors(tmp_path: Path, data: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_sweep(_write(tmp_path, data))


def test_unknown_grid_key_names_the_setting() -> None:
    task = {"source": {"simulate": {"seed": 0, "length": 2.0}}, "params": {"matching.nonsense": 1}, "metrics": ["ate"]}
    with pytest.raises(ConfigError, match="nonsense"):
        run_task(task)


def test_cli_refuses_to_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.csv").write_text("keep me")
    path = _write(tmp_path, {"simulate": {"seeds": [0], "length": 2.0}})
    assert main(["sweep", str(path), "--out", str(out), "--serial", "--quiet"]) == 1
    assert "--force" in capsys.readouterr().err
    assert (out / "results.csv").read_text() == "keep me"


@pytest.mark.slow
def test_two_worker_local_sweep_matches_serial() -> None:
    """8 tiny simulated tasks on a 2-worker local Dask cluster give exactly the serial rows (deterministic seeds)."""
    spec = SweepSpec(
        name="t", simulate={"scene": "tunnel", "seeds": [0, 1, 2, 3], "length": 2.0}, grid={"use_rail": [True, False]},
        metrics=("error_x", "ate"),
    )
    dask_result = run_sweep(spec, n_workers=2, progress=False)
    assert dask_result.n_workers == 2 and len(dask_result.rows) == 8
    serial = run_sweep(spec, serial=True, progress=False)
    for a, b in zip(dask_result.rows, serial.rows):
        assert a["source"] == b["source"] and a["use_rail"] == b["use_rail"]
        # same seeds, same maths: equal up to floating-point reassociation (BLAS threads differ per process)
        assert a["ate"] == pytest.approx(b["ate"], rel=1e-6, abs=1e-9)
        assert a["error_x"] == pytest.approx(b["error_x"], rel=1e-6, abs=1e-9)
