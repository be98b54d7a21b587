"""Time `import_bag` on the real ARS430 bags in ../shared/data (detection lists, ROS 1).

Run: python benchmarks/bench_rosbag_import.py [--repeat 3]
Prints one row per bag: messages, scans, detections kept/dropped, best wall time and detections per second.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from fgslam.io.rosbag import import_bag

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "radar_conti_ars430_watonomous_bags"
TOPIC = "/unfiltered_radar_packet_1"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print("| bag | messages | scans | detections kept | dropped (> 250 m) | best time (s) | detections/s |")
    print("|---|---|---|---|---|---|---|")
    for bag in sorted(DATA.glob("*.bag")):
        best = float("inf")
        for _ in range(args.repeat):
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                res = import_bag(bag, TOPIC, Path(tmp) / "log")
                best = min(best, time.perf_counter() - t0)
        total = res.n_detections + res.n_dropped_range + res.n_dropped_invalid
        print(f"| {bag.name} | {res.n_messages} | {res.n_scans} | {res.n_detections} | {res.n_dropped_range} | "
              f"{best:.2f} | {total / best:,.0f} |")


if __name__ == "__main__":
    main()
