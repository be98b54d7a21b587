"""Peak resident memory of each phase of ``fgslam run LOG`` (csm, rail + odometry), in one process.

    PYTHONPATH=$PWD python benchmarks/mem_phases.py LOG OUT [--config CFG] [--every 1000] [--stream] [--trim]
        [--as-run]

Phases: read the log (``--stream``: check it with ``open_radar_log``, detections left on disk, as ``fgslam run``), the online replay (resident memory sampled every ``--every`` scans, with the object's
per-scan storage), ``finish()``, then each writer of ``write_radar_outputs`` in its order. The peak of a phase is
VmHWM after resetting it (``/proc/self/clear_refs``) at the start of the phase, so each line is the highest
resident memory reached inside that phase. Linux only. Prints one JSON document.

``--as-run``: the flow of ``fgslam run`` itself: the log opened with ``open_radar_log``, the replay by
``fgslam.drivers.tunnel.run_log`` (its object freed by the collection there; no per-scan samples), the malloc
trim of ``write_radar_outputs`` before the map build and its ``write_maps`` (map build and the three map files in
one phase: the PGMs are written while the grids are read), so the phases' starting RSS are those of the real run.

``--trace SNAPSHOT`` (with ``--as-run``): ``tracemalloc`` from the start of the replay; after it (and its collection
and trim) the snapshot of what the replay left allocated is dumped to SNAPSHOT (compare two lengths with
``--diff A B``), and the JSON gets glibc's heap statistics (``mallinfo2``: bytes in use, free but held), the Python
objects by type, and the sizes of the result's held arrays and of the backend (live factors, iSAM2's factor slots,
frozen poses); snapshots are also dumped while the replay runs, at 40 %, 70 % and 100 % of the scans
(``SNAPSHOT.<scans>``: what the online object accumulates between two of them). Tracing slows the replay ~2x;
its RSS is not the untraced run's.

    python benchmarks/mem_phases.py --diff A.snap B.snap [--top 25]   # what B holds more than A, by line
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import sys
import time
from collections import Counter
from pathlib import Path


def _status(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return float(line.split()[1]) / 1024.0  # MB
    return float("nan")


def _reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text("5")


class Phases:
    def __init__(self):
        self.rows: list[dict] = []
        self._name = None

    def start(self, name: str) -> None:
        _reset_peak()
        self._name, self._rss0, self._t0 = name, _status("VmRSS"), time.process_time()

    def stop(self, **extra) -> None:
        self.rows.append({"phase": self._name, "rss_before_mb": round(self._rss0, 1),
                          "peak_mb": round(_status("VmHWM"), 1), "rss_after_mb": round(_status("VmRSS"), 1),
                          "cpu_s": round(time.process_time() - self._t0, 2), **extra})
        print(json.dumps(self.rows[-1]), file=sys.stderr, flush=True)


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                              "fsmblks", "uordblks", "fordblks", "keepcost")]


def heap_stats() -> dict:
    """glibc's ``mallinfo2()`` in MB: ``in_use`` (malloc'd and not freed: main arena + mmapped blocks), ``free_held``
    (freed but kept inside the arena: fragmentation the trim cannot give back), ``mmapped``; {} elsewhere."""
    try:
        fn = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return {}
    fn.restype = _Mallinfo2
    m = fn()
    mb = 2.0**-20
    return {"arena_mb": round(m.arena * mb, 1), "in_use_mb": round((m.uordblks + m.hblkhd) * mb, 1),
            "free_held_mb": round(m.fordblks * mb, 1), "mmapped_mb": round(m.hblkhd * mb, 1)}


def held_by_result(res) -> dict:
    """Bytes of the arrays the replay's result holds (MB) and the backend's sizes."""
    b = res.backend
    out = {"trajectory_mb": round((res.trajectory.stamps.nbytes + res.trajectory.poses_xyt.nbytes) / 2**20, 2),
           "per_scan_s_mb": round(res.per_scan_s.nbytes / 2**20, 2),
           "weights_mb": round(res.weights.nbytes / 2**20, 2) if res.weights.base is None else 0.0}
    if b is not None:
        out.update({"live_factors": b.n_factors, "isam_factor_slots": int(b.isam.getFactorsUnsafe().size()),
                    "isam_variables": int(b.isam.getLinearizationPoint().size()), "poses": b.n_poses,
                    "frozen_poses": int(b.frozen_indices.size), "records": len(b._records),
                    "frozen_mb": round((b._frozen_idx.nbytes + b._frozen_xyt.nbytes + b._frozen_cov.nbytes) / 2**20, 2),
                    "rebases": b.n_rebases})
    return out


def object_counts(top: int = 15) -> dict:
    """The ``top`` Python object types by count (gc-tracked objects)."""
    return dict(Counter(type(o).__name__ for o in gc.get_objects()).most_common(top))


def diff(a: str, b: str, top: int) -> None:
    """Print what snapshot ``b`` holds more than ``a`` (tracemalloc, grouped by the allocating line)."""
    import tracemalloc

    sa, sb = tracemalloc.Snapshot.load(a), tracemalloc.Snapshot.load(b)
    total_a = sum(s.size for s in sa.statistics("filename"))
    total_b = sum(s.size for s in sb.statistics("filename"))
    print(f"traced total: {total_a / 2**20:.2f} MB -> {total_b / 2**20:.2f} MB")
    for st in sb.compare_to(sa, "lineno")[:top]:
        fr = st.traceback[0]
        print(f"{st.size_diff / 2**20:+8.2f} MB {st.count_diff:+8d} blocks  now {st.size / 2**20:7.2f} MB  "
              f"{fr.filename.split('site-packages/')[-1]}:{fr.lineno}")


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--diff":
        dp = argparse.ArgumentParser()
        dp.add_argument("--diff", nargs=2, required=True)
        dp.add_argument("--top", type=int, default=25)
        a = dp.parse_args()
        diff(*a.diff, a.top)
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("out")
    ap.add_argument("--config", default=None)
    ap.add_argument("--every", type=int, default=1000)
    ap.add_argument("--stream", action="store_true", help="open_radar_log (detections on disk), as fgslam run")
    ap.add_argument("--trim", action="store_true", help="glibc malloc_trim(0) after finish(), as a phase")
    ap.add_argument("--as-run", action="store_true", help="the replay by run_log and the trim before the map, as fgslam run")
    ap.add_argument("--trace", default=None, help="tracemalloc snapshot of what the replay left (with --as-run)")
    args = ap.parse_args()
    if args.trace and not args.as_run:
        ap.error("--trace needs --as-run")

    from fgslam.config import from_dict, load_yaml
    from fgslam.drivers import tunnel as drv
    from fgslam.io.radarlog import open_radar_log, read_radar_log, write_detection_blocks
    from fgslam.drivers.memory import release_free_memory
    from fgslam.outputs import prepare_output_dir
    from fgslam.slam.tunnel import TunnelSlamConfig

    ph = Phases()
    base = _status("VmRSS")
    cfg = from_dict(TunnelSlamConfig, load_yaml(args.config), "config") if args.config else TunnelSlamConfig()
    stream = args.stream or args.as_run
    ph.start("check log (open_radar_log)" if stream else "read log")
    log = open_radar_log(args.log) if stream else read_radar_log(args.log)
    ph.stop(scans=log.n_scans, detections=log.n_detections)

    extra: dict = {}
    if args.as_run:
        if args.trace:
            import tracemalloc

            tracemalloc.start(8)
            _snapshot_during_replay(log, args.trace, (0.4, 0.7, 1.0))
        ph.start("replay (run_log)")
        res = drv.run_log(log, cfg)
        ph.stop()
        release_free_memory()
        extra = {"after_replay_rss_mb": round(_status("VmRSS"), 1), "heap": heap_stats(), "held": held_by_result(res)}
        if args.trace:
            snap = tracemalloc.take_snapshot()
            tracemalloc.stop()
            snap.dump(args.trace)
            extra["traced_mb"] = round(sum(s.size for s in snap.statistics("filename")) / 2**20, 2)
            del snap
            gc.collect()
            extra["objects"] = object_counts()
        print(json.dumps(extra), file=sys.stderr, flush=True)
    else:
        res = _replay(ph, log, cfg, args.every)
    if args.trim:
        ph.start("malloc_trim(0)")
        trimmed = release_free_memory()
        ph.stop(trimmed=trimmed)

    out = prepare_output_dir(args.out, True)
    traj = res.trajectory
    ph.start("trajectory.tum")
    drv.write_tum_trajectory_file(out / "trajectory.tum", traj)
    ph.stop()
    if args.as_run:
        release_free_memory()  # as write_radar_outputs, before the map
    if args.as_run:  # as write_radar_outputs: map.pgm / hits.pgm written while the grids are read
        ph.start("maps (build + map.pgm + hits.pgm + map.png)")
        drv.write_maps(out, log, traj, res.weights, cfg.map, res.frontend.value)
        ph.stop(cells=_pgm_cells(out / "map.pgm"))
    else:
        ph.start("maps (build)")
        images = drv.map_images(log, traj, res.weights, cfg.map)
        ph.stop(cells=int(images.spec.width * images.spec.height))
        ph.start("map.pgm + hits.pgm + map.png")
        drv.write_map_images(out, images, traj, log.groundtruth, res.frontend.value)
        del images
        ph.stop()
    ph.start("detections.csv")
    added = {"class": res.classes, "weight": res.weights}
    write_detection_blocks(out / "detections.csv", (*log.names, *added), log.column_blocks(added))
    ph.stop()
    ph.start("graph.g2o")
    if res.backend is not None:
        drv._write_graph(out / "graph.g2o", res.backend)
    ph.stop()
    print(json.dumps({"log": args.log, "baseline_rss_mb": round(base, 1), "phases": ph.rows, **extra}, indent=1))


def _snapshot_during_replay(log, stem: str, fractions: tuple[float, ...]) -> None:
    """Dump a tracemalloc snapshot to ``STEM.<scan>`` when the replay takes scan ``int(f * n_scans) - 1`` of each
    ``f`` in ``fractions`` (the online object alive: what it accumulates between two of them). Wraps the log's
    ``scan_detections`` generator on the instance; the replay itself is unchanged."""
    import tracemalloc

    marks = {max(0, int(f * log.n_scans) - 1) for f in fractions}
    scans = log.scan_detections

    def wrapped():
        for k, item in enumerate(scans()):
            if k in marks:
                tracemalloc.take_snapshot().dump(f"{stem}.{k + 1}")
                print(json.dumps({"snapshot_at_scan": k + 1, "rss_mb": round(_status("VmRSS"), 1)}),
                      file=sys.stderr, flush=True)
            yield item

    object.__setattr__(log, "scan_detections", wrapped)  # a frozen dataclass: on this instance only


def _pgm_cells(path: Path) -> int:
    with path.open("rb") as fh:
        _, w, h = fh.readline(), *fh.readline().split()
    return int(w) * int(h)


def _replay(ph: Phases, log, cfg, every: int):
    """The replay scan by scan (RSS sampled every ``every`` scans), then ``finish()``, as two phases."""
    from fgslam.slam.tunnel import TunnelRadarSlam
    from frontends.sensor import RadarSensorModel

    ph.start("replay (add_scan)")
    sensor = RadarSensorModel.from_meta(log.sensor, source=log.source)
    slam = TunnelRadarSlam(cfg, sensor, log.mount_xyt, rail=log.rail, keep_map=False)  # as replay_log
    odo = log.odometry.poses_xyt
    samples = []
    for k, (r, a, q, d) in enumerate(log.scan_detections()):
        slam.add_scan(log.scan_stamps[k], r, a, q, d, odo[k])
        if (k + 1) % every == 0:
            samples.append((k + 1, round(_status("VmRSS"), 1)))
    ph.stop(rss_every=samples)
    ph.start("finish()")
    res = slam.finish()
    ph.stop()
    return res


if __name__ == "__main__":
    main()
