"""Where the two sensors of each rig are and where they point, given the platform pose and rotation angle.

Lateration rig (paper Fig. 4 left): sensors ``baseline`` apart on a bar through the rotation axis, both facing
``φ = θ + β``; sensor 0 is on the left of the boresight. ASR rig (Fig. 4 right): sensors ``separation`` apart,
sensor 0 facing ``φ + offset/2``, sensor 1 facing ``φ − offset/2``.
"""

from __future__ import annotations

import numpy as np

from fgslam.errors import InputError
from fgslam.io.hallwaylog import RIG_ASR, RIG_LATERATION, ScannerMeta

__all__ = ["sensor_geometry"]


def sensor_geometry(
    platform_xyt: np.ndarray, beta: np.ndarray, rig: int, sensor: np.ndarray | int, scanner: ScannerMeta
) -> tuple[np.ndarray, np.ndarray]:
    """World position ``(N,2)`` and boresight angle ``(N,)`` of ``sensor`` (0/1, scalar or ``(N,)``) of ``rig``
    for platform poses ``(N,3)`` (or one ``(3,)``) and rotation angles ``beta (N,)``."""
    beta = np.asarray(beta, dtype=float).reshape(-1)
    pose = np.broadcast_to(np.asarray(platform_xyt, dtype=float).reshape(-1, 3), (len(beta), 3))
    phi = pose[:, 2] + beta
    side = 1.0 - 2.0 * np.broadcast_to(np.asarray(sensor, dtype=float), beta.shape)  # +1 sensor 0, -1 sensor 1
    left = np.column_stack([-np.sin(phi), np.cos(phi)])
    if rig == RIG_LATERATION:
        xy = pose[:, :2] + (0.5 * scanner.lateration_baseline * side)[:, None] * left
        return xy, phi
    if rig == RIG_ASR:
        xy = pose[:, :2] + (0.5 * scanner.asr_separation * side)[:, None] * left
        return xy, phi + side * 0.5 * np.radians(scanner.asr_offset_deg)
    raise InputError(f"unknown rig {rig!r} (0 = lateration, 1 = asr)")
