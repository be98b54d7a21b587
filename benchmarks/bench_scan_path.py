"""Benchmark: the per-scan and per-match kernels changed for issue 13 (follower filter, shadow gate, exhaustive
window scores), this checkout against a baseline checkout, on the same recorded inputs in one process.

    PYTHONPATH=$PWD python benchmarks/bench_scan_path.py --base /tmp/fast2/base --log /tmp/fast2/t50

``--base DIR``: a checkout of the baseline (``git archive main | tar -x -C DIR``). The log (a simulated tunnel
log directory) is replayed once by this checkout's ``TunnelRadarSlam`` while recording the inputs of
``FollowerFilter.mask`` (every scan) and of ``csm._exhaustive`` (the first ``--matches`` matches); then both trees'
versions of ``FollowerFilter``, ``_shadowed_one_scan`` (every scan of the log) and ``_exhaustive`` run on those
inputs, alternating, ``--repeats`` times (minimum CPU time, ``time.process_time``), and their outputs are compared
(flags, masks, scores: must be equal). The baseline modules are loaded from their files under other names, so
they use this checkout's other modules. Timings on a shared machine: read the ratios.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

import frontends.csm as csm
import frontends.follow as follow
from fgslam.io.radarlog import read_radar_log
from fgslam.slam import tunnel
from frontends.sensor import RadarSensorModel


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _best(runs: dict, repeats: int) -> dict:
    """``{name: (fn, check)}`` -> minimum CPU seconds per name, alternating; ``check(out)`` must hold."""
    best = {name: np.inf for name in runs}
    for _ in range(repeats):
        for name, (fn, check) in runs.items():
            t = time.process_time()
            out = fn()
            best[name] = min(best[name], time.process_time() - t)
            if not check(out):
                raise AssertionError(f"{name}: outputs differ from the recorded ones")
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True)
    ap.add_argument("--log", required=True)
    ap.add_argument("--matches", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    base = Path(args.base)
    log = read_radar_log(args.log)
    cfg = tunnel.TunnelSlamConfig()
    sensor = RadarSensorModel.from_meta(log.sensor, source=log.source)

    masks, problems = [], []
    mask0, exh0 = follow.FollowerFilter.mask, csm._exhaustive

    def rec_mask(self, pts, cov, pose):
        out = mask0(self, pts, cov, pose)
        masks.append((np.array(pts), np.array(cov), np.array(pose), out.copy()))
        return out

    def rec_exh(prob, cutoff):
        out = exh0(prob, cutoff)
        if len(problems) < args.matches:
            lean = csm._Problem(**{**prob.__dict__, "levels": [prob.levels[0].copy()]})
            problems.append((lean, cutoff, out))
        return out

    follow.FollowerFilter.mask, csm._exhaustive = rec_mask, rec_exh
    try:
        slam = tunnel.replay_log(log, cfg)
    finally:
        follow.FollowerFilter.mask, csm._exhaustive = mask0, exh0
    del slam
    in_view = tunnel.TunnelRadarSlam(cfg, sensor, log.mount_xyt, rail=log.rail)._robot_points_in_view

    old_follow = _load(base / "frontends" / "follow.py", "_base_follow")
    old_csm = _load(base / "frontends" / "csm.py", "_base_csm")
    old_tunnel = _load(base / "fgslam" / "slam" / "tunnel.py", "_base_tunnel")
    report = {}

    def follower(mod):
        def run():
            f = mod.FollowerFilter(mod.FollowerConfig(**cfg.matching.follower.__dict__), in_view=in_view)
            return [f.mask(p, c, q) for p, c, q, _ in masks]
        return run, lambda outs: all(np.array_equal(o, m[3]) for o, m in zip(outs, masks))

    report["follower filter (per scan)"] = (_best({"base": follower(old_follow), "new": follower(follow)},
                                                  args.repeats), len(masks))

    scans = []
    for k in range(log.n_scans):
        a, b = int(log.scan_starts[k]), int(log.scan_starts[k + 1])
        scans.append((log.range[a:b], log.azimuth[a:b], log.rcs[a:b], sensor.azimuth_sigma(log.azimuth[a:b])))
    gate = tunnel.ShadowGateConfig()
    ref = [old_tunnel._shadowed_one_scan(*s, old_tunnel.ShadowGateConfig()) if len(s[0]) else None for s in scans]

    def shadow(mod, g):
        def run():
            return [mod._shadowed_one_scan(*s, g) if len(s[0]) else None for s in scans]
        return run, lambda outs: all((o is None and r is None) or np.array_equal(o, r) for o, r in zip(outs, ref))

    report["shadow gate (per scan)"] = (_best({"base": shadow(old_tunnel, old_tunnel.ShadowGateConfig()),
                                               "new": shadow(tunnel, gate)}, args.repeats), len(scans))

    def exhaustive(mod):
        def run():
            return [mod._exhaustive(p, c) for p, c, _ in problems]
        return run, lambda outs: all(all(np.array_equal(x, y) for x, y in zip(o, r[2])) for o, r in zip(outs, problems))

    report["exhaustive window scores (per match)"] = (_best({"base": exhaustive(old_csm), "new": exhaustive(csm)},
                                                            args.repeats), len(problems))

    print("| kernel | calls | base (us per call) | this tree (us per call) | base / this | outputs |")
    print("|---|---|---|---|---|---|")
    for name, (best, n) in report.items():
        print(f"| {name} | {n} | {best['base'] * 1e6 / n:.1f} | {best['new'] * 1e6 / n:.1f} | "
              f"{best['base'] / best['new']:.2f}x | identical |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
