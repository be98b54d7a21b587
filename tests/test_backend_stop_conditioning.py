"""Issue 13/16: the default 5 km run (simulated, seed 2) stops with an indeterminate ``UpdateError`` at the first
keyframe of a stop (benchmarks/results/memory.md, 2026-12-18 f). The mechanism at the backend, in miniature: the
along-track position is known to metres only (here a 3 m prior; in the tunnel the featureless walls), and a stop's
near-zero odometry increment has the 0.5 mm floor sigma of ``OdometryConfig.sigma_x_min``: in one clique the
along-track diagonal of R falls by more than 2^12, which GTSAM refuses as nearly indeterminate although the system
is well posed. Not fixed yet: strict xfail, so the fix must turn it into a pass."""

from __future__ import annotations

import numpy as np
import pytest

from fgslam.backend import Backend, UpdateError


@pytest.mark.xfail(strict=True, raises=UpdateError, reason="not fixed: GTSAM's 2^12 conditioning refusal at a stop (memory.md 2026-12-18 f)")
def test_a_stop_with_weak_along_track_position_updates():
    b = Backend()
    b.add_pose(0, [4166.0, 0.0, 0.0])
    b.add_prior(0, [4166.0, 0.0, 0.0], np.diag([3.0, 0.04, 0.006]) ** 2)  # along track: metres; rail: cm, mrad
    b.add_odometry_scale(1.0, 0.05)
    b.update()
    b.add_pose(1, [4166.001, 0.0, 0.0])
    # a stop: 1.3 mm over the keyframe, along-track sigma at the 0.5 mm floor
    b.add_scaled_odometry(0, 1, [0.0013, 0.0, 0.0], np.diag([5e-4, 6.7e-3, 3.4e-3]) ** 2)
    b.update()
    assert b.pose(1)[0] == pytest.approx(4166.0013, abs=1e-3)
