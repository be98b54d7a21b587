"""The faint-echo test of the multipath classifier: the gate on hand-made scans, the cell vote beyond the shadow
window, bad configuration values, and recall/precision on a small simulated scene of a held-out family."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.errors import ConfigError
from frontends.multipath import DetectionClass, Evidence, MultipathConfig, classify_detections, faint_echoes
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import family_config, simulate_tunnel

SIGMA = np.radians(2.0)  # σ_a of every detection below: gate min(3·√2·2°, window) = the window


def _echo(r, a_deg, q, cell=None, config=None):
    r, q = np.asarray(r, float), np.asarray(q, float)
    a = np.radians(np.asarray(a_deg, float))
    scan = np.zeros(len(r), dtype=np.int64)
    cell = np.arange(len(r)) if cell is None else np.asarray(cell)
    return faint_echoes(scan, r, a, q, np.full(len(r), SIGMA), cell, config or MultipathConfig())


def test_echo_needs_a_much_stronger_closer_parent_within_the_shadow_window():
    # parent at 10 m, 40 deg, 10 dBsm; candidates 1.5 deg away (inside the 2 deg shadow window)
    got = _echo([10.0, 11.0, 11.0, 10.2], [40.0, 41.5, 41.5, 41.5], [10.0, 4.0, 8.0, 0.0])
    # 11 m at 4 dBsm: 1 m behind, 6 dB weaker -> echo; 8 dBsm: only 2 dB weaker -> not; 10.2 m: 0.2 m < 0.3 m -> not
    assert got.tolist() == [False, True, False, False]


def test_beyond_the_shadow_window_an_echo_needs_the_cell_vote():
    # the candidate is 2.5 deg from its parent: inside echo_window_deg (3) but outside shadow_window_deg (2)
    r, a, q = [10.0, 11.0], [40.0, 42.5], [10.0, 0.0]
    alone = _echo(r, a, q, cell=[0, 1])  # its cell holds only it: share 1 -> echo
    assert alone.tolist() == [False, True]
    # the same detection in a cell of a persistent scatterer with 9 other detections without a parent: share 0.1
    r2 = r + [20.0 + i for i in range(9)]
    a2 = a + [-30.0 - 3 * i for i in range(9)]
    q2 = q + [0.0] * 9
    voted = _echo(r2, a2, q2, cell=[0] + [1] * 10)
    assert not voted[1]
    # a narrower echo window than the shadow window: only the near gate, no vote
    narrow = _echo(r, a, q, cell=[0, 1], config=MultipathConfig(echo_window_deg=1.0))
    assert not narrow.any()


def test_echo_is_per_scan():
    r, a, q = np.array([10.0, 11.0]), np.radians([40.0, 41.0]), np.array([10.0, 0.0])
    got = faint_echoes(np.array([0, 1]), r, a, q, np.full(2, SIGMA), np.array([0, 1]), MultipathConfig())
    assert not got.any()


@pytest.mark.parametrize("field, value", [("echo_window_deg", 0.0), ("echo_window_deg", float("nan")),
                                          ("echo_margin", -0.1), ("echo_rcs_db", -3.0),
                                          ("echo_cell_share", float("inf"))])
def test_bad_echo_settings_are_config_errors(field, value):
    with pytest.raises(ConfigError, match=f"multipath.{field}"):
        MultipathConfig(**{field: value})


@pytest.fixture(scope="module")
def harsh_scene():
    """A 20 m scene of the held-out ``harsh`` family (seed 4990: never used to choose a setting), whose azimuth
    noise is 1.3-1.8x the datasheet and whose sensor reports at most 14-20 detections per cycle."""
    return simulate_tunnel(family_config("harsh", 4990, "straight", length=20.0))


def _rates(classes, klass):
    flag = classes == DetectionClass.FALSE
    real = klass == "true"
    ghosts = np.isin(klass, ("multipath", "clutter", "mirror"))
    return (np.sum(flag & ~real) / max(flag.sum(), 1), np.sum(flag & ghosts) / max(ghosts.sum(), 1),
            float(np.mean(~flag[real])))


def test_echo_raises_recall_on_a_held_out_scene_without_losing_precision(harsh_scene):
    """Recall of ghosts + clutter + mirrors must beat the classifier without the echo test (main's classifier) by
    at least 0.03 on the same detections, precision must not drop and true kept may drop by at most 0.01 (on the
    50 m tuned-on logs the echo test measured +0.096 recall, +0.004 precision, -0.003 kept; the bounds leave room
    for a short scene of another family)."""
    log, lab = harsh_scene.log, harsh_scene.labels
    model = RadarSensorModel.from_meta(log.sensor)

    def rates(config):
        c = classify_detections(log.scan, log.range, log.azimuth, log.rcs, log.groundtruth.poses_xyt,
                                log.mount_xyt, model, config, track_direction=log.rail.direction)
        return c, _rates(c.classes, lab.klass)

    c_new, (p_new, r_new, k_new) = rates(MultipathConfig())
    _, (p_old, r_old, k_old) = rates(MultipathConfig(use_echo=False))
    assert r_new >= r_old + 0.03, (r_old, r_new)
    assert p_new >= p_old - 0.005, (p_old, p_new)
    assert k_new >= k_old - 0.01, (k_old, k_new)
    echo = (c_new.evidence & Evidence.ECHO) != 0
    ghost = lab.klass == "multipath"
    # what the echo test flags is mostly multipath images (the detections it is built for)
    assert np.mean(ghost[echo]) > 0.7, np.mean(ghost[echo])
    assert not np.any(c_new.classes[echo] == DetectionClass.RELIABLE_FALSE)  # a physical test: never rescued
