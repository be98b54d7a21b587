"""Import of a real Continental ARS430 bag, checked against an independent decode of the raw ROS 1 bytes.

The decode here reads the serialised ``ars430_ros_publisher/RadarPacket`` payload with numpy/struct, by the
layout in the bag's own message definition (SOURCE.md), without rosbags' deserialiser or type system.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from fgslam.io.radarlog import read_radar_log
from fgslam.io.rosbag import BagImportConfig, import_bag

BAG = "radar_conti_ars430_watonomous_bags/side_to_side_movement.bag"
TOPIC = "/unfiltered_radar_packet_1"
DET_FIELDS = ("posX", "posY", "posZ", "VrelRad", "AzAng", "ElAng", "RCS", "RangeVar", "VrelRadVar", "AzAngVar",
              "ElAngVar", "SNR")


def _decode_packet(raw: bytes) -> tuple[int, int, dict[str, np.ndarray]]:
    """ROS 1 serialisation: Header{uint32 seq, time{uint32,uint32}, string}, uint8 EventID, uint32 TimeStamp,
    uint32 MeasurementCounter, float32 Vambig, float32 CenterFrequency, uint32 n, n * 12 float32."""
    seq, sec, nsec, flen = struct.unpack_from("<IIII", raw, 0)
    off = 16 + flen
    event_id, _stamp, counter, _vambig, _cf, n = struct.unpack_from("<BIIffI", raw, off)
    off += 1 + 4 + 4 + 4 + 4 + 4
    table = np.frombuffer(raw, dtype="<f4", count=12 * n, offset=off).reshape(n, 12).astype(float)
    assert off + 48 * n == len(raw), "payload length does not match the RadarPacket layout"
    assert (sec, nsec) == (0, 0)  # SOURCE.md: header stamps are always zero
    return counter, event_id, {name: table[:, i] for i, name in enumerate(DET_FIELDS)}


def _independent(path):
    from rosbags.rosbag1 import Reader  # container access only: raw payload bytes and record times

    packets = []
    with Reader(path) as reader:
        conns = [c for c in reader.connections if c.topic == TOPIC]
        for _conn, t_ns, raw in reader.messages(connections=conns):
            counter, _event, det = _decode_packet(bytes(raw))
            packets.append((t_ns, counter, det))
    return packets


@pytest.fixture(scope="module")
def ars430(shared_data, tmp_path_factory):
    path = shared_data / BAG
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    out = tmp_path_factory.mktemp("ars430") / "log"
    result = import_bag(path, TOPIC, out, BagImportConfig())
    return result, read_radar_log(out), _independent(path)


def test_ars430_matches_independent_decode(ars430):
    result, log, packets = ars430
    # cycles: runs of equal MeasurementCounter, timed by their first packet's record time
    counters = np.array([p[1] for p in packets])
    first = np.concatenate([[True], counters[1:] != counters[:-1]])
    cycle_of_packet = np.cumsum(first) - 1
    cycle_t = np.array([p[0] for p in packets])[first] * 1e-9
    det = {k: np.concatenate([p[2][k] for p in packets]) for k in DET_FIELDS}
    cycle = np.repeat(cycle_of_packet, [len(p[2]["posX"]) for p in packets])
    rng = np.hypot(det["posX"], det["posY"])
    assert len(rng) == 60489  # SOURCE.md table
    assert rng.max() > 400.0  # outliers far beyond the 250 m datasheet range (413 m in this bag)
    keep = rng <= 250.0
    assert result.n_detections == int(keep.sum()) and result.n_dropped_range == int((~keep).sum())
    assert result.n_messages == len(packets)

    nonempty = np.unique(cycle[keep])
    assert log.n_scans == len(nonempty)
    np.testing.assert_allclose(log.scan_stamps, cycle_t[nonempty], rtol=0, atol=1e-6)
    sizes = np.bincount(cycle[keep], minlength=len(cycle_t))[nonempty]
    np.testing.assert_array_equal(log.scan_sizes(), sizes)
    np.testing.assert_allclose(log.range, rng[keep], rtol=1e-6)
    # azimuth counter-clockwise positive: the driver's AzAng has the opposite sign
    np.testing.assert_allclose(log.azimuth, -det["AzAng"][keep], atol=2e-5)
    np.testing.assert_allclose(log.rcs, det["RCS"][keep], atol=1e-3)
    np.testing.assert_allclose(log.doppler, det["VrelRad"][keep], atol=1e-5)
    np.testing.assert_allclose(log.extra["snr"], det["SNR"][keep], atol=1e-5)
    # sensor block: ARS430, gate recorded, a cycle rate near the ~36 ms packet spacing
    assert log.sensor["model"] == "ARS430" and log.sensor["max_range"] == 250.0
    assert 20.0 < log.rate_hz < 35.0
    assert np.median(log.range) == pytest.approx(np.median(rng[keep]))


def test_ars430_no_gate_keeps_outliers(shared_data, tmp_path):
    path = shared_data / BAG
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    res = import_bag(path, TOPIC, tmp_path / "log", BagImportConfig(max_range=float("inf")))
    assert res.n_detections == 60489 and res.n_dropped_range == 0
    assert read_radar_log(tmp_path / "log").range.max() > 400.0
