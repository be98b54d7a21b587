"""Reader and writer of the two-sensor rotating-scanner log ``fgslam-hallway-log/1`` (seed paper 002).

A directory:

* ``meta.yaml``: ``format: fgslam-hallway-log/1``, ``sensor:`` (the FMCW model, see
  ``frontends.scanners.radar.FmcwRadarModel.to_mapping``), ``scanner:`` (:class:`ScannerMeta`), optional
  ``simulated: {seed, scene, ...}`` and any other keys (kept).
* ``measurements.csv``: header ``pose,scan,step,t,beta,rig,sensor,range,power_db``; one row per range peak.
  ``pose`` (int, never decreasing) indexes the scan positions, ``scan`` the revolution at that pose (0..), ``step`` the
  encoder step (0..steps_per_rev-1), ``t`` seconds, ``beta`` the rotation angle (rad, platform frame, 0 = the
  platform's x axis, counter-clockwise), ``rig`` 0 = lateration pair / 1 = ASR pair, ``sensor`` 0 or 1 (0 = left
  of the baseline / pointing +offset), ``range`` m, ``power_db`` peak power in dB over the noise floor.
* ``labels.csv`` (optional, simulated logs): header ``object``; row i names the object that contributed most
  power to measurement row i (the simulator's truth; the pipeline uses it only for scoring).
* ``groundtruth.tum`` / ``odometry.tum`` (at least one): one platform pose per ``pose`` index, TUM format.
* ``scene.yaml`` (optional): the true geometry (:class:`HallwayScene`) for map scoring.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from fgslam.config import check_mapping
from fgslam.errors import InputError
from fgslam.io.safe import check_counts, get_number, load_yaml_file, read_text
from fgslam.io.tum import read_tum_trajectory_file, write_tum_trajectory_file
from fgslam.types import Trajectory

__all__ = [
    "HALLWAY_LOG_FORMAT",
    "MEASUREMENT_COLUMNS",
    "ScannerMeta",
    "HallwayScene",
    "HallwayLog",
    "read_hallway_log",
    "write_hallway_log",
    "RIG_LATERATION",
    "RIG_ASR",
]

HALLWAY_LOG_FORMAT = "fgslam-hallway-log/1"
MEASUREMENT_COLUMNS = ("pose", "scan", "step", "t", "beta", "rig", "sensor", "range", "power_db")
_INT_COLUMNS = ("pose", "scan", "step", "rig", "sensor")
RIG_LATERATION = 0
RIG_ASR = 1


@dataclass(frozen=True)
class ScannerMeta:
    """Geometry of the rotating platform. Lateration rig: two sensors ``lateration_baseline`` m apart, both
    facing the rotation direction ``beta``. ASR rig: two sensors ``asr_separation`` m apart (as close as the
    housings allow) facing ``beta ± asr_offset_deg / 2``."""

    steps_per_rev: int = 514
    scans_per_pose: int = 5
    step_period: float = 0.01
    lateration_baseline: float = 0.8
    asr_offset_deg: float = 30.0
    asr_separation: float = 0.04

    def __post_init__(self) -> None:
        if int(self.steps_per_rev) != self.steps_per_rev or self.steps_per_rev < 8:
            raise InputError(f"scanner steps_per_rev must be an integer >= 8, got {self.steps_per_rev}")
        if int(self.scans_per_pose) != self.scans_per_pose or self.scans_per_pose < 1:
            raise InputError(f"scanner scans_per_pose must be an integer >= 1, got {self.scans_per_pose}")
        for name in ("step_period", "lateration_baseline", "asr_offset_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise InputError(f"scanner {name} must be a positive number, got {v!r}")
        if not (np.isfinite(self.asr_separation) and self.asr_separation >= 0):
            raise InputError(f"scanner asr_separation must be >= 0, got {self.asr_separation!r}")

    @property
    def step_angle(self) -> float:
        """Rotation per encoder step (rad); 360° / 514 ≈ 0.70°."""
        return 2.0 * np.pi / self.steps_per_rev

    def to_mapping(self) -> dict:
        return {
            "steps_per_rev": int(self.steps_per_rev),
            "scans_per_pose": int(self.scans_per_pose),
            "step_period": float(self.step_period),
            "lateration_baseline": float(self.lateration_baseline),
            "asr_offset_deg": float(self.asr_offset_deg),
            "asr_separation": float(self.asr_separation),
        }

    @classmethod
    def from_mapping(cls, data: object, source: object = "scanner") -> "ScannerMeta":
        check_mapping(data, set(cls().to_mapping()), "scanner", source)
        kw = {}
        for k in data:
            integer = k in ("steps_per_rev", "scans_per_pose")
            kw[k] = get_number(data, k, "scanner", source, integer=integer, positive=integer)
            if integer and kw[k] > 100_000:  # a scanner step table / repeat count, not a memory bomb
                raise InputError(f"field 'scanner.{k}' = {kw[k]} is implausibly large (at most 100000)", path=source)
        try:
            return cls(**kw)
        except InputError as exc:
            raise InputError(str(exc), path=source) from None


@dataclass(frozen=True)
class HallwayScene:
    """True 2D geometry of a scene: wall-like ``segments_xy (S,4)`` rows ``[x1, y1, x2, y2]`` with their object
    names and materials, and point targets ``points_xyz (P,3)`` (z = height above the scan plane) with names,
    RCS (dBsm) and Swerling case names. ``materials`` maps a material to ``{reflectivity_db, exponent, swerling}``:
    RCS per metre of surface at normal incidence (dB m²/m) and the exponent of ``cos(incidence)``; optional
    ``occludes`` (default true; false for glass, which the radar sees through) and ``bounce_loss_db`` (the loss of
    one specular bounce, for the simulator's double reflections)."""

    name: str
    segments_xy: np.ndarray
    segment_objects: tuple[str, ...]
    segment_materials: tuple[str, ...]
    points_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    point_objects: tuple[str, ...] = ()
    point_rcs_dbsm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    point_swerling: tuple[str, ...] = ()
    materials: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        seg = np.asarray(self.segments_xy, dtype=float).reshape(-1, 4)
        pts = np.asarray(self.points_xyz, dtype=float).reshape(-1, 3)
        rcs = np.asarray(self.point_rcs_dbsm, dtype=float).reshape(-1)
        if not (len(self.segment_objects) == len(self.segment_materials) == len(seg)):
            raise InputError("scene: segments, segment_objects and segment_materials differ in length")
        if not (len(self.point_objects) == len(self.point_swerling) == len(rcs) == len(pts)):
            raise InputError("scene: points, point_objects, point_rcs_dbsm and point_swerling differ in length")
        if not (np.all(np.isfinite(seg)) and np.all(np.isfinite(pts)) and np.all(np.isfinite(rcs))):
            raise InputError("scene: geometry contains NaN or inf")
        missing = set(self.segment_materials) - set(self.materials)
        if missing:
            raise InputError(f"scene: materials {sorted(missing)} used by segments are not defined")
        for arr in (seg, pts, rcs):
            arr.setflags(write=False)
        object.__setattr__(self, "segments_xy", seg)
        object.__setattr__(self, "points_xyz", pts)
        object.__setattr__(self, "point_rcs_dbsm", rcs)
        object.__setattr__(self, "segment_objects", tuple(map(str, self.segment_objects)))
        object.__setattr__(self, "segment_materials", tuple(map(str, self.segment_materials)))
        object.__setattr__(self, "point_objects", tuple(map(str, self.point_objects)))
        object.__setattr__(self, "point_swerling", tuple(map(str, self.point_swerling)))

    @property
    def occluding_segments_xy(self) -> np.ndarray:
        """The segments that block the radar ``(S',4)``: all but those of a material with ``occludes: false``."""
        keep = [bool(self.materials.get(m, {}).get("occludes", True)) for m in self.segment_materials]
        return self.segments_xy[np.asarray(keep, dtype=bool)] if keep else self.segments_xy

    @property
    def object_names(self) -> tuple[str, ...]:
        """Sorted unique object names (their index is the integer label used by the simulator)."""
        return tuple(sorted(set(self.segment_objects) | set(self.point_objects)))

    def to_mapping(self) -> dict:
        return {
            "name": self.name,
            "materials": {k: dict(v) for k, v in self.materials.items()},
            "segments": [
                {"object": o, "material": m, "xy": [float(v) for v in s]}
                for s, o, m in zip(self.segments_xy, self.segment_objects, self.segment_materials)
            ],
            "points": [
                {"object": o, "xyz": [float(v) for v in p], "rcs_dbsm": float(r), "swerling": w}
                for p, o, r, w in zip(self.points_xyz, self.point_objects, self.point_rcs_dbsm, self.point_swerling)
            ],
        }

    @classmethod
    def from_mapping(cls, data: object, source: object = "scene") -> "HallwayScene":
        if not isinstance(data, dict):
            raise InputError("scene file must hold a mapping", path=source)
        try:
            segs = data.get("segments") or []
            pts = data.get("points") or []
            return cls(
                name=str(data.get("name", "scene")),
                segments_xy=np.array([s["xy"] for s in segs], dtype=float).reshape(-1, 4),
                segment_objects=tuple(s["object"] for s in segs),
                segment_materials=tuple(s["material"] for s in segs),
                points_xyz=np.array([p["xyz"] for p in pts], dtype=float).reshape(-1, 3),
                point_objects=tuple(p["object"] for p in pts),
                point_rcs_dbsm=np.array([p["rcs_dbsm"] for p in pts], dtype=float),
                point_swerling=tuple(p["swerling"] for p in pts),
                materials=dict(data.get("materials") or {}),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"scene: bad segment or point entry ({type(exc).__name__}: {exc})", path=source) from None
        except InputError as exc:
            raise InputError(str(exc), path=source) from None


@dataclass(frozen=True)
class HallwayLog:
    """A scanner log in memory. ``columns`` maps every name of :data:`MEASUREMENT_COLUMNS` to an ``(M,)`` array;
    ``groundtruth``/``odometry`` hold one pose per pose index (``n_poses`` rows)."""

    columns: dict
    sensor: dict
    scanner: ScannerMeta = ScannerMeta()
    groundtruth: Trajectory | None = None
    odometry: Trajectory | None = None
    labels: np.ndarray | None = None
    scene: HallwayScene | None = None
    meta_extra: dict = field(default_factory=dict)
    source: str | None = None

    def __post_init__(self) -> None:
        cols = {}
        missing = [c for c in MEASUREMENT_COLUMNS if c not in self.columns]
        if missing:
            raise InputError(f"measurements miss columns {missing}", path=self.source)
        n = len(np.asarray(self.columns["pose"]).reshape(-1))
        for c in MEASUREMENT_COLUMNS:
            a = np.asarray(self.columns[c]).reshape(-1)
            if len(a) != n:
                raise InputError(f"column {c!r} has {len(a)} rows, expected {n}", path=self.source)
            a = a.astype(np.int64) if c in _INT_COLUMNS else a.astype(float)
            a.setflags(write=False)
            cols[c] = a
        object.__setattr__(self, "columns", cols)
        self._validate()
        if self.labels is not None:
            lab = np.asarray(self.labels).astype(str).reshape(-1)
            if len(lab) != n:
                raise InputError(f"labels has {len(lab)} rows but measurements {n}", path=self.source)
            lab.setflags(write=False)
            object.__setattr__(self, "labels", lab)

    def _validate(self) -> None:
        c = self.columns
        src = self.source

        def bad(mask: np.ndarray, what: str) -> None:
            if np.any(mask):
                row = int(np.argmax(mask))
                raise InputError(f"{what} (row {row + 1})", path=src, line=row + 2 if src else None)

        bad(c["pose"] < 0, "pose must be >= 0")
        if len(c["pose"]) > 1:
            bad(np.concatenate([[False], np.diff(c["pose"]) < 0]), "pose must never decrease")
        bad((c["scan"] < 0) | (c["scan"] >= self.scanner.scans_per_pose), "scan outside 0..scans_per_pose-1")
        bad((c["step"] < 0) | (c["step"] >= self.scanner.steps_per_rev), "step outside 0..steps_per_rev-1")
        bad((c["rig"] != RIG_LATERATION) & (c["rig"] != RIG_ASR), "rig must be 0 (lateration) or 1 (asr)")
        bad((c["sensor"] != 0) & (c["sensor"] != 1), "sensor must be 0 or 1")
        bad(~np.isfinite(c["range"]) | (c["range"] <= 0), "range must be finite and > 0")
        for name in ("t", "beta", "power_db"):
            bad(~np.isfinite(c[name]), f"{name} must be finite")
        if self.groundtruth is None and self.odometry is None:
            raise InputError("a hallway log needs groundtruth.tum or odometry.tum (one pose per pose index)", path=src)
        if self.groundtruth is not None and self.odometry is not None and len(self.groundtruth) != len(self.odometry):
            raise InputError(
                f"groundtruth has {len(self.groundtruth)} poses but odometry has {len(self.odometry)}", path=src
            )
        if self.n_rows and int(c["pose"].max()) >= self.n_poses:
            raise InputError(
                f"pose index {int(c['pose'].max())} has no trajectory pose (trajectories hold {self.n_poses})", path=src
            )

    @property
    def n_rows(self) -> int:
        return len(self.columns["pose"])

    @property
    def n_poses(self) -> int:
        """Number of scan positions: the trajectory length, else 1 + the largest pose index."""
        for tr in (self.groundtruth, self.odometry):
            if tr is not None:
                return len(tr)
        return int(self.columns["pose"].max()) + 1 if self.n_rows else 0

    def rows(self, rig: int | None = None, pose: int | None = None) -> np.ndarray:
        """Boolean mask of the rows of one rig and/or pose."""
        m = np.ones(self.n_rows, dtype=bool)
        if rig is not None:
            m &= self.columns["rig"] == rig
        if pose is not None:
            m &= self.columns["pose"] == pose
        return m


# ---------------------------------------------------------------------------------------------------- writing
def write_hallway_log(path: str | Path, log: HallwayLog) -> Path:
    """Write ``log`` to directory ``path`` (created). Does not protect existing files: callers use
    ``fgslam.outputs.prepare_output_dir`` first."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    meta = {"format": HALLWAY_LOG_FORMAT, "sensor": dict(log.sensor), "scanner": log.scanner.to_mapping()}
    meta.update({k: v for k, v in log.meta_extra.items() if k != "counts"})
    meta["counts"] = {"rows": int(log.n_rows)}  # last: a cut meta.yaml lacks it
    (path / "meta.yaml").write_text(yaml.safe_dump(meta, sort_keys=False), encoding="utf-8")
    c = log.columns
    buf = io.StringIO()
    buf.write(",".join(MEASUREMENT_COLUMNS) + "\n")
    if log.n_rows:
        table = np.column_stack([c[k] for k in MEASUREMENT_COLUMNS])
        np.savetxt(buf, table, delimiter=",", fmt=["%d", "%d", "%d", "%.6f", "%.7f", "%d", "%d", "%.5f", "%.3f"])
    (path / "measurements.csv").write_text(buf.getvalue(), encoding="utf-8")
    if log.labels is not None:
        (path / "labels.csv").write_text("object\n" + "".join(f"{s}\n" for s in log.labels), encoding="utf-8")
    if log.groundtruth is not None:
        write_tum_trajectory_file(path / "groundtruth.tum", log.groundtruth)
    if log.odometry is not None:
        write_tum_trajectory_file(path / "odometry.tum", log.odometry)
    if log.scene is not None:
        (path / "scene.yaml").write_text(yaml.safe_dump(log.scene.to_mapping(), sort_keys=False), encoding="utf-8")
    return path


# ---------------------------------------------------------------------------------------------------- reading
def _read_yaml(path: Path) -> object:
    return load_yaml_file(path)


def _read_measurements(path: Path) -> dict:
    if not path.exists():
        raise InputError("measurements.csv not found", path=path)
    text = read_text(path)
    header = text.split("\n", 1)[0].strip()
    names = tuple(h.strip() for h in header.split(","))
    if names != MEASUREMENT_COLUMNS:
        raise InputError(f"header must be {','.join(MEASUREMENT_COLUMNS)!r}, got {header[:200]!r}", path=path, line=1)
    try:
        table = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1, ndmin=2, dtype=float)
    except ValueError:
        _locate_bad_row(path, text)
        raise
    if table.size == 0:
        table = np.zeros((0, len(names)))
    if table.shape[1] != len(names):
        raise InputError(f"expected {len(names)} fields per row, got {table.shape[1]}", path=path, line=2)
    cols = {}
    for i, name in enumerate(names):
        a = table[:, i]
        if name in _INT_COLUMNS:
            nonint = ~np.isfinite(a) | (a != np.round(a))
            if np.any(nonint):
                row = int(np.argmax(nonint))
                raise InputError(f"field {name!r} must be an integer, got {a[row]!r}", path=path, line=row + 2)
        cols[name] = a
    return cols


def _locate_bad_row(path: Path, text: str) -> None:
    """Raise an InputError naming the first line that ``np.loadtxt`` could not parse."""
    for lineno, line in enumerate(text.splitlines()[1:], start=2):
        if not line.strip():
            continue
        parts = line.rstrip("\n").split(",")
        if len(parts) != len(MEASUREMENT_COLUMNS):
            raise InputError(f"expected {len(MEASUREMENT_COLUMNS)} fields, got {len(parts)}", path=path, line=lineno)
        for name, v in zip(MEASUREMENT_COLUMNS, parts):
            try:
                float(v)
            except ValueError:
                raise InputError(f"field {name!r} is not a number: {v!r}", path=path, line=lineno) from None
    raise InputError("unparseable measurements", path=path)


def read_hallway_log(path: str | Path) -> HallwayLog:
    """Read a ``fgslam-hallway-log/1`` directory; any problem is an ``InputError`` naming file, line and field."""
    path = Path(path)
    meta_path = path / "meta.yaml"
    if not meta_path.is_file():
        raise InputError("hallway log has no meta.yaml", path=path)
    meta = _read_yaml(meta_path)
    if not isinstance(meta, dict):
        raise InputError("meta.yaml must hold a mapping", path=meta_path)
    if meta.get("format") != HALLWAY_LOG_FORMAT:
        raise InputError(f"format must be {HALLWAY_LOG_FORMAT!r}, got {meta.get('format')!r}", path=meta_path)
    sensor = meta.get("sensor")
    if not isinstance(sensor, dict):
        raise InputError("meta.yaml needs a 'sensor' mapping", path=meta_path)
    scanner = ScannerMeta.from_mapping(meta.get("scanner", {}), source=meta_path)
    extra = {k: v for k, v in meta.items() if k not in ("format", "sensor", "scanner", "counts")}
    meas_path = path / "measurements.csv"
    cols = _read_measurements(meas_path)
    check_counts(meta, {"rows": len(cols["pose"])}, meta_path, meas_path, "a truncated measurements.csv")
    # .exists(): a directory in place of a file is an error, not "absent"
    gt = read_tum_trajectory_file(path / "groundtruth.tum") if (path / "groundtruth.tum").exists() else None
    odo = read_tum_trajectory_file(path / "odometry.tum") if (path / "odometry.tum").exists() else None
    labels = None
    lab_path = path / "labels.csv"
    if lab_path.exists():
        lines = read_text(lab_path).splitlines()
        if not lines or lines[0].strip() != "object":
            raise InputError("labels.csv header must be 'object'", path=lab_path, line=1)
        labels = np.array([s.strip() for s in lines[1:]], dtype=str)
        if np.any(labels == ""):
            raise InputError("empty object label", path=lab_path, line=int(np.argmax(labels == "")) + 2)
    scene = None
    scene_path = path / "scene.yaml"
    if scene_path.exists():
        scene = HallwayScene.from_mapping(_read_yaml(scene_path), source=scene_path)
    return HallwayLog(
        columns=cols, sensor=sensor, scanner=scanner, groundtruth=gt, odometry=odo, labels=labels,
        scene=scene, meta_extra=extra, source=str(meas_path),
    )
