"""map.pgm and hits.pgm written block by block from the count grids (issue 16: no whole occupancy / hits image at
the map's peak) are the bytes of the whole-image writer, and every map file of a run is unchanged (simulated
tunnel, seed 5, 30 m, maps along its ground truth)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from fgslam.drivers.tunnel import map_images, write_map_images, write_maps
from fgslam.grid import GridSpec, RayMap, write_map_server
from fgslam.slam.tunnel import MapConfig
from frontends.sim.tunnel import default_config, simulate_tunnel


@pytest.fixture(scope="module")
def log():
    return simulate_tunnel(default_config(seed=5, length=30.0)).log  # simulated, seed 5


def _rays(weighted: bool):
    rng = np.random.default_rng(3)
    spec = GridSpec(origin_x=-3.0, origin_y=-2.0, resolution=0.1, width=123, height=77)  # odd sizes: partial blocks
    n = 4000
    origins = rng.uniform([-2.5, -1.5], [8.5, 5.0], size=(n, 2))
    points = origins + rng.normal(0.0, 2.0, size=(n, 2))
    weights = rng.choice([0.3, 1.0], size=n) if weighted else np.ones(n)
    rays = RayMap(spec, miss=0.2, hit=0.85, max_ray=30.0)
    rays.add(origins, points, weights)
    return rays


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("block_cells", [1, 500, 1 << 16])
def test_streamed_pgms_are_the_whole_image_bytes(tmp_path, weighted, block_cells) -> None:
    rays = _rays(weighted)
    assert rays.counting is not weighted
    img = rays.images()
    write_map_server(tmp_path / "map", rays.spec, img.occupancy)
    write_map_server(tmp_path / "hits", rays.spec, img.hits)
    grey = rays.write_images(tmp_path / "s_map.pgm", tmp_path / "s_hits.pgm", block_cells=block_cells)
    for name in ("map", "hits"):
        assert (tmp_path / f"s_{name}.pgm").read_bytes() == (tmp_path / f"{name}.pgm").read_bytes()
    np.testing.assert_array_equal(grey, img.grey)
    # the file is the image (top row first), not only equal to PIL's bytes
    back = np.flipud(np.asarray(Image.open(tmp_path / "s_map.pgm")))
    np.testing.assert_array_equal(back, img.occupancy)
    assert len(np.unique(img.occupancy)) == 3 and len(np.unique(img.hits)) > 3


@pytest.mark.parametrize("weights", ["unit", "revised"])
def test_run_map_files_are_unchanged(log, tmp_path, weights) -> None:
    cfg = MapConfig()
    traj = log.groundtruth
    w = None if weights == "unit" else np.random.default_rng(0).choice([0.0, 0.4, 1.0], size=log.n_detections)
    whole, streamed = tmp_path / "whole", tmp_path / "streamed"
    whole.mkdir()
    streamed.mkdir()
    write_map_images(whole, map_images(log, traj, w, cfg), traj, log.groundtruth, "csm")
    write_maps(streamed, log, traj, w, cfg, "csm")
    names = sorted(p.name for p in whole.iterdir())
    assert names == ["hits.pgm", "hits.yaml", "map.pgm", "map.png", "map.yaml"]
    assert sorted(p.name for p in streamed.iterdir()) == names
    for name in names:
        assert (streamed / name).read_bytes() == (whole / name).read_bytes(), name
