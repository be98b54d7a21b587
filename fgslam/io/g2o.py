"""g2o pose-graph files (2D: ``VERTEX_SE2`` / ``EDGE_SE2`` / ``EDGE_PRIOR_SE2``), read into and written from
:class:`~fgslam.posegraph.PoseGraph`.

Lines understood by :func:`read_g2o_file`:

- ``VERTEX_SE2 id x y theta``
- ``EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33``: pose of ``j`` in the frame of ``i`` and the upper
  triangle (row-major, ``x, y, theta`` order) of its information matrix.
- ``EDGE_PRIOR_SE2 id x y theta I11 I12 I13 I22 I23 I33``: an absolute prior (g2o's ``EdgeSE2Prior``).
- ``FIX id``: held fixed, read as a prior at the vertex's initial pose with information ``1e10 · I``.
- fgslam extensions, in comment lines so that g2o itself ignores them:
  ``#FGSLAM ROBUST <huber|cauchy> <k>`` sets the robust kernel (threshold ``k`` in sigmas) of the next
  ``EDGE_SE2``; ``#FGSLAM RAIL id px py direction lateral_sigma heading_sigma`` is a rail prior (DESIGN.md §4).
- other lines starting with ``#`` and blank lines are ignored; any other tag is an error.

Files without ``VERTEX_SE2`` lines get their initial guess by chaining edges in vertex order
(:func:`~fgslam.posegraph.chain_initial_guess`). Every error names the file and the line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgslam.errors import InputError
from fgslam.posegraph import PoseGraph, chain_initial_guess, first_invalid_information
from fgslam.types import Rail, Robust, RobustKernel

__all__ = ["read_g2o_file", "write_g2o_file", "information_from_upper", "upper_from_information"]

_FIX_INFORMATION = np.eye(3) * 1e10
_UPPER = (np.array([0, 0, 0, 1, 1, 2]), np.array([0, 1, 2, 1, 2, 2]))


def information_from_upper(upper: np.ndarray) -> np.ndarray:
    """``(..., 6)`` upper triangle ``I11 I12 I13 I22 I23 I33`` -> symmetric ``(..., 3, 3)``."""
    upper = np.asarray(upper, dtype=float)
    out = np.zeros(upper.shape[:-1] + (3, 3))
    out[..., _UPPER[0], _UPPER[1]] = upper
    out[..., _UPPER[1], _UPPER[0]] = upper
    return out


def upper_from_information(information: np.ndarray) -> np.ndarray:
    """Inverse of :func:`information_from_upper`."""
    return np.asarray(information, dtype=float)[..., _UPPER[0], _UPPER[1]]


@dataclass
class GraphBuilder:
    """Collects parsed lines of a pose-graph file and checks them, naming the file and line of every problem.

    Shared by the g2o and TORO readers.
    """

    path: Path
    vertices: dict[int, tuple[np.ndarray, int]] = field(default_factory=dict)
    edges: list[tuple[int, int, np.ndarray, np.ndarray, Robust | None, int]] = field(default_factory=list)
    priors: list[tuple[int, np.ndarray | None, np.ndarray, int]] = field(default_factory=list)
    rails: list[tuple[int, Rail, int]] = field(default_factory=list)

    def error(self, message: str, line: int | None) -> InputError:
        return InputError(message, path=self.path, line=line)

    def numbers(self, parts: list[str], count: int, tag: str, layout: str, line: int) -> list[float]:
        if len(parts) != count:
            raise self.error(f"{tag} needs {count} values ({layout}), got {len(parts)}", line)
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise self.error(f"{tag}: non-numeric value in {' '.join(parts)!r}", line) from None
        if not np.all(np.isfinite(values)):
            raise self.error(f"{tag}: NaN or inf value", line)
        return values

    def vertex_id(self, text: str, tag: str, line: int) -> int:
        try:
            value = int(text)
        except ValueError:
            raise self.error(f"{tag}: vertex id {text!r} is not an integer", line) from None
        if value < 0:
            raise self.error(f"{tag}: vertex id {value} is negative", line)
        if value >= 2**53:  # ids go through int64 arrays and float64 keys: larger ones would wrap or round
            raise self.error(f"{tag}: vertex id {text} is too large (at most 2^53 - 1)", line)
        return value

    def check_information(self) -> None:
        """All edge and prior information matrices at once (vectorised), naming the line of the first bad one."""
        for items, tag in ((self.edges, "edge"), (self.priors, "prior")):
            if not items:
                continue
            pick = 3 if tag == "edge" else 2
            m, reason = first_invalid_information(np.array([it[pick] for it in items]))
            if m >= 0:
                raise self.error(f"{tag} information matrix {reason}", items[m][-1])

    def add_vertex(self, vid: int, pose: np.ndarray, line: int) -> None:
        if vid in self.vertices:
            raise self.error(f"vertex {vid} defined twice (first on line {self.vertices[vid][1]})", line)
        self.vertices[vid] = (pose, line)

    def add_edge(self, i: int, j: int, meas: np.ndarray, omega: np.ndarray, robust: Robust | None, line: int) -> None:
        if i == j:
            raise self.error(f"edge connects vertex {i} to itself", line)
        self.edges.append((i, j, meas, omega, robust, line))

    def build(self) -> PoseGraph:
        if not self.vertices and not self.edges:
            raise self.error("file holds no vertices and no edges", None)
        self.check_information()
        if self.vertices:
            known = self.vertices
            for i, j, *_, line in self.edges:
                for v in (i, j):
                    if v not in known:
                        raise self.error(f"edge refers to vertex {v}, which has no VERTEX line", line)
        else:
            known = {v for i, j, *_ in self.edges for v in (i, j)}
        for vid, *_, line in self.priors + self.rails:
            if vid not in known:
                raise self.error(f"refers to vertex {vid}, which does not exist", line)
        ids = np.array(sorted(known), dtype=int)
        edges_ij = np.array([(e[0], e[1]) for e in self.edges], dtype=int).reshape(-1, 2)
        meas = np.array([e[2] for e in self.edges], dtype=float).reshape(-1, 3)
        info = np.array([e[3] for e in self.edges], dtype=float).reshape(-1, 3, 3)
        robust = tuple(e[4] for e in self.edges)
        if self.vertices:
            poses = np.array([self.vertices[v][0] for v in ids], dtype=float)
        else:
            try:
                poses = chain_initial_guess(ids, edges_ij, meas)
            except InputError as exc:
                raise self.error(f"no VERTEX lines, and {exc}", None) from None
        rows = np.searchsorted(ids, [p[0] for p in self.priors]).astype(int)
        prior_xyt = [poses[r] if p[1] is None else p[1] for r, p in zip(rows, self.priors)]
        return PoseGraph(
            vertex_ids=ids,
            poses_xyt=poses,
            edges_ij=edges_ij,
            measured_xyt=meas,
            information=info,
            robust=robust if any(r is not None for r in robust) else (),
            prior_ids=np.array([p[0] for p in self.priors], dtype=int),
            prior_xyt=np.array(prior_xyt, dtype=float).reshape(-1, 3),
            prior_information=np.array([p[2] for p in self.priors], dtype=float).reshape(-1, 3, 3),
            rail_ids=np.array([r[0] for r in self.rails], dtype=int),
            rails=tuple(r[1] for r in self.rails),
        )


def iter_lines(path: Path):
    """``(line_number, stripped_text)`` of every line of an existing, readable text file."""
    if path.is_dir():
        raise InputError("is a directory, expected a pose-graph file", path=path)
    if not path.is_file():
        raise InputError("file not found", path=path)
    with path.open("r", encoding="utf-8", errors="replace") as fh:  # a stray byte then fails as a bad number
        for lineno, line in enumerate(fh, start=1):
            yield lineno, line.strip()


def read_g2o_file(path: str | Path) -> PoseGraph:
    """Read a 2D g2o file (see the module docstring for the lines understood)."""
    path = Path(path)
    b = GraphBuilder(path)
    pending_robust: tuple[Robust, int] | None = None
    for lineno, text in iter_lines(path):
        if not text:
            continue
        if text.startswith("#FGSLAM"):
            parts = text.split()
            if len(parts) < 2 or parts[1] not in ("ROBUST", "RAIL"):
                raise b.error(f"unknown fgslam extension {text!r} (expected #FGSLAM ROBUST or #FGSLAM RAIL)", lineno)
            if parts[1] == "ROBUST":
                if pending_robust is not None:
                    raise b.error("#FGSLAM ROBUST is not followed by an EDGE_SE2", pending_robust[1])
                if len(parts) != 4:
                    raise b.error("#FGSLAM ROBUST needs a kernel and a threshold: '#FGSLAM ROBUST cauchy 1.0'", lineno)
                try:
                    robust = Robust(RobustKernel(parts[2].lower()), float(parts[3]))
                except (ValueError, InputError) as exc:
                    raise b.error(f"#FGSLAM ROBUST: {exc}", lineno) from None
                if robust.kernel is RobustKernel.NONE:
                    raise b.error("#FGSLAM ROBUST: kernel must be huber or cauchy", lineno)
                pending_robust = (robust, lineno)
            else:
                vals = b.numbers(parts[3:], 5, "#FGSLAM RAIL", "id px py direction lateral_sigma heading_sigma", lineno)
                vid = b.vertex_id(parts[2], "#FGSLAM RAIL", lineno)
                try:
                    rail = Rail(np.array(vals[:2]), vals[2], vals[3], vals[4])
                except InputError as exc:
                    raise b.error(str(exc), lineno) from None
                b.rails.append((vid, rail, lineno))
            continue
        if text.startswith("#"):
            continue
        parts = text.split()
        tag = parts[0]
        if pending_robust is not None and tag != "EDGE_SE2":
            raise b.error("#FGSLAM ROBUST is not followed by an EDGE_SE2", pending_robust[1])
        if tag == "VERTEX_SE2":
            if len(parts) != 5:
                raise b.error(f"VERTEX_SE2 needs 4 values (id x y theta), got {len(parts) - 1}", lineno)
            vid = b.vertex_id(parts[1], tag, lineno)
            b.add_vertex(vid, np.array(b.numbers(parts[2:], 3, tag, "x y theta", lineno)), lineno)
        elif tag == "EDGE_SE2":
            if len(parts) != 12:
                raise b.error(f"EDGE_SE2 needs 11 values (i j dx dy dtheta I11 I12 I13 I22 I23 I33), got {len(parts) - 1}", lineno)
            i, j = b.vertex_id(parts[1], tag, lineno), b.vertex_id(parts[2], tag, lineno)
            vals = b.numbers(parts[3:], 9, tag, "dx dy dtheta I11 I12 I13 I22 I23 I33", lineno)
            omega = information_from_upper(np.array(vals[3:]))
            b.add_edge(i, j, np.array(vals[:3]), omega, pending_robust[0] if pending_robust else None, lineno)
            pending_robust = None
        elif tag == "EDGE_PRIOR_SE2":
            if len(parts) != 11:
                raise b.error(f"EDGE_PRIOR_SE2 needs 10 values (id x y theta I11 I12 I13 I22 I23 I33), got {len(parts) - 1}", lineno)
            vid = b.vertex_id(parts[1], tag, lineno)
            vals = b.numbers(parts[2:], 9, tag, "x y theta I11 I12 I13 I22 I23 I33", lineno)
            omega = information_from_upper(np.array(vals[3:]))
            b.priors.append((vid, np.array(vals[:3]), omega, lineno))
        elif tag == "FIX":
            if len(parts) < 2:
                raise b.error("FIX needs at least one vertex id", lineno)
            for text_id in parts[1:]:
                b.priors.append((b.vertex_id(text_id, tag, lineno), None, _FIX_INFORMATION, lineno))
        else:
            raise b.error(f"unknown tag {tag!r} (supported: VERTEX_SE2, EDGE_SE2, EDGE_PRIOR_SE2, FIX)", lineno)
    if pending_robust is not None:
        raise b.error("#FGSLAM ROBUST is not followed by an EDGE_SE2", pending_robust[1])
    return b.build()


_HEADER = """\
# fgslam 2D pose graph (g2o): VERTEX_SE2 id x y theta | EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33
# EDGE_PRIOR_SE2 id x y theta I11 I12 I13 I22 I23 I33 = absolute prior (g2o EdgeSE2Prior)
# extensions in comments (g2o ignores them): '#FGSLAM ROBUST <huber|cauchy> <k>' = kernel of the next EDGE_SE2;
# '#FGSLAM RAIL id px py direction lateral_sigma heading_sigma' = rail prior (zero information along the track)
"""


def _fmt(values: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in values)


def write_g2o_file(path: str | Path, graph: PoseGraph) -> Path:
    """Write ``graph`` as g2o; priors, robust kernels and rail priors are kept (see the module docstring).

    Numbers are written with ``repr`` precision, so reading the file back gives the same graph exactly.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [_HEADER.rstrip("\n")]
    for vid, p in zip(graph.vertex_ids, graph.poses_xyt):
        lines.append(f"VERTEX_SE2 {int(vid)} {_fmt(p)}")
    upper = upper_from_information(graph.information)
    for m, ((i, j), z) in enumerate(zip(graph.edges_ij, graph.measured_xyt)):
        robust = graph.robust_of(m)
        if robust is not None and robust.kernel is not RobustKernel.NONE:
            lines.append(f"#FGSLAM ROBUST {robust.kernel.value} {robust.k!r}")
        lines.append(f"EDGE_SE2 {int(i)} {int(j)} {_fmt(z)} {_fmt(upper[m])}")
    prior_upper = upper_from_information(graph.prior_information)
    for vid, p, u in zip(graph.prior_ids, graph.prior_xyt, prior_upper):
        lines.append(f"EDGE_PRIOR_SE2 {int(vid)} {_fmt(p)} {_fmt(u)}")
    for vid, rail in zip(graph.rail_ids, graph.rails):
        values = [*rail.point_xy, rail.direction, rail.lateral_sigma, rail.heading_sigma]
        lines.append(f"#FGSLAM RAIL {int(vid)} {_fmt(np.array(values))}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
