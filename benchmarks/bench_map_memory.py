"""Peak memory of the occupancy-map build of a run: every ray sample at once vs streamed (``LogOddsGrid.update_rays``).

    python benchmarks/bench_map_memory.py [--lengths 50 500] [--seed 0]

For each simulated tunnel (``frontends.sim.tunnel``, straight variant, the given seed) the map of all detections
(weight 1) along the ground-truth trajectory is built twice in this process: ``all at once`` is the algorithm of
``build_maps``/``detection_maps`` at 4dad50f (all ray samples of the log in one array), ``streamed`` is
``LogOddsGrid.update_rays`` (a compiled loop that never builds the samples; until fa38f9a ``2^18`` numpy
samples at a time). Peak memory is tracemalloc's peak during the build only
(numpy allocations are traced; the log itself is allocated before). The two grids are compared cell by cell.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np

from fgslam import se2
from fgslam.grid import GridSpec, LogOddsGrid, hit_counts, normalised_hits

RESOLUTION, MARGIN, MAX_RAY, HIT, MISS = 0.1, 2.0, 30.0, 0.85, 0.2  # MapConfig defaults at 4dad50f


def world_points(log, poses_xyt):
    sensor = se2.compose(poses_xyt, np.broadcast_to(log.mount_xyt, (len(poses_xyt), 3)))
    s = sensor[log.scan]
    pts = log.points_sensor_xy()
    c, si = np.cos(s[:, 2]), np.sin(s[:, 2])
    world = np.column_stack([s[:, 0] + c * pts[:, 0] - si * pts[:, 1], s[:, 1] + si * pts[:, 0] + c * pts[:, 1]])
    return world, s[:, :2]


def all_at_once(spec, o, p, w):
    """The 4dad50f algorithm: every sample of every ray in one array."""
    grid = LogOddsGrid(spec)
    length = np.minimum(np.linalg.norm(p - o, axis=1), MAX_RAY)
    n_steps = np.maximum((length / RESOLUTION).astype(int) - 1, 0)
    if n_steps.sum() > 0:
        ray = np.repeat(np.arange(len(o)), n_steps)
        offs = np.arange(n_steps.sum()) - np.repeat(np.cumsum(n_steps) - n_steps, n_steps)
        frac = (offs + 0.5) * RESOLUTION / np.maximum(np.linalg.norm(p - o, axis=1), 1e-9)[ray]
        samples = o[ray] + frac[:, None] * (p - o)[ray]
        flat, inside = spec.flat_index(samples)
        grid.update_cells(flat[inside], -MISS * w[ray][inside])
    flat, inside = spec.flat_index(p)
    grid.update_cells(flat[inside], HIT * w[inside])
    return grid


def streamed(spec, o, p, w):
    grid = LogOddsGrid(spec)
    grid.update_rays(o, p, w, miss=MISS, hit=HIT, max_ray=MAX_RAY)
    return grid


def measure(fn, *args):
    tracemalloc.start()
    tracemalloc.reset_peak()
    t0 = time.perf_counter()
    out = fn(*args)
    seconds = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return out, peak / 2**20, seconds


def main() -> None:
    from frontends.sim.tunnel import default_config, simulate_tunnel

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", type=float, nargs="+", default=[50.0, 500.0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline-max-length", type=float, default=500.0,
                    help="skip the all-at-once build above this length (its peak grows with the run: ~4 GB/km)")
    args = ap.parse_args()
    print("| tunnel (simulated, seed %d) | scans | detections | ray samples | grid cells | peak all at once (MB) | "
          "peak streamed (MB) | time all / streamed (s) | max abs log-odds diff |" % args.seed)
    print("|---|---|---|---|---|---|---|---|---|")
    for length in args.lengths:
        log = simulate_tunnel(default_config(seed=args.seed, length=length)).log
        world, origin = world_points(log, log.groundtruth.poses_xyt)
        w = np.ones(len(world))
        spec = GridSpec.around(np.vstack([world, log.groundtruth.positions_xy]), RESOLUTION, MARGIN)
        hits = normalised_hits(hit_counts(spec, world, w))  # noqa: F841 - part of the map output, same in both
        n_samples = int(np.maximum((np.minimum(np.linalg.norm(world - origin, axis=1), MAX_RAY) / RESOLUTION)
                                   .astype(int) - 1, 0).sum())
        g_stream, peak_s, t_s = measure(streamed, spec, origin, world, w)
        if length > args.baseline_max_length:
            print(f"| {length:g} m | {log.n_scans} | {log.n_detections} | {n_samples} | {spec.width * spec.height} | "
                  f"not run | {peak_s:.0f} | – / {t_s:.1f} | – |", flush=True)
            continue
        g_all, peak_a, t_a = measure(all_at_once, spec, origin, world, w)
        diff = float(np.max(np.abs(g_all.logodds - g_stream.logodds)))
        same_seen = bool(np.array_equal(g_all.observed, g_stream.observed))
        print(f"| {length:g} m | {log.n_scans} | {log.n_detections} | {n_samples} | {spec.width * spec.height} | "
              f"{peak_a:.0f} | {peak_s:.0f} | {t_a:.1f} / {t_s:.1f} | {diff:.1e}{'' if same_seen else ' (observed differs!)'} |",
              flush=True)


if __name__ == "__main__":
    main()
