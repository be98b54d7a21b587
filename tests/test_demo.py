"""`fgslam demo` (the README's main command) on a tiny configuration: every front-end row, the lake section, the
simulated labels, and no overwriting without --force."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fgslam.cli import main


@pytest.mark.slow
def test_demo_runs_every_frontend_and_the_lake(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--length", "4", "--lake-rotations", "20", "--quiet"]) == 0
    printed = capsys.readouterr().out
    for row in ("odometry", "csm-s2s", "ekf", "| csm |", "htmr-csm", "stmr-csm", "stmr-csm-doppler", "R-SLAM"):
        assert row in printed, row
    summary = json.loads((out / "summary.json").read_text())
    assert summary["simulated"]["seed"] == 0 and summary["lake"]["simulated"]["seed"] == 7
    names = [r["name"] for r in summary["runs"]]
    assert len(names) == len(set(names)) >= 10
    rows = {r["name"]: r for r in summary["runs"]}
    # the fused front-end beats the biased encoder it starts from (4 m, seed 0: measured 0.017 vs 0.036 m ATE; on 2 m
    # the self-calibrating matcher does not: 0.023 vs 0.018 m, too short a track for the encoder scale)
    assert rows["csm"]["ate"] < rows["odometry"]["ate"]
    assert all(np.isfinite(r["ate"]) and np.isfinite(r["error_x"]) for r in summary["runs"])
    assert (out / "table.md").read_text().count("|") > 50
    assert (out / "lake" / "rslam" / "trajectory.tum").is_file()
    # a second run into the same directory is refused, and nothing is overwritten
    before = (out / "summary.json").read_bytes()
    assert main(["demo", "--out", str(out), "--length", "2", "--lake-rotations", "0", "--quiet"]) == 1
    assert "--force" in capsys.readouterr().err
    assert (out / "summary.json").read_bytes() == before


def test_demo_rejects_negative_lake_rotations(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--out", str(tmp_path / "d"), "--lake-rotations", "-1", "--quiet"]) == 1
    assert "lake-rotations" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
