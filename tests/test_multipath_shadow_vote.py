"""The shadow gate's world-cell vote (``MultipathConfig.shadow_cell_share``): a shadowed detection that passes the
signature tests is kept in a world cell where few detections are shadowed (a scatterer persists in the world frame
and is hidden behind a stronger return from a few positions only; a multipath image slides along its parent's ray,
so its cells are filled with images)."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.errors import ConfigError
from frontends.multipath import DetectionClass, Evidence, MultipathConfig, _persistent_unshadowed, classify_detections
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import family_config, simulate_tunnel


def test_vote_frees_only_clean_detections_of_cells_with_few_shadowed():
    # cell 0: 10 detections, 2 shadowed (share 0.2); cell 1: 4 detections, 3 shadowed (0.75); -1: outside the grid
    cell = np.array([0] * 10 + [1] * 4 + [-1])
    flag = np.zeros(15, dtype=bool)
    flag[[0, 1, 10, 11, 12, 14]] = True
    clean = np.ones(15, dtype=bool)
    clean[1] = False  # flagged by a signature test: not persistent, not freed
    got = _persistent_unshadowed(cell, flag, clean, 0.35)
    assert np.flatnonzero(got & flag).tolist() == [0]
    # the boundary: a share equal to the threshold keeps the flag
    assert not _persistent_unshadowed(cell, flag, clean, 0.2)[0]
    assert _persistent_unshadowed(cell, flag, clean, 0.21)[0]
    assert not _persistent_unshadowed(np.full(3, -1), np.ones(3, bool), np.ones(3, bool), 0.35).any()


@pytest.mark.parametrize("value", [-0.1, float("nan"), float("inf")])
def test_bad_shadow_cell_share_is_a_config_error(value):
    with pytest.raises(ConfigError, match="multipath.shadow_cell_share"):
        MultipathConfig(shadow_cell_share=value)


@pytest.fixture(scope="module")
def harsh_scene():
    """A 20 m scene of the held-out ``harsh`` family (seed 4995: never used to choose a setting): weak road
    scatterers and a cable tray in front of the rail, lamps shadowed behind it from some positions."""
    return simulate_tunnel(family_config("harsh", 4995, "straight", length=20.0))


def _classify(sim, config):
    log = sim.log
    return classify_detections(log.scan, log.range, log.azimuth, log.rcs, log.groundtruth.poses_xyt, log.mount_xyt,
                               RadarSensorModel.from_meta(log.sensor), config, track_direction=log.rail.direction)


def test_vote_keeps_true_shadowed_detections_and_not_the_images(harsh_scene):
    """Against the gate without the vote on the same detections: fewer true detections lost to the shadow gate
    (on the 50 m harsh logs the vote halved that loss), recall of ghosts + clutter + mirrors down by at most 0.005
    and precision not lower."""
    lab = harsh_scene.labels
    real, ghosts = lab.klass == "true", np.isin(lab.klass, ("multipath", "clutter", "mirror"))
    out = {}
    for share in (0.0, 0.35):
        c = _classify(harsh_scene, MultipathConfig(shadow_cell_share=share))
        flag = c.classes == DetectionClass.FALSE
        out[share] = (int(np.sum(real & ((c.evidence & int(Evidence.SHADOWED)) != 0))), np.mean(flag[ghosts]),
                      np.sum(flag & ~real) / max(flag.sum(), 1), np.mean(~flag[real]))
    (sh0, rec0, prec0, kept0), (sh1, rec1, prec1, kept1) = out[0.0], out[0.35]
    assert sh1 < 0.7 * sh0
    assert kept1 > kept0
    assert rec1 >= rec0 - 0.005
    assert prec1 >= prec0
