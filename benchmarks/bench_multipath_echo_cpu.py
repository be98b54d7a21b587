"""CPU time of the faint-echo test against the shadow gate at 50 / 200 / 500 m (simulated default scene, seed 0).

    PYTHONPATH=$PWD python benchmarks/bench_multipath_echo_cpu.py

``time.process_time`` (best of 3) of ``faint_echoes`` and of ``shadowed_by_stronger`` (the baseline, same data, same
run) on the ground-truth poses' cells; per 1000 detections constant = linear in the run.
"""
import time, numpy as np, sys
from frontends.multipath import MultipathConfig, faint_echoes, shadowed_by_stronger, scattering_signature, sensor_poses, world_points, classify_detections
from frontends.sensor import RadarSensorModel
from frontends.sim.tunnel import default_config, simulate_tunnel
for L in (50.0, 200.0, 500.0):
    log = simulate_tunnel(default_config(0, length=L)).log
    m = RadarSensorModel.from_meta(log.sensor)
    sen = sensor_poses(log.groundtruth.poses_xyt, log.mount_xyt)
    sig = scattering_signature(log.scan, world_points(log.scan, log.range, log.azimuth, sen), sen, 0.2)
    sa = m.azimuth_sigma(log.azimuth)
    best = []
    for f in (lambda: shadowed_by_stronger(log.scan, log.range, log.azimuth, log.rcs, sa, 3.0, 2.0, 0.5, 0.0),
              lambda: faint_echoes(log.scan, log.range, log.azimuth, log.rcs, sa, sig.cell, MultipathConfig())):
        ts = []
        for _ in range(3):
            t = time.process_time(); f(); ts.append(time.process_time() - t)
        best.append(min(ts))
    print(f"{L:g} m: {log.n_detections} detections; shadow gate CPU {best[0]:.3f} s, echo test CPU {best[1]:.3f} s, "
          f"echo per 1k detections {1000*best[1]/log.n_detections:.4f} s", flush=True)
