"""The polar scanning-radar log ``fgslam-polar-log/1``: reader and writer (fgslam/docs/formats.md).

A log is a directory::

    meta.yaml            format: fgslam-polar-log/1, sensor: {...} (see ``PolarSensor``), optional 'simulated'
    radar/<t_us>.png     one 8-bit grey PNG per rotation, named by the timestamp (µs) of its last azimuth row
    odometry.tum         optional dead-reckoning poses (TUM, 2D)
    gyro.csv             optional ``t,yaw_rate`` (s, rad/s)
    gps.csv              optional ``t,x,y,valid`` (s, m, m, 0/1; x and y may be ``nan`` when valid is 0)
    groundtruth.tum      optional true poses (TUM, 2D)

PNG row layout (the Oxford Radar RobotCar / Boreas layout, as decoded by their SDKs' ``load_radar``): the image has one
row per azimuth and ``11 + range_bins`` columns of uint8:

==========  =================================================================================================
bytes 0–7   int64 timestamp of the azimuth in microseconds (UNIX time in real data), **little-endian**
bytes 8–9   uint16 encoder count, **little-endian**; angle = count / encoder_counts · 2π (rad, counter-clockwise
            from the sensor's x axis in this project; Navtech data count clockwise — set ``mount.yaw`` and
            ``azimuth_sign`` accordingly)
byte 10     valid flag: 255 = an original sensor reading, anything else = interpolated / missing
bytes 11–   one power byte per range bin; bin ``i`` is centred at ``min_range + (i + 0.5) · range_resolution``
==========  =================================================================================================

The reader is format-faithful to those SDKs (``img[:, :8].view('<i8')``, ``img[:, 8:10].view('<u2')``,
``img[:, 10] == 255``, ``img[:, 11:]``), so real Oxford/Boreas PNGs read with the right ``meta.yaml``
(encoder_counts 5600, their range resolution, min_range 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import yaml
from PIL import Image

from fgslam.errors import InputError
from fgslam.io.safe import check_counts, csv_rows, load_yaml_file
from fgslam.io.tum import read_tum_trajectory_file, write_tum_trajectory_file
from fgslam.types import Trajectory

__all__ = [
    "POLAR_LOG_FORMAT",
    "HEADER_BYTES",
    "PolarSensor",
    "PolarScan",
    "PolarLog",
    "GpsFixes",
    "encode_polar_image",
    "decode_polar_image",
    "write_polar_scan",
    "read_polar_scan",
    "write_polar_log",
    "read_polar_log",
    "read_gps_csv",
    "write_gps_csv",
    "read_gyro_csv",
    "write_gyro_csv",
]

POLAR_LOG_FORMAT = "fgslam-polar-log/1"
HEADER_BYTES = 11  # 8 timestamp + 2 encoder + 1 valid


@dataclass(frozen=True)
class PolarSensor:
    """Geometry of a 360° scanning radar (the ``sensor`` block of meta.yaml).

    ``azimuth_sign`` is +1 when encoder counts grow counter-clockwise (this project's simulator), -1 for
    clockwise sensors (Navtech). ``mount_xyt`` is the sensor pose in the robot frame.
    """

    model: str = "unknown"
    azimuths: int = 360
    range_bins: int = 97
    range_resolution: float = 1.0
    min_range: float = 3.0
    rotation_hz: float = 1.0
    beam_width_deg: float = 4.0
    encoder_counts: int = 5760
    mount_xyt: tuple[float, float, float] = (0.0, 0.0, 0.0)
    azimuth_sign: int = 1
    power_db_per_count: float = 0.5

    def __post_init__(self) -> None:
        ints = {"azimuths": self.azimuths, "range_bins": self.range_bins, "encoder_counts": self.encoder_counts}
        for name, v in ints.items():
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"sensor.{name} must be a positive integer, got {v!r}")
        if self.encoder_counts > 65535:
            raise InputError(f"sensor.encoder_counts must fit a uint16 (<= 65535), got {self.encoder_counts}")
        for name in ("range_resolution", "rotation_hz", "beam_width_deg", "power_db_per_count"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"sensor.{name} must be a positive number, got {v!r}")
        if not (isinstance(self.min_range, (int, float)) and math.isfinite(self.min_range) and self.min_range >= 0):
            raise InputError(f"sensor.min_range must be a non-negative number, got {self.min_range!r}")
        if self.azimuth_sign not in (1, -1):
            raise InputError(f"sensor.azimuth_sign must be 1 or -1, got {self.azimuth_sign!r}")
        mount = tuple(float(v) for v in self.mount_xyt)
        if len(mount) != 3 or not all(math.isfinite(v) for v in mount):
            raise InputError(f"sensor.mount must be three finite numbers x, y, yaw, got {self.mount_xyt!r}")
        object.__setattr__(self, "mount_xyt", mount)

    @property
    def max_range(self) -> float:
        return self.min_range + self.range_bins * self.range_resolution

    def bin_centres(self) -> np.ndarray:
        """Range of every bin centre ``(range_bins,)`` in metres."""
        return self.min_range + (np.arange(self.range_bins) + 0.5) * self.range_resolution

    def to_meta(self) -> dict:
        return {
            "model": self.model,
            "azimuths": int(self.azimuths),
            "range_bins": int(self.range_bins),
            "range_resolution": float(self.range_resolution),
            "min_range": float(self.min_range),
            "rotation_hz": float(self.rotation_hz),
            "beam_width_deg": float(self.beam_width_deg),
            "encoder_counts": int(self.encoder_counts),
            "mount": {"x": self.mount_xyt[0], "y": self.mount_xyt[1], "yaw": self.mount_xyt[2]},
            "azimuth_sign": int(self.azimuth_sign),
            "power_db_per_count": float(self.power_db_per_count),
        }

    @classmethod
    def from_meta(cls, data: object, path: Path | None = None) -> "PolarSensor":
        if not isinstance(data, dict):
            raise InputError("meta.yaml 'sensor' must be a mapping", path=path)
        required = ("azimuths", "range_bins", "range_resolution", "min_range", "rotation_hz", "beam_width_deg",
                    "encoder_counts")
        for key in required:
            if key not in data:
                raise InputError(f"meta.yaml sensor has no {key!r}", path=path)
        known = set(required) | {"model", "mount", "azimuth_sign", "power_db_per_count"}
        unknown = set(data) - known
        if unknown:
            raise InputError(f"meta.yaml sensor has unknown key(s) {sorted(unknown)}", path=path)
        mount = data.get("mount", {}) or {}
        if not isinstance(mount, dict) or set(mount) - {"x", "y", "yaw"}:
            raise InputError("meta.yaml sensor.mount must be a mapping with x, y, yaw", path=path)
        try:
            return cls(
                model=str(data.get("model", "unknown")),
                azimuths=data["azimuths"],
                range_bins=data["range_bins"],
                range_resolution=data["range_resolution"],
                min_range=data["min_range"],
                rotation_hz=data["rotation_hz"],
                beam_width_deg=data["beam_width_deg"],
                encoder_counts=data["encoder_counts"],
                mount_xyt=(mount.get("x", 0.0), mount.get("y", 0.0), mount.get("yaw", 0.0)),
                azimuth_sign=data.get("azimuth_sign", 1),
                power_db_per_count=data.get("power_db_per_count", 0.5),
            )
        except InputError as exc:
            raise InputError(str(exc), path=path) from None
        except (TypeError, ValueError) as exc:
            raise InputError(f"invalid sensor block: {exc}", path=path) from None


@dataclass(frozen=True)
class PolarScan:
    """One rotation: ``stamps_us (A,) int64``, ``encoder (A,) uint16``, ``valid (A,) bool``, ``power (A,B) uint8``."""

    stamps_us: np.ndarray
    encoder: np.ndarray
    valid: np.ndarray
    power: np.ndarray

    def __post_init__(self) -> None:
        power = np.asarray(self.power)
        if power.ndim != 2 or power.dtype != np.uint8:
            raise InputError(f"power must be a 2-D uint8 array (azimuths, bins), got {power.dtype} {power.shape}")
        a = power.shape[0]
        for name, dtype in (("stamps_us", np.int64), ("encoder", np.uint16), ("valid", bool)):
            arr = np.asarray(getattr(self, name))
            if arr.shape != (a,):
                raise InputError(f"{name} must have shape ({a},), got {arr.shape}")
            object.__setattr__(self, name, arr.astype(dtype, copy=False))
        object.__setattr__(self, "power", power)

    @property
    def end_stamp_us(self) -> int:
        return int(self.stamps_us[-1])

    def azimuths_rad(self, sensor: PolarSensor) -> np.ndarray:
        """Azimuth of every row ``(A,)`` in radians, counter-clockwise in the sensor frame."""
        return sensor.azimuth_sign * self.encoder.astype(float) / sensor.encoder_counts * 2.0 * np.pi

    def times_s(self) -> np.ndarray:
        return self.stamps_us.astype(float) * 1e-6


def encode_polar_image(scan: PolarScan) -> np.ndarray:
    """The ``(A, 11 + B) uint8`` image of ``scan`` in the byte layout of the module docstring."""
    a, b = scan.power.shape
    img = np.empty((a, HEADER_BYTES + b), dtype=np.uint8)
    img[:, 0:8] = scan.stamps_us.astype("<i8").view(np.uint8).reshape(a, 8)
    img[:, 8:10] = scan.encoder.astype("<u2").view(np.uint8).reshape(a, 2)
    img[:, 10] = np.where(scan.valid, 255, 0)
    img[:, HEADER_BYTES:] = scan.power
    return img


def decode_polar_image(img: np.ndarray, path: Path | None = None) -> PolarScan:
    """Inverse of :func:`encode_polar_image` (also reads Oxford/Boreas PNG arrays)."""
    img = np.ascontiguousarray(img)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise InputError(f"polar image must be 8-bit grey, got {img.dtype} with shape {img.shape}", path=path)
    if img.shape[1] <= HEADER_BYTES or img.shape[0] < 1:
        raise InputError(f"polar image of shape {img.shape} has no range bins", path=path)
    a = img.shape[0]
    stamps = img[:, 0:8].copy().view("<i8").reshape(a).astype(np.int64)
    encoder = img[:, 8:10].copy().view("<u2").reshape(a).astype(np.uint16)
    valid = img[:, 10] == 255
    return PolarScan(stamps, encoder, valid, img[:, HEADER_BYTES:].copy())


def write_polar_scan(path: str | Path, scan: PolarScan) -> Path:
    """Write one rotation as a lossless 8-bit grey PNG."""
    path = Path(path)
    Image.fromarray(encode_polar_image(scan), mode="L").save(path, compress_level=1)
    return path


def read_polar_scan(path: str | Path, sensor: PolarSensor | None = None) -> PolarScan:
    """Read one rotation PNG; with ``sensor`` its size and timestamps are checked against meta.yaml."""
    path = Path(path)
    if not path.is_file():
        raise InputError("polar scan PNG not found", path=path)
    try:
        with Image.open(path) as im:
            if im.mode != "L":
                raise InputError(f"polar scan must be an 8-bit grey PNG (mode L), got mode {im.mode}", path=path)
            expected = None if sensor is None else (sensor.range_bins + HEADER_BYTES, sensor.azimuths)
            if expected is not None and im.size != expected:  # checked before decoding: no huge allocation
                raise InputError(
                    f"scan has {im.size[1]} azimuths x {im.size[0] - HEADER_BYTES} bins ({im.size[0]} x {im.size[1]} "
                    f"pixels), meta.yaml says {sensor.azimuths} x {sensor.range_bins}", path=path)
            img = np.asarray(im)
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise InputError(f"cannot read PNG: {' '.join(str(exc).split())}", path=path) from None
    scan = decode_polar_image(img, path)
    if sensor is not None:
        if scan.power.shape != (sensor.azimuths, sensor.range_bins):
            raise InputError(
                f"scan has {scan.power.shape[0]} azimuths x {scan.power.shape[1]} bins, meta.yaml says "
                f"{sensor.azimuths} x {sensor.range_bins}", path=path)
        if np.any(np.diff(scan.stamps_us) < 0):
            row = int(np.argmax(np.diff(scan.stamps_us) < 0)) + 1
            raise InputError(f"azimuth timestamps decrease at row {row}", path=path)
        if np.any(scan.encoder >= sensor.encoder_counts):
            row = int(np.argmax(scan.encoder >= sensor.encoder_counts))
            raise InputError(
                f"encoder count {int(scan.encoder[row])} at row {row} >= encoder_counts {sensor.encoder_counts}",
                path=path)
    return scan


@dataclass(frozen=True)
class GpsFixes:
    """GPS positions: ``stamps (N,)`` s, ``positions_xy (N,2)`` m (nan where invalid), ``valid (N,) bool``."""

    stamps: np.ndarray
    positions_xy: np.ndarray
    valid: np.ndarray


def write_gps_csv(path: str | Path, gps: GpsFixes) -> Path:
    path = Path(path)
    with path.open("w", encoding="utf-8", newline="") as fh:
        fh.write("t,x,y,valid\n")
        for t, (x, y), v in zip(gps.stamps, gps.positions_xy, gps.valid):
            fh.write(f"{t:.6f},{x:.4f},{y:.4f},{int(bool(v))}\n" if v else f"{t:.6f},nan,nan,0\n")
    return path


def _read_csv_columns(path: Path, columns: tuple[str, ...]) -> list[list[float]]:
    rows: list[list[float]] = []
    table = csv_rows(path)
    header = table[0] if table else None
    if header is None or tuple(h.strip() for h in header) != columns:
        raise InputError(f"header must be {','.join(columns)}, got {header!r}", path=path, line=1)
    for lineno, row in enumerate(table[1:], start=2):
        if not row or not "".join(row).strip():
            continue
        if len(row) != len(columns):
            raise InputError(f"expected {len(columns)} values, got {len(row)}", path=path, line=lineno)
        try:
            vals = [float(v) for v in row]
        except ValueError:
            raise InputError(f"non-numeric value in {','.join(row)!r}", path=path, line=lineno) from None
        if not math.isfinite(vals[0]):
            raise InputError("time is not finite", path=path, line=lineno)
        if rows and vals[0] <= rows[-1][0]:
            raise InputError(f"time {vals[0]} is not after the previous one {rows[-1][0]}", path=path, line=lineno)
        rows.append(vals)
    return rows


def read_gps_csv(path: str | Path) -> GpsFixes:
    """Read ``t,x,y,valid``; valid rows must have finite x, y; invalid rows may hold ``nan``."""
    path = Path(path)
    rows = _read_csv_columns(path, ("t", "x", "y", "valid"))
    for lineno, r in enumerate(rows, start=2):
        if r[3] not in (0.0, 1.0):
            raise InputError(f"valid must be 0 or 1, got {r[3]}", path=path, line=lineno)
        if r[3] == 1.0 and not (math.isfinite(r[1]) and math.isfinite(r[2])):
            raise InputError("valid GPS fix with non-finite x or y", path=path, line=lineno)
    arr = np.asarray(rows, dtype=float).reshape(-1, 4)
    valid = arr[:, 3] == 1.0
    pos = arr[:, 1:3].copy()
    pos[~valid] = np.nan
    return GpsFixes(arr[:, 0], pos, valid)


def write_gyro_csv(path: str | Path, stamps: np.ndarray, yaw_rate: np.ndarray) -> Path:
    path = Path(path)
    data = np.column_stack([np.asarray(stamps, float), np.asarray(yaw_rate, float)])
    np.savetxt(path, data, fmt=["%.6f", "%.9f"], delimiter=",", header="t,yaw_rate", comments="")
    return path


def read_gyro_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``t,yaw_rate`` into ``(stamps (N,), yaw_rate (N,))``."""
    path = Path(path)
    rows = _read_csv_columns(path, ("t", "yaw_rate"))
    for lineno, r in enumerate(rows, start=2):
        if not math.isfinite(r[1]):
            raise InputError("yaw_rate is not finite", path=path, line=lineno)
    arr = np.asarray(rows, dtype=float).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


@dataclass(frozen=True)
class PolarLog:
    """A polar log opened lazily: scans are read one at a time with :meth:`scan`."""

    path: Path
    sensor: PolarSensor
    scan_paths: tuple[Path, ...]
    scan_stamps_us: np.ndarray
    odometry: Trajectory | None = None
    gyro: tuple[np.ndarray, np.ndarray] | None = None
    gps: GpsFixes | None = None
    groundtruth: Trajectory | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.scan_paths)

    def scan(self, k: int) -> PolarScan:
        return read_polar_scan(self.scan_paths[k], self.sensor)


def write_polar_log(
    path: str | Path,
    sensor: PolarSensor,
    scans: Iterable[PolarScan],
    *,
    odometry: Trajectory | None = None,
    gyro: tuple[np.ndarray, np.ndarray] | None = None,
    gps: GpsFixes | None = None,
    groundtruth: Trajectory | None = None,
    extra_meta: dict | None = None,
) -> Path:
    """Write a whole log directory (``path`` must exist or be creatable; files are overwritten)."""
    path = Path(path)
    (path / "radar").mkdir(parents=True, exist_ok=True)
    n_scans = 0
    for scan in scans:
        write_polar_scan(path / "radar" / f"{scan.end_stamp_us}.png", scan)
        n_scans += 1
    meta = {"format": POLAR_LOG_FORMAT, "sensor": sensor.to_meta()}
    meta.update({k: v for k, v in (extra_meta or {}).items() if k != "counts"})
    meta["counts"] = {"scans": n_scans}  # last: a cut meta.yaml lacks it
    (path / "meta.yaml").write_text(yaml.safe_dump(meta, sort_keys=False), encoding="utf-8")
    if odometry is not None:
        write_tum_trajectory_file(path / "odometry.tum", odometry)
    if gyro is not None:
        write_gyro_csv(path / "gyro.csv", *gyro)
    if gps is not None:
        write_gps_csv(path / "gps.csv", gps)
    if groundtruth is not None:
        write_tum_trajectory_file(path / "groundtruth.tum", groundtruth)
    return path


def read_polar_log(path: str | Path) -> PolarLog:
    """Open a ``fgslam-polar-log/1`` directory: meta, the sorted list of scans and the optional side files."""
    path = Path(path)
    meta_path = path / "meta.yaml"
    if not meta_path.is_file():
        raise InputError("polar log has no meta.yaml", path=path)
    meta = load_yaml_file(meta_path)
    if not isinstance(meta, dict) or meta.get("format") != POLAR_LOG_FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise InputError(f"format must be {POLAR_LOG_FORMAT!r}, got {got!r}", path=meta_path)
    sensor = PolarSensor.from_meta(meta.get("sensor"), meta_path)
    radar = path / "radar"
    if not radar.is_dir():
        raise InputError("polar log has no radar/ directory", path=path)
    entries = []
    for p in radar.glob("*.png"):
        if not (p.stem.isdigit() and len(p.stem) <= 18):  # fits int64 microseconds (up to year 33658)
            raise InputError("PNG name must be the integer timestamp in microseconds (at most 18 digits)", path=p)
        entries.append((int(p.stem), p))
    if not entries:
        raise InputError("radar/ holds no PNG scans", path=radar)
    entries.sort()
    check_counts(meta, {"scans": len(entries)}, meta_path, radar, "missing scans")
    stamps = np.array([e[0] for e in entries], dtype=np.int64)
    if np.any(np.diff(stamps) == 0):
        raise InputError("two scans with the same timestamp", path=radar)
    # .exists(): a directory in place of a file is an error, not "absent"
    odom = read_tum_trajectory_file(path / "odometry.tum") if (path / "odometry.tum").exists() else None
    gyro = read_gyro_csv(path / "gyro.csv") if (path / "gyro.csv").exists() else None
    gps = read_gps_csv(path / "gps.csv") if (path / "gps.csv").exists() else None
    gt = read_tum_trajectory_file(path / "groundtruth.tum") if (path / "groundtruth.tum").exists() else None
    return PolarLog(path, sensor, tuple(e[1] for e in entries), stamps, odom, gyro, gps, gt, meta)
