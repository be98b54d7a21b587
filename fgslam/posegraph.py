"""2D pose graphs as plain data (``PoseGraph``), and their optimisation on the backend (batch or incremental).

``PoseGraph`` is what the g2o/TORO readers return and the g2o writer takes; it holds no GTSAM objects.
:func:`optimize_pose_graph` builds a :class:`~fgslam.backend.Backend` from it and runs either batch
Levenberg–Marquardt or iSAM2 fed pose by pose, as a robot would.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field, replace

import numpy as np

from fgslam import se2
from fgslam.backend import Backend, BackendConfig, EdgeKind
from fgslam.errors import FgslamError, InputError
from fgslam.types import Rail, Robust, RobustKernel

__all__ = [
    "PoseGraph",
    "OptimizeMode",
    "Initialisation",
    "OptimizeConfig",
    "PoseGraphResult",
    "chi2",
    "first_invalid_information",
    "chain_initial_guess",
    "backend_from_pose_graph",
    "pose_graph_from_backend",
    "optimize_pose_graph",
]

# Gauge prior on the first pose when a graph has no prior of its own: tight enough to fix the gauge, and it
# costs nothing at the optimum because the first pose is free to sit where the prior puts it.
_GAUGE_COVARIANCE = np.eye(3) * 1e-6


def first_invalid_information(mats: np.ndarray) -> tuple[int, str]:
    """Index and reason of the first matrix in ``(M,3,3)`` that is not finite, symmetric and positive
    definite, or ``(-1, "")`` when all are valid (vectorised; the per-matrix rule of ``validate_covariance``)."""
    mats = np.asarray(mats, dtype=float).reshape(-1, 3, 3)
    if len(mats) == 0:
        return -1, ""
    finite = np.all(np.isfinite(mats), axis=(1, 2))
    safe = np.where(finite[:, None, None], mats, 0.0)
    scale = np.maximum(np.max(np.abs(safe), axis=(1, 2)), 1e-300)
    asym = np.max(np.abs(safe - np.swapaxes(safe, 1, 2)), axis=(1, 2))
    symmetric = asym <= 1e-9 * scale
    eig_min = np.linalg.eigvalsh(0.5 * (safe + np.swapaxes(safe, 1, 2)))[:, 0]
    positive = eig_min > 1e-12 * scale
    for ok, reason in ((finite, "is not finite"), (symmetric, "is not symmetric"), (positive, "is not positive definite")):
        if not np.all(ok):
            m = int(np.argmin(ok))
            detail = f" (smallest eigenvalue {eig_min[m]:.6g})" if reason.endswith("definite") else ""
            return m, reason + detail
    return -1, ""


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class PoseGraph:
    """A 2D pose graph, GTSAM-free.

    - ``vertex_ids (N,)`` distinct non-negative ints, ascending (the order poses are fed to iSAM2);
      ``poses_xyt (N,3)`` their initial guesses.
    - ``edges_ij (M,2)``: relative-pose measurements ``measured_xyt (M,3)`` = pose of ``j`` in the frame of ``i``
      with ``information (M,3,3)`` in ``(x, y, theta)`` order (g2o convention); ``robust`` is empty or one
      :class:`Robust` (or ``None``) per edge.
    - ``prior_ids (P,)``, ``prior_xyt (P,3)``, ``prior_information (P,3,3)``: absolute priors.
    - ``rail_ids (R,)`` with ``rails`` (one :class:`Rail` each): rail priors (fgslam/docs/factors.md).
    """

    vertex_ids: np.ndarray
    poses_xyt: np.ndarray
    edges_ij: np.ndarray
    measured_xyt: np.ndarray
    information: np.ndarray
    robust: tuple[Robust | None, ...] = ()
    prior_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    prior_xyt: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    prior_information: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    rail_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    rails: tuple[Rail, ...] = ()

    def __post_init__(self) -> None:
        ids = np.asarray(self.vertex_ids).reshape(-1)
        if ids.size == 0:
            raise InputError("pose graph has no vertices")
        if not np.issubdtype(ids.dtype, np.integer) or np.any(ids < 0):
            raise InputError("vertex ids must be non-negative integers")
        if np.any(np.diff(ids) <= 0):
            raise InputError("vertex ids must be distinct and ascending")
        poses = se2.as_poses(self.poses_xyt, "poses_xyt").reshape(-1, 3)
        if len(poses) != len(ids):
            raise InputError(f"{len(ids)} vertex ids but {len(poses)} poses")
        edges = np.asarray(self.edges_ij, dtype=int).reshape(-1, 2)
        meas = se2.as_poses(np.asarray(self.measured_xyt, dtype=float).reshape(-1, 3), "measured_xyt")
        info = np.asarray(self.information, dtype=float).reshape(-1, 3, 3)
        if not (len(edges) == len(meas) == len(info)):
            raise InputError(f"{len(edges)} edges, {len(meas)} measurements, {len(info)} information matrices")
        robust = tuple(self.robust)
        if robust and len(robust) != len(edges):
            raise InputError(f"{len(robust)} robust kernels for {len(edges)} edges")
        pids = np.asarray(self.prior_ids, dtype=int).reshape(-1)
        pxyt = se2.as_poses(np.asarray(self.prior_xyt, dtype=float).reshape(-1, 3), "prior_xyt")
        pinfo = np.asarray(self.prior_information, dtype=float).reshape(-1, 3, 3)
        if not (len(pids) == len(pxyt) == len(pinfo)):
            raise InputError("prior_ids, prior_xyt and prior_information differ in length")
        rids = np.asarray(self.rail_ids, dtype=int).reshape(-1)
        if len(rids) != len(self.rails):
            raise InputError(f"{len(rids)} rail ids but {len(self.rails)} rails")
        for name, used in (("edge", edges.reshape(-1)), ("prior", pids), ("rail", rids)):
            dangling = np.setdiff1d(used, ids)
            if dangling.size:
                raise InputError(f"{name} refers to vertex {int(dangling[0])}, which does not exist")
        if np.any(edges[:, 0] == edges[:, 1]):
            m = int(np.argmax(edges[:, 0] == edges[:, 1]))
            raise InputError(f"edge {m} connects vertex {edges[m, 0]} to itself")
        m, reason = first_invalid_information(info)
        if m >= 0:
            raise InputError(f"information matrix of edge {m} ({edges[m, 0]}->{edges[m, 1]}) {reason}")
        m, reason = first_invalid_information(pinfo)
        if m >= 0:
            raise InputError(f"information matrix of the prior on vertex {pids[m]} {reason}")
        for name, value in (
            ("vertex_ids", ids.astype(int)),
            ("poses_xyt", poses),
            ("edges_ij", edges),
            ("measured_xyt", meas),
            ("information", 0.5 * (info + np.swapaxes(info, 1, 2))),
            ("prior_ids", pids),
            ("prior_xyt", pxyt),
            ("prior_information", pinfo),
            ("rail_ids", rids),
        ):
            object.__setattr__(self, name, _frozen(value))
        object.__setattr__(self, "robust", robust)
        object.__setattr__(self, "rails", tuple(self.rails))

    @property
    def n_poses(self) -> int:
        return len(self.vertex_ids)

    @property
    def n_edges(self) -> int:
        return len(self.edges_ij)

    def positions(self, ids: np.ndarray) -> np.ndarray:
        """Row of each vertex id in :attr:`vertex_ids` (ids must exist)."""
        return np.searchsorted(self.vertex_ids, np.asarray(ids, dtype=int))

    def robust_of(self, m: int) -> Robust | None:
        return self.robust[m] if self.robust else None

    def with_poses(self, poses_xyt: np.ndarray) -> "PoseGraph":
        """The same graph with other vertex poses (e.g. the optimum)."""
        return replace(self, poses_xyt=poses_xyt)


def chi2(graph: PoseGraph, poses_xyt: np.ndarray | None = None) -> float:
    """g2o χ² = Σ eᵀ Ω e over the edges (no robust kernel, priors excluded), ``e = Log(z⁻¹ (x_i⁻¹ x_j))``.

    This is GTSAM's BetweenFactorPose2 residual, so it equals 2 × the graph error of the edges.
    """
    poses = graph.poses_xyt if poses_xyt is None else se2.as_poses(poses_xyt).reshape(-1, 3)
    if graph.n_edges == 0:
        return 0.0
    pi = poses[graph.positions(graph.edges_ij[:, 0])]
    pj = poses[graph.positions(graph.edges_ij[:, 1])]
    e = se2.log(se2.between(graph.measured_xyt, se2.between(pi, pj)))
    return float(np.einsum("mi,mij,mj->", e, graph.information, e))


def chain_initial_guess(
    vertex_ids: np.ndarray, edges_ij: np.ndarray, measured_xyt: np.ndarray, first_xyt: np.ndarray | None = None
) -> np.ndarray:
    """Initial poses ``(N,3)`` by chaining edges in vertex order, starting from ``first_xyt`` (default zero).

    Vertex ``k`` is placed from the odometry edge ``k-1 -> k`` when there is one, else from any edge to a vertex
    placed before it. Raises ``InputError`` naming the first vertex no edge reaches.
    """
    ids = np.asarray(vertex_ids, dtype=int)
    edges = np.asarray(edges_ij, dtype=int).reshape(-1, 2)
    meas = np.asarray(measured_xyt, dtype=float).reshape(-1, 3)
    pos_i, pos_j = np.searchsorted(ids, edges[:, 0]), np.searchsorted(ids, edges[:, 1])
    # Orient every edge from the earlier to the later vertex, then keep for each later vertex the edge whose
    # earlier end is closest to it (the odometry edge when it exists).
    forward = pos_i < pos_j
    early = np.where(forward, pos_i, pos_j)
    late = np.where(forward, pos_j, pos_i)
    delta = np.where(forward[:, None], meas, se2.inverse(meas))
    order = np.lexsort((-early, late))
    late_sorted = late[order]
    first_of = np.unique(late_sorted, return_index=True)
    best = np.full(len(ids), -1)
    best[first_of[0]] = order[first_of[1]]
    poses = np.zeros((len(ids), 3))
    if first_xyt is not None:
        poses[0] = first_xyt
    missing = np.flatnonzero(best[1:] < 0)
    if missing.size:
        raise InputError(f"vertex {ids[missing[0] + 1]} has no edge to an earlier vertex: cannot chain an initial guess")
    for k in range(1, len(ids)):
        m = best[k]
        poses[k] = se2.compose(poses[early[m]], delta[m])
    return poses


def backend_from_pose_graph(
    graph: PoseGraph,
    config: BackendConfig | None = None,
    loop_robust: Robust | None = None,
    gauge_prior: bool = True,
) -> Backend:
    """A Backend holding every vertex (initial guess), edge, prior and rail of ``graph`` (not yet updated).

    Edges between consecutive vertices are recorded as odometry, the others as loop closures; ``loop_robust``
    (if given) wraps loop closures that carry no kernel of their own. With ``gauge_prior`` and no prior in the
    graph, a tight prior fixes the first vertex at its initial pose.
    """
    backend = Backend(config)
    for k, p in zip(graph.vertex_ids, graph.poses_xyt):
        backend.add_pose(int(k), p)
    for m in range(graph.n_edges):
        _add_edge(backend, graph, m, loop_robust)
    _add_unary(backend, graph, np.ones(len(graph.prior_ids), bool), np.ones(len(graph.rail_ids), bool))
    if gauge_prior and len(graph.prior_ids) == 0:
        backend.add_prior(int(graph.vertex_ids[0]), graph.poses_xyt[0], _GAUGE_COVARIANCE)
    return backend


def _is_odometry(graph: PoseGraph, m: int) -> bool:
    pi, pj = graph.positions(graph.edges_ij[m])
    return abs(int(pi) - int(pj)) == 1


def _add_edge(backend: Backend, graph: PoseGraph, m: int, loop_robust: Robust | None) -> None:
    i, j = (int(v) for v in graph.edges_ij[m])
    cov = np.linalg.inv(graph.information[m])
    cov = 0.5 * (cov + cov.T)
    robust = graph.robust_of(m)
    odometry = _is_odometry(graph, m)
    if robust is None and not odometry:
        robust = loop_robust
    kind = EdgeKind.ODOMETRY if odometry else EdgeKind.LOOP
    backend.add_between(i, j, graph.measured_xyt[m], cov, robust=robust, kind=kind)


def _add_unary(backend: Backend, graph: PoseGraph, prior_mask: np.ndarray, rail_mask: np.ndarray) -> None:
    for p in np.flatnonzero(prior_mask):
        cov = np.linalg.inv(graph.prior_information[p])
        backend.add_prior(int(graph.prior_ids[p]), graph.prior_xyt[p], 0.5 * (cov + cov.T))
    for r in np.flatnonzero(rail_mask):
        backend.add_rail_prior(int(graph.rail_ids[r]), graph.rails[r])


def pose_graph_from_backend(backend: Backend, poses_xyt: np.ndarray | None = None) -> PoseGraph:
    """The factors recorded in ``backend`` as a PoseGraph, with ``poses_xyt`` (default: its current estimate).

    Robust kernels, priors and rail priors are kept; Doppler velocity factors (``EdgeKind.VELOCITY``), GPS position
    priors and native factors without a Pose2 measurement have no PoseGraph form and are left out
    (``fgslam.io.g2o.write_backend_g2o`` keeps them).
    """
    order = np.argsort(backend.indices, kind="stable")
    ids = backend.indices[order]
    poses = (backend.estimate() if poses_xyt is None else np.asarray(poses_xyt, dtype=float))[order]
    edges, meas, info, robust = [], [], [], []
    pids, pxyt, pinfo, rids, rails = [], [], [], [], []
    for e in backend.edges:
        if e.kind is EdgeKind.RAIL:
            rids.append(e.i)
            rails.append(e.rail)
        elif e.kind is EdgeKind.VELOCITY or e.measured_xyt is None:
            continue  # 2-dof factors (Doppler, GPS) and native factors without a Pose2 measurement: no SE2 edge type
        elif e.kind is EdgeKind.PRIOR or e.j < 0:
            pids.append(e.i)
            pxyt.append(e.measured_xyt)
            pinfo.append(np.linalg.inv(e.covariance))
        else:
            edges.append((e.i, e.j))
            meas.append(e.measured_xyt)
            info.append(np.linalg.inv(e.covariance))
            robust.append(e.robust if e.robust is not None and e.robust.kernel is not RobustKernel.NONE else None)
    return PoseGraph(
        vertex_ids=ids,
        poses_xyt=poses,
        edges_ij=np.asarray(edges, dtype=int).reshape(-1, 2),
        measured_xyt=np.asarray(meas, dtype=float).reshape(-1, 3),
        information=np.asarray(info, dtype=float).reshape(-1, 3, 3),
        robust=tuple(robust) if any(r is not None for r in robust) else (),
        prior_ids=np.asarray(pids, dtype=int),
        prior_xyt=np.asarray(pxyt, dtype=float).reshape(-1, 3),
        prior_information=np.asarray(pinfo, dtype=float).reshape(-1, 3, 3),
        rail_ids=np.asarray(rids, dtype=int),
        rails=tuple(rails),
    )


class OptimizeMode(enum.Enum):
    BATCH = "batch"
    INCREMENTAL = "incremental"


class Initialisation(enum.Enum):
    """Where the batch optimiser starts: the graph's own poses (VERTEX lines or chained odometry) or LAGO."""

    GRAPH = "graph"
    LAGO = "lago"


@dataclass(frozen=True)
class OptimizeConfig:
    """How to optimise a pose graph.

    - ``mode``: batch Levenberg–Marquardt on the whole graph, or iSAM2 fed one vertex at a time.
    - ``max_iterations`` / ``relative_tolerance``: batch LM stopping rule.
    - ``initialisation``: batch start (``graph`` or ``lago``); incremental always starts each new vertex from
      the current estimate of the previous one composed with the edge that reaches it.
    - ``loop_kernel`` / ``loop_kernel_k``: robust kernel on every non-odometry edge without its own kernel.
    - ``gnc``: graduated non-convexity (TLS) instead of LM in batch mode.
    - ``final_updates``: extra iSAM2 iterations after the last vertex (incremental), no new factors.
    - ``qr_above_condition``: incremental mode switches iSAM2 to QR factorisation when some information matrix
      has a condition number above this (CSAIL, MIT and manhattan hold nearly singular ones on which iSAM2's Cholesky
      stops with "indeterminate linear system"; QR is slower but copes).
    """

    mode: OptimizeMode = OptimizeMode.BATCH
    max_iterations: int = 100
    relative_tolerance: float = 1e-6
    initialisation: Initialisation = Initialisation.GRAPH
    loop_kernel: RobustKernel = RobustKernel.NONE
    loop_kernel_k: float = 1.0
    gnc: bool = False
    final_updates: int = 2
    qr_above_condition: float = 1e3
    backend: BackendConfig = field(default_factory=BackendConfig)

    def __post_init__(self) -> None:
        for name, enum_type in (("mode", OptimizeMode), ("initialisation", Initialisation), ("loop_kernel", RobustKernel)):
            value = getattr(self, name)
            if not isinstance(value, enum_type):
                try:
                    object.__setattr__(self, name, enum_type(value))
                except ValueError:
                    raise InputError(f"{name} must be one of {[e.value for e in enum_type]}, got {value!r}") from None
        if self.max_iterations < 1 or self.final_updates < 0 or not self.relative_tolerance > 0:
            raise InputError("max_iterations >= 1, final_updates >= 0 and relative_tolerance > 0 required")
        if not (np.isfinite(self.loop_kernel_k) and self.loop_kernel_k > 0):
            raise InputError(f"loop_kernel_k must be positive, got {self.loop_kernel_k}")

    @property
    def loop_robust(self) -> Robust | None:
        if self.loop_kernel is RobustKernel.NONE:
            return None
        return Robust(self.loop_kernel, self.loop_kernel_k)


@dataclass(frozen=True)
class PoseGraphResult:
    """Outcome of :func:`optimize_pose_graph`.

    ``graph`` carries the optimised poses. ``chi2`` / ``initial_chi2`` are the plain g2o χ² of the edges
    (:func:`chi2`); ``objective`` is 2 × GTSAM's error of everything optimised (robust losses, priors, the gauge
    prior). ``iterations`` are LM iterations (batch) or iSAM2 updates (incremental); ``update_seconds (U,)``
    the wall time of each iSAM2 update (empty in batch mode); ``seconds`` the total optimisation time.
    """

    graph: PoseGraph
    mode: OptimizeMode
    chi2: float
    initial_chi2: float
    objective: float
    iterations: int
    seconds: float
    update_seconds: np.ndarray

    @property
    def poses_xyt(self) -> np.ndarray:
        return self.graph.poses_xyt

    def timing_summary(self) -> dict:
        """Per-update time statistics in seconds (all zero in batch mode)."""
        u = self.update_seconds
        if u.size == 0:
            return {"n_updates": 0, "mean": 0.0, "median": 0.0, "p95": 0.0, "max": 0.0, "total": 0.0}
        return {
            "n_updates": int(u.size),
            "mean": float(u.mean()),
            "median": float(np.median(u)),
            "p95": float(np.percentile(u, 95)),
            "max": float(u.max()),
            "total": float(u.sum()),
        }


def optimize_pose_graph(graph: PoseGraph, config: OptimizeConfig | None = None, progress: bool = False) -> PoseGraphResult:
    """Optimise ``graph`` in batch (LM/GNC on the whole graph) or incrementally (iSAM2, vertex by vertex; with a
    tqdm bar when ``progress``)."""
    config = config or OptimizeConfig()
    initial = chi2(graph)
    if config.mode is OptimizeMode.BATCH:
        poses, objective, iterations, seconds, updates = _optimize_batch(graph, config)
    else:
        poses, objective, iterations, seconds, updates = _optimize_incremental(graph, config, progress)
    return PoseGraphResult(
        graph=graph.with_poses(poses),
        mode=config.mode,
        chi2=chi2(graph, poses),
        initial_chi2=initial,
        objective=objective,
        iterations=iterations,
        seconds=seconds,
        update_seconds=_frozen(np.asarray(updates, dtype=float)),
    )


def _optimize_batch(graph: PoseGraph, config: OptimizeConfig):
    t0 = time.perf_counter()
    backend = backend_from_pose_graph(graph, config.backend, loop_robust=config.loop_robust)
    start = backend.lago_initial_guess() if config.initialisation is Initialisation.LAGO else None
    result = backend.optimize_batch(
        from_initial=True,
        max_iterations=config.max_iterations,
        relative_tolerance=config.relative_tolerance,
        gnc=config.gnc,
        initial_xyt=start,
    )
    seconds = time.perf_counter() - t0
    return result.poses_xyt, result.chi2, result.iterations, seconds, []


def _optimize_incremental(graph: PoseGraph, config: OptimizeConfig, progress: bool = False):
    n = graph.n_poses
    pos = graph.positions(graph.edges_ij.reshape(-1)).reshape(-1, 2)
    late = pos.max(axis=1)
    early = pos.min(axis=1)
    # edges grouped by the vertex that completes them, each group led by its odometry edge (earliest = k-1 last)
    order = np.lexsort((-early, late))
    bounds = np.searchsorted(late[order], np.arange(n + 1))
    prior_pos = graph.positions(graph.prior_ids)
    rail_pos = graph.positions(graph.rail_ids)
    loop_robust = config.loop_robust

    backend_config = config.backend
    if graph.n_edges and float(np.max(np.linalg.cond(graph.information))) > config.qr_above_condition:
        backend_config = replace(backend_config, factorization="QR")
    t0 = time.perf_counter()
    backend = Backend(backend_config)
    updates: list[float] = []
    vertices = range(n)
    if progress:
        from tqdm import tqdm

        vertices = tqdm(vertices, desc="iSAM2", unit="pose", leave=False)
    for k in vertices:
        vid = int(graph.vertex_ids[k])
        group = order[bounds[k] : bounds[k + 1]]
        if k == 0:
            init = graph.poses_xyt[0]
        elif group.size:
            m = group[0]
            prev = int(graph.vertex_ids[early[m]])
            delta = graph.measured_xyt[m] if pos[m, 0] == early[m] else se2.inverse(graph.measured_xyt[m])
            init = se2.compose(backend.pose(prev), delta)
        else:
            # not connected to the past yet: keep the graph's relative placement to the previous vertex
            rel = se2.between(graph.poses_xyt[k - 1], graph.poses_xyt[k])
            init = se2.compose(backend.pose(int(graph.vertex_ids[k - 1])), rel)
        backend.add_pose(vid, init)
        for m in group:
            _add_edge(backend, graph, int(m), loop_robust)
        _add_unary(backend, graph, prior_pos == k, rail_pos == k)
        if k == 0 and len(graph.prior_ids) == 0:
            backend.add_prior(vid, init, _GAUGE_COVARIANCE)
        tu = time.perf_counter()
        backend.update()
        updates.append(time.perf_counter() - tu)
    for _ in range(config.final_updates):
        tu = time.perf_counter()
        backend.update()
        updates.append(time.perf_counter() - tu)
    poses = backend.estimate()
    seconds = time.perf_counter() - t0
    if not np.all(np.isfinite(poses)):
        raise FgslamError("iSAM2 returned non-finite poses")
    return poses, 2.0 * backend.error(), backend.n_updates, seconds, updates
