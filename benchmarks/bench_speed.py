"""Benchmark: the whole ``fgslam run`` command and the online replay, this checkout against a baseline checkout,
measured in the same run (simulated tunnels; the Intel CARMEN log).

    PYTHONPATH=$PWD python benchmarks/bench_speed.py --base /tmp/speed_base --log /tmp/speed/t50 \
        --intel ../shared/data/carmen_corrected_logs_radish/intel-corrected.log.gz --lengths 50 200 \
        --out benchmarks/results/speed.json

``--base DIR``: a checkout of the baseline (e.g. ``git archive main | tar -x -C /tmp/speed_base``). Each tree runs in
its own subprocess (``PYTHONPATH`` = that tree), alternating base / this one ``--repeats`` times; the minimum over
repeats is kept. Per tree:

- **whole command**: ``python -m fgslam run LOG --out ... --force --quiet`` (wall, and CPU = user + sys of the
  child), and the same command once more in-process with its phases timed in CPU (``time.process_time``): imports
  (``fgslam.cli`` + the radar runner), reading the log, the pipeline (``run_log``) and each writer
  (grids, map_server files, map.png, detections.csv, graph.g2o, the rest), and inside the pipeline the follower
  filter (``FollowerFilter.mask``), the matcher (``CorrelativeScanMatcher.match``) and ``Backend.update``;
- **online replay** (``benchmarks/bench_online.py --lengths L --variants segments``, the tree's own copy: the default
  configuration): CPU per ``add_scan`` call
  p50 / p99 and throughput as a multiple of real time, in CPU time;
- **Intel**: ``fgslam run`` on the first ``--intel-scans`` scans of the CARMEN log (wall and CPU).

On a shared machine the wall times follow the other jobs' load; read the CPU columns and the ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_PHASES = r"""
import json, sys, time
T = time.process_time
c0 = T()
import fgslam.cli
from fgslam.cli import run_radar
from fgslam.drivers import tunnel as drv
imports = T() - c0
ph = {"imports": imports}
def wrap(mod, name, label):
    f = getattr(mod, name, None)
    if f is None:  # a function only one of the compared trees has
        return
    def g(*a, **k):
        t = T()
        try:
            return f(*a, **k)
        finally:
            ph[label] = ph.get(label, 0.0) + T() - t
    setattr(mod, name, g)
wrap(run_radar, "open_radar_log", "read log")
wrap(run_radar, "run_log", "pipeline")
wrap(run_radar, "write_radar_outputs", "outputs")
wrap(drv, "map_images", "grids")  # the map build before the block-by-block writers (older trees)
wrap(drv, "write_maps", "grids")  # since then: the build and the map.pgm / hits.pgm writing
wrap(drv, "write_map_server", "map_server files")
wrap(drv, "write_map_png", "map.png")
wrap(drv, "write_detection_blocks", "detections.csv")
wrap(drv, "_write_graph", "graph.g2o")
import fgslam.backend, frontends.csm, frontends.follow
wrap(frontends.follow.FollowerFilter, "mask", "pipeline: follower filter")
wrap(frontends.csm.CorrelativeScanMatcher, "match", "pipeline: CSM match")
wrap(fgslam.backend.Backend, "update", "pipeline: backend update")
log_dir, out = sys.argv[1], sys.argv[2]
rc = fgslam.cli.main(["run", log_dir, "--out", out, "--force", "--quiet"])
from fgslam.io.radarlog import read_radar_log
log = read_radar_log(log_dir)
ph["outputs: rest"] = ph["outputs"] - sum(ph.get(k, 0.0) for k in
                                          ("grids", "map_server files", "map.png", "detections.csv", "graph.g2o"))
print(json.dumps({"rc": rc, "phases_cpu_s": ph, "duration_s": float(log.scan_stamps[-1] - log.scan_stamps[0]),
                  "scans": int(log.n_scans)}))
"""


def _child_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _run(tree: str, argv: list[str], pyc: str | None = None) -> tuple[float, float, str, str]:
    """Wall, CPU (user + sys), stdout and stderr of ``python argv`` run in ``tree``; with ``pyc`` (a folder) the
    bytecode is cached there (``PYTHONPYCACHEPREFIX``, ``PYTHONDONTWRITEBYTECODE`` unset), as for an installed
    package."""
    env = {**os.environ, "PYTHONPATH": tree}
    if pyc is not None:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = pyc
    c0, w0 = _child_cpu(), time.perf_counter()
    out = subprocess.run([sys.executable, *argv], cwd=tree, env=env, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - w0, _child_cpu() - c0
    if out.returncode != 0:
        raise RuntimeError(f"{tree}: {' '.join(argv)} failed:\n{out.stderr[-2000:]}")
    return wall, cpu, out.stdout, out.stderr


# top-level packages reported on their own by -X importtime (the rest is "other": the standard library, PIL, yaml..)
_GROUPS = ("fgslam", "frontends", "numpy", "scipy", "numba", "llvmlite", "gtsam", "PIL", "yaml", "cffi",
           "pycparser", "charset_normalizer")


def import_times(stderr: str) -> dict:
    """Self time (s) of every import ``python -X importtime`` reported, summed per top-level package."""
    out = {g: 0.0 for g in (*_GROUPS, "other")}
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "self [us]" in line:
            continue
        self_us, _, name = line[len("import time:"):].split("|")
        top = name.strip().split(".")[0]
        out[top if top in out else "other"] += int(self_us) / 1e6
    out["total"] = sum(out.values())
    return out


def measure(tree: str, args, tmp: Path) -> dict:
    r: dict = {}
    cmd = ["-m", "fgslam", "run", args.log, "--out", str(tmp / "cmd"), "--force", "--quiet"]
    wall, cpu, _, _ = _run(tree, cmd)
    r["command"] = {"wall_s": wall, "cpu_s": cpu}
    if args.pyc:
        pyc = str(tmp.parent / f"pyc_{Path(tree).name}")
        _run(tree, cmd, pyc=pyc)  # writes the bytecode (first time) / keeps it warm
        wall, cpu, _, _ = _run(tree, cmd, pyc=pyc)
        r["command_pyc"] = {"wall_s": wall, "cpu_s": cpu}
    if args.command_only:
        return r
    _, _, _, err = _run(tree, ["-X", "importtime", *cmd])
    r["importtime_s"] = import_times(err)
    _, cpu, out, _ = _run(tree, ["-c", _PHASES, args.log, str(tmp / "phases")])
    r["phases"] = json.loads(out.strip().splitlines()[-1])
    r["phases"]["cpu_s"] = cpu
    for length in args.lengths:
        js = tmp / f"online_{length:g}.json"
        _run(tree, ["benchmarks/bench_online.py", "--lengths", f"{length:g}", "--variants", "segments", "--out", str(js)])
        run = json.loads(js.read_text())["runs"][f"{length:g} m segments"]
        r[f"online_{length:g}"] = {k: run[k] for k in ("scans", "duration_s", "cpu_p50_ms", "cpu_p99_ms",
                                                      "cpu_keyframe_p99_ms", "cpu_s", "cpu_x_real_time",
                                                      "wall_s", "x_real_time", "error_x", "ate")}
    if args.intel:
        cfg = tmp / "intel.yaml"
        cfg.write_text(f"max_scans: {args.intel_scans}\n")
        wall, cpu, _, _ = _run(tree, ["-m", "fgslam", "run", args.intel, "--config", str(cfg), "--out",
                                   str(tmp / "intel"), "--force", "--quiet"])
        r["intel"] = {"scans": args.intel_scans, "wall_s": wall, "cpu_s": cpu}
    return r


def _untimed(obj):
    """report.json without what measures time (``timings``, ``*_s``, ``*seconds``)."""
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items()
                if k != "timings" and not k.endswith("_s") and not k.endswith("seconds")}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


def identity(trees: dict[str, str], item: str, tmp: Path) -> dict:
    """``fgslam run LOG [--frontend F]`` (``item`` = ``LOG`` or ``LOG:F``) in both trees; per output file, whether
    the bytes are equal (report.json: equal without its timings)."""
    log, _, frontend = item.partition(":")
    outs = {}
    for name, tree in trees.items():
        outs[name] = tmp / f"identity_{name}_{len(list(tmp.iterdir()))}"
        _run(tree, ["-m", "fgslam", "run", log, "--out", str(outs[name]), "--quiet",
                    *(["--frontend", frontend] if frontend else [])])
    base, new = outs["base"], outs["new"]
    files = sorted({p.name for p in base.iterdir()} | {p.name for p in new.iterdir()})
    same = {}
    for f in files:
        a, b = base / f, new / f
        if not (a.exists() and b.exists()):
            same[f] = False
        elif f == "report.json":
            same[f] = _untimed(json.loads(a.read_text())) == _untimed(json.loads(b.read_text()))
        else:
            same[f] = a.read_bytes() == b.read_bytes()
    return {"log": log, "frontend": frontend or "(default)", "files": same, "all_equal": all(same.values())}


def _best(runs: list[dict]) -> dict:
    """Per leaf over repeats: the minimum time, the maximum multiple of real time, the first run's other values."""
    out: dict = {}
    for key, val in runs[0].items():
        vals = [r[key] for r in runs]
        if isinstance(val, dict):
            out[key] = _best(vals)
        elif not isinstance(val, float) or key in ("duration_s", "error_x", "ate"):
            out[key] = val
        else:
            out[key] = max(vals) if key.endswith("x_real_time") else min(vals)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="checkout of the baseline")
    ap.add_argument("--log", required=True, help="a simulated tunnel log directory for the whole command")
    ap.add_argument("--lengths", type=float, nargs="*", default=[50.0], help="online replays (m), 0 or more")
    ap.add_argument("--intel", default=None, help="the Intel CARMEN log (optional)")
    ap.add_argument("--intel-scans", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=1, help="timed repeats per tree (0: only --identity)")
    ap.add_argument("--pyc", action="store_true",
                    help="also time the command with a bytecode cache (as an installed package has)")
    ap.add_argument("--command-only", action="store_true",
                    help="time only the command (and --pyc): no -X importtime, phases, online replay or Intel run")
    ap.add_argument("--identity", nargs="*", default=[], metavar="LOG[:FRONTEND]",
                    help="compare the outputs of both trees byte for byte on these runs")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    here = str(Path(__file__).resolve().parents[1])
    trees = {"base": str(Path(args.base).resolve()), "new": here}
    runs: dict[str, list] = {"base": [], "new": []}
    with tempfile.TemporaryDirectory(prefix="bench_speed_") as tmpdir:
        checks = [identity(trees, item, Path(tmpdir)) for item in args.identity]
        for c in checks:
            print(f"identity {c['log']} --frontend {c['frontend']}: "
                  f"{'all equal' if c['all_equal'] else 'DIFFERENT'} {json.dumps(c['files'])}", flush=True)
        for rep in range(args.repeats):
            for name, tree in trees.items():
                tmp = Path(tmpdir) / f"{name}{rep}"
                tmp.mkdir()
                runs[name].append(measure(tree, args, tmp))
                print(f"repeat {rep} {name}: {json.dumps(runs[name][-1])}", flush=True)
    if not args.repeats:
        if args.out:
            Path(args.out).write_text(json.dumps({"trees": trees, "identity": checks}, indent=1) + "\n")
        return 0 if all(c["all_equal"] for c in checks) else 1
    best = {name: _best(r) for name, r in runs.items()}
    result = {"log": args.log, "repeats": args.repeats, "trees": trees, "best": best, "runs": runs,
              "identity": checks}
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    b, n = best["base"], best["new"]
    print(f"whole command CPU {b['command']['cpu_s']:.2f} -> {n['command']['cpu_s']:.2f} s "
          f"({b['command']['cpu_s'] / n['command']['cpu_s']:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
