"""Livox pcaps (`soar_client.livox`): captures written here packet by packet in the SDKs' packed layouts
(SDK1's LivoxEthPacket: version 5, slot, id, rsvd, u32 err_code, timestamp_type, data_type, u64 timestamp,
then LivoxRawPoint / LivoxExtendRawPoint / LivoxDual- and TripleExtendRawPoint; SDK2's
LivoxLidarEthernetPacket: version 0, u16 length, time_interval, dot_num, udp_cnt, frame_cnt, data_type,
time_type, 12 reserved, u32 crc32, u64 timestamp, then CartesianHigh/Low or DoubleEcho points), with IMU
packets and another UDP payload mixed in, read as frames of frame_s of the points and times sent; other
vendors' pcaps are not taken for Livox nor a Livox one for theirs; a cut or corrupt one is an error."""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from support.pcaps import write_pcap

from soar_client import livox
from soar_client.hesai import is_hesai_pcap
from soar_client.livox import LivoxRecording, RecordingError, is_livox_pcap
from soar_client.velodyne import is_velodyne_pcap

OUSTER = Path(__file__).resolve().parents[1] / "data" / "ouster" / "OS-1-128_v2.3.0_1024x10_lb_n1.pcap"
sys.path.insert(0, str(Path(__file__).parent))
from test_hesai_reader import _xt16  # noqa: E402  (the real XT16 rotation)
from test_velodyne_reader import _vlp16  # noqa: E402  (the Velodyne capture its test writes)

# name: SDK, data type, records a packet, echoes a record, point interval ns, one echo's struct, unit (m)
CASES = {
    "mid40-cartesian": (1, 0, 100, 1, 10000, "iiiB", 0.001),
    "avia-extended": (1, 2, 96, 1, 4167, "iiiBB", 0.001),
    "avia-dual": (1, 4, 48, 2, 4167, "iiiBB", 0.001),
    "avia-triple": (1, 7, 30, 3, 4167, "iiiBB", 0.001),
    "mid360-high": (2, 1, 96, 1, 5000, "iiiBB", 0.001),
    "mid360-low": (2, 2, 96, 1, 5000, "hhhBB", 0.01),
    "hap-dual": (2, 0x11, 48, 2, 2500, "iiiBB", 0.001),
}
T0 = 123_456_789_000_000  # the sensor's clock at the capture's start, ns
IMU = struct.pack("<6f", 0.01, 0.0, 0.0, 0.0, 0.0, 1.0)


def _packet(case: str, ts: int, body: bytes, gps: bool = False) -> bytes:
    sdk, kind, n, _, dt, _, _ = CASES[case]
    if sdk == 2:  # time_interval: the packet's span in 0.1 us
        head = (0, 36 + len(body), n * dt // 100, n, 0, 0, kind, 0, bytes(12), 0, ts)
        return struct.pack("<BHHHHBBB12sIQ", *head) + body
    stamp = struct.pack("<Q", ts)
    if gps:  # PPS+GPS: UTC year (from 2000), month, day, hour, then microseconds in the hour
        stamp = bytes([24, 5, 17, ts // 3_600_000_000_000 % 24]) + struct.pack(
            "<I", ts // 1000 % 3_600_000_000
        )
    return struct.pack("<BBBBIBB", 5, 0, 1, 0, 0, 3 if gps else 0, kind) + stamp + body


def _imu(case: str, ts: int) -> bytes:
    if CASES[case][0] == 1:
        return struct.pack("<BBBBIBBQ", 5, 0, 1, 0, 0, 0, 6, ts) + IMU
    return struct.pack("<BHHHHBBB12sIQ", 0, 60, 0, 1, 0, 0, 0, 0, bytes(12), 0, ts) + IMU


def _capture(path: Path, case: str, segments=((T0, 0.35),), gps: bool = False):
    """A capture of ``case``'s packets over each (sensor start ns, seconds) segment, an IMU packet after
    every 10th and a PTP-like payload after the first; and the whole frames expected: (points m, times s)."""
    _, _, n, echoes, dt, fmt, unit = CASES[case]
    packets, groups, g, host, size = [], {}, 0, 1000.0, n * echoes
    pack = struct.Struct("<" + fmt * size).pack
    for s, (start, seconds) in enumerate(segments):
        count = int(seconds * 1e9 / (n * dt))
        g0 = g + np.arange(count * size).reshape(count, size)
        g += count * size
        v = np.stack([3000 + g0 % 4000, g0 % 2001 - 1000, g0 % 301 - 150], -1) * (g0 % 11 != 0)[..., None]
        cols = [v, np.full((count, size, 1), 40)] + (
            [np.zeros((count, size, 1), int)] if len(fmt) == 5 else []
        )
        rows = np.concatenate(cols, -1).reshape(count, -1).tolist()
        keep, xyz, fired = np.any(v != 0, axis=-1), v * unit, np.arange(size) // echoes * dt
        for k in range(count):
            ts = start + k * n * dt
            host += n * dt * 1e-9
            packets.append((host, _packet(case, ts, pack(*rows[k]), gps)))
            if k % 10 == 9:
                packets.append((host, _imu(case, ts)))
            if len(packets) == 1:
                packets.append((host, b"\x00\x02\x00\x2c" + bytes(40)))  # a PTP sync: not Livox
            times = (ts // 1000 * 1000 if gps else ts) + fired
            group = groups.setdefault((s, (ts - start) // 100_000_000), [])
            group.append((xyz[k][keep[k]], times[keep[k]], host))
    frames = []
    for key in list(groups)[:-1]:  # the last is cut short by the capture's end
        xyz, t, stamps = zip(*groups[key], strict=True)
        t_all = np.concatenate(t)
        frames.append((stamps[0], np.concatenate(xyz), (t_all - t_all.min()) * 1e-9))
    return write_pcap(path, packets), frames


@pytest.mark.parametrize("case", [*CASES, "avia-gps"])
def test_each_layout_reads_as_frames_of_the_points_and_times_sent(tmp_path: Path, case: str) -> None:
    gps = case == "avia-gps"
    path, want = _capture(tmp_path / "livox.pcap", "avia-extended" if gps else case, gps=gps)
    assert is_livox_pcap(path) and not is_hesai_pcap(path) and not is_velodyne_pcap(path)
    frames = list(LivoxRecording(path).frames())
    assert len(frames) == len(want) == 3  # 0.35 s: three whole frames of 0.1 s
    np.testing.assert_allclose(np.diff([stamp for stamp, _ in frames]), 0.1, atol=1e-3)
    for (stamp, scan), (w_stamp, w_xyz, w_t) in zip(frames, want, strict=True):
        assert abs(stamp - w_stamp) < 1e-5 and scan.points.dtype == np.float32
        assert len(scan.points) == len(w_xyz) and not np.any(np.all(scan.points == 0, axis=1))
        np.testing.assert_allclose(scan.points, w_xyz, atol=1e-5)
        assert scan.times is not None and scan.times.dtype == np.float32 and scan.times[0] == 0.0
        np.testing.assert_allclose(scan.times, w_t, atol=1e-8)
        assert np.all(np.diff(scan.times) >= 0) and 0.099 < scan.times.max() < 0.1005  # packets stay whole
        if CASES["avia-extended" if gps else case][3] == 1:  # one return a firing: strictly in time
            assert np.all(np.diff(scan.times) > 0)


def test_a_clock_going_back_or_jumping_starts_a_frame_rather_than_mixing(tmp_path: Path) -> None:
    segments = ((T0, 0.25), (T0 - 5_000_000_000, 0.25), (T0 + 3_000_000_000, 0.15))
    path, want = _capture(tmp_path / "jumps.pcap", "mid360-high", segments)
    frames = list(LivoxRecording(path).frames())
    assert len(frames) == len(want) == 7  # 3 (the third 0.05 s), 3, 1 (its second cut by the end)
    assert [len(scan.points) for _, scan in frames] == [len(w[1]) for w in want]
    for (_, scan), (_, w_xyz, w_t) in zip(frames, want, strict=True):
        np.testing.assert_allclose(scan.points, w_xyz, atol=1e-5)
        assert scan.times is not None and scan.times.max() < 0.1005
        np.testing.assert_allclose(scan.times, w_t, atol=1e-8)
    path, want = _capture(tmp_path / "long.pcap", "avia-dual")
    frames = list(LivoxRecording(path, frame_s=0.2).frames())
    assert len(frames) == 1 and len(frames[0][1].points) == sum(len(w[1]) for w in want[:2])


def test_other_pcaps_are_not_livox_and_a_livox_one_is_not_theirs(tmp_path: Path) -> None:
    for other in (OUSTER, _vlp16(tmp_path / "v.pcap"), _xt16(tmp_path), tmp_path / "none"):
        assert not is_livox_pcap(other)
    with pytest.raises(RecordingError, match="not a Livox pcap"):
        LivoxRecording(OUSTER)
    for case in ("avia-dual", "mid360-low"):
        path, _ = _capture(tmp_path / f"{case}.pcap", case, ((T0, 0.05),))
        assert is_livox_pcap(path) and not is_hesai_pcap(path) and not is_velodyne_pcap(path)


def test_a_cut_corrupt_or_oversized_capture_is_an_error(tmp_path: Path, monkeypatch) -> None:
    path, _ = _capture(tmp_path / "x.pcap", "avia-extended", ((T0, 0.15),))
    data = path.read_bytes()
    (tmp_path / "cut.pcap").write_bytes(data[:-100])
    with pytest.raises(RecordingError, match="truncated"):
        list(LivoxRecording(tmp_path / "cut.pcap").frames())
    bad = bytearray(data)
    bad[24 + 16 + 42 + 9] = 9  # the first packet's data type: none of SDK1's
    (tmp_path / "bad.pcap").write_bytes(bytes(bad))
    with pytest.raises(
        RecordingError, match=r"packet 0 is not Livox point data \(data type 9: not a cartesian one\)"
    ):
        list(LivoxRecording(tmp_path / "bad.pcap").frames())
    path, _ = _capture(tmp_path / "y.pcap", "mid360-high", ((T0, 0.15),))
    bad = bytearray(path.read_bytes())
    bad[24 + 16 + 42 + 5] = 95  # the first packet's dot_num: 95 in a packet of 96 points
    (tmp_path / "bad2.pcap").write_bytes(bytes(bad))
    with pytest.raises(RecordingError, match=r"packet 0 is not Livox point data \(1380 bytes for 95 points"):
        list(LivoxRecording(tmp_path / "bad2.pcap").frames())
    monkeypatch.setattr(livox, "MAX_POINTS", 1000)
    with pytest.raises(RecordingError, match="more than 1,000 points in a frame"):
        list(LivoxRecording(path).frames())
    with pytest.raises(ValueError, match="frame_s 0"):
        LivoxRecording(path, frame_s=0)


def test_the_products_routes_open_a_livox_pcap(tmp_path: Path, monkeypatch) -> None:
    """`soar-client replay`, `soar localize --frame` and `soar map build --recording` (which
    asks for a --trajectory: a pcap has no poses) all take a Livox capture, each frame with the
    gravity its IMU packets read (here a sensor tilted 5 degrees about y)."""
    from soar.data.base import DatasetError
    from soar.data.recording import read_frame
    from soar.data.sequence import open_sequence
    from soar_client.replay import read_recording

    tilt = np.radians(5.0)
    monkeypatch.setitem(globals(), "IMU", struct.pack("<6f", 0.0, 0.0, 0.0, np.sin(tilt), 0.0, np.cos(tilt)))
    down = -np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    path, want = _capture(tmp_path / "mid360.pcap", "mid360-high")
    scans = read_recording(path)
    assert len(scans) == 3 and scans[1].pose is None
    for s in scans:
        np.testing.assert_allclose(s.gravity, down, atol=1e-6)
    np.testing.assert_allclose(read_frame(path, 1).gravity, down, atol=1e-6)
    np.testing.assert_allclose(scans[1].points, want[1][1], atol=1e-5)
    np.testing.assert_array_equal(read_frame(path, 2).points, scans[2].points)
    with pytest.raises(DatasetError, match=r"Livox pcap has no poses.*--trajectory"):
        open_sequence(path)
    seq = open_sequence(path, need_poses=False)
    assert len(seq.timestamps) == 3 and seq.sensor == {"format": "livox"}
    np.testing.assert_allclose(seq.gravity, np.tile(down, (3, 1)), atol=1e-6)
    np.testing.assert_array_equal(seq.load_points(0), scans[0].points)


def test_a_gps_clock_runs_on_across_midnight() -> None:
    """PPS+GPS stamps carry the UTC date (livox_ros_driver's RawLdsStampToNs): 23:59:59.9 on New
    Year's Eve comes 0.1 s before midnight, not 24 hours after it."""
    body = struct.pack("<iiiBB", 5000, 0, 0, 40, 0) * 96

    def stamp(year: int, month: int, day: int, hour: int, us: int) -> int:
        date = bytes([year - 2000, month, day, hour]) + struct.pack("<I", us)
        got = livox._decode(struct.pack("<BBBBIBB", 5, 0, 1, 0, 0, 3, 2) + date + body)
        assert isinstance(got, tuple)
        return got[0]

    assert stamp(2025, 1, 1, 0, 0) - stamp(2024, 12, 31, 23, 3_599_900_000) == 100_000_000  # ns
