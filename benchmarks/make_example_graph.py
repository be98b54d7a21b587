"""Write the bundled example pose graph: ``python benchmarks/make_example_graph.py``.

Simulated (seed 0, see fgslam/posegraph_sim.py); the truth goes to example_posegraph_truth.tum beside it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fgslam.io.g2o import write_g2o_file
from fgslam.io.tum import write_tum_trajectory_file
from fgslam.posegraph_sim import simulate_pose_graph
from fgslam.types import Trajectory

DATA = Path(__file__).resolve().parents[1] / "fgslam" / "data"

if __name__ == "__main__":
    graph, truth = simulate_pose_graph()
    write_g2o_file(DATA / "example_posegraph.g2o", graph)
    write_tum_trajectory_file(DATA / "example_posegraph_truth.tum", Trajectory(np.arange(len(truth), dtype=float), truth))
    print(f"wrote {DATA / 'example_posegraph.g2o'}: {graph.n_poses} poses, {graph.n_edges} edges (simulated, seed 0)")
