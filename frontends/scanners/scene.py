"""Scenes of seed paper 002 (an office with a corner reflector, radiators and lamps; a 2 m wide hallway with a curve
at 20 m) and their geometry helpers: scatterer sampling, line-of-sight, distance to the true walls."""

from __future__ import annotations

import numpy as np

from fgslam.errors import InputError
from fgslam.io.hallwaylog import HallwayScene

__all__ = [
    "MATERIALS",
    "corner_reflector_rcs_dbsm",
    "office_scene",
    "hallway_scene",
    "hallway_poses",
    "sample_scatterers",
    "visible_from",
    "distance_to_segments",
    "segment_points",
]

# reflectivity_db: RCS per metre of surface at normal incidence (dB m^2/m); exponent of cos(incidence);
# swerling: fluctuation case name (frontends.scanners.radar.Swerling values)
MATERIALS: dict[str, dict] = {
    "plaster": {"reflectivity_db": 2.0, "exponent": 6.0, "swerling": "swerling2"},
    "metal": {"reflectivity_db": 14.0, "exponent": 2.0, "swerling": "swerling4"},
    "wood": {"reflectivity_db": -2.0, "exponent": 4.0, "swerling": "swerling2"},
}


def corner_reflector_rcs_dbsm(edge: float, wavelength: float) -> float:
    """Peak RCS of a triangular trihedral corner reflector, ``4π a⁴ / (3 λ²)``, in dBsm."""
    return float(10.0 * np.log10(4.0 * np.pi * edge**4 / (3.0 * wavelength**2)))


class _Segments:
    """Wall segments ``[x0, y0, x1, y1]`` collected with the object and material of each."""

    def __init__(self) -> None:
        self.rows: list[list[float]] = []
        self.objects: list[str] = []
        self.materials: list[str] = []

    def add(self, rows: list[list[float]], obj: str, mat: str) -> None:
        self.rows.extend(rows)
        self.objects.extend([obj] * len(rows))
        self.materials.extend([mat] * len(rows))


def _rect(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    return [[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]]


def office_scene(reflector_xy: tuple[float, float] | None = (2.5, 1.0), wavelength: float = 0.0125) -> HallwayScene:
    """A 7 m x 5 m office (origin at its centre): plaster walls, two metal radiators under the window (y = -2.5),
    a metal cabinet, a computer tower, ceiling lamps (1.0 m above the scan plane) and an aluminium trihedral corner
    reflector (10 cm edge, Swerling 0) at ``reflector_xy`` (None: no reflector)."""
    walls = _Segments()
    add = walls.add

    add(_rect(-3.5, -2.5, 3.5, 2.5), "walls", "plaster")
    add([[-2.4, -2.35, -1.2, -2.35]], "radiator_1", "metal")
    add([[0.6, -2.35, 1.8, -2.35]], "radiator_2", "metal")
    add(_rect(-3.4, 1.2, -2.8, 2.4), "cabinet", "metal")
    add(_rect(2.6, -2.3, 2.8, -1.8), "computer", "metal")
    pts = [[-1.5, 0.8, 1.0], [1.5, 0.8, 1.0], [-1.5, -0.8, 1.0], [1.5, -0.8, 1.0]]
    pobj = [f"lamp_{i}" for i in range(len(pts))]
    prcs = [0.0] * len(pts)
    psw = ["swerling1"] * len(pts)
    if reflector_xy is not None:
        pts.append([float(reflector_xy[0]), float(reflector_xy[1]), 0.0])
        pobj.append("corner_reflector")
        prcs.append(corner_reflector_rcs_dbsm(0.10, wavelength))
        psw.append("swerling0")
    return HallwayScene(
        name="office",
        segments_xy=np.asarray(walls.rows),
        segment_objects=tuple(walls.objects),
        segment_materials=tuple(walls.materials),
        points_xyz=np.asarray(pts),
        point_objects=tuple(pobj),
        point_rcs_dbsm=np.asarray(prcs),
        point_swerling=tuple(psw),
        materials={k: dict(MATERIALS[k]) for k in ("plaster", "metal")},
    )


def hallway_scene(length: float = 20.0, branch: float = 8.0, width: float = 2.0) -> HallwayScene:
    """The paper's Fig. 7 hallway: ``width`` m wide, straight along +x for ``length`` m, then a 90° left curve
    into a ``branch`` m leg along +y. Plaster walls with door recesses (wood doors 0.25 m behind the wall line),
    metal radiators on the walls and ceiling lamps 1.2 m above the scan plane on the centre line."""
    h = width / 2.0
    walls = _Segments()
    add = walls.add

    # right (south) wall y = -h from x = -1 to length + h, with door recesses
    doors_r = [(5.0, 6.0), (13.0, 14.0)]
    doors_l = [(9.0, 10.0)]
    xs = [-1.0]
    for a, b in doors_r:
        xs += [a, b]
    xs.append(length + h)
    for i in range(0, len(xs), 2):
        add([[xs[i], -h, xs[i + 1], -h]], "wall_right", "plaster")
    for k, (a, b) in enumerate(doors_r):
        add([[a, -h, a, -h - 0.25], [b, -h - 0.25, b, -h]], "wall_right", "plaster")
        add([[a, -h - 0.25, b, -h - 0.25]], f"door_r{k}", "wood")
    # outer wall of the curve, x = length + h from y = -h to branch
    add([[length + h, -h, length + h, branch]], "wall_right", "plaster")
    # left (north) wall y = +h from x = -1 to length - h, with a door
    xs = [-1.0]
    for a, b in doors_l:
        xs += [a, b]
    xs.append(length - h)
    for i in range(0, len(xs), 2):
        add([[xs[i], h, xs[i + 1], h]], "wall_left", "plaster")
    for k, (a, b) in enumerate(doors_l):
        add([[a, h, a, h + 0.25], [b, h + 0.25, b, h]], "wall_left", "plaster")
        add([[a, h + 0.25, b, h + 0.25]], f"door_l{k}", "wood")
    # inner wall of the curve, x = length - h from y = h to branch
    add([[length - h, h, length - h, branch]], "wall_left", "plaster")
    # end walls
    add([[-1.0, -h, -1.0, h]], "wall_end", "plaster")
    add([[length - h, branch, length + h, branch]], "wall_end", "plaster")
    # radiators 8 cm in front of the walls
    add([[2.0, h - 0.08, 3.0, h - 0.08]], "radiator_1", "metal")
    add([[16.0, -h + 0.08, 17.0, -h + 0.08]], "radiator_2", "metal")
    add([[length + h - 0.08, 3.0, length + h - 0.08, 4.0]], "radiator_3", "metal")
    lamps = [[x, 0.0, 1.2] for x in np.arange(1.5, length, 4.0)] + [[length, y, 1.2] for y in (2.5, 6.5)]
    return HallwayScene(
        name="hallway",
        segments_xy=np.asarray(walls.rows),
        segment_objects=tuple(walls.objects),
        segment_materials=tuple(walls.materials),
        points_xyz=np.asarray(lamps, dtype=float),
        point_objects=tuple(f"lamp_{i}" for i in range(len(lamps))),
        point_rcs_dbsm=np.full(len(lamps), -3.0),
        point_swerling=tuple(["swerling1"] * len(lamps)),
        materials={k: dict(MATERIALS[k]) for k in ("plaster", "metal", "wood")},
    )


def hallway_poses(length: float = 20.0, branch: float = 8.0, spacing: float = 1.5) -> np.ndarray:
    """Known scan poses ``(N,3)`` along the hallway centre line: along +x to the curve, then along +y."""
    xs = np.arange(1.0, length + 1e-9, spacing)
    leg1 = np.column_stack([xs, np.zeros_like(xs), np.zeros_like(xs)])
    ys = np.arange(spacing, branch - 1.0 + 1e-9, spacing)
    leg2 = np.column_stack([np.full_like(ys, length), ys, np.full_like(ys, np.pi / 2)])
    return np.vstack([leg1, leg2])


def segment_points(segments_xy: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``spacing`` m along each segment (cell-centred) and the index of their segment."""
    seg = np.asarray(segments_xy, dtype=float).reshape(-1, 4)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    n = np.maximum(np.round(length / spacing).astype(int), 1)
    idx = np.repeat(np.arange(len(seg)), n)
    starts = np.cumsum(n) - n
    frac = (np.arange(n.sum()) - np.repeat(starts, n) + 0.5) / np.repeat(n, n)
    p0 = seg[idx, :2]
    p1 = seg[idx, 2:]
    return p0 + frac[:, None] * (p1 - p0), idx


def sample_scatterers(scene: HallwayScene, spacing: float = 0.05) -> dict[str, np.ndarray]:
    """Discretise the scene into scatterers: ``xy (Q,2)``, ``z (Q,)``, unit ``normal (Q,2)`` (zero for points),
    ``rcs_db (Q,)`` (patch RCS at normal incidence, dBsm), ``exponent (Q,)``, ``swerling`` names ``(Q,)`` and
    integer ``label (Q,)`` = index into ``scene.object_names``."""
    names = {n: i for i, n in enumerate(scene.object_names)}
    xy, seg_idx = segment_points(scene.segments_xy, spacing)
    seg = scene.segments_xy[seg_idx]
    d = seg[:, 2:] - seg[:, :2]
    length = np.hypot(d[:, 0], d[:, 1])
    normal = np.column_stack([-d[:, 1], d[:, 0]]) / length[:, None]
    n_per = np.bincount(seg_idx, minlength=len(scene.segments_xy))
    ds = (np.hypot(*(scene.segments_xy[:, 2:] - scene.segments_xy[:, :2]).T) / np.maximum(n_per, 1))[seg_idx]
    mats = [scene.materials[scene.segment_materials[i]] for i in seg_idx]
    refl = np.array([float(m["reflectivity_db"]) for m in mats])
    expo = np.array([float(m["exponent"]) for m in mats])
    sw = np.array([str(m["swerling"]) for m in mats])
    lab = np.array([names[scene.segment_objects[i]] for i in seg_idx], dtype=np.int64)
    pts = scene.points_xyz
    return {
        "xy": np.vstack([xy, pts[:, :2]]),
        "z": np.concatenate([np.zeros(len(xy)), pts[:, 2]]),
        "normal": np.vstack([normal, np.zeros((len(pts), 2))]),
        "rcs_db": np.concatenate([refl + 10.0 * np.log10(ds), scene.point_rcs_dbsm]),
        "exponent": np.concatenate([expo, np.zeros(len(pts))]),
        "swerling": np.concatenate([sw, np.array(scene.point_swerling, dtype=str)]),
        "label": np.concatenate([lab, np.array([names[o] for o in scene.point_objects], dtype=np.int64)]),
    }


def visible_from(origin_xy: np.ndarray, targets_xy: np.ndarray, segments_xy: np.ndarray, eps: float = 0.02) -> np.ndarray:
    """Line of sight from ``origin_xy (2,)`` to each of ``targets_xy (Q,2)``: True when the segment from the origin
    to a point ``eps`` m short of the target crosses no scene segment."""
    o = np.asarray(origin_xy, dtype=float).reshape(2)
    t = np.asarray(targets_xy, dtype=float).reshape(-1, 2)
    v = t - o
    dist = np.hypot(v[:, 0], v[:, 1])
    t_short = o + v * (np.maximum(dist - eps, 0.0) / np.maximum(dist, 1e-12))[:, None]
    seg = np.asarray(segments_xy, dtype=float).reshape(-1, 4)
    a, b = seg[:, :2], seg[:, 2:]
    r = t_short - o  # (Q,2)
    s = b - a  # (S,2)
    denom = r[:, None, 0] * s[None, :, 1] - r[:, None, 1] * s[None, :, 0]
    qp = a[None, :, :] - o[None, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (qp[..., 0] * s[None, :, 1] - qp[..., 1] * s[None, :, 0]) / denom
        w = (qp[..., 0] * r[:, None, 1] - qp[..., 1] * r[:, None, 0]) / denom
    hit = (np.abs(denom) > 1e-12) & (u > 0) & (u < 1) & (w >= 0) & (w <= 1)
    return ~np.any(hit, axis=1)


def distance_to_segments(points_xy: np.ndarray, segments_xy: np.ndarray, chunk: int = 20000) -> np.ndarray:
    """Euclidean distance of each of ``points_xy (N,2)`` to the nearest of ``segments_xy (S,4)``."""
    p = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    seg = np.asarray(segments_xy, dtype=float).reshape(-1, 4)
    if len(seg) == 0:
        raise InputError("no segments to measure distances to")
    a, d = seg[:, :2], seg[:, 2:] - seg[:, :2]
    dd = np.maximum(np.sum(d * d, axis=1), 1e-18)
    out = np.empty(len(p))
    for i in range(0, len(p), chunk):  # chunks bound the (chunk, S) temporaries
        q = p[i : i + chunk, None, :] - a[None]
        tt = np.clip(np.sum(q * d[None], axis=2) / dd[None], 0.0, 1.0)
        e = q - tt[..., None] * d[None]
        out[i : i + chunk] = np.sqrt(np.min(np.sum(e * e, axis=2), axis=1))
    return out
