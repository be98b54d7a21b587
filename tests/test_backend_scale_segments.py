"""Piecewise odometry scale in the backend: one scale variable per segment of the run, tied by a random walk
(simulated chains, seeds given): the maths (each segment recovers its own scale; the walk factor's error), the API
(segments in order, refusals, remove rules), save/load (and version-1 sessions), the g2o round trip keeping each
scaled edge's segment, and the tunnel driver's graph.g2o multiplying each scaled edge once, by its own segment."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fgslam import se2
from fgslam.backend import Backend, BackendConfig, EdgeKind, SAVE_FORMAT_VERSION
from fgslam.errors import InputError
from fgslam.io.g2o import read_backend_g2o, read_g2o_file, write_backend_g2o

SIG = np.diag([0.01, 0.01, 0.005]) ** 2


def straight_chain(seed: int, true_scales, steps_per_segment: int, segments: bool, walk_sigma: float = 0.02,
                   config: BackendConfig | None = None):
    """A straight run of 1 m steps whose encoder reads ``1 / c_true`` of each step (so the true scale of segment
    ``s`` is ``true_scales[s]``), with a position fix every 3 steps (σ 0.05 m) making the scale observable.
    ``segments``: one scale per segment, else one scale for the whole run (the one-segment case)."""
    rng = np.random.default_rng(seed)
    n = steps_per_segment * len(true_scales) + 1
    b = Backend(config)
    b.add_pose(0, [0.0, 0.0, 0.0])
    b.add_prior(0, [0.0, 0.0, 0.0], np.eye(3) * 1e-8)
    b.add_odometry_scale(1.0, 0.05)
    seg_of_step = np.repeat(np.arange(len(true_scales)), steps_per_segment)
    for k in range(1, n):
        s = int(seg_of_step[k - 1])
        if segments and s == b.n_scale_segments:
            b.add_odometry_scale(sigma=walk_sigma, segment=s)
        meas = np.array([1.0 / true_scales[s], 0.0, 0.0]) + rng.normal(0, [0.002, 0.002, 0.001])
        b.add_pose(k, se2.compose(b.pose(k - 1), meas))
        b.add_scaled_odometry(k - 1, k, meas, SIG, segment=s if segments else 0)
        if k % 3 == 0:
            b.add_position_prior(k, [float(k) + rng.normal(0, 0.05), rng.normal(0, 0.05)], np.eye(2) * 0.05**2)
        b.update()
    return b


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_each_segment_recovers_its_own_scale_where_one_scale_averages(seed):
    truth = [1.03, 0.97, 1.01]
    seg = straight_chain(seed, truth, 30, segments=True)
    one = straight_chain(seed, truth, 30, segments=False)
    assert seg.n_scale_segments == 3 and one.n_scale_segments == 1
    est = seg.odometry_scales()
    # 30 steps with 10 fixes of 5 cm per segment: the scale is known to ~0.3 %; measured errors < 0.004
    np.testing.assert_allclose(est, truth, atol=0.008)
    # one scale: the distance-weighted compromise, off by ~3 % on the first two segments
    assert abs(one.odometry_scale() - np.mean(truth)) < 0.008
    assert np.abs(one.odometry_scale() - np.array(truth)).max() > 0.02
    # the along-track positions follow the truth better with segments
    x_true = np.arange(seg.n_poses, dtype=float)
    assert np.abs(seg.estimate()[:, 0] - x_true).max() < np.abs(one.estimate()[:, 0] - x_true).max()
    assert seg.odometry_scale() == est[-1]  # the default segment is the newest


def test_random_walk_factor_error_and_its_pull():
    b = Backend()
    b.add_pose(0, [0.0, 0.0, 0.0])
    b.add_prior(0, [0.0, 0.0, 0.0], np.eye(3) * 1e-8)
    b.add_odometry_scale(1.0, 1e-6)  # segment 0 pinned at 1.0
    b.add_odometry_scale(1.2, 0.1, segment=1)  # staged at its initial guess 1.2
    b.add_pose(1, [1.0, 0.0, 0.0])
    b.add_scaled_odometry(0, 1, [1.0, 0.0, 0.0], SIG, segment=1)
    assert b.odometry_scale(1) == 1.2 and b.odometry_scale(0) == 1.0  # staged: initial guesses
    # GTSAM error at the initial guesses: the walk's ½((1.2 − 1.0)/0.1)² plus the odometry's ½(0.2/0.01)²
    assert b.error(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])) == pytest.approx(0.5 * 4 + 0.5 * 400, rel=1e-9)
    b.update()
    b.converge()
    # the pose is free along x: nothing but the walk pulls c1, so it returns to c0
    assert b.odometry_scale(1) == pytest.approx(1.0, abs=1e-6)
    assert b.odometry_scale() == b.odometry_scale(1)


def test_segment_api_refusals_and_remove_rules():
    b = Backend()
    b.add_pose(0, [0.0, 0.0, 0.0])
    b.add_pose(1, [1.0, 0.0, 0.0])
    with pytest.raises(InputError, match="add segment 0 first"):
        b.add_odometry_scale(segment=1)
    first = b.add_odometry_scale()
    with pytest.raises(InputError, match="segment 0 already exists"):
        b.add_odometry_scale()
    with pytest.raises(InputError, match="segment 2 does not exist"):
        b.add_scaled_odometry(0, 1, [1, 0, 0], SIG, segment=2)
    with pytest.raises(InputError, match="non-negative integer"):
        b.add_scaled_odometry(0, 1, [1, 0, 0], SIG, segment=-1)
    with pytest.raises(InputError, match="sigma \\(segment 1\\) must be a positive"):
        b.add_odometry_scale(sigma=0.0, segment=1)
    walk = b.add_odometry_scale(sigma=0.01, segment=1)
    assert b.odometry_scale(1) == 1.0  # default initial guess: the previous segment's estimate
    with pytest.raises(InputError, match="segment 3 does not exist"):
        b.odometry_scale(3)
    b.add_prior(0, [0.0, 0.0, 0.0], SIG)
    odo = b.add_scaled_odometry(0, 1, [1, 0, 0], SIG, segment=1)
    b.update()
    for fid, what in ((first, "odometry-scale prior"), (walk, "random walk 0->1")):
        with pytest.raises(InputError, match=what):
            b.remove_factors([fid])
    assert [e.scale_segment for e in b.edges if e.scaled] == [1]
    b.remove_factors([odo])  # scaled odometry itself may be taken back
    assert not any(e.scaled for e in b.edges)
    assert b.n_scale_segments == 2 and b.scale_segments == ((1.0, 0.05), (1.0, 0.01))


def test_a_failed_update_forgets_the_staged_segment():
    b = straight_chain(3, [1.0, 1.02], 4, segments=True)
    n_seg, before = b.n_scale_segments, b.odometry_scales()
    last = int(b.indices[-1])
    b.add_odometry_scale(sigma=0.01, segment=n_seg)
    b.add_pose(last + 1, [50.0, 0.0, 0.0])  # no factor: refused before iSAM2
    with pytest.raises(Exception, match="no factor"):
        b.update()
    assert b.n_scale_segments == n_seg
    np.testing.assert_array_equal(b.odometry_scales(), before)
    b.add_odometry_scale(sigma=0.01, segment=n_seg)  # the segment can be added again


def test_save_load_continue_with_segments_and_a_version_1_session(tmp_path):
    truth = [1.02, 0.99]
    part = straight_chain(4, truth, 5, segments=True)
    path = part.save(tmp_path / "s.json")
    doc = json.loads(path.read_text())
    assert doc["version"] == SAVE_FORMAT_VERSION and len(doc["estimate"]["scales"]) == 2
    back = Backend.load(path)
    np.testing.assert_array_equal(back.odometry_scales(), part.odometry_scales())
    assert [e.scale_segment for e in back.edges if e.scaled] == [e.scale_segment for e in part.edges if e.scaled]
    assert back.scale_segments == part.scale_segments
    # a version-1 file (one scale, written before segments existed) still loads
    one = straight_chain(5, [1.02], 6, segments=False)
    doc = json.loads(one.save(tmp_path / "one.json").read_text())
    doc["version"] = 1
    doc["staged"]["scale"] = bool(doc["staged"].pop("scales"))
    doc["estimate"]["scale"] = doc["estimate"].pop("scales")[0]
    doc["steps"] = [[a, ["scale" if r == "c0" else r for r in refs], rm, it, "scale" if p == "c0" else p]
                    for a, refs, rm, it, p in doc["steps"]]
    for f in doc["factors"]:
        f["spec"].pop("segment", None)
    (tmp_path / "v1.json").write_text(json.dumps(doc))
    v1 = Backend.load(tmp_path / "v1.json")
    assert v1.odometry_scale() == one.odometry_scale()
    np.testing.assert_array_equal(v1.estimate(), one.estimate())


def test_g2o_round_trip_keeps_the_segment_of_every_scaled_edge(tmp_path):
    b = straight_chain(6, [1.03, 0.97, 1.0], 6, segments=True)
    path = write_backend_g2o(tmp_path / "seg.g2o", b)
    text = path.read_text()
    assert "\n#FGSLAM SCALE 1.0 0.05\n" in text and text.count("\n#FGSLAM SCALE ") == 3
    c = read_backend_g2o(path)
    assert c.scale_segments == b.scale_segments
    assert [(e.i, e.j, e.scale_segment) for e in c.edges if e.scaled] == [
        (e.i, e.j, e.scale_segment) for e in b.edges if e.scaled]
    # the objective is the same: the rebuilt graph at b's values (poses and every scale)
    assert c.graph.error(b.values) == pytest.approx(b.error(), rel=1e-9)
    # the plain EDGE_SE2 line of each scaled edge holds its raw translation times its own segment's scale, once
    scales = b.odometry_scales()
    with pytest.warns(UserWarning, match="cannot hold"):
        graph = read_g2o_file(path)
    scaled = [e for e in b.edges if e.scaled]
    for e, z in zip(scaled, graph.measured_xyt[: len(scaled)]):
        np.testing.assert_allclose(z[:2], e.measured_xyt[:2] * scales[e.scale_segment], rtol=1e-12)
    # bad segment values are one-line errors naming the line
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\n#FGSLAM SCALE 1.0 0.05\n#FGSLAM SCALED 1 0 0 x\n"
                   "EDGE_SE2 0 1 1 0 0 100 0 0 100 0 400\n")
    with pytest.raises(InputError, match="scale segment, a non-negative integer") as info:
        read_backend_g2o(bad)
    assert info.value.line == 4
    bad.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\n#FGSLAM SCALE 1.0 0.05 2\n")
    with pytest.raises(InputError, match="add segment 0 first"):
        read_backend_g2o(bad)


def test_tunnel_driver_graph_multiplies_each_scaled_edge_once_by_its_segment(tmp_path):
    from dataclasses import replace

    from fgslam.drivers.tunnel import write_radar_outputs
    from fgslam.slam.tunnel import TunnelSlamConfig, replay_log
    from frontends.sim.tunnel import default_config, simulate_tunnel

    log = simulate_tunnel(default_config(seed=0, length=4.0)).log  # simulated, seed 0
    cfg = TunnelSlamConfig()
    cfg = replace(cfg, odometry=replace(cfg.odometry, scale_segment_m=1.0))
    res = replay_log(log, cfg)
    b = res.backend
    assert b.n_scale_segments >= 3
    write_radar_outputs(tmp_path / "out", log, res, cfg)
    graph = read_g2o_file(tmp_path / "out" / "graph.g2o")
    odo = [e for e in b.edges if e.kind is EdgeKind.ODOMETRY]
    assert odo and all(e.scaled for e in odo)
    scales = b.odometry_scales()
    rows = {(int(i), int(j)): z for (i, j), z in zip(graph.edges_ij, graph.measured_xyt)}
    for e in odo:
        np.testing.assert_allclose(rows[(e.i, e.j)][:2], e.measured_xyt[:2] * scales[e.scale_segment], rtol=1e-12)


def test_translation_relinearisation_threshold_keeps_the_solution():
    """A 5 cm translation threshold (scales never relinearised: their factors are linear in them) gives the same
    scales and poses as the 1 cm default to well within their uncertainty (simulated chain, seed 7)."""
    truth = [1.03, 0.97, 1.01]
    ref = straight_chain(7, truth, 30, segments=True)
    loose = straight_chain(7, truth, 30, segments=True, config=BackendConfig(relinearize_threshold_xy=0.05))
    loose.converge()
    ref.converge()
    np.testing.assert_allclose(loose.odometry_scales(), ref.odometry_scales(), atol=1e-4)
    np.testing.assert_allclose(loose.estimate(), ref.estimate(), atol=2e-3)
    with pytest.raises(InputError, match="relinearize_threshold_xy"):
        BackendConfig(relinearize_threshold_xy=0.0)
    with pytest.raises(InputError, match="relinearize_threshold_xy"):
        BackendConfig(relinearize_threshold_xy="5 cm")


def test_wildfire_threshold_keeps_estimate_complete():
    """With a 1 cm wildfire threshold iSAM2 may leave old poses' deltas stale, but ``estimate()`` back-substitutes
    the whole tree: without converge(), the same poses as the default threshold to well within the noise
    (simulated chain, seed 3), and bad values are one-line InputErrors."""
    truth = [1.03, 0.97, 1.01]
    ref = straight_chain(3, truth, 30, segments=True)
    lazy = straight_chain(3, truth, 30, segments=True,
                          config=BackendConfig(relinearize_threshold_xy=0.25, wildfire_threshold=0.01))
    np.testing.assert_allclose(lazy.estimate(), ref.estimate(), atol=5e-3)
    np.testing.assert_allclose(lazy.odometry_scales(), ref.odometry_scales(), atol=2e-4)
    for bad in (-0.1, float("nan"), "1 cm", True):
        with pytest.raises(InputError, match="wildfire_threshold"):
            BackendConfig(wildfire_threshold=bad)
