"""R-SLAM submaps: anchor-frame matching (the long-baseline graph measurement), rigid motion of a submap with its
anchor, and the transformed map merge that composes the global map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgslam import se2
from frontends.rslam import (OdometrySource, Patch, PowerMap, PowerMapConfig, RSlamConfig, RSlamFrontend,
                             row_poses_from_odometry)
from frontends.sim.lake import LakeConfig, simulate_lake


@pytest.fixture(scope="module")
def lake_small():
    run = simulate_lake(LakeConfig(rotations=14, seed=3))
    odo = OdometrySource(run.odometry, run.gyro)
    return run, [(s, row_poses_from_odometry(s.times_s(), run.sensor, odo.relative)) for s in run.scans()]


def _frontend(run, scans, poses, n, **cfg):
    fe = RSlamFrontend(run.sensor, RSlamConfig(**cfg))
    preps = [fe.prepare(s.power, s.azimuths_rad(run.sensor), s.times_s()[-1], r) for s, r in scans]
    for k in range(n):
        fe.commit(preps[k], poses[k])
    return fe, preps


def test_match_is_measured_from_the_previous_submaps_anchor(lake_small):
    run, scans = lake_small
    gt = run.groundtruth.poses_xyt
    fe, preps = _frontend(run, scans, gt, 12, looks=3, submap_rotations=5)
    assert sorted(fe.submaps) == [0, 1] and fe.submaps[1].anchor == 5 and len(fe.pending) == 2
    k = 12  # submap 2 -> matched against submap 1, anchored at rotation 5
    # the multi-look image moves rigidly, so its looks must sit consistently with the prediction: here all true
    pred = gt[k]
    m = fe.match(preps[k], pred)
    assert m.anchor == 5
    e = se2.between(se2.between(gt[5], gt[k]), m.anchor_xyt)
    assert np.hypot(e[0], e[1]) < 0.2 and abs(math.degrees(e[2])) < 0.5, e
    assert np.allclose(m.pose_xyt, se2.compose(gt[5], m.anchor_xyt))


def test_submaps_move_rigidly_with_their_anchor(lake_small):
    """Moving every estimate by one rigid transform moves the maps with it: the match moves by the same transform
    and the anchor-frame measurement does not change."""
    run, scans = lake_small
    gt = run.groundtruth.poses_xyt
    T = np.array([14.0, -9.0, math.radians(25.0)])
    fe, preps = _frontend(run, scans, gt, 12, looks=1, submap_rotations=5)
    k = 12
    m0 = fe.match(preps[k], gt[k])
    moved = se2.compose(T, gt)
    fe.refresh(lambda i: moved[i])
    m1 = fe.match(preps[k], moved[k])
    assert m1.anchor == m0.anchor
    d = se2.between(m0.anchor_xyt, m1.anchor_xyt)
    assert np.hypot(d[0], d[1]) < 0.2 and abs(math.degrees(d[2])) < 0.3, d
    e = se2.between(se2.compose(T, m0.pose_xyt), m1.pose_xyt)
    assert np.hypot(e[0], e[1]) < 0.2 and abs(math.degrees(e[2])) < 0.3, e
    # the composed global map follows too: its strong cells are the old ones moved by T
    fe.finish()
    spec, sl = fe.map.extent()
    iy, ix = np.nonzero(fe.map.value[sl] > fe.map.config.occupied_level)
    pts = np.column_stack([spec.origin_x + (ix + 0.5) * spec.resolution, spec.origin_y + (iy + 0.5) * spec.resolution])
    fe0, _ = _frontend(run, scans, gt, 12, looks=1, submap_rotations=5)
    fe0.finish()
    spec0, sl0 = fe0.map.extent()
    iy0, ix0 = np.nonzero(fe0.map.value[sl0] > fe0.map.config.occupied_level)
    pts0 = np.column_stack([spec0.origin_x + (ix0 + 0.5) * spec0.resolution,
                            spec0.origin_y + (iy0 + 0.5) * spec0.resolution])
    from scipy.spatial import cKDTree

    assert np.mean(cKDTree(pts).query(se2.transform_points(T, pts0))[0]) < 0.3


def test_old_submaps_settle_into_the_global_map(lake_small):
    run, scans = lake_small
    gt = run.groundtruth.poses_xyt
    fe, _ = _frontend(run, scans, gt, 14, looks=1, submap_rotations=2, settle_submaps=2)
    assert min(fe.submaps) == 6 // 2 + 1  # submaps 0..3 settled once submap 6 got rotations
    every = _frontend(run, scans, gt, 14, looks=1, submap_rotations=0)[0]
    assert list(every.submaps) == [0]
    a, b = fe.map, every.map
    assert a.n_updates == b.n_updates == 14
    # same evidence up to the nearest-neighbour resampling of the settled submaps (anchors at the true poses)
    sa, sla = a.extent()
    sb, slb = b.extent()
    assert abs(sa.origin_x - sb.origin_x) <= 0.2 + 1e-9 and abs(int(a.n_obs.sum()) - int(b.n_obs.sum())) < 0.01 * b.n_obs.sum()


def test_add_map_moves_evidence_by_the_pose():
    cfg = PowerMapConfig(resolution=0.2, hit_level=5.0, confidence_k=2.0)
    src = PowerMap(cfg)
    vals = np.zeros((10, 10), np.float32)
    vals[2, 7] = 20.0  # cell (ix 7, iy 2): centre (1.5, 0.5)
    src.add(Patch(0, 0, 0.2, vals, np.ones((10, 10), bool)))
    same = PowerMap(cfg)
    same.add_map(src, np.zeros(3))
    assert np.allclose(same.crop(0, 0, 10, 10), src.crop(0, 0, 10, 10), rtol=1e-6)
    assert np.array_equal(same.n_obs[same.n_obs > 0], src.n_obs[src.n_obs > 0])
    moved = PowerMap(cfg)
    pose = np.array([3.0, -1.0, math.pi / 2])
    moved.add_map(src, pose)
    target = se2.transform_points(pose, np.array([[1.5, 0.5]]))[0]
    gx, gy = np.floor(target / 0.2).astype(int)
    assert moved.values_at(np.array([gx]), np.array([gy]))[0] == pytest.approx(20.0 * 1 / 3)
    assert int(moved.n_obs.sum()) == 100 and int((moved.value > 0).sum()) == 1
