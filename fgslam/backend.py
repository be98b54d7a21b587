"""The factor-graph backend: a GTSAM iSAM2 smoother over 2D poses, plus a batch path on the same graph.

Callers pass numpy arrays and fgslam dataclasses; GTSAM types stay inside this module and the ``factors*``
modules, except through the documented escape hatch (:attr:`Backend.isam`, :attr:`Backend.graph`,
:attr:`Backend.values`, :meth:`Backend.add_factor`). Poses are indexed by integers ``0 <= k < 2**56`` and stored
under ``gtsam.symbol_shorthand.X(k)``.

Contracts (the same in every docstring of this module):

- **Staging and commit.** ``add_*`` and :meth:`Backend.remove_factors` only stage changes; :meth:`Backend.update`
  hands the staged factors, values and removals to iSAM2 all-or-nothing. When it fails, the staged changes are
  discarded, the backend is exactly as after the previous successful update, and an :class:`UpdateError` names the
  cause (:class:`UpdateFailure`), the key and the factors.
- **Reads never change state.** ``pose``, ``estimate``, ``marginal_covariance``, ``joint_covariance``, ``error``,
  ``odometry_scale``, ``edges`` never call iSAM2's update: they answer from the last successful update; a pose staged
  since then is reported at its initial guess (and has no marginal yet).
- **Threading.** Every public method holds one internal re-entrant lock, so one writer thread and any number of
  reader threads may share a Backend; each call sees the state between two whole calls. The escape hatch objects
  (``isam``, ``graph``) are not guarded once handed out.
- **Covariance frame of a relative pose.** ``add_between(i, j, z, Σ)`` is GTSAM's ``BetweenFactorPose2``: the
  measurement model is ``x_i⁻¹ x_j = z · Exp(δ)``, ``δ ~ N(0, Σ)``: ``Σ`` is in the Pose2 tangent *at the
  measurement*, i.e. its translation axes are those of the frame of ``x_j`` (as placed by ``z``), not of ``x_i``.
  For small noise the relative translation in ``x_i``'s axes has covariance ``R(z_θ) Σ_xy R(z_θ)ᵀ``. This is also
  the frame of the scan matcher's ``MatchResult.covariance`` (tangent at the matched relative pose), so matches go
  in unchanged. A prior ``add_prior(k, p, Σ)`` is ``x_k = p · Exp(δ)``: ``Σ`` in the body frame of ``x_k``.
- **Marginalisation (fixed lag).** :meth:`Backend.marginalize` freezes committed poses: every factor touching
  them is replaced by its first-order marginal on the variables it shares with the rest, either as one
  ``gtsam.LinearContainerFactor`` at the current estimate with iSAM2 restarted on the remaining factors
  (``Marginalization.RESTART``), or in place by ``ISAM2.marginalizeLeaves`` on a Bayes tree kept in time order
  (``Marginalization.LEAVES``: no restart, so no stall; fgslam/docs/factors.md, "Marginalisation").
  A frozen pose keeps its estimate and marginal covariance of that moment (``pose``, ``estimate``,
  ``marginal_covariance`` still answer for it; it never changes again); no factor can be added on it, except that
  a between-measurement from (or to) a frozen pose becomes a prior on the live one (the frozen pose composed with
  the measurement, its covariance plus the frozen marginal carried into the live pose's frame), recorded as a
  ``PRIOR`` edge with ``frozen_from`` set. :attr:`edges` (and every export built on it) holds the live factors
  only; odometry-scale segments left with no live odometry are frozen with the poses.
- **Marginals** are in the body frame (GTSAM's tangent, ``x ⊕ ξ = x · Exp(ξ)``) by default, or in world axes
  ``(x, y, θ)`` with ``frame="world"`` (first order: ``J Σ Jᵀ`` with ``J = diag(R(θ), 1)``).
"""

from __future__ import annotations

import enum
import json
import math
import numbers
import threading
from dataclasses import asdict, dataclass, field
from functools import wraps
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from fgslam import se2
from fgslam.errors import FgslamError, InputError
from fgslam.factors import Robust, RobustKernel, gaussian_noise, pose2, pose2_to_xyt, rail_prior_factor
from fgslam.factors_doppler import velocity_translation_factor
from fgslam.factors_gps import position_prior_factor
from fgslam.factors_odometry import scale_key, scale_prior_factor, scale_segment, scale_walk_factor, scaled_odometry_factor
from fgslam.types import Rail, validate_covariance

__all__ = [
    "BackendConfig",
    "Backend",
    "EdgeKind",
    "Edge",
    "BatchResult",
    "ConvergeResult",
    "CovarianceFrame",
    "UpdateError",
    "UpdateFailure",
    "Marginalization",
    "as_robust",
    "pose_key",
    "SAVE_FORMAT_VERSION",
]

_REORDER_MAX = 400  # Marginalization.LEAVES: variables up to which a tree out of time order is rebuilt at once
_MARGINAL_BAND = 40  # live poses after the frozen ones whose factors enter their marginal (Backend._band_marginals)
_LAST_RANK = 2**31 - 1  # the newest odometry scale's time rank (KeyGroupMap groups are C ints)
MAX_POSE_INDEX = 2**56 - 1  # a GTSAM Symbol keeps 8 bits for the character, 56 for the index
SAVE_FORMAT_VERSION = 4  # 4: the QR fallback; 3: frozen (marginalised) poses; 2: odometry-scale segments; 1: one scale
_DETERMINATE_RTOL = 1e-10  # QR: the Jacobi-scaled joint marginal information of the new variables must exceed this


def _one_line(exc: BaseException) -> str:
    """GTSAM's exception texts span many lines (with a tutorial link); keep the sentence that says what failed."""
    text = str(exc).split("Thrown when")[0]
    return " ".join(text.split()) or type(exc).__name__


def _indeterminate(exc: BaseException) -> bool:
    """GTSAM's IndeterminantLinearSystemException (raised as a RuntimeError by the wrapper)."""
    text = _one_line(exc)
    return "Indeterminate" in text or "ndeterminant" in text


def _key_name(key: int) -> str:
    """``pose 3`` for pose keys, ``the odometry scale of segment 2`` for a scale, GTSAM's name (``l7``) otherwise."""
    if scale_segment(key) >= 0:
        return f"the odometry scale of segment {scale_segment(key)}"
    sym = gtsam.Symbol(key)
    if chr(sym.chr()) == "x":
        return f"pose {sym.index()}"
    return f"variable {gtsam.DefaultKeyFormatter(key)}"


_INDEX_BITS = 56  # a gtsam.Symbol key: the character in the top 8 bits, the index in the 56 below
_X_KEY = ord("x") << _INDEX_BITS
_SCALE_CHR = ord("c")  # fgslam.factors_odometry.scale_key's character


def pose_key(k: int) -> int:
    """GTSAM key of pose ``k`` (``X(k)``, composed here without a call into GTSAM; GTSAM's own error outside
    its index range)."""
    k = int(k)
    return _X_KEY | k if 0 <= k < 1 << _INDEX_BITS else X(k)


def _is_scale(key: int) -> bool:
    """``scale_segment(key) >= 0`` without building a ``gtsam.Symbol``."""
    return key >> _INDEX_BITS == _SCALE_CHR


def _pose_index(key: int) -> int:
    """Pose index of a GTSAM key, or ``-1`` when the key is not a pose."""
    sym = gtsam.Symbol(key)
    return int(sym.index()) if chr(sym.chr()) == "x" else -1


class EdgeKind(enum.Enum):
    PRIOR = "prior"
    BETWEEN = "between"
    ODOMETRY = "odometry"
    LOOP = "loop"
    RAIL = "rail"
    VELOCITY = "velocity"
    OTHER = "other"  # a native GTSAM factor given to add_factor that is none of the above


class CovarianceFrame(enum.Enum):
    """Axes of a returned pose covariance: GTSAM's body-frame tangent, or world ``(x, y, θ)``."""

    BODY = "body"
    WORLD = "world"


class Marginalization(enum.Enum):
    """How :meth:`Backend.marginalize` takes poses out of iSAM2 (fgslam/docs/factors.md, "Marginalisation").

    ``RESTART``: one LinearContainerFactor of the frozen factors, then a fresh iSAM2 over the live graph (one batch
    elimination: its cost grows with the window). ``LEAVES``: every update eliminates in time order (constrained
    keys), so the oldest poses are leaves of the Bayes tree and GTSAM's ``ISAM2.marginalizeLeaves`` removes them in
    place (cost: the frozen poses' cliques and their marginals, not the window)."""

    RESTART = "restart"
    LEAVES = "leaves"


class UpdateFailure(enum.Enum):
    """Why :meth:`Backend.update` refused or failed."""

    INDETERMINATE = "indeterminate"  # some variable is not (fully) constrained, or the system is too ill-conditioned
    DUPLICATE_KEY = "duplicate key"  # a staged variable is already in iSAM2 (only via the escape hatch)
    MISSING_KEY = "missing key"  # a staged factor refers to a variable neither in iSAM2 nor staged
    BAD_FACTOR = "bad factor"  # a factor's error or Jacobian cannot be evaluated, or is not finite


class UpdateError(FgslamError):
    """:meth:`Backend.update` failed; the backend is exactly as after the previous successful update.

    ``cause`` is an :class:`UpdateFailure`, ``key`` the GTSAM key involved (or ``None``), ``factor_ids`` the ids of
    the staged factors involved (see :attr:`Edge.id`).
    """

    def __init__(self, cause: UpdateFailure, message: str, key: int | None = None, factor_ids: tuple[int, ...] = ()):
        super().__init__(f"iSAM2 update refused ({cause.value}): {message}; the staged changes were discarded")
        self.cause = cause
        self.key = key
        self.factor_ids = tuple(factor_ids)


@dataclass(frozen=True)
class Edge:
    """A record of one factor in the graph, GTSAM-free (for export and reports).

    ``id`` is the factor's stable id (returned by the ``add_*`` call, used by :meth:`Backend.remove_factors`).
    ``j`` is ``-1`` for unary factors. ``measured_xyt (3,)`` and ``covariance (3,3)`` are the relative pose
    ``z = x_i⁻¹ x_j`` (or the prior pose) and its covariance in the Pose2 tangent at ``z`` (``x_i⁻¹ x_j =
    z · Exp(δ)``: translation axes of the frame of ``x_j``; for a prior, the body frame of ``x_i``; see the module
    docstring). For ``RAIL`` they are ``None`` and ``rail`` is set; for ``VELOCITY`` (a 2-dof between-translation,
    ``R_iᵀ(t_j − t_i)`` in the axes of ``x_i``) and GPS position priors (kind ``PRIOR``, world axes) they are ``None``
    and ``translation_xy (2,)`` / ``translation_cov (2,2)`` are set. ``scaled`` marks odometry whose translation is
    multiplied by an odometry-scale variable, that of segment ``scale_segment`` (``None`` when not scaled). ``native`` is the GTSAM class name of a factor given to
    :meth:`Backend.add_factor` (its measurement fields are set when it is a ``BetweenFactorPose2`` /
    ``PriorFactorPose2`` with a Gaussian or robust-Gaussian noise model). ``frozen_from``: this ``PRIOR`` is a
    between-measurement to/from that frozen pose (:meth:`Backend.marginalize`), ``measured_xyt`` the composed pose.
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
    id: int = -1
    scaled: bool = False
    native: str | None = None
    scale_segment: int | None = None
    frozen_from: int | None = None  # a between-measurement from this frozen pose, added as a prior on ``i``


@dataclass(frozen=True)
class BackendConfig:
    """iSAM2 settings. ``relinearize_threshold`` is on the tangent-space step; ``extra_updates`` are
    additional iSAM2 iterations (with no new factors) run after every ``update()``.

    ``relinearize_threshold_xy`` (None: ``relinearize_threshold`` for every dimension): a separate threshold (m)
    for the translation of poses (θ keeps ``relinearize_threshold``), and then the odometry scales are never
    relinearised (every factor on them is linear in the scale, so relinearising them changes nothing but the
    cost). Why: on a long run without an absolute reference along the track, each update shifts many old poses
    rigidly by a few millimetres to centimetres; a between-factor's linearisation does not depend on a common
    shift, yet the 1 cm default relinearises (and re-eliminates) all of them, so the cost per update grows with
    the run (benchmarks/results/online_latency.md).

    ``wildfire_threshold`` (GTSAM's default 0.001): iSAM2 stops back-substituting into a subtree whose solution
    changed by less than this (per tangent component), so :meth:`Backend.pose` of an old pose may lag by up to
    that much; :meth:`Backend.estimate` (and everything built on it: trajectories, exports) always back-substitutes
    the whole tree (``calculateBestEstimate``). A larger value keeps the per-update cost flat on long chains whose
    weak direction shifts every old pose a little at each update.

    ``factorization``: how iSAM2 eliminates its cliques. GTSAM's Cholesky (the default) refuses a clique as
    "indeterminate" when a pivot falls by 2^12 or more from its diagonal entry while the variables before it in the
    clique are eliminated (measured on GTSAM 4.3.0), a test of scale, not of rank: it also refuses well-posed
    systems that tie two variables 4,096 times more stiffly than anything else fixes them (a stop: a 1 mm odometry
    increment at its 0.5 mm sigma next to an along-track position known to 2 m or worse;
    benchmarks/results/memory.md, 2026-12-18 f/g). When it refuses an update, :meth:`Backend.update`
    re-runs the session's steps and that update on a QR iSAM2 and keeps it when the new variables' joint marginal
    information is positive definite (Jacobi-scaled smallest eigenvalue > 1e-10); the session then stays on QR
    until the next restart of iSAM2 (:meth:`Backend.marginalize` with ``RESTART``), which tries Cholesky again
    (:attr:`Backend.n_qr_fallbacks` counts them). With QR (chosen here or as the fallback) every update that adds
    variables or removes factors is checked the same way, because QR itself does not refuse a rank-deficient system
    (it leaves the unconstrained direction at its initial guess).

    ``marginalization`` (:class:`Marginalization`): how :meth:`Backend.marginalize` works. ``LEAVES`` also makes
    every update eliminate in time order (poses in insertion order, each odometry scale after the last pose its
    odometry reaches, the newest scale last), which changes the rounding of every result against ``RESTART``."""

    relinearize_threshold: float = 0.01
    relinearize_threshold_xy: float | None = None
    relinearize_skip: int = 1
    extra_updates: int = 0
    wildfire_threshold: float = 0.001
    factorization: str = "CHOLESKY"  # or "QR"; CHOLESKY falls back to QR where GTSAM refuses a well-posed update
    marginalization: Marginalization = Marginalization.RESTART

    def __post_init__(self) -> None:
        object.__setattr__(self, "marginalization", _as_enum(self.marginalization, Marginalization, "marginalization"))
        if self.factorization not in ("CHOLESKY", "QR"):
            raise InputError(f"factorization must be CHOLESKY or QR, got {self.factorization!r}")
        for name, kind in (("relinearize_threshold", numbers.Real), ("relinearize_skip", numbers.Integral),
                           ("extra_updates", numbers.Integral), ("wildfire_threshold", numbers.Real)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, kind) or not math.isfinite(value):
                raise InputError(f"{name} must be a finite number, got {value!r}")
        if (self.relinearize_threshold <= 0 or self.relinearize_skip < 1 or self.extra_updates < 0
                or self.wildfire_threshold < 0):
            raise InputError("relinearize_threshold > 0, relinearize_skip >= 1, extra_updates >= 0 and "
                             "wildfire_threshold >= 0 required")
        xy = self.relinearize_threshold_xy
        if xy is not None and (isinstance(xy, bool) or not isinstance(xy, numbers.Real) or not (math.isfinite(xy)
                                                                                                and xy > 0)):
            raise InputError(f"relinearize_threshold_xy must be None or a positive number, got {xy!r}")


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


@dataclass(frozen=True)
class ConvergeResult:
    """Outcome of :meth:`Backend.converge`: ``errors (iterations + 1,)`` is the graph error before and after each
    extra iSAM2 iteration; ``converged`` says whether the relative change fell below the tolerance."""

    iterations: int
    errors: np.ndarray
    converged: bool


def as_robust(robust: Robust | RobustKernel | str | None, name: str = "robust") -> Robust | None:
    """Accept a :class:`Robust`, a :class:`RobustKernel` or its name (``"huber"``, ``"cauchy"``, ``"none"``; then
    the threshold is :class:`Robust`'s default) or ``None``; anything else is an ``InputError``."""
    if robust is None or isinstance(robust, Robust):
        return robust
    if isinstance(robust, (RobustKernel, str)):
        return Robust(robust)  # Robust refuses unknown names with the allowed list
    raise InputError(f"{name} must be a Robust, a RobustKernel or one of 'none', 'huber', 'cauchy', got {robust!r}")


def _as_enum(value, enum_type, name: str):
    if isinstance(value, enum_type):
        return value
    try:
        return enum_type(value)
    except (ValueError, TypeError):
        raise InputError(f"{name} must be one of {[e.value for e in enum_type]}, got {value!r}") from None


def _vector(value, n: int, name: str) -> np.ndarray:
    """``value`` as ``(n,)`` finite floats, else a one-line ``InputError``."""
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be {n} numbers, got {value!r}") from None
    if arr.shape != (n,):
        raise InputError(f"{name} must be {n} numbers, got shape {np.shape(value)}")
    if not np.isfinite(arr).all():
        raise InputError(f"{name} contains NaN or inf: {arr.tolist()}")
    return arr


def _covariance(value, dim: int, name: str) -> np.ndarray:
    """``validate_covariance`` that also turns unconvertible input (text, ragged lists) into an ``InputError``."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a {dim}x{dim} matrix of numbers, got {value!r}") from None
    if arr.shape == (dim, dim) and dim in (2, 3):
        sym = _clearly_valid_covariance(arr)
        if sym is not None:
            return sym
    return validate_covariance(arr, dim=dim, name=name)


def _clearly_valid_covariance(arr: np.ndarray) -> np.ndarray | None:
    """What :func:`fgslam.types.validate_covariance` returns for a 2x2 / 3x3 ``arr`` it accepts with a margin, on
    Python floats (one call per factor: numpy's reductions and ``cholesky`` cost ~60 µs on a 3x3), else ``None``
    (the caller then runs ``validate_covariance`` itself, which decides and names the problem). The same tests:
    finite (a finite sum of the entries: else, or on overflow, ``None``), ``max |A - Aᵀ| <= 1e-9 max |A| + 1e-300``
    (the same float operations), and a Cholesky factorisation of ``(A + Aᵀ) / 2`` whose every pivot exceeds
    ``1e-12`` times its diagonal entry: rounding moves a pivot by ~1e-16 of the diagonal, so LAPACK's factorisation
    succeeds on every matrix accepted here."""
    if arr.shape == (3, 3):
        (a, b, c), (d, e, f), (g, h, i) = arr.tolist()
        if not math.isfinite(a + b + c + d + e + f + g + h + i):
            return None
        big = max(abs(a), abs(b), abs(c), abs(d), abs(e), abs(f), abs(g), abs(h), abs(i))
        if max(abs(b - d), abs(c - g), abs(f - h)) > 1e-9 * big + 1e-300:
            return None
        s10, s20, s21 = 0.5 * (b + d), 0.5 * (c + g), 0.5 * (f + h)
        if not a > 0.0:
            return None
        l00 = math.sqrt(a)
        l10, l20 = s10 / l00, s20 / l00
        p1 = e - l10 * l10
        if not p1 > 1e-12 * e:
            return None
        l21 = (s21 - l20 * l10) / math.sqrt(p1)
        if not i - l20 * l20 - l21 * l21 > 1e-12 * i:
            return None
    else:
        (a, b), (d, e) = arr.tolist()
        if not math.isfinite(a + b + d + e):
            return None
        if abs(b - d) > 1e-9 * max(abs(a), abs(b), abs(d), abs(e)) + 1e-300:
            return None
        l10 = 0.5 * (b + d) / math.sqrt(a) if a > 0.0 else math.nan
        if not (a > 0.0 and e - l10 * l10 > 1e-12 * e):
            return None
    return 0.5 * (arr + arr.T)


def _robust_spec(robust: Robust | None) -> dict | None:
    return None if robust is None else {"kernel": robust.kernel.value, "k": robust.k}


def _robust_from_spec(spec: dict | None) -> Robust | None:
    return None if spec is None else Robust(RobustKernel(spec["kernel"]), float(spec["k"]))


def _build_factor(spec: dict, validated: bool = False) -> gtsam.NonlinearFactor:
    """The GTSAM factor described by a JSON-able ``spec`` (the one code path for ``add_*`` and :meth:`Backend.load`).
    ``validated``: the covariances were already checked (the ``add_*`` methods), so they are not checked twice."""
    t = spec["type"]
    if t == "prior":
        noise = gaussian_noise(np.array(spec["cov"]), _robust_from_spec(spec.get("robust")), validated=validated)
        return gtsam.PriorFactorPose2(pose_key(spec["i"]), pose2(spec["measured"]), noise)
    if t == "between":
        noise = gaussian_noise(np.array(spec["cov"]), _robust_from_spec(spec["robust"]), validated=validated)
        return gtsam.BetweenFactorPose2(pose_key(spec["i"]), pose_key(spec["j"]), pose2(spec["measured"]), noise)
    if t == "position":
        return position_prior_factor(pose_key(spec["i"]), np.array(spec["measured"]), np.array(spec["cov"]),
                                     _robust_from_spec(spec["robust"]))
    if t == "rail":
        return rail_prior_factor(pose_key(spec["i"]), Rail.from_mapping(spec["rail"]))
    if t == "velocity":
        return velocity_translation_factor(pose_key(spec["i"]), pose_key(spec["j"]), np.array(spec["measured"]),
                                           np.array(spec["cov"]))
    if t == "scaled_odometry":
        return scaled_odometry_factor(pose_key(spec["i"]), pose_key(spec["j"]), np.array(spec["measured"]),
                                      np.array(spec["cov"]), scale_key(spec.get("segment", 0)), validated=validated)
    if t == "scale_prior":
        return scale_prior_factor(spec["initial"], spec["sigma"])
    if t == "scale_walk":
        return scale_walk_factor(spec["segment"], spec["sigma"])
    if t in ("native", "marginal"):
        graph = gtsam.NonlinearFactorGraph()
        graph.deserialize(spec["serialized"])
        return graph.at(0)
    raise InputError(f"unknown factor type {t!r}")


@dataclass
class _Record:
    """One factor ever added: its public record, the GTSAM factor, the spec that rebuilds it, its iSAM2 slot."""

    id: int
    edge: Edge | None  # None for the scale prior and the scale random walks (not graph edges)
    factor: gtsam.NonlinearFactor
    spec: dict | None  # None: a native factor GTSAM cannot serialise (save refuses it)
    slot: int | None = None
    removed: bool = False
    keys: tuple[int, ...] = ()  # the factor's keys (kept when the factor object is dropped)

    def __post_init__(self) -> None:
        if self.factor is not None and not self.keys:
            self.keys = tuple(int(key) for key in self.factor.keys())


@dataclass(frozen=True)
class _Step:
    """One committed iSAM2 update: factors added (ids), variables added (keys), factors removed (ids), and the
    number of iSAM2 iterations (1 + extra, or only extra ones with nothing added)."""

    added: tuple[int, ...]
    keys: tuple[int, ...]
    removed: tuple[int, ...]
    iterations: int
    probe: int | None  # a variable read after the step (solves iSAM2's lazy delta at a fixed time, see _apply)
    base: bool = False  # a rebase (Backend.marginalize): the variables start at the saved base values, not initial
    leaves: tuple[int, ...] = ()  # keys taken out by ISAM2.marginalizeLeaves (Marginalization.LEAVES); nothing else


@dataclass
class _Staged:
    records: list[int] = field(default_factory=list)
    poses: list[int] = field(default_factory=list)
    scales: list[int] = field(default_factory=list)  # odometry-scale segments
    removals: list[int] = field(default_factory=list)

    def empty(self) -> bool:
        return not (self.records or self.poses or self.scales or self.removals)


def _locked(method):
    @wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)

    return wrapper


class Backend:
    """An incremental 2D pose graph on iSAM2.

    Add poses (with initial guesses) and factors, then call :meth:`update`: only the changes staged since the
    previous call are handed to iSAM2, all-or-nothing. The whole graph is also kept, so :meth:`optimize_batch` can
    run Levenberg–Marquardt (or GNC) on it for offline use. See the module docstring for the staging, read,
    threading and covariance-frame contracts; :meth:`save` / :meth:`load` resume a session exactly.

    Every ``add_*`` returns the new factor's id (:attr:`Edge.id`).
    """

    def __init__(self, config: BackendConfig | None = None):
        if config is not None and not isinstance(config, BackendConfig):
            raise InputError(f"config must be a BackendConfig, got {type(config).__name__}")
        self.config = config or BackendConfig()
        self._lock = threading.RLock()
        self._qr = False  # this session's iSAM2 fell back to QR (Cholesky refused a well-posed update)
        self._n_qr_fallbacks = 0
        self._isam = self._new_isam()
        self._initial = gtsam.Values()
        self._initial_xyt: dict[int, list[float]] = {}  # as given: Pose2 -> theta() may differ by an ulp (save/load)
        self._records: dict[int, _Record] = {}
        self._rail_spec: tuple[Rail | None, dict | None] = (None, None)  # the last rail given and its mapping
        self._next_id = 0
        self._staged = _Staged()
        self._indices: list[int] = []
        self._index_set: set[int] = set()
        self._committed_keys: set[int] = set()
        self._log: list[_Step] = []
        self._estimate: gtsam.Values | None = None
        # single-variable reads of the current iSAM2 state (pose xyt, scale, marginal covariance by key), each
        # computed once per committed step; :meth:`_commit` and :meth:`_discard` empty it
        self._reads: dict[tuple[str, int], np.ndarray | float] = {}
        self._probe_read: tuple[tuple[str, int], np.ndarray | float] | None = None  # the last _apply's probe
        self._graph_cache: gtsam.NonlinearFactorGraph | None = None
        self._n_updates = 0
        self._n_removed = 0  # committed removals (their records stay for the replay)
        self._scale_specs: list[dict] = []  # the prior / random-walk spec of each odometry-scale segment, in order
        # frozen (marginalised) poses, sorted by index: estimate and body-frame marginal covariance when frozen
        self._frozen_idx = np.zeros(0, dtype=np.int64)
        self._frozen_xyt = np.zeros((0, 3))
        self._frozen_cov = np.zeros((0, 3, 3))
        self._frozen_scales: dict[int, float] = {}  # frozen odometry-scale segments
        self._base = gtsam.Values()  # linearisation point of the last rebase (the live variables at that moment)
        self._n_rebases = 0
        self._n_frozen_priors = 0
        # Marginalization.LEAVES: the time rank of every live variable (the constrained ordering of each update), the
        # newest pose rank given out, the highest pose rank each scale segment's odometry reaches; the records
        # marginalised in place (kept, without their GTSAM factor when a spec rebuilds it, for a replay from the
        # session start), the iSAM2 slot -> record id of every committed factor, and the marginal factors
        # marginalizeLeaves added (slot -> the factor with its fixed linearisation point, for graph/error)
        self._ranks: dict[int, int] = {}
        self._next_rank = 0
        self._seg_last: dict[int, int] = {}
        self._frozen_records: dict[int, _Record] = {}
        self._slot_owner: dict[int, int] = {}
        self._leaf_marginals: dict[int, gtsam.NonlinearFactor] = {}
        self._n_marginalizations = 0
        self._n_reorders = 0
        self._order_broken = False  # a batch update left the Bayes tree out of time order (rebuilt before freezing)

    def _new_isam(self) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        c = self.config
        if c.relinearize_threshold_xy is None:
            params.setRelinearizeThreshold(c.relinearize_threshold)
        else:  # per variable type: poses (x, y, θ) and the scales (never: their factors are linear in them)
            thresholds = gtsam.ISAM2ThresholdMap()
            thresholds.insert(("x", np.array([c.relinearize_threshold_xy, c.relinearize_threshold_xy,
                                              c.relinearize_threshold])))
            thresholds.insert(("c", np.array([1e300])))
            params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = self.config.relinearize_skip
        params.setFactorization("QR" if self._uses_qr else self.config.factorization)
        params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(float(c.wildfire_threshold)))
        return gtsam.ISAM2(params)

    @property
    def _uses_qr(self) -> bool:
        return self._qr or self.config.factorization == "QR"

    # ------------------------------------------------------------------ escape hatch
    @property
    def isam(self) -> gtsam.ISAM2:
        """The iSAM2 object itself (escape hatch). Reading is safe; updating it directly bypasses the records, so
        :meth:`save`, :attr:`edges`, :meth:`remove_factors` and the failure recovery of :meth:`update` no longer
        cover what was done through it. Not guarded by the Backend's lock; a failed :meth:`update` replaces it with
        a replayed copy, so fetch it again after one."""
        return self._isam

    @property
    @_locked
    def graph(self) -> gtsam.NonlinearFactorGraph:
        """A new ``NonlinearFactorGraph`` of every live factor (staged ones included), in id order (escape hatch)."""
        return gtsam.NonlinearFactorGraph(self._full_graph())

    @property
    @_locked
    def values(self) -> gtsam.Values:
        """A copy of the current estimate as ``gtsam.Values`` (staged variables at their initial guesses)."""
        return gtsam.Values(self._merged_current())

    @property
    @_locked
    def initial_values(self) -> gtsam.Values:
        """A copy of the initial guesses of every variable."""
        return gtsam.Values(self._initial)

    # ------------------------------------------------------------------ building
    @property
    def n_poses(self) -> int:
        return len(self._indices)

    @property
    @_locked
    def n_factors(self) -> int:
        """Live factors (staged ones and the odometry-scale prior and random walks included)."""
        return len(self._records) - self._n_removed - len(self._staged.removals) + len(self._leaf_marginals)

    @property
    @_locked
    def indices(self) -> np.ndarray:
        """Pose indices in insertion order ``(N,)``."""
        return np.asarray(self._indices, dtype=int)

    @property
    @_locked
    def edges(self) -> tuple[Edge, ...]:
        """Records of the live factors (staged additions in, staged removals out), in id order."""
        return tuple(r.edge for r in self._records.values() if r.edge is not None and self._live(r))

    @property
    @_locked
    def pending(self) -> bool:
        """Whether changes are staged that :meth:`update` has not committed yet."""
        return not self._staged.empty()

    @_locked
    def has_pose(self, k: int) -> bool:
        return self._check_index(k) in self._index_set

    @_locked
    def add_pose(self, k: int, initial_xyt: np.ndarray) -> None:
        """Add pose ``k`` with an initial guess ``[x, y, theta]`` (staged until :meth:`update`)."""
        k = self._check_index(k)
        if k in self._index_set:
            raise InputError(f"pose {k} already exists")
        init = _vector(initial_xyt, 3, f"initial guess of pose {k}")  # (3,) and finite: a valid pose
        self._index_set.add(k)
        self._indices.append(k)
        self._staged.poses.append(k)
        self._initial.insert(pose_key(k), pose2(init))
        self._initial_xyt[k] = init.tolist()
        self._estimate = None

    @_locked
    def add_prior(self, k: int, pose_xyt: np.ndarray, covariance: np.ndarray) -> int:
        """Absolute prior on pose ``k``: ``x_k = p · Exp(δ)``, ``δ ~ N(0, covariance)`` (3x3, body frame of x_k)."""
        k = self._require_live(k)
        meas = _vector(pose_xyt, 3, f"prior pose of pose {k}")
        cov = _covariance(covariance, 3, f"prior covariance of pose {k}")
        spec = {"type": "prior", "i": k, "measured": meas.tolist(), "cov": cov.tolist()}
        return self._stage(spec, Edge(EdgeKind.PRIOR, k, -1, meas, cov))

    @_locked
    def add_between(
        self,
        i: int,
        j: int,
        measured_xyt: np.ndarray,
        covariance: np.ndarray,
        robust: Robust | RobustKernel | str | None = None,
        kind: EdgeKind | str = EdgeKind.BETWEEN,
    ) -> int:
        """Relative-pose measurement ``z ≈ x_i⁻¹ x_j`` (GTSAM ``BetweenFactorPose2``).

        ``covariance (3,3)`` is in the Pose2 tangent at the measurement: ``x_i⁻¹ x_j = z · Exp(δ)``,
        ``δ ~ N(0, covariance)``, so its translation axes are those of the frame of ``x_j`` (rotated by ``z_θ`` from
        the axes of ``x_i``); this is the frame of the scan matcher's covariance. ``robust``: a :class:`Robust`, a
        kernel or its name. ``kind`` (enum or its value) is only the record's label.
        """
        i, j = self._require(i), self._require(j)
        kind = _as_enum(kind, EdgeKind, "kind")
        if kind in (EdgeKind.PRIOR, EdgeKind.RAIL, EdgeKind.VELOCITY):
            raise InputError(f"add_between cannot record a {kind.value} factor (use its own add_* method)")
        if i == j:
            raise InputError(f"between-factor from pose {i} to itself")
        robust = as_robust(robust)
        meas = _vector(measured_xyt, 3, f"measurement {i}->{j}")
        cov = _covariance(covariance, 3, f"covariance of {kind.value} {i}->{j}")
        fi, fj = self._frozen_row(i), self._frozen_row(j)
        if fi >= 0 or fj >= 0:
            return self._frozen_between(i, j, fi, fj, meas, cov, robust)
        spec = {"type": "between", "i": i, "j": j, "measured": meas.tolist(), "cov": cov.tolist(),
                "robust": _robust_spec(robust)}
        return self._stage(spec, Edge(kind, i, j, meas, cov, robust))

    def add_odometry(self, i: int, j: int, delta_xyt: np.ndarray, covariance: np.ndarray) -> int:
        """Odometry between consecutive poses (a between-factor recorded as odometry; same covariance frame)."""
        return self.add_between(i, j, delta_xyt, covariance, kind=EdgeKind.ODOMETRY)

    def add_loop_closure(
        self, i: int, j: int, measured_xyt: np.ndarray, covariance: np.ndarray,
        robust: Robust | RobustKernel | str | None = None,
    ) -> int:
        """Loop-closure between-factor (same covariance frame as :meth:`add_between`), Cauchy(1.0) by default."""
        robust = as_robust(robust) or Robust(RobustKernel.CAUCHY, 1.0)
        return self.add_between(i, j, measured_xyt, covariance, robust=robust, kind=EdgeKind.LOOP)

    @_locked
    def add_rail_prior(self, k: int, rail: Rail) -> int:
        """Rail-prior factor on pose ``k`` (fgslam/docs/factors.md): lateral offset and heading, nothing along the track."""
        k = self._require_live(k)
        if not isinstance(rail, Rail):
            raise InputError(f"rail must be a fgslam.types.Rail, got {type(rail).__name__}")
        # one mapping per rail, shared by all its priors, and the factor built from the rail itself: rebuilding
        # both per keyframe held a copy of the rail's polyline per pose (issue 16: ~100 KB per keyframe on a
        # curved 500 m track); from_mapping(to_mapping(rail)) is the same rail, so the factor is the same
        if self._rail_spec[0] is not rail:
            self._rail_spec = (rail, rail.to_mapping())
        spec = {"type": "rail", "i": k, "rail": self._rail_spec[1]}
        return self._stage(spec, Edge(EdgeKind.RAIL, k, -1, None, None, rail=rail),
                           factor=rail_prior_factor(pose_key(k), rail))

    @_locked
    def add_velocity(self, i: int, j: int, velocity_xy: np.ndarray, covariance_xy: np.ndarray, dt: float) -> int:
        """Velocity constraint (e.g. Doppler ego-velocity) between poses ``i`` and ``j``, ``dt`` seconds apart.

        ``velocity_xy (2,)`` (m/s) and ``covariance_xy (2,2)`` are in the body frame of ``x_i``; the factor
        constrains the translation ``R_iᵀ (t_j − t_i)`` to ``v dt`` with covariance ``Σ dt²`` (constant velocity,
        straight motion over ``dt``) and leaves the relative heading free (see ``fgslam.factors_doppler``).
        """
        i, j = self._require_live(i), self._require_live(j)
        if i == j:
            raise InputError(f"velocity factor from pose {i} to itself")
        if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating, np.integer)) or not (
            np.isfinite(dt) and dt > 0
        ):
            raise InputError(f"velocity factor {i}->{j}: dt must be a positive number, got {dt!r}")
        v = _vector(velocity_xy, 2, f"velocity of factor {i}->{j}")
        cov = _covariance(covariance_xy, 2, f"velocity covariance {i}->{j}") * float(dt) ** 2
        meas = v * float(dt)
        spec = {"type": "velocity", "i": i, "j": j, "measured": meas.tolist(), "cov": cov.tolist()}
        return self._stage(spec, Edge(EdgeKind.VELOCITY, i, j, None, None, translation_xy=meas, translation_cov=cov))

    @_locked
    def add_odometry_scale(self, initial: float | None = None, sigma: float = 0.05, segment: int = 0) -> int:
        """Add the odometry scale variable ``c_segment`` (true increment = c × measured translation), used by
        :meth:`add_scaled_odometry` (``fgslam.factors_odometry``). Returns the new factor's id (it is not an
        :attr:`edges` record).

        Segment 0 gets the prior ``N(initial, sigma²)`` (``initial`` default 1.0): with one segment this is the
        single shared scale. Segment ``s > 0`` (added after segment ``s − 1``) is a **piecewise** scale: tied to
        the previous one by the random walk ``c_s − c_{s−1} ~ N(0, sigma²)`` (native ``BetweenFactorVector``), its
        initial guess ``initial`` (default: the previous segment's estimate). Giving each stretch of the run its own
        scale keeps the odometry factors of old stretches off the newest one, so iSAM2's work per update stays
        bounded (benchmarks/results/online_latency.md), and follows a scale that changes along the run."""
        seg = self._check_segment(segment)
        if seg != len(self._scale_specs):
            if seg < len(self._scale_specs):
                raise InputError(f"the odometry scale of segment {seg} already exists")
            raise InputError(f"odometry scale segment {seg}: add segment {len(self._scale_specs)} first "
                             "(segments are added in order 0, 1, 2, ...)")
        if initial is None:
            initial = 1.0 if seg == 0 else self.odometry_scale(seg - 1)
        for name, v in (("initial", initial), ("sigma", sigma)):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not (
                np.isfinite(v) and v > 0
            ):
                raise InputError(f"odometry scale {name} (segment {seg}) must be a positive finite number, got {v!r}")
        spec = {"type": "scale_prior" if seg == 0 else "scale_walk", "initial": float(initial), "sigma": float(sigma)}
        if seg > 0:
            spec["segment"] = seg
        fid = self._stage(spec, None)
        self._initial.insert(scale_key(seg), np.array([float(initial)]))
        self._scale_specs.append(spec)
        self._staged.scales.append(seg)
        self._estimate = None
        return fid

    @property
    @_locked
    def scale_prior(self) -> tuple[float, float] | None:
        """``(initial, sigma)`` of the odometry-scale prior (segment 0), or ``None`` when no scale was added."""
        if not self._scale_specs:
            return None
        return self._scale_specs[0]["initial"], self._scale_specs[0]["sigma"]

    @property
    @_locked
    def scale_segments(self) -> tuple[tuple[float, float], ...]:
        """``(initial, sigma)`` of every odometry-scale segment in order: the prior of segment 0, then the initial
        guess and random-walk sigma of each later one (the arguments of :meth:`add_odometry_scale`)."""
        return tuple((sp["initial"], sp["sigma"]) for sp in self._scale_specs)

    @property
    @_locked
    def n_scale_segments(self) -> int:
        """Odometry-scale variables (segments) added so far (0: none)."""
        return len(self._scale_specs)

    @_locked
    def add_scaled_odometry(self, i: int, j: int, delta_xyt: np.ndarray, covariance: np.ndarray,
                            segment: int = 0) -> int:
        """Odometry ``i -> j`` whose measured translation is multiplied by the scale of ``segment`` (add it first
        with :meth:`add_odometry_scale`).

        Recorded in :attr:`edges` as ``ODOMETRY`` with ``scaled=True``, ``scale_segment`` and the raw measurement;
        multiply its translation by ``odometry_scale(segment)`` to export it as a plain between-edge. The residual
        is in the body frame of ``x_i`` (``fgslam.factors_odometry``)."""
        i, j = self._require_live(i), self._require_live(j)
        seg = self._check_segment(segment)
        if seg >= len(self._scale_specs):
            if not self._scale_specs:
                raise InputError("add_scaled_odometry needs add_odometry_scale first")
            raise InputError(f"add_scaled_odometry: odometry scale segment {seg} does not exist "
                             f"(segments 0..{len(self._scale_specs) - 1}; add it with add_odometry_scale)")
        if i == j:
            raise InputError(f"odometry from pose {i} to itself")
        meas = _vector(delta_xyt, 3, f"odometry {i}->{j}")
        cov = _covariance(covariance, 3, f"covariance of odometry {i}->{j}")
        spec = {"type": "scaled_odometry", "i": i, "j": j, "measured": meas.tolist(), "cov": cov.tolist()}
        if seg > 0:
            spec["segment"] = seg
        return self._stage(spec, Edge(EdgeKind.ODOMETRY, i, j, meas, cov, scaled=True, scale_segment=seg))

    @_locked
    def odometry_scale(self, segment: int | None = None) -> float:
        """Estimate of the odometry scale of ``segment`` (default: the newest) at the last update (its initial
        value while staged; 1.0 when no scale was ever added). Never changes state."""
        if not self._scale_specs:
            if segment is not None:
                self._check_segment(segment)
            return 1.0
        seg = len(self._scale_specs) - 1 if segment is None else self._check_segment(segment)
        if seg >= len(self._scale_specs):
            raise InputError(f"odometry scale segment {seg} does not exist (segments 0..{len(self._scale_specs) - 1})")
        if seg in self._frozen_scales:
            return self._frozen_scales[seg]
        key = scale_key(seg)
        if key not in self._committed_keys:
            return float(self._initial.atVector(key)[0])
        if self._estimate is not None:
            return float(self._estimate.atVector(key)[0])
        return self._read("scale", key, lambda: float(self._isam.calculateEstimateVector(key)[0]))

    @_locked
    def odometry_scales(self) -> np.ndarray:
        """Estimates ``(n_scale_segments,)`` of every odometry-scale segment (see :meth:`odometry_scale`)."""
        return np.array([self.odometry_scale(s) for s in range(len(self._scale_specs))])

    @staticmethod
    def _check_segment(segment) -> int:
        if isinstance(segment, bool) or not isinstance(segment, (int, np.integer)) or int(segment) < 0:
            raise InputError(f"odometry scale segment must be a non-negative integer, got {segment!r}")
        if int(segment) > MAX_POSE_INDEX:
            raise InputError(f"odometry scale segment {segment} is too large (up to 2**56 - 1)")
        return int(segment)

    @_locked
    def add_position_prior(self, k: int, position_xy: np.ndarray, covariance_xy: np.ndarray,
                           robust: Robust | RobustKernel | str | None = None) -> int:
        """Position-only prior (e.g. a GPS fix) on pose ``k``: world ``position_xy (2,)`` with a 2x2 world
        covariance, heading free (``fgslam.factors_gps``). Recorded as a ``PRIOR`` edge with ``translation_xy``."""
        k = self._require_live(k)
        z = _vector(position_xy, 2, f"position prior on pose {k}")
        cov = _covariance(covariance_xy, 2, f"position prior covariance of pose {k}")
        robust = as_robust(robust)
        spec = {"type": "position", "i": k, "measured": z.tolist(), "cov": cov.tolist(), "robust": _robust_spec(robust)}
        return self._stage(spec, Edge(EdgeKind.PRIOR, k, -1, None, None, robust, translation_xy=z, translation_cov=cov))

    @_locked
    def add_factor(self, factor: gtsam.NonlinearFactor, kind: EdgeKind | str = EdgeKind.OTHER) -> int:
        """Stage any native GTSAM factor on existing variables (poses or odometry scales) (escape hatch).

        It is recorded in :attr:`edges` under ``kind`` with ``native`` = its class name; a ``BetweenFactorPose2`` /
        ``PriorFactorPose2`` with a Gaussian (optionally robust) noise model also fills the measurement fields, so it
        exports to g2o. :meth:`save` needs a factor GTSAM can serialise (not a ``CustomFactor``)."""
        if not isinstance(factor, gtsam.NonlinearFactor):
            raise InputError(f"add_factor needs a gtsam.NonlinearFactor, got {type(factor).__name__}")
        kind = _as_enum(kind, EdgeKind, "kind")
        keys = [int(key) for key in factor.keys()]
        if not keys:
            raise InputError("add_factor: the factor has no keys")
        for key in keys:
            if not self._initial.exists(key):
                raise InputError(f"add_factor: the factor refers to {_key_name(key)}, which does not exist")
        poses = [_pose_index(key) for key in keys]
        edge = self._native_edge(factor, kind, poses)
        try:
            graph = gtsam.NonlinearFactorGraph()
            graph.add(factor)
            spec = {"type": "native", "serialized": graph.serialize()}
        except RuntimeError:
            spec = None
        return self._stage(spec, edge, factor)

    @staticmethod
    def _native_edge(factor: gtsam.NonlinearFactor, kind: EdgeKind, poses: list[int]) -> Edge:
        i = poses[0]
        j = poses[1] if len(poses) > 1 else -1
        meas = cov = robust = None
        if isinstance(factor, (gtsam.BetweenFactorPose2, gtsam.PriorFactorPose2)):
            noise = factor.noiseModel()
            if isinstance(noise, gtsam.noiseModel.Robust):
                # the kernel's type and threshold are not readable from Python: recorded without one
                noise = noise.noise()
            if isinstance(noise, gtsam.noiseModel.Gaussian):
                meas = pose2_to_xyt(factor.measured() if isinstance(factor, gtsam.BetweenFactorPose2) else factor.prior())
                cov = np.asarray(noise.covariance(), dtype=float)
        return Edge(kind, i, j, meas, cov, robust, id=-1, native=type(factor).__name__)

    @_locked
    def remove_factors(self, factor_ids) -> None:
        """Take back factors (e.g. a loop closure later found wrong) by id (:attr:`Edge.id`).

        Staged factors are dropped at once; committed ones are staged for removal and leave iSAM2 at the next
        :meth:`update` (``removeFactorIndices``), all-or-nothing with the other staged changes."""
        ids = [self._check_factor_id(f) for f in np.atleast_1d(np.asarray(factor_ids, dtype=object)).tolist()]
        if len(set(ids)) != len(ids):
            raise InputError(f"remove_factors: repeated factor id in {ids}")
        for fid in ids:
            rec = self._records.get(fid)
            if rec is None or not self._live(rec):
                raise InputError(f"remove_factors: factor {fid} does not exist or was already removed")
            if rec.spec is not None and rec.spec["type"] in ("scale_prior", "scale_walk"):
                raise InputError(f"remove_factors: factor {fid} ({self._describe(fid)}) cannot be removed: it defines "
                                 "an odometry-scale segment, which its scaled odometry needs")
            if rec.spec is not None and rec.spec["type"] == "marginal":
                raise InputError(f"remove_factors: factor {fid} is the marginal of the frozen poses: it cannot be "
                                 "removed (the live graph would lose what the frozen part knew)")
        for fid in ids:
            if fid in self._staged.records:
                self._staged.records.remove(fid)
                del self._records[fid]
            else:
                self._staged.removals.append(fid)
        self._graph_cache = None

    # ------------------------------------------------------------------ marginalisation (fixed lag)
    @property
    @_locked
    def frozen_indices(self) -> np.ndarray:
        """Indices of the frozen (marginalised) poses, sorted ``(F,)``."""
        return self._frozen_idx.copy()

    @property
    @_locked
    def n_live_poses(self) -> int:
        """Poses that are variables of the live iSAM2 graph (staged ones included), i.e. not frozen."""
        return len(self._indices) - len(self._frozen_idx)

    @property
    def n_rebases(self) -> int:
        """How many times :meth:`marginalize` restarted iSAM2."""
        return self._n_rebases

    @property
    def n_reorders(self) -> int:
        """Marginalization.LEAVES: rebuilds of iSAM2 in time order after a batch update reordered it (small graphs)."""
        return self._n_reorders

    @property
    def n_qr_fallbacks(self) -> int:
        """How many times GTSAM's Cholesky refused a well-posed update or restart and the session went on with QR
        (:class:`BackendConfig`, ``factorization``)."""
        return self._n_qr_fallbacks

    @property
    def n_marginalizations(self) -> int:
        """How many :meth:`marginalize` calls froze poses (restarts and in-place leaf marginalisations)."""
        return self._n_marginalizations

    @property
    def n_frozen_priors(self) -> int:
        """Between-measurements to or from a frozen pose that became priors (staged ones included)."""
        return self._n_frozen_priors

    def _time_order(self, keys: set[int]) -> list[int]:
        """``keys`` in time order: poses in insertion order, each odometry scale right after the last pose its
        scaled odometry reaches (scales without one at the end)."""
        rank = {pose_key(k): n for n, k in enumerate(self._indices)}
        last: dict[int, int] = {}
        for r in self._records.values():
            if not r.removed and r.spec is not None and r.spec["type"] == "scaled_odometry":
                key = scale_key(r.spec.get("segment", 0))
                last[key] = max(last.get(key, -1), rank.get(pose_key(r.spec["j"]), -1))
        order = sorted((k for k in keys if scale_segment(k) < 0), key=rank.__getitem__)
        after: dict[int, list[int]] = {}
        tail = []
        for key in sorted(k for k in keys if scale_segment(k) >= 0):
            (after.setdefault(last[key], []) if key in last else tail).append(key)
        out = []
        for key in order:
            out.append(key)
            out.extend(after.pop(rank[key], []))
        for rest in after.values():
            out.extend(rest)
        return out + tail

    def _frozen_between(self, i: int, j: int, fi: int, fj: int, meas: np.ndarray, cov: np.ndarray,
                        robust: Robust | None) -> int:
        """A between-measurement with one frozen end as a prior on the live end (module docstring)."""
        if fi >= 0 and fj >= 0:
            raise InputError(f"between-factor {i}->{j}: both poses are frozen (marginalised)")
        z = pose2(meas)
        if fi >= 0:  # x_j = x_i z: the frozen x_i's perturbation reaches x_j through Ad(z⁻¹)
            live, frozen, row = j, i, fi
            prior = pose2(self._frozen_xyt[fi]).compose(z)
            ad = np.asarray(z.inverse().AdjointMap())
            total = cov + ad @ self._frozen_cov[fi] @ ad.T
        else:  # x_i = x_j z⁻¹ Exp(-Ad(z) δ)
            live, frozen, row = i, j, fj
            prior = pose2(self._frozen_xyt[fj]).compose(z.inverse())
            ad = np.asarray(z.AdjointMap())
            total = ad @ (cov + self._frozen_cov[fj]) @ ad.T
        if self._frozen_row(live) >= 0:
            raise InputError(f"pose {live} is frozen (marginalised)")
        total = 0.5 * (total + total.T)
        p = se2.as_poses(pose2_to_xyt(prior))
        spec = {"type": "prior", "i": live, "measured": p.tolist(), "cov": total.tolist(),
                "robust": _robust_spec(robust)}
        fid = self._stage(spec, Edge(EdgeKind.PRIOR, live, -1, p, total, robust, frozen_from=frozen))
        self._n_frozen_priors += 1
        return fid

    @_locked
    def marginalize(self, indices) -> int:
        """Freeze the committed poses ``indices`` (fixed-lag smoothing; the contract is in the module docstring).

        ``BackendConfig.marginalization`` ``RESTART``: every live factor touching them (and odometry-scale segments
        whose every scaled odometry would be marginalised, except the newest segment) is replaced by one
        ``LinearContainerFactor``: their joint Gaussian marginal on the variables they share with the rest (the
        separator), linearised at the current estimate, a proper first-order marginalisation when that separator
        cuts the frozen variables off from the rest. iSAM2 restarts from the current estimate with the remaining
        factors (one batch elimination of the live graph), so the live graph, the memory and the cost per update
        stay bounded by the window, but this call costs a batch solve of the window.

        ``LEAVES``: when ``indices`` are the oldest live poses, ``ISAM2.marginalizeLeaves`` takes them (and those
        scales) out in place: the cost is that of their cliques and of their marginal covariances (from the band of
        the next 40 live poses, an upper bound of iSAM2's exact marginal), not of the window. Other poses, or a tree
        a batch update left out of time order, fall back to the restart.

        The replaced factors leave ``edges`` (``remove_factors`` no longer knows them). Needs no staged changes
        (call :meth:`update` first). Returns the number of poses frozen."""
        if not self._staged.empty():
            raise InputError("marginalize: commit the staged changes with update() first")
        try:
            raw = [int(k) for k in np.atleast_1d(np.asarray(indices)).reshape(-1)] if np.size(indices) else []
        except (TypeError, ValueError):
            raise InputError(f"marginalize: indices must be pose indices, got {indices!r}") from None
        todo = sorted({self._require_live(k) for k in raw})
        if not todo:
            return 0
        if len(todo) == self.n_live_poses:
            raise InputError("marginalize: at least one pose must stay live")
        est = self._current()
        gone = {pose_key(k) for k in todo}
        if self.config.marginalization is Marginalization.LEAVES:
            if not self._order_broken and self._marginalize_leaves(todo, gone, est):
                return len(todo)
            self._adopt_leaf_marginals()  # not leaves (see _marginalize_leaves): restart, GTSAM's marginals as records
        live_recs = [r for r in self._records.values() if not r.removed]
        keys_of = {r.id: [int(key) for key in r.factor.keys()] for r in live_recs}
        newest = len(self._scale_specs) - 1
        for seg in range(len(self._scale_specs) - 1):
            key = scale_key(seg)
            if seg in self._frozen_scales or seg == newest:
                continue
            odo = [keys_of[r.id] for r in live_recs if key in keys_of[r.id] and r.spec is not None
                   and r.spec["type"] == "scaled_odometry"]
            if odo and all(kk in gone for ks in odo for kk in ks if kk != key):
                gone.add(key)
        touching = [r for r in live_recs if any(key in gone for key in keys_of[r.id])]
        sub = gtsam.NonlinearFactorGraph()
        for r in touching:
            sub.add(r.factor)
        ordering = gtsam.Ordering()
        for key in sorted(gone):
            ordering.push_back(key)
        try:
            _, rest = sub.linearize(est).eliminatePartialSequential(ordering)
            covs = np.array([np.asarray(self._isam.marginalCovariance(pose_key(k))) for k in todo])
        except RuntimeError as exc:
            raise FgslamError(f"marginalize: eliminating poses {todo[0]}..{todo[-1]} failed: {_one_line(exc)}") from None
        # the frozen store (sorted by index), then the records
        xyt = np.array([pose2_to_xyt(est.atPose2(pose_key(k))) for k in todo])
        idx = np.concatenate([self._frozen_idx, np.asarray(todo, dtype=np.int64)])
        order = np.argsort(idx, kind="stable")
        self._frozen_idx = idx[order]
        self._frozen_xyt = np.concatenate([self._frozen_xyt, xyt])[order]
        self._frozen_cov = np.concatenate([self._frozen_cov, covs])[order]
        for key in gone:
            if scale_segment(key) >= 0:
                self._frozen_scales[scale_segment(key)] = float(est.atVector(key)[0])
        for r in touching:
            del self._records[r.id]
        for fid in [fid for fid, r in self._records.items() if r.removed]:
            del self._records[fid]  # committed removals: kept only for the replay, which restarts here
        self._n_removed = 0
        if rest.size() > 0:
            marginal = gtsam.HessianFactor(rest)
            point = gtsam.Values()
            for key in marginal.keys():
                if scale_segment(int(key)) >= 0:
                    point.insert(int(key), est.atVector(int(key)))
                else:
                    point.insert(int(key), est.atPose2(int(key)))
            graph = gtsam.NonlinearFactorGraph()
            graph.add(gtsam.LinearContainerFactor(marginal, point))
            self._stage({"type": "marginal", "serialized": graph.serialize()}, None, factor=graph.at(0))
            self._staged = _Staged()
        for key in gone:  # frozen poses stay in indices / has_pose; their initial guesses go
            if self._initial.exists(key):
                self._initial.erase(key)
            if scale_segment(key) < 0:
                del self._initial_xyt[_pose_index(key)]
        self._rebuild(est, gone)
        self._n_rebases += 1
        self._n_marginalizations += 1
        return len(todo)

    def _rebuild(self, est: gtsam.Values, gone: set[int]) -> None:
        """A fresh iSAM2 on the live records, every variable at ``est``, eliminated in time order (the rebase)."""
        live_keys = self._time_order({int(key) for key in est.keys() if int(key) not in gone})
        self._base = gtsam.Values()
        for key in live_keys:
            if scale_segment(key) >= 0:
                self._base.insert(key, est.atVector(key))
            else:
                self._base.insert(key, est.atPose2(key))
        step = _Step(tuple(sorted(self._records)), tuple(live_keys), (), 1 + self.config.extra_updates,
                     live_keys[-1] if live_keys else None, base=True)
        self._committed_keys = set(live_keys)
        self._log = []
        self._frozen_records = {}  # the replay restarts here
        self._slot_owner = {}
        self._order_broken = False
        for k in self._frozen_idx.tolist():  # guesses kept for a replay of poses marginalised in place
            self._initial_xyt.pop(int(k), None)
        self._qr = False  # a restart tries Cholesky again
        self._isam = self._new_isam()
        try:
            self._apply(self._isam, step)
        except RuntimeError as exc:  # the live graph was well posed before the restart: only Cholesky's scale test
            if self._uses_qr or not _indeterminate(exc):
                raise
            self._qr = True
            self._n_qr_fallbacks += 1
            self._isam = self._new_isam()
            self._apply(self._isam, step)
        self._commit(step)

    def _reorder(self) -> None:
        """Marginalization.LEAVES after iSAM2 chose a batch update its constraint groups did not cover: rebuild it in
        time order (a rebase that freezes nothing), so the oldest poses are leaves again."""
        for fid in [fid for fid, r in self._records.items() if r.removed]:
            del self._records[fid]
        self._n_removed = 0
        self._adopt_leaf_marginals()
        self._rebuild(self._current(), set())
        self._n_reorders += 1

    def _marginalize_leaves(self, todo: list[int], gone: set[int], est: gtsam.Values) -> bool:
        """Marginalization.LEAVES: take the poses ``gone`` (keys), and the odometry scales of segments whose every
        odometry reaches only them (never the newest segment), out of iSAM2 in place (``ISAM2.marginalizeLeaves``).
        Returns False, with nothing changed, when they are not a prefix of the time order: only then could they be
        no leaves (GTSAM does not check it in release builds and would corrupt the tree)."""
        top = max(self._ranks[key] for key in gone)
        newest = len(self._scale_specs) - 1
        for seg, reach in self._seg_last.items():
            if seg != newest and seg not in self._frozen_scales and reach <= top and scale_key(seg) in self._ranks:
                gone.add(scale_key(seg))
        live = [key for key in self._ranks if key not in gone]
        if not live or max(self._ranks[key] for key in gone) > min(self._ranks[key] for key in live):
            for key in [key for key in gone if scale_segment(key) >= 0]:
                gone.discard(key)  # the restart finds its own
            return False
        covs = self._band_marginals(todo, gone, live, est)
        xyt = np.array([pose2_to_xyt(est.atPose2(pose_key(k))) for k in todo])
        scales = {scale_segment(key): float(est.atVector(key)[0]) for key in gone if scale_segment(key) >= 0}
        probe = self._log[-1].probe if self._log else None
        if probe is None or probe in gone:
            probe = max(live, key=self._ranks.__getitem__)
        step = _Step((), (), (), 0, probe, leaves=tuple(sorted(gone, key=self._ranks.__getitem__)))
        n_before = self._isam.getDelta().size()
        frozen_before = set(self._frozen_records)
        self._apply(self._isam, step)
        # a non-leaf would take more variables with it, or factors of live variables only: never go on then
        bad = [fid for fid in set(self._frozen_records) - frozen_before
               if not any(int(key) in gone for key in self._frozen_records[fid].keys)]
        if n_before - self._isam.getDelta().size() != len(gone) or bad:
            raise FgslamError("marginalize: marginalizeLeaves removed more than the requested poses (they were not "
                              "leaves of the Bayes tree); the backend is unusable")
        idx = np.concatenate([self._frozen_idx, np.asarray(todo, dtype=np.int64)])
        rows = np.argsort(idx, kind="stable")
        self._frozen_idx = idx[rows]
        self._frozen_xyt = np.concatenate([self._frozen_xyt, xyt])[rows]
        self._frozen_cov = np.concatenate([self._frozen_cov, covs])[rows]
        self._frozen_scales.update(scales)
        for key in gone:  # the initial guesses stay in _initial_xyt / the scale specs (a replay rebuilds them)
            if self._initial.exists(key):
                self._initial.erase(key)
        for seg in scales:
            self._seg_last.pop(seg, None)
        self._commit(step)
        self._n_marginalizations += 1
        return True

    def _band_marginals(self, todo: list[int], gone: set[int], live: list[int], est: gtsam.Values) -> np.ndarray:
        """Body-frame marginal covariances ``(len(todo),3,3)`` of the poses about to be frozen in place, from the
        factors among them and the :data:`_MARGINAL_BAND` oldest live poses after them, with the marginal factors of
        the poses frozen before (the estimate as the linearisation point).

        Why not iSAM2's own marginal: the time-ordered Bayes tree has the oldest poses at its deepest leaves, and
        their marginal passes the root's down every clique (simulated chain of 1,700 poses: 280 ms for the first,
        the cache is dropped at every update). Leaving out what the newer poses add gives an upper bound of the full
        marginal (less information), close to it because a chain's information on an old pose decays with the
        number of poses in between (tests/test_window.py measures it against the restart's exact marginals)."""
        band = set(gone)
        band.update(sorted((key for key in live if scale_segment(key) < 0),
                           key=self._ranks.__getitem__)[:_MARGINAL_BAND])
        graph = gtsam.NonlinearFactorGraph()
        scan = 0
        limit = 8 * (len(todo) + _MARGINAL_BAND)  # the band's records are the oldest live ones (id order)
        for r in self._records.values():
            if scan >= limit:
                break
            scan += 1
            if not r.removed and all(key in band or scale_segment(key) >= 0 for key in r.keys):
                graph.add(r.factor)
        for factor in self._leaf_marginals.values():
            graph.add(factor)
        values = gtsam.Values()
        for key in {int(key) for key in graph.keyVector()}:
            values.insert(key, self._value_of(est, key))
        try:
            marginals = gtsam.Marginals(graph, values)
            return np.array([np.asarray(marginals.marginalCovariance(pose_key(k))) for k in todo])
        except RuntimeError:  # the band alone is not well posed (e.g. a scale it sees once): iSAM2's exact marginal
            pass
        try:
            return np.array([np.asarray(self._isam.marginalCovariance(pose_key(k))) for k in todo])
        except RuntimeError as exc:
            raise FgslamError(f"marginalize: the marginal of poses {todo[0]}..{todo[-1]} failed: {_one_line(exc)}") from None

    def _adopt_leaf_marginals(self) -> None:
        """Turn the marginal factors marginalizeLeaves left in iSAM2 into records (before a restart)."""
        for slot, factor in sorted(self._leaf_marginals.items()):
            graph = gtsam.NonlinearFactorGraph()
            graph.add(factor)
            fid = self._stage({"type": "marginal", "serialized": graph.serialize()}, None, factor=graph.at(0))
            self._records[fid].slot = slot
        self._staged = _Staged()
        self._leaf_marginals = {}

    # ------------------------------------------------------------------ solving
    @_locked
    def update(self) -> None:
        """Commit the staged factors, values and removals to iSAM2 (never the old ones), all-or-nothing.

        On failure the staged changes are discarded (the poses staged since the last update are forgotten and may
        be added again), the backend is exactly as after the previous successful update, and an
        :class:`UpdateError` names the cause, key and factor ids. Missing/duplicate keys, factor-less poses and
        unevaluable :meth:`add_factor` factors are refused before iSAM2 is touched; a numerical failure inside
        iSAM2 (an indeterminate system) restores iSAM2 by replaying the session's updates (cost: about the
        session's iSAM2 time so far). When GTSAM's Cholesky refuses a well-posed update, the session goes on with
        QR (:class:`BackendConfig`, ``factorization``; the same replay cost, once).
        """
        staged = self._staged
        try:
            self._precheck(staged)
        except UpdateError:
            self._discard(staged)
            raise
        step = self._step(
            added=staged.records,
            keys=[pose_key(k) for k in staged.poses] + [scale_key(s) for s in staged.scales],
            removed=staged.removals,
            iterations=1 + self.config.extra_updates,
        )
        new_keys = self._keys_to_check(staged)
        try:
            self._apply(self._isam, step)
            error = self._qr_refusal(self._isam, new_keys, staged) if self._uses_qr else None
        except Exception as exc:  # noqa: BLE001 - anything iSAM2 or a Python factor raised: restore, then classify
            error = self._classify(exc, staged)
            if error.cause is UpdateFailure.INDETERMINATE and not self._uses_qr and self._qr_rescue(step, new_keys):
                error = None
        if error is not None:
            self._isam = self._replay(self._log)
            self._discard(staged)
            raise error from None
        self._commit(step)
        if self._order_broken and len(self._ranks) <= _REORDER_MAX:
            self._reorder()

    def _keys_to_check(self, staged: _Staged) -> list[int]:
        """The variables whose joint marginal information decides whether an update left the system determinate:
        the staged variables and those of the factors it removes. Why these suffice: before the update the system
        was positive definite; adding factors keeps every direction of the old variables determined, so a null
        direction afterwards must move a new variable or one that lost a factor, and then the joint marginal
        information on those variables is singular too."""
        keys = [pose_key(k) for k in staged.poses] + [scale_key(s) for s in staged.scales]
        for fid in staged.removals:
            keys.extend(key for key in self._records[fid].keys if key not in keys)
        return keys

    def _qr_refusal(self, isam: gtsam.ISAM2, keys: list[int], staged: _Staged) -> UpdateError | None:
        """On a QR iSAM2 (which solves a rank-deficient system without complaint, the free direction left at its
        initial guess): the ``INDETERMINATE`` refusal Cholesky would give, or None when ``keys`` are determined
        (their joint marginal information, scaled to a unit diagonal, has its smallest eigenvalue above
        ``_DETERMINATE_RTOL``; an exact null direction gives ~1e-16)."""
        if not keys:
            return None
        v = None
        try:
            info = np.asarray(isam.jointMarginalInformation(gtsam.KeyVector(keys)).fullMatrix())
            d = np.diag(info).copy()
            ok = bool(np.all(np.isfinite(info)) and np.all(d > 0))
            if ok:
                w, v = np.linalg.eigh(info / np.sqrt(np.outer(d, d)))
                ok = bool(w[0] > _DETERMINATE_RTOL)
        except (RuntimeError, np.linalg.LinAlgError):
            ok, v = False, None
        if ok:
            return None
        dims = [1 if scale_segment(key) >= 0 else 3 for key in keys]
        if v is None or len(v) != sum(dims):
            key = keys[0]
        else:  # the variable that moves most along the null direction
            weight = [float(np.abs(v[a:a + n, 0]).max()) for a, n in zip(np.cumsum([0, *dims[:-1]]), dims)]
            key = keys[int(np.argmax(weight))]
        ids = tuple(fid for fid in [*staged.records, *staged.removals] if key in self._records[fid].keys)
        what = f"staged factors touching it: {list(ids)}" if ids else "no staged factor touches it"
        return UpdateError(UpdateFailure.INDETERMINATE, f"{_key_name(key)} is not fully constrained (its marginal "
                           f"information is singular; {what})", key, ids)

    def _qr_rescue(self, step: _Step, keys: list[int]) -> bool:
        """Cholesky refused ``step`` as indeterminate: the session's steps and ``step`` on a QR iSAM2. Kept (True)
        when the update is determinate there (GTSAM's Cholesky refuses by a scale test, see
        :class:`BackendConfig`); else False with ``self._isam`` left for the caller's Cholesky replay."""
        self._qr = True
        try:
            isam = self._replay(self._log)
            self._apply(isam, step)
            refused = self._qr_refusal(isam, keys, self._staged) is not None
        except Exception:  # noqa: BLE001 - QR failed as well: the caller raises Cholesky's refusal
            refused = True
        self._qr = False
        if refused:
            return False
        self._qr = True
        self._isam = isam
        self._n_qr_fallbacks += 1
        return True

    def _read(self, kind: str, key: int, compute):
        """``compute()``'s value of variable ``key`` (``kind``: pose, scale or cov) in the current iSAM2 state,
        computed once per committed step (``self._reads``)."""
        read = self._reads.get((kind, key))
        if read is None:
            read = self._reads[kind, key] = compute()
        return read

    def _apply(self, isam: gtsam.ISAM2, step: _Step) -> None:
        """Run one logged step on ``isam`` and record the iSAM2 slots of the added factors."""
        self._probe_read = None
        if step.leaves:
            self._apply_leaves(isam, step)
            return
        leaves_mode = self.config.marginalization is Marginalization.LEAVES
        graph = gtsam.NonlinearFactorGraph()
        for fid in step.added:
            graph.add(self._factor_of(fid))
        values = gtsam.Values()
        for key in step.keys:
            values.insert(key, self._start_value(key, step.base))
        removed = [self._record(fid).slot for fid in step.removed]
        if leaves_mode:
            self._rank_step(step)
        if step.added or step.keys or removed:
            if step.base:
                # eliminate in the order of step.keys (time order): a batch COLAMD ordering leaves the newest poses
                # deep in the Bayes tree, and every later update then re-eliminates most of it (simulated 500 m:
                # iSAM2 time per update 5x that of the incrementally built tree of the same size)
                groups = gtsam.KeyGroupMap()
                for rank, key in enumerate(step.keys):
                    groups.insert2(key, rank)
                result = isam.update(graph, values, removed, groups)
            elif leaves_mode:
                result = self._time_ordered_update(isam, graph, values, removed)
            else:
                result = isam.update(graph, values, removed)
            for fid, slot in zip(step.added, result.getNewFactorsIndices()):
                self._record(fid).slot = int(slot)
                if leaves_mode:
                    self._slot_owner[int(slot)] = fid
            extra = step.iterations - 1
        else:
            extra = step.iterations
        for _ in range(extra):
            if leaves_mode:  # relinearised variables are re-eliminated in time order too
                self._time_ordered_update(isam, gtsam.NonlinearFactorGraph(), gtsam.Values(), [])
            else:
                isam.update()
        # iSAM2 back-substitutes its delta lazily (wildfire) on the first read after an update, so *when* a read
        # happens would change the next linearisation point: solving it here, always, makes reads truly read-only
        # and a replay (failure recovery, load) reproduce the run bit for bit (the value read is kept for
        # :meth:`_commit`: the first read of the new state, usually of this very variable)
        if step.probe is not None:
            if _is_scale(step.probe):
                self._probe_read = (("scale", step.probe), float(isam.calculateEstimateVector(step.probe)[0]))
            else:
                self._probe_read = (("pose", step.probe), pose2_to_xyt(isam.calculateEstimatePose2(step.probe)))

    def _rank_step(self, step: _Step) -> None:
        """Time ranks for the variables and odometry of ``step`` (Marginalization.LEAVES): a pose gets the next even
        rank; the newest odometry scale ranks last, and when a newer segment arrives it moves to just after the last
        pose its odometry reaches. With every (re-)elimination in this order the Bayes tree keeps each variable
        above all older ones, so the oldest poses (and the scales of their segments) are always leaves."""
        if step.base:  # the rebase eliminated step.keys in this order: rank them so, the newest scale last
            self._reset_ranks()
            newest = max((k for k in step.keys if scale_segment(k) >= 0), key=scale_segment, default=None)
            for n, key in enumerate(step.keys):
                self._set_rank(key, _LAST_RANK if key == newest else 2 * n)
            self._next_rank = 2 * len(step.keys)
        else:
            for key in step.keys:
                if scale_segment(key) < 0:
                    self._set_rank(key, self._next_rank)
                    self._next_rank += 2
        for fid in step.added:
            spec = self._record(fid).spec
            if spec is not None and spec["type"] == "scaled_odometry":
                seg = int(spec.get("segment", 0))
                reach = max(self._ranks.get(pose_key(int(spec["i"])), -1), self._ranks.get(pose_key(int(spec["j"])), -1))
                self._seg_last[seg] = max(self._seg_last.get(seg, -1), reach)
        for key in () if step.base else step.keys:
            seg = scale_segment(key)
            if seg >= 0:
                if seg > 0 and scale_key(seg - 1) in self._ranks:
                    self._set_rank(scale_key(seg - 1), self._seg_last.get(seg - 1, -1) + 1)
                self._set_rank(key, _LAST_RANK)

    def _time_ordered_update(self, isam: gtsam.ISAM2, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                             removed: list[int]) -> gtsam.ISAM2Result:
        """``isam.update`` re-eliminating the variables it touches in time order. CCOLAMD needs the constraint
        groups numbered 0..m-1 over the variables it reorders, so the update's affected set is asked of iSAM2 first
        (``predictUpdateInfo``: which cliques the update will redo) and numbered by time rank."""
        params = gtsam.ISAM2UpdateParams()
        params.removeFactorIndices = removed
        affected, batch = isam.predictUpdateInfo(graph, values, params)
        # iSAM2 may switch to a batch update (most of the tree affected), which reorders every variable, the ones
        # outside the predicted set in one group first: the tree may then be out of time order (flagged; the
        # caller rebuilds it). Numbering every variable instead is no way out: when the update stays incremental,
        # group numbers above the affected count corrupt CCOLAMD's memory.
        keys = {int(k) for k in affected}
        groups = gtsam.KeyGroupMap()
        for n, key in enumerate(sorted(keys, key=self._ranks.__getitem__)):
            groups.insert2(key, n)
        params.constrainedKeys = groups
        result = isam.update(graph, values, params)
        if result.getBatchReorderTriggered() and len(keys) < len(self._ranks):
            self._order_broken = True
        return result

    def _reset_ranks(self) -> None:
        self._ranks = {}
        self._next_rank = 0
        self._seg_last = {}

    def _set_rank(self, key: int, rank: int) -> None:
        self._ranks[key] = rank

    def _apply_leaves(self, isam: gtsam.ISAM2, step: _Step) -> None:
        """``ISAM2.marginalizeLeaves`` of ``step.leaves``: the factors it deleted leave the live records (kept in
        ``_frozen_records`` for a replay), the marginal factors it added are kept with their fixed linearisation
        point (GTSAM fixes the variables they touch) for :attr:`graph` and :meth:`error`."""
        keys = gtsam.KeyList()
        for key in step.leaves:
            keys.push_back(key)
        added, deleted = isam.marginalizeLeavesWithIndices(keys)
        for slot in deleted:
            slot = int(slot)
            if self._leaf_marginals.pop(slot, None) is not None:
                continue
            fid = self._slot_owner.pop(slot)
            rec = self._records.pop(fid, None)
            if rec is not None:
                if rec.spec is not None:
                    rec.factor = None  # rebuilt from the spec if a replay needs it
                rec.edge = None  # a replay needs the factor only (memory: these records grow with the run)
                self._frozen_records[fid] = rec
        for key in step.leaves:
            del self._ranks[key]
        if added:
            theta = isam.getLinearizationPoint()
            factors = isam.getFactorsUnsafe()
            for slot in added:
                linear = factors.at(int(slot)).linearize(gtsam.Values())
                point = gtsam.Values()
                for key in linear.keys():
                    point.insert(int(key), self._value_of(theta, int(key)))
                self._leaf_marginals[int(slot)] = gtsam.LinearContainerFactor(linear, point)

    def _record(self, fid: int) -> _Record:
        rec = self._records.get(fid)
        return rec if rec is not None else self._frozen_records[fid]

    def _factor_of(self, fid: int) -> gtsam.NonlinearFactor:
        rec = self._record(fid)
        return rec.factor if rec.factor is not None else _build_factor(rec.spec)

    @staticmethod
    def _value_of(values: gtsam.Values, key: int):
        return values.atVector(key) if _is_scale(key) else values.atPose2(key)

    def _start_value(self, key: int, base: bool):
        """The value a step starts ``key`` at: the rebase point, the initial guess, or (a pose or scale marginalised
        in place, in a replay) the initial guess rebuilt exactly as :meth:`add_pose` / :meth:`add_odometry_scale`
        made it."""
        start = self._base if base else self._initial
        if start.exists(key):
            return self._value_of(start, key)
        seg = scale_segment(key)
        if seg >= 0:
            return np.array([float(self._scale_specs[seg]["initial"])])
        return pose2(np.asarray(self._initial_xyt[_pose_index(key)], dtype=float))

    def _step(self, added=(), keys=(), removed=(), iterations: int = 1) -> _Step:
        """A new step; its probe is its first new variable, else the previous step's (see :meth:`_apply`)."""
        probe = keys[0] if keys else (self._log[-1].probe if self._log else None)
        return _Step(tuple(added), tuple(keys), tuple(removed), int(iterations), probe)

    def _commit(self, step: _Step) -> None:
        for fid in step.removed:
            self._records[fid].removed = True
        self._n_removed += len(step.removed)
        self._committed_keys.update(step.keys)
        self._committed_keys.difference_update(step.leaves)
        self._log.append(step)
        self._staged = _Staged()
        self._estimate = None
        self._reads.clear()  # the step just applied is the state; its probe was read on it
        if self._probe_read is not None and self._probe_read[0][1] == step.probe:
            self._reads[self._probe_read[0]] = self._probe_read[1]
        self._probe_read = None
        self._graph_cache = None
        self._n_updates += 1

    def _discard(self, staged: _Staged) -> None:
        for fid in staged.records:
            del self._records[fid]
        for k in staged.poses:
            self._index_set.discard(k)
            self._initial.erase(pose_key(k))
            del self._initial_xyt[k]
        if staged.poses:
            dropped = set(staged.poses)
            self._indices = [k for k in self._indices if k not in dropped]
        for seg in staged.scales:
            self._initial.erase(scale_key(seg))
        del self._scale_specs[len(self._scale_specs) - len(staged.scales):]
        self._staged = _Staged()
        self._estimate = None
        self._reads.clear()
        self._probe_read = None
        self._graph_cache = None

    def _replay(self, steps: list[_Step]) -> gtsam.ISAM2:
        """A fresh iSAM2 fed the logged steps again: the same inputs in the same order give the same state."""
        isam = self._new_isam()
        if self.config.marginalization is Marginalization.LEAVES:  # rebuilt by the steps, as they were built
            self._reset_ranks()
            self._slot_owner = {}
            self._leaf_marginals = {}
            self._order_broken = False
        for step in steps:
            self._apply(isam, step)
        return isam

    def _precheck(self, staged: _Staged) -> None:
        """Refuse the causes that can be seen without touching iSAM2: duplicate and missing keys, staged poses without
        a factor, and factors given to :meth:`add_factor` whose error or Jacobian cannot be evaluated (or is not
        finite) at the initial guesses. Factors built by this module come from validated arrays and are not
        evaluated (that would double the cost of their Python callbacks)."""
        staged_keys = {pose_key(k) for k in staged.poses} | {scale_key(s) for s in staged.scales}
        for key in staged_keys:
            if self._isam.valueExists(key):
                raise UpdateError(UpdateFailure.DUPLICATE_KEY, f"{_key_name(key)} is already in iSAM2", key)
        touched: set[int] = set()
        for fid in staged.records:
            rec = self._records[fid]
            keys = rec.keys  # read from the factor when it was recorded
            for key in keys:
                if key not in staged_keys and key not in self._committed_keys:
                    raise UpdateError(UpdateFailure.MISSING_KEY,
                                      f"factor {fid} refers to {_key_name(key)}, which is neither in iSAM2 nor staged",
                                      key, (fid,))
            touched.update(keys)
            if rec.edge is not None and rec.edge.native is not None:
                self._evaluate(fid, keys)
        for key in staged_keys - touched:
            raise UpdateError(UpdateFailure.INDETERMINATE, f"{_key_name(key)} has no factor (add one before update)", key)

    def _evaluate(self, fid: int, keys: list[int]) -> None:
        """Error and Jacobian of a native factor at the initial guesses, or an ``UpdateError(BAD_FACTOR)``."""
        sub = gtsam.Values()
        for key in keys:
            if scale_segment(key) >= 0:
                sub.insert(key, self._initial.atVector(key))
            else:
                sub.insert(key, self._initial.atPose2(key))
        factor = self._records[fid].factor
        try:
            err = float(factor.error(sub))
            jac = factor.linearize(sub).augmentedJacobian()
        except Exception as exc:  # noqa: BLE001 - a native or Python factor may raise anything
            raise UpdateError(UpdateFailure.BAD_FACTOR, f"factor {fid} ({self._describe(fid)}) cannot be "
                              f"evaluated at the initial guesses: {_one_line(exc)}", None, (fid,)) from None
        if not (np.isfinite(err) and np.all(np.isfinite(jac))):
            raise UpdateError(UpdateFailure.BAD_FACTOR, f"factor {fid} ({self._describe(fid)}) has a non-finite "
                              "error or Jacobian at the initial guesses", None, (fid,))

    def _classify(self, exc: BaseException, staged: _Staged) -> UpdateError:
        text = _one_line(exc)
        if _indeterminate(exc):
            key = None
            if "(Symbol: " in text:
                name = text.split("(Symbol: ")[1].split(")")[0]
                key = int(gtsam.Symbol(name[0], int(name[1:])).key()) if name[1:].isdigit() else None
            if key is None:
                return UpdateError(UpdateFailure.INDETERMINATE, f"{text} (some variable is not fully constrained)")
            ids = tuple(fid for fid in staged.records if key in [int(k) for k in self._records[fid].factor.keys()])
            ids += tuple(fid for fid in staged.removals if key in [int(k) for k in self._records[fid].factor.keys()])
            what = f"staged factors touching it: {list(ids)}" if ids else "no staged factor touches it"
            return UpdateError(UpdateFailure.INDETERMINATE, f"{_key_name(key)} is not fully constrained "
                               f"(the linear system is indeterminate near it; {what})", key, ids)
        if "does not exist" in text:
            return UpdateError(UpdateFailure.MISSING_KEY, text)
        if "already exists" in text:
            return UpdateError(UpdateFailure.DUPLICATE_KEY, text)
        return UpdateError(UpdateFailure.BAD_FACTOR, f"{type(exc).__name__}: {text}", None, tuple(staged.records))

    @_locked
    def converge(self, max_iterations: int = 50, tolerance: float = 1e-9) -> ConvergeResult:
        """Extra iSAM2 iterations (no new factors; staged changes are committed first) until the relative change of
        the graph error falls below ``tolerance`` or ``max_iterations`` are spent.

        Use it after robust (Cauchy/Huber) loop closures: their weights depend on the estimate, so one iSAM2 step
        per update leaves the estimate short of the robust optimum. iSAM2 only relinearises variables whose step
        exceeds ``BackendConfig.relinearize_threshold``, so the iterations settle at that resolution: with 1e-4 they
        reach the batch optimum (7-24 iterations on the simulated test graphs), with the default 0.01 they can stop
        short (0.32 m from it on one of six graphs); ``optimize_batch`` gives the exact optimum offline. Numbers in
        ``benchmarks/results/backend.md``. The iterations are logged like updates (save/load replays them)."""
        if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1:
            raise InputError(f"max_iterations must be a positive integer, got {max_iterations!r}")
        if not (isinstance(tolerance, numbers.Real) and np.isfinite(tolerance) and tolerance >= 0):
            raise InputError(f"tolerance must be a non-negative number, got {tolerance!r}")
        if not self._staged.empty():
            self.update()
        errors = [self._current_error()]
        converged = False
        for _ in range(int(max_iterations)):
            step = self._step()
            self._apply(self._isam, step)
            self._commit(step)
            errors.append(self._current_error())
            if abs(errors[-2] - errors[-1]) <= tolerance * max(abs(errors[-2]), 1e-300):
                converged = True
                break
        return ConvergeResult(len(errors) - 1, np.asarray(errors), converged)

    @property
    def n_updates(self) -> int:
        """Committed iSAM2 steps (updates and :meth:`converge` iterations)."""
        return self._n_updates

    def _current(self) -> gtsam.Values:
        """The iSAM2 estimate of the last update, fully back-substituted (cached; does not change iSAM2's state)."""
        if self._estimate is None:
            self._estimate = self._isam.calculateBestEstimate()
        return self._estimate

    def _current_error(self) -> float:
        return float(self._full_graph().error(self._merged_current()))

    @_locked
    def estimate(self) -> np.ndarray:
        """Estimate ``poses_xyt (N,3)`` at the last update, in the order of :attr:`indices` (staged poses at their
        initial guesses). Never changes state."""
        return self._poses_of(self._merged_current())

    def _poses_of(self, values: gtsam.Values) -> np.ndarray:
        """``(N,3)`` in the order of :attr:`indices`: frozen poses from their store, the others from ``values``."""
        out = np.empty((len(self._indices), 3))
        for n, k in enumerate(self._indices):
            row = self._frozen_row(k)
            out[n] = self._frozen_xyt[row] if row >= 0 else pose2_to_xyt(values.atPose2(pose_key(k)))
        return out

    @_locked
    def pose(self, k: int) -> np.ndarray:
        """Estimate of pose ``k`` ``(3,)`` at the last update (its initial guess while staged; a frozen pose's estimate
        when it was frozen). Never changes state."""
        k = self._require(k)
        row = self._frozen_row(k)
        if row >= 0:
            return self._frozen_xyt[row].copy()
        key = pose_key(k)
        if key not in self._committed_keys:
            return pose2_to_xyt(self._initial.atPose2(key))
        if self._estimate is not None:
            return pose2_to_xyt(self._estimate.atPose2(key))
        # one variable only: a full calculateEstimate per step would make incremental runs O(N^2)
        return self._read("pose", key, lambda: pose2_to_xyt(self._isam.calculateEstimatePose2(key))).copy()

    @_locked
    def marginal_covariance(self, k: int, frame: CovarianceFrame | str = CovarianceFrame.BODY) -> np.ndarray:
        """Marginal covariance ``(3,3)`` of pose ``k`` at the last update: body frame (GTSAM's Pose2 tangent,
        default) or world axes ``(x, y, θ)`` with ``frame="world"``. Never changes state."""
        frame = _as_enum(frame, CovarianceFrame, "frame")
        k = self._require_committed(k)
        row = self._frozen_row(k)
        if row >= 0:
            cov = self._frozen_cov[row].copy()
        else:
            try:
                cov = self._read("cov", k, lambda: np.asarray(self._isam.marginalCovariance(pose_key(k)))).copy()
            except RuntimeError as exc:
                raise FgslamError(f"marginal covariance of pose {k} failed: {_one_line(exc)}") from None
        if frame is CovarianceFrame.WORLD:
            J = self._world_jacobian(self.pose(k)[2])
            cov = J @ cov @ J.T
        return cov

    @staticmethod
    def _world_jacobian(theta: float) -> np.ndarray:
        J = np.eye(3)
        J[:2, :2] = se2.rotation(theta)
        return J

    @_locked
    def joint_covariance(self, indices, frame: CovarianceFrame | str = CovarianceFrame.BODY) -> np.ndarray:
        """Joint marginal covariance ``(3n,3n)`` of poses ``indices`` (blocks in that order, each pose in its body
        frame — GTSAM's Pose2 tangent — or in world axes with ``frame="world"``), from iSAM2 at the last update."""
        frame = _as_enum(frame, CovarianceFrame, "frame")
        try:
            raw = list(indices)
        except TypeError:
            raise InputError(f"joint covariance: indices must be a sequence of pose indices, got {indices!r}") from None
        idx = [self._require_committed(k) for k in raw]
        if not idx:
            raise InputError("joint covariance: no pose index given")
        if len(set(idx)) != len(idx):
            raise InputError(f"joint covariance: repeated pose index in {idx}")
        frozen = [k for k in idx if self._frozen_row(k) >= 0]
        if frozen:
            raise InputError(f"joint covariance: pose {frozen[0]} is frozen (marginalised); only its own marginal is kept")
        keys = [pose_key(k) for k in idx]
        try:
            joint = self._isam.jointMarginalCovariance(keys)
            cov = np.block([[np.asarray(joint.at(a, b)) for b in keys] for a in keys])
        except RuntimeError as exc:
            raise FgslamError(f"joint marginal of poses {idx[:3]}... failed: {_one_line(exc)}") from None
        cov = 0.5 * (cov + cov.T)
        if frame is CovarianceFrame.WORLD:
            J = np.zeros((3 * len(idx), 3 * len(idx)))
            for n, k in enumerate(idx):
                J[3 * n : 3 * n + 3, 3 * n : 3 * n + 3] = self._world_jacobian(self.pose(k)[2])
            cov = J @ cov @ J.T
        return cov

    @_locked
    def error(self, poses_xyt: np.ndarray | None = None) -> float:
        """GTSAM error (½ Σ‖r‖², robust losses applied) of every live factor (staged ones included) at the given
        poses ``(N,3)`` (order of :attr:`indices`; default: the estimate at the last update). Never changes state."""
        if poses_xyt is None:
            values = self._merged_current()
        else:
            values = self._values_from(poses_xyt)
            self._insert_scales(values)
        return float(self._full_graph().error(values))

    @_locked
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
        if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1:
            raise InputError(f"max_iterations must be a positive integer, got {max_iterations!r}")
        if not (isinstance(relative_tolerance, numbers.Real) and np.isfinite(relative_tolerance)
                and relative_tolerance >= 0):
            raise InputError(f"relative_tolerance must be a non-negative number, got {relative_tolerance!r}")
        graph = self._full_graph()
        if initial_xyt is not None:
            start = self._values_from(initial_xyt)
            self._insert_scales(start)
        elif from_initial or self._n_updates == 0:
            start = self._initial
        else:
            start = self._merged_current()
        initial_error = float(graph.error(start))
        try:
            if gnc:
                params = gtsam.GncLMParams()
                params.setLossType(gtsam.GncLossType.TLS)
                params.setMaxIterations(max_iterations)
                optimizer = gtsam.GncLMOptimizer(graph, start, params)
                result = optimizer.optimize()
                iterations = max_iterations
            else:
                params = gtsam.LevenbergMarquardtParams()
                params.setMaxIterations(max_iterations)
                params.setRelativeErrorTol(relative_tolerance)
                optimizer = gtsam.LevenbergMarquardtOptimizer(graph, start, params)
                result = optimizer.optimize()
                iterations = int(optimizer.iterations())
        except RuntimeError as exc:
            raise FgslamError(f"batch optimisation failed: {_one_line(exc)}") from None
        poses = self._poses_of(result)
        return BatchResult(
            indices=self.indices,
            poses_xyt=poses,
            error=float(graph.error(result)),
            initial_error=initial_error,
            iterations=iterations,
        )

    @_locked
    def lago_initial_guess(self) -> np.ndarray:
        """LAGO linear initialisation (Carlone et al. 2014) of the whole graph ``(N,3)``, order of :attr:`indices`.

        GTSAM's ``lago.initialize`` accepts only diagonal noise models, so every between-factor and pose prior enters
        with the diagonal of its covariance (robust kernels, rail, GPS, velocity and native factors without a Pose2
        measurement are left out): an initial guess only.
        """
        if self.n_poses == 0:
            raise FgslamError("cannot initialise an empty graph")
        if len(self._frozen_idx):
            raise FgslamError("LAGO needs the whole graph: some poses were marginalised (Backend.marginalize)")
        graph = gtsam.NonlinearFactorGraph()
        priors = []
        for e in self.edges:
            if e.measured_xyt is None:
                continue
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.diag(e.covariance)))
            if e.kind is EdgeKind.PRIOR:
                priors.append(gtsam.PriorFactorPose2(pose_key(e.i), pose2(e.measured_xyt), noise))
            elif e.j >= 0:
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

    # ------------------------------------------------------------------ save / load
    @_locked
    def save(self, path: str | Path) -> Path:
        """Write the session as JSON (no pickle): config, every factor's spec (removed ones too: the replay needs them),
        initial guesses, the committed iSAM2 steps, the staged changes and the current estimate; version
        :data:`SAVE_FORMAT_VERSION`. Floats are written with ``repr`` precision (exact)."""
        unsaveable = [r.id for r in [*self._records.values(), *self._frozen_records.values()] if r.spec is None]
        if unsaveable:
            rec = self._records[unsaveable[0]]
            raise InputError(f"cannot save: factor {rec.id} ({rec.edge.native if rec.edge else '?'}) cannot be "
                             "serialised by GTSAM (a CustomFactor?); remove it or rebuild it after load")
        variables = []
        for k in self._indices:
            if k in self._initial_xyt:  # live poses, and those marginalised in place (the replay needs them)
                variables.append({"pose": k, "initial": self._initial_xyt[k]})
        factors = []
        for r in sorted([*self._records.values(), *self._frozen_records.values()], key=lambda r: r.id):
            e = r.edge
            factors.append({
                "id": r.id,
                "spec": r.spec,
                "kind": None if e is None else e.kind.value,
            } | ({"frozen": True} if r.id in self._frozen_records else {}))
        doc = {
            "format": "fgslam-backend-session",
            "version": SAVE_FORMAT_VERSION,
            "config": asdict(self.config) | {"marginalization": self.config.marginalization.value},
            "next_id": self._next_id,
            "poses": variables,
            "factors": factors,
            "steps": [[list(s.added), [self._key_ref(k) for k in s.keys], list(s.removed), s.iterations,
                       None if s.probe is None else self._key_ref(s.probe)]
                      + ([s.base, [self._key_ref(k) for k in s.leaves]] if s.leaves else [True] if s.base else [])
                      for s in self._log],
            "order": list(self._indices),
            "scale_specs": list(self._scale_specs),
            "frozen": {"indices": self._frozen_idx.tolist(), "poses_xyt": self._frozen_xyt.tolist(),
                       "cov": self._frozen_cov.tolist(),
                       "scales": [[seg, v] for seg, v in sorted(self._frozen_scales.items())],
                       "rebases": self._n_rebases, "frozen_priors": self._n_frozen_priors,
                       "marginalizations": self._n_marginalizations, "reorders": self._n_reorders},
            # version 4: the session's iSAM2 fell back to QR (its steps replay on QR) and the fallbacks so far
            "qr": {"active": self._qr, "fallbacks": self._n_qr_fallbacks},
            # base poses as x, y, cos, sin: rebuilt from θ the rotation could differ by an ulp (no exact replay)
            "base": [[self._key_ref(int(key)), (_pose_xycs(self._base.atPose2(int(key)))
                                                if scale_segment(int(key)) < 0
                                                else [float(self._base.atVector(int(key))[0])])]
                     for key in self._base.keys()],
            "staged": {"factors": list(self._staged.records), "poses": list(self._staged.poses),
                       "scales": list(self._staged.scales), "removals": list(self._staged.removals)},
            "estimate": {"poses_xyt": self.estimate().tolist(),
                         "scales": self.odometry_scales().tolist()},
        }
        path = Path(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(doc), encoding="utf-8")
        except OSError as exc:
            raise InputError(f"cannot write the session: {exc.strerror}", path=path) from None
        return path

    @staticmethod
    def _key_ref(key: int) -> int | str:
        """A key in a session file: the pose index, or ``"c<segment>"`` for an odometry scale."""
        seg = scale_segment(key)
        return f"c{seg}" if seg >= 0 else _pose_index(key)

    @staticmethod
    def _key_of_ref(ref: int | str) -> int:
        if isinstance(ref, str):
            if ref == "scale":  # version 1: the one scale
                return scale_key(0)
            if ref.startswith("c") and ref[1:].isdigit():
                return scale_key(int(ref[1:]))
            raise ValueError(f"unknown variable {ref!r}")
        return pose_key(int(ref))

    @classmethod
    def load(cls, path: str | Path, check_tolerance: float = 1e-9) -> "Backend":
        """Resume a session written by :meth:`save`: the iSAM2 steps are replayed in order, so the state (and every
        later update) is the one of the uninterrupted run; the replayed estimate is checked against the saved one
        (max abs difference ``<= check_tolerance``, else ``FgslamError``). Cost: the session's iSAM2 time."""
        path = Path(path)
        if not path.is_file():
            raise InputError("file not found", path=path)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"not a JSON session file: {exc}", path=path) from None
        if not isinstance(doc, dict) or doc.get("format") != "fgslam-backend-session":
            raise InputError("not an fgslam backend session (missing format field)", path=path)
        if doc.get("version") not in (1, 2, 3, SAVE_FORMAT_VERSION):
            raise InputError(f"session format version {doc.get('version')!r} is not supported "
                             f"(this fgslam reads versions 1 to {SAVE_FORMAT_VERSION})", path=path)
        try:
            backend = cls(BackendConfig(**doc["config"]))
            backend._restore(doc)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise InputError(f"malformed session file ({type(exc).__name__}: {exc})", path=path) from None
        except InputError as exc:
            raise InputError(f"malformed session file: {exc}", path=path) from None
        saved = np.asarray(doc["estimate"]["poses_xyt"], dtype=float).reshape(-1, 3)
        got = backend.estimate()
        if got.shape != saved.shape:
            raise InputError(f"malformed session file: {len(saved)} saved poses for {len(got)} poses", path=path)
        delta = got - saved
        delta[:, 2] = se2.wrap(delta[:, 2])
        diff = float(np.abs(delta).max(initial=0.0))
        if diff > check_tolerance:
            raise FgslamError(f"{path}: replaying the session did not reproduce the saved estimate "
                              f"(max difference {diff:.3g} > {check_tolerance:g})")
        return backend

    def _restore(self, doc: dict) -> None:
        frozen = doc.get("frozen")
        if frozen is not None:
            self._frozen_idx = np.asarray(frozen["indices"], dtype=np.int64).reshape(-1)
            self._frozen_xyt = np.asarray(frozen["poses_xyt"], dtype=float).reshape(-1, 3)
            self._frozen_cov = np.asarray(frozen["cov"], dtype=float).reshape(-1, 3, 3)
            self._frozen_scales = {int(seg): float(v) for seg, v in frozen["scales"]}
            self._n_rebases = int(frozen["rebases"])
            self._n_frozen_priors = int(frozen.get("frozen_priors", 0))
            self._n_marginalizations = int(frozen.get("marginalizations", self._n_rebases))
            self._n_reorders = int(frozen.get("reorders", 0))
            for ref, value in doc["base"]:
                key = self._key_of_ref(ref)
                self._base.insert(key, np.array(value, dtype=float) if scale_segment(key) >= 0 else
                                  gtsam.Pose2(gtsam.Rot2.fromCosSin(value[2], value[3]), gtsam.Point2(value[0], value[1])))
        for p in doc["poses"]:
            k = self._check_index(p["pose"])
            self._index_set.add(k)
            self._indices.append(k)
            init = _vector(p["initial"], 3, f"initial guess of pose {k}")  # saved already wrapped: not again
            if self._frozen_row(k) < 0:  # a pose marginalised in place keeps only its guess (for the replay)
                self._initial.insert(pose_key(k), pose2(init))
            self._initial_xyt[k] = init.tolist()
        if "order" in doc:  # version 3: frozen poses are in the order but have no initial guess
            self._indices = [self._check_index(k) for k in doc["order"]]
            self._index_set = set(self._indices)
        if "scale_specs" in doc:  # version 3: the specs of marginalised segments have no record left
            self._scale_specs = list(doc["scale_specs"])
            for seg, spec in enumerate(self._scale_specs):
                if seg not in self._frozen_scales:
                    self._initial.insert(scale_key(seg), np.array([float(spec["initial"])]))
        for f in doc["factors"]:
            spec = f["spec"]
            if spec["type"] in ("scale_prior", "scale_walk") and "scale_specs" not in doc:
                self._initial.insert(scale_key(spec.get("segment", 0)), np.array([float(spec["initial"])]))
                self._scale_specs.append(spec)
            factor = _build_factor(spec)
            edge = None if f["kind"] is None else self._edge_from_spec(spec, EdgeKind(f["kind"]), factor)
            fid = int(f["id"])
            rec = _Record(fid, edge if edge is None else _with_id(edge, fid), factor, spec)
            if f.get("frozen"):
                rec.factor = None
                self._frozen_records[fid] = rec
            else:
                self._records[fid] = rec
        self._next_id = int(doc["next_id"])
        qr = doc.get("qr")
        if qr is not None:
            if not isinstance(qr["active"], bool):
                raise ValueError(f"qr.active must be true or false, got {qr['active']!r}")
            self._qr = qr["active"]
            self._n_qr_fallbacks = int(qr["fallbacks"])
            self._isam = self._new_isam()
        key = self._key_of_ref
        for added, refs, removed, iterations, probe, *rest in doc["steps"]:
            step = _Step(tuple(int(a) for a in added), tuple(key(r) for r in refs), tuple(int(r) for r in removed),
                         int(iterations), None if probe is None else key(probe), bool(rest and rest[0]),
                         tuple(key(r) for r in rest[1]) if len(rest) > 1 else ())
            self._apply(self._isam, step)
            self._commit(step)
        st = doc["staged"]
        scales = [int(s) for s in st["scales"]] if "scales" in st else ([0] if st["scale"] else [])  # version 1: a bool
        self._staged = _Staged([int(i) for i in st["factors"]], [int(k) for k in st["poses"]], scales,
                               [int(i) for i in st["removals"]])

    def _edge_from_spec(self, spec: dict, kind: EdgeKind, factor: gtsam.NonlinearFactor) -> Edge:
        t = spec["type"]
        if t == "native":
            return self._native_edge(factor, kind, [_pose_index(int(k)) for k in factor.keys()])
        i = int(spec["i"])
        if t == "rail":
            return Edge(kind, i, -1, None, None, rail=Rail.from_mapping(spec["rail"]))
        meas, cov = np.array(spec["measured"], dtype=float), np.array(spec["cov"], dtype=float)
        robust = _robust_from_spec(spec.get("robust"))
        if t == "position":
            return Edge(kind, i, -1, None, None, robust, translation_xy=meas, translation_cov=cov)
        if t == "velocity":
            return Edge(kind, i, int(spec["j"]), None, None, translation_xy=meas, translation_cov=cov)
        if t == "prior":
            return Edge(kind, i, -1, meas, cov)
        scaled = t == "scaled_odometry"
        return Edge(kind, i, int(spec["j"]), meas, cov, robust, scaled=scaled,
                    scale_segment=int(spec.get("segment", 0)) if scaled else None)

    # ------------------------------------------------------------------ helpers
    def _stage(self, spec: dict | None, edge: Edge | None, factor: gtsam.NonlinearFactor | None = None) -> int:
        fid = self._next_id
        if factor is None:
            try:
                factor = _build_factor(spec, validated=True)  # the add_* methods checked its arrays
            except RuntimeError as exc:
                raise InputError(f"GTSAM refused the factor: {_one_line(exc)}") from None
        self._next_id += 1
        self._records[fid] = _Record(fid, None if edge is None else _with_id(edge, fid), factor, spec)
        self._staged.records.append(fid)
        self._graph_cache = None
        return fid

    def _live(self, rec: _Record) -> bool:
        return not rec.removed and rec.id not in self._staged.removals

    def _describe(self, fid: int) -> str:
        rec = self._records[fid]
        if rec.edge is None:
            if rec.spec["type"] == "scale_walk":
                return f"odometry-scale random walk {rec.spec['segment'] - 1}->{rec.spec['segment']}"
            if rec.spec["type"] == "marginal":
                return "marginal of the frozen poses (Backend.marginalize)"
            return "odometry-scale prior"
        e = rec.edge
        name = e.native or e.kind.value
        return f"{name} on pose {e.i}" if e.j < 0 else f"{name} {e.i}->{e.j}"

    def _full_graph(self) -> gtsam.NonlinearFactorGraph:
        if self._graph_cache is None:
            graph = gtsam.NonlinearFactorGraph()
            for r in self._records.values():
                if self._live(r):
                    graph.add(r.factor)
            for _, factor in sorted(self._leaf_marginals.items()):
                graph.add(factor)
            self._graph_cache = graph
        return self._graph_cache

    def _merged_current(self) -> gtsam.Values:
        """iSAM2 estimate for the variables it has, initial guesses for the staged ones."""
        if not self._committed_keys:
            return gtsam.Values(self._initial)
        if len(self._committed_keys) == self._initial.size():
            return self._current()
        merged = gtsam.Values(self._initial)
        merged.update(self._current())
        return merged

    def _insert_scales(self, values: gtsam.Values) -> None:
        """Add every odometry scale's current estimate to ``values`` (poses given by the caller)."""
        for seg, c in enumerate(self.odometry_scales()):
            values.insert(scale_key(seg), np.array([c]))

    def _values_from(self, poses_xyt: np.ndarray) -> gtsam.Values:
        try:
            poses = se2.as_poses(np.asarray(poses_xyt, dtype=float))
        except (TypeError, ValueError):
            raise InputError(f"expected ({self.n_poses}, 3) poses, got {poses_xyt!r}") from None
        if poses.shape != (self.n_poses, 3):
            raise InputError(f"expected ({self.n_poses}, 3) poses, got {poses.shape}")
        values = gtsam.Values()
        for k, p in zip(self._indices, poses):
            if self._frozen_row(k) < 0:  # frozen poses are no variables of the live graph
                values.insert(pose_key(k), pose2(p))
        return values

    @staticmethod
    def _check_index(k: int) -> int:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or int(k) < 0:
            raise InputError(f"pose index must be a non-negative integer, got {k!r}")
        if int(k) > MAX_POSE_INDEX:
            raise InputError(f"pose index {k} is too large (GTSAM keys hold indices up to 2**56 - 1)")
        return int(k)

    @staticmethod
    def _check_factor_id(f) -> int:
        if isinstance(f, bool) or not isinstance(f, (int, np.integer)) or int(f) < 0:
            raise InputError(f"factor id must be a non-negative integer, got {f!r}")
        return int(f)

    def _require(self, k: int) -> int:
        k = self._check_index(k)
        if k not in self._index_set:
            raise InputError(f"pose {k} does not exist (add it with add_pose first)")
        return k

    def _require_live(self, k: int) -> int:
        k = self._require(k)
        if self._frozen_row(k) >= 0:
            raise InputError(f"pose {k} is frozen (marginalised out of the window): no factor can be added on it")
        return k

    def _frozen_row(self, k: int) -> int:
        """Row of pose ``k`` in the frozen store, or -1."""
        if not len(self._frozen_idx):
            return -1
        row = int(np.searchsorted(self._frozen_idx, k))
        return row if row < len(self._frozen_idx) and self._frozen_idx[row] == k else -1

    def _require_committed(self, k: int) -> int:
        k = self._require(k)
        if self._frozen_row(k) >= 0:
            return k
        if pose_key(k) not in self._committed_keys:
            raise InputError(f"pose {k} is staged: it has no marginal before update()")
        return k


def _pose_xycs(p: gtsam.Pose2) -> list[float]:
    return [float(p.x()), float(p.y()), float(p.rotation().c()), float(p.rotation().s())]


def _with_id(edge: Edge, fid: int) -> Edge:
    """A copy of ``edge`` with ``id = fid`` (``dataclasses.replace`` without re-running ``__init__``: one per
    factor, on the per-keyframe path)."""
    new = object.__new__(Edge)
    new.__dict__.update(edge.__dict__)
    new.__dict__["id"] = fid
    return new
