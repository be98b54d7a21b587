"""Component rules of the calibrated-ASR map (issue 17, branch ghost2): occupied 8-connected component sizes, the
small-component pruning (``map.min_component_cells``) and the support occluder's large-component condition
(``map.support_min_component``)."""

import dataclasses

import numpy as np
import pytest

from fgslam.errors import ConfigError, InputError
from fgslam.grid import GridSpec
from fgslam.slam.scanners import ScannerMapConfig, component_sizes, support_occluder_mask

SPEC = GridSpec(-1.0, -5.0, 0.1, 100, 100)  # x -1..9, y -5..5


def _occupied(points):
    flat, inside = SPEC.flat_index(np.asarray(points, float).reshape(-1, 2))
    occ = np.zeros(SPEC.width * SPEC.height, bool)
    occ[flat[inside]] = True
    return occ


def test_component_sizes_counts_8_connected_cells():
    occ = np.zeros((SPEC.height, SPEC.width), bool)
    occ[10, 10:30] = True  # a 20-cell line
    occ[11, 30] = True  # diagonal neighbour of its end: same component (8-connected)
    occ[50, 50] = occ[51, 51] = True  # a diagonal pair
    occ[80, 80] = True  # a lone cell
    size = component_sizes(SPEC, occ.reshape(-1)).reshape(occ.shape)
    assert size[10, 10] == size[11, 30] == 21
    assert size[50, 50] == size[51, 51] == 2
    assert size[80, 80] == 1
    assert size[~occ].max() == 0
    assert size.sum() == 21 * 21 + 2 * 2 + 1
    with pytest.raises(InputError, match="cells for 10000"):
        component_sizes(SPEC, np.zeros(10, bool))


def test_support_occluder_large_component_condition():
    """A solid-looking blob (one cell, seen by its pose only) occludes the wall point behind it without the
    condition; with support_min_component it is too small to be solid, while a long wall still occludes its ghost."""
    origins = np.array([[0.0, 0.05], [0.0, 0.05]])
    blob_and_wall = np.array([[2.05, 0.05], [6.05, 0.05]])
    k = np.array([0, 0])
    occ = _occupied(blob_and_wall)
    base = ScannerMapConfig(support_min_component=0)
    assert support_occluder_mask(SPEC, origins, blob_and_wall, k, occ, 0.5, base).tolist() == [True, False]
    big = dataclasses.replace(base, support_min_component=20)
    assert support_occluder_mask(SPEC, origins, blob_and_wall, k, occ, 0.5, big).tolist() == [True, True]
    # a 3 m wall at x = 2.05 (its own points from 30 poses along it) and one pose's ghost behind it at x = 4
    ys = np.arange(31) * 0.1 - 1.45  # cell centres: one contiguous column of 31 cells
    wall = np.column_stack([np.full(31, 2.05), ys])
    o = np.vstack([np.column_stack([np.zeros(31), ys]), [[0.0, 0.05]]])
    p = np.vstack([wall, [[4.0, 0.05]]])
    kk = np.concatenate([np.arange(31), [0]])
    keep = support_occluder_mask(SPEC, o, p, kk, _occupied(wall), 0.5, big)
    assert keep[:31].all() and not keep[31]


def test_component_config_bad_values():
    for bad in ({"support_min_component": -1}, {"min_component_cells": -2}):
        with pytest.raises(ConfigError, match="min_component"):
            ScannerMapConfig(**bad)


def test_calibrated_asr_pruning_resets_small_components_only(scanner_on_true_poses):
    """map.min_component_cells: every occupied component of the calibrated-ASR map smaller than the limit becomes
    unknown (log-odds 0), every other cell keeps its log-odds, other techniques are untouched; on this log the
    pruned cells are mostly false (simulated tuned-on office seed 1, 4 poses, 1 revolution each)."""
    from fgslam.slam.scanners import Technique
    from frontends.scanners.evaluate import map_quality, truth_distance

    slam, log, known, spec = scanner_on_true_poses("office_plaster", 1, 4)
    cfg = slam.config
    assert cfg.map.min_component_cells == 15  # the default
    slam.config = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, min_component_cells=0))
    plain = slam.map(Technique.ASR_CALIBRATED, known, spec)[1]
    lat = slam.map(Technique.LATERATION, known, spec)[1]
    slam.config = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, min_component_cells=15))
    pruned = slam.map(Technique.ASR_CALIBRATED, known, spec)[1]
    assert np.array_equal(slam.map(Technique.LATERATION, known, spec)[1].logodds, lat.logodds)
    occ = plain.probability().reshape(-1) >= cfg.map.support_occupied
    small = occ & (component_sizes(spec, occ) < 15)
    assert small.sum() > 0
    a, b = plain.logodds.reshape(-1), pruned.logodds.reshape(-1)
    assert np.all(b[small] == 0.0) and np.array_equal(a[~small], b[~small])
    false = truth_distance(spec.centers_xy().reshape(-1, 2)[small], log.scene) > cfg.evaluation.tolerance
    assert false.mean() > 0.5
    q0 = map_quality(spec, plain.probability(), log.scene, known, cfg.evaluation)
    q1 = map_quality(spec, pruned.probability(), log.scene, known, cfg.evaluation)
    assert q1["occupied_cells"] == q0["occupied_cells"] - small.sum()
    assert q1["precision"] > q0["precision"]
