"""TUM trajectory files (``t x y z qx qy qz qw``, qw last), 2D: z = 0 and yaw-only quaternions.

Files written here are read by ``evo_traj tum`` / ``evo_ape tum`` (evo's own API takes quaternions wxyz).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fgslam import se2
from fgslam.errors import InputError
from fgslam.io.safe import read_text
from fgslam.types import Trajectory

__all__ = ["read_tum_trajectory_file", "write_tum_trajectory_file"]


def read_tum_trajectory_file(path: str | Path) -> Trajectory:
    """Read a TUM file into a 2D ``Trajectory`` (yaw from the quaternion, z ignored).

    Comment lines start with ``#``. Every error names the file and line.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError("is a directory, expected a TUM trajectory file", path=path)
    if not path.is_file():
        raise InputError("TUM file not found", path=path)
    rows: list[list[float]] = []
    for lineno, line in enumerate(read_text(path).splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.replace(",", " ").split()
        if len(parts) != 8:
            raise InputError(f"expected 8 values 't x y z qx qy qz qw', got {len(parts)}", path=path, line=lineno)
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise InputError(f"non-numeric value in {text!r}", path=path, line=lineno) from None
        if not all(map(math.isfinite, vals)):
            raise InputError("NaN or inf value", path=path, line=lineno)
        # the norm on Python floats decides clear cases (its rounding differs from numpy's by ~1e-16); numpy's,
        # as before, decides and reports the others
        if abs(math.sqrt(math.fsum(v * v for v in vals[4:8])) - 1.0) > 0.999e-3:
            qn = np.linalg.norm(vals[4:8])
            if abs(qn - 1.0) > 1e-3:
                raise InputError(f"quaternion is not unit length (norm {qn:.6f})", path=path, line=lineno)
        if rows and vals[0] <= rows[-1][0]:
            raise InputError(
                f"timestamp {vals[0]!r} is not after the previous one {rows[-1][0]!r}", path=path, line=lineno
            )
        rows.append(vals)
    if not rows:
        raise InputError("TUM file holds no poses", path=path)
    arr = np.asarray(rows)
    yaw = se2.quat_xyzw_to_yaw(arr[:, 4:8])
    # a copy of the stamps: a view would keep the whole (N, 8) array (64 B per pose) alive for 8 B per pose, for as
    # long as the trajectory lives (a log's odometry and ground truth: 112 B per scan, 19 MB on a 5 km run)
    return Trajectory(arr[:, 0].copy(), np.column_stack([arr[:, 1], arr[:, 2], yaw]))


def write_tum_trajectory_file(path: str | Path, trajectory: Trajectory) -> Path:
    """Write ``trajectory`` as TUM (z = 0, yaw-only quaternion). Timestamps keep 9 decimals."""
    path = Path(path)
    p = trajectory.poses_xyt
    q = se2.yaw_to_quat_xyzw(p[:, 2])
    data = np.column_stack([trajectory.stamps, p[:, 0], p[:, 1], np.zeros(len(p)), q])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, data, fmt=["%.9f"] + ["%.9f"] * 7, delimiter=" ")
    return path
