"""Velodyne pcaps through velodyne-decoder: a VLP-16 capture written here packet by packet (the
manual's layout: 12 blocks of 32 returns, 2 mm units, azimuth in 0.01 deg, product id 0x22)
reads as rotations of points at the ranges sent, with times within each sweep; Ouster's pcaps
are not taken for Velodyne's."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from support.pcaps import write_pcap

from soar_client.velodyne import RecordingError, VelodyneRecording, is_velodyne_pcap

OUSTER = Path(__file__).resolve().parents[1] / "data" / "ouster" / "OS-1-128_v2.3.0_1024x10_lb_n1.pcap"


def _vlp16(path: Path, rotations: int = 2, dist_m: float = 10.0) -> Path:
    packets, az, t_us = [], 0.0, 0
    for _ in range(75 * rotations + 1):  # 75 packets a turn at 10 Hz (12 blocks of 0.4 deg)
        blocks = b""
        for _ in range(12):
            returns = struct.pack("<HB", round(dist_m / 0.002), 50) * 32
            blocks += struct.pack("<HH", 0xEEFF, round(az * 100) % 36000) + returns
            az = (az + 0.4) % 360
        payload = blocks + struct.pack("<IBB", t_us, 0x37, 0x22)
        t_us += 1327
        packets.append((1000 + t_us / 1e6, payload))
    return write_pcap(path, packets)


def test_a_vlp16_capture_reads_as_rotations_with_times(tmp_path: Path) -> None:
    pytest.importorskip("velodyne_decoder")
    path = _vlp16(tmp_path / "vlp16.pcap")
    assert is_velodyne_pcap(path) and not is_velodyne_pcap(OUSTER)
    frames = list(VelodyneRecording(path).frames())
    assert len(frames) >= 1
    stamp, scan = frames[0]
    # A turn is 75 packets of 384 returns; the decoder cuts turns at a firing, not a packet.
    assert abs(len(scan.points) - 75 * 12 * 32) <= 2 * 384 and stamp > 1000
    np.testing.assert_allclose(np.linalg.norm(scan.points, axis=1), 10.0, atol=0.01)
    assert scan.times is not None and scan.times.min() == 0.0 and 0.09 < scan.times.max() < 0.11


def test_replay_and_read_frame_take_it_and_an_ouster_pcap_is_not_one(tmp_path: Path) -> None:
    pytest.importorskip("velodyne_decoder")
    from soar.data.recording import read_frame
    from soar_client.replay import read_recording

    path = _vlp16(tmp_path / "v.pcap")
    scans = read_recording(path)
    assert len(scans) >= 1 and scans[0].pose is None
    np.testing.assert_array_equal(read_frame(path, 0).points, scans[0].points)
    with pytest.raises(RecordingError, match="not a Velodyne pcap"):
        VelodyneRecording(OUSTER)


def test_a_velodyne_pcap_builds_with_a_trajectory_by_time(tmp_path: Path) -> None:
    """A pcap has no poses: `soar map build --recording` takes them from a TUM trajectory."""
    pytest.importorskip("velodyne_decoder")
    from soar.data.base import DatasetError
    from soar.data.fromlog import prepare_recording
    from soar.data.native import NativeSequence
    from soar.data.sequence import open_sequence

    path = _vlp16(tmp_path / "v.pcap", rotations=5)
    with pytest.raises(DatasetError, match="--trajectory"):
        open_sequence(path)
    stamps = open_sequence(path, need_poses=False).timestamps
    assert len(stamps) >= 4 and np.all(np.diff(stamps) > 0.05)
    rows = [f"{t:.6f} {2.0 * k:.1f} 0 1.5 0 0 0 1" for k, t in enumerate(stamps)]  # 2 m a rotation
    (tmp_path / "tum.txt").write_text("\n".join(rows) + "\n")
    summary = prepare_recording(path, tmp_path / "rec", tmp_path / "tum.txt", map_share=0.5, refine=False)
    assert summary["frames"]["01"] + summary["frames"]["02"] == len(stamps)
    test = NativeSequence(tmp_path / "rec" / "02")
    np.testing.assert_allclose(test.poses[:, 0, 3], 2.0 * np.arange(summary["frames"]["01"], len(stamps)))
    assert len(test.load_points(0)) > 0


@pytest.mark.parametrize("suffix", [".bag", ".mcap", ".db3"])
def test_a_bag_of_velodyne_packets_reads_a_frame_a_scan_message(tmp_path: Path, suffix: str) -> None:
    """velodyne_driver's bags: a velodyne_msgs/VelodyneScan of one turn's packets a message,
    decoded by velodyne-decoder (the model from its packets) into the same points as the pcap's,
    with the bag's own message types or, where it carries none, the reader's."""
    pytest.importorskip("velodyne_decoder")
    pytest.importorskip("rosbags")
    from rosbags.typesys import get_types_from_msg
    from support.bags import Messages, write_messages

    from soar_client.rosbag import VELODYNE, VELODYNE_MSGS, BagRecording
    from soar_client.udp_pcap import payloads

    pcap = _vlp16(tmp_path / "v.pcap", rotations=3)
    m = Messages(ros1=suffix == ".bag")
    m.store.register({k: v for n, d in VELODYNE_MSGS.items() for k, v in get_types_from_msg(d, n).items()})
    packet, scan = m.t["velodyne_msgs/msg/VelodynePacket"], m.t[VELODYNE]
    sent = [(t, np.frombuffer(p, np.uint8)) for t, p in payloads(pcap)]
    msgs = []
    for k in range(0, len(sent) - 75, 75):  # a turn a message, as velodyne_driver publishes them
        turn = [packet(m.header(t, "velodyne").stamp, data) for t, data in sent[k : k + 75]]
        msgs.append(("/velodyne_packets", sent[k][0], scan(m.header(sent[k][0], "velodyne"), turn)))
    bag = BagRecording(write_messages(tmp_path / f"v{suffix}", m.store, msgs))
    assert bag.cloud_topic == "/velodyne_packets" and len(bag) == len(msgs) == 3
    frames = list(bag.frames())
    for f in frames:
        assert len(f.scan.points) == 75 * 12 * 32 and f.scan.times is not None
        np.testing.assert_allclose(np.linalg.norm(f.scan.points, axis=1), 10.0, atol=0.01)
    ours = np.concatenate([f.scan.points for f in frames])
    pcap_points = np.concatenate([s.points for _, s in VelodyneRecording(pcap).frames()])[: len(ours)]
    np.testing.assert_allclose(ours, pcap_points, atol=1e-6)  # packet by packet, the same points
