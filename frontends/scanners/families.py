"""Named scene families for the two-sensor scanners (issue 17), each a scene generator with seed-drawn variations,
scan poses, simulator physics switches and a tuned-on / held-out role.

Thresholds and defaults of the scanner front-ends and SLAM may be chosen on the TUNED families only (the physics of
the original simulator: the paper's 2 m plaster hallway and a plaster office); results are reported on the HELD-OUT
families, which add physics the defaults never saw: other widths and wall materials, metal studs behind the
plaster, metal door frames, glass partitions (transparent to the radar, weak and specular), pillars that occlude,
metal clutter, a -22 dB antenna sidelobe floor (instead of -30 dB), double reflections off the walls (multipath) and
specular walls. Every family draws sensor 1's boresight error and gain mismatch (unknown to the front-end) from
the seed.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from fgslam.errors import InputError
from fgslam.io.hallwaylog import HallwayScene
from frontends.scanners.scene import MATERIALS, _rect, _Segments

__all__ = ["Role", "Family", "FAMILIES", "family", "family_scene", "EXTRA_MATERIALS"]

# glass: weak, very specular and transparent to the radar (does not occlude); concrete: strong; specular plaster
EXTRA_MATERIALS: dict[str, dict] = {
    "glass": {"reflectivity_db": -6.0, "exponent": 30.0, "swerling": "swerling1", "occludes": False},
    "concrete": {"reflectivity_db": 5.0, "exponent": 6.0, "swerling": "swerling2"},
    "specular_plaster": {"reflectivity_db": 3.0, "exponent": 16.0, "swerling": "swerling2"},
}


class Role(enum.Enum):
    TUNED = "tuned-on"
    HELD_OUT = "held-out"


@dataclass(frozen=True)
class Family:
    """A scene family: ``kind`` (hallway or room), its ``role``, the ``seeds`` reported, and the physics switches
    passed to the simulator (``multipath``, ``beam_floor_db``)."""

    name: str
    kind: str
    role: Role
    seeds: tuple[int, ...]
    multipath: bool
    beam_floor_db: float
    description: str


FAMILIES: tuple[Family, ...] = (
    Family("hallway_2m_plaster", "hallway", Role.TUNED, (1, 2), False, -30.0,
           "paper Fig. 7: 2 m plaster hallway, 90° curve, wood doors, radiators, lamps above the plane"),
    Family("office_plaster", "room", Role.TUNED, (1, 2), False, -30.0,
           "7 x 5 m plaster office, radiators, cabinet, lamps"),
    Family("hallway_1.5m_studs_frames", "hallway", Role.HELD_OUT, (101, 102), True, -22.0,
           "1.5 m hallway, specular plaster on metal studs (0.6 m), metal door frames, multipath, -22 dB sidelobes"),
    Family("hallway_3m_concrete_glass", "hallway", Role.HELD_OUT, (101, 102), True, -22.0,
           "3 m hallway, concrete left wall, glass partition right, pillars, multipath, -22 dB sidelobes"),
    Family("lobby_14x10_pillars_glass", "room", Role.HELD_OUT, (101, 102), True, -22.0,
           "14 x 10 m lobby: glass front, 6 concrete pillars, metal clutter, lamps, multipath, -22 dB sidelobes"),
    Family("room_8x6_clutter", "room", Role.HELD_OUT, (101, 102), True, -22.0,
           "8 x 6 m room with specular plaster walls, metal cabinets and boxes, studs, multipath"),
)


def family(name: str) -> Family:
    for f in FAMILIES:
        if f.name == name:
            return f
    raise InputError(f"unknown scene family {name!r}; known: {[f.name for f in FAMILIES]}")


def _materials(*names: str) -> dict:
    table = {**MATERIALS, **EXTRA_MATERIALS}
    return {n: dict(table[n]) for n in names}


def _studs(x0: float, x1: float, y: float, inward: float, spacing: float = 0.6) -> list[list[float]]:
    """Metal studs behind the plaster every ``spacing`` m along a wall ``y`` from ``x0`` to ``x1``, placed 2 cm on
    the room side of the wall line (their echo through the plaster)."""
    return [[x, y + 0.02 * inward, 0.0] for x in np.arange(x0 + 0.3, x1 - 0.2, spacing)]


def _hallway(width: float, length: float, branch: float, wall_mat: dict, doors_r, doors_l, frames: bool,
             studs: bool, pillars: list, rng: np.random.Generator) -> tuple[_Segments, list, list, list, list]:
    """A hallway along +x with a 90° left curve (as ``scene.hallway_scene``) with per-side wall materials."""
    h = width / 2.0
    w = _Segments()
    pts, pobj, prcs, psw = [], [], [], []
    right_mat, left_mat = wall_mat["right"], wall_mat["left"]
    xs = [-1.0]
    for a, b in doors_r:
        xs += [a, b]
    xs.append(length + h)
    for i in range(0, len(xs), 2):
        w.add([[xs[i], -h, xs[i + 1], -h]], "wall_right", right_mat)
    for k, (a, b) in enumerate(doors_r):
        w.add([[a, -h, a, -h - 0.25], [b, -h - 0.25, b, -h]], f"frame_r{k}" if frames else "wall_right", "metal" if frames else right_mat)
        w.add([[a, -h - 0.25, b, -h - 0.25]], f"door_r{k}", "wood")
    w.add([[length + h, -h, length + h, branch]], "wall_right", right_mat)
    xs = [-1.0]
    for a, b in doors_l:
        xs += [a, b]
    xs.append(length - h)
    for i in range(0, len(xs), 2):
        w.add([[xs[i], h, xs[i + 1], h]], "wall_left", left_mat)
    for k, (a, b) in enumerate(doors_l):
        w.add([[a, h, a, h + 0.25], [b, h + 0.25, b, h]], f"frame_l{k}" if frames else "wall_left", "metal" if frames else left_mat)
        w.add([[a, h + 0.25, b, h + 0.25]], f"door_l{k}", "wood")
    w.add([[length - h, h, length - h, branch]], "wall_left", left_mat)
    w.add([[-1.0, -h, -1.0, h]], "wall_end", "plaster")
    w.add([[length - h, branch, length + h, branch]], "wall_end", "plaster")
    for k, (cx, cy) in enumerate(pillars):
        w.add(_rect(cx - 0.2, cy - 0.2, cx + 0.2, cy + 0.2), f"pillar_{k}", "concrete")
    if studs:
        for x0, x1, y, inward, name in ((-1.0, length + h, -h, 1.0, "studs_right"), (-1.0, length - h, h, -1.0, "studs_left")):
            s = _studs(x0, x1, y, inward)
            pts += s
            pobj += [name] * len(s)
            prcs += list(rng.uniform(-12.0, -6.0, len(s)))
            psw += ["swerling3"] * len(s)
    lamps = [[x, 0.0, 1.2] for x in np.arange(1.5, length, 4.0)]
    pts += lamps
    pobj += [f"lamp_{i}" for i in range(len(lamps))]
    prcs += [-3.0] * len(lamps)
    psw += ["swerling1"] * len(lamps)
    return w, pts, pobj, prcs, psw


def _hallway_poses(length: float, branch: float, spacing: float) -> np.ndarray:
    xs = np.arange(1.0, length + 1e-9, spacing)
    leg1 = np.column_stack([xs, np.zeros_like(xs), np.zeros_like(xs)])
    ys = np.arange(spacing, branch - 1.0 + 1e-9, spacing)
    leg2 = np.column_stack([np.full_like(ys, length), ys, np.full_like(ys, np.pi / 2)])
    return np.vstack([leg1, leg2])


def _room(wx: float, wy: float, wall: str, rng: np.random.Generator, pillars: int, clutter: int, glass_front: bool,
          studs: bool) -> tuple[_Segments, list, list, list, list]:
    """A ``wx`` x ``wy`` room with its origin at the lower-left corner."""
    w = _Segments()
    pts, pobj, prcs, psw = [], [], [], []
    if glass_front:
        w.add([[0.0, 0.0, wx, 0.0]], "glass_front", "glass")
        w.add([[wx, 0.0, wx, wy], [wx, wy, 0.0, wy], [0.0, wy, 0.0, 0.0]], "walls", wall)
    else:
        w.add(_rect(0.0, 0.0, wx, wy), "walls", wall)
    if studs:
        s = _studs(0.0, wx, wy, -1.0)
        pts += s
        pobj += ["studs"] * len(s)
        prcs += list(rng.uniform(-12.0, -6.0, len(s)))
        psw += ["swerling3"] * len(s)
    for k in range(pillars):  # a regular pillar grid with seed jitter
        cx = wx * (0.25 + 0.5 * (k % 3) / 2) + rng.uniform(-0.3, 0.3)
        cy = wy * (0.33 + 0.34 * (k // 3)) + rng.uniform(-0.3, 0.3)
        w.add(_rect(cx - 0.25, cy - 0.25, cx + 0.25, cy + 0.25), f"pillar_{k}", "concrete")
    for k in range(clutter):  # metal cabinets / boxes along the back and side walls
        sx, sy = rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.6)
        if k % 2 == 0:
            cx, cy = rng.uniform(1.0, wx - 1.0), wy - 0.1 - sy / 2
        else:
            cx, cy = wx - 0.1 - sx / 2, rng.uniform(1.0, wy - 1.0)
        w.add(_rect(cx - sx / 2, cy - sy / 2, cx + sx / 2, cy + sy / 2), f"box_{k}", "metal")
    lamps = [[x, y, 1.0] for x in np.arange(1.5, wx, 3.0) for y in np.arange(1.5, wy, 3.0)]
    pts += lamps
    pobj += [f"lamp_{i}" for i in range(len(lamps))]
    prcs += [-3.0] * len(lamps)
    psw += ["swerling1"] * len(lamps)
    return w, pts, pobj, prcs, psw


def _room_poses(wx: float, wy: float, spacing: float, segments: np.ndarray) -> np.ndarray:
    """A lawn-mower path through the room at ``spacing``, keeping 0.8 m from every wall and object."""
    from frontends.scanners.scene import distance_to_segments

    rows = []
    ys = np.arange(1.2, wy - 1.0 + 1e-9, spacing)
    for i, y in enumerate(ys):
        xs = np.arange(1.2, wx - 1.0 + 1e-9, spacing)
        xs = xs if i % 2 == 0 else xs[::-1]
        heading = 0.0 if i % 2 == 0 else np.pi
        rows += [[x, y, heading] for x in xs]
    p = np.asarray(rows, dtype=float)
    keep = distance_to_segments(p[:, :2], segments) >= 0.8
    return p[keep]


def family_scene(name: str, seed: int) -> tuple[HallwayScene, np.ndarray]:
    """The scene and scan poses ``(N,3)`` of family ``name`` for ``seed`` (door positions, pillars, clutter, studs
    and dimensions jittered by the seed)."""
    fam = family(name)
    rng = np.random.default_rng(10_000 + seed)
    if name == "hallway_2m_plaster":
        from frontends.scanners.scene import hallway_poses, hallway_scene

        return hallway_scene(), hallway_poses()
    if name == "office_plaster":
        from frontends.scanners.scene import office_scene

        sc = office_scene(reflector_xy=None)
        return sc, np.array([[-1.5, 0.0, 0.0], [0.0, 0.3, 0.0], [1.5, 0.0, 0.0], [0.0, -1.2, np.pi / 2]])
    if name == "hallway_1.5m_studs_frames":
        length, branch = 14.0 + rng.uniform(-1, 1), 6.0
        d0 = rng.uniform(3.0, 5.0)
        w, pts, pobj, prcs, psw = _hallway(1.5, length, branch, {"right": "specular_plaster", "left": "specular_plaster"},
                                           [(d0, d0 + 0.9), (d0 + 6.0, d0 + 6.9)], [(d0 + 3.0, d0 + 3.9)], True, True, [], rng)
        mats = _materials("specular_plaster", "plaster", "metal", "wood", "concrete")
        poses = _hallway_poses(length, branch, 1.5)
    elif name == "hallway_3m_concrete_glass":
        length, branch = 14.0 + rng.uniform(-1, 1), 6.0
        d0 = rng.uniform(3.0, 5.0)
        pillars = [[x, 1.5 - 0.35] for x in np.arange(d0 + 1.0, length - 2.0, 5.0)]
        w, pts, pobj, prcs, psw = _hallway(3.0, length, branch, {"right": "glass", "left": "concrete"},
                                           [], [(d0, d0 + 1.0)], True, False, pillars, rng)
        mats = _materials("glass", "concrete", "plaster", "metal", "wood")
        poses = _hallway_poses(length, branch, 1.5)
    elif name == "lobby_14x10_pillars_glass":
        wx, wy = 14.0 + rng.uniform(-0.5, 0.5), 10.0 + rng.uniform(-0.5, 0.5)
        w, pts, pobj, prcs, psw = _room(wx, wy, "plaster", rng, pillars=6, clutter=4, glass_front=True, studs=False)
        mats = _materials("plaster", "glass", "concrete", "metal")
        poses = _room_poses(wx, wy, 2.5, np.asarray(w.rows))
    elif name == "room_8x6_clutter":
        wx, wy = 8.0 + rng.uniform(-0.5, 0.5), 6.0 + rng.uniform(-0.5, 0.5)
        w, pts, pobj, prcs, psw = _room(wx, wy, "specular_plaster", rng, pillars=0, clutter=6, glass_front=False, studs=True)
        mats = _materials("specular_plaster", "concrete", "metal")
        poses = _room_poses(wx, wy, 1.5, np.asarray(w.rows))
    else:  # pragma: no cover - FAMILIES and this function list the same names
        raise InputError(f"no scene generator for family {fam.name!r}")
    scene = HallwayScene(
        name=name,
        segments_xy=np.asarray(w.rows),
        segment_objects=tuple(w.objects),
        segment_materials=tuple(w.materials),
        points_xyz=np.asarray(pts, dtype=float).reshape(-1, 3),
        point_objects=tuple(pobj),
        point_rcs_dbsm=np.asarray(prcs, dtype=float),
        point_swerling=tuple(psw),
        materials=mats,
    )
    return scene, poses
