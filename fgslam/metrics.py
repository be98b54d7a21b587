"""Trajectory accuracy metrics (seed paper 000 and the usual ATE/RPE/Kümmerle), numpy only.

- :func:`track_errors`: Error_X, RMSE_Y, RMSE_θ of seed paper 000 (eqs. 10–12), measured along a given track
  direction (x = along the track, y = across it), or along a curved rail (arc length).
- :func:`ate` / :func:`rpe`: absolute and relative pose errors with the conventions of evo's ``APE`` /
  ``RPE`` (translation part; rotation angle), on time-associated pairs (:func:`associate`).
- :func:`relation_errors`: the Kümmerle et al. 2009 relation metric.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgslam import se2
from fgslam.errors import InputError
from fgslam.types import Rail, Trajectory

__all__ = [
    "Statistics",
    "TrackErrors",
    "PoseErrors",
    "RelationErrors",
    "associate",
    "track_errors",
    "ate",
    "rpe",
    "align_se2",
    "align_positions_se2",
    "relation_errors",
]


@dataclass(frozen=True)
class Statistics:
    """Summary of a vector of errors (evo's statistics: rmse, mean, median, std, min, max)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    count: int

    @classmethod
    def of(cls, values: np.ndarray) -> "Statistics":
        v = np.asarray(values, dtype=float).reshape(-1)
        if v.size == 0:
            raise InputError("no errors to summarise (empty trajectory pair)")
        return cls(
            rmse=float(np.sqrt(np.mean(v**2))),
            mean=float(np.mean(v)),
            median=float(np.median(v)),
            std=float(np.std(v)),
            min=float(np.min(v)),
            max=float(np.max(v)),
            count=int(v.size),
        )


@dataclass(frozen=True)
class TrackErrors:
    """Seed 000 eqs. 10–12: ``error_x`` = |x_est,N − x_gt,N| along the track at the last associated pose (m),
    ``rmse_y`` across the track (m), ``rmse_theta`` of the wrapped heading difference (rad)."""

    error_x: float
    rmse_y: float
    rmse_theta: float
    count: int


@dataclass(frozen=True)
class PoseErrors:
    """Translation (m) and rotation (rad) error statistics of ATE or RPE over ``count`` pairs."""

    translation: Statistics
    rotation: Statistics
    translation_errors: np.ndarray
    rotation_errors: np.ndarray


@dataclass(frozen=True)
class RelationErrors:
    """Kümmerle 2009: mean ± std of |e_xy| (m), |e_xy|² (m²), |e_θ| (deg), |e_θ|² (deg²) over ``count`` relations."""

    abs_translation: tuple[float, float]
    sq_translation: tuple[float, float]
    abs_rotation_deg: tuple[float, float]
    sq_rotation_deg: tuple[float, float]
    count: int


def _nearest(stamps: np.ndarray, query: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """For each query time, the index of the nearest stamp and whether it lies within ``max_diff``."""
    idx = np.clip(np.searchsorted(stamps, query), 1, len(stamps) - 1) if len(stamps) > 1 else np.zeros(len(query), int)
    if len(stamps) > 1:
        left = idx - 1
        take_left = np.abs(query - stamps[left]) <= np.abs(stamps[idx] - query)
        idx = np.where(take_left, left, idx)
    ok = np.abs(stamps[idx] - query) <= max_diff
    return idx, ok


def associate(
    estimate: Trajectory, reference: Trajectory, max_diff: float = 0.01, offset: float = 0.0
) -> tuple[Trajectory, Trajectory]:
    """Pair every estimate pose with the reference pose nearest in time (``|Δt| <= max_diff`` s).

    ``offset`` is added to the reference stamps first. Estimate poses with no reference within ``max_diff`` are
    dropped, as are later estimate poses that would reuse a reference pose already taken. Raises
    ``InputError`` when nothing associates.
    """
    if not max_diff >= 0:
        raise InputError(f"association tolerance must be >= 0 s, got {max_diff}")
    ref_t = reference.stamps + offset
    idx, ok = _nearest(ref_t, estimate.stamps, max_diff)
    est_rows = np.flatnonzero(ok)
    ref_rows = idx[ok]
    if est_rows.size:
        keep = np.concatenate([[True], np.diff(ref_rows) > 0])
        est_rows, ref_rows = est_rows[keep], ref_rows[keep]
    if est_rows.size == 0:
        raise InputError(
            f"no estimate pose lies within {max_diff} s of a reference pose (estimate "
            f"{estimate.stamps[0]:.6f}..{estimate.stamps[-1]:.6f} s, reference {ref_t[0]:.6f}..{ref_t[-1]:.6f} s)"
        )
    return (
        Trajectory(estimate.stamps[est_rows], estimate.poses_xyt[est_rows]),
        Trajectory(reference.stamps[ref_rows], reference.poses_xyt[ref_rows]),
    )


def _check_pair(estimate: Trajectory, reference: Trajectory) -> None:
    if len(estimate) != len(reference):
        raise InputError(f"estimate has {len(estimate)} poses, reference {len(reference)}: associate them first")
    if len(estimate) == 0:
        raise InputError("empty trajectories")


def track_errors(
    estimate: Trajectory, reference: Trajectory, track_direction: float = 0.0, rail: Rail | None = None
) -> TrackErrors:
    """Error_X, RMSE_Y, RMSE_θ (seed 000 eqs. 10–12) of associated trajectories, in the frame whose x axis points
    along ``track_direction`` (rad, world frame). Headings are compared directly (wrapped difference).

    With a curved ``rail`` (a polyline, :class:`fgslam.types.Rail`) the along-track axis follows the track:
    Error_X is the difference of the arc lengths of the last poses' projections onto the rail and RMSE_Y that of
    their signed lateral offsets; a straight ``rail`` is the same as ``track_direction = rail.direction``."""
    _check_pair(estimate, reference)
    if rail is not None and not rail.is_straight:
        _, _, s_est, l_est = rail.locate(estimate.positions_xy)
        _, _, s_ref, l_ref = rail.locate(reference.positions_xy)
        along, across = s_est - s_ref, l_est - l_ref
    else:
        if rail is not None:
            track_direction = rail.direction
        c, s = np.cos(track_direction), np.sin(track_direction)
        d = estimate.positions_xy - reference.positions_xy
        along = c * d[:, 0] + s * d[:, 1]
        across = -s * d[:, 0] + c * d[:, 1]
    dtheta = se2.wrap(estimate.poses_xyt[:, 2] - reference.poses_xyt[:, 2])
    return TrackErrors(
        error_x=float(abs(along[-1])),
        rmse_y=float(np.sqrt(np.mean(across**2))),
        rmse_theta=float(np.sqrt(np.mean(dtheta**2))),
        count=len(estimate),
    )


def align_se2(estimate: Trajectory, reference: Trajectory) -> np.ndarray:
    """The SE(2) transform ``T (3,)`` minimising Σ‖T·p_est − p_ref‖² over positions (Umeyama/Horn, no scale)."""
    _check_pair(estimate, reference)
    return align_positions_se2(estimate.positions_xy, reference.positions_xy)


def align_positions_se2(points_xy: np.ndarray, reference_xy: np.ndarray) -> np.ndarray:
    """The SE(2) transform ``T (3,)`` minimising Σ‖T·p_i − q_i‖² for paired ``points_xy (N,2)`` and
    ``reference_xy (N,2)`` (Umeyama/Horn, no scale)."""
    p = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    q = np.asarray(reference_xy, dtype=float).reshape(-1, 2)
    mp, mq = p.mean(axis=0), q.mean(axis=0)
    h = (p - mp).T @ (q - mq)
    angle = np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    t = mq - se2.rotation(angle) @ mp
    return np.array([t[0], t[1], angle])


def _apply(transform: np.ndarray, traj: Trajectory) -> Trajectory:
    return Trajectory(traj.stamps, se2.compose(transform, traj.poses_xyt))


def ate(estimate: Trajectory, reference: Trajectory, align: bool = False) -> PoseErrors:
    """Absolute pose error of associated trajectories (evo ``APE``): per pose ``E = P_ref⁻¹ P_est``; translation
    error ``‖t(E)‖`` (= ‖t_est − t_ref‖) and rotation error ``|angle(E)|``.

    With ``align`` the estimate is first moved by the least-squares SE(2) alignment of its positions
    (:func:`align_se2`, as ``evo_ape --align`` in 2D); without it the frames are assumed to coincide.
    """
    _check_pair(estimate, reference)
    if align:
        estimate = _apply(align_se2(estimate, reference), estimate)
    e = se2.between(reference.poses_xyt, estimate.poses_xyt)
    trans = np.linalg.norm(e[:, :2], axis=1)
    rot = np.abs(se2.wrap(e[:, 2]))
    return PoseErrors(Statistics.of(trans), Statistics.of(rot), trans, rot)


def rpe(estimate: Trajectory, reference: Trajectory, delta: int = 1) -> PoseErrors:
    """Relative pose error (evo ``RPE``, delta in frames, consecutive pairs ``(0, d), (d, 2d), ...``):
    ``E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)``; translation ``‖t(E)‖`` (m) and rotation ``|angle(E)|`` (rad)."""
    _check_pair(estimate, reference)
    if isinstance(delta, bool) or int(delta) != delta or delta < 1:
        raise InputError(f"RPE delta must be a positive integer number of frames, got {delta!r}")
    ids = np.arange(0, len(estimate), int(delta))
    if len(ids) < 2:
        raise InputError(f"RPE with delta {delta} needs more than {delta} poses, got {len(estimate)}")
    i, j = ids[:-1], ids[1:]
    q_rel = se2.between(reference.poses_xyt[i], reference.poses_xyt[j])
    p_rel = se2.between(estimate.poses_xyt[i], estimate.poses_xyt[j])
    e = se2.between(q_rel, p_rel)
    trans = np.linalg.norm(e[:, :2], axis=1)
    rot = np.abs(se2.wrap(e[:, 2]))
    return PoseErrors(Statistics.of(trans), Statistics.of(rot), trans, rot)


def relation_errors(
    estimate: Trajectory, stamps_ij: np.ndarray, relations_xyt: np.ndarray, max_diff: float = 0.01
) -> RelationErrors:
    """Kümmerle et al. 2009 metric: for each relation ``(t_i, t_j, δ_gt)`` with ``stamps_ij (M,2)`` and
    ``relations_xyt (M,3)`` (pose j in the frame of i), ``e = δ_gt⁻¹ (x_i⁻¹ x_j)``.

    Estimate poses are taken at the nearest stamps within ``max_diff`` s; relations without both ends are skipped
    (``count`` says how many were used; ``InputError`` when none).
    """
    st = np.asarray(stamps_ij, dtype=float).reshape(-1, 2)
    rel = se2.as_poses(np.asarray(relations_xyt, dtype=float).reshape(-1, 3), "relations_xyt")
    if len(st) != len(rel):
        raise InputError(f"{len(st)} relation stamp pairs but {len(rel)} relations")
    ii, ok_i = _nearest(estimate.stamps, st[:, 0], max_diff)
    jj, ok_j = _nearest(estimate.stamps, st[:, 1], max_diff)
    ok = ok_i & ok_j
    if not np.any(ok):
        raise InputError(f"no relation has both ends within {max_diff} s of an estimate pose")
    d_est = se2.between(estimate.poses_xyt[ii[ok]], estimate.poses_xyt[jj[ok]])
    e = se2.between(rel[ok], d_est)
    et = np.linalg.norm(e[:, :2], axis=1)
    er = np.degrees(np.abs(se2.wrap(e[:, 2])))

    def ms(v: np.ndarray) -> tuple[float, float]:
        return float(np.mean(v)), float(np.std(v))

    return RelationErrors(ms(et), ms(et**2), ms(er), ms(er**2), int(np.count_nonzero(ok)))
