"""Bad inputs through the CLI: how many give a clean one-line error, a traceback, a hang, or a wrong success.

    python benchmarks/bench_bad_inputs.py [--repo CHECKOUT] [--timeout 120] [--jobs 2] [--only SUBSTRING]

Every case builds a broken input from small valid seed inputs (simulated with the checkout under test: a 2 m
tunnel, seed 0; a 6-rotation lake, seed 7; a hallway log, seed 1; a hand-written CARMEN log; the bundled g2o example)
and runs one ``python -m fgslam ...`` command on it in a subprocess (``PYTHONPATH=CHECKOUT``), with a timeout.
Outcomes:

* ``clean``: exit code 1 and stderr is one line ``fgslam <command>: error: ...``;
* ``internal``: one line from the CLI's last-resort handler (``internal error``), i.e. an unexpected exception;
* ``traceback``: a Python traceback on stderr;
* ``hang``: the timeout expired;
* ``wrong success``: exit 0 on an input that is clearly bad;
* ``warned``: exit 0 with a ``warning`` on stderr (accepted, but the user is told; e.g. a meta.yaml without counts);
* ``other``: any other non-zero exit (e.g. several lines of output);
* cases marked ``good`` are valid inputs that must succeed (``ok``) -- a gzip CARMEN log without ``.gz`` etc.

Prints a table and writes the per-case outcomes as JSON (``--json``). Takes ~10 min on a loaded 2-core machine.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import gzip
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]

BILLION_LAUGHS = "\n".join(
    ["a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    + [f"{chr(98 + i)}: &{chr(98 + i)} [" + ", ".join([f"*{chr(97 + i)}"] * 9) + "]" for i in range(8)]
) + "\n"


@dataclass
class Case:
    name: str
    build: Callable[[Path, dict], list[str]]  # (case dir, seeds) -> argv after "python -m fgslam"
    good: bool = False  # a valid input that must succeed


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst) if src.is_dir() else shutil.copy(src, dst)
    return dst


def _edit(path: Path, fn: Callable[[str], str]) -> None:
    path.write_text(fn(path.read_text(encoding="utf-8")), encoding="utf-8")


def _png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk
            + struct.pack(">I", zlib.crc32(chunk) & 0xFFFFFFFF))


# ------------------------------------------------------------------ cases
def radar(mutate: Callable[[Path], None], *extra: str, frontend: str = "odometry"):
    def build(d: Path, seeds: dict) -> list[str]:
        log = _copy(seeds["tunnel"], d / "log")
        mutate(log)
        return ["run", str(log), "--out", str(d / "out"), "--frontend", frontend, "--quiet", *extra]
    return build


def radar_config(text: str, frontend: str = "odometry"):
    def build(d: Path, seeds: dict) -> list[str]:
        (d / "cfg.yaml").write_text(text, encoding="utf-8")
        return ["run", str(seeds["tunnel"]), "--out", str(d / "out"), "--frontend", frontend, "--quiet",
                "--config", str(d / "cfg.yaml")]
    return build


def meta_sub(old: str, new: str):
    return lambda log: _edit(log / "meta.yaml", lambda s: s.replace(old, new, 1))


def det_rows(fn: Callable[[list[str]], list[str]]):
    return lambda log: _edit(log / "detections.csv", lambda s: "\n".join(fn(s.splitlines())) + "\n")


def det_cell(col: str, value: str, row: int = 5):
    def fn(lines: list[str]) -> list[str]:
        head = lines[0].split(",")
        cells = lines[row].split(",")
        cells[head.index(col)] = value
        lines[row] = ",".join(cells)
        return lines
    return det_rows(fn)


def polar(mutate: Callable[[Path], None], *extra: str):
    def build(d: Path, seeds: dict) -> list[str]:
        log = _copy(seeds["lake"], d / "log")
        mutate(log)
        return ["run", str(log), "--out", str(d / "out"), "--quiet", *extra]
    return build


def hallway(mutate: Callable[[Path], None]):
    def build(d: Path, seeds: dict) -> list[str]:
        log = _copy(seeds["hallway"], d / "log")
        mutate(log)
        return ["run", str(log), "--out", str(d / "out"), "--quiet"]
    return build


CARMEN_LINES = ["PARAM robot_front_laser_max 50.0 nohost 0.0"] + [
    f"FLASER 5 {' '.join(str(2.0 + 0.01 * k + 0.1 * b) for b in range(5))} {0.1 * k:.2f} 0.0 0.0 {0.1 * k:.2f} 0.0 0.0 "
    f"{1000.0 + k:.2f} nohost {1000.0 + k:.2f}"
    for k in range(40)
]


def carmen(lines_fn: Callable[[list[str]], list[str]] | None = None, *, gz: bool = False, name: str = "log.log"):
    def build(d: Path, seeds: dict) -> list[str]:
        lines = list(CARMEN_LINES) if lines_fn is None else lines_fn(list(CARMEN_LINES))
        data = ("\n".join(lines) + "\n").encode("latin-1")
        path = d / name
        path.write_bytes(gzip.compress(data) if gz else data)
        return ["run", str(path), "--out", str(d / "out"), "--quiet"]
    return build


def graph(text_fn: Callable[[str], str] | None = None, suffix: str = ".g2o", raw: bytes | None = None):
    def build(d: Path, seeds: dict) -> list[str]:
        path = d / f"graph{suffix}"
        if raw is not None:
            path.write_bytes(raw)
        else:
            path.write_text(text_fn(seeds["g2o"].read_text()), encoding="utf-8")
        return ["graph", "optimize", str(path), "--out", str(d / "out"), "--quiet"]
    return build


def _replace_line(prefix: str, new: str):
    def fn(text: str) -> str:
        lines = text.splitlines()
        i = next(k for k, line in enumerate(lines) if line.startswith(prefix))
        lines[i] = new
        return "\n".join(lines) + "\n"
    return fn


def evaluate(est_fn: Callable[[Path, dict], Path]):
    def build(d: Path, seeds: dict) -> list[str]:
        return ["eval", str(est_fn(d, seeds)), str(seeds["tunnel"] / "groundtruth.tum")]
    return build


def _tum_with(line: str):
    def fn(d: Path, seeds: dict) -> Path:
        lines = (seeds["tunnel"] / "groundtruth.tum").read_text().splitlines()
        lines[3] = line
        (d / "est.tum").write_text("\n".join(lines) + "\n")
        return d / "est.tum"
    return fn


def _incomplete_run(d: Path, seeds: dict) -> Path:
    run = d / "run"
    run.mkdir()
    shutil.copy(seeds["tunnel"] / "groundtruth.tum", run / "trajectory.tum")
    (run / "trajectory.tum").write_text("".join((run / "trajectory.tum").read_text().splitlines(True)[:40]))
    (run / "config.yaml").write_text("frontend: csm\n")
    return run / "trajectory.tum"


def _tum_dir(d: Path, seeds: dict) -> Path:
    (d / "est.tum").mkdir()
    return d / "est.tum"


def sweep(text: str):
    def build(d: Path, seeds: dict) -> list[str]:
        (d / "sweep.yaml").write_text(text, encoding="utf-8")
        return ["sweep", str(d / "sweep.yaml"), "--out", str(d / "out"), "--serial", "--quiet"]
    return build


def bag(setup: Callable[[Path], Path]):
    def build(d: Path, seeds: dict) -> list[str]:
        return ["import", "bag", str(setup(d)), "--topic", "/radar", "--out", str(d / "out"), "--quiet"]
    return build


def _ros2_no_metadata(d: Path) -> Path:
    (d / "bag").mkdir()
    (d / "bag" / "bag_0.db3").write_bytes(b"SQLite format 3\x00" + b"\x00" * 200)
    return d / "bag"


def _garbage_bag(d: Path) -> Path:
    (d / "x.bag").write_bytes(b"#ROSBAG V2.0\n" + os.urandom(300))
    return d / "x.bag"


def _out_is_log(d: Path, seeds: dict) -> list[str]:
    log = _copy(seeds["tunnel"], d / "log")
    return ["run", str(log), "--out", str(log), "--force", "--frontend", "odometry", "--quiet"]


def _out_inside_log(d: Path, seeds: dict) -> list[str]:
    log = _copy(seeds["tunnel"], d / "log")
    return ["run", str(log), "--out", str(log / "res"), "--frontend", "odometry", "--quiet"]


def _out_contains_log(d: Path, seeds: dict) -> list[str]:
    (d / "o").mkdir()
    log = _copy(seeds["tunnel"], d / "o" / "log")
    return ["run", str(log), "--out", str(d / "o"), "--force", "--frontend", "odometry", "--quiet"]


def _half(lines: list[str]) -> list[str]:
    return lines[: len(lines) // 2]


def _polar_bomb(log: Path) -> None:
    first = sorted((log / "radar").glob("*.png"))[0]
    first.write_bytes(_png_header(20000, 20000))


def _polar_garbage_png(log: Path) -> None:
    sorted((log / "radar").glob("*.png"))[2].write_bytes(os.urandom(500))


def _polar_huge_stamp(log: Path) -> None:
    p = sorted((log / "radar").glob("*.png"))[-1]
    p.rename(p.with_name("9" * 30 + ".png"))


def _rm(name: str):
    return lambda log: (log / name).unlink()


def _to_dir(name: str):
    def fn(log: Path) -> None:
        (log / name).unlink()
        (log / name).mkdir()
    return fn


def _bytes_into(name: str, at_line: int = 3):
    def fn(log: Path) -> None:
        lines = (log / name).read_bytes().splitlines(True)
        lines[at_line] = lines[at_line].rstrip(b"\n") + b"\xff\xfe\n"
        (log / name).write_bytes(b"".join(lines))
    return fn


def _meta_cut(log: Path) -> None:
    text = (log / "meta.yaml").read_text()
    (log / "meta.yaml").write_text(text[: text.index("rail:") + len("rail:\n  point:\n")])


def _meta_cut_before_rail(log: Path) -> None:
    text = (log / "meta.yaml").read_text()
    (log / "meta.yaml").write_text(text[: text.index("rail:")])


CASES: list[Case] = [
    # ---- radar log: encodings, YAML, types
    Case("radar/meta non-UTF-8", radar(_bytes_into("meta.yaml"))),
    Case("radar/detections non-UTF-8", radar(_bytes_into("detections.csv", 7))),
    Case("radar/meta billion laughs", radar(lambda log: _edit(log / "meta.yaml", lambda s: s + BILLION_LAUGHS))),
    Case("radar/meta python tag", radar(lambda log: _edit(log / "meta.yaml", lambda s: s + "evil: !!python/object/apply:os.system [echo hi]\n"))),
    Case("radar/meta rate_hz abc", radar(meta_sub("rate_hz: 17.0", "rate_hz: abc"))),
    Case("radar/meta rate_hz negative", radar(meta_sub("rate_hz: 17.0", "rate_hz: -3"))),
    Case("radar/meta mount list", radar(meta_sub("  mount:\n    x: 0.0\n    y: 0.0\n    yaw: 1.5707963267948966", "  mount: [1, 2]"))),
    Case("radar/meta mount yaw text", radar(meta_sub("yaw: 1.5707963267948966", "yaw: left"))),
    Case("radar/meta range_sigma negative", radar(meta_sub("range_sigma: 0.1", "range_sigma: -0.1"), frontend="csm")),
    Case("radar/meta max_range 0", radar(meta_sub("max_range: 70.0", "max_range: 0"), frontend="csm")),
    Case("radar/meta fov negative", radar(meta_sub("fov_deg: 120.0", "fov_deg: -120"), frontend="csm")),
    Case("radar/meta azimuth_sigma ragged", radar(meta_sub("  - - 45.0\n    - 1.0", "  - - 45.0"), frontend="csm")),
    Case("radar/meta sensor a list", radar(lambda log: _edit(log / "meta.yaml", lambda s: s.replace("sensor:\n", "sensor: [1]\nold_sensor:\n", 1)))),
    Case("radar/meta truncated in the rail", radar(_meta_cut)),
    Case("radar/meta truncated before the rail", radar(_meta_cut_before_rail)),
    Case("radar/meta empty", radar(lambda log: (log / "meta.yaml").write_text(""))),
    # ---- radar log: detections.csv
    Case("radar/detections truncated half", radar(det_rows(_half))),
    Case("radar/detections cut mid-row", radar(lambda log: (log / "detections.csv").write_bytes((log / "detections.csv").read_bytes()[:-37]))),
    Case("radar/detections header only", radar(det_rows(lambda lines: lines[:1]))),
    Case("radar/detections field 200 kB", radar(det_cell("rcs", "1" * 200_000))),
    Case("radar/detections scan 1e30", radar(det_cell("scan", "1" + "0" * 30, row=-1))),
    Case("radar/detections scan 2^63", radar(det_cell("scan", str(2 ** 63), row=-1))),
    Case("radar/detections scan 1e9 (no poses)", radar(lambda log: (det_cell("scan", "1000000000", row=-1)(log), (log / "odometry.tum").unlink(), (log / "groundtruth.tum").unlink()))),
    Case("radar/detections azimuth 100 rad", radar(det_cell("azimuth", "100.0"))),
    Case("radar/detections rcs inf", radar(det_cell("rcs", "inf"))),
    Case("radar/detections rcs nan", radar(det_cell("rcs", "nan"))),
    Case("radar/detections doppler inf", radar(det_cell("doppler", "-inf"))),
    Case("radar/detections range negative", radar(det_cell("range", "-2.0"))),
    Case("radar/detections NUL byte", radar(lambda log: (log / "detections.csv").write_bytes((log / "detections.csv").read_bytes().replace(b"\n", b"\n\x00", 1)))),
    # ---- radar log: trajectories
    Case("radar/odometry.tum a directory", radar(_to_dir("odometry.tum"))),
    Case("radar/groundtruth.tum a directory", radar(_to_dir("groundtruth.tum"))),
    Case("radar/odometry pose nan", radar(lambda log: _edit(log / "odometry.tum", lambda s: s.replace(s.splitlines()[4], "nan " + " ".join(s.splitlines()[4].split()[1:]))))),
    Case("radar/odometry non-UTF-8", radar(_bytes_into("odometry.tum"))),
    # ---- radar: --config
    Case("config/use_rail 'false'", radar_config("use_rail: 'false'\n")),
    Case("config/use_rail 1", radar_config("use_rail: 1\n")),
    Case("config/start_sigma_xyt short", radar_config("start_sigma_xyt: [0.1]\n")),
    Case("config/start_sigma_xyt text", radar_config("start_sigma_xyt: [a, b, c]\n")),
    Case("config/billion laughs", radar_config(BILLION_LAUGHS)),
    Case("config/alias", radar_config("x: &s [0.1, 0.1, 0.1]\nstart_sigma_xyt: *s\n")),
    Case("config/non-UTF-8", lambda d, s: (radar_config("")(d, s), (d / "cfg.yaml").write_bytes(b"use_rail: \xff\n"))[0]),
    Case("config/a list", radar_config("- 1\n- 2\n")),
    Case("config/frontend unknown", radar_config("frontend: magic\n")),
    # ---- outputs
    Case("out/equal to the log (--force)", _out_is_log),
    Case("out/inside the log", _out_inside_log),
    Case("out/containing the log (--force)", _out_contains_log),
    # ---- polar log
    Case("polar/meta non-UTF-8", polar(_bytes_into("meta.yaml"))),
    Case("polar/meta azimuths abc", polar(meta_sub("azimuths: 360", "azimuths: abc"))),
    Case("polar/meta range_resolution 0", polar(meta_sub("range_resolution: 1.0", "range_resolution: 0"))),
    Case("polar/meta billion laughs", polar(lambda log: _edit(log / "meta.yaml", lambda s: s + BILLION_LAUGHS))),
    Case("polar/PNG decompression bomb", polar(_polar_bomb)),
    Case("polar/PNG garbage", polar(_polar_garbage_png)),
    Case("polar/PNG stamp 1e30", polar(_polar_huge_stamp)),
    Case("polar/gps.csv non-numeric", polar(lambda log: _edit(log / "gps.csv", lambda s: s.replace("\n", "\nabc,1,2,1\n", 2)))),
    Case("polar/gyro.csv non-UTF-8", polar(_bytes_into("gyro.csv"))),
    Case("polar/odometry.tum a directory", polar(_to_dir("odometry.tum"))),
    # ---- hallway log
    Case("hallway/measurements non-UTF-8", hallway(_bytes_into("measurements.csv", 5))),
    Case("hallway/measurements truncated half", hallway(lambda log: _edit(log / "measurements.csv", lambda s: "\n".join(_half(s.splitlines())) + "\n"))),
    Case("hallway/meta steps_per_rev abc", hallway(meta_sub("steps_per_rev: 514", "steps_per_rev: abc"))),
    Case("hallway/meta scanner list", hallway(meta_sub("scanner:\n", "scanner: [1, 2]\nold_scanner:\n"))),
    Case("hallway/meta billion laughs", hallway(lambda log: _edit(log / "meta.yaml", lambda s: s + BILLION_LAUGHS))),
    Case("hallway/scene.yaml non-UTF-8", hallway(_bytes_into("scene.yaml", 1))),
    # ---- CARMEN
    Case("carmen/valid", carmen(), good=True),
    Case("carmen/gzip without .gz", carmen(gz=True, name="laser.log"), good=True),
    Case("carmen/beam count 1e30", carmen(lambda ls: ls[:5] + ["FLASER 1" + "0" * 30 + " 1 2 3"] + ls[5:])),
    Case("carmen/beam count 1e9", carmen(lambda ls: ls[:5] + ["FLASER 1000000000 1 2 3"] + ls[5:])),
    Case("carmen/range nan", carmen(lambda ls: ls[:5] + [ls[5].replace("FLASER 5 ", "FLASER 5 nan ", 1).replace(" ", " ", 1)] + ls[6:])),
    Case("carmen/pose inf", carmen(lambda ls: ls[:5] + [ls[5].split(" 0.0 0.0 ")[0].rsplit(" ", 1)[0] + " inf 0.0 0.0 " + ls[5].split(" 0.0 0.0 ", 1)[1]] + ls[6:])),
    Case("carmen/non-UTF-8 hostname", carmen(lambda ls: ls[:5] + [ls[5].replace("nohost", "n\xffhost")] + ls[6:]), good=True),
    Case("carmen/no FLASER lines", carmen(lambda ls: ls[:1] + ["ODOM 0 0 0 0 0 0 1.0 nohost 1.0"])),
    # ---- g2o / TORO
    Case("g2o/vertex id 1e30", graph(_replace_line("VERTEX_SE2 1 ", "VERTEX_SE2 1" + "0" * 30 + " 1 0 0"))),
    Case("g2o/edge id 2^70", graph(lambda s: s + f"EDGE_SE2 0 {2 ** 70} 1 0 0 1 0 0 1 0 1\n")),
    Case("g2o/vertex nan", graph(_replace_line("VERTEX_SE2 1 ", "VERTEX_SE2 1 nan 0 0"))),
    Case("g2o/information negative", graph(lambda s: s + "EDGE_SE2 0 1 1 0 0 -1 0 0 -1 0 -1\n")),
    Case("g2o/non-UTF-8", graph(raw=b"VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\xff\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n")),
    Case("g2o/binary garbage", graph(raw=os.urandom(2000))),
    Case("toro/vertex id 1e30", graph(lambda s: "VERTEX2 0 0 0 0\nVERTEX2 1" + "0" * 30 + " 1 0 0\nEDGE2 0 1" + "0" * 30 + " 1 0 0 1 0 1 1 0 0\n", suffix=".graph")),
    # ---- eval
    Case("eval/TUM a directory", evaluate(_tum_dir)),
    Case("eval/incomplete results folder", evaluate(_incomplete_run)),
    Case("eval/TUM inf", evaluate(_tum_with("1.0 inf 0 0 0 0 0 1"))),
    Case("eval/TUM non-UTF-8", lambda d, s: (evaluate(_tum_with("1.0 0 0 0 0 0 0 1"))(d, s), (d / "est.tum").write_bytes((d / "est.tum").read_bytes().replace(b"\n", b"\xff\n", 3)))[0]),
    # ---- sweep
    Case("sweep/billion laughs", sweep("logs: [x]\n" + BILLION_LAUGHS)),
    Case("sweep/grid 10^30 points", sweep("simulate: {scene: tunnel, seeds: [0], length: 2.0}\ngrid:\n"
                                          + "".join(f"  p{i}: [{', '.join(str(v) for v in range(1000))}]\n" for i in range(10)))),
    Case("sweep/non-UTF-8", lambda d, s: (sweep("")(d, s), (d / "sweep.yaml").write_bytes(b"name: \xff\n"))[0]),
    # ---- import bag
    Case("bag/ROS 2 folder without metadata.yaml", bag(_ros2_no_metadata)),
    Case("bag/garbage ROS 1 bag", bag(_garbage_bag)),
]


# ------------------------------------------------------------------ running
def make_seeds(repo: Path, work: Path, timeout: float) -> dict:
    env = {**os.environ, "PYTHONPATH": str(repo)}
    work.mkdir(parents=True, exist_ok=True)
    seeds = {"tunnel": work / "tunnel", "lake": work / "lake", "hallway": work / "hallway", "g2o": work / "example.g2o"}
    cmds = {
        "tunnel": ["simulate", "tunnel", str(seeds["tunnel"]), "--length", "2", "--seed", "0"],
        "lake": ["simulate", "lake", str(seeds["lake"]), "--rotations", "6", "--seed", "7", "--quiet"],
        "hallway": ["simulate", "hallway", str(seeds["hallway"]), "--seed", "1", "--quiet"],
    }
    for name, argv in cmds.items():
        if not (seeds[name] / "meta.yaml").is_file():
            subprocess.run([sys.executable, "-m", "fgslam", *argv], env=env, check=True, capture_output=True,
                           timeout=10 * timeout, cwd=work)
    shutil.copy(repo / "fgslam" / "data" / "example_posegraph.g2o", seeds["g2o"])
    return seeds


def classify(proc: subprocess.CompletedProcess | None, good: bool) -> str:
    if proc is None:
        return "hang"
    err = proc.stderr.strip()
    if "Traceback (most recent call last)" in err:
        return "traceback"
    if good:
        return "ok" if proc.returncode == 0 else "wrong refusal"
    if proc.returncode == 0:
        return "warned" if "warning" in err else "wrong success"
    lines = [line for line in err.splitlines() if line.strip()]
    if proc.returncode == 1 and len(lines) == 1 and lines[0].startswith("fgslam"):
        return "internal" if "internal error" in lines[0] else "clean"
    return "other"


def run_case(case: Case, repo: Path, seeds: dict, root: Path, timeout: float) -> dict:
    d = root / case.name.replace("/", "__").replace(" ", "_")
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    argv = case.build(d, seeds)
    env = {**os.environ, "PYTHONPATH": str(repo), "FGSLAM_DEBUG": "0"}
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "fgslam", *argv], env=env, capture_output=True, text=True,
                              timeout=timeout, cwd=d, errors="replace")
    except subprocess.TimeoutExpired:
        proc = None
    outcome = classify(proc, case.good)
    last = ""
    if proc is not None:
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        last = lines[-1][:240] if lines else ""
    return {"case": case.name, "outcome": outcome, "seconds": round(time.perf_counter() - t0, 1),
            "exit": None if proc is None else proc.returncode, "stderr": last}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repo", default=str(REPO), help="checkout to test (its fgslam is imported)")
    ap.add_argument("--work", default=None, help="scratch folder (seed inputs are kept there and reused)")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds per case before it counts as a hang")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", default=None, help="run only cases whose name contains this")
    ap.add_argument("--json", default=None, help="write per-case outcomes here")
    args = ap.parse_args(argv)
    repo = Path(args.repo).resolve()
    work = Path(args.work or tempfile.mkdtemp(prefix="fgslam-bad-inputs-")).resolve()
    work.mkdir(parents=True, exist_ok=True)
    seeds = make_seeds(repo, work / "seeds", args.timeout)
    cases = [c for c in CASES if args.only is None or args.only in c.name]
    with cf.ThreadPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(lambda c: run_case(c, repo, seeds, work / "cases", args.timeout), cases))
    for r in results:
        print(f"{r['outcome']:>14}  {r['case']:<42} {r['seconds']:>6.1f}s  {r['stderr'][:150]}")
    kinds = ["clean", "internal", "traceback", "hang", "wrong success", "warned", "other"]
    bad = [r for r, c in zip(results, cases) if not c.good]
    good = [r for r, c in zip(results, cases) if c.good]
    counts = {k: sum(r["outcome"] == k for r in bad) for k in kinds}
    print(f"\nbad inputs tried {len(bad)}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    print(f"good inputs tried {len(good)}: ok {sum(r['outcome'] == 'ok' for r in good)}, "
          f"refused/failed {sum(r['outcome'] != 'ok' for r in good)}")
    if args.json:
        Path(args.json).write_text(json.dumps({"repo": str(repo), "counts": counts, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
