"""Livox pcaps decoded with numpy: SDK1 (Mid-40/70, Horizon, Tele-15, Avia) and SDK2 (Mid-360, HAP)
cartesian point packets as frames of ``frame_s`` s by sensor time (10 Hz as livox_ros_driver's; Livox does
not rotate), points in metres (sensor frame: x forward, y left, z up) timed from the frame's first. Layouts:
packed structs of Livox-SDK 9306596a livox_def.h (LivoxEthPacket, Livox[Extend|DualExtend|TripleExtend]-
RawPoint), Livox-SDK2 08f523c9 livox_lidar_def.h (LivoxLidarEthernetPacket, -CartesianHigh/LowRawPoint,
-DoubleEchoRawPoint); times as livox_ros_driver 3d240d56 (lds.h, lddc.cpp: firing i at timestamp + i
intervals, SDK1's 4,167 ns Horizon/Tele/Avia or 10,000 Mid-40/70: here the nearer the packet spacing) and
livox_ros_driver2 13eb05e4 pub_handler.cpp (time_interval x 100 ns / dot_num; length: the packet's size).
SDK1: version 5 (lds_lvx.cpp) and a data type's size; SDK2: version 0 and the header's length; a frame's
gravity from its IMU packets (``gravity_at``); spherical not read; one sensor a capture; a clock going
back (SDK1 PPS: each s) ends a frame."""

from __future__ import annotations

import calendar
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from soar_client.codec_bits import DecodedScan
from soar_client.udp_pcap import PcapRecording, RecordingError, payloads, sniff

__all__ = ["LivoxRecording", "RecordingError", "is_livox_pcap"]

# data type -> record bytes (echoes of x, y, z, reflectivity[, tag]), records (SDK2: dot_num), echoes (0: IMU)
SDK1 = {0: (13, 100, 1), 2: (14, 96, 1), 4: (28, 48, 2), 7: (42, 30, 3), 6: (24, 1, 0)}
SDK2 = {1: (14, 0, 1), 2: (8, 0, 1), 0x11: (28, 0, 2), 0: (24, 1, 0)}
_SIZES1 = {18 + size * n for size, n, _ in SDK1.values()}
_REC = {(w, s): np.dtype([("v", f"<i{w}", 3), ("_", f"V{s - 3 * w}")]) for w, s in ((4, 13), (4, 14), (2, 8))}
MAX_POINTS = 2_000_000  # held a frame (Avia's triple return is 72,000 a 0.1 s)
Packet = tuple[int, int, np.ndarray, np.ndarray, int]  # timestamp ns, records, xyz, their records, interval


def _decode(p: bytes) -> Packet | np.ndarray | str | None:
    """A point packet, an IMU packet's acceleration, None for another payload, or why it is
    inconsistent."""
    if p[:1] == b"\x05" and len(p) in _SIZES1:
        kind, head, table = p[9], 18, SDK1
    elif len(p) >= 36 and p[0] == 0 and struct.unpack_from("<H", p, 1)[0] == len(p):
        kind, head, table = p[10], 36, SDK2
    else:
        return None
    if kind not in table:
        return f"data type {kind}: not a cartesian one"
    size, n, echoes = table[kind]
    if len(p) != head + (n := n or struct.unpack_from("<H", p, 5)[0]) * size:
        return f"{len(p)} bytes for {n} points of data type {kind}"
    if not echoes:  # IMU: gyro x, y, z, then acceleration x, y, z (g, the LiDAR's axes)
        return np.frombuffer(p, "<f4", 3, head + 12).astype(np.float64)
    ts = struct.unpack_from("<Q", p, head - 8)[0]
    if head == 18 and p[8] == 3:  # PPS+GPS: UTC year (from 2000), month, day, hour, then us in the hour
        hour = calendar.timegm((2000 + p[10], min(max(p[11], 1), 12), p[12], p[13], 0, 0))  # lds.cpp's
        ts = (hour * 1_000_000 + struct.unpack_from("<I", p, 14)[0]) * 1000
    dt = 0 if head == 18 else struct.unpack_from("<H", p, 3)[0] * 100 // max(n, 1)
    low = table is SDK2 and kind == 2  # int16 cm, else int32 mm
    xyz = np.frombuffer(p, _REC[2 if low else 4, size // echoes], n * echoes, head)["v"]
    keep = (xyz != 0).any(1)  # no return
    xyz, fired = (xyz[keep] * (0.01 if low else 0.001)).astype(np.float32), np.arange(n * echoes) // echoes
    return ts, n, xyz, fired[keep], dt


def is_livox_pcap(path: str | Path) -> bool:
    """Whether ``path`` is a classic pcap whose first packets hold Livox SDK1/SDK2 cartesian points."""
    return sniff(path, lambda p: isinstance(_decode(p), tuple))


class LivoxRecording(PcapRecording):
    def __init__(self, path: str | Path, frame_s: float = 0.1) -> None:
        self.path, self.frame_ns = Path(path), round(frame_s * 1e9)
        self._down: dict[float, np.ndarray] = {}
        if self.frame_ns <= 0:
            raise ValueError(f"frame_s {frame_s} is not a positive time")
        if not is_livox_pcap(self.path):
            raise RecordingError(f"{self.path}: not a Livox pcap (no SDK1/SDK2 cartesian point packets)")

    def frames(self) -> Iterator[tuple[float, DecodedScan]]:
        """(first packet's host time, points and times) of each frame a later packet ends; not the last."""
        held: list[tuple[float, Packet]] = []
        acc = np.zeros(4)  # the frame's IMU readings summed, and their count
        t0 = count = 0
        for k, (host, p) in enumerate(payloads(self.path)):
            if isinstance(got := _decode(p), str):
                raise RecordingError(f"{self.path}: packet {k} is not Livox point data ({got})")
            if got is None:
                continue  # another payload
            if isinstance(got, np.ndarray):  # the IMU's acceleration: summed for the frame's down
                acc += np.append(got, 1)
                continue
            if not held or not 0 <= got[0] - t0 < self.frame_ns:  # a new frame, on a grid while in time
                if count:  # the frame's down: its IMU's mean specific force (g: about 1), reversed
                    stamp, scan = _frame(held)
                    if np.linalg.norm(mean := acc[:3] / max(acc[3], 1)) > 0.5:
                        self._down[stamp] = -mean / np.linalg.norm(mean)
                    yield stamp, scan
                held, acc, count = [], np.zeros(4), 0
                t0 = t0 + self.frame_ns if self.frame_ns <= got[0] - t0 < 2 * self.frame_ns else got[0]
            held.append((host, got))
            if (count := count + len(got[2])) > MAX_POINTS:
                raise RecordingError(f"{self.path}: more than {MAX_POINTS:,} points in a frame (packet {k})")

    def gravity_at(self, stamp: float) -> np.ndarray | None:
        """Down (unit, sensor frame) from the IMU packets of the frame stamped ``stamp`` (once
        ``frames`` has yielded it); None without them."""
        return self._down.get(stamp)


def _frame(held: list[tuple[float, Packet]]) -> tuple[float, DecodedScan]:
    ts, n = np.array([h[0] - held[0][1][0] for _, h in held]), np.array([h[1] for _, h in held])
    model = 4167 if len(ts) < 2 or np.median(np.diff(ts) / n[:-1]) < 7083 else 10000  # SDK1's, ns
    t = np.concatenate([dt + h[3] * (h[4] or model) for dt, (_, h) in zip(ts, held, strict=True)])
    points = np.concatenate([h[2] for _, h in held])
    return held[0][0], DecodedScan(points, ((t - t.min()) * 1e-9).astype(np.float32))
