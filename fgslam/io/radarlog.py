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
import shutil
import tempfile
import weakref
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
    "write_detection_blocks",
    "RadarLogFile",
    "open_radar_log",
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

    def scan_detections(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """``(range, azimuth, rcs, doppler)`` of each scan ``0 .. n_scans-1`` in order, empty ones included."""
        for k in range(self.n_scans):
            rows = slice(int(self.scan_starts[k]), int(self.scan_starts[k + 1]))
            yield self.range[rows], self.azimuth[rows], self.rcs[rows], self.doppler[rows]

    def detection_chunks(self, weights: np.ndarray | None = None, scans_per_chunk: int = 4096):
        """``chunks()`` for :func:`fgslam.slam.tunnel.detection_map_images`: a new iterator over blocks of
        ``scans_per_chunk`` scans, each ``(scan (m,), points_sensor_xy (m,2), weights (m,))`` of its rows
        (``weights`` None: all 1)."""
        w = _check_weights(weights, self)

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

    @property
    def names(self) -> tuple[str, ...]:
        """The names of :meth:`columns`, in its order."""
        return (*REQUIRED_COLUMNS, *self.extra)

    def column_blocks(self, added: dict[str, np.ndarray]) -> Iterator[dict[str, np.ndarray]]:
        """Blocks of rows of :meth:`columns` followed by the per-detection arrays ``added`` (``(M,)`` each): the
        input of :func:`write_detection_blocks`."""
        cols = {**self.columns(), **{name: np.asarray(v).reshape(-1) for name, v in added.items()}}
        for r0 in range(0, self.n_detections, _WRITE_BLOCK_ROWS):
            yield {name: a[r0 : r0 + _WRITE_BLOCK_ROWS] for name, a in cols.items()}


# ---------------------------------------------------------------------- validation
# the row-level faults in the order a one-pass reading reports them (the first kind found anywhere wins)
_COLUMN_FAULTS = ("negative", "large", "range", "t", "azimuth", "rcs", "doppler", "decreases", "t_order")


def _check_columns(cols: dict, src: object, row_offset: int) -> None:
    """Row-level checks. ``row_offset`` converts a 0-based row index to the file line reported (2 for a CSV)."""
    faults = _column_faults(cols, src, row_offset)
    for kind in _COLUMN_FAULTS:
        if kind in faults:
            raise faults[kind]


def _column_faults(cols: dict, src: object, row_offset: int, row0: int = 0,
                   prev: tuple | None = None) -> dict[str, InputError]:
    """The first fault of each kind of :data:`_COLUMN_FAULTS` in a block of rows whose first row is row ``row0`` of
    the file; ``prev``: ``(scan, t)`` of the row before the block (for the order checks)."""
    def where(i: int) -> dict:
        return {"path": src, "line": i + row_offset} if row_offset else {"path": src}

    def label(i: int) -> str:
        return "" if row_offset else f"row {i}: "

    scan, rng = cols["scan"], cols["range"]
    out: dict[str, InputError] = {}
    if len(scan) == 0:
        return out
    if row0 == 0 and scan[0] < 0:
        out["negative"] = InputError(f"{label(0)}field 'scan' is negative ({scan[0]})", **where(0))
    if np.any(np.abs(scan) >= _MAX_SCAN):
        i = int(np.argmax(np.abs(scan) >= _MAX_SCAN))
        out["large"] = InputError(f"{label(row0 + i)}field 'scan' = {scan[i]} is too large (at most 2^53)",
                                  **where(row0 + i))
    bad = ~np.isfinite(rng) | (rng <= 0)
    if np.any(bad):
        i = int(np.argmax(bad))
        out["range"] = InputError(f"{label(row0 + i)}field 'range' must be finite and positive, got {rng[i]!r}",
                                  **where(row0 + i))
    for name in ("t", "azimuth", "rcs", "doppler"):
        # NaN Doppler means "not measured" (the multipath driver then runs with Doppler disabled); inf is an error
        bad = np.isinf(cols[name]) if name == "doppler" else ~np.isfinite(cols[name])
        if np.any(bad):
            i = int(np.argmax(bad))
            out[name] = InputError(f"{label(row0 + i)}field {name!r} is not finite ({cols[name][i]!r})",
                                   **where(row0 + i))
    for kind, name, what in (("decreases", "scan", "decreases"), ("t_order", "t", "is out of order")):
        v = cols[name] if prev is None else np.concatenate([[prev[kind == "t_order"]], cols[name]])
        d = np.diff(v)
        if np.any(d < 0):
            j = int(np.argmax(d < 0)) + 1
            i = row0 + j - (prev is not None)
            pair = f"{v[j - 1]} -> {v[j]}" if name == "scan" else f"{v[j - 1]!r} -> {v[j]!r}"
            out[kind] = InputError(f"{label(i)}field {name!r} {what} ({pair})", **where(i))
    return out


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
    for key in ("rate_hz", "range_sigma", "max_range", "fov_deg", "azimuth_sigma_deg", "range_limits_deg"):
        # an empty value (``fov_deg:`` with nothing after it, e.g. a cut file) is refused, not read as the default
        if key in sensor and sensor[key] is None:
            raise InputError(f"field 'sensor.{key}' is empty (null); give a value or leave the key out", path=source)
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


def azimuth_limit_deg(sensor: dict) -> float:
    """Largest ``|azimuth|`` (deg) a sensor with this ``sensor:`` block can report: the field-of-view edge plus
    the larger of :data:`AZIMUTH_MARGIN_DEG` and :data:`AZIMUTH_MARGIN_SIGMAS` times its azimuth sigma there (noise
    pushes true edge returns outward; anything further out is an impossible value, e.g. degrees written as radians)."""
    half = float(sensor.get("fov_deg", 120.0)) / 2.0
    table = np.asarray(sensor.get("azimuth_sigma_deg") or [[0.0, 0.0]], dtype=float).reshape(-1, 2)
    edge_sigma = float(np.interp(half, table[:, 0], table[:, 1]))
    return min(half + max(AZIMUTH_MARGIN_DEG, AZIMUTH_MARGIN_SIGMAS * edge_sigma), 180.0)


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


class _ScanTimes:
    """The per-scan checks of :func:`_scan_times` made block by block (the same errors, in the same order), and
    the scans' times and sizes. ``per_scan``: the odometry, else the ground truth, else None."""

    def __init__(self, odometry, groundtruth, rate_hz: float, src: object):
        self.src = src
        self.faults: dict[str, InputError] = {}
        if odometry is not None and groundtruth is not None and len(odometry) != len(groundtruth):
            self.faults["mismatch"] = InputError(
                f"odometry has {len(odometry)} poses but groundtruth has {len(groundtruth)}; both must hold one "
                f"pose per scan", path=src)
        per_scan = odometry if odometry is not None else groundtruth
        self.n = None if per_scan is None else len(per_scan)
        self.stamps = None if per_scan is None else np.asarray(per_scan.stamps, dtype=float)
        self.tol = 1.0 / rate_hz + _TIME_SLACK
        self.last: tuple | None = None  # (scan, its stamp) of the last row so far
        self.first_stamps: list[np.ndarray] = []  # without a per-scan trajectory: the first t of each scan
        self.present: list[np.ndarray] = []
        self.sizes: list[np.ndarray] = []

    def add(self, scan: np.ndarray, t: np.ndarray, row0: int) -> None:
        m = len(scan)
        if m == 0:
            return
        f, src = self.faults, self.src
        if self.n is not None:
            beyond = scan >= self.n
            if np.any(beyond) and "beyond" not in f:
                i = int(np.argmax(beyond))
                f["beyond"] = InputError(f"row {row0 + i}: scan {scan[i]} has no pose in the per-scan trajectory "
                                         f"({self.n} poses)", path=src)
            ok = ~beyond & (scan >= 0)
            rows = np.flatnonzero(ok)
            row_stamp = self.stamps[scan[ok]]
        else:
            new = np.empty(m, dtype=bool)
            new[0] = self.last is None or scan[0] != self.last[0]
            new[1:] = scan[1:] != scan[:-1]
            before = np.concatenate([[-1 if self.last is None else self.last[0]], scan[:-1]])
            gap = new & (scan != before + 1)
            if np.any(gap) and "gap" not in f:
                i = int(np.argmax(gap))
                f["gap"] = InputError(
                    f"row {row0 + i}: scan index gap (scan {before[i] + 1} has no detections and there is no "
                    f"odometry.tum or groundtruth.tum giving its time)", path=src)
            starts = t[new]
            seq = starts if self.last is None else np.concatenate([[self.last[1]], starts])
            d = np.diff(seq)
            if np.any(d <= 0) and "order" not in f:
                j = int(np.argmax(d <= 0)) + 1
                k = int(scan[new][j - (self.last is not None)])
                f["order"] = InputError(f"scan {k} does not start after scan {k - 1} (t {seq[j]!r})", path=src)
            self.first_stamps.append(starts)
            first_row = np.maximum.accumulate(np.where(new, np.arange(m), -1))
            rows = np.arange(m)
            row_stamp = np.where(first_row >= 0, t[np.maximum(first_row, 0)],
                                 np.nan if self.last is None else self.last[1])
        off = np.abs(t[rows] - row_stamp)
        late = off > self.tol
        if np.any(late) and "off" not in f:
            j = int(np.argmax(late))
            i = int(rows[j])
            f["off"] = InputError(
                f"row {row0 + i}: field 't' = {t[i]!r} is {off[j]:.3f} s away from the time of scan {scan[i]} "
                f"({row_stamp[j]!r}); more than one scan period", path=src)
        present, sizes = np.unique(scan, return_counts=True)
        self.present.append(present)
        self.sizes.append(sizes)
        stamp = self.stamps[scan[-1]] if self.n is not None and 0 <= scan[-1] < self.n else (
            row_stamp[-1] if len(row_stamp) else np.nan)
        self.last = (scan[-1], stamp)

    def finish(self) -> tuple[int, np.ndarray, np.ndarray]:
        """``(n_scans, scan_stamps (n_scans,), scan_starts (n_scans+1,))``, or the first error in one-pass order."""
        for kind in ("mismatch", "beyond", "gap", "order", "off"):
            if kind in self.faults:
                raise self.faults[kind]
        if self.n is not None:
            n, stamps = self.n, self.stamps
        else:
            n = int(self.last[0]) + 1 if self.last is not None else 0
            stamps = np.concatenate(self.first_stamps).astype(float) if n else np.zeros(0)
        sizes = np.zeros(n, dtype=np.int64)
        if self.present:
            np.add.at(sizes, np.concatenate(self.present), np.concatenate(self.sizes))
        return n, stamps, np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


@dataclass(frozen=True)
class _Pass:
    """What one reading of detections.csv found: the columns in :meth:`RadarLog.columns` order (required, then the
    extra ones in file order), which extra columns are numeric, the row count and the per-scan layout."""

    names: tuple[str, ...]
    numeric_extra: dict
    n_rows: int
    n_scans: int
    scan_stamps: np.ndarray
    scan_starts: np.ndarray


def _read_detections(path: Path, sensor: dict, trajectories, sink) -> _Pass:
    """One pass over detections.csv in blocks of rows: every check of the whole-file reading, each block handed to
    ``sink(columns)`` (required columns as numbers, extra ones as the text read) as soon as it is checked.

    ``trajectories``: ``(odometry, groundtruth)``, or the InputError reading them gave (reported only when
    detections.csv itself is fine, as the files are read in that order). Errors are those of a one-pass reading of
    the whole file, in its order: malformed CSV, then a row of the wrong width, then the first column (in header
    order) with a non-numeric cell (else a non-integer scan), each at its first row; then the row checks (in
    :data:`_COLUMN_FAULTS` order), azimuths beyond the field of view, the trajectories, the per-scan checks."""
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
    texts = [name for name in header if name not in REQUIRED_COLUMNS]
    numeric_extra = {name: True for name in texts}
    not_numeric: dict[str, InputError] = {}
    not_integer: dict[str, InputError] = {}
    width_error: InputError | None = None
    faults: dict[str, InputError] = {}
    azimuth_error: InputError | None = None
    limit_deg = azimuth_limit_deg(sensor)
    limit = math.radians(limit_deg)
    src = str(path)
    times = None if isinstance(trajectories, InputError) else _ScanTimes(*trajectories, _rate(sensor), src)
    prev = None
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
        cols: dict[str, np.ndarray] = {}
        for j, name in enumerate(header):
            if name in numeric_extra:
                raw = table[:, j].astype(str)
                cols[name] = raw
                if numeric_extra[name]:
                    try:
                        raw.astype(float)
                    except ValueError:
                        numeric_extra[name] = False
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
            cols[name] = values
        if not (not_numeric or not_integer):  # the numbers are whole: check and hand on the block
            if "doppler" not in cols:  # a log without a Doppler column: every value "not measured"
                cols["doppler"] = np.full(len(rows), np.nan)
            for kind, err in _column_faults(cols, path, 2, n_rows, prev).items():
                faults.setdefault(kind, err)
            prev = (cols["scan"][-1], cols["t"][-1])
            beyond = np.abs(cols["azimuth"]) > limit
            if azimuth_error is None and np.any(beyond):
                i = int(np.argmax(beyond))
                azimuth_error = InputError(
                    f"field 'azimuth' = {float(cols['azimuth'][i])!r} rad is beyond the field of view (fov_deg "
                    f"{sensor.get('fov_deg')}: no sensor reading past {limit_deg:g} deg)",
                    path=path, line=n_rows + i + 2)
            if times is not None:
                times.add(cols["scan"], cols["t"], n_rows)
            if not (faults or azimuth_error or times is None or times.faults):
                sink({name: cols[name] for name in (*REQUIRED_COLUMNS, *texts)})
        n_rows += len(rows)
    if width_error is not None:
        raise width_error
    for name in header:
        if name in not_numeric:
            raise not_numeric[name]
        if name in not_integer:
            raise not_integer[name]
    for kind in _COLUMN_FAULTS:
        if kind in faults:
            raise faults[kind]
    if azimuth_error is not None:
        raise azimuth_error
    if times is None:
        raise trajectories
    n_scans, stamps, starts = times.finish()
    return _Pass((*REQUIRED_COLUMNS, *texts), numeric_extra, n_rows, n_scans, stamps, starts)


def _chain_first(first: list, rest: Iterator[list]) -> Iterator[list]:
    yield first
    yield from rest


def _rate(sensor: dict) -> float:
    return float(sensor.get("rate_hz", 17.0))


def _read_trajectories(directory: Path):
    """``(odometry, groundtruth)`` of the log (None where absent), or the InputError reading them gave."""
    odo = directory / "odometry.tum"
    gt = directory / "groundtruth.tum"
    try:
        odometry = read_tum_trajectory_file(odo) if odo.exists() else None  # a directory there is an error
        groundtruth = read_tum_trajectory_file(gt) if gt.exists() else None
    except InputError as exc:
        return exc
    return odometry, groundtruth


def _read_log(directory: str | Path, sink) -> tuple[dict, _Pass]:
    """meta.yaml, the trajectories and one checked pass over detections.csv (:func:`_read_detections`), its
    blocks handed to ``sink``; then the counts of meta.yaml against what was read. Returns the log's fields other
    than its columns and the pass."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError("radar log directory not found", path=directory)
    meta = _read_meta(directory)
    meta_path = directory / "meta.yaml"
    sensor = dict(default_sensor_meta())
    sensor.update(meta.get("sensor") or {})
    rail = Rail.from_mapping(meta["rail"], source=meta_path) if meta.get("rail") is not None else None
    trajectories = _read_trajectories(directory)
    source = str(directory / "detections.csv")
    found = _read_detections(directory / "detections.csv", sensor, trajectories, sink)
    check_counts(meta, {"scans": found.n_scans, "detections": found.n_rows}, meta_path, source,
                 "a truncated detections.csv")
    odometry, groundtruth = trajectories
    fields = {"sensor": sensor, "rail": rail, "odometry": odometry, "groundtruth": groundtruth,
              "meta_extra": {k: v for k, v in meta.items() if k not in _OWN_KEYS}, "source": source}
    return fields, found


def read_radar_log(directory: str | Path) -> RadarLog:
    """Read a ``fgslam-radar-log/1`` directory. Every error is one ``InputError`` line naming file, row and field.

    The whole log in memory (48 B per detection); :func:`open_radar_log` makes the same checks and keeps the
    detections on disk."""
    parts: list[dict] = []
    fields, found = _read_log(directory, parts.append)
    cols = {name: (np.concatenate([p[name] for p in parts]) if parts else
                   np.zeros(0, dtype=np.int64 if name == "scan" else float if name in REQUIRED_COLUMNS else str))
            for name in found.names}
    del parts
    extra = {name: cols.pop(name).astype(float) if found.numeric_extra[name] else cols.pop(name)
             for name in found.names if name not in REQUIRED_COLUMNS}
    return RadarLog(**cols, extra=extra, **fields)


@dataclass(frozen=True, eq=False)
class RadarLogFile:
    """A checked radar log whose detections stay on disk: :func:`open_radar_log`. The same fields as
    :class:`RadarLog` except the detection columns, which are read block by block, in order, as often as needed
    (:meth:`scan_detections`, :meth:`detection_chunks`, :meth:`column_blocks`), from the numbers read by the check
    (a scratch file of 48 B per detection in the system's temporary folder, ``TMPDIR``; removed by :meth:`close` or at exit; the log's own files are read once). Memory: the
    per-scan arrays (``scan_stamps``, ``scan_starts``, the trajectories) and one block of rows."""

    sensor: dict
    rail: Rail | None
    odometry: Trajectory | None
    groundtruth: Trajectory | None
    meta_extra: dict
    source: str
    n_scans: int
    n_detections: int
    scan_stamps: np.ndarray
    scan_starts: np.ndarray
    names: tuple[str, ...]  # the columns, in RadarLog.columns() order
    numeric_extra: dict
    scratch: Path
    block_rows: tuple[int, ...]  # rows of each block of the scratch file

    rate_hz = RadarLog.rate_hz
    mount_xyt = RadarLog.mount_xyt
    scan_sizes = RadarLog.scan_sizes

    def __enter__(self) -> "RadarLogFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Remove the scratch file (the object can no longer read detections)."""
        shutil.rmtree(self.scratch.parent, ignore_errors=True)

    def _blocks(self) -> Iterator[dict[str, np.ndarray]]:
        """Every column of each block of rows, in order (extra numeric columns as floats)."""
        with self.scratch.open("rb") as fh:
            for _ in self.block_rows:
                block = {name: np.load(fh, allow_pickle=False) for name in self.names}
                for name, numeric in self.numeric_extra.items():
                    if numeric:
                        block[name] = block[name].astype(float)
                yield block

    def _row_ranges(self, ends: Iterator[int], names: tuple[str, ...]) -> Iterator[dict[str, np.ndarray]]:
        """The columns ``names`` of consecutive row ranges ``[previous end, end)`` (``ends`` non-decreasing)."""
        blocks = self._blocks()
        buf: dict[str, np.ndarray] = {}
        lo = hi = 0  # buf holds rows [lo, hi)
        start = 0
        for end in ends:
            while hi < end:
                block = next(blocks)
                buf = {name: block[name] if start == hi else np.concatenate([buf[name][start - lo :], block[name]])
                       for name in names}
                lo, hi = start, start + len(buf[names[0]])
            yield {name: buf[name][start - lo : end - lo] if buf else _empty(name) for name in names}
            start = end

    def scan_detections(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """``(range, azimuth, rcs, doppler)`` of each scan ``0 .. n_scans-1`` in order (:meth:`RadarLog.scan_detections`)."""
        names = ("range", "azimuth", "rcs", "doppler")
        for c in self._row_ranges(iter(self.scan_starts[1:].tolist()), names):
            yield c["range"], c["azimuth"], c["rcs"], c["doppler"]

    def detection_chunks(self, weights: np.ndarray | None = None, scans_per_chunk: int = 4096):
        """:meth:`RadarLog.detection_chunks` from the scratch file (``weights`` None: all 1)."""
        w = _check_weights(weights, self)

        def chunks():
            ends = (int(self.scan_starts[min(k0 + scans_per_chunk, self.n_scans)])
                    for k0 in range(0, self.n_scans, scans_per_chunk))
            a = 0
            for c in self._row_ranges(ends, ("scan", "range", "azimuth")):
                b = a + len(c["scan"])
                r, az = c["range"], c["azimuth"]
                yield c["scan"], np.column_stack([r * np.cos(az), r * np.sin(az)]), w[a:b]
                a = b

        return chunks

    def column_blocks(self, added: dict[str, np.ndarray]) -> Iterator[dict[str, np.ndarray]]:
        """Blocks of rows of every column followed by the per-detection arrays ``added`` (``(M,)`` each): the input
        of :func:`write_detection_blocks`."""
        a = 0
        for block in self._blocks():
            b = a + len(block["scan"])
            block.update({name: np.asarray(v).reshape(-1)[a:b] for name, v in added.items()})
            yield block
            a = b


def _empty(name: str) -> np.ndarray:
    return np.zeros(0, dtype=np.int64 if name == "scan" else float)


def _check_weights(weights, log) -> np.ndarray:
    if weights is None:
        return np.broadcast_to(1.0, (log.n_detections,))
    w = np.asarray(weights, dtype=float).reshape(-1)
    if w.shape != (log.n_detections,):
        raise InputError(f"weights must have {log.n_detections} entries, got {w.shape}", path=log.source)
    return w


def open_radar_log(directory: str | Path) -> RadarLogFile:
    """Check a ``fgslam-radar-log/1`` directory as :func:`read_radar_log` does (the same errors) and return it
    with its detections on disk (:class:`RadarLogFile`; use it as a context manager, or call ``close()``): memory
    independent of the log's length but for the per-scan arrays."""
    tmp = Path(tempfile.mkdtemp(prefix="fgslam-log-"))
    scratch = tmp / "detections.npy"
    sizes: list[int] = []
    try:
        with scratch.open("wb") as fh:
            def sink(cols: dict) -> None:
                for a in cols.values():
                    np.save(fh, a, allow_pickle=False)
                sizes.append(len(cols["scan"]))

            fields, found = _read_log(directory, sink)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log = RadarLogFile(**fields, n_scans=found.n_scans, n_detections=found.n_rows, scan_stamps=_frozen(found.scan_stamps),
                       scan_starts=_frozen(found.scan_starts), names=found.names, numeric_extra=found.numeric_extra,
                       scratch=scratch, block_rows=tuple(sizes))
    weakref.finalize(log, shutil.rmtree, tmp, True)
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
    names = list(columns)
    arrays = {name: np.asarray(columns[name]).reshape(-1) for name in names}
    n = len(arrays[names[0]]) if names else 0
    return write_detection_blocks(path, names, ({name: a[r0 : r0 + _WRITE_BLOCK_ROWS] for name, a in arrays.items()}
                                                for r0 in range(0, n, _WRITE_BLOCK_ROWS)))


def write_detection_blocks(path: str | Path, names, blocks: Iterator[dict[str, np.ndarray]]) -> Path:
    """:func:`write_detections_csv` of columns given as consecutive blocks of rows (dicts holding every name of
    ``names``; each column's format from its first block): the same bytes whatever the blocks."""
    path = Path(path)
    names = list(names)
    with path.open("w", encoding="utf-8") as fh:
        fh.write(",".join(names) + "\n")
        fmts = row = None
        for block in blocks:
            arrays = [np.asarray(block[name]).reshape(-1) for name in names]
            if fmts is None:
                fmts = [_FORMATS[name] if name in _FORMATS else "%.10g" if a.dtype.kind in "fiub" else "%s"
                        for name, a in zip(names, arrays)]
                row = ",".join(fmts) + "\n"
            # one %-format per row on Python scalars (what np.char.mod did per element, without its per-column
            # string arrays and joins)
            cols = [_as_written(f, name, a).tolist() for f, name, a in zip(fmts, names, arrays)]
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
