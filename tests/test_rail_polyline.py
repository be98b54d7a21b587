"""Curved rail (a polyline): the straight form as its two-point case, analytic Jacobians against numerical ones,
continuity along the track, arc-length Error_X, meta.yaml round trip and one-line errors for bad polylines."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from fgslam import se2
from fgslam.backend import pose_key
from fgslam.errors import InputError
from fgslam.factors import rail_error_and_jacobian, rail_prior_factor
from fgslam.metrics import track_errors
from fgslam.types import Rail, Trajectory


def arc_points(radius: float, turn: float, n: int, start=(0.0, 0.0), heading: float = 0.0) -> np.ndarray:
    """``n`` points on a left-turning circular arc of ``radius`` m and total turn ``turn`` rad."""
    a = np.linspace(0.0, turn, n)
    local = np.column_stack([radius * np.sin(a), radius * (1 - np.cos(a))])
    return np.asarray(start) + local @ se2.rotation(heading).T


CURVE = Rail(lateral_sigma=0.03, heading_sigma=0.01, points_xy=np.vstack([[-10.0, 0.0], arc_points(20.0, 1.2, 9)]))


@settings(max_examples=80, deadline=None)
@given(st.floats(-15.0, 35.0), st.floats(-3.0, 3.0), st.floats(-0.3, 0.3))
def test_polyline_jacobian_matches_numerical_derivative(rail_numerical_jacobian, s, lateral, dtheta):
    base = CURVE.pose_at(np.array(s))
    n = np.array([-np.sin(base[2]), np.cos(base[2])])
    xy = base[:2] + lateral * n
    pose = gtsam.Pose2(xy[0], xy[1], base[2] + dtheta)
    seg, u, _, _ = CURVE.locate(xy)
    num = rail_numerical_jacobian(CURVE, pose)
    # skip the measure-zero places where the nearest segment switches within the difference step (the bisector
    # of a vertex, where hypothesis likes to land: s exactly at a vertex), checked at the very poses differenced
    stepped = [pose.retract(sign * 1e-6 * np.eye(3)[k]) for k in range(3) for sign in (1.0, -1.0)]
    if any(int(CURVE.locate(np.array([q.x(), q.y()]))[0]) != int(seg) for q in stepped) or min(
        abs(u), abs(u - 1.0)
    ) < 1e-5:
        return
    _, jac = rail_error_and_jacobian(CURVE, np.array([pose.x(), pose.y(), pose.theta()]))
    np.testing.assert_allclose(jac, num, atol=1e-6)
    values = gtsam.Values()
    values.insert(pose_key(0), pose)
    a, _ = rail_prior_factor(pose_key(0), CURVE).linearize(values).jacobian()
    np.testing.assert_allclose(a, jac / np.array([[0.03], [0.01]]), rtol=1e-9, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-3.1, 3.1), st.floats(-50, 50), st.floats(-50, 50),
       st.floats(-3.1, 3.1))
def test_two_point_polyline_equals_the_straight_rail(px, py, phi, x, y, t):
    straight = Rail(np.array([px, py]), phi, 0.05, 0.01)
    two = Rail(lateral_sigma=0.05, heading_sigma=0.01,
               points_xy=np.array([[px, py], [px + 7.0 * np.cos(phi), py + 7.0 * np.sin(phi)]]))
    assert straight.is_straight and two.is_straight
    np.testing.assert_allclose(two.residual(np.array([x, y, t])), straight.residual(np.array([x, y, t])), atol=1e-9)
    np.testing.assert_allclose(straight.points_xy[0], [px, py])
    # the straight form's residual is the fgslam/docs/factors.md formula, unchanged
    n = np.array([-np.sin(phi), np.cos(phi)])
    r = straight.residual(np.array([x, y, t]))
    assert r[0] == (x - px) * n[0] + (y - py) * n[1]  # n . (t - p0), multiply then add (no fused BLAS dot)
    assert r[1] == se2.wrap(t - phi)


def test_collinear_points_give_the_straight_residual():
    line = Rail(lateral_sigma=0.05, heading_sigma=0.01, points_xy=np.array([[0.0, 0.0], [3.0, 0.0], [10.0, 0.0]]))
    straight = Rail(np.zeros(2), 0.0, 0.05, 0.01)
    poses = np.array([[-4.0, 0.3, 0.1], [1.0, -0.2, 0.0], [5.0, 0.1, -0.05], [40.0, 1.0, 0.02]])
    np.testing.assert_allclose(line.residual(poses), straight.residual(poses), atol=1e-12)


def test_residual_is_continuous_along_a_curve_and_zero_on_it():
    s = np.linspace(-12.0, 40.0, 5001)
    on = CURVE.pose_at(s)
    np.testing.assert_allclose(CURVE.residual(on), 0.0, atol=1e-9)
    # 5 cm to the left with the local tangent heading: lateral 0.05 everywhere, heading residual continuous
    n = np.column_stack([-np.sin(on[:, 2]), np.cos(on[:, 2])])
    off = np.column_stack([on[:, :2] + 0.05 * n, on[:, 2]])
    r = CURVE.residual(off)
    assert np.all(np.abs(np.diff(r[:, 0])) < 1e-3) and np.all(np.abs(np.diff(r[:, 1])) < 1e-3)
    assert np.allclose(r[:, 0], 0.05, atol=2e-3)  # interpolated tangents: within the chord's sagitta


def test_arc_length_error_x_follows_the_track():
    s = np.linspace(0.0, 30.0, 61)
    truth = CURVE.pose_at(s)
    # the estimate is 0.4 m ahead along the track and 2 cm to the left
    est = CURVE.pose_at(s + 0.4)
    n = np.column_stack([-np.sin(est[:, 2]), np.cos(est[:, 2])])
    est = np.column_stack([est[:, :2] + 0.02 * n, est[:, 2]])
    t = np.arange(len(s)) * 0.1
    te = track_errors(Trajectory(t, est), Trajectory(t, truth), rail=CURVE)
    # the offset is along the interpolated normal, not the segment normal: within 0.02·sin(vertex angle)
    assert te.error_x == pytest.approx(0.4, abs=2e-3)
    assert te.rmse_y == pytest.approx(0.02, abs=2e-3)
    # the straight-direction form measures something else on a curve (the end heading differs by ~1 rad)
    assert abs(track_errors(Trajectory(t, est), Trajectory(t, truth)).error_x - 0.4) > 0.05
    # a straight rail gives the track_direction numbers
    straight = Rail(np.zeros(2), 0.3, 0.05, 0.01)
    a = track_errors(Trajectory(t, est), Trajectory(t, truth), rail=straight)
    b = track_errors(Trajectory(t, est), Trajectory(t, truth), track_direction=0.3)
    assert (a.error_x, a.rmse_y, a.rmse_theta) == (b.error_x, b.rmse_y, b.rmse_theta)


def _write_meta(tmp_path: Path, rail: dict) -> Path:
    from frontends.sim.tunnel import default_config, simulate_tunnel, write_tunnel_simulation

    out = write_tunnel_simulation(tmp_path / "log", simulate_tunnel(default_config(seed=3, length=2.0)))
    meta = yaml.safe_load((out / "meta.yaml").read_text())
    meta["rail"] = rail
    (out / "meta.yaml").write_text(yaml.safe_dump(meta))
    return out


def test_meta_yaml_polyline_round_trip(tmp_path):
    from fgslam.io.radarlog import read_radar_log, write_radar_log

    pts = arc_points(30.0, 0.5, 6).tolist()
    out = _write_meta(tmp_path, {"points": pts, "lateral_sigma": 0.03, "heading_sigma": 0.008})
    log = read_radar_log(out)
    assert not log.rail.is_straight
    np.testing.assert_allclose(log.rail.points_xy, pts)
    write_radar_log(tmp_path / "again", log)
    again = read_radar_log(tmp_path / "again")
    np.testing.assert_array_equal(again.rail.points_xy, log.rail.points_xy)
    assert again.rail.lateral_sigma == 0.03


@pytest.mark.parametrize(
    "points, words",
    [
        ([[0.0, 0.0]], "at least two points"),
        ([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 1.0]], "repeats"),
        ([[0.0, 0.0], [1.0, float("nan")], [2.0, 0.0]], "not finite"),
        ([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [2.0, -1.0]], "intersect"),
        ([[0.0, 0.0], [4.0, 0.0], [2.0, 0.0]], "intersect"),  # folds back on itself
        ([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 0.0]], "intersect"),  # closes onto its start
        ("not a list", "pairs"),
    ],
)
def test_bad_polyline_is_one_line_error_naming_meta_and_field(tmp_path, points, words):
    from fgslam.io.radarlog import read_radar_log

    out = _write_meta(tmp_path, {"points": points, "lateral_sigma": 0.03, "heading_sigma": 0.008})
    with pytest.raises(InputError) as exc:
        read_radar_log(out)
    msg = str(exc.value)
    assert "\n" not in msg and "meta.yaml" in msg and "rail.points" in msg and words in msg


def test_points_and_straight_form_together_are_refused(tmp_path):
    from fgslam.io.radarlog import read_radar_log

    out = _write_meta(tmp_path, {"points": [[0, 0], [1, 0]], "point": [0, 0], "direction": 0.0})
    with pytest.raises(InputError, match="meta.yaml.*either points"):
        read_radar_log(out)


def test_rail_prior_holds_a_chain_on_a_curve(rail_recovery_rms):
    """Simulated (seed 11): odometry with heading drift along a curved track; the curved rail prior pulls the
    lateral offset and heading back to the truth."""
    rng = np.random.default_rng(11)
    n = 80
    truth = CURVE.pose_at(np.linspace(0.0, 30.0, n))
    lateral = rng.normal(scale=CURVE.lateral_sigma, size=n)
    nrm = np.column_stack([-np.sin(truth[:, 2]), np.cos(truth[:, 2])])
    truth = np.column_stack([truth[:, :2] + lateral[:, None] * nrm, truth[:, 2] + rng.normal(0, 0.005, n)])
    odo_sig = np.array([0.02, 0.02, 0.01])
    odo = se2.between(truth[:-1], truth[1:]) + rng.normal(scale=odo_sig, size=(n - 1, 3))

    (lat_odo, head_odo), (lat_rail, head_rail) = rail_recovery_rms(CURVE, truth, odo, odo_sig)
    assert lat_rail < 0.3 * lat_odo and head_rail < 0.5 * head_odo
    assert lat_rail < 2 * CURVE.lateral_sigma and head_rail < 2 * CURVE.heading_sigma


def test_locate_in_blocks_equals_one_point_at_a_time():
    """A long curved rail (2000 segments): positions are located in blocks; each equals locating it alone."""
    rail = Rail(points_xy=arc_points(400.0, 4.0, 2001))
    rng = np.random.default_rng(2)
    s = rng.uniform(-20, rail.length + 20, 1200)
    poses = rail.pose_at(s)
    xy = poses[:, :2] + rng.normal(0, 0.3, (len(s), 2))
    seg, u, arc, lat = rail.locate(xy)
    for i in range(0, len(s), 97):
        one = rail.locate(xy[i])
        assert (int(one[0]), float(one[1]), float(one[2]), float(one[3])) == (seg[i], u[i], arc[i], lat[i])
    assert np.abs(arc - s).max() < 1.5  # the 0.3 m noise moves the projection a little along the track
