"""A small simulated 2D pose graph with loop closures (a Manhattan-style walk), for examples and tests.

The graph is *simulated*: true poses from a seeded random walk on a unit grid, odometry and loop-closure
measurements with Gaussian noise of the stated sigmas. The bundled ``fgslam/data/example_posegraph.g2o`` is
made by ``python benchmarks/make_example_graph.py`` from this function with its defaults.
"""

from __future__ import annotations

import numpy as np

from fgslam import se2
from fgslam.posegraph import PoseGraph, chain_initial_guess

__all__ = ["simulate_pose_graph"]


def simulate_pose_graph(
    n_poses: int = 300,
    seed: int = 0,
    sigmas_xyt: tuple[float, float, float] = (0.05, 0.05, 0.01),
    loop_radius: float = 0.5,
    min_gap: int = 10,
) -> tuple[PoseGraph, np.ndarray]:
    """``(graph, truth_xyt (N,3))``: odometry chain plus loop closures between poses within ``loop_radius`` m
    of each other and at least ``min_gap`` steps apart. Initial guess = chained noisy odometry."""
    rng = np.random.default_rng(seed)
    truth = np.zeros((n_poses, 3))
    for k in range(1, n_poses):
        turn = rng.choice([0.0, np.pi / 2, -np.pi / 2], p=[0.7, 0.15, 0.15])
        truth[k] = se2.compose(truth[k - 1], np.array([1.0, 0.0, turn]))
    sig = np.asarray(sigmas_xyt, dtype=float)
    d = np.linalg.norm(truth[:, None, :2] - truth[None, :, :2], axis=2)
    gap = np.arange(n_poses)[None, :] - np.arange(n_poses)[:, None]
    li, lj = np.nonzero((d < loop_radius) & (gap >= min_gap))
    ij = np.concatenate([np.column_stack([np.arange(n_poses - 1), np.arange(1, n_poses)]), np.column_stack([li, lj])])
    meas = se2.between(truth[ij[:, 0]], truth[ij[:, 1]]) + rng.normal(size=(len(ij), 3)) * sig
    meas[:, 2] = se2.wrap(meas[:, 2])
    info = np.broadcast_to(np.diag(1.0 / sig**2), (len(ij), 3, 3))
    ids = np.arange(n_poses)
    init = chain_initial_guess(ids, ij, meas)
    return PoseGraph(ids, init, ij, meas, info), truth
