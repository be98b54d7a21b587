"""g2o / TORO pose-graph I/O: round trips, chained initial guess, bad input, and the PoseGraph <-> Backend bridge."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgslam import se2
from fgslam.errors import InputError
from fgslam.io.g2o import read_backend_g2o, read_g2o_file, write_backend_g2o, write_g2o_file
from fgslam.io.toro import read_toro_file
from fgslam.posegraph import (
    PoseGraph,
    backend_from_pose_graph,
    chi2,
    OptimizeConfig,
    OptimizeMode,
    optimize_pose_graph,
    pose_graph_from_backend,
)
from fgslam.types import Rail, Robust, RobustKernel

EDGE = "EDGE_SE2 0 1 1 0 0 100 0 0 100 0 400"


def fmt(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def small_graph(seed: int = 0) -> PoseGraph:
    rng = np.random.default_rng(seed)
    n = 8
    poses = np.cumsum(rng.normal(size=(n, 3)) * [1, 1, 0.3], axis=0)
    poses[:, 2] = se2.wrap(poses[:, 2])
    edges = [(k, k + 1) for k in range(n - 1)] + [(0, 5), (7, 2)]
    ij = np.array(edges)
    meas = se2.between(poses[ij[:, 0]], poses[ij[:, 1]]) + rng.normal(scale=0.05, size=(len(ij), 3))
    a = rng.normal(size=(len(ij), 3, 3))
    info = np.einsum("mij,mkj->mik", a, a) + 3 * np.eye(3)
    return PoseGraph(
        vertex_ids=np.arange(n),
        poses_xyt=poses,
        edges_ij=ij,
        measured_xyt=meas,
        information=info,
        robust=(None,) * (n - 1) + (Robust(RobustKernel.CAUCHY, 1.5), Robust(RobustKernel.HUBER, 0.7)),
        prior_ids=np.array([0]),
        prior_xyt=poses[:1],
        prior_information=np.eye(3)[None] * 1e4,
        rail_ids=np.array([3, 4]),
        rails=(Rail(np.array([0.5, 1.0]), 0.2, 0.03, 0.004), Rail(np.array([0.0, 0.0]), -1.0, 0.1, 0.01)),
    )


def assert_same_graph(a: PoseGraph, b: PoseGraph) -> None:
    for name in ("vertex_ids", "poses_xyt", "edges_ij", "measured_xyt", "information", "prior_ids", "prior_xyt",
                 "prior_information", "rail_ids"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.robust == b.robust
    assert [r.to_mapping() for r in a.rails] == [r.to_mapping() for r in b.rails]


def test_g2o_round_trip_keeps_priors_robust_kernels_and_rails(tmp_path):
    graph = small_graph()
    path = write_g2o_file(tmp_path / "g.g2o", graph)
    assert_same_graph(read_g2o_file(path), graph)
    text = path.read_text()
    assert "EDGE_PRIOR_SE2 0" in text and "#FGSLAM ROBUST cauchy 1.5" in text and "#FGSLAM RAIL 3" in text


def test_g2o_round_trip_keeps_a_polyline_rail_and_its_error(tmp_path):
    graph = small_graph()
    curved = Rail(lateral_sigma=0.03, heading_sigma=0.005, points_xy=np.array([[0.0, 0.0], [2.0, 0.3], [4.0, 1.2]]))
    graph = dataclasses.replace(graph, rails=(curved, graph.rails[1]))
    path = write_g2o_file(tmp_path / "g.g2o", graph)
    assert "#FGSLAM RAILPATH 3" in path.read_text()
    back = read_g2o_file(path)
    assert_same_graph(back, graph)
    np.testing.assert_array_equal(back.rails[0].points_xy, curved.points_xy)
    # the curved prior itself survives (not just its first segment): same residual at a pose off the first segment
    pose = np.array([3.5, 0.6, 0.3])
    np.testing.assert_array_equal(back.rails[0].residual(pose), curved.residual(pose))
    # and through the backend writer
    backend = backend_from_pose_graph(graph)
    backend.update()
    out = write_backend_g2o(tmp_path / "b.g2o", backend)
    again = read_backend_g2o(out)
    np.testing.assert_allclose(again.error(graph.poses_xyt), backend.error(graph.poses_xyt), rtol=1e-9)


@pytest.mark.parametrize("tail", ["0.03 0.005 1 2", "0.03 0.005 1 2 3", "0.03 0.005 0 0 0 0", "0.03 0.005 0 0 nan 1"])
def test_g2o_bad_railpath_is_one_line_error(tmp_path, tail):
    path = tmp_path / "bad.g2o"
    path.write_text(f"VERTEX_SE2 0 0 0 0\n#FGSLAM RAILPATH 0 {tail}\n", encoding="utf-8")
    with pytest.raises(InputError, match=r"bad\.g2o:2"):
        read_g2o_file(path)


def test_backend_round_trip_through_pose_graph(tmp_path):
    graph = small_graph(1)
    backend = backend_from_pose_graph(graph)
    back = pose_graph_from_backend(backend, graph.poses_xyt)
    np.testing.assert_allclose(back.information, graph.information, rtol=1e-9)
    np.testing.assert_array_equal(back.edges_ij, graph.edges_ij)
    assert back.robust == graph.robust and len(back.rails) == 2
    # the backend's graph error equals the plain chi2 when there is no kernel, prior or rail
    plain = PoseGraph(graph.vertex_ids, graph.poses_xyt, graph.edges_ij, graph.measured_xyt, graph.information)
    b = backend_from_pose_graph(plain, gauge_prior=False)
    assert 2 * b.error(graph.poses_xyt) == pytest.approx(chi2(plain), rel=1e-9)


def test_no_vertex_lines_chain_the_odometry(tmp_path):
    graph = small_graph(2)
    lines = [
        f"EDGE_SE2 {i} {j} {fmt(z)} {fmt(o[np.triu_indices(3)])}"
        for (i, j), z, o in zip(graph.edges_ij, graph.measured_xyt, graph.information)
    ]
    path = tmp_path / "edges_only.g2o"
    path.write_text("\n".join(lines) + "\n")
    read = read_g2o_file(path)
    expected = np.zeros((graph.n_poses, 3))
    for k in range(1, graph.n_poses):
        expected[k] = se2.compose(expected[k - 1], graph.measured_xyt[k - 1])
    np.testing.assert_allclose(read.poses_xyt, expected, atol=1e-12)


def test_toro_and_g2o_of_the_same_graph_have_the_same_optimum(tmp_path):
    graph = small_graph(3)
    plain = PoseGraph(graph.vertex_ids, graph.poses_xyt, graph.edges_ij, graph.measured_xyt, graph.information)
    # write TORO by hand: I11 I12 I22 I33 I13 I23 of the information rotated into TORO's frame
    lines = [f"VERTEX2 {k} {fmt(p)}" for k, p in zip(plain.vertex_ids, plain.poses_xyt)]
    for (i, j), z, omega in zip(plain.edges_ij, plain.measured_xyt, plain.information):
        c, s = np.cos(z[2]), np.sin(z[2])
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        o = rot @ omega @ rot.T
        vals = [o[0, 0], o[0, 1], o[1, 1], o[2, 2], o[0, 2], o[1, 2]]
        lines.append(f"EDGE2 {i} {j} {fmt([*z, *vals])}")
    (tmp_path / "g.graph").write_text("\n".join(lines) + "\n")
    toro = read_toro_file(tmp_path / "g.graph")
    np.testing.assert_allclose(toro.information, plain.information, rtol=1e-9, atol=1e-9)
    a = optimize_pose_graph(toro)
    b = optimize_pose_graph(read_g2o_file(write_g2o_file(tmp_path / "g.g2o", plain)))
    assert a.chi2 == pytest.approx(b.chi2, rel=1e-9)
    np.testing.assert_allclose(a.poses_xyt, b.poses_xyt, atol=1e-8)


BAD_G2O = [
    ("", 0, "no vertices and no edges"),
    ("# only a comment\n", 0, "no vertices and no edges"),
    ("VERTEX_SE2 0 0 0\n", 1, "needs 4 values"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 100 0 0 100 0\n", 3, "needs 11 values"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n", 2, "unknown tag"),
    ("VERTEX_SE2 0 0 nan 0\n", 1, "NaN"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 100 0 0 -100 0 400\n", 3, "not positive definite"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 7 1 0 0 100 0 0 100 0 400\n", 3, "vertex 7"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 1 0 0\n", 2, "defined twice"),
    ("VERTEX_SE2 a 0 0 0\n", 1, "not an integer"),
    ("EDGE_SE2 0 1 1 0 0 100 0 0 100 0 400\nEDGE_SE2 2 3 1 0 0 100 0 0 100 0 400\n", 0, "vertex 2 has no edge"),
    ("#FGSLAM ROBUST tukey 1\n" + EDGE + "\n", 1, "ROBUST"),
    ("#FGSLAM ROBUST cauchy 1\nVERTEX_SE2 0 0 0 0\n", 1, "not followed by an EDGE_SE2"),
    ("VERTEX_SE2 0 0 0 0\n#FGSLAM RAIL 0 0 0 0 -1 0.1\n", 2, "sigmas must be positive"),
]


@pytest.mark.parametrize("text, line, problem", BAD_G2O)
def test_bad_g2o_input_names_file_line_and_problem(tmp_path, text, line, problem):
    path = tmp_path / "bad.g2o"
    path.write_text(text)
    with pytest.raises(InputError, match=problem) as info:
        read_g2o_file(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path))
    assert info.value.line == (line or None)
    if line:
        assert message.startswith(f"{path}:{line}: ")


@pytest.mark.parametrize(
    "text, line, problem",
    [
        ("", None, "no vertices"),
        ("VERTEX2 0 0 0 0\nVERTEX2 1 0 0 0\nEDGE2 0 1 1 0 0 1 0 1 1 0\n", 3, "needs 11 values"),
        ("VERTEX2 0 0 0 0\nVERTEX2 1 0 0 0\nEDGE2 0 1 1 0 0 1 2 1 1 0 0\n", 3, "not positive definite"),
        ("VERTEX2 0 0 0 0\nVERTEX2 1 0 0 0\nEDGE2 0 9 1 0 0 1 0 1 1 0 0\n", 3, "vertex 9"),
        ("VERTEX2 0 0 inf 0\n", 1, "NaN or inf"),
        ("EDGE3 0 1 1 0 0 1 0 1 1 0 0\n", 1, "unknown tag"),
    ],
)
def test_bad_toro_input(tmp_path, text, line, problem):
    path = tmp_path / "bad.graph"
    path.write_text(text)
    with pytest.raises(InputError, match=problem) as info:
        read_toro_file(path)
    assert info.value.line == line and "\n" not in str(info.value)


def test_missing_file_and_fix_line(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_g2o_file(tmp_path / "nope.g2o")
    path = tmp_path / "fix.g2o"
    path.write_text("VERTEX_SE2 0 1 2 0.5\nVERTEX_SE2 1 2 2 0.5\n" + EDGE + "\nFIX 0\n")
    g = read_g2o_file(path)
    np.testing.assert_array_equal(g.prior_ids, [0])
    np.testing.assert_allclose(g.prior_xyt[0], [1, 2, 0.5])


def test_incremental_matches_batch_on_a_small_graph():
    graph = small_graph(4)
    batch = optimize_pose_graph(graph)
    inc = optimize_pose_graph(graph, OptimizeConfig(mode=OptimizeMode.INCREMENTAL))
    assert inc.iterations == graph.n_poses + OptimizeConfig().final_updates
    assert len(inc.update_seconds) == inc.iterations
    assert inc.objective == pytest.approx(batch.objective, rel=1e-3)
    # the rail priors pull the poses off their (true) initial values: the full objective decreases
    assert batch.objective < 2 * backend_from_pose_graph(graph).error(graph.poses_xyt)


def test_pose_graph_from_backend_leaves_out_2dof_factors_instead_of_crashing(tmp_path):
    """GPS position priors, Doppler velocity factors and native factors without a Pose2 measurement have no PoseGraph
    form: they are left out, the SE2 edges and priors are kept (the full round trip is read/write_backend_g2o)."""
    import gtsam

    from fgslam.backend import Backend, pose_key

    b = Backend()
    for k in range(3):
        b.add_pose(k, [float(k), 0.0, 0.0])
    b.add_prior(0, [0.0, 0.0, 0.0], np.eye(3) * 1e-6)
    b.add_odometry(0, 1, [1.0, 0.0, 0.0], np.eye(3) * 0.01)
    b.add_between(1, 2, [1.0, 0.0, 0.0], np.eye(3) * 0.01)
    b.add_position_prior(2, [2.0, 0.1], np.eye(2) * 0.04)
    b.add_velocity(0, 1, [1.0, 0.0], np.eye(2) * 0.01, dt=1.0)
    def heading(this, values, jacobians):  # a 1-dof heading prior as a native CustomFactor
        if jacobians is not None:
            jacobians[0] = np.array([[0.0, 0.0, 1.0]])
        return np.array([values.atPose2(this.keys()[0]).theta()])

    b.add_factor(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), [pose_key(1)], heading))
    b.update()
    graph = pose_graph_from_backend(b)
    assert graph.n_edges == 2 and len(graph.prior_ids) == 1
    assert_same_graph(read_g2o_file(write_g2o_file(tmp_path / "g.g2o", graph)), graph)
