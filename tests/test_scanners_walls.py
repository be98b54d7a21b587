"""The bridged-wall ghost test of the calibrated-ASR map (issue 17, branch scan6): collinear wall pieces separated
by unmapped stretches (a specular wall is mapped only near its normal) are joined into spans, and a return from
more than ``occluder_margin`` behind a span is dropped as a double reflection (``map.wall_bridge_gap``)."""

import dataclasses

import numpy as np
import pytest

from fgslam.errors import ConfigError, InputError
from fgslam.grid import GridSpec
from fgslam.slam.scanners import ScannerMapConfig, behind_span_mask, support_occluder_mask, wall_spans

SPEC = GridSpec(-1.0, -2.0, 0.1, 60, 60)  # x -1..5, y -2..4
CFG = ScannerMapConfig()


def _cells(x0, x1, y, rows=3):
    """Cell centres of a wall band ``rows`` cells thick from x0 to x1 around y (on the 0.1 m lattice)."""
    xs = np.arange(round(x0 * 10), round(x1 * 10) + 1) / 10 + 0.05
    ys = y + 0.05 + (np.arange(rows) - rows // 2) * 0.1
    return np.array([[x, yy] for x in xs for yy in ys])


def _occupied(cells):
    flat, inside = SPEC.flat_index(cells)
    occ = np.zeros(SPEC.width * SPEC.height, bool)
    occ[flat[inside]] = True
    return occ


def test_two_wall_pieces_make_one_span_and_the_ghost_behind_the_gap_is_dropped():
    """The exact ghost case: wall pieces at y ~ 1.05 for x 0..0.7 and 1.7..2.4 (gap 1 m, nothing mapped between),
    a pose at (1.2, 0) and a double reflection at (1.2, 2.2) seen through the gap. The support occluder (the
    previous ghost test) keeps it (no solid cell in front); the span drops it and keeps the wall's own points, a
    point in front of the wall and a point 0.2 m behind it (within the margin)."""
    wall = np.vstack([_cells(0.0, 0.7, 1.0), _cells(1.7, 2.4, 1.0)])
    spans = wall_spans(wall, 0.1, CFG)
    assert spans.shape == (1, 2, 2)
    assert np.allclose(sorted(spans[0, :, 0]), [0.05, 2.45], atol=0.02) and np.allclose(spans[0, :, 1], 1.05, atol=0.02)
    pts = np.array([[1.2, 2.2], [0.35, 1.05], [2.0, 1.05], [1.2, 0.6], [1.2, 1.25]])
    origins = np.tile([1.2, 0.0], (len(pts), 1))
    drop = behind_span_mask(origins, pts, spans, CFG.occluder_start, CFG.occluder_margin)
    assert drop.tolist() == [True, False, False, False, False]
    # the old test: the wall cells are solid, but the ghost's ray passes through the unmapped gap
    keep_old = support_occluder_mask(SPEC, origins, pts, np.zeros(len(pts), np.int64), _occupied(wall), 0.5,
                                     dataclasses.replace(CFG, support_min_component=0))
    assert keep_old[0]


def test_no_span_without_a_bridged_gap():
    """One wall piece is never extended; pieces farther apart than wall_bridge_gap are not joined; a line that
    crosses a thick band at a shallow angle is no wall piece; bridging off (0) finds nothing."""
    assert wall_spans(_cells(0.0, 2.0, 1.0), 0.1, CFG).shape == (0, 2, 2)
    far = np.vstack([_cells(0.0, 0.7, 1.0), _cells(2.5, 3.2, 1.0)])  # 1.8 m gap > 1.5
    assert wall_spans(far, 0.1, CFG).shape == (0, 2, 2)
    assert wall_spans(far, 0.1, dataclasses.replace(CFG, wall_bridge_gap=2.0)).shape == (1, 2, 2)
    thick = np.vstack([_cells(0.0, 1.0, 1.0, rows=9), _cells(2.0, 3.0, 1.0, rows=9)])  # two 0.9 m thick blocks
    for sp in wall_spans(thick, 0.1, CFG):  # any span found must run along the blocks, not across them
        d = sp[1] - sp[0]
        assert abs(d[1]) <= 0.1 * abs(d[0]) + 1e-9


def test_ray_from_the_far_side_and_bad_input():
    spans = np.array([[[0.0, 1.0], [3.0, 1.0]]])
    # a pose behind the span's line sees a point in front of it (same geometry mirrored): the point's side is the
    # pose's side, so it is kept; the point beyond it from this pose is dropped
    o = np.array([[1.5, 2.5], [1.5, 2.5]])
    w = np.array([[1.5, 1.5], [1.5, 0.2]])
    assert behind_span_mask(o, w, spans, 0.3, 0.3).tolist() == [False, True]
    # the crossing must lie on the span (not on its line's extension) and beyond `start` from the origin
    assert not behind_span_mask(np.array([[4.0, 0.0]]), np.array([[4.0, 3.0]]), spans, 0.3, 0.3)[0]
    assert not behind_span_mask(np.array([[1.5, 0.9]]), np.array([[1.5, 2.0]]), spans, 0.3, 0.3)[0]
    with pytest.raises(InputError, match="2 origins for 1 points"):
        behind_span_mask(o, w[:1], spans, 0.3, 0.3)


def test_wall_config_bad_values_refused():
    for bad in ({"wall_bridge_gap": -0.1}, {"wall_bridge_gap": float("nan")}, {"wall_min_cells": 1},
                {"wall_min_piece": 0.0}, {"wall_max_slope": -1.0}):
        with pytest.raises(ConfigError, match="wall_bridge_gap >= 0"):
            ScannerMapConfig(**bad)


def test_wall_test_raises_f1_on_a_held_out_hallway(scanner_on_true_poses, calibrated_asr_on_off):
    """Ground truth on a small simulated scene of the held-out 1.5 m hallway (specular plaster on studs, multipath;
    seed 3, 6 poses, 1 revolution each): the calibrated-ASR map with the wall test (default) is more precise and
    its F1 higher than without it (wall_bridge_gap 0, the previous default) by >= 0.04 (measured 0.571 -> 0.638),
    and the other techniques' maps do not change."""
    slam, log, known, spec = scanner_on_true_poses("hallway_1.5m_studs_frames", 3, 6)
    assert slam.config.map.wall_bridge_gap == 1.5  # the default
    q_on, q_off = calibrated_asr_on_off(slam, log, known, spec, wall_bridge_gap=0.0)
    assert q_on["precision"] > q_off["precision"] + 0.1
    assert q_on["f1"] >= q_off["f1"] + 0.04


def test_wall_config_bad_values_from_a_config_mapping():
    """The run configuration (as read from a YAML file) refuses a wrong wall setting with a one-line ConfigError
    naming the field, and a string where a number belongs."""
    from fgslam.config import from_dict
    from fgslam.drivers.hallway import HallwayRunConfig

    assert from_dict(HallwayRunConfig, {"map": {"wall_bridge_gap": 0}}).map.wall_bridge_gap == 0
    with pytest.raises(ConfigError, match="wall_bridge_gap >= 0") as e:
        from_dict(HallwayRunConfig, {"map": {"wall_bridge_gap": -1.0}})
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="wall_min_cells"):
        from_dict(HallwayRunConfig, {"map": {"wall_min_cells": "many"}})
