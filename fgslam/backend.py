"""The factor-graph backend: a GTSAM iSAM2 smoother over 2D poses, plus a batch path on the same graph.

Callers pass numpy arrays and fgslam dataclasses; GTSAM types stay inside this module and ``factors``.
Poses are indexed by non-negative integers ``k`` and stored under ``gtsam.symbol_shorthand.X(k)``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from fgslam import se2
from fgslam.errors import FgslamError, InputError
from fgslam.factors_doppler import velocity_translation_factor
from fgslam.factors_odometry import SCALE_KEY, scale_prior_factor, scaled_odometry_factor
from fgslam.factors import Robust, RobustKernel, gaussian_noise, pose2, pose2_to_xyt, rail_prior_factor
from fgslam.types import Rail, validate_covariance

__all__ = ["BackendConfig", "Backend", "EdgeKind", "Edge", "BatchResult", "pose_key"]


def _one_line(exc: Exception) -> str:
    """GTSAM's exception texts span many lines (with a tutorial link); keep the sentence that says what failed."""
    text = str(exc).split("Thrown when")[0]
    return " ".join(text.split()) or type(exc).__name__


def pose_key(k: int) -> int:
    """GTSAM key of pose ``k``."""
    return X(int(k))


class EdgeKind(enum.Enum):
    PRIOR = "prior"
    BETWEEN = "between"
    ODOMETRY = "odometry"
    LOOP = "loop"
    RAIL = "rail"
    VELOCITY = "velocity"


@dataclass(frozen=True)
class Edge:
    """A record of one factor in the graph, GTSAM-free (for export and reports).

    ``j`` is ``-1`` for unary factors. ``measured_xyt (3,)`` and ``covariance (3,3)`` are the relative pose
    ``x_i^-1 x_j`` (or the prior pose) and its covariance in the body frame of ``x_i``; for ``RAIL`` they are
    ``None`` and ``rail`` is set; for ``VELOCITY`` (a 2-dof between-translation) they are ``None`` and
    ``translation_xy (2,)`` / ``translation_cov (2,2)`` are set.
    """

    kind: EdgeKind
    i: int
    j: int
    measured_xyt: np.ndarray | None
    covariance: np.ndarray | None
    robust: Robust | None = None
    rail: Rail | None = None
    translation_xy: np.ndarray | None = None
    translation_cov: np.ndarray | None = None


@dataclass(frozen=True)
class BackendConfig:
    """iSAM2 settings. ``relinearize_threshold`` is on the tangent-space step; ``extra_updates`` are
    additional iSAM2 iterations (with no new factors) run after every ``update()``."""

    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    extra_updates: int = 0
    factorization: str = "CHOLESKY"  # or "QR" (slower, more robust on ill-conditioned graphs)

    def __post_init__(self) -> None:
        if self.factorization not in ("CHOLESKY", "QR"):
            raise InputError(f"factorization must be CHOLESKY or QR, got {self.factorization!r}")
        if self.relinearize_threshold <= 0 or self.relinearize_skip < 1 or self.extra_updates < 0:
            raise InputError("relinearize_threshold > 0, relinearize_skip >= 1 and extra_updates >= 0 required")


@dataclass(frozen=True)
class BatchResult:
    """Result of a batch optimisation: ``poses_xyt (N,3)`` in the order of ``indices (N,)``."""

    indices: np.ndarray
    poses_xyt: np.ndarray
    error: float
    initial_error: float
    iterations: int

    @property
    def chi2(self) -> float:
        """χ² = 2 × GTSAM's error (the convention of g2o and SE-Sync)."""
        return 2.0 * self.error


@dataclass
class _Pending:
    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)


class Backend:
    """An incremental 2D pose graph on iSAM2.

    Add poses (with initial guesses) and factors, then call :meth:`update`: only the factors and values added
    since the previous call are handed to iSAM2. The whole graph is also kept, so :meth:`optimize_batch` can run
    Levenberg–Marquardt (or GNC) on it for offline use.
    """

    def __init__(self, config: BackendConfig | None = None):
        self.config = config or BackendConfig()
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        params.setFactorization(self.config.factorization)
        self._isam = gtsam.ISAM2(params)
        self._graph = gtsam.NonlinearFactorGraph()
        self._initial = gtsam.Values()
        self._pending = _Pending()
        self._indices: list[int] = []
        self._index_set: set[int] = set()
        self._edges: list[Edge] = []
        self._estimate: gtsam.Values | None = None
        self._n_updates = 0

    # ------------------------------------------------------------------ building
    @property
    def n_poses(self) -> int:
        return len(self._indices)

    @property
    def n_factors(self) -> int:
        return self._graph.size()

    @property
    def indices(self) -> np.ndarray:
        """Pose indices in insertion order ``(N,)``."""
        return np.asarray(self._indices, dtype=int)

    @property
    def edges(self) -> tuple[Edge, ...]:
        return tuple(self._edges)

    def has_pose(self, k: int) -> bool:
        return int(k) in self._index_set

    def add_pose(self, k: int, initial_xyt: np.ndarray) -> None:
        """Add pose ``k`` with an initial guess ``[x, y, theta]``."""
        k = self._check_index(k)
        if k in self._index_set:
            raise InputError(f"pose {k} already exists")
        init = se2.as_poses(np.asarray(initial_xyt, dtype=float).reshape(3), name=f"initial guess of pose {k}")
        self._index_set.add(k)
        self._indices.append(k)
        self._pending.values.insert(pose_key(k), pose2(init))
        self._initial.insert(pose_key(k), pose2(init))

    def add_prior(self, k: int, pose_xyt: np.ndarray, covariance: np.ndarray) -> None:
        """Absolute prior on pose ``k`` with a 3x3 covariance in its body frame."""
        self._require(k)
        meas = se2.as_poses(np.asarray(pose_xyt, dtype=float).reshape(3), name="prior pose")
        cov = validate_covariance(covariance, name=f"prior covariance of pose {k}")
        self._add(gtsam.PriorFactorPose2(pose_key(k), pose2(meas), gaussian_noise(cov)))
        self._edges.append(Edge(EdgeKind.PRIOR, int(k), -1, meas, cov))

    def add_between(
        self,
        i: int,
        j: int,
        measured_xyt: np.ndarray,
        covariance: np.ndarray,
        robust: Robust | None = None,
        kind: EdgeKind = EdgeKind.BETWEEN,
    ) -> None:
        """Relative-pose measurement ``x_i^-1 x_j`` with a 3x3 covariance in the body frame of ``x_i``."""
        self._require(i)
        self._require(j)
        if int(i) == int(j):
            raise InputError(f"between-factor from pose {i} to itself")
        meas = se2.as_poses(np.asarray(measured_xyt, dtype=float).reshape(3), name=f"measurement {i}->{j}")
        cov = validate_covariance(covariance, name=f"covariance of {kind.value} {i}->{j}")
        noise = gaussian_noise(cov, robust)
        self._add(gtsam.BetweenFactorPose2(pose_key(i), pose_key(j), pose2(meas), noise))
        self._edges.append(Edge(kind, int(i), int(j), meas, cov, robust))

    def add_odometry(self, i: int, j: int, delta_xyt: np.ndarray, covariance: np.ndarray) -> None:
        """Odometry between consecutive poses (a between-factor recorded as odometry)."""
        self.add_between(i, j, delta_xyt, covariance, kind=EdgeKind.ODOMETRY)

    def add_loop_closure(
        self, i: int, j: int, measured_xyt: np.ndarray, covariance: np.ndarray, robust: Robust | None = None
    ) -> None:
        """Loop-closure between-factor, Cauchy-robust by default."""
        robust = robust or Robust(RobustKernel.CAUCHY, 1.0)
        self.add_between(i, j, measured_xyt, covariance, robust=robust, kind=EdgeKind.LOOP)

    def add_rail_prior(self, k: int, rail: Rail) -> None:
        """Rail-prior factor on pose ``k`` (DESIGN.md §4): lateral offset and heading, nothing along the track."""
        self._require(k)
        if not isinstance(rail, Rail):
            raise InputError(f"rail must be a fgslam.types.Rail, got {type(rail).__name__}")
        self._add(rail_prior_factor(pose_key(k), rail))
        self._edges.append(Edge(EdgeKind.RAIL, int(k), -1, None, None, rail=rail))

    def add_velocity(self, i: int, j: int, velocity_xy: np.ndarray, covariance_xy: np.ndarray, dt: float) -> None:
        """Velocity constraint (e.g. Doppler ego-velocity) between poses ``i`` and ``j``, ``dt`` seconds apart.

        ``velocity_xy (2,)`` (m/s) and ``covariance_xy (2,2)`` are in the body frame of ``x_i``; the factor
        constrains the translation ``R_i^T (t_j - t_i)`` to ``v dt`` with covariance ``Σ dt²`` (constant velocity,
        straight motion over ``dt``) and leaves the relative heading free (see ``fgslam.factors_doppler``).
        """
        self._require(i)
        self._require(j)
        if int(i) == int(j):
            raise InputError(f"velocity factor from pose {i} to itself")
        if not (np.isfinite(dt) and dt > 0):
            raise InputError(f"velocity factor {i}->{j}: dt must be positive, got {dt}")
        v = np.asarray(velocity_xy, dtype=float).reshape(-1)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise InputError(f"velocity factor {i}->{j}: velocity must be two finite numbers, got {velocity_xy!r}")
        cov = validate_covariance(covariance_xy, dim=2, name=f"velocity covariance {i}->{j}") * float(dt) ** 2
        meas = v * float(dt)
        self._add(velocity_translation_factor(pose_key(i), pose_key(j), meas, cov))
        self._edges.append(Edge(EdgeKind.VELOCITY, int(i), int(j), None, None, translation_xy=meas, translation_cov=cov))

    def add_odometry_scale(self, initial: float = 1.0, sigma: float = 0.05) -> None:
        """Add the odometry scale variable ``c`` (true increment = c × measured translation) with prior
        ``N(initial, sigma²)``; used by :meth:`add_scaled_odometry` (``fgslam.factors_odometry``)."""
        if self._initial.exists(SCALE_KEY):
            raise InputError("the odometry scale variable already exists")
        if not (np.isfinite(initial) and initial > 0 and np.isfinite(sigma) and sigma > 0):
            raise InputError(f"odometry scale prior must be positive and finite, got {initial}, {sigma}")
        self._pending.values.insert(SCALE_KEY, np.array([float(initial)]))
        self._initial.insert(SCALE_KEY, np.array([float(initial)]))
        self._add(scale_prior_factor(initial, sigma))

    def add_scaled_odometry(self, i: int, j: int, delta_xyt: np.ndarray, covariance: np.ndarray) -> None:
        """Odometry ``i -> j`` whose measured translation is multiplied by the scale variable (add it first).

        Recorded in :attr:`edges` as ``ODOMETRY`` with the raw measurement; multiply its translation by
        :meth:`odometry_scale` to export it as a plain between-edge."""
        self._require(i)
        self._require(j)
        if not self._initial.exists(SCALE_KEY):
            raise InputError("add_scaled_odometry needs add_odometry_scale first")
        meas = se2.as_poses(np.asarray(delta_xyt, dtype=float).reshape(3), name=f"odometry {i}->{j}")
        cov = validate_covariance(covariance, name=f"covariance of odometry {i}->{j}")
        self._add(scaled_odometry_factor(pose_key(i), pose_key(j), meas, cov))
        self._edges.append(Edge(EdgeKind.ODOMETRY, int(i), int(j), meas, cov))

    def odometry_scale(self) -> float:
        """Current estimate of the odometry scale variable (1.0 when it was never added)."""
        if not self._initial.exists(SCALE_KEY):
            return 1.0
        if self._pending.graph.size() or self._pending.values.size():
            self.update()
        return float(self._isam.calculateEstimateVector(SCALE_KEY)[0])

    def add_position_prior(self, k: int, position_xy: np.ndarray, covariance_xy: np.ndarray,
                           robust: Robust | None = None) -> None:
        """Position-only prior (e.g. a GPS fix) on pose ``k``: world ``position_xy (2,)`` with a 2x2 world
        covariance, heading free (``fgslam.factors_gps``). Recorded as a ``PRIOR`` edge with ``translation_xy``."""
        from fgslam.factors_gps import position_prior_factor

        self._require(k)
        z = np.asarray(position_xy, dtype=float).reshape(-1)
        if z.shape != (2,) or not np.all(np.isfinite(z)):
            raise InputError(f"position prior on pose {k}: need two finite numbers, got {position_xy!r}")
        cov = validate_covariance(covariance_xy, dim=2, name=f"position prior covariance of pose {k}")
        self._add(position_prior_factor(pose_key(k), z, cov, robust))
        self._edges.append(Edge(EdgeKind.PRIOR, int(k), -1, None, None, robust, translation_xy=z, translation_cov=cov))

    # ------------------------------------------------------------------ solving
    def update(self) -> None:
        """Hand the factors and values added since the last call to iSAM2 (never the old ones)."""
        try:
            self._isam.update(self._pending.graph, self._pending.values)
            for _ in range(self.config.extra_updates):
                self._isam.update()
        except RuntimeError as exc:
            raise FgslamError(f"iSAM2 update failed (is every pose constrained?): {_one_line(exc)}") from None
        self._pending = _Pending()
        self._estimate = None
        self._n_updates += 1

    @property
    def n_updates(self) -> int:
        return self._n_updates

    def _current(self) -> gtsam.Values:
        if self._pending.graph.size() or self._pending.values.size():
            self.update()
        if self._estimate is None:
            self._estimate = self._isam.calculateEstimate()
        return self._estimate

    def estimate(self) -> np.ndarray:
        """Current iSAM2 estimate ``poses_xyt (N,3)`` in the order of :attr:`indices`. Flushes pending factors."""
        values = self._current()
        return np.array([pose2_to_xyt(values.atPose2(pose_key(k))) for k in self._indices]).reshape(-1, 3)

    def pose(self, k: int) -> np.ndarray:
        """Current estimate of pose ``k`` ``(3,)``. Flushes pending factors."""
        self._require(k)
        if self._pending.graph.size() or self._pending.values.size():
            self.update()
        if self._estimate is not None:
            return pose2_to_xyt(self._estimate.atPose2(pose_key(k)))
        # one variable only: a full calculateEstimate per step would make incremental runs O(N^2)
        return pose2_to_xyt(self._isam.calculateEstimatePose2(pose_key(k)))

    def marginal_covariance(self, k: int) -> np.ndarray:
        """Marginal covariance ``(3,3)`` of pose ``k`` in its body frame (GTSAM's Pose2 tangent)."""
        self._require(k)
        self._current()
        try:
            return np.asarray(self._isam.marginalCovariance(pose_key(k)))
        except RuntimeError as exc:
            raise FgslamError(f"marginal covariance of pose {k} failed: {_one_line(exc)}") from None

    def joint_covariance(self, indices) -> np.ndarray:
        """Joint marginal covariance ``(3n,3n)`` of poses ``indices`` (blocks in that order, each pose in its body
        frame, GTSAM's Pose2 tangent), from iSAM2."""
        idx = [int(k) for k in indices]
        for k in idx:
            self._require(k)
        if len(set(idx)) != len(idx):
            raise InputError(f"joint covariance: repeated pose index in {idx}")
        self._current()
        keys = [pose_key(k) for k in idx]
        try:
            joint = self._isam.jointMarginalCovariance(keys)
            cov = np.block([[np.asarray(joint.at(a, b)) for b in keys] for a in keys])
        except RuntimeError as exc:
            raise FgslamError(f"joint marginal of poses {idx[:3]}... failed: {_one_line(exc)}") from None
        return 0.5 * (cov + cov.T)

    def error(self, poses_xyt: np.ndarray | None = None) -> float:
        """GTSAM error (½ Σ‖r‖²) of the whole graph at the given poses (default: the current estimate)."""
        if poses_xyt is None:
            values = self._current()
        else:
            values = self._values_from(poses_xyt)
        return float(self._graph.error(values))

    def optimize_batch(
        self,
        from_initial: bool = False,
        max_iterations: int = 100,
        relative_tolerance: float = 1e-6,
        gnc: bool = False,
        initial_xyt: np.ndarray | None = None,
    ) -> BatchResult:
        """Levenberg–Marquardt (or GNC with a TLS loss when ``gnc``) on the whole graph.

        Starts from ``initial_xyt (N,3)`` (order of :attr:`indices`) when given, else from the current iSAM2
        estimate, or from the initial guesses when ``from_initial``. The iSAM2 state is not changed.
        """
        if self.n_poses == 0:
            raise FgslamError("cannot optimise an empty graph")
        if initial_xyt is not None:
            start = self._values_from(initial_xyt)
        elif from_initial or self._n_updates == 0:
            start = self._initial
        else:
            start = self._merged_current()
        initial_error = float(self._graph.error(start))
        try:
            if gnc:
                params = gtsam.GncLMParams()
                params.setLossType(gtsam.GncLossType.TLS)
                params.setMaxIterations(max_iterations)
                optimizer = gtsam.GncLMOptimizer(self._graph, start, params)
                result = optimizer.optimize()
                iterations = max_iterations
            else:
                params = gtsam.LevenbergMarquardtParams()
                params.setMaxIterations(max_iterations)
                params.setRelativeErrorTol(relative_tolerance)
                optimizer = gtsam.LevenbergMarquardtOptimizer(self._graph, start, params)
                result = optimizer.optimize()
                iterations = int(optimizer.iterations())
        except RuntimeError as exc:
            raise FgslamError(f"batch optimisation failed: {_one_line(exc)}") from None
        poses = np.array([pose2_to_xyt(result.atPose2(pose_key(k))) for k in self._indices]).reshape(-1, 3)
        return BatchResult(
            indices=self.indices,
            poses_xyt=poses,
            error=float(self._graph.error(result)),
            initial_error=initial_error,
            iterations=iterations,
        )

    def lago_initial_guess(self) -> np.ndarray:
        """LAGO linear initialisation (Carlone et al. 2014) of the whole graph ``(N,3)``, order of :attr:`indices`.

        GTSAM's ``lago.initialize`` accepts only diagonal noise models, so every between-factor and prior enters
        with the diagonal of its covariance (robust kernels and rail priors are left out): an initial guess only.
        """
        if self.n_poses == 0:
            raise FgslamError("cannot initialise an empty graph")
        graph = gtsam.NonlinearFactorGraph()
        priors = []
        for e in self._edges:
            if e.kind is EdgeKind.RAIL:
                continue
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.diag(e.covariance)))
            if e.kind is EdgeKind.PRIOR:
                priors.append(gtsam.PriorFactorPose2(pose_key(e.i), pose2(e.measured_xyt), noise))
            else:
                graph.add(gtsam.BetweenFactorPose2(pose_key(e.i), pose_key(e.j), pose2(e.measured_xyt), noise))
        # lago fails with "map::at" unless a between-factor comes first and some prior exists
        if not priors:
            first = pose_key(self._indices[0])
            anchor = gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)
            priors = [gtsam.PriorFactorPose2(first, self._initial.atPose2(first), anchor)]
        for factor in priors:
            graph.add(factor)
        try:
            try:
                values = gtsam.lago.initialize(graph)
            except IndexError:
                # "map::at" also when some k -> k+1 odometry edge is missing: use a spanning tree instead
                values = gtsam.lago.initialize(graph, False)
        except (RuntimeError, ValueError, IndexError) as exc:
            raise FgslamError(f"LAGO initialisation failed: {_one_line(exc)}") from None
        return np.array([pose2_to_xyt(values.atPose2(pose_key(k))) for k in self._indices]).reshape(-1, 3)

    # ------------------------------------------------------------------ helpers
    def _merged_current(self) -> gtsam.Values:
        """iSAM2 estimate for the poses it has, initial guesses for the ones still pending."""
        est = self._isam.calculateEstimate()
        merged = gtsam.Values(self._initial)
        merged.update(est)
        return merged

    def _values_from(self, poses_xyt: np.ndarray) -> gtsam.Values:
        poses = se2.as_poses(poses_xyt)
        if poses.shape != (self.n_poses, 3):
            raise InputError(f"expected ({self.n_poses}, 3) poses, got {poses.shape}")
        values = gtsam.Values()
        for k, p in zip(self._indices, poses):
            values.insert(pose_key(k), pose2(p))
        return values

    def _add(self, factor: gtsam.NonlinearFactor) -> None:
        self._pending.graph.add(factor)
        self._graph.add(factor)

    @staticmethod
    def _check_index(k: int) -> int:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or int(k) < 0:
            raise InputError(f"pose index must be a non-negative integer, got {k!r}")
        return int(k)

    def _require(self, k: int) -> None:
        k = self._check_index(k)
        if k not in self._index_set:
            raise InputError(f"pose {k} does not exist (add it with add_pose first)")
