"""CARMEN text laser logs (``FLASER``, ``ODOM``, ``PARAM`` lines; plain or gzip): reader and writer.

Conventions (the FLASER line does not carry them, so they are fixed here and documented):

- **Beam angles** by beam count ``n`` over a 180° field of view starting at −90° (laser frame, counter-clockwise
  positive, 0 = forward): an odd ``n`` spans −90°..+90° inclusive (181 beams → 1°, 361 → 0.5°); an even ``n``
  starts at −90° with step 180°/n (180 → 1°, last beam +89°; 360 → 0.5°, last beam +89.5°). Override with
  ``CarmenOptions.fov_deg`` / ``start_deg``.
- **No returns**: a beam whose range is at or above ``no_return_range`` is not a return. By default that is
  ``no_return_fraction`` (0.99) of the largest range in the log, which catches the sensors' max values
  (81.83/81.91 m, about 50–51.25 m, 32.767 m) whatever the exact sentinel; ranges below ``min_range`` are invalid too.
- **Laser offset**: ``PARAM robot_frontlaser_offset`` (metres, forward) places the laser at ``(offset, 0, 0)`` in the
  robot frame; ``LaserScan.points_xy`` are the valid returns in the robot frame with that offset applied.
- **Pose**: ``pose_xyt`` is the FLASER line's ``x y theta`` (in the Radish "corrected" logs the SLAM-corrected
  pose, equal to ``odom_x odom_y odom_theta``), taken as the robot pose.
- **Odometry**: ``odom_xyt`` is the FLASER line's ``odom_x odom_y odom_theta`` (the robot's own odometry in a raw
  log); when every scan's odometry fields are zero and the log has ``ODOM`` lines with increasing stamps, the
  odometry at each (usable) scan stamp is interpolated from them instead (``CarmenLog.odometry_xyt``). A log with
  ``NEFF`` lines (a GMapping particle filter wrote it: the Radish "corrected" logs) holds SLAM-corrected poses in
  both fields, so ``CarmenLog.odometry_is_real`` is False there: its odometry is not a sensor reading.
- **Time**: ``stamp`` is the FLASER ``timestamp`` field. Several logs print absolute epochs with ``%g`` (a few
  unique values) or zeros; ``CarmenLog.stamps_usable`` says whether the stamps strictly increase, and
  ``CarmenLog.trajectory()`` falls back to the line order (1 s per scan) when they do not.
"""

from __future__ import annotations

import gzip
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgslam.errors import InputError
from fgslam.types import Trajectory

__all__ = [
    "CarmenOptions",
    "LaserScan",
    "CarmenLog",
    "beam_angles",
    "read_carmen_log",
    "write_carmen_log",
]


@dataclass(frozen=True)
class CarmenOptions:
    """How to interpret a CARMEN log. ``None`` means "use the documented default / infer from the log"."""

    no_return_range: float | None = None  # m; beams >= this are no returns (None: no_return_fraction * log max)
    no_return_fraction: float = 0.99
    min_range: float = 0.01  # m; beams below are invalid
    fov_deg: float | None = None  # field of view; None: 180
    start_deg: float | None = None  # first beam angle; None: -fov/2
    laser_offset_x: float | None = None  # m; None: PARAM robot_frontlaser_offset (0 if absent)

    def __post_init__(self) -> None:
        if not (0.0 < self.no_return_fraction <= 1.0):
            raise InputError(f"no_return_fraction must be in (0, 1], got {self.no_return_fraction}")
        if self.no_return_range is not None and not self.no_return_range > 0:
            raise InputError(f"no_return_range must be positive, got {self.no_return_range}")
        if self.fov_deg is not None and not (0.0 < self.fov_deg <= 360.0):
            raise InputError(f"fov_deg must be in (0, 360], got {self.fov_deg}")


@dataclass(frozen=True)
class LaserScan:
    """One laser scan. ``ranges (n,)`` m and ``angles (n,)`` rad in the laser frame, ``valid (n,)`` marks returns;
    ``points_xy (M,2)`` are the valid returns in the robot frame (laser offset applied); ``pose_xyt (3,)`` is the
    pose the log gives for the scan; ``line`` is its 1-based line number in the file; ``odom_xyt (3,)`` the
    odometry fields of the FLASER line."""

    index: int
    stamp: float
    ranges: np.ndarray
    angles: np.ndarray
    valid: np.ndarray
    points_xy: np.ndarray
    pose_xyt: np.ndarray
    line: int
    odom_xyt: np.ndarray | None = None  # the FLASER odometry fields (None: scan built without them = pose)

    @property
    def n_beams(self) -> int:
        return int(self.ranges.shape[0])


@dataclass(frozen=True)
class CarmenLog:
    """A parsed CARMEN log: laser ``scans`` in file order, ``params`` (name -> value string), the ``ODOM`` stream
    (``odom_stamps (M,)``, ``odom_poses_xyt (M,3)``) and the conventions that were applied."""

    path: str
    scans: tuple[LaserScan, ...]
    params: dict[str, str] = field(default_factory=dict)
    odom_stamps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    odom_poses_xyt: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    laser_offset_x: float = 0.0
    no_return_range: float = np.inf
    n_neff: int = 0

    def __len__(self) -> int:
        return len(self.scans)

    @property
    def odometry_is_real(self) -> bool:
        """False for a log a SLAM run wrote (``NEFF`` lines: its odometry fields are corrected poses)."""
        return self.n_neff == 0

    @property
    def odometry_xyt(self) -> np.ndarray:
        """The log's odometry at each scan ``(N,3)``: the FLASER odometry fields, or, when those are all zero,
        ``ODOM`` lines with increasing stamps exist and the scan stamps are usable, the ODOM poses interpolated at
        the scan times (angles unwrapped; scans outside the ODOM time span take the nearest end)."""
        odo = np.array([s.pose_xyt if s.odom_xyt is None else s.odom_xyt for s in self.scans]).reshape(-1, 3)
        st = self.odom_stamps
        if np.any(odo != 0.0) or len(st) < 2 or not np.all(np.diff(st) > 0) or not self.stamps_usable:
            return odo
        t = self.stamps
        theta = np.unwrap(self.odom_poses_xyt[:, 2])
        out = np.stack([np.interp(t, st, self.odom_poses_xyt[:, 0]), np.interp(t, st, self.odom_poses_xyt[:, 1]),
                        np.interp(t, st, theta)], axis=1)
        out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
        return out

    @property
    def stamps(self) -> np.ndarray:
        """FLASER timestamps ``(N,)`` as printed in the log (may be unusable, see ``stamps_usable``)."""
        return np.array([s.stamp for s in self.scans], dtype=float)

    @property
    def poses_xyt(self) -> np.ndarray:
        """Poses the log gives for the scans ``(N,3)`` (corrected poses in the Radish logs)."""
        return np.array([s.pose_xyt for s in self.scans], dtype=float).reshape(-1, 3)

    @property
    def stamps_usable(self) -> bool:
        """True when the FLASER stamps strictly increase (so they can identify scans)."""
        st = self.stamps
        return len(st) < 2 or bool(np.all(np.diff(st) > 0))

    def scan_times(self) -> np.ndarray:
        """Stamps to use for the scans ``(N,)``: the log's if usable, otherwise the scan index (1 s per scan)."""
        return self.stamps if self.stamps_usable else np.arange(len(self.scans), dtype=float)

    def trajectory(self) -> Trajectory:
        """The log's poses as a :class:`Trajectory` with :meth:`scan_times` stamps."""
        return Trajectory(self.scan_times(), self.poses_xyt)


def beam_angles(n: int, fov_deg: float | None = None, start_deg: float | None = None) -> np.ndarray:
    """Beam angles ``(n,)`` in radians by the convention in the module docstring."""
    if n < 1:
        raise InputError(f"a scan needs at least one beam, got {n}")
    fov = 180.0 if fov_deg is None else float(fov_deg)
    start = -0.5 * fov if start_deg is None else float(start_deg)
    if n == 1:
        return np.array([np.deg2rad(start + 0.5 * fov)])
    step = fov / (n - 1) if n % 2 == 1 else fov / n
    return np.deg2rad(start + step * np.arange(n))


def _open_text(path: Path):
    with open(path, "rb") as fh:
        magic = fh.read(2)
    if magic == b"\x1f\x8b":
        return gzip.open(path, "rt", encoding="latin-1")
    return open(path, "rt", encoding="latin-1")


def _floats(tokens: list[str], path: Path, line: int, what: str) -> np.ndarray:
    try:
        arr = np.array(tokens, dtype=float)
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise InputError(f"{what}: {bad!r} is not a number", path=path, line=line) from None
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{what}: non-finite value", path=path, line=line)
    return arr


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def read_carmen_log(path: str | Path, options: CarmenOptions | None = None) -> CarmenLog:
    """Read a CARMEN log (gzip detected by content). Lines other than FLASER/ODOM/PARAM (``#`` comments, NEFF,
    SYNC, ...) are skipped. Malformed FLASER/ODOM/PARAM lines raise ``InputError`` naming ``file:line``."""
    options = options or CarmenOptions()
    path = Path(path)
    if not path.is_file():
        raise InputError("CARMEN log not found", path=path)
    raw_scans: list[tuple[int, np.ndarray, np.ndarray, float, np.ndarray]] = []  # (line, ranges, pose, stamp, odom)
    n_neff = 0
    params: dict[str, str] = {}
    odom: list[np.ndarray] = []
    try:
        with _open_text(path) as fh:
            for lineno, text in enumerate(fh, start=1):
                if not text.strip() or text.lstrip().startswith("#"):
                    continue
                tokens = text.split()
                tag = tokens[0]
                if tag == "FLASER":
                    raw_scans.append(_parse_flaser(tokens, path, lineno))
                elif tag == "ODOM":
                    if len(tokens) < 8:
                        raise InputError(
                            f"ODOM needs x y theta tv rv accel timestamp, got {len(tokens) - 1} fields",
                            path=path,
                            line=lineno,
                        )
                    odom.append(_floats(tokens[1:8], path, lineno, "ODOM"))
                elif tag == "NEFF":
                    n_neff += 1
                elif tag == "PARAM":
                    if len(tokens) < 3:
                        raise InputError("PARAM needs a name and a value", path=path, line=lineno)
                    params[tokens[1]] = tokens[2]
    except (OSError, EOFError, UnicodeDecodeError, zlib.error) as exc:
        raise InputError(f"cannot read CARMEN log: {exc}", path=path) from None
    if not raw_scans:
        raise InputError("no FLASER lines in the log", path=path)

    offset = options.laser_offset_x
    if offset is None:
        text = params.get("robot_frontlaser_offset", "0")
        try:
            offset = float(text)
        except ValueError:
            raise InputError(f"PARAM robot_frontlaser_offset {text!r} is not a number", path=path) from None
    max_seen = max(float(r.max()) for _, r, _, _, _ in raw_scans)
    no_return = options.no_return_range
    if no_return is None:
        no_return = options.no_return_fraction * max_seen if max_seen > 0 else np.inf

    angle_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    scans = []
    for index, (lineno, ranges, pose, stamp, odom_pose) in enumerate(raw_scans):
        n = len(ranges)
        if n not in angle_cache:
            ang = beam_angles(n, options.fov_deg, options.start_deg)
            ang.setflags(write=False)
            angle_cache[n] = (ang, np.stack([np.cos(ang), np.sin(ang)], axis=1))
        angles, unit = angle_cache[n]
        valid = (ranges >= options.min_range) & (ranges < no_return)
        pts = ranges[valid, None] * unit[valid]
        pts[:, 0] += offset
        for arr in (ranges, valid, pts, pose, odom_pose):
            arr.setflags(write=False)
        scans.append(LaserScan(index, stamp, ranges, angles, valid, pts, pose, lineno, odom_pose))
    odom_arr = np.array(odom, dtype=float).reshape(-1, 7)
    return CarmenLog(
        path=str(path),
        scans=tuple(scans),
        params=params,
        odom_stamps=odom_arr[:, 6].copy(),
        odom_poses_xyt=odom_arr[:, :3].copy(),
        laser_offset_x=float(offset),
        no_return_range=float(no_return),
        n_neff=n_neff,
    )


def _parse_flaser(
    tokens: list[str], path: Path, lineno: int
) -> tuple[int, np.ndarray, np.ndarray, float, np.ndarray]:
    if len(tokens) < 2:
        raise InputError("FLASER line has no beam count", path=path, line=lineno)
    try:
        n = int(tokens[1])
    except ValueError:
        raise InputError(f"FLASER beam count {tokens[1]!r} is not an integer", path=path, line=lineno) from None
    if n < 1:
        raise InputError(f"FLASER beam count must be positive, got {n}", path=path, line=lineno)
    # n ranges, x y theta, odom_x odom_y odom_theta, timestamp (hostname and logger timestamp may follow)
    need = 2 + n + 7
    if len(tokens) < need:
        raise InputError(
            f"FLASER with {n} beams needs {n + 7} numbers after the count, got {len(tokens) - 2}",
            path=path,
            line=lineno,
        )
    values = _floats(tokens[2:need], path, lineno, "FLASER")
    ranges = values[:n].copy()
    if np.any(ranges < 0):
        raise InputError(f"FLASER has a negative range {ranges.min()}", path=path, line=lineno)
    pose = values[n : n + 3].copy()
    return lineno, ranges, pose, float(values[n + 6]), values[n + 3 : n + 6].copy()


def write_carmen_log(
    path: str | Path, scans: list[LaserScan] | tuple[LaserScan, ...], params: dict[str, str] | None = None
) -> Path:
    """Write ``scans`` as FLASER lines (their odometry fields, or the pose again when a scan has none; ``.gz``
    suffix → gzip), PARAMs first.

    Ranges are written with 6 decimals (``%.6f``), poses with 9 significant digits, stamps with ``%.6f``.
    """
    path = Path(path)
    lines = ["# message formats defined: PARAM FLASER\n"]
    for name, value in (params or {}).items():
        lines.append(f"PARAM {name} {value} nohost 0\n")
    for s in scans:
        rng = " ".join(f"{r:.6f}" for r in s.ranges)
        pose = " ".join(f"{v:.9g}" for v in s.pose_xyt)
        odom = pose if s.odom_xyt is None else " ".join(f"{v:.9g}" for v in s.odom_xyt)
        lines.append(f"FLASER {s.n_beams} {rng} {pose} {odom} {s.stamp:.6f} nohost {s.stamp:.6f}\n")
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "wt", encoding="latin-1") as fh:
        fh.writelines(lines)
    return path
