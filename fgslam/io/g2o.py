"""g2o pose-graph files (2D: ``VERTEX_SE2`` / ``EDGE_SE2`` / ``EDGE_PRIOR_SE2``), read into and written from
:class:`~fgslam.posegraph.PoseGraph`.

Lines understood by :func:`read_g2o_file`:

- ``VERTEX_SE2 id x y theta``
- ``EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33``: pose of ``j`` in the frame of ``i`` and the upper
  triangle (row-major, ``x, y, theta`` order) of its information matrix.
- ``EDGE_PRIOR_SE2 id x y theta I11 I12 I13 I22 I23 I33``: an absolute prior (g2o's ``EdgeSE2Prior``).
- ``FIX id``: held fixed, read as a prior at the vertex's initial pose with information ``1e10 · I``.
- fgslam extensions, in comment lines so that g2o itself ignores them (and still sees a valid SE2 graph):

  - ``#FGSLAM ROBUST <huber|cauchy> <k>``: robust kernel (threshold ``k`` in sigmas) of the next ``EDGE_SE2``
    (or ``#FGSLAM POSITION``);
  - ``#FGSLAM KIND <between|odometry|loop|other>``: the backend record kind of the next ``EDGE_SE2``;
  - ``#FGSLAM SCALED dx dy dtheta [segment]``: the next ``EDGE_SE2`` is odometry scaled by the odometry scale of
    ``segment`` (default 0), with this raw measurement (the ``EDGE_SE2`` line holds the translation times that
    segment's scale estimate when written, so g2o sees a plain edge);
  - ``#FGSLAM SCALE initial sigma [segment]``: an odometry-scale variable (piecewise scale, one per segment of the
    run, in order 0, 1, ...): segment 0 (the default) with its prior ``N(initial, sigma²)``, a later segment ``s``
    with the initial guess ``initial`` and the random walk ``c_s − c_{s−1} ~ N(0, sigma²)``;
  - ``#FGSLAM RAIL id px py direction lateral_sigma heading_sigma``: a rail prior on a straight track (fgslam/docs/factors.md);
  - ``#FGSLAM RAILPATH id lateral_sigma heading_sigma x1 y1 x2 y2 ...``: a rail prior on a polyline track (at least
    two points, driving order);
  - ``#FGSLAM POSITION id x y I11 I12 I22``: a position-only (GPS) prior, world axes, 2x2 information;
  - ``#FGSLAM VELOCITY i j tx ty I11 I12 I22``: a between-translation factor ``R_iᵀ (t_j − t_i) = (tx, ty)``
    (axes of ``x_i``; a Doppler velocity times its time step) with its 2x2 information.
- other lines starting with ``#`` and blank lines are ignored; any other tag is an error.

:func:`read_g2o_file` / :func:`write_g2o_file` exchange a :class:`~fgslam.posegraph.PoseGraph`;
:func:`read_backend_g2o` / :func:`write_backend_g2o` exchange every factor of a :class:`~fgslam.backend.Backend`
in order, with its kind (a native GTSAM factor with no g2o form is left out with a warning).

Files without ``VERTEX_SE2`` lines get their initial guess by chaining edges in vertex order
(:func:`~fgslam.posegraph.chain_initial_guess`). Every error names the file and the line.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgslam.backend import Backend, BackendConfig, EdgeKind
from fgslam.errors import InputError
from fgslam.posegraph import PoseGraph, chain_initial_guess, first_invalid_information
from fgslam.types import Rail, Robust, RobustKernel

__all__ = [
    "read_g2o_file",
    "write_g2o_file",
    "read_backend_g2o",
    "write_backend_g2o",
    "information_from_upper",
    "upper_from_information",
]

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
    # g2o reader only: every factor line in file order as (tag, payload, line), and the vertices that POSITION /
    # VELOCITY lines refer to (checked by read_backend_g2o)
    items: list[tuple[str, object, int]] = field(default_factory=list)
    others: list[tuple[int, int]] = field(default_factory=list)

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


_MODIFIERS = ("ROBUST", "KIND", "SCALED")
_EXTENSIONS = _MODIFIERS + ("RAIL", "RAILPATH", "SCALE", "POSITION", "VELOCITY")
_KINDS = ("between", "odometry", "loop", "other")


def _parse(path: Path) -> GraphBuilder:
    """Parse a g2o file into a :class:`GraphBuilder`; ``b.items`` keeps every factor line in file order."""
    b = GraphBuilder(path)
    pending: dict[str, tuple[object, int]] = {}  # modifier -> (value, line) for the next EDGE_SE2 / POSITION

    def take(tag: str) -> dict[str, object]:
        allowed = {"EDGE_SE2": _MODIFIERS, "POSITION": ("ROBUST",)}.get(tag, ())
        for name, (_, line) in pending.items():
            if name not in allowed:
                raise b.error(f"#FGSLAM {name} is not followed by an EDGE_SE2", line)
        got = {name: value for name, (value, _) in pending.items()}
        pending.clear()
        return got

    def modifier(name: str, value: object, line: int) -> None:
        if name in pending:
            raise b.error(f"#FGSLAM {name} is not followed by an EDGE_SE2", pending[name][1])
        pending[name] = (value, line)

    for lineno, text in iter_lines(path):
        if not text:
            continue
        if text.startswith("#FGSLAM"):
            parts = text.split()
            ext = parts[1] if len(parts) > 1 else ""
            if ext not in _EXTENSIONS:
                raise b.error(f"unknown fgslam extension {text!r} (expected #FGSLAM {' | '.join(_EXTENSIONS)})", lineno)
            if ext == "ROBUST":
                if len(parts) != 4:
                    raise b.error("#FGSLAM ROBUST needs a kernel and a threshold: '#FGSLAM ROBUST cauchy 1.0'", lineno)
                try:
                    robust = Robust(RobustKernel(parts[2].lower()), float(parts[3]))
                except (ValueError, InputError) as exc:
                    raise b.error(f"#FGSLAM ROBUST: {exc}", lineno) from None
                if robust.kernel is RobustKernel.NONE:
                    raise b.error("#FGSLAM ROBUST: kernel must be huber or cauchy", lineno)
                modifier("ROBUST", robust, lineno)
            elif ext == "KIND":
                if len(parts) != 3 or parts[2] not in _KINDS:
                    raise b.error(f"#FGSLAM KIND needs one of {', '.join(_KINDS)}", lineno)
                modifier("KIND", parts[2], lineno)
            elif ext == "SCALED":
                vals = parts[2:]
                seg = _segment(b, vals[3:], "#FGSLAM SCALED", lineno)
                raw = np.array(b.numbers(vals[:3], 3, "#FGSLAM SCALED", "dx dy dtheta [segment]", lineno))
                modifier("SCALED", (raw, seg), lineno)
            elif ext == "RAIL":
                take("RAIL")
                vals = b.numbers(parts[3:], 5, "#FGSLAM RAIL", "id px py direction lateral_sigma heading_sigma", lineno)
                vid = b.vertex_id(parts[2], "#FGSLAM RAIL", lineno)
                try:
                    rail = Rail(np.array(vals[:2]), vals[2], vals[3], vals[4])
                except InputError as exc:
                    raise b.error(str(exc), lineno) from None
                b.rails.append((vid, rail, lineno))
                b.items.append(("rail", (vid, rail), lineno))
            elif ext == "RAILPATH":
                take("RAILPATH")
                n_vals = len(parts) - 3
                if n_vals < 6 or n_vals % 2:
                    raise b.error("#FGSLAM RAILPATH needs id lateral_sigma heading_sigma and at least two x y points",
                                  lineno)
                vals = b.numbers(parts[3:], n_vals, "#FGSLAM RAILPATH", "id lateral_sigma heading_sigma x1 y1 ...",
                                 lineno)
                vid = b.vertex_id(parts[2], "#FGSLAM RAILPATH", lineno)
                try:
                    rail = Rail(lateral_sigma=vals[0], heading_sigma=vals[1],
                                points_xy=np.array(vals[2:], dtype=float).reshape(-1, 2))
                except InputError as exc:
                    raise b.error(str(exc), lineno) from None
                b.rails.append((vid, rail, lineno))
                b.items.append(("rail", (vid, rail), lineno))
            elif ext == "SCALE":
                take("SCALE")
                seg = _segment(b, parts[4:], "#FGSLAM SCALE", lineno)
                initial, sigma = b.numbers(parts[2:4], 2, "#FGSLAM SCALE", "initial sigma [segment]", lineno)
                if not (initial > 0 and sigma > 0):
                    raise b.error("#FGSLAM SCALE: initial and sigma must be positive", lineno)
                b.items.append(("scale", (initial, sigma, seg), lineno))
            elif ext == "POSITION":
                mods = take("POSITION")
                vals = b.numbers(parts[3:], 5, "#FGSLAM POSITION", "id x y I11 I12 I22", lineno)
                vid = b.vertex_id(parts[2], "#FGSLAM POSITION", lineno)
                b.items.append(("position", (vid, np.array(vals[:2]), _information2(b, vals[2:], lineno),
                                             mods.get("ROBUST")), lineno))
                b.others.append((vid, lineno))
            else:  # VELOCITY
                take("VELOCITY")
                vals = b.numbers(parts[4:], 5, "#FGSLAM VELOCITY", "i j tx ty I11 I12 I22", lineno)
                i = b.vertex_id(parts[2], "#FGSLAM VELOCITY", lineno)
                j = b.vertex_id(parts[3], "#FGSLAM VELOCITY", lineno)
                if i == j:
                    raise b.error(f"#FGSLAM VELOCITY connects vertex {i} to itself", lineno)
                b.items.append(("velocity", (i, j, np.array(vals[:2]), _information2(b, vals[2:], lineno)), lineno))
                b.others.extend([(i, lineno), (j, lineno)])
            continue
        if text.startswith("#"):
            continue
        parts = text.split()
        tag = parts[0]
        mods = take(tag)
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
            b.add_edge(i, j, np.array(vals[:3]), omega, mods.get("ROBUST"), lineno)
            b.items.append(("edge", (len(b.edges) - 1, mods.get("KIND"), mods.get("SCALED")), lineno))
        elif tag == "EDGE_PRIOR_SE2":
            if len(parts) != 11:
                raise b.error(f"EDGE_PRIOR_SE2 needs 10 values (id x y theta I11 I12 I13 I22 I23 I33), got {len(parts) - 1}", lineno)
            vid = b.vertex_id(parts[1], tag, lineno)
            vals = b.numbers(parts[2:], 9, tag, "x y theta I11 I12 I13 I22 I23 I33", lineno)
            omega = information_from_upper(np.array(vals[3:]))
            b.priors.append((vid, np.array(vals[:3]), omega, lineno))
            b.items.append(("prior", len(b.priors) - 1, lineno))
        elif tag == "FIX":
            if len(parts) < 2:
                raise b.error("FIX needs at least one vertex id", lineno)
            for text_id in parts[1:]:
                b.priors.append((b.vertex_id(text_id, tag, lineno), None, _FIX_INFORMATION, lineno))
                b.items.append(("prior", len(b.priors) - 1, lineno))
        else:
            raise b.error(f"unknown tag {tag!r} (supported: VERTEX_SE2, EDGE_SE2, EDGE_PRIOR_SE2, FIX)", lineno)
    take("end of file")
    return b


def _information2(b: GraphBuilder, upper: list[float], line: int) -> np.ndarray:
    """``I11 I12 I22`` -> a checked 2x2 information matrix."""
    omega = np.array([[upper[0], upper[1]], [upper[1], upper[2]]])
    if not (omega[0, 0] > 0 and np.linalg.det(omega) > 0):
        raise b.error("2x2 information matrix is not positive definite", line)
    return omega


def _segment(b: GraphBuilder, rest: list[str], tag: str, line: int) -> int:
    """The optional trailing odometry-scale segment of a SCALE / SCALED line (0 when absent)."""
    if not rest:
        return 0
    if len(rest) > 1 or not rest[0].isdigit():
        raise b.error(f"{tag}: the optional last value is the scale segment, a non-negative integer; got "
                      f"{' '.join(rest)!r}", line)
    return int(rest[0])


def read_g2o_file(path: str | Path) -> PoseGraph:
    """Read a 2D g2o file (see the module docstring for the lines understood) as a :class:`PoseGraph`.

    A PoseGraph holds SE2 edges, pose priors and rail priors only: ``#FGSLAM KIND`` / ``SCALED`` are ignored
    (a scaled odometry edge is read with the scaled measurement of its ``EDGE_SE2`` line), and ``#FGSLAM SCALE``,
    ``POSITION`` and ``VELOCITY`` lines are left out with a warning; :func:`read_backend_g2o` keeps everything.
    """
    b = _parse(Path(path))
    left_out = [tag for tag, _, _ in b.items if tag in ("scale", "position", "velocity")]
    if left_out:
        counts = {t: left_out.count(t) for t in dict.fromkeys(left_out)}
        warnings.warn(f"{path}: a PoseGraph cannot hold {counts} (left out; read_backend_g2o keeps them)",
                      stacklevel=2)
    return b.build()


def read_backend_g2o(path: str | Path, config: BackendConfig | None = None) -> Backend:
    """Read a g2o file into a new :class:`~fgslam.backend.Backend` (not yet updated), every factor in file order.

    ``VERTEX_SE2`` poses are the initial guesses (chained from the edges when there are none). ``EDGE_SE2`` keeps
    the kind of its ``#FGSLAM KIND`` line; without one (files from other tools) an edge between consecutive
    vertices is odometry and any other a loop closure. ``#FGSLAM SCALED`` edges become scaled odometry with the raw
    measurement, ``POSITION`` GPS priors, ``VELOCITY`` between-translation factors, ``FIX`` a prior of covariance
    ``1e-10 I``. No gauge prior is added.
    """
    path = Path(path)
    b = _parse(path)
    graph = b.build()
    order = [v for v, _ in sorted(b.vertices.items(), key=lambda item: item[1][1])] if b.vertices else list(graph.vertex_ids)
    for vid, line in b.others:
        if vid not in set(graph.vertex_ids.tolist()):
            raise b.error(f"refers to vertex {vid}, which does not exist", line)
    backend = Backend(config)
    for vid in order:
        backend.add_pose(int(vid), graph.poses_xyt[graph.positions([vid])[0]])
    for tag, payload, line in b.items:
        try:
            _add_item(backend, graph, b, tag, payload)
        except InputError as exc:
            raise b.error(str(exc), line) from None
    return backend


def _covariance(information: np.ndarray) -> np.ndarray:
    cov = np.linalg.inv(information)
    return 0.5 * (cov + cov.T)


def _add_item(backend: Backend, graph: PoseGraph, b: GraphBuilder, tag: str, payload) -> None:
    if tag == "edge":
        m, kind, raw = payload
        i, j, meas, omega, robust, _ = b.edges[m]
        if raw is not None:
            backend.add_scaled_odometry(i, j, raw[0], _covariance(omega), segment=raw[1])
            return
        if kind is None:
            pi, pj = graph.positions([i, j])
            kind = "odometry" if abs(int(pi) - int(pj)) == 1 else "loop"
        backend.add_between(i, j, meas, _covariance(omega), robust=robust, kind=EdgeKind(kind))
    elif tag == "prior":
        vid, pose, omega, _ = b.priors[payload]
        pose = graph.poses_xyt[graph.positions([vid])[0]] if pose is None else pose
        backend.add_prior(vid, pose, _covariance(omega))
    elif tag == "rail":
        backend.add_rail_prior(*payload)
    elif tag == "scale":
        initial, sigma, seg = payload
        backend.add_odometry_scale(initial, sigma, segment=seg)
    elif tag == "position":
        vid, z, omega, robust = payload
        backend.add_position_prior(vid, z, _covariance(omega), robust=robust)
    else:  # velocity: the file holds the translation v dt and its covariance; dt = 1 keeps them as they are
        i, j, t, omega = payload
        backend.add_velocity(i, j, t, _covariance(omega), dt=1.0)


_HEADER = """\
# fgslam 2D pose graph (g2o): VERTEX_SE2 id x y theta | EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33
# EDGE_PRIOR_SE2 id x y theta I11 I12 I13 I22 I23 I33 = absolute prior (g2o EdgeSE2Prior)
# extensions in comments (g2o ignores them): '#FGSLAM ROBUST <huber|cauchy> <k>' = kernel of the next EDGE_SE2;
# '#FGSLAM RAIL id px py direction lateral_sigma heading_sigma' = rail prior (zero information along the track)
# '#FGSLAM KIND k' = record kind of the next EDGE_SE2; '#FGSLAM SCALED dx dy dth [s]' = it is odometry scaled by the
# scale of segment s (raw values; default 0); '#FGSLAM SCALE initial sigma [s]' = odometry scale of segment s (prior
# for s = 0, random walk from s-1 otherwise); '#FGSLAM POSITION id x y I11 I12 I22' = GPS prior;
# '#FGSLAM VELOCITY i j tx ty I11 I12 I22' = between-translation (x_i axes)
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
        lines.append(_rail_line(int(vid), rail))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _rail_line(vid: int, rail: Rail) -> str:
    """The comment line of a rail prior: ``RAIL`` for a straight track, ``RAILPATH`` with every point otherwise."""
    if rail.is_straight:
        values = [*rail.point_xy, rail.direction, rail.lateral_sigma, rail.heading_sigma]
        return f"#FGSLAM RAIL {vid} {_fmt(np.array(values))}"
    values = np.concatenate([[rail.lateral_sigma, rail.heading_sigma], np.asarray(rail.points_xy).reshape(-1)])
    return f"#FGSLAM RAILPATH {vid} {_fmt(values)}"


def write_backend_g2o(path: str | Path, backend: Backend, poses_xyt: np.ndarray | None = None) -> Path:
    """Write every live factor of ``backend`` in id order, with its kind (module docstring), and the vertices at
    ``poses_xyt (N,3)`` (order of ``backend.indices``; default: its estimate at the last update).

    Covariances are written as information matrices (``repr`` precision): reading back gives them to ~1e-12
    relative. Native GTSAM factors without a Pose2 measurement (``Edge.measured_xyt is None``) cannot be written;
    a warning lists them. The robust kernel of a native factor is not readable from Python and is not written.
    """
    path = Path(path)
    poses = backend.estimate() if poses_xyt is None else np.asarray(poses_xyt, dtype=float).reshape(-1, 3)
    if poses.shape != (backend.n_poses, 3):
        raise InputError(f"poses_xyt must be ({backend.n_poses}, 3), got {poses.shape}")
    lines = [_HEADER.rstrip("\n")]
    for vid, p in zip(backend.indices, poses):
        lines.append(f"VERTEX_SE2 {int(vid)} {_fmt(p)}")
    for seg, (initial, sigma) in enumerate(backend.scale_segments):
        lines.append(f"#FGSLAM SCALE {_fmt(np.array([initial, sigma]))}" + (f" {seg}" if seg else ""))
    scales = backend.odometry_scales()
    skipped = []
    for e in backend.edges:
        robust = e.robust if e.robust is not None and e.robust.kernel is not RobustKernel.NONE else None
        if e.kind is EdgeKind.RAIL:
            lines.append(_rail_line(e.i, e.rail))
        elif e.translation_xy is not None:
            info = np.linalg.inv(e.translation_cov)
            upper = np.array([info[0, 0], 0.5 * (info[0, 1] + info[1, 0]), info[1, 1]])
            if e.kind is EdgeKind.VELOCITY:
                lines.append(f"#FGSLAM VELOCITY {e.i} {e.j} {_fmt(e.translation_xy)} {_fmt(upper)}")
            else:
                if robust is not None:
                    lines.append(f"#FGSLAM ROBUST {robust.kernel.value} {robust.k!r}")
                lines.append(f"#FGSLAM POSITION {e.i} {_fmt(e.translation_xy)} {_fmt(upper)}")
        elif e.measured_xyt is None:
            skipped.append(f"{e.id} ({e.native or e.kind.value})")
        elif e.kind is EdgeKind.PRIOR or e.j < 0:
            info = upper_from_information(_symmetric_inverse(e.covariance))
            lines.append(f"EDGE_PRIOR_SE2 {e.i} {_fmt(e.measured_xyt)} {_fmt(info)}")
        else:
            lines.append(f"#FGSLAM KIND {e.kind.value}")
            if robust is not None:
                lines.append(f"#FGSLAM ROBUST {robust.kernel.value} {robust.k!r}")
            meas = np.asarray(e.measured_xyt, dtype=float)
            if e.scaled:
                seg = e.scale_segment
                lines.append(f"#FGSLAM SCALED {_fmt(meas)}" + (f" {seg}" if seg else ""))
                meas = np.array([meas[0] * scales[seg], meas[1] * scales[seg], meas[2]])
            info = upper_from_information(_symmetric_inverse(e.covariance))
            lines.append(f"EDGE_SE2 {e.i} {e.j} {_fmt(meas)} {_fmt(info)}")
    if skipped:
        warnings.warn(f"{path}: g2o has no form for factors {', '.join(skipped)}: left out", stacklevel=2)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _symmetric_inverse(cov: np.ndarray) -> np.ndarray:
    info = np.linalg.inv(cov)
    return 0.5 * (info + info.T)
