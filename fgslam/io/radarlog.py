"""Reader and writer of the radar detection log ``fgslam-radar-log/1`` (fgslam/docs/formats.md), GTSAM-free.

A log is a directory with ``meta.yaml``, ``detections.csv`` and optionally ``odometry.tum`` / ``groundtruth.tum``.

Conventions fixed here (a demanding user needs them written down):

* Scans are numbered ``0 .. n_scans-1``. ``odometry.tum`` and ``groundtruth.tum``, when present, hold **one pose
  per scan** (row ``k`` is scan ``k``), so they also give ``n_scans`` and the time of every scan, including scans
  with no detections. Both files must then have the same length.
* A **scan index gap** (a scan number missing from ``detections.csv``, including a first scan that is not 0) is
  allowed only when one of those per-scan trajectories is present: it is what tells the reader the scan existed and
  when. Without any trajectory a gap is an error (the time of the missing scan would be unknown).
* The time of scan ``k`` is the stamp of pose ``k`` of the odometry (else the ground truth); without either it is
  the earliest ``t`` of the scan's rows. Every row's ``t`` must lie within one scan period (``1 / rate_hz``) of its
  scan's time, and ``t`` never decreases from row to row.
* ``scan`` never decreases; ``range`` is finite and positive; every cell of the required columns is numeric.
  Extra columns are kept (numeric ones as float arrays, others as strings).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import yaml

from fgslam.errors import InputError
from fgslam.io.safe import as_finite, check_counts, get_number, load_yaml_file, read_text
from fgslam.io.tum import read_tum_trajectory_file, write_tum_trajectory_file
from fgslam.types import Rail, Trajectory

__all__ = [
    "RADAR_LOG_FORMAT",
    "REQUIRED_COLUMNS",
    "RadarLog",
    "ScanView",
    "read_radar_log",
    "write_radar_log",
    "default_sensor_meta",
    "write_detections_csv",
]

RADAR_LOG_FORMAT = "fgslam-radar-log/1"
REQUIRED_COLUMNS: tuple[str, ...] = ("scan", "t", "range", "azimuth", "rcs", "doppler")
_FLOAT_COLUMNS = REQUIRED_COLUMNS[1:]
_TIME_SLACK = 1e-6
# |scan| must be an exactly representable integer (int64 and float agree); larger values are refused, not wrapped
_MAX_SCAN = 2**53
# a detection further beyond the edge of the field of view than the larger of this and AZIMUTH_MARGIN_SIGMAS times the
# sensor's own azimuth sigma at that edge is refused (ARS408: 60 deg + 4 x 5 deg = 80 deg)
AZIMUTH_MARGIN_DEG = 10.0
AZIMUTH_MARGIN_SIGMAS = 4.0
# meta.yaml keys the reader fills itself (never copied into meta_extra, rewritten by every writer)
_OWN_KEYS = ("format", "sensor", "rail", "counts")


def default_sensor_meta() -> dict:
    """The ``sensor:`` block of an ARS408-21 short-range radar looking to the left of the robot (fgslam/docs/formats.md)."""
    return {
        "model": "ARS408-21",
        "mount": {"x": 0.0, "y": 0.0, "yaw": float(np.pi / 2)},
        "rate_hz": 17.0,
        "range_sigma": 0.10,
        "azimuth_sigma_deg": [[0.0, 0.1], [45.0, 1.0], [60.0, 5.0]],
        "fov_deg": 120.0,
        "max_range": 70.0,
        "range_limits_deg": [[45.0, 70.0], [60.0, 20.0]],
    }


@dataclass(frozen=True)
class ScanView:
    """One scan of a log: its index, time, and the half-open row range ``[start, stop)`` of its detections."""

    index: int
    stamp: float
    start: int
    stop: int

    @property
    def rows(self) -> slice:
        return slice(self.start, self.stop)

    def __len__(self) -> int:
        return self.stop - self.start


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class RadarLog:
    """A radar detection log in memory.

    Detection columns are arrays of equal length ``(M,)``: ``scan`` (int64, non-decreasing), ``t`` (s), ``range`` (m),
    ``azimuth`` (rad, sensor frame, CCW positive), ``rcs`` (dBsm), ``doppler`` (m/s, negative = approaching).
    ``extra`` holds any further columns by name. ``sensor`` is the meta.yaml ``sensor:`` block (a plain dict;
    ``frontends.sensor.RadarSensorModel.from_meta`` turns it into a noise model), ``mount_xyt (3,)`` the sensor pose
    in the robot frame, ``rail`` the optional straight track, ``odometry`` / ``groundtruth`` optional per-scan
    trajectories, ``meta_extra`` every other meta.yaml key (e.g. ``simulated: {seed: ...}``).
    ``n_scans`` and ``scan_stamps (n_scans,)`` follow the rules in this module's docstring.
    """

    scan: np.ndarray
    t: np.ndarray
    range: np.ndarray
    azimuth: np.ndarray
    rcs: np.ndarray
    doppler: np.ndarray
    sensor: dict = field(default_factory=default_sensor_meta)
    rail: Rail | None = None
    odometry: Trajectory | None = None
    groundtruth: Trajectory | None = None
    extra: dict = field(default_factory=dict)
    meta_extra: dict = field(default_factory=dict)
    source: str | None = None
    # derived in __post_init__
    n_scans: int = field(init=False)
    scan_stamps: np.ndarray = field(init=False)
    scan_starts: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        src = self.source or "radar log"
        cols = {
            "scan": np.asarray(self.scan).reshape(-1),
            **{name: np.asarray(getattr(self, name), dtype=float).reshape(-1) for name in _FLOAT_COLUMNS},
        }
        m = len(cols["scan"])
        for name, arr in cols.items():
            if len(arr) != m:
                raise InputError(f"column {name!r} has {len(arr)} values, 'scan' has {m}", path=src)
        scan = cols["scan"]
        if m and scan.dtype.kind == "f":
            if not np.all(np.isfinite(scan)) or np.any(scan != np.round(scan)):
                row = int(np.argmax(~np.isfinite(scan) | (scan != np.round(scan))))
                raise InputError(f"row {row}: field 'scan' is not an integer ({scan[row]!r})", path=src)
        scan = scan.astype(np.int64)
        cols["scan"] = scan
        extra = {}
        for name, arr in self.extra.items():
            if name in cols:
                raise InputError(f"extra column {name!r} duplicates a required column", path=src)
            a = np.asarray(arr).reshape(-1)
            if len(a) != m:
                raise InputError(f"column {name!r} has {len(a)} values, 'scan' has {m}", path=src)
            extra[str(name)] = _frozen(a)
        _check_columns(cols, src, row_offset=0)
        if not isinstance(self.sensor, dict):
            raise InputError(f"sensor must be a mapping, got {type(self.sensor).__name__}", path=src)
        rate = self.sensor.get("rate_hz", 17.0)
        if isinstance(rate, bool) or not isinstance(rate, (int, float, np.number)) or not (np.isfinite(rate) and rate > 0):
            raise InputError(f"sensor.rate_hz must be positive, got {rate!r}", path=src)
        n_scans, stamps = _scan_times(cols, self.odometry, self.groundtruth, rate, src)
        starts = np.searchsorted(scan, np.arange(n_scans + 1), side="left").astype(np.int64)
        for name, arr in cols.items():
            object.__setattr__(self, name, _frozen(arr))
        object.__setattr__(self, "extra", extra)
        object.__setattr__(self, "sensor", dict(self.sensor))
        object.__setattr__(self, "meta_extra", dict(self.meta_extra))
        object.__setattr__(self, "n_scans", int(n_scans))
        object.__setattr__(self, "scan_stamps", _frozen(stamps))
        object.__setattr__(self, "scan_starts", _frozen(starts))

    # ------------------------------------------------------------------ access
    @property
    def n_detections(self) -> int:
        return len(self.scan)

    @property
    def rate_hz(self) -> float:
        return float(self.sensor.get("rate_hz", 17.0))

    @property
    def mount_xyt(self) -> np.ndarray:
        """Sensor pose in the robot frame ``(3,)``: ``[x, y, yaw]``."""
        mount = self.sensor.get("mount") or {}
        if not isinstance(mount, dict):
            raise InputError(f"sensor.mount must be a mapping {{x, y, yaw}}, got {mount!r}", path=self.source)
        return np.array([get_number(mount, k, "sensor.mount", self.source, default=0.0) for k in ("x", "y", "yaw")])

    def scan_rows(self, k: int) -> slice:
        """Row range of scan ``k`` (empty slice for a scan without detections)."""
        if not 0 <= k < self.n_scans:
            raise IndexError(f"scan {k} out of range 0..{self.n_scans - 1}")
        return slice(int(self.scan_starts[k]), int(self.scan_starts[k + 1]))

    def scans(self) -> Iterator[ScanView]:
        """Every scan ``0 .. n_scans-1`` in order, empty ones included."""
        for k in range(self.n_scans):
            yield ScanView(k, float(self.scan_stamps[k]), int(self.scan_starts[k]), int(self.scan_starts[k + 1]))

    def scan_sizes(self) -> np.ndarray:
        """Number of detections per scan ``(n_scans,)``."""
        return np.diff(self.scan_starts)

    def points_sensor_xy(self, rows: slice = slice(None)) -> np.ndarray:
        """The detections (all, or the rows ``rows``) as Cartesian points in the sensor frame ``(M,2)``."""
        r, a = self.range[rows], self.azimuth[rows]
        return np.column_stack([r * np.cos(a), r * np.sin(a)])

    def detection_chunks(self, weights: np.ndarray, scans_per_chunk: int = 4096):
        """``chunks()`` for :func:`fgslam.slam.tunnel.detection_map_images`: a new iterator over blocks of
        ``scans_per_chunk`` scans, each ``(scan (m,), points_sensor_xy (m,2), weights (m,))`` of its rows."""
        w = np.asarray(weights, dtype=float).reshape(-1)
        if w.shape != (self.n_detections,):
            raise InputError(f"weights must have {self.n_detections} entries, got {w.shape}", path=self.source)

        def chunks():
            for k0 in range(0, self.n_scans, scans_per_chunk):
                rows = slice(int(self.scan_starts[k0]), int(self.scan_starts[min(k0 + scans_per_chunk, self.n_scans)]))
                yield self.scan[rows], self.points_sensor_xy(rows), w[rows]

        return chunks

    def points_robot_xy(self) -> np.ndarray:
        """All detections in the robot frame ``(M,2)`` (through the sensor mount)."""
        mx, my, myaw = self.mount_xyt
        p = self.points_sensor_xy()
        c, s = np.cos(myaw), np.sin(myaw)
        return np.column_stack([mx + c * p[:, 0] - s * p[:, 1], my + s * p[:, 0] + c * p[:, 1]])

    def columns(self) -> dict[str, np.ndarray]:
        """Required and extra columns by name, in file order."""
        out = {name: getattr(self, name) for name in REQUIRED_COLUMNS}
        out.update(self.extra)
        return out


# ---------------------------------------------------------------------- validation
def _check_columns(cols: dict, src: object, row_offset: int) -> None:
    """Row-level checks. ``row_offset`` converts a 0-based row index to the file line reported (2 for a CSV)."""
    def where(i: int) -> dict:
        return {"path": src, "line": i + row_offset} if row_offset else {"path": src}

    def label(i: int) -> str:
        return "" if row_offset else f"row {i}: "

    scan, t, rng = cols["scan"], cols["t"], cols["range"]
    if len(scan) == 0:
        return
    if scan[0] < 0:
        raise InputError(f"{label(0)}field 'scan' is negative ({scan[0]})", **where(0))
    if np.any(np.abs(scan) >= _MAX_SCAN):
        i = int(np.argmax(np.abs(scan) >= _MAX_SCAN))
        raise InputError(f"{label(i)}field 'scan' = {scan[i]} is too large (at most 2^53)", **where(i))
    bad = ~np.isfinite(rng) | (rng <= 0)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise InputError(f"{label(i)}field 'range' must be finite and positive, got {rng[i]!r}", **where(i))
    for name in ("t", "azimuth", "rcs", "doppler"):
        # NaN Doppler means "not measured" (the multipath driver then runs with Doppler disabled); inf is an error
        bad = np.isinf(cols[name]) if name == "doppler" else ~np.isfinite(cols[name])
        if np.any(bad):
            i = int(np.argmax(bad))
            raise InputError(f"{label(i)}field {name!r} is not finite ({cols[name][i]!r})", **where(i))
    d = np.diff(scan)
    if np.any(d < 0):
        i = int(np.argmax(d < 0)) + 1
        raise InputError(f"{label(i)}field 'scan' decreases ({scan[i - 1]} -> {scan[i]})", **where(i))
    dt = np.diff(t)
    if np.any(dt < 0):
        i = int(np.argmax(dt < 0)) + 1
        raise InputError(f"{label(i)}field 't' is out of order ({t[i - 1]!r} -> {t[i]!r})", **where(i))


def _scan_times(cols: dict, odometry, groundtruth, rate_hz: float, src: object) -> tuple[int, np.ndarray]:
    scan, t = cols["scan"], cols["t"]
    per_scan = odometry if odometry is not None else groundtruth
    if odometry is not None and groundtruth is not None and len(odometry) != len(groundtruth):
        raise InputError(
            f"odometry has {len(odometry)} poses but groundtruth has {len(groundtruth)}; both must hold one pose per scan",
            path=src,
        )
    present = np.unique(scan)
    if per_scan is not None:
        n = len(per_scan)
        if len(scan) and scan[-1] >= n:
            i = int(np.argmax(scan >= n))
            raise InputError(
                f"row {i}: scan {scan[i]} has no pose in the per-scan trajectory ({n} poses)", path=src
            )
        stamps = np.asarray(per_scan.stamps, dtype=float)
    else:
        n = int(scan[-1]) + 1 if len(scan) else 0
        if len(present) != n:
            # the first k with present[k] != k (never materialises 0..n, which may be huge)
            mismatch = present != np.arange(len(present))
            missing = int(np.argmax(mismatch)) if mismatch.any() else len(present)
            i = int(np.searchsorted(scan, missing))
            raise InputError(
                f"row {i}: scan index gap (scan {missing} has no detections and there is no odometry.tum or "
                f"groundtruth.tum giving its time)",
                path=src,
            )
        first = np.searchsorted(scan, present, side="left")
        stamps = t[first].astype(float) if n else np.zeros(0)
        if n > 1 and np.any(np.diff(stamps) <= 0):
            k = int(np.argmax(np.diff(stamps) <= 0)) + 1
            raise InputError(f"scan {k} does not start after scan {k - 1} (t {stamps[k]!r})", path=src)
    if len(scan):
        off = np.abs(t - stamps[scan])
        tol = 1.0 / rate_hz + _TIME_SLACK
        if np.any(off > tol):
            i = int(np.argmax(off > tol))
            raise InputError(
                f"row {i}: field 't' = {t[i]!r} is {off[i]:.3f} s away from the time of scan {scan[i]} "
                f"({stamps[scan[i]]!r}); more than one scan period",
                path=src,
            )
    return n, stamps


# ---------------------------------------------------------------------- reading
def _read_meta(directory: Path) -> dict:
    meta_path = directory / "meta.yaml"
    if not meta_path.is_file():
        raise InputError("log directory has no meta.yaml", path=directory)
    meta = load_yaml_file(meta_path)
    if not isinstance(meta, dict):
        raise InputError("meta.yaml must be a mapping", path=meta_path)
    fmt = meta.get("format")
    if fmt != RADAR_LOG_FORMAT:
        raise InputError(f"field 'format' is {fmt!r}, expected {RADAR_LOG_FORMAT!r}", path=meta_path)
    sensor = meta.get("sensor", {})
    if not isinstance(sensor, dict):
        raise InputError("field 'sensor' must be a mapping", path=meta_path)
    _check_sensor(sensor, meta_path)
    return meta


def _check_sensor(sensor: dict, source: object) -> None:
    """Types and ranges of the known ``sensor:`` keys (others are kept as they are)."""
    if "model" in sensor and not isinstance(sensor["model"], (str, type(None))):
        raise InputError(f"field 'sensor.model' must be a string, got {sensor['model']!r}", path=source)
    if "mount" in sensor and sensor["mount"] is not None:
        mount = sensor["mount"]
        if not isinstance(mount, dict):
            raise InputError(f"field 'sensor.mount' must be a mapping {{x, y, yaw}}, got {mount!r}", path=source)
        unknown = set(mount) - {"x", "y", "yaw"}
        if unknown:
            raise InputError(f"unknown sensor.mount keys {sorted(unknown)} (allowed: ['x', 'y', 'yaw'])", path=source)
        for k in ("x", "y", "yaw"):
            get_number(mount, k, "sensor.mount", source, default=0.0)
    for key in ("rate_hz", "range_sigma", "max_range"):
        if key in sensor:
            get_number(sensor, key, "sensor", source, default=1.0, positive=True, finite=key != "max_range")
    if "fov_deg" in sensor:
        fov = get_number(sensor, "fov_deg", "sensor", source, default=120.0, positive=True)
        if fov > 360.0:
            raise InputError(f"field 'sensor.fov_deg' must be at most 360, got {fov!r}", path=source)
    for key, what in (("azimuth_sigma_deg", "sigma"), ("range_limits_deg", "range")):
        if key not in sensor or sensor[key] is None:
            continue
        table = sensor[key]
        if not isinstance(table, list) or not table:
            raise InputError(f"field 'sensor.{key}' must be a non-empty list of [deg, {what}] pairs", path=source)
        for i, pair in enumerate(table):
            if (not isinstance(pair, list) or len(pair) != 2
                    or any(as_finite(v) is None for v in pair)):
                raise InputError(f"field 'sensor.{key}[{i}]' must be a pair [deg, {what}] of finite numbers, got {pair!r}",
                                 path=source)
            if pair[0] < 0 or pair[1] <= 0:
                raise InputError(f"field 'sensor.{key}[{i}]' needs deg >= 0 and {what} > 0, got {pair!r}", path=source)


def _check_counts(meta: dict, log: "RadarLog", meta_path: Path) -> None:
    """meta.yaml's ``counts`` against what was read (:func:`fgslam.io.safe.check_counts`)."""
    check_counts(meta, {"scans": log.n_scans, "detections": log.n_detections}, meta_path, log.source,
                 "a truncated detections.csv")


def azimuth_limit_deg(sensor: dict) -> float:
    """Largest ``|azimuth|`` (deg) a sensor with this ``sensor:`` block can report: the field-of-view edge plus
    the larger of :data:`AZIMUTH_MARGIN_DEG` and :data:`AZIMUTH_MARGIN_SIGMAS` times its azimuth sigma there (noise
    pushes true edge returns outward; anything further out is an impossible value, e.g. degrees written as radians)."""
    half = float(sensor.get("fov_deg", 120.0)) / 2.0
    table = np.asarray(sensor.get("azimuth_sigma_deg") or [[0.0, 0.0]], dtype=float).reshape(-1, 2)
    edge_sigma = float(np.interp(half, table[:, 0], table[:, 1]))
    return min(half + max(AZIMUTH_MARGIN_DEG, AZIMUTH_MARGIN_SIGMAS * edge_sigma), 180.0)


def _check_azimuths(azimuth: np.ndarray, sensor: dict, path: Path) -> None:
    limit = azimuth_limit_deg(sensor)
    bad = np.abs(azimuth) > math.radians(limit)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise InputError(
            f"field 'azimuth' = {float(azimuth[i])!r} rad is beyond the field of view (fov_deg {sensor.get('fov_deg')}: "
            f"no sensor reading past {limit:g} deg)", path=path, line=i + 2)


# rows parsed per block by the reader: memory grows with the numbers of a log (8 bytes per value), not its text
_READ_BLOCK_ROWS = 16384


def _csv_row_blocks(path: Path, block_rows: int) -> Iterator[list[list[str]]]:
    """The rows of a UTF-8 CSV file (header included) in blocks of ``block_rows``, never the whole file at once;
    the same one-line errors as :func:`fgslam.io.safe.csv_rows` (non-UTF-8 bytes first, then malformed CSV)."""
    try:
        fh = path.open("r", encoding="utf-8", newline="")
    except OSError:
        read_text(path)  # the one-line error (missing, a directory, unreadable)
        raise
    with fh:
        reader = csv.reader(fh)
        block: list[list[str]] = []
        try:
            for row in reader:
                block.append(row)
                if len(block) == block_rows:
                    yield block
                    block = []
        except UnicodeDecodeError:
            read_text(path)  # names the line and column of the first bad byte
            raise
        except csv.Error as exc:
            read_text(path)  # non-UTF-8 bytes anywhere are reported first, as when the file is read in one go
            raise InputError(f"malformed CSV: {exc}", path=path, line=reader.line_num) from None
    if block:
        yield block


def _read_detections(path: Path) -> tuple[dict, dict]:
    """The columns of detections.csv, parsed in blocks of rows. Errors are reported in the order of a one-pass
    reading of the whole file: malformed CSV, then a row of the wrong width, then the first column (in header
    order) with a non-numeric cell (else a non-integer scan), each at its first row."""
    if not path.is_file():
        raise InputError("detections.csv not found", path=path)
    blocks = _csv_row_blocks(path, _READ_BLOCK_ROWS)
    first = next(blocks, None)
    if not first:
        raise InputError("empty file (no header)", path=path)
    header = [h.strip() for h in first[0]]
    missing = [c for c in REQUIRED_COLUMNS if c not in header and c != "doppler"]
    if missing:
        raise InputError(f"missing column(s) {missing} in header {header}", path=path, line=1)
    if len(set(header)) != len(header):
        raise InputError(f"duplicate column names in header {header}", path=path, line=1)
    width = len(header)
    numbers: dict[str, list[np.ndarray]] = {name: [] for name in header if name in REQUIRED_COLUMNS}
    texts: dict[str, list[np.ndarray]] = {name: [] for name in header if name not in REQUIRED_COLUMNS}
    not_numeric: dict[str, InputError] = {}
    not_integer: dict[str, InputError] = {}
    width_error: InputError | None = None
    n_rows = 0  # non-blank rows before the block (a row's line is its index + 2)

    for rows in _chain_first(first[1:], blocks):
        rows = [r for r in rows if r]  # a trailing blank line is harmless
        if width_error is None:
            lengths = np.fromiter((len(r) for r in rows), dtype=np.int64, count=len(rows))
            if np.any(lengths != width):
                i = int(np.argmax(lengths != width))
                width_error = InputError(f"expected {width} fields, got {lengths[i]}", path=path, line=n_rows + i + 2)
        if width_error is not None or not rows:  # the width error is raised first: no need to convert further
            n_rows += len(rows)
            continue
        table = np.array(rows, dtype=object).reshape(len(rows), width)
        for j, name in enumerate(header):
            if name in texts:
                texts[name].append(table[:, j].astype(str))
                continue
            if name in not_numeric:
                continue
            try:
                # float() of each cell straight from the object array: numpy's cast of the column as numpy strings
                # is float() of the same text minus trailing NULs, so where every cell converts the numbers are the
                # same; a column with a cell float() refuses takes the former way below (same errors, messages)
                values = table[:, j].astype(float)
            except ValueError:
                raw = table[:, j].astype(str)
                try:
                    values = raw.astype(float)
                except ValueError:
                    for i, cell in enumerate(raw):  # error path only: find the offending row
                        try:
                            float(cell)
                        except ValueError:
                            not_numeric[name] = InputError(f"field {name!r} is not numeric ({cell!r})", path=path,
                                                           line=n_rows + i + 2)
                            break
                    else:  # pragma: no cover - numpy and float() disagree
                        raise
                    continue
            if name == "scan":
                bad = ~np.isfinite(values) | (values != np.round(values)) | (np.abs(values) >= _MAX_SCAN)
                if np.any(bad) and name not in not_integer:
                    i = int(np.argmax(bad))
                    cell = table[:, j].astype(str)[i]
                    not_integer[name] = InputError(f"field 'scan' is not an integer below 2^53 ({cell!r})",
                                                   path=path, line=n_rows + i + 2)
                values = np.where(bad, 0, values).astype(np.int64)
            numbers[name].append(values)
        n_rows += len(rows)
    if width_error is not None:
        raise width_error
    for name in header:
        if name in not_numeric:
            raise not_numeric[name]
        if name in not_integer:
            raise not_integer[name]
    required = {name: (np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64 if name == "scan" else float))
                for name, parts in numbers.items()}
    extra = {}
    for name, parts in texts.items():
        raw = np.concatenate(parts) if parts else np.zeros(0, dtype=str)
        try:
            extra[name] = raw.astype(float)
        except ValueError:
            extra[name] = raw
    if "doppler" not in required:  # a log without a Doppler column: every value "not measured"
        required["doppler"] = np.full(n_rows, np.nan)
    _check_columns(required, path, row_offset=2)
    return required, extra


def _chain_first(first: list, rest: Iterator[list]) -> Iterator[list]:
    yield first
    yield from rest


def read_radar_log(directory: str | Path) -> RadarLog:
    """Read a ``fgslam-radar-log/1`` directory. Every error is one ``InputError`` line naming file, row and field."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError("radar log directory not found", path=directory)
    meta = _read_meta(directory)
    meta_path = directory / "meta.yaml"
    sensor = dict(default_sensor_meta())
    sensor.update(meta.get("sensor") or {})
    rail = Rail.from_mapping(meta["rail"], source=meta_path) if meta.get("rail") is not None else None
    required, extra = _read_detections(directory / "detections.csv")
    _check_azimuths(required["azimuth"], sensor, directory / "detections.csv")
    odo = directory / "odometry.tum"
    gt = directory / "groundtruth.tum"
    odometry = read_tum_trajectory_file(odo) if odo.exists() else None  # a directory there is an error
    groundtruth = read_tum_trajectory_file(gt) if gt.exists() else None
    meta_extra = {k: v for k, v in meta.items() if k not in _OWN_KEYS}
    log = RadarLog(
        **required,
        sensor=sensor,
        rail=rail,
        odometry=odometry,
        groundtruth=groundtruth,
        extra=extra,
        meta_extra=meta_extra,
        source=str(directory / "detections.csv"),
    )
    _check_counts(meta, log, meta_path)
    return log


# ---------------------------------------------------------------------- writing
_FORMATS = {"scan": "%d", "t": "%.9f", "range": "%.6f", "azimuth": "%.9f", "rcs": "%.4f", "doppler": "%.6f"}


def write_radar_log(directory: str | Path, log: RadarLog) -> Path:
    """Write ``log`` into ``directory`` (created if needed; existing files of the same names are replaced —
    callers protect earlier results with :func:`fgslam.outputs.prepare_output_dir`)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    meta: dict = {"format": RADAR_LOG_FORMAT, "sensor": log.sensor}
    if log.rail is not None:
        meta["rail"] = log.rail.to_mapping()
    meta.update({k: v for k, v in log.meta_extra.items() if k not in _OWN_KEYS})
    meta["counts"] = {"scans": int(log.n_scans), "detections": int(log.n_detections)}  # last: a cut file lacks it
    (directory / "meta.yaml").write_text(yaml.safe_dump(_plain(meta), sort_keys=False), encoding="utf-8")

    write_detections_csv(directory / "detections.csv", log.columns())
    if log.odometry is not None:
        write_tum_trajectory_file(directory / "odometry.tum", log.odometry)
    if log.groundtruth is not None:
        write_tum_trajectory_file(directory / "groundtruth.tum", log.groundtruth)
    return directory


# rows formatted per block by the CSV writer (the text of a block is built in memory, never the whole file's)
_WRITE_BLOCK_ROWS = 16384


def write_detections_csv(path: str | Path, columns: dict[str, np.ndarray]) -> Path:
    """Write equal-length columns as CSV (required columns with fixed precision, numbers ``%.10g``, text as is).

    Written in blocks of rows, so the memory used does not grow with the file (the bytes are those of one pass)."""
    path = Path(path)
    names = list(columns)
    fmts, arrays = [], []
    for name in names:
        a = np.asarray(columns[name]).reshape(-1)
        if name in _FORMATS:
            fmts.append(_FORMATS[name])
        elif a.dtype.kind in "fiub":
            fmts.append("%.10g")
        else:
            fmts.append("%s")
        arrays.append(a)
    n = len(arrays[0]) if names else 0
    with path.open("w", encoding="utf-8") as fh:
        fh.write(",".join(names) + "\n")
        row = ",".join(fmts) + "\n"
        for r0 in range(0, n, _WRITE_BLOCK_ROWS):
            # one %-format per row on Python scalars (what np.char.mod did per element, without its per-column
            # string arrays and joins)
            cols = [_as_written(f, name, a[r0 : r0 + _WRITE_BLOCK_ROWS]).tolist()
                    for f, name, a in zip(fmts, names, arrays)]
            fh.write("".join(map(row.__mod__, zip(*cols))))
    return path


def _as_written(fmt: str, name: str, a: np.ndarray) -> np.ndarray:
    """The values of one block of a column as :func:`write_detections_csv` formats them."""
    if name in _FORMATS:
        return a
    return a.astype(float) if fmt == "%.10g" else a.astype(str)


def _plain(obj):
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    return obj
