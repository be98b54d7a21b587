"""The Backend as another stack uses it: all-or-nothing updates, the GTSAM escape hatch, save/resume, g2o round
trips with every factor kind, read-only reads and threads, convergence after robust closures, the covariance frame
convention, the public import surface and one-line InputErrors (scenes simulated, seeds given)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import warnings
from pathlib import Path

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fgslam
from fgslam import se2
from fgslam.backend import (
    Backend,
    BackendConfig,
    CovarianceFrame,
    EdgeKind,
    SAVE_FORMAT_VERSION,
    UpdateError,
    UpdateFailure,
    pose_key,
)
from fgslam.errors import FgslamError, InputError
from fgslam.io.g2o import read_backend_g2o, read_g2o_file, write_backend_g2o
from fgslam.types import Rail, Robust, RobustKernel

SIG = np.diag([0.05, 0.03, 0.01]) ** 2
REPO = Path(__file__).resolve().parents[1]


def walk(n: int, seed: int):
    """Truth and noisy odometry of a closed loop (simulated, seed given): 4 sides of n/4 steps."""
    rng = np.random.default_rng(seed)
    per_side = max(n // 4, 1)
    step = np.array([1.0, 0.0, np.pi / 2 / per_side])
    truth = np.zeros((n, 3))
    for k in range(1, n):
        truth[k] = se2.compose(truth[k - 1], step)
    odo = se2.between(truth[:-1], truth[1:]) + rng.normal(scale=[0.05, 0.03, 0.01], size=(n - 1, 3))
    return truth, odo


def scripted_session(n: int = 24, seed: int = 0):
    """A list of callables, one per update, that drive a Backend through every factor type (simulated, seed)."""
    truth, odo = walk(n, seed)
    rng = np.random.default_rng(seed + 100)
    gps_noise = rng.normal(scale=0.3, size=(n, 2))  # drawn once: every replay of the script sees the same numbers
    vel_noise = rng.normal(scale=0.02, size=(n, 2))
    loop_noise = rng.normal(scale=0.02, size=(n, 3))
    steps = []

    def first(b: Backend):
        b.add_pose(0, truth[0])
        b.add_prior(0, truth[0], np.eye(3) * 1e-6)
        b.add_odometry_scale(1.0, 0.05)

    steps.append(first)
    for k in range(1, n):
        def step(b: Backend, k=k):
            guess = se2.compose(b.pose(k - 1), odo[k - 1])
            b.add_pose(k, guess)
            if k == 9:  # a second odometry-scale segment (piecewise scale) from here on
                b.add_odometry_scale(sigma=0.01, segment=1)
            b.add_scaled_odometry(k - 1, k, odo[k - 1] * [1.02, 1.02, 1.0], SIG, segment=int(k >= 9))
            if k % 3 == 0:
                b.add_position_prior(k, truth[k, :2] + gps_noise[k], np.eye(2) * 0.09,
                                     robust="huber")
            if k % 4 == 1:
                v = se2.between(truth[k - 1], truth[k])[:2] / 0.5
                b.add_velocity(k - 1, k, v + vel_noise[k], np.eye(2) * 0.02**2, dt=0.5)
            if k == 5:
                b.add_rail_prior(k, Rail(truth[k, :2], float(truth[k, 2]), 0.05, 0.02))
            if k >= 8 and k % 7 == 1:
                z = se2.between(truth[k - 8], truth[k]) + loop_noise[k]
                b.add_loop_closure(k - 8, k, z, SIG, robust="cauchy")
            if k == 10:
                noise = gtsam.noiseModel.Gaussian.Covariance(SIG)
                b.add_factor(gtsam.BetweenFactorPose2(pose_key(2), pose_key(10), gtsam.Pose2(*se2.between(
                    truth[2], truth[10])), noise), kind="loop")
            if k == 12:
                wrong = [e.id for e in b.edges if e.kind is EdgeKind.LOOP and e.native is None]
                b.remove_factors(wrong[:1])
            b.update()

        steps.append(step)
    steps[0] = lambda b, f=first: (f(b), b.update())
    return steps


def run(steps, backend: Backend | None = None) -> Backend:
    backend = backend or Backend()
    for s in steps:
        s(backend)
    return backend


# ------------------------------------------------------------------ 1. all-or-nothing update
def square(n: int = 8, seed: int = 1):
    truth, odo = walk(n, seed)
    b = Backend()
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], np.eye(3) * 1e-6)
    for k in range(1, n):
        b.add_pose(k, se2.compose(truth[k - 1], odo[k - 1]))
        b.add_odometry(k - 1, k, odo[k - 1], SIG)
        b.update()
    return b, truth, odo


def snapshot(b: Backend):
    return (b.estimate().copy(), b.indices.copy(), len(b.edges), b.n_factors, b.n_updates,
            b.marginal_covariance(int(b.indices[-1])).copy())


def assert_same_snapshot(a, b):
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def reference_continuation(b_ok: Backend, n: int, odo):
    b_ok.add_pose(n, se2.compose(b_ok.pose(n - 1), odo[-1]))
    b_ok.add_odometry(n - 1, n, odo[-1], SIG)
    b_ok.update()
    return b_ok.estimate()


def test_factorless_pose_is_refused_and_the_backend_is_unchanged():
    b, _, odo = square()
    ref, _, _ = square()
    before = snapshot(b)
    b.add_pose(8, [8.0, 0.0, 0.0])
    with pytest.raises(UpdateError, match="pose 8 has no factor") as info:
        b.update()
    assert info.value.cause is UpdateFailure.INDETERMINATE and info.value.key == pose_key(8)
    assert "\n" not in str(info.value)
    assert_same_snapshot(snapshot(b), before)
    assert not b.has_pose(8) and not b.pending
    # the next valid update works and equals an uninterrupted run bit for bit
    np.testing.assert_array_equal(reference_continuation(b, 8, odo), reference_continuation(ref, 8, odo))


def test_underconstrained_pose_inside_isam2_is_rolled_back_by_replay():
    b, truth, odo = square()
    ref, _, _ = square()
    before = snapshot(b)
    # a rail prior fixes lateral offset and heading only: nothing along the track -> iSAM2 finds it indeterminate
    b.add_pose(8, [8.0, 0.0, 0.0])
    rail_id = b.add_rail_prior(8, Rail(np.zeros(2), 0.0, 0.05, 0.01))
    with pytest.raises(UpdateError) as info:
        b.update()
    err = info.value
    assert err.cause is UpdateFailure.INDETERMINATE and err.key == pose_key(8)
    assert "pose 8 is not fully constrained" in str(err) and str(rail_id) in str(err) and err.factor_ids == (rail_id,)
    assert_same_snapshot(snapshot(b), before)
    np.testing.assert_array_equal(b.marginal_covariance(3), ref.marginal_covariance(3))
    np.testing.assert_array_equal(reference_continuation(b, 8, odo), reference_continuation(ref, 8, odo))


def test_bad_native_factors_are_named():
    b, _, _ = square()
    before = snapshot(b)

    def raising(this, values, jacobians):
        raise ZeroDivisionError("division by zero in my factor")

    def nan(this, values, jacobians):
        if jacobians is not None:
            jacobians[0] = np.eye(3)
        return np.full(3, np.nan)

    for func, match in ((raising, "cannot be evaluated.*division by zero"), (nan, "non-finite")):
        fid = b.add_factor(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, 0.1), [pose_key(3)], func))
        with pytest.raises(UpdateError, match=match) as info:
            b.update()
        assert info.value.cause is UpdateFailure.BAD_FACTOR and info.value.factor_ids == (fid,)
        assert f"factor {fid} (CustomFactor on pose 3)" in str(info.value)
        assert_same_snapshot(snapshot(b), before)


def test_duplicate_key_through_the_escape_hatch_is_refused():
    b, truth, _ = square()
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose2(pose_key(8), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
    values.insert(pose_key(8), gtsam.Pose2())
    b.isam.update(graph, values)  # written behind the Backend's back
    b.add_pose(8, [0.0, 0.0, 0.0])
    b.add_prior(8, [0.0, 0.0, 0.0], np.eye(3))
    with pytest.raises(UpdateError, match="pose 8 is already in iSAM2") as info:
        b.update()
    assert info.value.cause is UpdateFailure.DUPLICATE_KEY and not b.has_pose(8)


def test_missing_key_of_a_native_factor_is_refused_at_once():
    b, _, _ = square()
    f = gtsam.BetweenFactorPose2(pose_key(2), pose_key(40), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
    with pytest.raises(InputError, match="refers to pose 40, which does not exist"):
        b.add_factor(f)
    g = gtsam.PriorFactorPose2(gtsam.symbol("l", 3), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
    with pytest.raises(InputError, match="variable l3"):
        b.add_factor(g)


# ------------------------------------------------------------------ 2. open door
def test_native_factor_is_recorded_and_equals_add_between():
    truth, odo = walk(10, 2)
    z = se2.between(truth[1], truth[8])
    results = []
    for native in (False, True):
        b = Backend()
        for k in range(10):
            b.add_pose(k, truth[0] if k == 0 else se2.compose(b.pose(k - 1), odo[k - 1]))
            if k == 0:
                b.add_prior(0, truth[0], np.eye(3) * 1e-6)
            else:
                b.add_odometry(k - 1, k, odo[k - 1], SIG)
            b.update()
        if native:
            fid = b.add_factor(gtsam.BetweenFactorPose2(pose_key(1), pose_key(8), gtsam.Pose2(*z),
                                                        gtsam.noiseModel.Gaussian.Covariance(SIG)), kind=EdgeKind.LOOP)
            e = b.edges[-1]
            assert (e.id, e.kind, e.i, e.j, e.native) == (fid, EdgeKind.LOOP, 1, 8, "BetweenFactorPose2")
            np.testing.assert_allclose(e.measured_xyt, z)
            np.testing.assert_allclose(e.covariance, SIG, rtol=1e-12)
        else:
            b.add_between(1, 8, z, SIG, kind=EdgeKind.LOOP)
        b.update()
        results.append(b.estimate())
        assert isinstance(b.graph, gtsam.NonlinearFactorGraph) and b.graph.size() == b.n_factors
        assert isinstance(b.values, gtsam.Values) and b.isam.size() > 0
    np.testing.assert_allclose(results[0], results[1], atol=1e-12)


def test_remove_a_wrong_loop_closure():
    truth, odo = walk(16, 3)
    b = Backend()
    clean = Backend()
    for bb in (b, clean):
        bb.add_pose(0, truth[0])
        bb.add_prior(0, truth[0], np.eye(3) * 1e-6)
        for k in range(1, 16):
            bb.add_pose(k, se2.compose(truth[k - 1], odo[k - 1]))
            bb.add_odometry(k - 1, k, odo[k - 1], SIG)
        bb.add_between(15, 0, se2.between(truth[15], truth[0]), SIG, kind="loop")
        bb.update()
    wrong = b.add_between(12, 3, se2.compose(se2.between(truth[12], truth[3]), [2.0, -1.5, 0.6]), SIG, kind="loop")
    b.update()
    bent = b.estimate()
    assert np.abs(bent - clean.estimate()).max() > 0.1
    b.remove_factors([wrong])
    assert wrong not in [e.id for e in b.edges] and b.pending
    np.testing.assert_array_equal(b.estimate(), bent)  # staged: nothing changes before update
    b.update()
    b.converge(max_iterations=20)
    clean.converge(max_iterations=20)
    assert b.n_factors == clean.n_factors and len(b.edges) == len(clean.edges)
    np.testing.assert_allclose(b.estimate(), clean.estimate(), atol=1e-4)
    assert b.isam.getFactorsUnsafe().nrFactors() == clean.n_factors
    with pytest.raises(InputError, match="already removed"):
        b.remove_factors([wrong])
    # a staged factor is simply dropped
    extra = b.add_between(2, 9, [1.0, 0.0, 0.0], SIG)
    b.remove_factors(extra)
    assert extra not in [e.id for e in b.edges]


# ------------------------------------------------------------------ 3. save / load and the g2o round trip
@pytest.mark.parametrize("k_save", [1, 11, 13])
def test_save_at_k_load_and_continue_equals_the_uninterrupted_run(tmp_path, k_save):
    steps = scripted_session()
    full = run(steps)
    part = run(steps[:k_save])
    path = part.save(tmp_path / "session.json")
    doc = json.loads(path.read_text())
    assert doc["version"] == SAVE_FORMAT_VERSION and "pickle" not in path.read_text()
    resumed = Backend.load(path)
    np.testing.assert_array_equal(resumed.estimate(), part.estimate())
    run(steps[k_save:], resumed)
    np.testing.assert_allclose(resumed.estimate(), full.estimate(), atol=1e-9, rtol=0)
    np.testing.assert_allclose(resumed.odometry_scales(), full.odometry_scales(), atol=1e-9, rtol=0)
    np.testing.assert_allclose(resumed.marginal_covariance(20), full.marginal_covariance(20), atol=1e-9)
    assert [(e.id, e.kind, e.i, e.j, e.scaled, e.scale_segment, e.native) for e in resumed.edges] == [
        (e.id, e.kind, e.i, e.j, e.scaled, e.scale_segment, e.native) for e in full.edges]


def test_save_keeps_staged_changes_and_refuses_custom_factors(tmp_path):
    b, truth, odo = square()
    b.add_pose(8, se2.compose(b.pose(7), odo[-1]))
    b.add_odometry(7, 8, odo[-1], SIG)
    b.save(tmp_path / "s.json")
    c = Backend.load(tmp_path / "s.json")
    assert c.pending and c.has_pose(8)
    b.update()
    c.update()
    np.testing.assert_array_equal(b.estimate(), c.estimate())
    b.add_factor(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, 0.1), [pose_key(3)],
                                    lambda this, v, j: np.zeros(3)))
    with pytest.raises(InputError, match="cannot be serialised"):
        b.save(tmp_path / "t.json")
    doc = json.loads((tmp_path / "s.json").read_text())
    doc["version"] = 99
    (tmp_path / "v.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="version 99"):
        Backend.load(tmp_path / "v.json")
    doc["version"] = SAVE_FORMAT_VERSION
    doc["estimate"]["poses_xyt"][3][0] += 1e-3
    (tmp_path / "e.json").write_text(json.dumps(doc))
    with pytest.raises(FgslamError, match="did not reproduce"):
        Backend.load(tmp_path / "e.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="bad.json"):
        Backend.load(tmp_path / "bad.json")


def edge_signature(e):
    return (e.kind, e.i, e.j, e.scaled, e.scale_segment, None if e.robust is None else (e.robust.kernel, e.robust.k))


def test_g2o_round_trip_keeps_kinds_and_every_factor_type(tmp_path):
    b = run(scripted_session(n=16, seed=4))
    b.add_between(3, 9, se2.between(b.pose(3), b.pose(9)), SIG)  # a plain between-factor (not a loop)
    b.update()
    path = write_backend_g2o(tmp_path / "all.g2o", b)
    text = path.read_text()
    for tag in ("#FGSLAM KIND between", "#FGSLAM SCALED", "#FGSLAM SCALE 1.0 0.05", "#FGSLAM POSITION",
                "#FGSLAM VELOCITY", "#FGSLAM RAIL", "#FGSLAM ROBUST cauchy 1.345", "#FGSLAM ROBUST huber"):
        assert tag in text, tag
    c = read_backend_g2o(path)
    assert any(e.native for e in b.edges)  # a native BetweenFactorPose2 comes back as a plain record, same kind
    assert [edge_signature(e) for e in c.edges] == [edge_signature(e) for e in b.edges]
    for e, f in zip(b.edges, c.edges):
        for name in ("measured_xyt", "covariance", "translation_xy", "translation_cov"):
            if getattr(e, name) is None:
                assert getattr(f, name) is None
            else:
                np.testing.assert_allclose(getattr(f, name), getattr(e, name), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(c.estimate(), b.estimate(), atol=1e-12, rtol=0)  # vertices hold the estimate
    assert c.scale_prior == b.scale_prior and c.scale_segments == b.scale_segments
    # the same objective: the rebuilt graph at b's values (poses and scale, through the escape hatch)
    assert c.graph.error(b.values) == pytest.approx(b.error(), rel=1e-9)
    # the PoseGraph reader still reads the file and says what it leaves out
    with pytest.warns(UserWarning, match="cannot hold"):
        graph = read_g2o_file(path)
    assert graph.n_edges == sum(1 for e in b.edges if e.measured_xyt is not None and e.j >= 0)


def test_g2o_writer_warns_for_factors_it_cannot_hold(tmp_path):
    b, _, _ = square()
    fid = b.add_factor(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, 0.1), [pose_key(3)],
                                          lambda this, v, j: np.zeros(3)))
    with pytest.warns(UserWarning, match=f"factors {fid} \\(CustomFactor\\)"):
        write_backend_g2o(tmp_path / "g.g2o", b)


def test_plain_g2o_files_still_infer_odometry_and_loops(tmp_path):
    path = tmp_path / "plain.g2o"
    path.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 2 2 0 0\n"
                    "EDGE_SE2 0 1 1 0 0 100 0 0 100 0 400\nEDGE_SE2 1 2 1 0 0 100 0 0 100 0 400\n"
                    "EDGE_SE2 0 2 2 0 0 100 0 0 100 0 400\nFIX 0\n")
    b = read_backend_g2o(path)
    assert [e.kind for e in b.edges] == [EdgeKind.ODOMETRY, EdgeKind.ODOMETRY, EdgeKind.LOOP, EdgeKind.PRIOR]
    b.update()
    np.testing.assert_allclose(b.estimate(), [[0, 0, 0], [1, 0, 0], [2, 0, 0]], atol=1e-9)
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\n#FGSLAM KIND loop\nVERTEX_SE2 1 1 0 0\n")
    with pytest.raises(InputError, match="KIND is not followed by an EDGE_SE2") as info:
        read_backend_g2o(bad)
    assert info.value.line == 2
    bad.write_text("VERTEX_SE2 0 0 0 0\n#FGSLAM POSITION 3 0 0 1 0 1\n")
    with pytest.raises(InputError, match="vertex 3"):
        read_backend_g2o(bad)


# ------------------------------------------------------------------ 4. reads, threads, convergence
def test_reads_never_change_state():
    steps = scripted_session(n=16, seed=5)
    quiet = run(steps)
    b = Backend()
    for s in steps:
        s(b)
        n = b.n_updates
        b.pose(int(b.indices[-1]))
        b.estimate()
        b.marginal_covariance(int(b.indices[-1]), frame="world")
        b.joint_covariance(b.indices[:2])
        b.error()
        b.odometry_scale()
        assert b.n_updates == n
    np.testing.assert_array_equal(b.estimate(), quiet.estimate())
    # reads with staged changes answer from the last update and flush nothing
    last = int(b.indices[-1])
    before = b.estimate()
    b.add_pose(last + 1, [50.0, 50.0, 0.0])
    b.add_odometry(last, last + 1, [1.0, 0.0, 0.0], SIG)
    np.testing.assert_array_equal(b.pose(last + 1), [50.0, 50.0, 0.0])
    np.testing.assert_array_equal(b.estimate()[:-1], before)
    with pytest.raises(InputError, match="staged"):
        b.marginal_covariance(last + 1)
    assert b.pending and b.n_updates == quiet.n_updates


def long_session(b: Backend, n: int, seed: int, read) -> Backend:
    """Odometry, rail priors, velocity factors and Cauchy closures, one update per pose; ``read(b)`` after each
    update (simulated, seed given). Initial guesses come from dead reckoning, not from reads."""
    truth, odo = walk(n, seed)
    dead = np.zeros((n, 3))
    for k in range(1, n):
        dead[k] = se2.compose(dead[k - 1], odo[k - 1])
    rng = np.random.default_rng(seed)
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], np.eye(3) * 1e-6)
    b.update()
    for k in range(1, n):
        b.add_pose(k, dead[k])
        b.add_odometry(k - 1, k, odo[k - 1], SIG)
        if k % 10 == 0:
            b.add_rail_prior(k, Rail(truth[k, :2], float(truth[k, 2]), 0.5, 0.1))
        if k % 4 == 0:
            b.add_velocity(k - 1, k, se2.between(truth[k - 1], truth[k])[:2], np.eye(2) * 0.05**2, 1.0)
        if k >= 30 and k % 25 == 0:
            b.add_loop_closure(k - 30, k, se2.between(truth[k - 30], truth[k]) + rng.normal(scale=0.02, size=3), SIG)
        b.update()
        read(b)
    return b


def test_reads_at_any_time_leave_the_run_bit_identical():
    """iSAM2 solves its delta lazily; the backend solves it after every update, so reading or not reading between
    updates cannot change later results."""
    quiet = long_session(Backend(), 150, 9, lambda b: None)
    rng = np.random.default_rng(0)

    def noisy_reader(b: Backend):
        if rng.random() < 0.3:
            b.pose(int(rng.integers(b.n_poses)))
        if rng.random() < 0.1:
            b.marginal_covariance(int(b.indices[-1]))
        if rng.random() < 0.1:
            b.estimate()

    loud = long_session(Backend(), 150, 9, noisy_reader)
    np.testing.assert_array_equal(loud.estimate(), quiet.estimate())


def test_recovery_after_a_failed_update_is_exact_on_a_long_session(tmp_path):
    b = long_session(Backend(), 150, 10, lambda b: b.pose(int(b.indices[-1])))
    before, cov = b.estimate(), b.marginal_covariance(77)
    b.add_pose(150, [0.0, 0.0, 0.0])
    b.add_rail_prior(150, Rail(np.zeros(2), 0.0, 0.05, 0.01))
    with pytest.raises(UpdateError, match="pose 150 is not fully constrained"):
        b.update()
    np.testing.assert_array_equal(b.estimate(), before)
    np.testing.assert_array_equal(b.marginal_covariance(77), cov)
    c = Backend.load(b.save(tmp_path / "s.json"))
    for x in (b, c):
        x.add_pose(150, se2.compose(x.pose(149), [1.0, 0.0, 0.0]))
        x.add_odometry(149, 150, [1.0, 0.0, 0.0], SIG)
        x.update()
    np.testing.assert_array_equal(c.estimate(), b.estimate())


def test_a_reader_thread_beside_the_writer():
    steps = scripted_session(n=40, seed=6)
    reference = run(steps)
    b = Backend()
    stop = threading.Event()
    seen, problems = [], []

    def reader():
        while not stop.is_set():
            try:
                est = b.estimate()
                if len(est):
                    k = int(b.indices[0])
                    b.pose(k)
                    if b.n_updates:
                        b.marginal_covariance(k)
                seen.append(len(est))
            except Exception as exc:  # noqa: BLE001 - the test records any failure of a read
                problems.append(repr(exc))

    t = threading.Thread(target=reader)
    t.start()
    run(steps, b)
    stop.set()
    t.join()
    assert not problems and len(seen) > 0
    assert seen == sorted(seen)  # poses only ever appear; a reader never sees a half-done call
    np.testing.assert_array_equal(b.estimate(), reference.estimate())


def robust_scene(seed: int = 11, n: int = 60, config: BackendConfig | None = None) -> Backend:
    """Odometry fed pose by pose, then three good Cauchy closures and one outlier in a single update (simulated)."""
    truth, odo = walk(n, seed)
    rng = np.random.default_rng(seed)
    b = Backend(config)
    b.add_pose(0, truth[0])
    b.add_prior(0, truth[0], np.eye(3) * 1e-6)
    for k in range(1, n):
        b.add_pose(k, se2.compose(b.pose(k - 1), odo[k - 1]))
        b.add_odometry(k - 1, k, odo[k - 1], SIG)
        b.update()
    for a, c in ((0, n - 1), (10, n - 10), (5, n - 20)):
        b.add_loop_closure(a, c, se2.between(truth[a], truth[c]) + rng.normal(scale=0.02, size=3), SIG)
    b.add_loop_closure(20, n - 15, se2.compose(se2.between(truth[20], truth[n - 15]), [4.0, -3.0, 0.5]), SIG)
    b.update()
    return b


@pytest.mark.parametrize("seed", [11, 12, 13])
@pytest.mark.parametrize("threshold", [0.01, 1e-4])
def test_converge_after_robust_closures_approaches_the_batch_optimum(threshold, seed):
    """Bounds chosen after seeing seeds 11-13 and confirmed on held-out seeds 14-16 (benchmarks/results/backend.md).
    At the default threshold 0.01 only "it goes down and settles" is claimed: held-out seed 16 settles 0.38 above
    the optimum (a "within 5 % of the gap" bound that held on 11-13 failed there)."""
    b = robust_scene(seed=seed, config=BackendConfig(relinearize_threshold=threshold))
    batch = b.optimize_batch(relative_tolerance=1e-12, max_iterations=200)
    gap_before = b.error() - batch.error
    assert gap_before > 1.0  # one iSAM2 step after the closures is far from the robust optimum
    res = b.converge(max_iterations=100, tolerance=1e-10)
    # not monotone in general (iSAM2 is Gauss-Newton with partial relinearisation: seed 13 goes up by 1e-3 once)
    assert res.converged and res.iterations >= 3 and res.errors[-1] < res.errors[0]
    assert abs(res.errors[-1] - res.errors[-2]) <= 1e-10 * res.errors[-2]
    assert len(res.errors) == res.iterations + 1 and res.errors[-1] == pytest.approx(b.error(), rel=1e-12)
    assert b.error() - batch.error < gap_before
    if threshold <= 1e-4:  # iSAM2 stops relinearising below the threshold: a small one reaches the optimum
        assert b.error() == pytest.approx(batch.error, rel=1e-5)
        assert np.abs(b.estimate() - batch.poses_xyt).max() < 1e-3
    with pytest.raises(InputError):
        b.converge(max_iterations=0)


# ------------------------------------------------------------------ 5. covariance frames
def test_between_covariance_is_in_the_tangent_at_the_measurement():
    """x_0 fixed at the origin; z turns by 90 deg; Σ long along its own x: the marginal of x_1 is Σ in x_1's body
    frame, i.e. long along world y (the heading of x_1), not along x_0's x axis."""
    sig = np.diag([0.2, 0.01, 0.005]) ** 2
    z = np.array([1.0, 2.0, np.pi / 2])
    b = Backend()
    b.add_pose(0, [0.0, 0.0, 0.0])
    b.add_pose(1, z)
    b.add_prior(0, [0.0, 0.0, 0.0], np.eye(3) * 1e-14)
    b.add_between(0, 1, z, sig)
    b.update()
    np.testing.assert_allclose(b.marginal_covariance(1), sig, rtol=1e-6, atol=1e-12)
    world = b.marginal_covariance(1, frame="world")
    hand = np.diag([0.01**2, 0.2**2, 0.005**2])  # R(90°) swaps x and y variances
    np.testing.assert_allclose(world, hand, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(b.joint_covariance([1], frame=CovarianceFrame.WORLD), hand, rtol=1e-6, atol=1e-12)
    # the factor's error at x_1 = z Exp(δ) is ½ δᵀ Σ⁻¹ δ exactly (what "tangent at the measurement" means)
    delta = np.array([0.1, 0.02, 0.003])
    x1 = se2.compose(z, se2.exp(delta))
    expected = 0.5 * delta @ np.linalg.solve(sig, delta) + 0.5 * 0.0  # the prior at the origin costs nothing
    assert b.error(np.array([[0.0, 0.0, 0.0], x1])) == pytest.approx(expected, rel=1e-9)


def test_world_frame_marginal_is_the_rotated_body_marginal():
    b, _, _ = square(n=12, seed=8)
    for k in (3, 7, 11):
        th = b.pose(k)[2]
        c, s = np.cos(th), np.sin(th)
        J = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        np.testing.assert_allclose(b.marginal_covariance(k, "world"), J @ b.marginal_covariance(k) @ J.T,
                                   rtol=1e-12, atol=1e-18)
    with pytest.raises(InputError, match="frame must be one of"):
        b.marginal_covariance(3, frame="map")


# ------------------------------------------------------------------ 6. public surface and bad arguments
def test_import_fgslam_is_light_and_gives_the_public_surface():
    code = ("import sys, fgslam; heavy = [m for m in ('gtsam', 'matplotlib', 'frontends', 'numpy') if m in sys.modules];"
            "print(heavy); fgslam.Backend; print(sorted(m for m in ('gtsam', 'matplotlib', 'frontends') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONPATH": str(REPO), "PATH": ""}).stdout.split("\n")
    assert out[0] == "[]"  # nothing heavy at import
    assert out[1] == "['gtsam']"  # the backend pulls in GTSAM, never matplotlib or the front-ends
    for name in ("Backend", "BackendConfig", "Robust", "RobustKernel", "EdgeKind", "Edge", "UpdateError",
                 "CovarianceFrame", "Rail", "Trajectory", "InputError", "FgslamError", "ate", "rpe",
                 "read_tum_trajectory_file", "write_tum_trajectory_file", "read_g2o_file", "write_g2o_file",
                 "read_backend_g2o", "write_backend_g2o", "rail_prior_factor", "position_prior_factor",
                 "velocity_translation_factor", "scaled_odometry_factor", "PoseGraph"):
        assert name in fgslam.__all__ and getattr(fgslam, name) is not None, name
    assert fgslam.Backend is Backend
    with pytest.raises(AttributeError):
        fgslam.not_a_thing  # noqa: B018
    assert (REPO / "fgslam" / "py.typed").is_file()
    assert "py.typed" in (REPO / "pyproject.toml").read_text()


def fresh():
    b = Backend()
    b.add_pose(0, [0.0, 0.0, 0.0])
    b.add_pose(1, [1.0, 0.0, 0.0])
    return b


BAD_CALLS = [
    ("add_pose short", lambda b: b.add_pose(4, [0, 0]), "initial guess of pose 4 must be 3 numbers"),
    ("add_pose text", lambda b: b.add_pose(4, "abc"), "must be 3 numbers"),
    ("add_pose huge", lambda b: b.add_pose(2**60, [0, 0, 0]), "too large"),
    ("add_pose negative", lambda b: b.add_pose(-3, [0, 0, 0]), "non-negative"),
    ("add_pose float index", lambda b: b.add_pose(2.0, [0, 0, 0]), "non-negative integer"),
    ("add_pose inf", lambda b: b.add_pose(4, [0, np.inf, 0]), "NaN or inf"),
    ("robust name", lambda b: b.add_between(0, 1, [1, 0, 0], SIG, robust="tukey"), "unknown robust kernel"),
    ("robust type", lambda b: b.add_between(0, 1, [1, 0, 0], SIG, robust=3), "robust must be"),
    ("kind", lambda b: b.add_between(0, 1, [1, 0, 0], SIG, kind="wormhole"), "kind must be one of"),
    ("kind rail", lambda b: b.add_between(0, 1, [1, 0, 0], SIG, kind=EdgeKind.RAIL), "cannot record"),
    ("nan cov", lambda b: b.add_between(0, 1, [1, 0, 0], np.diag([1, np.nan, 1])), "not finite"),
    ("non-psd cov", lambda b: b.add_between(0, 1, [1, 0, 0], np.diag([1, -1, 1])), "not positive definite"),
    ("cov shape", lambda b: b.add_prior(0, [0, 0, 0], np.eye(2)), "3x3"),
    ("between unknown", lambda b: b.add_between(0, 7, [1, 0, 0], SIG), "pose 7 does not exist"),
    ("prior unknown", lambda b: b.add_prior(9, [0, 0, 0], SIG), "pose 9 does not exist"),
    ("prior short", lambda b: b.add_prior(0, [0, 0], SIG), "prior pose of pose 0 must be 3 numbers"),
    ("gps short", lambda b: b.add_position_prior(0, [1.0], np.eye(2)), "must be 2 numbers"),
    ("velocity dt", lambda b: b.add_velocity(0, 1, [1, 0], np.eye(2), dt=0), "dt must be"),
    ("velocity text dt", lambda b: b.add_velocity(0, 1, [1, 0], np.eye(2), dt="1"), "dt must be"),
    ("scale", lambda b: b.add_odometry_scale(initial=-1), "positive finite"),
    ("scaled first", lambda b: b.add_scaled_odometry(0, 1, [1, 0, 0], SIG), "add_odometry_scale first"),
    ("rail type", lambda b: b.add_rail_prior(0, "rail"), "must be a fgslam.types.Rail"),
    ("factor type", lambda b: b.add_factor("prior"), "gtsam.NonlinearFactor"),
    ("remove id", lambda b: b.remove_factors([-1]), "factor id"),
    ("remove unknown", lambda b: b.remove_factors([55]), "factor 55 does not exist"),
    ("joint repeated", lambda b: b.joint_covariance([0, 0]), "staged|repeated"),
    ("joint not a list", lambda b: b.joint_covariance(3), "sequence"),
    ("error shape", lambda b: b.error(np.zeros((5, 3))), "expected \\(2, 3\\)"),
    ("batch tolerance", lambda b: b.optimize_batch(relative_tolerance=-1.0), "relative_tolerance"),
    ("converge tolerance", lambda b: b.converge(tolerance="tiny"), "tolerance"),
    ("save to a directory", lambda b: b.save(REPO), "cannot write the session"),
    ("load missing", lambda b: Backend.load(REPO / "no_such_session.json"), "file not found"),
    ("pose text", lambda b: b.pose("first"), "non-negative integer"),
    ("config", lambda b: BackendConfig(relinearize_skip=0), "relinearize_skip"),
    ("config type", lambda b: BackendConfig(extra_updates="2"), "extra_updates"),
    ("backend config", lambda b: Backend(config={"relinearize_skip": 1}), "BackendConfig"),
]


@pytest.mark.parametrize("name, call, match", BAD_CALLS, ids=[c[0] for c in BAD_CALLS])
def test_every_bad_argument_is_a_one_line_input_error(name, call, match):
    b = fresh()
    with pytest.raises(InputError, match=match) as info:
        call(b)
    assert "\n" not in str(info.value)
    assert b.n_poses == 2 and b.n_factors == 0  # a refused call leaves nothing behind


def test_robust_strings_and_enums_are_accepted():
    b = fresh()
    b.add_prior(0, [0, 0, 0], SIG)
    ids = [b.add_between(0, 1, [1, 0, 0], SIG, robust=r) for r in ("cauchy", RobustKernel.HUBER, Robust("huber", 2.0),
                                                                   "none")]
    kernels = [b.edges[1 + n].robust.kernel for n in range(4)]
    assert kernels == [RobustKernel.CAUCHY, RobustKernel.HUBER, RobustKernel.HUBER, RobustKernel.NONE]
    assert len(set(ids)) == 4
    b.update()


@settings(max_examples=60, deadline=None)
@given(value=st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5),
    st.text(max_size=4),
    st.none(),
    st.integers(),
    st.lists(st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3), min_size=1, max_size=4),
))
def test_any_garbage_argument_is_an_input_error_or_accepted(value):
    """Whatever is passed as a pose, measurement or covariance: accepted or a one-line InputError, never another
    exception, and a refused call changes nothing."""
    for call in (lambda b: b.add_pose(5, value), lambda b: b.add_between(0, 1, value, SIG),
                 lambda b: b.add_between(0, 1, [1, 0, 0], value), lambda b: b.add_prior(0, value, SIG),
                 lambda b: b.add_position_prior(1, value, np.eye(2)), lambda b: b.marginal_covariance(value)):
        b = fresh()
        try:
            call(b)
        except InputError as exc:
            assert "\n" not in str(exc)
            assert b.n_poses == 2 and b.n_factors == 0


def test_staged_update_failure_then_catching_up(tmp_path):
    """After a refused update a client can re-add the pose with a proper factor; the result equals a run that never
    failed (exactly), and a save/load after the failure replays only the committed history."""
    b, _, odo = square()
    ref, _, _ = square()
    b.add_pose(8, [0.0, 0.0, 0.0])
    b.add_velocity(7, 8, [1.0, 0.0], np.eye(2) * 0.01, dt=1.0)  # heading free: indeterminate
    with pytest.raises(UpdateError, match="not fully constrained"):
        b.update()
    path = b.save(tmp_path / "after_failure.json")
    c = Backend.load(path)
    for x in (b, c, ref):
        reference_continuation(x, 8, odo)
    np.testing.assert_array_equal(b.estimate(), ref.estimate())
    np.testing.assert_array_equal(c.estimate(), ref.estimate())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_backend_g2o(tmp_path / "b.g2o", b)
