"""The README's library-API example (notebooks/backend_api_example.py) runs, gives a better trajectory than dead reckoning,
round-trips its outputs, and the copy in README.md (once pasted there) is identical to the tested file."""

from __future__ import annotations

import ast
import re
import runpy
import tempfile
from pathlib import Path

import numpy as np
import pytest

from fgslam.metrics import ate

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "notebooks" / "backend_api_example.py"


def example_code() -> str:
    """The example without its module docstring: the part the README shows."""
    text = EXAMPLE.read_text(encoding="utf-8")
    first = ast.parse(text).body[0]
    assert isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant), "example must start with a docstring"
    lines = text.splitlines()
    return "\n".join(lines[first.end_lineno :]).strip() + "\n"


@pytest.fixture(scope="module")
def example_globals(tmp_path_factory: pytest.TempPathFactory) -> dict:
    saved = tempfile.tempdir
    tempfile.tempdir = str(tmp_path_factory.mktemp("api_example"))  # the example writes into tempfile.mkdtemp()
    try:
        return runpy.run_path(str(EXAMPLE), run_name="__main__")
    finally:
        tempfile.tempdir = saved


def test_example_beats_dead_reckoning(example_globals: dict) -> None:
    g = example_globals
    ref = g["reference"]
    fgslam_ate = ate(g["trajectory"], ref).translation.rmse
    dr_ate = ate(g["dead_reckoning"], ref).translation.rmse
    assert fgslam_ate < 0.5 * dr_ate, (fgslam_ate, dr_ate)
    assert fgslam_ate < 0.05


def test_example_outputs_round_trip(example_globals: dict) -> None:
    g = example_globals
    n = g["n"]
    np.testing.assert_allclose(g["trajectory"].poses_xyt, g["estimate"], atol=1e-9)
    graph = g["graph"]
    n_matches = len(range(5, n, 5))
    assert graph.n_poses == n
    assert graph.n_edges == (n - 1) + n_matches
    assert len(graph.rail_ids) == n - 1  # the rail priors survive the g2o export
    sigma = g["sigma_last"]
    assert np.all(np.isfinite(sigma)) and np.all(sigma > 0)
    assert (g["out"] / "trajectory.tum").is_file()


def test_readme_copy_is_the_tested_file() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    match = re.search(r"notebooks/backend_api_example\.py[^\n]*\n(?:[^\n]*\n)*?```python\n(.*?)```", readme, re.S)
    assert match is not None, "README.md lost its API example (the block after the line naming backend_api_example.py)"
    assert match.group(1) == example_code()
