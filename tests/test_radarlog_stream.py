"""The streamed radar log (issue 16): :func:`open_radar_log` keeps the detections on disk and must give exactly the
scans, map chunks and detections.csv bytes of the whole-file :func:`read_radar_log`, and the same one-line error
for every bad file (a truncated detections.csv included), whatever the size of the blocks it reads."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

import fgslam.io.radarlog as radarlog
import frontends.sim.tunnel as tunnel
from fgslam.errors import FgslamWarning, InputError
from fgslam.io.radarlog import open_radar_log, read_radar_log, write_detection_blocks, write_detections_csv


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("stream") / "log"
    tunnel.write_tunnel_simulation(d, tunnel.simulate_tunnel(tunnel.default_config(4, length=6.0)))
    return d


def _with_extra_columns(src: Path, dst: Path) -> Path:
    """A copy of the log with a numeric and a text extra column (and no counts: the rows are the same)."""
    shutil.copytree(src, dst)
    lines = (dst / "detections.csv").read_text().splitlines()
    out = [lines[0] + ",w,label"] + [f"{row},{i * 0.25},{'a' if i % 3 else 'long text'}"
                                     for i, row in enumerate(lines[1:])]
    (dst / "detections.csv").write_text("\n".join(out) + "\n")
    return dst


@pytest.mark.parametrize("block_rows", [3, 64, 1 << 30])
@pytest.mark.parametrize("extra", [False, True])
def test_streamed_log_gives_the_scans_chunks_and_bytes_of_the_whole_log(log_dir, tmp_path, monkeypatch, block_rows,
                                                                       extra) -> None:
    d = _with_extra_columns(log_dir, tmp_path / "extra") if extra else log_dir
    whole = read_radar_log(d)
    monkeypatch.setattr(radarlog, "_READ_BLOCK_ROWS", block_rows)
    with open_radar_log(d) as log:
        assert (log.n_scans, log.n_detections, log.names) == (whole.n_scans, whole.n_detections, whole.names)
        assert whole.n_scans > 100 and len(log.block_rows) > (1 if block_rows < 100 else 0)
        np.testing.assert_array_equal(log.scan_starts, whole.scan_starts)
        np.testing.assert_array_equal(log.scan_stamps, whole.scan_stamps)
        np.testing.assert_array_equal(log.odometry.poses_xyt, whole.odometry.poses_xyt)
        np.testing.assert_array_equal(log.mount_xyt, whole.mount_xyt)
        n = 0
        for k, (got, want) in enumerate(zip(log.scan_detections(), whole.scan_detections(), strict=True)):
            for a, b in zip(got, want):
                np.testing.assert_array_equal(a, b, err_msg=f"scan {k}")
            n += len(got[0])
        assert n == whole.n_detections
        w = np.random.default_rng(0).uniform(0, 1, whole.n_detections)
        for chunk_scans in (1, 7, 10_000):
            got = list(log.detection_chunks(w, chunk_scans)())
            want = list(whole.detection_chunks(w, chunk_scans)())
            assert len(got) == len(want) == -(-whole.n_scans // chunk_scans)
            for g, e in zip(got, want):
                for a, b in zip(g, e):
                    np.testing.assert_array_equal(a, b)
        added = {"class": np.array(["true", "multipath"] * whole.n_detections, dtype=object)[: whole.n_detections],
                 "weight": w}
        names = (*whole.names, *added)
        one = write_detections_csv(tmp_path / "one.csv", {**whole.columns(), **added}).read_bytes()
        assert write_detection_blocks(tmp_path / "s.csv", names, log.column_blocks(added)).read_bytes() == one
        assert write_detection_blocks(tmp_path / "w.csv", names, whole.column_blocks(added)).read_bytes() == one
        if extra:
            assert one.splitlines()[0].endswith(b",w,label,class,weight")
            assert log.numeric_extra == {"w": True, "label": False}
        scratch = log.scratch
        assert scratch.is_file()
    assert not scratch.exists()  # closed: the scratch folder is gone


def _errors(d: Path, monkeypatch, block_rows: int):
    """The outcome of the whole-file reader read in one block (the one-pass reading) and of the streamed reader
    in blocks of ``block_rows``: the error line, or the detection count."""
    out = []
    for reader, rows in ((read_radar_log, 1 << 30), (open_radar_log, block_rows)):
        monkeypatch.setattr(radarlog, "_READ_BLOCK_ROWS", rows)
        try:
            log = reader(d)
        except InputError as exc:
            out.append(str(exc))
        else:
            out.append(log.n_detections)
            if hasattr(log, "close"):
                log.close()
    return out


@pytest.mark.parametrize("keep", [0, 1, 37, -1])
def test_streamed_reader_detects_a_truncated_file(log_dir, tmp_path, monkeypatch, keep) -> None:
    d = shutil.copytree(log_dir, tmp_path / "cut")
    lines = (d / "detections.csv").read_text().splitlines()
    (d / "detections.csv").write_text("\n".join(lines[: keep + 1 if keep >= 0 else len(lines) - 5]) + "\n")
    whole, streamed = _errors(d, monkeypatch, 4)
    assert whole == streamed
    assert "meta.yaml counts" in streamed and "file truncated or edited" in streamed
    # cut in the middle of a row: a row of the wrong width at the end
    text = (log_dir / "detections.csv").read_text()
    (d / "detections.csv").write_text(text[: len(text) // 2 + 3])
    whole, streamed = _errors(d, monkeypatch, 4)
    assert whole == streamed and ("fields, got" in streamed or "meta.yaml counts" in streamed)


def test_no_scratch_is_left_after_an_error(log_dir, tmp_path, monkeypatch) -> None:
    d = shutil.copytree(log_dir, tmp_path / "bad")
    lines = (d / "detections.csv").read_text().splitlines()
    lines[-1] = lines[-1].replace(lines[-1].split(",")[2], "-1.0", 1)
    (d / "detections.csv").write_text("\n".join(lines) + "\n")
    made = []
    real = radarlog.tempfile.mkdtemp
    monkeypatch.setattr(radarlog.tempfile, "mkdtemp", lambda **kw: made.append(real(dir=tmp_path, **kw)) or made[-1])
    with pytest.raises(InputError, match="'range' must be finite and positive"):
        open_radar_log(d)
    assert len(made) == 1 and not Path(made[0]).exists()


@pytest.mark.filterwarnings("ignore::fgslam.errors.FgslamWarning")
@pytest.mark.parametrize("seed", range(30))
def test_streamed_and_whole_readers_agree_on_corrupted_files(log_dir, tmp_path, monkeypatch, seed) -> None:
    """Seeded corruptions of detections.csv and odometry.tum (a cell replaced, a row dropped, duplicated or moved,
    the file cut): both readers give the same error line, or both read the same number of detections."""
    rng = np.random.default_rng(seed)
    d = shutil.copytree(log_dir, tmp_path / "c")
    name = "odometry.tum" if seed % 8 == 7 else "detections.csv"
    lines = (d / name).read_text().splitlines()
    i = int(rng.integers(1, len(lines)))
    kind = seed % 5
    if kind == 0:  # one cell replaced by something odd
        cells = lines[i].split(",") if name == "detections.csv" else lines[i].split()
        j = int(rng.integers(len(cells)))
        cells[j] = str(rng.choice(["x", "nan", "inf", "-3", "1e30", "", "0.5", "99999"]))
        lines[i] = ("," if name == "detections.csv" else " ").join(cells)
    elif kind == 1:
        del lines[i]
    elif kind == 2:
        lines.insert(i, lines[int(rng.integers(1, len(lines)))])
    elif kind == 3:
        lines.insert(int(rng.integers(1, len(lines))), lines.pop(i))
    else:
        lines = lines[:i]
    (d / name).write_text("\n".join(lines) + "\n")
    if seed % 3 == 0:  # without counts: the row checks alone
        meta = (d / "meta.yaml").read_text()
        (d / "meta.yaml").write_text(meta[: meta.index("counts:")])
    whole, streamed = _errors(d, monkeypatch, int(rng.integers(2, 40)))
    assert whole == streamed


def test_streamed_reader_warns_like_the_whole_reader_without_counts(log_dir, tmp_path) -> None:
    d = shutil.copytree(log_dir, tmp_path / "old")
    meta = (d / "meta.yaml").read_text()
    (d / "meta.yaml").write_text(meta[: meta.index("counts:")])
    with pytest.warns(FgslamWarning, match="no 'counts' block"):
        with open_radar_log(d) as log:
            assert log.n_detections == read_radar_log(log_dir).n_detections
