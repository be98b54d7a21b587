"""Peak resident memory of ``fgslam simulate tunnel`` and of a whole ``fgslam run`` per tunnel length (issue 16).

    PYTHONPATH=$PWD python benchmarks/bench_memory.py --lengths 50 500 2000 5000 [--seed 2] [--work /tmp/memory/bench]
        [--config CFG.yaml] [--json OUT.json] [--tree DIR] [--reuse-logs]

For each length: ``fgslam simulate tunnel LOG --seed S --length L`` (simulated, straight, the given seed), then
``fgslam run LOG --out OUT --quiet`` (csm, rail + odometry, the defaults unless ``--config``), each in its own
subprocess. Per process: peak resident memory (``ru_maxrss`` of that child from ``os.wait4``), wall time and CPU
time (user + system), and the RSS sampled every 2 s (``rss_mb_samples``, to see it during the replay); for the
run also the scans, detections, Error_X / RMSE_Y from its report.json and the
map's cells (``map.pgm``; the map build holds ``--map-bytes-per-cell`` B per cell, 5 since map.pgm / hits.pgm are
written block by block, 7 with the uint16 counts before that, 11 before those: output-sized, O(area)) and the peak minus those bytes, and the memory per scan above the peak of a tiny run (``--base-length``, default 5 m: the interpreter, numpy, GTSAM,
matplotlib and numba's compiled code). Times are on a shared machine: label them "loaded". ``--tree DIR`` measures
another checkout's ``fgslam run`` (run from that folder, so ``python -m`` imports it): e.g. ``git archive main | tar
-x -C /tmp/base`` for a before/after table measured in one session.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


def measured(cmd: list[str], log_file: Path, sample_s: float = 2.0, root: Path = ROOT) -> dict:
    """Run ``cmd`` (output into ``log_file``) and return its peak RSS (MB), wall and CPU seconds: the rusage of
    that child alone (``os.wait4``), not of every child of this script; and its RSS sampled every ``sample_s``
    seconds (``rss_mb_samples``: [seconds since start, MB])."""
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    samples = []
    with log_file.open("w") as fh:
        proc = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, cwd=root)  # -m: cwd first
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            rss = _rss_mb(proc.pid)
            if rss is not None:
                samples.append([round(time.perf_counter() - t0, 1), round(rss, 1)])
            time.sleep(sample_s)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{log_file.read_text()[-2000:]}")
    return {"peak_rss_mb": round(ru.ru_maxrss / 1024.0, 1), "cpu_s": round(ru.ru_utime + ru.ru_stime, 1),
            "wall_s": round(wall, 1), "rss_mb_samples": samples}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", type=float, nargs="+", default=[50.0, 500.0, 2000.0, 5000.0])
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--base-length", type=float, default=5.0)
    ap.add_argument("--work", default="/tmp/memory/bench")
    ap.add_argument("--config", default=None, help="--config for fgslam run (overrides of the tunnel config)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--tree", default=str(ROOT), help="the fgslam checkout whose `fgslam run` is measured (e.g. a "
                    "`git archive` of main, for a before/after table in one session); default: this one")
    ap.add_argument("--reuse-logs", action="store_true", help="simulate a log only if it is not in --work yet")
    ap.add_argument("--map-bytes-per-cell", type=float, default=MAP_BYTES_PER_CELL,
                    help="bytes per map cell of the measured tree's map build (11 for trees before the uint16 counts)")
    args = ap.parse_args()
    tree = Path(args.tree).resolve()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    py = [sys.executable, "-m", "fgslam"]
    rows = []
    for length in [args.base_length, *args.lengths]:
        log = work / f"tunnel_seed{args.seed}_{length:g}m"
        if args.reuse_logs and (log / "meta.yaml").exists():
            sim = {"peak_rss_mb": None, "cpu_s": None, "wall_s": None, "reused": True}
        else:
            sim = measured([*py, "simulate", "tunnel", str(log), "--seed", str(args.seed), "--length",
                            f"{length:g}", "--force"], work / f"simulate_{length:g}m.txt")
        out = work / f"run_seed{args.seed}_{length:g}m_{tree.name}"
        cmd = [*py, "run", str(log), "--out", str(out), "--quiet", "--force"]
        if args.config:
            cmd += ["--config", args.config]
        run = measured(cmd, work / f"run_{length:g}m_{tree.name}.txt", root=tree)
        report = json.loads((out / "report.json").read_text())
        m = report.get("metrics", {})
        cells = _pgm_cells(out / "map.pgm")
        run["map_cells"] = cells
        run["map_mb"] = round(args.map_bytes_per_cell * cells / 2**20, 1)
        run["peak_minus_map_mb"] = round(run["peak_rss_mb"] - run["map_mb"], 1)
        row = {"length_m": length, "seed": args.seed, "scans": report["counts"]["scans"],
               "detections": report["counts"]["detections"], "simulate": sim, "run": run,
               "error_x": m.get("error_x"), "rmse_y": m.get("rmse_y"), "config": args.config, "tree": str(tree)}
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k not in ("simulate", "run")}
                         | {"run_peak_rss_mb": run["peak_rss_mb"], "run_cpu_s": run["cpu_s"]}), flush=True)
    base = rows[0]
    for r in rows[1:]:
        extra = r["run"]["peak_rss_mb"] - base["run"]["peak_rss_mb"]
        r["run"]["mb_per_1000_scans_above_base"] = round(1000.0 * extra / max(r["scans"] - base["scans"], 1), 2)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    print("| tunnel (simulated, seed %d) | scans | detections | simulate: peak RSS / CPU / wall | run: peak RSS | "
          "map cells (x %g B) | peak minus map | run CPU / wall | MB per 1000 scans above the %g m run | Error_X |"
          % (args.seed, args.map_bytes_per_cell, args.base_length))
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        s, u = r["simulate"], r["run"]
        sim = "reused" if s.get("reused") else f"{s['peak_rss_mb']:.0f} MB / {s['cpu_s']:.0f} s / {s['wall_s']:.0f} s"
        print(f"| {r['length_m']:g} m | {r['scans']} | {r['detections']} | {sim} | {u['peak_rss_mb']:.1f} MB | "
              f"{u['map_cells']:,} ({u['map_mb']:.1f} MB) | {u['peak_minus_map_mb']:.1f} MB | {u['cpu_s']:.0f} s / "
              f"{u['wall_s']:.0f} s | {u.get('mb_per_1000_scans_above_base', '-')} | {r['error_x']:.3f} m |")


# bytes per map cell while the map outputs are built (fgslam.grid.RayMap with unit weights): two uint16 count grids
# (int32 only once a cell could pass 65,535 samples) and the grey image of map.png (map.pgm / hits.pgm are written
# block by block); 7 while the occupancy and hits images were whole, 11 before the uint16 counts (two int32 grids).
# Output-sized: proportional to the tunnel's area, not the scans
MAP_BYTES_PER_CELL = 5


def _pgm_cells(path: Path) -> int:
    """Width x height of a binary PGM (map.pgm)."""
    with path.open("rb") as fh:
        fields: list[bytes] = []
        while len(fields) < 3:
            line = fh.readline()
            fields += line.split(b"#")[0].split()
    return int(fields[1]) * int(fields[2])


if __name__ == "__main__":
    main()
