"""Parameter sweeps: a grid of pipeline configurations over several logs or simulator seeds, run on Dask.

A sweep file (YAML) names the logs, the parameter grid and the metrics::

    name: tunnel-window
    simulate: {scene: tunnel, seeds: [0, 1, 2, 3], length: 20.0, variant: straight}   # logs made in the worker
    logs: [path/to/log_dir]                      # and/or existing fgslam-radar-log/1 directories
    grid:                                        # cartesian product of dotted TunnelSlamConfig paths
      frontend: [csm, csm-s2s]
      use_rail: [true, false]
      matching.submap.max_scans: [24, 48]
    metrics: [error_x, rmse_y, rmse_theta, ate]  # reported columns (default: all four)

Every (log, grid point) is one task. Tasks are plain dicts: each worker simulates or reads its log and builds
its own GTSAM graph (CustomFactor graphs do not pickle), and sends back a flat row of numbers. Simulated rows are
labelled ``simulated`` with their seed.
"""

from __future__ import annotations

import csv
import itertools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from fgslam.config import from_dict, load_yaml, to_dict
from fgslam.errors import ConfigError, FgslamError

__all__ = ["SweepSpec", "SweepResult", "load_sweep", "expand_tasks", "run_task", "run_sweep", "write_sweep_outputs"]

DEFAULT_METRICS = ("error_x", "rmse_y", "rmse_theta", "ate")
_SCENES = ("tunnel",)


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep file (see the module docstring)."""

    name: str = "sweep"
    simulate: dict | None = None
    logs: tuple[str, ...] = ()
    grid: dict = field(default_factory=dict)
    metrics: tuple[str, ...] = DEFAULT_METRICS


@dataclass(frozen=True)
class SweepResult:
    """``rows``: one dict per task (source, parameters, metrics, seconds); ``wall_s`` for the whole sweep."""

    spec: SweepSpec
    rows: tuple[dict, ...]
    wall_s: float
    n_workers: int
    scheduler: str


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep YAML file."""
    data = load_yaml(path)
    spec = from_dict(SweepSpec, data, where=str(path))
    if spec.simulate is None and not spec.logs:
        raise ConfigError(f"{path}: a sweep needs 'simulate' or 'logs'")
    if spec.simulate is not None:
        sim = dict(spec.simulate)
        if sim.get("scene", "tunnel") not in _SCENES:
            raise ConfigError(f"{path}: simulate.scene must be one of {_SCENES}, got {sim.get('scene')!r}")
        seeds = sim.get("seeds", [0])
        if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) for s in seeds):
            raise ConfigError(f"{path}: simulate.seeds must be a non-empty list of integers")
    if not isinstance(spec.grid, dict) or not all(isinstance(v, list) and v for v in spec.grid.values()):
        raise ConfigError(f"{path}: every grid entry must be a non-empty list of values")
    return spec


def expand_tasks(spec: SweepSpec) -> list[dict]:
    """All (source, parameter point) tasks of a sweep, as picklable dicts."""
    sources: list[dict] = []
    if spec.simulate is not None:
        sim = {k: v for k, v in spec.simulate.items() if k != "seeds"}
        for seed in spec.simulate.get("seeds", [0]):
            sources.append({"simulate": {**sim, "seed": int(seed)}})
    sources += [{"log": str(p)} for p in spec.logs]
    keys = sorted(spec.grid)
    points = [dict(zip(keys, combo)) for combo in itertools.product(*(spec.grid[k] for k in keys))] or [{}]
    return [{"source": s, "params": p, "metrics": list(spec.metrics)} for s in sources for p in points]


def _apply_overrides(base: dict, params: dict) -> dict:
    out = dict(base)
    for dotted, value in params.items():
        node = out
        parts = dotted.split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise ConfigError(f"sweep grid key {dotted!r}: {part!r} is not a configuration section")
            node[part] = dict(node[part])
            node = node[part]
        if parts[-1] not in node:
            raise ConfigError(f"sweep grid key {dotted!r}: unknown setting {parts[-1]!r}")
        node[parts[-1]] = value
    return out


def run_task(task: dict) -> dict:
    """Run one sweep task in this process and return its result row (also used by the Dask workers)."""
    # imported here: the worker builds everything itself, nothing GTSAM-bound crosses the wire
    from fgslam.io.radarlog import read_radar_log
    from fgslam.drivers.tunnel import radar_metrics, run_log
    from fgslam.slam.tunnel import TunnelSlamConfig

    source = task["source"]
    row: dict[str, Any] = {}
    if "simulate" in source:
        from frontends.sim.tunnel import default_config, simulate_tunnel

        sim = source["simulate"]
        cfg = default_config(seed=sim["seed"], variant=sim.get("variant", "straight"), length=sim.get("length"))
        log = simulate_tunnel(cfg).log
        row["source"] = f"simulated tunnel (seed {sim['seed']})"
        row["seed"] = sim["seed"]
    else:
        log = read_radar_log(source["log"])
        row["source"] = source["log"]
        row["seed"] = ""
    row.update({k: v for k, v in task["params"].items()})
    config = from_dict(
        TunnelSlamConfig, _apply_overrides(to_dict(TunnelSlamConfig()), task["params"]), where="sweep grid"
    )
    t0 = time.perf_counter()
    result = run_log(log, config)
    row["seconds"] = time.perf_counter() - t0
    if log.groundtruth is not None:
        metrics = radar_metrics(result.trajectory, log.groundtruth, float(log.rail.direction) if log.rail else 0.0)
        for name in task["metrics"]:
            if name not in metrics:
                raise ConfigError(f"unknown metric {name!r}; available: {sorted(metrics)}")
            row[name] = float(metrics[name])
    return row


def run_sweep(
    spec: SweepSpec,
    scheduler: str | None = None,
    n_workers: int = 2,
    serial: bool = False,
    progress: bool = True,
    on_row: Callable[[dict], None] | None = None,
) -> SweepResult:
    """Run every task of ``spec``: serially in this process, on a local Dask cluster (default, ``n_workers``
    single-threaded worker processes), or on an existing cluster at ``scheduler``."""
    tasks = expand_tasks(spec)
    t0 = time.perf_counter()
    rows: list[dict] = []
    if serial:
        iterator = tasks
        if progress:
            from tqdm import tqdm

            iterator = tqdm(tasks, desc="sweep (serial)", unit="task")
        for task in iterator:
            rows.append(run_task(task))
            if on_row:
                on_row(rows[-1])
        return SweepResult(spec, tuple(rows), time.perf_counter() - t0, 1, "serial")

    import dask.config
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    try:
        if scheduler:
            client = Client(scheduler, timeout="10s")
        else:
            # Dask's nannies export MALLOC_TRIM_THRESHOLD_=65536 to their workers; with the many small numpy
            # temporaries of a pipeline run that made every task ~3x slower (measured: 7.8 s -> 25 s serially).
            # Keep the single-threaded BLAS settings, drop the malloc override.
            environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
            environ.pop("MALLOC_TRIM_THRESHOLD_", None)
            with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
                cluster = LocalCluster(
                    n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None
                )
            client = Client(cluster)
    except (OSError, TimeoutError) as exc:
        raise FgslamError(f"cannot reach the Dask scheduler {scheduler or '(local)'}: {exc}") from None
    try:
        workers = len(client.scheduler_info().get("workers", {}))
        futures = client.map(run_task, tasks, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        ordered: list[dict | None] = [None] * len(tasks)
        done = as_completed(futures)
        if progress:
            from tqdm import tqdm

            done = tqdm(done, total=len(tasks), desc=f"sweep ({workers} workers)", unit="task")
        for fut in done:
            try:
                row = fut.result()
            except FgslamError:
                raise
            except Exception as exc:  # a worker-side failure: name the task, keep one line
                raise FgslamError(f"sweep task {tasks[index[fut.key]]} failed: {type(exc).__name__}: {exc}") from None
            ordered[index[fut.key]] = row
            if on_row:
                on_row(row)
        rows = [r for r in ordered if r is not None]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return SweepResult(spec, tuple(rows), time.perf_counter() - t0, workers, scheduler or "local")


def write_sweep_outputs(result: SweepResult, out_dir: Path) -> tuple[Path, Path]:
    """Write ``results.csv`` (one row per task) and ``results.png`` (mean ± std of each metric per grid point)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    columns: list[str] = []
    for row in result.rows:
        columns += [c for c in row if c not in columns]
    csv_path = out_dir / "results.csv"
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        writer.writerows(result.rows)

    params = sorted(result.spec.grid)
    labels = sorted({", ".join(f"{p}={row.get(p)}" for p in params) or "default" for row in result.rows})
    metrics = [m for m in result.spec.metrics if any(m in r for r in result.rows)]
    fig, axes = plt.subplots(1, max(len(metrics), 1), figsize=(4 * max(len(metrics), 1), 3.5), squeeze=False)
    for ax, metric in zip(axes[0], metrics):
        means, stds = [], []
        for label in labels:
            vals = [
                r[metric]
                for r in result.rows
                if (", ".join(f"{p}={r.get(p)}" for p in params) or "default") == label and metric in r
            ]
            means.append(np.mean(vals))
            stds.append(np.std(vals))
        ax.barh(range(len(labels)), means, xerr=stds, color="tab:blue", alpha=0.8)
        ax.set_yticks(range(len(labels)))
        ax.set_yticklabels(labels, fontsize=7)
        ax.set_title(metric)
    fig.suptitle(f"{result.spec.name}: mean ± std over logs/seeds")
    fig.tight_layout()
    png_path = out_dir / "results.png"
    fig.savefig(png_path, dpi=120)
    plt.close(fig)
    return csv_path, png_path
