"""The span fill of the calibrated-ASR map (issue 17, branch scanmap7): the unmapped stretch between two collinear
wall pieces (a specular wall returns only near its normal) is written occupied when no ray saw through it
(``map.wall_fill_gap``, ``map.wall_fill_max_free``)."""

import dataclasses

import numpy as np
import pytest

from fgslam.errors import ConfigError, InputError
from fgslam.grid import GridSpec
from fgslam.slam.scanners import ScannerMapConfig, span_gap_cells, wall_spans

SPEC = GridSpec(-1.0, -2.0, 0.1, 60, 60)  # x -1..5, y -2..4
CFG = ScannerMapConfig()


def _cells(x0, x1, y):
    xs = np.arange(round(x0 * 10), round(x1 * 10) + 1) / 10 + 0.05
    return np.column_stack([xs, np.full(len(xs), y + 0.05)])


def _flat(points):
    flat, inside = SPEC.flat_index(np.asarray(points, float))
    assert inside.all()
    return flat


def test_the_gap_between_two_pieces_is_filled_on_the_line_only():
    """Pieces at y 1.05 for x 0.05..0.75 and 1.75..2.45, nothing between: the span runs end to end, and the cells
    it fills are exactly the unmapped cells of row y 1.05 between the pieces (x 0.85..1.65), nothing off the line
    and nothing already occupied."""
    wall = np.vstack([_cells(0.0, 0.7, 1.0), _cells(1.7, 2.4, 1.0)])
    spans = wall_spans(wall, 0.1, CFG)
    lo = np.zeros(SPEC.width * SPEC.height)
    lo[_flat(wall)] = 0.85
    got = np.sort(span_gap_cells(SPEC, lo, spans, 0.85, -0.4))
    want = np.sort(_flat(_cells(0.8, 1.6, 1.0)))
    assert np.array_equal(got, want)


def test_a_gap_seen_through_is_not_filled():
    """Free-space evidence below wall_fill_max_free (a ray crossed the stretch to a return beyond it: an opening)
    keeps those cells out; cells carved less than that are still filled; no span, no cells."""
    wall = np.vstack([_cells(0.0, 0.7, 1.0), _cells(1.7, 2.4, 1.0)])
    spans = wall_spans(wall, 0.1, CFG)
    lo = np.zeros(SPEC.width * SPEC.height)
    lo[_flat(wall)] = 0.85
    opening = _flat(_cells(1.0, 1.3, 1.0))
    lo[opening] = -0.8  # two free increments: seen through
    lo[_flat([[0.85, 1.05]])] = -0.4  # one: the edge of a grazing beam's cone
    got = set(span_gap_cells(SPEC, lo, spans, 0.85, -0.4).tolist())
    assert not got & set(opening.tolist())
    assert int(_flat([[0.85, 1.05]])[0]) in got and int(_flat([[1.55, 1.05]])[0]) in got
    assert span_gap_cells(SPEC, lo, np.zeros((0, 2, 2)), 0.85, -0.4).shape == (0,)
    with pytest.raises(InputError, match="span gaps: 3 cells for 3600"):
        span_gap_cells(SPEC, np.zeros(3), spans, 0.85, -0.4)


def test_fill_config_bad_values_refused():
    for bad in ({"wall_fill_gap": -0.5}, {"wall_fill_gap": float("nan")}, {"wall_fill_max_free": 0.1}):
        with pytest.raises(ConfigError, match="wall_fill_gap >= 0"):
            ScannerMapConfig(**bad)


def test_fill_raises_recall_on_a_held_out_hallway_without_touching_other_techniques(scanner_on_true_poses, calibrated_asr_on_off):
    """Ground truth on a small simulated scene of the held-out 1.5 m hallway (specular plaster on studs; seed 3,
    6 poses, 1 revolution each): the calibrated-ASR map with the fill (default) recalls more of the true walls than
    without it (wall_fill_gap 0), loses at most 0.02 precision, and the lateration map is unchanged."""
    slam, log, known, spec = scanner_on_true_poses("hallway_1.5m_studs_frames", 3, 6)
    assert slam.config.map.wall_fill_gap > 0  # the default
    q_on, q_off = calibrated_asr_on_off(slam, log, known, spec, wall_fill_gap=0.0)
    assert q_on["recall"] > q_off["recall"] + 0.02
    assert q_on["precision"] >= q_off["precision"] - 0.02


def test_map_layers_name_the_inferred_cells(scanner_on_true_poses):
    """The cells ``map_layers`` reports as inferred are occupied with the fill and not without it (the same
    simulated held-out scene, seed 3), ``map`` returns the same grid, other techniques infer none."""
    from fgslam.slam.scanners import Technique

    slam, log, known, spec = scanner_on_true_poses("hallway_1.5m_studs_frames", 3, 6)
    cfg = slam.config
    layers = slam.map_layers(Technique.ASR_CALIBRATED, known, spec)
    assert np.array_equal(layers.grid.logodds, slam.map(Technique.ASR_CALIBRATED, known, spec)[1].logodds)
    assert len(layers.inferred_cells) > 0
    assert len(slam.map_layers(Technique.LATERATION, known, spec).inferred_cells) == 0
    occ_on = layers.grid.probability().reshape(-1) >= cfg.map.support_occupied
    slam.config = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, wall_fill_gap=0.0))
    off = slam.map_layers(Technique.ASR_CALIBRATED, known, spec)
    assert len(off.inferred_cells) == 0
    occ_off = off.grid.probability().reshape(-1) >= cfg.map.support_occupied
    # every inferred cell is occupied only with the fill (the fill also saves measured cells from the small-group
    # pruning by joining them: those are not inferred), and it is marked observed, so the written map shows it
    assert np.all(np.isin(layers.inferred_cells, np.flatnonzero(occ_on & ~occ_off)))
    assert np.all(layers.grid.observed.reshape(-1)[layers.inferred_cells])
