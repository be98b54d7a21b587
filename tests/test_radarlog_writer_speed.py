"""detections.csv writer (fgslam/io/radarlog.py): the per-row %-formatting writes the same bytes as the former
per-column ``np.char.mod`` code (reference below), for the required columns, extra numeric / boolean / text
columns, NaN and inf, float32 input and block boundaries."""

from __future__ import annotations

import numpy as np

import fgslam.io.radarlog as radarlog
from fgslam.io.radarlog import write_detections_csv


def _reference(columns: dict) -> str:
    names = list(columns)
    fmts, arrays = [], []
    for name in names:
        a = np.asarray(columns[name]).reshape(-1)
        fmts.append(radarlog._FORMATS.get(name, "%.10g" if a.dtype.kind in "fiub" else "%s"))
        arrays.append(a)
    out = ",".join(names) + "\n"
    if names and len(arrays[0]):
        parts = [np.char.mod(f, radarlog._as_written(f, name, a)) for f, name, a in zip(fmts, names, arrays)]
        lines = parts[0]
        for p in parts[1:]:
            lines = np.char.add(np.char.add(lines, ","), p)
        out += "\n".join(lines.tolist()) + "\n"
    return out


def _columns(rng, n: int) -> dict:
    rng_ = rng.uniform(0.0, 80.0, n)
    rng_[: min(n, 3)] = [np.nan, np.inf, -0.0][: min(n, 3)]
    return {
        "scan": np.sort(rng.integers(0, 50, n)), "t": rng.uniform(0, 1e4, n), "range": rng_,
        "azimuth": rng.uniform(-1.1, 1.1, n).astype(np.float32), "rcs": rng.normal(0, 10, n),
        "doppler": rng.normal(0, 1, n), "class": rng.choice(["true", "multipath", "clutter"], n),
        "weight": rng.integers(0, 2, n), "flag": rng.random(n) < 0.5, "snr": rng.lognormal(0, 3, n),
    }


def test_same_bytes_as_char_mod_code(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    monkeypatch.setattr(radarlog, "_WRITE_BLOCK_ROWS", 7)  # several blocks and a partial last one
    for n in (0, 1, 6, 7, 8, 50):
        cols = _columns(rng, n)
        got = write_detections_csv(tmp_path / f"d{n}.csv", cols).read_text(encoding="utf-8")
        assert got == _reference(cols)
    assert write_detections_csv(tmp_path / "none.csv", {}).read_text(encoding="utf-8") == _reference({})
