"""What a reader's result keeps alive is its own arrays, not the parse buffers they were cut from (issue 16: a
TUM trajectory's stamps were a view of the whole (N, 8) table, 64 B per pose held for 8)."""

from __future__ import annotations

import numpy as np

from fgslam.io.tum import read_tum_trajectory_file, write_tum_trajectory_file
from fgslam.types import Trajectory


def _held_bytes(a: np.ndarray) -> int:
    while a.base is not None and isinstance(a.base, np.ndarray):
        a = a.base
    return a.nbytes


def test_tum_trajectory_holds_its_own_arrays_only(tmp_path) -> None:
    n = 1000
    rng = np.random.default_rng(0)
    poses = np.column_stack([np.cumsum(rng.uniform(0.0, 0.1, n)), rng.normal(0.0, 0.1, n), rng.uniform(-3, 3, n)])
    traj = Trajectory(0.05 * np.arange(n) + 1.0, poses)
    back = read_tum_trajectory_file(write_tum_trajectory_file(tmp_path / "t.tum", traj))
    np.testing.assert_allclose(back.stamps, traj.stamps, atol=1e-9)
    np.testing.assert_allclose(back.poses_xyt, traj.poses_xyt, atol=1e-6)
    assert _held_bytes(back.stamps) == 8 * n  # not the 64 B per pose of the parsed table
    assert _held_bytes(back.poses_xyt) == 24 * n


def test_trajectory_copies_the_stamps_it_is_given() -> None:
    # the caller's array stays writeable and its own; a view (a column of a bigger table) does not keep the table
    table = np.column_stack([0.1 * np.arange(1, 501), np.zeros((500, 3))])
    stamps = table[:, 0]
    traj = Trajectory(stamps, table[:, 1:])
    assert stamps.flags.writeable and not traj.stamps.flags.writeable
    assert _held_bytes(traj.stamps) == 8 * 500 and _held_bytes(traj.poses_xyt) == 24 * 500
    stamps[0] = 99.0  # the caller's edit cannot break the validated (strictly increasing) stamps
    assert traj.stamps[0] == 0.1
