"""TORO 2D pose-graph files (``VERTEX2`` / ``EDGE2``), read into :class:`~fgslam.posegraph.PoseGraph`.

- ``VERTEX2 id x y theta`` (``VERTEX`` is accepted as an alias)
- ``EDGE2 i j dx dy dtheta I11 I12 I22 I33 I13 I23`` (``EDGE`` alias). Two differences from g2o: the order of
  the information entries, and its frame: TORO's translational information is expressed in the frame rotated
  by the measured angle, so ``Ω_g2o = Rᵀ Ω_toro R`` with ``R = blockdiag(Rot2(dtheta), 1)``
  (verified against the same graphs in g2o form, see ../shared/data/pose_graphs_2d_toro_carlone/SOURCE.md).

Lines starting with ``#`` and blank lines are ignored; every error names the file and line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fgslam.io.g2o import GraphBuilder, iter_lines
from fgslam.posegraph import PoseGraph

__all__ = ["read_toro_file", "toro_information_to_g2o"]

# TORO order I11 I12 I22 I33 I13 I23 -> (row, col)
_TORO_INDEX = (np.array([0, 0, 1, 2, 0, 1]), np.array([0, 1, 1, 2, 2, 2]))


def toro_information_to_g2o(values: np.ndarray, dtheta: float) -> np.ndarray:
    """TORO information entries ``(6,)`` of an edge with measured angle ``dtheta`` -> g2o ``(3,3)`` matrix."""
    omega = np.zeros((3, 3))
    omega[_TORO_INDEX] = values
    omega[_TORO_INDEX[1], _TORO_INDEX[0]] = values
    c, s = np.cos(dtheta), np.sin(dtheta)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rot.T @ omega @ rot


def read_toro_file(path: str | Path) -> PoseGraph:
    """Read a TORO ``.graph`` file (2D). Files without vertices get a chained initial guess."""
    path = Path(path)
    b = GraphBuilder(path)
    for lineno, text in iter_lines(path):
        if not text or text.startswith("#"):
            continue
        parts = text.split()
        tag = parts[0]
        if tag in ("VERTEX2", "VERTEX"):
            if len(parts) != 5:
                raise b.error(f"{tag} needs 4 values (id x y theta), got {len(parts) - 1}", lineno)
            vid = b.vertex_id(parts[1], tag, lineno)
            b.add_vertex(vid, np.array(b.numbers(parts[2:], 3, tag, "x y theta", lineno)), lineno)
        elif tag in ("EDGE2", "EDGE"):
            if len(parts) != 12:
                raise b.error(
                    f"{tag} needs 11 values (i j dx dy dtheta I11 I12 I22 I33 I13 I23), got {len(parts) - 1}", lineno
                )
            i, j = b.vertex_id(parts[1], tag, lineno), b.vertex_id(parts[2], tag, lineno)
            vals = b.numbers(parts[3:], 9, tag, "dx dy dtheta I11 I12 I22 I33 I13 I23", lineno)
            omega = toro_information_to_g2o(np.array(vals[3:]), vals[2])
            b.add_edge(i, j, np.array(vals[:3]), omega, None, lineno)
        else:
            raise b.error(f"unknown tag {tag!r} (supported: VERTEX2, EDGE2)", lineno)
    return b.build()
