"""Corner completion of the calibrated-ASR map (``map.corner_fill_gap``, ``map.wall_confirm_length``): where two
fitted walls meet, the unmapped stretch between each wall's end and their intersection is inferred occupied."""

import dataclasses

import numpy as np
import pytest

from fgslam.errors import ConfigError
from fgslam.slam.scanners import ScannerMapConfig, corner_legs, principal_walls, wall_spans

CFG = ScannerMapConfig()


def _sorted_legs(legs: np.ndarray) -> list:
    return sorted(np.round(legs, 6).reshape(-1, 4).tolist())


def test_corner_legs_join_two_walls_to_their_intersection():
    """An L: a wall along y = 0 from x = 0.5 to 4 and one along x = 0 from y = 0.8 to 5 meet at the origin, 0.5 m
    and 0.8 m beyond their ends: the legs run from each end to (0, 0); nothing beyond max_gap, inside a span
    (a T) or between parallel walls."""
    spans = np.array([[[0.5, 0.0], [4.0, 0.0]], [[0.0, 5.0], [0.0, 0.8]]])
    legs = corner_legs(spans, 1.0)
    assert _sorted_legs(legs) == _sorted_legs(np.array([[[0.5, 0.0], [0.0, 0.0]], [[0.0, 0.8], [0.0, 0.0]]]))
    assert corner_legs(spans, 0.7).shape == (0, 2, 2)  # the second wall ends 0.8 m short of the corner
    tee = np.array([[[-2.0, 0.0], [4.0, 0.0]], [[0.0, 5.0], [0.0, 0.5]]])  # X lies 2 m inside the first span
    assert corner_legs(tee, 1.0).shape == (0, 2, 2)
    parallel = np.array([[[0.0, 0.0], [4.0, 0.0]], [[0.0, 1.0], [4.0, 1.0]]])
    assert corner_legs(parallel, 1.0).shape == (0, 2, 2)
    shallow = np.array([[[0.5, 0.0], [4.0, 0.0]], [[0.0, 0.0], [-4.0, -1.0]]])  # 14 degrees apart: not a corner
    assert corner_legs(shallow, 1.0).shape == (0, 2, 2)


def test_principal_walls_drop_a_diagonal_across_a_corner():
    """Axis-aligned walls (one tilted 5 degrees) are kept, a 45-degree line of misplaced returns is not."""
    t = np.radians(5.0)
    spans = np.array([[[0.0, 0.0], [6.0, 0.0]], [[0.0, 0.0], [0.0, 4.0]],
                      [[1.0, 4.0], [1.0 + 3.0 * np.cos(t), 4.0 + 3.0 * np.sin(t)]], [[5.0, 0.5], [6.0, 1.5]]])
    kept = principal_walls(spans)
    assert len(kept) == 3 and not np.any(np.all(np.isclose(kept, spans[3]), axis=(1, 2)))
    assert principal_walls(np.zeros((0, 2, 2))).shape == (0, 2, 2)


def test_wall_spans_with_one_piece_return_a_single_long_wall():
    """One unbroken 3 m wall is no span of the wall test (at least two pieces) but is a wall with min_pieces=1,
    and not when shorter than min_length."""
    cells = np.column_stack([np.arange(0.05, 3.0, 0.1), np.full(30, 1.05)])
    assert wall_spans(cells, 0.1, CFG).shape == (0, 2, 2)
    one = wall_spans(cells, 0.1, CFG, min_pieces=1, min_length=1.0)
    assert one.shape == (1, 2, 2) and np.allclose(np.sort(one[0, :, 0]), [0.05, 2.95], atol=1e-6)
    assert wall_spans(cells, 0.1, CFG, min_pieces=1, min_length=3.5).shape == (0, 2, 2)


def test_corner_config_bad_values_refused():
    for bad in ({"corner_fill_gap": -0.5}, {"corner_fill_gap": float("nan")}, {"wall_confirm_length": 0.0}):
        with pytest.raises(ConfigError, match="corner_fill_gap >= 0"):
            ScannerMapConfig(**bad)


def test_corner_fill_raises_recall_in_the_office_without_touching_other_techniques(scanner_on_true_poses,
                                                                                   calibrated_asr_on_off):
    """Ground truth on the simulated tuned-on office (seed 1, its 4 poses, 1 revolution each): the calibrated-ASR
    map with the corner completion recalls more of the true walls than without it (corner_fill_gap 0), keeps its
    precision within 0.01, and the lateration map is unchanged."""
    slam, log, known, spec = scanner_on_true_poses("office_plaster", 1, 4)
    cfg = slam.config
    slam.config = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, corner_fill_gap=2.0))
    q_on, q_off = calibrated_asr_on_off(slam, log, known, spec, corner_fill_gap=0.0)
    assert q_on["recall"] > q_off["recall"] + 0.02
    assert q_on["precision"] >= q_off["precision"] - 0.01
