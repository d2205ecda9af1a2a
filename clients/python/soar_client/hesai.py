"""Hesai Pandar XT16/XT32 pcaps (UDP protocol 6.1), decoded here with numpy: each rotation a
frame of points (sensor frame as velodyne-decoder's: x forward, y left, z up; metres) with
per-point times within its sweep. A pcap is Hesai's when its first UDP packets are 568- or
1,080-byte payloads that open with 0xEE 0xFF 6 (Velodyne's are 1,206 bytes and open with 0xFF
0xEE; Ouster's open with neither). The beams are the nominal ones (XT16: 15 to -15 deg in 2 deg
steps, XT32: 15 to -16 in 1 deg) without a unit's calibration, which moves them by <= 0.13 deg.
"""

from __future__ import annotations

import calendar
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from soar_client.codec_bits import DecodedScan
from soar_client.udp_pcap import PcapRecording, RecordingError, rotations, sniff

__all__ = ["HesaiRecording", "RecordingError", "is_hesai_pcap"]

CHANNELS = {568: 16, 1080: 32}  # payload bytes -> channels: XT16, XT32 (8 blocks each)
_STEP = {16: 2.0, 32: 1.0}  # degrees between beams, from +15 down
_CHANNEL_NS = {16: 3024, 32: 1512}  # firing delay between channels (the user manuals)
_MAX_BLOCKS = 8 * 4000  # a rotation at 5 Hz dual return is 1,000 packets: more is no rotation


def _is_data(p: bytes) -> bool:
    return len(p) in CHANNELS and p[:3] == b"\xee\xff\x06"


def is_hesai_pcap(path: str | Path) -> bool:
    """Whether ``path`` is a classic pcap whose first packets are Hesai XT16/XT32 data."""
    return sniff(path, _is_data)


def _decode(p: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One packet's block azimuths (8,) in degrees, points (8, L, 3), sensor times (8, L) in
    seconds and which returns to keep (8, L): not empty, nor a dual return's repeat."""
    n = CHANNELS[len(p)]
    if p[6] != n or p[7] != 8 or p[9] == 0:
        raise ValueError(f"header says {p[6]} channels, {p[7]} blocks, {p[9]} mm units")
    unit = np.dtype([("d", "<u2"), ("r", "u1"), ("c", "u1")])
    body = np.frombuffer(p, np.dtype([("az", "<u2"), ("u", unit, (n,))]), 8, 12)
    mode, date, usec = p[-18], p[-15:-9], struct.unpack("<I", p[-9:-5])[0]  # tail, then a u32
    if not 0x33 <= mode <= 0x3C:
        raise ValueError(f"return mode {mode:#x} unknown")
    returns = 1 if mode <= 0x38 else 2  # dual return: blocks in pairs at one azimuth
    # The sensor's clock (its tail's date, years from 1900, and microseconds) times the points;
    # an unset clock's month/day 0 read as 1 (only times within a sweep are used).
    t0 = calendar.timegm((1900 + date[0], max(date[1], 1), max(date[2], 1), date[3], date[4], date[5]))
    block = np.arange(8)[:, None]
    delay_ns = 5632 - 50000 * ((7 - block) // returns) + 368 + _CHANNEL_NS[n] * np.arange(n)
    d = body["u"]["d"].astype(np.float32) * (p[9] / 1000.0)
    keep = d > 0
    if returns == 2:  # the second return repeats the first where there was only one
        keep[1::2] &= body["u"]["d"][1::2] != body["u"]["d"][0::2]
    az = np.radians(body["az"].astype(np.float32) / 100.0)[:, None]
    el = np.radians(15.0 - _STEP[n] * np.arange(n, dtype=np.float32))
    xy = d * np.cos(el)
    xyz = np.stack([xy * np.cos(az), -xy * np.sin(az), d * np.sin(el)], axis=-1)
    return body["az"] / 100.0, xyz, t0 + usec * 1e-6 + delay_ns * 1e-9, keep


class HesaiRecording(PcapRecording):
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not is_hesai_pcap(self.path):
            raise RecordingError(f"{self.path}: not a Hesai XT16/XT32 pcap (no 568/1,080-byte packets)")

    def frames(self) -> Iterator[tuple[float, DecodedScan]]:
        """(the rotation's host time, its points and times) for each whole rotation."""
        return rotations(self.path, _is_data, _decode, "XT16/XT32", _MAX_BLOCKS)
