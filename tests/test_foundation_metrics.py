"""Metrics: ATE/RPE against evo on the same trajectories, track errors, association, Kümmerle relations."""

from __future__ import annotations

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.core.trajectory import PoseTrajectory3D

from fgslam import se2
from fgslam.errors import InputError
from fgslam.metrics import associate, ate, relation_errors, rpe, track_errors
from fgslam.types import Trajectory


def trajectories(seed: int = 0, n: int = 80):
    rng = np.random.default_rng(seed)
    steps = np.column_stack([np.full(n, 0.5), rng.normal(0, 0.05, n), rng.normal(0, 0.08, n)])
    ref = np.zeros((n, 3))
    for k in range(1, n):
        ref[k] = se2.compose(ref[k - 1], steps[k])
    est = ref + rng.normal(scale=[0.1, 0.1, 0.02], size=(n, 3)) + np.array([0.3, -0.2, 0.05])
    stamps = np.arange(n) * 0.1
    return Trajectory(stamps, est), Trajectory(stamps, ref)


def evo_traj(t: Trajectory) -> PoseTrajectory3D:
    return PoseTrajectory3D(poses_se3=list(se2.to_matrix4(t.poses_xyt)), timestamps=t.stamps)


@pytest.mark.parametrize("align", [False, True])
def test_ate_matches_evo_ape(align):
    est, ref = trajectories(1)
    e, r = evo_traj(est), evo_traj(ref)
    if align:
        e.align(r, correct_scale=False)
    ours = ate(est, ref, align=align)
    for relation, value in (
        (evo_metrics.PoseRelation.translation_part, ours.translation),
        (evo_metrics.PoseRelation.rotation_angle_rad, ours.rotation),
    ):
        ape = evo_metrics.APE(relation)
        ape.process_data((r, e))
        stats = ape.get_all_statistics()
        for key in ("rmse", "mean", "median", "std", "min", "max"):
            assert getattr(value, key) == pytest.approx(stats[key], abs=1e-9), (relation, key)


@pytest.mark.parametrize("delta", [1, 5])
def test_rpe_matches_evo_rpe(delta):
    est, ref = trajectories(2)
    ours = rpe(est, ref, delta=delta)
    for relation, value, errors in (
        (evo_metrics.PoseRelation.translation_part, ours.translation, ours.translation_errors),
        (evo_metrics.PoseRelation.rotation_angle_rad, ours.rotation, ours.rotation_errors),
    ):
        m = evo_metrics.RPE(relation, delta=delta, delta_unit=evo_metrics.Unit.frames, all_pairs=False)
        m.process_data((evo_traj(ref), evo_traj(est)))
        np.testing.assert_allclose(errors, m.error, atol=1e-9)
        assert value.rmse == pytest.approx(m.get_statistic(evo_metrics.StatisticsType.rmse), abs=1e-9)


def test_track_errors_in_the_track_frame():
    phi = 0.7
    n = 30
    s = np.linspace(0, 20, n)
    d, nrm = np.array([np.cos(phi), np.sin(phi)]), np.array([-np.sin(phi), np.cos(phi)])
    ref = np.column_stack([s[:, None] * d, np.full(n, phi)])
    lateral = np.where(np.arange(n) % 2, 0.1, -0.1)
    est = np.column_stack([(s + 0.5)[:, None] * d + lateral[:, None] * nrm, np.full(n, phi + 0.02)])
    t = np.arange(n, dtype=float)
    res = track_errors(Trajectory(t, est), Trajectory(t, ref), track_direction=phi)
    assert res.error_x == pytest.approx(0.5, abs=1e-12)
    assert res.rmse_y == pytest.approx(0.1, abs=1e-12)
    assert res.rmse_theta == pytest.approx(0.02, abs=1e-12)
    # measured in the wrong frame, the along-track offset leaks into RMSE_Y
    assert track_errors(Trajectory(t, est), Trajectory(t, ref), track_direction=0.0).rmse_y > 0.3


def test_association_by_timestamp_matches_evo():
    est, ref = trajectories(3)
    rng = np.random.default_rng(0)
    keep = np.sort(rng.choice(len(est), 50, replace=False))
    jitter = rng.uniform(-0.004, 0.004, len(keep))
    est_sub = Trajectory(est.stamps[keep] + jitter, est.poses_xyt[keep])
    a, b = associate(est_sub, ref, max_diff=0.01)
    e2, r2 = sync.associate_trajectories(evo_traj(est_sub), evo_traj(ref), max_diff=0.01)
    np.testing.assert_allclose(a.stamps, e2.timestamps)
    np.testing.assert_allclose(b.stamps, r2.timestamps)
    with pytest.raises(InputError, match="no estimate pose lies within"):
        associate(Trajectory(est.stamps + 100.0, est.poses_xyt), ref, max_diff=0.01)
    with pytest.raises(InputError, match="associate them first"):
        ate(est_sub, ref)


def test_relation_metric():
    est, ref = trajectories(4)
    i = np.arange(0, 70, 3)
    j = i + 7
    stamps_ij = np.column_stack([ref.stamps[i], ref.stamps[j]])
    rel = se2.between(ref.poses_xyt[i], ref.poses_xyt[j])
    exact = relation_errors(ref, stamps_ij, rel)
    assert exact.count == len(i) and exact.abs_translation[0] < 1e-12
    res = relation_errors(est, stamps_ij, rel)
    e = se2.between(rel, se2.between(est.poses_xyt[i], est.poses_xyt[j]))
    et = np.linalg.norm(e[:, :2], axis=1)
    assert res.abs_translation == pytest.approx((et.mean(), et.std()))
    assert res.sq_rotation_deg[0] == pytest.approx(np.mean(np.degrees(e[:, 2]) ** 2))
    with pytest.raises(InputError, match="no relation"):
        relation_errors(est, stamps_ij + 1000.0, rel)
