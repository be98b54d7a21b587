"""Bounded-memory simulator and log I/O (issue 16): the block-wise code gives exactly the numbers and bytes of the
one-pass code it replaced.

Two references: (1) the same simulator with one block holding every scan and every scatterer (the near-scatterer
selection then keeps all of them) against many small blocks; (2) the simulator of commit 197c9c7 (before the
block-wise rewrite, loaded from git), when the repository history is available."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import fgslam.io.radarlog as radarlog
import frontends.sim.tunnel as tunnel
from fgslam.errors import InputError
from fgslam.io.radarlog import read_radar_log, write_detections_csv, write_radar_log

ROOT = Path(__file__).resolve().parents[1]
REFERENCE_COMMIT = "197c9c7"  # main before the block-wise simulator


def _arrays(sim) -> dict[str, np.ndarray]:
    log = sim.log
    return {"scan": log.scan, "t": log.t, "range": log.range, "azimuth": log.azimuth, "rcs": log.rcs,
            "doppler": log.doppler, "gt": log.groundtruth.poses_xyt, "odo": log.odometry.poses_xyt,
            "klass": np.asarray(sim.labels.klass, dtype=str), "scatterer": sim.labels.scatterer,
            "bounces": sim.labels.bounces}


def _assert_same(a, b) -> None:
    x, y = _arrays(a), _arrays(b)
    for name in x:
        np.testing.assert_array_equal(x[name], y[name], err_msg=name)


CASES = [("default", 0, "straight", 60.0), ("curved", 6001, "straight", 90.0), ("parking", 3002, "shuttle", 60.0),
         ("harsh", 4003, "straight", 60.0), ("stopgo", 5004, "shuttle", 50.0)]


@pytest.mark.parametrize("family,seed,variant,length", CASES)
def test_blocks_do_not_change_the_simulation(monkeypatch, family, seed, variant, length) -> None:
    cfg = tunnel.family_config(family, seed, variant, length)
    monkeypatch.setattr(tunnel, "_BLOCK_ENTRIES", 1 << 30)  # one block: every (scan, scatterer) pair at once
    whole = tunnel.simulate_tunnel(cfg)
    monkeypatch.setattr(tunnel, "_BLOCK_ENTRIES", 2000)  # ~20 scans per block: the near selection is active
    blocks = tunnel.simulate_tunnel(cfg)
    assert whole.log.n_detections > 500
    _assert_same(whole, blocks)


def test_near_selection_drops_far_scatterers() -> None:
    """The reason for the blocks: a block of scans is evaluated against the scatterers within range only."""
    sim = tunnel.simulate_tunnel(tunnel.default_config(0, length=400.0))
    sensor = sim.log.groundtruth.poses_xyt[:50, :2]
    d = tunnel._box_distance(sim.scene.points_xy, sensor.min(axis=0), sensor.max(axis=0))
    near = d <= 70.0 + sim.scene.radius + 1.0
    assert near.sum() < 0.4 * len(near)
    seen = np.unique(sim.labels.scatterer[(sim.log.scan < 50) & (sim.labels.klass == "true")])
    assert np.all(near[seen])  # every scatterer detected in those scans is among the near ones


def _reference_module():
    try:
        text = subprocess.run(["git", "-C", str(ROOT), "show", f"{REFERENCE_COMMIT}:frontends/sim/tunnel.py"],
                              capture_output=True, text=True, check=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        pytest.skip(f"git history with commit {REFERENCE_COMMIT} not available (not a git checkout?)")
    spec = importlib.util.spec_from_loader("_tunnel_reference", loader=None)
    module = importlib.util.module_from_spec(spec)
    sys.modules["_tunnel_reference"] = module  # dataclasses look their module up by name
    try:
        exec(compile(text, f"{REFERENCE_COMMIT}:frontends/sim/tunnel.py", "exec"), module.__dict__)
    finally:
        del sys.modules["_tunnel_reference"]
    return module


@pytest.mark.parametrize("family,seed,variant,length", [("default", 0, "straight", 40.0),
                                                        ("harsh", 4001, "shuttle", 40.0),
                                                        ("curved", 6002, "straight", 60.0)])
def test_same_log_as_the_one_pass_simulator(monkeypatch, family, seed, variant, length) -> None:
    ref = _reference_module()
    expected = ref.simulate_tunnel(ref.family_config(family, seed, variant, length))
    monkeypatch.setattr(tunnel, "_BLOCK_ENTRIES", 3000)
    got = tunnel.simulate_tunnel(tunnel.family_config(family, seed, variant, length))
    _assert_same(expected, got)


def test_written_files_are_the_bytes_of_one_pass(tmp_path, monkeypatch) -> None:
    sim = tunnel.simulate_tunnel(tunnel.default_config(3, length=20.0))
    monkeypatch.setattr(radarlog, "_WRITE_BLOCK_ROWS", 1 << 30)
    tunnel.write_tunnel_simulation(tmp_path / "one", sim)
    monkeypatch.setattr(radarlog, "_WRITE_BLOCK_ROWS", 97)
    tunnel.write_tunnel_simulation(tmp_path / "blocks", sim)
    for name in ("detections.csv", "labels.csv", "meta.yaml"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "blocks" / name).read_bytes(), name
    lines = (tmp_path / "blocks" / "labels.csv").read_text().splitlines()
    assert lines[0] == "class,scatterer,bounces" and len(lines) == sim.log.n_detections + 1
    labels = tunnel.read_labels(tmp_path / "blocks" / "labels.csv")
    np.testing.assert_array_equal(labels.scatterer, sim.labels.scatterer)
    monkeypatch.setattr(radarlog, "_READ_BLOCK_ROWS", 1 << 30)
    whole = read_radar_log(tmp_path / "blocks")
    monkeypatch.setattr(radarlog, "_READ_BLOCK_ROWS", 50)
    back = read_radar_log(tmp_path / "blocks")
    for name in ("scan", "t", "range", "azimuth", "rcs", "doppler"):
        np.testing.assert_array_equal(getattr(back, name), getattr(whole, name), err_msg=name)
        np.testing.assert_allclose(getattr(back, name), getattr(sim.log, name), atol=5.1e-5, err_msg=name)  # %.4f
    assert back.scan.dtype == np.int64 and back.n_scans == sim.log.n_scans


def _csv_log(tmp_path: Path, rows: list[str], extra_header: str = "") -> Path:
    sim = tunnel.simulate_tunnel(tunnel.default_config(1, length=4.0))
    d = tmp_path / "log"
    write_radar_log(d, sim.log)
    header = "scan,t,range,azimuth,rcs,doppler" + extra_header
    (d / "detections.csv").write_text("\n".join([header, *rows]) + "\n", encoding="utf-8")
    meta = (d / "meta.yaml").read_text().split("counts:")[0]  # no counts: the rows below are not the simulation's
    (d / "meta.yaml").write_text(meta)
    return d


GOOD = "0,0.0,5.0,0.1,1.0,0.0"


@pytest.mark.filterwarnings("ignore::fgslam.errors.FgslamWarning")
@pytest.mark.parametrize("rows,line,pattern", [
    # a width error in a later block is reported before a non-numeric cell in an earlier one (as in one pass)
    ([GOOD] * 3 + ["0,x,5.0,0.1,1.0,0.0"] + [GOOD] * 8 + ["0,0.0,5.0"], 14, "expected 6 fields, got 3"),
    # the first column in header order wins, whatever its row
    ([GOOD] * 9 + ["0,0.0,y,0.1,1.0,0.0", "0,z,5.0,0.1,1.0,0.0"], 12, "field 't' is not numeric"),
    # a non-numeric scan in a later block beats a non-integer scan in an earlier one
    (["0.5,0.0,5.0,0.1,1.0,0.0"] + [GOOD] * 6 + ["q,0.0,5.0,0.1,1.0,0.0"], 9, "field 'scan' is not numeric"),
    ([GOOD] * 5 + ["0.5,0.0,5.0,0.1,1.0,0.0"], 7, "not an integer below 2"),
    # blank rows are dropped before rows are numbered (the one-pass reader's numbering, kept)
    ([GOOD] * 7 + ["", GOOD, "0,0.0,-5.0,0.1,1.0,0.0"], None, "'range' must be finite and positive"),
])
def test_block_reader_reports_the_first_error_of_a_one_pass_read(tmp_path, monkeypatch, rows, line, pattern) -> None:
    d = _csv_log(tmp_path, rows)
    monkeypatch.setattr(radarlog, "_READ_BLOCK_ROWS", 1 << 30)
    with pytest.raises(InputError, match=pattern) as one:
        read_radar_log(d)
    monkeypatch.setattr(radarlog, "_READ_BLOCK_ROWS", 4)
    with pytest.raises(InputError, match=pattern) as exc:
        read_radar_log(d)
    assert str(exc.value) == str(one.value)
    if line is not None:
        assert exc.value.line == line


@pytest.mark.filterwarnings("ignore::fgslam.errors.FgslamWarning")
def test_block_reader_non_utf8_and_malformed_csv(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(radarlog, "_READ_BLOCK_ROWS", 4)
    d = _csv_log(tmp_path, [GOOD] * 10)
    raw = (d / "detections.csv").read_bytes()
    huge = b"0," + b"1" * 200_000 + b",5.0,0.1,1.0,0.0\n"  # a field beyond the csv module's limit: malformed
    # a malformed row early and a bad byte late: the bad byte is reported (the file is text first)
    lines = raw.splitlines(keepends=True)
    (d / "detections.csv").write_bytes(b"".join(lines[:2] + [huge] + lines[2:]) + b"0,0.0,5.0,\xff,1.0,0.0\n")
    with pytest.raises(InputError, match=":13: column 11: byte 0xff is not UTF-8 text"):
        read_radar_log(d)
    (d / "detections.csv").write_bytes(b"".join(lines[:2] + [huge] + lines[2:]))
    with pytest.raises(InputError, match=":3: malformed CSV"):
        read_radar_log(d)


@pytest.mark.filterwarnings("ignore::fgslam.errors.FgslamWarning")
def test_block_reader_extra_columns_numeric_and_text(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(radarlog, "_READ_BLOCK_ROWS", 3)
    rows = [f"0,0.0,{5 + i},0.1,1.0,0.0,{i * 0.5},{'a' if i < 6 else 'long text'}" for i in range(8)]
    log = read_radar_log(_csv_log(tmp_path, rows, ",w,label"))
    np.testing.assert_array_equal(log.extra["w"], np.arange(8) * 0.5)
    assert log.extra["label"].tolist() == ["a"] * 6 + ["long text"] * 2
    np.testing.assert_array_equal(log.range, 5.0 + np.arange(8))


def test_write_detections_csv_blocks_same_bytes(tmp_path, monkeypatch) -> None:
    rng = np.random.default_rng(0)
    cols = {"scan": np.repeat(np.arange(30), 3), "t": np.repeat(np.arange(30) / 17, 3),
            "range": rng.uniform(1, 60, 90), "azimuth": rng.uniform(-1, 1, 90), "rcs": rng.normal(0, 5, 90),
            "doppler": rng.normal(0, 1, 90), "class": np.array(["true", "multipath", "clutter"] * 30, dtype=object),
            "weight": rng.uniform(0, 1, 90), "id": np.arange(90)}
    monkeypatch.setattr(radarlog, "_WRITE_BLOCK_ROWS", 1 << 30)
    one = write_detections_csv(tmp_path / "one.csv", cols).read_bytes()
    monkeypatch.setattr(radarlog, "_WRITE_BLOCK_ROWS", 7)
    assert write_detections_csv(tmp_path / "b.csv", cols).read_bytes() == one
    assert one.count(b"\n") == 91 and one.endswith(b"\n")
    assert write_detections_csv(tmp_path / "e.csv", {k: v[:0] for k, v in cols.items()}).read_bytes() == \
        one.split(b"\n")[0] + b"\n"
