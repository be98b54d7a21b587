"""Benchmark: the online tunnel radar SLAM fed scan by scan (simulated tunnels, straight), cost against the scan index.

    PYTHONPATH=$PWD nice -n 10 python benchmarks/bench_online.py --lengths 50 500 2000 --single-max-m 500 \
        --out benchmarks/results/online_latency.json --plot benchmarks/results/online_latency.png

Per length and variant: per-call latency of ``TunnelRadarSlam.add_scan`` (p50 / p99 over all calls and over the
calls that complete a keyframe), whole-log throughput as a multiple of real time (log duration / replay time), the
per-call time against the scan index (mean per tenth of the run; "flat" = last tenth within 20 % of the second),
all both as wall time and as this process's CPU time (``time.process_time``: on a shared machine the wall time
follows the other jobs' load, the CPU time much less), the iSAM2 update time per tenth, the peak number of finished
submaps kept, and the accuracy (Error_X, RMSE_Y, RMSE_θ, ATE against the simulated ground truth).

Variants, run on the same log in the same process (so their ratios are measured together):
``segments`` = the default (piecewise odometry scale, ``OdometryConfig.scale_segment_m``, the 25 cm translation
relinearisation threshold ``BackendConfig.relinearize_threshold_xy`` and the fixed-lag window ``WindowConfig``,
``--window-m`` overrides its length), ``full`` = the default with the full graph (``window.length_m = 0``), ``single`` = the default before them (one
scale variable for the whole run, 1 cm relinearisation threshold for x, y, θ; its cost grows with the run, so
``--single-max-m`` skips it on longer logs), ``single-xy`` = one scale with the new thresholds (which of the two
changes does what), ``restart`` = the default marginalisation (``Marginalization.RESTART``: one LinearContainerFactor and a fresh iSAM2)
every ``--restart-every-m`` metres, ``leaves`` = the opt-in in-place ``Marginalization.LEAVES`` every
``--leaves-every-m`` metres (1 m; ``--window-every-m`` sets the default variants' interval); per run the CPU of every ``Backend.marginalize`` and the max CPU of the calls that
marginalised against the other calls are reported. ``--log L=DIR`` replays a log written by
``fgslam simulate tunnel DIR --length L`` instead of simulating it here (the simulator's memory grows with the
length). ``--against DIR`` (a checkout of an earlier commit, e.g. ``git archive c9337d6 | tar -x -C
/tmp/online5/base``) replays the same logs (``--log``, default variant only) ``--repeats`` times in both trees,
alternating, each run in its own process with its own ``PYTHONPATH`` (so each imports its own code and numba cache
entries), and reports the same-run ratios of the CPU throughput and the per-call percentiles; run it as
``--against DIR --log 50=LOG [--log ...]`` (one length per log). ``--base DIR`` (a checkout of the commit before the online core, e.g. ``git archive 4dad50f | tar -x -C
/tmp/base``) also runs the old batch pipeline on the same log in a subprocess. ``--plot`` writes the per-scan CPU
time against the scan index (mean over blocks of 1 % of the run) as a PNG. The process's RSS is sampled at every 1 %
of the scans (``rss_mb_by_scan``) and its slope over the second half is given in MB per 1,000 scans (the simulated
log is in memory all along). Each run also records its one-time costs (first call, the max over the first 5 % of
the calls, the cyclic collector's CPU per generation, whether numba was imported before); ``--cold-breakdown
--log L=DIR`` runs one cold and one warm replay in one process with numba's import and each compiled kernel's first
call timed apart. Timings on a shared, loaded machine:
compare ratios, not absolute numbers.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fgslam.backend import BackendConfig, Marginalization
from fgslam.drivers.tunnel import radar_metrics
from fgslam.slam.tunnel import TunnelRadarSlam, TunnelSlamConfig
from frontends.sensor import RadarSensorModel

_OLD = """
import sys, time
from frontends.sim.tunnel import default_config, simulate_tunnel
from fgslam.pipeline import RadarPipelineConfig, run_radar_pipeline
log = simulate_tunnel(default_config(seed=int(sys.argv[2]), length=float(sys.argv[1]))).log
t0, c0 = time.perf_counter(), time.process_time()
r = run_radar_pipeline(log, RadarPipelineConfig())
print(time.perf_counter() - t0, time.process_time() - c0)
"""

VARIANTS = ("segments", "full", "single", "single-xy", "restart", "leaves")


def variant_config(name: str, segment_m: float | None, walk: float | None,
                   window_m: float | None = None, window_every_m: float | None = None,
                   restart_every_m: float = 50.0, leaves_every_m: float = 1.0) -> TunnelSlamConfig:
    cfg = TunnelSlamConfig()
    if window_m is not None:
        cfg = replace(cfg, window=replace(cfg.window, length_m=window_m))
    if window_every_m is not None:
        cfg = replace(cfg, window=replace(cfg.window, every_m=window_every_m))
    if name == "restart":  # the default method: restart iSAM2 every restart_every_m
        cfg = replace(cfg, window=replace(cfg.window, every_m=restart_every_m),
                      backend=replace(cfg.backend, marginalization=Marginalization.RESTART))
    if name == "leaves":  # opt-in: freeze in place (ISAM2.marginalizeLeaves) every leaves_every_m
        cfg = replace(cfg, window=replace(cfg.window, every_m=leaves_every_m),
                      backend=replace(cfg.backend, marginalization=Marginalization.LEAVES))
    if name == "full":  # the default with the full graph (no fixed lag)
        cfg = replace(cfg, window=replace(cfg.window, length_m=0.0))
    if name == "single":  # the default before the piecewise scale: one scale, 1 cm relinearisation for x, y, θ
        return replace(cfg, odometry=replace(cfg.odometry, scale_segment_m=0.0), backend=BackendConfig())
    if name == "single-xy":  # one scale with today's relinearisation thresholds (separates the two changes)
        return replace(cfg, odometry=replace(cfg.odometry, scale_segment_m=0.0))
    odo = cfg.odometry
    if segment_m is not None:
        odo = replace(odo, scale_segment_m=segment_m)
    if walk is not None:
        odo = replace(odo, scale_walk_per_sqrt_m=walk)
    return replace(cfg, odometry=odo)


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class _GcClock:
    """CPU seconds and counts of the cyclic collector's runs per generation while installed (``gc.callbacks``)."""

    def __init__(self):
        self.cpu = [0.0, 0.0, 0.0]
        self.runs = [0, 0, 0]
        self._t = 0.0

    def __call__(self, phase, info):
        if phase == "start":
            self._t = time.process_time()
        else:
            g = info["generation"]
            self.cpu[g] += time.process_time() - self._t
            self.runs[g] += 1

    def __enter__(self):
        gc.callbacks.append(self)
        return self

    def __exit__(self, *exc):
        gc.callbacks.remove(self)


def replay(log, cfg: TunnelSlamConfig) -> dict:
    sensor = RadarSensorModel.from_meta(log.sensor)
    slam = TunnelRadarSlam(cfg, sensor, log.mount_xyt, rail=log.rail)
    upd = []
    orig = slam.backend.update

    def timed_update():
        t = time.process_time()
        orig()
        upd.append(time.process_time() - t)

    slam.backend.update = timed_update
    marg = []  # CPU s of each Backend.marginalize (the window's rebase), and the scan whose call made it
    orig_marg = slam.backend.marginalize

    def timed_marginalize(indices):
        t = time.process_time()
        out = orig_marg(indices)
        marg.append(time.process_time() - t)
        return out

    slam.backend.marginalize = timed_marginalize
    in_call = np.zeros(log.n_scans, dtype=bool)
    odo = log.odometry.poses_xyt
    lat = np.zeros(log.n_scans)
    cpu = np.zeros(log.n_scans)
    key = np.zeros(log.n_scans, dtype=bool)
    kept = 0
    live = 0
    rss_at = set(np.linspace(0, log.n_scans - 1, 101).astype(int).tolist())
    rss = []
    numba_before = "numba" in sys.modules  # else the replay's first calls import it (part of the measure)
    gc_clock = _GcClock().__enter__()
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(log.n_scans):
        rows = log.scan_rows(k)
        ts, tc = time.perf_counter(), time.process_time()
        n_marg = len(marg)
        est = slam.add_scan(log.scan_stamps[k], log.range[rows], log.azimuth[rows], log.rcs[rows], log.doppler[rows],
                            odo[k])
        in_call[k] = len(marg) > n_marg
        lat[k] = time.perf_counter() - ts
        cpu[k] = time.process_time() - tc
        key[k] = est.keyframe
        kept = max(kept, len(slam.submaps.finished))
        if est.keyframe:
            live = max(live, slam.backend.n_live_poses)
        if k in rss_at:
            rss.append([k, round(_rss_mb(), 1)])
    ts = time.process_time()
    slam.finish()
    finish_s = time.process_time() - ts
    wall, cpu_all = time.perf_counter() - t0, time.process_time() - c0
    gc_clock.__exit__()
    duration = float(log.scan_stamps[-1] - log.scan_stamps[0])
    tenths = [float(np.mean(c)) * 1e3 for c in np.array_split(lat, 10)]
    tenths_cpu = [float(np.mean(c)) * 1e3 for c in np.array_split(cpu, 10)]
    direction = log.rail.direction if log.rail is not None else 0.0
    m = radar_metrics(slam.trajectory(), log.groundtruth, direction, rail=log.rail)
    upd_t = [float(np.sum(c)) for c in np.array_split(np.asarray(upd), 10)]
    kf = lat[key]
    return {
        "scans": int(log.n_scans), "duration_s": duration, "wall_s": wall, "cpu_s": cpu_all, "finish_cpu_s": finish_s,
        "x_real_time": duration / wall, "cpu_x_real_time": duration / max(cpu_all, 1e-9),
        "p50_ms": float(np.percentile(lat, 50) * 1e3), "p99_ms": float(np.percentile(lat, 99) * 1e3),
        "keyframe_p99_ms": float(np.percentile(kf, 99) * 1e3),
        "per_tenth_ms": tenths, "flat_ratio": tenths[-1] / tenths[1],
        "cpu_p50_ms": float(np.percentile(cpu, 50) * 1e3), "cpu_p99_ms": float(np.percentile(cpu, 99) * 1e3),
        "cpu_keyframe_p99_ms": float(np.percentile(cpu[key], 99) * 1e3),
        "cpu_per_tenth_ms": tenths_cpu, "cpu_flat_ratio": tenths_cpu[-1] / tenths_cpu[1],
        "cpu_per_hundredth_ms": [float(np.mean(c)) * 1e3 for c in np.array_split(cpu, 100)],
        "update_cpu_s_per_tenth": upd_t, "max_finished_submaps_kept": int(kept),
        "scale_segments": int(slam.backend.n_scale_segments),
        "window_m": cfg.window.length_m, "rebases": int(slam.backend.n_rebases), "max_live_poses": int(live),
        "frozen_priors": int(slam.backend.n_frozen_priors), "loop_closure": slam.loops.stats if slam.loops else {},
        "cpu_max_ms": float(cpu.max() * 1e3), "rss_mb_by_scan": rss,
        # one-time costs inside the replay: the first call, the max over the first 5 % of the calls (the matcher's
        # first use loads its compiled kernels), the
        # collector's CPU per generation, and whether numba was imported before the replay
        "cpu_first_call_ms": float(cpu[0] * 1e3),
        "cpu_max_ms_first_5pct": float(cpu[: max(1, log.n_scans // 20)].max() * 1e3),
        "gc_cpu_s_by_generation": [round(v, 4) for v in gc_clock.cpu], "gc_runs_by_generation": gc_clock.runs,
        "numba_imported_before_replay": numba_before,
        "marginalization": cfg.backend.marginalization.value, "window_every_m": cfg.window.every_m,
        "marginalize_calls": len(marg), "marginalizations": int(slam.backend.n_marginalizations),
        "marginalize_cpu_max_ms": float(max(marg, default=0.0) * 1e3),
        "marginalize_cpu_mean_ms": float(np.mean(marg) * 1e3) if marg else 0.0,
        # the calls that marginalised against the others: is the max call the window's doing?
        "cpu_max_ms_marginalizing_calls": float(cpu[in_call].max(initial=0.0) * 1e3),
        "cpu_max_ms_other_calls": float(cpu[~in_call].max(initial=0.0) * 1e3),
        "calls_over_frame_period": int(np.sum(cpu > 1 / 17)),
        "calls_over_frame_period_marginalizing": int(np.sum(cpu[in_call] > 1 / 17)),
        # RSS growth over the second half of the replay, MB per 1,000 scans (least squares)
        "rss_mb_per_1000_scans_2nd_half": float(1000.0 * np.polyfit(*np.asarray(rss[len(rss) // 2:]).T, 1)[0]),
        "error_x": m["error_x"], "rmse_y": m["rmse_y"], "rmse_theta": m["rmse_theta"], "ate": m["ate"],
    }


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = results["runs"]
    lengths = list(dict.fromkeys(r["length_m"] for r in runs.values()))
    fig, axes = plt.subplots(1, len(lengths), figsize=(5 * len(lengths), 3.6), squeeze=False)
    for ax, length in zip(axes[0], lengths):
        for name, r in runs.items():
            if r["length_m"] != length:
                continue
            h = np.asarray(r["cpu_per_hundredth_ms"])
            x = (np.arange(100) + 0.5) / 100 * r["scans"]
            ax.plot(x, h, label=f"{r['variant']} (last/2nd tenth {r['cpu_flat_ratio']:.2f})")
        ax.set_title(f"{length:g} m simulated tunnel (seed {results['simulated']['seed']})")
        ax.set_xlabel("scan index")
        ax.set_ylabel("CPU ms per add_scan (mean per 1 %)")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


_AB_KEYS = ("cpu_x_real_time", "cpu_s", "cpu_p50_ms", "cpu_p99_ms", "cpu_flat_ratio", "error_x", "rmse_y",
            "rmse_theta")


def against(base: Path, logs: list[tuple[float, str]], repeats: int, out: str | None) -> int:
    """Alternating replays of each log in ``base`` and in this tree (separate processes), same-run ratios."""
    import tempfile

    here = Path(__file__).resolve().parents[1]
    trees = {"base": base.resolve(), "new": here}
    rows: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for length, log in logs:
            for rep in range(repeats):
                for name, tree in (("base", trees["base"]), ("new", trees["new"])) if rep % 2 == 0 else \
                        (("new", trees["new"]), ("base", trees["base"])):
                    path = Path(tmp) / f"{name}.json"
                    subprocess.run([sys.executable, str(tree / "benchmarks" / "bench_online.py"), "--lengths",
                                    f"{length:g}", "--variants", "segments", "--log", f"{length:g}={log}", "--out",
                                    str(path)], env={**os.environ, "PYTHONPATH": str(tree)}, cwd=tree, check=True,
                                   capture_output=True, text=True)
                    run = next(iter(json.loads(path.read_text())["runs"].values()))
                    rows.setdefault(log, {}).setdefault(name, []).append({k: run[k] for k in _AB_KEYS})
            b, n = rows[log]["base"], rows[log]["new"]
            ratio = [x["cpu_s"] / y["cpu_s"] for x, y in zip(b, n)]
            print(f"{log}: CPU x real time base {['%.1f' % r['cpu_x_real_time'] for r in b]} new "
                  f"{['%.1f' % r['cpu_x_real_time'] for r in n]}; same-run CPU ratio base/new "
                  f"{['%.3f' % r for r in ratio]} (median {np.median(ratio):.3f}); p50 ms base "
                  f"{['%.3f' % r['cpu_p50_ms'] for r in b]} new {['%.3f' % r['cpu_p50_ms'] for r in n]}; p99 ms base "
                  f"{['%.2f' % r['cpu_p99_ms'] for r in b]} new {['%.2f' % r['cpu_p99_ms'] for r in n]}; Error_X / "
                  f"RMSE_Y / RMSE_theta base {b[0]['error_x']:.6f} / {b[0]['rmse_y']:.6f} / {b[0]['rmse_theta']:.6f}"
                  f" new {n[0]['error_x']:.6f} / {n[0]['rmse_y']:.6f} / {n[0]['rmse_theta']:.6f}; load "
                  f"{os.getloadavg()[0]:.1f}", flush=True)
    if out:
        Path(out).write_text(json.dumps({"base": str(base), "runs": rows}, indent=1) + "\n", encoding="utf-8")
    return 0


def cold_breakdown(log, out: str | None) -> int:
    """One cold and one warm replay of ``log`` in this process with the one-time costs apart: numba's import (done
    here, before the replay), each compiled kernel's first call (numba's ``_compile_for_args``: a load from the
    on-disk cache, or a compilation; the first one also loads numba's typing and lowering registries), and the
    cyclic collector per generation."""
    c = time.process_time()
    import fgslam._numba  # noqa: F401  (numba, with the cache folder set)

    numba_import = time.process_time() - c
    from numba.core import dispatcher

    loads: list[tuple[str, float]] = []
    first_call = dispatcher.Dispatcher._compile_for_args

    def timed(self, *a, **k):
        t = time.process_time()
        try:
            return first_call(self, *a, **k)
        finally:
            loads.append((self.py_func.__qualname__, time.process_time() - t))

    dispatcher.Dispatcher._compile_for_args = timed
    cfg = variant_config("segments", None, None)
    runs = []
    for name in ("cold", "warm"):
        del loads[:]
        r = replay(log, cfg)
        runs.append({"replay": name, "cpu_s": r["cpu_s"], "cpu_x_real_time": r["cpu_x_real_time"],
                     "kernel_loads": [[n, round(t, 4)] for n, t in loads],
                     "kernel_load_cpu_s": sum(t for _, t in loads),
                     "gc_cpu_s_by_generation": r["gc_cpu_s_by_generation"],
                     "gc_runs_by_generation": r["gc_runs_by_generation"], "load": os.getloadavg()[0]})
    dispatcher.Dispatcher._compile_for_args = first_call
    for r in runs:
        first = r["kernel_loads"][0][1] if r["kernel_loads"] else 0.0
        print(f"{r['replay']} replay: CPU {r['cpu_s']:.3f} s ({r['cpu_x_real_time']:.1f}x real time); kernel first "
              f"calls {len(r['kernel_loads'])}, CPU {r['kernel_load_cpu_s']:.3f} s (the first, with numba's "
              f"registries, {first:.3f} s); collector CPU by generation {r['gc_cpu_s_by_generation']} (runs "
              f"{r['gc_runs_by_generation']}); load {r['load']:.1f}", flush=True)
    print(f"numba import (before the replays): {numba_import:.3f} s CPU")
    if out:
        Path(out).write_text(json.dumps({"numba_import_cpu_s": numba_import, "runs": runs}, indent=1) + "\n",
                             encoding="utf-8")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", type=float, nargs="+", default=[50.0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--single-max-m", type=float, default=500.0, help="run the single-scale variant up to this length")
    ap.add_argument("--scale-segment-m", type=float, default=None, help="override OdometryConfig.scale_segment_m")
    ap.add_argument("--scale-walk", type=float, default=None, help="override OdometryConfig.scale_walk_per_sqrt_m")
    ap.add_argument("--scene", default="straight", choices=["straight", "shuttle"], help="simulated motion")
    ap.add_argument("--window-m", type=float, default=None, help="override WindowConfig.length_m (0: full graph)")
    ap.add_argument("--window-every-m", type=float, default=None, help="override WindowConfig.every_m")
    ap.add_argument("--restart-every-m", type=float, default=50.0,
                    help="every_m of the 'restart' variant (Marginalization.RESTART, the default method)")
    ap.add_argument("--leaves-every-m", type=float, default=1.0,
                    help="every_m of the 'leaves' variant (Marginalization.LEAVES, opt-in)")
    ap.add_argument("--log", action="append", default=[], metavar="L=DIR", help="replay DIR for length L")
    ap.add_argument("--base", default=None, help="checkout of the pre-online commit (runs the old batch pipeline)")
    ap.add_argument("--against", default=None, help="earlier checkout: alternating same-run comparison (see above)")
    ap.add_argument("--repeats", type=int, default=4, help="--against: runs per tree and log")
    ap.add_argument("--cold-breakdown", action="store_true",
                    help="one cold and one warm replay of the --log in this process, one-time costs apart")
    ap.add_argument("--out", default=None)
    ap.add_argument("--plot", default=None)
    args = ap.parse_args()
    logs = {float(a.split("=", 1)[0]): a.split("=", 1)[1] for a in args.log}
    if args.cold_breakdown:
        from fgslam.io.radarlog import read_radar_log

        if len(args.log) != 1:
            ap.error("--cold-breakdown replays one --log L=DIR")
        return cold_breakdown(read_radar_log(next(iter(logs.values()))), args.out)
    if args.against:
        return against(Path(args.against), [(float(a.split("=", 1)[0]), a.split("=", 1)[1]) for a in args.log],
                       args.repeats, args.out)
    results = {"simulated": {"seed": args.seed, "variant": args.scene}, "load_at_start": os.getloadavg()[0],
               "runs": {}}
    for length in args.lengths:
        if length in logs:
            from fgslam.io.radarlog import read_radar_log

            log = read_radar_log(logs[length])
        else:
            from frontends.sim.tunnel import default_config, simulate_tunnel

            log = simulate_tunnel(default_config(seed=args.seed, length=length, variant=args.scene)).log
        for variant in args.variants:
            if variant.startswith("single") and length > args.single_max_m:
                continue
            r = replay(log, variant_config(variant, args.scale_segment_m, args.scale_walk, args.window_m,
                                            args.window_every_m, args.restart_every_m, args.leaves_every_m))
            r.update(variant=variant, length_m=length, load_after=os.getloadavg()[0],
                     scale_segment_m=args.scale_segment_m, scale_walk_per_sqrt_m=args.scale_walk)
            if args.base and variant == "segments":
                out = subprocess.run([sys.executable, "-c", _OLD, str(length), str(args.seed)], capture_output=True,
                                     text=True, env={**os.environ, "PYTHONPATH": args.base}, cwd=args.base, check=True)
                wall, cpu = (float(v) for v in out.stdout.strip().splitlines()[-1].split())
                r["old_pipeline_s"], r["old_pipeline_cpu_s"] = wall, cpu
            results["runs"][f"{length:g} m {variant}"] = r
            print(f"{length:g} m {args.scene} {variant} (simulated, seed {args.seed}): {r['scans']} scans, {r['scale_segments']} "
                  f"scale segments, CPU p50 {r['cpu_p50_ms']:.2f} ms p99 {r['cpu_p99_ms']:.1f} ms (keyframes p99 "
                  f"{r['cpu_keyframe_p99_ms']:.1f} ms), {r['cpu_x_real_time']:.1f}x real time in CPU "
                  f"({r['x_real_time']:.1f}x wall), CPU per-tenth ms {['%.2f' % v for v in r['cpu_per_tenth_ms']]}, "
                  f"last/2nd tenth {r['cpu_flat_ratio']:.2f}, iSAM2 CPU s per tenth "
                  f"{['%.1f' % v for v in r['update_cpu_s_per_tenth']]}, Error_X {r['error_x']:.3f} m RMSE_Y "
                  f"{r['rmse_y']:.4f} m RMSE_theta {r['rmse_theta']:.4f} rad, window {r['window_m']:g} m, "
                  f"{r['rebases']} rebases, {r['frozen_priors']} priors from frozen anchors, loop closures accepted "
                  f"{r['loop_closure'].get('accepted', 0)}, max live poses {r['max_live_poses']}, max CPU per call "
                  f"{r['cpu_max_ms']:.0f} ms, RSS slope (2nd half) {r['rss_mb_per_1000_scans_2nd_half']:.2f} MB per "
                  f"1000 scans, load {r['load_after']:.1f}; marginalisation {r['marginalization']} every "
                  f"{r['window_every_m']:g} m: {r['marginalizations']} calls, CPU max {r['marginalize_cpu_max_ms']:.1f} "
                  f"mean {r['marginalize_cpu_mean_ms']:.1f} ms; max call that marginalised "
                  f"{r['cpu_max_ms_marginalizing_calls']:.1f} ms, max other call {r['cpu_max_ms_other_calls']:.1f} ms; "
                  f"calls over 1/17 s {r['calls_over_frame_period']} ({r['calls_over_frame_period_marginalizing']} "
                  "marginalising)", flush=True)
            if args.out:  # after every run: a long benchmark that is stopped keeps what it measured
                Path(args.out).write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
            if args.plot:
                plot(results, Path(args.plot))
        del log
    return 0


if __name__ == "__main__":
    sys.exit(main())
